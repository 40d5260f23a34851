"""A model without φ (Reptile's weights) serves a person as an offset of the bias of integrating
layer 2: the Python API adapts it as ReptileBias does in evaluation, and the folded predictor
serves the same predictions."""

import numpy as np
import pytest

from models.api import Model
from models.normalization import Normalizer
from research.methods import make
from research.training import train
from tests.conftest import kept


@pytest.fixture(scope="module")
def reptile_bias(request, small_dataset):
    def make_it(stem):
        train(
            small_dataset.of_users([0, 1, 2, 3]), make("reptile_bias", hidden=24), 60, seed=0, out=stem, progress=False
        )

    return kept(request, "rb", make_it)


def _rows(d, user, n, offset=0):
    r = np.flatnonzero(d.user == user)[offset : offset + n]
    return [getattr(d, k)[r] for k in ("state", "robot", "human", "next_human")]


def test_the_api_adapts_the_bias_as_the_method_evaluates_it(reptile_bias, small_dataset):
    m = Model(reptile_bias)
    assert m.personal == "bias" and m.embedding_dim == 24
    support, query = _rows(small_dataset, 5, 300), _rows(small_dataset, 5, 200, offset=400)
    delta, report = m.adapt(*support)
    assert delta.shape == (24,) and np.abs(delta).max() > 0
    assert report.support_mse_after < report.support_mse_before
    # The research method's own evaluation of the same rows: fine-tuning that bias alone.
    method = make("reptile_bias", hidden=24)
    norm: Normalizer = m.norm
    s, q = norm.batch(*support), norm.batch(*query)
    expected = norm.to_position(query[2], method.predict_adapted(m.net, s, q))
    assert np.allclose(m.predict(delta, *query[:3]), expected, atol=1e-5)
    assert not np.allclose(m.predict(m.zero_embedding(), *query[:3]), expected, atol=1e-6)


def test_the_folded_predictor_serves_the_bias(reptile_bias, small_dataset):
    m = Model(reptile_bias)
    support, query = _rows(small_dataset, 4, 300), _rows(small_dataset, 4, 50, offset=400)
    delta, _ = m.adapt(*support)
    folded = m.folded()
    for v in (delta, m.zero_embedding()):
        assert np.allclose(folded.predict(folded.bias_for(v), *query[:3]), m.predict(v, *query[:3]), atol=1e-5)

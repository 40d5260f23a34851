"""The shipped checkpoint's behaviour, pinned: a fixed support batch gives the same φ as the model
gave when it was trained (tests/data/shipped_adapt.npz holds the batch and that φ)."""

from pathlib import Path

import numpy as np

from models.api import Model

DATA = Path(__file__).parent.parent / "data" / "shipped_adapt.npz"


def test_the_shipped_model_adapts_as_it_always_has():
    z = np.load(DATA)
    model = Model()
    phi, report = model.adapt(z["state"], z["robot"], z["human"], z["next_human"])
    assert np.allclose(phi, z["phi"], rtol=1e-5, atol=1e-7)
    assert report.support_mse_after < report.support_mse_before and report.n_support == 500

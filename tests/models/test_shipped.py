"""The shipped checkpoint's behaviour, pinned: a fixed support batch gives the same φ as the model
gave when it was trained (tests/data/shipped_adapt.npz holds the batch and that φ)."""

from pathlib import Path

import numpy as np

from models.api import Model
from models.files import SHIPPED_OURS_WINDOW

DATA = Path(__file__).parent.parent / "data" / "shipped_adapt.npz"


def test_the_shipped_model_adapts_as_it_always_has():
    z = np.load(DATA)
    model = Model()
    phi, report = model.adapt(z["state"], z["robot"], z["human"], z["next_human"])
    assert np.allclose(phi, z["phi"], rtol=1e-5, atol=1e-7)
    assert report.support_mse_after < report.support_mse_before and report.n_support == 500


def test_the_shipped_ours_window_model_reads_ten_steps_and_beats_the_one_step_model():
    z = np.load(DATA)
    one_step, window = Model(), Model(SHIPPED_OURS_WINDOW)
    assert window.window == 10 and one_step.window == 1
    s, q = slice(0, 400), slice(400, 500)  # the batch's rows are consecutive steps of one trial
    arrays = [z[k] for k in ("state", "robot", "human", "next_human")]
    errors = []
    for m in (one_step, window):
        phi, _ = m.adapt(*(a[s] for a in arrays))
        pred = m.predict(phi, z["state"][q], z["robot"][q], z["human"][q])
        errors.append(np.mean((pred - z["next_human"][q]) ** 2))
    assert errors[1] < errors[0]

"""The plan forecaster (models/planned.py): its regions, its walls, plans longer than its horizon,
its checkpoint's integrity, and, for the shipped one, that a plan's pull moves the forecast."""

import shutil

import numpy as np
import pytest

from models import planned
from models.checkpoint import CheckpointError
from models.files import SHIPPED_HORIZON, SHIPPED_WINDOW
from research.horizon.problems import joined, segment_length


@pytest.fixture(scope="module")
def forecaster(trained_horizon):
    return planned.load(trained_horizon)


def _present(d, f):
    """A window of rows up to the start of a planned segment, its plan and gains."""
    t = np.flatnonzero((d.plan_step == 0) & (d.episode == 3))[0]
    window = joined(d)[t - f.config.window + 1 : t + 1]
    return window, d.reference[t : t + segment_length(d)][None].astype(np.float32), d.guide_gains[t][None]


def test_every_step_has_a_region_at_its_level_scaled_by_the_person(forecaster):
    steps = forecaster.max_steps
    one, two = forecaster.region(steps, 1.0), forecaster.region(steps, 2.0)
    assert one["level"] == 0.9 and len(one["radius"]) == steps
    assert (one["radius"] > 0).all() and np.isfinite(one["radius"]).all()
    np.testing.assert_allclose(two["radius"], 2 * one["radius"])
    # A person with no support error on record gets the calibration's median person.
    unknown = forecaster.region(steps, float("nan"))
    np.testing.assert_allclose(unknown["radius"], one["radius"] * forecaster.regions["population_scale"])
    # Higher levels are wider at every step.
    q = {level: np.asarray(v) for level, v in forecaster.regions["quantiles"].items()}
    assert (q["0.95"] >= q["0.9"]).all() and (q["0.9"] >= q["0.5"]).all()


def test_a_plan_longer_than_the_horizon_goes_on_from_its_own_forecast(forecaster, planned_dataset):
    window, ref, gains = _present(planned_dataset, forecaster)
    n = forecaster.config.horizon
    longer = np.concatenate([ref, np.repeat(ref[:, -1:], n, 1)], 1)
    delta = np.zeros(forecaster.config.person_dim, np.float32)
    pos, vel = forecaster.forecast(window, longer, gains, delta)
    first, _ = forecaster.forecast(window, ref, gains, delta)
    assert pos.shape == vel.shape == (1, 2 * n, 2)
    np.testing.assert_array_equal(pos[:, :n], first)
    # Velocities are the positions' steps.
    np.testing.assert_allclose(vel[:, 1:], np.diff(pos, axis=1) / forecaster.kinematics.dt, rtol=1e-4, atol=1e-5)


def test_a_forecast_stays_inside_the_walls(forecaster, planned_dataset):
    window, ref, gains = _present(planned_dataset, forecaster)
    far = np.full_like(ref, 10.0)  # a reference metres beyond the table
    pos, _ = forecaster.forecast(window, far, gains * 1e3, np.zeros(forecaster.config.person_dim, np.float32))
    walls = forecaster.stats.walls
    assert (pos >= walls[0] - 1e-7).all() and (pos <= walls[1] + 1e-7).all()


def test_a_checkpoint_whose_weights_changed_is_refused(trained_horizon, tmp_path):
    stem = tmp_path / "f"
    for suffix in (".safetensors", ".json"):
        shutil.copy(trained_horizon.with_suffix(suffix), stem.with_suffix(suffix))
    data = bytearray(stem.with_suffix(".safetensors").read_bytes())
    data[-1] ^= 0xFF
    stem.with_suffix(".safetensors").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="digest"):
        planned.load(stem)
    with pytest.raises(CheckpointError, match="not a plan forecaster"):
        planned.load(SHIPPED_WINDOW)


def test_the_shipped_forecaster_moves_the_hand_the_way_the_plan_pulls():
    """Two plans from one present, written out here: the reference 2 cm to one side of the hand,
    and to the other. The forecasts part, and the hand of each goes the way its plan pulls."""
    f = planned.load(SHIPPED_HORIZON)
    hand = np.array([0.0, 0.0], np.float32)
    row = np.zeros(f.config.row_dim, np.float32)  # a hand at rest at the handle's origin, its paddle there too
    row[list(f.kinematics.hand_position)] = np.asarray(f.kinematics.origin, np.float32)
    window = np.repeat(row[None], f.config.window, 0)
    t = f.config.horizon
    sideways = np.array([0.0, 0.02], np.float32)
    reference = np.stack([np.tile(hand + sideways, (t, 1)), np.tile(hand - sideways, (t, 1))])
    gains = np.tile(np.array([[200.0, 4.0, 6.0]], np.float32), (2, 1))
    pos, _ = f.forecast(window, reference, gains, np.zeros(f.config.person_dim, np.float32))
    apart = pos[0] - pos[1]  # plan A pulls toward +y, plan B toward −y
    assert apart[19, 1] > 0.002, apart[19]  # at 200 ms the hands lie ≥ 2 mm apart, A's above
    assert abs(apart[19, 0]) < apart[19, 1]  # mostly along the pull

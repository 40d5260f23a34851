"""The horizon study's parts (research/horizon/): problems, training, baselines, metrics."""

import numpy as np
import pytest

from models import checkpoint
from models.horizon import Kinematics
from research.horizon import evaluation as ev
from research.horizon.problems import ProblemSource, start_rows, support_split
from research.horizon.training import rollout_tune, train_direct


def test_problems_read_the_plan_from_their_start_and_never_another_episode(planned_dataset):
    d = planned_dataset
    starts = start_rows(d, 10)
    assert (d.plan_step[starts] + 10 <= 20).all() and (d.plan_step[starts] >= 0).all()
    pr = ProblemSource(d, 5).at(starts, 10)
    np.testing.assert_array_equal(pr.reference, d.reference[starts[:, None] + np.arange(10)])
    np.testing.assert_array_equal(pr.truth, d.next_human[starts[:, None] + np.arange(10)])
    # the rows before t are of t's episode: the episode's first row repeats before it
    first = np.flatnonzero(np.r_[True, (d.episode[1:] != d.episode[:-1]) | (d.user[1:] != d.user[:-1])])
    episode_start = first[np.searchsorted(first, starts, side="right") - 1]
    rows = np.concatenate([d.state, d.robot, d.human], 1)
    for i in range(0, len(starts), 50):
        lags = np.maximum(starts[i] - np.arange(4, 0, -1), episode_start[i])
        np.testing.assert_array_equal(pr.past[i], rows[lags])
    with pytest.raises(ValueError, match="longer"):
        start_rows(d, 21)


def test_the_support_and_the_forecasts_come_from_different_episodes(planned_dataset):
    d = planned_dataset
    s, rest = support_split(d, 2, np.random.default_rng(0))
    assert len(np.unique(d.episode[s])) == 2
    assert not set(d.episode[s]) & set(d.episode[rest])


def test_kinematic_baselines_extrapolate_the_hand(planned_dataset):
    d = planned_dataset
    kin = Kinematics.from_dict(d.meta["kinematics"])
    pr = ProblemSource(d, 2).at(start_rows(d, 20, first_only=True)[:5], 20)
    zero = ev.Kinematic(0, kin, 2).forecast(pr, None)
    const = ev.Kinematic(1, kin, 2).forecast(pr, None)
    np.testing.assert_allclose(zero, np.repeat(pr.human[:, None], 20, 1))
    v = pr.state[:, 2:4] / kin.scale
    np.testing.assert_allclose(const[:, 9], pr.human + 10 * kin.dt * v, rtol=1e-5)


def test_errors_are_distances_in_millimetres_and_in_the_papers_units():
    truth = np.zeros((2, 50, 2))
    pred = truth.copy()
    pred[:, :, 0] = 0.003  # 3 mm off at every step
    e = ev.errors(pred, truth, np.array([0.01, 0.02]))
    assert e["ade50_mm"] == pytest.approx(3.0) and e["fde20_mm"] == pytest.approx(3.0)
    assert e["fde5"] == pytest.approx(0.3)


def test_a_plan_blind_forecaster_has_the_outcome_gap_as_its_contrast(paired_dataset):
    """Forecasting the same path under both plans (zero velocity does) makes the contrast error the
    distance between the outcomes; a forecaster can lower it only by telling the plans apart."""
    kin = Kinematics.from_dict(paired_dataset.meta["kinematics"])
    a, b = ev.pair_starts(paired_dataset, 1)
    assert len(a) == 4 and (paired_dataset.episode[b] == paired_dataset.episode[a] + 1).all()
    c = ev.contrast(ev.Kinematic(0, kin, 2), ProblemSource(paired_dataset, 2), a, b, None, 20)
    assert c["contrast50_mm"] == pytest.approx(c["outcome_gap50_mm"])
    assert c["outcome_gap50_mm"] > 0


@pytest.mark.full  # trains the small window model of Reptile's, then tunes it
def test_rollout_tuning_keeps_the_base_models_vectors(planned_dataset, trained_reptile_bias, tmp_path):
    version = rollout_tune(
        trained_reptile_bias, planned_dataset, 8, 0, tmp_path / "tuned", per_user=4, log=lambda m: None
    )
    base, tuned = checkpoint.describe(trained_reptile_bias), checkpoint.describe(tmp_path / "tuned")
    assert tuned["model_version"] == version != base["model_version"]
    assert tuned["horizon"]["base_model_version"] == base["model_version"]
    assert tuned["horizon"]["hold_force"] is False
    assert tuned["kinematics"] == planned_dataset.meta["kinematics"]
    assert tuned["net"] == base["net"] and tuned["normalization"] == base["normalization"]


def test_the_direct_model_forecasts_every_step_at_once(planned_dataset, tmp_path):
    direct = train_direct(planned_dataset, 20, 0, tmp_path / "direct", batch=16, log=lambda m: None)
    pr = ProblemSource(planned_dataset, 1).at(start_rows(planned_dataset, 20, first_only=True)[:3], 20)
    out = ev.DirectModel(tmp_path / "direct").forecast(pr, None)
    assert out.shape == (3, 20, 2)
    np.testing.assert_allclose(out, direct.forecast(pr), atol=1e-6)
    moved = pr.reference.copy()
    moved[:, 5:] += 0.01
    assert np.abs(direct.forecast(type(pr)(**{**pr.__dict__, "reference": moved})) - out).max() > 0

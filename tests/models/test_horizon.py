"""The rollout under a plan (models/horizon.py), against loops written out here."""

import numpy as np
import pytest
import torch

from models.api import Model
from models.horizon import Kinematics, folded_step, forecast, rollout
from research.horizon.problems import ProblemSource, start_rows
from research.horizon.training import torch_step

HORIZON = 20


@pytest.fixture(scope="module")
def problems(planned_dataset):
    d = planned_dataset
    return ProblemSource(d, 4).at(start_rows(d, HORIZON, first_only=True)[:12], HORIZON)


@pytest.fixture(scope="module")
def kin(planned_dataset):
    return Kinematics.from_dict(planned_dataset.meta["kinematics"])


def _force(ref, hand, vel, gains):
    f = gains[:, :1] * (ref - hand) - gains[:, 1:2] * vel
    n = np.linalg.norm(f, axis=1, keepdims=True)
    return np.where(n > gains[:, 2:3], f * gains[:, 2:3] / np.maximum(n, 1e-12), f)


def _loop(model: Model, vector, pr, kin: Kinematics, forces=None):
    """The forecast step by step through Model.predict: each step's window of raw rows, the state
    moved by hand, the force recomputed from the forecast hand (or taken from `forces`)."""
    h = model.window
    rows = [list(np.concatenate([pr.past[i, -(h - 1) :] if h > 1 else pr.past[i, :0]], 0)) for i in range(len(pr))]
    state, robot, hand = pr.state.astype(np.float64), pr.robot.astype(np.float64), pr.human.astype(np.float64)
    out = []
    for k in range(HORIZON):
        nxt = np.empty_like(hand)
        for i in range(len(pr)):
            rows[i].append(np.concatenate([state[i], robot[i], hand[i]]))
            w = np.array(rows[i][-h:])
            nxt[i] = model.predict(vector, w[:, :12], w[:, 12:14], w[:, 14:16])[-1]
        vel = (nxt - hand) / kin.dt
        state = state.copy()
        state[:, 0:2] = np.asarray(kin.origin) + kin.scale * nxt
        state[:, 2:4] = kin.scale * vel
        state[:, 4:6] += state[:, 6:8] * kin.dt
        state[:, 8:10] += state[:, 10:12] * kin.dt
        if k + 1 < HORIZON:
            robot = forces[:, k + 1] if forces is not None else _force(pr.reference[:, k + 1], nxt, vel, pr.gains)
        hand = nxt
        out.append(nxt)
    return np.stack(out, 1)


@pytest.mark.full  # a loop of Model.predict calls, row by row: seconds
@pytest.mark.parametrize("stem", ["trained", "trained_reptile_bias"])
def test_the_rollout_recomputes_the_force_from_its_own_forecast(stem, request, problems, kin, planned_dataset):
    """The serving rollout is the loop with the force recomputed from the forecast hand, and not
    the loop fed the recorded future forces, which encode where the hand really went."""
    model = Model(request.getfixturevalue(stem))
    vector = np.random.default_rng(0).normal(0, 0.1, model.embedding_dim).astype(np.float32)
    folded = model.folded()
    step = folded_step(folded, folded.bias_for(vector), problems.past, HORIZON)
    mats = kin.matrices(12, 2)
    pr = problems
    pos, vel = rollout(step, kin, mats, pr.state, pr.robot, pr.human, pr.reference, pr.gains)
    recomputed = _loop(model, vector, pr, kin)
    np.testing.assert_allclose(pos, recomputed, atol=2e-5)
    np.testing.assert_allclose(vel[:, 1:], np.diff(pos, axis=1) / kin.dt, atol=1e-2)
    d, starts = planned_dataset, start_rows(planned_dataset, HORIZON, first_only=True)[:12]
    recorded = d.robot[starts[:, None] + np.arange(HORIZON)]
    told = _loop(model, vector, pr, kin, forces=recorded)
    assert np.abs(told - pos).max() > 100 * np.abs(recomputed - pos).max()


def test_a_plan_blind_rollout_holds_the_force_measured_now(request, problems, kin):
    model = Model(request.getfixturevalue("trained"))
    folded, pr = model.folded(), problems
    bias = folded.bias_for(model.zero_embedding())
    held = np.broadcast_to(pr.robot[:, None], (len(pr), HORIZON, 2))
    step = folded_step(folded, bias, pr.past, HORIZON)
    pos, _ = rollout(step, kin, kin.matrices(12, 2), pr.state, pr.robot, pr.human, pr.reference, pr.gains, True)
    np.testing.assert_allclose(pos, _loop(model, model.zero_embedding(), pr, kin, forces=held), atol=2e-5)


@pytest.mark.full  # trains the small window model of Reptile's
def test_training_and_serving_roll_out_alike(request, problems, kin):
    """research's torch step (differentiable, for the rollout loss) and the folded numpy step."""
    stem = request.getfixturevalue("trained_reptile_bias")
    model = Model(stem)
    vector = np.random.default_rng(1).normal(0, 0.1, model.embedding_dim).astype(np.float32)
    pr, p = problems, model.net.predictor
    t = {k: torch.as_tensor(getattr(pr, k)) for k in ("state", "robot", "human", "past", "reference", "gains")}
    mats = tuple(torch.as_tensor(a) for a in kin.matrices(12, 2))
    vec = torch.as_tensor(np.repeat(vector[None], len(pr), 0))
    with torch.no_grad():
        step = torch_step(p, model.norm, vec, model.personal, t["past"])
        pos_t, _ = rollout(step, kin, mats, t["state"], t["robot"], t["human"], t["reference"], t["gains"], xp=torch)
    folded = model.folded()
    step = folded_step(folded, folded.bias_for(vector), pr.past, HORIZON)
    pos, _ = rollout(step, kin, kin.matrices(12, 2), pr.state, pr.robot, pr.human, pr.reference, pr.gains)
    np.testing.assert_allclose(pos_t.numpy(), pos, atol=2e-5)


@pytest.mark.full  # trains the small window model of Reptile's
def test_the_serving_call_reads_recent_rows_and_answers_each_plan(request, problems, kin):
    model = Model(request.getfixturevalue("trained_reptile_bias"))
    folded, pr = model.folded(), problems
    bias = folded.bias_for(model.zero_embedding())
    row = np.concatenate([pr.state[0], pr.robot[0], pr.human[0]])
    mats = kin.matrices(12, 2)
    shifted = pr.reference[0] + np.float32(0.01)
    plans = np.stack([pr.reference[0], shifted])
    gains = np.stack([pr.gains[0], pr.gains[0]])
    pos, vel = forecast(folded, bias, kin, mats, row, plans, gains, recent=pr.past[0])
    assert pos.shape == vel.shape == (2, HORIZON, 2)
    alone, _ = forecast(folded, bias, kin, mats, row, plans[:1], gains[:1], recent=pr.past[0])
    np.testing.assert_allclose(alone[0], pos[0], atol=1e-6)
    step = folded_step(folded, bias, pr.past[:1], HORIZON)
    one, _ = rollout(step, kin, mats, pr.state[:1], pr.robot[:1], pr.human[:1], pr.reference[:1], pr.gains[:1])
    np.testing.assert_allclose(one[0], pos[0], atol=1e-6)
    assert np.abs(pos[1, -1] - pos[0, -1]).max() > 1e-4  # a reference 1 cm away pulls the hand elsewhere
    np.testing.assert_allclose(pos[:, 0], pos[:1, 0].repeat(2, 0), atol=1e-7)  # step 0 reads the force measured now
    without, _ = forecast(folded, bias, kin, mats, row, plans[:1], gains[:1])
    assert np.abs(without - alone).max() > 0  # the window repeats the row at t instead of the rows before it


def test_kinematics_say_what_is_wrong():
    with pytest.raises(ValueError, match="kinematics"):
        Kinematics.from_dict({"dt": 0.01})

"""Online adaptation and regions (models/online.py) on a real small model and simulated people."""

import numpy as np
import pytest

from airhockey import Drift, simulate_population
from models.api import Model
from models.online import OnlineHead, OnlineSettings
from research.data import Dataset
from research.online import Session, register, stream
from research.simulated import simulate_dataset
from tests.conftest import simulated


def _person(model, data, user, support_trials, stream_trials):
    folded = model.folded()
    eps = np.unique(data.episode[data.user == user])
    phi, support_mse, _ = register(model, data, user, eps[:support_trials], 600)
    streamed = eps[support_trials : support_trials + stream_trials]
    idx = np.flatnonzero((data.user == user) & np.isin(data.episode, streamed))
    bias = folded.bias_for(phi)
    return folded, bias, support_mse, Session(model, folded, data, idx, bias)


def _mse(s, answers, rows):
    return float(s.sq(answers)[rows & s.scored].mean())


@pytest.fixture(scope="module")
def person(request, calibrated_window):
    data = simulated(request, "online-person", lambda: simulate_dataset(n_users=2, seed=31, trials=(8, 8)))
    return Model(calibrated_window), data


def test_online_updates_lower_the_error_on_the_same_persons_rows(person):
    model, data = person
    folded, bias, support_mse, s = _person(model, data, 0, 2, 6)
    head = OnlineHead(folded, bias, support_mse, model.calibration, OnlineSettings())
    out = stream(head, s)
    late = np.arange(len(s.human)) >= len(s.human) // 2  # once it has seen half the stream
    assert head.updates > 0.9 * len(s.human)
    assert _mse(s, out["answers"], late) < 0.9 * _mse(s, s.static, late)
    # Off, the answers are the static model's and only the region learns.
    off = stream(OnlineHead(folded, bias, support_mse, model.calibration, OnlineSettings(adapt=False)), s)
    np.testing.assert_allclose(off["answers"], s.static, rtol=1e-5, atol=1e-7)


def test_the_region_covers_its_level_over_a_long_stream(person):
    model, data = person
    folded, bias, support_mse, s = _person(model, data, 1, 2, 6)
    out = stream(OnlineHead(folded, bias, support_mse, model.calibration, OnlineSettings()), s)
    after_10s = np.arange(len(s.human)) >= 1000
    covered = out["covered"][after_10s & s.scored].mean()
    assert 0.85 <= covered <= 0.95
    assert (out["radius"] > 0).all()


def test_the_region_covers_its_level_after_a_switch(request, calibrated_window):
    model = Model(calibrated_window)

    def make():  # from trial 4 on, person 0 moves as person 1 (airhockey.Drift): their errors change at once
        meta = simulate_dataset(n_users=2, seed=31, trials=(9, 9)).meta
        pop = simulate_population(2, 31, (9, 9), drift=Drift((0,), 4, "switch"))
        return Dataset(pop.state, pop.robot, pop.human, pop.next_human, pop.user, pop.episode, meta=meta)

    switched = simulated(request, "online-switch", make)
    folded, bias, support_mse, s = _person(model, switched, 0, 2, 7)
    out = stream(OnlineHead(folded, bias, support_mse, model.calibration, OnlineSettings()), s)
    ep = switched.episode[(switched.user == 0) & np.isin(switched.episode, np.arange(2, 9))]
    after = ep >= 5  # a trial after the switch's
    assert 0.85 <= out["covered"][after & s.scored].mean() <= 0.95


def test_an_implausible_outcome_never_updates_and_a_state_resumes(person):
    model, data = person
    folded, bias, support_mse, s = _person(model, data, 0, 2, 1)
    head = OnlineHead(folded, bias, support_mse, model.calibration, OnlineSettings())
    stream(head, s)
    updates, theta = head.updates, head.theta.copy()
    head.predict(s.a[0], s.human[0])
    assert not head.observe(s.human[0] + 10.0)  # 10 m away: far beyond 100 x the support MSE
    assert head.updates == updates and head.skipped == 1
    np.testing.assert_array_equal(head.theta, theta)
    head.predict(s.a[0], s.human[0])
    assert not head.observe(np.array([np.nan, 0.0], np.float32))
    resumed = OnlineHead(folded, bias, support_mse, model.calibration, OnlineSettings(), head.state())
    np.testing.assert_allclose(resumed.predict(s.a[5], s.human[5])[0], head.predict(s.a[5], s.human[5])[0])


def test_registration_teaches_the_support_to_the_state_streams_start_from(person, trained_reptile_bias):
    model, data = person
    rows = np.flatnonzero((data.user == 0) & (data.episode < 2))
    phi, report = model.adapt(data.state[rows], data.robot[rows], data.human[rows], data.next_human[rows],
                              episode=data.episode[rows])  # fmt: skip
    state = model.online_state(phi, report.support_mse_after, data.state[rows], data.robot[rows], data.human[rows],
                               data.next_human[rows], episode=data.episode[rows])  # fmt: skip
    assert state["updates"] > 0.9 * len(rows) and np.abs(state["theta"]).sum() > 0
    bare = Model(trained_reptile_bias)  # the same weights, never calibrated: no regions, no online state
    assert bare.calibration is None
    assert bare.online_state(phi, report.support_mse_after, data.state[rows], data.robot[rows], data.human[rows],
                             data.next_human[rows]) is None  # fmt: skip

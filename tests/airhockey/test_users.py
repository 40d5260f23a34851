import numpy as np
import pytest

from airhockey.users import RANGES, UserParams, sample_users


def test_user_parameters_lie_in_their_documented_ranges():
    users = sample_users(500, np.random.default_rng(0))
    for name, (lo, hi) in RANGES.items():
        v = getattr(users, name)
        assert v.min() >= lo and v.max() <= hi, name
        assert v.std() > 0.2 * (hi - lo) / np.sqrt(12), f"{name} barely varies"
    assert 0.05 < users.left_handed.mean() < 0.15


def test_left_handed_users_mirror_their_lateral_preferences():
    users = sample_users(200, np.random.default_rng(1))
    tactic = users.tactic(np.arange(200))
    left = users.left_handed
    assert np.all(tactic.aim_y[left] < 0) and np.all(tactic.aim_y[~left] > 0)
    assert np.all(tactic.home_y[left] <= 0) and np.all(tactic.home_y[~left] >= 0)


def test_records_round_trip():
    users = sample_users(5, np.random.default_rng(2))
    back = UserParams.from_records(users.to_records())
    for name in RANGES:
        assert np.array_equal(getattr(back, name), getattr(users, name))


@pytest.mark.full  # seconds of simulation: not in make test-fast
def test_a_drifting_person_changes_only_from_the_trial_of_the_change(population):
    from airhockey import Drift

    base = population(n_users=3, seed=5, trials=(3, 3))
    for kind in ("fatigue", "switch"):
        drifting = population(n_users=3, seed=5, trials=(3, 3), drift=Drift(users=(0,), after=1, kind=kind))
        same = (base.user != 0) | (base.episode < 1)
        assert len(drifting.state) == len(base.state) and drifting.drift.kind == kind
        assert np.array_equal(drifting.state[same], base.state[same])  # before the change, and everyone else
        assert np.array_equal(drifting.next_human[same], base.next_human[same])
        assert not np.allclose(drifting.next_human[~same], base.next_human[~same])

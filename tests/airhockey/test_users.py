import numpy as np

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

"""Planned segments and counterfactual pairs (airhockey/simulate.py, Plans)."""

import numpy as np
import pytest

from airhockey import Plans
from airhockey import table as T

PLANS = Plans(horizon=30, gap=(20, 60))


@pytest.fixture(scope="module")
def planned(population):
    return population(n_users=2, seed=5, trials=(3, 3), plans=PLANS)


def _segments(pop):
    first = np.flatnonzero(pop.plan_step == 0)
    return [np.arange(s, s + PLANS.horizon) for s in first]


def test_every_trial_has_planned_segments_of_the_horizon(planned):
    segs = _segments(planned)
    assert len(segs) >= 2 * 3
    for rows in segs:
        np.testing.assert_array_equal(planned.plan_step[rows], np.arange(PLANS.horizon))
        assert len(set(zip(planned.user[rows], planned.episode[rows], strict=True))) == 1
    outside = planned.plan_step < 0
    np.testing.assert_array_equal(planned.guide_gains[outside][:, 0], T.GUIDE_STIFFNESS)


def test_the_hand_follows_the_frozen_reference_as_the_closed_loop_says(planned):
    """Inside a segment the force is the spring-damper toward the plan, from the hand's own
    position and velocity at that step, saturated: written out here, not imported."""
    for rows in _segments(planned):
        ref, gains = planned.reference[rows], planned.guide_gains[rows]
        hand = planned.human[rows]
        velocity = planned.state[rows, 2:4] / T.HANDLE_SCALE
        f = gains[:, :1] * (ref - hand) - gains[:, 1:2] * velocity
        norm = np.linalg.norm(f, axis=1, keepdims=True)
        f = np.where(norm > gains[:, 2:3], f * gains[:, 2:3] / norm, f)
        np.testing.assert_allclose(planned.robot[rows], f, atol=1e-4)
        assert np.ptp(gains, axis=0).max() == 0  # one plan's gains hold for the whole segment


def test_a_plan_is_fixed_in_advance(planned):
    """A planner's plan holds the reference it had at the segment's start; a perturbed one ramps
    from it to a constant offset. Either way the steps after the ramp repeat one reference, whatever
    the puck does meanwhile."""
    for rows in _segments(planned):
        ref = planned.reference[rows]
        steps = np.linalg.norm(np.diff(ref, axis=0), axis=1)
        moving = np.flatnonzero(steps > 1e-7)
        if len(moving):  # a perturbed plan: a straight ramp, then held
            assert moving[-1] < PLANS.horizon - 1 or steps[-1] < 1e-7
            assert np.allclose(steps[moving], steps[moving][0], rtol=1e-3, atol=1e-7)
        else:
            assert np.ptp(ref, axis=0).max() < 1e-7


def test_the_trials_up_to_the_first_segment_are_those_without_plans(planned, population):
    plain = population(n_users=2, seed=5, trials=(3, 3))
    assert np.array_equal(plain.user, planned.user) and np.array_equal(plain.episode, planned.episode)
    for u, e in {(0, 0), (1, 2)}:
        rows = np.flatnonzero((planned.user == u) & (planned.episode == e))
        first = rows[np.argmax(planned.plan_step[rows] == 0)]
        np.testing.assert_array_equal(plain.human[rows[0] : first + 1], planned.human[rows[0] : first + 1])


def test_twins_share_every_draw_until_their_plans_differ(population):
    pop = population(n_users=2, seed=3, trials=(3, 3), plans=Plans(horizon=30, pairs=True))
    for u in range(2):
        for pair in range(3):
            a = np.flatnonzero((pop.user == u) & (pop.episode == 2 * pair))
            b = np.flatnonzero((pop.user == u) & (pop.episode == 2 * pair + 1))
            assert len(a) == len(b)
            start = int(np.argmax(pop.plan_step[a] == 0))
            assert start > 0 and pop.plan_step[a][-1] == 29 and len(a) == start + 30
            np.testing.assert_array_equal(pop.state[a][: start + 1], pop.state[b][: start + 1])
            np.testing.assert_array_equal(pop.human[a][: start + 1], pop.human[b][: start + 1])
            assert not np.array_equal(pop.reference[a][start:], pop.reference[b][start:])
            assert np.abs(pop.next_human[a][-1] - pop.next_human[b][-1]).max() > 0

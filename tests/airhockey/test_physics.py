import numpy as np

from airhockey import simulate_population
from airhockey import table as T
from airhockey.physics import collide_mallet, collide_rim, crossing_y


def test_puck_stays_on_table_in_a_whole_population(population):
    pop = population(n_users=3, seed=5, trials=(3, 3))
    puck = pop.state[:, 8:10]
    assert np.all(np.abs(puck[:, 0]) <= T.LENGTH / 2 + 1e-6)
    assert np.all(np.abs(puck[:, 1]) <= T.WIDTH / 2 - T.PUCK_RADIUS + 1e-6)
    # Mallets stay in their own halves.
    assert np.all(pop.state[:, 0] <= -T.MALLET_RADIUS + 1e-6)
    assert np.all(pop.state[:, 4] >= T.MALLET_RADIUS - 1e-6)


def test_a_gliding_puck_loses_speed_at_its_trials_damping_rate(population):
    """Between contacts the puck keeps its direction and its speed falls by exp(−rate·dt) a step,
    with the rate of T.PUCK_DAMPING."""
    pop = population(n_users=2, seed=4, trials=(3, 3))
    same = (pop.user[1:] == pop.user[:-1]) & (pop.episode[1:] == pop.episode[:-1])
    v0, v1 = pop.state[:-1, 10:12][same], pop.state[1:, 10:12][same]
    speed0, speed1 = np.linalg.norm(v0, axis=1), np.linalg.norm(v1, axis=1)
    cross = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
    glide = (speed0 > 0.05) & (np.abs(cross) < 1e-9 * speed0 * speed1) & (np.sum(v0 * v1, axis=1) > 0)
    assert glide.sum() > 100
    ratio = speed1[glide] / speed0[glide]
    low, high = np.exp(-T.PUCK_DAMPING[1] * T.DT), np.exp(-T.PUCK_DAMPING[0] * T.DT)
    assert np.all((ratio >= low - 1e-6) & (ratio <= high + 1e-6)), (ratio.min(), ratio.max(), low, high)


def test_rim_collisions_never_add_energy():
    rng = np.random.default_rng(1)
    pos = rng.uniform([-1.2, -0.7], [1.2, 0.7], size=(2000, 2))
    vel = rng.normal(scale=3, size=(2000, 2))
    new_pos, new_vel, goal = collide_rim(pos, vel)
    assert np.all(np.linalg.norm(new_vel, axis=1) <= np.linalg.norm(vel, axis=1) + 1e-12)
    on_table = goal == 0
    assert np.all(np.abs(new_pos[on_table, 1]) <= T.WIDTH / 2 - T.PUCK_RADIUS + 1e-12)
    # Goals only through the mouth.
    assert np.all(np.abs(pos[goal != 0, 1]) < T.GOAL_WIDTH / 2)


def test_mallet_collisions_never_add_energy_in_the_mallets_frame():
    rng = np.random.default_rng(2)
    m_pos = rng.uniform(-0.5, 0.5, size=(2000, 2))
    offset = rng.normal(size=(2000, 2))
    offset *= (0.07 / np.linalg.norm(offset, axis=1))[:, None]
    pos = m_pos + offset  # overlapping: closer than the two radii
    vel, m_vel = rng.normal(scale=3, size=(2000, 2)), rng.normal(scale=2, size=(2000, 2))
    new_pos, new_vel, hit = collide_mallet(pos, vel, m_pos, m_vel)
    assert hit.any()
    rel_before = np.linalg.norm(vel - m_vel, axis=1)
    rel_after = np.linalg.norm(new_vel - m_vel, axis=1)
    assert np.all(rel_after <= rel_before + 1e-12)
    # After the hit the puck separates from the mallet and no longer overlaps it.
    assert np.all(np.sum((new_vel - m_vel)[hit] * (new_pos - m_pos)[hit], axis=1) >= -1e-12)
    assert np.allclose(np.linalg.norm(new_pos - m_pos, axis=1), T.PUCK_RADIUS + T.MALLET_RADIUS)


def test_crossing_prediction_folds_at_the_rims():
    lim = T.WIDTH / 2 - T.PUCK_RADIUS
    pos = np.array([[0.0, 0.0], [0.0, 0.0]])
    vel = np.array([[-1.0, 0.0], [-1.0, 2 * lim]])  # straight; one full rim-to-rim width per second
    y = crossing_y(pos, vel, -1.0)
    assert np.isclose(y[0], 0.0)
    assert np.isclose(y[1], 0.0, atol=1e-9)  # up to the top rim and back down to the centre line


def test_simulation_is_deterministic_for_a_seed_and_differs_across_seeds(population):
    # Against the kept population: made in this process on a first run, in an earlier one after.
    a = simulate_population(n_users=2, seed=7, trials=(1, 1))
    b = population(n_users=2, seed=7, trials=(1, 1))
    c = population(n_users=2, seed=8, trials=(1, 1))
    assert np.array_equal(a.state, b.state) and np.array_equal(a.next_human, b.next_human)
    n = min(len(a.state), len(c.state))
    assert not np.allclose(a.state[:n], c.state[:n])


def test_next_human_is_the_following_handle_position_within_a_trial(population):
    pop = population(n_users=2, seed=3, trials=(1, 1))
    same = (pop.user[1:] == pop.user[:-1]) & (pop.episode[1:] == pop.episode[:-1])
    assert np.array_equal(pop.next_human[:-1][same], pop.human[1:][same])
    # Episode lengths near the paper's ~905 timesteps.
    _, counts = np.unique(pop.user * 1000 + pop.episode, return_counts=True)
    assert np.all((counts > 700) & (counts < 1100))

import hashlib

import numpy as np
import pytest

from airhockey import Sensors
from airhockey import table as T
from airhockey.sensors import measure
from research.simulated import hidden_intent, simulate_dataset

FIELDS = ("state", "robot", "human", "next_human", "user", "episode", "noise_floor_mse", "intent_offset")
# simulate_population(3, seed=5, trials=(2, 3)) before the sensor model existed (commit 896d118~1),
# on each kind of machine this project has run on: numpy's vectorized math functions round differently
# from one CPU's instruction set to another's, so the last bits depend on the CPU, not only the code.
BEFORE_SENSORS = {
    "e65f8f800077ec30ee4d7e38668f2a8921f1793932eb79523db57dd3a1fa9e48",  # the machine of the sensor model's commit
    "5cf3510d9a374f93b356dc65bdb5644fa80f663918666dc1f2512a980922775b",  # AMD EPYC, AVX2 (no AVX-512)
}


def digest(pop) -> str:
    h = hashlib.sha256()
    for k in FIELDS:
        h.update(np.ascontiguousarray(getattr(pop, k)).tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def exact_and_measured(population):
    kw = {"n_users": 3, "seed": 5, "trials": (2, 3)}
    return population(**kw), population(**kw, sensors=Sensors())


def test_without_sensors_the_population_is_bit_for_bit_the_old_one(exact_and_measured):
    assert digest(exact_and_measured[0]) in BEFORE_SENSORS


def test_sensors_change_only_what_the_handle_reports(exact_and_measured):
    exact, measured = exact_and_measured
    for k in ("robot", "user", "episode", "intent_offset"):
        assert np.array_equal(getattr(exact, k), getattr(measured, k)), k
    assert np.array_equal(exact.state[:, 4:], measured.state[:, 4:])  # opponent and puck are virtual
    err = measured.human - exact.human
    assert 0 < np.abs(err).max() < 10 * Sensors().resolution
    # The paddle is the measured handle mapped onto the table, its velocity the device's estimate.
    assert np.allclose(measured.state[:, :2], T.HANDLE_ORIGIN + T.HANDLE_SCALE * measured.human, atol=1e-6)
    v_err = measured.state[:, 2:4] - exact.state[:, 2:4]
    assert np.std(v_err) < 0.2 * np.std(exact.state[:, 2:4])
    # The target is the next recorded sample: consecutive rows of an episode agree.
    same = (measured.episode[1:] == measured.episode[:-1]) & (measured.user[1:] == measured.user[:-1])
    assert np.array_equal(measured.next_human[:-1][same], measured.human[1:][same])
    extra = measured.noise_floor_mse - exact.noise_floor_mse
    assert np.allclose(extra, Sensors().target_variance(), rtol=1e-3)


def line(n=20000, v=(0.21371, -0.10937)):
    """One long episode of a handle moving at constant velocity v (m/s), rows DT apart."""
    t = np.arange(n)[:, None] * T.DT
    human = np.asarray(v) * t
    return human, human + np.asarray(v) * T.DT, np.zeros(n, int), np.zeros(n, int)


def test_quantization_has_the_statistics_of_rounding():
    q = 1e-4
    human, nxt, u, e = line()
    s = Sensors(resolution=q, noise=0, servo_period=0, jitter=0)
    h, _, _ = measure(human, nxt, u, e, s, np.random.default_rng(0))
    assert np.allclose(h / q, np.round(h / q))
    err = h - human
    assert np.abs(err).max() <= q / 2 + 1e-12
    assert abs(err.mean()) < 0.02 * q
    assert err.var() == pytest.approx(q**2 / 12, rel=0.05)


def test_position_noise_has_the_stated_sd():
    human, nxt, u, e = line()
    s = Sensors(resolution=0, noise=2e-4, servo_period=0, jitter=0)
    h, _, _ = measure(human, nxt, u, e, s, np.random.default_rng(1))
    assert (h - human).std() == pytest.approx(2e-4, rel=0.03)


def test_sample_times_are_a_servo_tick_old_with_jitter():
    # On a straight line at constant speed a sample's position error is −v × its age.
    v = np.array([0.21371, -0.10937])
    human, nxt, u, e = line(v=tuple(v))
    s = Sensors(resolution=0, noise=0, servo_period=1e-3, jitter=2e-4)
    h, _, velocity = measure(human, nxt, u, e, s, np.random.default_rng(2))
    age = ((human - h) / v)[10:, 0]
    assert age.mean() == pytest.approx(s.servo_period / 2, rel=0.03)
    assert age.std() == pytest.approx(np.sqrt(s.servo_period**2 / 12 + s.jitter**2), rel=0.03)
    # The driver's velocity: the difference over the window and the true time between samples.
    assert np.allclose(velocity[10:], v, rtol=1e-9)


def test_latency_shifts_the_reported_handle_by_one_row():
    human, nxt, u, e = line(2000)
    e = np.repeat([0, 1], 1000)
    s0, s1 = Sensors(), Sensors(latency=1)
    h0, n0, v0 = measure(human, nxt, u, e, s0, np.random.default_rng(3))
    h1, n1, v1 = measure(human, nxt, u, e, s1, np.random.default_rng(3))
    for a, b in ((0, 1000), (1000, 2000)):  # each episode on its own; its first row repeats
        assert np.array_equal(h1[a + 1 : b], h0[a : b - 1]) and np.array_equal(h1[a], h0[a])
        assert np.array_equal(n1[a:b], h0[a:b])
        assert np.array_equal(v1[a + 1 : b], v0[a : b - 1])


def test_bad_sensor_settings_are_refused():
    for bad in ({"resolution": -1.0}, {"noise": float("nan")}, {"velocity_window": 0.0}, {"latency": 2}):
        with pytest.raises(ValueError, match="sensors:"):
            Sensors(**bad)


@pytest.mark.full  # seconds of simulation: not in make test-fast
def test_a_dataset_with_sensors_records_them_and_its_hidden_intent_is_found_again():
    d = simulate_dataset(n_users=2, seed=4, trials=(2, 2), sensors=Sensors(latency=1))
    assert d.meta["sensors"]["latency"] == 1
    intent = hidden_intent(d)
    assert intent.shape == d.human.shape

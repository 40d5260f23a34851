"""research/drift.py: every test replayed on the same batches, and supports a window model can read."""

import numpy as np

from airhockey import simulate_population
from models.quality import QualitySettings
from research.drift import _support, replay


def _batches(ratio_at, mse_at, seconds: int):
    """Batches of 10 rows every 0.1 s: (time, adapted sum, population sum, rows)."""
    out = []
    for i in range(seconds * 10):
        t = round((i + 1) * 0.1, 2)
        jitter = np.exp(0.05 * np.sin(7 * i))  # a little slice-to-slice motion for the learned SD
        adapted = 10 * mse_at(t) * jitter
        out.append((t, adapted, adapted / ratio_at(t), 10))
    return out


def test_each_test_reads_the_same_batches_and_only_the_ratio_test_sees_a_person_change():
    s = QualitySettings()
    person = _batches(lambda t: 0.6 if t < 30 else 1.2, lambda t: 1.0, 60)  # the embedding loses its edge
    harder = _batches(lambda t: 0.6, lambda t: 1.0 if t < 30 else 4.0, 60)  # the task gets harder for all
    flags = replay(person, s, support_mse=1.0)
    assert [t for t, _ in flags["helps"]] and 30 < flags["helps"][0][0] < 33
    assert flags["old"] == []  # the MSE did not move: the old rule sees nothing
    flags = replay(harder, s, support_mse=1.0)
    assert flags["helps"] == [] and flags["rose"] and flags["old"]


def test_a_support_is_stretches_of_whole_trials_in_time_order():
    pop = simulate_population(2, 3, (4, 4))
    idx = _support(pop, 1, range(3), 300, np.random.default_rng(0))
    assert len(idx) == 300 and (pop.user[idx] == 1).all()
    for k in range(3):
        part = idx[pop.episode[idx] == k]
        assert len(part) == 100 and (np.diff(part) == 1).all()  # consecutive rows of one trial

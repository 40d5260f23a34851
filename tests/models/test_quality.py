"""The live-quality arithmetic (models/quality.py) with the time passed in."""

import numpy as np
import pytest

from models.quality import EpisodeScorer, QualitySettings, RowBuffer, Span, UserQuality


def test_the_window_forgets_rows_older_than_its_span():
    w = Span(10.0)
    w.add(0.5, 1.0, 2.0, 1)
    w.add(5.0, 3.0, 4.0, 1)
    assert list(w.totals(5.0)) == [4.0, 6.0, 2.0]
    assert list(w.totals(10.6)) == [3.0, 4.0, 1.0]  # the first slice is out
    assert list(w.totals(16.0)) == [0.0, 0.0, 0.0]


def _noisy(rng, ratio: float, rows: int = 20):
    """A batch whose adapted errors are `ratio` × the population model's, with noise."""
    population = rng.lognormal(0.0, 0.3, rows)
    return population * ratio * rng.lognormal(0.0, 0.1, rows), population


def test_the_ratio_test_learns_the_persons_level_then_signals_a_rise_and_its_onset():
    s = QualitySettings(slice_s=0.5, learn_s=5.0, cusum_k=0.5, cusum_h=5.0, min_rows=10)
    p, rng = UserQuality(1, support_mse=123.0, settings=s, now=0.0), np.random.default_rng(0)
    events = []
    for t in np.arange(0.1, 30.0, 0.1):  # 0.6 × the population model's error; from t = 20 on, 1.2 ×
        events.append((round(t, 1), p.add(t, *_noisy(rng, 0.6 if t < 20 else 1.2))))
    assert p.helps.mean == pytest.approx(np.log(0.6), abs=0.05)  # learned live, not from the support MSE
    entered = [t for t, e in events if e == "entered"]
    assert entered == [entered[0]] and 20 < entered[0] <= 22 and p.state(30.0) == "drift"
    assert 19.4 <= p.onset <= 20.6
    left = [t for t in np.arange(30.0, 60.0, 0.1) if p.add(t, *_noisy(rng, 0.6)) == "left"]
    assert left and p.state(60.0) == "ok"


def test_a_task_that_gets_harder_for_everyone_raises_the_error_not_the_ratio():
    s = QualitySettings(slice_s=0.5, learn_s=5.0, cusum_k=0.5, cusum_h=5.0, min_rows=10)
    p, rng = UserQuality(1, 1.0, s, 0.0), np.random.default_rng(1)
    for t in np.arange(0.1, 40.0, 0.1):
        a, pop = _noisy(rng, 0.6)
        scale = 1.0 if t < 20 else 4.0  # both predictions 4× worse: the puck got faster
        assert p.add(t, a * scale, pop * scale) is None
    assert p.rose.alarm and not p.helps.alarm and p.state(40.0) == "ok"


def test_each_row_is_paired_with_the_next_one_of_its_episode():
    s = EpisodeScorer(human_slice=slice(2, 4), batch_rows=2)
    raw = np.arange(20, dtype=np.float32).reshape(5, 4)
    ready = [s.add(raw[i], np.zeros(3), raw[i, 2:] + 100) for i in range(3)]
    assert ready == [False, False, True]
    got_raw, _, pred, following = s.take()
    assert np.array_equal(got_raw, raw[:2]) and np.array_equal(following, raw[1:3, 2:])
    assert np.array_equal(pred, raw[:2, 2:] + 100)
    s.restart()  # a new embedding: the held row is dropped, not paired with the next
    s.add(raw[3], np.zeros(3), raw[3, 2:])
    assert s.take() is None


def test_the_row_buffer_keeps_the_newest_rows_and_those_since_a_time():
    b = RowBuffer(rows=5)
    for t in range(4):
        b.extend(float(t), np.full((2, 3), t, np.float32), np.full((2, 2), t, np.float32), episode=t)
    x, y, e = b.arrays()
    assert len(b) == 5 and list(x[:, 0]) == [1, 2, 2, 3, 3] and list(e) == [1, 2, 2, 3, 3]
    x, _, e = b.arrays(since=2.5)
    assert list(e) == [3, 3]


def test_the_row_buffer_is_one_ring_that_keeps_each_rows_source():
    b = RowBuffer(rows=4)
    b.extend(0.0, np.arange(12, dtype=np.float32).reshape(6, 2), np.zeros((6, 1), np.float32), episode=1, source=7)
    b.extend(1.0, np.full((1, 2), 99, np.float32), np.ones((1, 1), np.float32), episode=2, source=3)
    x, y, e, src = b.rows()
    assert len(b) == 4 and x[:, 0].tolist() == [6, 8, 10, 99] and e.tolist() == [1, 1, 1, 2]
    assert src.tolist() == [7, 7, 7, 3] and y[:, 0].tolist() == [0, 0, 0, 1]
    ring = b.x
    b.extend(2.0, np.zeros((3, 2), np.float32), np.zeros((3, 1), np.float32), episode=3, source=3)
    assert b.x is ring  # written in place, never reallocated

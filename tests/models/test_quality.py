"""The live-quality arithmetic (models/quality.py) with the time passed in."""

import numpy as np

from models.quality import EpisodeScorer, PersonQuality, QualitySettings, RowBuffer, Window


def test_the_window_forgets_rows_older_than_its_span():
    w = Window(10.0)
    w.add(0.5, 1.0, 2.0, 1)
    w.add(5.0, 3.0, 4.0, 1)
    assert list(w.totals(5.0)) == [4.0, 6.0, 2.0]
    assert list(w.totals(10.6)) == [3.0, 4.0, 1.0]  # the first slice is out
    assert list(w.totals(16.0)) == [0.0, 0.0, 0.0]


def test_drift_is_entered_after_the_hold_and_left_after_it_again():
    s = QualitySettings(window_s=1.0, min_rows=10, drift_factor=2.0, drift_hold_s=0.5)
    p = PersonQuality(version=1, support_mse=1.0, settings=s, now=0.0)
    low, high = np.full(20, 1.5), np.full(20, 9.0)
    assert p.add(0.0, low, low) is None and p.state(0.0) == "ok"
    events = []
    for t in np.arange(1.0, 4.0, 0.1):  # above the factor from t = 1
        events.append((round(t, 1), p.add(t, high, low)))
    entered = [t for t, e in events if e == "entered"]
    assert entered and 1.5 <= entered[0] <= 1.7 and p.onset == 1.0 and p.state(4.0) == "drift"
    left = [t for t in np.arange(5.0, 8.0, 0.1) if p.add(t, low, low) == "left"]
    assert left and 5.5 <= left[0] <= 5.7 and p.state(8.0) == "ok"


def test_a_short_excursion_does_not_enter_drift():
    s = QualitySettings(window_s=0.2, min_rows=5, drift_factor=2.0, drift_hold_s=1.0)
    p = PersonQuality(1, 1.0, s, 0.0)
    for t in np.arange(0.0, 0.6, 0.05):
        assert p.add(t, np.full(10, 9.0), np.full(10, 9.0)) is None
    for t in np.arange(0.6, 3.0, 0.05):
        assert p.add(t, np.full(10, 1.0), np.full(10, 1.0)) is None
    assert p.state(3.0) == "ok"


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

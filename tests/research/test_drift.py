import numpy as np
import pytest

from research.drift import DT, live_rise, window_spread


def _scores(mse_per_second, seconds: int):
    """Batches of 10 rows every 0.1 s whose MSE is mse_per_second(second)."""
    return [(round((i + 1) * 10 * DT, 6), 10 * mse_per_second(i // 10), 10) for i in range(seconds * 10)]


def test_the_spread_is_the_sd_of_log_mse_between_whole_windows():
    scores = _scores(lambda s: 1.0 if (s // 5) % 2 == 0 else np.e**2, 40)  # 5 s at 1, 5 s at e², ...
    assert window_spread(scores, 5.0) == pytest.approx(1.0)  # logs 0, 2, 0, 2, ...
    assert window_spread(scores, 10.0) == pytest.approx(0.0)  # each 10 s holds both halves
    assert window_spread(scores[:-20], 10.0) == pytest.approx(0.0)  # the cut last window is left out


def test_the_rise_compares_the_rows_after_the_change_with_those_before():
    scores = _scores(lambda s: 2.0 if s < 20 else 5.0, 30)
    assert live_rise(scores, change=20.0) == pytest.approx(2.5)

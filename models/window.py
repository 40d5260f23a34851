"""The window: the network input of step t is the last H rows of each input block, oldest
first and the current row last, from t's own episode. Before an episode's first row the window
repeats that row, so it never reaches into another episode, and it never reaches past t.
H = 1 is the paper's one-step input."""

import numpy as np
import torch


def segment_starts(*ids: np.ndarray) -> np.ndarray:
    """For rows in time order, the index of the first row of each row's run of equal ids (e.g.
    user and episode): where its episode began."""
    n = len(ids[0])
    new = np.zeros(n, dtype=bool)
    if n:
        new[0] = True
    for a in ids:
        a = np.asarray(a)
        new[1:] |= a[1:] != a[:-1]
    return np.maximum.accumulate(np.where(new, np.arange(n), 0))


def window_index(starts: np.ndarray, window: int) -> np.ndarray:
    """(N, H) row indices of each row's window: t − H + 1 … t, clipped at its episode's start."""
    t = np.arange(len(starts))[:, None]
    lags = np.arange(window - 1, -1, -1)[None, :]
    return np.maximum(t - lags, np.asarray(starts)[:, None])


def windowed(x, index):
    """Rows x (N, d) gathered by window indices (..., H) → (..., H·d), a tensor or an array."""
    w = x[torch.as_tensor(index)] if isinstance(x, torch.Tensor) else x[index]
    return w.reshape(*index.shape[:-1], -1)


def window_rows(arrays, starts: np.ndarray | None, window: int, last: int | None = None):
    """The windows of each array of consecutive rows (one episode when `starts` is None); with
    `last`, those of the last `last` rows only."""
    if window == 1:
        return tuple(a[-last:] if last else a for a in arrays)
    n = len(arrays[0])
    idx = window_index(np.zeros(n, dtype=np.int64) if starts is None else starts, window)
    idx = idx[-last:] if last else idx
    return tuple(windowed(a, idx) for a in arrays)


def join_windows(rows: np.ndarray, dims: dict[str, int], window: int, last: int | None = None) -> np.ndarray:
    """Joined rows [state, robot, human] (N, Σd) of one episode, in time order → each row's window
    joined block by block, [state window, robot window, human window] (N, H·Σd): what the folded
    predictor reads. With `last`, only the windows of the last `last` rows."""
    if window == 1:
        return rows[-last:] if last else rows
    cuts = np.cumsum([dims["state"], dims["robot"]])
    return np.concatenate(window_rows(np.split(rows, cuts, axis=-1), None, window, last), -1)


def alone(x: torch.Tensor, window: int, rows: torch.Tensor) -> torch.Tensor:
    """Windowed rows x (..., H·d) with the window of each row where `rows` (...) is True replaced by
    its current row repeated: the window the service builds for a client that sends no window."""
    w = x.unflatten(-1, (window, -1))
    w = torch.where(rows[..., None, None], w[..., -1:, :].expand_as(w), w)
    return w.flatten(-2)

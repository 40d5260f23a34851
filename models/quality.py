"""Live prediction quality: each answered prediction scored against the position that the next row
of the same episode reports, in the paper's metric (normalized position MSE, models/metrics.py),
beside the population prediction (φ = 0) on the same rows; a rolling window per person, a drift
state, and a bounded buffer of the most recent rows. Pure numpy, with the time passed in, so the
service and the experiments run the same code.

An episode's rows are consecutive steps: the row of step t+1 holds `human` at t+1, which is what
the prediction of step t was about. Rows of different episodes are never paired.
"""

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class QualitySettings:
    window_s: float = 10.0  # the rolling window of live MSE
    min_rows: int = 200  # fewer scored rows in the window: no verdict yet
    drift_factor: float = 1.5  # in drift: the window's median MSE above this × the support MSE ...
    drift_hold_s: float = 3.0  # ... for this long (and out of it: at or below, as long)
    buffer_rows: int = 2000  # the most recent rows kept per person, for re-adapting from them
    batch_rows: int = 256  # at most this many rows wait; the stream's watcher scores them every 0.1 s
    retention_s: float = 600.0  # a person's book and rows are dropped once their streams were idle this long
    process_rows: int = 1_000_000  # rows all buffers of a process hold at most (the idlest person's go first)
    implausible_factor: float = 100.0  # a row whose φ = 0 error is above this × the support MSE is never kept


class Window:
    """Sums of squared errors in `buckets` slices of the last `seconds` (so the window spans 90 to
    100 % of it): adding and reading cost the same however many rows arrive."""

    def __init__(self, seconds: float, buckets: int = 10):
        self.n, self.width = buckets, seconds / buckets
        self.start = np.full(self.n, -np.inf)  # each bucket's slice number
        self.sums = np.zeros((self.n, 3))  # adapted squared error, population squared error, rows

    def add(self, now: float, adapted: float, population: float, rows: int) -> None:
        k = np.floor(now / self.width)
        i = int(k) % self.n
        if self.start[i] != k:
            self.start[i], self.sums[i] = k, 0.0
        self.sums[i] += (adapted, population, rows)

    def totals(self, now: float) -> np.ndarray:
        live = self.start > np.floor(now / self.width) - self.n
        return self.sums[live].sum(0)

    def median(self, now: float) -> float:
        """The median of the slices' MSEs: one slice with a burst of large errors (the puck hit)
        moves it little, which makes it a steadier test of drift than the mean."""
        live = (self.start > np.floor(now / self.width) - self.n) & (self.sums[:, 2] > 0)
        return float(np.median(self.sums[live, 0] / self.sums[live, 2])) if live.any() else 0.0


class PersonQuality:
    """One person's live scores under one embedding version, and their drift state."""

    def __init__(self, version: int, support_mse: float, settings: QualitySettings, now: float):
        self.version, self.support_mse, self.s = version, support_mse, settings
        self.window = Window(settings.window_s)
        self.scored = 0  # rows scored under this version
        self.since: float | None = None  # when the first of them was scored
        self.in_drift = False
        self.drift_since: float | None = None  # when the current state began
        self.onset: float | None = None  # in drift: when the live MSE crossed the threshold
        self._crossed: float | None = None  # when the ratio last crossed the threshold
        self.created = self.last = now  # made, and last scored

    def add(self, now: float, adapted_sq: np.ndarray, population_sq: np.ndarray) -> str | None:
        """Scores of rows (squared normalized errors, mean over position dims); returns "entered"
        or "left" when the drift state changes."""
        if not len(adapted_sq):
            return None
        self.window.add(now, float(adapted_sq.sum()), float(population_sq.sum()), len(adapted_sq))
        self.scored += len(adapted_sq)
        self.last = now
        self.since = now if self.since is None else self.since
        return self._update(now)

    def live(self, now: float) -> tuple[float | None, float | None, int]:
        """(live MSE, live φ = 0 MSE, rows) over the window."""
        adapted, population, rows = self.window.totals(now)
        if not rows:
            return None, None, 0
        return adapted / rows, population / rows, int(rows)

    def state(self, now: float) -> str:
        if self.in_drift:
            return "drift"
        return "ok" if self.live(now)[2] >= self.s.min_rows else "warming_up"

    def _update(self, now: float) -> str | None:
        if self.live(now)[2] < self.s.min_rows:
            return None
        above = self.window.median(now) > self.s.drift_factor * self.support_mse
        if above == self.in_drift:  # agrees with the state: no crossing pending
            self._crossed = None
            return None
        if self._crossed is None:
            self._crossed = now
        if now - self._crossed < self.s.drift_hold_s:
            return None
        self.in_drift, self.drift_since = above, now
        self.onset, self._crossed = (self._crossed if above else None), None
        return "entered" if above else "left"


class RowBuffer:
    """The most recent scored rows of one person, at most `rows`, in one ring allocated with the
    first rows: inputs, the position that followed, when, the episode (connection) and the source
    (the number of the key that sent them) of each; oldest first when read."""

    def __init__(self, rows: int):
        self.max_rows, self.n, self.end = rows, 0, 0  # rows held; where the next one goes
        self.x = self.y = None
        self.t = np.zeros(rows)
        self.episode = np.zeros(rows, np.int64)
        self.source = np.zeros(rows, np.int32)

    def extend(self, now: float, raw: np.ndarray, following: np.ndarray, episode: int, source: int = 0) -> None:
        if self.x is None:
            self.x = np.zeros((self.max_rows, raw.shape[1]), np.float32)
            self.y = np.zeros((self.max_rows, following.shape[1]), np.float32)
        raw, following = raw[-self.max_rows :], following[-self.max_rows :]
        at = (self.end + np.arange(len(raw))) % self.max_rows
        self.x[at], self.y[at], self.t[at], self.episode[at], self.source[at] = raw, following, now, episode, source
        self.end = (self.end + len(raw)) % self.max_rows
        self.n = min(self.max_rows, self.n + len(raw))

    def _order(self) -> np.ndarray:
        return (self.end - self.n + np.arange(self.n)) % self.max_rows

    def arrays(self, since: float = -np.inf) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(inputs (N, ds + dr + dh), next positions (N, dh), episode ids (N,)) of the rows
        scored at or after `since`."""
        x, y, e, _ = self.rows(since)
        return x, y, e

    def rows(self, since: float = -np.inf) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`arrays` and each row's source."""
        if self.x is None:
            return np.zeros((0, 0), np.float32), np.zeros((0, 0), np.float32), np.zeros(0, np.int64), np.zeros(0)
        at = self._order()
        at = at[self.t[at] >= since]
        return self.x[at], self.y[at], self.episode[at], self.source[at]

    @property
    def nbytes(self) -> int:
        held = 0 if self.x is None else self.x.nbytes + self.y.nbytes
        return held + self.t.nbytes + self.episode.nbytes + self.source.nbytes

    def __len__(self) -> int:
        return self.n


class EpisodeScorer:
    """One episode's (a stream connection's) pending rows: each answered prediction waits for the
    next row, then the pairs are scored in batches.

    `add(raw, a, prediction)`: `raw` is the row as sent (state, robot, human), `a` what the
    population prediction needs of it (models/folded.py `predict_keeping`'s W_h h), `prediction`
    the answer. The human position sits at `human_slice` of `raw`. The arrays are kept as they
    come (a list append per message) and stacked once a batch."""

    def __init__(self, human_slice: slice, batch_rows: int):
        self.h, self.batch_rows = human_slice, batch_rows
        self.rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def restart(self) -> None:
        """Drop what is held (the person's embedding changed: its predictions are not this one's)."""
        self.rows = []

    def add(self, raw: np.ndarray, a: np.ndarray, prediction: np.ndarray) -> bool:
        """Hold a row; True when a batch is ready (`take`)."""
        self.rows.append((raw, a, prediction))
        return len(self.rows) > self.batch_rows

    def take(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """(raw rows, their W_h h, predictions, the positions that followed) of every row whose
        follower has arrived; the last row stays, waiting for its own."""
        if len(self.rows) < 2:
            return None
        rows, self.rows = self.rows, self.rows[-1:]
        raw = np.stack([r[0] for r in rows])
        a = np.stack([r[1] for r in rows[:-1]])
        pred = np.stack([r[2] for r in rows[:-1]])
        return raw[:-1], a, pred, raw[1:, self.h]


def squared_errors(pred: np.ndarray, truth: np.ndarray, human_std: np.ndarray) -> np.ndarray:
    """Per row, the paper's normalized squared error (mean over the position's dims)."""
    return (((np.asarray(pred, np.float64) - truth) / human_std) ** 2).mean(-1)


class Scoring:
    """What scoring needs of the model: its folded predictor, the population bias (φ = 0) and the
    position's standard deviation (the metric's normalization)."""

    def __init__(self, folded, zero_bias: np.ndarray, human_std: np.ndarray, human_slice: slice):
        self.folded, self.zero_bias, self.human_std, self.human = folded, zero_bias, human_std, human_slice

    @classmethod
    def of(cls, model, folded) -> "Scoring":
        """For a models.api.Model and its folded predictor; rows are [state, robot, human]."""
        start = model.dims["state"] + model.dims["robot"]
        human = slice(start, start + model.dims["human"])
        return cls(folded, folded.bias_for(model.zero_embedding()), model.norm.std["human"], human)

    def scorer(self, batch_rows: int) -> EpisodeScorer:
        return EpisodeScorer(self.human, batch_rows)

    def score(self, scorer: EpisodeScorer):
        """(raw rows, following positions, adapted squared errors, population squared errors) of
        the rows whose follower has arrived, or None."""
        batch = scorer.take()
        if batch is None:
            return None
        raw, a, pred, following = batch
        population = self.folded.head(a, self.zero_bias, raw[:, self.human])
        return (
            raw,
            following,
            squared_errors(pred, following, self.human_std),
            squared_errors(population, following, self.human_std),
        )

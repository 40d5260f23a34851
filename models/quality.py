"""Live prediction quality: each answered prediction scored against the position that the next row
of the same episode reports, in the paper's metric (normalized position MSE, models/metrics.py),
beside the population prediction (φ = 0) on the same rows; a rolling span per person, two
sequential change tests, and a bounded buffer of the most recent rows. Pure numpy, with the time passed in, so the
service and the experiments run the same code.

An episode's rows are consecutive steps: the row of step t+1 holds `human` at t+1, which is what
the prediction of step t was about. Rows of different episodes are never paired.
"""

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class QualitySettings:
    span_s: float = 10.0  # the rolling span of live MSE
    min_rows: int = 200  # fewer scored rows in the span: no verdict yet
    # Chosen on a population of its own (docs/RESULTS.md §10), not on the one reported.
    slice_s: float = 0.5  # the change tests read the live rows in slices this long ...
    learn_s: float = 10.0  # ... and learn a person's in-control level from their first seconds
    cusum_k: float = 1.0  # the CUSUM's allowance, in the learned SD of a slice ...
    cusum_h: float = 10.0  # ... and the sum at which it signals
    buffer_rows: int = 2000  # the most recent rows kept per person, for re-adapting from them
    batch_rows: int = 256  # at most this many rows wait; the stream's watcher scores them every 0.1 s
    retention_s: float = 600.0  # a person's book and rows are dropped once their streams were idle this long
    process_rows: int = 500_000  # rows all buffers of a process hold at most (the idlest person's go first)
    implausible_factor: float = 100.0  # a row whose φ = 0 error is above this × the support MSE is never kept


class Span:
    """Sums of squared errors (or of any two numbers per row) in `buckets` slices of the last
    `seconds` (so the span covers 90 to 100 % of it): adding and reading cost the same however many
    rows arrive."""

    __slots__ = ("n", "width", "start", "sums")  # one per person held: no instance dict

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


class ChangeTest:
    """A one-sided CUSUM (Page, 1954) of a statistic of the live rows, read in slices of `slice_s`:
    the slices of the person's first `learn_s` of live time give its in-control mean and SD, each
    later slice adds (value − mean) / SD − k to a sum kept at or above 0, and the test signals when
    the sum reaches h (and is held there). Where the sum last left 0 estimates when the change began;
    the signal ends when the sum is back at 0. The statistic is a slice's sums (adapted squared error, population
    squared error, rows) → a number; see `log_mse` and `log_ratio`."""

    MIN_SD = 0.05  # a learned SD below this (a too-quiet start) is taken as this
    __slots__ = ("statistic", "s", "learning", "mean", "sd", "sum", "alarm", "left_zero", "_start", "_first", "_acc")

    def __init__(self, statistic, settings: QualitySettings):
        self.statistic, self.s = statistic, settings
        self.learning: list[float] = []
        self.mean: float | None = None  # learned from the first slices, with the SD
        self.sd = 1.0
        self.sum, self.alarm = 0.0, False
        self.left_zero: float | None = None  # the end of the last slice at which the sum was 0
        self._start: float | None = None  # the current slice's
        self._first = 0.0  # when the first slice started
        self._acc = [0.0, 0.0, 0]

    def add(self, now: float, adapted: float, population: float, rows: int) -> str | None:
        """A batch's sums; "entered" or "left" when the signal changes."""
        if self._start is None:
            self._start = self._first = now
        acc = self._acc
        acc[0] += adapted
        acc[1] += population
        acc[2] += rows
        if now - self._start < self.s.slice_s or acc[2] < 2:
            return None
        value, self._acc, self._start = self.statistic(*acc), [0.0, 0.0, 0], now
        if self.mean is None:
            self.learning.append(value)
            if now - self._first >= self.s.learn_s and len(self.learning) >= 3:
                self.mean = float(np.mean(self.learning))
                self.sd = max(float(np.std(self.learning, ddof=1)), self.MIN_SD)
                self.learning = []  # learned: the slices are not needed again
                self.left_zero = now
            return None
        # Held at most at h: evidence past the signal would only delay its end.
        self.sum = min(self.s.cusum_h, max(0.0, self.sum + (value - self.mean) / self.sd - self.s.cusum_k))
        if self.sum == 0.0:
            self.left_zero = now
        if not self.alarm and self.sum >= self.s.cusum_h:
            self.alarm = True
            return "entered"
        if self.alarm and self.sum == 0.0:
            self.alarm = False
            return "left"
        return None


def log_mse(adapted: float, population: float, rows: float) -> float:
    """The error rose: log of the slice's MSE (the task's own variance included)."""
    return float(np.log(adapted / rows + 1e-30))


def log_ratio(adapted: float, population: float, rows: float) -> float:
    """Re-adapting would help: log of the slice's MSE ÷ the population model's (φ = 0) on the same
    rows, a likelihood ratio against the population model. The task's variance (the puck near or
    far) is shared by both predictions and cancels; what is left is how much better than everyone
    the person's embedding still predicts them."""
    return float(np.log((adapted + 1e-30) / (population + 1e-30)))


class UserQuality:
    """One person's live scores under one embedding version, and their drift state: in drift while
    the change test of `log_ratio` signals (re-adapting would help); `rose` is the change test of
    `log_mse` (the error rose, whatever the cause)."""

    __slots__ = (
        *("version", "support_mse", "s", "span", "scored", "since"),
        *("helps", "rose", "drift_since", "last", "region", "region_level"),
    )

    def __init__(self, version: int, support_mse: float, settings: QualitySettings, now: float):
        self.version, self.support_mse, self.s = version, support_mse, settings
        self.span = Span(settings.span_s)
        self.scored = 0  # rows scored under this version
        self.since: float | None = None  # when the first of them was scored
        self.helps, self.rose = ChangeTest(log_ratio, settings), ChangeTest(log_mse, settings)
        self.drift_since: float | None = None  # when the current state began
        self.last = now  # last scored
        self.region: Span | None = None  # the stream's regions: covered, radii's sum, outcomes (made at the first)
        self.region_level: float | None = None

    @property
    def in_drift(self) -> bool:
        return self.helps.alarm

    @property
    def onset(self) -> float | None:
        """In drift: when the change most likely began (where the test's sum last left 0)."""
        return self.helps.left_zero if self.in_drift else None

    def add(self, now: float, adapted_sq: np.ndarray, population_sq: np.ndarray) -> str | None:
        """Scores of rows (squared normalized errors, mean over position dims); returns "entered"
        or "left" when the drift state changes."""
        if not len(adapted_sq):
            return None
        sums = (float(adapted_sq.sum()), float(population_sq.sum()), len(adapted_sq))
        self.span.add(now, *sums)
        self.scored += len(adapted_sq)
        self.last = now
        self.since = now if self.since is None else self.since
        self.rose.add(now, *sums)
        event = self.helps.add(now, *sums)
        if event is not None:
            self.drift_since = now
        return event

    def add_region(self, now: float, level: float, covered: int, radius_sum: float, rows: int) -> None:
        """A stream's regions since its last report (models/online.py `region_tally`)."""
        if self.region is None:
            self.region = Span(self.s.span_s)
        self.region_level = level
        self.region.add(now, covered, radius_sum, rows)

    def region_live(self, now: float) -> dict | None:
        """Over the span: the share of the stream's regions that covered the next position, and
        their mean radius; None before any."""
        covered, radii, rows = self.region.totals(now) if self.region is not None else (0, 0, 0)
        if not rows:
            return None
        return {"level": self.region_level, "coverage": covered / rows, "mean_radius": radii / rows, "rows": int(rows)}

    def live(self, now: float) -> tuple[float | None, float | None, int]:
        """(live MSE, live φ = 0 MSE, rows) over the span."""
        adapted, population, rows = self.span.totals(now)
        if not rows:
            return None, None, 0
        return adapted / rows, population / rows, int(rows)

    def state(self, now: float) -> str:
        if self.in_drift:
            return "drift"
        return "ok" if self.helps.mean is not None and self.live(now)[2] >= self.s.min_rows else "warming_up"


class RowBuffer:
    """The most recent scored rows of one person, at most `rows`, in one ring allocated with the
    first rows: inputs, the position that followed, when, the episode (connection) and the source
    (the number of the key that sent them) of each; oldest first when read."""

    def __init__(self, rows: int):
        self.max_rows, self.n, self.end = rows, 0, 0  # rows held; where the next one goes
        self.x: np.ndarray | None = None  # made on the first rows, when their widths are known
        self.y: np.ndarray | None = None
        self.t = np.zeros(rows)
        self.episode = np.zeros(rows, np.int64)
        self.source = np.zeros(rows, np.int32)

    def extend(self, now: float, raw: np.ndarray, following: np.ndarray, episode: int, source: int = 0) -> None:
        if self.x is None or self.y is None:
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
        if self.x is None or self.y is None:
            return np.zeros((0, 0), np.float32), np.zeros((0, 0), np.float32), np.zeros(0, np.int64), np.zeros(0)
        at = self._order()
        at = at[self.t[at] >= since]
        return self.x[at], self.y[at], self.episode[at], self.source[at]

    def source_counts(self) -> dict[int, int]:
        """Rows held per source, without gathering the rows themselves (a report's count)."""
        held = self.source[: self.n] if self.n < self.max_rows and self.end == self.n else self.source[self._order()]
        counts = np.bincount(held) if len(held) else np.zeros(0, np.int64)
        return {k: int(n) for k, n in enumerate(counts.tolist()) if n}

    def times(self, since: float = -np.inf) -> np.ndarray:
        """When each row of `rows(since)` was scored."""
        t = self.t[self._order()]
        return t[t >= since]

    @property
    def nbytes(self) -> int:
        held = 0 if self.x is None or self.y is None else self.x.nbytes + self.y.nbytes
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

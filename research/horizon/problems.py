"""Forecast problems from a dataset with plans (research/data.py, PLAN_ARRAYS): a start row inside a
planned segment, the rows before it, the plan from it on and the hand that followed.

A start row may sit anywhere in a segment whose plan covers the whole horizon from it: the plan was
fixed when the segment began, so it is known in advance at every row of it."""

from dataclasses import dataclass

import numpy as np

from models import checkpoint
from models.window import segment_starts
from research.data import Dataset, load_npz


def dataset(path) -> Dataset:
    """A dataset file, its path in its metadata (a checkpoint trained on it records it)."""
    d = load_npz(path)
    d.meta["path"] = str(path)
    return d


def human_std(stem) -> np.ndarray:
    """The paper's unit of the hand: the SD of its position over a model's training people."""
    return np.asarray(checkpoint.describe(stem)["normalization"]["std"]["human"])


def joined(d: Dataset) -> np.ndarray:
    """Rows [state, robot, human] (N, Σd) float32, as a window holds them."""
    return np.concatenate([d.state, d.robot, d.human], 1).astype(np.float32)


def segment_length(d: Dataset) -> int:
    if not d.has_plans or "plans" not in d.meta:
        raise ValueError("this dataset has no planned segments: simulate it with --plans segments or pairs")
    return int(d.meta["plans"]["horizon"])


def start_rows(d: Dataset, horizon: int, rows: np.ndarray | None = None, first_only: bool = False) -> np.ndarray:
    """Rows (of `rows`, default all) where a plan covers `horizon` steps; with `first_only`, each
    segment's first row."""
    length = segment_length(d)
    if horizon > length:
        raise ValueError(f"horizon {horizon} is longer than the dataset's planned segments ({length})")
    rows = np.arange(len(d)) if rows is None else np.asarray(rows)
    k = d.plan_step[rows]
    ok = (k == 0) if first_only else (k >= 0) & (k + horizon <= length)
    return rows[ok]


@dataclass
class Problems:
    """B forecast problems of `horizon` steps, raw units."""

    state: np.ndarray  # (B, ds) the row at t
    robot: np.ndarray  # (B, dr) the force measured at t
    human: np.ndarray  # (B, dh)
    past: np.ndarray  # (B, H-1, Σd) the rows before t in its episode (the first repeated before it)
    reference: np.ndarray  # (B, T, dh) the plan's reference at t … t+T-1
    gains: np.ndarray  # (B, 3)
    truth: np.ndarray  # (B, T, dh) the hand at t+1 … t+T

    def __len__(self) -> int:
        return len(self.state)


class ProblemSource:
    """Builds Problems from a dataset's rows (the episode starts computed once)."""

    def __init__(self, d: Dataset, window: int):
        self.d, self.window = d, window
        self.rows = joined(d)
        self.episode_start = segment_starts(d.user, d.episode)

    def at(self, starts: np.ndarray, horizon: int) -> Problems:
        d, starts = self.d, np.asarray(starts)
        ahead = starts[:, None] + np.arange(horizon)[None]
        lags = np.arange(self.window - 1, 0, -1)[None]
        past = np.maximum(starts[:, None] - lags, self.episode_start[starts][:, None])
        return Problems(
            state=d.state[starts].astype(np.float32),
            robot=d.robot[starts].astype(np.float32),
            human=d.human[starts].astype(np.float32),
            past=self.rows[past],
            reference=d.reference[ahead].astype(np.float32),
            gains=d.guide_gains[starts].astype(np.float32),
            truth=d.next_human[ahead].astype(np.float32),
        )


def support_split(d: Dataset, user: int, rng: np.random.Generator, episodes: int = 2):
    """A person's support rows (`episodes` whole random episodes, in time order) and the rows of
    their other episodes, from which the forecast problems are drawn (the protocol of §IV-B)."""
    rows = np.flatnonzero(d.user == user)
    eps = np.unique(d.episode[rows])
    chosen = rng.choice(eps, min(episodes, len(eps) - 1), replace=False)
    inside = np.isin(d.episode[rows], chosen)
    return rows[inside], rows[~inside]

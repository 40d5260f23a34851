"""Support and query batches per user: random disjoint rows for meta-training; disjoint episodes
for evaluation (the paper's realistic protocol, §IV-B)."""

import numpy as np

from models.normalization import Batch, Normalizer
from models.window import segment_starts, window_index, windowed
from research.data import Dataset


class WindowedRows:
    """Rows normalized once whose inputs are read as windows when indexed (a window is
    gathered only for the rows asked for, not stored for the whole dataset)."""

    def __init__(self, rows: Batch, window: np.ndarray):
        self.rows, self.window = rows, window

    def index(self, idx) -> Batch:
        w, r = self.window[idx], self.rows
        return Batch(windowed(r.xs, w), windowed(r.xr, w), windowed(r.xh, w), r.y[idx], r.target[idx])


class UserBatches:
    """A dataset normalized once, with each user's rows and episodes indexed. With `window` H > 1
    a row's inputs are its last H steps within its episode (models/window.py). `device`: where
    the tensors live (a GPU for training there; indices stay numpy)."""

    def __init__(self, d: Dataset, norm: Normalizer, window: int = 1, device: str = "cpu"):
        self.norm = norm
        b = norm.batch(d.state, d.robot, d.human, d.next_human)
        self.data = Batch(*(t.to(device) for t in b.fields()))
        if window > 1:
            self.data = WindowedRows(self.data, window_index(segment_starts(d.user, d.episode), window))
        self.raw = d
        self.user_ids = d.users
        self.rows = {int(u): np.flatnonzero(d.user == u) for u in self.user_ids}
        self.episodes = {u: np.unique(d.episode[r]) for u, r in self.rows.items()}

    def random_pairs(self, users, n_support: int, n_query: int, rng: np.random.Generator) -> tuple[Batch, Batch]:
        """Per user, n_support + n_query distinct random rows → batches shaped (K, n, dim)."""
        picks = [rng.choice(self.rows[int(u)], n_support + n_query, replace=False) for u in users]
        idx = np.stack(picks)
        return self.data.index(idx[:, :n_support]), self.data.index(idx[:, n_support:])

    def episode_split(self, user: int, n_support: int, n_query: int, rng: np.random.Generator):
        """Row indices of a support batch and a query batch drawn from disjoint sets of the user's
        episodes. Episodes are taken in random order until the support has enough rows."""
        rows = self.rows[int(user)]
        ep_of_row = self.raw.episode[rows]
        order = rng.permutation(self.episodes[int(user)])
        counts = np.array([np.sum(ep_of_row == e) for e in order])
        k = int(np.searchsorted(np.cumsum(counts), n_support) + 1)
        k = min(k, len(order) - 1)  # always leave at least one episode for the query
        support_rows = rows[np.isin(ep_of_row, order[:k])]
        query_rows = rows[np.isin(ep_of_row, order[k:])]
        s = rng.choice(support_rows, min(n_support, len(support_rows)), replace=False)
        q = rng.choice(query_rows, min(n_query, len(query_rows)), replace=False)
        return s, q

"""The dashboard's questions about the embedding space: a 2-D map (PCA of the served embeddings)
and the nearest people of a person. Both read the runtime's cache, so they cost no database."""

import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from service.domain.runtime import Runtime


@dataclass(frozen=True)
class EmbeddingMap:
    user_ids: list[str]
    xy: np.ndarray  # (n, 2)
    explained_variance: list[float]  # of the two components, as fractions of the total
    generation: int


def pca_map(user_ids: list[str], phi: np.ndarray, generation: int) -> EmbeddingMap:
    """The first two principal components, from the E×E covariance (its cost grows with n only
    through two matrix products), each signed so that its largest loading is positive."""
    if len(user_ids) < 2:
        return EmbeddingMap(user_ids, np.zeros((len(user_ids), 2)), [0.0, 0.0], generation)
    centred = phi.astype(np.float64) - phi.mean(0)
    var, vecs = np.linalg.eigh(centred.T @ centred)
    var, vecs = np.clip(var[::-1], 0, None), vecs[:, ::-1]
    k = min(2, len(var))
    axes = vecs[:, :k] * np.sign(vecs[np.abs(vecs[:, :k]).argmax(0), np.arange(k)])
    xy = np.zeros((len(user_ids), 2))
    xy[:, :k] = centred @ axes
    total = var.sum()
    explained = [float(v / total) if total > 0 else 0.0 for v in var[:2]] + [0.0] * (2 - k)
    return EmbeddingMap(user_ids, xy, explained, generation)


class ServedSpace:
    """The served embeddings as one growing (n, E) table kept up to date as people come and go,
    so a snapshot is three copies made in C (no sort, no loop over people holding the
    interpreter lock against the serving thread). A removal moves the last row into the gap."""

    def __init__(self, dim: int):
        self.ids: list[str] = []
        self.row: dict[str, int] = {}
        self._phi = np.zeros((64, dim), np.float32)

    def put(self, user_id: str, phi: np.ndarray) -> None:
        i = self.row.get(user_id)
        if i is None:
            i = self.row[user_id] = len(self.ids)
            self.ids.append(user_id)
            if i == len(self._phi):
                self._phi = np.concatenate([self._phi, np.zeros_like(self._phi)])
        self._phi[i] = phi

    def remove(self, user_id: str) -> None:
        i = self.row.pop(user_id, None)
        if i is None:
            return
        last = self.ids.pop()
        if last != user_id:
            self.ids[i], self.row[last] = last, i
            self._phi[i] = self._phi[len(self.ids)]

    def copy(self) -> tuple[list[str], np.ndarray, dict[str, int]]:
        return list(self.ids), self._phi[: len(self.ids)].copy(), dict(self.row)


@dataclass(frozen=True)
class Snapshot:
    """The served embeddings at one generation of the cache, with what the dashboard asks of them."""

    user_ids: list[str]
    phi: np.ndarray  # (n, E) float32
    sq: np.ndarray  # (n,) squared norms of phi, for distances by one matrix product
    index: dict[str, int]
    map: EmbeddingMap
    shown: np.ndarray  # the rows of `map` a dashboard draws: at most the cache's max_points, evenly spaced
    made_at: float = 0.0  # time.monotonic() when it was read from the cache


class SpaceCache:
    """The embedding space, rebuilt beside the serving loop: `get` answers the newest snapshot at
    once and, when the served embeddings changed since it was made, starts a rebuild in a thread
    (one at a time, at most once per `interval_s`), so a dashboard that polls while people are
    registered never makes a robot wait for a sort, a PCA and an encoding of every person. The
    first snapshot is built at start-up. A map shows at most `max_points` people, evenly spaced over
    the served table when there are more (a scatter of more is unreadable)."""

    def __init__(self, runtime: "Runtime", max_points: int, interval_s: float = 2.0):
        self.runtime, self.max_points, self.interval_s = runtime, max_points, interval_s
        self._lock = threading.Lock()
        self._building = False
        self._started = time.monotonic()
        self._snap = self._build()

    def _build(self) -> Snapshot:
        gen = self.runtime.generation  # read first: a change during the build makes the next one
        made = time.monotonic()
        ids, phi, index = self.runtime.embeddings()
        m, n = pca_map(ids, phi, gen), len(ids)
        shown = np.linspace(0, n - 1, self.max_points).round().astype(int) if n > self.max_points else np.arange(n)
        return Snapshot(ids, phi, np.einsum("ij,ij->i", phi, phi), index, m, shown, made)

    def get(self) -> Snapshot:
        snap = self._snap
        if snap.map.generation != self.runtime.generation and time.monotonic() - self._started >= self.interval_s:
            with self._lock:
                start, self._building = not self._building, True
                if start:
                    self._started = time.monotonic()
            if start:
                threading.Thread(target=self._rebuild, name="fastadapt-snapshot", daemon=True).start()
        return snap

    def _rebuild(self) -> None:
        try:
            self._snap = self._build()
        finally:
            self._building = False


def nearest(snap: Snapshot, user_id: str, k: int, phi: np.ndarray | None = None) -> list[tuple[str, float]] | None:
    """The k people closest to `user_id` (Euclidean distance in embedding space), closest first,
    among the snapshot's people; a person the snapshot does not hold yet is looked for by `phi`
    (their embedding as served now); None for neither. Candidates come from one matrix product and
    a partition (linear in n, and numpy lets go of the interpreter lock for both); their distances
    are then computed exactly, so rounding in the product cannot reorder close people."""
    i = snap.index.get(user_id)
    if i is None and phi is None:
        return None
    query = snap.phi[i] if i is not None else np.asarray(phi, np.float32)
    others = len(snap.user_ids) - (i is not None)
    k = min(k, others)
    if k <= 0:
        return []
    d2 = snap.sq - 2 * (snap.phi @ query)
    if i is not None:
        d2[i] = np.inf
    m = min(others, k + CANDIDATE_MARGIN)
    cand = np.argpartition(d2, m - 1)[:m] if m < others else np.flatnonzero(np.isfinite(d2))
    d = np.linalg.norm(snap.phi[cand].astype(np.float64) - query, axis=1)
    order = np.lexsort((cand, d))[:k]  # ties: the earlier id first
    return [(snap.user_ids[cand[j]], float(d[j])) for j in order]


CANDIDATE_MARGIN = 32  # extra candidates taken from the product before the exact distances

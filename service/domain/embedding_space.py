"""The dashboard's questions about the embedding space: a 2-D map (PCA of the served embeddings)
and the nearest people of a person. Both read the runtime's cache, so they cost no database."""

import threading
import time
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class EmbeddingMap:
    user_ids: list[str]
    xy: np.ndarray  # (n, 2)
    explained_variance: list[float]  # of the two components, as fractions of the total
    generation: int


def pca_map(user_ids: list[str], phi: np.ndarray, generation: int) -> EmbeddingMap:
    if len(user_ids) < 2:
        return EmbeddingMap(user_ids, np.zeros((len(user_ids), 2)), [0.0, 0.0], generation)
    centred = phi.astype(np.float64) - phi.mean(0)
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    var = s**2
    total = var.sum()
    k = min(2, len(s))
    xy = np.zeros((len(user_ids), 2))
    xy[:, :k] = centred @ vt[:k].T
    explained = [float(v / total) if total > 0 else 0.0 for v in var[:2]] + [0.0] * (2 - k)
    return EmbeddingMap(user_ids, xy, explained, generation)


@dataclass(frozen=True)
class Snapshot:
    """The served embeddings at one generation of the cache, with what the dashboard asks of them."""

    user_ids: list[str]
    phi: np.ndarray  # (n, E)
    index: dict[str, int]
    map: EmbeddingMap
    map_json: bytes  # GET /dashboard/map's answer, encoded once


class SpaceCache:
    """The embedding space, rebuilt beside the serving loop: `get` answers the newest snapshot at
    once and, when the served embeddings changed since it was made, starts a rebuild in a thread
    (one at a time, at most once per `interval_s`), so a dashboard that polls while people are
    registered never makes a robot wait for a sort, a PCA and an encoding of every person. The
    first snapshot is built at start-up."""

    def __init__(self, runtime, encode, interval_s: float = 2.0):
        self.runtime, self.encode, self.interval_s = runtime, encode, interval_s
        self._lock = threading.Lock()
        self._building = False
        self._started = time.monotonic()
        self._snap = self._build()

    def _build(self) -> Snapshot:
        gen = self.runtime.generation  # read first: a change during the build makes the next one
        ids, phi = self.runtime.embeddings()
        m = pca_map(ids, phi, gen)
        return Snapshot(ids, phi, {u: i for i, u in enumerate(ids)}, m, self.encode(m))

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


def nearest(snap: Snapshot, user_id: str, k: int) -> list[tuple[str, float]] | None:
    """The k people closest to `user_id` (Euclidean distance in embedding space), closest first;
    None for a person not served."""
    i = snap.index.get(user_id)
    if i is None:
        return None
    d = np.linalg.norm(snap.phi - snap.phi[i], axis=1)
    d[i] = np.inf
    order = np.argsort(d, kind="stable")[: min(k, len(d) - 1)]
    return [(snap.user_ids[j], float(d[j])) for j in order]

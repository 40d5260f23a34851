"""The dashboard's questions about the embedding space: a 2-D map (PCA of the served embeddings)
and the nearest people of a person. Both read the runtime's cache, so they cost no database."""

import threading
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
    """The embedding space, rebuilt only when the served embeddings changed: a dashboard that
    loops its queries costs one dictionary lookup and one distance pass a call, not a sort, a PCA
    and an encoding of every person."""

    def __init__(self, runtime, encode):
        self.runtime, self.encode, self._snap, self._lock = runtime, encode, None, threading.Lock()

    def get(self) -> Snapshot:
        snap = self._snap
        if snap is not None and snap.map.generation == self.runtime.generation:
            return snap
        with self._lock:
            gen = self.runtime.generation
            if self._snap is None or self._snap.map.generation != gen:
                ids, phi = self.runtime.embeddings()
                m = pca_map(ids, phi, gen)
                self._snap = Snapshot(ids, phi, {u: i for i, u in enumerate(ids)}, m, self.encode(m))
            return self._snap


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

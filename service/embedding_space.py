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


class MapCache:
    """The map, recomputed only when the served embeddings changed since it was made."""

    def __init__(self, runtime):
        self.runtime, self._map, self._lock = runtime, None, threading.Lock()

    def get(self) -> EmbeddingMap:
        with self._lock:
            gen = self.runtime.generation
            if self._map is None or self._map.generation != gen:
                ids, phi = self.runtime.embeddings()
                self._map = pca_map(ids, phi, gen)
            return self._map


def nearest(user_ids: list[str], phi: np.ndarray, user_id: str, k: int) -> list[tuple[str, float]]:
    """The k people closest to `user_id` (Euclidean distance in embedding space), closest first."""
    i = user_ids.index(user_id)
    d = np.linalg.norm(phi - phi[i], axis=1)
    d[i] = np.inf
    order = np.argsort(d, kind="stable")[: min(k, len(user_ids) - 1)]
    return [(user_ids[j], float(d[j])) for j in order]

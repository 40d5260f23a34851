"""What lives in memory: the model (and the window model beside it, if served), loaded once, and
every user's current embedding folded into its bias vector, so /predict reads no database."""

import threading
import time
from dataclasses import dataclass
from datetime import datetime
from typing import NamedTuple

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from models.api import Model
from models.folded import FoldedPredictor
from models.horizon import Kinematics
from models.online import support_rms
from models.planned import PlanForecaster
from models.window import join_windows
from service.domain.embedding_space import ServedSpace
from service.errors import NoForecasts, StaleEmbedding, UnknownUser
from service.store.orm import Embedding


@dataclass(frozen=True)
class Models:
    """The model a server serves and, beside it, a model that reads a window: it answers
    the clients that feed it a window (a stream, `recent`) for the people registered with episodes,
    whose version then holds an embedding of each (docs/RESULTS.md §11, "The shipped default")."""

    model: Model
    window: Model | None = None
    # The plan forecaster (models/planned.py), reading the person vectors of the served model
    # it was trained beside (its `base_version`).
    horizon: PlanForecaster | None = None


class NewVersion(NamedTuple):
    """A stored version, as an adapt process sends it back: what the cache needs and what the
    answer shows (building an ORM `Embedding` for it cost the serving thread ~0.4 ms an /adapt)."""

    user_id: str
    version: int
    model_version: str
    vector: list[float]
    created_at: datetime
    support_mse_after: float
    window: dict | None = None  # the window model's embedding of the same support (values.NewEmbedding)
    support_mse_before: float = float("nan")
    n_support: int = 0
    created_by: str | None = None

    @classmethod
    def of(cls, row: Embedding) -> "NewVersion":
        return cls(**{name: getattr(row, name) for name in cls._fields})._replace(vector=list(row.vector))


@dataclass(frozen=True)
class CachedUser:
    bias: np.ndarray | None  # None: the person has embeddings of other models only (409 until re-adapted)
    embedding_version: int
    model_version: str
    created_at: float  # Unix time the embedding was made
    phi: np.ndarray | None = None  # the embedding itself, for the dashboard's map and neighbours
    support_mse: float = float("nan")  # its MSE on its own support set, what live quality is held to
    window: "CachedUser | None" = None  # the same version under the window model, where there is one
    online: dict | None = None  # the stored online state a stream starts from (models/online.py `state`)
    region: dict | None = None  # /predict's region for this embedding (`_region`), made once when cached
    # A version a stream stored (service/domain/online.py): the version whose vectors it repeats, whose
    # live quality it goes on with
    continues: int | None = None


class Runtime:
    def __init__(self, models: Models, torch_threads: int, blas_threads: int):
        torch.set_num_threads(torch_threads)
        # OpenBLAS splits even a 128 x 128 matrix-vector product across its threads; waking them
        # cost a lone /predict about 0.2 ms (docs/BENCHMARKS.md).
        threadpool_limits(blas_threads, user_api="blas")
        self.models = models
        self.model, self.window = models.model, models.window
        self.folded = self.model.folded()
        self.window_folded = self.window.folded() if self.window is not None else None
        self.longest_window = max(self.model.window, self.window.window if self.window is not None else 1)
        self.horizon = models.horizon
        self.horizon_base = self.horizon.base_version if self.horizon is not None else None
        kin = [m.info["kinematics"] for m in (self.horizon, self.model, self.window) if m and "kinematics" in m.info]
        self.kinematics = Kinematics.from_dict(kin[0]) if kin else None
        d = self.model.dims
        self.kinematics_matrices = self.kinematics.matrices(d["state"], d["human"]) if self.kinematics else None
        self._users: dict[str, CachedUser] = {}
        self._space = ServedSpace(self.model.embedding_dim)  # the served embeddings, for the dashboard
        # The last version of each deleted user: an embedding at or below it is never served again,
        # whichever order a delete and an adapt of the same person reach the cache in.
        self._deleted: dict[str, int] = {}
        self._lock = threading.Lock()
        self.generation = 0  # counts changes of the served embeddings (the dashboard's map cache)

    # The cache -----------------------------------------------------------------------------
    def remember(self, row: Embedding | NewVersion) -> None:
        """Serve the newest embedding of this server's model; a person who has embeddings of other
        models only is remembered as such (their newest), to answer 409 with both versions."""
        ours = row.model_version == self.model.version
        bias = self.folded.bias_for(np.asarray(row.vector, np.float32)) if ours else None
        with self._lock:
            if row.version <= self._deleted.get(row.user_id, 0):
                return
            old = self._users.get(row.user_id)
            if ours:
                newer = old is None or old.bias is None or old.embedding_version < row.version
            else:
                newer = old is None or (old.bias is None and old.embedding_version < row.version)
            if newer:
                phi = np.asarray(row.vector, np.float32) if ours else None
                made = row.created_at.timestamp()
                window = self._window_of(row, made) if ours else None
                region = _region(self.model, self.folded, row.support_mse_after) if ours else None
                self._users[row.user_id] = CachedUser(
                    bias, row.version, row.model_version, made, phi, row.support_mse_after, window, region=region
                )
                if phi is not None:
                    self._space.put(row.user_id, phi)
                else:
                    self._space.remove(row.user_id)
                self.generation += 1

    def _window_of(self, row, made: float) -> CachedUser | None:
        w = row.window
        if self.window is None or self.window_folded is None or w is None or w["model_version"] != self.window.version:
            return None
        phi = np.asarray(w["vector"], np.float32)
        return CachedUser(
            self.window_folded.bias_for(phi),
            row.version,
            w["model_version"],
            made,
            phi,
            w["support_mse_after"],
            online=_compact(w.get("online")),
            continues=w.get("continues"),
            region=_region(self.window, self.window_folded, w["support_mse_after"]),
        )

    def forget(self, user_id: str, up_to_version: int) -> None:
        with self._lock:
            self._deleted[user_id] = max(up_to_version, self._deleted.get(user_id, 0))
            old = self._users.get(user_id)
            if old is not None and old.embedding_version <= up_to_version:
                del self._users[user_id]
                self._space.remove(user_id)
                self.generation += 1

    def keep_only(self, user_ids: set[str]) -> list[tuple[str, int]]:
        """Forget everyone not in `user_ids` (a reload of the whole store); returns who, at which version."""
        gone = [(u, c.embedding_version) for u, c in list(self._users.items()) if u not in user_ids]
        for user_id, version in gone:
            self.forget(user_id, version)
        return gone

    def cached(self, user_id: str) -> CachedUser:
        user = self._users.get(user_id)
        if user is None:
            raise UnknownUser(user_id)
        if user.bias is None:
            raise StaleEmbedding(user_id, user.model_version, self.model.version)
        return user

    def embeddings(self) -> tuple[list[str], np.ndarray, dict[str, int]]:
        """The served people, their embeddings (n, E) in the same order, and each one's row."""
        with self._lock:
            return self._space.copy()

    def version_of(self, user_id: str) -> int:
        """The cached version of a person (served or not; 0 if none), for the feed to skip what it has."""
        user = self._users.get(user_id)
        return user.embedding_version if user is not None else 0

    def __len__(self) -> int:
        return len(self._users)

    def embedding_ages(self) -> np.ndarray:
        """Seconds since each served embedding was made."""
        made = [u.created_at for u in list(self._users.values()) if u.bias is not None]
        return time.time() - np.array(made)

    # The math ------------------------------------------------------------------------------
    def answering(self, user: CachedUser, fed: bool) -> tuple[CachedUser, FoldedPredictor, int]:
        """Who answers a person: the window model's embedding where the client feeds a window and
        the person has one, else this server's model's. (embedding, its predictor, its window H)."""
        if fed and user.window is not None and self.window is not None and self.window_folded is not None:
            return user.window, self.window_folded, self.window.window
        return user, self.folded, self.model.window

    def forecaster(self, user: CachedUser, fed: bool) -> tuple[str, np.ndarray | None, float, CachedUser]:
        """Who forecasts a person (service/domain/forecasting.py): the version of the model, what
        it reads of the person, the scale of their regions (their RMS support error) and the
        embedding that answers. The plan forecaster where the person's answering model is its
        base (it reads their vector δ), else the answering model rolled out (its bias)."""
        if self.kinematics is None:
            raise NoForecasts()
        user, _, _ = self.answering(user, fed)
        if self.horizon is not None and user.model_version == self.horizon_base:
            return self.horizon.version, user.phi, float(np.sqrt(user.support_mse)), user
        return user.model_version, user.bias, float("nan"), user

    def predict_steps(
        self, user_id: str, rows: np.ndarray, recent: np.ndarray | None = None
    ) -> tuple[np.ndarray, CachedUser]:
        """Joined, checked float32 rows in time order, each asked about, and the rows before them if
        the client sent them (`recent`; then the window model may answer). With a window model
        each row reads its window from the rows before it."""
        user, folded, window = self.answering(self.cached(user_id), recent is not None)
        assert user.bias is not None  # `cached` answers only people this model serves
        n = len(rows)
        if window > 1 and recent is not None:
            rows = np.vstack([recent[-(window - 1) :], rows])
        return folded.predict_joined(user.bias, join_windows(rows, self.model.dims, window, n)), user

    def predict_row(
        self, user_id: str, x: np.ndarray, recent: np.ndarray | None = None
    ) -> tuple[np.ndarray, CachedUser]:
        """/predict's path: one joined, checked float32 row [state, robot, human], and the joined
        rows before it if the client sent them."""
        user, folded, window = self.answering(self.cached(user_id), recent is not None)
        assert user.bias is not None  # `cached` answers only people this model serves
        if window == 1:
            return folded.predict_joined(user.bias, x), user
        rows = x[None] if recent is None else np.vstack([recent[-(window - 1) :], x])
        return folded.predict_joined(user.bias, join_windows(rows, self.model.dims, window, 1))[0], user


def _region(model: Model, folded: FoldedPredictor, support_mse: float) -> dict | None:
    """/predict's region: a disc at the calibration's level whose radius is the calibrated multiple
    of the person's support RMS (models/online.py); None where the model has no calibration."""
    c = model.calibration
    if c is None:
        return None
    return {"level": c.level, "radius": c.predict_quantile * support_rms(support_mse, folded.human_std)}


def _compact(online: dict | None) -> dict | None:
    """A stored online state as the cache keeps it: Θ as float32 (1 KB, where 258 Python floats
    in a list take 8 KB a person)."""
    return None if online is None else {**online, "theta": np.asarray(online["theta"], np.float32)}

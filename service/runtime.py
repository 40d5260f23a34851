"""What lives in memory: the model, loaded once, and every user's current embedding folded into
its bias vector, so /predict reads no database."""

import threading
from dataclasses import dataclass

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from models.api import Model
from models.contract import width_of
from service.errors import BadInput, StaleEmbedding, UnknownUser
from service.orm import Embedding


@dataclass(frozen=True)
class CachedUser:
    bias: np.ndarray
    embedding_version: int
    model_version: str


class Runtime:
    def __init__(self, model: Model, torch_threads: int, blas_threads: int):
        torch.set_num_threads(torch_threads)
        # OpenBLAS splits even a 128 x 128 matrix-vector product across its threads; waking them
        # cost a lone /predict about 0.2 ms (docs/BENCHMARKS.md).
        threadpool_limits(blas_threads, user_api="blas")
        self.model = model
        self.folded = model.folded()
        self._users: dict[str, CachedUser] = {}
        self._lock = threading.Lock()  # orders cache updates of concurrent adapts by version

    # The cache -----------------------------------------------------------------------------
    def remember(self, row: Embedding) -> None:
        bias = self.folded.bias_for(np.asarray(row.vector, np.float32))
        with self._lock:
            old = self._users.get(row.user_id)
            if old is None or old.embedding_version < row.version:
                self._users[row.user_id] = CachedUser(bias, row.version, row.model_version)

    def forget(self, user_id: str) -> None:
        with self._lock:
            self._users.pop(user_id, None)

    def cached(self, user_id: str) -> CachedUser:
        user = self._users.get(user_id)
        if user is None:
            raise UnknownUser(user_id)
        if user.model_version != self.model.version:
            raise StaleEmbedding(user_id, user.model_version, self.model.version)
        return user

    # The math ------------------------------------------------------------------------------
    def adapt(self, support: dict[str, np.ndarray]):
        return self.model.adapt(support["state"], support["robot"], support["human"], support["next_human"])

    def predict(self, user_id: str, state, robot, human) -> tuple[np.ndarray, CachedUser]:
        user = self.cached(user_id)
        return self.folded.predict(user.bias, state, robot, human), user

    def predict_one(self, user_id: str, state: list, robot: list, human: list) -> tuple[np.ndarray, CachedUser]:
        """/predict's path: three lists of floats checked and joined into one row in one go."""
        groups = (("state", state), ("robot", robot), ("human", human))
        for field, values in groups:
            if len(values) != self.model.dims[field]:
                raise BadInput(field, f"expected shape [{self.model.dims[field]}], got [{len(values)}]")
        x = np.array(state + robot + human, np.float32)
        if not np.isfinite(x).all():
            field = next(f for f, v in groups if not np.isfinite(v).all())
            raise BadInput(field, "contains a non-finite number (NaN or infinity)")
        user = self.cached(user_id)
        return self.folded.predict_joined(user.bias, x), user

    # Input checks shared by the routes -----------------------------------------------------------
    def rows(self, field: str, values, group: str, n_rows: int) -> np.ndarray:
        """A JSON array as n_rows float32 rows of the model's width for `group`, or a 422 naming the field."""
        width = width_of(group, self.model.dims)
        try:
            a = np.asarray(values, dtype=np.float32)
        except (ValueError, TypeError):
            raise BadInput(field, "must be a rectangular array of numbers") from None
        if a.shape != (n_rows, width):
            raise BadInput(field, f"expected shape [{n_rows}, {width}], got {list(a.shape)}")
        if not np.all(np.isfinite(a)):
            raise BadInput(field, "contains a non-finite number (NaN or infinity)")
        return a

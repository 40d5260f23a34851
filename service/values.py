"""The values the domain hands the store and gets back: who calls, a new embedding to store, an
Idempotency-Key's claim. Plain data, below both the domain and the store (as service/errors.py is),
so that the store writes them without knowing the domain and the domain names them without the
store's modules."""

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Caller:
    name: str  # the key's name, as the audit trail records it
    role: str
    supplies: tuple[str, ...] = ()  # ids and `prefix*` cells (service/store/orm.py ApiKey.supplies)

    def may_supply(self, user_id: str) -> bool:
        """Whether rows this key streamed for `user_id` may become that person's stored support: an
        operator's always (it may write any support), another key's where an operator allowed it."""
        if self.role == "operator":
            return True
        return any(user_id.startswith(p[:-1]) if p.endswith("*") else user_id == p for p in self.supplies)


@dataclass
class NewEmbedding:
    vector: np.ndarray
    model_version: str
    support_mse_before: float
    support_mse_after: float
    support: dict[str, np.ndarray]  # state, robot, human, next_human in raw units; episode ids if given
    window: dict | None = None  # the window model's embedding (orm.Embedding.window), where there is one


@dataclass
class Idempotency:
    key: str
    request_sha256: str
    ttl_s: float = 86400.0  # FASTADAPT_IDEMPOTENCY_TTL_S

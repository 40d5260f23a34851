"""Every query of the embedding store."""

from dataclasses import dataclass

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from models.contract import GROUPS, INPUTS, width_of
from service.orm import Embedding, User, utcnow


@dataclass
class NewEmbedding:
    vector: np.ndarray
    model_version: str
    support_mse_before: float
    support_mse_after: float
    support: dict[str, np.ndarray]  # state, robot, human, next_human in raw units


def add_embedding(session: Session, user_id: str, new: NewEmbedding) -> Embedding:
    """Store the next version of a user's embedding with its support set, in one transaction."""
    for attempt in range(3):
        try:
            with session.begin():
                user = session.scalars(select(User).where(User.id == user_id).with_for_update()).one_or_none()
                if user is None:
                    user = User(id=user_id, current_version=0)
                    session.add(user)
                version = user.current_version + 1
                user.current_version, user.updated_at = version, utcnow()
                row = Embedding(
                    user_id=user_id,
                    version=version,
                    model_version=new.model_version,
                    vector=[float(v) for v in new.vector],
                    support_mse_before=new.support_mse_before,
                    support_mse_after=new.support_mse_after,
                    n_support=len(new.support["state"]),
                    support_dims={k: int(new.support[k].shape[1]) for k in INPUTS},
                    support=pack_support(new.support),
                )
                session.add(row)
            return row
        except IntegrityError:
            # Another writer created this user or version first (servers without row locks on
            # absent rows); the transaction rolled back whole, so try again on the new state.
            if attempt == 2:
                raise
    raise AssertionError("unreachable")


def pack_support(s: dict[str, np.ndarray]) -> bytes:
    cols = [np.asarray(s[k], np.float32) for k in GROUPS]
    return np.concatenate(cols, 1).tobytes()


def unpack_support(row: Embedding) -> dict[str, np.ndarray]:
    widths = [width_of(k, row.support_dims) for k in GROUPS]
    flat = np.frombuffer(row.support, np.float32).reshape(row.n_support, sum(widths))
    edges = np.cumsum([0, *widths])
    return {k: flat[:, edges[i] : edges[i + 1]] for i, k in enumerate(GROUPS)}


def get_user(session: Session, user_id: str) -> User | None:
    return session.get(User, user_id)


def current_embedding(session: Session, user_id: str) -> Embedding | None:
    return session.scalars(
        select(Embedding).join(User).where(User.id == user_id, Embedding.version == User.current_version)
    ).one_or_none()


def history(session: Session, user_id: str) -> list[Embedding]:
    return list(session.scalars(select(Embedding).where(Embedding.user_id == user_id).order_by(Embedding.version)))


def list_users(session: Session, offset: int, limit: int) -> tuple[list[User], int]:
    total = session.scalar(select(func.count()).select_from(User))
    users = session.scalars(select(User).order_by(User.id).offset(offset).limit(limit))
    return list(users), int(total or 0)


def all_current(session: Session) -> list[Embedding]:
    """Every user's current embedding: what the in-memory cache holds."""
    return list(session.scalars(select(Embedding).join(User).where(Embedding.version == User.current_version)))


def delete_user(session: Session, user_id: str) -> bool:
    with session.begin():
        user = session.get(User, user_id)
        if user is None:
            return False
        session.delete(user)
    return True

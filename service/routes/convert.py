"""ORM rows to response bodies."""

from service.orm import Embedding, User
from service.schemas import EmbeddingOut, UserSummary


def embedding_out(row: Embedding) -> EmbeddingOut:
    return EmbeddingOut(
        user_id=row.user_id,
        embedding=row.vector,
        version=row.version,
        model_version=row.model_version,
        support_mse_before=row.support_mse_before,
        support_mse_after=row.support_mse_after,
        n_support=row.n_support,
        created_at=row.created_at,
    )


def user_summary(u: User) -> UserSummary:
    return UserSummary(
        user_id=u.id, current_version=u.current_version, created_at=u.created_at, updated_at=u.updated_at
    )

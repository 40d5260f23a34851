"""ORM rows to response bodies."""

import orjson
from fastapi import Response

from service.domain.runtime import NewVersion
from service.http.schemas import AuditEventOut, EmbeddingOut, UserSummary
from service.store.orm import AuditEvent, Embedding, User

EMBEDDING_FIELDS = tuple(EmbeddingOut.model_fields)  # in the answer's order


def embedding_fields(row: Embedding | NewVersion) -> dict:
    """A stored version as the fields of EmbeddingOut (its window model's as WindowEmbeddingOut's)."""
    w = row.window
    window = None
    if w is not None:
        rows = w["online"]["updates"] if "online" in w else None
        window = {"model_version": w["model_version"], "embedding": w["vector"], "online_rows": rows}
        window |= {"support_mse_before": w["support_mse_before"], "support_mse_after": w["support_mse_after"]}
    named = {"embedding": row.vector, "window": window}  # the rest are the version's own attributes
    return {k: named[k] if k in named else getattr(row, k) for k in EMBEDDING_FIELDS}


def embedding_out(row: Embedding | NewVersion) -> EmbeddingOut:
    return EmbeddingOut(**embedding_fields(row))


def embedding_answer(row: Embedding | NewVersion) -> Response:
    """The /adapt and re-adaptation answer, the EmbeddingOut it documents, encoded by orjson from the
    fields themselves: building the pydantic model and encoding it held the serving thread far longer."""
    return Response(orjson.dumps(embedding_fields(row), option=orjson.OPT_UTC_Z), media_type="application/json")


def user_summary(u: User) -> UserSummary:
    return UserSummary(
        user_id=u.id, current_version=u.current_version, created_at=u.created_at, updated_at=u.updated_at
    )


def audit_out(e: AuditEvent) -> AuditEventOut:
    return AuditEventOut.model_validate(e, from_attributes=True)

from fastapi import APIRouter, Request
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from models.contract import GROUPS
from service.deps import RuntimeDep, SettingsDep, WriteSessionDep
from service.errors import BadInput
from service.routes.convert import embedding_out
from service.routes.raw import documented_body, validate_body
from service.runtime import Runtime
from service.schemas import AdaptRequest, EmbeddingOut
from service.settings import Settings
from service.store import NewEmbedding, add_embedding

router = APIRouter(tags=["adapt"])


@router.post(
    "/adapt", response_model=EmbeddingOut, responses={422: {}, 413: {}}, openapi_extra=documented_body(AdaptRequest)
)
async def adapt(request: Request, runtime: RuntimeDep, settings: SettingsDep, session: WriteSessionDep):
    """Adapt the model to a user from a support batch and store the embedding as a new version."""
    # A body parameter would decode the JSON (10 ms for 1,000 samples) on the event loop, stalling
    # every /predict meanwhile; here decoding, checks, adaptation and the write all run in the
    # thread pool (docs/BENCHMARKS.md).
    return await run_in_threadpool(_adapt, await request.body(), runtime, settings, session)


def _adapt(raw: bytes, runtime: Runtime, settings: Settings, session: Session):
    body = validate_body(raw, AdaptRequest)
    n = len(body.support.state)
    if not settings.min_support <= n <= settings.max_support:
        raise BadInput("support.state", f"needs {settings.min_support} to {settings.max_support} rows, got {n}")
    support = {k: runtime.rows(f"support.{k}", getattr(body.support, k), k, n_rows=n) for k in GROUPS}
    phi, report = runtime.adapt(support)
    row = add_embedding(
        session,
        body.user_id,
        NewEmbedding(phi, runtime.model.version, report.support_mse_before, report.support_mse_after, support),
    )
    runtime.remember(row)
    return embedding_out(row)

from fastapi import APIRouter

from service.deps import RuntimeDep, SettingsDep, WriteSessionDep
from service.errors import BadInput
from service.routes.convert import embedding_out
from service.schemas import AdaptRequest, EmbeddingOut
from service.store import NewEmbedding, add_embedding

router = APIRouter(tags=["adapt"])


@router.post("/adapt", response_model=EmbeddingOut, responses={422: {}, 413: {}})
def adapt(body: AdaptRequest, runtime: RuntimeDep, settings: SettingsDep, session: WriteSessionDep):
    """Adapt the model to a user from a support batch and store the embedding as a new version."""
    n = len(body.support.state)
    if not settings.min_support <= n <= settings.max_support:
        raise BadInput("support.state", f"needs {settings.min_support} to {settings.max_support} rows, got {n}")
    support = {
        k: runtime.rows(f"support.{k}", getattr(body.support, k), k, n_rows=n)
        for k in ("state", "robot", "human", "next_human")
    }
    phi, report = runtime.adapt(support)
    row = add_embedding(
        session,
        body.user_id,
        NewEmbedding(phi, runtime.model.version, report.support_mse_before, report.support_mse_after, support),
    )
    runtime.remember(row)
    return embedding_out(row)

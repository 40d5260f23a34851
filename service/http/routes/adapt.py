from fastapi import APIRouter, Request

from service import metrics
from service.http import binary, tasks
from service.http.access import allowed
from service.http.convert import embedding_answer
from service.http.deps import CallerDep, RuntimeDep, ServicesDep
from service.http.inputs import documented_body
from service.http.observe import note_user
from service.http.schemas import AdaptRequest, EmbeddingOut
from service.http.tasks import IDEMPOTENCY_KEY

router = APIRouter(tags=["adapt"])


def adapt_body() -> dict:
    """The JSON body, and beside it the binary form of the same support (service/http/binary.py)."""
    extra = documented_body(AdaptRequest)
    extra["requestBody"]["content"][binary.MEDIA_TYPE] = {
        "schema": {"type": "string", "format": "binary", "description": binary.__doc__.split("\n\n")[0]}
    }
    return extra


IDEMPOTENCY_HEADER = {
    "name": "Idempotency-Key",
    "in": "header",
    "required": False,
    "schema": {"type": "string", "minLength": 1, "maxLength": 128, "pattern": IDEMPOTENCY_KEY.pattern},
    "description": "a retry with the same key and body gets the first answer and makes no new version",
}


@router.post(
    "/adapt",
    response_model=EmbeddingOut,
    **allowed("operator", {**adapt_body(), "parameters": [IDEMPOTENCY_HEADER]}, (409, 413, 415, 503)),
)
async def adapt(request: Request, svc: ServicesDep, runtime: RuntimeDep, caller: CallerDep):
    """Adapt the model to a user from a support batch and store the embedding as a new version."""
    # Decoding, checks, adaptation and the write run in an adapt process (service/http/tasks.py):
    # on the event loop, or even in a thread of this process, they would stall every /predict.
    raw, headers = await request.body(), request.headers
    args = (raw, headers.get("content-type", ""), headers.get("idempotency-key"), caller)
    outcome = await svc.offload.run(tasks.adapt, *args)
    if outcome.user_id:
        note_user(request, outcome.user_id)
    if outcome.adapt_seconds is not None:
        metrics.ADAPT.observe(outcome.adapt_seconds)
        metrics.SUPPORT_ROWS.observe(outcome.rows)
    if outcome.error is not None:
        raise outcome.error
    if outcome.new:
        runtime.remember(outcome.version)
    return embedding_answer(outcome.version)

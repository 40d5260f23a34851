import orjson
from fastapi import APIRouter, Request, Response

from models.contract import INPUTS
from service.errors import BadInput
from service.routes.raw import RawRoute, documented_body, parse_body
from service.runtime import Runtime
from service.schemas import PredictBatchRequest, PredictBatchResponse, PredictRequest, PredictResponse

# The hot path; each choice is measured in docs/BENCHMARKS.md. The handlers are async: a few
# microseconds of numpy and no I/O, so they run on the event loop rather than paying a thread-pool
# hop. They are RawRoutes: the runtime and settings come from the app state rather than through
# dependency aliases, and the answer is encoded here (orjson) rather than re-validated against the
# response model, which only documents it.
router = APIRouter(tags=["predict"], route_class=RawRoute)
ERRORS = {404: {}, 409: {}, 422: {}}


@router.post(
    "/predict",
    response_model=PredictResponse,
    responses=ERRORS,
    openapi_extra=documented_body(PredictRequest),
)
async def predict(request: Request) -> Response:
    """Next position of the user's handle for one state, from their stored embedding."""
    body = await parse_body(request, PredictRequest)
    runtime: Runtime = request.app.state.runtime
    nxt, user = runtime.predict_one(body.user_id, body.state, body.robot, body.human)
    return answer(nxt, user)


@router.post(
    "/predict/batch",
    response_model=PredictBatchResponse,
    responses=ERRORS,
    openapi_extra=documented_body(PredictBatchRequest),
)
async def predict_batch(request: Request) -> Response:
    """The same for a list of rows; predictions come back in order."""
    body = await parse_body(request, PredictBatchRequest)
    runtime: Runtime = request.app.state.runtime
    max_batch = request.app.state.settings.max_batch
    n = len(body.state)
    if not 1 <= n <= max_batch:
        raise BadInput("state", f"needs 1 to {max_batch} rows, got {n}")
    rows = {k: runtime.rows(k, getattr(body, k), k, n_rows=n) for k in INPUTS}
    nxt, user = runtime.predict(body.user_id, rows["state"], rows["robot"], rows["human"])
    return answer(nxt, user)


def answer(nxt, user) -> Response:
    body = {"next_human": nxt, "embedding_version": user.embedding_version, "model_version": user.model_version}
    return Response(orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY), media_type="application/json")

import numpy as np
import orjson
from fastapi import APIRouter, Request, Response

from models.contract import INPUTS
from service.access import allowed
from service.errors import BadInput
from service.inputs import documented_body, parse_body
from service.observe import note_user
from service.routes.raw import RawRoute
from service.runtime import Runtime
from service.schemas import PredictBatchRequest, PredictBatchResponse, PredictRequest, PredictResponse

# The hot path; each choice is measured in docs/BENCHMARKS.md. The handlers are async: a few
# microseconds of numpy and no I/O, so they run on the event loop rather than paying a thread-pool
# hop. They are RawRoutes: the runtime and settings come from the app state rather than through
# dependency aliases, the role check is RawRoute's own, and the answer is encoded here (orjson)
# rather than re-validated against the response model, which only documents it.
router = APIRouter(tags=["predict"], route_class=RawRoute)
ERRORS = (404, 409, 413, 415)


@router.post("/predict", response_model=PredictResponse, **allowed("robot", documented_body(PredictRequest), ERRORS))
async def predict(request: Request) -> Response:
    """Next position of the user's handle for one state, from their stored embedding."""
    body = await parse_body(request, PredictRequest)
    note_user(request, body.user_id)
    contract, runtime = request.app.state.contract, request.app.state.runtime
    x = contract.row(body.state, body.robot, body.human)
    if runtime.model.history == 1:
        nxt, user = runtime.predict_row(body.user_id, x)
        return answer(nxt, user)
    rows = x[None] if body.recent is None else np.vstack([recent_rows(contract, body.recent), x])
    nxt, user = runtime.predict_steps(body.user_id, rows, 1)
    return answer(nxt[0], user)


@router.post(
    "/predict/batch",
    response_model=PredictBatchResponse,
    **allowed("robot", documented_body(PredictBatchRequest), ERRORS),
)
async def predict_batch(request: Request) -> Response:
    """The same for a list of rows; predictions come back in order."""
    body = await parse_body(request, PredictBatchRequest)
    note_user(request, body.user_id)
    runtime: Runtime = request.app.state.runtime
    contract = request.app.state.contract
    n = len(body.state)
    if not 1 <= n <= contract.max_batch:
        raise BadInput("state", f"needs 1 to {contract.max_batch} rows, got {n}")
    rows = {k: contract.rows(k, getattr(body, k), k, n_rows=n) for k in INPUTS}
    if runtime.model.history == 1:
        nxt, user = runtime.predict(body.user_id, rows["state"], rows["robot"], rows["human"])
        return answer(nxt, user)
    joined = np.concatenate([rows[k] for k in INPUTS], 1)
    if body.recent is not None:
        joined = np.vstack([recent_rows(contract, body.recent), joined])
    nxt, user = runtime.predict_steps(body.user_id, joined, n)
    return answer(nxt, user)


def recent_rows(contract, recent) -> np.ndarray:
    """`recent`'s rows, checked like the others and joined [state, robot, human]."""
    n = len(recent.state)
    if n > contract.max_batch:
        raise BadInput("recent.state", f"at most {contract.max_batch} rows (the model reads its last history - 1)")
    rows = [contract.rows(f"recent.{k}", getattr(recent, k), k, n_rows=n) for k in INPUTS]
    return np.concatenate(rows, 1).reshape(n, -1)


def answer(nxt, user) -> Response:
    body = {"next_human": nxt, "embedding_version": user.embedding_version, "model_version": user.model_version}
    return Response(orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY), media_type="application/json")

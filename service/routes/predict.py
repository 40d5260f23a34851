import orjson
from fastapi import APIRouter, Request, Response
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError

from service.deps import SettingsDep
from service.errors import BadInput
from service.runtime import Runtime
from service.schemas import PredictBatchRequest, PredictBatchResponse, PredictRequest, PredictResponse

router = APIRouter(tags=["predict"])

# The hot path. Each choice below is measured in docs/BENCHMARKS.md:
# - async: a few microseconds of numpy and no I/O, so it runs on the event loop rather than paying
#   a thread-pool hop;
# - the body is validated by pydantic straight from the JSON bytes (same model, same rules, same
#   422s), not through FastAPI's body parameter, which first decodes it with `json` and then walks
#   its dependency machinery; `openapi_extra` documents the body instead;
# - the runtime comes from the app state, not through RuntimeDep: resolving a dependency costs about
#   as much again;
# - the answer is encoded here and returned as a Response, which skips re-validating it against
#   the response model (`response_model` still documents it).


def _body(model: type[BaseModel]) -> dict:
    return {"requestBody": {"required": True, "content": {"application/json": {"schema": model.model_json_schema()}}}}


async def _parse(request: Request, model: type[BaseModel]):
    try:
        return model.model_validate_json(await request.body())
    except ValidationError as e:
        # The same shape as FastAPI's own body errors: locations start at "body".
        errors = [{**err, "loc": ("body", *err["loc"])} for err in e.errors(include_url=False, include_input=False)]
        raise RequestValidationError(errors) from None


@router.post(
    "/predict",
    response_model=PredictResponse,
    responses={404: {}, 409: {}, 422: {}},
    openapi_extra=_body(PredictRequest),
)
async def predict(request: Request):
    """Next position of the user's handle for one state, from their stored embedding."""
    body = await _parse(request, PredictRequest)
    runtime: Runtime = request.app.state.runtime
    nxt, user = runtime.predict_one(body.user_id, body.state, body.robot, body.human)
    return _answer(nxt, user)


@router.post(
    "/predict/batch",
    response_model=PredictBatchResponse,
    responses={404: {}, 409: {}, 422: {}},
    openapi_extra=_body(PredictBatchRequest),
)
async def predict_batch(request: Request, settings: SettingsDep):
    """The same for a list of rows; predictions come back in order."""
    body = await _parse(request, PredictBatchRequest)
    runtime: Runtime = request.app.state.runtime
    n = len(body.state)
    if not 1 <= n <= settings.max_batch:
        raise BadInput("state", f"needs 1 to {settings.max_batch} rows, got {n}")
    rows = {k: runtime.rows(k, getattr(body, k), k, n_rows=n) for k in ("state", "robot", "human")}
    nxt, user = runtime.predict(body.user_id, rows["state"], rows["robot"], rows["human"])
    return _answer(nxt, user)


def _answer(nxt, user) -> Response:
    body = {"next_human": nxt, "embedding_version": user.embedding_version, "model_version": user.model_version}
    return Response(orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY), media_type="application/json")

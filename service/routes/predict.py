from fastapi import APIRouter

from service.deps import RuntimeDep, SettingsDep
from service.errors import BadInput
from service.schemas import PredictBatchRequest, PredictBatchResponse, PredictRequest, PredictResponse

router = APIRouter(tags=["predict"])

# async: the work is a few microseconds of numpy with no I/O, so it runs on the event loop rather
# than paying a thread-pool hop (measured in docs/BENCHMARKS.md).


@router.post("/predict", response_model=PredictResponse, responses={404: {}, 409: {}, 422: {}})
async def predict(body: PredictRequest, runtime: RuntimeDep):
    """Next position of the user's handle for one state, from their stored embedding."""
    rows = {k: runtime.rows(k, getattr(body, k), k, single=True) for k in ("state", "robot", "human")}
    nxt, user = runtime.predict(body.user_id, rows["state"], rows["robot"], rows["human"])
    return PredictResponse(
        next_human=nxt.tolist(), embedding_version=user.embedding_version, model_version=user.model_version
    )


@router.post("/predict/batch", response_model=PredictBatchResponse, responses={404: {}, 409: {}, 422: {}})
async def predict_batch(body: PredictBatchRequest, runtime: RuntimeDep, settings: SettingsDep):
    """The same for a list of rows; predictions come back in order."""
    n = len(body.state)
    if not 1 <= n <= settings.max_batch:
        raise BadInput("state", f"needs 1 to {settings.max_batch} rows, got {n}")
    rows = {k: runtime.rows(k, getattr(body, k), k, n_rows=n) for k in ("state", "robot", "human")}
    nxt, user = runtime.predict(body.user_id, rows["state"], rows["robot"], rows["human"])
    return PredictBatchResponse(
        next_human=nxt.tolist(), embedding_version=user.embedding_version, model_version=user.model_version
    )

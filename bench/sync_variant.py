"""The service plus /predict_sync: /predict's work run in the thread pool, as FastAPI runs a sync
handler, to measure which handler style the hot path should use."""

from fastapi import Request
from starlette.concurrency import run_in_threadpool

from service.app import create_app
from service.routes.predict import _answer, _parse
from service.schemas import PredictRequest, PredictResponse

app = create_app()


@app.post("/predict_sync", response_model=PredictResponse)
async def predict_sync(request: Request):
    body = await _parse(request, PredictRequest)
    predict_one = request.app.state.runtime.predict_one
    nxt, user = await run_in_threadpool(predict_one, body.user_id, body.state, body.robot, body.human)
    return _answer(nxt, user)

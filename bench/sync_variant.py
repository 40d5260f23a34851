"""The service plus /predict_sync: /predict's work run in the thread pool, as FastAPI runs a sync
handler, to measure which handler style the hot path should use."""

from fastapi import APIRouter, Request
from starlette.concurrency import run_in_threadpool

from service.app import create_app
from service.routes.predict import answer
from service.routes.raw import RawRoute, parse_body
from service.schemas import PredictRequest

app = create_app()
router = APIRouter(route_class=RawRoute)


@router.post("/predict_sync")
async def predict_sync(request: Request):
    body = await parse_body(request, PredictRequest)
    predict_one = request.app.state.runtime.predict_one
    nxt, user = await run_in_threadpool(predict_one, body.user_id, body.state, body.robot, body.human)
    return answer(nxt, user)


app.include_router(router)

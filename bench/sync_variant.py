"""The service plus /predict_sync: /predict's work run in the thread pool, as FastAPI runs a sync
handler, to measure which handler style the hot path should use."""

from fastapi import APIRouter, Request
from starlette.concurrency import run_in_threadpool

from service.app import create_app
from service.http.access import allowed
from service.http.inputs import parse_body
from service.http.raw import RawRoute
from service.http.routes.predict import answer
from service.http.schemas import PredictRequest
from service.http.services import services

app = create_app()
router = APIRouter(route_class=RawRoute)


@router.post("/predict_sync", **allowed("robot"))
async def predict_sync(request: Request):
    body = await parse_body(request, PredictRequest)
    svc = services(request)
    x = svc.contract.row(body.state, body.robot, body.human)
    nxt, user = await run_in_threadpool(svc.runtime.predict_row, body.user_id, x)
    return answer(nxt, user)


app.include_router(router)

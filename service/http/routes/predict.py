import orjson
from fastapi import APIRouter, Request, Response
from starlette.concurrency import run_in_threadpool

from service.domain.forecasting import forecast_for
from service.domain.runtime import Runtime
from service.http import tasks
from service.http.access import allowed
from service.http.inputs import batch_body, documented_body, horizon_body, parse_body
from service.http.observe import note_user
from service.http.raw import RawRoute
from service.http.schemas import (
    PredictBatchRequest,
    PredictBatchResponse,
    PredictHorizonRequest,
    PredictHorizonResponse,
    PredictRequest,
    PredictResponse,
)
from service.http.services import services

# The hot path; each choice is measured in docs/BENCHMARKS.md. The handlers are async: a few
# microseconds of numpy and no I/O, so they run on the event loop rather than paying a thread-pool
# hop. They are RawRoutes: the services come from `services(request)` rather than through
# dependency aliases, the role check is RawRoute's own, and the answer is encoded here (orjson)
# rather than re-validated against the response model, which only documents it.
router = APIRouter(tags=["predict"], route_class=RawRoute)
ERRORS = (404, 409, 413, 415)
BATCH_ERRORS = (*ERRORS, 503)  # a large body waits for the adapt processes, which may be full or restarting
# Batch bodies over this many bytes are parsed by an adapt process and predicted in a thread (numpy
# releases the interpreter lock): parsing 1 MiB of JSON holds it for ~15 ms, which no robot
# sharing the event loop should wait for.
INLINE_BYTES = 64 * 1024
INLINE_ROWS = 256


@router.post("/predict", response_model=PredictResponse, **allowed("robot", documented_body(PredictRequest), ERRORS))
async def predict(request: Request) -> Response:
    """Next position of the user's handle for one state, from their stored embedding."""
    body = await parse_body(request, PredictRequest)
    note_user(request, body.user_id)
    svc = services(request)
    contract, runtime = svc.contract, svc.runtime
    x = contract.row(body.state, body.robot, body.human)
    nxt, user = runtime.predict_row(body.user_id, x, contract.recent(body.recent))
    return answer(nxt, user)


@router.post(
    "/predict/batch",
    response_model=PredictBatchResponse,
    **allowed("robot", documented_body(PredictBatchRequest), BATCH_ERRORS),
)
async def predict_batch(request: Request) -> Response:
    """The same for a list of rows; predictions come back in order."""
    raw, content_type, svc = await request.body(), request.headers.get("content-type", ""), services(request)
    if len(raw) <= INLINE_BYTES:
        user_id, rows, recent = batch_body(svc.contract, content_type, raw)
    else:
        user_id, rows, recent = await svc.offload.run(tasks.batch, raw, content_type)
    note_user(request, user_id)
    runtime: Runtime = svc.runtime
    if len(rows) <= INLINE_ROWS:
        nxt, user = runtime.predict_steps(user_id, rows, recent)
    else:
        nxt, user = await run_in_threadpool(runtime.predict_steps, user_id, rows, recent)
    return answer(nxt, user)


@router.post(
    "/predict/horizon",
    response_model=PredictHorizonResponse,
    **allowed("robot", documented_body(PredictHorizonRequest), (*BATCH_ERRORS, 501)),
)
async def predict_horizon(request: Request) -> Response:
    """Where the person's hand will be over the next T steps under the robot's plan (or under each
    of K plans), with a region at each step: the plan forecaster (trained on what a planner asks:
    segments and counterfactual pairs of plans; it reads `reference[0]` too), or for a person it does
    not read, their answering model rolled out. Positions in the units of `human`; they stay inside
    the walls of the forecaster's training (docs/OPERATIONS.md, "Forecasts over a horizon")."""
    raw, content_type, svc = await request.body(), request.headers.get("content-type", ""), services(request)
    # Off the event loop, unlike /predict: a large body is parsed in an adapt process (one pydantic
    # call on 180 KB holds the interpreter lock for milliseconds, in any thread of this one), the
    # rollout runs, and its K × T rows are written as JSON, in a process of its own
    # (service/domain/forecasting.py; docs/BENCHMARKS.md, "Does a forecast make a robot wait?").
    if len(raw) <= INLINE_BYTES:
        user_id, x, recent, reference, gains, single = horizon_body(svc.contract, content_type, raw)
    else:
        user_id, x, recent, reference, gains, single = await svc.offload.run(tasks.horizon, raw, content_type)
    note_user(request, user_id)
    cached, fed = svc.runtime.cached(user_id), recent is not None
    rolled, user, version = await forecast_for(
        svc.runtime, svc.rollouts, cached, fed, x, recent, reference, gains, single
    )
    head = orjson.dumps(
        {"embedding_version": user.embedding_version, "model_version": version, "region": rolled.region},
        option=orjson.OPT_SERIALIZE_NUMPY,
    )
    return Response(head[:-1] + b"," + rolled.json_members + b"}", media_type="application/json")


def answer(nxt, user) -> Response:
    body = {
        "next_human": nxt,
        "embedding_version": user.embedding_version,
        "model_version": user.model_version,
        "region": user.region,
    }
    return Response(orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY), media_type="application/json")

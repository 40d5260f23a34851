"""The Open Inference Protocol's routes (KServe's v2 protocol), on the predict plane: a door onto the
use cases of /predict/batch and /predict/horizon, with their roles, limits, checks and log lines,
never a second implementation. The codec is service/http/oip.py; docs/OPERATIONS.md ("The Open
Inference Protocol") documents the models:

- `fastadapt`: rows in time order, as /predict/batch: inputs `state` [N, ds], `robot` [N, dr],
  `human` [N, dh], and optionally `recent_state`, `recent_robot`, `recent_human` [M, ·] (the rows
  before them: `recent`); output `next_human` [N, dh].
- `fastadapt-forecast` (where the server forecasts), as /predict/horizon: `state`, `robot`, `human`
  [1, ·], `reference` [K, T, dh], `gains` [K, 3] (stiffness, damping, force limit), optionally the
  `recent_*` rows; outputs `positions` and `velocities` [K, T, dh] and, where the plan forecaster
  answers, `region_radius` [T] (the region of each step, at the parameter `region_level`).

The person is the request parameter `user_id`. The answer's parameters carry `embedding_version`
and, where the answering model has a calibration, the region (`region_level`, `region_radius`).
"""

import numpy as np
import orjson
from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from models.contract import INPUTS
from service.domain.forecasting import forecast_for
from service.errors import BadInput, NotFound
from service.http import oip, tasks
from service.http.access import allowed, open_to_all
from service.http.inputs import InputContract, documented_body
from service.http.observe import note_user
from service.http.raw import RawRoute
from service.http.routes.health import not_ready
from service.http.routes.predict import INLINE_BYTES, INLINE_ROWS
from service.http.services import Services, services

router = APIRouter(tags=["open inference protocol"], route_class=RawRoute)
NEXT, FORECAST = "fastadapt", "fastadapt-forecast"
RECENT = ("recent_state", "recent_robot", "recent_human")
INFER_ERRORS = (404, 409, 413, 415, 501)
# The body: the JSON form (binary tensors follow a JSON header of this form); the answer: JSON, or
# octet-stream where binary outputs were asked for.
INFER_DOC = {
    **documented_body(oip.InferRequest),
    "responses": {"200": {"content": {"application/json": {}, "application/octet-stream": {}}}},
}


def _json(body: dict, status: int = 200) -> Response:
    return Response(orjson.dumps(body), status_code=status, media_type="application/json")


@router.get("/v2", **open_to_all())
async def server_metadata(request: Request) -> Response:
    return _json({"name": "fastadapt", "version": request.app.version, "extensions": ["binary_tensor_data"]})


@router.get("/v2/health/live", **open_to_all())
async def server_live(request: Request) -> Response:
    return _json({"live": True})


@router.get("/v2/health/ready", **open_to_all(), responses={503: {"description": "not ready; `error` says why"}})
async def server_ready(request: Request) -> Response:
    svc = services(request)
    reason = await run_in_threadpool(_not_ready, svc)
    return _json({"ready": True}) if reason is None else JSONResponse({"ready": False, "error": reason}, 503)


def _not_ready(svc: Services) -> str | None:
    with svc.read_sessions() as session:
        return not_ready(svc, session)


@router.get("/v2/models/{name}", **allowed("robot", errors=(404,), protocol=True))
@router.get("/v2/models/{name}/versions/{version}", **allowed("robot", errors=(404,), protocol=True))
async def model_metadata(request: Request) -> Response:
    svc = services(request)
    name, versions = _model(request, svc)
    dims = svc.contract.dims
    rows = [oip.tensor_meta(g, [-1, dims[g]]) for g in INPUTS]
    recent = [oip.tensor_meta(r, [-1, dims[g]]) for r, g in zip(RECENT, INPUTS, strict=True)]
    if name == NEXT:
        inputs, outputs = rows, [oip.tensor_meta("next_human", [-1, dims["human"]])]
    else:
        plans = [oip.tensor_meta("reference", [-1, -1, dims["human"]]), oip.tensor_meta("gains", [-1, 3])]
        inputs = [oip.tensor_meta(g, [1, dims[g]]) for g in INPUTS] + plans
        outputs = [oip.tensor_meta(o, [-1, -1, dims["human"]]) for o in ("positions", "velocities")]
        outputs.append(oip.tensor_meta("region_radius", [-1]))
    for tensor in recent:
        tensor["optional"] = True
    body = {"name": name, "versions": versions, "platform": "fastadapt", "inputs": inputs + recent, "outputs": outputs}
    return _json(body)


@router.get("/v2/models/{name}/ready", **allowed("robot", errors=(404,), protocol=True))
@router.get("/v2/models/{name}/versions/{version}/ready", **allowed("robot", errors=(404,), protocol=True))
async def model_ready(request: Request) -> Response:
    name, _ = _model(request, services(request))
    return _json({"name": name, "ready": True})  # a served model is loaded before the server starts


@router.post(
    "/v2/models/{name}/infer",
    **allowed("robot", INFER_DOC, INFER_ERRORS, protocol=True),
)
@router.post(
    "/v2/models/{name}/versions/{version}/infer",
    **allowed("robot", INFER_DOC, INFER_ERRORS, protocol=True),
)
async def infer(request: Request) -> Response:
    """/predict/batch (model `fastadapt`) or /predict/horizon (`fastadapt-forecast`) in the protocol's form."""
    svc = services(request)
    name, _ = _model(request, svc)
    raw = await request.body()
    media, header = request.headers.get("content-type", ""), request.headers.get(oip.HEADER_LENGTH)
    head = int(header) if header is not None and header.isdigit() else len(raw)
    if head <= INLINE_BYTES:
        inference = oip.parse(raw, media, header)
    else:  # a large JSON body is parsed in an adapt process, as /predict/batch's
        inference = await svc.offload.run(tasks.infer_body, raw, media, header)
    if name == FORECAST:
        return await _forecast(request, svc, inference)
    note_user(request, inference.user_id)
    rows, recent = _rows(svc.contract, inference.tensors, svc.contract.max_batch)
    runtime = svc.runtime
    if len(rows) == 1:  # /predict's path: the same answer, without the batch's window joining
        nxt, user = runtime.predict_row(inference.user_id, rows[0], recent)
        nxt = nxt[None]
    elif len(rows) <= INLINE_ROWS:
        nxt, user = runtime.predict_steps(inference.user_id, rows, recent)
    else:
        nxt, user = await run_in_threadpool(runtime.predict_steps, inference.user_id, rows, recent)
    return oip.answer(inference, NEXT, user.model_version, {"next_human": nxt}, _parameters(user))


async def _forecast(request: Request, svc: Services, inference: oip.Inference) -> Response:
    """As /predict/horizon: the rollout in its own process, the answer written in a thread."""
    note_user(request, inference.user_id)
    contract, runtime, tensors = svc.contract, svc.runtime, inference.tensors
    x, recent = _rows(contract, tensors, 1, ("reference", "gains"))
    reference, gains = contract.plan_tensors(tensors.get("reference"), tensors.get("gains"))
    cached = runtime.cached(inference.user_id)
    rolled, user, version = await forecast_for(
        runtime, svc.rollouts, cached, recent is not None, x[0], recent, reference, gains
    )
    outputs = {"positions": rolled.positions, "velocities": rolled.velocities}
    parameters = {"embedding_version": user.embedding_version}
    if rolled.region is not None:
        outputs["region_radius"] = rolled.region["radius"]
        parameters["region_level"] = rolled.region["level"]
    return await run_in_threadpool(oip.answer, inference, FORECAST, version, outputs, parameters)


def _parameters(user) -> dict:
    region = user.region
    extra = {} if region is None else {"region_level": region["level"], "region_radius": region["radius"]}
    return {"embedding_version": user.embedding_version, **extra}


def _model(request: Request, svc: Services) -> tuple[str, list[str]]:
    """The model a path names and its versions, or a 404 saying what is served."""
    runtime = svc.runtime
    served = {NEXT: [m.version for m in (runtime.model, runtime.window) if m is not None]}
    if runtime.kinematics is not None:
        served[FORECAST] = [runtime.horizon.version] if runtime.horizon is not None else served[NEXT]
    name, version = request.path_params["name"], request.path_params.get("version")
    if name not in served:
        raise NotFound(f"no model {name[:64]!r}: this server serves {', '.join(served)}")
    if version is not None and version not in served[name]:
        raise NotFound(f"model {name} has no version {version[:64]!r}: it has {', '.join(served[name])}")
    return name, served[name]


def _rows(contract: InputContract, tensors: dict, most: int, more: tuple[str, ...] = ()):
    """The request's input rows (1 to `most`) and its recent rows (or None), checked and joined."""
    unknown = next((n for n in tensors if n not in (*INPUTS, *RECENT, *more)), None)
    if unknown is not None:
        raise BadInput(f"inputs.{unknown[:64]}", f"not an input of this model: it takes {', '.join(INPUTS)}")
    missing = next((g for g in INPUTS if g not in tensors), None)
    if missing is not None:
        raise BadInput(f"inputs.{missing}", "a required input")
    n = len(tensors["state"]) if tensors["state"].ndim else 0
    if not 1 <= n <= most:
        raise BadInput("inputs.state", f"needs 1 to {most} rows, got {n}")
    rows = _joined(contract, [tensors[g] for g in INPUTS], INPUTS, n)
    sent = [r in tensors for r in RECENT]
    if not any(sent):
        return rows, None
    if not all(sent):
        raise BadInput("inputs.recent_state", "send recent_state, recent_robot and recent_human together")
    m = len(tensors["recent_state"]) if tensors["recent_state"].ndim else 0
    if m > contract.max_recent:
        raise BadInput("inputs.recent_state", f"at most {contract.max_recent} rows (a model reads its last window - 1)")
    return rows, _joined(contract, [tensors[r] for r in RECENT], RECENT, m)


def _joined(contract: InputContract, arrays: list[np.ndarray], names: tuple[str, ...], n: int) -> np.ndarray:
    """n rows of each group joined, checked against the joined bounds at once (as /predict's row)
    and, where one is out of range, group by group for the error that names it."""
    dims = contract.dims
    if (arrays[0].shape, arrays[1].shape, arrays[2].shape) != (
        (n, dims["state"]),
        (n, dims["robot"]),
        (n, dims["human"]),
    ):
        return np.concatenate([contract.rows(r, a, g, n) for r, a, g in zip(names, arrays, INPUTS, strict=True)], 1)
    rows = np.concatenate(arrays, 1)
    if not (np.abs(rows) <= contract.joined_bound).all():  # NaN fails this too
        for r, a, g in zip(names, arrays, INPUTS, strict=True):
            contract.check_range(r, g, a)
    return rows.astype(np.float32, copy=False)

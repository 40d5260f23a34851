from fastapi import APIRouter
from fastapi.responses import JSONResponse
from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from service.http.access import allowed, open_to_all
from service.http.deps import RuntimeDep, ServicesDep, SessionDep
from service.http.schemas import ForecasterInfo, HorizonInfo, ModelInfo, WindowModelInfo
from service.http.services import Services
from service.store import queries

router = APIRouter(tags=["health"])


@router.get("/healthz", **open_to_all())
async def healthz():
    return {"status": "alive"}


@router.get("/readyz", **open_to_all(), responses={503: {"description": "not ready; `reason` says why"}})
def readyz(svc: ServicesDep, runtime: RuntimeDep, session: SessionDep):
    """Ready when the model is loaded and the database answers with this code's schema. The reason
    for not being ready never carries the driver's message (it may name hosts and users)."""
    reason = not_ready(svc, session)
    if reason is not None:
        return _unready(reason)
    return {"status": "ready", "model_version": runtime.model.version}


def not_ready(svc: Services, session: Session) -> str | None:
    """Why this server is not ready, or None where it is (also the protocol's /v2/health/ready)."""
    try:
        session.execute(text("SELECT 1"))
    except SQLAlchemyError:
        return "the database does not answer"
    revision = queries.schema_revision(session)
    if revision != svc.schema_head:
        return f"the database schema is at {revision or 'nothing'}, not {svc.schema_head}"
    if not svc.feed.healthy:
        return "the change feed cannot read the database"
    if svc.offload.restarting:
        return "adapt processes restarting"
    return None


def _unready(reason: str) -> JSONResponse:
    return JSONResponse({"status": "unavailable", "reason": reason}, status_code=503)


# A robot reads it too: the limits, the window and the input bounds its requests must respect.
@router.get("/model", response_model=ModelInfo, **allowed(("robot", "dashboard")))
async def model_info(svc: ServicesDep, runtime: RuntimeDep):
    m, w = runtime.model, runtime.window
    return ModelInfo(
        model_version=m.version,
        method=m.info["method"],
        dims=m.dims,
        embedding_dim=m.embedding_dim,
        personal=m.personal,
        window=m.window,
        adaptation=m.adapt_cfg.to_dict(),
        target=m.norm.target,
        input_bounds=svc.contract.bounds,
        training=_training(m),
        calibration=m.info.get("calibration"),
        online=svc.settings.online,
        window_model=_info(w),
        horizon=None
        if runtime.kinematics is None
        else HorizonInfo(
            max_horizon=svc.contract.max_horizon,
            max_plans=svc.contract.max_plans,
            max_gains=list(svc.contract.max_gains),
            dt=runtime.kinematics.dt,
            model=_forecaster_info(runtime.horizon),
            base_model_version=runtime.horizon_base,
        ),
    )


def _info(m) -> WindowModelInfo | None:
    if m is None:
        return None
    return WindowModelInfo(
        model_version=m.version,
        method=m.info["method"],
        window=m.window,
        personal=m.personal,
        embedding_dim=m.embedding_dim,
        training=_training(m),
        calibration=m.info.get("calibration"),
    )


def _forecaster_info(f) -> ForecasterInfo | None:
    if f is None:
        return None
    return ForecasterInfo(
        model_version=f.version,
        method=f.info["method"],
        window=f.config.window,
        horizon=f.config.horizon,
        walls=f.stats.walls.tolist(),
        regions=f.regions,
        training={k: v for k, v in f.info.get("training", {}).items() if k != "log"},
    )


def _training(m) -> dict:
    """How it was trained, without the logs."""
    record = m.info.get("training") or {}
    return {k: v for k, v in record.items() if k not in ("validation_log", "log")}

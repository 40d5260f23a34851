from fastapi import APIRouter
from fastapi.responses import JSONResponse
from sqlalchemy import text

from service.deps import RuntimeDep, SessionDep
from service.schemas import ModelInfo

router = APIRouter(tags=["health"])


@router.get("/healthz")
async def healthz():
    return {"status": "alive"}


@router.get("/readyz")
def readyz(runtime: RuntimeDep, session: SessionDep):
    """Ready when the model is loaded and the database answers."""
    try:
        session.execute(text("SELECT 1"))
    except Exception as e:  # any driver error means not ready
        return JSONResponse({"status": "unavailable", "database": str(e)}, status_code=503)
    return {"status": "ready", "model_version": runtime.model.version}


@router.get("/model", response_model=ModelInfo)
async def model_info(runtime: RuntimeDep):
    m = runtime.model
    return ModelInfo(
        model_version=m.version,
        method=m.info["method"],
        dims=m.dims,
        embedding_dim=m.embedding_dim,
        adaptation=m.adapt_cfg.to_dict(),
        target=m.norm.target,
        training={k: v for k, v in m.info.get("training", {}).items() if k != "history"},
    )

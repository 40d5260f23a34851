"""Which routes a process serves. A deployment can run the robot-facing routes (the predict plane:
/predict, /predict/batch, /predict/stream, the Open Inference Protocol's /v2) in processes that
never do registration, re-adaptation or dashboard work, and the control routes (the control plane:
/adapt, users, readapt, audit, the dashboard) in others, on one store kept in step by the change
feed. Health, /model and /metrics are on both; `all` (the default) is one process that serves
everything.

A process answers a route of the other plane with 421 and says where it is served."""

from fastapi import APIRouter, FastAPI, Request, WebSocket
from fastapi.routing import APIRoute, APIWebSocketRoute
from starlette.routing import Route, WebSocketRoute

from service.errors import WrongPlane
from service.http.errors import error_response
from service.http.routes import adapt, audit, dashboard, health, oip, predict, quality, stream, users

# /predict first: routers are matched in order, and every router tried costs the hot path.
PREDICT: tuple[APIRouter, ...] = (predict.router, stream.router, oip.router)
CONTROL: tuple[APIRouter, ...] = (adapt.router, dashboard.router, users.router, audit.router)
BOTH: tuple[APIRouter, ...] = (health.router, quality.router)


def served(plane: str) -> tuple[tuple[APIRouter, ...], tuple[APIRouter, ...]]:
    """(the routers this plane serves, those it refuses)."""
    if plane == "predict":
        return PREDICT + BOTH, CONTROL
    if plane == "control":
        return CONTROL + BOTH, PREDICT
    return PREDICT + CONTROL + BOTH, ()


def refuse(app: FastAPI, routers: tuple[APIRouter, ...], plane: str, elsewhere: str | None) -> None:
    """Routes of the other plane, each answering 421 with where it is served instead."""
    other = "control" if plane == "predict" else "predict"
    where = f"the {other} plane" + (f" ({elsewhere})" if elsewhere else "")

    def refusal(method: str, path: str) -> WrongPlane:
        return WrongPlane(
            f"{method} {path} is served by {where}: this process serves the {plane} plane",
            plane=plane,
            **({"served_at": elsewhere} if elsewhere else {}),
        )

    def http(path: str):
        async def endpoint(request: Request):
            return error_response(refusal(request.method, path), path=request.url.path)

        return endpoint

    def ws(path: str):
        async def endpoint(websocket: WebSocket):
            await websocket.send_denial_response(error_response(refusal("GET", path)))

        return endpoint

    for router in routers:
        for r in router.routes:
            if isinstance(r, APIWebSocketRoute):
                app.router.routes.append(WebSocketRoute(r.path, ws(r.path)))
            elif isinstance(r, APIRoute):
                app.router.routes.append(
                    Route(r.path, http(r.path), methods=list(r.methods or ()), include_in_schema=False)
                )

"""The FastAPI application: `create_app` (the factory every server starts from) prepares the models
and the store (service/start/prepare.py), `build_app` puts the routes of its plane, the error
handlers and the middleware together, and its lifespan builds the services (service/start/server.py)."""

from collections.abc import AsyncIterator, Callable
from contextlib import AbstractAsyncContextManager, asynccontextmanager

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.middleware.trustedhost import TrustedHostMiddleware
from fastapi.openapi.utils import get_openapi
from fastapi.staticfiles import StaticFiles

from service.http import handlers, observe, planes
from service.http.access import SCHEME
from service.http.inputs import InputContract
from service.http.limits import BodyLimit, document_limits
from service.http.routes import dashboard, oip
from service.settings import Settings
from service.start import prepare, server

Lifespan = Callable[[FastAPI], AbstractAsyncContextManager[None]]
# What the OpenAPI document states of each body (InputContract.limit).
BODIES = {"/adapt": "adapt", "/predict": "row", "/predict/batch": "batch", "/predict/horizon": "row"}


def create_app(settings: Settings | None = None) -> FastAPI:
    """A server's app; a setting, checkpoint or store it cannot use ends it here with one line."""
    prepared = prepare.prepare(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.services = services = server.build(prepared)
        yield
        server.stop(services)

    return build_app(prepared.settings, prepared.contract, lifespan)


def _robots_first(route) -> bool:
    """The sort key that puts the robots' routes first: /predict's, then the protocol's infer."""
    path = getattr(route, "path", "")
    return not (path.startswith("/predict") or (path.startswith("/v2/models/") and path.endswith("/infer")))


def build_app(settings: Settings, contract: InputContract, lifespan: Lifespan | None = None) -> FastAPI:
    """The app without its start-up (what `fastadapt openapi` documents)."""
    app = FastAPI(
        title="fastadapt",
        version="0.1.0",
        summary="Next-position prediction for physical human-robot interaction, adapted to each user.",
        lifespan=lifespan,
        redirect_slashes=False,  # a redirect would be built from the client-chosen Host header
        docs_url=None,  # Swagger UI and ReDoc load from a CDN; the contract is /openapi.json
        redoc_url=None,
        # FastAPI's OpenTelemetry hooks look up providers on every request (~10 µs of /predict);
        # the service exports its own Prometheus metrics.
        telemetry={"tracing": False, "metrics": False, "logs": False, "operation_spans": False},
    )
    observe.withhold_queries()
    serves, refuses = planes.served(settings.plane)
    if dashboard.router in serves:
        static = dashboard.WithPageHeaders(StaticFiles(directory=dashboard.PAGE))
        app.mount("/dashboard/static", static, name="dashboard-static")
    handlers.install(app)
    # The routes themselves, not include_router's wrapper of each router: every router tried costs
    # the hot path a match, and the robots' routes go first (before FastAPI's /openapi.json).
    routers = [*serves, observe.metrics_router(settings.resolved_metrics_role())] if settings.metrics else serves
    for r in routers:
        app.router.routes.extend(r.routes)
    planes.refuse(app, refuses, settings.plane, settings.plane_elsewhere_url)
    app.router.routes.sort(key=_robots_first)
    limits = {
        "/adapt": settings.max_body_bytes,
        "/predict/batch": settings.max_batch_body_bytes,
        "/predict/horizon": settings.max_horizon_body_bytes or contract.horizon_body_bytes,
        # The Open Inference Protocol's models (a prefix: their infer routes), as the routes they serve.
        "/v2/models/": settings.max_batch_body_bytes,
        f"/v2/models/{oip.FORECAST}/": settings.max_horizon_body_bytes or contract.horizon_body_bytes,
    }
    app.add_middleware(BodyLimit, limits=limits, default=settings.max_predict_body_bytes)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Authorization", "Content-Type", "Idempotency-Key", "X-Request-ID"],
        )
    if settings.trusted_hosts != ["*"]:
        app.add_middleware(TrustedHostMiddleware, allowed_hosts=settings.trusted_hosts)
    # Outermost: it ids every answer (413s included), with or without metrics and logs.
    app.add_middleware(observe.Observe, metrics=settings.metrics, json_log=settings.log_json)

    def openapi() -> dict:
        if app.openapi_schema is None:
            spec = get_openapi(title=app.title, version=app.version, summary=app.summary, routes=app.routes)
            spec.setdefault("components", {})["securitySchemes"] = {
                SCHEME: {"type": "http", "scheme": "bearer", "description": "an API key; x-roles lists who may call"}
            }
            spec = contract.document(spec, BODIES)
            app.openapi_schema = document_limits(spec, limits, settings.max_predict_body_bytes)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]  # FastAPI's documented way to extend its document
    return app

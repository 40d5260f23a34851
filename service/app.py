"""The FastAPI application: start-up loads the model once, migrates the store, loads the keys and
the cache, and starts the change feed that keeps them in step with other processes."""

import gc
import json
import logging
import os
import sys
import time
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.middleware.trustedhost import TrustedHostMiddleware
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from sqlalchemy.exc import DisconnectionError, InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout
from starlette.exceptions import HTTPException
from starlette.routing import Match

from models.api import Model
from service import observe, planes, store, workers
from service.access import ROLES, SCHEME, KeyRing
from service.db import make_engine, session_factory
from service.embedding_space import SpaceCache
from service.errors import ServiceError, StoreUnavailable, handle, validation_body
from service.feed import ChangeFeed, pruner
from service.inputs import InputContract
from service.migrate import head_revision, upgrade_to_head
from service.routes import dashboard
from service.runtime import Runtime
from service.settings import Settings

log = logging.getLogger("fastadapt")
STORE_DOWN = (OperationalError, InterfaceError, DisconnectionError, PoolTimeout)
SWITCH_INTERVAL_S = 0.0005
METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")
BODIES = {"/adapt": "adapt", "/predict": "row", "/predict/batch": "batch"}  # what the OpenAPI document states


class BodyLimit:
    """Answer 413 to a body over its route's limit, by its Content-Length or, for a chunked body,
    as it streams in."""

    def __init__(self, app, limits: dict[str, int], default: int):
        self.app, self.limits, self.default = app, limits, default

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        max_bytes = self.limits.get(scope["path"], self.default)
        length = None
        for k, v in scope["headers"]:
            if k == b"content-length":
                length = v
                break
        if length is not None and length.isdigit():
            if int(length) > max_bytes:
                return await self._reject(send, max_bytes)
            return await self.app(scope, receive, send)  # the server reads no more than Content-Length
        seen = 0

        async def limited_receive():
            nonlocal seen
            message = await receive()
            seen += len(message.get("body", b""))
            if seen > max_bytes:
                raise _TooLarge
            return message

        try:
            await self.app(scope, limited_receive, send)
        except _TooLarge:
            await self._reject(send, max_bytes)

    async def _reject(self, send, max_bytes: int):
        response = JSONResponse(
            {"error": "body_too_large", "message": f"request body over {max_bytes} bytes: send fewer rows"},
            status_code=413,
        )
        await response({"type": "http"}, None, send)


class _TooLarge(Exception):
    pass


async def _validation_error(_request, exc: RequestValidationError):
    return JSONResponse(validation_body(exc.errors()), status_code=422)


async def _http_error(request: Request, exc: HTTPException):
    """The router's own 404 and 405 in the documented {error, message} form; a 405's Allow header
    lists the methods of every route on the path, not only of the first one matched."""
    headers = dict(exc.headers or {})
    if exc.status_code == 405:
        routes = request.app.router.routes
        methods = [
            m for m in METHODS if any(r.matches({**request.scope, "method": m})[0] == Match.FULL for r in routes)
        ]
        headers["Allow"] = ", ".join(methods)
        body = {
            "error": "method_not_allowed",
            "message": f"{request.method} is not allowed here: use {headers['Allow']}",
        }
    elif exc.status_code == 404:
        body = {"error": "not_found", "message": f"no route {request.method} {request.url.path}"}
    else:
        body = {"error": "http_error", "message": str(exc.detail)}
    return JSONResponse(body, status_code=exc.status_code, headers=headers)


async def _store_down(request: Request, exc: Exception):
    observe.STORE_ERRORS.labels("request").inc()
    log.warning(
        "store unavailable on %s %s (%s), request %s",
        request.method,
        request.url.path,
        type(exc).__name__,
        observe.request_id(request),
    )
    return await handle(request, StoreUnavailable())


async def _unexpected(request: Request, exc: Exception):
    log.error("unexpected %s on %s, request %s", type(exc).__name__, request.url.path, observe.request_id(request))
    body = {"error": "internal", "message": "unexpected server error", "request_id": observe.request_id(request)}
    return JSONResponse(body, status_code=500)


def _every(seconds: float, fn):
    """fn, at most once per `seconds`."""
    last = [0.0]

    def call():
        now = time.monotonic()
        if now - last[0] >= seconds:
            last[0] = now
            fn()

    return call


def document_limits(spec: dict, limits: dict[str, int], default: int) -> dict:
    """Each operation with a body states its limit (`x-max-body-bytes`; over it, 413)."""
    for path, operations in spec["paths"].items():
        for operation in operations.values():
            if "requestBody" in operation:
                operation["x-max-body-bytes"] = limits.get(path, default)
    return spec


def write_key_file(path: Path, keys: dict[str, str]) -> None:
    """The first start's keys, readable by the owner only (the file is written whole or not at all)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        json.dump(keys, f, indent=2)
    os.chmod(tmp, 0o600)
    os.replace(tmp, path)


def realtime(priority: int) -> None:
    """Run this thread, the event loop's, in the real-time class: the kernel then hands it a core as
    soon as a message arrives instead of after another task's time slice. RESET_ON_FORK keeps
    every thread and process started later (adapt processes, the thread pool) in the normal class."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except PermissionError:
        raise RuntimeError(
            f"FASTADAPT_REALTIME_PRIORITY={priority} needs CAP_SYS_NICE (root, or setcap cap_sys_nice on python)"
        ) from None


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    contract = InputContract.of_checkpoint(settings.checkpoint, settings)  # the weights load at start-up

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if os.environ.get(workers.SUPERVISOR) == str(os.getppid()):  # a worker of `serve --workers N`
            workers.die_with(os.getppid())
        engine = make_engine(
            settings.database_url, settings.db_pool_size, settings.db_pool_timeout_s, settings.db_connect_timeout_s
        )
        upgrade_to_head(engine)
        runtime = Runtime(Model(settings.checkpoint), settings.torch_threads, settings.blas_threads)
        app.state.runtime, app.state.engine = runtime, engine
        app.state.read_sessions = session_factory(engine)
        app.state.write_sessions = session_factory(engine, write=True)
        app.state.keys = KeyRing(enabled=settings.auth)
        if settings.auth:
            with app.state.write_sessions() as session:
                first = store.create_first_keys(session, ROLES, actor="first-start")
            if first:
                path = settings.resolved_key_file()
                write_key_file(path, first)
                log.warning("no API keys in the store: made one per role; they are in %s (mode 0600)", path)
        listen = engine.url.set(drivername="postgresql") if engine.dialect.name == "postgresql" else None
        listen_url = listen.render_as_string(hide_password=False) if listen is not None else None
        gauges = _every(5.0, lambda: observe.update_gauges(runtime))
        prune = _every(settings.prune_interval_s, pruner(app.state.write_sessions, settings))
        feed = ChangeFeed(
            engine,
            app.state.read_sessions,
            runtime,
            app.state.keys,
            settings.sync_interval_s,
            listen_url,
            # The predict plane writes nothing, not even housekeeping: the control plane prunes.
            on_sync=gauges if settings.plane == "predict" else lambda: (gauges(), prune()),
            on_error=observe.STORE_ERRORS.labels("change_feed").inc,
        )
        feed.load()
        observe.MODEL.labels(runtime.model.version, runtime.model.info["method"]).set(1)
        observe.update_gauges(runtime)
        feed.start()
        app.state.feed = feed
        app.state.embedding_space = SpaceCache(runtime, dashboard.map_json(runtime.model.version))
        app.state.workers = (
            workers.start(settings, settings.adapt_processes, adapts=settings.plane != "predict")
            if settings.adapt_processes
            else None
        )
        # A thread that holds the interpreter lock (a dashboard's query in the thread pool, the
        # feed, the adapt pool's pickling) keeps the event loop's thread waiting until the switch
        # interval ends: 5 ms by default, five ticks of a 1 kHz control loop.
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        # Everything loaded so far lives as long as the process. Freezing it keeps the collector's
        # full passes from walking torch's and the model's objects: they cost /adapt 150 ms spikes.
        gc.freeze()
        if settings.realtime_priority:
            realtime(settings.realtime_priority)
        yield
        if app.state.workers is not None:
            app.state.workers.shutdown(wait=True)
        feed.stop()
        engine.dispose()

    app = FastAPI(
        title="fastadapt",
        version="0.1.0",
        summary="Next-position prediction for physical human-robot interaction, adapted to each user.",
        lifespan=lifespan,
        docs_url=None,  # Swagger UI and ReDoc load from a CDN; the contract is /openapi.json
        redoc_url=None,
        # FastAPI's OpenTelemetry hooks look up providers on every request (~10 µs of /predict);
        # the service exports its own Prometheus metrics.
        telemetry={"tracing": False, "metrics": False, "logs": False, "operation_spans": False},
    )
    observe.withhold_queries()
    app.state.settings, app.state.contract, app.state.schema_head = settings, contract, head_revision()
    app.state.stream_origins = frozenset(settings.stream_origins) | frozenset(settings.cors_origins)
    serves, refuses = planes.served(settings.plane)
    if dashboard.router in serves:
        static = dashboard.WithPageHeaders(StaticFiles(directory=dashboard.PAGE))
        app.mount("/dashboard/static", static, name="dashboard-static")
    app.add_exception_handler(ServiceError, handle)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(HTTPException, _http_error)
    for exc in STORE_DOWN:
        app.add_exception_handler(exc, _store_down)
    app.add_exception_handler(Exception, _unexpected)
    # The routes themselves, not include_router's wrapper of each router: every router tried costs
    # the hot path a match, and the robots' routes go first (before FastAPI's /openapi.json).
    routers = [*serves, observe.metrics_router(settings.resolved_metrics_role())] if settings.metrics else serves
    for r in routers:
        app.router.routes.extend(r.routes)
    planes.refuse(app, refuses, settings.plane, settings.plane_elsewhere_url)
    app.router.routes.sort(key=lambda r: not getattr(r, "path", "").startswith("/predict"))
    limits = {"/adapt": settings.max_body_bytes, "/predict/batch": settings.max_batch_body_bytes}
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

    app.openapi = openapi
    return app

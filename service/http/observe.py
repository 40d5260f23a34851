"""Watching the service over HTTP: GET /metrics (the metrics are service/metrics.py's), a request id
on every answer, and one structured JSON log line per request when asked. Nothing here ever
records a key or support data."""

import itertools
import json
import logging
import os
import re
import secrets
import sys
import time
from collections.abc import Callable

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, REGISTRY, CollectorRegistry, generate_latest, multiprocess
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.http.access import allowed, open_to_all
from service.http.services import services
from service.metrics import request_series, update_gauges

access_log = logging.getLogger("fastadapt.access")
log = logging.getLogger("fastadapt")
_REQUEST_ID = re.compile(rb"^[A-Za-z0-9._:-]{1,128}$")
# New request ids: a random prefix per process and a counter. Unique, and with no system call per
# request (os.urandom cost /predict 26 µs on this machine).
_PREFIX, _COUNTER = secrets.token_hex(4).encode(), itertools.count()


def metrics_router(role: str | None) -> APIRouter:
    """GET /metrics, open or for `role` (FASTADAPT_METRICS_ROLE)."""
    router = APIRouter(tags=["metrics"])

    access = allowed(role) if role else open_to_all()
    access.setdefault("responses", {})[200] = {"content": {"text/plain": {}}, "description": "Prometheus text format"}

    @router.get("/metrics", response_class=Response, **access)
    async def metrics(request: Request) -> Response:
        """Prometheus metrics of every worker of this server."""
        svc = services(request)
        update_gauges(svc.runtime, svc.quality, svc.offload)
        if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
            registry = CollectorRegistry()
            multiprocess.MultiProcessCollector(registry)
        else:
            registry = REGISTRY
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)

    return router


def note_user(request: Request, user_id: str) -> None:
    """Name the person a request is about, for its log line."""
    request.scope.setdefault("state", {})["user_id"] = user_id


class Observe:
    """ASGI middleware: X-Request-ID (the caller's, if it sent a sane one, else a new one) on every
    answer, always; with `metrics` the latency histogram, with `json_log` one JSON line per request
    on stdout."""

    def __init__(self, app: ASGIApp, metrics: bool, json_log: bool):
        self.app, self.metrics, self.json_log = app, metrics, json_log
        self._series: dict[tuple, Callable[[float], None]] = {}
        if json_log and not access_log.handlers:
            handler = logging.StreamHandler(sys.stdout)
            handler.setFormatter(logging.Formatter("%(message)s"))
            access_log.addHandler(handler)
            access_log.setLevel(logging.INFO)
            access_log.propagate = False

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        rid = None
        for k, v in scope["headers"]:
            if k == b"x-request-id":
                rid = v if _REQUEST_ID.match(v) else None
                break
        rid = rid or b"%s%08x" % (_PREFIX, next(_COUNTER))
        scope.setdefault("state", {})["request_id"] = rid.decode()
        status = 500

        async def answer(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message["headers"] = [*message.get("headers", ()), (b"x-request-id", rid)]
            await send(message)

        try:
            await self.app(scope, receive, answer)
        finally:
            if self.metrics or self.json_log:
                self.record(scope, rid, status, time.perf_counter() - t0)

    def record(self, scope, rid: bytes, status: int, seconds: float) -> None:
        """The histogram and the log line, after the answer went out."""
        route = scope.get("route")
        path = getattr(route, "path", "unmatched")
        if self.metrics:
            key = (path, scope["method"], status)
            observe = self._series.get(key)
            if observe is None:  # a label lookup costs more than the observation: once a series
                observe = self._series[key] = request_series(*key)
            observe(seconds)
        if self.json_log:
            line = {
                "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime()) + "Z",
                "request_id": rid.decode(),
                "method": scope["method"],
                "route": path,
                "status": status,
                "duration_ms": round(seconds * 1e3, 3),
                "user_id": scope["state"].get("user_id") or scope.get("path_params", {}).get("user_id"),
            }
            access_log.info(json.dumps(line))


class WithholdQueries(logging.Filter):
    """Removes query strings from the server's own log lines (uvicorn logs each WebSocket upgrade
    and, with the access log, each request with its query): a client that puts a key in one, as
    a browser's WebSocket cannot send headers, must not get it written to a log."""

    # An argument is one field (a path with its query): all after its `?`. In a whole message, all
    # up to the next space: a request target has none, whatever quotes or apostrophes it holds.
    IN_ARGUMENT, IN_MESSAGE = re.compile(r"\?.*", re.DOTALL), re.compile(r"\?\S*")

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple):
            record.args = tuple(self.IN_ARGUMENT.sub("?…", a) if isinstance(a, str) else a for a in record.args)
        if isinstance(record.msg, str) and "?" in record.msg:
            record.msg = self.IN_MESSAGE.sub("?…", record.msg)
        return True


def withhold_queries() -> None:
    for name in ("uvicorn.error", "uvicorn.access"):
        logger = logging.getLogger(name)
        if not any(isinstance(f, WithholdQueries) for f in logger.filters):
            logger.addFilter(WithholdQueries())


def request_id(request: Request) -> str:
    return request.scope.get("state", {}).get("request_id", "-")

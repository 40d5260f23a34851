"""Watching the service: Prometheus metrics (the official client; its multiprocess mode under
`serve --workers N`), a request id on every answer, and one structured JSON log line per request
when asked. Nothing here ever records a key or support data."""

import bisect
import itertools
import json
import logging
import os
import re
import secrets
import sys
import time

from fastapi import APIRouter, Request, Response
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    REGISTRY,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
    multiprocess,
)
from prometheus_client.core import HistogramMetricFamily
from prometheus_client.utils import floatToGoString

from service.http.access import allowed, open_to_all

access_log = logging.getLogger("fastadapt.access")
log = logging.getLogger("fastadapt")
_REQUEST_ID = re.compile(rb"^[A-Za-z0-9._:-]{1,128}$")
# New request ids: a random prefix per process and a counter. Unique, and with no system call per
# request (os.urandom cost /predict 26 µs on this machine).
_PREFIX, _COUNTER = secrets.token_hex(4).encode(), itertools.count()

LATENCY_BUCKETS = (0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 10)
REQUEST_METRIC = ("fastadapt_request_duration_seconds", "Time to answer a request", ("route", "method", "status"))


class RequestLatencies:
    """The request histogram of a single-process server, kept as plain counts: the middleware
    observes on the event loop's one thread, so it needs none of the locks that made a
    `Histogram.observe` cost 3 µs (docs/BENCHMARKS.md). A collector, the client library's
    documented extension, exports them in the same histogram format. Under `--workers N`
    (PROMETHEUS_MULTIPROC_DIR) the library's own Histogram is used: only it writes the files that
    the multiprocess collector merges."""

    def __init__(self):
        self._bounds = [*LATENCY_BUCKETS, float("inf")]
        self._series: dict[tuple, list] = {}  # labels → [count per bucket..., sum]

    def child(self, route: str, method: str, status: int):
        counts = self._series.setdefault((route, method, str(status)), [0] * len(self._bounds) + [0.0])
        bounds, last = self._bounds, len(self._bounds)

        def observe(seconds: float) -> None:
            counts[bisect.bisect_left(bounds, seconds)] += 1
            counts[last] += seconds

        return observe

    def collect(self):
        name, doc, labels = REQUEST_METRIC
        family = HistogramMetricFamily(name, doc, labels=labels)
        for key, counts in list(self._series.items()):
            cumulative = itertools.accumulate(counts[:-1])
            buckets = [(floatToGoString(b), c) for b, c in zip(self._bounds, cumulative, strict=True)]
            family.add_metric(list(key), buckets, counts[-1])
        yield family


if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
    _official = Histogram(*REQUEST_METRIC[:2], REQUEST_METRIC[2], buckets=LATENCY_BUCKETS)

    def request_series(route: str, method: str, status: int):
        return _official.labels(route, method, str(status)).observe
else:
    _latencies = RequestLatencies()
    REGISTRY.register(_latencies)
    request_series = _latencies.child
ADAPT = Histogram(
    "fastadapt_adapt_duration_seconds", "Adaptation alone (UE initialization and SGD steps)", buckets=LATENCY_BUCKETS
)
SUPPORT_ROWS = Histogram(
    "fastadapt_support_rows",
    "Rows of the support sets adapted",
    buckets=(10, 50, 100, 200, 500, 1000, 2000, 5000, 10000),
)
PEOPLE = Gauge("fastadapt_people_cached", "People this process can serve", multiprocess_mode="max")
AGE = Gauge("fastadapt_embedding_age_seconds", "Age of the served embeddings", ["stat"], multiprocess_mode="max")
MODEL = Gauge(
    "fastadapt_model_info",
    "The models served (value 1); role: model, or window for the window model beside it",
    ["model_version", "method", "role"],
    multiprocess_mode="max",
)
STORE_ERRORS = Counter("fastadapt_store_errors_total", "Database errors", ["where"])
ADAPT_RESTARTS = Counter("fastadapt_adapt_process_restarts_total", "Adapt-process pools replaced", ["why"])
ADAPT_BUSY = Counter("fastadapt_adapt_queue_full_total", "Calls refused because the adapt queue was full")
STREAMS_REFUSED = Counter("fastadapt_streams_refused_total", "Streams refused: the key held its most already")
STREAMS_OPEN = Gauge("fastadapt_streams_open", "Open /predict/stream connections", multiprocess_mode="livesum")
STREAMS_DROPPED = Counter("fastadapt_streams_dropped_total", "Streams dropped because the client stopped reading")
LIVE_ROWS = Counter("fastadapt_live_rows_scored_total", "Stream rows scored against the position that followed")
LIVE_RATIO = Histogram(
    "fastadapt_live_mse_ratio",
    "A person's live MSE over their support MSE, at each scored batch",
    buckets=(0.5, 1, 1.5, 2, 3, 5, 10, 30),
)
DRIFT_EVENTS = Counter("fastadapt_drift_events_total", "People entering or leaving drift", ["event"])
IN_DRIFT = Gauge("fastadapt_people_in_drift", "People in drift in this process", multiprocess_mode="livesum")


def update_gauges(runtime, quality=None) -> None:
    """The gauges of this process, from its cache (the feed thread and each scrape call it)."""
    PEOPLE.set(len(runtime))
    if quality is not None:
        IN_DRIFT.set(quality.in_drift())
    ages = runtime.embedding_ages()
    if len(ages):
        AGE.labels("oldest").set(float(ages.max()))
        AGE.labels("median").set(float(sorted(ages)[len(ages) // 2]))


def metrics_router(role: str | None) -> APIRouter:
    """GET /metrics, open or for `role` (FASTADAPT_METRICS_ROLE)."""
    router = APIRouter(tags=["metrics"])

    access = allowed(role) if role else open_to_all()
    access.setdefault("responses", {})[200] = {"content": {"text/plain": {}}, "description": "Prometheus text format"}

    @router.get("/metrics", response_class=Response, **access)
    async def metrics(request: Request) -> Response:
        """Prometheus metrics of every worker of this server."""
        update_gauges(request.app.state.runtime, request.app.state.quality)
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

    def __init__(self, app, metrics: bool, json_log: bool):
        self.app, self.metrics, self.json_log = app, metrics, json_log
        self._series: dict[tuple, object] = {}
        if json_log and not access_log.handlers:
            handler = logging.StreamHandler(sys.stdout)
            handler.setFormatter(logging.Formatter("%(message)s"))
            access_log.addHandler(handler)
            access_log.setLevel(logging.INFO)
            access_log.propagate = False

    async def __call__(self, scope, receive, send):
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

        async def answer(message):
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
            access_log.info(
                json.dumps(
                    {
                        "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime()) + "Z",
                        "request_id": rid.decode(),
                        "method": scope["method"],
                        "route": path,
                        "status": status,
                        "duration_ms": round(seconds * 1e3, 3),
                        "user_id": scope["state"].get("user_id") or scope.get("path_params", {}).get("user_id"),
                    }
                )
            )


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

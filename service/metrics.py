"""The service's Prometheus metrics (the official client; its multiprocess mode under
`serve --workers N`), defined once below every layer, so the domain counts what it does and the
HTTP layer what it answers. Nothing here ever records a key or support data."""

import bisect
import itertools
import os

from prometheus_client import REGISTRY, Counter, Gauge, Histogram
from prometheus_client.core import HistogramMetricFamily
from prometheus_client.utils import floatToGoString

LATENCY_BUCKETS = (0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 10)
REQUEST_METRIC = ("fastadapt_request_duration_seconds", "Time to answer a request", ("route", "method", "status"))


class RequestLatencies:
    """The request histogram of a single-process server, kept as plain counts: the middleware
    observes on the event loop's one thread, so it needs none of the locks that made a
    `Histogram.observe` cost 3 µs (docs/BENCHMARKS.md). A collector, the client library's
    documented extension, exports them in the same histogram format. Under `--workers N`
    (PROMETHEUS_MULTIPROC_DIR) the library's own Histogram is used: only it writes the files that
    the multiprocess collector merges."""

    def __init__(self) -> None:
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
    "The models served (value 1); role: model, window for the window model beside it, horizon for the horizon model",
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
ADAPT_READY = Gauge(
    "fastadapt_adapt_pools_ready",
    "Adapt-process pools ready: active (1 while one takes calls), spare (1 while a warm spare waits)",
    ["pool"],
    multiprocess_mode="livemin",
)


def update_gauges(runtime, quality=None, offload=None) -> None:
    """The gauges of this process, from its cache (the feed thread and each scrape call it)."""
    PEOPLE.set(len(runtime))
    if offload is not None and offload.processes:
        ADAPT_READY.labels("active").set(offload.restarting is None)
        ADAPT_READY.labels("spare").set(offload.spare_ready)
    if quality is not None:
        IN_DRIFT.set(quality.in_drift())
    ages = runtime.embedding_ages()
    if len(ages):
        AGE.labels("oldest").set(float(ages.max()))
        AGE.labels("median").set(float(sorted(ages)[len(ages) // 2]))

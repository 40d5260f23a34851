"""The composition root of a server: `build` makes every object once, in the order they need each
other (no late binding), and returns the one typed `Services` the routes reach; `stop` ends them.
It is the app's lifespan (service/app.py); an adapt process starts through service/start/worker.py."""

import gc
import logging
import os
import sys
import time
from collections.abc import Callable

from sqlalchemy.orm import Session, sessionmaker

from service import metrics
from service.domain.access import KeyRing
from service.domain.drift_policy import DriftPolicy
from service.domain.embedding_space import SpaceCache
from service.domain.feed import ChangeFeed, pruner
from service.domain.forecasting import Forecaster, in_process
from service.domain.live_books import Books
from service.domain.offload import SUPERVISOR, Offload, die_with
from service.domain.quality import LiveQuality
from service.domain.runtime import Runtime
from service.domain.users import Readapting
from service.http.services import Services
from service.http.tasks import Context
from service.settings import Settings
from service.start import worker
from service.start.prepare import Prepared, realtime, write_key_file
from service.store import queries
from service.store.db import session_factory
from service.store.keys import FIRST_START, ROLES
from service.store.migrate import head_revision

log = logging.getLogger("fastadapt")
# A thread that holds the interpreter lock (a dashboard's query in the thread pool, the feed, the
# adapt pool's pickling) keeps the event loop's thread waiting until the switch interval ends:
# 5 ms by default, five ticks of a 1 kHz control loop.
SWITCH_INTERVAL_S = 0.0005


def build(prepared: Prepared) -> Services:
    """The lifespan's start: the cache, the keys, the adapt processes, re-adaptation, live quality
    and its drift policy, the change feed, the forecasts' processes."""
    settings, engine, contract = prepared.settings, prepared.engine, prepared.contract
    if os.environ.get(SUPERVISOR) == str(os.getppid()):  # a process of `serve --workers N`
        die_with(os.getppid())
    writes = settings.plane != "predict"  # the predict plane writes only its live summary
    runtime = Runtime(prepared.models, settings.torch_threads, settings.blas_threads)
    read_sessions, write_sessions = session_factory(engine), session_factory(engine, write=True)
    keys = KeyRing(enabled=settings.auth)
    if settings.auth and writes:
        _first_keys(write_sessions, settings)
    offload = _adapt_processes(settings, prepared, write_sessions if writes else None)
    readapting = Readapting(runtime, keys, read_sessions, write_sessions, offload, settings.min_support)
    policy = DriftPolicy(readapting, write_sessions, settings)
    quality = LiveQuality(runtime, settings.quality(), policy.on_drift, policy.on_scored, may_supply=keys.may_supply)
    quality.enabled = settings.live_quality
    publish = (settings.plane, settings.quality_publish_s, settings.quality_publish_people)
    books = Books(quality, read_sessions, write_sessions, *publish)
    feed = _feed(settings, engine, read_sessions, write_sessions, runtime, keys, quality, books)
    for role, model in (("model", runtime.model), ("window", runtime.window), ("horizon", runtime.horizon)):
        if model is not None:
            metrics.MODEL.labels(model.version, model.info["method"], role).set(1)
    metrics.update_gauges(runtime, quality)
    services = Services(
        settings=settings,
        contract=contract,
        schema_head=head_revision(),
        stream_origins=frozenset(settings.stream_origins) | frozenset(settings.cors_origins),
        runtime=runtime,
        engine=engine,
        read_sessions=read_sessions,
        write_sessions=write_sessions,
        keys=keys,
        quality=quality,
        books=books,
        feed=feed,
        embedding_space=SpaceCache(runtime, settings.map_points, settings.snapshot_interval_s),
        offload=offload,
        readapting=readapting,
        rollouts=_rollouts(settings, Forecaster.of(runtime, contract.bounds["human"])),
    )
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    # Everything loaded so far lives as long as the process. Freezing it keeps the collector's
    # full passes from walking torch's and the model's objects: they cost /adapt 150 ms spikes.
    gc.freeze()
    realtime(settings.realtime_priority, keep=True)
    return services


def stop(services: Services) -> None:
    services.offload.close()
    services.rollouts.close()
    services.feed.stop()
    services.engine.dispose()


def _adapt_processes(
    settings: Settings, prepared: Prepared, write_sessions: sessionmaker[Session] | None
) -> Offload[Context]:
    """The seam, its processes warmed (it returns once every one has started), or this process's
    threads with FASTADAPT_ADAPT_PROCESSES=0 (then the tasks share this server's objects)."""
    adapts = write_sessions is not None
    here = Context(settings, prepared.models if adapts else None, write_sessions, prepared.contract)
    return Offload(
        settings.adapt_processes,
        worker.adapt_process,
        (settings, prepared.contract, adapts, os.getpid()),
        here,
        settings.adapt_deadline_s,
        settings.adapt_queue_limit,
        on_restart=lambda why: metrics.ADAPT_RESTARTS.labels(why.split(" ")[1]).inc(),
        on_busy=metrics.ADAPT_BUSY.inc,
        spare=settings.adapt_spare,
    )


def _rollouts(settings: Settings, forecaster: Forecaster | None) -> Offload[Forecaster | None]:
    """The forecasts' seam (service/domain/forecasting.py): FASTADAPT_FORECAST_PROCESSES of their
    own, or with 0 (or nothing to forecast with) this process's threads."""
    if not settings.forecast_processes or forecaster is None:
        return Offload(0, context=forecaster)
    # No spare: a forecast is answered again from nothing stored, and the pool restarts in a second.
    return Offload(
        settings.forecast_processes,
        in_process,
        (forecaster, os.getpid(), settings.adapt_nice, settings.blas_threads),
        None,
        settings.adapt_deadline_s,
        settings.adapt_queue_limit,
        spare=False,
        name="forecast processes",
    )


def _first_keys(write_sessions: sessionmaker[Session], settings: Settings) -> None:
    with write_sessions() as session:
        first = queries.create_first_keys(session, ROLES, actor=FIRST_START)
    if first:
        path = settings.resolved_key_file()
        write_key_file(path, first)
        log.warning("no API keys in the store: made one per role; they are in %s (mode 0600)", path)


def _feed(settings, engine, read_sessions, write_sessions, runtime, keys, quality, books) -> ChangeFeed:
    listen = engine.url.set(drivername="postgresql") if engine.dialect.name == "postgresql" else None
    gauges = _every(5.0, lambda: metrics.update_gauges(runtime, quality))

    prune = _every(settings.prune_interval_s, pruner(write_sessions, settings))
    # The predict plane writes no housekeeping (only its live summary): the control plane prunes.
    writes = settings.plane != "predict"

    def on_sync() -> None:  # off the serving thread: the gauges, the live books' expiry and summary
        gauges()
        quality.expire()
        books.publish()
        if writes:
            prune()

    listen_url = listen.render_as_string(hide_password=False) if listen is not None else None
    on_error = metrics.STORE_ERRORS.labels("change_feed").inc
    feed = ChangeFeed(
        engine, read_sessions, runtime, keys, settings.sync_interval_s, listen_url, on_sync, on_error, quality.forget
    )
    feed.load()
    feed.start()
    return feed


def _every(seconds: float, fn: Callable[[], object]) -> Callable[[], None]:
    """fn, at most once per `seconds`."""
    last = [0.0]

    def call() -> None:
        now = time.monotonic()
        if now - last[0] >= seconds:
            last[0] = now
            fn()

    return call

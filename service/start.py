"""The one way a server starts, whoever starts it (`fastadapt serve`, `uvicorn --factory
service.app:create_app`, the processes of `serve --workers N`, the tests): `prepare` checks
everything that can be wrong before anything serves, and fails with one line; `start` and `stop`
are the app's lifespan."""

import gc
import json
import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from fastapi import FastAPI
from pydantic import ValidationError
from sqlalchemy import Engine, text
from sqlalchemy.exc import SQLAlchemyError

from models import planned
from models.api import Model
from models.contract import ContractError
from models.planned import PlanForecaster
from service import metrics
from service.domain import forecasting
from service.domain.access import KeyRing
from service.domain.drift_policy import DriftPolicy
from service.domain.embedding_space import SpaceCache
from service.domain.feed import ChangeFeed, pruner
from service.domain.live_books import Books
from service.domain.offload import SUPERVISOR, die_with
from service.domain.quality import LiveQuality
from service.domain.runtime import Models, Runtime
from service.http import adapt_processes
from service.http.routes import dashboard
from service.http.services import Services
from service.settings import Settings
from service.store import queries
from service.store.db import make_engine, session_factory
from service.store.keys import FIRST_START, ROLES
from service.store.migrate import head_revision, upgrade_to_head

log = logging.getLogger("fastadapt")
# A thread that holds the interpreter lock (a dashboard's query in the thread pool, the feed, the
# adapt pool's pickling) keeps the event loop's thread waiting until the switch interval ends:
# 5 ms by default, five ticks of a 1 kHz control loop.
SWITCH_INTERVAL_S = 0.0005


class StartupError(SystemExit):
    """A setting, argument, checkpoint or store that a server or command cannot use. Uncaught, it
    ends the process with its one line (Python prints a SystemExit's message), also inside
    uvicorn's factory call; `fastadapt` prints it and exits with 2."""

    def __init__(self, message: str):
        super().__init__(f"error: {message}")
        self.message = message

    def __str__(self) -> str:
        return self.message


@dataclass
class Prepared:
    settings: Settings
    models: Models
    engine: Engine


def load_settings(overrides: dict | None = None) -> Settings:
    """FASTADAPT_* settings (and overrides), or a StartupError naming each bad one by its variable."""
    try:
        return Settings(**(overrides or {}))
    except ValidationError as e:
        name = lambda err: "FASTADAPT_" + ("_".join(str(p) for p in err["loc"]).upper() or "SETTINGS")  # noqa: E731
        raise StartupError("; ".join(f"{name(err)}: {err['msg']}" for err in e.errors())) from None


def load_models(settings: Settings) -> Models:
    """The checkpoint and the window model beside it (FASTADAPT_WINDOW_CHECKPOINT), which must read
    a window, take the same rows and stand beside a model that reads none."""
    model = _load(settings.checkpoint, "FASTADAPT_CHECKPOINT")
    stem = settings.resolved_window_checkpoint(model.window)
    window = None
    if stem is not None:
        window = _load(stem, "FASTADAPT_WINDOW_CHECKPOINT")
        why = None
        if model.window > 1:
            why = f"the checkpoint reads a window itself (window {model.window}): set none"
        elif window.window == 1:
            why = f"{stem} reads no window (window 1)"
        elif window.dims != model.dims:
            why = f"{stem} takes rows of widths {window.dims}, the checkpoint {model.dims}"
        if why:
            raise StartupError(f"FASTADAPT_WINDOW_CHECKPOINT: {why}")
    return Models(model, window, _horizon_model(settings, model, window))


def _horizon_model(settings: Settings, model: Model, window: Model | None) -> PlanForecaster | None:
    """The plan forecaster (FASTADAPT_HORIZON_CHECKPOINT), served only beside the model whose
    person vectors it reads. `auto` leaves it out where that model is not served."""
    stem = settings.resolved_horizon_checkpoint()
    if stem is None:
        return None
    try:
        forecaster = planned.load(stem)
    except (ContractError, OSError) as e:  # a CheckpointError names the file
        if settings.horizon_checkpoint == "auto":
            log.info("no plan forecaster: %s", e)
            return None
        raise StartupError(f"FASTADAPT_HORIZON_CHECKPOINT: {e}") from None
    base = forecaster.base_version
    served = {m.version: m for m in (model, window) if m is not None}
    why = None
    if base not in served:
        why = f"{stem} reads the vectors of model {base}, which this server does not serve ({', '.join(served)})"
    elif served[base].personal != "bias" or served[base].embedding_dim != forecaster.config.person_dim:
        why = f"{stem} reads a person's bias offset of {forecaster.config.person_dim} numbers, which {base} has not"
    elif served[base].dims != model.dims:
        why = f"{stem} reads rows of other widths than this server's"
    if why and settings.horizon_checkpoint == "auto":
        log.info("no plan forecaster: %s", why)
        return None
    if why:
        raise StartupError(f"FASTADAPT_HORIZON_CHECKPOINT: {why}")
    return forecaster


def _load(stem, variable: str) -> Model:
    try:
        return Model(stem)
    except (ContractError, OSError) as e:  # a CheckpointError names the file
        raise StartupError(f"{variable}: {e}") from None


def open_store(settings: Settings, pool_size: int | None = None) -> Engine:
    """The store, reachable and migrated to this code's schema."""
    engine = make_engine(
        settings.database_url,
        pool_size or settings.db_pool_size,
        settings.db_pool_timeout_s,
        settings.db_connect_timeout_s,
    )
    try:
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        if settings.plane == "predict":
            await_schema(engine, settings.schema_wait_s)
        else:
            upgrade_to_head(engine)
    except SQLAlchemyError as e:
        engine.dispose()
        reason = str(e.orig if getattr(e, "orig", None) is not None else e).splitlines()[0][:200]
        raise StartupError(f"FASTADAPT_DATABASE_URL: cannot open the database ({type(e).__name__}: {reason})") from None
    return engine


def await_schema(engine: Engine, wait_s: float) -> None:
    """The predict plane reads the schema and never writes it: it waits up to `wait_s` for the
    store to be at this code's head (a control plane migrating it), then refuses to start."""
    head, deadline = head_revision(), time.monotonic() + wait_s
    while True:
        with engine.connect() as conn:
            revision = (
                conn.execute(text("SELECT version_num FROM alembic_version")).scalar() if _has_schema(conn) else None
            )
        if revision == head:
            return
        if time.monotonic() >= deadline:
            engine.dispose()
            raise StartupError(
                f"FASTADAPT_PLANE=predict: the store's schema is at {revision or 'nothing'}, not {head}, after "
                f"{wait_s:g} s (FASTADAPT_SCHEMA_WAIT_S); the predict plane never migrates: start a control plane "
                "of this version on the store first"
            )
        time.sleep(0.5)


def _has_schema(conn) -> bool:
    from sqlalchemy import inspect

    return inspect(conn).has_table("alembic_version")


def check_realtime(priority: int) -> None:
    """The real-time class needs CAP_SYS_NICE: find out now rather than after loading everything."""
    if not priority:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except PermissionError:
        raise StartupError(
            f"FASTADAPT_REALTIME_PRIORITY={priority} needs CAP_SYS_NICE (root, or setcap cap_sys_nice on python)"
        ) from None


def prepare(settings: Settings | None = None) -> Prepared:
    settings = settings or load_settings()
    check_realtime(settings.realtime_priority)
    return Prepared(settings, load_models(settings), open_store(settings))


def preflight(settings: Settings) -> None:
    """`prepare`'s checks alone, for a supervisor whose worker processes prepare for themselves."""
    check_realtime(settings.realtime_priority)
    load_models(settings)
    open_store(settings, pool_size=1).dispose()


def start(app: FastAPI, prepared: Prepared) -> Services:
    """The lifespan's start: the cache, the keys, live quality, the change feed, the adapt
    processes; returns the services (also held by the app, where routes reach them)."""
    settings, engine = prepared.settings, prepared.engine
    if os.environ.get(SUPERVISOR) == str(os.getppid()):  # a process of `serve --workers N`
        die_with(os.getppid())
    runtime = Runtime(prepared.models, settings.torch_threads, settings.blas_threads)
    read_sessions, write_sessions = session_factory(engine), session_factory(engine, write=True)
    keys = KeyRing(enabled=settings.auth)
    if settings.auth and settings.plane != "predict":  # the predict plane writes only its live summary
        _first_keys(write_sessions, settings)
    offload = []  # the adapt processes start last; drift re-adaptation reaches them through this
    quality = _live_quality(settings, runtime, keys, write_sessions, lambda: offload[0])
    books = Books(
        quality,
        read_sessions,
        write_sessions,
        settings.plane,
        settings.quality_publish_s,
        settings.quality_publish_people,
    )
    feed = _feed(settings, engine, read_sessions, write_sessions, runtime, keys, quality, books)
    for role, model in (("model", runtime.model), ("window", runtime.window), ("horizon", runtime.horizon)):
        if model is not None:
            metrics.MODEL.labels(model.version, model.info["method"], role).set(1)
    metrics.update_gauges(runtime, quality)
    space = SpaceCache(
        runtime, dashboard.map_json(runtime.model.version, settings.map_points), settings.snapshot_interval_s
    )
    contract = app.state.contract
    offload.append(
        adapt_processes.start(
            settings,
            settings.plane != "predict",
            runtime.models,
            contract,
            write_sessions,
            on_restart=lambda why: metrics.ADAPT_RESTARTS.labels(why.split(" ")[1]).inc(),
            on_busy=metrics.ADAPT_BUSY.inc,
        )
    )
    rollouts = forecasting.start(runtime, settings, os.getpid(), contract.bounds["human"])
    services = Services(
        settings=settings,
        contract=contract,
        schema_head=app.state.schema_head,
        stream_origins=app.state.stream_origins,
        runtime=runtime,
        engine=engine,
        read_sessions=read_sessions,
        write_sessions=write_sessions,
        keys=keys,
        quality=quality,
        books=books,
        feed=feed,
        embedding_space=space,
        offload=offload[0],
        rollouts=rollouts,
    )
    app.state.services = services
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    # Everything loaded so far lives as long as the process. Freezing it keeps the collector's
    # full passes from walking torch's and the model's objects: they cost /adapt 150 ms spikes.
    gc.freeze()
    if settings.realtime_priority:
        realtime(settings.realtime_priority)
    return services


def stop(services: Services) -> None:
    services.offload.close()
    services.rollouts.close()
    services.feed.stop()
    services.engine.dispose()


def _first_keys(write_sessions, settings: Settings) -> None:
    with write_sessions() as session:
        first = queries.create_first_keys(session, ROLES, actor=FIRST_START)
    if first:
        path = settings.resolved_key_file()
        write_key_file(path, first)
        log.warning("no API keys in the store: made one per role; they are in %s (mode 0600)", path)


def _feed(settings: Settings, engine, read_sessions, write_sessions, runtime, keys, quality, books) -> ChangeFeed:
    listen = engine.url.set(drivername="postgresql") if engine.dialect.name == "postgresql" else None
    gauges = _every(5.0, lambda: metrics.update_gauges(runtime, quality))

    def live() -> None:  # the live books expire and publish here, off the serving thread
        quality.expire()
        books.publish()

    prune = _every(settings.prune_interval_s, pruner(write_sessions, settings))
    feed = ChangeFeed(
        engine,
        read_sessions,
        runtime,
        keys,
        settings.sync_interval_s,
        listen.render_as_string(hide_password=False) if listen is not None else None,
        # The predict plane writes no housekeeping (only its live summary): the control plane prunes.
        on_sync=(lambda: (gauges(), live())) if settings.plane == "predict" else lambda: (gauges(), live(), prune()),
        on_error=metrics.STORE_ERRORS.labels("change_feed").inc,
    )
    feed.load()
    feed.start()
    return feed


def _live_quality(settings: Settings, runtime: Runtime, keys, write_sessions, offload) -> LiveQuality:
    """Live quality, with what it does on drift (service/domain/drift_policy.py)."""
    policy = DriftPolicy(
        runtime,
        keys,
        write_sessions,
        settings,
        readapt=lambda user_id, actor, live: offload().run(adapt_processes.readapt, user_id, actor, live),
    )
    quality = LiveQuality(runtime, settings.quality(), policy.on_drift, policy.on_scored, may_supply=keys.may_supply)
    policy.quality = quality
    quality.enabled = settings.live_quality
    runtime.on_forget.append(quality.forget)
    return quality


def _every(seconds: float, fn):
    """fn, at most once per `seconds`."""
    last = [0.0]

    def call():
        now = time.monotonic()
        if now - last[0] >= seconds:
            last[0] = now
            fn()

    return call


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
        raise StartupError(
            f"FASTADAPT_REALTIME_PRIORITY={priority} needs CAP_SYS_NICE (root, or setcap cap_sys_nice on python)"
        ) from None

"""Preparing, whoever starts (`fastadapt serve`, `uvicorn --factory service.app:create_app`, the
processes of `serve --workers N`, an adapt process, the tests, the CLI): each function checks what
can be wrong before anything serves and fails with one line (`StartupError`)."""

import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

from pydantic import ValidationError
from sqlalchemy import Engine, inspect, text
from sqlalchemy.exc import SQLAlchemyError

from models import planned
from models.api import Model
from models.contract import ContractError
from models.planned import PlanForecaster
from service.domain.runtime import Models
from service.http.inputs import InputContract
from service.settings import Settings
from service.store.db import make_engine
from service.store.migrate import head_revision, upgrade_to_head

log = logging.getLogger("fastadapt")


class StartupError(SystemExit):
    """A setting, argument, checkpoint or store that a server or command cannot use. Uncaught, it
    ends the process with its one line (Python prints a SystemExit's message), also inside
    uvicorn's factory call; `fastadapt` prints it and exits with 2."""

    def __init__(self, message: str):
        super().__init__(f"error: {message}")
        self.message = message

    def __str__(self) -> str:
        return self.message


@dataclass(frozen=True)
class Prepared:
    settings: Settings
    models: Models
    contract: InputContract  # what a request body may hold, from the models served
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


def _load(stem: str | Path, variable: str) -> Model:
    try:
        return Model(stem)
    except (ContractError, OSError) as e:  # a CheckpointError names the file
        raise StartupError(f"{variable}: {e}") from None


def open_store(settings: Settings, pool_size: int | None = None) -> Engine:
    """The store, reachable and migrated to this code's schema."""
    pool = (pool_size or settings.db_pool_size, settings.db_pool_timeout_s, settings.db_connect_timeout_s)
    engine = make_engine(settings.database_url, *pool)
    try:
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        if settings.plane == "predict":
            await_schema(engine, settings.schema_wait_s)
        else:
            upgrade_to_head(engine)
    except SQLAlchemyError as e:
        engine.dispose()
        orig = getattr(e, "orig", None)
        reason = str(orig if orig is not None else e).splitlines()[0][:200]
        raise StartupError(f"FASTADAPT_DATABASE_URL: cannot open the database ({type(e).__name__}: {reason})") from None
    return engine


def await_schema(engine: Engine, wait_s: float) -> None:
    """The predict plane reads the schema and never writes it: it waits up to `wait_s` for the
    store to be at this code's head (a control plane migrating it), then refuses to start."""
    head, deadline = head_revision(), time.monotonic() + wait_s
    while True:
        with engine.connect() as conn:
            migrated = inspect(conn).has_table("alembic_version")
            revision = conn.execute(text("SELECT version_num FROM alembic_version")).scalar() if migrated else None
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


def realtime(priority: int, keep: bool = False) -> None:
    """Run this thread, the event loop's, in the real-time class (`keep`; else only find out now
    that it may, rather than after loading everything): the kernel then hands it a core as soon as
    a message arrives instead of after another task's time slice. RESET_ON_FORK keeps every
    thread and process started later (adapt processes, the thread pool) in the normal class."""
    if not priority:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
        if not keep:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except PermissionError:
        raise StartupError(
            f"FASTADAPT_REALTIME_PRIORITY={priority} needs CAP_SYS_NICE (root, or setcap cap_sys_nice on python)"
        ) from None


def prepare(settings: Settings | None = None) -> Prepared:
    """Everything a server needs before it builds its services (service/start/server.py)."""
    settings = settings or load_settings()
    realtime(settings.realtime_priority)
    models = load_models(settings)
    return Prepared(settings, models, InputContract.of(models, settings), open_store(settings))


def preflight(settings: Settings) -> None:
    """`prepare`'s checks alone, for a supervisor whose worker processes prepare for themselves."""
    realtime(settings.realtime_priority)
    load_models(settings)
    open_store(settings, pool_size=1).dispose()


def write_key_file(path: Path, keys: dict[str, str]) -> None:
    """The first start's keys, readable by the owner only (the file is written whole or not at all)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        json.dump(keys, f, indent=2)
    os.chmod(tmp, 0o600)
    os.replace(tmp, path)

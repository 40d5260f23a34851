"""The processes that do a request's heavy work off the serving interpreter: /adapt
(service/http/adapt_request.py), re-adaptations, and the parsing of large /predict/batch bodies.
Each has its own interpreter lock (and, where it adapts, its own model and store connection): on
the event loop, or even in a thread of the server, that work would stall every /predict and
stream message meanwhile.
Started with the server (spawned, so they share no state with it) and stopped after the requests
in flight."""

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor

_state: dict = {}
SUPERVISOR = "FA_SUPERVISOR_PID"  # set by `serve --workers N` for its worker processes


def die_with(parent: int) -> None:
    """End this process when the server ends, however it ends (kill -9 included): the kernel's
    parent-death signal, and a watchdog on the parent's pid in case the server died before that
    was set. Nothing of a server outlives it to hold the store or the memory: its adapt processes
    call this, and so do the processes of `serve --workers N` (on their supervisor)."""
    import ctypes
    import signal
    import threading
    import time

    libc = ctypes.CDLL(None, use_errno=True)
    if hasattr(libc, "prctl"):  # Linux; elsewhere the watchdog alone
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG

    def watch():
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="fastadapt-watchdog", daemon=True).start()


def _init(settings_fields: dict, adapts: bool, parent: int) -> None:
    from service.http.inputs import InputContract
    from service.settings import Settings

    die_with(parent)
    settings = Settings(**settings_fields)
    # Background work beside a control loop's predictions: where the cores are shared, the
    # scheduler should favour the serving process.
    os.nice(settings.adapt_nice)
    _state["contract"] = InputContract.of_checkpoint(settings.checkpoint, settings)
    if not adapts:  # a predict-plane server's workers only parse
        return
    import torch

    from models.api import Model
    from service.domain.runtime import Models
    from service.store.db import make_engine, session_factory

    torch.set_num_threads(settings.torch_threads)
    engine = make_engine(settings.database_url, 2, settings.db_pool_timeout_s, settings.db_connect_timeout_s)
    model = Model(settings.checkpoint)  # the server checked both models before it started this process
    window = settings.resolved_window_checkpoint(model.history)
    models = Models(model, Model(window) if window is not None else None)
    _state.update(models=models, sessions=session_factory(engine, write=True))
    _state.update(keep=settings.keep_versions, idem_ttl=settings.idempotency_ttl_s)


def _ready() -> bool:
    return "contract" in _state


def adapt(raw: bytes, content_type: str, idem_key: str | None, caller: tuple[str, str]):
    from service.http.adapt_request import adapt_request
    from service.store.keys import Caller

    s = _state
    return adapt_request(
        raw,
        content_type,
        idem_key,
        s["models"],
        s["contract"],
        s["sessions"],
        Caller(*caller),
        s["keep"],
        s["idem_ttl"],
    )


def readapt(user_id: str, caller: tuple[str, str], live: dict | None, version: int | None, min_rows: int):
    from service.domain.readapt import readapt_person
    from service.http.convert import embedding_json
    from service.store.keys import Caller

    s = _state
    return readapt_person(
        s["sessions"], s["models"], user_id, Caller(*caller), s["keep"], embedding_json, live, version, min_rows
    )


async def readapt_off_loop(state, user_id: str, caller, live: dict | None = None, version: int | None = None):
    """A re-adaptation in an adapt process (in a thread of this one without them): its torch and
    store work would otherwise hold this interpreter while robots wait."""
    import asyncio

    from starlette.concurrency import run_in_threadpool

    from service.domain.readapt import readapt_person
    from service.http.convert import embedding_json

    settings = state.settings
    if state.workers is not None:
        args = (user_id, (caller.name, caller.role), live, version, settings.min_support)
        return await asyncio.get_running_loop().run_in_executor(state.workers, readapt, *args)
    return await run_in_threadpool(
        readapt_person,
        state.write_sessions,
        state.runtime.models,
        user_id,
        caller,
        settings.keep_versions,
        embedding_json,
        live,
        version,
        settings.min_support,
    )


def batch(raw: bytes, content_type: str):
    """A /predict/batch body → (user id, rows, recent rows); its errors are raised as they are."""
    from service.http.inputs import batch_body

    return batch_body(_state["contract"], content_type, raw)


def start(settings, processes: int, adapts: bool) -> ProcessPoolExecutor:
    """The pool, warmed: it returns once every process has started."""
    pool = ProcessPoolExecutor(
        processes,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init,
        initargs=(settings.model_dump(), adapts, os.getpid()),
    )
    for f in [pool.submit(_ready) for _ in range(processes)]:
        f.result(timeout=120)
    return pool

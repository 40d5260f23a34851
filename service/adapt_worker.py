"""The processes that run /adapt (service.adapting), each with its own model, store connection and
interpreter lock. Started with the server (spawned, so they share no state with it) and stopped
after the requests in flight."""

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor

_state: dict = {}


def _init(settings_fields: dict) -> None:
    import torch

    from models.api import Model
    from service.db import make_engine, session_factory
    from service.inputs import InputContract
    from service.settings import Settings

    settings = Settings(**settings_fields)
    # Adaptation is background work beside a control loop's predictions: where the cores are
    # shared, the scheduler should favour the serving process.
    os.nice(settings.adapt_nice)
    torch.set_num_threads(settings.torch_threads)
    model = Model(settings.checkpoint)
    engine = make_engine(settings.database_url, 2, settings.db_pool_timeout_s, settings.db_connect_timeout_s)
    _state.update(
        model=model,
        contract=InputContract.of_checkpoint(settings.checkpoint, settings),
        sessions=session_factory(engine, write=True),
        keep=settings.keep_versions,
    )


def _ready() -> str:
    return _state["model"].version


def work(raw: bytes, content_type: str, idem_key: str | None, caller: tuple[str, str]):
    from service.access import Caller
    from service.adapting import adapt_request

    s = _state
    return adapt_request(
        raw, content_type, idem_key, s["model"], s["contract"], s["sessions"], Caller(*caller), s["keep"]
    )


def start(settings, processes: int) -> ProcessPoolExecutor:
    """The pool, warmed: it returns once every process has loaded the model."""
    pool = ProcessPoolExecutor(
        processes,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init,
        initargs=(settings.model_dump(),),
    )
    for f in [pool.submit(_ready) for _ in range(processes)]:
        f.result(timeout=120)
    return pool

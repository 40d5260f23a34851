"""What runs in the adapt processes (FASTADAPT_ADAPT_PROCESSES; behind the seam of
service/domain/offload.py): /adapt (service/http/adapt_request.py), re-adaptations, and the parsing
of large bodies (/predict/batch, /predict/horizon, a stream's forecast messages, the Open Inference
Protocol's). Each process has its own interpreter lock (and, where it adapts, its own model and
store connection): on the event loop, or even in a thread of the server, that work would stall
every /predict and stream message meanwhile.

The tasks read their context from `_context`: in a process, `initialize` builds it from the
settings; with no processes, `use_in_this_process` fills it with the server's own objects, and the
same tasks run in its threads."""

import os
from dataclasses import dataclass

from service.domain.offload import Offload, die_with


@dataclass
class Context:
    """What the tasks work with: the settings, the models (None where the processes only parse),
    the input contract and write sessions on the store."""

    settings: object = None
    models: object = None
    contract: object = None
    sessions: object = None


_context = Context()


def use_in_this_process(settings, models, contract, sessions) -> None:
    _context.settings, _context.models, _context.contract, _context.sessions = settings, models, contract, sessions


def initialize(settings_fields: dict, adapts: bool, parent: int) -> None:
    from service.http.inputs import InputContract
    from service.settings import Settings

    die_with(parent)
    settings = Settings(**settings_fields)
    # Background work beside a control loop's predictions: where the cores are shared, the
    # scheduler should favour the serving process.
    os.nice(settings.adapt_nice)
    contract = InputContract.of_checkpoint(settings.checkpoint, settings)
    if not adapts:  # a predict-plane server's processes only parse
        use_in_this_process(settings, None, contract, None)
        return
    import torch

    from models.api import Model
    from service.domain.runtime import Models
    from service.store.db import make_engine, session_factory

    torch.set_num_threads(settings.torch_threads)
    engine = make_engine(settings.database_url, 2, settings.db_pool_timeout_s, settings.db_connect_timeout_s)
    model = Model(settings.checkpoint)  # the server checked both models before it started this process
    window = settings.resolved_window_checkpoint(model.window)
    models = Models(model, Model(window) if window is not None else None)
    use_in_this_process(settings, models, contract, session_factory(engine, write=True))


def adapt(raw: bytes, content_type: str, idem_key: str | None, caller: tuple[str, str]):
    from service.http.adapt_request import adapt_request
    from service.store.keys import Caller

    return adapt_request(raw, content_type, idem_key, Caller(*caller), _context)


def readapt(user_id: str, caller: tuple[str, str], live=None):
    """POST /users/{id}/readapt's work (from the stored support, or `live`: a readapt.Live): the
    new version for the serving process's cache and its JSON answer, or (None, None) when the
    person is gone or changed meanwhile."""
    from service.domain.readapt import readapt as readapt_person
    from service.domain.runtime import NewVersion
    from service.http.convert import embedding_json
    from service.store.keys import Caller

    c = _context
    row = readapt_person(c.sessions, c.models, user_id, Caller(*caller), c.settings.keep_versions, live)
    return (None, None) if row is None else (NewVersion.of(row), embedding_json(row))


def batch(raw: bytes, content_type: str):
    """A /predict/batch body → (user id, rows, recent rows); its errors are raised as they are."""
    from service.http.inputs import batch_body

    return batch_body(_context.contract, content_type, raw)


def horizon(raw: bytes, content_type: str):
    """A /predict/horizon body → inputs.horizon_body's tuple; its errors are raised as they are."""
    from service.http.inputs import horizon_body

    return horizon_body(_context.contract, content_type, raw)


def stream_text(raw: bytes):
    """A large text message of the stream (a forecast's) → its row and plans (inputs.stream_text)."""
    from service.http.inputs import stream_text as parse

    return parse(_context.contract, raw)


def infer_body(raw: bytes, content_type: str, header_length: str | None):
    """An Open Inference Protocol body (service/http/oip.py) → its Inference; errors raised as they are."""
    from service.http.oip import parse

    return parse(raw, content_type, header_length)


def start(settings, adapts: bool, models, contract, sessions, on_restart, on_busy) -> Offload:
    """The seam, its processes warmed (it returns once every one has started), or this process's
    threads with FASTADAPT_ADAPT_PROCESSES=0."""
    if not settings.adapt_processes:
        use_in_this_process(settings, models, contract, sessions)
    return Offload(
        settings.adapt_processes,
        initialize,
        (settings.model_dump(), adapts, os.getpid()),
        settings.adapt_deadline_s,
        settings.adapt_queue_limit,
        on_restart,
        on_busy,
        settings.adapt_spare,
    )

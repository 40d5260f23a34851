"""An adapt process's start (service/domain/offload.py runs `adapt_process` as the process starts):
the server's own settings and input contract, and, where it adapts, the models loaded with the
server's checks (service/start/prepare.py) and write sessions on the store (the server migrated it)."""

import os

import torch

from service.domain.offload import die_with
from service.http.inputs import InputContract
from service.http.tasks import Context
from service.settings import Settings
from service.start.prepare import load_models
from service.store.db import make_engine, session_factory


def adapt_process(settings: Settings, contract: InputContract, adapts: bool, parent: int) -> Context:
    die_with(parent)
    # Background work beside a control loop's predictions: where the cores are shared, the
    # scheduler should favour the serving process.
    os.nice(settings.adapt_nice)
    if not adapts:  # a predict-plane server's processes only parse
        return Context(settings, None, None, contract)
    torch.set_num_threads(settings.torch_threads)
    # No connection yet: a process started while the store is down still parses (its writes answer 503).
    engine = make_engine(settings.database_url, 2, settings.db_pool_timeout_s, settings.db_connect_timeout_s)
    return Context(settings, load_models(settings), session_factory(engine, write=True), contract)

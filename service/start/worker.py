"""An adapt process's start (service/domain/offload.py runs `adapt_process` as the process starts):
the server's own settings and input contract, and, where it adapts, the models loaded with the
server's checks (service/start/prepare.py) and write sessions on the store."""

import os

import torch

from service.domain.offload import die_with
from service.http.inputs import InputContract
from service.http.tasks import Context
from service.settings import Settings
from service.start.prepare import load_models, open_store
from service.store.db import session_factory


def adapt_process(settings: Settings, contract: InputContract, adapts: bool, parent: int) -> Context:
    die_with(parent)
    # Background work beside a control loop's predictions: where the cores are shared, the
    # scheduler should favour the serving process.
    os.nice(settings.adapt_nice)
    if not adapts:  # a predict-plane server's processes only parse
        return Context(settings, None, None, contract)
    torch.set_num_threads(settings.torch_threads)
    engine = open_store(settings, pool_size=2, migrate=False)  # the server migrated it before it started this
    return Context(settings, load_models(settings), session_factory(engine, write=True), contract)

"""Adaptation as the use cases need it: a checked support set → the embedding of each served model,
ready to store (service/domain/users.py registers it, service/domain/readapt.py re-adapts)."""

import logging
import time

import numpy as np

from models.api import Model
from models.contract import GROUPS
from service.domain.runtime import Models
from service.errors import BadInput
from service.values import NewEmbedding

log = logging.getLogger("fastadapt")


def adapt_support(model: Model, support: dict[str, np.ndarray]):
    """φ and its report from a checked support set (episode ids, if any, mark where windows restart)."""
    state, robot, human, next_human = (support[k] for k in GROUPS)
    return model.adapt(state, robot, human, next_human, episode=support.get("episode"))


def usable(phi: np.ndarray, report) -> bool:
    return bool(np.isfinite(phi).all() and np.isfinite([report.support_mse_before, report.support_mse_after]).all())


def new_embedding(models: Models, support: dict[str, np.ndarray]) -> NewEmbedding | None:
    """A support set's embedding under the served model, ready to store (None if not usable), and
    under the window model beside it where the support came with episodes: only then are its rows
    known to be steps in time order, which a window reads."""
    phi, report = adapt_support(models.model, support)
    if not usable(phi, report):
        return None
    window = None
    if models.window is not None and "episode" in support:
        w_phi, w_report = adapt_support(models.window, support)
        if usable(w_phi, w_report):
            window = {
                "model_version": models.window.version,
                "vector": [float(v) for v in w_phi],
                "support_mse_before": w_report.support_mse_before,
                "support_mse_after": w_report.support_mse_after,
            }
            # What the person's streams start from: the support taught to the online state (models/online.py)
            state, robot, human, next_human = (support[k] for k in GROUPS)
            mse = w_report.support_mse_after
            online = models.window.online_state(w_phi, mse, state, robot, human, next_human, episode=support["episode"])
            if online is not None:
                window["online"] = online
        else:  # the served model's embedding still serves every client
            log.warning("the window model gave non-finite numbers for a support set; stored without its embedding")
    m = models.model
    return NewEmbedding(phi, m.version, report.support_mse_before, report.support_mse_after, support, window)


def adapted(models: Models, support: dict[str, np.ndarray]) -> tuple[NewEmbedding, float]:
    """The embedding of a support set, ready to store, and the seconds the adaptation took."""
    t0 = time.perf_counter()
    new = new_embedding(models, support)
    seconds = time.perf_counter() - t0
    if new is None:
        raise BadInput("support", "adaptation gave non-finite numbers for this batch: it is not usable data")
    return new, seconds

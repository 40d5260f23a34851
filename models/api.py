"""The Python API the service and researchers use: load a checkpoint, adapt to a user, predict.

Raw units in and out. A person's state is one vector (`embedding_dim` floats): the 32-d embedding
φ of a model that has one (UE initialization, then SGD on φ), or, for a model without φ, an offset
δ of the bias of integrating layer 2 (SGD on δ from zero), the vector the folded predictor serves
per person either way. A zero vector gives the population prediction.
"""

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from models import checkpoint
from models.adaptation import adapt_bias, embed
from models.contract import INPUTS
from models.files import SHIPPED
from models.folded import FoldedPredictor
from models.metrics import target_mse
from models.online import Calibration, OnlineHead, OnlineSettings
from models.window import segment_starts, window_rows


@dataclass
class AdaptReport:
    support_mse_before: float  # population prediction (φ = 0), normalized position units
    support_mse_after: float  # with the adapted φ
    n_support: int


class Model:
    def __init__(self, stem: str | Path = SHIPPED):
        self.net, self.norm, self.adapt_cfg, self.info = checkpoint.load(stem)
        p = self.net.predictor
        self.version: str = self.info["model_version"]
        self.dims = dict(zip(INPUTS, (p.config.state_dim, p.config.robot_dim, p.config.human_dim), strict=True))
        self.personal: Literal["embedding", "bias"] = "embedding" if p.embedding_dim else "bias"
        self.embedding_dim = p.embedding_dim or p.config.hidden  # floats of a person's stored vector
        self.window = p.config.window  # rows of each input block one prediction reads
        self._scale = self.norm.target_to_position_scale()
        # The region's calibration on people it was not trained on (`fastadapt calibrate`); None: no regions
        self.calibration = Calibration.of(self.info)
        self._folded: FoldedPredictor | None = None

    def zero_embedding(self) -> np.ndarray:
        return np.zeros(self.embedding_dim, dtype=np.float32)

    def adapt(self, state, robot, human, next_human, episode=None) -> tuple[np.ndarray, AdaptReport]:
        """UE initialization from the support batch, then the checkpoint's SGD steps on φ.

        With a window model the rows are read in time order, one episode unless `episode` (an id
        per row) says where each begins; for a one-step model their order does not matter."""
        b = self.norm.batch(state, robot, human, next_human)
        if self.window > 1:
            starts = None if episode is None else segment_starts(np.asarray(episode))
            b.xs, b.xr, b.xh = window_rows((b.xs, b.xr, b.xh), starts, self.window)
        p = self.net.predictor
        if self.personal == "bias":
            with torch.no_grad():
                a = p.head_input(p.trunk(b.xs, b.xr, b.xh))
            delta = adapt_bias(p, a, b.target, self.adapt_cfg)
            with torch.no_grad():
                before = target_mse(p.out(torch.relu(a)), b.target, self._scale)
                after = target_mse(p.out(torch.relu(a + delta)), b.target, self._scale)
            return delta.reshape(-1).numpy(), AdaptReport(before, after, len(b.target))
        with torch.no_grad():  # φ's gradient is written out (models.adaptation): no graph needed
            h, phi0, phi = embed(self.net, b, self.adapt_cfg)
            before = target_mse(p.head(h, torch.zeros_like(phi0)), b.target, self._scale)
            after = target_mse(p.head(h, phi), b.target, self._scale)
        return phi.detach().reshape(-1).numpy(), AdaptReport(before, after, len(b.target))

    def predict(self, phi, state, robot, human) -> np.ndarray:
        """Next position for each row (state (N, ds), ...) under embedding phi (E,). With a window
        model the rows are consecutive steps of one episode, oldest first: each row's prediction
        reads the rows before it (the first row's window repeats it)."""
        xs, xr, xh = window_rows(self.norm.inputs(state, robot, human), None, self.window)
        p, v = self.net.predictor, torch.as_tensor(phi, dtype=torch.float32).reshape(1, -1)
        with torch.no_grad():
            if self.personal == "bias":
                out = p.out(torch.relu(p.head_input(p.trunk(xs, xr, xh)) + v))
            else:
                out = p(xs, xr, xh, v)
        return self.norm.to_position(human, out)

    def folded(self) -> FoldedPredictor:
        """The numpy predictor, built once (its arrays are never written)."""
        if self._folded is None:
            self._folded = FoldedPredictor(self.net.predictor, self.norm)
        return self._folded

    def online_state(self, phi, support_mse: float, state, robot, human, next_human, episode=None,
                     settings: OnlineSettings | None = None) -> dict | None:  # fmt: skip
        """The online state (models/online.py) a person's streams start from: their support, in time
        order (episodes restart the window), taught as a stream would. None without a calibration."""
        if self.calibration is None:
            return None
        folded = self.folded()
        bias = folded.bias_for(phi)
        starts = None if episode is None else segment_starts(np.asarray(episode))
        rows = tuple(np.asarray(v, np.float32) for v in (state, robot, human))
        joined = np.concatenate(window_rows(rows, starts, self.window), 1)  # what predict_keeping reads
        _, a = folded.predict_keeping(bias, joined)
        head = OnlineHead(folded, bias, support_mse, self.calibration, settings or OnlineSettings())
        head.fit(a, np.asarray(human, np.float32), np.asarray(next_human, np.float32))
        return head.state()

"""The folded predictor: the trained prediction network as plain numpy arrays."""

import numpy as np

from models.contract import INPUTS
from models.networks import PredictionNet
from models.normalization import Normalizer
from models.window import join_windows


class FoldedPredictor:
    """Numpy inference for the serving hot path.

    The second integrating layer is W [h; φ] + b = W_h h + (W_φ φ + b): a user's embedding folds
    into one bias vector computed once per adaptation. The three input blocks become one
    block-diagonal network with the input normalization folded into its first layer, so a
    prediction is five small matmuls. A window model's blocks read windows of H rows
    (models/window.py): `predict` builds them from consecutive rows, `predict_joined` takes them
    joined as [state window, robot window, human window].
    """

    def __init__(self, p: PredictionNet, n: Normalizer):
        sd = {k: v.detach().numpy().astype(np.float64) for k, v in p.state_dict().items()}
        blocks = ("state_block", "robot_block", "human_block")
        self.window = h = p.config.window
        mean = np.concatenate([np.tile(n.mean[k], h) for k in INPUTS])
        inv_std = 1 / np.concatenate([np.tile(n.std[k], h) for k in INPUTS])
        w1 = _block_diag([sd[f"{b}.0.weight"].T for b in blocks])
        b1 = np.concatenate([sd[f"{b}.0.bias"] for b in blocks])
        # ((x - mean) * inv_std) @ w1 + b1 == x @ (inv_std[:, None] * w1) + (b1 - (mean * inv_std) @ w1)
        self._layers = [
            (inv_std[:, None] * w1, b1 - (mean * inv_std) @ w1),
            (_block_diag([sd[f"{b}.2.weight"].T for b in blocks]), np.concatenate([sd[f"{b}.2.bias"] for b in blocks])),
            (sd["integrate1.weight"].T, sd["integrate1.bias"]),
        ]
        self._layers = [(w.astype(np.float32), b.astype(np.float32)) for w, b in self._layers]
        # The first layer again for a window read row by row, oldest first ([row t-H+1, …, row t],
        # each row [state, robot, human]): a forecast keeps its window as consecutive rows, where a
        # window is a view and needs no gather (models/horizon.py).
        dims = [p.config.state_dim, p.config.robot_dim, p.config.human_dim]
        starts = np.cumsum([0, *dims[:-1]])
        block = [h * s + lag * d + c for lag in range(h) for s, d in zip(starts, dims, strict=True) for c in range(d)]
        self._w1_rows = self._layers[0][0][np.array(block)]
        hidden = p.config.hidden
        w2 = sd["integrate2.weight"]
        self._w2h = w2[:, :hidden].T.astype(np.float32).copy()
        self._w2phi, self._b2 = w2[:, hidden:], sd["integrate2.bias"]
        self._personal_bias = p.embedding_dim == 0  # a person's vector is an offset of b (models/api.py)
        self._residual = n.target == "residual"
        self._human_dim = p.config.human_dim
        self.dims = {"state": p.config.state_dim, "robot": p.config.robot_dim, "human": p.config.human_dim}
        key = "step" if self._residual else "human"
        # Output de-normalization folded into the last layer.
        self._wo = (sd["out.weight"].T * n.std[key]).astype(np.float32)
        self._bo = (sd["out.bias"] * n.std[key] + n.mean[key]).astype(np.float32)
        self.human_std = np.asarray(n.std["human"], np.float64)  # the metric's scale (models/metrics.py)
        self.hidden_units = hidden

    def bias_for(self, phi: np.ndarray) -> np.ndarray:
        """The bias of integrating layer 2 for a person's vector: W_φ φ + b, or b + δ."""
        v = np.asarray(phi, np.float64)
        return (self._b2 + v if self._personal_bias else self._w2phi @ v + self._b2).astype(np.float32)

    def predict(self, bias: np.ndarray, state, robot, human) -> np.ndarray:
        """Rows (N, ·) or single rows (·) in raw units → next position, same leading shape. With a
        window the N rows are consecutive steps of one episode, oldest first."""
        x = np.concatenate([np.asarray(v, np.float32) for v in (state, robot, human)], -1)
        if self.window > 1:
            return self.predict_joined(bias, join_windows(np.atleast_2d(x), self.dims, self.window)).reshape(
                *x.shape[:-1], -1
            )
        return self.predict_joined(bias, x)

    def predict_joined(self, bias: np.ndarray, x: np.ndarray) -> np.ndarray:
        """The same from float32 rows [state, robot, human] already joined (the serving path)."""
        return self.predict_keeping(bias, x)[0]

    def predict_keeping(self, bias: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """predict_joined, and the φ-independent part of its last hidden layer (W_h h), from which
        `head` gives the prediction under another bias for two small matmuls (live quality's φ = 0)."""
        z = x
        for w, b in self._layers:
            z = np.maximum(z @ w + b, 0.0)
        a = z @ self._w2h
        return self.head(a, bias, x[..., -self._human_dim :]), a

    def predict_rows(self, bias: np.ndarray, window: np.ndarray) -> np.ndarray:
        """The next position from windows (B, H·Σd) of consecutive rows, oldest first."""
        (_, b1), *rest = self._layers
        z = np.maximum(window @ self._w1_rows + b1, 0.0)
        for w, b in rest:
            z = np.maximum(z @ w + b, 0.0)
        return self.head(z @ self._w2h, bias, window[..., -self._human_dim :])

    def head(self, a: np.ndarray, bias: np.ndarray, human: np.ndarray) -> np.ndarray:
        """The prediction from predict_keeping's W_h h, a bias, and the current human position."""
        return self.from_hidden(np.maximum(a + bias, 0.0), human)

    def from_hidden(self, z: np.ndarray, human: np.ndarray) -> np.ndarray:
        """The prediction from the head's hidden units relu(W_h h + bias) (what models/online.py adapts)."""
        out = z @ self._wo + self._bo
        return human + out if self._residual else out


def _block_diag(mats: list[np.ndarray]) -> np.ndarray:
    out = np.zeros((sum(m.shape[0] for m in mats), sum(m.shape[1] for m in mats)))
    r = c = 0
    for m in mats:
        out[r : r + m.shape[0], c : c + m.shape[1]] = m
        r, c = r + m.shape[0], c + m.shape[1]
    return out

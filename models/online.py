"""A person's model that keeps learning on a stream, and a region that says how sure it is.

The folded predictor's last layer maps the head's hidden units z = relu(W_h h + bias) to the next
position. Online, a correction Θ of that layer, ŷ = ŷ_static + σ ⊙ Θᵀ[z/s; 1] (σ the position's
SD, s the population's RMS of z), is fitted to the outcomes the stream reports, by recursive least
squares (Cheng, Zhao, Liu, Tomizuka, ACC 2019, adapt a network's last layer this way). Θ starts
at 0, so the first answers are the static model's; its gain P starts at `prior`·I. Forgetting is
a random walk of Θ (a Kalman filter's process noise, as in Abuduweili and Liu's MEKF): P's
diagonal grows by q a row, never past the prior, so directions that the person's rows stop
exciting return to the prior instead of winding up as a forgetting factor's would.

The region is a disc around ŷ in raw units at `level`: its radius is a local scale (the RMS of
the last outcomes' errors, started from the person's support MSE) times a multiplier, started
from the population's calibration and moved after every outcome by adaptive conformal inference
(Gibbs and Candès, 2021): up by γ(1 − α) on a miss, down by γα on a cover, so the long-run share
of misses is α whatever the person does.

Pure numpy; the time-order bookkeeping is the caller's: `predict` for a row, `observe` with the
next row's position once it arrives. The cost per row is bounded: one (d+1)² update.
"""

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class OnlineSettings:
    """Chosen on training people by `fastadapt online` (docs/RESULTS.md §14)."""

    adapt: bool = True  # False: the region only; the answers stay the static model's
    prior: float = 3.0  # the gain P starts at prior · I: the ridge of the first rows
    drift: float = 1e-4  # forgetting: the random walk's variance a row, × prior (no diagonal grows past prior)
    reset_rows: float = 200.0  # the rows of the moving error averages the reset compares
    reset_ratio: float = 1.3  # reset Θ and P when the online error is above this × the static one
    region_rate: float = 0.05  # γ of adaptive conformal inference, on the log of the multiplier
    scale_rows: float = 50.0  # the rows of the moving error average that scales the region
    implausible_factor: float = 100.0  # an outcome this × the support MSE off never updates anything


@dataclass(frozen=True)
class Calibration:
    """A model's region, calibrated on people it was not trained on (`fastadapt calibrate`), and
    its hidden units' RMS, which scales the online features: kept in the checkpoint's JSON."""

    level: float
    predict_quantile: float  # /predict: radius = this × the person's support RMS (raw units)
    stream_quantile: float  # the stream's starting multiplier of its local scale
    feature_rms: float

    @classmethod
    def of(cls, info: dict) -> "Calibration | None":
        c = info.get("calibration")
        if c is None:
            return None
        return cls(c["level"], c["predict_quantile"], c["stream_quantile"], c["feature_rms"])


def support_rms(support_mse: float, human_std: np.ndarray) -> float:
    """The raw-unit RMS of a prediction's error vector for a normalized position MSE: the metric
    averages (e/σ)² over the axes, so E‖e‖² = MSE · Σσ²."""
    return float(np.sqrt(max(support_mse, 0.0) * np.sum(np.square(human_std))))


class OnlineHead:
    """One stream connection's copy of a person's adaptable part and region.

    `folded` is the FoldedPredictor answering, `bias` the person's bias under it. Stored `state`
    (a dict from `state()`) resumes an earlier connection's Θ (and P, where it was kept) and region."""

    def __init__(
        self,
        folded,
        bias: np.ndarray,
        support_mse: float,
        calibration: Calibration,
        settings: OnlineSettings,
        state: dict | None = None,
    ):
        self.s, self.folded, self.bias = settings, folded, bias
        self.std = folded.human_std.astype(np.float32)
        self.support_mse = support_mse
        d = folded.hidden_units + 1
        self.inv_rms = np.float32(1.0 / calibration.feature_rms)
        self.level = calibration.level  # the region's coverage
        self.alpha = 1.0 - calibration.level
        self.theta = np.zeros((d, len(self.std)), np.float32)
        self.p = np.eye(d, dtype=np.float32) * np.float32(settings.prior)
        self.ceiling = np.float32(settings.prior)  # no variance of P's diagonal grows past the prior's
        self.grow = np.float32(settings.drift * settings.prior)
        self.scale_sq = support_rms(support_mse, folded.human_std) ** 2
        self.log_mult = float(np.log(calibration.stream_quantile))
        self.err_online = self.err_static = 0.0  # moving averages of the normalized squared errors
        self.seen = 0  # outcomes since the last reset
        self.updates = self.resets = self.skipped = 0
        self.region_tally = [0, 0.0, 0]  # regions that covered their outcome, their radii's sum, outcomes
        if state is not None:
            self._resume(state)
        # (features, static answer, online answer, radius) awaiting its outcome
        self._last: tuple[np.ndarray, np.ndarray, np.ndarray, float] | None = None

    # Answers -------------------------------------------------------------------------------
    def predict(self, a: np.ndarray, human: np.ndarray) -> tuple[np.ndarray, float]:
        """The answer and the region's radius for one row, from predict_keeping's W_h h and the
        row's current position."""
        z = np.maximum(a + self.bias, 0.0)
        static = self.folded.from_hidden(z, human)
        phi = np.empty(len(z) + 1, np.float32)
        np.multiply(z, self.inv_rms, out=phi[:-1])
        phi[-1] = 1.0
        answer = static + self.std * (phi @ self.theta) if self.s.adapt else static
        radius = float(np.exp(self.log_mult) * np.sqrt(self.scale_sq))
        self._last = (phi, static, answer, radius)
        return answer, radius

    def fit(self, a: np.ndarray, human: np.ndarray, next_human: np.ndarray) -> None:
        """Rows whose outcomes are known (a support set) at once, rather than row by row as a
        stream teaches them: Θ becomes the ridge regression that recursive least squares reaches on
        them without forgetting, (ΦᵀΦ + I/prior)⁻¹ ΦᵀE; implausible rows are left out, as `observe`
        leaves them."""
        z = np.maximum(a + self.bias, 0.0)
        e = (next_human - self.folded.from_hidden(z, human)) / self.std
        sq = (e**2).mean(1)
        ok = np.isfinite(sq) & (sq <= self.s.implausible_factor * max(self.support_mse, 1e-12))
        phi = np.hstack([z[ok] * self.inv_rms, np.ones((int(ok.sum()), 1))]).astype(np.float64)
        gram = phi.T @ phi + np.eye(phi.shape[1]) / self.s.prior
        self.theta = np.linalg.solve(gram, phi.T @ e[ok]).astype(np.float32)  # from the static model
        self.updates += int(ok.sum())
        self.skipped += int((~ok).sum())

    def observe(self, position: np.ndarray) -> bool:
        """The position the last answered row's prediction was about; True if it updated."""
        if self._last is None:
            return False
        phi, static, answer, radius = self._last
        self._last = None
        e_static = (position - static) / self.std
        e_online = (position - answer) / self.std
        sq_static = float(e_static @ e_static) / len(e_static)
        sq_online = float(e_online @ e_online) / len(e_online)
        if not np.isfinite(sq_online) or sq_static > self.s.implausible_factor * max(self.support_mse, 1e-12):
            self.skipped += 1
            return False
        miss = float(np.linalg.norm(position - answer)) > radius
        tally = self.region_tally
        tally[0], tally[1], tally[2] = tally[0] + (not miss), tally[1] + radius, tally[2] + 1
        self.log_mult += self.s.region_rate * ((1.0 - self.alpha) if miss else -self.alpha)
        raw_sq = float(np.sum(np.square(position - answer)))
        self.scale_sq += (raw_sq - self.scale_sq) / self.s.scale_rows
        if not self.s.adapt:
            return False
        w = 1.0 / self.s.reset_rows
        self.err_online += w * (sq_online - self.err_online)
        self.err_static += w * (sq_static - self.err_static)
        self.seen += 1
        if self.seen >= self.s.reset_rows and self.err_online > self.s.reset_ratio * self.err_static:
            self.reset()
            return False
        self._update(phi, e_online.astype(np.float32))
        self.updates += 1
        return True

    def _update(self, phi: np.ndarray, e: np.ndarray) -> None:
        """A Kalman step of Θ taken to follow a random walk (recursive least squares whose
        forgetting is the walk's variance): P ← P + q·I on the diagonal entries still under the
        prior, then k = Pφ / (1 + φᵀPφ), Θ += k eᵀ, P ← P − k (Pφ)ᵀ."""
        diag = self.p.reshape(-1)[:: len(phi) + 1]  # a view: P's diagonal
        np.add(diag, self.grow, out=diag, where=diag < self.ceiling)
        pphi = self.p @ phi
        k = pphi * np.float32(1.0 / (1.0 + float(phi @ pphi)))
        self.theta += np.multiply.outer(k, e)
        self.p -= np.multiply.outer(k, pphi)

    def reset(self) -> None:
        """Back to the static model (the region keeps what it learned of the person)."""
        self.theta[:] = 0.0
        self.p = np.eye(len(self.p), dtype=np.float32) * np.float32(self.s.prior)
        self.err_online = self.err_static = 0.0
        self.seen = 0
        self.resets += 1

    # Kept between connections --------------------------------------------------------------
    def state(self, with_gain: bool = False) -> dict:
        """What a later connection resumes from: Θ ((d+1)·dh floats) and the region's scale and
        multiplier; with `with_gain`, P too (its upper triangle, (d+1)(d+2)/2 floats), which
        the service does not store (docs/RESULTS.md §14: resuming without it costs nothing)."""
        out = {
            "theta": self.theta.ravel().tolist(),
            "scale_sq": self.scale_sq,
            "log_multiplier": self.log_mult,
            "updates": self.updates,
        }
        if with_gain:
            out["p_upper"] = self.p[np.triu_indices(len(self.p))].tolist()
        return out

    def _resume(self, state: dict) -> None:
        d = len(self.p)
        self.theta = np.asarray(state["theta"], np.float32).reshape(d, -1).copy()
        if "p_upper" in state:
            p = np.zeros((d, d), np.float32)
            p[np.triu_indices(d)] = state["p_upper"]
            self.p = p + np.triu(p, 1).T
        self.scale_sq, self.log_mult = float(state["scale_sq"]), float(state["log_multiplier"])
        self.updates = int(state.get("updates", 0))

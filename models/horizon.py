"""Forecasts over a horizon under the robot's plan (the paper's §V): a one-step predictor rolled
out, the guidance force recomputed at every step from the plan and the predicted hand.

A recorded future force encodes where the hand went (the guidance is a spring-damper on the
hand), so a forecast is conditioned on the plan instead: the reference the robot will pull
toward at each step and the gains of its spring-damper. Step 0 reads the force measured now; the
force of step k ≥ 1 is `guidance_force(reference[k], ĥ_k, v̂_k, gains)`, with ĥ_k and v̂_k the
forecast's own hand. The rest of the state follows `Kinematics`: the hand's columns from the
forecast hand, the other objects gliding at their current velocity.

One `rollout` serves training (torch, differentiable) and serving (numpy): `xp` is the array
module, and every operation below exists in both with the same meaning.
"""

from dataclasses import dataclass

import numpy as np

from models.contract import ContractError


@dataclass(frozen=True)
class Kinematics:
    """How a state row follows the hand, in the state's own columns (dims are data): the hand's
    position and velocity appear as `origin + scale·h` and `scale·ḣ`; each `gliding` pair of
    (position columns, velocity columns) moves at constant velocity; the rest is held."""

    dt: float
    hand_position: tuple[int, ...]
    hand_velocity: tuple[int, ...]
    scale: float = 1.0
    origin: tuple[float, ...] = ()
    gliding: tuple[tuple[tuple[int, ...], tuple[int, ...]], ...] = ()

    @classmethod
    def from_dict(cls, d: dict) -> "Kinematics":
        try:
            return cls(
                float(d["dt"]),
                tuple(d["hand_position"]),
                tuple(d["hand_velocity"]),
                float(d.get("scale", 1.0)),
                tuple(d.get("origin", [0.0] * len(d["hand_position"]))),
                tuple((tuple(p), tuple(v)) for p, v in d.get("gliding", [])),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ContractError(
                f"kinematics: {e!r} (fields dt, hand_position, hand_velocity, scale, origin, gliding)"
            ) from e

    def to_dict(self) -> dict:
        return {
            "dt": self.dt,
            "hand_position": list(self.hand_position),
            "hand_velocity": list(self.hand_velocity),
            "scale": self.scale,
            "origin": list(self.origin),
            "gliding": [[list(p), list(v)] for p, v in self.gliding],
        }

    def matrices(self, state_dim: int, human_dim: int) -> tuple[np.ndarray, ...]:
        """(M, A, c) with next state = state M + [h, ḣ] A + c (float32)."""
        m = np.eye(state_dim)
        hand, c = np.zeros((2 * human_dim, state_dim)), np.zeros(state_dim)
        for i, (cp, cv) in enumerate(zip(self.hand_position, self.hand_velocity, strict=True)):
            m[cp, cp] = m[cv, cv] = 0.0
            hand[i, cp], hand[human_dim + i, cv], c[cp] = self.scale, self.scale, self.origin[i]
        for pos, vel in self.gliding:
            for cp, cv in zip(pos, vel, strict=True):
                m[cv, cp] += self.dt  # position += velocity · dt
        return tuple(a.astype(np.float32) for a in (m, hand, c))


def guidance_force(reference, hand, velocity, gains, xp=np):
    """The spring-damper force toward `reference`, saturated: gains (B, 3) are stiffness,
    damping and force limit (the simulator's rule, airhockey/simulate.py)."""
    f = gains[:, 0:1] * (reference - hand) - gains[:, 1:2] * velocity
    scale = gains[:, 2:3] / (xp.sqrt((f * f).sum(-1)[..., None]) + 1e-12)
    return f * xp.where(scale < 1.0, scale, 1.0)


def rollout(step, kin: Kinematics, mats, state, robot, human, reference, gains, hold_force=False, xp=np):
    """Positions and velocities (B, T, dh) of the hand at t+1 … t+T.

    `step(row)` takes the next raw row (B, ds+dr+dh), keeps whatever window of rows its model
    reads, and returns the next hand position (B, dh). state, robot, human (B, ·): the row at t;
    reference (B, T, dh): the planned reference at t … t+T−1; gains (B, 3). `mats`:
    `kin.matrices(...)` as arrays of `xp`. `hold_force`: a model blind to the plan, which holds
    the force measured at t.
    """
    m, hand, c = mats
    row = xp.concatenate([state, robot, human], -1)
    positions, velocities, h, force = [], [], human, robot
    for k in range(reference.shape[1]):
        nxt = step(row)
        vel = (nxt - h) / kin.dt
        positions.append(nxt)
        velocities.append(vel)
        if k + 1 == reference.shape[1]:
            break
        state = state @ m + xp.concatenate([nxt, vel], -1) @ hand + c
        if not hold_force:
            force = guidance_force(reference[:, k + 1], nxt, vel, gains, xp)
        row = xp.concatenate([state, force, nxt], -1)
        h = nxt
    return xp.stack(positions, 1), xp.stack(velocities, 1)


def window_of(past, row, window: int):
    """The rows a window starts from: `past` (B, n, Σd) before the row at t, oldest first, cut
    or padded (its oldest row repeated, or the row at t where it is empty) to window − 1."""
    if past is None or past.shape[1] == 0:
        past = row[:, None]
    past = past[:, -(window - 1) :] if window > 1 else past[:, :0]
    pad = window - 1 - past.shape[1]
    return np.concatenate([np.repeat(past[:, :1], pad, 1), past], 1) if pad > 0 else past


def folded_step(folded, bias: np.ndarray, past: np.ndarray | None, steps: int):
    """The serving path's step: a FoldedPredictor under one person's bias (or one bias per
    problem, (B, hidden)), its window the consecutive rows of one preallocated buffer, so each
    step's window is a view (FoldedPredictor.predict_rows)."""
    h = folded.window
    buf, k = None, 0

    def step(row: np.ndarray) -> np.ndarray:
        nonlocal buf, k
        if buf is None:
            before = window_of(past, row, h)
            buf = np.empty((len(row), h - 1 + steps, row.shape[1]), np.float32)
            buf[:, : h - 1] = before
        buf[:, h - 1 + k] = row
        window = buf[:, k : k + h].reshape(len(row), -1)
        k += 1
        return folded.predict_rows(bias, window)

    return step


def forecast(folded, bias, kin: Kinematics, mats, row: np.ndarray, reference, gains, recent=None):
    """The serving call: one person, K plans from one present. row (Σd,): the joined row at t;
    recent (n, Σd): the joined rows before it, oldest first, or None; reference (K, T, dh);
    gains (K, 3). Returns positions and velocities (K, T, dh)."""
    dims = folded.dims
    k, t = reference.shape[:2]
    rows = np.broadcast_to(row, (k, len(row)))
    past = None if recent is None else np.broadcast_to(recent, (k, *recent.shape))
    ds, dr = dims["state"], dims["robot"]
    return rollout(
        folded_step(folded, bias, past, t),
        kin,
        mats,
        rows[:, :ds],
        rows[:, ds : ds + dr],
        rows[:, ds + dr :],
        reference,
        gains,
    )

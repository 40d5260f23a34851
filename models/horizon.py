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
            raise ContractError(f"kinematics: {e!r} (fields dt, hand_position, hand_velocity, scale, origin, gliding)") from e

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
        """(M, P, V, c) with next state = state M + h P + ḣ V + c (float32)."""
        m = np.eye(state_dim)
        p, v, c = np.zeros((human_dim, state_dim)), np.zeros((human_dim, state_dim)), np.zeros(state_dim)
        for i, (cp, cv) in enumerate(zip(self.hand_position, self.hand_velocity, strict=True)):
            m[cp, cp] = m[cv, cv] = 0.0
            p[i, cp], v[i, cv], c[cp] = self.scale, self.scale, self.origin[i]
        for pos, vel in self.gliding:
            for cp, cv in zip(pos, vel, strict=True):
                m[cv, cp] += self.dt  # position += velocity · dt
        return tuple(a.astype(np.float32) for a in (m, p, v, c))


def guidance_force(reference, hand, velocity, gains, xp=np):
    """The spring-damper force toward `reference`, saturated: gains (B, 3) are stiffness,
    damping and force limit (the simulator's rule, airhockey/simulate.py)."""
    f = gains[:, 0:1] * (reference - hand) - gains[:, 1:2] * velocity
    norm = xp.sqrt((f * f).sum(-1)[..., None])
    return f * xp.clip(gains[:, 2:3] / xp.clip(norm, 1e-12, None), None, 1.0)


def rollout(step, kin: Kinematics, mats, state, robot, human, reference, gains, past=None, history=1, hold_force=False, xp=np):
    """Positions and velocities (B, T, dh) of the hand at t+1 … t+T.

    `step(window)` maps raw rows (B, H, ds+dr+dh), oldest first, to the next hand position
    (B, dh). state, robot, human (B, ·): the row at t; reference (B, T, dh): the planned reference
    at t … t+T−1; gains (B, 3); past (B, H−1, ·): the rows before t, or None to repeat the row at t
    (as the service does for a client that sends none). `mats`: `kin.matrices(...)` as arrays of
    `xp`. `hold_force`: a model blind to the plan, which holds the force measured at t.
    """
    m, p, v, c = mats
    row = xp.concatenate([state, robot, human], -1)[:, None]
    if history > 1:
        before = xp.concatenate([row] * (history - 1), 1) if past is None else past
        window = xp.concatenate([before, row], 1)
    else:
        window = row
    positions, velocities, h = [], [], human
    force = robot
    for k in range(reference.shape[1]):
        nxt = step(window)
        vel = (nxt - h) / kin.dt
        positions.append(nxt)
        velocities.append(vel)
        if k + 1 == reference.shape[1]:
            break
        state = state @ m + nxt @ p + vel @ v + c
        if not hold_force:
            force = guidance_force(reference[:, k + 1], nxt, vel, gains, xp)
        row = xp.concatenate([state, force, nxt], -1)[:, None]
        window = xp.concatenate([window[:, 1:], row], 1) if history > 1 else row
        h = nxt
    return xp.stack(positions, 1), xp.stack(velocities, 1)


def folded_step(folded, bias: np.ndarray, dims: dict[str, int]):
    """The serving path's step: a FoldedPredictor under one person's bias, windows joined block
    by block as it reads them."""
    cuts = np.cumsum([dims["state"], dims["robot"]])

    def step(window: np.ndarray) -> np.ndarray:
        b = len(window)
        joined = np.concatenate([w.reshape(b, -1) for w in np.split(window, cuts, -1)], -1)
        return folded.predict_joined(bias, joined.astype(np.float32, copy=False))

    return step


def forecast(folded, bias, kin: Kinematics, state, robot, human, reference, gains, recent=None):
    """The serving call: one person, K plans from one present. state, robot, human (·): the row
    at t; recent (n, ·) joined rows before it, oldest first (n may be short of H−1: the oldest
    is repeated); reference (K, T, dh); gains (K, 3). Returns positions and velocities (K, T, dh)."""
    dims = folded.dims
    k = len(reference)
    f32 = np.float32
    row = np.concatenate([np.asarray(x, f32).reshape(-1) for x in (state, robot, human)])
    history = folded.history
    past = None
    if history > 1:
        rows = np.concatenate([np.asarray(recent, f32).reshape(-1, len(row)), row[None]]) if recent is not None and len(recent) else row[None]
        rows = rows[-history:]
        rows = np.concatenate([np.repeat(rows[:1], history - len(rows), 0), rows]) if len(rows) < history else rows
        past = np.broadcast_to(rows[:-1], (k, history - 1, len(row)))
    mats = kin.matrices(dims["state"], dims["human"])
    tile = lambda x: np.broadcast_to(np.asarray(x, f32).reshape(1, -1), (k, np.size(x)))  # noqa: E731
    return rollout(
        folded_step(folded, bias, dims),
        kin,
        mats,
        tile(state),
        tile(robot),
        tile(human),
        np.asarray(reference, f32),
        np.asarray(gains, f32),
        past=past,
        history=history,
    )

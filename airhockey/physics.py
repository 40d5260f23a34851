"""Puck dynamics and collisions, vectorized over trials (leading axis)."""

import numpy as np

from airhockey import table as T


def damp(vel: np.ndarray, rate: np.ndarray, dt: float) -> np.ndarray:
    """Exponential velocity decay of a gliding puck."""
    return vel * np.exp(-rate * dt)[:, None]


def collide_mallet(pos, vel, m_pos, m_vel, restitution=T.MALLET_RESTITUTION):
    """Puck against a position-controlled (infinitely heavy) mallet.

    In the mallet's frame the normal velocity flips and shrinks by `restitution`, the tangential
    part is kept, so the relative speed never grows. Overlap is resolved by pushing the puck out.
    Returns new (pos, vel, hit mask).
    """
    d = pos - m_pos
    dist = np.linalg.norm(d, axis=1)
    touch = dist < T.PUCK_RADIUS + T.MALLET_RADIUS
    n = d / np.maximum(dist, 1e-9)[:, None]
    rel = vel - m_vel
    vn = np.sum(rel * n, axis=1)
    hit = touch & (vn < 0)
    new_vel = np.where(hit[:, None], vel - ((1 + restitution) * vn)[:, None] * n, vel)
    new_pos = np.where(touch[:, None], m_pos + n * (T.PUCK_RADIUS + T.MALLET_RADIUS), pos)
    return new_pos, new_vel, hit


def collide_rim(pos, vel):
    """Reflect off the side rims and the end rims outside the goal mouths.

    Returns new (pos, vel, goal) where goal is -1 when the puck entered the user's goal,
    +1 for the opponent's goal, 0 otherwise.
    """
    pos, vel = pos.copy(), vel.copy()
    y_lim = T.WIDTH / 2 - T.PUCK_RADIUS
    x_lim = T.LENGTH / 2 - T.PUCK_RADIUS
    for axis, lim, mask in (
        (1, y_lim, np.ones(len(pos), bool)),
        (0, x_lim, np.abs(pos[:, 1]) >= T.GOAL_WIDTH / 2),
    ):
        for sign in (1.0, -1.0):
            out = mask & (sign * pos[:, axis] > lim)
            pos[out, axis] = sign * (2 * lim - sign * pos[out, axis])
            vel[out, axis] *= -T.RIM_RESTITUTION_NORMAL
            vel[out, 1 - axis] *= T.RIM_RESTITUTION_TANGENT
    # A reflection can overshoot in a corner; keep the puck on the table whatever happens.
    pos[:, 1] = np.clip(pos[:, 1], -y_lim, y_lim)
    goal = np.where(pos[:, 0] < -T.LENGTH / 2, -1, np.where(pos[:, 0] > T.LENGTH / 2, 1, 0))
    pos[:, 0] = np.clip(pos[:, 0], -T.LENGTH / 2, T.LENGTH / 2)
    return pos, vel, goal


def crossing_y(pos, vel, x_line):
    """Where a puck moving toward x_line crosses it, folding the path at the side rims.

    Rows that are not moving toward the line get their current y.
    """
    vx = vel[:, 0]
    toward = (x_line - pos[:, 0]) * vx > 0
    t = np.where(toward, (x_line - pos[:, 0]) / np.where(toward, vx, 1.0), 0.0)
    lim = T.WIDTH / 2 - T.PUCK_RADIUS
    y = pos[:, 1] + vel[:, 1] * t + lim  # shift to [0, 2 lim] then fold as a triangle wave
    period = 4 * lim
    y = np.mod(y, period)
    y = np.where(y > 2 * lim, period - y, y)
    return y - lim

"""Where a player wants its mallet: defend, strike or go home.

One rule set, parametrised per player, serves the simulated users (with their own tactic and
perceptual delay), the robot's "optimal action" planner, and the rule-based opponent. It works in
the player's own frame, where its goal is at x = -LENGTH/2; the opponent is mirrored in and out.
"""

from dataclasses import dataclass

import numpy as np

from airhockey import table as T
from airhockey.physics import crossing_y


@dataclass
class Tactic:
    """Per-row tactic arrays, shape (n,), in the player's own frame."""

    defend_depth: np.ndarray  # m from own goal line where a coming puck is blocked
    home_x: np.ndarray  # m from own goal line
    home_y: np.ndarray  # m, lateral bias of the resting position
    strike_speed: np.ndarray  # m/s: a puck in own half slower than this is struck
    aim_y: np.ndarray  # m, lateral aim point on the far goal line (bank-shot preference)


def mirror(xy: np.ndarray) -> np.ndarray:
    out = xy.copy()
    out[:, 0] = -out[:, 0]
    return out


def half_bounds() -> tuple[tuple[float, float], tuple[float, float]]:
    """Mallet centre limits in the own frame: own half, inside the rims."""
    r = T.MALLET_RADIUS
    return (-T.LENGTH / 2 + r, -r), (-T.WIDTH / 2 + r, T.WIDTH / 2 - r)


def clamp_to_half(xy: np.ndarray) -> np.ndarray:
    (x0, x1), (y0, y1) = half_bounds()
    return np.stack([np.clip(xy[:, 0], x0, x1), np.clip(xy[:, 1], y0, y1)], axis=1)


def intend(puck_pos, puck_vel, mallet_pos, tactic: Tactic) -> np.ndarray:
    """Target mallet position (own frame) for each row."""
    goal_x = -T.LENGTH / 2
    speed = np.linalg.norm(puck_vel, axis=1)
    home = np.stack([goal_x + tactic.home_x, tactic.home_y], axis=1)

    # Defend: stand where the puck will cross the defence line.
    line = goal_x + tactic.defend_depth
    defend = np.stack([line, crossing_y(puck_pos, puck_vel, line)], axis=1)

    # Strike: get behind the puck on the line from the aim point, then drive through it. People do
    # not switch plans in one instant, so each choice below is a weight that varies continuously.
    aim = np.stack([np.full_like(tactic.aim_y, T.LENGTH / 2), tactic.aim_y], axis=1)
    u = aim - puck_pos
    u /= np.maximum(np.linalg.norm(u, axis=1), 1e-9)[:, None]
    rel = mallet_pos - puck_pos
    along = np.sum(rel * u, axis=1)
    across = np.linalg.norm(rel - along[:, None] * u, axis=1)
    contact = T.PUCK_RADIUS + T.MALLET_RADIUS
    lined_up = _ramp(-along / contact, 0.5, 1.0) * _ramp(-across, -0.06, -0.02)
    behind = puck_pos - u * (contact + 0.03)
    strike = behind + lined_up[:, None] * u * (contact + 0.28)
    w_strike = _ramp(tactic.strike_speed - speed, 0.0, 0.3) * _ramp(-puck_pos[:, 0], 0.0, 0.1)
    w_defend = _ramp(-puck_vel[:, 0], 0.05, 0.3)

    rest = home + w_defend[:, None] * (defend - home)
    target = rest + w_strike[:, None] * (strike - rest)
    return clamp_to_half(target)


def planner_tactic(n: int) -> Tactic:
    """The robot's guidance reference: a fixed, reasonable way to play."""
    return Tactic(
        defend_depth=np.full(n, 0.20),
        home_x=np.full(n, 0.22),
        home_y=np.zeros(n),
        strike_speed=np.full(n, 1.0),
        aim_y=np.zeros(n),
    )


def _ramp(x, lo, hi):
    """0 below lo, 1 above hi, linear between."""
    return np.clip((x - lo) / (hi - lo), 0.0, 1.0)

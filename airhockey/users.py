"""Simulated people: each draws their own body, reflexes and tactic from human-plausible ranges.

The ranges and their sources are in docs/SIMULATOR.md. Methods never read these parameters; they
travel in a dataset's metadata so the oracle and the analysis can.
"""

from dataclasses import dataclass, fields

import numpy as np

from airhockey.policies import Tactic

RANGES = {
    "reaction_delay": (0.150, 0.250),  # s, visual-motor delay on the perceived puck state
    "arm_mass": (1.0, 2.0),  # kg, effective endpoint mass of hand plus handle
    "stiffness": (80.0, 300.0),  # N/m, endpoint stiffness around the intended position
    "damping": (8.0, 25.0),  # N s/m, endpoint damping
    "vigor_time": (0.05, 0.15),  # s, time constant of the moving equilibrium point
    "compliance": (0.0, 1.0),  # fraction of the robot's guidance force the user lets act
    "noise_gain": (0.03, 0.12),  # signal-dependent motor noise: SD per newton of commanded force
    "aggressiveness": (0.0, 1.0),  # 0 defends, 1 strikes eagerly and stands forward
    "home_depth": (0.15, 0.35),  # m from own goal line
    "lateral_bias": (-0.08, 0.08),  # m
}
LEFT_HANDED_FRACTION = 0.10


@dataclass
class UserParams:
    """Arrays of shape (n_users,)."""

    reaction_delay: np.ndarray
    arm_mass: np.ndarray
    stiffness: np.ndarray
    damping: np.ndarray
    vigor_time: np.ndarray
    compliance: np.ndarray
    noise_gain: np.ndarray
    aggressiveness: np.ndarray
    home_depth: np.ndarray
    lateral_bias: np.ndarray
    left_handed: np.ndarray  # bool; mirrors lateral preferences

    def __len__(self) -> int:
        return len(self.stiffness)

    def tactic(self, rows: np.ndarray) -> Tactic:
        """Tactic for the given user indices (one per simulated trial)."""
        a = self.aggressiveness[rows]
        side = np.where(self.left_handed[rows], -1.0, 1.0)
        return Tactic(
            defend_depth=0.12 + 0.18 * a,
            home_x=self.home_depth[rows] + 0.10 * a,
            home_y=side * np.abs(self.lateral_bias[rows]),
            strike_speed=0.6 + 1.2 * a,
            aim_y=side * (0.05 + 0.25 * a),
        )

    def to_records(self) -> list[dict]:
        """One JSON-ready dict per user."""
        cols = {f.name: getattr(self, f.name) for f in fields(self)}
        return [{k: v[i].item() for k, v in cols.items()} for i in range(len(self))]

    @classmethod
    def from_records(cls, records: list[dict]) -> "UserParams":
        return cls(**{f.name: np.array([r[f.name] for r in records]) for f in fields(cls)})


def sample_users(n: int, rng: np.random.Generator) -> UserParams:
    drawn = {k: rng.uniform(lo, hi, n) for k, (lo, hi) in RANGES.items()}
    return UserParams(**drawn, left_handed=rng.random(n) < LEFT_HANDED_FRACTION)


@dataclass
class OpponentParams:
    """The rule-based opponent varies per trial so the guidance it provokes varies too."""

    max_speed: np.ndarray  # m/s
    max_accel: np.ndarray  # m/s^2
    gain: np.ndarray  # 1/s, proportional approach to its target
    reaction_delay: np.ndarray  # s
    tactic: Tactic


def sample_opponents(n: int, rng: np.random.Generator) -> OpponentParams:
    a = rng.uniform(0, 1, n)
    return OpponentParams(
        max_speed=rng.uniform(1.5, 3.0, n),
        max_accel=rng.uniform(8.0, 20.0, n),
        gain=rng.uniform(6.0, 12.0, n),
        reaction_delay=rng.uniform(0.08, 0.18, n),
        tactic=Tactic(
            defend_depth=0.12 + 0.15 * a,
            home_x=rng.uniform(0.15, 0.3, n),
            home_y=rng.uniform(-0.1, 0.1, n),
            strike_speed=0.5 + 1.2 * a,
            aim_y=rng.uniform(-0.3, 0.3, n),
        ),
    )


__all__ = ["RANGES", "OpponentParams", "UserParams", "sample_opponents", "sample_users"]

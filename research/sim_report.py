"""How the simulated data compares with the paper's: predictability and individual differences.

A simple learned predictor here is ridge regression of the step `next_human - human` on all
inputs. MSE is of the next position in normalized units (divided by the std of `human`).
"""

import numpy as np

from research.data import Dataset


def _features(d: Dataset, extra: np.ndarray | None) -> np.ndarray:
    x = np.concatenate([d.state, d.robot, d.human] + ([] if extra is None else [extra]), 1).astype(np.float64)
    return np.concatenate([x, np.ones((len(x), 1))], 1)


def _fit(x, y, ridge=1e-6):
    scale = x.std(0) + 1e-12
    scale[-1] = 1.0
    xs = x / scale
    w = np.linalg.solve(xs.T @ xs + ridge * len(x) * np.eye(x.shape[1]), xs.T @ y)
    return w / scale[:, None]


def _mse(x, y, sd, w) -> float:
    return float(np.mean(((x @ w - y) / sd) ** 2))


def report(d: Dataset, extra: np.ndarray | None = None) -> dict:
    """`extra`: more input columns, one row per timestep (e.g. hidden truth, to see what it explains)."""
    x, step = _features(d, extra), (d.next_human - d.human).astype(np.float64)
    sd = d.human.std(0).astype(np.float64)
    per_user = []
    for u in d.users:
        mine = d.user == u
        eps = np.unique(d.episode[mine])
        test = mine & np.isin(d.episode, eps[1::2])  # held-out episodes: every other trial
        train_own = mine & ~test
        per_user.append(
            {
                "user": int(u),
                "zero_velocity": float(np.mean((step[test] / sd) ** 2)),
                "own": _mse(x[test], step[test], sd, _fit(x[train_own], step[train_own])),
                "others": _mse(x[test], step[test], sd, _fit(x[~mine], step[~mine])),
            }
        )
    zv = np.mean([r["zero_velocity"] for r in per_user])
    others = np.mean([r["others"] for r in per_user])
    gains = np.array([1 - r["own"] / r["others"] for r in per_user])
    return {
        "per_user": per_user,
        "zero_velocity_mse": float(zv),
        "pooled_mse": float(others),
        "own_mse": float(np.mean([r["own"] for r in per_user])),
        "zero_velocity_over_learned": float(zv / others),
        "own_gain_mean": float(gains.mean()),
        "own_gain_sd": float(gains.std()),
    }


def markdown(r: dict) -> str:
    lines = [
        "| user | zero-velocity | fit on other users | fit on own episodes | gain |",
        "|---:|---:|---:|---:|---:|",
    ]
    for u in r["per_user"]:
        gain = 1 - u["own"] / u["others"]
        lines.append(f"| {u['user']} | {u['zero_velocity']:.3e} | {u['others']:.3e} | {u['own']:.3e} | {gain:.1%} |")
    lines.append(
        f"| mean | {r['zero_velocity_mse']:.3e} | {r['pooled_mse']:.3e} | {r['own_mse']:.3e} | "
        f"{r['own_gain_mean']:.1%} ± {r['own_gain_sd']:.1%} |"
    )
    lines.append("")
    lines.append(f"Zero-velocity MSE / learned (other users) MSE: {r['zero_velocity_over_learned']:.0f}×")
    return "\n".join(lines)


def hidden_intent_line(h: dict) -> str:
    """One line on the report computed with the users' hidden intent as extra inputs."""
    return (
        f"With each row's hidden equilibrium-point offset as two more inputs (truth no method sees): "
        f"own-data gain {h['own_gain_mean']:.1%} ± {h['own_gain_sd']:.1%}, "
        f"fit on other users {h['pooled_mse']:.3e}, on own episodes {h['own_mse']:.3e}"
    )

"""`fastadapt assess`: a checkpoint's adapted, population (φ = 0) and zero-velocity MSE per user
of a dataset, under the paper's protocol (support and query from different episodes)."""

from dataclasses import replace

import numpy as np

from models import checkpoint
from models.adaptation import AdaptConfig
from models.metrics import target_mse
from research.data import load_npz
from research.methods import config_for, make
from research.methods.config import MethodConfig
from research.protocol import evaluate_users
from research.sampling import UserBatches, WindowedRows

KEYS = ("adapted_mse", "population_mse", "zero_velocity_mse")


def method_of(doc: dict):
    """The method a checkpoint was trained as, with the settings its JSON records."""
    recorded = doc.get("training", {}).get("method_config", {})
    try:
        cfg = MethodConfig.from_dict(recorded)
    except (KeyError, TypeError):  # a checkpoint from before the settings were recorded whole
        cfg = replace(config_for(doc["method"]), adapt=AdaptConfig(**doc["adaptation"]))
    return make(doc["method"], cfg)


def assess(stem, data_path, repeats: int = 5, seed: int = 0) -> dict:
    net, norm, _, doc = checkpoint.load(stem)
    method = method_of(doc)
    d = load_npz(data_path)
    data = UserBatches(d, norm, net.config.window)
    method.prepare(data)
    r = evaluate_users(method, net, norm, data, d.users, np.random.default_rng(seed), repeats=repeats)
    gains = np.array([1 - u["adapted_mse"] / u["population_mse"] for u in r["per_user"]])
    r["sd"] = {k: float(np.std([u[k] for u in r["per_user"]], ddof=1)) if len(gains) > 1 else 0.0 for k in KEYS}
    r["gains"] = gains.tolist()
    return r


def without_recent(stem, data_path, repeats: int = 5, seed: int = 0) -> dict:
    """A window model's MSE per user when the client sends no `recent` rows: the support is read
    as the consecutive rows it is (a registration), each query row's window is that row alone
    repeated, as the service fills a window it was not sent. The draws are `assess`'s."""
    net, norm, _, doc = checkpoint.load(stem)
    method = method_of(doc)
    d = load_npz(data_path)
    data = UserBatches(d, norm, net.config.window)
    rows = data.data.rows if isinstance(data.data, WindowedRows) else data.data
    alone = WindowedRows(rows, np.repeat(np.arange(len(d))[:, None], net.config.window, 1))
    method.prepare(data)
    rng, scale, per_user = np.random.default_rng(seed), norm.target_to_position_scale(), []
    for u in d.users:
        mse = []
        for _ in range(repeats):
            s, q = data.episode_split(u, 1000, 1000, rng)
            query = alone.index(q)
            mse.append(target_mse(method.predict_adapted(net, data.data.index(s), query, user=u), query.target, scale))
        per_user.append({"user": int(u), "adapted_mse": float(np.mean(mse))})
    return {"adapted_mse": float(np.mean([r["adapted_mse"] for r in per_user])), "per_user": per_user}


def summary(r: dict, data_path, repeats: int, seed: int) -> dict:
    """What `--record` writes into the checkpoint's JSON."""
    return {"data": str(data_path), "repeats": repeats, "seed": seed, "users": len(r["per_user"])} | {
        k: r[k] for k in KEYS
    }


def markdown(r: dict) -> str:
    lines = [
        "| user | adapted | population (φ = 0) | zero-velocity | adapted vs population |",
        "|---:|---:|---:|---:|---:|",
    ]
    for u, gain in zip(r["per_user"], r["gains"], strict=True):
        lines.append(
            f"| {u['user']} | {u['adapted_mse']:.3e} | {u['population_mse']:.3e} | {u['zero_velocity_mse']:.3e} | "
            f"{gain:.1%} |"
        )
    g, sd = np.array(r["gains"]), r["sd"]
    spread = f"{g.mean():.1%} ± {g.std(ddof=1):.1%}" if len(g) > 1 else f"{g.mean():.1%}"
    lines.append(
        f"| mean ± sd | {r['adapted_mse']:.3e} ± {sd['adapted_mse']:.1e} | {r['population_mse']:.3e} ± "
        f"{sd['population_mse']:.1e} | {r['zero_velocity_mse']:.3e} ± {sd['zero_velocity_mse']:.1e} | {spread} |"
    )
    lines.append(f"users better adapted than population: {int((g > 0).sum())} of {len(g)}")
    return "\n".join(lines)

"""`fastadapt demo`: play an operator and a robot controller against a running service."""

import json
import os
import time
from pathlib import Path

import httpx
import numpy as np

from models.api import SHIPPED, Model
from models.contract import GROUPS
from research.simulated import simulate_dataset


def api_key(key: str | None, key_file: str | Path) -> str:
    """The key to call with: given, else $FASTADAPT_API_KEY, else the operator key of the key file
    that a server's first start wrote."""
    key = key or os.environ.get("FASTADAPT_API_KEY")
    if key:
        return key
    try:
        return json.loads(Path(key_file).read_text())["operator"]
    except (OSError, ValueError, KeyError) as e:
        raise OSError(f"no API key: pass --key, set FASTADAPT_API_KEY or point --key-file at the key file ({e})") from e


def run(url: str, key: str, seed: int = 2026, n_support: int = 1000, steps: int = 600, out=print) -> dict:
    # A person training never saw: a fresh population seed, one user.
    d = simulate_dataset(n_users=1, seed=seed, trials=(6, 6))
    episodes = np.unique(d.episode)
    support_rows = np.flatnonzero(np.isin(d.episode, episodes[:-1]))
    support_rows = np.random.default_rng(seed).choice(support_rows, n_support, replace=False)
    replay = np.flatnonzero(d.episode == episodes[-1])[:steps]
    user = f"demo-{seed}"

    with httpx.Client(base_url=url, timeout=30, headers={"Authorization": f"Bearer {key}"}) as c:
        info = c.get("/model").raise_for_status().json()
        out(f"service at {url}: model {info['model_version']} ({info['method']})")
        body = {"user_id": user, "support": {k: getattr(d, k)[support_rows].tolist() for k in GROUPS}}
        t = time.perf_counter()
        adapted = c.post("/adapt", json=body).raise_for_status().json()
        out(
            f"operator: POST /adapt {n_support} samples from {len(episodes) - 1} trials -> version "
            f"{adapted['version']} in {(time.perf_counter() - t) * 1e3:.1f} ms, support MSE "
            f"{adapted['support_mse_before']:.3e} -> {adapted['support_mse_after']:.3e}"
        )
        preds, lat = [], []
        for r in replay:
            t = time.perf_counter()
            p = c.post(
                "/predict",
                json={
                    "user_id": user,
                    "state": d.state[r].tolist(),
                    "robot": d.robot[r].tolist(),
                    "human": d.human[r].tolist(),
                },
            )
            lat.append(time.perf_counter() - t)
            preds.append(p.raise_for_status().json()["next_human"])

    # The population prediction (φ = 0) is computed locally when the service runs the shipped model.
    shipped = Model(SHIPPED)
    model = shipped if info["model_version"] == shipped.version else None
    sd = model.norm.std["human"] if model else d.human.std(0)
    truth = d.next_human[replay]
    mse = lambda p: float(np.mean(((np.asarray(p) - truth) / sd) ** 2))  # noqa: E731
    result = {"adapted_mse": mse(preds), "zero_velocity_mse": mse(d.human[replay])}
    if model:
        population = model.predict(model.zero_embedding(), d.state[replay], d.robot[replay], d.human[replay])
        result["population_mse"] = mse(population)
    lat_ms = np.array(lat) * 1e3
    result.update({f"latency_p{q}_ms": float(np.percentile(lat_ms, q)) for q in (50, 90, 99)})
    out(f"robot: replayed {len(replay)} steps of an unseen trial through /predict")
    out(f"  MSE adapted     {result['adapted_mse']:.3e}")
    if model:
        out(f"  MSE population  {result['population_mse']:.3e}  (phi = 0, the shipped model run locally)")
    out(f"  MSE zero-vel.   {result['zero_velocity_mse']:.3e}")
    out(
        "  latency (client, round trip) p50 {latency_p50_ms:.2f} ms, p90 {latency_p90_ms:.2f} ms, "
        "p99 {latency_p99_ms:.2f} ms".format(**result)
    )
    return result

"""`fastadapt demo`: play an operator and a robot controller against a running service, through the
client library: register a person, then ask for their next positions the three ways a robot can
(HTTP one row at a time, HTTP one batch, the binary stream), with the latency of each."""

import json
import os
import time
from pathlib import Path

import numpy as np

from clients.client import Client
from models.api import Model
from models.files import SHIPPED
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
    """Register an unseen person with episode ids, then replay another of their trials the ways a
    robot can ask: streaming (or HTTP with the `recent` rows), answered by the model that reads a
    window, and bare rows, answered by the one-step model (docs/OPERATIONS.md, "Which model answers")."""
    # A person training never saw: a fresh population seed, one user.
    d = simulate_dataset(n_users=1, seed=seed, trials=(6, 6))
    episodes = np.unique(d.episode)
    # Consecutive steps of the first trials, in time order with their trial ids: a window reads them.
    support_rows = np.flatnonzero(np.isin(d.episode, episodes[:-1]))[:n_support]
    replay = np.flatnonzero(d.episode == episodes[-1])[:steps]
    user = f"demo-{seed}"
    s, r, h = d.state[replay], d.robot[replay], d.human[replay]

    with Client(url, key) as c:
        info = c.model()
        window = info.get("window_model")
        out(f"service at {url}: model {info['model_version']} ({info['method']})")
        if window:
            out(f"  and, for clients that feed a window, model {window['model_version']} ({window['method']})")
        t = time.perf_counter()
        support = (getattr(d, k)[support_rows] for k in ("state", "robot", "human", "next_human"))
        adapted = c.adapt(user, *support, episode=d.episode[support_rows])
        out(
            f"operator: POST /adapt {len(support_rows)} samples from {len(np.unique(d.episode[support_rows]))} trials "
            f"(with episode ids) -> version {adapted['version']} in {(time.perf_counter() - t) * 1e3:.1f} ms, "
            f"support MSE {adapted['support_mse_before']:.3e} -> {adapted['support_mse_after']:.3e}"
        )
        lat = {"HTTP with recent rows, one a request": [], "stream (binary), one row a message": []}
        fed, answered_by = [], set()
        for i in range(len(replay)):
            recent = (s[max(0, i - 99) : i], r[max(0, i - 99) : i], h[max(0, i - 99) : i])
            t = time.perf_counter()
            p = c.predict(user, s[i], r[i], h[i], recent=recent)
            lat["HTTP with recent rows, one a request"].append(time.perf_counter() - t)
            fed.append(p.next_human)
            answered_by.add(p.model_version)
        with c.stream(user, binary=True) as stream:
            streamed = []
            for i in range(len(replay)):
                t = time.perf_counter()
                streamed.append(stream.predict(s[i], r[i], h[i]).next_human)
                lat["stream (binary), one row a message"].append(time.perf_counter() - t)
        t = time.perf_counter()
        bare = c.predict_batch(user, s, r, h)
        batch_ms = (time.perf_counter() - t) * 1e3
        one = c.predict(user, s[0], r[0], h[0])

    # The population prediction (φ = 0) is computed locally when the service runs the shipped model.
    shipped = Model(SHIPPED)
    model = shipped if info["model_version"] == shipped.version else None
    sd = model.norm.std["human"] if model else d.human.std(0)
    truth = d.next_human[replay]
    mse = lambda p: float(np.mean(((np.asarray(p) - truth) / sd) ** 2))  # noqa: E731
    result = {"adapted_mse": mse(fed), "bare_row_mse": mse(bare.next_human), "zero_velocity_mse": mse(h)}
    result["stream_agrees"] = bool(np.allclose(streamed, fed, atol=1e-5))
    result["batch_agrees"] = bool(np.allclose(bare.next_human[0], one.next_human, atol=1e-5))
    result["answered_by"] = sorted(answered_by)
    if model:
        result["population_mse"] = mse(model.predict(model.zero_embedding(), s, r, h))
    out(f"robot: replayed {len(replay)} steps of an unseen trial")
    out(f"  MSE streaming, or HTTP with recent rows  {result['adapted_mse']:.3e}  (model {', '.join(answered_by)})")
    out(f"  MSE bare rows                            {result['bare_row_mse']:.3e}  (model {bare.model_version})")
    if model:
        out(f"  MSE population, bare rows                {result['population_mse']:.3e}  (phi = 0, run locally)")
    out(f"  MSE zero-velocity                        {result['zero_velocity_mse']:.3e}")
    out("  the ways to ask (client round trip):")
    for name, seconds in lat.items():
        ms = np.array(seconds) * 1e3
        key_ = "http" if name.startswith("HTTP") else "stream"
        result.update({f"{key_}_latency_p{q}_ms": float(np.percentile(ms, q)) for q in (50, 99)})
        out(f"    {name:<38} p50 {np.percentile(ms, 50):.2f} ms, p99 {np.percentile(ms, 99):.2f} ms")
    out(
        f"    {'HTTP batch of bare rows, all ' + str(len(replay)) + ' at once':<38} {batch_ms:.2f} ms "
        f"({batch_ms / len(replay) * 1e3:.1f} µs a row)"
    )
    result["batch_ms"] = batch_ms
    return result

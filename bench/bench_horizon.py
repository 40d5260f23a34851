"""What a forecast over a horizon costs (docs/OPERATIONS.md, "Forecasts over a horizon").

    python bench/bench_horizon.py [--requests 1000] [--rounds 3]

One server as shipped (uvicorn, one worker, SQLite file; bench/sync_variant.py, the app plus a
route this script does not call): the one-step model, the window model and the horizon model.
A person registered with episodes; one client on a raw keep-alive socket (bench/bench_service.py)
sends, in turn for `rounds` rounds, /predict with 9 `recent` rows and /predict/horizon with the
same rows and K = 1 or K = 16 plans of T = 50 steps, or K = 32 of T = 100 (the default limits).
Prints the p50 and p99 of each request over all rounds and the server's CPU time a request (its
own and its adapt and forecast processes'); then the robot's /predict alone and beside a planner
(a process of its own at niceness 10, bench_population.py's `under_load`) that loops
/predict/horizon at the default limits, K = 32 plans of T = 100; then, in this process, what
a forecast alone costs (the plan forecaster, models/planned.py, and the window model rolled out,
models/horizon.py; one BLAS thread as the server runs them) up to those limits.
"""

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_population import under_load  # noqa: E402
from bench_service import RawClient, binary_support, latencies, start, tree_cpu_seconds  # noqa: E402

from airhockey import Plans  # noqa: E402
from models import planned  # noqa: E402
from models.api import Model  # noqa: E402
from models.files import SHIPPED_HORIZON, SHIPPED_WINDOW  # noqa: E402
from models.horizon import forecast  # noqa: E402
from research.simulated import simulate_dataset  # noqa: E402

GROUPS = ("state", "robot", "human", "next_human")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--requests", type=int, default=1000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--forecast-processes", type=int, default=1, help="FASTADAPT_FORECAST_PROCESSES (0: threads)")
    a = ap.parse_args()

    d = simulate_dataset(n_users=1, seed=123, trials=(8, 8), plans=Plans())
    eps = np.unique(d.episode)
    rows = np.concatenate([np.flatnonzero(d.episode == e)[:500] for e in eps[:2]])
    support = {**{k: getattr(d, k)[rows] for k in GROUPS}, "episode": d.episode[rows]}
    t = np.flatnonzero((d.episode == eps[2]) & (d.plan_step == 0))[0]
    now = {"user_id": "eps", **{k: getattr(d, k)[t].tolist() for k in ("state", "robot", "human")}}
    now["recent"] = {k: getattr(d, k)[t - 9 : t].tolist() for k in ("state", "robot", "human")}
    gains = dict(zip(("stiffness", "damping", "force_limit"), d.guide_gains[t].tolist(), strict=True))
    plan = {"reference": d.reference[t : t + 50].tolist(), "gains": gains}
    shifted = [{**plan, "reference": (d.reference[t : t + 50] + 0.001 * i).tolist()} for i in range(16)]
    longest = [{**plan, "reference": (d.reference[t : t + 100] + 0.001 * i).tolist()} for i in range(32)]

    tmp = tempfile.mkdtemp()
    env = {"FASTADAPT_DATABASE_URL": f"sqlite:///{tmp}/s.db", "FASTADAPT_FORECAST_PROCESSES": str(a.forecast_processes)}
    proc, url = start("sync_variant:app", env)
    key = json.loads(Path(f"{tmp}/s.keys.json").read_text())["operator"]
    cases = {
        "/predict with 9 `recent` rows": ("/predict", now),
        "/predict/horizon, K = 1 plan of T = 50": ("/predict/horizon", {**now, "plan": plan}),
        "/predict/horizon, K = 16 plans of T = 50": ("/predict/horizon", {**now, "plans": shifted}),
        "/predict/horizon, K = 32 plans of T = 100": ("/predict/horizon", {**now, "plans": longest}),
    }
    lat = {c: [] for c in cases}
    cpu = {c: [] for c in cases}
    try:
        latencies(url, "/adapt", binary_support("eps", support), 3, key)
        for _ in range(a.rounds):
            for c, (path, body) in cases.items():
                before = tree_cpu_seconds(proc.pid)
                lat[c].append(latencies(url, path, body, a.requests, key))
                cpu[c].append((tree_cpu_seconds(proc.pid) - before) / (a.requests + min(200, a.requests)) * 1e3)
        beside = {"alone": latencies(url, "/predict", now, a.requests, key)}
        planner = (plan_loop, url, key, json.dumps({**now, "plans": longest}).encode())
        beside["beside a planner looping K = 32, T = 100"] = under_load(url, key, now, a.requests, [planner])[0]
    finally:
        proc.terminate()
        proc.wait(10)
    print("| request, one client | p50 ms | p99 ms | server CPU ms a request |")
    print("|---|---:|---:|---:|")
    for c in cases:
        x = np.concatenate(lat[c])
        print(f"| {c} | {np.median(x):.3f} | {np.percentile(x, 99):.3f} | {np.median(cpu[c]):.3f} |")
    print("\n| the robot's /predict (9 `recent` rows) | p50 ms | p99 ms |\n|---|---:|---:|")
    for c, x in beside.items():
        print(f"| {c} | {np.median(x):.3f} | {np.percentile(x, 99):.3f} |")
    in_process(np.concatenate([d.state[t], d.robot[t], d.human[t]]).astype(np.float32), d.guide_gains[t])


def plan_loop(url: str, key: str, body: bytes, stop, count) -> None:
    client = RawClient(url, key)
    request = client.request("/predict/horizon", body)
    while not stop.is_set():
        assert client.send(request)[0] == 200
        count.value += 1


def in_process(row: np.ndarray, gains: np.ndarray, repeats: int = 50) -> None:
    """The plan forecaster beside the served window model rolled out (the path of a person the
    forecaster does not read), one BLAS thread as the server runs them."""
    threadpool_limits(1, user_api="blas")
    f = planned.load(SHIPPED_HORIZON)
    m = Model(SHIPPED_WINDOW)
    folded, kin = m.folded(), f.kinematics
    bias, mats = folded.bias_for(m.zero_embedding()), kin.matrices(m.dims["state"], m.dims["human"])
    window = np.repeat(row[None], f.config.window, 0)
    delta = m.zero_embedding()
    ways = {
        "plan forecaster": lambda ref, g: f.forecast(window, ref, g, delta),
        "window model rolled out": lambda ref, g: forecast(folded, bias, kin, mats, row, ref, g),
    }
    print(f"\n| forecast in process, K plans of T steps | {' | '.join(ways)} |\n|---|---:|---:|")
    for k, steps in ((1, 50), (16, 50), (32, 100)):
        reference = np.repeat(row[None, None, -2:], steps, 1).repeat(k, 0)
        g = np.repeat(gains[None].astype(np.float32), k, 0)
        cells = []
        for way in ways.values():
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                way(reference, g)
                times.append(time.perf_counter() - t0)
            cells.append(f"{np.median(times) * 1e3:.2f}")
        print(f"| K = {k}, T = {steps} | {' | '.join(cells)} |")


if __name__ == "__main__":
    main()

"""Does a planner's forecast make a robot wait? The robot's /predict (9 `recent` rows, one raw
keep-alive client, a 1 kHz control loop) alone, beside 4 busy loops that ask the server nothing
(the control), beside 4 clients looping the worst valid /predict/horizon request (K = max_plans
plans of T = max_horizon steps, `recent` at its most rows), and beside 4 streams sending the
largest forecast frames (the same plans on the stream). Each disturbing client is a process of its
own at niceness 10 (bench_isolation.py); one server as shipped (bench/sync_variant.py), with the
forecasts' rollouts in a process of their own (FASTADAPT_FORECAST_PROCESSES=1, the default),
then in the server's threads (0).

    python bench/bench_forecast_isolation.py [--requests 5000]
"""

import argparse
import functools
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_population import under_load  # noqa: E402
from bench_service import RawClient, binary_support, start  # noqa: E402
from bench_stream import RawWebSocket, wait_until  # noqa: E402

from airhockey import Plans  # noqa: E402
from models.contract import GROUPS  # noqa: E402
from research.simulated import simulate_dataset  # noqa: E402
from service.settings import Settings  # noqa: E402


def robot(url: str, key: str, body: dict, n: int, hz: float = 1000) -> np.ndarray:
    """A control loop's /predict: one request a tick at `hz` (the tick waits if an answer is late),
    as a robot sends them; milliseconds each, after a second's warm-up."""
    client = RawClient(url, key)
    request = client.request("/predict", json.dumps(body).encode())
    out = np.empty(n)
    try:
        warm = int(hz)
        t0 = time.perf_counter()
        for i in range(warm + n):
            wait_until(max(t0 + i / hz, time.perf_counter()))
            t = time.perf_counter()
            status, answer = client.send(request)
            assert status == 200, answer
            if i >= warm:
                out[i - warm] = time.perf_counter() - t
    finally:
        client.close()
    return out * 1e3


def busy_loop(stop, count) -> None:
    """The control: CPU taken from the machine with no request to the server."""
    while not stop.is_set():
        sum(range(100_000))
        count.value += 1


def horizon_loop(url: str, key: str, body: bytes, stop, count) -> None:
    client = RawClient(url, key)
    request = client.request("/predict/horizon", body)
    while not stop.is_set():
        status, body = client.send(request)
        assert status == 200, (status, body[:300])
        count.value += 1


def stream_loop(url: str, key: str, frame: bytes, stop, count) -> None:
    ws = RawWebSocket(url, "/predict/stream?user_id=eps", key)
    message = RawWebSocket.frame(frame, binary=False)
    while not stop.is_set():
        answer = ws.ask(message)
        assert b"positions" in answer, answer[:300]
        count.value += 1
    ws.close()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--requests", type=int, default=5000, help="the robot's requests, one a millisecond")
    a = ap.parse_args()
    limits = Settings()
    k, t_max, recent_max = limits.max_plans, limits.max_horizon, limits.max_recent

    d = simulate_dataset(n_users=1, seed=123, trials=(8, 8), plans=Plans(horizon=t_max))
    eps = np.unique(d.episode)
    rows = np.concatenate([np.flatnonzero(d.episode == e)[:500] for e in eps[:2]])
    support = {**{g: getattr(d, g)[rows] for g in GROUPS}, "episode": d.episode[rows]}
    t = np.flatnonzero((d.episode == eps[2]) & (d.plan_step == 0))[1]
    now = {"user_id": "eps", **{g: getattr(d, g)[t].tolist() for g in ("state", "robot", "human")}}
    robot_row = {**now, "recent": {g: getattr(d, g)[t - 9 : t].tolist() for g in ("state", "robot", "human")}}
    gains = dict(zip(("stiffness", "damping", "force_limit"), d.guide_gains[t].tolist(), strict=True))
    plans = [{"reference": (d.reference[t : t + t_max] + 0.001 * i).tolist(), "gains": gains} for i in range(k)]
    recent = {g: getattr(d, g)[t - recent_max : t].tolist() for g in ("state", "robot", "human")}
    worst = json.dumps({**now, "recent": recent, "plans": plans}).encode()
    frame = json.dumps({g: now[g] for g in ("state", "robot", "human")} | {"plans": plans}).encode()

    results = {}
    for processes in (1, 0):  # the rollouts in a process of their own (the default), then in threads
        tmp = tempfile.mkdtemp()
        env = {
            "FASTADAPT_DATABASE_URL": f"sqlite:///{tmp}/s.db",
            "FASTADAPT_STREAM_MAX_RATE_HZ": "1000000",
            "FASTADAPT_FORECAST_PROCESSES": str(processes),
        }
        proc, url = start("sync_variant:app", env)
        key = json.loads(Path(f"{tmp}/s.keys.json").read_text())["operator"]
        where = "a process" if processes else "threads"
        try:
            adapt = RawClient(url, key)
            request = adapt.request("/adapt", binary_support("eps", support))
            assert adapt.send(request.replace(b"application/json", b"application/vnd.fastadapt.support", 1))[0] == 200
            results[(where, "alone")] = (robot(url, key, robot_row, a.requests), 0.0)
            for name, load in (
                ("beside 4 busy loops that ask the server nothing (the control)", (busy_loop,)),
                ("beside 4 clients looping the worst /predict/horizon", (horizon_loop, url, key, worst)),
                ("beside 4 streams of the largest forecast frames", (stream_loop, url, key, frame)),
            ):
                loop = functools.partial(robot, url, key, robot_row, a.requests)  # the 1 kHz robot
                results[(where, name)] = under_load(url, key, robot_row, a.requests, [load] * 4, loop)
        finally:
            proc.terminate()
            proc.wait(30)

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"command: python bench/bench_forecast_isolation.py --requests {a.requests}")
    print(f"worst horizon body: {len(worst):,} bytes (K = {k}, T = {t_max}, {recent_max} recent rows); ")
    print(f"largest forecast frame: {len(frame):,} bytes\n")
    print("| forecasts rolled out in | the robot's /predict | p50 ms | p99 ms | p99 ÷ alone | disturbing requests/s |")
    print("|---|---|---:|---:|---:|---:|")
    for (where, name), (ms, rate) in results.items():
        p99, alone = np.percentile(ms, 99), np.percentile(results[(where, "alone")][0], 99)
        print(f"| {where} | {name} | {np.median(ms):.3f} | {p99:.3f} | {p99 / alone:.2f} | {rate:.1f} |")


if __name__ == "__main__":
    main()

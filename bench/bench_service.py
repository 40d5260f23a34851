"""Service benchmark on loopback: /predict against a bare constant endpoint, /predict/batch, /adapt.

    python bench/bench_service.py [--requests 3000] [--duration 10]

Starts both servers itself (uvicorn, one worker each), prints a markdown table.
"""

import argparse
import json
import os
import platform
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from models.simulated import simulate_dataset  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(app: str, env: dict) -> tuple[subprocess.Popen, str]:
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", app, "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
        cwd=ROOT,
        env={**os.environ, **env, "PYTHONPATH": f"{ROOT}:{ROOT / 'bench'}"},
    )
    url = f"http://127.0.0.1:{port}"
    for _ in range(300):
        try:
            if httpx.get(url + "/docs", timeout=1).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            time.sleep(0.1)
    proc.kill()
    raise RuntimeError(f"{app} did not start")


def latencies(client: httpx.Client, path: str, body: dict, n: int) -> np.ndarray:
    payload = json.dumps(body).encode()
    headers = {"content-type": "application/json"}
    for _ in range(min(200, n)):  # warm-up
        client.post(path, content=payload, headers=headers)
    out = np.empty(n)
    for i in range(n):
        t = time.perf_counter()
        r = client.post(path, content=payload, headers=headers)
        out[i] = time.perf_counter() - t
        assert r.status_code == 200, r.text
    return out * 1e3


def wrk_throughput(url: str, body: dict, duration: int, connections: int = 8) -> float | None:
    if not shutil.which("wrk"):
        return None
    with tempfile.NamedTemporaryFile("w", suffix=".lua", delete=False) as f:
        f.write(
            f'wrk.method = "POST"\nwrk.body = {json.dumps(json.dumps(body))}\n'
            'wrk.headers["Content-Type"] = "application/json"\n'
        )
    out = subprocess.run(
        ["wrk", "-t2", f"-c{connections}", f"-d{duration}s", "-s", f.name, url + "/predict"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    non2xx = [line for line in out.splitlines() if "Non-2xx" in line]
    assert not non2xx, out
    return float(next(line for line in out.splitlines() if line.startswith("Requests/sec")).split()[1])


def pct(a: np.ndarray) -> str:
    return f"{np.percentile(a, 50):.3f} | {np.percentile(a, 99):.3f}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--requests", type=int, default=3000)
    ap.add_argument("--duration", type=int, default=10, help="seconds of wrk load per server")
    a = ap.parse_args()

    d = simulate_dataset(n_users=2, seed=123, trials=(8, 8))
    rows = np.flatnonzero(d.user == 0)

    def support(n):
        r = rows[:n]
        return {k: getattr(d, k)[r].tolist() for k in ("state", "robot", "human", "next_human")}

    one = {
        "user_id": "bench",
        "state": d.state[rows[5]].tolist(),
        "robot": d.robot[rows[5]].tolist(),
        "human": d.human[rows[5]].tolist(),
    }
    batch = {"user_id": "bench", **{k: getattr(d, k)[rows[:1000]].tolist() for k in ("state", "robot", "human")}}

    tmp = tempfile.mkdtemp()
    svc, svc_url = start("sync_variant:app", {"FASTADAPT_DATABASE_URL": f"sqlite:///{tmp}/bench.db"})
    bare, bare_url = start("bare_app:app", {})
    try:
        with httpx.Client(base_url=svc_url) as c, httpx.Client(base_url=bare_url) as b:
            assert c.post("/adapt", json={"user_id": "bench", "support": support(1000)}).status_code == 200
            lat_bare = latencies(b, "/predict", one, a.requests)
            lat_async = latencies(c, "/predict", one, a.requests)
            lat_sync = latencies(c, "/predict_sync", one, a.requests)
            lat_batch = latencies(c, "/predict/batch", batch, 200)
            adapt = {
                n: latencies(c, "/adapt", {"user_id": f"a{n}", "support": support(n)}, 30) for n in (100, 1000, 5000)
            }
        tp_bare = wrk_throughput(bare_url, one, a.duration)
        tp_svc = wrk_throughput(svc_url, one, a.duration)
    finally:
        for p in (svc, bare):
            p.terminate()
            p.wait()
        shutil.rmtree(tmp)

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"command: python bench/bench_service.py --requests {a.requests} --duration {a.duration}\n")
    print("| request | p50 ms | p99 ms |")
    print("|---|---:|---:|")
    print(f"| bare constant endpoint, one client | {pct(lat_bare)} |")
    print(f"| /predict (async handler), one client | {pct(lat_async)} |")
    print(f"| /predict as a sync handler, one client | {pct(lat_sync)} |")
    print(f"| /predict/batch, 1,000 rows | {pct(lat_batch)} |")
    for n, lat in adapt.items():
        print(f"| /adapt, {n:,} samples | {pct(lat)} |")
    if tp_bare:
        print(
            f"\nThroughput, wrk -t2 -c8 -d{a.duration}s: bare {tp_bare:,.0f} req/s, /predict {tp_svc:,.0f} req/s "
            f"({tp_svc / tp_bare:.0%} of bare)"
        )
    else:
        print("\n(wrk not installed: throughput skipped; apt-get install wrk)")
    print(f"\nmedians: /adapt 1,000 = {statistics.median(adapt[1000]):.1f} ms")


if __name__ == "__main__":
    main()

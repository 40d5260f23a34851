"""Several processes on one store: how fast a change reaches the other replica, and what PostgreSQL
and a second worker do to /predict and /adapt.

    python bench/bench_replicas.py [--changes 200] [--duration 20] [--rounds 4]

Needs a PostgreSQL server (FASTADAPT_BENCH_PG, default postgresql://postgres@127.0.0.1:5432/test);
makes and drops a database of its own. Starts every server itself (`fastadapt serve`, default
settings: the change feed is read every 0.2 s, and on PostgreSQL also on each NOTIFY).

Propagation: replica A adapts (a new version) or deletes a person; from A's answer, the time until
replica B answers /predict with the change, polled back to back over one keep-alive connection
(about 0.3 ms a poll). A random pause before each change lets it fall anywhere in B's polling
cycle. Throughput: wrk -t1 -c8 on /predict, alternating between the servers.
"""

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from bench_service import RawClient, free_port, wrk  # noqa: E402

from research.simulated import simulate_dataset  # noqa: E402

PG = os.environ.get("FASTADAPT_BENCH_PG", "postgresql://postgres@127.0.0.1:5432/test")


def serve(url: str, key_file: Path, workers: int = 1) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {**os.environ, "FASTADAPT_DATABASE_URL": url, "FASTADAPT_KEY_FILE": str(key_file)}
    cmd = [sys.executable, "fastadapt.py", "serve", "--port", str(port), "--log-level", "warning"]
    proc = subprocess.Popen([*cmd, "--workers", str(workers)], cwd=ROOT, env=env)
    base = f"http://127.0.0.1:{port}"
    for _ in range(600):
        try:
            if httpx.get(base + "/readyz", timeout=1).status_code == 200:
                return proc, base
        except httpx.HTTPError:
            time.sleep(0.1)
    proc.kill()
    raise RuntimeError("server did not start")


def propagation(a_url: str, b_url: str, key: str, support: dict, row: dict, n: int) -> np.ndarray:
    """Milliseconds from A's answer to B serving the change, for n changes (adapts and deletes)."""
    a, b = RawClient(a_url, key), RawClient(b_url, key)
    rng = np.random.default_rng(0)
    out = []
    try:
        for i in range(n):
            user = f"prop{i // 4}"
            deleting = i % 4 == 3  # three new versions, then a delete, per person
            time.sleep(rng.uniform(0, 0.25))  # so changes fall anywhere in B's polling cycle
            if deleting:
                req = f"DELETE /users/{user} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {key}\r\n\r\n".encode()
                status, _ = a.send(req)
                assert status == 204
            else:
                status, body = a.send(a.request("/adapt", json.dumps({"user_id": user, "support": support}).encode()))
                assert status == 200, body
                version = json.loads(body)["version"]
            t0 = time.perf_counter()
            poll = b.request("/predict", json.dumps({"user_id": user, **row}).encode())
            while True:
                status, body = b.send(poll)
                if deleting and status == 404:
                    break
                if not deleting and status == 200 and json.loads(body)["embedding_version"] == version:
                    break
                if time.perf_counter() - t0 > 30:
                    raise RuntimeError("a change did not arrive in 30 s")
            out.append((time.perf_counter() - t0) * 1e3)
    finally:
        a.close()
        b.close()
    return np.array(out)


def adapt_ms(url: str, key: str, support: dict, n: int = 20) -> np.ndarray:
    c = RawClient(url, key)
    req = c.request("/adapt", json.dumps({"user_id": "adapt-bench", "support": support}).encode())
    for _ in range(3):
        c.send(req)
    out = []
    for _ in range(n):
        t = time.perf_counter()
        assert c.send(req)[0] == 200
        out.append((time.perf_counter() - t) * 1e3)
    c.close()
    return np.array(out)


def main() -> None:
    import psycopg

    ap = argparse.ArgumentParser()
    ap.add_argument("--changes", type=int, default=200)
    ap.add_argument("--duration", type=float, default=20, help="seconds of wrk load per server, all rounds")
    ap.add_argument("--rounds", type=int, default=4)
    a = ap.parse_args()

    d = simulate_dataset(n_users=1, seed=123, trials=(8, 8))
    rows = np.arange(1000)
    support = {k: getattr(d, k)[rows].tolist() for k in ("state", "robot", "human", "next_human")}
    row = {k: getattr(d, k)[1500].tolist() for k in ("state", "robot", "human")}

    tmp = Path(tempfile.mkdtemp())
    db = f"fastadapt_bench_{uuid.uuid4().hex[:8]}"
    with psycopg.connect(PG, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{db}"')
    info = psycopg.conninfo.conninfo_to_dict(PG)
    stores = {
        "SQLite": f"sqlite:///{tmp}/bench.db",
        "PostgreSQL": f"postgresql+psycopg://{info.get('user', 'postgres')}@{info['host']}:{info.get('port', 5432)}"
        f"/{db}",
    }
    procs, prop, adapt, targets = [], {}, {}, {}
    try:
        for name, url in stores.items():
            keys = tmp / f"{name}.keys.json"
            pa, ua = serve(url, keys)
            pb, ub = serve(url, keys)
            procs += [pa, pb]
            key = json.loads(keys.read_text())["operator"]
            prop[name] = propagation(ua, ub, key, support, row, a.changes)
            adapt[name] = adapt_ms(ua, key, support)
            targets[f"/predict, {name}, 1 worker"] = (ua, pa.pid, key)
        pw, uw = serve(stores["SQLite"], tmp / "SQLite.keys.json", workers=2)
        procs.append(pw)
        targets["/predict, SQLite, 2 workers"] = (
            uw,
            None,
            json.loads((tmp / "SQLite.keys.json").read_text())["operator"],
        )
        for url, _, key in list(targets.values())[:2]:  # the person /predict asks for under load
            c = RawClient(url, key)
            assert c.send(c.request("/adapt", json.dumps({"user_id": "load", "support": support}).encode()))[0] == 200
            c.close()
        time.sleep(1)  # the 2-worker server learns of "load" through the feed
        load = {name: [] for name in targets}
        if shutil.which("wrk"):
            scripts = {}
            for name, (_, _, key) in targets.items():
                with tempfile.NamedTemporaryFile("w", suffix=".lua", delete=False) as f:
                    f.write(
                        f'wrk.method = "POST"\nwrk.body = {json.dumps(json.dumps({"user_id": "load", **row}))}\n'
                        'wrk.headers["Content-Type"] = "application/json"\n'
                        f'wrk.headers["Authorization"] = "Bearer {key}"\n'
                    )
                scripts[name] = f.name
            for _ in range(a.rounds):
                for name, (url, pid, _) in targets.items():
                    load[name].append(wrk(url + "/predict", scripts[name], a.duration / a.rounds, pid)[0])
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(20)
        with psycopg.connect(PG, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{db}" WITH (FORCE)')
        shutil.rmtree(tmp, ignore_errors=True)

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(
        f"command: python bench/bench_replicas.py --changes {a.changes} --duration {a.duration:g} --rounds {a.rounds}\n"
    )
    print(f"Propagation, replica A to replica B, {a.changes} changes (3 adapts then a delete, per person):\n")
    print("| store | p50 ms | p99 ms | max ms |")
    print("|---|---:|---:|---:|")
    for name, ms in prop.items():
        print(f"| {name} | {np.percentile(ms, 50):.1f} | {np.percentile(ms, 99):.1f} | {ms.max():.1f} |")
    print("\n| /adapt, 1,000 samples, one client | p50 ms | p99 ms |")
    print("|---|---:|---:|")
    for name, ms in adapt.items():
        print(f"| {name} | {np.percentile(ms, 50):.1f} | {np.percentile(ms, 99):.1f} |")
    if any(load.values()):
        print(f"\nThroughput, wrk -t1 -c8, {a.rounds} alternating rounds of {a.duration / a.rounds:g} s:\n")
        print("| server | req/s, median (min–max) |")
        print("|---|---:|")
        for name, rates in load.items():
            r = np.array(rates)
            print(f"| {name} | {np.median(r):,.0f} ({r.min():,.0f}–{r.max():,.0f}) |")


if __name__ == "__main__":
    main()

"""The robot beside a dashboard that pages live quality over a big scored population, on loopback:

1. N people written straight into the store (bench_population.py's `populate`), one `all` server;
2. each person streamed once (a WebSocket, 4 consecutive rows, closed; two client processes), so
   the process holds N live books;
3. the robot's /predict latency (this process, a keep-alive connection): idle, and while a
   dashboard (a process of its own at niceness 10, as in bench_isolation.py) loops
   GET /dashboard/quality pages of 500 across the whole population and GET /users/{id}/quality.

    python bench/bench_quality_isolation.py [--people 100000] [--requests 3000]
"""

import argparse
import json
import multiprocessing
import os
import platform
import signal
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from bench_isolation import serve  # noqa: E402
from bench_population import populate, rss_mb, under_load  # noqa: E402
from bench_service import latencies  # noqa: E402
from bench_stream import RawWebSocket  # noqa: E402

from research.simulated import simulate_dataset  # noqa: E402


def stream_each(url: str, key: str, ids: list[str], frames: list[bytes]) -> None:
    for u in ids:
        ws = RawWebSocket(url, f"/predict/stream?user_id={u}", key)
        for f in frames:
            ws.ask(f)
        ws.close()


def quality_pages(url: str, key: str, people: int, stop, count) -> None:
    rng = np.random.default_rng(0)
    with httpx.Client(base_url=url, headers={"authorization": f"Bearer {key}"}, timeout=30) as c:
        while not stop.is_set():
            offset = int(rng.integers(0, max(1, people - 500)))
            page = c.get("/dashboard/quality", params={"offset": offset, "limit": 500})
            assert page.status_code == 200, page.text
            person = f"p{int(rng.integers(people)):06d}"
            assert c.get(f"/users/{person}/quality").status_code == 200
            count.value += 2


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--people", type=int, default=100_000)
    ap.add_argument("--requests", type=int, default=3000, help="/predict round trips per condition")
    a = ap.parse_args()

    d = simulate_dataset(n_users=2, seed=123, trials=(8, 8))
    rows = np.flatnonzero(d.user == 0)
    support = {k: getattr(d, k)[rows[:1000]].tolist() for k in ("state", "robot", "human", "next_human")}
    one = {"user_id": "p000000", **{k: getattr(d, k)[rows[1500]].tolist() for k in ("state", "robot", "human")}}
    joined = np.concatenate([d.state, d.robot, d.human], 1).astype("<f4")
    frames = [RawWebSocket.frame(joined[r].tobytes(), binary=True) for r in rows[2000:2004]]
    tmp = tempfile.mkdtemp()
    db = f"sqlite:///{tmp}/q.db"
    populate(db, a.people, support)
    env = {"FASTADAPT_DATABASE_URL": db, "FASTADAPT_KEY_FILE": f"{tmp}/keys.json", "FASTADAPT_LIVE_RETENTION_S": "7200"}
    proc, url = serve(env, "all")
    try:
        keys = json.loads(Path(f"{tmp}/keys.json").read_text())
        auth = {"authorization": f"Bearer {keys['dashboard']}"}
        rss_before = rss_mb(proc.pid)
        ids = [f"p{i:06d}" for i in range(a.people)]
        t0 = time.perf_counter()
        workers = [
            multiprocessing.Process(target=stream_each, args=(url, keys["robot"], ids[i::2], frames)) for i in range(2)
        ]
        for w in workers:
            w.start()
        for w in workers:
            w.join()
        streamed_s = time.perf_counter() - t0
        time.sleep(1)
        total = httpx.get(url + "/dashboard/quality", params={"limit": 1}, headers=auth).json()["total"]
        rss_after = rss_mb(proc.pid)
        latency = {"idle": (latencies(url, "/predict", one, a.requests, keys["robot"]), None)}
        board = (quality_pages, url, keys["dashboard"], a.people)
        latency["a dashboard pages /dashboard/quality"] = under_load(url, keys["robot"], one, a.requests, [board])
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"command: python bench/bench_quality_isolation.py --people {a.people} --requests {a.requests}")
    print(f"{a.people:,} people streamed once in {streamed_s:.0f} s; /dashboard/quality total {total:,}; "
          f"server RSS {rss_before:.0f} MB before, {rss_after:.0f} MB after\n")  # fmt: skip
    idle_p99 = np.percentile(latency["idle"][0], 99)
    print(f"| condition, {a.people:,} scored people | dashboard requests/s | /predict p50 ms | p99 ms | p99 ÷ idle |")
    print("|---|---:|---:|---:|---:|")
    for name, (ms, rate) in latency.items():
        r = f"{rate:,.0f}" if rate is not None else ""
        p50, p99 = np.percentile(ms, 50), np.percentile(ms, 99)
        print(f"| {name} | {r} | {p50:.3f} | {p99:.3f} | {p99 / idle_p99:.2f} |")


if __name__ == "__main__":
    main()

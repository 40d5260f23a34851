"""A year of writes in minutes: two processes write to one store while each prunes it as a server
does, and the change table's size is read at the end; then what pruning costs a write: /adapt's
latency on two servers alike but for pruning, in alternating rounds.

    python bench/bench_retention.py [--writes 100000] [--retention 5] [--rounds 6]
"""

import argparse
import json
import multiprocessing
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from bench_isolation import serve  # noqa: E402
from bench_service import binary_support, latencies  # noqa: E402

from research.simulated import simulate_dataset  # noqa: E402
from service.store import queries  # noqa: E402
from service.store.db import make_engine, session_factory  # noqa: E402
from service.store.orm import Change  # noqa: E402
from service.values import Caller, NewEmbedding  # noqa: E402


def writer(url: str, first: int, n: int, retention: float, done) -> None:
    """n small embeddings, one transaction each, as an /adapt writes them; prunes every second."""
    sessions = session_factory(make_engine(url), write=True)
    rng = np.random.default_rng(first)
    support = {k: rng.normal(size=(10, w)).astype(np.float32) for k, w in
               (("state", 12), ("robot", 2), ("human", 2), ("next_human", 2))}  # fmt: skip
    caller, last = Caller("bench", "operator"), time.monotonic()
    for i in range(first, first + n):
        new = NewEmbedding(rng.normal(size=32), "bench", 1.0, 0.5, support)
        with sessions() as s:
            queries.add_embedding(s, f"u{i % 5000}", new, caller, 3)
        if time.monotonic() - last > 1:
            with sessions() as s:
                queries.prune(s, retention, 86400, None)
            last = time.monotonic()
        done.value += 1


def table_size(url: str) -> int:
    from sqlalchemy import func, select

    with session_factory(make_engine(url))() as s:
        return s.scalar(select(func.count()).select_from(Change))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--writes", type=int, default=100_000)
    ap.add_argument("--retention", type=float, default=5.0, help="FASTADAPT_CHANGE_RETENTION_S of the writers")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--adapts", type=int, default=50, help="/adapt calls a round on each server")
    a = ap.parse_args()
    tmp = tempfile.mkdtemp()
    url = f"sqlite:///{tmp}/writes.db"
    store_engine = make_engine(url)
    from service.store.migrate import upgrade_to_head

    upgrade_to_head(store_engine)
    done = multiprocessing.Value("i", 0)
    half = a.writes // 2
    t = time.perf_counter()
    procs = [multiprocessing.Process(target=writer, args=(url, k * half, half, a.retention, done)) for k in (0, 1)]
    for p in procs:
        p.start()
    peak = 0
    while any(p.is_alive() for p in procs):
        time.sleep(1)
        peak = max(peak, table_size(url))
    seconds = time.perf_counter() - t
    size = table_size(url)

    d = simulate_dataset(n_users=1, seed=123, trials=(8, 8))
    support = {k: getattr(d, k)[:1000].tolist() for k in ("state", "robot", "human", "next_human")}
    body = binary_support("bench", support)
    servers = {}
    for name, env in (
        (
            "pruning every 0.2 s, changes kept 1 s",
            {"FASTADAPT_PRUNE_INTERVAL_S": "0.2", "FASTADAPT_CHANGE_RETENTION_S": "1"},
        ),
        ("no pruning", {"FASTADAPT_PRUNE_INTERVAL_S": "1000000"}),
    ):
        env = {**env, "FASTADAPT_DATABASE_URL": f"sqlite:///{tmp}/{len(servers)}.db",
               "FASTADAPT_KEY_FILE": f"{tmp}/{len(servers)}.keys.json"}  # fmt: skip
        proc, server_url = serve(env, "all")
        servers[name] = (proc, server_url, json.loads(Path(env["FASTADAPT_KEY_FILE"]).read_text())["operator"])
    lat = {name: [] for name in servers}
    try:
        for r in range(a.rounds):
            for name in list(servers)[:: 1 if r % 2 == 0 else -1]:
                _, u, k = servers[name]
                lat[name].append(latencies(u, "/adapt", body, a.adapts, k))  # bytes: the binary form
    finally:
        for proc, _, _ in servers.values():
            proc.terminate()
            proc.wait()

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"command: python bench/bench_retention.py --writes {a.writes} --retention {a.retention:g} "
          f"--rounds {a.rounds} --adapts {a.adapts}\n")  # fmt: skip
    print("| two processes writing to one SQLite file, each pruning every second | value |\n|---|---:|")
    print(f"| writes | {done.value:,} in {seconds:.0f} s ({done.value / seconds:,.0f}/s) |")
    print(f"| change table rows at the end | {size:,} |")
    print(f"| change table rows at most (read every second) | {peak:,} |")
    print(f"\n/adapt, 1,000 samples (binary), {a.rounds} alternating rounds of {a.adapts}:\n")
    print("| server | p50 ms | p99 ms | per-round p50 ms, min–max |\n|---|---:|---:|---:|")
    for name, runs in lat.items():
        ms = np.concatenate(runs)
        medians = [np.median(x) for x in runs]
        print(f"| {name} | {np.median(ms):.2f} | {np.percentile(ms, 99):.2f} | {min(medians):.2f}–{max(medians):.2f} |")


if __name__ == "__main__":
    main()

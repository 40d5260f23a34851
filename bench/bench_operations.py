"""Running it for months: the time to re-adapt 1,000 people (1,000 samples each) to a checkpoint,
and what the metrics cost /predict.

    python bench/bench_operations.py [--people 1000] [--duration 40] [--rounds 8]

Re-adaptation: a SQLite file (and a PostgreSQL database, where FASTADAPT_BENCH_PG reaches one)
filled with `people` people whose newest embedding is of another model, each with a 1,000-row
support set; then `readapt_all` with the shipped model, one torch thread, as `fastadapt readapt`
runs it. Metrics: wrk -t1 -c8 on /predict against two servers, FASTADAPT_METRICS on and off,
in alternating rounds (off, on, on, off, ...: neither side always goes first); each server on one
core and wrk on the other (where there are two), so the load generator does not take the server's
core in some rounds and not in others; half the rounds with the servers started in the other
order. Throughput, and the server's CPU time per request (/proc).
"""

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
import uuid
from pathlib import Path
from types import SimpleNamespace

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from bench_service import RawClient, start, wrk  # noqa: E402

from models.api import Model  # noqa: E402
from research.simulated import simulate_dataset  # noqa: E402
from service.domain.readapt import readapt_all  # noqa: E402
from service.domain.runtime import Models  # noqa: E402
from service.http.observe import Observe  # noqa: E402
from service.store import queries  # noqa: E402
from service.store.db import make_engine, session_factory  # noqa: E402
from service.store.migrate import upgrade_to_head  # noqa: E402
from service.values import Caller, NewEmbedding  # noqa: E402

PG = os.environ.get("FASTADAPT_BENCH_PG", "postgresql://postgres@127.0.0.1:5432/test")


def readapt_seconds(url: str, model: Model, support: dict, people: int) -> tuple[float, int]:
    engine = make_engine(url)
    upgrade_to_head(engine)
    sessions = session_factory(engine, write=True)
    old = NewEmbedding(np.zeros(32), "an-older-model", 1.0, 1.0, support)
    for i in range(people):
        with sessions() as s:
            queries.add_embedding(s, f"p{i:05d}", old, Caller("bench", "operator"), 100)
    t = time.perf_counter()
    report = readapt_all(sessions, Models(model), Caller("bench", "operator"), 100)
    seconds = time.perf_counter() - t
    engine.dispose()
    return seconds, len(report.done)


def histogram_work_us(n: int = 200_000) -> float:
    """What metrics add to a /predict request, alone: the middleware's clock read and observation
    (the request id and the rest of the middleware run with metrics off too)."""
    scope = {"route": SimpleNamespace(path="/predict"), "method": "POST", "state": {}}
    middleware = Observe(None, metrics=True, json_log=False)
    t = time.perf_counter()
    for _ in range(n):
        middleware.record(scope, b"id", 200, time.perf_counter() - t)
    return (time.perf_counter() - t) / n * 1e6


def metrics_rounds(order, tmp: Path, support: dict, row: dict, seconds: float, rounds: int, pinned: bool):
    """Start the two servers in `order`, then `rounds` of wrk on each (off, on, on, off, ...)."""
    servers, load = {}, {name: [] for name in order}
    try:
        for name in order:
            env = {} if name == "metrics on" else {"FASTADAPT_METRICS": "false"}
            db_url = f"sqlite:///{tmp}/{name.replace(' ', '_')}_{order[0][-2:]}.db"
            proc, url = start("sync_variant:app", {"FASTADAPT_DATABASE_URL": db_url, **env})
            key = json.loads(Path(db_url[len("sqlite:///") :]).with_suffix(".keys.json").read_text())["operator"]
            c = RawClient(url, key)
            body = json.dumps({"user_id": "b", "support": {k: v.tolist() for k, v in support.items()}}).encode()
            assert c.send(c.request("/adapt", body))[0] == 200
            c.close()
            script = tmp / f"{name.replace(' ', '_')}.lua"
            script.write_text(
                f'wrk.method = "POST"\nwrk.body = {json.dumps(json.dumps({"user_id": "b", **row}))}\n'
                f'wrk.headers["Content-Type"] = "application/json"\nwrk.headers["Authorization"] = "Bearer {key}"\n'
            )
            servers[name] = (proc, url, str(script))
            if pinned:
                for thread in os.listdir(f"/proc/{proc.pid}/task"):  # torch's threads included
                    os.sched_setaffinity(int(thread), {1})
        for i in range(rounds):
            for name in sorted(servers, reverse=i % 2 == 1):
                proc, url, script = servers[name]
                load[name].append(wrk(url + "/predict", script, seconds, proc.pid, 0 if pinned else None))
    finally:
        for proc, _, _ in servers.values():
            proc.terminate()
            proc.wait()
    return load.items()


def main() -> None:
    import psycopg
    import torch

    ap = argparse.ArgumentParser()
    ap.add_argument("--people", type=int, default=1000)
    ap.add_argument("--duration", type=float, default=40)
    ap.add_argument("--rounds", type=int, default=8)
    a = ap.parse_args()
    torch.set_num_threads(1)

    d = simulate_dataset(n_users=1, seed=123, trials=(8, 8))
    support = {k: getattr(d, k)[:1000].astype(np.float32) for k in ("state", "robot", "human", "next_human")}
    row = {k: getattr(d, k)[1500].tolist() for k in ("state", "robot", "human")}
    model = Model()
    tmp = Path(tempfile.mkdtemp())
    timings = {"SQLite": readapt_seconds(f"sqlite:///{tmp}/readapt.db", model, support, a.people)}
    db = f"fastadapt_bench_{uuid.uuid4().hex[:8]}"
    try:
        with psycopg.connect(PG, autocommit=True, connect_timeout=3) as conn:
            conn.execute(f'CREATE DATABASE "{db}"')
        info = psycopg.conninfo.conninfo_to_dict(PG)
        url = f"postgresql+psycopg://{info.get('user', 'postgres')}@{info['host']}:{info.get('port', 5432)}/{db}"
        timings["PostgreSQL"] = readapt_seconds(url, model, support, a.people)
        with psycopg.connect(PG, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{db}" WITH (FORCE)')
    except psycopg.OperationalError as e:
        print(f"(PostgreSQL skipped: {e})")

    # The server started first answered a few percent slower in every run, whichever it was: each
    # half of the rounds starts the two in the other order.
    pinned = len(os.sched_getaffinity(0)) >= 2
    load = {"metrics on": [], "metrics off": []}
    for order in (("metrics on", "metrics off"), ("metrics off", "metrics on")):
        for name, result in metrics_rounds(order, tmp, support, row, a.duration / a.rounds, a.rounds // 2, pinned):
            load[name] += result
    shutil.rmtree(tmp, ignore_errors=True)

    print(
        f"command: python bench/bench_operations.py --people {a.people} --duration {a.duration:g} --rounds {a.rounds}\n"
    )
    print(f"| re-adapting {a.people:,} people, 1,000 samples each | seconds | people/s |")
    print("|---|---:|---:|")
    for name, (seconds, done) in timings.items():
        assert done == a.people
        print(f"| {name} | {seconds:.1f} | {done / seconds:.1f} |")
    on, off = np.array(load["metrics on"]), np.array(load["metrics off"])
    where = "server on core 1, wrk on core 0" if pinned else "unpinned"
    print(f"\n| /predict, wrk -t1 -c8, {a.rounds} alternating rounds, {where} | req/s, median (min–max) ", end="")
    print("| server CPU µs a request, median (min–max) |\n|---|---:|---:|")
    for name, r in (("metrics on", on), ("metrics off", off)):
        rate, cpu = r[:, 0], r[:, 1]
        print(
            f"| {name} | {np.median(rate):,.0f} ({rate.min():,.0f}–{rate.max():,.0f}) "
            f"| {np.median(cpu):.1f} ({cpu.min():.1f}–{cpu.max():.1f}) |"
        )
    print(f"\nthe histogram's work alone (clock read and observation): {histogram_work_us():.2f} µs a request")
    print(f"\nmetrics on ÷ off, all rounds' requests together: {on[:, 0].sum() / off[:, 0].sum():.1%}")
    ratio, cost = on[:, 0] / off[:, 0], off[:, 1] / on[:, 1]
    for what, r in (("throughput", ratio), ("throughput the CPU time implies (off's µs ÷ on's)", cost)):
        spread = f"(min {r.min():.1%}, max {r.max():.1%})"
        print(f"\nmetrics on ÷ off, {what}, per round: median {np.median(r):.1%} {spread}")


if __name__ == "__main__":
    main()

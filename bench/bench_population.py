"""A big population and a dead adapt process, as the robots see them. In one run, on loopback:

1. the memory (RSS) of one `all` server process serving N people against an empty store;
2. a robot's /predict latency with N people: idle, and while an operator registers people in a
   loop and a dashboard polls /dashboard/map and /users/{id}/similar (each a process of its own);
3. a kill -9 of the adapt process while an operator registers: the time from the kill to the next
   successful /adapt, with the warm spare (the default) and without it, and the robot's p99 meanwhile.

The N people are written straight into the store (one real embedding, jittered per person), as a
long-running deployment would have registered them; the server loads them at start.

    python bench/bench_population.py [--people 100000] [--requests 3000] [--kills 3]
"""

import argparse
import json
import multiprocessing
import os
import platform
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from bench_isolation import dashboard, disturbing, serve  # noqa: E402
from bench_service import RawClient, binary_support, latencies  # noqa: E402

from research.simulated import simulate_dataset  # noqa: E402

SUPPORT_MEDIA = "application/vnd.fastadapt.support"


def populate(url: str, people: int, support: dict) -> None:
    """`people` registered people in the store at `url`: one real adaptation, its embedding
    jittered per person (so the map has a spread), rows inserted in bulk."""
    from sqlalchemy import insert

    from models.api import Model
    from models.contract import GROUPS
    from service.settings import Settings
    from service.start.prepare import open_store
    from service.store.orm import Embedding, User

    model = Model()
    phi, report = model.adapt(*(np.asarray(support[g], np.float32) for g in GROUPS))
    raw = np.concatenate([np.asarray(support[g], np.float32) for g in GROUPS], 1).tobytes()
    rng = np.random.default_rng(0)
    engine = open_store(Settings(database_url=url))
    dims = model.dims
    with engine.begin() as conn:
        for start in range(0, people, 10_000):
            ids = [f"p{i:06d}" for i in range(start, min(people, start + 10_000))]
            conn.execute(insert(User), [{"id": u, "current_version": 1} for u in ids])
            conn.execute(
                insert(Embedding),
                [
                    {
                        "user_id": u,
                        "version": 1,
                        "model_version": model.version,
                        "vector": (phi + 0.1 * rng.standard_normal(phi.shape)).tolist(),
                        "support_mse_before": report.support_mse_before,
                        "support_mse_after": report.support_mse_after,
                        "n_support": report.n_support,
                        "support_dims": dims,
                        "support": raw,
                        "created_by": "bench",
                    }
                    for u in ids
                ],
            )
    engine.dispose()


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def adapt_processes(pid: int) -> list[int]:
    """The spawned adapt processes of server `pid` (not its resource tracker), oldest first."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmd = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        if ppid == pid and b"multiprocessing.spawn" in cmd and b"resource_tracker" not in cmd:
            out.append(int(entry.name))
    return sorted(out)


def registering(url: str, key: str, support: dict, stop, count) -> None:
    """An operator registering new people in a loop (binary supports)."""
    client = RawClient(url, key)
    i = 0
    while not stop.is_set():
        request = client.request("/adapt", binary_support(f"new{i:06d}", support))
        assert client.send(request.replace(b"application/json", SUPPORT_MEDIA.encode(), 1))[0] == 200
        count.value += 1
        i += 1


def robot_while(url: str, key: str, one: dict, stop: threading.Event, out: list) -> None:
    """/predict round trips until `stop`: (time, ms) pairs."""
    client = RawClient(url, key)
    request = client.request("/predict", json.dumps(one).encode())
    while not stop.is_set():
        t = time.perf_counter()
        status, _ = client.send(request)
        out.append((t, (time.perf_counter() - t) * 1e3))
        assert status == 200
    client.close()


def recovery(url: str, proc, keys: dict, support: dict, one: dict, processes: int) -> tuple[float, float, float]:
    """Kill the serving adapt process while an operator registers; (seconds to the next 200 of
    /adapt, robot p99 ms in that time, robot p99 ms in the 2 s before the kill)."""
    body = binary_support("killed", support)
    headers = {"authorization": f"Bearer {keys['operator']}", "content-type": SUPPORT_MEDIA}
    with httpx.Client(base_url=url, headers=headers, timeout=60) as c:
        for _ in range(600):  # the pool, and with the default its warm spare, have started
            if len(adapt_processes(proc.pid)) == processes:
                break
            time.sleep(0.1)
        assert c.post("/adapt", content=body).status_code == 200
        stop, seen = threading.Event(), []
        robot = threading.Thread(target=robot_while, args=(url, keys["robot"], one, stop, seen))
        robot.start()
        time.sleep(2)
        killed = time.perf_counter()
        os.kill(adapt_processes(proc.pid)[0], signal.SIGKILL)
        while True:
            r = c.post("/adapt", content=body)
            assert r.status_code in (200, 503), r.text
            if r.status_code == 200:
                back = time.perf_counter()
                break
            time.sleep(0.01)
        stop.set()
        robot.join()
    before = [ms for t, ms in seen if killed - 2 <= t < killed]
    during = [ms for t, ms in seen if killed <= t <= back] or [float("nan")]
    return back - killed, float(np.percentile(during, 99)), float(np.percentile(before, 99))


def under_load(url: str, key: str, one: dict, requests: int, loads: list, measure=None) -> tuple[list, float]:
    """The robot's /predict latencies (or what `measure()` returns) while each of `loads` (a
    disturbing client's target and arguments) runs in a process of its own; (latencies,
    disturbing requests a second)."""
    stop, count = multiprocessing.Event(), multiprocessing.Value("i", 0)
    procs = [multiprocessing.Process(target=disturbing, args=(*load, stop, count)) for load in loads]
    for p in procs:
        p.start()
    time.sleep(2)
    t0, c0 = time.perf_counter(), count.value
    ms = measure() if measure is not None else latencies(url, "/predict", one, requests, key)
    rate = (count.value - c0) / (time.perf_counter() - t0)
    stop.set()
    for p in procs:
        p.join(60)
    return ms, rate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--people", type=int, default=100_000)
    ap.add_argument("--requests", type=int, default=3000, help="/predict round trips per condition")
    ap.add_argument("--kills", type=int, default=3, help="kills of the adapt process per configuration")
    a = ap.parse_args()

    d = simulate_dataset(n_users=2, seed=123, trials=(8, 8))
    rows = np.flatnonzero(d.user == 0)
    support = {k: getattr(d, k)[rows[:1000]].tolist() for k in ("state", "robot", "human", "next_human")}
    one = {"user_id": "p000000", **{k: getattr(d, k)[rows[1500]].tolist() for k in ("state", "robot", "human")}}
    tmp = tempfile.mkdtemp()
    memory, latency, recoveries = {}, {}, {}
    for people in (0, a.people):
        db = f"sqlite:///{tmp}/pop{people}.db"
        if people:
            populate(db, people, support)
        env = {"FASTADAPT_DATABASE_URL": db, "FASTADAPT_KEY_FILE": f"{tmp}/keys{people}.json"}
        proc, url = serve(env, "all")
        try:
            time.sleep(2)
            memory[people] = rss_mb(proc.pid)
            if not people:
                continue
            keys = json.loads(Path(f"{tmp}/keys{people}.json").read_text())
            latency["idle"] = (latencies(url, "/predict", one, a.requests, keys["robot"]), None)
            ids = [f"p{i:06d}" for i in range(0, people, max(1, people // 300))]
            operator = (registering, url, keys["operator"], support)
            board = (dashboard, url, keys["dashboard"], ids)
            for name, loads in (
                ("an operator registers people", [operator]),
                ("a dashboard polls map and similar", [board]),
                ("both", [operator, board]),
            ):
                latency[name] = under_load(url, keys["robot"], one, a.requests, loads)
            recoveries["warm spare (default)"] = [recovery(url, proc, keys, support, one, 2) for _ in range(a.kills)]
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(30)
    # Without the spare: a new pool has to start (spawn, import, load the model).
    db = f"sqlite:///{tmp}/pop{a.people}.db"
    env = {"FASTADAPT_DATABASE_URL": db, "FASTADAPT_KEY_FILE": f"{tmp}/keys{a.people}.json",
           "FASTADAPT_ADAPT_SPARE": "false"}  # fmt: skip
    proc, url = serve(env, "all")
    try:
        keys = json.loads(Path(f"{tmp}/keys{a.people}.json").read_text())
        recoveries["no spare (FASTADAPT_ADAPT_SPARE=false)"] = [
            recovery(url, proc, keys, support, one, 1) for _ in range(a.kills)
        ]
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"command: python bench/bench_population.py --people {a.people} --requests {a.requests} --kills {a.kills}\n")
    print("| people served | server process RSS MB |\n|---:|---:|")
    for people, mb in memory.items():
        print(f"| {people:,} | {mb:.0f} |")
    idle_p99 = np.percentile(latency["idle"][0], 99)
    print(f"\n| condition, {a.people:,} people | disturbing requests/s | /predict p50 ms | p99 ms | p99 ÷ idle |")
    print("|---|---:|---:|---:|---:|")
    for name, (ms, rate) in latency.items():
        r = f"{rate:,.0f}" if rate is not None else ""
        p50, p99 = np.percentile(ms, 50), np.percentile(ms, 99)
        print(f"| {name} | {r} | {p50:.3f} | {p99:.3f} | {p99 / idle_p99:.2f} |")
    print("\n| adapt process killed | kill → next /adapt 200, s (each kill) | robot p99 ms meanwhile | "
          "robot p99 ms, 2 s before |\n|---|---|---:|---:|")  # fmt: skip
    for name, runs in recoveries.items():
        times = ", ".join(f"{t:.2f}" for t, _, _ in runs)
        print(f"| {name} | {times} | {np.nanmax([d for _, d, _ in runs]):.3f} | {max(b for _, _, b in runs):.3f} |")


if __name__ == "__main__":
    main()

"""What live quality costs a stream message: two servers alike but for FASTADAPT_LIVE_QUALITY, one
binary stream connection each sending an episode's consecutive rows one at a time, in alternating
rounds; the round trip from a raw-socket client and the CPU time of each server's event-loop thread
per message (from /proc).

    python bench/bench_quality.py --messages 20000 --rounds 6 [--people 100000]

Then, in-process: the scoring code's cost a message, and the memory of `--people` people each
streamed once, while their books are live and after the retention.
"""

import argparse
import json
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parent.parent))

from datetime import UTC

from bench_service import RawClient, binary_support, start  # noqa: E402
from bench_stream import RawWebSocket, loop_thread_seconds  # noqa: E402
from timing import timed  # noqa: E402

from research.simulated import simulate_dataset  # noqa: E402


def in_process(d, n: int) -> float:
    """µs a message of the scoring code alone: a real LiveQuality on the shipped model, fed the
    episode's rows with their answers and W_h h as the stream feeds them."""
    import time
    from datetime import datetime

    from models.api import Model
    from models.quality import QualitySettings
    from service.domain.quality import LiveQuality
    from service.domain.runtime import Models, NewVersion, Runtime

    model = Model()
    runtime = Runtime(Models(model), 1, 1)
    phi, report = model.adapt(d.state[:1000], d.robot[:1000], d.human[:1000], d.next_human[:1000])
    runtime.remember(NewVersion("s", 1, model.version, list(phi), datetime.now(UTC), report.support_mse_after))
    user = runtime.cached("s")
    x = np.concatenate([d.state, d.robot, d.human], 1).astype(np.float32)
    answers, a = runtime.folded.predict_keeping(user.bias, x)
    scoring = LiveQuality(runtime, QualitySettings()).connection("s", user)
    t = time.perf_counter()
    for i in range(n):
        j = i % len(x)
        scoring.add(x[j], a[j], answers[j], user)
    return (time.perf_counter() - t) / n * 1e6


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def population_memory(d, people: int, rows: int = 20) -> tuple[list[tuple[str, float]], float]:
    """This process's RSS with `people` served, after each is streamed `rows` rows once through a
    real LiveQuality (their books and rings), and after they idled past the retention; and the ms
    of one page of 50 of the dashboard's quality list while they are all live."""
    import ctypes
    import gc
    from datetime import datetime

    from models.api import Model
    from models.quality import QualitySettings
    from service.domain.quality import LiveQuality
    from service.domain.runtime import Models, NewVersion, Runtime

    class Clock:
        now = 0.0

        def __call__(self):
            return self.now

    model, clock = Model(), Clock()
    runtime = Runtime(Models(model), 1, 1)
    phi, report = model.adapt(d.state[:1000], d.robot[:1000], d.human[:1000], d.next_human[:1000])
    made = datetime.now(UTC)
    for i in range(people):
        runtime.remember(NewVersion(f"p{i:06d}", 1, model.version, list(phi), made, report.support_mse_after))
    x = np.concatenate([d.state, d.robot, d.human], 1).astype(np.float32)[: rows + 1]
    book = LiveQuality(runtime, QualitySettings(), clock=clock)
    release = ctypes.CDLL("libc.so.6").malloc_trim  # freed heap pages back to the system, now
    gc.collect()
    release(0)
    out = [(f"{people:,} people served, none streamed", _rss_mb())]
    for i in range(people):
        user = runtime.cached(f"p{i:06d}")
        answers, a = runtime.folded.predict_keeping(user.bias, x)
        scoring = book.connection(f"p{i:06d}", user, "robot")
        for j in range(len(x)):
            scoring.add(x[j], a[j], answers[j], user)
        scoring.flush()
        clock.now += 0.001
    out.append((f"each streamed {rows} rows once (books and rings live)", _rss_mb()))
    import time

    t = time.perf_counter()
    for _ in range(20):
        book.page(0, 50)
    page_ms = (time.perf_counter() - t) / 20 * 1e3
    clock.now += QualitySettings().retention_s + 1
    book.expire()
    gc.collect()
    release(0)
    out.append(("after the retention (books and rings dropped)", _rss_mb()))
    assert not book.users and not book.buffers
    return out, page_ms


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--messages", type=int, default=20000, help="messages a server a round")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--people", type=int, default=100_000, help="people streamed once for the memory table")
    a = ap.parse_args()

    d = simulate_dataset(n_users=1, seed=123, trials=(8, 8))
    support = {k: getattr(d, k)[:1000] for k in ("state", "robot", "human", "next_human")}
    episode = np.flatnonzero(d.episode == 5)
    frames = [
        RawWebSocket.frame(np.concatenate([d.state[i], d.robot[i], d.human[i]]).astype("<f4").tobytes(), True)
        for i in episode
    ]
    servers = {}
    try:
        for name, on in (("live quality on", "true"), ("live quality off", "false")):
            tmp = tempfile.mkdtemp()
            env = {
                "FASTADAPT_DATABASE_URL": f"sqlite:///{tmp}/q.db",
                "FASTADAPT_LIVE_QUALITY": on,
                "FASTADAPT_STREAM_MAX_RATE_HZ": "1000000",
            }
            proc, url = start("sync_variant:app", env)
            key = json.loads(Path(f"{tmp}/q.keys.json").read_text())["operator"]
            http = RawClient(url, key)
            body = binary_support("s", support)
            request = http.request("/adapt", body).replace(b"application/json", b"application/vnd.fastadapt.support", 1)
            assert http.send(request)[0] == 200
            servers[name] = (proc, RawWebSocket(url, "/predict/stream?user_id=s", key))
        lat, cpu = {n: [] for n in servers}, {n: [] for n in servers}
        for r in range(a.rounds):
            order = list(servers) if r % 2 == 0 else list(servers)[::-1]
            for name in order:
                proc, ws = servers[name]
                i = iter(range(10**9))
                before = loop_thread_seconds(proc.pid)
                lat[name].append(timed(lambda ws=ws, i=i: ws.ask(frames[next(i) % len(frames)]), a.messages, 200) * 1e3)
                cpu[name].append((loop_thread_seconds(proc.pid) - before) / (a.messages + 200) * 1e6)
    finally:
        for proc, _ in servers.values():
            proc.terminate()
    print(f"machine: {platform.machine()}, 2 cores, Python {platform.python_version()}")
    print(f"command: python bench/bench_quality.py --messages {a.messages} --rounds {a.rounds} --people {a.people}\n")
    print("| server | p50 ms | p99 ms | event-loop CPU µs a message, median (min–max) |")
    print("|---|---:|---:|---:|")
    for name in servers:
        x, c = np.concatenate(lat[name]), np.array(cpu[name])
        print(
            f"| {name} | {np.percentile(x, 50):.3f} | {np.percentile(x, 99):.3f} "
            f"| {np.median(c):.1f} ({c.min():.1f}–{c.max():.1f}) |"
        )
    print(f"\nthe scoring code alone, in-process: {in_process(d, 100_000):.2f} µs a message")
    print("\n| one process, in-process live quality | RSS MB |\n|---|---:|")
    memory, page_ms = population_memory(d, a.people)
    for what, mb in memory:
        print(f"| {what} | {mb:.0f} |")
    print(f"\na page of 50 of /dashboard/quality over {a.people:,} people scored, in-process: {page_ms:.2f} ms")
    diff = np.array(cpu["live quality on"]) - np.array(cpu["live quality off"])
    q1, q3 = np.percentile(diff, [25, 75])
    print(
        f"\nlive quality's CPU a message, per round (on − off): median {np.median(diff):.1f} µs, "
        f"quartiles {q1:.1f} to {q3:.1f} ({diff.min():.1f} to {diff.max():.1f})"
    )


if __name__ == "__main__":
    main()

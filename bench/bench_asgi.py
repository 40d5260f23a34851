"""What a /predict request costs inside the process, without sockets: ASGI calls straight into the
apps, so the framework's share can be told from the model's. Also what garbage collection costs
the service's heap.

    python bench/bench_asgi.py [--requests 2000] [--rounds 12]
"""

import argparse
import asyncio
import gc
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

import bare_app  # noqa: E402

from research.simulated import simulate_dataset  # noqa: E402
from service.app import create_app  # noqa: E402
from service.settings import Settings  # noqa: E402


async def call(app, path: str, body: bytes, key: str | None = None) -> int:
    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "query_string": b"",
        "root_path": "",
        "headers": [
            (b"host", b"bench"),
            (b"content-type", b"application/json"),
            (b"content-length", b"%d" % len(body)),
            *([(b"authorization", f"Bearer {key}".encode())] if key else []),
        ],
        "client": ("127.0.0.1", 1),
        "server": ("127.0.0.1", 80),
        "state": {},
    }
    sent = []

    async def receive():
        return {"type": "http.request", "body": body, "more_body": False}

    async def send(message):
        sent.append(message)

    await app(scope, receive, send)
    return sent[0]["status"]


async def per_request_us(app, path: str, body: bytes, n: int, key: str | None) -> float:
    t = time.perf_counter()
    for _ in range(n):
        await call(app, path, body, key)
    return (time.perf_counter() - t) / n * 1e6


async def main(a) -> None:
    d = simulate_dataset(n_users=2, seed=123, trials=(8, 8))
    rows = np.flatnonzero(d.user == 0)
    one = {"user_id": "bench", **{k: getattr(d, k)[rows[5]].tolist() for k in ("state", "robot", "human")}}
    support = {k: getattr(d, k)[rows[:1000]].tolist() for k in ("state", "robot", "human", "next_human")}
    one_bytes = json.dumps(one).encode()
    with tempfile.TemporaryDirectory() as tmp:
        svc = create_app(Settings(database_url=f"sqlite:///{tmp}/bench.db"))
        open_svc = create_app(Settings(database_url=f"sqlite:///{tmp}/open.db", auth=False))
        unmetered = create_app(Settings(database_url=f"sqlite:///{tmp}/unmetered.db", metrics=False))
        quiet = create_app(Settings(database_url=f"sqlite:///{tmp}/quiet.db", auth=False, metrics=False))
        adapt = json.dumps({"user_id": "bench", "support": support}).encode()
        async with (
            svc.router.lifespan_context(svc),
            open_svc.router.lifespan_context(open_svc),
            unmetered.router.lifespan_context(unmetered),
            quiet.router.lifespan_context(quiet),
        ):
            key = json.loads(Path(f"{tmp}/bench.keys.json").read_text())["operator"]
            unmetered_key = json.loads(Path(f"{tmp}/unmetered.keys.json").read_text())["operator"]
            assert await call(svc, "/adapt", adapt, key) == 200
            assert await call(unmetered, "/adapt", adapt, unmetered_key) == 200
            assert await call(open_svc, "/adapt", adapt) == 200
            assert await call(quiet, "/adapt", adapt) == 200
            gc.unfreeze()
            tracked = len(gc.get_objects())
            t = time.perf_counter()
            gc.collect()
            full_ms = (time.perf_counter() - t) * 1e3
            gc.freeze()
            t = time.perf_counter()
            gc.collect()
            frozen_ms = (time.perf_counter() - t) * 1e3

            targets = {
                "bare FastAPI endpoint (constant)": (bare_app.app, "/predict", None),
                "bare RawRoute endpoint (constant)": (bare_app.app, "/predict_raw", None),
                "/predict": (svc, "/predict", key),
                "/predict, metrics off": (unmetered, "/predict", unmetered_key),
                "/predict, auth off": (open_svc, "/predict", None),
                "/predict, auth and metrics off": (quiet, "/predict", None),
            }
            for app, path, k in targets.values():
                for _ in range(200):
                    assert await call(app, path, one_bytes, k) == 200
            times = {name: [] for name in targets}
            for _ in range(a.rounds):
                for name, (app, path, k) in targets.items():
                    times[name].append(await per_request_us(app, path, one_bytes, a.requests, k))

    folded = svc.state.runtime.folded
    bias = folded.bias_for(np.zeros(folded._w2phi.shape[1], np.float32))
    x = np.concatenate([getattr(d, k)[rows[5]] for k in ("state", "robot", "human")]).astype(np.float32)
    model_us = min(timed(lambda: folded.predict_joined(bias, x), 20000) for _ in range(5))

    print(f"command: python bench/bench_asgi.py --requests {a.requests} --rounds {a.rounds}\n")
    print(f"| in-process ASGI call, {a.rounds} rounds of {a.requests:,} | µs a request, min | median |")
    print("|---|---:|---:|")
    for name, t in times.items():
        print(f"| {name} | {min(t):.1f} | {np.median(t):.1f} |")
    print(f"| the folded prediction alone (numpy, one row) | {model_us:.1f} | |")
    print(
        f"\nGC: {tracked:,} tracked objects after start-up; a full collection took {full_ms:.0f} ms, "
        f"{frozen_ms:.2f} ms once they were frozen"
    )


def timed(fn, n: int) -> float:
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n * 1e6


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--requests", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=12)
    asyncio.run(main(ap.parse_args()))

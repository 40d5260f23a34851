"""The dashboard's queries with 10,000 people stored: the embedding map (computed, then cached) and
a similarity query, over HTTP on loopback.

    python bench/bench_dashboard.py [--people 10000] [--requests 50]

Fills a SQLite store directly (one version each, a 20-row support set, embeddings drawn at random),
starts the service on it, and times the routes from one httpx client.
"""

import argparse
import json
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from bench_service import start  # noqa: E402

from models.api import Model  # noqa: E402
from service.store.db import make_engine  # noqa: E402
from service.store.migrate import upgrade_to_head  # noqa: E402
from service.store.orm import Change, Embedding, User  # noqa: E402


def fill(url: str, people: int) -> None:
    engine = make_engine(url)
    upgrade_to_head(engine)
    version, now = Model().version, datetime.now(UTC)
    rng = np.random.default_rng(0)
    blob = np.zeros((20, 18), np.float32).tobytes()
    dims = {"state": 12, "robot": 2, "human": 2}
    with engine.begin() as conn:
        conn.execute(
            User.__table__.insert(),
            [{"id": f"p{i:05d}", "current_version": 1, "created_at": now, "updated_at": now} for i in range(people)],
        )
        conn.execute(
            Embedding.__table__.insert(),
            [
                {
                    "user_id": f"p{i:05d}",
                    "version": 1,
                    "model_version": version,
                    "vector": (0.05 * rng.standard_normal(32)).tolist(),
                    "support_mse_before": 1e-5,
                    "support_mse_after": 8e-6,
                    "n_support": 20,
                    "support_dims": dims,
                    "support": blob,
                    "created_at": now,
                    "created_by": "bench",
                }
                for i in range(people)
            ],
        )
        conn.execute(Change.__table__.insert(), [{"kind": "embedding", "subject": "p00000", "version": 1, "at": now}])
    engine.dispose()


def timed(client: httpx.Client, path: str, n: int) -> np.ndarray:
    out = np.empty(n)
    for i in range(n):
        t = time.perf_counter()
        assert client.get(path).status_code == 200
        out[i] = time.perf_counter() - t
    return out * 1e3


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--people", type=int, default=10_000)
    ap.add_argument("--requests", type=int, default=50)
    a = ap.parse_args()
    tmp = tempfile.mkdtemp()
    url = f"sqlite:///{tmp}/dash.db"
    fill(url, a.people)
    proc, base = start("sync_variant:app", {"FASTADAPT_DATABASE_URL": url})
    key = json.loads(Path(f"{tmp}/dash.keys.json").read_text())["operator"]
    try:
        with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {key}"}, timeout=60) as c:
            t = time.perf_counter()
            body = c.get("/dashboard/map").json()
            first = (time.perf_counter() - t) * 1e3
            assert body["people"] == a.people
            rows = {
                "/dashboard/map, cached": timed(c, "/dashboard/map", a.requests),
                "/users/{id}/similar?k=5": timed(c, "/users/p00042/similar?k=5", a.requests),
                "/users?limit=25 (a page of the table)": timed(c, "/users?limit=25&offset=5000", a.requests),
                "/dashboard/summary": timed(c, "/dashboard/summary", a.requests),
            }
            size = len(c.get("/dashboard/map").content)
    finally:
        proc.terminate()
        proc.wait()
    print(f"command: python bench/bench_dashboard.py --people {a.people} --requests {a.requests}\n")
    print(f"| {a.people:,} people stored, one httpx client | p50 ms | p99 ms |")
    print("|---|---:|---:|")
    print(f"| /dashboard/map, first (PCA computed) | {first:.1f} | |")
    for name, ms in rows.items():
        print(f"| {name} | {np.percentile(ms, 50):.1f} | {np.percentile(ms, 99):.1f} |")
    print(f"\nthe map's answer: {size / 1e6:.2f} MB of JSON")


if __name__ == "__main__":
    main()

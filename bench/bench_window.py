"""What serving the window model beside the one-step one costs (docs/OPERATIONS.md, "Which model answers").

    python bench/bench_window.py [--requests 3000] [--rounds 3]

Three servers (uvicorn, one worker, SQLite file, /adapt in its worker process): the default, with
the shipped window model beside the one-step model, one with the window model served before it
(ours with the window), and one with FASTADAPT_WINDOW_CHECKPOINT=none.
One client on a raw keep-alive socket (bench/bench_service.py), the servers in turn for `rounds`
rounds, so a slow spell of the machine hits both; prints the p50 and p99 of each request over
all rounds. A registration with episode ids adapts under both models; /predict with `recent` is
answered by the window model for a person registered with them, and by the one-step model alone
on the other server.
"""

import argparse
import json
import sys
import tempfile
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_service import binary_support, latencies, start  # noqa: E402

from models.files import SHIPPED_OURS_WINDOW  # noqa: E402
from research.simulated import simulate_dataset  # noqa: E402

GROUPS = ("state", "robot", "human", "next_human")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--requests", type=int, default=3000)
    ap.add_argument("--adapts", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()

    d = simulate_dataset(n_users=1, seed=123, trials=(8, 8))
    eps = np.unique(d.episode)
    rows = np.concatenate([np.flatnonzero(d.episode == e)[:500] for e in eps[:2]])  # two episodes' 1,000 steps
    plain = {k: getattr(d, k)[rows] for k in GROUPS}
    with_episodes = {**plain, "episode": d.episode[rows]}
    t = np.flatnonzero(d.episode == eps[2])[100]
    row = {k: getattr(d, k)[t].tolist() for k in ("state", "robot", "human")}
    recent = {k: getattr(d, k)[t - 9 : t].tolist() for k in ("state", "robot", "human")}

    tmp = tempfile.mkdtemp()
    servers = {}
    configurations = {
        "the default (window model: models/checkpoints/window)": "auto",
        "the window model before (models/checkpoints/ours_window)": str(SHIPPED_OURS_WINDOW),
        "one-step model alone": "none",
    }
    for i, (name, window) in enumerate(configurations.items()):
        db = f"{tmp}/s{i}.db"
        proc, url = start("sync_variant:app", {"FASTADAPT_DATABASE_URL": f"sqlite:///{db}",
                                                "FASTADAPT_WINDOW_CHECKPOINT": window})  # fmt: skip
        key = json.loads(Path(f"{tmp}/s{i}.keys.json").read_text())["operator"]
        servers[name] = (proc, url, key)
    cases = {
        "/adapt, 1,000 samples, binary, no episode ids": ("/adapt", binary_support("plain", plain), a.adapts),
        "/adapt, 1,000 samples, binary, with episode ids": ("/adapt", binary_support("eps", with_episodes), a.adapts),
        "/predict, the current row": ("/predict", {"user_id": "eps", **row}, a.requests),
        "/predict with 9 `recent` rows": ("/predict", {"user_id": "eps", **row, "recent": recent}, a.requests),
    }
    lat = {(c, s): [] for c in cases for s in servers}
    try:
        for _ in range(a.rounds):
            for s, (_, url, key) in servers.items():
                for c, (path, body, n) in cases.items():
                    lat[c, s].append(latencies(url, path, body, n, key))
        for s, (_, url, key) in servers.items():
            fed = cases["/predict with 9 `recent` rows"][1]
            answer = httpx.post(url + "/predict", json=fed, headers={"authorization": f"Bearer {key}"}).json()
            print(f"{s}: /predict with `recent` answered by model {answer['model_version']}")
    finally:
        for proc, _, _ in servers.values():
            proc.terminate()
            proc.wait(10)
    names = list(servers)
    print("| request, one client | " + " | ".join(f"{s}: p50 ms | p99 ms" for s in names) + " |")
    print("|---|" + "---:|---:|" * len(names))
    for c in cases:
        cells = []
        for s in names:
            x = np.concatenate(lat[c, s])
            cells += [f"{np.median(x):.3f}", f"{np.percentile(x, 99):.3f}"]
        print(f"| {c} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()

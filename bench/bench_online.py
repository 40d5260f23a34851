"""Online adaptation's cost (docs/BENCHMARKS.md, "Online adaptation and regions"): one stream
message's online work in process (the answer with its region, and the update from the outcome),
for the shipped window model; the binary stream's round trip with online adaptation on, off (the
region alone) and without a calibration, in one run, the servers taking turns; and /predict
(with `recent`: the window model answers) with regions against the same checkpoints without a
calibration.

    python bench/bench_online.py [--messages 3000] [--rounds 3]
"""

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from bench_service import latencies, start  # noqa: E402
from bench_stream import RawWebSocket  # noqa: E402
from timing import timed  # noqa: E402

from models.api import Model  # noqa: E402
from models.files import SHIPPED, SHIPPED_WINDOW  # noqa: E402
from models.online import OnlineHead, OnlineSettings  # noqa: E402
from research.simulated import simulate_dataset  # noqa: E402


def in_process(d, rows, n: int) -> dict:
    model = Model(SHIPPED_WINDOW)
    folded = model.folded()
    x = np.concatenate([d.state[rows], d.robot[rows], d.human[rows]], 1).astype(np.float32)
    phi, report = model.adapt(d.state[rows], d.robot[rows], d.human[rows], d.next_human[rows])
    bias = folded.bias_for(phi)
    from models.window import join_windows

    _, a = folded.predict_keeping(bias, join_windows(x, model.dims, model.window))
    head = OnlineHead(folded, bias, report.support_mse_after, model.calibration, OnlineSettings())
    human = d.human[rows].astype(np.float32)
    i = [0]

    def answer():
        k = i[0] % len(a)
        head.predict(a[k], human[k])

    def both():
        k = i[0] % len(a)
        head.observe(human[k])
        head.predict(a[k], human[k])
        i[0] += 1

    joined = join_windows(x[-model.window :], model.dims, model.window, 1)
    return {
        "the static answer (predict_keeping)": timed(lambda: folded.predict_keeping(bias, joined), n),
        "the online answer and its region": timed(answer, n),
        "an update from the outcome, then the answer (what a message adds)": timed(both, n),
    }


def stream_latency(url: str, key: str, d, rows, n: int) -> np.ndarray:
    ws = RawWebSocket(url, "/predict/stream?user_id=bench", key)
    frames = [
        RawWebSocket.frame(np.concatenate([d.state[r], d.robot[r], d.human[r]]).astype("<f4").tobytes(), True)
        for r in rows
    ]
    for f in frames[:200]:
        ws.ask(f)
    out = timed(lambda: ws.ask(frames[np.random.randint(len(frames))]), n)
    ws.sock.close()
    return out * 1e3


def uncalibrated(tmp: str) -> dict:
    """Copies of the shipped checkpoints without their calibration: the same answers, no region."""
    env = {}
    for stem, var in ((SHIPPED, "FASTADAPT_CHECKPOINT"), (SHIPPED_WINDOW, "FASTADAPT_WINDOW_CHECKPOINT")):
        to = Path(tmp) / Path(stem).name
        shutil.copy(f"{stem}.safetensors", f"{to}.safetensors")
        doc = json.loads(Path(f"{stem}.json").read_text())
        doc.pop("calibration", None)
        Path(f"{to}.json").write_text(json.dumps(doc))
        env[var] = str(to)
    return env


def pct(a) -> str:
    return f"{np.percentile(a, 50):.3f} | {np.percentile(a, 99):.3f}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--messages", type=int, default=3000)
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    d = simulate_dataset(n_users=1, seed=123, trials=(3, 3))
    rows = np.flatnonzero((d.user == 0) & (d.episode < 2))[:1000]
    cost = in_process(d, rows, 20000)
    print("| in process, one stream message | p50 µs | p99 µs |\n|---|---:|---:|")
    for name, t in cost.items():
        print(f"| {name} | {1e6 * np.percentile(t, 50):.1f} | {1e6 * np.percentile(t, 99):.1f} |")

    tmp = tempfile.mkdtemp()
    support = {
        "user_id": "bench",
        "support": {k: getattr(d, k)[rows].tolist() for k in ("state", "robot", "human", "next_human")}
        | {"episode": d.episode[rows].tolist()},
    }
    env = {"FASTADAPT_STREAM_MAX_RATE_HZ": "1000000"}
    servers = {
        "online on": {"FASTADAPT_DATABASE_URL": f"sqlite:///{tmp}/on.db"},
        "online off": {"FASTADAPT_DATABASE_URL": f"sqlite:///{tmp}/off.db", "FASTADAPT_ONLINE": "false"},
        "no calibration (no region)": {"FASTADAPT_DATABASE_URL": f"sqlite:///{tmp}/bare.db", **uncalibrated(tmp)},
    }
    running, keys = {}, {}
    try:
        for name, e in servers.items():
            running[name] = start("sync_variant:app", {**env, **e})
            db = e["FASTADAPT_DATABASE_URL"].removeprefix("sqlite:///").removesuffix(".db")
            keys[name] = json.loads(Path(f"{db}.keys.json").read_text())
            r = httpx.post(running[name][1] + "/adapt", json=support, timeout=60,
                           headers={"authorization": f"Bearer {keys[name]['operator']}"})  # fmt: skip
            assert r.status_code == 200, r.text
        q = rows[500]
        one = {"user_id": "bench", **{k: getattr(d, k)[q].tolist() for k in ("state", "robot", "human")}}
        one["recent"] = {k: getattr(d, k)[q - 9 : q].tolist() for k in ("state", "robot", "human")}
        stream = {n: [] for n in servers}
        predict = {n: [] for n in ("online on", "no calibration (no region)")}
        for _ in range(a.rounds):  # the servers take turns, so a slow spell of the machine hits both
            for name in stream:
                stream[name].append(stream_latency(running[name][1], keys[name]["robot"], d, rows, a.messages))
            for name in predict:
                predict[name].append(latencies(running[name][1], "/predict", one, a.messages, keys[name]["robot"]))
        print("\n| binary stream, one message's round trip | p50 ms | p99 ms |\n|---|---:|---:|")
        labels = {"online off": "online off (the region only)", "no calibration (no region)": "no region, no online"}
        for name, runs in stream.items():
            print(f"| {labels.get(name, name)} | {pct(np.concatenate(runs))} |")
        print("\n| /predict with `recent`, one client | p50 ms | p99 ms | requests/s |\n|---|---:|---:|---:|")
        rate = {}
        for name, runs in predict.items():
            t = np.concatenate(runs)
            rate[name] = len(t) / (t.sum() / 1e3)
            print(f"| {'with the region' if name == 'online on' else name} | {pct(t)} | {rate[name]:.0f} |")
        print(f"\nthroughput with the region ÷ without: {rate['online on'] / rate['no calibration (no region)']:.3f}")
    finally:
        for proc, _ in running.values():
            proc.terminate()
            proc.wait(10)


if __name__ == "__main__":
    main()

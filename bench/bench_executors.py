"""The engine's overhead: the same Table I cells on the local process pool and on a local Ray
cluster of the same two cores, in alternating rounds of one run (fresh output folders each time).

    python bench/bench_executors.py --steps 1000 --rounds 2          # ten small cells
    python bench/bench_executors.py --config cpu --data data/default.npz --rounds 1   # the cpu Table I
"""

import argparse
import json
import os
import platform
import secrets
import shutil
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent.parent))

from fastadapt import main  # noqa: E402
from research.evaluation import PRESETS, evaluate  # noqa: E402
from research.methods import TABLE_I  # noqa: E402

SMALL = ["zero_velocity", "supervised_fixed", "supervised_finetuned", "cavia", "ours"]


def run_once(data: str, out: Path, executor: str, methods, proto, address: str | None) -> tuple[float, list[dict]]:
    t = time.perf_counter()
    evaluate(data, str(out), methods, proto, log=lambda *_: None, executor=executor, address=address, progress=False)
    wall = time.perf_counter() - t
    return wall, [json.loads(p.read_text()) | {"cell": p.stem} for p in (out / "cells").glob("*.json")]


def main_() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", choices=sorted(PRESETS), default=None, help="a whole Table I of this configuration")
    ap.add_argument("--data", default=None, help="with --config: the data file (default: 6 simulated people)")
    ap.add_argument("--steps", type=int, default=200, help="without --config: meta-updates per cell")
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    data = a.data
    if data is None:
        data = str(tmp / "d.npz")
        simulate = ["simulate", "--users", "6", "--trials-min", "5", "--trials-max", "5", "--seed", "3", "--out", data]
        assert main(simulate) == 0
    if a.config:
        methods, proto = list(TABLE_I), PRESETS[a.config]
        command = f"--config {a.config} --data {data} --rounds {a.rounds}"
    else:
        methods, proto = SMALL, replace(PRESETS["test"], steps=a.steps)
        command = f"--steps {a.steps} --rounds {a.rounds}"
    proto = replace(proto, jobs=2)
    ray = shutil.which("ray", path=str(Path(sys.executable).parent))
    os.environ.setdefault("RAY_AUTH_MODE", "token")  # Ray from 2.61 on needs one; older Ray ignores it
    os.environ.setdefault("RAY_AUTH_TOKEN", secrets.token_hex(16))
    start = [ray, "start", "--head", "--num-cpus", "2", "--port", "6390", "--include-dashboard=false"]
    subprocess.run(start + ["--disable-usage-stats"], check=True, capture_output=True)
    walls, cells = defaultdict(list), defaultdict(list)
    try:
        for r in range(a.rounds):
            for executor in ("local", "ray") if r % 2 == 0 else ("ray", "local"):
                address = "127.0.0.1:6390" if executor == "ray" else None
                wall, written = run_once(data, tmp / f"{executor}{r}", executor, methods, proto, address)
                walls[executor].append(wall)
                cells[executor] += [w | {"round": r} for w in written]
                print(f"{executor} round {r}: {wall:.0f} s", file=sys.stderr, flush=True)
    finally:
        subprocess.run([ray, "stop", "--force"], capture_output=True)
    print(f"machine: {platform.machine()}, 2 cores, Python {platform.python_version()}")
    print(f"command: python bench/bench_executors.py {command}\n")
    n = len(cells["local"]) // a.rounds
    print(f"{n} cells ({proto.folds} folds, {proto.steps} meta-updates each), two at a time:\n")
    print("| executor | wall s per run, each round | cell s, median (min–max) | cell s, all cells |")
    print("|---|---:|---:|---:|")
    for name in walls:
        c = np.array([w["seconds"] for w in cells[name]])
        rounds = ", ".join(f"{w:.1f}" for w in walls[name])
        print(f"| {name} | {rounds} | {np.median(c):.1f} ({c.min():.1f}–{c.max():.1f}) | {c.sum():.0f} |")
    # The same cell on both: its numbers must agree; its seconds give the engine's cost per cell.
    local = {(w["cell"], w["round"]): w for w in cells["local"]}
    pairs = [(local[(w["cell"], w["round"])], w) for w in cells["ray"]]
    differ = sum({**a, "seconds": 0} != {**b, "seconds": 0} for a, b in pairs)
    ratio = np.array([b["seconds"] / a["seconds"] for a, b in pairs if a["seconds"] > 5])
    print(f"\ncells whose numbers differ between the executors: {differ} of {len(pairs)}")
    if len(ratio):
        q1, q3 = np.percentile(ratio, [25, 75])
        print(
            f"a cell's seconds on Ray ÷ on the pool, {len(ratio)} cells over 5 s: median {np.median(ratio):.2f} "
            f"(quartiles {q1:.2f}–{q3:.2f})"
        )
    # What a cell of each row costs (training and evaluation, one thread), both executors together.
    by_row = defaultdict(list)
    for written in cells.values():
        for w in written:
            by_row[w["method"]].append(w["seconds"])
    print("\n| row | cell s, median (min–max) | cells |")
    print("|---|---:|---:|")
    for row in methods:
        c = np.array(by_row[row])
        print(f"| {row} | {np.median(c):.1f} ({c.min():.1f}–{c.max():.1f}) | {len(c)} |")


if __name__ == "__main__":
    main_()

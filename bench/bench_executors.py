"""The engine's overhead: the same Table I cells on the local process pool and on a local Ray
cluster of the same two cores, in alternating rounds of one run (fresh output folders each time).

    python bench/bench_executors.py --steps 200 --rounds 2
"""

import argparse
import json
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent.parent))

from fastadapt import main  # noqa: E402
from research.evaluation import PRESETS, evaluate  # noqa: E402

METHODS = ["zero_velocity", "supervised_fixed", "supervised_finetuned", "cavia", "ours"]


def run_once(data: str, out: Path, executor: str, steps: int, address: str | None) -> tuple[float, list[float]]:
    proto = PRESETS["test"]
    proto = type(proto)(**{**proto.__dict__, "steps": steps, "jobs": 2})
    t = time.perf_counter()
    evaluate(data, str(out), METHODS, proto, log=lambda *_: None, executor=executor, address=address, progress=False)
    wall = time.perf_counter() - t
    return wall, [json.loads(p.read_text())["seconds"] for p in (out / "cells").glob("*.json")]


def main_() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=200, help="meta-updates per cell")
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    data = str(tmp / "d.npz")
    assert (
        main(["simulate", "--users", "6", "--trials-min", "5", "--trials-max", "5", "--seed", "3", "--out", data]) == 0
    )
    ray = shutil.which("ray", path=str(Path(sys.executable).parent))
    start = [ray, "start", "--head", "--num-cpus", "2", "--port", "6390", "--include-dashboard=false"]
    subprocess.run(start + ["--disable-usage-stats"], check=True, capture_output=True)
    walls, cells = {"local": [], "ray": []}, {"local": [], "ray": []}
    try:
        for r in range(a.rounds):
            for executor in ("local", "ray") if r % 2 == 0 else ("ray", "local"):
                out = tmp / f"{executor}{r}"
                wall, seconds = run_once(data, out, executor, a.steps, "127.0.0.1:6390" if executor == "ray" else None)
                walls[executor].append(wall)
                cells[executor] += seconds
    finally:
        subprocess.run([ray, "stop", "--force"], capture_output=True)
    print(f"machine: {platform.machine()}, 2 cores, Python {platform.python_version()}")
    print(f"command: python bench/bench_executors.py --steps {a.steps} --rounds {a.rounds}\n")
    print(f"{2 * len(METHODS)} cells ({', '.join(METHODS)}; 2 folds, {a.steps} meta-updates each), two at a time:\n")
    print("| executor | wall s per run, each round | cell s, median (min–max) |")
    print("|---|---:|---:|")
    for name in walls:
        c = np.array(cells[name])
        rounds = ", ".join(f"{w:.1f}" for w in walls[name])
        print(f"| {name} | {rounds} | {np.median(c):.1f} ({c.min():.1f}–{c.max():.1f}) |")


if __name__ == "__main__":
    main_()

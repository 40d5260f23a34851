"""Model-level speed: meta-updates per second per method, adapting one user, predicting.

python bench/bench_model.py [--checkpoint STEM] [--updates 200]
"""

import argparse
import platform
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from timing import timed  # noqa: E402

from models.api import Model  # noqa: E402
from models.files import SHIPPED  # noqa: E402
from models.normalization import Normalizer  # noqa: E402
from research.methods import METHODS, make  # noqa: E402
from research.sampling import UserBatches  # noqa: E402
from research.simulated import simulate_dataset  # noqa: E402


def meta_update_rate(name: str, d, norm: Normalizer, n: int) -> float:
    m = make(name)
    data, users = UserBatches(d, norm, m.cfg.widths.window), d.users
    m.prepare(data)
    net = m.build(m.cfg.widths.net_config(data.raw.dims))
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    rng = np.random.default_rng(0)

    def step():
        s, q = m.sample(data, users, rng)
        loss, _ = m.meta_loss(net, s, q)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return 1 / np.median(timed(step, n))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=str(SHIPPED))
    ap.add_argument("--updates", type=int, default=200)
    a = ap.parse_args()
    d = simulate_dataset(n_users=8, seed=5, trials=(10, 10))
    norm = Normalizer.fit(d)
    print(f"machine: {platform.machine()}, 2 cores, torch {torch.__version__}")
    print(f"command: python bench/bench_model.py --updates {a.updates}\n")
    print("| method | meta-updates/s, 1 thread | 2 threads |")
    print("|---|---:|---:|")
    for name in METHODS:
        if METHODS[name].checkpoint_of:
            continue  # trains exactly as the method it names
        rates = []
        for threads in (1, 2):
            torch.set_num_threads(threads)
            rates.append(meta_update_rate(name, d, norm, a.updates))
        print(f"| {name} | {rates[0]:.1f} | {rates[1]:.1f} |")

    torch.set_num_threads(1)
    model = Model(a.checkpoint)
    folded = model.folded()
    rows = np.flatnonzero(d.user == 0)
    sup = [getattr(d, k)[rows[:1000]] for k in ("state", "robot", "human", "next_human")]
    phi, _ = model.adapt(*sup)
    bias = folded.bias_for(phi)
    one = [d.state[rows[0]], d.robot[rows[0]], d.human[rows[0]]]
    many = [d.state[rows[:1000]], d.robot[rows[:1000]], d.human[rows[:1000]]]
    hist = Model(SHIPPED.with_name("ours_window"))
    hist_folded = hist.folded()
    hist_phi, _ = hist.adapt(*sup)
    hist_bias = hist_folded.bias_for(hist_phi)
    window = [x[rows[:10]] for x in (d.state, d.robot, d.human)]  # a step and the 9 before it
    print("\n| operation (1 torch thread) | median ms | p99 ms |")
    print("|---|---:|---:|")
    for label, fn, n in [
        ("adapt one user, 1,000 support samples (UE init + 5 steps)", lambda: model.adapt(*sup), 100),
        ("fold an embedding into the bias vector", lambda: folded.bias_for(phi), 2000),
        ("predict 1 state, folded numpy path (serving)", lambda: folded.predict(bias, *one), 5000),
        ("predict 1,000 states, folded numpy path", lambda: folded.predict(bias, *many), 200),
        ("predict 1 state, torch model", lambda: model.predict(phi, *[x[None] for x in one]), 2000),
        ("predict 1,000 states, torch model", lambda: model.predict(phi, *many), 200),
        ("window model (H = 10): adapt, 1,000 consecutive samples", lambda: hist.adapt(*sup), 100),
        (
            "window model: predict 1 state from its window, folded",
            lambda: hist_folded.predict(hist_bias, *window),
            5000,
        ),
    ]:
        t = timed(fn, n) * 1e3
        print(f"| {label} | {np.median(t):.4f} | {np.percentile(t, 99):.4f} |")


if __name__ == "__main__":
    main()

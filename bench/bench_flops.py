"""How much of this machine's arithmetic a meta-update of ours uses: its float32 FLOPs (torch's FLOP
counter: forward, the five inner steps with their graph, and the backward pass) over its time,
against the matmul rate of the same shapes measured in the same run; and where the time goes.

    python bench/bench_flops.py [--updates 50] [--threads 1]
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from timing import timed  # noqa: E402

from models.normalization import Normalizer  # noqa: E402
from research.methods import make  # noqa: E402
from research.sampling import UserBatches  # noqa: E402
from research.simulated import simulate_dataset  # noqa: E402


def median_seconds(fn, n: int, warmup: int = 5) -> float:
    return float(np.median(timed(fn, n, warmup)))


def matmul_rate(m: int, k: int, n: int, reps: int = 200) -> float:
    """GFLOP/s of (m, k) @ (k, n) in float32, the way the network's layers multiply."""
    a, b = torch.randn(m, k), torch.randn(k, n)
    s = median_seconds(lambda: a @ b, reps)
    return 2 * m * k * n / s / 1e9


def trainer(as_written: bool, batches):
    """A meta-update of ours from a fixed seed over a fixed sequence of batches; returns a step
    function giving the loss. `as_written` picks the reference formulation."""
    torch.manual_seed(0)
    m = make("ours")
    m.as_written = as_written
    net = m.build(m.cfg.widths.net_config(batches.dims))
    opt = torch.optim.Adam(net.parameters(), m.cfg.outer_lr)
    state = {"i": 0}

    def update() -> float:
        s, q = batches.items[state["i"] % len(batches.items)]
        state["i"] += 1
        loss, _ = m.meta_loss(net, s, q)
        opt.zero_grad()
        loss.backward()
        opt.step()
        return loss.item()

    return update, m


class Batches:
    def __init__(self, n: int):
        d = simulate_dataset(n_users=8, seed=5, trials=(10, 10))
        data = UserBatches(d, Normalizer.fit(d))
        m, rng = make("ours"), np.random.default_rng(0)
        self.dims, self.items = d.dims, [m.sample(data, d.users, rng) for _ in range(n)]


def interleaved_seconds(fns: dict, n: int, block: int = 10) -> dict:
    """Median seconds of each function, run in turns of `block` calls so the machine's drift hits
    all alike; the first call of each turn (caches cold from the other's) is not counted."""
    times = {k: [] for k in fns}
    while min(len(v) for v in times.values()) < n:
        for k, fn in fns.items():
            for i in range(block + 1):
                t = time.perf_counter()
                fn()
                if i:
                    times[k].append(time.perf_counter() - t)
    return {k: float(np.median(v)) for k, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--updates", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--curve", type=int, default=200, help="updates of the loss-curve comparison")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    batches = Batches(a.curve)

    # Same seed, same batches: the loss curves of both formulations.
    curves = {}
    for as_written in (True, False):
        update, _ = trainer(as_written, batches)
        curves[as_written] = np.array([update() for _ in range(a.curve)])
    rel = np.abs(curves[False] - curves[True]) / np.abs(curves[True])

    variants = {"as written (cat [h; φ], autograd double backward)": True, "fast (models.adaptation)": False}
    updates, flops = {}, {}
    for name, as_written in variants.items():
        updates[name], m = trainer(as_written, batches)
        with FlopCounterMode(display=False) as counter:
            updates[name]()
        flops[name] = counter.get_total_flops()
    seconds = interleaved_seconds(updates, a.updates)
    k, n = m.cfg.k_users, m.cfg.n_support
    shapes = {  # the largest layers of the network, batched as the meta-update batches them
        f"({k * n}, 128) @ (128, 128): integrating layers": (k * n, 128, 128),
        f"({k * n}, 128) @ (128, 64): state block": (k * n, 128, 64),
        "(1024, 1024) @ (1024, 1024): this machine's peak": (1024, 1024, 1024),
    }
    rates = {name: matmul_rate(*s, reps=50 if s[0] == 1024 else 300) for name, s in shapes.items()}
    work = flops[next(iter(variants))]  # the algorithm's arithmetic, as the paper writes it

    print(f"command: python bench/bench_flops.py --updates {a.updates} --threads {a.threads} --curve {a.curve}\n")
    print(f"A meta-update of ours (K = {k} users × {n} samples, 5 inner steps), {a.threads} thread(s); matmul")
    print(f"rate of its largest layer's shape, same run: {rates[next(iter(rates))]:.1f} GFLOP/s.\n")
    print("| formulation | FLOPs (torch counter) | median time | achieved GFLOP/s | as-written FLOPs / time |")
    print("|---|---:|---:|---:|---:|")
    peak = rates[next(iter(rates))]
    for name in variants:
        t = seconds[name]
        print(
            f"| {name} | {flops[name] / 1e6:.1f} M | {t * 1e3:.2f} ms | {flops[name] / t / 1e9:.1f} "
            f"({flops[name] / t / 1e9 / peak:.0%}) | {work / t / 1e9:.1f} ({work / t / 1e9 / peak:.0%}) |"
        )
    print("\n| matmul of the same shapes, float32, same run | GFLOP/s |")
    print("|---|---:|")
    for name, r in rates.items():
        print(f"| {name} | {r:.1f} |")
    print(
        f"\nLoss curves over {a.curve} updates from one seed: largest relative difference {rel.max():.1e} "
        f"(median {np.median(rel):.1e}); first loss {curves[True][0]:.6f} vs {curves[False][0]:.6f}, "
        f"last {curves[True][-1]:.6f} vs {curves[False][-1]:.6f}."
    )

    from torch.profiler import ProfilerActivity, profile

    fast = updates["fast (models.adaptation)"]
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(5):
            fast()
    print("\nWhere the fast update's time goes (torch.profiler, 5 updates, top operators by self CPU time):\n")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))


if __name__ == "__main__":
    main()

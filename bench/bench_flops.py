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

from models.normalization import Normalizer  # noqa: E402
from research.methods import make  # noqa: E402
from research.sampling import UserBatches  # noqa: E402
from research.simulated import simulate_dataset  # noqa: E402


def median_seconds(fn, n: int, warmup: int = 5) -> float:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return float(np.median(out))


def matmul_rate(m: int, k: int, n: int, reps: int = 200) -> float:
    """GFLOP/s of (m, k) @ (k, n) in float32, the way the network's layers multiply."""
    a, b = torch.randn(m, k), torch.randn(k, n)
    s = median_seconds(lambda: a @ b, reps)
    return 2 * m * k * n / s / 1e9


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--updates", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    d = simulate_dataset(n_users=8, seed=5, trials=(10, 10))
    data = UserBatches(d, Normalizer.fit(d))
    m = make("ours")
    net = m.build(m.cfg.widths.net_config(d.dims))
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    rng = np.random.default_rng(0)
    batches = [m.sample(data, d.users, rng) for _ in range(a.updates + 10)]
    it = iter(batches)

    def update():
        s, q = next(it)
        loss, _ = m.meta_loss(net, s, q)
        opt.zero_grad()
        loss.backward()
        opt.step()

    with FlopCounterMode(display=False) as counter:
        update()
    flops = counter.get_total_flops()
    seconds = median_seconds(update, a.updates, warmup=3)
    achieved = flops / seconds / 1e9
    k, n = m.cfg.k_users, m.cfg.n_support
    shapes = {  # the largest layers of the network, batched as the meta-update batches them
        f"({k * n}, 128) @ (128, 128): integrating layers": (k * n, 128, 128),
        f"({k * n}, 128) @ (128, 64): state block": (k * n, 128, 64),
        "(1024, 1024) @ (1024, 1024): this machine's peak": (1024, 1024, 1024),
    }
    rates = {name: matmul_rate(*s, reps=50 if s[0] == 1024 else 300) for name, s in shapes.items()}

    print(f"command: python bench/bench_flops.py --updates {a.updates} --threads {a.threads}\n")
    print(f"| a meta-update of ours (K = {k} users × {n} samples, 5 inner steps), {a.threads} thread(s) | value |")
    print("|---|---:|")
    print(f"| FLOPs (torch.utils.flop_counter) | {flops / 1e6:.1f} M |")
    print(f"| median time | {seconds * 1e3:.2f} ms |")
    print(f"| achieved | {achieved:.2f} GFLOP/s |")
    print("\n| matmul of the same shapes, float32, same run | GFLOP/s | meta-update's share |")
    print("|---|---:|---:|")
    for name, r in rates.items():
        print(f"| {name} | {r:.1f} | {achieved / r:.0%} |")

    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(5):
            update()
    print("\nWhere the time goes (torch.profiler, 5 updates, top operators by self CPU time):\n")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))


if __name__ == "__main__":
    main()

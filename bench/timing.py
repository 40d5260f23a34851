"""The benchmarks' one timing loop: warm up, then time each call."""

import time

import numpy as np


def timed(fn, n: int, warmup: int = 5) -> np.ndarray:
    """Seconds taken by each of n calls of fn, after `warmup` untimed ones."""
    for _ in range(warmup):
        fn()
    out = np.empty(n)
    for i in range(n):
        t = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t
    return out

"""How fast this machine runs Python now: a fixed loop of 30 million additions, timed. The machines
drift by tens of percent and in slow spells several times; a timing reported beside this figure
says which spell it came from (3.2–3.5 s on this project's 2-core machine in a quiet one)."""

import time

start = time.perf_counter()
total = 0
for i in range(30_000_000):
    total += i
print(f"cpu probe: {time.perf_counter() - start:.2f} s")

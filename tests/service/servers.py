"""Real server processes (`fastadapt serve`) on loopback, for tests of several processes."""

import json
import os
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import httpx

from tests.service.live import free_port

ROOT = Path(__file__).parent.parent.parent


@contextmanager
def server_processes(n: int, store_url: str, checkpoint, key_file, workers: int = 1, **settings):
    """Start n `fastadapt serve` processes on one store, one after another (the first makes the
    keys); yields (urls, keys, processes)."""
    env = {
        **os.environ,
        "FASTADAPT_DATABASE_URL": store_url,
        "FASTADAPT_CHECKPOINT": str(checkpoint),
        "FASTADAPT_KEY_FILE": str(key_file),
        "FASTADAPT_FORECAST_PROCESSES": "0",  # their children are the adapt processes alone, as tests count them
        # Adapts in the server's threads, and no spare: an adapt process costs seconds of start-up
        # (torch). The tests of the processes, their spare and what they leave behind ask for them.
        "FASTADAPT_ADAPT_PROCESSES": "0",
        "FASTADAPT_ADAPT_SPARE": "false",
        **{f"FASTADAPT_{k.upper()}": str(v) for k, v in settings.items()},
    }
    procs, urls = [], []
    try:
        for _ in range(n):
            port = free_port()
            cmd = [sys.executable, "fastadapt.py", "serve", "--port", str(port), "--log-level", "warning"]
            procs.append(subprocess.Popen([*cmd, "--workers", str(workers)], cwd=ROOT, env=env))
            urls.append(f"http://127.0.0.1:{port}")
            wait_ready(urls[-1], procs[-1])
        yield urls, json.loads(Path(key_file).read_text()), procs
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            p.wait(120)  # a ceiling: a slow machine takes several times the usual seconds


def wait_ready(url: str, proc: subprocess.Popen, timeout: float = 180) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}")
        try:
            if httpx.get(url + "/readyz", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise RuntimeError(f"{url} not ready after {timeout} s")


def until(check, timeout: float = 120.0, every: float = 0.01) -> float:
    """Seconds until check() is true (fails the test after `timeout`)."""
    t0 = time.monotonic()
    while not check():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"not true after {timeout} s")
        time.sleep(every)
    return time.monotonic() - t0


def descendants(pid: int) -> set[int]:
    """Every process under `pid`, from /proc."""
    parents = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            parents[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    found, todo = set(), [pid]
    while todo:
        p = todo.pop()
        children = {c for c, parent in parents.items() if parent == p}
        found |= children
        todo += children
    return found


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def spawned_children(pid: int) -> list[int]:
    """The live processes under `pid` that multiprocessing spawned (adapt processes, uvicorn's
    server processes), without its resource tracker; oldest first."""
    found = []
    for c in sorted(descendants(pid)):
        try:
            cmd = Path(f"/proc/{c}/cmdline").read_bytes()
        except OSError:
            continue
        if b"multiprocessing.spawn" in cmd and b"resource_tracker" not in cmd and alive(c):
            found.append(c)
    return found

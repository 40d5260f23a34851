"""Service benchmark on loopback: /predict against bare constant endpoints, /predict/batch, /adapt.

    python bench/bench_service.py [--requests 3000] [--duration 30] [--rounds 5]

Starts both servers itself (uvicorn, one worker each) and prints a markdown table.
Latency: one client on one keep-alive connection sending prebuilt HTTP/1.1 requests over a raw
socket, so the client adds little; the same requests through httpx show what a Python client adds.
Two yardsticks in one bare app (bench/bare_app.py): a plain FastAPI endpoint, and the same on
the RawRoute that /predict is built on, so the gap to the second is the model's own work.
Throughput: `wrk -t1 -c8`, alternating between the endpoints (and a second service with
uvicorn's access log on) for `rounds` rounds (each
duration/rounds seconds), so a slow spell of the machine hits all of them; also the server's CPU
time per request, from /proc.
"""

import argparse
import json
import os
import platform
import re
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from urllib.parse import urlparse

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from research.simulated import simulate_dataset  # noqa: E402


def binary_support(user_id: str, s: dict) -> bytes:
    """The binary /adapt body (docs/OPERATIONS.md, "Binary support"), with the episode ids if `s` has them."""
    rows = np.concatenate([np.asarray(s[k], "<f4") for k in ("state", "robot", "human", "next_human")], 1)
    flags = int("episode" in s)
    head = struct.pack("<4sIHHHBB", b"FAS1", len(rows), 12, 2, 2, flags, len(user_id))
    episode = np.asarray(s["episode"], "<i4").tobytes() if flags else b""
    return head + user_id.encode() + rows.tobytes() + episode


class RawClient:
    """HTTP/1.1 keep-alive POSTs on one socket; just enough HTTP to read uvicorn's answers."""

    def __init__(self, url: str, key: str | None = None):
        u = urlparse(url)
        self.auth = f"Authorization: Bearer {key}\r\n" if key else ""
        self.host = u.hostname
        self.sock = socket.create_connection((u.hostname, u.port))
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buf = b""

    def request(self, path: str, payload: bytes) -> bytes:
        return (
            f"POST {path} HTTP/1.1\r\nHost: {self.host}\r\nContent-Type: application/json\r\n{self.auth}"
            f"Content-Length: {len(payload)}\r\n\r\n"
        ).encode() + payload

    def send(self, request: bytes) -> tuple[int, bytes]:
        self.sock.sendall(request)
        while b"\r\n\r\n" not in self.buf:
            self.buf += self.sock.recv(1 << 16)
        head, _, rest = self.buf.partition(b"\r\n\r\n")
        found = re.search(rb"(?i)\r\ncontent-length: *(\d+)", head)
        length = int(found.group(1)) if found else 0  # a 204 has no body
        while len(rest) < length:
            rest += self.sock.recv(1 << 16)
        self.buf = rest[length:]
        return int(head.split(b" ", 2)[1]), rest[:length]

    def close(self):
        self.sock.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(app: str, env: dict, access_log: bool = False) -> tuple[subprocess.Popen, str]:
    """Serve `app` on a free port; with `access_log`, uvicorn logs every request (to nowhere)."""
    port = free_port()
    level = "info" if access_log else "warning"
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", app, "--host", "127.0.0.1", "--port", str(port), "--log-level", level],
        cwd=ROOT,
        env={**os.environ, **env, "PYTHONPATH": f"{ROOT}:{ROOT / 'bench'}"},
        stdout=subprocess.DEVNULL if access_log else None,
        stderr=subprocess.DEVNULL if access_log else None,
    )
    return proc, ready(proc, port, app)


def ready(proc: subprocess.Popen, port: int, what: str) -> str:
    """The server's URL once /readyz answers 200 (a minute at most)."""
    url = f"http://127.0.0.1:{port}"
    for _ in range(600):
        try:
            if httpx.get(url + "/readyz", timeout=1).status_code == 200:
                return url
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError(f"{what} did not start")


def latencies(url: str, path: str, body: dict | bytes, n: int, key: str | None = None) -> np.ndarray:
    """Milliseconds per round trip from the raw client, after a warm-up; a bytes body is sent as the
    binary support (service/http/binary.py)."""
    client = RawClient(url, key)
    if isinstance(body, bytes):
        request = client.request(path, body).replace(b"application/json", b"application/vnd.fastadapt.support", 1)
    else:
        request = client.request(path, json.dumps(body).encode())
    try:
        for _ in range(min(200, n)):
            client.send(request)
        out = np.empty(n)
        for i in range(n):
            t = time.perf_counter()
            status, answer = client.send(request)
            out[i] = time.perf_counter() - t
            assert status == 200, answer
    finally:
        client.close()
    return out * 1e3


WHILE_ADAPTING = "/predict while a second client adapts (1,000 samples) in a loop"


def while_adapting(url: str, one: dict, adapt_body: dict, n: int, key: str) -> np.ndarray:
    """/predict latencies while another connection keeps POSTing /adapt: what a control loop sees
    while an operator registers someone."""
    stop = threading.Event()

    def adapt_forever():
        client = RawClient(url, key)
        request = client.request("/adapt", json.dumps(adapt_body).encode())
        while not stop.is_set():
            client.send(request)
        client.close()

    worker = threading.Thread(target=adapt_forever)
    worker.start()
    try:
        return latencies(url, "/predict", one, n, key)
    finally:
        stop.set()
        worker.join()


def httpx_latencies(url: str, path: str, body: dict, n: int, key: str | None = None) -> np.ndarray:
    payload, headers = json.dumps(body).encode(), {"content-type": "application/json"}
    if key:
        headers["authorization"] = f"Bearer {key}"
    with httpx.Client(base_url=url) as client:
        for _ in range(min(200, n)):
            client.post(path, content=payload, headers=headers)
        out = np.empty(n)
        for i in range(n):
            t = time.perf_counter()
            assert client.post(path, content=payload, headers=headers).status_code == 200
            out[i] = time.perf_counter() - t
    return out * 1e3


def cpu_seconds(pid: int) -> float | None:
    stat = Path(f"/proc/{pid}/stat")
    if not stat.exists():
        return None
    fields = stat.read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def tree_cpu_seconds(pid: int) -> float:
    """cpu_seconds of a process and of every process below it (a server's adapt and forecast
    processes work for its requests too)."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # gone meanwhile
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        total += cpu_seconds(p) or 0.0
        todo += children.get(p, [])
    return total


def wrk(url: str, script: str, seconds: float, pid: int, cpu: int | None = None) -> tuple[float, float | None]:
    """Requests/s with 8 connections, and the server's CPU microseconds per request; with `cpu`,
    wrk runs on that core only."""
    before = cpu_seconds(pid)
    pin = ["taskset", "-c", str(cpu)] if cpu is not None else []
    out = subprocess.run(
        [*pin, "wrk", "-t1", "-c8", f"-d{seconds:g}s", "-s", script, url],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    after = cpu_seconds(pid)
    assert "Non-2xx" not in out, out
    n = int(re.search(r"(\d+) requests in", out).group(1))
    rate = float(re.search(r"Requests/sec:\s*([\d.]+)", out).group(1))
    return rate, (after - before) / n * 1e6 if before is not None else None


def pct(a: np.ndarray) -> str:
    return f"{np.percentile(a, 50):.3f} | {np.percentile(a, 99):.3f}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--requests", type=int, default=3000)
    ap.add_argument("--duration", type=float, default=30, help="seconds of wrk load per server, all rounds")
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args()

    d = simulate_dataset(n_users=2, seed=123, trials=(8, 8))
    rows = np.flatnonzero(d.user == 0)

    def support(n):
        r = rows[:n]
        return {k: getattr(d, k)[r].tolist() for k in ("state", "robot", "human", "next_human")}

    one = {"user_id": "bench", **{k: getattr(d, k)[rows[5]].tolist() for k in ("state", "robot", "human")}}
    batch = {"user_id": "bench", **{k: getattr(d, k)[rows[:1000]].tolist() for k in ("state", "robot", "human")}}

    tmp = tempfile.mkdtemp()
    svc, svc_url = start("sync_variant:app", {"FASTADAPT_DATABASE_URL": f"sqlite:///{tmp}/bench.db"})
    key = json.loads(Path(f"{tmp}/bench.keys.json").read_text())["operator"]
    open_svc, open_url = start(
        "sync_variant:app", {"FASTADAPT_DATABASE_URL": f"sqlite:///{tmp}/open.db", "FASTADAPT_AUTH": "false"}
    )
    bare, bare_url = start("bare_app:app", {})
    logged, logged_url = start("sync_variant:app", {"FASTADAPT_DATABASE_URL": f"sqlite:///{tmp}/logged.db"}, True)
    logged_key = json.loads(Path(f"{tmp}/logged.keys.json").read_text())["operator"]
    try:
        for url, k in ((svc_url, key), (logged_url, logged_key), (open_url, None)):
            headers = {"authorization": f"Bearer {k}"} if k else {}
            body = {"user_id": "bench", "support": support(1000)}
            assert httpx.post(url + "/adapt", json=body, headers=headers).status_code == 200
        lat = {
            "bare FastAPI endpoint (constant)": latencies(bare_url, "/predict", one, a.requests),
            "bare RawRoute endpoint (constant)": latencies(bare_url, "/predict_raw", one, a.requests),
            "/predict (async handler)": latencies(svc_url, "/predict", one, a.requests, key),
            "/predict, auth off": latencies(open_url, "/predict", one, a.requests),
            "/predict, its work in the thread pool (as a sync handler)": latencies(
                svc_url, "/predict_sync", one, a.requests, key
            ),
            "bare FastAPI endpoint, httpx client": httpx_latencies(bare_url, "/predict", one, a.requests),
            "/predict, httpx client": httpx_latencies(svc_url, "/predict", one, a.requests, key),
            "/predict/batch, 1,000 rows": latencies(svc_url, "/predict/batch", batch, 200, key),
        }
        for n in (100, 1000, 5000):
            body = {"user_id": f"a{n}", "support": support(n)}
            lat[f"/adapt, {n:,} samples"] = latencies(svc_url, "/adapt", body, 30, key)
        lat["/adapt, 1,000 samples, binary support"] = latencies(
            svc_url, "/adapt", binary_support("bench-bin", support(1000)), 30, key
        )
        other = {"user_id": "other", "support": support(1000)}
        lat[WHILE_ADAPTING] = while_adapting(svc_url, one, other, a.requests, key)
        load = None
        if shutil.which("wrk"):
            scripts = {}
            for name, k in (("auth", key), ("open", None), ("logged", logged_key)):
                with tempfile.NamedTemporaryFile("w", suffix=".lua", delete=False) as f:
                    f.write(
                        f'wrk.method = "POST"\nwrk.body = {json.dumps(json.dumps(one))}\n'
                        'wrk.headers["Content-Type"] = "application/json"\n'
                        + (f'wrk.headers["Authorization"] = "Bearer {k}"\n' if k else "")
                    )
                scripts[name] = f.name
            targets = {
                "bare FastAPI endpoint": (bare_url + "/predict", bare.pid, "open"),
                "bare RawRoute endpoint": (bare_url + "/predict_raw", bare.pid, "open"),
                "/predict": (svc_url + "/predict", svc.pid, "auth"),
                "/predict, auth off": (open_url + "/predict", open_svc.pid, "open"),
                "/predict, access log on": (logged_url + "/predict", logged.pid, "logged"),
            }
            each = a.duration / a.rounds
            load = {name: [] for name in targets}
            for _ in range(a.rounds):
                for name, (url, pid, script) in targets.items():
                    load[name].append(wrk(url, scripts[script], each, pid))
    finally:
        for p in (svc, open_svc, bare, logged):
            p.terminate()
            p.wait()
        shutil.rmtree(tmp)

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    args = f"--requests {a.requests} --duration {a.duration:g} --rounds {a.rounds}"
    print(f"command: python bench/bench_service.py {args}\n")
    print("| request, one client | p50 ms | p99 ms |")
    print("|---|---:|---:|")
    for name, ms in lat.items():
        print(f"| {name} | {pct(ms)} |")
    print(f"\n(/predict while adapting: worst {lat[WHILE_ADAPTING].max():.1f} ms)")
    if load is None:
        print("\n(wrk not installed: throughput skipped; apt-get install wrk)")
        return
    print(f"\nThroughput, wrk -t1 -c8, {a.rounds} alternating rounds of {a.duration / a.rounds:g} s:\n")
    print("| endpoint | req/s, median (min–max) | server CPU µs a request, median |")
    print("|---|---:|---:|")
    rate = {name: np.array([r for r, _ in runs]) for name, runs in load.items()}
    for name, runs in load.items():
        cpu = [c for _, c in runs]
        cpu_text = f"{np.median(cpu):.0f}" if None not in cpu else "n/a"
        r = rate[name]
        print(f"| {name} | {np.median(r):,.0f} ({r.min():,.0f}–{r.max():,.0f}) | {cpu_text} |")
    print()
    for yardstick in ("bare FastAPI endpoint", "bare RawRoute endpoint", "/predict, auth off"):
        ratio = rate["/predict"] / rate[yardstick]
        print(
            f"/predict / {yardstick}, per round: median {np.median(ratio):.0%} "
            f"(min {ratio.min():.0%}, max {ratio.max():.0%})"
        )
    p99 = {k: np.percentile(lat[k], 99) for k in ("/predict (async handler)", "/predict, auth off")}
    print(f"/predict p99, auth on - auth off: {p99['/predict (async handler)'] - p99['/predict, auth off']:+.3f} ms")
    print(
        f"medians: /adapt 1,000 = {np.median(lat['/adapt, 1,000 samples']):.1f} ms (JSON), "
        f"{np.median(lat['/adapt, 1,000 samples, binary support']):.1f} ms (binary)"
    )


if __name__ == "__main__":
    main()

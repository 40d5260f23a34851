"""The robot's side: per-message latency of /predict/stream (JSON and binary frames) against
/predict over keep-alive HTTP, on loopback, with lean clients on both (prebuilt requests on a raw
socket; a WebSocket written by hand on a raw socket, no reader thread); then a 1 kHz paced loop on
the binary stream: how many ticks missed their 1 ms deadline, alone and while a second client (its
own process) adapts 1,000-sample batches in a loop, and what each /adapt costs the serving thread.

    python bench/bench_stream.py [--messages 5000] [--seconds 60]
"""

import argparse
import base64
import json
import multiprocessing
import os
import platform
import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from bench_service import RawClient, start  # noqa: E402
from timing import timed  # noqa: E402

from research.simulated import simulate_dataset  # noqa: E402


class RawWebSocket:
    """Just enough RFC 6455 for small frames: masked frames out, one frame in per answer."""

    def __init__(self, url: str, path: str, key: str):
        host, port = url.split("//")[1].split(":")
        self.sock = socket.create_connection((host, int(port)))
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.sendall(
            f"GET {path} HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {base64.b64encode(os.urandom(16)).decode()}\r\nSec-WebSocket-Version: 13\r\n"
            f"Authorization: Bearer {key}\r\n\r\n".encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            head += self.sock.recv(4096)
        assert b" 101 " in head.split(b"\r\n", 1)[0], head
        self.buf = head.split(b"\r\n\r\n", 1)[1]

    @staticmethod
    def frame(payload: bytes, binary: bool) -> bytes:
        mask = b"\x00\x00\x00\x00"  # a zero mask leaves the payload as it is (still a masked frame)
        n = len(payload)
        if n < 126:
            size = bytes([0x80 | n])
        elif n < 1 << 16:
            size = bytes([0x80 | 126]) + n.to_bytes(2, "big")
        else:  # a forecast's frame of many plans
            size = bytes([0x80 | 127]) + n.to_bytes(8, "big")
        return bytes([0x82 if binary else 0x81]) + size + mask + payload

    def ask(self, frame: bytes) -> bytes:
        self.sock.sendall(frame)
        while True:
            if len(self.buf) >= 2:
                opcode, code, start = self.buf[0] & 0x0F, self.buf[1] & 0x7F, 2
                n = code
                if code == 126 and len(self.buf) >= 4:  # a 16-bit length follows (answers of 126 B to 64 KiB)
                    n, start = int.from_bytes(self.buf[2:4], "big"), 4
                if code == 127 and len(self.buf) >= 10:  # a 64-bit length (a forecast of many plans)
                    n, start = int.from_bytes(self.buf[2:10], "big"), 10
                if (code < 126 or start > 2) and len(self.buf) >= start + n:
                    payload, self.buf = self.buf[start : start + n], self.buf[start + n :]
                    if opcode == 0x9:  # the server's keep-alive ping: answer it, as any client must
                        self.sock.sendall(bytes([0x8A, 0x80 | len(payload)]) + b"\x00" * 4 + payload)
                        continue
                    if opcode in (0x1, 0x2):
                        return payload
                    raise ConnectionError(f"the server closed the stream: {payload[:2].hex()} {payload[2:]!r}")
            self.buf += self.sock.recv(65536)

    def close(self):
        self.sock.close()


def wait_until(due: float) -> None:
    """Sleep most of the wait (a spinning client would take a core from the server), then spin the
    last fraction of a millisecond."""
    rest = due - time.perf_counter()
    if rest > 0.0004:
        time.sleep(rest - 0.0003)
    while time.perf_counter() < due:
        pass


def paced(ask, seconds: float, hz: int = 1000, wait=wait_until) -> tuple[int, int, float]:
    """A control loop at `hz`: each tick calls `ask` (send one row, read its answer), which must
    return before the next tick. Returns (ticks, late ticks, worst latency in ms)."""
    period = 1 / hz
    ticks = int(seconds * hz)
    late, worst = 0, 0.0
    t0 = time.perf_counter()
    for k in range(ticks):
        due = t0 + k * period
        wait(due)
        ask()
        took = time.perf_counter() - due
        worst = max(worst, took)
        late += took > period
    return ticks, late, worst * 1e3


def adapt_forever(url: str, key: str, body: bytes, stop, done=None) -> None:
    client = RawClient(url, key)
    request = client.request("/adapt", body)
    while not stop.is_set():
        assert client.send(request)[0] == 200
        if done is not None:
            done.value += 1
    client.close()


def loop_thread_seconds(pid: int) -> float:
    """CPU time of a server's main thread, the one that runs its event loop."""
    fields = Path(f"/proc/{pid}/task/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--messages", type=int, default=5000)
    ap.add_argument("--seconds", type=float, default=60)
    ap.add_argument(
        "--realtime", type=int, default=0, help="SCHED_FIFO priority for the server's loop and this client's (0: off)"
    )
    a = ap.parse_args()

    d = simulate_dataset(n_users=1, seed=123, trials=(8, 8))
    support = {k: getattr(d, k)[:1000].tolist() for k in ("state", "robot", "human", "next_human")}
    row = {k: getattr(d, k)[1500].tolist() for k in ("state", "robot", "human")}
    binary = np.concatenate([d.state[1500], d.robot[1500], d.human[1500]]).astype("<f4").tobytes()
    tmp = tempfile.mkdtemp()
    # Unpaced: the one-connection rows send as fast as answers come back, which the default pace
    # (FASTADAPT_STREAM_MAX_RATE_HZ, 2,000 a second) would cap; the 1 kHz loop is under it anyway.
    env = {"FASTADAPT_DATABASE_URL": f"sqlite:///{tmp}/stream.db", "FASTADAPT_STREAM_MAX_RATE_HZ": "1000000"}
    if a.realtime:
        env["FASTADAPT_REALTIME_PRIORITY"] = str(a.realtime)
    proc, url = start("sync_variant:app", env)
    key = json.loads(Path(f"{tmp}/stream.keys.json").read_text())["operator"]
    try:
        http = RawClient(url, key)
        assert http.send(http.request("/adapt", json.dumps({"user_id": "s", "support": support}).encode()))[0] == 200
        predict = http.request("/predict", json.dumps({"user_id": "s", **row}).encode())
        ws_json = RawWebSocket(url, "/predict/stream?user_id=s", key)
        ws_bin = RawWebSocket(url, "/predict/stream?user_id=s", key)
        text_frame = RawWebSocket.frame(json.dumps(row).encode(), binary=False)
        bin_frame = RawWebSocket.frame(binary, binary=True)
        lat = {}
        for _ in range(2):  # alternate, so a slow spell of the machine hits every way alike
            for name, ask in (
                ("HTTP /predict, keep-alive", lambda: http.send(predict)),
                ("stream, JSON text frames", lambda: ws_json.ask(text_frame)),
                ("stream, binary frames", lambda: ws_bin.ask(bin_frame)),
            ):
                n = a.messages // 2
                lat.setdefault(name, []).append(timed(ask, n, warmup=min(500, n)) * 1e3)
        lat = {k: np.concatenate(v) for k, v in lat.items()}
        if a.realtime:  # the control loop as a robot cell would run it; the adapting client stays normal
            os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(a.realtime))
        alone = paced(lambda: ws_bin.ask(bin_frame), a.seconds)
        stop, done = multiprocessing.Event(), multiprocessing.Value("i", 0)
        body = json.dumps({"user_id": "other", "support": support}).encode()
        adapter = multiprocessing.Process(target=adapt_forever, args=(url, key, body, stop, done))
        adapter.start()
        time.sleep(1)
        busy = paced(lambda: ws_bin.ask(bin_frame), a.seconds)
        # Then adapts alone: what each costs the thread that answers the stream.
        cpu, adapts, t = loop_thread_seconds(proc.pid), done.value, time.perf_counter()
        time.sleep(15)
        cpu, adapts = loop_thread_seconds(proc.pid) - cpu, done.value - adapts
        rate = adapts / (time.perf_counter() - t)
        stop.set()
        adapter.join(30)
        for c in (http, ws_json, ws_bin):
            c.close()
    finally:
        proc.terminate()
        proc.wait()

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    rt = f" --realtime {a.realtime}" if a.realtime else ""
    print(f"command: python bench/bench_stream.py --messages {a.messages} --seconds {a.seconds:g}{rt}\n")
    print("| one connection, one row at a time | p50 ms | p99 ms | max ms | messages/s |")
    print("|---|---:|---:|---:|---:|")
    for name, ms in lat.items():
        print(
            f"| {name} | {np.percentile(ms, 50):.3f} | {np.percentile(ms, 99):.3f} | {ms.max():.2f} | "
            f"{1e3 / ms.mean():,.0f} |"
        )
    ratio = np.percentile(lat["stream, binary frames"], 99) / np.percentile(lat["HTTP /predict, keep-alive"], 99)
    print(f"\nbinary stream p99 / HTTP p99: {ratio:.2f}")
    print(f"\n| 1 kHz paced loop, binary stream, {a.seconds:g} s | ticks | late (> 1 ms) | late % | worst ms |")
    print("|---|---:|---:|---:|---:|")
    for name, (ticks, late, worst) in (
        ("alone", alone),
        ("while a second client adapts 1,000 samples in a loop", busy),
    ):
        print(f"| {name} | {ticks:,} | {late:,} | {100 * late / ticks:.3f} % | {worst:.2f} |")
    print(
        f"\nadapting alone for 15 s: {rate:.1f} adapts a second, each taking {cpu / adapts * 1e3:.2f} ms of CPU "
        "from the serving process's event-loop thread"
    )


if __name__ == "__main__":
    main()

"""The machine's own floor for a 1 kHz loop: the paced loop of bench_stream.py with no server
(waking on time; or spinning, so that what remains is time the CPU was taken away), and against
the least a server can do (a process that echoes each message back on a loopback TCP socket),
alone, beside a process that computes as adaptation does, and beside one that moves data over
loopback as an adapting client does. If these already miss 1 ms deadlines, no service on this
machine can do better.

    python bench/bench_tick_floor.py [--seconds 60] [--realtime N] [--no-halt]
"""

import argparse
import multiprocessing
import os
import platform
import socket
import struct
import sys
import time
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parent)]

from bench_stream import paced  # noqa: E402


def echo(port: int, realtime: int) -> None:
    if realtime:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(realtime))
    server = socket.create_server(("127.0.0.1", port))
    conn, _ = server.accept()
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    while data := conn.recv(4096):
        conn.sendall(data)


def compute(stop) -> None:
    """The adapt process's share of the machine: one core's worth of work at niceness 10."""
    os.nice(10)
    while not stop.is_set():
        sum(i * i for i in range(10_000))


def pump(stop) -> None:
    """The adapting client's traffic without the service: 389 KB messages (one /adapt body of
    bench_stream.py) over a loopback socket, 30 a second (about the rate at which the service
    answers 1,000-sample adapts here, bench_service.py), one thread writing and one reading."""
    import threading

    out, into = socket.socketpair()
    threading.Thread(target=lambda: [into.recv(1 << 16) for _ in iter(int, 1)], daemon=True).start()
    message = b"x" * 389_000
    while not stop.wait(1 / 30):
        out.sendall(message)


def start_echo(realtime: int = 0):
    """The echo in a process of its own and a connection to it: (process, socket, ask), where
    ask() sends one 44-byte message (a binary stream frame's size) and reads it back."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = multiprocessing.Process(target=echo, args=(port, realtime), daemon=True)
    server.start()
    for _ in range(100):
        try:
            sock = socket.create_connection(("127.0.0.1", port))
            break
        except ConnectionRefusedError:
            time.sleep(0.05)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    message = b"x" * 44

    def ask():
        sock.sendall(message)
        got = 0
        while got < len(message):
            got += len(sock.recv(4096))

    return server, sock, ask


def spin_until(due: float) -> None:
    while time.perf_counter() < due:
        pass


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60)
    ap.add_argument("--realtime", type=int, default=0, help="SCHED_FIFO priority for the loop and the echo (0: off)")
    ap.add_argument(
        "--no-halt",
        action="store_true",
        help="hold /dev/cpu_dma_latency at 0, so idle cores poll instead of halting the virtual CPU",
    )
    a = ap.parse_args()
    if a.no_halt:  # the PM QoS request lasts as long as the file stays open
        awake = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
        os.write(awake, struct.pack("i", 0))
    if a.realtime:  # the echo sets its own class; the computing process stays normal
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(a.realtime))

    rows = {"waking on time, no message": paced(lambda: None, a.seconds)}
    if not a.realtime:  # a real-time task spinning for a minute would meet the kernel's RT throttle
        rows["spinning instead of sleeping, no message"] = paced(lambda: None, a.seconds, wait=spin_until)
    server, sock, ask = start_echo(a.realtime)
    rows["a loopback echo from a second process"] = paced(ask, a.seconds)
    for name, work in (
        ("the echo beside a process that computes (niceness 10, as adapting)", compute),
        ("the echo beside a process that moves 389 KB over loopback 30 times a second", pump),
    ):
        stop = multiprocessing.Event()
        busy = multiprocessing.Process(target=work, args=(stop,))
        busy.start()
        rows[name] = paced(ask, a.seconds)
        stop.set()
        busy.join(5)
    sock.close()
    server.join(5)

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    rt = (f" --realtime {a.realtime}" if a.realtime else "") + (" --no-halt" if a.no_halt else "")
    print(f"command: python bench/bench_tick_floor.py --seconds {a.seconds:g}{rt}\n")
    print(f"| 1 kHz paced loop, {a.seconds:g} s | ticks | late (> 1 ms) | late % | worst ms |")
    print("|---|---:|---:|---:|---:|")
    for name, (ticks, late, worst) in rows.items():
        print(f"| {name} | {ticks:,} | {late:,} | {100 * late / ticks:.3f} % | {worst:.2f} |")


if __name__ == "__main__":
    main()

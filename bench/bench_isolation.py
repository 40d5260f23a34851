"""Does anything make the robot wait? A robot client's /predict latency and a 1 kHz binary stream's
late ticks, on loopback, in each condition of one run: idle; another client adapting in a loop
(one `all` process, and the robot on a predict-plane process while the adapts go to a
control-plane process on the same store); a hostile client sending the worst bodies the limits
allow; a stream client flooding frames; a dashboard looping its queries over 300 people; and the
machine's own floor (bench_tick_floor.py's echo beside a computing process) in the same run.
Every disturbing client is a process of its own; the robot's client is this one.

    python bench/bench_isolation.py [--requests 3000] [--seconds 20]
"""

import argparse
import json
import multiprocessing
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from bench_service import RawClient, binary_support, free_port, latencies, ready  # noqa: E402
from bench_stream import RawWebSocket, loop_thread_seconds, paced  # noqa: E402
from bench_tick_floor import compute, start_echo  # noqa: E402

from research.simulated import simulate_dataset  # noqa: E402


def serve(env: dict, plane: str, cores: str | None = None) -> tuple[subprocess.Popen, str]:
    """`fastadapt serve` on a free port; with `cores` (taskset's list), it and its workers run there."""
    port = free_port()
    pin = ["taskset", "-c", cores] if cores else []
    proc = subprocess.Popen(
        [
            *pin,
            sys.executable,
            "fastadapt.py",
            "serve",
            "--port",
            str(port),
            "--plane",
            plane,
            "--log-level",
            "warning",
        ],
        cwd=ROOT,
        env={**os.environ, **env},
    )
    return proc, ready(proc, port, f"the {plane} server")


# The disturbing clients, each run in a process of its own until `stop` is set ----------------
def disturbing(fn, *args) -> None:
    """A disturbing client stands for load that reaches the server from other machines: on this
    one it runs at niceness 10, as the floor's computing process does, so what it costs the robot
    is the server's doing and not two clients fighting over two cores."""
    os.nice(10)
    fn(*args)


def adapter(url: str, key: str, body: bytes, cores: set | None, stop, count) -> None:
    if cores:
        os.sched_setaffinity(0, cores)
    client = RawClient(url, key)
    request = client.request("/adapt", body)
    if body.startswith(b"FAS1"):
        request = request.replace(b"application/json", b"application/vnd.fastadapt.support", 1)
    while not stop.is_set():
        assert client.send(request)[0] == 200
        count.value += 1


def post_raw(url: str, key: str, path: str, content_type: str, body: bytes, chunked: bool) -> int:
    """One POST on a new connection, by hand (an HTTP library's own set-up would be most of what
    is timed); returns the status. The server may answer and close before the body is all sent."""
    host, port = url.split("//")[1].split(":")
    with socket.create_connection((host, int(port))) as sock:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        framing = "Transfer-Encoding: chunked" if chunked else f"Content-Length: {len(body)}"
        head = f"POST {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: {content_type}\r\n"
        head += f"Authorization: Bearer {key}\r\n{framing}\r\n\r\n"
        if chunked:
            body = b"".join(b"%x\r\n%s\r\n" % (len(c), c) for c in _chunks(body)) + b"0\r\n\r\n"
        try:
            sock.sendall(head.encode() + body)
        except (BrokenPipeError, ConnectionResetError):
            pass
        answer = b""
        while b"\r\n" not in answer:
            got = sock.recv(4096)
            if not got:
                break
            answer += got
    return int(answer.split(b" ", 2)[1])


def _chunks(body: bytes, size: int = 65536):
    return [body[i : i + size] for i in range(0, len(body), size)]


def hostile(url: str, key: str, bodies: dict, stop, count, worst) -> None:
    """Sends each body in turn, each on a new connection, and keeps the slowest answer of each
    kind, in ms."""
    names = list(bodies)
    while not stop.is_set():
        for i, name in enumerate(names):
            t = time.perf_counter()
            status = post_raw(url, key, *bodies[name])
            worst[i] = max(worst[i], (time.perf_counter() - t) * 1e3)
            assert 400 <= status < 500, (name, status)
            count.value += 1


def flooder(url: str, key: str, frame: bytes, stop, count) -> None:
    """Sends binary frames as fast as the socket takes them; a thread reads and counts the answers."""
    ws = RawWebSocket(url, "/predict/stream?user_id=robot", key)
    ws.sock.settimeout(0.5)

    def drain():
        while not stop.is_set():
            try:
                count.value += len(ws.sock.recv(1 << 16)) // 30  # a binary answer is 30 bytes on the wire
            except TimeoutError:
                pass

    reader = threading.Thread(target=drain)
    reader.start()
    burst = frame * 64
    while not stop.is_set():
        try:
            ws.sock.sendall(burst)
        except TimeoutError:
            pass  # the server has stopped reading us: its pacing
    reader.join()


def dashboard(url: str, key: str, people: list[str], stop, count) -> None:
    with httpx.Client(base_url=url, headers={"authorization": f"Bearer {key}"}, timeout=30) as c:
        i = 0
        while not stop.is_set():
            assert c.get(f"/users/{people[i % len(people)]}/similar", params={"k": 10}).status_code == 200
            assert c.get("/dashboard/map").status_code == 200
            i += 1
            count.value += 2


# The robot's view ------------------------------------------------------------------------
def robot(url: str, key: str, one: dict, frame: bytes, requests: int, seconds: float) -> tuple:
    """(/predict round-trip ms, late ticks, ticks) of the robot's client."""
    ms = latencies(url, "/predict", one, requests, key)
    ws = RawWebSocket(url, "/predict/stream?user_id=robot", key)
    ticks, late, worst = paced(lambda: ws.ask(frame), seconds)
    ws.close()
    return ms, late, ticks


def floor(seconds: float) -> float:
    """bench_tick_floor.py's echo beside a computing process: the late share of ticks."""
    server, sock, ask = start_echo()
    stop = multiprocessing.Event()
    busy = multiprocessing.Process(target=compute, args=(stop,))
    busy.start()
    ticks, late, _ = paced(ask, seconds)
    stop.set()
    busy.join(5)
    sock.close()
    server.kill()
    return late / ticks


def hostile_bodies(one: dict, batch_rows: list) -> dict:
    """The worst bodies each limit allows, sent with the robot's own key: (path, type, body, chunked)."""
    numbers = (
        '{"user_id": "robot", "state": [' + ",".join(["0.123456789"] * 5800) + '], "robot": [0, 0], "human": [0, 0]}'
    )
    bad_tail = batch_rows[:-1] + [[0.0] * 11]
    batch = json.dumps({"user_id": "robot", "state": bad_tail, "robot": [[0.0, 0.0]] * len(bad_tail),
                        "human": [[0.0, 0.0]] * len(bad_tail)})  # fmt: skip
    dup = json.dumps(one).replace('"user_id": ', '"user\\u005fid": "x", "user_id": ', 1)
    return {
        "/predict, 64 KiB of `{`": ("/predict", "application/json", b"{" * 65_000, False),
        "/predict, 64 KiB of `[`": ("/predict", "application/json", b'{"state": ' + b"[" * 64_000, False),
        "/predict, 64 KiB of strings": ("/predict", "application/json", b'{"state": [' + b'"a",' * 16_000, False),
        "/predict, 5,800 numbers in one row (64 KiB)": ("/predict", "application/json", numbers.encode(), False),
        "/predict, an escaped second user_id": ("/predict", "application/json", dup.encode(), False),
        "/predict, 1 MiB announced": ("/predict", "application/json", b"{" * (1 << 20), False),
        "/predict, 1 MiB chunked": ("/predict", "application/json", b"{" * (1 << 20), True),
        f"/predict/batch, {len(batch) >> 20} MiB, bad last row": (
            "/predict/batch",
            "application/json",
            batch.encode(),
            False,
        ),  # fmt: skip
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--requests", type=int, default=3000, help="/predict round trips of the robot per condition")
    ap.add_argument("--seconds", type=float, default=10, help="seconds of the 1 kHz stream per condition and round")
    ap.add_argument("--people", type=int, default=300, help="people registered for the dashboard's queries")
    ap.add_argument("--rounds", type=int, default=2, help="rounds over every condition, interleaved")
    a = ap.parse_args()

    d = simulate_dataset(n_users=2, seed=123, trials=(8, 8))
    rows = np.flatnonzero(d.user == 0)
    support = {k: getattr(d, k)[rows[:1000]].tolist() for k in ("state", "robot", "human", "next_human")}
    one = {"user_id": "robot", **{k: getattr(d, k)[rows[1500]].tolist() for k in ("state", "robot", "human")}}
    frame = RawWebSocket.frame(np.concatenate([one["state"], one["robot"], one["human"]]).astype("<f4").tobytes(), True)
    batch_rows = np.tile(d.state[rows[:1000]], (20, 1)).tolist()
    tmp = tempfile.mkdtemp()
    env = {"FASTADAPT_DATABASE_URL": f"sqlite:///{tmp}/iso.db", "FASTADAPT_KEY_FILE": f"{tmp}/keys.json",
           "FASTADAPT_SYNC_INTERVAL_S": "0.2"}  # fmt: skip
    procs = []
    try:
        all_proc, all_url = serve(env, "all")
        procs.append(all_proc)
        keys = json.loads(Path(f"{tmp}/keys.json").read_text())
        people = [f"p{i:03d}" for i in range(a.people)]
        with httpx.Client(base_url=all_url, headers={"authorization": f"Bearer {keys['operator']}"}) as c:
            for user in ["robot", *people]:
                r = c.post("/adapt", content=binary_support(user, support),
                           headers={"content-type": "application/vnd.fastadapt.support"}, timeout=60)  # fmt: skip
                assert r.status_code == 200, r.text
        predict_proc, predict_url = serve(env, "predict")
        # The control plane and its adapting client on core 1, as a cell would give the robots'
        # processes cores of their own; the predict plane and the robot may use both.
        control_proc, control_url = serve(env, "control", cores="1")
        procs += [predict_proc, control_proc]
        time.sleep(1)  # the planes' feeds have every person

        adapt_body = json.dumps({"user_id": "other", "support": support}).encode()
        stop = multiprocessing.Event()
        count = multiprocessing.Value("i", 0)
        worst = multiprocessing.Array("d", 16)
        bodies = hostile_bodies(one, batch_rows)
        op, rb, dash = keys["operator"], keys["robot"], keys["dashboard"]
        conditions = {
            "idle": (all_url, None),
            "a second client adapts 1,000 samples (JSON) in a loop, one `all` process": (
                all_url, (adapter, (all_url, op, adapt_body, None))),
            "a second client adapts 1,000 samples (binary) in a loop, one `all` process": (
                all_url, (adapter, (all_url, op, binary_support("other", support), None))),
            "the same adapts to a control-plane process (pinned to core 1), the robot on a predict-plane one": (
                predict_url, (adapter, (control_url, op, adapt_body, {1}))),
            "a hostile client sends the worst bodies the limits allow": (all_url, (hostile, (all_url, rb, bodies))),
            "a stream client floods frames": (all_url, (flooder, (all_url, rb, frame))),
            f"a dashboard loops /users/{{id}}/similar and /dashboard/map ({a.people} people)": (
                all_url, (dashboard, (all_url, dash, people))),
            "the same dashboard on the control plane, the robot on the predict plane": (
                predict_url, (dashboard, (control_url, dash, people))),
        }  # fmt: skip
        results = {name: [] for name in conditions}
        rates = {name: [] for name in conditions}
        floors = []
        for _ in range(a.rounds):  # interleaved, so a slow spell of the machine hits every condition
            floors.append(floor(a.seconds))
            for name, (url, disturb) in conditions.items():
                stop.clear()
                count.value = 0
                proc = None
                if disturb is not None:
                    fn, args = disturb
                    extra = (stop, count, worst) if fn is hostile else (stop, count)
                    proc = multiprocessing.Process(target=disturbing, args=(fn, *args, *extra))
                    proc.start()
                    time.sleep(1)
                t, before = time.perf_counter(), count.value
                results[name].append(robot(url, rb, one, frame, a.requests, a.seconds))
                rates[name].append((count.value - before) / (time.perf_counter() - t))
                stop.set()
                if proc is not None:
                    proc.join(60)
                    assert proc.exitcode == 0, f"{name}: the disturbing client failed"
        # What one /adapt costs the thread that answers the robots, with no robot traffic at all.
        serving_cpu = {}
        for name, target, robot_side, body in (
            ("JSON, one `all` process", all_url, procs[0], adapt_body),
            ("binary, one `all` process", all_url, procs[0], binary_support("other", support)),
            ("binary, to the control plane (the predict plane's loop)", control_url, procs[1],
             binary_support("other", support)),
        ):  # fmt: skip
            stop.clear()
            count.value = 0
            proc = multiprocessing.Process(target=disturbing, args=(adapter, target, op, body, None, stop, count))
            proc.start()
            time.sleep(1)
            cpu, before = loop_thread_seconds(robot_side.pid), count.value
            time.sleep(a.seconds)
            serving_cpu[name] = (loop_thread_seconds(robot_side.pid) - cpu) / max(1, count.value - before)
            stop.set()
            proc.join(60)
    finally:
        for p in procs:
            p.terminate()
            p.wait()

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(
        f"command: python bench/bench_isolation.py --requests {a.requests} --seconds {a.seconds:g} "
        f"--people {a.people} --rounds {a.rounds}\n"
    )
    floor_late = float(np.mean(floors))
    print("| condition | disturbing requests/s | /predict p50 ms | p99 ms | max ms | p99 ÷ idle | "
          "1 kHz stream late % | late ÷ floor |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    floor_name = "the machine's floor: a loopback echo beside a computing process"
    print(f"| {floor_name} | | | | | | {100 * floor_late:.3f} % | 1.00 |")
    idle_p99 = np.percentile(np.concatenate([ms for ms, _, _ in results["idle"]]), 99)
    for name, runs in results.items():
        ms = np.concatenate([m for m, _, _ in runs])
        late = sum(n for _, n, _ in runs) / sum(t for _, _, t in runs)
        p99 = np.percentile(ms, 99)
        print(
            f"| {name} | {np.mean(rates[name]):,.0f} | {np.percentile(ms, 50):.3f} | {p99:.3f} | {ms.max():.1f} | "
            f"{p99 / idle_p99:.2f} | {100 * late:.3f} % | {late / floor_late if floor_late else float('inf'):.2f} |"
        )
    print("\n| /adapt, 1,000 samples, no robot traffic | CPU ms of the robots' serving thread an /adapt |\n|---|---:|")
    for name, seconds in serving_cpu.items():
        print(f"| {name} | {seconds * 1e3:.2f} |")
    print("\n| hostile body (robot key) | slowest answer ms |\n|---|---:|")
    for i, name in enumerate(bodies):
        print(f"| {name} | {worst[i]:.1f} |")


if __name__ == "__main__":
    main()

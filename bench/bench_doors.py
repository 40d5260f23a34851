"""The doors for robot software beside the service's own: a ROS 2 tick → prediction round trip
through `fastadapt ros` (its own process, as deployed) beside the binary stream it rides on and
/predict; and the Open Inference Protocol's infer (JSON and binary tensors) beside /predict and
/predict/batch. One connection, one row at a time, on loopback, the shipped models; DDS stays on
this machine (localhost discovery, shared memory only: clients/ros.py LOCALHOST_DDS).

    python bench/bench_doors.py [--messages 4000]
"""

import argparse
import json
import os
import platform
import queue
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from bench_service import RawClient, start  # noqa: E402
from bench_stream import RawWebSocket  # noqa: E402
from timing import timed  # noqa: E402

from clients.client import Client  # noqa: E402
from research.simulated import simulate_dataset  # noqa: E402


def infer_request(client: RawClient, row: dict, binary: bool) -> bytes:
    """A raw POST /v2/models/fastadapt/infer, as tritonclient writes it."""
    arrays = {k: np.asarray([v], "<f4") for k, v in row.items()}
    inputs, blobs = [], []
    for name, a in arrays.items():
        tensor = {"name": name, "shape": list(a.shape), "datatype": "FP32"}
        if binary:
            tensor["parameters"] = {"binary_data_size": a.nbytes}
            blobs.append(a.tobytes())
        else:
            tensor["data"] = a.ravel().tolist()
        inputs.append(tensor)
    head = json.dumps({"parameters": {"user_id": "s", "binary_data_output": binary}, "inputs": inputs}).encode()
    body = head + b"".join(blobs)
    extra = f"Inference-Header-Content-Length: {len(head)}\r\n" if binary else ""
    return (
        f"POST /v2/models/fastadapt/infer HTTP/1.1\r\nHost: {client.host}\r\n{client.auth}{extra}"
        f"Content-Length: {len(body)}\r\n\r\n"
    ).encode() + body


def ros_round_trips(url: str, key: str, row: dict, n: int) -> np.ndarray:
    """Milliseconds from publishing a tick to receiving its prediction, `fastadapt ros` in its own process."""
    import rclpy
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from sensor_msgs.msg import JointState

    from clients.ros import ANSWER_QOS, TICK_QOS

    names = [f"{g}.{i}" for g in ("state", "robot", "human") for i in range(len(row[g]))]
    values = [float(v) for g in ("state", "robot", "human") for v in row[g]]
    env = {**os.environ, "FASTADAPT_KEY": key}
    args = ["--ros-args", "-r", "__node:=bench_cell", "-p", f"url:={url}", "-p", "user_id:=s"]
    node_process = subprocess.Popen([sys.executable, "-m", "fastadapt", "ros", *args], env=env, cwd=ROOT)
    rclpy.init()
    cell = rclpy.create_node("bench_robot")
    ticks = cell.create_publisher(JointState, "/bench_cell/tick", TICK_QOS)
    answers: queue.SimpleQueue = queue.SimpleQueue()
    cell.create_subscription(PoseWithCovarianceStamped, "/bench_cell/prediction", answers.put, ANSWER_QOS)
    stamp = [0]

    def ask(patience_s: float = 5.0) -> bool:
        stamp[0] += 1
        msg = JointState(name=names, position=values)
        msg.header.stamp.sec = stamp[0]
        ticks.publish(msg)
        deadline = time.perf_counter() + patience_s
        while time.perf_counter() < deadline:
            rclpy.spin_once(cell, timeout_sec=0.01)
            while not answers.empty():
                if answers.get().header.stamp.sec == stamp[0]:
                    return True
        return False

    try:
        while not ask(1.0):  # until the node's process is up, discovered and connected
            assert node_process.poll() is None, "fastadapt ros ended"
        return timed(ask, n, warmup=min(500, n)) * 1e3
    finally:
        cell.destroy_node()
        rclpy.shutdown()
        node_process.terminate()
        try:
            node_process.wait(30)
        except subprocess.TimeoutExpired:
            node_process.kill()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--messages", type=int, default=4000)
    a = ap.parse_args()
    from clients.ros import LOCALHOST_DDS

    os.environ.update(LOCALHOST_DDS)
    os.environ.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 100))

    d = simulate_dataset(n_users=1, seed=123, trials=(8, 8))
    support = {k: getattr(d, k)[:1000].tolist() for k in ("state", "robot", "human", "next_human")}
    row = {k: getattr(d, k)[1500].tolist() for k in ("state", "robot", "human")}
    binary = np.concatenate([d.state[1500], d.robot[1500], d.human[1500]]).astype("<f4").tobytes()
    tmp = tempfile.mkdtemp()
    env = {"FASTADAPT_DATABASE_URL": f"sqlite:///{tmp}/doors.db", "FASTADAPT_STREAM_MAX_RATE_HZ": "1000000"}
    proc, url = start("sync_variant:app", env)
    keys = json.loads(Path(f"{tmp}/doors.keys.json").read_text())
    n = a.messages
    try:
        http = RawClient(url, keys["operator"])
        assert http.send(http.request("/adapt", json.dumps({"user_id": "s", "support": support}).encode()))[0] == 200
        robot = RawClient(url, keys["robot"])
        predict = robot.request("/predict", json.dumps({"user_id": "s", **row}).encode())
        batch_body = {"user_id": "s", **{k: [v] for k, v in row.items()}}
        batch = robot.request("/predict/batch", json.dumps(batch_body).encode())
        infer_json, infer_binary = infer_request(robot, row, False), infer_request(robot, row, True)
        for request in (predict, batch, infer_json, infer_binary):
            assert robot.send(request)[0] == 200
        ws = RawWebSocket(url, "/predict/stream?user_id=s", keys["robot"])
        frame = RawWebSocket.frame(binary, binary=True)
        library = Client(url, keys["robot"])
        stream = library.stream("s")
        lat: dict[str, list] = {}
        for _ in range(2):  # alternate, so a slow spell of the machine hits every way alike
            for name, ask in (
                ("HTTP /predict", lambda: robot.send(predict)),
                ("HTTP /predict/batch, one row", lambda: robot.send(batch)),
                ("protocol infer, JSON tensors", lambda: robot.send(infer_json)),
                ("protocol infer, binary tensors", lambda: robot.send(infer_binary)),
                ("stream, binary frames (a raw socket)", lambda: ws.ask(frame)),
                ("stream, binary frames (the client library, as the ROS node)", lambda: stream.predict(**row)),
            ):
                lat.setdefault(name, []).append(timed(ask, n // 2, warmup=min(500, n // 2)) * 1e3)
        stream.close()
        library.close()
        ws.close()
        lat["ROS 2 tick → prediction (fastadapt ros, its own process)"] = [ros_round_trips(url, keys["robot"], row, n)]
    finally:
        proc.terminate()
        proc.wait()
    lat = {k: np.concatenate(v) for k, v in lat.items()}

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"command: python bench/bench_doors.py --messages {n}\n")
    print("| one connection, one row at a time | p50 ms | p99 ms | max ms | answers/s |")
    print("|---|---:|---:|---:|---:|")
    for name, ms in lat.items():
        p50, p99 = np.percentile(ms, 50), np.percentile(ms, 99)
        print(f"| {name} | {p50:.3f} | {p99:.3f} | {ms.max():.2f} | {1e3 / ms.mean():,.0f} |")
    rate = {k: 1 / v.mean() for k, v in lat.items()}
    ros = np.percentile(lat["ROS 2 tick → prediction (fastadapt ros, its own process)"], 50)
    own = np.percentile(lat["stream, binary frames (the client library, as the ROS node)"], 50)
    print(f"\nROS 2 adds to the stream's own p50: {ros - own:+.3f} ms (goal ≤ 0.3)")
    share = rate["protocol infer, binary tensors"] / rate["HTTP /predict"]
    print(f"protocol infer (binary tensors) throughput / /predict's: {share:.2f} (goal ≥ 0.90)")


if __name__ == "__main__":
    main()

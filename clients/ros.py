"""`fastadapt ros`: a ROS 2 node for one robot cell, a client of a running service through the
client library's stream (keys, roles, provenance and limits stay the service's). docs/ROS2.md has
its topics, types, parameters and QoS.

Each tick (`sensor_msgs/JointState`, one named entry per number of the data contract: `state.0` …,
`robot.0` …, `human.0` …) is one stream message; its prediction goes out stamped with the tick's
time as a `geometry_msgs/PoseWithCovarianceStamped`, the region as the covariance. A plan
(`nav_msgs/Path`, the reference of the next T steps; the gains are parameters) makes the next
tick a forecast message, and the forecast goes out as a `nav_msgs/Path`, each step's region as a
variance (`std_msgs/Float64MultiArray`). While the service is
away the node publishes no prediction, says so on its status topic and reconnects.
"""

import json
import math
import os
import re
import time

import numpy as np
import rclpy
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Path
from rcl_interfaces.msg import ParameterDescriptor, ParameterType, SetParametersResult
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String

from clients.client import Client, Forecast, Plan, Stream, Timeouts
from clients.errors import FastadaptError, StreamClosed

GROUPS = ("state", "robot", "human")
ENTRY = re.compile(r"(state|robot|human)\.(\d+)")
# A control loop wants the newest tick, never a queue of old ones; an answer that is not taken is
# replaced by the next one. Best effort in, reliable out: compatible with either kind of peer.
TICK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
ANSWER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE)
# The status is kept for a node that subscribes later (as a latched topic was).
STATUS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
# DDS kept on this machine, as the tests and benchmarks run every ROS 2 process: discovery on
# localhost only, and Fast DDS's shared-memory transport alone (no UDP). A deployment sets its own.
LOCALHOST_DDS = {
    "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
    "FASTDDS_BUILTIN_TRANSPORTS": "SHM",
    "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
}
UNKNOWN = 1e9  # the variance of what a prediction does not say (z, rotations): not predicted
COVARIANCE = np.diag([0.0, 0.0, UNKNOWN, UNKNOWN, UNKNOWN, UNKNOWN]).ravel()  # (x, y, z, rotations), row-major
PARAMETERS = ("url", "key", "user_id", "frame_id", "binary", "stiffness", "damping", "force_limit")
RETRY_S = (0.1, 2.0)  # reconnection back-off: first wait, longest wait


def variance_of(radius: float, level: float) -> float:
    """The variance of the isotropic 2-D Gaussian whose disc of `radius` holds `level` of it:
    P(|e| ≤ r) = 1 − exp(−r² / 2σ²)."""
    return radius**2 / (-2.0 * math.log1p(-level))


class Layout:
    """Where each named entry of a tick goes in the stream's row (state, robot, human), learned from
    the first tick's names and kept while they stay the same."""

    def __init__(self, names: list[str]):
        found = {}
        for i, name in enumerate(names):
            m = ENTRY.fullmatch(name)
            if m is None or (m[1], int(m[2])) in found:
                raise ValueError(f"tick entry {name!r}: names are state.N, robot.N, human.N, each once")
            found[(m[1], int(m[2]))] = i
        self.names = list(names)
        self.widths = {g: sum(1 for k in found if k[0] == g) for g in GROUPS}
        if any(w == 0 or any((g, j) not in found for j in range(w)) for g, w in self.widths.items()):
            raise ValueError(f"tick names need state.0…, robot.0…, human.0… without gaps; got {self.widths}")
        self.order = np.array([found[(g, j)] for g in GROUPS for j in range(self.widths[g])])

    def split(self, values) -> tuple[np.ndarray, ...]:
        row = np.asarray(values, np.float32)[self.order]
        a, b = self.widths["state"], self.widths["state"] + self.widths["robot"]
        return row[:a], row[a:b], row[b:]


class FastadaptNode(Node):
    def __init__(self, name: str = "fastadapt", **kwargs):
        super().__init__(name, **kwargs)
        text = ParameterDescriptor(type=ParameterType.PARAMETER_STRING)
        self.declare_parameter("url", os.environ.get("FASTADAPT_URL", "http://127.0.0.1:8000"), text)
        self.declare_parameter(
            "key",
            os.environ.get("FASTADAPT_KEY", ""),
            ParameterDescriptor(type=ParameterType.PARAMETER_STRING, read_only=True),
        )
        self.declare_parameter("user_id", "", text)
        self.declare_parameter("frame_id", "table", text)
        self.declare_parameter("binary", True)
        for gain in ("stiffness", "damping", "force_limit"):
            self.declare_parameter(gain, 0.0)
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._take_parameters)
        self.p = {name: self.get_parameter(name).value for name in PARAMETERS}  # read once a change, not a tick
        self.prediction = self.create_publisher(PoseWithCovarianceStamped, "~/prediction", ANSWER_QOS)
        self.forecast = self.create_publisher(Path, "~/forecast", ANSWER_QOS)
        self.forecast_variance = self.create_publisher(Float64MultiArray, "~/forecast_variance", ANSWER_QOS)
        self.status = self.create_publisher(String, "~/status", STATUS_QOS)
        self.create_subscription(JointState, "~/tick", self._tick, TICK_QOS)
        self.create_subscription(Path, "~/plan", self._plan, TICK_QOS)
        self.client: Client | None = None
        self.stream: Stream | None = None
        self.layout: Layout | None = None
        self.plan: Path | None = None
        self.retry_at, self.wait_s = 0.0, RETRY_S[0]
        self.last_status: tuple | None = None
        self._say("starting")

    def _check_parameters(self, params) -> SetParametersResult:
        for p in params:
            if p.name == "user_id" and not re.fullmatch(r"[A-Za-z0-9_.@-]{0,128}", p.value or ""):
                return SetParametersResult(successful=False, reason="user_id: 1 to 128 of A-Z a-z 0-9 _ . @ -")
            if p.name in ("stiffness", "damping", "force_limit") and not 0 <= float(p.value) <= 1e6:
                return SetParametersResult(successful=False, reason=f"{p.name}: 0 to 1e6")
        return SetParametersResult(successful=True)

    def _take_parameters(self, params) -> None:
        """A new person (or service) takes effect at the next tick: the stream is reopened."""
        self.p.update({p.name: p.value for p in params if p.name in self.p})
        if any(p.name in ("url", "user_id", "binary") for p in params):
            self._close()
            self.retry_at, self.wait_s = 0.0, RETRY_S[0]

    def _plan(self, msg: Path) -> None:
        self.plan = msg  # the next tick asks for its forecast

    def _tick(self, msg: JointState) -> None:
        try:
            if self.layout is None or list(msg.name) != self.layout.names:
                self.layout = Layout(list(msg.name))
            state, robot, human = self.layout.split(msg.position)
        except (ValueError, IndexError) as e:
            return self._say("bad_tick", str(e)[:200])
        if not self.p["user_id"]:
            return self._say("no_person", "set the parameter user_id")
        if self.stream is None and not self._open():
            return
        stream, plan, self.plan = self.stream, self.plan, None
        assert stream is not None  # opened above
        try:
            forecast: Forecast | None = None
            if plan is None:
                answer = stream.predict(state, robot, human)
            else:
                answer, forecast = stream.forecast(state, robot, human, plan=self._plan_of(plan))
        except FastadaptError as e:  # the service refused this row (or its plan): the stream stays open
            return self._say("refused", e.message or e.code)
        except (StreamClosed, OSError, TimeoutError) as e:
            self._close()
            return self._away(e)
        self._publish(msg.header, answer, forecast, plan)
        self._say("serving", embedding_version=answer.embedding_version, model_version=answer.model_version)

    def _plan_of(self, plan: Path) -> Plan:
        reference = [[p.pose.position.x, p.pose.position.y] for p in plan.poses]
        return Plan(reference, self.p["stiffness"], self.p["damping"], self.p["force_limit"])

    def _open(self) -> bool:
        if time.monotonic() < self.retry_at:
            return False
        try:
            self.client = Client(self.p["url"], self.p["key"], Timeouts(connect=1.0, predict=1.0))
            self.stream = self.client.stream(self.p["user_id"], binary=self.p["binary"])
        except FastadaptError as e:  # a refused handshake: a bad key, an unknown person
            self._close()
            self._backoff()
            self._say("refused", e.message or e.code)
            return False
        except OSError as e:
            self._close()
            self._away(e)
            return False
        self.wait_s = RETRY_S[0]
        return True

    def _away(self, e: Exception) -> None:
        self._backoff()
        self._say("unavailable", f"{type(e).__name__}: {str(e)[:200]}; reconnecting")

    def _backoff(self) -> None:
        self.retry_at = time.monotonic() + self.wait_s
        self.wait_s = min(2 * self.wait_s, RETRY_S[1])

    def _close(self) -> None:
        for closing in (self.stream, self.client):
            if closing is not None:
                try:
                    closing.close()
                except Exception:  # noqa: BLE001  closing a connection that is already gone
                    pass
        self.stream = self.client = None

    def _publish(self, header, answer, forecast, plan: Path | None) -> None:
        out = PoseWithCovarianceStamped()
        out.header.stamp, out.header.frame_id = header.stamp, self.p["frame_id"]
        out.pose.pose.position.x, out.pose.pose.position.y = (float(v) for v in answer.next_human[:2])
        out.pose.pose.orientation.w = 1.0
        cov = COVARIANCE.copy()  # a float64 array: the message takes it without checking each number
        if answer.region is None:
            cov[0] = -1.0  # as sensor_msgs has it: the covariance is not known
        else:
            cov[0] = cov[7] = variance_of(answer.region.radius, answer.region.level)
        out.pose.covariance = cov
        self.prediction.publish(out)
        if forecast is None or plan is None:
            return
        path = Path()
        path.header.stamp, path.header.frame_id = header.stamp, out.header.frame_id
        for step, (x, y) in zip(plan.poses, forecast.positions, strict=True):
            pose = PoseStamped()
            pose.header.stamp, pose.header.frame_id = step.header.stamp, out.header.frame_id
            pose.pose.position.x, pose.pose.position.y, pose.pose.orientation.w = float(x), float(y), 1.0
            path.poses.append(pose)
        self.forecast.publish(path)
        # Each step's region as the variance of x and of y, as the prediction's covariance has it
        # (−1 where the model that forecast has none). Published after the path it belongs to.
        region = forecast.region
        unknown = [-1.0] * len(path.poses)
        variances = [variance_of(r, region["level"]) for r in region["radius"]] if region else unknown
        self.forecast_variance.publish(Float64MultiArray(data=variances))

    def _say(self, state: str, detail: str = "", **more) -> None:
        """Publish the status where it changed (not every tick)."""
        key = (state, detail, self.p["user_id"], self.p["url"], *more.values())
        if key == self.last_status:
            return
        self.last_status = key
        status = {"state": state, "user_id": self.p["user_id"], "url": self.p["url"], **more}
        if detail:
            status["detail"] = detail
        self.status.publish(String(data=json.dumps(status)))

    def destroy_node(self):
        self._close()
        return super().destroy_node()


def main(ros_args: list[str]) -> int:
    """Run the node until interrupted; ROS arguments (`--ros-args -p user_id:=alice ...`) as ROS takes them."""
    rclpy.init(args=["fastadapt", *ros_args])
    node = FastadaptNode()
    try:
        # SIGINT and SIGTERM end the context (rclpy's handlers). A wait that missed its wake-up would
        # block on: each spin has a timeout, so the loop sees the context ended within 0.1 s.
        while rclpy.ok():
            rclpy.spin_once(node, timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0

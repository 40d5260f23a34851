"""The ROS 2 node (`fastadapt ros`, clients/ros.py) with real rclpy nodes on this machine's DDS
(localhost discovery, shared memory only) against a real server: a robot cell's node publishes a
simulated person's ticks and a plan and receives predictions equal to /predict's and forecasts
equal to /predict/horizon's; the person changed by a parameter changes the answers; a stopped
service gives a status and no stale predictions, and the node reconnects."""

import json
import os
import queue
import threading

import numpy as np
import pytest

from clients.client import Client, Plan
from tests.service.live import free_port, live_server

pytestmark = pytest.mark.full  # a live server, restarted, and DDS

rclpy = pytest.importorskip("rclpy")  # the ros extra (make setup installs it)
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped  # noqa: E402
from nav_msgs.msg import Path  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray, String  # noqa: E402

from clients.ros import ANSWER_QOS, LOCALHOST_DDS, STATUS_QOS, TICK_QOS, FastadaptNode, variance_of  # noqa: E402

WAIT_S = 60  # a ceiling for an event, for a slow machine
NAMES = [f"state.{i}" for i in range(12)] + ["robot.0", "robot.1", "human.0", "human.1"]
SETTINGS = {"online": False, "stream_max_rate_hz": 1e6}  # the stream answers as /predict with `recent`


@pytest.fixture(scope="module")
def server(trained, calibrated_window, trained_horizon, planned_dataset, tmp_path_factory):
    db = f"sqlite:///{tmp_path_factory.mktemp('ros_db') / 's.db'}"
    settings = dict(
        checkpoint=trained,
        window_checkpoint=str(calibrated_window),
        horizon_checkpoint=str(trained_horizon),
        database_url=db,
        port=free_port(),
        **SETTINGS,
    )
    with live_server(**settings) as (url, keys), Client(url, keys["operator"]) as operator:
        d = planned_dataset
        for person, user in (("p1", 1), ("p2", 2)):
            rows = np.flatnonzero((d.user == user) & (d.episode < 2))
            arrays = (d.state[rows], d.robot[rows], d.human[rows], d.next_human[rows])
            operator.adapt(person, *arrays, episode=d.episode[rows])
        yield settings, url, keys


class Cell:
    """The robot cell's side: a node that publishes ticks and plans and collects what comes back."""

    def __init__(self, node):
        self.node = node
        self.ticks = node.create_publisher(JointState, "/fastadapt/tick", TICK_QOS)
        self.plans = node.create_publisher(Path, "/fastadapt/plan", TICK_QOS)
        self.predictions, self.forecasts, self.statuses = queue.Queue(), queue.Queue(), queue.Queue()
        node.create_subscription(PoseWithCovarianceStamped, "/fastadapt/prediction", self.predictions.put, ANSWER_QOS)
        node.create_subscription(Path, "/fastadapt/forecast", self.forecasts.put, ANSWER_QOS)
        self.variances = queue.Queue()
        node.create_subscription(Float64MultiArray, "/fastadapt/forecast_variance", self.variances.put, ANSWER_QOS)
        node.create_subscription(
            String, "/fastadapt/status", lambda m: self.statuses.put(json.loads(m.data)), STATUS_QOS
        )

    def tick(self, stamp: int, state, robot, human) -> JointState:
        msg = JointState(name=NAMES, position=[float(v) for v in (*state, *robot, *human)])
        msg.header.stamp.sec = stamp
        self.ticks.publish(msg)
        return msg

    def answer(self, stamp: int) -> PoseWithCovarianceStamped:
        while True:
            msg = self.predictions.get(timeout=WAIT_S)
            if msg.header.stamp.sec == stamp:
                return msg

    def status(self, state: str) -> dict:
        while True:
            s = self.statuses.get(timeout=WAIT_S)
            if s["state"] == state:
                return s


@pytest.fixture(scope="module")
def ros(server):
    _, url, keys = server
    saved = {k: os.environ.get(k) for k in LOCALHOST_DDS}
    os.environ.update(LOCALHOST_DDS, ROS_DOMAIN_ID=str(os.getpid() % 100))  # apart from other test processes
    context = rclpy.Context()
    rclpy.init(context=context)
    params = [Parameter("url", value=url), Parameter("key", value=keys["robot"]), Parameter("user_id", value="p1")]
    node = FastadaptNode(context=context, parameter_overrides=params)
    cell = Cell(rclpy.create_node("cell", context=context))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(cell.node)
    spinning = threading.Thread(target=executor.spin, daemon=True)
    spinning.start()
    _until(lambda: cell.ticks.get_subscription_count() and node.prediction.get_subscription_count())
    yield node, cell
    executor.shutdown()
    node.destroy_node()
    cell.node.destroy_node()
    rclpy.shutdown(context=context)
    spinning.join(WAIT_S)
    for k, v in saved.items():
        os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)


def _until(condition):
    import time

    deadline = time.monotonic() + WAIT_S
    while not condition():
        assert time.monotonic() < deadline, "DDS discovery did not happen"
        time.sleep(0.01)


def _person(node, user_id: str) -> None:
    """A new person (and a new stream: the window starts again) from the next tick on."""
    assert node.set_parameters([Parameter("user_id", value=user_id)])[0].successful


def _episode(d, user, episode, n):
    return np.flatnonzero((d.user == user) & (d.episode == episode))[:n]


def test_ticks_get_predictions_equal_to_predict_with_a_region_as_covariance(server, ros, planned_dataset):
    _, url, keys = server
    node, cell = ros
    d = planned_dataset
    _person(node, "p1")
    q = _episode(d, 1, 3, 15)
    with Client(url, keys["robot"]) as robot:
        for k, i in enumerate(q):
            cell.tick(100 + k, d.state[i], d.robot[i], d.human[i])
            got = cell.answer(100 + k)
            before = q[max(0, k - 9) : k]
            want = robot.predict(
                "p1", d.state[i], d.robot[i], d.human[i], recent=(d.state[before], d.robot[before], d.human[before])
            )
            p = got.pose.pose.position
            np.testing.assert_allclose([p.x, p.y], want.next_human, rtol=1e-5, atol=1e-6)
            cov = np.reshape(got.pose.covariance, (6, 6))
            assert cov[0, 0] == cov[1, 1] > 0 and cov[0, 1] == 0 and got.header.frame_id == "table"
    assert variance_of(2.0, 0.9) == pytest.approx(4.0 / (2 * np.log(10)))
    serving = cell.status("serving")
    assert serving["user_id"] == "p1" and serving["model_version"] == want.model_version


def test_a_plan_gets_the_forecast_of_predict_horizon(server, ros, planned_dataset):
    _, url, keys = server
    node, cell = ros
    d = planned_dataset
    _person(node, "p1")
    start = np.flatnonzero((d.user == 1) & (d.episode == 3) & (d.plan_step == 0))[0]
    before = np.arange(start - 5, start)
    for k, i in enumerate(before):
        cell.tick(200 + k, d.state[i], d.robot[i], d.human[i])
        cell.answer(200 + k)
    gains = d.guide_gains[start]
    assert node.set_parameters(
        [Parameter(n, value=float(g)) for n, g in zip(("stiffness", "damping", "force_limit"), gains, strict=True)]
    )
    reference = d.reference[start : start + 12]
    plan = Path(poses=[PoseStamped() for _ in reference])
    for step, pose in enumerate(plan.poses):
        pose.pose.position.x, pose.pose.position.y = (float(v) for v in reference[step])
        pose.header.stamp.sec = 300 + step
    cell.plans.publish(plan)
    _until(lambda: node.plan is not None)
    cell.tick(299, d.state[start], d.robot[start], d.human[start])
    cell.answer(299)
    forecast = cell.forecasts.get(timeout=WAIT_S)
    got = np.array([[p.pose.position.x, p.pose.position.y] for p in forecast.poses])
    with Client(url, keys["robot"]) as robot:
        recent = (d.state[before], d.robot[before], d.human[before])
        want = robot.predict_horizon(
            "p1", d.state[start], d.robot[start], d.human[start], plan=Plan(reference, *gains), recent=recent
        )
    np.testing.assert_allclose(got, want.positions, rtol=1e-5, atol=1e-5)
    assert [p.header.stamp.sec for p in forecast.poses] == list(range(300, 312))
    # The region of each step, as the variance the prediction's covariance holds.
    variances = cell.variances.get(timeout=WAIT_S).data
    level = want.region["level"]
    np.testing.assert_allclose(variances, [variance_of(r, level) for r in want.region["radius"]], rtol=1e-5)


def test_the_person_is_a_parameter_changed_while_it_runs(server, ros, planned_dataset):
    node, cell = ros
    d = planned_dataset
    i = _episode(d, 1, 4, 1)[0]
    answers = {}
    for k, person in enumerate(("p1", "p2")):
        _person(node, person)
        cell.tick(400 + k, d.state[i], d.robot[i], d.human[i])
        answers[person] = cell.answer(400 + k).pose.pose.position
    assert (answers["p1"].x, answers["p1"].y) != (answers["p2"].x, answers["p2"].y)
    assert not node.set_parameters([Parameter("user_id", value="no way/")])[0].successful


def test_a_stopped_service_gives_a_status_not_stale_predictions_and_the_node_reconnects(server, ros, planned_dataset):
    settings, url, keys = server
    node, cell = ros
    d = planned_dataset
    i = _episode(d, 2, 4, 1)[0]
    row = (d.state[i], d.robot[i], d.human[i])
    other = {**settings, "port": free_port()}  # a second server on the same store, stopped and started again
    with live_server(**other) as (there, _):
        assert node.set_parameters([Parameter("url", value=there), Parameter("user_id", value="p2")])
        cell.tick(500, *row)
        cell.answer(500)
    cell.tick(501, *row)
    away = cell.status("unavailable")
    assert "reconnecting" in away["detail"] and away["url"] == there
    stamps = []
    while not cell.predictions.empty():
        stamps.append(cell.predictions.get().header.stamp.sec)
    assert 501 not in stamps  # nothing published for a tick the service did not answer
    with live_server(**other):
        stamp = 502
        while True:  # the node retries with back-off (at most 2 s): tick until it answers again
            cell.tick(stamp, *row)
            try:
                msg = cell.predictions.get(timeout=1)
            except queue.Empty:
                stamp += 1
                assert stamp < 502 + WAIT_S, "the node did not reconnect"
                continue
            assert msg.header.stamp.sec == stamp
            break
        assert cell.status("serving")["url"] == there
    assert node.set_parameters([Parameter("url", value=url)])


def test_fastadapt_ros_runs_the_node_as_its_own_process(server, ros, planned_dataset):
    import subprocess
    import sys

    _, url, keys = server
    _, cell = ros
    d = planned_dataset
    env = {**os.environ, "FASTADAPT_KEY": keys["robot"]}  # LOCALHOST_DDS and the domain: set by `ros`
    args = ["--ros-args", "-r", "__node:=cell_cli", "-p", f"url:={url}", "-p", "user_id:=p1"]
    process = subprocess.Popen([sys.executable, "-m", "fastadapt", "ros", *args], env=env)
    try:
        ticks = cell.node.create_publisher(JointState, "/cell_cli/tick", TICK_QOS)
        answers = queue.Queue()
        cell.node.create_subscription(PoseWithCovarianceStamped, "/cell_cli/prediction", answers.put, ANSWER_QOS)
        i = _episode(d, 1, 4, 1)[0]
        with Client(url, keys["robot"]) as robot:
            want = robot.predict("p1", d.state[i], d.robot[i], d.human[i], recent=([], [], []))
        _until(lambda: ticks.get_subscription_count())
        while True:  # a tick the process was not yet subscribed for is not answered: send until one is
            msg = JointState(name=NAMES, position=[float(v) for v in (*d.state[i], *d.robot[i], *d.human[i])])
            ticks.publish(msg)
            try:
                got = answers.get(timeout=1)
                break
            except queue.Empty:
                assert process.poll() is None, "fastadapt ros ended"
        np.testing.assert_allclose([got.pose.pose.position.x, got.pose.pose.position.y], want.next_human, rtol=1e-5)
    finally:
        process.terminate()
        process.wait(WAIT_S)

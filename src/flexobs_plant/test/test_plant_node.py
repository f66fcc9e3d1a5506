"""Plant node in-process (own rclpy context and DDS domain, bounded waits).

Bad parameters are rejected at construction with a message naming them (before the
simulation process starts); a short run publishes every topic with one stamp per sample; a
wrong-size torque command is rejected and counted while the node keeps publishing.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from flexobs_msgs.msg import CurvatureArray, FlexState
from flexobs_plant.plant_node import PARAMS, PlantNode
from flexobs_ros.params import ParameterError
from flexobs_ros.testing import overrides, rclpy_context

DOMAIN = 150 + os.getpid() % 50
WAIT_S = 90.0   # generous: spawning the simulation process takes seconds on a loaded machine


@pytest.fixture
def ctx():
    with rclpy_context(DOMAIN) as c:
        yield c


BE = QoSProfile(depth=500, reliability=ReliabilityPolicy.BEST_EFFORT)
REL = QoSProfile(depth=500, reliability=ReliabilityPolicy.RELIABLE)


def executor(ctx, *nodes) -> SingleThreadedExecutor:
    ex = SingleThreadedExecutor(context=ctx)
    for n in nodes:
        ex.add_node(n)
    return ex


def make(ctx, **params):
    return PlantNode(context=ctx, parameter_overrides=overrides(params))


@pytest.mark.parametrize("name, value", [
    ("payload_factor", -1.0), ("payload_factor", math.nan), ("adc_bits", 2), ("input_mode", "magic"),
    ("end_mode", "loop"), ("publish_rate", 300.0), ("integration_step", 0.5), ("seed", -3),
    ("mechanism", "/nonexistent/mechanism.yaml"), ("duration", -1.0), ("payload_factor", "heavy"),
])
def test_bad_parameter_rejected_naming_it(ctx, name, value):
    with pytest.raises(ParameterError) as e:
        make(ctx, **{name: value})
    assert f"'{name}'" in str(e.value)
    assert e.value.name == name


def test_bad_parameter_exits_non_zero_with_its_name():
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN))
    r = subprocess.run([sys.executable, "-m", "flexobs_plant.plant_node", "--ros-args", "-p",
                        "adc_range:=-5.0"], capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 2, r.stderr
    assert "adc_range" in r.stderr and "Traceback" not in r.stderr


def test_every_parameter_documented_in_the_shipped_yaml():
    from pathlib import Path

    import yaml
    f = Path(__file__).resolve().parents[1] / "config" / "plant.yaml"
    shipped = yaml.safe_load(f.read_text())["/**"]["ros__parameters"]
    assert set(shipped) == {s.name for s in PARAMS}
    for s in PARAMS:
        assert shipped[s.name] == pytest.approx(s.default) if isinstance(s.default, float) \
            else shipped[s.name] == s.default, s.name
        assert s.description


def test_run_publishes_every_topic_with_one_stamp_per_sample(ctx):
    node = make(ctx, duration=0.4, wait_for_subscribers=1, wait_timeout=WAIT_S)
    _, got = _run_collect(ctx, node)
    n = 201   # samples 0..200 of 0.4 s at 500 Hz
    assert node.n_published == n
    stamp = lambda m: m.header.stamp.sec * 10**9 + m.header.stamp.nanosec  # noqa: E731
    truth = [stamp(m) for m in got["truth"]]
    assert len(truth) == n
    assert all(b - a == 2_000_000 for a, b in zip(truth, truth[1:], strict=False))
    for k in ("angles", "curv", "torque", "tip"):
        s = [stamp(m) for m in got[k]]
        assert len(s) >= 0.9 * n and set(s) <= set(truth), k
    a, c, t, tr = got["angles"][0], got["curv"][0], got["torque"][0], got["truth"][0]
    assert list(a.name) == ["q1", "q2", "q3"] and len(a.position) == 3
    assert list(c.names) == ["gamma1", "gamma2", "gamma4"] and len(c.curvature) == 3
    assert list(t.name) == ["T1", "T2", "T3"] and len(t.effort) == 3
    assert tr.header.frame_id == "world" and len(tr.p) == len(tr.p_names) == 30
    assert list(tr.q_names) == ["q1", "q2", "q3"] and len(tr.tip_elastic) == 2
    # measured angles are the true ones + Table-3 noise
    assert abs(a.position[0] - tr.q[0]) < 0.05


def test_wrong_size_command_rejected_node_alive(ctx):
    node = make(ctx, input_mode="external", wait_for_subscribers=0)
    pubnode = rclpy.create_node("plant_test_cmd", context=ctx)
    pub = pubnode.create_publisher(Float64MultiArray, "/flexobs/torque_commands", 10)
    ex = executor(ctx, node, pubnode)
    node.start()
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < WAIT_S and not (node.commands_rejected >= 1
                                                      and node.commands_accepted >= 1):
            # one at a time: the command subscription keeps only the latest (depth 1)
            for data in ([1.0, 2.0], [0.0, math.nan, 0.0]):
                pub.publish(Float64MultiArray(data=data))
                for _ in range(5):
                    ex.spin_once(timeout_sec=0.02)
        n0 = node.n_published
        t1 = time.monotonic()
        while time.monotonic() - t1 < 0.5:
            ex.spin_once(timeout_sec=0.02)
    finally:
        node.stop()
        ex.shutdown()
        pubnode.destroy_node()
        node.destroy_node()
    assert node.commands_rejected >= 1 and node.commands_accepted >= 1
    assert node.failed is None and node.n_published > n0 > 0   # still publishing


def test_external_input_waits_for_the_commander(ctx):
    """input_mode external + wait_for_subscribers: with the measurement subscribers matched but
    no command publisher, the clock does not start (a sample before the commander is there
    would go unanswered); once a commander appears, the plant publishes."""
    node = make(ctx, input_mode="external", wait_for_subscribers=1, wait_timeout=WAIT_S,
                duration=0.2)
    sub = rclpy.create_node("plant_test_meas", context=ctx)
    got = []
    sub.create_subscription(JointState, "/flexobs/joint_angles", got.append, BE)
    sub.create_subscription(CurvatureArray, "/flexobs/curvatures", lambda m: None, BE)
    sub.create_subscription(JointState, "/flexobs/measured_torques", lambda m: None, BE)
    ex = executor(ctx, node, sub)
    nodes = [None]
    node.start()
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 3.0:       # subscribers matched within this, commander not
            ex.spin_once(timeout_sec=0.05)
        assert node.n_published == 0 and not got and not node.finished.is_set()
        assert node.pub_angles.get_subscription_count() >= 1
        pubnode = nodes[0] = rclpy.create_node("plant_test_commander", context=ctx)
        pubnode.create_publisher(Float64MultiArray, "/flexobs/torque_commands", 10)
        ex.add_node(pubnode)
        t0 = time.monotonic()
        while not node.finished.is_set() and time.monotonic() - t0 < WAIT_S:
            ex.spin_once(timeout_sec=0.05)
        assert node.finished.is_set() and node.failed is None
        assert node.n_published == 101 and got
    finally:
        node.stop()
        ex.shutdown()
        sub.destroy_node()
        if nodes[0] is not None:
            nodes[0].destroy_node()
        node.destroy_node()


def _diag_values(arr) -> tuple[int, str, dict]:
    d = next(d for d in arr.status if d.name.endswith(": simulation"))
    return d.level[0] if isinstance(d.level, bytes) else int(d.level), d.message, \
        {kv.key: kv.value for kv in d.values}


@pytest.mark.parametrize("command", [[1e6, 1e6, -1e6], [1e308, 1e308, -1e308]])
def test_huge_commands_saturate_and_a_failed_simulation_is_held(ctx, command):
    """External mode, torques far beyond the drives: they are applied clipped at the mechanism's
    limits (20, 20, 2 N m) and counted; held at the limits the five-bar still leaves its
    assembly branch (~0.2 s of simulated time): the node stays up, reports the failure (time,
    cause) in /diagnostics and keeps publishing the held state."""
    from diagnostic_msgs.msg import DiagnosticArray
    node = make(ctx, input_mode="external", wait_for_subscribers=0)
    t = rclpy.create_node("plant_test_huge", context=ctx)
    pub = t.create_publisher(Float64MultiArray, "/flexobs/torque_commands", 10)
    diag, applied, truth = [], [], []
    t.create_subscription(DiagnosticArray, "/diagnostics", diag.append, 10)
    t.create_subscription(JointState, "/flexobs/applied_torques", applied.append, BE)
    t.create_subscription(FlexState, "/flexobs/truth", truth.append, REL)
    ex = executor(ctx, node, t)
    node.start()
    t0 = time.monotonic()
    try:
        errors = lambda: [v for v in map(_diag_values, diag) if v[0] == 2]  # noqa: E731 - ERROR
        t_pub = 0.0
        while time.monotonic() - t0 < WAIT_S and not (errors() and node.sim_failure):
            if time.monotonic() - t_pub >= 2e-3:   # at the sample rate, as a controller would:
                t_pub = time.monotonic()           # a busy loop of publishes holds the GIL from
                pub.publish(Float64MultiArray(data=command))   # the node's loop thread
            ex.spin_once(timeout_sec=0.002)
        n0 = node.n_published
        t1 = time.monotonic()
        while time.monotonic() - t1 < 0.5:        # still publishing after the failure
            ex.spin_once(timeout_sec=0.02)
        alive = not node.finished.is_set()
    finally:
        node.stop()
        ex.shutdown()
        t.destroy_node()
        node.destroy_node()
    assert node.failed is None and alive
    assert node.n_published > n0 > 0
    assert errors(), f"no ERROR status in {len(diag)} diagnostics"
    level, message, values = errors()[-1]
    assert message.startswith("simulation failed at t=") and "KinematicsError" in message, message
    assert "holding the state of t=" in message and values["simulation_failed"] == "true"
    assert float(values["saturated_T1"]) > 50 and float(values["saturated_T3"]) > 50
    assert values["torque_limit_T1_nm"] == "20" and values["torque_limit_T3_nm"] == "2"
    assert values["rejected_nonfinite_T1"] == "0"
    saturated = [list(m.effort) for m in applied if any(m.effort)]
    assert saturated and all(e == [20.0, 20.0, -2.0] for e in saturated), saturated[:3]
    # the held state: the last truth messages (after the failure) are all the same state
    tail = [list(m.p) + list(m.p_dot) for m in truth[-10:]]
    assert len(tail) == 10 and all(x == tail[0] for x in tail)


def test_on_failure_exit_stops_with_code_2_and_the_message():
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN))
    proc = subprocess.Popen([sys.executable, "-m", "flexobs_plant.plant_node", "--ros-args", "-p",
                             "input_mode:=external", "-p", "on_failure:=exit", "-p", "publish_truth:=false"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    c = rclpy.Context()
    rclpy.init(context=c, domain_id=DOMAIN)
    n = rclpy.create_node("plant_test_exit", context=c)
    pub = n.create_publisher(Float64MultiArray, "/flexobs/torque_commands", 10)
    try:
        t0 = time.monotonic()
        while proc.poll() is None and time.monotonic() - t0 < WAIT_S:
            pub.publish(Float64MultiArray(data=[1e6, 1e6, 1e6]))
            time.sleep(0.005)
    finally:
        if proc.poll() is None:
            proc.kill()
        out, err = proc.communicate(timeout=30)
        n.destroy_node()
        rclpy.try_shutdown(context=c)
    assert proc.returncode == 2, err[-2000:]
    assert "simulation failed at t=" in err and "on_failure 'exit'" in err and "Traceback" not in err, err[-2000:]


# ---------------------------------------------------------------------- sensor profiles (#17)
PROFILE_DOMAIN = 70 + os.getpid() % 10   # the range given to the sensor-profile work: 70..79


@pytest.fixture
def pctx():
    with rclpy_context(PROFILE_DOMAIN) as c:
        yield c


def _run_collect(ctx, node, seconds_after=1.0):
    sub = rclpy.create_node("plant_profile_sub", context=ctx)
    got = {t: [] for t in ("angles", "curv", "torque", "applied", "truth", "tip")}
    sub.create_subscription(JointState, "/flexobs/joint_angles", got["angles"].append, BE)
    sub.create_subscription(CurvatureArray, "/flexobs/curvatures", got["curv"].append, BE)
    sub.create_subscription(JointState, "/flexobs/measured_torques", got["torque"].append, BE)
    sub.create_subscription(JointState, "/flexobs/applied_torques", got["applied"].append, BE)
    sub.create_subscription(FlexState, "/flexobs/truth", got["truth"].append, REL)
    sub.create_subscription(PoseStamped, "/flexobs/truth/tip_pose", got["tip"].append, REL)
    ex = executor(ctx, node, sub)
    node.start()
    t0 = time.monotonic()
    try:
        while not node.finished.is_set() and time.monotonic() - t0 < WAIT_S:
            ex.spin_once(timeout_sec=0.02)
        t1 = time.monotonic()
        while time.monotonic() - t1 < seconds_after:
            ex.spin_once(timeout_sec=0.02)
    finally:
        node.stop()
        ex.shutdown()
        sub.destroy_node()
        node.destroy_node()
    assert node.finished.is_set() and node.failed is None
    stamp = lambda m: m.header.stamp.sec * 10**9 + m.header.stamp.nanosec  # noqa: E731
    return {k: np.array(sorted(stamp(m) for m in v), dtype=np.int64) for k, v in got.items()}, got


def test_drivers_profile_stamps_follow_the_profile(pctx):
    """joints 1 kHz, strain 500 Hz +0.3 ms, torques 1 kHz: measured from the stamps (relative to
    the first truth stamp = run time 0), not the wall clock; the truth at every instant."""
    node = make(pctx, duration=0.2, sensor_profile="drivers", wait_for_subscribers=1, wait_timeout=WAIT_S)
    st, got = _run_collect(pctx, node)
    t0 = st["truth"][0]
    # best-effort sensor topics on a loaded machine may lose a message: every stamp must be on
    # the profile's grid, unique, and >= 90 % of them present
    for k, period, offset, n in (("angles", 1_000_000, 0, 201), ("curv", 2_000_000, 300_000, 100),
                                 ("torque", 1_000_000, 0, 201), ("applied", 1_000_000, 0, 201)):
        rel = st[k] - t0
        assert np.all((rel - offset) % period == 0), k
        assert rel.min() >= offset and rel.max() <= 200_000_000 and len(rel) >= 0.9 * n, (k, len(rel))
        assert len(set(rel.tolist())) == len(rel), k
    # truth (reliable) at the union: 201 joint/torque instants + 100 strain instants
    assert len(st["truth"]) == 301 and set(st["angles"].tolist()) | set(st["curv"].tolist()) <= set(
        st["truth"].tolist())
    assert node.stream_published == {"joints": 201, "curvatures": 100, "torques": 201}
    assert np.all(np.isfinite(got["curv"][0].curvature)) and len(got["angles"][0].position) == 3


def test_profile_file_dropout_and_offsets_from_the_stamps(pctx, tmp_path):
    """A profile file: curvatures at 250 Hz +0.2 ms silent 0.1-0.2 s, torques +0.5 ms."""
    f = tmp_path / "mine.yaml"
    f.write_text("joints: {rate_hz: 500}\ncurvatures: {rate_hz: 250, offset_s: 0.0002, dropouts: [[0.1, 0.2]]}\n"
                 "torques: {rate_hz: 500, offset_s: 0.0005}\n")
    node = make(pctx, duration=0.3, sensor_profile=str(f), wait_for_subscribers=1, wait_timeout=WAIT_S)
    st, _ = _run_collect(pctx, node)
    t0 = st["truth"][0]
    curv = (st["curv"] - t0) * 1e-9
    assert not np.any((curv >= 0.1) & (curv < 0.2)) and np.any(curv < 0.1) and np.any(curv >= 0.2)
    assert np.all((st["curv"] - t0 - 200_000) % 4_000_000 == 0)
    assert np.all((st["torque"] - t0 - 500_000) % 2_000_000 == 0)
    assert node.stream_published == {"joints": 151, "curvatures": 50, "torques": 150}


@pytest.mark.parametrize("params, match", [
    ({"sensor_profile": "no_such"}, "neither a shipped profile"),
    ({"sensor_profile": "drivers", "input_mode": "external"}, "needs input_mode 'reference'"),
])
def test_bad_sensor_profile_rejected_naming_it(pctx, params, match):
    with pytest.raises(ParameterError, match=match) as e:
        make(pctx, **params)
    assert e.value.name == "sensor_profile"


def test_jitter_profile_stamps_are_the_profile_schedule(pctx):
    """Off-grid instants (random delays 0.1-0.5 ms): every stamp is the schedule's
    (measurement_schedule of the same profile: seeded, so exactly known), the truth at their union."""
    from flexobs_core.simulation.sensor_profile import load_sensor_profile, measurement_schedule
    node = make(pctx, duration=0.1, sensor_profile="jitter", wait_for_subscribers=1, wait_timeout=WAIT_S)
    st, _ = _run_collect(pctx, node)
    sched = measurement_schedule(load_sensor_profile("jitter"), 0.1)
    t0 = st["truth"][0] - sched.union[0]          # the first truth is the first instant of any stream
    np.testing.assert_array_equal(st["truth"] - t0, sched.union)
    for k, s in (("angles", "joints"), ("curv", "curvatures"), ("torque", "torques")):
        rel = set((st[k] - t0).tolist())
        assert rel <= set(sched.stamps[s].tolist()) and len(rel) >= 0.9 * sched.stamps[s].size, k
    assert np.any(sched.union % 100_000 != 0)      # some instants really are off the 0.1 ms grid

"""Estimator inputs off the simulator (issue #17): ros2_control's /joint_states (all robot
joints, its own names and order, efforts as torques), per-sensor sigma from a parameter, and a
fixed publish_rate predicted to the node clock's time."""
from __future__ import annotations

import os
import time

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

from flexobs_core.estimation.observer import parse_sensor_sigma
from flexobs_estimator.estimator_node import EstimatorNode
from flexobs_estimator.joint_states_input import JointStatesInput, parse_name_map
from flexobs_msgs.msg import CurvatureArray, FlexState
from flexobs_ros.params import ParameterError
from flexobs_ros.testing import overrides, rclpy_context

DOMAIN = 150 + os.getpid() % 20
Q_STAR = [1.08, 2.64, 4.71]
DT = 2_000_000


def test_name_map_and_parts_pick_the_mapped_joints_in_the_mechanism_order():
    js = JointStatesInput(["q1", "q2", "q3"], ["T1", "T2", "T3"],
                          angles="base=q1, mid=q2, top=q3", efforts="base=T1,mid=T2,top=T3")
    names = ["gripper", "top", "base", "mid"]          # the robot's order, one extra joint
    parts = js.parts(names, [9.0, 3.0, 1.0, 2.0], [-9.0, 30.0, 10.0, 20.0])
    assert [(k, list(v)) for k, _, v in parts] == [("angles", [1.0, 2.0, 3.0]), ("torques", [10.0, 20.0, 30.0])]
    assert parts[0][1] == ["q1", "q2", "q3"] and parts[1][1] == ["T1", "T2", "T3"]
    # a joint missing, or an effort array shorter than the names: that part left out, counted
    assert [k for k, _, _ in js.parts(["base", "mid"], [1.0, 2.0], [1.0, 2.0])] == []
    assert [k for k, _, _ in js.parts(names, [9.0, 3.0, 1.0, 2.0], [])] == ["angles"]
    assert js.missing_joints == 3
    ident = JointStatesInput(["q1"], ["T1"], use_effort=False)
    assert [k for k, _, _ in ident.parts(["x", "q1"], [5.0, 7.0], [])] == ["angles"]


@pytest.mark.parametrize("text, why", [
    ("base", "expected robot_joint=name"), ("base=q9", "'q9' is not one of"),
    ("a=q1, b=q1, c=q2, d=q3", "mapped twice"), ("a=q1", "no joint mapped to q2, q3")])
def test_bad_name_map_says_what(text, why):
    with pytest.raises(ValueError, match=why):
        parse_name_map(text, ["q1", "q2", "q3"], "joint_states_angles")


def test_sensor_sigma_text():
    assert parse_sensor_sigma(" q1=1e-3, gamma1 = 5e-5,", ["q1", "gamma1"]) == {"q1": 1e-3, "gamma1": 5e-5}
    for bad, why in (("q1", "name=sigma"), ("qx=1", "no channel 'qx'"), ("q1=abc", "not a number"),
                     ("q1=-1", "> 0"), ("q1=nan", "> 0")):
        with pytest.raises(ValueError, match=why):
            parse_sensor_sigma(bad, ["q1", "gamma1"])


@pytest.fixture
def ctx():
    with rclpy_context(DOMAIN) as c:
        yield c


def make(ctx, **params):
    return EstimatorNode(context=ctx, parameter_overrides=overrides(params))


def test_sensor_sigma_reaches_R_and_a_bad_one_is_named(ctx):
    node = make(ctx, sensor_sigma="q1=0.002, T2=0.5")
    try:
        o = node.core.obs
        assert o.R[0, 0] == pytest.approx(0.002 ** 2) and o.Sigma_T[1, 1] == pytest.approx(0.25)
    finally:
        node.destroy_node()
    with pytest.raises(ParameterError) as e:
        make(ctx, sensor_sigma="q7=0.1")
    assert e.value.name == "sensor_sigma" and "q7" in str(e.value)
    with pytest.raises(ParameterError) as e:
        make(ctx, measurement_inputs="joint_states", joint_states_angles="a=q1")
    assert e.value.name == "joint_states_angles" and "q2, q3" in str(e.value)


class Rig:
    def __init__(self, ctx, **params):
        self.node = make(ctx, diagnostics_period=0.2, **params)
        self.t = rclpy.create_node("estimator_inputs_rig", context=ctx)
        be = QoSProfile(depth=200, reliability=ReliabilityPolicy.BEST_EFFORT)
        rel = QoSProfile(depth=500, reliability=ReliabilityPolicy.RELIABLE)
        self.pj = self.t.create_publisher(JointState, "/joint_states", be)
        self.pa = self.t.create_publisher(JointState, "/flexobs/joint_angles", be)
        self.pc = self.t.create_publisher(CurvatureArray, "/flexobs/curvatures", be)
        self.pt = self.t.create_publisher(JointState, "/flexobs/measured_torques", be)
        self.states = []
        self.t.create_subscription(FlexState, "/flexobs/state", self.states.append, rel)
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(self.node)
        self.ex.add_node(self.t)
        self.node.start()

    def spin(self, s=0.02):
        t_end = time.monotonic() + s
        while time.monotonic() < t_end:
            self.ex.spin_once(timeout_sec=0.005)

    def wait(self, cond, what, timeout=60.0):
        t_end = time.monotonic() + timeout
        while not cond():
            assert time.monotonic() < t_end, f"timed out waiting for {what}"
            self.ex.spin_once(timeout_sec=0.01)

    def close(self):
        self.node.stop()
        self.ex.shutdown()
        self.t.destroy_node()
        self.node.destroy_node()


def _stamp(m, s):
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(s, 10**9)
    return m


def test_joint_states_of_a_ros2_control_robot_drive_the_filter(ctx):
    """/joint_states with four robot joints (one not the mechanism's), its own names and order,
    at 1 kHz; curvatures at 500 Hz 0.3 ms later: every message fused, estimates at the 1 kHz
    stamps (angles + torques), none on the flexobs angle/torque topics needed."""
    rig = Rig(ctx, measurement_inputs="joint_states", joint_states_angles="j_a=q1,j_b=q2,j_c=q3",
              joint_states_efforts="j_a=T1,j_b=T2,j_c=T3")
    try:
        rig.wait(lambda: rig.pj.get_subscription_count() and rig.pc.get_subscription_count(), "subscriptions")
        assert rig.pa.get_subscription_count() == 0 and rig.pt.get_subscription_count() == 0
        t0 = 1_000_000_000_000
        n = 60
        for k in range(n):
            s = t0 + k * DT // 2
            rig.pj.publish(_stamp(JointState(name=["gripper", "j_c", "j_a", "j_b"],
                                             position=[0.3, Q_STAR[2], Q_STAR[0], Q_STAR[1]],
                                             velocity=[0.0] * 4, effort=[0.0] * 4), s))
            if k % 2 == 0:
                rig.pc.publish(_stamp(CurvatureArray(names=["gamma1", "gamma2", "gamma4"],
                                                     curvature=[0.0] * 3), s + 300_000))
            rig.spin(0.004)
        rig.wait(lambda: len(rig.states) >= n - 2, f"{n - 2} estimates")
        st = rig.node.core.status()
        assert st["bad_name_parts"] == 0 and st["initializations"] == 1, st
        assert st["partial_updates"] > 0.8 * n and rig.node.joint_states.missing_joints == 0
        stamps = {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in rig.states}
        assert t0 + 10 * DT // 2 in stamps and t0 + 10 * DT // 2 + 300_000 in stamps
        q = np.array(rig.states[-1].q)
        assert np.all(np.abs(q - Q_STAR) < 0.05)
    finally:
        rig.close()


def test_publish_rate_predicts_to_the_node_clock(ctx):
    """publish_rate 50 Hz: outputs come at the timer, stamped with the node clock's time (not a
    measurement stamp), predicted from the last fused sample; nothing per update."""
    rig = Rig(ctx, publish_rate=50.0)
    try:
        rig.wait(lambda: rig.pa.get_subscription_count() and rig.pc.get_subscription_count()
                 and rig.pt.get_subscription_count(), "subscriptions")
        clock = rig.node.get_clock()
        t_first = clock.now().nanoseconds
        meas = set()
        for _ in range(40):                          # 500 Hz stamps from the node clock's now
            s = clock.now().nanoseconds
            meas.add(s)
            rig.pa.publish(_stamp(JointState(name=["q1", "q2", "q3"], position=Q_STAR), s))
            rig.pc.publish(_stamp(CurvatureArray(names=["gamma1", "gamma2", "gamma4"], curvature=[0.0] * 3), s))
            rig.pt.publish(_stamp(JointState(name=["T1", "T2", "T3"], effort=[0.0] * 3), s))
            rig.spin(0.002)
        rig.spin(0.3)
        assert rig.node.core.status()["samples_estimated"] >= 30
        got = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in rig.states]
        assert got, "nothing published at the rate"
        assert not set(got) & meas                   # not the per-update outputs
        assert all(g >= t_first for g in got) and got == sorted(got)
        # ~50 Hz over ~0.4 s; a loaded machine skips ticks: at most one tick per 20 ms
        span = (got[-1] - got[0]) * 1e-9
        assert len(got) <= span / 0.02 + 2
    finally:
        rig.close()


def test_stamps_far_from_the_node_clock_are_rejected_not_obeyed(ctx):
    """clock_tolerance 10 s: a sample stamped a day ahead of the node clock is counted and
    skipped; samples at the clock's time are fused."""
    rig = Rig(ctx, clock_tolerance=10.0)
    try:
        rig.wait(lambda: rig.pa.get_subscription_count() and rig.pc.get_subscription_count()
                 and rig.pt.get_subscription_count(), "subscriptions")
        now = rig.node.get_clock().now().nanoseconds
        for k, s in enumerate([now, now + DT, now + 86_400 * 10**9, now + 2 * DT]):
            rig.pa.publish(_stamp(JointState(name=["q1", "q2", "q3"], position=Q_STAR), s))
            rig.pc.publish(_stamp(CurvatureArray(names=["gamma1", "gamma2", "gamma4"], curvature=[0.0] * 3), s))
            rig.pt.publish(_stamp(JointState(name=["T1", "T2", "T3"], effort=[0.0] * 3), s))
            rig.spin(0.01 * (k + 1))
        rig.wait(lambda: len(rig.states) >= 3, "3 estimates")
        st = rig.node.core.status()
        assert st["clock_rejected_parts"] == 3 and st["future_parts"] == 0 and st["initializations"] == 1, st
    finally:
        rig.close()

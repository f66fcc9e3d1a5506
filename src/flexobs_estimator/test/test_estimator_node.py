"""Estimator node in-process (own rclpy context and DDS domain, parameter overrides, bounded
waits): bad parameters rejected naming them; malformed measurements (wrong sizes, NaN,
duplicate and out-of-order stamps, undecodable bytes) counted in the status and /diagnostics and skipped while
the node keeps estimating; ~/reset re-initialises the filter.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from flexobs_core.estimation.config import COUNTERS
from flexobs_estimator.estimator_node import PARAMS, EstimatorNode
from flexobs_msgs.msg import CurvatureArray, EstimatorStatus, FlexState
from flexobs_ros.params import ParameterError
from flexobs_ros.testing import overrides, rclpy_context

DOMAIN = 100 + os.getpid() % 50
WAIT_S = 60.0
Q_STAR = [1.08, 2.64, 4.71]   # the six-bar's reference configuration [rad]
T0 = 1_000_000_000_000        # 1000 s
DT = 2_000_000


@pytest.fixture
def ctx():
    with rclpy_context(DOMAIN) as c:
        yield c


def make(ctx, **params):
    return EstimatorNode(context=ctx,
                         parameter_overrides=overrides(params))


@pytest.mark.parametrize("name, value", [
    ("filter", "ukf"), ("predictor", "euler"), ("max_pending", 0), ("sample_dt", -2e-3),
    ("gate", -1.0), ("q_model", math.inf), ("mechanism", "/nonexistent/six_bar.yaml"),
    ("max_gap", 1e-4), ("n_substeps", "twenty"), ("diagnostics_period", 0.0),
])
def test_bad_parameter_rejected_naming_it(ctx, name, value):
    with pytest.raises(ParameterError) as e:
        make(ctx, **{name: value})
    assert f"'{name}'" in str(e.value) and e.value.name == name


def test_measurement_subscriptions_appear_only_on_start(ctx):
    """The estimator's measurement subscriptions are what the plant waits for before its clock
    starts: they exist only after start() (main() calls it once the real-time priority is set
    and the heap frozen) or open_inputs() (the offline re-estimation)."""
    node = make(ctx)
    probe = rclpy.create_node("estimator_start_probe", context=ctx)
    topics = ("/flexobs/joint_angles", "/flexobs/curvatures", "/flexobs/measured_torques")
    try:
        assert not {s.topic_name for s in node.subscriptions} & set(topics)
        assert all(probe.count_subscribers(t) == 0 for t in topics)
        node.open_inputs()
        node.open_inputs()                             # idempotent
        end = time.monotonic() + 10
        while any(probe.count_subscribers(t) != 1 for t in topics) and time.monotonic() < end:
            time.sleep(0.01)
        assert all(probe.count_subscribers(t) == 1 for t in topics)
    finally:
        node.destroy_node()
        probe.destroy_node()


def test_bad_parameter_exits_non_zero_with_its_name():
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN))
    r = subprocess.run([sys.executable, "-m", "flexobs_estimator.estimator_node", "--ros-args",
                        "-p", "filter:=kalman"], capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 2, r.stderr
    assert "'filter'" in r.stderr and "Traceback" not in r.stderr


def test_shipped_yaml_documents_every_parameter():
    import yaml
    f = Path(__file__).resolve().parents[1] / "config" / "estimator.yaml"
    shipped = yaml.safe_load(f.read_text())["/**"]["ros__parameters"]
    assert set(shipped) == {s.name for s in PARAMS}
    for s in PARAMS:
        v = shipped[s.name]
        assert (v == pytest.approx(s.default)) if isinstance(s.default, float) else v == s.default, s.name



class Rig:
    """The estimator node + a test node publishing measurements and collecting outputs."""

    def __init__(self, ctx, **params):
        self.node = make(ctx, diagnostics_period=0.2, **params)
        self.t = rclpy.create_node("estimator_test_rig", context=ctx)
        be = QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT)
        rel = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
        self.pa = self.t.create_publisher(JointState, "/flexobs/joint_angles", be)
        self.pc = self.t.create_publisher(CurvatureArray, "/flexobs/curvatures", be)
        self.pt = self.t.create_publisher(JointState, "/flexobs/measured_torques", be)
        self.states, self.status, self.diag, self.joints, self.tips = [], [], [], [], []
        self.t.create_subscription(FlexState, "/flexobs/state", self.states.append, rel)
        self.t.create_subscription(EstimatorStatus, "/flexobs/estimator_status", self.status.append, rel)
        self.t.create_subscription(JointState, "/flexobs/joint_states", self.joints.append, rel)
        self.t.create_subscription(PoseWithCovarianceStamped, "/flexobs/tip_pose", self.tips.append, rel)
        self.t.create_subscription(DiagnosticArray, "/diagnostics", self.diag.append, 10)
        self.reset = self.t.create_client(Trigger, "/flexobs_estimator/reset")
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(self.node)
        self.ex.add_node(self.t)
        self.node.start()
        self.wait(lambda: self.pa.get_subscription_count() and self.pt.get_subscription_count()
                  and self.pc.get_subscription_count(), "estimator subscriptions")

    def spin(self, s=0.05):
        t_end = time.monotonic() + s
        while time.monotonic() < t_end:
            self.ex.spin_once(timeout_sec=0.01)

    def wait(self, cond, what, timeout=WAIT_S):
        t_end = time.monotonic() + timeout
        while not cond():
            assert time.monotonic() < t_end, f"timed out ({timeout} s) waiting for {what}"
            self.ex.spin_once(timeout_sec=0.01)

    def send(self, k, angles=None, curv=None, torques=None, parts="act", stamp=None):
        s = T0 + k * DT if stamp is None else stamp
        sec, nsec = divmod(s, 10**9)
        if "a" in parts:
            m = JointState(name=["q1", "q2", "q3"], position=angles or Q_STAR)
            m.header.stamp.sec, m.header.stamp.nanosec = sec, nsec
            self.pa.publish(m)
        if "c" in parts:
            m = CurvatureArray(names=["gamma1", "gamma2", "gamma4"], curvature=curv or [0.0] * 3)
            m.header.stamp.sec, m.header.stamp.nanosec = sec, nsec
            self.pc.publish(m)
        if "t" in parts:
            m = JointState(name=["T1", "T2", "T3"], effort=torques or [0.0] * 3)
            m.header.stamp.sec, m.header.stamp.nanosec = sec, nsec
            self.pt.publish(m)
        self.spin(0.01)

    def last_diag(self) -> dict:
        d = self.diag[-1].status[0]
        return {kv.key: kv.value for kv in d.values} | {"_level": d.level, "_message": d.message}

    def close(self):
        self.node.stop()
        self.ex.shutdown()
        self.t.destroy_node()
        self.node.destroy_node()


def test_malformed_measurements_counted_and_skipped_node_alive(ctx):
    rig = Rig(ctx)
    try:
        for k in range(5):
            rig.send(k)
        rig.wait(lambda: len(rig.states) >= 5, "5 estimates")
        bad_curv = [0.0, math.nan, 0.0]
        rig.send(5, angles=[1.0, 2.0])                            # wrong size
        rig.send(6, curv=bad_curv)                                # NaN
        rig.send(7, torques=[0.0, 0.0, 0.0, 1.0])                 # wrong size
        rig.send(3)                                               # out of order (late)
        rig.send(4)                                               # duplicate of a filtered one
        rig.send(8, parts="a")
        rig.send(8, parts="a")                                    # duplicate part, pending stamp
        rig.send(8, parts="ct")
        rig.pa.publish(b"\x00\x01\x00\x00" + b"\x07" * 9)         # not even CDR
        for k in range(9, 14):
            rig.send(k)
        rig.wait(lambda: rig.states and rig.states[-1].header.stamp.nanosec == (T0 + 13 * DT) % 10**9,
                 "the estimate of sample 13")
        rig.spin(0.5)   # a diagnostics period
        st = rig.status[-1]
        d = rig.last_diag()
        assert d["bad_size_parts"] == "2" and d["nonfinite_parts"] == "1"
        assert d["late_parts"] == "6" and d["duplicate_parts"] == "1"
        assert d["incomplete_dropped"] == "3"   # samples 5, 6, 7 never completed
        assert d["undecodable_parts"] == "1"
        # since #17 an incomplete sample is fused with the rows it has (5: curvatures, 6 and 7:
        # angles; their torques held where they came): 5 + 3 + 1 + 5 estimates
        assert d["samples_estimated"] == str(5 + 3 + 1 + 5) == str(len(rig.states))
        assert st.rejected_stale == 7 and st.nonfinite_parts == 1 and st.incomplete_samples == 3
        assert st.rejected_nan == 0           # NaN parts never reach the EKF
        # one counter set: every counter in EstimatorStatus and /diagnostics, same names and
        # values (the status went out before the prediction ahead of the next sample was made)
        for k in COUNTERS:
            if k != "ahead_predictions":
                assert d[k] == str(getattr(st, k)), k
        assert not st.diverged and st.filter_type == "reduced"
        assert rig.node.pump.thread.is_alive()
        # outputs are named and sized
        s = rig.states[-1]
        assert list(s.q_names) == ["q1", "q2", "q3"] and s.state_dim == 2 * len(s.p)
        assert len(s.covariance) == s.state_dim ** 2 and s.header.frame_id == "world"
        j = rig.joints[-1]
        assert list(j.name) == ["q1", "q2", "q3"] and len(j.position) == len(j.velocity) == 3
        assert abs(j.position[0] - Q_STAR[0]) < 0.05
        tp = rig.tips[-1]
        assert tp.pose.covariance[0] > 0 and tp.pose.covariance[7] > 0 and tp.pose.covariance[35] > 0
    finally:
        rig.close()


def test_reset_service_reinitialises(ctx):
    rig = Rig(ctx)
    try:
        for k in range(10):
            rig.send(k)
        rig.wait(lambda: len(rig.status) >= 10, "10 statuses")
        assert rig.status[-1].updates == 9
        rig.wait(lambda: rig.reset.service_is_ready(), "the ~/reset service")
        fut = rig.reset.call_async(Trigger.Request())
        rig.wait(fut.done, "the ~/reset response")
        assert fut.result().success and "reset" in fut.result().message
        n = len(rig.status)
        rig.send(3)          # older than before the reset: accepted again
        rig.send(4)
        rig.wait(lambda: len(rig.status) >= n + 2, "estimates after the reset")
        assert rig.status[n].updates == 0 and rig.status[n + 1].updates == 1
        assert rig.status[n].rejected_stale == 0
    finally:
        rig.close()


def test_a_glitched_angle_is_gated_and_counted_estimates_go_on(ctx):
    """Issue #14: one sample with an angle of 1000 rad is rejected before it touches the
    filter (rejected_implausible, in EstimatorStatus and /diagnostics); the next samples are
    estimated as usual."""
    rig = Rig(ctx)
    try:
        for k in range(5):
            rig.send(k)
        rig.send(5, angles=[1000.0, Q_STAR[1], Q_STAR[2]])
        for k in range(6, 12):
            rig.send(k)
        rig.wait(lambda: len(rig.status) >= 12, "12 statuses")
        rig.spin(0.5)
        st, d = rig.status[-1], rig.last_diag()
        assert st.rejected_implausible == 1 and d["rejected_implausible"] == "1"
        assert st.step_errors == 0 and st.rejection_resets == 0 and st.updates == 12 - 2
        assert abs(rig.joints[-1].position[0] - Q_STAR[0]) < 0.05
    finally:
        rig.close()


@pytest.mark.parametrize("read_only", [False, True])
def test_read_only_has_no_reset_service(ctx, read_only):
    node = make(ctx, read_only=read_only)
    try:
        resets = [s.srv_name for s in node.services if s.srv_name.endswith("/reset")]
        assert resets == ([] if read_only else ["~/reset"])
        assert (node.reset_service is None) == read_only
    finally:
        node.destroy_node()


def test_a_partial_output_is_flagged_in_the_status(ctx):
    """A sample whose curvatures come more than fusion_window after its other parts is fused
    without them (EstimatorStatus.partial true at its stamp), then re-filtered when they come
    (a later status at that stamp or after: partial false); complete samples: partial false."""
    rig = Rig(ctx)
    try:
        for k in range(12):
            rig.send(k, parts="at" if k == 5 else "act")
        rig.send(5, parts="c")                        # 12 ms of stamps late (fusion_window 10)
        for k in range(12, 15):
            rig.send(k)
        rig.wait(lambda: any(s.samples_estimated >= 15 for s in rig.status), "15 estimates")
        stamp = lambda m: m.header.stamp.sec * 10**9 + m.header.stamp.nanosec  # noqa: E731
        flagged = sorted({(stamp(m) - T0) // DT for m in rig.status if m.partial})
        assert flagged == [5], flagged
        assert rig.status[-1].refiltered_parts == 1 and not rig.status[-1].partial
    finally:
        rig.close()


def test_coalesce_outputs_publishes_the_newest_of_a_batch(ctx):
    """coalesce_outputs: the estimates of messages taken in one batch (a node behind its inputs)
    are all computed, only the newest published (counted); off (default): every one."""
    for coalesce in (True, False):
        node = make(ctx, coalesce_outputs=coalesce)
        try:
            published = []
            node._publish = published.append
            for k in range(5):                       # one batch: the pump drains, then calls
                for kind, v in (("angles", Q_STAR), ("curvatures", [0.0] * 3), ("torques", [0.0] * 3)):
                    node._on(kind, T0 + k * DT, None, v)
            if node.pump.after_drain is not None:
                node.pump.after_drain()
            assert node.core.status()["samples_estimated"] == 5
            stamps = [(o["stamp_ns"] - T0) // DT for o in published]
            assert stamps == ([4] if coalesce else [0, 1, 2, 3, 4]), stamps
            assert node.n_coalesced == (4 if coalesce else 0)
        finally:
            node.destroy_node()

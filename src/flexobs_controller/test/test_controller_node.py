"""Controller node in-process (own rclpy context and DDS domain, bounded waits).

Fresh estimates -> finite torque commands (3 values, forward-command convention); the
estimator stops -> the node publishes NaN for every actuator within ``stale_timeout`` (+ one
watchdog period); fresh estimates again -> finite commands again.  Bad parameters are
rejected naming them; every parameter is documented in the shipped YAML.
"""
from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from flexobs_controller.controller_node import ControllerNode, _specs
from flexobs_msgs.msg import FlexState
from flexobs_ros.params import ParameterError
from flexobs_ros.testing import overrides, rclpy_context

DOMAIN = 100 + os.getpid() % 50
Q0 = None


@pytest.fixture
def ctx():
    with rclpy_context(DOMAIN) as c:
        yield c


def make(ctx, **params):
    params.setdefault("target", "rigid")   # the nominal target simulates the model (slow)
    params.setdefault("modal_gain", 0.0)   # modal damping and the rigid-mode PD need the reduced
    params.setdefault("rigid_filter", False)   # state in the messages (and the reduced model)
    return ControllerNode(context=ctx, parameter_overrides=overrides(params))


class Rig:
    """The controller + a node playing the estimator, collecting the commands."""

    def __init__(self, ctx, **params):
        self.node = make(ctx, **params)
        self.t = rclpy.create_node("controller_test_rig", context=ctx)
        self.pub_js = self.t.create_publisher(JointState, "/flexobs/joint_states", 10)
        self.pub_fs = self.t.create_publisher(FlexState, "/flexobs/state", 10)
        self.cmds: list[tuple[float, list]] = []
        self.t.create_subscription(Float64MultiArray, "/flexobs/torque_commands",
                                   lambda m: self.cmds.append((time.monotonic(), list(m.data))), 100)
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(self.node)
        self.ex.add_node(self.t)
        self.node.start()
        self.q0 = self.node.ctl.ref.q(0.0)

    def wait_matched(self, timeout=20.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.01)
            if (self.pub_js.get_subscription_count() and self.pub_fs.get_subscription_count()
                    and self.node.pub.get_subscription_count()):
                return
        raise AssertionError("no DDS match within the timeout")

    def publish_estimate(self, p=None, age_s: float = 0.0):
        """An estimate at q0, at rest, stamped ``age_s`` in the past."""
        old = self.t.get_clock().now().nanoseconds - int(age_s * 1e9)
        js = JointState()
        js.header.stamp.sec, js.header.stamp.nanosec = divmod(old, 1_000_000_000)
        stamp = js.header.stamp
        js.name = ["q1", "q2", "q3"]
        js.position = [float(x) for x in self.q0]
        js.velocity = [0.0, 0.0, 0.0]
        fs = FlexState()
        fs.header.stamp = stamp
        fs.tip_names = ["tip_x", "tip_y"]
        fs.tip_elastic = [0.0, 0.0]
        fs.tip_elastic_velocity = [0.0, 0.0]
        if p is not None:
            fs.p, fs.p_dot = [float(x) for x in p], [0.0] * len(p)
        self.pub_js.publish(js)
        self.pub_fs.publish(fs)

    def spin_for(self, seconds, publish_every=None, p=None):
        end = time.monotonic() + seconds
        nxt = time.monotonic()
        while time.monotonic() < end:
            if publish_every is not None and time.monotonic() >= nxt:
                self.publish_estimate(p)
                nxt += publish_every
            self.ex.spin_once(timeout_sec=0.001)

    def close(self):
        self.ex.shutdown()
        self.node.destroy_node()
        self.t.destroy_node()


def test_stale_estimates_stop_the_commands_within_the_timeout(ctx):
    timeout, period = 0.1, 0.01
    rig = Rig(ctx, stale_timeout=timeout, watchdog_period=period, motion_duration=1.0)
    try:
        rig.wait_matched()
        rig.spin_for(0.5, publish_every=0.002)          # the estimator runs
        fresh = [d for _, d in rig.cmds]
        assert len(fresh) > 20, "no commands while estimates were fresh"
        assert all(len(d) == 3 and all(math.isfinite(x) for x in d) for d in fresh[-10:])
        t_stop = time.monotonic()                        # the estimator stops
        n0 = len(rig.cmds)
        rig.spin_for(timeout + 0.4)
        after = rig.cmds[n0:]
        nan = [(t, d) for t, d in after if len(d) == 3 and all(math.isnan(x) for x in d)]
        assert nan, f"no NaN command after the estimates stopped: {after[:3]}"
        # within the timeout, plus one watchdog period and DDS/executor slack
        assert nan[0][0] - t_stop <= timeout + period + 0.05, nan[0][0] - t_stop
        assert not [d for t, d in after if t > nan[0][0] and any(math.isfinite(x) for x in d)]
        assert rig.node.n_stale_events == 1
        rig.spin_for(0.3, publish_every=0.002)           # it comes back
        assert all(math.isfinite(x) for x in rig.cmds[-1][1])
    finally:
        rig.close()


def test_silent_before_the_first_estimate(ctx):
    rig = Rig(ctx, stale_timeout=0.05, watchdog_period=0.01)
    try:
        rig.wait_matched()
        rig.spin_for(0.3)
        assert rig.cmds == []      # never commanded: nothing to stop
    finally:
        rig.close()


def test_old_stamps_are_stale(ctx):
    rig = Rig(ctx, stale_timeout=0.05, watchdog_period=0.01, max_estimate_age=0.05)
    try:
        rig.wait_matched()
        for _ in range(50):        # estimates stamped 1 s in the past: never used
            rig.publish_estimate(age_s=1.0)
            rig.spin_for(0.002)
        rig.spin_for(0.1)
        assert not [d for _, d in rig.cmds if any(math.isfinite(x) for x in d)]
    finally:
        rig.close()


def test_late_estimates_hold_the_command_until_the_stale_timeout(ctx):
    """Estimates that arrive older than max_estimate_age are not used (no command: the plant
    holds the last one); NaN only once no usable estimate came for stale_timeout."""
    rig = Rig(ctx, stale_timeout=0.4, watchdog_period=0.01, max_estimate_age=0.05)
    try:
        rig.wait_matched()
        rig.spin_for(0.3, publish_every=0.002)          # fresh: commanding
        assert rig.cmds and all(math.isfinite(x) for _, d in rig.cmds for x in d)
        t_last_fresh = time.monotonic()
        # the answers to the fresh estimates still in flight arrive first (a loaded machine
        # delayed 33 of them by ~70 ms): until none came for 30 ms, at most 0.2 s (the late
        # phase below then ends 0.35 s after the last fresh estimate, inside stale_timeout)
        n, t_quiet = len(rig.cmds), time.monotonic()
        while time.monotonic() - t_last_fresh < 0.2 and time.monotonic() - t_quiet < 0.03:
            rig.spin_for(0.005)
            if len(rig.cmds) != n:
                n, t_quiet = len(rig.cmds), time.monotonic()
        n0 = len(rig.cmds)
        t_late = time.monotonic()
        while time.monotonic() - t_late < 0.15:          # late estimates, within stale_timeout
            rig.publish_estimate(age_s=0.2)
            rig.spin_for(0.002)
        held = rig.cmds[n0:]
        assert not [d for _, d in held if any(math.isnan(x) for x in d)]   # no stop yet
        assert len(held) <= 5                            # (a few in flight), then nothing
        while time.monotonic() - t_last_fresh < 0.8:     # still late: past stale_timeout
            rig.publish_estimate(age_s=0.2)
            rig.spin_for(0.002)
        late = rig.cmds[n0 + len(held):]
        assert late and all(all(math.isnan(x) for x in d) for _, d in late)
        assert rig.node.n_too_old > 50
    finally:
        rig.close()


def test_modal_damping_and_rigid_pd_use_the_reduced_state(ctx):
    rig = Rig(ctx, modal_gain=30.0, rigid_filter=True, stale_timeout=0.2)
    try:
        r = rig.node.n_p
        assert r and r > 3
        p = [float(x) for x in rig.q0] + [0.0] * (r - 3)
        rig.wait_matched()
        rig.spin_for(0.3, publish_every=0.002)          # no p in the state: rejected, counted
        assert rig.node.n_bad > 0
        assert not [d for _, d in rig.cmds if any(math.isfinite(x) for x in d)]
        rig.spin_for(0.3, publish_every=0.002, p=p)
        fin = [d for _, d in rig.cmds if all(math.isfinite(x) for x in d)]
        assert len(fin) > 20
        tau_max = rig.node.p["tau_max"]
        assert all(abs(x) <= m + 1e-12 for d in fin for x, m in zip(d, tau_max, strict=True))
    finally:
        rig.close()


@pytest.mark.parametrize("name, value", [
    ("kp", [1.0, 2.0]), ("kd", [1.0, -1.0, 0.0]), ("tau_max", [1.0, 0.0, 1.0]), ("d_el", [1.0]),
    ("stale_timeout", 0.0), ("damping_sign", 0.5), ("target", "magic"), ("k_comp", 3.0),
    ("mechanism", "/nonexistent/mechanism.yaml"), ("motion_duration", -1.0),
])
def test_bad_parameter_rejected_naming_it(ctx, name, value):
    with pytest.raises(ParameterError) as e:
        make(ctx, **{name: value})
    assert f"'{name}'" in str(e.value)


def test_every_parameter_documented_in_the_shipped_yaml():
    import yaml
    f = Path(__file__).resolve().parents[1] / "config" / "controller.yaml"
    shipped = yaml.safe_load(f.read_text())["/**"]["ros__parameters"]
    specs = _specs()
    assert set(shipped) - {"motion_duration"} <= {s.name for s in specs}
    for s in specs:
        assert s.description
        if s.name in shipped and s.name != "motion_duration":
            v = shipped[s.name]
            assert (v == pytest.approx(s.default)) if isinstance(s.default, (float, list)) \
                else v == s.default, s.name



def test_commands_name_the_stamp_they_answer(ctx):
    """layout.dim[0].label = "stamp_ns=<estimate stamp>" on the answers (the lock-step plant
    matches on it); the watchdog's NaN carry no label; fixed_latency_samples sets the latency."""
    from flexobs_plant.plant_node import command_stamp
    rig = Rig(ctx, stale_timeout=0.05, watchdog_period=0.01, fixed_latency_samples=1, max_estimate_age=0.0)
    msgs = []
    rig.t.create_subscription(Float64MultiArray, "/flexobs/torque_commands", msgs.append, 100)
    try:
        rig.wait_matched()
        rig.spin_for(0.2, publish_every=0.004)
        rig.spin_for(0.2)
        answers = [m for m in msgs if command_stamp(m) is not None]
        nan = [m for m in msgs if command_stamp(m) is None]
        assert len(answers) > 10 and all(math.isfinite(x) for m in answers for x in m.data)
        assert nan and all(math.isnan(x) for m in nan for x in m.data)
        assert len({command_stamp(m) for m in answers}) == len(answers)
        assert set(np.round(rig.node.aheads_ms, 6)) == {2.0}
    finally:
        rig.close()


def test_command_publisher_appears_only_on_start(ctx):
    """The command publisher is the plant's start signal (wait_for_subscribers, external
    input): it exists only after start(), which main() calls once the real-time priority is
    set and the heap frozen (a full GC at FIFO priority after the plant started cost commands)."""
    node = make(ctx)
    probe = rclpy.create_node("controller_start_probe", context=ctx)
    try:
        assert node.pub is None
        assert probe.count_publishers("/flexobs/torque_commands") == 0
        node.start()
        node.start()                                   # idempotent
        end = time.monotonic() + 10
        while probe.count_publishers("/flexobs/torque_commands") != 1 and time.monotonic() < end:
            time.sleep(0.01)
        assert probe.count_publishers("/flexobs/torque_commands") == 1
    finally:
        node.destroy_node()
        probe.destroy_node()

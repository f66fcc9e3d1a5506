"""Two processes exchange a FlexState over DDS (rmw_fastrtps_cpp, loopback discovery)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy

from flexobs_msgs.msg import FlexState

PUBLISHER = Path(__file__).with_name("flexstate_publisher.py")
WAIT_S = 20.0


def _fields(r: int = 2) -> dict:
    n = 2 * r
    return {
        "p_names": [f"p{i}" for i in range(r)],
        "p": [0.1 * (i + 1) for i in range(r)],
        "p_dot": [-0.2 * (i + 1) for i in range(r)],
        "q_names": ["q1", "q2"],
        "q": [0.5, -1.25],
        "q_dot": [2.0, 3.5],
        "tip_names": ["tip_x", "tip_y"],
        "tip_elastic": [1.5e-3, -2.5e-4],
        "tip_elastic_velocity": [0.01, -0.02],
        "covariance": [float(i == j) * (1.0 + i) for i in range(n) for j in range(n)],
        "state_dim": n,
    }


def test_flexstate_between_two_processes(monkeypatch):
    # Discovery on loopback only, in this process and the publisher (./flexobs sets it too).
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    topic = f"/flexobs_test/flex_state_{uuid.uuid4().hex[:8]}"  # never another run's topic
    domain = 100 + os.getpid() % 100  # keep concurrent test runs apart
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    fields = _fields()
    pub = subprocess.Popen(
        [sys.executable, str(PUBLISHER), topic, json.dumps(fields), str(WAIT_S + 10)],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node("flexstate_test_subscriber", context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    got: list[FlexState] = []
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(FlexState, topic, got.append, qos)
    t0 = time.monotonic()
    try:
        while len(got) < 3 and time.monotonic() - t0 < WAIT_S and pub.poll() is None:
            executor.spin_once(timeout_sec=0.1)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        pub.terminate()
        try:
            out, err = pub.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            pub.kill()
            out, err = pub.communicate()
    waited = time.monotonic() - t0
    assert len(got) >= 3, (
        f"subscriber got {len(got)} FlexState on {topic} (domain {domain}) in {waited:.1f} s "
        f"(limit {WAIT_S} s); publisher exit={pub.returncode}\n"
        f"publisher stdout:\n{out}\npublisher stderr:\n{err}"
    )
    msg = got[-1]
    for name, value in fields.items():
        received = getattr(msg, name)
        assert (list(received) if not isinstance(received, int) else received) == value, name
    assert len(msg.covariance) == msg.state_dim ** 2
    assert msg.header.stamp.sec > 0

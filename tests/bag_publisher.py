"""Helper process for tests/test_bags*.py and bench/bench_bags.py: publish plant-like
streams on /flexobs/... topics and print how many messages went out (JSON on stdout).

    python tests/bag_publisher.py PREFIX N RATE_HZ [--wait-subscribers S] [--outputs]
                                  [--wait-for SUFFIX ...]

Topics (same types and QoS as the plant, issue 6): PREFIX/joint_angles JointState,
PREFIX/curvatures CurvatureArray, PREFIX/measured_torques JointState (sensor topics:
best-effort keep-last), PREFIX/truth FlexState, PREFIX/truth/tip_pose PoseStamped (reliable);
with --outputs also the estimator's four output topics (reliable). All share one header stamp
per tick: stamp_ns = 1_000_000_000 + k * period. Waits for a subscriber on every topic first
(so that 'published' is what a recorder could see), then publishes from a wall-clock loop.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import rclpy
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

from flexobs_msgs.msg import CurvatureArray, EstimatorStatus, FlexState

SENSOR_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
RELIABLE_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("prefix")
    ap.add_argument("n", type=int)
    ap.add_argument("rate", type=float)
    ap.add_argument("--wait-subscribers", type=float, default=20.0)
    ap.add_argument("--outputs", action="store_true")
    ap.add_argument("--wait-for", nargs="*", default=None,
                    help="topic suffixes whose subscribers to wait for (default: all)")
    a = ap.parse_args()
    rclpy.init()
    node = rclpy.create_node("flexobs_test_bag_publisher")
    p = a.prefix.rstrip("/")
    specs = [("joint_angles", JointState, SENSOR_QOS), ("curvatures", CurvatureArray, SENSOR_QOS),
             ("measured_torques", JointState, SENSOR_QOS), ("truth", FlexState, RELIABLE_QOS),
             ("truth/tip_pose", PoseStamped, RELIABLE_QOS)]
    if a.outputs:
        specs += [("state", FlexState, RELIABLE_QOS), ("joint_states", JointState, RELIABLE_QOS),
                  ("tip_pose", PoseWithCovarianceStamped, RELIABLE_QOS),
                  ("estimator_status", EstimatorStatus, RELIABLE_QOS)]
    pubs = {name: node.create_publisher(cls, f"{p}/{name}", qos) for name, cls, qos in specs}
    waited = [pubs[k] for k in (a.wait_for if a.wait_for is not None else pubs)]
    deadline = time.monotonic() + a.wait_subscribers
    while time.monotonic() < deadline and not all(x.get_subscription_count() for x in waited):
        time.sleep(0.02)
    time.sleep(0.3)
    print("publishing", file=sys.stderr, flush=True)   # bench/bench_bags.py waits for it
    counts = dict.fromkeys(pubs, 0)
    period = 1.0 / a.rate
    period_ns = int(round(period * 1e9))
    t0 = time.monotonic()
    joints = ["q1", "q2", "q3"]
    for k in range(a.n):
        target = t0 + k * period
        now = time.monotonic()
        if target > now:
            time.sleep(target - now)
        sec, nsec = divmod(1_000_000_000 + k * period_ns, 1_000_000_000)
        s = math.sin(0.01 * k)
        js = JointState(name=joints, position=[s, 2 * s, -s])
        js.header.stamp.sec, js.header.stamp.nanosec = sec, nsec
        pubs["joint_angles"].publish(js)
        ca = CurvatureArray(names=["l2_sg0", "l2_sg1", "l3_sg0"], curvature=[0.1 * s, 0.2, -s])
        ca.header.stamp.sec, ca.header.stamp.nanosec = sec, nsec
        pubs["curvatures"].publish(ca)
        tq = JointState(name=["q1", "q2"], effort=[s, 1.0 - s])
        tq.header.stamp.sec, tq.header.stamp.nanosec = sec, nsec
        pubs["measured_torques"].publish(tq)
        fs = FlexState(p_names=[f"p{i}" for i in range(6)], p=[s] * 6, p_dot=[0.0] * 6,
                       q_names=joints, q=[s] * 3, q_dot=[0.0] * 3, tip_names=["tip_x", "tip_y"],
                       tip_elastic=[1e-4 * s, 0.0], tip_elastic_velocity=[0.0, 0.0],
                       covariance=[float(i % 13 == 0) for i in range(144)], state_dim=12)
        fs.header.stamp.sec, fs.header.stamp.nanosec = sec, nsec
        pubs["truth"].publish(fs)
        ps = PoseStamped()
        ps.header.stamp.sec, ps.header.stamp.nanosec = sec, nsec
        ps.header.frame_id = "world"
        ps.pose.position.x, ps.pose.orientation.w = s, 1.0
        pubs["truth/tip_pose"].publish(ps)
        counts["joint_angles"] += 1
        counts["curvatures"] += 1
        counts["measured_torques"] += 1
        counts["truth"] += 1
        counts["truth/tip_pose"] += 1
        if a.outputs:
            pubs["state"].publish(fs)
            pubs["joint_states"].publish(js)
            pw = PoseWithCovarianceStamped()
            pw.header = ps.header
            pubs["tip_pose"].publish(pw)
            st = EstimatorStatus(innovation=[0.1] * 6, nis=1.0, updates=k, filter_type="ekf")
            st.header.stamp.sec, st.header.stamp.nanosec = sec, nsec
            pubs["estimator_status"].publish(st)
            for name in ("state", "joint_states", "tip_pose", "estimator_status"):
                counts[name] += 1
    elapsed = time.monotonic() - t0
    time.sleep(0.5)  # let the last samples arrive
    print(json.dumps({"published": {f"{p}/{k}": v for k, v in counts.items()},
                      "elapsed_s": elapsed}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()

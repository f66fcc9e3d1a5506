"""Message <-> EstimatorCore conversion used by the offline re-estimation.

Re-estimation must equal the live estimator node, so it uses the node's own conversion code
when the node module provides it; this module only adapts that code to one interface:

    INPUT_TOPICS   {topic: (kind, ros type)}      the node's measurement subscriptions
    OUTPUT_TOPICS  {topic: (ros type, QoSProfile)} the node's publications
    make_core(params) -> EstimatorCore
    new_state(core) -> object                      per-run state of the conversion
    to_part(topic, msg) -> (kind, stamp_ns, names, values)
    to_messages(output, core, state, offline) -> [(topic, rclpy message), ...]
"""

from __future__ import annotations

import importlib
from types import SimpleNamespace


def load_codec():
    """The estimator node's conversion functions (see the module docstring)."""
    try:
        node = importlib.import_module("flexobs_estimator.estimator_node")
    except ImportError:
        node = None
    if node is not None and hasattr(node, "bag_codec"):
        return node.bag_codec()
    return _fallback()


def _fallback():
    """Conversion written to the topic contract of issue 6, for use until the node exposes its
    own (``flexobs_estimator.estimator_node.bag_codec()``)."""
    import math

    import numpy as np
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from flexobs_core.estimation import EstimatorCore
    from flexobs_msgs.msg import EstimatorStatus, FlexState

    out_qos = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST, depth=10)
    inputs = {
        "/flexobs/joint_angles": ("angles", "sensor_msgs/msg/JointState"),
        "/flexobs/curvatures": ("curvatures", "flexobs_msgs/msg/CurvatureArray"),
        "/flexobs/measured_torques": ("torques", "sensor_msgs/msg/JointState"),
    }
    outputs = {
        "/flexobs/state": ("flexobs_msgs/msg/FlexState", out_qos),
        "/flexobs/joint_states": ("sensor_msgs/msg/JointState", out_qos),
        "/flexobs/tip_pose": ("geometry_msgs/msg/PoseWithCovarianceStamped", out_qos),
        "/flexobs/estimator_status": ("flexobs_msgs/msg/EstimatorStatus", out_qos),
    }

    def stamp_ns(msg) -> int:
        return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec

    def to_part(topic, msg):
        if topic == "/flexobs/joint_angles":
            return "angles", stamp_ns(msg), list(msg.name), np.asarray(msg.position, float)
        if topic == "/flexobs/curvatures":
            return "curvatures", stamp_ns(msg), list(msg.names), np.asarray(msg.curvature, float)
        return "torques", stamp_ns(msg), list(msg.name), np.asarray(msg.effort, float)

    def make_core(params):
        return EstimatorCore(dict(params))

    def new_state(core):
        return SimpleNamespace(info=core.info(), frame_id="world")

    def to_messages(out, core, state, offline=False):
        info, est = state.info, out["estimate"]
        sec, nsec = divmod(int(out["stamp_ns"]), 1_000_000_000)
        fs = FlexState()
        fs.header.stamp.sec, fs.header.stamp.nanosec = sec, nsec
        fs.header.frame_id = state.frame_id
        fs.p_names = info["p_names"]
        fs.p = est["p"].tolist()
        fs.p_dot = est["p_dot"].tolist()
        fs.q_names = info["q_names"]
        fs.q = est["q"].tolist()
        fs.q_dot = est["q_dot"].tolist()
        fs.tip_names = info["tip_names"]
        fs.tip_elastic = est["tip_elastic"].tolist()
        fs.tip_elastic_velocity = est["tip_elastic_velocity"].tolist()
        fs.covariance = np.asarray(est["P"], float).reshape(-1).tolist()
        fs.state_dim = int(info["state_dim"])
        js = JointState()
        js.header = fs.header
        js.name = info["q_names"]
        js.position = fs.q
        js.velocity = fs.q_dot
        tp = PoseWithCovarianceStamped()
        tp.header = fs.header
        tp.pose.pose.position.x = float(est["tip_position"][0])
        tp.pose.pose.position.y = float(est["tip_position"][1])
        yaw = float(est["tip_yaw"])
        tp.pose.pose.orientation.z, tp.pose.pose.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
        cov = np.zeros((6, 6))
        cov[:2, :2] = est["tip_position_cov"]
        tp.pose.covariance = cov.reshape(-1)
        st = EstimatorStatus()
        st.header.stamp = fs.header.stamp
        s = core.status()
        st.innovation = np.asarray(out["innovation"], float).tolist()
        st.nis = float(out["nis"])
        st.nis_mean = float(s["nis_mean"])
        st.updates, st.predictions = s["updates"], s["predictions"]
        st.rejected_nan, st.rejected_gated = s["rejected_nan"], s["rejected_gated"]
        st.rejected_stale = s["late_parts"]
        st.incomplete_samples = s["incomplete_dropped"]
        st.step_time_ms = 0.0 if offline else float(out["step_ms"])
        st.latency_ms = 0.0
        st.diverged = bool(s["diverged"])
        st.filter_type = str(s["filter_type"])
        return [("/flexobs/state", fs), ("/flexobs/joint_states", js),
                ("/flexobs/tip_pose", tp), ("/flexobs/estimator_status", st)]

    return SimpleNamespace(INPUT_TOPICS=inputs, OUTPUT_TOPICS=outputs, make_core=make_core,
                           new_state=new_state, to_part=to_part, to_messages=to_messages)

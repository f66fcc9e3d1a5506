"""The flexobs ROS interface in one place: topic names, their types, QoS profiles, the
lock-step command label.  docs/ros.md is the page of it.

Names are **relative** (``flexobs/state``, no leading slash): a node resolves them under its
namespace, so ``--ros-args -r __ns:=/arm2`` moves all of a node's topics to
``/arm2/flexobs/...`` and ``-r flexobs/state:=est2/state`` (or the absolute
``-r /flexobs/state:=/est2/state``) remaps one.  The nodes start in the root namespace, so by
default every name is exactly the ``/flexobs/...`` of before (:func:`absolute`).  The node
names (``/flexobs_estimator``, its ``~/reset`` service) and ``/diagnostics`` (global by ROS
convention, diagnostic_aggregator's) stay as they were.

Tools that watch a running system from outside (the demo's monitor, the bag recorder's
default prefix, animate, the closed-loop demo) use the absolute defaults: :data:`DEFAULT`.
"""
from __future__ import annotations

#: the group every flexobs topic lives in, relative to the node's namespace
GROUP = "flexobs"

# ------------------------------------------------------------------ topics (relative)
# the plant's measurements (the estimator's inputs)
JOINT_ANGLES = f"{GROUP}/joint_angles"
CURVATURES = f"{GROUP}/curvatures"
MEASURED_TORQUES = f"{GROUP}/measured_torques"
APPLIED_TORQUES = f"{GROUP}/applied_torques"
# the plant's ground truth (evaluation only)
TRUTH = f"{GROUP}/truth"
TRUTH_TIP_POSE = f"{GROUP}/truth/tip_pose"
# the estimator's outputs
STATE = f"{GROUP}/state"
JOINT_STATES = f"{GROUP}/joint_states"
TIP_POSE = f"{GROUP}/tip_pose"
ESTIMATOR_STATUS = f"{GROUP}/estimator_status"
# the controller's command (the plant's input with input_mode external)
TORQUE_COMMANDS = f"{GROUP}/torque_commands"
# the marker node's output
MARKERS = f"{GROUP}/markers"
#: global (ROS convention), not under the group
DIAGNOSTICS = "/diagnostics"

#: the torque stream the estimator subscribes, per its ``torque_input`` parameter
TORQUE_TOPICS = {"measured": MEASURED_TORQUES, "applied": APPLIED_TORQUES}

#: every topic with its ROS type (``pkg/msg/Type``)
TYPES = {
    JOINT_ANGLES: "sensor_msgs/msg/JointState",
    CURVATURES: "flexobs_msgs/msg/CurvatureArray",
    MEASURED_TORQUES: "sensor_msgs/msg/JointState",
    APPLIED_TORQUES: "sensor_msgs/msg/JointState",
    TRUTH: "flexobs_msgs/msg/FlexState",
    TRUTH_TIP_POSE: "geometry_msgs/msg/PoseStamped",
    STATE: "flexobs_msgs/msg/FlexState",
    JOINT_STATES: "sensor_msgs/msg/JointState",
    TIP_POSE: "geometry_msgs/msg/PoseWithCovarianceStamped",
    ESTIMATOR_STATUS: "flexobs_msgs/msg/EstimatorStatus",
    TORQUE_COMMANDS: "std_msgs/msg/Float64MultiArray",
    MARKERS: "visualization_msgs/msg/MarkerArray",
}


def absolute(name: str, namespace: str = "/") -> str:
    """The name a node in ``namespace`` resolves ``name`` to (default: the root namespace,
    the nodes' default): ``absolute(STATE) == "/flexobs/state"``."""
    if name.startswith("/"):
        return name
    return namespace.rstrip("/") + "/" + name


#: the default absolute name of every topic, ``DEFAULT[STATE] == "/flexobs/state"``
DEFAULT = {name: absolute(name) for name in TYPES}
#: the prefix of every default flexobs topic (the recorder's default selection)
DEFAULT_PREFIX = absolute(GROUP) + "/"


def input_topics(torque_input: str) -> dict[str, str]:
    """{default absolute topic: ROS type} of the estimator's three measurement streams for
    this ``torque_input`` ('measured' or 'applied')."""
    return {DEFAULT[t]: TYPES[t] for t in (JOINT_ANGLES, CURVATURES, TORQUE_TOPICS[torque_input])}


# ------------------------------------------------------------------ QoS profiles
# (rclpy is imported on first use: the bag tools and animate read the names without it)
def best_effort(depth: int):
    """rclpy QoSProfile: best effort, keep last ``depth``."""
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST,
                      depth=depth)


def reliable(depth: int):
    """rclpy QoSProfile: reliable, keep last ``depth``."""
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                      depth=depth)


#: the profiles by name: (kind, depth); module attributes (``interface.SENSOR_QOS``), made once
PROFILES = {
    "SENSOR_QOS": (best_effort, 10),        # the plant's measurement publishers (the estimator
                                            # subscribes BE sensor_qos_depth)
    "TRUTH_QOS": (reliable, 100),           # the plant's truth publishers
    "COMMAND_IN_QOS": (best_effort, 1),     # the plant's command subscription: the newest only
    "ESTIMATE_QOS": (reliable, 50),         # the estimator's four outputs
    "CONTROLLER_IN_QOS": (reliable, 10),    # the controller's estimate subscriptions
    "COMMAND_OUT_QOS": (reliable, 10),      # the controller's command publisher (the plant's
                                            # best-effort subscription matches it)
    "MARKER_IN_QOS": (best_effort, 1),      # the marker node's inputs (a timer takes the newest)
    "MARKER_OUT_QOS": (reliable, 5),        # its MarkerArray
}
#: /diagnostics publishers (rclpy's default profile, depth 10)
DIAGNOSTICS_DEPTH = 10


def __getattr__(name: str):
    if name in PROFILES:
        kind, depth = PROFILES[name]
        profile = globals()[name] = kind(depth)
        return profile
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ------------------------------------------------------------------ lock-step command label
#: label prefix of ``Float64MultiArray.layout.dim[0]`` naming the sample a command answers
STAMP_LABEL = "stamp_ns="


def command_stamp_label(stamp_ns: int) -> str:
    """The label a controller puts in ``Float64MultiArray.layout.dim[0].label`` of the command
    answering the sample of stamp ``stamp_ns`` (ros2_control's forward-command controllers
    ignore the layout, so the message stays a plain command for them)."""
    return f"{STAMP_LABEL}{int(stamp_ns)}"


def command_stamp(msg) -> int | None:
    """The stamp a command answers (its layout label), None if it names none."""
    dims = msg.layout.dim
    if not dims or not dims[0].label.startswith(STAMP_LABEL):
        return None
    try:
        return int(dims[0].label[len(STAMP_LABEL):])
    except ValueError:
        return None

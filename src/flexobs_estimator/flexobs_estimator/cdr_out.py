"""Writing the estimator's output messages straight as CDR bytes (the inverse of cdr.py).

The live node and re-estimation both publish these bytes (rclpy ``publish(bytes)``; the bag
writer takes them as they are), instead of building rclpy message objects and serialising
them (~0.4 ms a sample for the four messages; this: ~15 us).  Every per-sample output has a
fixed shape for a given node (names, frame ids, array sizes, filter type), so its bytes are
laid out once as a template (flexobs_ros.cdr_layout.build, from the message definition) and only the stamp
and the numbers are patched per sample, through a float64 view of the buffer (numpy) and
``struct.pack_into``.  A sample whose shape differs from the template's (it does not happen
with one observer, but costs nothing to handle) gets a new template.

Plain little-endian CDR as rosbags' typestore writes it (``serialize_cdr``): a 4-byte
encapsulation header ``00 01 00 00``, then the fields, each primitive aligned to its size
relative to the end of that header (so every float64 sits at an offset = 4 mod 8 of the
buffer), strings as uint32 length (with the NUL) + bytes + NUL, sequences as uint32 count
+ elements (the alignment of the first element only when there is one), padding bytes 0,
nothing after the last field.  The bytes equal rosbags' ``serialize_cdr`` of the same
message, and rclpy deserialises them (src/flexobs_estimator/test/test_cdr_out.py).

  FlexState                 Header, string[] p_names, float64[] p, p_dot, string[] q_names,
                            float64[] q, q_dot, string[] tip_names, float64[] tip_elastic,
                            tip_elastic_velocity, covariance, uint32 state_dim
  JointState                Header, string[] name, float64[] position, velocity, effort
  PoseWithCovarianceStamped Header, Pose (Point xyz, Quaternion xyzw), float64[36] covariance
  EstimatorStatus           Header, float64[] innovation, innovation_covariance (n x n,
                            row-major), float64 nis, nis_mean, uint64 x 31
                            (STATUS_COUNTERS), float64 step_time_ms, latency_ms, bool diverged,
                            partial (the output's), string filter_type
"""
from __future__ import annotations

import math
import struct

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped
from sensor_msgs.msg import JointState

from flexobs_msgs.msg import EstimatorStatus, FlexState

# the generic template machinery lives in flexobs_ros (shared with the plant's encoder)
from flexobs_ros.cdr_layout import Template, TemplateEncoder, build, fields

_POSE = struct.Struct("<7d")
# FlexState's float64 arrays, in the order of the flex_state key
_STATE_ARRAYS = ("p", "p_dot", "q", "q_dot", "tip_elastic", "tip_elastic_velocity", "covariance")
_STATUS_FIELDS = fields(EstimatorStatus)
# EstimatorStatus's uint64 counters in message order (its definition; test_cdr_out checks they
# are the core's COUNTERS)
STATUS_COUNTERS = tuple(k for k, typ in _STATUS_FIELDS.items() if typ == "uint64")
# EstimatorStatus from nis to partial: all 8-byte fields, then the two bools (no padding
# inside), packed at once at the offset of the first
_STATUS_FIRST = "nis"
_STATUS = struct.Struct(f"<2d{len(STATUS_COUNTERS)}Q2d??")


def _check_status_struct() -> None:
    names = list(_STATUS_FIELDS)
    run = [_STATUS_FIELDS[k] for k in names[names.index("nis"):names.index("partial") + 1]]
    if run != ["double"] * 2 + ["uint64"] * len(STATUS_COUNTERS) + ["double"] * 2 + ["boolean"] * 2:
        raise ImportError("EstimatorStatus.msg changed between nis and partial: update cdr_out._STATUS")


_check_status_struct()


class OutputEncoder(TemplateEncoder):
    """The four per-sample outputs of the estimator node, as CDR bytes.

    ``info``: :meth:`EstimatorCore.info` (names, state_dim); ``out``: one output dict of
    :meth:`EstimatorCore.add` (``stamp_ns``, ``estimate``, ``innovation``, ``step_ms``).
    ``wall_clock=False`` writes EstimatorStatus.step_time_ms and latency_ms as 0
    (re-estimation: deterministic bytes)."""

    def __init__(self, info: dict, frame_id: str, publish_covariance: bool = True,
                 wall_clock: bool = True):
        self.frame_id = frame_id
        self.p_names = list(info["p_names"])
        self.q_names = list(info["q_names"])
        self.tip_names = list(info["tip_names"])
        self.state_dim = int(info["state_dim"])
        self.nq = len(self.q_names)
        self.publish_covariance = publish_covariance
        self.wall_clock = wall_clock
        super().__init__()

    # -------------------------------------------------------------- flexobs_msgs/FlexState
    def _build_state(self, key) -> Template:
        return build(FlexState, {
            "header": self.frame_id, "p_names": self.p_names, "q_names": self.q_names,
            "tip_names": self.tip_names, "state_dim": self.state_dim,
            **dict(zip(_STATE_ARRAYS, key, strict=True))}, key)

    def flex_state(self, out: dict) -> bytes:
        e = out["estimate"]
        arrays = [e["p"], e["p_dot"], e["q"], e["q_dot"], e["tip_elastic"],
                  e["tip_elastic_velocity"], e["P"] if self.publish_covariance else _EMPTY]
        t = self._get("state", tuple([a.size for a in arrays]), self._build_state)
        f, sl = t.f, t.slices
        for name, a in zip(_STATE_ARRAYS, arrays, strict=True):
            f[sl[name]] = a.ravel()
        return self._finish(t, out["stamp_ns"])

    # -------------------------------------------------------------- sensor_msgs/JointState
    def _build_joints(self, key) -> Template:
        return build(JointState, {"name": self.q_names, "position": key[0], "velocity": key[1]}, key)

    def joint_state(self, out: dict) -> bytes:
        e = out["estimate"]
        q, qd = e["q"], e["q_dot"]
        t = self._get("joints", (q.size, qd.size), self._build_joints)
        t.f[t.slices["position"]] = q
        t.f[t.slices["velocity"]] = qd
        return self._finish(t, out["stamp_ns"])

    # -------------------------------------------------- geometry_msgs/PoseWithCovarianceStamped
    def _build_tip(self, key) -> Template:
        t = build(PoseWithCovarianceStamped, {"header": self.frame_id}, key)
        t.pose = t.offsets["pose.pose"]                     # position xyz, orientation xyzw
        t.cov = t.f[t.slices["pose.covariance"]].reshape(6, 6)   # a view into the buffer
        return t

    def tip_pose(self, out: dict) -> bytes:
        """End effector (rigid + elastic) in the plane: z, roll, pitch exact (0, zero
        covariance); covariance of x, y = J P J^T, of yaw = that of the last joint angle."""
        e = out["estimate"]
        t = self._get("tip", None, self._build_tip)
        pos = e["tip_position"]
        half = 0.5 * float(e["tip_yaw"])
        _POSE.pack_into(t.buf, t.pose, float(pos[0]), float(pos[1]), 0.0,
                        0.0, 0.0, math.sin(half), math.cos(half))
        t.cov[:2, :2] = e["tip_position_cov"]
        t.cov[5, 5] = e["P"][self.nq - 1, self.nq - 1]
        return self._finish(t, out["stamp_ns"])

    # ---------------------------------------------------------- flexobs_msgs/EstimatorStatus
    def _build_status(self, key) -> Template:
        n_inn, n_cov, filter_type = key
        t = build(EstimatorStatus, {"innovation": n_inn, "innovation_covariance": n_cov,
                                    "filter_type": filter_type}, key)
        t.inn, t.cov = t.slices["innovation"], t.slices["innovation_covariance"]
        t.rest = t.offsets[_STATUS_FIRST]
        return t

    def status(self, out: dict, s: dict, latency_ms: float) -> bytes:
        """``s``: :meth:`EstimatorCore.status_brief` (or ``status``)."""
        inn = out["innovation"]
        cov = out.get("innovation_cov")
        cov = _EMPTY if cov is None else np.ravel(cov)     # row-major
        t = self._get("status", (inn.size, cov.size, str(s["filter_type"])), self._build_status)
        t.f[t.inn] = inn
        t.f[t.cov] = cov
        clock = self.wall_clock
        _STATUS.pack_into(
            t.buf, t.rest, float(s["nis"]), float(s["nis_mean"]), *[s[k] for k in STATUS_COUNTERS],
            float(out["step_ms"]) if clock else 0.0, float(latency_ms) if clock else 0.0,
            bool(s["diverged"]), bool(out.get("partial", False)))
        return self._finish(t, out["stamp_ns"])


_EMPTY = np.zeros(0)

"""Writing the estimator's output messages straight as CDR bytes (the inverse of cdr.py).

The live node and re-estimation both publish these bytes (rclpy ``publish(bytes)``; the bag
writer takes them as they are), instead of building rclpy message objects and serialising
them (~0.4 ms a sample for the four messages; this: ~15 us).  Every per-sample output has a
fixed shape for a given node (names, frame ids, array sizes, filter type), so its bytes are
laid out once as a template (:class:`Layout`, from flexobs_ros.cdr_layout) and only the stamp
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
                            string filter_type
"""
from __future__ import annotations

import math
import struct

import numpy as np

from flexobs_core.estimation.config import COUNTERS

# the generic template machinery lives in flexobs_ros (shared with the plant's encoder)
from flexobs_ros.cdr_layout import Layout, Template, TemplateEncoder

_POSE = struct.Struct("<7d")
# EstimatorStatus's uint64 counters in message order: its first six fields, then the rest of
# the core's COUNTERS in their order (EstimatorStatus.msg lists them so; test_cdr_out checks)
_FIRST = ("updates", "predictions", "rejected_nan", "rejected_gated", "rejected_stale",
          "incomplete_samples")
STATUS_COUNTERS = _FIRST + tuple(k for k in COUNTERS if k not in _FIRST)
# EstimatorStatus from nis to diverged: all 8-byte fields, then the bool (no padding inside)
_STATUS = struct.Struct(f"<2d{len(STATUS_COUNTERS)}Q2d?")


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
        n_p, n_pd, n_q, n_qd, n_te, n_tv, n_cov = key
        lay = Layout()
        lay.header(self.frame_id)
        lay.strings(self.p_names)
        sl = [lay.float64s(n_p), lay.float64s(n_pd)]
        lay.strings(self.q_names)
        sl += [lay.float64s(n_q), lay.float64s(n_qd)]
        lay.strings(self.tip_names)
        sl += [lay.float64s(n_te), lay.float64s(n_tv), lay.float64s(n_cov)]
        lay.uint32(self.state_dim)
        t = Template(lay, key)
        t.slices = sl
        return t

    def flex_state(self, out: dict) -> bytes:
        e = out["estimate"]
        arrays = [e["p"], e["p_dot"], e["q"], e["q_dot"], e["tip_elastic"],
                  e["tip_elastic_velocity"], e["P"] if self.publish_covariance else _EMPTY]
        t = self._get("state", tuple([a.size for a in arrays]), self._build_state)
        f = t.f
        for sl, a in zip(t.slices, arrays, strict=True):
            f[sl] = a.ravel()
        return self._finish(t, out["stamp_ns"])

    # -------------------------------------------------------------- sensor_msgs/JointState
    def _build_joints(self, key) -> Template:
        lay = Layout()
        lay.header("")
        lay.strings(self.q_names)
        pos, vel = lay.float64s(key[0]), lay.float64s(key[1])
        lay.float64s(0)                               # effort
        t = Template(lay, key)
        t.slices = pos, vel
        return t

    def joint_state(self, out: dict) -> bytes:
        e = out["estimate"]
        q, qd = e["q"], e["q_dot"]
        t = self._get("joints", (q.size, qd.size), self._build_joints)
        t.f[t.slices[0]] = q
        t.f[t.slices[1]] = qd
        return self._finish(t, out["stamp_ns"])

    # -------------------------------------------------- geometry_msgs/PoseWithCovarianceStamped
    def _build_tip(self, key) -> Template:
        lay = Layout()
        lay.header(self.frame_id)
        pose = lay.here(8)
        lay.float64s(7, sequence=False)               # position xyz, orientation xyzw
        cov = lay.float64s(36, sequence=False)        # x y z roll pitch yaw, row-major
        t = Template(lay, key)
        t.pose = pose
        t.cov = t.f[cov].reshape(6, 6)                # a view into the buffer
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
        lay = Layout()
        lay.header("")
        inn = lay.float64s(n_inn)
        cov = lay.float64s(n_cov)
        rest = lay.here(8)
        lay.buf += bytes(_STATUS.size)
        lay.string(filter_type)
        t = Template(lay, key)
        t.inn, t.cov, t.rest = inn, cov, rest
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
            bool(s["diverged"]))
        return self._finish(t, out["stamp_ns"])


_EMPTY = np.zeros(0)

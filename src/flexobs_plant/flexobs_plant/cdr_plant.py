"""The plant node's per-sample messages written straight as CDR bytes.

The node publishes these bytes (rclpy ``publish(bytes)``) instead of building rclpy message
objects per sample, as the estimator does with its outputs (flexobs_estimator.cdr_out).
Every message of the plant has a fixed shape for a given mechanism (names, frame ids, array
sizes), so its bytes are laid out once as a template (flexobs_ros.cdr_layout.build: the field order
and types from the message definitions) and only the
stamp and the numbers are patched per sample; values are copied bit for bit (NaN as they
are).  A sample whose array sizes differ from the template's (it does not happen with one
mechanism) gets a new template, so the bytes always follow the arrays as given.  The bytes
equal rosbags' ``serialize_cdr`` of the messages the node built field by field before, and
rclpy deserialises them (src/flexobs_plant/test/test_cdr_plant.py).

  /flexobs/joint_angles      JointState      Header(""), name, position = angles
  /flexobs/curvatures        CurvatureArray  Header(mechanism name), names, curvature
  /flexobs/measured_torques  JointState      Header(""), name, effort = torques
  /flexobs/applied_torques   JointState      Header(""), name, effort = applied_torques
  /flexobs/truth             FlexState       Header(frame_id), p_names, p = x, p_dot = v,
                                             q_names, q = x[:nq], q_dot = v[:nq],
                                             tip_names ["tip_x", "tip_y"], tip_elastic,
                                             tip_elastic_velocity, covariance empty (truth),
                                             state_dim = 2 len(p_names)
  /flexobs/truth/tip_pose    PoseStamped     Header(frame_id), position (tip x, tip y, 0),
                                             orientation = yaw x[nq - 1] about z
"""
from __future__ import annotations

import math
import struct

from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import JointState

from flexobs_msgs.msg import CurvatureArray, FlexState
from flexobs_ros.cdr_layout import Template, TemplateEncoder, build

_POSE = struct.Struct("<7d")
TIP_NAMES = ("tip_x", "tip_y")


class PlantEncoder(TemplateEncoder):
    """The plant node's per-sample messages as CDR bytes, one method per topic.

    ``s``: one sample dict of the simulation worker (numpy float64 arrays ``angles``,
    ``curvatures``, ``torques``, ``applied_torques``, ``x``, ``v``, ``tip``, ``tip_elastic``,
    ``tip_elastic_velocity``); ``stamp_ns``: its stamp [ns].  Each method returns ``bytes``
    (what rclpy's ``Publisher.publish`` takes raw)."""

    def __init__(self, angle_names, curv_names, torque_names, mech_name: str, p_names,
                 q_names, frame_id: str):
        self.angle_names = list(angle_names)
        self.curv_names = list(curv_names)
        self.torque_names = list(torque_names)
        self.mech_name = mech_name
        self.p_names = list(p_names)
        self.q_names = list(q_names)
        self.nq = len(self.q_names)
        self.frame_id = frame_id
        self.state_dim = 2 * len(self.p_names)
        # built once here for the sizes the names imply (patched per sample from then on)
        na, nc, nt, r = (len(self.angle_names), len(self.curv_names), len(self.torque_names),
                         len(self.p_names))
        super().__init__()
        self._get("angles", na, self._build_angles)
        self._get("curv", nc, self._build_curv)
        self._get("torques", nt, self._build_effort)
        self._get("applied", nt, self._build_effort)
        nt2 = len(TIP_NAMES)                          # tip_elastic(_velocity): x, y
        self._get("truth", (r, r, nt2, nt2), self._build_truth)
        self._get("tip", None, self._build_tip)

    # -------------------------------------------------------------- sensor_msgs/JointState
    def _joint_state(self, names, field: str, n: int) -> Template:
        """A JointState whose only numbers are ``field`` (position or effort), n of them."""
        t = build(JointState, {"name": names, field: n}, n)
        t.sl = t.slices[field]
        return t

    def _build_angles(self, n: int) -> Template:
        return self._joint_state(self.angle_names, "position", n)

    def _array(self, kind: str, a, builder, stamp_ns: int) -> bytes:
        """A message whose only number field is the array ``a`` (template ``kind``)."""
        t = self._get(kind, a.size, builder)
        t.f[t.sl] = a
        return self._finish(t, stamp_ns)

    def _build_effort(self, n: int) -> Template:
        return self._joint_state(self.torque_names, "effort", n)

    def joint_angles(self, s: dict, stamp_ns: int) -> bytes:
        """/flexobs/joint_angles: the measured angles (position)."""
        return self._array("angles", s["angles"], self._build_angles, stamp_ns)

    def measured_torques(self, s: dict, stamp_ns: int) -> bytes:
        """/flexobs/measured_torques: the measured torques (effort)."""
        return self._array("torques", s["torques"], self._build_effort, stamp_ns)

    def applied_torques(self, s: dict, stamp_ns: int) -> bytes:
        """/flexobs/applied_torques: the torques applied over the next interval (effort)."""
        return self._array("applied", s["applied_torques"], self._build_effort, stamp_ns)

    # ------------------------------------------------------- flexobs_msgs/CurvatureArray
    def _build_curv(self, n: int) -> Template:
        t = build(CurvatureArray, {"header": self.mech_name, "names": self.curv_names, "curvature": n}, n)
        t.sl = t.slices["curvature"]
        return t

    def curvatures(self, s: dict, stamp_ns: int) -> bytes:
        """/flexobs/curvatures: the measured curvatures."""
        return self._array("curv", s["curvatures"], self._build_curv, stamp_ns)

    # -------------------------------------------------------------- flexobs_msgs/FlexState
    def _build_truth(self, key) -> Template:
        n_x, n_v, n_te, n_tv = key
        # no covariance: this is the truth
        return build(FlexState, {
            "header": self.frame_id, "p_names": self.p_names, "p": n_x, "p_dot": n_v,
            "q_names": self.q_names, "q": min(self.nq, n_x), "q_dot": min(self.nq, n_v),
            "tip_names": TIP_NAMES, "tip_elastic": n_te, "tip_elastic_velocity": n_tv,
            "state_dim": self.state_dim}, key)

    def truth(self, s: dict, stamp_ns: int) -> bytes:
        """/flexobs/truth: the simulator's ground truth (no covariance)."""
        x, v, te, tv = s["x"], s["v"], s["tip_elastic"], s["tip_elastic_velocity"]
        t = self._get("truth", (x.size, v.size, te.size, tv.size), self._build_truth)
        f, sl, nq = t.f, t.slices, self.nq
        f[sl["p"]] = x
        f[sl["p_dot"]] = v
        f[sl["q"]] = x[:nq]
        f[sl["q_dot"]] = v[:nq]
        f[sl["tip_elastic"]] = te
        f[sl["tip_elastic_velocity"]] = tv
        return self._finish(t, stamp_ns)

    # ------------------------------------------------------------ geometry_msgs/PoseStamped
    def _build_tip(self, key) -> Template:
        t = build(PoseStamped, {"header": self.frame_id}, key)
        t.pose = t.offsets["pose"]                    # position xyz, orientation xyzw
        return t

    def truth_tip_pose(self, s: dict, stamp_ns: int) -> bytes:
        """/flexobs/truth/tip_pose: the true tip position (z = 0), yaw = last joint angle."""
        t = self._get("tip", None, self._build_tip)
        tip = s["tip"]
        half = 0.5 * float(s["x"][self.nq - 1])
        _POSE.pack_into(t.buf, t.pose, float(tip[0]), float(tip[1]), 0.0,
                        0.0, 0.0, math.sin(half), math.cos(half))
        return self._finish(t, stamp_ns)

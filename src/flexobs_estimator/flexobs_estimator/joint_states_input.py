"""ros2_control's ``/joint_states`` as estimator input (issue #17).

``joint_state_broadcaster`` publishes one ``sensor_msgs/JointState`` with the ``position`` (and
``velocity``, ``effort``) of *every* joint of the robot, in its own order and under its own
joint names.  :class:`JointStatesInput` turns one such message into the estimator's parts: the
angle part (the positions of the joints carrying the mechanism's angle sensors) and, if asked,
the torque part (the efforts of its actuated joints), each in the mechanism's order and names;
other joints are ignored.  Names are mapped by a parameter string ``"robot_joint=flexobs_name,
..."`` (empty: the robot's joint names *are* the mechanism's).  No ROS here: plain lists and
arrays, tested alone.
"""
from __future__ import annotations

import numpy as np


def parse_name_map(text: str, targets, what: str) -> dict[str, str]:
    """``"shoulder=q1, elbow=q2"`` -> {flexobs name: robot joint}; every target named at most
    once, every flexobs name one of ``targets`` (ValueError naming the entry otherwise).  Empty
    text: the identity on ``targets``."""
    out: dict[str, str] = {}
    for item in (t.strip() for t in str(text).split(",")):
        if not item:
            continue
        robot, sep, ours = (x.strip() for x in item.partition("="))
        if not sep or not robot or not ours:
            raise ValueError(f"{what} entry {item!r}: expected robot_joint=name")
        if ours not in targets:
            raise ValueError(f"{what} entry {item!r}: {ours!r} is not one of {', '.join(targets)}")
        if ours in out:
            raise ValueError(f"{what}: {ours!r} mapped twice")
        out[ours] = robot
    if not out:
        return {n: n for n in targets}
    missing = [n for n in targets if n not in out]
    if missing:
        raise ValueError(f"{what}: no joint mapped to {', '.join(missing)}")
    return out


class JointStatesInput:
    """One ``/joint_states`` message -> [(kind, names, values)] parts for EstimatorCore.add.

    ``angle_names``/``torque_names``: the mechanism's (``EstimatorCore.expected``); ``angles``,
    ``efforts``: the name maps (:func:`parse_name_map`); ``use_effort``: take the torque part
    from ``effort`` (False: the torques come from their own topic)."""

    def __init__(self, angle_names, torque_names, angles: str = "", efforts: str = "",
                 use_effort: bool = True):
        self.angle_names, self.torque_names = list(angle_names), list(torque_names)
        self.angle_map = parse_name_map(angles, self.angle_names, "joint_states_angles")
        self.effort_map = parse_name_map(efforts, self.torque_names, "joint_states_efforts") \
            if use_effort else None
        self._cache: dict[tuple, tuple] = {}
        self.missing_joints = 0      # messages lacking a mapped joint (that part skipped)

    def _index(self, names: tuple) -> tuple:
        idx = self._cache.get(names)
        if idx is None:
            where = {n: i for i, n in enumerate(names)}
            ia = [where.get(self.angle_map[n]) for n in self.angle_names]
            it = None if self.effort_map is None else [where.get(self.effort_map[n]) for n in self.torque_names]
            idx = (None if None in ia else np.array(ia, dtype=np.intp),
                   None if it is None or None in it else np.array(it, dtype=np.intp))
            if len(self._cache) < 64:    # a driver repeats one layout: a few entries at most
                self._cache[names] = idx
        return idx

    def parts(self, names, position, effort) -> list[tuple[str, list[str], np.ndarray]]:
        """The angle part (and the torque part) of one message; a part whose joints are not all
        in the message, or whose array is shorter than the names, is left out (counted in
        ``missing_joints``)."""
        ia, it = self._index(tuple(names))
        n = len(names)
        out = []
        if ia is not None and len(position) == n:
            out.append(("angles", self.angle_names, np.asarray(position, float)[ia]))
        else:
            self.missing_joints += 1
        if self.effort_map is not None:
            if it is not None and len(effort) == n:
                out.append(("torques", self.torque_names, np.asarray(effort, float)[it]))
            else:
                self.missing_joints += 1
        return out

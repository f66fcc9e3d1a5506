"""cdr.StampedArrays reads what rclpy serialises (every alignment case) and rejects garbage."""
from __future__ import annotations

import math

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState

from flexobs_estimator.cdr import CdrError, StampedArrays, stamped_arrays
from flexobs_msgs.msg import CurvatureArray


@pytest.mark.parametrize("frame", ["", "w", "ab", "abc", "abcd", "paper-six-bar"])
@pytest.mark.parametrize("names", [[], ["q1"], ["q1", "q22", "q333"], ["a" * 7, "", "é"]])
def test_joint_state_all_alignments(frame, names):
    n = len(names)
    m = JointState(name=names, position=[0.5 * i + 0.1 for i in range(n)],
                   effort=[-1.0 * i for i in range(n)])
    m.header.frame_id = frame
    m.header.stamp.sec, m.header.stamp.nanosec = 1_797_000_000, 999_999_999
    stamp, got_names, (pos, vel, eff) = StampedArrays(3).parse(serialize_message(m))
    assert stamp == 1_797_000_000_999_999_999
    assert got_names == names
    np.testing.assert_array_equal(pos, m.position)
    assert vel.size == 0
    np.testing.assert_array_equal(eff, m.effort)


def test_curvature_array_and_name_cache():
    p = StampedArrays(1)
    for k in range(3):
        m = CurvatureArray(names=["gamma1", "gamma2", "gamma4"], curvature=[1e-3 * k, -2e-3, 3e-5])
        m.header.frame_id = "paper-six-bar"
        m.header.stamp.sec = -5 + k   # before the epoch too
        stamp, names, (c,) = p.parse(serialize_message(m))
        assert stamp == (-5 + k) * 10**9 and names == ["gamma1", "gamma2", "gamma4"]
        np.testing.assert_array_equal(c, m.curvature)


def test_garbage_rejected():
    good = serialize_message(JointState(name=["q1", "q2"], position=[1.0, 2.0]))
    p = StampedArrays(3)
    for bad in (b"", b"\x00\x01\x00\x00", good[:20], good[:-20], b"\x00\x00" + good[2:],
                good[:12] + b"\xff\xff\xff\x7f" + good[16:]):
        with pytest.raises(CdrError):
            p.parse(bad)


def test_kept_layout_same_results_and_checks():
    """After one message, the parser reads same-layout messages from the kept offsets: the
    results equal a fresh full parse's, a changed layout is parsed in full, garbage still raises."""
    p = StampedArrays(3)
    rng = np.random.default_rng(0)
    msgs = []
    for names, frame in ((["q1", "q2", "q3"], "w"), (["q1", "q2", "q3"], "w"), (["q1", "q2"], "w"),
                         (["q1", "q2", "q3"], "w"), (["q1", "q2", "q4"], "w"), (["q1", "q2", "q4"], "wx")):
        n = len(names)
        for k in range(3):
            vel = [] if k else rng.normal(size=n).tolist()
            m = JointState(name=names, position=rng.normal(size=n).tolist(), velocity=vel,
                           effort=[math.nan, -0.0, math.inf][:n])
            m.header.frame_id = frame
            m.header.stamp.sec, m.header.stamp.nanosec = -3 + k, 7 * k
            msgs.append(serialize_message(m))
    for raw in msgs:
        got, want = p.parse(raw), StampedArrays(3).parse(raw)
        assert got[0] == want[0] and got[1] == want[1]
        for a, b in zip(got[2], want[2], strict=True):
            np.testing.assert_array_equal(a, b)
    good = msgs[-1]
    p.parse(good)
    for bad in (good[:-20], good[:40], b"\x00\x00" + good[2:],
                good[:12] + b"\xff\xff\xff\x7f" + good[16:]):
        with pytest.raises(CdrError):
            p.parse(bad)
        np.testing.assert_array_equal(p.parse(good)[2][0], StampedArrays(3).parse(good)[2][0])


@pytest.mark.parametrize("msg_class, field, want", [(JointState, "position", (3, 0)),
                                                     (JointState, "effort", (3, 2)),
                                                     (CurvatureArray, "curvature", (1, 0))])
def test_parser_and_field_from_the_definition(msg_class, field, want):
    """The parser's array count and the field's index come from the message definition, and
    read the field a message object carries."""
    parser, which = stamped_arrays(msg_class, field)
    assert (parser.n_arrays, which) == want
    m = msg_class()
    names = ["a", "b"]
    setattr(m, "name" if msg_class is JointState else "names", names)
    for f in ("position", "velocity", "effort", "curvature"):
        if hasattr(m, f):
            setattr(m, f, [float(len(f)), -1.5] if f == field else [])
    got = parser.parse(serialize_message(m))[2][which]
    np.testing.assert_array_equal(got, [float(len(field)), -1.5])


def test_a_definition_of_another_shape_is_refused():
    from geometry_msgs.msg import PoseStamped
    with pytest.raises(ValueError, match="not Header, string"):
        stamped_arrays(PoseStamped, "pose")
    with pytest.raises(ValueError, match="no float64"):
        stamped_arrays(JointState, "name")

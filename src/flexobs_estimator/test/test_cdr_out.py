"""cdr_out.OutputEncoder writes, for every output type of the estimator node, the bytes of
rosbags' ``serialize_cdr`` of the message built field by field (as the node did before it
published bytes), and rclpy deserialises them to the same message: every alignment case of
the frame ids, names and sizes, edge values (NaN, inf, -0.0, negative stamps, counters at
0 and 2^64 - 1, empty strings and arrays), template rebuilds when a shape changes."""
from __future__ import annotations

import math

import numpy as np
import pytest
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState

from flexobs_core.estimation.config import COUNTERS
from flexobs_estimator.bag_types import rclpy_to_rosbags, typestore
from flexobs_estimator.cdr_out import STATUS_COUNTERS, OutputEncoder
from flexobs_msgs.msg import EstimatorStatus, FlexState

TYPES = {"state": (FlexState, "flexobs_msgs/msg/FlexState"),
         "joints": (JointState, "sensor_msgs/msg/JointState"),
         "tip": (PoseWithCovarianceStamped, "geometry_msgs/msg/PoseWithCovarianceStamped"),
         "status": (EstimatorStatus, "flexobs_msgs/msg/EstimatorStatus")}


def make_info(r: int, nq: int = 3, p_names=None, q_names=None, tip_names=("tip_x", "tip_y")):
    return {"p_names": list(p_names or [f"p{i}" for i in range(r)]),
            "q_names": list(q_names or [f"q{i + 1}" for i in range(nq)]),
            "tip_names": list(tip_names), "state_dim": 2 * r, "filter_type": "reduced"}


def make_out(rng, info, stamp_ns, special=(), n_inn=6):
    r, nq = len(info["p_names"]), len(info["q_names"])
    z = rng.normal(size=2 * r) * 10.0 ** rng.integers(-6, 3, size=2 * r)
    for i, v in enumerate(special):
        z[i % z.size] = v
    P = rng.normal(size=(2 * r, 2 * r))
    P = P @ P.T
    if special:
        P[0, 1] = special[0]
    e = {"t": 0.0, "p": z[:r].copy(), "p_dot": z[r:].copy(), "q": z[:nq].copy(),
         "q_dot": z[r:r + nq].copy(), "tip_elastic": z[r - 2:r].copy(),
         "tip_elastic_velocity": z[-2:].copy(), "tip_position": rng.normal(size=2),
         "tip_position_cov": P[:2, :2] * 1e-3, "tip_yaw": float(z[nq - 1]), "P": P}
    inn = rng.normal(size=n_inn)
    S = rng.normal(size=(n_inn, n_inn))
    S = S @ S.T
    if special:
        inn[0] = special[-1]
    if n_inn > 1:
        S[0, :] = S[:, 0] = math.nan      # a row the update did not carry
        S[1, 1] = special[0] if special else S[1, 1]
    return {"stamp_ns": stamp_ns, "estimate": e, "innovation": inn, "innovation_cov": S,
            "step_ms": float(rng.uniform(0, 3)), "partial": bool(rng.integers(0, 2))}


def make_status(rng, big=False, filter_type="reduced"):
    top = 2**64 - 1 if big else 1000
    s = {k: int(rng.integers(0, top // 2, dtype=np.uint64)) for k in COUNTERS}
    if big:
        s["updates"] = 2**64 - 1
        s["predictions"] = 0
    s.update(nis=float(rng.uniform(0, 20)), nis_mean=math.nan if big else 5.5,
             diverged=bool(big), filter_type=filter_type)
    return s


def reference(info, frame_id, out, s, lat, cov=True, wall_clock=True):
    """The four messages built field by field, as the node built them before cdr_out."""
    e = out["estimate"]
    sec, nsec = divmod(out["stamp_ns"], 1_000_000_000)
    st = FlexState()
    st.header.stamp.sec, st.header.stamp.nanosec = sec, nsec
    st.header.frame_id = frame_id
    st.p_names, st.p, st.p_dot = info["p_names"], e["p"].tolist(), e["p_dot"].tolist()
    st.q_names, st.q, st.q_dot = info["q_names"], e["q"].tolist(), e["q_dot"].tolist()
    st.tip_names = info["tip_names"]
    st.tip_elastic = e["tip_elastic"].tolist()
    st.tip_elastic_velocity = e["tip_elastic_velocity"].tolist()
    if cov:
        st.covariance = e["P"].ravel().tolist()
    st.state_dim = info["state_dim"]
    js = JointState()
    js.header.stamp = st.header.stamp
    js.name, js.position, js.velocity = info["q_names"], st.q, st.q_dot
    tp = PoseWithCovarianceStamped()
    tp.header = st.header
    pos = e["tip_position"]
    tp.pose.pose.position.x, tp.pose.pose.position.y = float(pos[0]), float(pos[1])
    yaw = float(e["tip_yaw"])
    o = tp.pose.pose.orientation
    o.z, o.w = math.sin(0.5 * yaw), math.cos(0.5 * yaw)
    c = np.zeros((6, 6))
    c[:2, :2] = e["tip_position_cov"]
    nq = len(info["q_names"])
    c[5, 5] = float(e["P"][nq - 1, nq - 1])
    tp.pose.covariance = c.ravel().tolist()
    m = EstimatorStatus()
    m.header.stamp = st.header.stamp
    m.innovation = out["innovation"].tolist()
    m.innovation_covariance = out["innovation_cov"].ravel().tolist()     # row-major
    m.nis, m.nis_mean = float(s["nis"]), float(s["nis_mean"])
    for k in COUNTERS:              # every counter, by name (rclpy checks each exists)
        setattr(m, k, s[k])
    m.step_time_ms = float(out["step_ms"]) if wall_clock else 0.0
    m.latency_ms = float(lat) if wall_clock else 0.0
    m.diverged = bool(s["diverged"])
    m.partial = bool(out["partial"])
    m.filter_type = s["filter_type"]
    return {"state": st, "joints": js, "tip": tp, "status": m}


def encode(enc, out, s, lat):
    return {"state": enc.flex_state(out), "joints": enc.joint_state(out),
            "tip": enc.tip_pose(out), "status": enc.status(out, s, lat)}


def check(enc, info, frame_id, out, s, lat, cov=True, wall_clock=True):
    got = encode(enc, out, s, lat)
    ref = reference(info, frame_id, out, s, lat, cov, wall_clock)
    store = typestore()
    for kind, (cls, typename) in TYPES.items():
        data = got[kind]
        assert type(data) is bytes   # what rclpy's Publisher.publish takes raw
        want = bytes(store.serialize_cdr(rclpy_to_rosbags(ref[kind], typename), typename))
        assert data == want, f"{kind}: bytes differ from rosbags' serialize_cdr"
        # rclpy reads them back to the same message (bit for bit: re-encoded to the same bytes)
        back = deserialize_message(data, cls)
        again = bytes(store.serialize_cdr(rclpy_to_rosbags(back, typename), typename))
        assert again == data, f"{kind}: rclpy round trip changed the message"
    return got


@pytest.mark.parametrize("frame_id", ["", "w", "ab", "abc", "world", "paper-six-bar", "é"])
@pytest.mark.parametrize("r", [1, 3, 10])
def test_every_output_equals_rosbags_serialize_cdr(frame_id, r):
    rng = np.random.default_rng(r + len(frame_id))
    names = [["p"] * r, [f"long_name_{i}" * (i % 3) for i in range(r)]]
    for p_names in names:
        info = make_info(r, nq=min(3, r), p_names=p_names)
        enc = OutputEncoder(info, frame_id)
        for k in range(3):   # the template is patched: no value of a sample leaks into the next
            out = make_out(rng, info, 1_797_000_000 * 10**9 + k * 2_000_000 + 999_999_999 * (k == 2))
            check(enc, info, frame_id, out, make_status(rng), rng.uniform(0, 5))


@pytest.mark.parametrize("special", [
    (math.nan, -math.nan, math.inf, -math.inf, -0.0, 5e-324, 1.7976931348623157e308),
    (-1.0, -2.5e-9, -1e300),
])
def test_edge_values(special):
    rng = np.random.default_rng(7)
    info = make_info(10)
    enc = OutputEncoder(info, "world")
    for stamp in (0, -1, -5 * 10**9 + 1, 2**31 * 10**9 - 1):      # before the epoch too
        out = make_out(rng, info, stamp, special)
        out["estimate"]["tip_yaw"] = special[0]
        out["estimate"]["tip_position"][1] = special[1]
        check(enc, info, "world", out, make_status(rng, big=True), special[-1])


def test_no_covariance_wall_clock_off_and_shape_changes():
    rng = np.random.default_rng(3)
    info = make_info(4, q_names=["a", "", "ccc"], tip_names=())
    enc = OutputEncoder(info, "", publish_covariance=False, wall_clock=False)
    out = make_out(rng, info, 10**9)
    check(enc, info, "", out, make_status(rng), 1.0, cov=False, wall_clock=False)
    st = deserialize_message(enc.flex_state(out), FlexState)
    assert len(st.covariance) == 0 and list(st.q_names) == ["a", "", "ccc"]
    status = deserialize_message(enc.status(out, make_status(rng), 1.0), EstimatorStatus)
    assert status.step_time_ms == 0.0 and status.latency_ms == 0.0
    # another innovation size, another filter type (string length: alignment), empty arrays
    for n_inn, ftype in ((0, ""), (3, "full"), (6, "reduced"), (0, "x" * 9)):
        out = make_out(rng, info, 2 * 10**9, n_inn=n_inn)
        out["estimate"]["tip_elastic"] = np.zeros(0)
        check(enc, info, "", out, make_status(rng, filter_type=ftype), 2.0, cov=False,
              wall_clock=False)
    enc.publish_covariance, enc.wall_clock = True, True
    check(enc, info, "", make_out(rng, info, 3 * 10**9), make_status(rng), 3.0)


def test_status_carries_every_core_counter_by_name_in_message_order():
    """EstimatorStatus has one uint64 field per counter of flexobs_core.estimation.config.COUNTERS
    (the one counter list), in the order the encoder writes them."""
    fields = [n for n, t in EstimatorStatus.get_fields_and_field_types().items() if t == "uint64"]
    assert fields == list(STATUS_COUNTERS) and sorted(fields) == sorted(COUNTERS)

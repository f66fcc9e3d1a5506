"""cdr_plant.PlantEncoder writes, for every per-sample message of the plant node, the bytes of
rosbags' ``serialize_cdr`` of the message built field by field (as the node did before it
published bytes), and rclpy deserialises them to the same message: every alignment case of
the frame ids and names, the six-bar's own names, edge values (NaN with sign and payload,
inf, -0.0, subnormals, stamps around whole seconds and before the epoch), template
rebuilds when an array size changes; ``PlantNode._publish`` publishes those bytes, the
truth topics only with ``publish_truth``."""
from __future__ import annotations

import math
import struct
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from rclpy.serialization import deserialize_message
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from sensor_msgs.msg import JointState

from flexobs_msgs.msg import CurvatureArray, FlexState
from flexobs_plant import sim_worker
from flexobs_plant.cdr_plant import PlantEncoder
from flexobs_plant.plant_node import PlantNode

KINDS = {"angles": (JointState, "sensor_msgs/msg/JointState"),
         "curv": (CurvatureArray, "flexobs_msgs/msg/CurvatureArray"),
         "torque": (JointState, "sensor_msgs/msg/JointState"),
         "applied": (JointState, "sensor_msgs/msg/JointState"),
         "truth": (FlexState, "flexobs_msgs/msg/FlexState"),
         "tip": (PoseStamped, "geometry_msgs/msg/PoseStamped")}
SENSORS = ("angles", "curv", "torque", "applied")
NAN_PAYLOAD = struct.unpack("<d", struct.pack("<Q", 0xFFF8_0000_0000_0123))[0]   # -NaN, payload
SPECIAL = (math.nan, -math.nan, NAN_PAYLOAD, math.inf, -math.inf, -0.0, 5e-324,
           1.7976931348623157e308, -2.5e-9)
STAMPS = (0, 1, 999_999_999, 10**9, 10**9 + 1, 1_797_000_000 * 10**9 + 999_999_999,
          -1, -10**9, -5 * 10**9 + 1, 2**31 * 10**9 - 1, -(2**31) * 10**9)


# ------------------------------------------------------------------ rosbags reference
def _msg_dir() -> Path:
    try:
        from ament_index_python.packages import get_package_share_directory

        d = Path(get_package_share_directory("flexobs_msgs")) / "msg"
        if any(d.glob("*.msg")):
            return d
    except Exception:  # noqa: BLE001 - not on the ament index: the source tree
        pass
    return Path(__file__).resolve().parents[2] / "flexobs_msgs" / "msg"


@pytest.fixture(scope="module")
def store():
    """rosbags' Jazzy typestore plus the flexobs_msgs types (from their .msg files)."""
    st = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for path in sorted(_msg_dir().glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"flexobs_msgs/msg/{path.stem}"))
    st.register(types)
    return st


def to_rosbags(store, msg, typename: str):
    """The rosbags message of an rclpy one, field by field."""
    kw = {}
    for name, ftype in msg.get_fields_and_field_types().items():
        v = getattr(msg, name)
        if hasattr(v, "get_fields_and_field_types"):
            pkg, _, t = ftype.partition("/")
            kw[name] = to_rosbags(store, v, f"{pkg}/msg/{t}")
        elif ftype.startswith(("sequence<double", "double[")):
            kw[name] = np.array(v, dtype=np.float64)
        elif ftype.startswith("sequence<"):
            kw[name] = list(v)
        else:
            kw[name] = v
    return store.types[typename](**kw)


def serialize(store, msg, typename: str) -> bytes:
    return bytes(store.serialize_cdr(to_rosbags(store, msg, typename), typename))


# ------------------------------------------------------------------ samples, old messages
def make_cfg(angle_names=("q1", "q2", "q3"), curv_names=("gamma1", "gamma2", "gamma4"),
             torque_names=("T1", "T2", "T3"), mech_name="paper-six-bar", n_u=4,
             q_names=("q1", "q2", "q3"), frame_id="world"):
    q = list(q_names)
    return SimpleNamespace(angle_names=list(angle_names), curv_names=list(curv_names),
                           torque_names=list(torque_names), mech_name=mech_name,
                           q_names=q, p_names=q + [f"u{i}" for i in range(n_u)],
                           frame_id=frame_id)


def encoder(cfg) -> PlantEncoder:
    return PlantEncoder(cfg.angle_names, cfg.curv_names, cfg.torque_names, cfg.mech_name,
                        cfg.p_names, cfg.q_names, cfg.frame_id)


def make_sample(rng, cfg, special=(), sizes=None):
    """One sample as the plant's worker hands it over (sim_worker frame: read-only views)."""
    r = len(cfg.p_names)
    sz = {"t": 1, "angles": len(cfg.angle_names), "curvatures": len(cfg.curv_names),
          "torques": len(cfg.torque_names), "applied_torques": len(cfg.torque_names),
          "x": r, "v": r, "tip": 2, "tip_elastic": 2, "tip_elastic_velocity": 2}
    sz.update(sizes or {})
    n = sum(sz.values())
    a = rng.normal(size=n) * 10.0 ** rng.integers(-8, 4, size=n)
    if special:   # every other value: each field of 2 or more gets some
        for j in range(1, n, 2):
            a[j] = special[(j // 2) % len(special)]
    return sim_worker.unpacker(sz)(a.tobytes())


def reference(cfg, s, stamp_ns: int) -> dict:
    """The six messages built field by field, as PlantNode._publish built them before cdr_plant."""
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    ja = JointState()
    ja.header.stamp.sec, ja.header.stamp.nanosec = sec, nsec
    ja.name = cfg.angle_names
    ja.position = s["angles"].tolist()
    cu = CurvatureArray()
    cu.header.stamp = ja.header.stamp
    cu.header.frame_id = cfg.mech_name
    cu.names = cfg.curv_names
    cu.curvature = s["curvatures"].tolist()
    tq = JointState()
    tq.header.stamp = ja.header.stamp
    tq.name = cfg.torque_names
    tq.effort = s["torques"].tolist()
    ap = JointState()
    ap.header.stamp = ja.header.stamp
    ap.name = cfg.torque_names
    ap.effort = s["applied_torques"].tolist()
    nq = len(cfg.q_names)
    tr = FlexState()
    tr.header.stamp = ja.header.stamp
    tr.header.frame_id = cfg.frame_id
    tr.p_names = cfg.p_names
    tr.p = s["x"].tolist()
    tr.p_dot = s["v"].tolist()
    tr.q_names = cfg.q_names
    tr.q = tr.p[:nq]
    tr.q_dot = tr.p_dot[:nq]
    tr.tip_names = ["tip_x", "tip_y"]
    tr.tip_elastic = s["tip_elastic"].tolist()
    tr.tip_elastic_velocity = s["tip_elastic_velocity"].tolist()
    tr.state_dim = 2 * len(cfg.p_names)
    tp = PoseStamped()
    tp.header = tr.header
    tp.pose.position.x, tp.pose.position.y = float(s["tip"][0]), float(s["tip"][1])
    yaw = float(s["x"][nq - 1])
    o = tp.pose.orientation
    o.x, o.y, o.z, o.w = 0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)
    return {"angles": ja, "curv": cu, "torque": tq, "applied": ap, "truth": tr, "tip": tp}


def encode(enc, s, stamp_ns: int) -> dict:
    return {"angles": enc.joint_angles(s, stamp_ns), "curv": enc.curvatures(s, stamp_ns),
            "torque": enc.measured_torques(s, stamp_ns),
            "applied": enc.applied_torques(s, stamp_ns), "truth": enc.truth(s, stamp_ns),
            "tip": enc.truth_tip_pose(s, stamp_ns)}


def check_bytes(store, got: dict, ref: dict) -> None:
    for kind, data in got.items():
        cls, typename = KINDS[kind]
        assert type(data) is bytes, kind   # what rclpy's Publisher.publish takes raw
        want = serialize(store, ref[kind], typename)
        assert data == want, f"{kind}: bytes differ from rosbags' serialize_cdr"
        # rclpy reads them back to the same message (bit for bit: re-encoded to the same bytes)
        back = deserialize_message(data, cls)
        assert serialize(store, back, typename) == data, f"{kind}: rclpy round trip changed it"


def check(store, enc, cfg, s, stamp_ns: int) -> dict:
    got = encode(enc, s, stamp_ns)
    check_bytes(store, got, reference(cfg, s, stamp_ns))
    return got


# ------------------------------------------------------------------ tests
@pytest.mark.parametrize("frame_id", ["", "w", "ab", "abc", "world", "paper-six-bar", "é"])
@pytest.mark.parametrize("mech_name", ["", "m", "mechanism", "paper-six-bar"])
def test_every_message_equals_rosbags_serialize_cdr(store, frame_id, mech_name):
    rng = np.random.default_rng(len(frame_id) + 10 * len(mech_name))
    for names, n_u in (((), 0), (("a",), 1), (("ab", "", "abcde", "q_long_name"), 5)):
        cfg = make_cfg(angle_names=names, curv_names=names[::-1], torque_names=names[:2],
                       mech_name=mech_name, n_u=n_u, q_names=names or ("q",),
                       frame_id=frame_id)
        enc = encoder(cfg)
        for k in range(3):   # the template is patched: no value of a sample leaks into the next
            check(store, enc, cfg, make_sample(rng, cfg),
                  1_797_000_000 * 10**9 + k * 2_000_000 + 999_999_999 * (k == 2))


def test_six_bar_names_and_sizes(store):
    """The names and sizes of the packaged six-bar, as the node takes them from the mechanism."""
    from flexobs_core.model.full_model import FullModel
    from flexobs_core.simulation.plant import sensor_layout
    mech = FullModel(None).mech
    angles, curv_names = sensor_layout(mech)
    cfg = make_cfg(angle_names=[n for n, _ in angles], curv_names=curv_names,
                   torque_names=[a.name for a in mech.actuators], mech_name=mech.name,
                   q_names=mech.q_names, n_u=0)
    cfg.p_names = list(mech.q_names) + list(mech.u_labels)   # 30: the truth's full order
    enc = encoder(cfg)
    rng = np.random.default_rng(0)
    for stamp in STAMPS:
        got = check(store, enc, cfg, make_sample(rng, cfg), stamp)
    tr = deserialize_message(got["truth"], FlexState)
    assert len(tr.p) == len(tr.p_names) == 30 and tr.state_dim == 60
    assert len(tr.covariance) == 0 and list(tr.tip_names) == ["tip_x", "tip_y"]


@pytest.mark.parametrize("stamp", STAMPS)
def test_stamps(store, stamp):
    cfg = make_cfg()
    enc = encoder(cfg)
    got = check(store, enc, cfg, make_sample(np.random.default_rng(1), cfg), stamp)
    sec, nsec = divmod(stamp, 10**9)
    for kind, data in got.items():
        h = deserialize_message(data, KINDS[kind][0]).header
        assert (h.stamp.sec, h.stamp.nanosec) == (sec, nsec), kind


def test_nan_and_edge_values_written_as_they_are(store):
    rng = np.random.default_rng(2)
    cfg = make_cfg()
    enc = encoder(cfg)
    for k in range(len(SPECIAL)):
        special = SPECIAL[k:] + SPECIAL[:k]
        s = make_sample(rng, cfg, special)
        yaw = len(cfg.q_names) - 1
        if math.isinf(s["x"][yaw]):   # math.sin(inf) raises, as before: see the end
            s = dict(s, x=np.where(np.arange(s["x"].size) == yaw, math.nan, s["x"]))
        got = check(store, enc, cfg, s, 10**9 * k + 7)
        # every float64 of the sample is somewhere in the bytes, bit for bit
        blob = b"".join(got.values())
        for field in ("angles", "curvatures", "torques", "applied_torques", "x", "v",
                      "tip_elastic", "tip_elastic_velocity"):
            for v in s[field]:
                assert struct.pack("<d", v) in blob, field
    # NaN in the yaw and the tip position: the pose carries them
    s = make_sample(rng, cfg)
    x = s["x"].copy()
    x[len(cfg.q_names) - 1] = math.nan
    s = dict(s, x=x, tip=np.array([NAN_PAYLOAD, -math.inf]))
    got = check(store, enc, cfg, s, 5)
    p = deserialize_message(got["tip"], PoseStamped).pose
    assert struct.pack("<d", p.position.x) == struct.pack("<d", NAN_PAYLOAD)
    assert p.position.y == -math.inf and math.isnan(p.orientation.z) and p.position.z == 0.0
    # an infinite yaw (a diverged simulation) raises in the quaternion, as it did before
    x[len(cfg.q_names) - 1] = math.inf
    with pytest.raises(ValueError):
        reference(cfg, dict(s, x=x), 6)
    with pytest.raises(ValueError):
        enc.truth_tip_pose(dict(s, x=x), 6)


def test_shape_changes_rebuild_the_template(store):
    rng = np.random.default_rng(4)
    cfg = make_cfg()
    enc = encoder(cfg)
    for sizes in ({"tip_elastic": 0, "tip_elastic_velocity": 5}, {"angles": 5, "curvatures": 0},
                  {"x": 4, "v": 3, "torques": 1, "applied_torques": 4}, {}):
        s = make_sample(rng, cfg, sizes=sizes)
        check(store, enc, cfg, s, 3 * 10**9)
    # the templates built at construction are those of the names' sizes: reused, not rebuilt
    before = dict(enc._t)
    check(store, enc, cfg, make_sample(rng, cfg), 4 * 10**9)
    assert all(enc._t[k] is before[k] for k in before)


class _Recorder:
    def __init__(self):
        self.sent = []

    def publish(self, msg):
        self.sent.append(msg)


@pytest.mark.parametrize("publish_truth", [True, False])
def test_node_publish_sends_the_bytes(store, publish_truth):
    """PlantNode._publish on a stand-in node: the encoder's bytes on each publisher; with
    publish_truth off the truth publishers are not touched (the node does not create them)."""
    cfg = make_cfg()
    pubs = {"angles": "pub_angles", "curv": "pub_curv", "torque": "pub_torque",
            "applied": "pub_applied", "truth": "pub_truth", "tip": "pub_tip"}
    node = SimpleNamespace(encoder=encoder(cfg), p={"publish_truth": publish_truth})
    kinds = list(pubs) if publish_truth else list(SENSORS)
    for kind in kinds:
        setattr(node, pubs[kind], _Recorder())
    rng = np.random.default_rng(5)
    samples = [(make_sample(rng, cfg, SPECIAL if k == 1 else ()), 1_797_000_000 * 10**9 + k)
               for k in range(3)]
    for s, stamp in samples:
        PlantNode._publish(node, s, stamp)
    for kind in kinds:
        sent = getattr(node, pubs[kind]).sent
        assert len(sent) == len(samples), kind
        for data, (s, stamp) in zip(sent, samples, strict=True):
            check_bytes(store, {kind: data}, reference(cfg, s, stamp))
    assert not hasattr(node, "pub_truth") or publish_truth

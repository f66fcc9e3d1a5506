"""Bags written by flexobs are readable everywhere: rosbags Reader and AnyReader, the
independent `mcap` reader with `mcap_ros2`'s own CDR decoder, and rclpy.

The rclpy quirk (serialize_message returns up to ~8 bytes more than the CDR payload, with
uninitialised padding; rosbags' strict deserializer rejects it) is handled in
flexobs_estimator.bag_common three ways, all tested here on random messages of every type the
bag tools write: re-serialisation (canonical_cdr), field-by-field conversion (serialize_rclpy),
and the recorder's structural cut (strict_cdr, a generated CDR size walker).
No DDS here: fast.
"""

from __future__ import annotations

import random
import shutil
from pathlib import Path

import numpy as np
import pytest
import rclpy.serialization as rser
from rosbags.highlevel import AnyReader
from rosbags.interfaces import QosDurability, QosReliability
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.serde import SerdeError
from rosbags.typesys.store import Nodetype

from flexobs_estimator import bag_common as bc
from flexobs_estimator import bag_qos as bq
from flexobs_estimator import bag_types as bt

TYPES = [
    "flexobs_msgs/msg/CurvatureArray", "flexobs_msgs/msg/FlexState",
    "flexobs_msgs/msg/EstimatorStatus", "sensor_msgs/msg/JointState",
    "geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
    "rosgraph_msgs/msg/Clock", "std_msgs/msg/Float64MultiArray", "std_msgs/msg/String",
    "diagnostic_msgs/msg/DiagnosticArray", "std_msgs/msg/Empty",
]
_DT = {"bool": np.bool_, "byte": np.uint8, "char": np.uint8, "octet": np.uint8, "int8": np.int8,
       "uint8": np.uint8, "int16": np.int16, "uint16": np.uint16, "int32": np.int32,
       "uint32": np.uint32, "int64": np.int64, "uint64": np.uint64, "float32": np.float32,
       "float64": np.float64}


def _base(rng: random.Random, typ: str):
    if typ == "string":
        return "".join(rng.choice("abcxyz_0123") for _ in range(rng.randint(0, 7)))
    if typ == "bool":
        return rng.random() < 0.5
    if typ.startswith("float"):
        return float(np.asarray(rng.uniform(-10, 10), dtype=_DT[typ]))
    if typ in ("byte", "char", "octet"):
        return rng.randint(0, 127)  # signed in some decoders, unsigned in others
    info = np.iinfo(_DT[typ])
    return rng.randint(int(info.min), int(info.max))


def _value(store, rng, node):
    nodetype, detail = node
    if nodetype == Nodetype.BASE:
        return _base(rng, detail[0])
    if nodetype == Nodetype.NAME:
        return _random_msg(store, rng, detail)
    inner, size = detail
    n = size if nodetype == Nodetype.ARRAY else rng.randint(0, min(size or 4, 4))
    if inner[0] == Nodetype.BASE and inner[1][0] != "string":
        return np.array([_base(rng, inner[1][0]) for _ in range(n)], dtype=_DT[inner[1][0]])
    return [_value(store, rng, inner) for _ in range(n)]


def _random_msg(store, rng, typename):
    _, fields = store.fielddefs[typename]
    return store.types[typename](**{
        name: 0 if name == "structure_needs_at_least_one_member" else _value(store, rng, node)
        for name, node in fields})


def _rclpy_msgs(typename, n=25, seed=1):
    """(rosbags object, rosbags bytes, rclpy message) of random messages."""
    store = bt.typestore()
    rng = random.Random(f"{typename}-{seed}")
    cls = bt.rclpy_class(typename)
    out = []
    for _ in range(n):
        obj = _random_msg(store, rng, typename)
        raw = bytes(store.serialize_cdr(obj, typename))
        out.append((obj, raw, rser.deserialize_message(raw, cls)))
    return out


@pytest.mark.parametrize("typename", TYPES)
def test_cdr_fixes_agree(typename):
    store = bt.typestore()
    long_seen = False
    for _obj, raw, msg in _rclpy_msgs(typename):
        quirky = rser.serialize_message(msg)          # rclpy's buffer: may be too long
        long_seen |= len(quirky) - len(raw) > 3
        assert bt.canonical_cdr(quirky, typename) == raw   # re-serialisation
        assert bt.serialize_rclpy(msg, typename) == raw    # field by field
        assert bt.normalize_cdr(quirky, typename) == raw   # cut + zeroed padding
        assert bt.serialize_rclpy_fast(msg, typename) == raw
        assert bt.ros_typename(msg) == typename
        assert bt.cdr_end(quirky, typename) == len(raw)    # size walker
        cut = bt.strict_cdr(quirky, typename)
        store.deserialize_cdr(cut, typename)               # strict reader accepts the cut
        assert bt.strict_cdr(raw, typename) == raw
        assert rser.deserialize_message(raw, type(msg)) == msg
    if typename in ("sensor_msgs/msg/JointState", "flexobs_msgs/msg/FlexState"):
        assert long_seen, "the rclpy quirk was expected to show on this type"


def test_quirk_is_real():
    """Documents why the fixes exist: rosbags rejects rclpy's own buffer."""
    _obj, _raw, msg = _rclpy_msgs("sensor_msgs/msg/JointState", n=1, seed=3)[0]
    msg.velocity = []
    quirky = rser.serialize_message(msg)
    with pytest.raises(SerdeError, match="size mismatch"):
        bt.typestore().deserialize_cdr(quirky, "sensor_msgs/msg/JointState")


def test_walker_rejects_truncated():
    _obj, raw, _msg = _rclpy_msgs("flexobs_msgs/msg/FlexState", n=1, seed=5)[0]
    with pytest.raises(bc.BagError, match="corrupt"):
        bt.cdr_end(raw[: len(raw) // 2], "flexobs_msgs/msg/FlexState")
    with pytest.raises(bc.BagError, match="CDR header"):
        bt.cdr_end(b"\x07\x07\x00\x00" + raw[4:], "flexobs_msgs/msg/FlexState")


def _write_bag(path: Path, storage: str, msgs_by_type, fast=True, compress=False):
    """A bag through AtomicBag: each type on its own topic, from the rclpy messages."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    qos = bq.qos_from_rclpy(QoSProfile(depth=7, reliability=ReliabilityPolicy.BEST_EFFORT))
    bag = bc.AtomicBag(path, storage, compress)
    bag._fast &= fast
    t = 1_000_000_000
    for typename in msgs_by_type:
        bag.add_topic(f"/t/{typename.replace('/', '_')}", typename, [qos])
    for k in range(max(len(v) for v in msgs_by_type.values())):
        for typename, items in msgs_by_type.items():
            if k < len(items):
                t += 1000
                bag.write(f"/t/{typename.replace('/', '_')}", t, bt.serialize_rclpy(items[k][2]))
    return bag.close()


@pytest.fixture(scope="module")
def sample_msgs():
    return {tn: _rclpy_msgs(tn, n=12, seed=7) for tn in TYPES}


@pytest.mark.parametrize("storage", ["mcap", "mcap+zstd", "sqlite3"])
def test_bag_reads_everywhere(tmp_path, storage, sample_msgs):
    compress = storage.endswith("+zstd")
    storage = storage.split("+")[0]
    out = _write_bag(tmp_path / "bag", storage, sample_msgs, compress=compress)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "temp dir left"
    total = sum(len(v) for v in sample_msgs.values())
    store = bt.typestore()
    # rosbags Reader, strict deserialisation, counts and QoS in the metadata
    with Reader(out) as reader:
        assert reader.message_count == total
        for conn in reader.connections:
            assert conn.msgcount == len(sample_msgs[conn.msgtype])
            assert conn.digest == store.hash_rihs01(conn.msgtype)
            (q,) = conn.ext.offered_qos_profiles
            assert q.reliability == QosReliability.BEST_EFFORT and q.depth == 7
            assert q.durability == QosDurability.VOLATILE
        seen = {tn: 0 for tn in sample_msgs}
        for conn, _ts, raw in reader.messages():
            obj = store.deserialize_cdr(raw, conn.msgtype)
            want_raw = sample_msgs[conn.msgtype][seen[conn.msgtype]][1]
            assert bytes(store.serialize_cdr(obj, conn.msgtype)) == want_raw == bytes(raw)
            msg = rser.deserialize_message(bytes(raw), bt.rclpy_class(conn.msgtype))
            assert msg == sample_msgs[conn.msgtype][seen[conn.msgtype]][2]
            seen[conn.msgtype] += 1
    # AnyReader: types from the bag's own definitions
    with AnyReader([out]) as reader:
        n = 0
        for conn, _ts, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)
            n += 1
        assert n == total
    if storage != "mcap":
        return
    # an independent reader: mcap + mcap_ros2 (its own msg parser and CDR decoder)
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(out / f"{out.name}.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        assert reader.get_summary().statistics.message_count == total
        seen = {tn: 0 for tn in sample_msgs}
        for schema, _channel, _message, ros in reader.iter_decoded_messages():
            obj = sample_msgs[schema.name][seen[schema.name]][0]
            seen[schema.name] += 1
            _same(obj, ros)
        assert sum(seen.values()) == total


def _same(ours, theirs):
    """rosbags object vs mcap_ros2 decoded object, field by field."""
    if hasattr(ours, "__msgtype__"):
        for name, _node in bt.typestore().fielddefs[ours.__msgtype__][1]:
            if name != "structure_needs_at_least_one_member":
                _same(getattr(ours, name), getattr(theirs, name))
    elif isinstance(ours, (list, np.ndarray)):
        theirs = list(theirs) if not isinstance(theirs, (bytes, bytearray)) else list(theirs)
        assert len(ours) == len(theirs)
        for a, b in zip(ours, theirs, strict=True):
            _same(a, b)
    elif isinstance(ours, (float, np.floating)):
        assert float(ours) == pytest.approx(float(theirs), rel=1e-6, abs=0)
    else:
        assert (ours.item() if isinstance(ours, np.generic) else ours) == theirs


def test_fast_mcap_write_is_byte_identical(tmp_path, sample_msgs):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = _write_bag(tmp_path / "a" / "bag", "mcap", sample_msgs, fast=True)
    b = _write_bag(tmp_path / "b" / "bag", "mcap", sample_msgs, fast=False)
    assert (a / "bag.mcap").read_bytes() == (b / "bag.mcap").read_bytes()
    assert (a / "metadata.yaml").read_text() == (b / "metadata.yaml").read_text()


@pytest.mark.parametrize("fast", [True, False])
def test_write_many_is_write_one_by_one(tmp_path, fast):
    """write_many (several messages at one log time, as re-estimation writes a sample's
    outputs) == write() of each, byte for byte, across several 1 MB chunk boundaries;
    and == rosbags' own writer when fast."""
    from rclpy.qos import QoSProfile

    qos = [bq.qos_from_rclpy(QoSProfile(depth=3))]
    rng = np.random.default_rng(3)
    samples = [[(f"/t{j}", rng.bytes(int(rng.integers(8, 90_000)))) for j in range(3)]
               for _ in range(60)]                    # ~8 MB: several chunks, splits mid-sample
    out = {}
    for mode in ("many", "one", "rosbags"):
        (tmp_path / mode).mkdir()
        bag = bc.AtomicBag(tmp_path / mode / "bag", "mcap")
        bag._fast &= fast and mode != "rosbags"
        for j in range(3):
            bag.add_topic(f"/t{j}", "std_msgs/msg/String", qos)
        for k, items in enumerate(samples):
            ts = 10**9 + k * 2_000_000
            if mode == "many":
                bag.write_many(ts, items)
            else:
                for topic, data in items:
                    bag.write(topic, ts, data)
        out[mode] = (bag.close() / "bag.mcap").read_bytes()
    assert out["many"] == out["one"] == out["rosbags"]
    assert len(out["many"]) > 7 * 2**20


def test_atomic_bag_abort_leaves_nothing(tmp_path):
    bag = bc.AtomicBag(tmp_path / "out")
    bag.add_topic("/x", "std_msgs/msg/String")
    bag.write("/x", 1, bt.typestore().serialize_cdr(
        bt.typestore().types["std_msgs/msg/String"](data="a"), "std_msgs/msg/String"))
    bag.abort()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(bc.BagError, match="unknown message type"):
        with bc.AtomicBag(tmp_path / "out2") as bag2:
            bag2.add_topic("/y", "nosuch_msgs/msg/Thing")
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "exists").mkdir()
    with pytest.raises(bc.BagError, match="exists already"):
        bc.AtomicBag(tmp_path / "exists")


def test_qos_round_trip():
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    prof = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=42,
                      reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL,
                      deadline=Duration(seconds=1, nanoseconds=5))
    back = bq.qos_to_rclpy(bq.qos_from_rclpy(prof))
    assert (back.history, back.depth, back.reliability, back.durability) == (
        prof.history, 42, prof.reliability, prof.durability)
    assert back.deadline.nanoseconds == 1_000_000_005
    # recording adapts to the publishers; playback to the recorded profiles
    best = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    rel = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    assert bq.recording_qos([rel]).reliability == ReliabilityPolicy.RELIABLE
    assert bq.recording_qos([rel, best]).reliability == ReliabilityPolicy.BEST_EFFORT
    assert bq.playback_qos([bq.qos_from_rclpy(best)]).reliability == ReliabilityPolicy.BEST_EFFORT
    assert bq.playback_qos([bq.qos_from_rclpy(rel)]).reliability == ReliabilityPolicy.RELIABLE


def test_typestore_has_flexobs_types():
    store = bt.typestore()
    for name in ("CurvatureArray", "FlexState", "EstimatorStatus"):
        assert f"flexobs_msgs/msg/{name}" in store.fielddefs
    with pytest.raises(bc.BagError, match="unknown message type"):
        bt.check_known("nosuch_msgs/msg/Thing", "/x")
    with pytest.raises(bc.BagError, match="unknown message type"):
        bt.rclpy_class("nosuch_msgs/msg/Thing", "/x")


def test_writer_version_matches_jazzy(tmp_path):
    """rosbag2 metadata version 9 (Jazzy) and mcap storage by default."""
    out = _write_bag(tmp_path / "bag", "mcap", {"std_msgs/msg/String": _rclpy_msgs("std_msgs/msg/String", 2)})
    text = (out / "metadata.yaml").read_text()
    assert "version: 9" in text and "storage_identifier: mcap" in text
    shutil.rmtree(out)
    assert Writer and StoragePlugin  # the rosbags API the tools build on

"""Every flexobs_msgs message round-trips through rclpy serialization and through rosbags.

The rosbags typestore is Stores.ROS2_JAZZY plus the types parsed from the package's own
.msg files, so a bag written with rosbags decodes the same bytes the ROS nodes publish.
Sample values are generated from the message definition itself: a new .msg file in
src/flexobs_msgs/msg is tested without touching this file.

Quirk (see shared notes): rclpy.serialization may append padding beyond the CDR size that
rosbags computes, and rosbags' strict deserializer rejects such bytes ("CDR message size
mismatch"). So each library round-trips its own bytes, rclpy decodes rosbags' bytes, and
the decoded field values are compared across.
"""

from __future__ import annotations

import array
import importlib
import json
import re
from pathlib import Path

import numpy as np
import pytest
import rclpy.serialization as rclpy_serialization
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Nodetype

ROOT = Path(__file__).resolve().parents[1]
MSG_DIR = ROOT / "src" / "flexobs_msgs" / "msg"
MSG_NAMES = sorted(p.stem for p in MSG_DIR.glob("*.msg"))
PKG = "flexobs_msgs"

_NUMPY_DTYPES = {
    "bool": np.bool_, "byte": np.uint8, "char": np.uint8, "octet": np.uint8,
    "int8": np.int8, "uint8": np.uint8, "int16": np.int16, "uint16": np.uint16,
    "int32": np.int32, "uint32": np.uint32, "int64": np.int64, "uint64": np.uint64,
    "float32": np.float32, "float64": np.float64,
}


@pytest.fixture(scope="module")
def typestore():
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name in MSG_NAMES:
        text = (MSG_DIR / f"{name}.msg").read_text()
        types.update(get_types_from_msg(text, f"{PKG}/msg/{name}"))
    store.register(types)
    return store


# --- sample values from the definition ---------------------------------------------------

def _base_value(typ: str, k: int):
    if typ == "bool":
        return k % 2 == 0
    if typ == "string":
        return f"s{k}_flex"
    if typ.startswith("float"):
        return 0.25 * k - 1.5  # exact in float32 too
    if typ.startswith("uint"):  # near the top of the range: catches truncation
        return 2 ** int(typ[4:]) - 1 - k
    if typ.startswith("int"):  # both signs, near the limits
        bits = int(typ[3:])
        return -(2 ** (bits - 1)) + k if k % 2 else 2 ** (bits - 1) - 1 - k
    raise NotImplementedError(f"sample for {typ!r}: extend tests/test_msgs_roundtrip.py")


def _sample(store, node, k: int):
    nodetype, detail = node
    if nodetype == Nodetype.BASE:
        return _base_value(detail[0], k)
    if nodetype == Nodetype.NAME:
        return _sample_msg(store, detail, k)
    if nodetype in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        inner, size = detail
        n = size if nodetype == Nodetype.ARRAY else (size or 3)
        n = min(n, 3) if nodetype == Nodetype.SEQUENCE else n
        return [_sample(store, inner, k + i) for i in range(n)]
    raise NotImplementedError(node)


def _sample_msg(store, typename: str, k: int = 1) -> dict:
    _, fields = store.fielddefs[typename]
    return {name: _sample(store, node, k + 7 * i) for i, (name, node) in enumerate(fields)}


# --- tree <-> rosbags / rclpy messages ---------------------------------------------------

def _to_rosbags(store, typename: str, tree: dict):
    _, fields = store.fielddefs[typename]
    kwargs = {}
    for name, (nodetype, detail) in fields:
        value = tree[name]
        if nodetype == Nodetype.NAME:
            value = _to_rosbags(store, detail, value)
        elif nodetype in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            (inner_type, inner_detail), _ = detail
            if inner_type == Nodetype.NAME:
                value = [_to_rosbags(store, inner_detail, v) for v in value]
            elif inner_detail[0] != "string":
                value = np.array(value, dtype=_NUMPY_DTYPES[inner_detail[0]])
        kwargs[name] = value
    return store.types[typename](**kwargs)


def _rclpy_class(typename: str):
    pkg, kind, name = typename.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def _to_rclpy(typename: str, tree: dict):
    cls = _rclpy_class(typename)
    types = cls.get_fields_and_field_types()
    kwargs = {}
    for name, value in tree.items():
        t = types[name]
        inner = re.sub(r"^sequence<(.+?)(, \d+)?>$|^(.+)\[\d+\]$", r"\1\3", t)
        if "/" in inner and isinstance(value, dict):
            value = _to_rclpy(_ros_name(inner), value)
        elif "/" in inner:
            value = [_to_rclpy(_ros_name(inner), v) for v in value]
        kwargs[name] = value
    return cls(**kwargs)


def _ros_name(rclpy_type: str) -> str:
    pkg, name = rclpy_type.split("/")
    return f"{pkg}/msg/{name}"


def _tree(msg):
    """Plain python tree of either library's message (lists, not arrays)."""
    if hasattr(msg, "get_fields_and_field_types"):  # rclpy
        return {f: _tree(getattr(msg, f)) for f in msg.get_fields_and_field_types()}
    if hasattr(msg, "__msgtype__"):  # rosbags dataclass
        return {f: _tree(getattr(msg, f)) for f in msg.__dataclass_fields__ if f != "__msgtype__"}
    if isinstance(msg, (list, tuple, array.array, np.ndarray)):
        return [_tree(v) for v in msg]
    if isinstance(msg, np.generic):
        return msg.item()
    return msg


# --- tests --------------------------------------------------------------------------------

def test_messages_exist():
    assert {"CurvatureArray", "FlexState", "EstimatorStatus"} <= set(MSG_NAMES)
    cmake = (MSG_DIR.parent / "CMakeLists.txt").read_text()
    for name in MSG_NAMES:
        assert f'"msg/{name}.msg"' in cmake, f"{name}.msg is not listed in CMakeLists.txt"
        _rclpy_class(f"{PKG}/msg/{name}")  # built and importable


@pytest.mark.parametrize("name", MSG_NAMES)
def test_rclpy_roundtrip(typestore, name):
    typename = f"{PKG}/msg/{name}"
    tree = _sample_msg(typestore, typename)
    msg = _to_rclpy(typename, tree)
    raw = rclpy_serialization.serialize_message(msg)
    back = rclpy_serialization.deserialize_message(raw, type(msg))
    assert back == msg
    assert _tree(back) == tree
    empty = type(msg)()
    assert rclpy_serialization.deserialize_message(
        rclpy_serialization.serialize_message(empty), type(msg)) == empty


@pytest.mark.parametrize("name", MSG_NAMES)
def test_rosbags_roundtrip(typestore, name):
    typename = f"{PKG}/msg/{name}"
    tree = _sample_msg(typestore, typename)
    raw = typestore.serialize_cdr(_to_rosbags(typestore, typename, tree), typename)
    back = typestore.deserialize_cdr(raw, typename)
    assert _tree(back) == tree


@pytest.mark.parametrize("name", MSG_NAMES)
def test_rosbags_bytes_decode_in_rclpy(typestore, name):
    """Bytes written by rosbags (e.g. a bag) decode in rclpy to the same field values."""
    typename = f"{PKG}/msg/{name}"
    tree = _sample_msg(typestore, typename)
    raw = typestore.serialize_cdr(_to_rosbags(typestore, typename, tree), typename)
    msg = rclpy_serialization.deserialize_message(bytes(raw), _rclpy_class(typename))
    assert _tree(msg) == tree
    # and back: rclpy's message re-encoded by rosbags gives rosbags' bytes
    again = typestore.serialize_cdr(_to_rosbags(typestore, typename, _tree(msg)), typename)
    assert bytes(again) == bytes(raw)


@pytest.mark.parametrize("name", MSG_NAMES)
def test_type_hash_matches_build(typestore, name):
    """rosbags' RIHS01 type hash equals the one rosidl generated (bags carry it)."""
    built = ROOT / "install" / PKG / "share" / PKG / "msg" / f"{name}.json"
    if not built.exists():
        pytest.skip(f"{built} not built (run ./flexobs setup)")
    hashes = {h["type_name"]: h["hash_string"] for h in json.loads(built.read_text())["type_hashes"]}
    typename = f"{PKG}/msg/{name}"
    assert typestore.hash_rihs01(typename) == hashes[typename]


def test_flexstate_layout_contract(typestore):
    """FlexState keeps the documented fields (others build on them; extending is fine)."""
    _, fields = typestore.fielddefs[f"{PKG}/msg/FlexState"]
    names = [n for n, _ in fields]
    assert names[:12] == [
        "header", "p_names", "p", "p_dot", "q_names", "q", "q_dot",
        "tip_names", "tip_elastic", "tip_elastic_velocity", "covariance", "state_dim",
    ]

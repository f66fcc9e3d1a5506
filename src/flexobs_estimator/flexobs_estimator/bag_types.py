"""The bag tools' message types: the typestore (the message definitions) and CDR interop.

The typestore is rosbags' ROS 2 Jazzy store plus the flexobs_msgs types parsed from the
package's own .msg files, so the bags carry the same definitions and RIHS01 hashes as the
built package.

CDR interop. ``rclpy.serialization.serialize_message`` returns a buffer longer than the
CDR payload (up to ~8 trailing bytes, and uninitialised padding bytes), which rosbags'
strict deserializer rejects ("CDR message size mismatch"). Nothing written by flexobs
carries such bytes: every message is written in rosbags' canonical CDR, either

- re-serialised (:func:`canonical_cdr`): bytes taken from DDS (raw subscriptions) or from
  rclpy are decoded with rosbags' generated decoder, which ignores trailing bytes, then
  encoded again by the typestore. This also checks that the bytes match the declared type;
- or converted field by field (:func:`rclpy_to_rosbags`, :func:`serialize_rclpy`): an rclpy
  message object is walked along the typestore's field definitions into a rosbags message
  object, then encoded by the typestore;
- or normalised (:func:`normalize_cdr`, :func:`serialize_rclpy_fast`, what re-estimation
  writes): a CDR structure walker generated per type from the typestore cuts the trailing
  bytes and zeroes the padding of rclpy's buffer. The recorder uses the cut alone
  (:func:`strict_cdr`): DDS payloads carry no garbage padding, and it costs ~2-4 us.

All give bytes that rosbags' strict deserializer accepts, and the first three byte-identical
output (tests/test_bags_interop.py, on random messages of every type the tools write).
rclpy decodes rosbags' bytes as they are, so bags play back to rclpy nodes unchanged.
"""

from __future__ import annotations

import array
import functools
import importlib
import struct
from pathlib import Path

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Nodetype, Typestore

MSG_PACKAGE = "flexobs_msgs"


class BagError(Exception):
    """A user-facing error: printed as one line, exit status 1, no traceback."""


# --- typestore ------------------------------------------------------------------------------

def msg_dir() -> Path:
    """Directory of the flexobs_msgs .msg files (installed share, else the source tree)."""
    candidates = []
    try:
        from ament_index_python.packages import get_package_share_directory

        candidates.append(Path(get_package_share_directory(MSG_PACKAGE)) / "msg")
    except Exception:  # noqa: BLE001 - not on the ament index: fall back to the source tree
        pass
    here = Path(__file__).resolve()
    for parent in here.parents:
        candidates.append(parent / "src" / MSG_PACKAGE / "msg")
        candidates.append(parent / MSG_PACKAGE / "msg")
    for cand in candidates:
        if any(cand.glob("*.msg")):
            return cand
    raise BagError(f"cannot find the {MSG_PACKAGE} .msg files (run ./flexobs setup)")


@functools.lru_cache(maxsize=1)
def typestore() -> Typestore:
    """rosbags' ROS 2 Jazzy typestore plus the flexobs_msgs types."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for path in sorted(msg_dir().glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"{MSG_PACKAGE}/msg/{path.stem}"))
    store.register(types)
    return store


def check_known(typename: str, topic: str = "") -> None:
    where = f" on {topic}" if topic else ""
    if typename not in typestore().fielddefs:
        raise BagError(f"unknown message type {typename!r}{where}")


def rclpy_class(typename: str, topic: str = ""):
    """The rclpy message class of a ROS type name like 'sensor_msgs/msg/JointState'."""
    where = f" on {topic}" if topic else ""
    parts = typename.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise BagError(f"unknown message type {typename!r}{where}")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.{parts[1]}"), parts[2])
    except (ImportError, AttributeError):
        raise BagError(f"unknown message type {typename!r}{where} (no python module for it)") from None


# --- CDR interop ----------------------------------------------------------------------------

def decode_cdr(raw: bytes | memoryview, typename: str):
    """Decode CDR bytes (also rclpy's longer buffers) into a rosbags message object."""
    store = typestore()
    if len(raw) < 4 or bytes(raw[:2]) not in (b"\x00\x00", b"\x00\x01"):
        raise BagError(f"invalid CDR header in a {typename} message")
    msgdef = store.get_msgdef(typename)
    func = msgdef.deserialize_cdr_le if raw[1] else msgdef.deserialize_cdr_be
    try:
        msg, _pos = func(memoryview(raw)[4:], 0, msgdef.cls, store)
    except (struct.error, UnicodeDecodeError, ValueError, IndexError) as exc:
        raise BagError(f"corrupt {typename} message ({exc})") from None
    return msg


def canonical_cdr(raw: bytes | memoryview, typename: str) -> bytes:
    """Re-serialise CDR bytes into rosbags' canonical CDR (what strict readers accept)."""
    return bytes(typestore().serialize_cdr(decode_cdr(raw, typename), typename))


# Size walker: where a CDR message ends, without building it. Generated per type from the
# typestore's field definitions (alignment as rosbags' decoder: each primitive aligned to its
# size relative to the payload start, strings and sequence counts to 4). Used by the recorder:
# DDS bytes are valid CDR but may carry trailing bytes (a publisher that sent rclpy's
# serialize_message buffer); cutting at the walker's end gives bytes that rosbags' strict
# deserializer accepts, at ~1/6 of the cost of a full decode + encode.
_SIZES = {"bool": 1, "byte": 1, "char": 1, "octet": 1, "int8": 1, "uint8": 1, "int16": 2,
          "uint16": 2, "int32": 4, "uint32": 4, "float32": 4, "int64": 8, "uint64": 8,
          "float64": 8}


def _align_lines(ind: str, size: int, zero: bool) -> list[str]:
    if size <= 1:
        return []
    if not zero:
        return [f"{ind}p = (p + {size - 1}) & -{size}"]
    return [f"{ind}q = (p + {size - 1}) & -{size}",
            f"{ind}if q != p:",
            f"{ind}  b[p:q] = Z[:q - p]",
            f"{ind}  p = q"]


@functools.lru_cache(maxsize=None)
def _walker(typename: str, endian: str, zero: bool = False):
    """walk(b, p) -> end of the message starting at p of payload b; with ``zero``, b is a
    bytearray whose padding bytes are set to 0 on the way (rosbags writes zero padding)."""
    store = typestore()
    fmt = "<I" if endian == "le" else ">I"
    lines = ["def walk(b, p):"]
    env: dict = {"U32": struct.Struct(fmt).unpack_from, "Z": bytes(8)}
    subs = {}

    def sub(name: str) -> str:
        if name not in subs:
            subs[name] = f"w{len(subs)}"
            env[subs[name]] = _walker(name, endian, zero)
        return subs[name]

    def string(ind: str) -> list[str]:
        return _align_lines(ind, 4, zero) + [f"{ind}p += 4 + U32(b, p)[0]"]

    def elem(ind: str, node) -> list[str]:
        nodetype, detail = node
        if nodetype == Nodetype.NAME:
            return [f"{ind}p = {sub(detail)}(b, p)"]
        typ = detail[0]
        if typ in ("string", "wstring"):
            if typ == "wstring":
                raise NotImplementedError("wstring")
            return string(ind)
        size = _SIZES[typ]
        return _align_lines(ind, size, zero) + [f"{ind}p += {size}"]

    _, fields = store.fielddefs[typename]
    for _name, (nodetype, detail) in fields:
        if nodetype in (Nodetype.BASE, Nodetype.NAME):
            lines += elem("  ", (nodetype, detail))
            continue
        inner, length = detail
        prim = inner[0] == Nodetype.BASE and inner[1][0] not in ("string", "wstring")
        if nodetype == Nodetype.ARRAY:
            if prim:
                size = _SIZES[inner[1][0]]
                lines += _align_lines("  ", size, zero) + [f"  p += {size * length}"]
            else:
                lines += [f"  for _ in range({length}):"] + elem("    ", inner)
        else:  # SEQUENCE
            lines += _align_lines("  ", 4, zero) + ["  n = U32(b, p)[0]", "  p += 4"]
            if prim:
                size = _SIZES[inner[1][0]]
                lines += ["  if n:"] + _align_lines("    ", size, zero) + [f"    p += n * {size}"]
            else:
                lines += ["  for _ in range(n):"] + elem("    ", inner)
    lines.append("  return p")
    exec(compile("\n".join(lines), f"<cdr walker {typename}>", "exec"), env)  # noqa: S102
    return env["walk"]


def normalize_cdr(raw: bytes, typename: str) -> bytes:
    """``raw`` as rosbags would encode the same message: trailing bytes cut, padding bytes
    zeroed. For rclpy's serialize_message output this gives rosbags' canonical bytes at a
    fraction of the cost of a decode + encode (tests/test_bags_interop.py checks equality)."""
    end = cdr_end(raw, typename)
    buf = bytearray(raw[:end])
    _walker(typename, "le" if buf[1] else "be", True)(memoryview(buf)[4:], 0)
    return bytes(buf)


def cdr_end(raw: bytes | memoryview, typename: str) -> int:
    """Length of the CDR message in ``raw`` (4-byte header included), from its structure."""
    if len(raw) < 4 or bytes(raw[:2]) not in (b"\x00\x00", b"\x00\x01"):
        raise BagError(f"invalid CDR header in a {typename} message")
    try:
        end = 4 + _walker(typename, "le" if raw[1] else "be")(memoryview(raw)[4:], 0)
    except struct.error:
        end = len(raw) + 1
    if end > len(raw):
        raise BagError(f"corrupt {typename} message (needs {end} bytes, has {len(raw)})")
    return end


def strict_cdr(raw: bytes, typename: str) -> bytes:
    """``raw`` cut to its CDR message, so that strict readers (rosbags) accept it; checks
    that the bytes hold a whole message of the type. Padding bytes are kept as they are."""
    end = cdr_end(raw, typename)
    return raw if len(raw) - end <= 3 else raw[:end]


_NUMPY = {
    "bool": np.bool_, "byte": np.uint8, "char": np.uint8, "octet": np.uint8,
    "int8": np.int8, "uint8": np.uint8, "int16": np.int16, "uint16": np.uint16,
    "int32": np.int32, "uint32": np.uint32, "int64": np.int64, "uint64": np.uint64,
    "float32": np.float32, "float64": np.float64,
}


@functools.lru_cache(maxsize=None)
def _converter(typename: str):
    """A function rclpy message -> rosbags message object for ``typename`` (built once)."""
    store = typestore()
    _, fields = store.fielddefs[typename]
    cls = store.types[typename]
    steps = []
    for name, (nodetype, detail) in fields:
        if nodetype == Nodetype.BASE:
            steps.append((name, ("octet", None) if detail[0] in ("byte", "char", "octet") else None))
        elif nodetype == Nodetype.NAME:
            steps.append((name, ("msg", detail)))
        else:  # ARRAY or SEQUENCE
            (inner_type, inner_detail), _size = detail
            if inner_type == Nodetype.NAME:
                steps.append((name, ("msgs", inner_detail)))
            elif inner_detail[0] == "string" or inner_detail[0] == "wstring":
                steps.append((name, ("strings", None)))
            else:
                steps.append((name, ("array", _NUMPY[inner_detail[0]])))

    def convert(msg):
        kwargs = {}
        for name, how in steps:
            value = getattr(msg, name, 0)  # 0: the dummy member of an empty message
            if how is None:
                kwargs[name] = value
                continue
            kind, arg = how
            if kind == "octet":  # rclpy: bytes of length 1 (byte) or str (char)
                kwargs[name] = (value[0] if isinstance(value, bytes)
                                else ord(value) if isinstance(value, str) else value)
            elif kind == "msg":
                kwargs[name] = _converter(arg)(value)
            elif kind == "msgs":
                sub = _converter(arg)
                kwargs[name] = [sub(v) for v in value]
            elif kind == "strings":
                kwargs[name] = list(value)
            elif isinstance(value, (bytes, bytearray)):
                kwargs[name] = np.frombuffer(value, dtype=arg).copy()
            elif isinstance(value, list) and value and isinstance(value[0], bytes):
                kwargs[name] = np.frombuffer(b"".join(value), dtype=arg).copy()
            elif isinstance(value, array.array | np.ndarray):
                kwargs[name] = np.array(value, dtype=arg)
            else:
                kwargs[name] = np.asarray(value, dtype=arg)
        return cls(**kwargs)

    return convert


def ros_typename(msg) -> str:
    """'pkg/msg/Name' of an rclpy message object."""
    mod = type(msg).__module__.split(".")  # e.g. sensor_msgs.msg._joint_state
    return f"{mod[0]}/{mod[1]}/{type(msg).__name__}"


def rclpy_to_rosbags(msg, typename: str | None = None):
    """Convert an rclpy message object into the rosbags message object, field by field."""
    return _converter(typename or ros_typename(msg))(msg)


def serialize_rclpy(msg, typename: str | None = None) -> bytes:
    """Canonical CDR bytes of an rclpy message (field-by-field conversion, rosbags encoder)."""
    typename = typename or ros_typename(msg)
    return bytes(typestore().serialize_cdr(_converter(typename)(msg), typename))


def serialize_rclpy_fast(msg, typename: str | None = None) -> bytes:
    """The same bytes as :func:`serialize_rclpy`, ~4x faster: rclpy's C serializer, then
    :func:`normalize_cdr` (tail cut, padding zeroed)."""
    import rclpy.serialization

    return normalize_cdr(rclpy.serialization.serialize_message(msg), typename or ros_typename(msg))

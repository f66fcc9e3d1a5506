"""Shared pieces of the bag tools: typestore, CDR interop, QoS, safe bag writing and reading.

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

import argparse
import array
import contextlib
import functools
import importlib
import os
import shutil
import struct
import sys
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
from rosbags.rosbag2.storage_mcap import McapWriter
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Nodetype, Typestore

MSG_PACKAGE = "flexobs_msgs"
BAG_VERSION = 9  # rosbag2 metadata version of Jazzy
STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}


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


# --- QoS --------------------------------------------------------------------------------------

_INFINITE_NS = 2**63 - 1


def _qtime(ns: int) -> QosTime:
    return QosTime(int(ns) // 1_000_000_000, int(ns) % 1_000_000_000)


def qos_from_rclpy(profile) -> Qos:
    """rclpy QoSProfile -> rosbags Qos (the enum values are rmw's in both)."""
    return Qos(
        history=QosHistory(int(profile.history)),
        depth=int(profile.depth),
        reliability=QosReliability(int(profile.reliability)),
        durability=QosDurability(int(profile.durability)),
        deadline=_qtime(profile.deadline.nanoseconds),
        lifespan=_qtime(profile.lifespan.nanoseconds),
        liveliness=QosLiveliness(int(profile.liveliness)),
        liveliness_lease_duration=_qtime(profile.liveliness_lease_duration.nanoseconds),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def _ns(t: QosTime) -> int:
    return min(t.sec * 1_000_000_000 + t.nsec, _INFINITE_NS)


def qos_to_rclpy(qos: Qos):
    """rosbags Qos -> rclpy QoSProfile (unknown/system-default values fall back to rmw's)."""
    from rclpy.duration import Duration
    from rclpy.qos import (
        DurabilityPolicy,
        HistoryPolicy,
        LivelinessPolicy,
        QoSProfile,
        ReliabilityPolicy,
    )

    def pick(enum, value, default):
        try:
            v = enum(value.value)
        except ValueError:
            return default
        return default if v.name in ("UNKNOWN",) else v

    history = pick(HistoryPolicy, qos.history, HistoryPolicy.KEEP_LAST)
    if history == HistoryPolicy.SYSTEM_DEFAULT:
        history = HistoryPolicy.KEEP_LAST
    # DDS discovery does not carry the publisher's history: bags (rosbag2's too) record
    # 'unknown', depth 0. Then keep a queue deep enough for bursts.
    depth = qos.depth if qos.depth > 0 else 100
    kwargs = dict(
        history=history,
        depth=depth,
        reliability=pick(ReliabilityPolicy, qos.reliability, ReliabilityPolicy.RELIABLE),
        durability=pick(DurabilityPolicy, qos.durability, DurabilityPolicy.VOLATILE),
        liveliness=pick(LivelinessPolicy, qos.liveliness, LivelinessPolicy.SYSTEM_DEFAULT),
        avoid_ros_namespace_conventions=qos.avoid_ros_namespace_conventions,
    )
    for name in ("deadline", "lifespan", "liveliness_lease_duration"):
        ns = _ns(getattr(qos, name))
        if 0 < ns < _INFINITE_NS:
            kwargs[name] = Duration(nanoseconds=ns)
    return QoSProfile(**kwargs)


def playback_qos(offered: Sequence[Qos], min_reliable_depth: int = 1000):
    """The QoS to publish a recorded topic with: the recorded publishers' (first one's),
    reliable only if every recorded publisher was, transient-local only if all were.

    A reliable keep-last writer overwrites samples a slow reader has not acknowledged yet
    once its history is full, so reliable playback keeps at least `min_reliable_depth`
    samples (2 s at 500 Hz): a reader stalled by a loaded machine catches up instead of
    losing messages."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    if not offered:
        return QoSProfile(depth=100)
    prof = qos_to_rclpy(offered[0])
    if any(q.reliability != QosReliability.RELIABLE for q in offered):
        prof.reliability = ReliabilityPolicy.BEST_EFFORT
    else:
        prof.depth = max(prof.depth, min_reliable_depth)
    if any(q.durability != QosDurability.TRANSIENT_LOCAL for q in offered):
        prof.durability = DurabilityPolicy.VOLATILE
    return prof


def recording_qos(offered_rclpy: Iterable, depth: int = 1000):
    """Subscription QoS that matches every given publisher profile (as rosbag2's adaptive
    QoS): reliable if all publishers are, transient-local if all are; deep keep-last queue."""
    from rclpy.qos import (
        DurabilityPolicy,
        HistoryPolicy,
        QoSProfile,
        ReliabilityPolicy,
    )

    offered_rclpy = list(offered_rclpy)
    reliable = bool(offered_rclpy) and all(
        p.reliability == ReliabilityPolicy.RELIABLE for p in offered_rclpy)
    transient = bool(offered_rclpy) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered_rclpy)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE,
    )


# --- writing: a bag appears complete or not at all (or, recording, is found and recoverable) ---

WRITING_LOCK = ".flexobs-writing"   # in a bag directory while a live writer holds it (flock)


def writer_pid(bagdir: str | Path) -> int | None:
    """The pid of the live process writing ``bagdir`` in place (it holds the flock of its
    ``.flexobs-writing`` file), else None. A writer killed with SIGKILL leaves the file but
    not the lock: the kernel releases it with the process."""
    import fcntl

    lock = Path(bagdir) / WRITING_LOCK
    try:
        fd = os.open(lock, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            text = os.pread(fd, 32, 0).decode(errors="replace").strip()
            return int(text) if text.isdigit() else -1
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def find_partials(out: str | Path) -> list[Path]:
    """Hidden ``.NAME.partial-*`` directories beside ``out`` that hold an unfinished bag NAME
    (what an :class:`AtomicBag` writer killed before its close leaves)."""
    out = Path(out)
    parent = out.parent if str(out.parent) else Path(".")
    try:
        cands = sorted(parent.glob(f".{out.name}.partial-*"))
    except OSError:
        return []
    return [c for c in cands if (c / out.name).is_dir()]


def bag_files(bagdir: Path) -> list[Path]:
    """The storage files (.mcap, .db3) directly in ``bagdir``."""
    return sorted(p for p in bagdir.glob("*") if p.suffix in (".mcap", ".db3") and p.is_file())


class AtomicBag:
    """A rosbags Writer into a hidden temp dir next to ``out``, renamed to ``out`` only when
    it closed cleanly. On error (or :meth:`abort`) the temp dir is removed: nothing that
    looks like a finished bag is left behind.

    ``in_place=True`` (the recorder) writes ``out`` itself, at its final name from the start,
    and holds a lock file in it (:func:`writer_pid`) until :meth:`close` writes metadata.yaml.
    A killed writer leaves ``out`` without metadata.yaml: readers say so, and
    ``./flexobs recover out`` turns it into a bag (bag_recover). :meth:`flush` makes what was
    written so far survive a SIGKILL; :meth:`abort` keeps an ``out`` that holds messages."""

    def __init__(self, out: str | Path, storage: str = "mcap", compress: bool = False,
                 *, in_place: bool = False):
        self.out = Path(out)
        if storage not in STORAGES:
            raise BagError(f"unknown storage {storage!r} (mcap or sqlite3)")
        if self.out.exists():
            raise BagError(f"output {self.out} exists already (not overwriting)")
        parent = self.out.parent if str(self.out.parent) else Path(".")
        if not parent.is_dir():
            raise BagError(f"output directory's parent {parent} does not exist")
        if compress and storage != "mcap":
            raise BagError("compression is for mcap storage only")
        self.in_place = in_place
        self._lock_fd: int | None = None
        if in_place:
            self.tmp = None
            target = self.out
        else:
            self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.partial-", dir=parent))
            target = self.tmp / self.out.name
        self.writer = Writer(target, version=BAG_VERSION, storage_plugin=STORAGES[storage])
        if compress:
            # zstd-compressed mcap chunks (rosbag2's mcap 'zstd' presets): the bag stays one
            # plain mcap file that every reader opens, metadata says compression ''
            self.writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        try:
            self.writer.open()
            if in_place:
                self._lock_fd = _hold_lock(self.out / WRITING_LOCK)
        except Exception as exc:  # noqa: BLE001 - e.g. a race on the name, a full disk
            self._remove()
            raise BagError(f"cannot create bag {self.out}: {_one_line(exc)}") from None
        # rosbags' mcap writer spends ~4 us a message in small struct packs; the same record
        # is written in one pack when the storage is the known McapWriter (byte-identical
        # output: tests/test_bags_interop.py)
        self._fast = type(self.writer.storage) is McapWriter and storage == "mcap"
        self.connections: dict[str, object] = {}
        self.closed = False

    def _remove(self) -> None:
        if self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
        elif self.out.is_dir():
            shutil.rmtree(self.out, ignore_errors=True)
        self._unlock()

    def _unlock(self) -> None:
        if self._lock_fd is not None:
            with contextlib.suppress(OSError):
                (self.out / WRITING_LOCK).unlink()
            os.close(self._lock_fd)
            self._lock_fd = None

    def add_topic(self, topic: str, typename: str, offered_qos: Sequence[Qos] = (),
                  msgdef: str | None = None, rihs01: str | None = None):
        """A topic of the flexobs typestore's ``typename``; or, with ``msgdef`` and ``rihs01``
        (a recovered recording's own definition of the type), of that definition."""
        if msgdef is None:
            check_known(typename, topic)
            conn = self.writer.add_connection(topic, typename, typestore=typestore(),
                                              offered_qos_profiles=list(offered_qos))
        else:
            conn = self.writer.add_connection(topic, typename, msgdef=msgdef, rihs01=rihs01,
                                              offered_qos_profiles=list(offered_qos))
        self.connections[topic] = conn
        return conn

    def write(self, topic: str, timestamp_ns: int, data: bytes) -> None:
        conn = self.connections[topic]
        if self._fast:
            _fast_mcap_write_many(self.writer, ((conn, data),), int(timestamp_ns))
        else:
            self.writer.write(conn, int(timestamp_ns), data)

    def write_many(self, timestamp_ns: int, items) -> None:
        """Write several (topic, CDR bytes) at one log time, in order (= write() each)."""
        conns, ts = self.connections, int(timestamp_ns)
        if self._fast:
            _fast_mcap_write_many(self.writer, [(conns[t], d) for t, d in items], ts)
        else:
            for topic, data in items:
                self.writer.write(conns[topic], ts, data)

    def set_custom_data(self, key: str, value: str) -> None:
        self.writer.set_custom_data(key, value)

    def counts(self) -> dict[str, int]:
        return {t: self.writer.counts[c.id] for t, c in self.connections.items()}

    def flush(self) -> None:
        """Make every message written so far survive the writer's death (SIGKILL, power aside):
        mcap: the open chunk (kept in memory by rosbags, up to 1 MB) is closed and the file
        flushed to the OS; sqlite3: the transaction is committed. Cheap enough for every
        fraction of a second (a chunk index entry of ~150 bytes each time)."""
        storage = self.writer.storage
        if isinstance(storage, McapWriter):
            if storage.chunk.msgs:
                storage.close_chunk()
            storage.bio.flush()
        elif hasattr(storage, "conn"):   # rosbags' Sqlite3Writer: one transaction until close
            storage.conn.commit()

    def close(self) -> Path:
        """Finish the bag (index, metadata) and move it to its final name."""
        try:
            self.writer.close()
            if self.tmp is not None:
                os.replace(self.tmp / self.out.name, self.out)
        except BaseException:
            self.abort()
            raise
        if self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
        self._unlock()
        self.closed = True
        return self.out

    def abort(self) -> None:
        """Give up the bag. A temp dir is removed; an in-place bag that holds messages is
        flushed and kept as it is (no metadata.yaml: ``./flexobs recover`` reads it)."""
        if self.closed:
            return
        keep = self.in_place and sum(self.writer.counts.values()) > 0
        if keep:
            with contextlib.suppress(Exception):
                self.flush()
        try:
            self.writer.abort()
        except Exception:  # noqa: BLE001
            pass
        if keep:
            self._unlock()
        else:
            self._remove()
        self.closed = True

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False


def _hold_lock(path: Path) -> int:
    """Create ``path`` with this process's pid and hold an exclusive flock on it."""
    import fcntl

    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX)
    os.write(fd, f"{os.getpid()}\n".encode())
    return fd


_MCAP_MESSAGE = struct.Struct("<BQHIQQ")  # opcode 0x05, record length, channel, seq, times


def _widen(span, ts: int) -> None:
    """Extend an mcap storage's or chunk's [message_start_time, message_end_time] to ts."""
    if ts < span.message_start_time:
        span.message_start_time = ts
    if ts > span.message_end_time:
        span.message_end_time = ts


def _fast_mcap_write_many(writer: Writer, items, ts: int) -> None:
    """Writer.write + McapWriter.write of rosbags 0.11.9 (no message compression), inlined,
    for each (connection, data) at one log time: the same bytes and chunk boundaries as
    writing them one by one, the chunk buffer written once per chunk."""
    storage = writer.storage
    _widen(storage, ts)
    stats, counts = storage.channel_stats, writer.counts
    chunk = None
    for conn, data in items:
        if chunk is None:
            chunk = storage.chunk
            _widen(chunk, ts)
            bio, msgs = chunk.bio, chunk.msgs
            pos = bio.tell()
            parts = []
        cid = conn.id
        stats[cid] += 1
        msgs[cid].append((ts, pos))
        head = _MCAP_MESSAGE.pack(0x05, 22 + len(data), cid, 0, ts, ts)
        parts += (head, data)
        pos += len(head) + len(data)
        counts[cid] += 1
        if pos > 2**20:                 # as McapWriter: a full chunk is closed after a message
            bio.write(b"".join(parts))
            storage.close_chunk()
            chunk = None
    if chunk is not None:
        bio.write(b"".join(parts))
    if ts < writer.min_timestamp:
        writer.min_timestamp = ts
    if ts > writer.max_timestamp:
        writer.max_timestamp = ts


# --- reading, with clear errors ----------------------------------------------------------------

class BagReader:
    """rosbags Reader with one-line errors for missing, truncated and corrupt bags."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            partials = find_partials(self.path)
            if partials:
                raise BagError(f"no bag at {self.path}, but an unfinished one in {partials[-1]} "
                               f"(its writer was killed): {recover_hint(self.path)}")
            raise BagError(f"no bag at {self.path} (no such directory)")
        if not self.path.is_dir():
            raise BagError(f"{self.path} is not a bag directory")
        if not (self.path / "metadata.yaml").exists():
            if bag_files(self.path):
                pid = writer_pid(self.path)
                if pid is not None:
                    raise BagError(f"{self.path} is still being recorded (pid {pid}); it is a "
                                   f"bag once the recorder stops (Ctrl-C)")
                raise BagError(f"{self.path} is an unfinished bag (no metadata.yaml: its "
                               f"recorder was killed?): {recover_hint(self.path)}")
            raise BagError(f"{self.path} is not a rosbag2 bag (no metadata.yaml)")
        try:
            self.reader = Reader(self.path)
            self.reader.open()
        except Exception as exc:  # noqa: BLE001 - rosbags raises many kinds here
            raise BagError(f"cannot open bag {self.path}: {_one_line(exc)} "
                           f"({recover_hint(self.path, 'may save')})") from None
        self.topics = {c.topic: c for c in self.reader.connections}

    @property
    def connections(self):
        return self.reader.connections

    def offered_qos(self, topic: str) -> list[Qos]:
        return list(self.topics[topic].ext.offered_qos_profiles)

    def require(self, topics: Iterable[str]) -> None:
        missing = [t for t in topics if t not in self.topics]
        if missing:
            have = ", ".join(sorted(self.topics)) or "none"
            raise BagError(f"bag {self.path} lacks topic(s) {', '.join(missing)} (has: {have})")

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[object, int, bytes]]:
        """(connection, log time ns, raw) in log-time order; checks the counts in metadata."""
        conns = [c for c in self.reader.connections if topics is None or c.topic in set(topics)]
        expected = sum(c.msgcount for c in conns)
        if not conns:  # rosbags reads every connection when given none
            return
        n = 0
        try:
            for conn, ts, raw in self.reader.messages(connections=conns):
                n += 1
                yield conn, ts, raw
        except BagError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise BagError(f"bag {self.path} is corrupt or truncated after {n} messages: "
                           f"{_one_line(exc)} ({recover_hint(self.path, 'may save')})") from None
        if n != expected:
            raise BagError(f"bag {self.path} is truncated: {n} messages read, metadata says "
                           f"{expected} ({recover_hint(self.path, 'may save')})")

    def close(self) -> None:
        try:
            self.reader.close()
        except Exception:  # noqa: BLE001
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) < 300 else text[:297] + "..."


def recover_hint(path: str | Path, verb: str = "saves") -> str:
    """The command that recovers the complete messages of a damaged or unfinished bag."""
    return f"./flexobs recover {path} {verb} its complete messages"


# --- damage: loud, and an error with --strict -------------------------------------------------

def damage_line(counts: dict[str, int]) -> str | None:
    """'name N, name M' of the non-zero damage counts (messages skipped, undecodable or left
    incomplete), or None when there is none."""
    bad = [f"{k} {int(v)}" for k, v in counts.items() if v]
    return ", ".join(bad) if bad else None


def report_damage(prog: str, counts: dict[str, int], strict: bool, what: str) -> bool:
    """Print the one stderr line of ``counts`` when any is non-zero (``what``: what was done
    with the damaged messages); True when that is an error (``--strict``)."""
    line = damage_line(counts)
    if line is None:
        return False
    if strict:
        print(f"{prog}: error: damaged input (--strict): {line}; {what}", file=sys.stderr)
        return True
    print(f"{prog}: warning: damaged input: {line}; {what} (--strict: exit 1)", file=sys.stderr)
    return False


class OneLineParser(argparse.ArgumentParser):
    """argparse with one-line errors, ``<prog>: error: ... (see --help)``, exit 2 (the usage
    is in --help): the bag tools' and ``./flexobs tune``'s command lines."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def nonneg_float(text: str) -> float:
    """argparse type: a finite number >= 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not v >= 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0: {text!r}")
    return v

"""Recover an unfinished bag: every complete message of a killed writer's files, into a bag.

A recorder killed with SIGKILL (or a crash, a full disk) leaves its bag directory without
metadata.yaml, and its mcap file without the summary and footer that rosbags' reader needs
(``./flexobs record`` writes DIR in place, bag_record; other writers of this project leave a
hidden ``.NAME.partial-*`` directory). :func:`recover` reads such files as a stream, as the mcap
spec (https://mcap.dev/spec) lays them out::

    magic "\\x89MCAP0\\r\\n" | record* | (summary, footer, magic: absent when killed)
    record = opcode u8 | length u64 | body       (little endian)

Header (0x01), Schema (0x03), Channel (0x04) and Message (0x05) records are read, also inside
Chunk (0x06: start/end time, uncompressed size, crc32, compression '' or 'zstd' or 'lz4',
records); index, statistics, metadata and attachment records are skipped, DataEnd (0x0F) ends
the data section. A file cut in the middle of a record (the kill) ends at the last complete
one: a truncated chunk gives up the messages that are complete in its available bytes (an
uncompressed chunk directly; a zstd chunk as far as its complete zstd blocks decompress).
Each message is kept if its channel and schema were seen and its CDR bytes hold a whole
message of its type; the others are counted (``undecodable``, ``unknown_channel``,
``unknown_type``) and dropped. The type is the one the file recorded: where the schema's
definition differs from today's (a .msg file changed since, or a type flexobs does not know)
the messages are checked against the recorded definition and written with it (its RIHS01
hash), so that nothing recorded is lost to a later change; otherwise today's typestore and its
fast structure walker (bag_common.strict_cdr). A chunk whose crc32 (when it has one; rosbags
writes 0) does not match is counted (``crc_mismatch_chunks``); its messages are still checked
one by one. sqlite3 bags (a .db3 whose writer died: only the committed transactions are in it,
the recorder commits every flush period) are read from their topics/messages tables, on a copy
(a hot journal is rolled back there, the source is never written).

The output is a proper bag written with :class:`~.bag_common.AtomicBag` (hidden temp dir,
renamed when complete), default ``NAME.recovered`` beside the unfinished bag, with the topics'
types and offered QoS from the channel records and the counts in ``custom_data``
(``flexobs.recover``). The source is never modified.
"""

from __future__ import annotations

import functools
import json
import re
import shutil
import sqlite3
import struct
import sys
import tempfile
from binascii import crc32
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from .bag_common import AtomicBag, BagError, bag_files, find_partials, writer_pid
from .bag_types import check_known, strict_cdr, typestore

MAGIC = b"\x89MCAP0\r\n"
_HEAD = struct.Struct("<BQ")              # opcode, record length
_MSG = struct.Struct("<HIQQ")             # channel id, sequence, log time, publish time
_CHUNK = struct.Struct("<QQQI")           # start, end, uncompressed size, crc32
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_DATA_END = (
    0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x0F)
# a record longer than this is not believed (a corrupt length): the largest flexobs record is a
# chunk of ~1 MB; other writers' chunks are a few MB
MAX_RECORD = 1 << 32


@dataclass
class Channel:
    topic: str
    typename: str | None          # None: no usable definition (its messages are dropped)
    qos: list
    store: object = None          # a typestore of the recorded definition; None: flexobs's
    msgdef: str | None = None     # the recorded definition and hash (with ``store``)
    rihs01: str | None = None


@functools.lru_cache(maxsize=64)
def _recorded_type(typename: str, encoding: str, text: str):
    """(store, msgdef, rihs01) of a recorded ros2msg definition that differs from the flexobs
    typestore's (or names a type it lacks); None where they are the same, or the recorded one
    is unusable (then the typestore's, if it knows the type)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    if encoding != "ros2msg" or not text.strip():
        return None
    try:
        store = get_typestore(Stores.ROS2_JAZZY)
        store.register(get_types_from_msg(text, typename))
        rihs = store.hash_rihs01(typename)
    except Exception:  # noqa: BLE001 - an unparsable definition: the typestore's, if any
        return None
    ours = typestore()
    if typename in ours.fielddefs and ours.hash_rihs01(typename) == rihs:
        return None
    return store, text, rihs


def _make_channel(topic: str, typename: str | None, encoding: str, text: str, qos) -> Channel:
    rec = _recorded_type(typename, encoding, text) if typename else None
    if rec is not None:
        return Channel(topic, typename, qos, *rec)
    if typename is not None:
        try:
            check_known(typename, topic)
        except BagError:
            typename = None
    return Channel(topic, typename, qos)


@dataclass
class Scan:
    """What reading the files found (the counts of the report)."""
    files: list[str] = field(default_factory=list)
    recovered: dict = field(default_factory=lambda: defaultdict(int))     # topic -> n
    undecodable: dict = field(default_factory=lambda: defaultdict(int))   # topic -> n
    types: dict = field(default_factory=dict)                             # topic -> type
    unknown_type: dict = field(default_factory=lambda: defaultdict(int))  # "topic [type]" -> n
    unknown_channel: int = 0
    chunks: int = 0
    partial_chunks: int = 0
    crc_mismatch_chunks: int = 0
    truncated_bytes: int = 0     # bytes at the end of a file (or of a chunk) not in a whole record
    complete_files: int = 0      # files that reached their DataEnd record (closed cleanly)
    problems: list[str] = field(default_factory=list)   # where reading stopped, and why


# --- reading mcap as a stream --------------------------------------------------------------------

def _string(b, p: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(b, p)
    end = p + 4 + n
    if end > len(b):
        raise ValueError("string runs past its record")
    return bytes(b[p + 4:end]).decode(), end


def _metadata_map(b, p: int) -> dict[str, str]:
    (n,) = _U32.unpack_from(b, p)
    p, end, out = p + 4, p + 4 + n, {}
    while p < end:
        k, p = _string(b, p)
        v, p = _string(b, p)
        out[k] = v
    return out


class _McapFile:
    """The records of one mcap file, read as a stream (see the module docstring)."""

    def __init__(self, path: Path, scan: Scan):
        self.path, self.scan = path, scan
        self.schemas: dict[int, tuple[str, str, str]] = {}   # id -> type name, encoding, text
        self.channels: dict[int, Channel] = {}

    def _records(self, b, p: int, end: int, where: str) -> Iterator[tuple[int, int, memoryview]]:
        """(opcode, offset, body) of the whole records in b[p:end]; a cut record (its opcode
        negated, the body as far as it goes) ends the stream."""
        while p < end:
            if end - p < 9:
                self.scan.truncated_bytes += end - p
                self.scan.problems.append(f"{where}: {end - p} bytes after offset {p} are not a "
                                          f"whole record (cut)")
                return
            op, n = _HEAD.unpack_from(b, p)
            if op == 0 or n > MAX_RECORD:
                self.scan.truncated_bytes += end - p
                self.scan.problems.append(f"{where}: invalid record (opcode {op:#x}, length {n}) "
                                          f"at offset {p}: {end - p} bytes after it not read")
                return
            body_end = p + 9 + n
            if body_end > end:
                yield -op, p, b[p + 9:end]         # a cut record: only a chunk is worth opening
                return
            yield op, p, b[p + 9:body_end]
            p = body_end

    def read(self) -> Iterator[tuple[Channel, int, bytes]]:
        data = self.path.read_bytes()
        b = memoryview(data)
        if bytes(b[:8]) != MAGIC:
            raise BagError(f"{self.path} is not an mcap file (no mcap magic at its start)")
        where = str(self.path)
        for op, at, body in self._records(b, 8, len(b), where):
            if op == OP_DATA_END:
                self.scan.complete_files += 1
                return
            if op == OP_CHUNK or op == -OP_CHUNK:
                yield from self._chunk(body, cut=op < 0, where=f"{where}: chunk at offset {at}")
            elif op < 0:
                self.scan.truncated_bytes += len(body) + 9
                self.scan.problems.append(f"{where}: its last record (opcode {-op:#x}) is cut: "
                                          f"{len(body) + 9} bytes dropped")
            else:
                yield from self._record(op, body, where)

    def _record(self, op: int, body, where: str) -> Iterator[tuple[Channel, int, bytes]]:
        try:
            if op == OP_MESSAGE:
                cid, _seq, log_time, _pub = _MSG.unpack_from(body, 0)
                ch = self.channels.get(cid)
                if ch is None:
                    self.scan.unknown_channel += 1
                elif ch.typename is None:
                    self.scan.unknown_type[ch.topic] += 1
                else:
                    yield ch, log_time, bytes(body[_MSG.size:])
            elif op == OP_SCHEMA:
                (sid,) = _U16.unpack_from(body, 0)
                name, p = _string(body, 2)
                encoding, p = _string(body, p)
                (n,) = _U32.unpack_from(body, p)
                self.schemas[sid] = (name, encoding, bytes(body[p + 4:p + 4 + n]).decode())
            elif op == OP_CHANNEL:
                self._channel(body)
        except (struct.error, ValueError, UnicodeDecodeError) as exc:
            self.scan.problems.append(f"{where}: unreadable record (opcode {op:#x}): {exc}")

    def _channel(self, body) -> None:
        from rosbags.rosbag2.metadata import parse_qos

        cid, sid = struct.unpack_from("<HH", body, 0)
        topic, p = _string(body, 4)
        _encoding, p = _string(body, p)
        meta = _metadata_map(body, p)
        typename, encoding, text = self.schemas.get(sid, (None, "", ""))
        try:
            qos = parse_qos(meta.get("offered_qos_profiles", ""))
        except Exception:  # noqa: BLE001 - unparsable QoS text: none recorded
            qos = []
        ch = self.channels[cid] = _make_channel(topic, typename, encoding, text, qos)
        if ch.typename is None:
            self.scan.unknown_type.setdefault(topic, 0)

    def _chunk(self, body, cut: bool, where: str) -> Iterator[tuple[Channel, int, bytes]]:
        scan = self.scan
        scan.chunks += 1
        try:
            _t0, _t1, size, crc = _CHUNK.unpack_from(body, 0)
            compression, p = _string(body, _CHUNK.size)
            (n,) = _U64.unpack_from(body, p)
        except (struct.error, ValueError, UnicodeDecodeError):
            scan.partial_chunks += cut
            scan.truncated_bytes += len(body) + 9
            scan.problems.append(f"{where}: chunk header {'cut' if cut else 'unreadable'}: "
                                 f"{len(body) + 9} bytes dropped")
            return
        stored = body[p + 8:p + 8 + n]
        cut = cut or len(stored) < n
        try:
            raw = _decompress(stored, compression, size, whole=not cut)
        except Exception as exc:  # noqa: BLE001 - zstd/lz4 raise their own kinds
            scan.truncated_bytes += len(stored)
            scan.partial_chunks += cut
            scan.problems.append(f"{where}: {compression or 'uncompressed'} data "
                                 f"{'cut and ' if cut else ''}unreadable ({exc}): dropped")
            return
        if cut:
            scan.partial_chunks += 1
            scan.problems.append(f"{where}: cut by the end of the file ({len(stored)} of {n} "
                                 f"bytes): its complete messages kept")
        elif len(raw) != size:
            scan.problems.append(f"{where}: {len(raw)} bytes, its header says {size}")
        elif crc and crc32(raw) != crc:
            scan.crc_mismatch_chunks += 1
            scan.problems.append(f"{where}: crc32 mismatch (damaged); its messages checked one by one")
        msgs = []
        raw_view = memoryview(raw)
        for op, _at, rec in self._records(raw_view, 0, len(raw), where):
            if op < 0:   # a record cut inside the chunk: the chunk's own truncated tail
                scan.truncated_bytes += len(rec) + 9
                continue
            msgs.extend(self._record(op, rec, where))
        msgs.sort(key=lambda m: m[1])   # log-time order inside a chunk (as rosbags' reader)
        yield from msgs


def _decompress(data, compression: str, size: int, whole: bool) -> bytes:
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        try:
            from compression import zstd
        except ImportError:
            from backports import zstd
        if whole:
            return zstd.decompress(bytes(data))
        # a cut frame: what its complete blocks hold (the rest is not there)
        return zstd.ZstdDecompressor().decompress(bytes(data))
    if compression == "lz4":
        import lz4.frame

        if whole:
            return lz4.frame.decompress(bytes(data))
        d = lz4.frame.LZ4FrameDecompressor()
        return d.decompress(bytes(data))
    raise ValueError(f"unknown chunk compression {compression!r}")


# --- sqlite3 -------------------------------------------------------------------------------------

def _read_db3(path: Path, scan: Scan) -> Iterator[tuple[Channel, int, bytes]]:
    """The committed messages of a rosbag2 sqlite3 file, read on a copy (with its journal)."""
    from rosbags.rosbag2.metadata import parse_qos

    with tempfile.TemporaryDirectory(prefix="flexobs-recover-") as tmp:
        copy = Path(tmp) / path.name
        for suffix in ("", "-journal", "-wal", "-shm"):
            src = path.with_name(path.name + suffix)
            if src.exists():
                shutil.copyfile(src, copy.with_name(copy.name + suffix))
        try:
            db = sqlite3.connect(copy)
            try:
                rows = db.execute("SELECT id, name, type, offered_qos_profiles FROM topics").fetchall()
                try:
                    defs = {t: (e, d) for t, e, d in db.execute(
                        "SELECT topic_type, encoding, encoded_message_definition "
                        "FROM message_definitions")}
                except sqlite3.DatabaseError:   # an older rosbag2 schema: no definitions
                    defs = {}
                channels = {}
                for tid, topic, typename, qos_text in rows:
                    try:
                        qos = parse_qos(qos_text or "")
                    except Exception:  # noqa: BLE001
                        qos = []
                    ch = channels[tid] = _make_channel(topic, typename,
                                                       *defs.get(typename, ("", "")), qos)
                    if ch.typename is None:
                        scan.unknown_type.setdefault(topic, 0)
                for tid, ts, data in db.execute(
                        "SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp, id"):
                    ch = channels.get(tid)
                    if ch is None:
                        scan.unknown_channel += 1
                    elif ch.typename is None:
                        scan.unknown_type[ch.topic] += 1
                    else:
                        yield ch, ts, bytes(data)
                scan.complete_files += 1
            finally:
                db.close()
        except sqlite3.DatabaseError as exc:
            scan.problems.append(f"{path}: sqlite3: {exc}")


# --- the source, the output ----------------------------------------------------------------------

def _natural(p: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def resolve_source(src: str | Path) -> tuple[Path, list[Path]]:
    """(bag directory, its storage files) for SRC: an unfinished bag directory, a hidden
    ``.NAME.partial-*`` directory, a .mcap/.db3 file, or a missing NAME whose partial exists."""
    src = Path(src)
    if src.is_file():
        if src.suffix not in (".mcap", ".db3"):
            raise BagError(f"{src} is not a .mcap or .db3 file")
        bagdir, files = src.parent, [src]
    elif src.is_dir():
        bagdir = src
        if not bag_files(src):
            m = re.fullmatch(r"\.(.+)\.partial-.*", src.name)
            if m and (src / m.group(1)).is_dir():
                bagdir = src / m.group(1)
        files = bag_files(bagdir)
        if not files:
            raise BagError(f"no .mcap or .db3 file in {bagdir}")
    else:
        partials = find_partials(src)
        if not partials:
            raise BagError(f"no bag at {src} (no such file or directory, no .{src.name}.partial-*)")
        if len(partials) > 1:
            raise BagError(f"no bag at {src}, but {len(partials)} unfinished ones: "
                           f"{', '.join(map(str, partials))} (recover one of them)")
        bagdir = partials[0] / src.name
        files = bag_files(bagdir)
        if not files:
            raise BagError(f"no .mcap or .db3 file in {bagdir}")
    pid = writer_pid(bagdir)
    if pid is not None:
        raise BagError(f"{bagdir} is still being recorded (pid {pid}): stop the recorder first "
                       f"(Ctrl-C makes it a bag)")
    mcaps = sorted((f for f in files if f.suffix == ".mcap"), key=_natural)
    return bagdir, mcaps or sorted(files, key=_natural)


def default_output(bagdir: Path) -> Path:
    """NAME.recovered beside the bag NAME (beside its partial directory, for one)."""
    parent = bagdir.parent
    if re.fullmatch(rf"\.{re.escape(bagdir.name)}\.partial-.*", parent.name):
        parent = parent.parent
    return parent / f"{bagdir.name}.recovered"


def recover(src: str | Path, out: str | Path | None = None, storage: str = "mcap") -> dict:
    """Write every complete message of the unfinished bag ``src`` into the bag ``out``."""
    bagdir, files = resolve_source(src)
    out = Path(out) if out is not None else default_output(bagdir)
    scan = Scan(files=[str(f) for f in files])
    bag = AtomicBag(out, storage)
    try:
        for f in files:
            stream = _read_db3(f, scan) if f.suffix == ".db3" else _McapFile(f, scan).read()
            for ch, ts, data in stream:
                try:
                    if ch.store is None:
                        data = strict_cdr(data, ch.typename)
                    else:   # the recorded definition: rosbags' strict decoder checks it
                        ch.store.deserialize_cdr(data, ch.typename)
                except Exception:  # noqa: BLE001 - BagError, rosbags' SerdeError
                    scan.undecodable[ch.topic] += 1
                    continue
                if ch.topic not in bag.connections:
                    bag.add_topic(ch.topic, ch.typename, ch.qos, ch.msgdef, ch.rihs01)
                    scan.types[ch.topic] = ch.typename
                bag.write(ch.topic, ts, data)
                scan.recovered[ch.topic] += 1
        summary = _summary(src, bagdir, out, scan)
        if not summary["messages"]:
            raise BagError(f"nothing to recover in {bagdir}: no complete message"
                           + (f" ({scan.problems[0]})" if scan.problems else ""))
        bag.set_custom_data("flexobs.recover", json.dumps(summary, sort_keys=True))
        bag.close()
    except BaseException:
        bag.abort()
        raise
    return summary


def _summary(src, bagdir: Path, out: Path, scan: Scan) -> dict:
    topics = sorted(set(scan.recovered) | set(scan.undecodable) | set(scan.unknown_type))
    return {
        "source": str(src), "bag_dir": str(bagdir), "files": scan.files, "output": str(out),
        "messages": sum(scan.recovered.values()),
        "dropped": sum(scan.undecodable.values()) + sum(scan.unknown_type.values())
        + scan.unknown_channel,
        "topics": {t: {"type": scan.types.get(t), "recovered": scan.recovered.get(t, 0),
                       "undecodable": scan.undecodable.get(t, 0),
                       "unknown_type": scan.unknown_type.get(t, 0)} for t in topics},
        "unknown_channel_messages": scan.unknown_channel,
        "truncated_bytes": scan.truncated_bytes, "chunks": scan.chunks,
        "partial_chunks": scan.partial_chunks, "crc_mismatch_chunks": scan.crc_mismatch_chunks,
        "complete_files": scan.complete_files, "problems": scan.problems,
    }


def recover_cli(src: str, out: str | None, storage: str, as_json: bool) -> int:
    s = recover(src, out, storage)
    say = lambda text: print(f"flexobs recover: {text}", file=sys.stderr)  # noqa: E731
    state = ("closed cleanly" if s["complete_files"] == len(s["files"]) else
             f"unfinished: no index, {s['truncated_bytes']} bytes of cut records at the end")
    say(f"wrote {s['output']}: {s['messages']} messages on {len(s['topics'])} topics from "
        f"{s['bag_dir']} ({state}; {s['dropped']} messages dropped)")
    for topic, t in s["topics"].items():
        extra = "".join(f", {t[k]} {k} dropped" for k in ("undecodable", "unknown_type") if t[k])
        say(f"  {topic} [{t['type'] or 'unknown type'}]: {t['recovered']} recovered{extra}")
    for text in s["problems"][:5]:
        say(f"  note: {text}")
    if len(s["problems"]) > 5:
        say(f"  note: ... {len(s['problems']) - 5} more (--json lists them)")
    if as_json:
        print(json.dumps(s, indent=2, sort_keys=True))
    return 0

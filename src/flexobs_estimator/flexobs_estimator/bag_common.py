"""Bag files of the bag tools: safe writing (a bag appears complete or not at all, or while
recording is found and recoverable), reading with clear errors, damage reports, the CLI
parser.  The message types and CDR interop: :mod:`.bag_types`; QoS: :mod:`.bag_qos`.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import struct
import sys
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

from rosbags.interfaces import (
    Qos,
)
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
from rosbags.rosbag2.storage_mcap import McapWriter

from .bag_types import BagError, check_known, typestore

BAG_VERSION = 9  # rosbag2 metadata version of Jazzy
STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}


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

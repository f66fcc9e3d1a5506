"""Re-estimate a bag offline: the estimator core run directly on the bag's measurements.

No DDS, no clock: the bag's three measurement topics are read in log-time order (mcap bags
through :func:`fast_mcap_source`) and each message's CDR bytes are handed to the *live
estimator node's own* raw subscription callback (the node parses them, cdr.py; a message it
cannot parse makes the bag corrupt here, where the live node counts and skips it; for a
subscription taking messages, the bytes would be decoded first: rosbags' decoder, rclpy's
with ``rclpy_decode``). What the node publishes, canonical CDR bytes (cdr_out.py), is
captured and written into a new bag as it is (see bag_codec.OfflineEstimator). The same
samples therefore give the same estimates as the live node; the only fields that differ are
wall-clock ones (EstimatorStatus.step_time_ms and latency_ms), written as 0 offline so that
re-estimation is deterministic (byte-identical output for the same input).

Per sample, besides the estimator core (~0.12 ms with the numba kernels): ~0.06 ms for
reading (zstd chunks, the next one decompressed in a helper thread meanwhile), parsing,
encoding the four outputs and writing them (bench/bench_bags.py: ~11.5x real time).

Each output is logged at the log time of the input message that completed its sample (the
moment the live node could have produced it), so the output bag lines up with the input.

Damage is loud: the input parts the estimator skipped (:data:`DAMAGE_COUNTERS`: undecodable
bytes, wrong size/names/kind, non-finite, late, duplicate) and the samples left incomplete by
them are counted (``damage`` in the summary) and printed as one stderr line; with ``strict``
(``--strict``) any of them is an error: OUT is not written, exit 1.
"""

from __future__ import annotations

import heapq
import json
import math
import struct
import sys
import time
from operator import itemgetter
from pathlib import Path

from flexobs_ros.interface import TORQUE_TOPICS
from flexobs_ros.interface import input_topics as node_input_topics

from .bag_codec import OfflineEstimator
from .bag_common import AtomicBag, BagError, BagReader, report_damage
from .bag_qos import qos_from_rclpy
from .bag_types import cdr_end, decode_cdr

_STAMP_LE, _STAMP_BE = struct.Struct("<iI"), struct.Struct(">iI")
INPUT_TOPICS = node_input_topics("measured")   # the default (the paper's) measurement topics
# EstimatorCore counters of input parts it skipped, and of samples they left incomplete
DAMAGE_COUNTERS = ("undecodable_parts", "bad_size_parts", "bad_name_parts", "bad_kind_parts",
                   "nonfinite_parts", "late_parts", "duplicate_parts", "incomplete_dropped")


def input_topics(params: dict | None) -> dict[str, str]:
    """The measurement topics the estimator node reads with these parameters (the torques from
    /flexobs/applied_torques with ``torque_input: applied``); a bad value is left to the node's
    parameter check."""
    value = (params or {}).get("torque_input", "measured")
    return node_input_topics(value if value in TORQUE_TOPICS else "measured")


_OP_LEN, _MCAP_MSG = struct.Struct("<BQ"), struct.Struct("<HIQQ")   # record head; Message


def fast_mcap_source(reader: BagReader) -> bool:
    """Give ``reader`` a cheaper message source where the bag is of the usual kind (mcap
    files of indexed chunks, no per-message compression; what flexobs writes): the same
    (connection, log time, bytes) in the same order as rosbags' own reader, whose chunk
    reading builds a BytesIO per record (~6 us a message; this ~1.5 us). It replaces the
    ``messages`` of this one rosbags Reader; :meth:`BagReader.messages` (metadata count
    check, one-line errors) is unchanged. Returns False (nothing changed) for other bags.
    Mirrors rosbags 0.11.9 (``DirectoryReader.messages``, ``McapReader.messages``, ``msgsrc``);
    tests/test_bags_fast_read.py compares the two on every kind of bag the tools write."""
    from rosbags.rosbag2.reader import DirectoryReader
    from rosbags.rosbag2.storage_mcap import McapReader, read_exact
    from rosbags.rosbag2.storage_mcap import decompress as decompress_chunk

    rd = reader.reader
    top = getattr(rd, "storage", None)
    if (type(top) is not DirectoryReader or top.metadata.compression_mode == "message"
            or not top.storages
            or not all(type(st) is McapReader and st.chunks for st in top.storages)):
        return False

    def read_chunk(chunk, bio):
        bio.seek(chunk.chunk_start_offset + 9 + 24)
        crc = int.from_bytes(read_exact(bio, 4), "little")
        bio.seek(chunk.chunk_start_offset + 9 + 40 + len(chunk.compression))
        return read_exact(bio, chunk.compressed_size), crc

    def chunk_messages(chunk, channels, fetch):
        # as rosbags' msgsrc: a head at the chunk's start time, decompressed only when the
        # merge reaches it; the chunk's messages of the wanted channels, sorted by log time
        yield chunk.message_start_time, 0, None, None
        data = fetch(chunk)
        lo, hi, where = chunk.message_start_time, chunk.message_end_time, chunk.chunk_start_offset
        out = []
        pos, end = 0, len(data)
        while pos < end:
            op, size = _OP_LEN.unpack_from(data, pos)
            rec, pos = pos + 9, pos + 9 + size
            if op == 0x05:
                cid, _seq, log_time, _pub = _MCAP_MSG.unpack_from(data, rec)
                conn = channels.get(cid)
                if conn is not None and lo <= log_time <= hi:
                    out.append((log_time, where, conn, data[rec + 22:pos]))
        if pos != end:
            raise ValueError(f"truncated record in the chunk at offset {where}")
        out.sort(key=itemgetter(0))
        yield from out

    def messages(connections=(), start=None, stop=None):
        if start is not None or stop is not None:
            raise NotImplementedError("fast_mcap_source: no time window")
        wanted = connections or top.connections
        for st in top.storages:
            channels = {}
            for x in st.connections:   # storage connection -> bag connection (as rosbags)
                conn = next((y for y in wanted if y.topic == x.topic and y.msgtype == x.msgtype
                             and y.ext == x.ext
                             and (not x.digest or not y.digest or y.digest == x.digest)), None)
                if conn is not None:
                    channels[x.id] = conn
            if not channels:
                continue
            wanted_chunks = [c for c in st.chunks
                             if any(c.channel_count.get(cid, 0) for cid in channels)]
            fetch = _Prefetch(sorted(wanted_chunks, key=lambda c: c.message_start_time),
                              lambda c, bio=st.bio: read_chunk(c, bio),
                              decompress_chunk)
            try:
                ordered = fetch.chunks
                if all(a.message_end_time < b.message_start_time
                       for a, b in zip(ordered, ordered[1:], strict=False)):
                    # chunks apart in time (what flexobs writes): the merge is a concatenation
                    for c in ordered:
                        it = chunk_messages(c, channels, fetch)
                        next(it)                                   # the chunk's head
                        for ts, _where, conn, data in it:
                            yield conn, ts, data
                else:
                    for ts, where, conn, data in heapq.merge(
                            *[chunk_messages(c, channels, fetch) for c in wanted_chunks]):
                        if where:
                            yield conn, ts, data
            finally:
                fetch.close()

    rd.messages = messages
    return True


class _Prefetch:
    """Chunk decompression one chunk ahead, in a helper thread: zstd releases the GIL, so the
    next chunk is decompressed (~2 ms a MB) while the estimator works through this one (the
    kernels release the GIL too). ``fetch(chunk)`` returns the chunk's records, the same bytes
    as decompressing in line; the file is read in the caller's thread (one reader at a time).
    A failure is raised from ``fetch`` of that chunk, as if it had been decompressed there."""

    def __init__(self, chunks, read, decompress):
        from concurrent.futures import ThreadPoolExecutor

        self.chunks = chunks                      # in the order the merge reaches them
        self.order = {id(c): k for k, c in enumerate(chunks)}
        self.read, self.decompress = read, decompress
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="flexobs-unzstd")
        self.futures: dict[int, object] = {}

    def _submit(self, k: int) -> None:
        if 0 <= k < len(self.chunks) and k not in self.futures:
            c = self.chunks[k]
            data, crc = self.read(c)
            self.futures[k] = self.pool.submit(self.decompress, data, c.compression,
                                               c.uncompressed_size, crc)

    def __call__(self, chunk):
        k = self.order[id(chunk)]
        self._submit(k)
        self._submit(k + 1)
        return self.futures.pop(k).result()

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


def default_params_file() -> Path | None:
    """The estimator's shipped parameter file (what ``./flexobs demo`` starts the node with)."""
    try:
        from ament_index_python.packages import get_package_share_directory

        f = Path(get_package_share_directory("flexobs_estimator")) / "config" / "estimator.yaml"
        if f.is_file():
            return f
    except Exception:  # noqa: BLE001 - not on the ament index
        pass
    f = Path(__file__).resolve().parents[1] / "config" / "estimator.yaml"
    return f if f.is_file() else None


def load_params(path: str | None) -> dict:
    """Estimator parameters from YAML: a flat mapping, or a ROS 2 params file
    ``{<node or /**>: {ros__parameters: {...}}}`` (the first node entry is used).
    No file: the shipped config/estimator.yaml, as the demo uses."""
    if not path:
        path = default_params_file()
        if path is None:
            return {}
    import yaml

    p = Path(path)
    if not p.is_file():
        raise BagError(f"no parameter file {p}")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as exc:
        raise BagError(f"parameter file {p} is not valid YAML: {' '.join(str(exc).split())}") from None
    if not isinstance(data, dict):
        raise BagError(f"parameter file {p} must hold a mapping")
    for value in data.values():
        if isinstance(value, dict) and "ros__parameters" in value:
            data = value["ros__parameters"] or {}
            break
    if not isinstance(data, dict):
        raise BagError(f"parameter file {p}: ros__parameters must be a mapping")
    return data


def reestimate(bag: str | Path, out: str | Path, params: dict | None = None,
               storage: str = "mcap", rclpy_decode: bool = False, strict: bool = False) -> dict:
    """Run the estimator node's code over ``bag``'s measurements, write its outputs to ``out``
    (with ``strict``, only if no input was damaged: ``output`` None in the summary otherwise)."""
    import rclpy.serialization as rser

    t_wall = time.perf_counter()
    with BagReader(bag) as reader:
        fast_mcap_source(reader)
        # check the bag before the (slower) estimator is built
        inputs = input_topics(params)
        reader.require(inputs)
        for topic, typename in inputs.items():
            have = reader.topics[topic].msgtype
            if have != typename:
                raise BagError(f"bag {bag}: {topic} has type {have}, expected {typename}")
        with OfflineEstimator(params) as est:
            if set(est.inputs) != set(inputs):
                raise BagError(f"the estimator node subscribes {sorted(est.inputs)}, "
                               f"bagtools expects {sorted(inputs)}")
            classes = {t: cls for t, (_tn, cls) in est.inputs.items()}
            raw_topics = {t: est.wants_raw(t) for t in est.inputs}
            if rclpy_decode:
                def decode(raw, topic):
                    return rser.deserialize_message(bytes(raw), classes[topic])
            else:
                # rosbags' generated decoder: the same field values as rclpy's message (the
                # node's callbacks read header.stamp and the name/value arrays), ~7x cheaper
                # than building rclpy messages; the round-trip tests check the outputs equal
                def decode(raw, topic):
                    return decode_cdr(raw, inputs[topic])
            t_setup = time.perf_counter() - t_wall
            writer = AtomicBag(out, storage)
            try:
                for topic, (typename, qos) in est.outputs.items():
                    writer.add_topic(topic, typename, [qos_from_rclpy(qos)])
                n_in = undecodable = 0
                t_first = t_last = None
                write_many = writer.write_many
                t_loop, cpu_loop = time.perf_counter(), time.thread_time()
                for conn, ts, raw in reader.messages(inputs):
                    n_in += 1
                    topic = conn.topic
                    # the bag's time span from the header stamps (all three types start with
                    # a std_msgs/Header): log times stretch when the publisher ran late
                    if len(raw) >= 12:
                        sec, nsec = _STAMP_LE.unpack_from(raw, 4) if raw[1] else _STAMP_BE.unpack_from(raw, 4)
                        stamp = sec * 1_000_000_000 + nsec
                        if t_first is None:
                            t_first = t_last = stamp
                        elif stamp < t_first:
                            t_first = stamp
                        elif stamp > t_last:
                            t_last = stamp
                    if raw_topics[topic]:
                        # the node's own parser checks the structure (counts and skips)
                        msg = raw if type(raw) is bytes else bytes(raw)
                    else:
                        # rclpy's decoder accepts some garbage: check the CDR structure first
                        try:
                            cdr_end(raw, inputs[topic])
                            msg = decode(raw, topic)
                        except Exception:  # noqa: BLE001 - rclpy raises several kinds
                            undecodable += 1     # skipped, as the node's parser does
                            continue
                    outs = est.feed(topic, msg)
                    if outs:
                        write_many(ts, outs)
                # the end of the bag: what still waits for parts that will never come is fused
                # now (a live node would fuse it on the next message); logged at the last time
                if n_in:
                    outs = est.flush()
                    if outs:
                        write_many(ts, outs)
                loop_s = time.perf_counter() - t_loop
                loop_cpu_s = time.thread_time() - cpu_loop
                status = est.status()
                damage = {k: int(status.get(k, 0)) for k in DAMAGE_COUNTERS}
                damage["undecodable_parts"] += undecodable
                n_out = writer.counts()
                writer.set_custom_data("flexobs.reestimate", json.dumps(
                    {"source": str(bag), "params": params or {}, "damage": damage},
                    sort_keys=True, default=str))
                if strict and any(damage.values()):
                    writer.abort()
                    out = None
                else:
                    writer.close()
            except BaseException:
                writer.abort()
                raise
    wall = time.perf_counter() - t_wall
    span = (t_last - t_first) / 1e9 if t_first is not None else 0.0
    return {
        "input": str(bag), "output": None if out is None else str(out),
        "input_messages": n_in, "outputs": n_out, "damage": damage,
        "samples_estimated": int(status.get("samples_estimated", 0)),
        "bag_span_s": span,   # header stamps of the measurements, last - first
        "wall_s": wall, "setup_s": t_setup, "loop_s": loop_s,
        "loop_cpu_s": loop_cpu_s,   # CPU time of this thread in the loop (less load-dependent)
        # speed of the estimation itself (the estimator's construction, ~1 s, excluded)
        "speed_x_realtime": (span / loop_s) if loop_s > 0 and span > 0 else math.nan,
        "status": {k: v for k, v in status.items() if not k.startswith("step_ms")},
    }


def reestimate_cli(bag: str, out: str, params_file: str | None, storage: str,
                   as_json: bool, strict: bool = False) -> int:
    params = load_params(params_file)
    summary = reestimate(bag, out, params, storage, strict=strict)
    if as_json:
        print(json.dumps(summary, indent=2, sort_keys=True, default=_jsonable))
    if report_damage("flexobs reestimate", summary["damage"], strict,
                     f"{out} not written" if strict else "those parts were skipped"):
        return 1
    print(f"flexobs reestimate: wrote {out}: {summary['samples_estimated']} estimates from "
          f"{summary['input_messages']} measurement messages in {summary['wall_s']:.2f} s "
          f"(estimation {summary['speed_x_realtime']:.1f}x real time, setup "
          f"{summary['setup_s']:.1f} s)", file=sys.stderr)
    return 0


def _jsonable(v):
    try:
        import numpy as np

        if isinstance(v, np.generic):
            return v.item()
        if isinstance(v, np.ndarray):
            return v.tolist()
    except ImportError:  # pragma: no cover
        pass
    return str(v)

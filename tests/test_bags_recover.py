"""Crash-safe recording and `./flexobs recover` (issue #14, item 4).

- a real `./flexobs record` killed with SIGKILL mid-recording leaves DIR (found, not hidden),
  readers point to recover, recover writes a bag with every complete message (checked against
  an independent stream reader, the `mcap` package) and counts per topic;
- a writer that SIGKILLs itself right after a flush + some more messages: exactly the flushed
  messages come back, byte for byte (mcap plain and zstd, sqlite3);
- files cut at every kind of place, a corrupt message, a partial directory: recover keeps the
  complete messages (oracle: the records' byte positions in the intact file), counts the rest.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from rosbags.rosbag2 import Reader

from flexobs_estimator import bag_common as bc
from flexobs_estimator import bag_types as bt
from flexobs_estimator.bag_recover import recover

HERE = Path(__file__).resolve().parent
PUBLISHER = HERE / "bag_publisher.py"
TOPICS = {"/flexobs/joint_angles": "sensor_msgs/msg/JointState",
          "/flexobs/curvatures": "flexobs_msgs/msg/CurvatureArray"}

# Deterministic messages, the same in the test and in the self-killing writer process.
MESSAGES = r'''
import numpy as np
from flexobs_estimator import bag_common as bc

from flexobs_estimator import bag_types as bt
from flexobs_estimator import bag_types as bt

def messages(n):
    """(topic, log time ns, CDR) of n ticks x 2 topics at 500 Hz; payloads vary with k."""
    store = bt.typestore()
    T = store.types
    out = []
    for k in range(n):
        stamp = T["builtin_interfaces/msg/Time"](sec=10 + k // 500, nanosec=(k % 500) * 2_000_000)
        head = T["std_msgs/msg/Header"](stamp=stamp, frame_id="f%d" % (k % 7))
        js = T["sensor_msgs/msg/JointState"](
            header=head, name=["q1", "q2", "q3"], position=np.array([k, -k, k * 0.5], float),
            velocity=np.zeros(0), effort=np.zeros(0))
        ca = T["flexobs_msgs/msg/CurvatureArray"](
            header=head, names=["gamma1", "gamma2", "gamma4"],
            curvature=np.array([k * 1e-3, 1.0, 2.0]))
        ts = 10_000_000_000 + k * 2_000_000
        out.append(("/flexobs/joint_angles", ts, bytes(store.serialize_cdr(js, "sensor_msgs/msg/JointState"))))
        out.append(("/flexobs/curvatures", ts + 1, bytes(store.serialize_cdr(ca, "flexobs_msgs/msg/CurvatureArray"))))
    return out
'''
_ns: dict = {}
exec(MESSAGES, _ns)  # noqa: S102 - the shared generator above
messages = _ns["messages"]

TOOL = [sys.executable, "-m", "flexobs_estimator.bagtools"]


def run(*args, timeout=120, env=None):
    env = dict(os.environ if env is None else env)
    env.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(200, 230)))
    res = subprocess.run([*TOOL, *map(str, args)], capture_output=True, text=True,
                         timeout=timeout, env=env)
    return res.returncode, res.stdout, res.stderr


def one_line_error(rc, err, *words):
    assert rc == 1, f"exit {rc}, stderr:\n{err}"
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    for w in words:
        assert w.lower() in lines[0].lower(), f"{w!r} not in {lines[0]!r}"


def read_bag(path: Path) -> list[tuple[str, int, bytes]]:
    with Reader(path) as r:
        return [(c.topic, ts, bytes(raw)) for c, ts, raw in r.messages()]


def finished_bag(path: Path, n: int, compress: bool = False) -> Path:
    bag = bc.AtomicBag(path, "mcap", compress)
    for t, ty in TOPICS.items():
        bag.add_topic(t, ty)
    for t, ts, raw in messages(n):
        bag.write(t, ts, raw)
    return bag.close()


def record_ends(mcap: bytes, msgs) -> list[int]:
    """The file offset where each message's record ends in an uncompressed mcap (found by
    its bytes, in order): the oracle of what a cut at any offset leaves complete."""
    ends, pos = [], 0
    for _t, ts, raw in msgs:
        key = ts.to_bytes(8, "little") * 2 + raw          # log time, publish time, data
        at = mcap.find(key, pos)
        assert at > 0
        pos = at + len(key)
        ends.append(pos)
    return ends


# --- a writer killed by SIGKILL ------------------------------------------------------------------

def _self_killing_writer(out: Path, storage: str, compress: bool, n_flushed: int, n_after: int):
    code = MESSAGES + f'''
import os, signal
msgs = messages({n_flushed + n_after})
bag = bc.AtomicBag({str(out)!r}, {storage!r}, {compress!r}, in_place=True)
for t, ty in {TOPICS!r}.items():
    bag.add_topic(t, ty)
for i, (t, ts, raw) in enumerate(msgs):
    if i == 2 * {n_flushed}:
        bag.flush()
    bag.write(t, ts, raw)
os.kill(os.getpid(), signal.SIGKILL)
'''
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == -signal.SIGKILL, res.stderr


@pytest.mark.parametrize("storage,compress", [("mcap", False), ("mcap", True), ("sqlite3", False)])
def test_killed_writer_keeps_every_flushed_message(tmp_path, storage, compress):
    """Killed right after a flush + 40 more ticks: the bag is where it was asked for, not a
    bag yet, and recover gives back exactly the flushed messages, byte for byte."""
    n = 3000                                   # 6000 messages, ~1 MB: several mcap chunks
    out = tmp_path / "rec"
    _self_killing_writer(out, storage, compress, n, 40)
    assert out.is_dir() and not (out / "metadata.yaml").exists()
    assert bc.writer_pid(out) is None          # the lock died with the writer
    before = {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in out.iterdir()}
    rc, _o, err = run("play", out)
    one_line_error(rc, err, "unfinished bag", f"./flexobs recover {out}")
    summary = recover(out)
    rec = tmp_path / "rec.recovered"
    assert summary["output"] == str(rec)
    got = read_bag(rec)
    want = messages(n)
    assert len(got) == len(want) == summary["messages"]
    assert sorted(got) == sorted(want)
    assert {t: v["recovered"] for t, v in summary["topics"].items()} == dict.fromkeys(TOPICS, n)
    assert summary["dropped"] == 0 and summary["complete_files"] == (storage == "sqlite3")
    with Reader(rec) as r:                      # a proper bag: types, counts, QoS
        assert {c.topic: (c.msgtype, c.msgcount) for c in r.connections} == {
            t: (ty, n) for t, ty in TOPICS.items()}
        assert r.message_count == 2 * n
    import yaml

    info = yaml.safe_load((rec / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert json.loads(info["custom_data"]["flexobs.recover"])["messages"] == 2 * n
    assert {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in out.iterdir()} == before


# --- cut and damaged files ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def plain_bag(tmp_path_factory):
    return finished_bag(tmp_path_factory.mktemp("plain") / "b", 4000)


def _cut_copy(src: Path, dst: Path, cut: int) -> Path:
    dst.mkdir()
    data = (src / f"{src.name}.mcap").read_bytes()
    (dst / f"{dst.name}.mcap").write_bytes(data[:cut])
    return dst


def test_cut_anywhere_keeps_every_complete_message(tmp_path, plain_bag):
    """A file cut at random offsets (inside chunks, inside records, in the summary): the
    recovered messages are exactly those whose record ends before the cut, in order."""
    data = (plain_bag / "b.mcap").read_bytes()
    want = read_bag(plain_bag)
    ends = record_ends(data, want)
    rnd = random.Random(14)
    cuts = sorted(rnd.randrange(ends[0], len(data)) for _ in range(6)) + [ends[700], ends[700] - 1]
    for i, cut in enumerate(cuts):
        src = _cut_copy(plain_bag, tmp_path / f"c{i}", cut)
        summary = recover(src)
        got = read_bag(tmp_path / f"c{i}.recovered")
        n = sum(e <= cut for e in ends)
        assert got == want[:n], f"cut at {cut}: {len(got)} recovered, {n} complete"
        assert summary["messages"] == n and summary["dropped"] == 0


def test_cut_zstd_keeps_a_prefix(tmp_path):
    """zstd chunks: a cut chunk gives what its complete zstd blocks hold; never a message that
    was not in the file, never one out of order, at least every message of the whole chunks."""
    bag = finished_bag(tmp_path / "z", 6000, compress=True)
    want = read_bag(bag)
    with Reader(bag) as r:
        chunks = r.storage.storages[0].chunks   # (rosbags' chunk index of the intact file)
    for i, ch in enumerate(chunks[:3]):
        cut = ch.chunk_start_offset + ch.chunk_length // 2 + 1000 * i
        src = _cut_copy(bag, tmp_path / f"z{i}", cut)
        recover(src)
        got = read_bag(tmp_path / f"z{i}.recovered")
        whole = sum(sum(c.channel_count.values()) for c in chunks
                    if c.chunk_start_offset + c.chunk_length <= cut)
        assert whole <= len(got) < len(want) and got == want[:len(got)], (cut, len(got), whole)


def test_corrupt_message_dropped_and_counted(tmp_path, plain_bag):
    data = bytearray((plain_bag / "b.mcap").read_bytes())
    want = read_bag(plain_bag)
    at = record_ends(bytes(data), want)[101] - len(want[101][2])   # message 101's CDR
    data[at + 12:at + 16] = b"\xff\xff\xff\x7f"                      # absurd frame_id length
    src = tmp_path / "bad"
    src.mkdir()
    (src / "bad.mcap").write_bytes(bytes(data))
    summary = recover(src, tmp_path / "fixed")
    topic = want[101][0]
    assert summary["topics"][topic]["undecodable"] == 1 and summary["dropped"] == 1
    assert read_bag(tmp_path / "fixed") == want[:101] + want[102:]
    assert summary["complete_files"] == 1        # the rest of the file was intact


def test_recorded_definitions_are_kept(tmp_path):
    """A type flexobs does not know, and a known name whose definition changed since the
    recording: recover keeps their messages, checked and written with the recorded
    definitions (same RIHS01 hashes as recorded), nothing dropped."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(get_types_from_msg("float64 x\nstring label", "nosuch_msgs/msg/Thing"))
    store.register(get_types_from_msg("std_msgs/Header header\nuint32 old_field",
                                      "flexobs_msgs/msg/EstimatorStatus"))   # an old layout
    with Writer(tmp_path / "odd", version=9, storage_plugin=bc.STORAGES["mcap"]) as w:
        c1 = w.add_connection("/x/thing", "nosuch_msgs/msg/Thing", typestore=store)
        c2 = w.add_connection("/flexobs/estimator_status", "flexobs_msgs/msg/EstimatorStatus",
                              typestore=store)
        T = store.types
        for k in range(50):
            w.write(c1, k, store.serialize_cdr(T["nosuch_msgs/msg/Thing"](x=k, label="a" * k),
                                               "nosuch_msgs/msg/Thing"))
            head = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=k, nanosec=0),
                                            frame_id="")
            w.write(c2, k, store.serialize_cdr(T["flexobs_msgs/msg/EstimatorStatus"](
                header=head, old_field=k), "flexobs_msgs/msg/EstimatorStatus"))
    assert store.hash_rihs01(c2.msgtype) != bt.typestore().hash_rihs01(c2.msgtype)
    src = tmp_path / "odd" / "odd.mcap"
    src.write_bytes(src.read_bytes()[:-200])          # no footer: unfinished
    summary = recover(src, tmp_path / "fixed")
    assert summary["messages"] == 100 and summary["dropped"] == 0, summary
    with Reader(tmp_path / "fixed") as r:
        assert {c.topic: c.digest for c in r.connections} == {
            c1.topic: store.hash_rihs01(c1.msgtype), c2.topic: store.hash_rihs01(c2.msgtype)}
        xs = [store.deserialize_cdr(raw, c.msgtype) for c, _t, raw in r.messages()]
    assert sorted(m.x for m in xs if hasattr(m, "x")) == list(range(50))
    assert sorted(m.old_field for m in xs if hasattr(m, "old_field")) == list(range(50))


def test_nothing_to_recover(tmp_path, plain_bag):
    src = _cut_copy(plain_bag, tmp_path / "head", 40)
    rc, _o, err = run("recover", src)
    one_line_error(rc, err, "nothing to recover")
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "x.mcap").write_bytes(b"not an mcap")
    rc, _o, err = run("recover", tmp_path / "x")
    one_line_error(rc, err, "not an mcap file")
    rc, _o, err = run("recover", tmp_path / "nope")
    one_line_error(rc, err, "no bag at")
    rc, _o, err = run("recover", src, "-o", tmp_path / "x")
    one_line_error(rc, err, "exists already")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["head", "x"]


def test_partial_directory_is_found(tmp_path, plain_bag):
    """A hidden .NAME.partial-* (what a killed AtomicBag writer leaves): play and reestimate
    NAME say where it is, recover NAME finds it and writes NAME.recovered beside it."""
    partial = tmp_path / ".run.partial-abc123"
    partial.mkdir()
    _cut_copy(plain_bag, partial / "run", len((plain_bag / "b.mcap").read_bytes()) - 5000)
    rc, _o, err = run("play", tmp_path / "run")
    one_line_error(rc, err, "no bag at", str(partial), "./flexobs recover")
    rc, _o, err = run("reestimate", tmp_path / "run", "-o", tmp_path / "o")
    one_line_error(rc, err, "unfinished one", "./flexobs recover")
    rc, out, err = run("recover", tmp_path / "run", "--json")
    assert rc == 0, err
    summary = json.loads(out)
    assert summary["output"] == str(tmp_path / "run.recovered")
    assert summary["messages"] == len(read_bag(tmp_path / "run.recovered")) > 0
    assert f"wrote {tmp_path / 'run.recovered'}" in err and "/flexobs/curvatures" in err


# --- the real recorder, killed ------------------------------------------------------------------

def _stream_counts(path: Path) -> dict[str, int]:
    """Messages per topic in an mcap file up to where it is cut: the `mcap` package's stream
    reader (an independent implementation of the spec), stopped by the first cut record."""
    from mcap.records import Channel, Chunk, Message
    from mcap.stream_reader import StreamReader

    counts: dict[str, int] = {}
    topics = {}
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, emit_chunks=False).records:
                if isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    counts[topics[rec.channel_id]] = counts.get(topics[rec.channel_id], 0) + 1
                elif isinstance(rec, Chunk):   # pragma: no cover - emit_chunks=False
                    pass
        except Exception:  # noqa: BLE001 - the cut end of the file
            pass
    return counts


def test_sigkill_recorder_bag_is_found_and_recovered(tmp_path):
    """./flexobs record killed with SIGKILL while 9 topics stream at 500 Hz: DIR is there,
    play/recover of the live recording say it is being recorded, after the kill play says to
    recover, and recover keeps every complete message (per topic: stamps contiguous, at least
    what an independent stream reader finds)."""
    domain = random.SystemRandom().randint(200, 230)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    out = tmp_path / "run"
    rec = subprocess.Popen([*TOOL, "record", "-o", str(out)], env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(x.rstrip() for x in rec.stderr),
                              daemon=True)
    reader.start()
    pub = subprocess.Popen([sys.executable, str(PUBLISHER), "/flexobs", "2500", "500", "--outputs"],
                           env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t_end = time.monotonic() + 60
        while sum(x.startswith("flexobs record: recording ") for x in lines) < 9:
            assert time.monotonic() < t_end and rec.poll() is None, "\n".join(lines)
            time.sleep(0.05)
        assert f"./flexobs recover {out}" in lines[0]          # told where the bag is on start
        rc, _o, err = run("play", out, env=env)
        one_line_error(rc, err, "still being recorded", f"pid {rec.pid}")
        rc, _o, err = run("recover", out, env=env)
        one_line_error(rc, err, "still being recorded", f"pid {rec.pid}")
        time.sleep(1.0)
        rec.send_signal(signal.SIGKILL)
        t_kill = time.time_ns()
        rec.wait(10)
    finally:
        if rec.poll() is None:
            rec.kill()
        pub.wait(120)
    assert rec.returncode == -signal.SIGKILL
    assert pub.returncode == 0, pub.stderr.read()
    assert out.is_dir() and (out / "run.mcap").is_file() and not (out / "metadata.yaml").exists()
    rc, _o, err = run("play", out, env=env)
    one_line_error(rc, err, "unfinished bag", f"./flexobs recover {out}")
    independent = _stream_counts(out / "run.mcap")
    rc, sout, err = run("recover", out, "--json", env=env)
    assert rc == 0, err
    summary = json.loads(sout)
    got = read_bag(tmp_path / "run.recovered")
    per_topic = {t: v["recovered"] for t, v in summary["topics"].items()}
    assert len(per_topic) == 9 and all(n > 0 for n in per_topic.values()), per_topic
    assert summary["messages"] == len(got) and summary["dropped"] == 0
    for t, n in independent.items():
        assert per_topic[t] >= n, (t, per_topic[t], n)
    store = bt.typestore()
    stamps: dict[str, list[int]] = {}
    with Reader(tmp_path / "run.recovered") as r:
        for conn, _ts, raw in r.messages():
            m = store.deserialize_cdr(raw, conn.msgtype)            # strict: would raise
            stamps.setdefault(conn.topic, []).append(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)
    for t, st in stamps.items():   # the publisher's stamps: 1 s + k x 2 ms, none missing
        ks = [(s - 1_000_000_000) // 2_000_000 for s in st]
        assert ks == list(range(ks[0], ks[0] + len(ks))), t
    last_log = max(ts for _t, ts, _d in got)
    print(f"\nrecovered {len(got)} messages, {per_topic}; independent reader {independent}; "
          f"last message {(t_kill - last_log) / 1e9:.3f} s before the kill; "
          f"truncated {summary['truncated_bytes']} B")


def test_recorder_start_line_and_lock_in_metadata_free_dir(tmp_path):
    """A live in-place writer holds its lock (pid), a closed one leaves a clean bag dir."""
    bag = bc.AtomicBag(tmp_path / "b", in_place=True)
    bag.add_topic("/flexobs/joint_angles", TOPICS["/flexobs/joint_angles"])
    assert bc.writer_pid(tmp_path / "b") == os.getpid()
    t, ts, raw = messages(1)[0]
    bag.write(t, ts, raw)
    bag.close()
    assert bc.writer_pid(tmp_path / "b") is None
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == ["b.mcap", "metadata.yaml"]
    assert read_bag(tmp_path / "b") == [(t, ts, raw)]
    # abort of an in-place bag with messages keeps it (for recover), without its lock
    bag = bc.AtomicBag(tmp_path / "k", in_place=True)
    bag.add_topic(t, TOPICS[t])
    bag.write(t, ts, raw)
    bag.abort()
    assert sorted(p.name for p in (tmp_path / "k").iterdir()) == ["k.mcap"]
    assert recover(tmp_path / "k")["messages"] == 1
    # ... and one without messages is removed
    bag = bc.AtomicBag(tmp_path / "e", in_place=True)
    bag.abort()
    assert not (tmp_path / "e").exists()

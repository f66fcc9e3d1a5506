"""Round trips through bags (issue 7 acceptance):

1. record the demo (`./flexobs demo --record DIR`): every published sample is in the bag;
2. re-estimate the bag offline: the estimates equal the live estimator's, stamp for stamp;
3. play the sample bag (bags/) into a fresh estimator node at real speed: its outputs equal
   the offline re-estimation of the same samples;
4. re-estimation is deterministic, and the same whether the node's callbacks get rclpy
   messages or rosbags-decoded ones (the default: cheaper, same field values).

"Equal" is byte-identical CDR for /flexobs/state, /flexobs/joint_states and /flexobs/tip_pose
(checked and counted), or where the bytes differ every field equal and floats within 1e-6 of
the field's scale (see assert_same_outputs); EstimatorStatus field by field except its
wall-clock fields (step_time_ms, latency_ms).
A live estimator on a busy machine can miss samples (best-effort sensor topics, bounded
queues); it then filters a different sequence of samples than the offline run over the whole
bag, and from the first missed sample on the estimates differ. So the live outputs are
compared (a) with the whole-bag re-estimation up to the first sample the live node missed,
and (b) all of them with the re-estimation of exactly the samples the live node estimated
(the bag's measurements filtered to its output stamps): same samples -> same estimates.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flexobs_estimator import bag_common as bc
from flexobs_estimator import bag_types as bt
from flexobs_estimator.bag_reestimate import (
    INPUT_TOPICS,
    default_params_file,
    load_params,
    reestimate,
)

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "bags" / "semicircle_3s"
OUTPUTS = ("/flexobs/state", "/flexobs/joint_states", "/flexobs/tip_pose",
           "/flexobs/estimator_status")
WALL_CLOCK = {"step_time_ms", "latency_ms"}
# counted when a part *arrives*: at the instant a live status is published they may include
# parts of the next samples (another topic's part came first: seen live 403 vs offline 402
# parts_received); offline, every part is in before the next sample is filtered
ARRIVAL_COUNTERS = {"parts_received", "parts_accepted", "late_parts", "duplicate_parts",
                    "nonfinite_parts", "bad_size_parts", "bad_name_parts", "bad_kind_parts",
                    "undecodable_parts", "pending"}
DROP_COUNTERS = {"incomplete_samples", "rejected_stale"}
# what a live node counts differently when a part of a sample reached it more than fusion_window
# after the others (a loaded machine, DDS delivering one topic late): it fused the sample
# without that part (its output there says so: EstimatorStatus.partial), then re-filtered when
# the part came (refiltered_*): the estimates after it are the offline ones again, and so are the
# counts of samples (samples_complete, incomplete_dropped, partial_updates: re-fused events count
# once, as fused last); these are not (the EKF's updates and predictions count the re-fused ones
# again, the running NIS mean includes the partial update's, a prediction ahead was undone).
# Compared as they are when no output was partial (see _superseded).
REORDER_FIELDS = {"refiltered_parts", "refiltered_events", "ahead_predictions", "ahead_undone",
                  "late_parts", "rejected_stale", "nis_mean", "updates", "predictions"}


def _stamp(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def by_stamp(bag: Path, topics) -> dict[str, dict[int, tuple[bytes, object]]]:
    store = bt.typestore()
    out: dict = {t: {} for t in topics}
    with bc.BagReader(bag) as reader:
        for conn, _ts, raw in reader.messages([t for t in topics if t in reader.topics]):
            msg = store.deserialize_cdr(raw, conn.msgtype)
            out[conn.topic][_stamp(msg)] = (bytes(raw), msg)
    return out


def filtered_inputs(bag: Path, stamps: set[int], out: Path) -> Path:
    """The bag's measurement messages whose stamp is in ``stamps`` (same log times, QoS)."""
    store = bt.typestore()
    with bc.BagReader(bag) as reader:
        dst = bc.AtomicBag(out)
        for t in INPUT_TOPICS:
            dst.add_topic(t, reader.topics[t].msgtype, reader.offered_qos(t))
        for conn, ts, raw in reader.messages(INPUT_TOPICS):
            if _stamp(store.deserialize_cdr(raw, conn.msgtype)) in stamps:
                dst.write(conn.topic, ts, bytes(raw))
        return dst.close()


def _fields(msg) -> dict:
    return {n: getattr(msg, n) for n, _ in bt.typestore().fielddefs[msg.__msgtype__][1]}


RTOL = 1e-6   # float fields, relative to the field's largest magnitude (see _equal)


def _equal(a, b, rtol: float = 0.0) -> bool:
    """Equal values; floats within ``rtol`` x the field's largest magnitude (0 = exactly)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype.kind == "f" or b.dtype.kind == "f":
        if a.shape != b.shape:
            return False
        if rtol == 0.0 or not np.all(np.isfinite(a) == np.isfinite(b)):
            return bool(np.array_equal(a, b, equal_nan=True))
        fin = np.isfinite(a)
        scale = np.max(np.abs(a[fin]), initial=0.0)
        return bool(np.all(np.abs(a[fin] - b[fin]) <= rtol * scale)
                    and np.array_equal(a[~fin], b[~fin], equal_nan=True))
    if a.dtype.kind == "O" or b.dtype.kind == "O":   # nested messages (header)
        return a.shape == b.shape and all(_fields_equal(x, y, rtol) for x, y in zip(a.flat, b.flat, strict=True))
    return bool(np.array_equal(a, b))


def _fields_equal(x, y, rtol: float, ignore=frozenset()) -> bool:
    if not hasattr(x, "__msgtype__"):
        return _equal(x, y, rtol)
    fx, fy = _fields(x), _fields(y)
    return all(_fields_equal(fx[n], fy[n], rtol) for n in fx if n not in ignore)


def _superseded(bag: Path, complete) -> list[int]:
    """Stamps whose live output the node computed from part of a sample (EstimatorStatus.partial)
    although the bag holds the whole sample: a part came after fusion_window and was re-filtered
    in (seen in a replay at load 8: one of 1501, the next output equal to offline again).  Every
    status message counts (a stamp re-published by the re-filtering carries partial false: the
    bag keeps both)."""
    store, complete, out = bt.typestore(), set(complete), set()
    with bc.BagReader(bag) as reader:
        for conn, _ts, raw in reader.messages(["/flexobs/estimator_status"]):
            msg = store.deserialize_cdr(raw, conn.msgtype)
            if msg.partial and _stamp(msg) in complete:
                out.add(_stamp(msg))
    return sorted(out)


def assert_same_outputs(live: dict, offline: dict, stamps, ignore=frozenset()):
    """Live vs offline outputs at ``stamps``: the same CDR bytes for the estimates, or — where
    the bytes differ — every field equal, floats within RTOL of the field's scale; the status
    field by field (wall-clock fields excluded).

    Why a tolerance at all: the sample bag is replayed on other machines, whose CPU gets other
    machine code from numba and other BLAS kernels; a last-bit difference makes a loop-closure
    Newton solve stop at its 1e-12 tolerance one iteration apart, and the filter carries that
    on. Seen once here, from a stale numba cache (a kernel's cache misses edits of another
    module's kernels; `./flexobs clean` clears them): identical up to sample 366, then at most
    2e-11 (p), 1e-8 (p_dot), 5e-10 (covariance) relative. With kernels compiled from the same
    sources on this machine the bytes are identical (a fresh clone re-estimates the sample bag
    byte for byte; test_reestimate_deterministic within a process)."""
    n_bytes_equal = n_checked = 0
    base = _counter_base(live, offline, stamps[0]) if stamps else {}
    for topic in OUTPUTS:
        for s in stamps:
            assert s in offline[topic], f"{topic}: no offline output at stamp {s}"
            (lraw, lmsg), (oraw, omsg) = live[topic][s], offline[topic][s]
            n_checked += 1
            if topic != "/flexobs/estimator_status" and lraw == oraw:
                n_bytes_equal += 1
                continue
            skip = (WALL_CLOCK | ARRIVAL_COUNTERS | set(ignore)) \
                if topic == "/flexobs/estimator_status" else set()
            lf, of = _fields(lmsg), _fields(omsg)
            for name in lf:
                if name in skip:
                    continue
                if name in base:   # a cumulative counter: what live counted before the first
                    of[name] += base[name]   # compared stamp (see _counter_base) added
                assert _fields_equal(lf[name], of[name], RTOL), \
                    f"{topic}.{name} differs at stamp {s}: live {lf[name]} offline {of[name]}"
    return {"checked": n_checked, "bytes_equal": n_bytes_equal}


STARTUP_EVENTS = 50   # parts of samples a live node may fuse before its first estimate


def _counter_base(live: dict, offline: dict, first: int) -> dict:
    """Per cumulative EstimatorStatus counter (the uint64 fields), live minus offline at the
    first compared stamp; the comparison then checks every later count as an increment.

    Why: what a live node fuses before its first estimate depends on DDS discovery, not on the
    estimator. Its readers of the three measurement topics match the plant's writers at
    different instants (seen in CI: the first status said events_fused 2, offline 1: a part of
    the sample before, whose other topics' readers had not matched yet, fused alone). The
    offline run of the node's samples sees only the complete samples it estimated; the offline run
    of the whole bag, the parts the recorder got before its first complete sample. Such leading
    parts touch no estimate (the filter initialises at the first complete sample: the estimates
    are still compared as they are), so each counter may differ by at most STARTUP_EVENTS there,
    and from there on counts exactly as offline."""
    topic = "/flexobs/estimator_status"
    if first not in live[topic] or first not in offline[topic]:
        return {}
    lmsg, omsg = live[topic][first][1], offline[topic][first][1]
    types = dict(bt.typestore().fielddefs[lmsg.__msgtype__][1])
    base = {}
    for name, (kind, typ) in types.items():
        if kind == 1 and typ[0] == "uint64" and name not in WALL_CLOCK | ARRIVAL_COUNTERS:
            d = int(getattr(lmsg, name)) - int(getattr(omsg, name))
            assert abs(d) <= STARTUP_EVENTS, \
                f"{topic}.{name} at the first compared stamp {first}: live {getattr(lmsg, name)}, " \
                f"offline {getattr(omsg, name)}"
            base[name] = d
    return base


def recorder_lost(bag: Path, topics=None) -> int:
    """Messages the bag's recorder counted lost (publisher sequence gaps) on ``topics``."""
    meta = __import__("yaml").safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    rec = meta.get("custom_data", {}).get("flexobs.recorder")
    if not rec:
        return 0
    return sum(v["lost"] for t, v in json.loads(rec)["topics"].items() if topics is None or t in topics)


def check_against_live(bag: Path, tmp: Path, lost: int | None = None) -> dict:
    """(a) + (b) of the module docstring for a bag holding measurements and live outputs.

    Should the recorder itself have missed samples the live node estimated (a starved
    recorder on a saturated machine; test_demo_recording_is_complete fails then), the
    comparisons stop at the first such sample: from there the bag no longer holds the live
    node's input sequence."""
    live = by_stamp(bag, OUTPUTS)
    meas = by_stamp(bag, INPUT_TOPICS)
    complete = sorted(set.intersection(*(set(v) for v in meas.values())))
    # estimates whose four outputs are all in the bag (the last may be cut by the stop)
    live_stamps = sorted(set.intersection(*(set(live[t]) for t in OUTPUTS)))
    assert live_stamps, "the live estimator published nothing"
    # one output per estimate on each topic: between the first and last estimate all four are in
    # the bag, exactly; outside, a topic may hold a few more: the recorder's reader of another
    # topic matched late (DDS discovery; 7 samples on a loaded CI machine), or the stop cut the
    # last estimate's other outputs
    lo, hi = live_stamps[0], live_stamps[-1]
    # (an output the recorder lost on one topic leaves the others' one extra: counted by it)
    lost = recorder_lost(bag, OUTPUTS) if lost is None else lost
    for topic in OUTPUTS:
        inside = [s for s in live[topic] if lo <= s <= hi]
        assert 0 <= len(inside) - len(live_stamps) <= lost, f"{topic}: not one output per estimate"
        after = sum(s > hi for s in live[topic])
        assert after <= 1, f"{topic}: {after} outputs after the last complete estimate"
    # the live node's estimates: any of its outputs in the bag (its inputs for (b))
    estimated = sorted(set().union(*(set(live[t]) for t in OUTPUTS)))
    # the recorder may have matched the node's outputs after its first estimates (155 of 1501
    # once on a loaded machine): the first recorded status says how many it had made by then,
    # k0 - 1; the node's own readers match the player's writers at some sample and it takes every
    # one from there (the player waits for them; best effort, nothing lost here), so those were
    # the last k0 - 1 complete samples before it
    status = live["/flexobs/estimator_status"]
    if status:
        first = min(status)
        k0 = int(status[first][1].samples_estimated)
        before = [c for c in complete if c < first]
        if 1 < k0 <= len(before) + 1:
            estimated = sorted(set(estimated) | set(before[len(before) - (k0 - 1):]))
    # outputs of partial groups the node re-filtered afterwards: not comparable (bounded, flagged)
    # (a quiet machine: 0-10 of 1501 in a replay of the sample bag; once, in a full suite run,
    # 1461 before a stream delivered late was waited for: docs/fusion.md; the comparison below
    # covers what is left, >= 10 % of the samples)
    superseded = set(_superseded(bag, complete))
    reorder = REORDER_FIELDS if superseded else set()
    unusable = sorted(set(estimated) - set(complete))
    horizon = unusable[0] if unusable else None
    inputs = [s for s in estimated if horizon is None or s < horizon]
    usable = [s for s in live_stamps if (horizon is None or s < horizon) and s not in superseded]
    assert len(usable) >= 0.1 * len(complete), \
        f"{len(usable)} live estimates to compare of {len(complete)} ({len(superseded)} superseded)"
    # (a) whole bag: equal up to the first sample the live node missed
    whole = tmp / "whole"
    summary = reestimate(bag, whole)
    offline = by_stamp(whole, OUTPUTS)
    assert sorted(offline["/flexobs/state"]) == complete
    missed = [s for s in complete if s not in estimated]
    prefix = [s for s in usable if not missed or s < missed[0]]
    eq_a = assert_same_outputs(live, offline, prefix, ignore=reorder)
    # (b) exactly the live node's samples: equal everywhere
    same = filtered_inputs(bag, set(inputs), tmp / "same_in")
    reestimate(same, tmp / "same_out")
    offline_same = by_stamp(tmp / "same_out", OUTPUTS)
    assert sorted(offline_same["/flexobs/state"]) == inputs
    eq_b = assert_same_outputs(live, offline_same, usable, ignore=DROP_COUNTERS | reorder)
    return {"equal_a": eq_a, "equal_b": eq_b, "samples": len(complete), "live": len(live_stamps), "prefix_equal": len(prefix),
            "all_equal_same_samples": len(usable), "live_not_in_bag": len(unusable),
            "superseded": len(superseded),
            "speed_x_realtime": summary["speed_x_realtime"]}


def _domain() -> int:
    """A random ROS domain in 200..229 (+1 used too): other suites here use 0..199."""
    return random.SystemRandom().randint(200, 229)


@pytest.fixture(scope="module")
def demo_bag(tmp_path_factory):
    """The default 3 s semicircle demo (plant duration 3.0 s simulated: 1501 samples), recorded
    by `./flexobs record` started before `./flexobs demo` (as bags/make_sample.sh does), so
    that it subscribes every topic as it appears, before the plant's clock starts."""
    d = tmp_path_factory.mktemp("demo")
    bag = d / "bag"
    domain = _domain()
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    plant_yaml = d / "plant.yaml"
    src = ROOT / "src" / "flexobs_plant" / "config" / "plant.yaml"
    plant_yaml.write_text("\n".join(
        "    duration: 3.0" if line.strip().startswith("duration:") else line
        for line in src.read_text().splitlines()) + "\n")
    # its own session: the recorder then raises its scheduler group's priority as the bringup
    # does for the nodes (else a saturated machine starves it: see bag_record._raise_priority)
    rec = subprocess.Popen([sys.executable, "-m", "flexobs_estimator.bagtools", "record", "-o",
                            str(bag), "--json"], env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        time.sleep(2.0)
        res = subprocess.run([sys.executable, "-m", "flexobs_bringup.demo", "--duration", "15",
                              "--plant-params", str(plant_yaml), "--json",
                              "--log-dir", str(d / "logs"), "--domain-id", str(domain),
                              # the plant waits for the recorder too (as make_sample.sh): else the
                              # recorder may match a measurement topic after the plant's first samples
                              # (CI: 6 curvature messages neither recorded nor counted lost)
                              "--extra-subscribers", "1"],
                             capture_output=True, text=True, timeout=600, env=env)
    finally:
        rec.send_signal(signal.SIGINT)
        rec_out, rec_err = rec.communicate(timeout=60)
    summary = json.loads(res.stdout) if res.stdout.strip().startswith("{") else {}
    assert rec.returncode == 0 and bag.is_dir(), f"recorder exit {rec.returncode}:\n{rec_err}"
    return bag, summary, res


def test_demo_recording_is_complete(demo_bag):
    bag, summary, res = demo_bag
    meta = json.loads(
        __import__("yaml").safe_load((bag / "metadata.yaml").read_text())
        ["rosbag2_bagfile_information"]["custom_data"]["flexobs.recorder"])
    # Nothing is lost silently: every sample the plant published is in the bag or counted lost
    # (from the publishers' sequence numbers). On this 2-core machine a recorder stalled for
    # ~0.1 s by the four other processes can miss a run of plant samples (seen: 68 of 1501 in
    # one CI run), so losses are bounded here, not forbidden; bench_bags measures 0 lost.
    with bc.BagReader(bag) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    for t in (*INPUT_TOPICS, "/flexobs/truth", "/flexobs/truth/tip_pose"):
        lost = meta["topics"][t]["lost"]
        assert counts[t] + lost == 1501, (t, counts[t], lost)   # every sample the plant published
        assert lost <= 150, f"recorder saw long gaps: {meta['topics']}"
    # every estimate the live node published from the recorder's match on: DDS discovery can
    # match an output topic a few hundred ms after the plant's start (seen on a fresh clone:
    # 147-159 of 1501 not in the bag, a different number per topic), so per topic a run of
    # sample stamps (one estimate per 2 ms sample) to the end whose gaps the recorder counted
    # lost (a stalled recorder, as for the plant's topics above), and the node's own count = the
    # estimates before the first recorded status (its samples_estimated - 1) + those after
    live = by_stamp(bag, OUTPUTS)
    for t in OUTPUTS:
        st = np.array(sorted(live[t]), dtype=np.int64)
        missing = int(np.sum(np.diff(st) // 2_000_000 - 1))
        assert st.size > 1000 and missing == meta["topics"][t]["lost"] <= 150, (t, st.size, missing, meta["topics"][t])
    status = live["/flexobs/estimator_status"]
    first = min(status)
    n_est = status[first][1].samples_estimated - 1 + len(status) + meta["topics"]["/flexobs/estimator_status"]["lost"]
    log = (bag.parent / "logs" / "estimator.log").read_text(errors="replace")
    m = re.search(r"estimated (\d+) samples", log)
    if m:   # the estimator's own count, at its shutdown
        assert n_est == int(m.group(1)), (counts, n_est, m.group(0))


def test_demo_record_option(tmp_path):
    """`./flexobs demo --record DIR` (the bringup starts the recorder): a complete, readable bag
    of the plant's topics. (The estimator's first outputs can be missed: the plant starts once
    the recorder matched the *measurement* topics, possibly before the estimator's writers
    matched the recorder's readers.)"""
    bag = tmp_path / "bag"
    res = subprocess.run([sys.executable, "-m", "flexobs_bringup.demo", "--duration", "2",
                          "--record", str(bag), "--json", "--log-dir", str(tmp_path / "logs"),
                          "--domain-id", str(_domain())],
                         capture_output=True, text=True, timeout=600)
    assert bag.is_dir(), f"demo exit {res.returncode}, no bag:\n{res.stderr[-3000:]}"
    meta = __import__("yaml").safe_load((bag / "metadata.yaml").read_text())
    rec = json.loads(meta["rosbag2_bagfile_information"]["custom_data"]["flexobs.recorder"])
    lost = {t: v["lost"] for t, v in rec["topics"].items() if v["lost"]}
    # reliable topics lose nothing; the best-effort sensor topics (as the plant offers them)
    # may drop a rare sample in DDS, which the recorder counts from the sequence numbers
    assert not {t for t in lost if t not in INPUT_TOPICS}, lost
    with bc.BagReader(bag) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        n = counts["/flexobs/truth"]
        assert n > 500 and set(counts) >= {*INPUT_TOPICS, *OUTPUTS}
        for t in INPUT_TOPICS:
            assert lost.get(t, 0) <= max(2, n // 100), lost
            # the last sample may be cut by the stop, and a best-effort topic's first samples
            # can go before its reader matched the plant's writer (the plant waits for the
            # match on its side only): seen once in a fresh-clone CI run, 9 of 1018 missing on
            # /flexobs/curvatures, uncounted; 2 % (40 ms of this 2 s run) bounds both
            assert abs(counts[t] + lost.get(t, 0) - n) <= max(1, n // 50), (counts, lost)
        store = bt.typestore()
        for conn, _ts, raw in reader.messages():
            store.deserialize_cdr(raw, conn.msgtype)


def test_reestimate_equals_live_demo(demo_bag, tmp_path):
    bag, _summary, _res = demo_bag
    result = check_against_live(bag, tmp_path)
    print("demo vs re-estimation:", result)


def test_reestimate_deterministic(tmp_path):
    src = SAMPLE if SAMPLE.is_dir() else pytest.skip("no sample bag")
    a = reestimate(src, tmp_path / "a")
    b = reestimate(src, tmp_path / "b", rclpy_decode=True)   # inputs as rclpy messages
    assert a["outputs"] == b["outputs"]

    def msgs(p):
        with bc.BagReader(p) as r:
            return [(c.topic, ts, bytes(raw)) for c, ts, raw in r.messages()]

    assert msgs(tmp_path / "a") == msgs(tmp_path / "b")


def test_sample_bag(tmp_path):
    """bags/: the default 3 s semicircle with measurements, truth and estimates; the live
    estimates in it equal the re-estimation."""
    if not SAMPLE.is_dir():
        pytest.skip("no sample bag")
    with bc.BagReader(SAMPLE) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert set(counts) == {*INPUT_TOPICS, "/flexobs/applied_torques", "/flexobs/truth",
                           "/flexobs/truth/tip_pose", *OUTPUTS}
    truth = sorted(by_stamp(SAMPLE, ["/flexobs/truth"])["/flexobs/truth"])
    assert len(truth) == 1501 and truth[-1] - truth[0] == 3_000_000_000   # 3 s at 500 Hz
    assert sum(p.stat().st_size for p in SAMPLE.iterdir()) < 6e6
    check_against_live(SAMPLE, tmp_path)


def test_play_into_estimator_node(tmp_path):
    """Play the sample bag's measurements into a fresh estimator node at real speed."""
    if not SAMPLE.is_dir():
        pytest.skip("no sample bag")
    env = dict(os.environ, ROS_DOMAIN_ID=str(_domain() + 1), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    py = sys.executable
    params = default_params_file()
    reestimate(SAMPLE, tmp_path / "warm")   # numba caches compiled: the node starts warm
    est = subprocess.Popen([py, "-m", "flexobs_estimator.estimator_node", "--ros-args",
                            "--params-file", str(params)], env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    rec = subprocess.Popen([py, "-m", "flexobs_estimator.bagtools", "record", "-o",
                            str(tmp_path / "live"), "--topics", *OUTPUTS], env=env,
                           stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(3.0)    # node up, recorder subscribed (the node's publishers exist at start)
        play = subprocess.run([py, "-m", "flexobs_estimator.bagtools", "play", str(SAMPLE),
                               "--topics", *INPUT_TOPICS, "--wait-for-subscribers", "60"],
                              env=env, capture_output=True, text=True, timeout=120)
        assert play.returncode == 0, play.stderr
        time.sleep(1.5)
    finally:
        for p in (est, rec):
            p.send_signal(signal.SIGINT)
        est_out = est.communicate(timeout=30)[0]
        _rec_out, rec_err = rec.communicate(timeout=30)
    assert rec.returncode == 0, rec_err
    # a bag of the measurements played + the node's outputs
    merged = tmp_path / "merged"
    dst = bc.AtomicBag(merged)
    with bc.BagReader(SAMPLE) as a, bc.BagReader(tmp_path / "live") as b:
        for t in INPUT_TOPICS:
            dst.add_topic(t, a.topics[t].msgtype, a.offered_qos(t))
        for t in OUTPUTS:
            dst.add_topic(t, b.topics[t].msgtype, b.offered_qos(t))
        items = [(ts, c.topic, bytes(r)) for c, ts, r in a.messages(INPUT_TOPICS)]
        items += [(ts, c.topic, bytes(r)) for c, ts, r in b.messages()]
    for ts, topic, raw in sorted(items):
        dst.write(topic, ts, raw)
    dst.close()
    result = check_against_live(merged, tmp_path, lost=recorder_lost(tmp_path / "live", OUTPUTS))
    assert result["live"] >= 0.1 * result["samples"], (result, est_out[-2000:])  # a busy machine
    print("play vs re-estimation:", result)


def test_reestimate_with_applied_torques(tmp_path):
    """torque_input: applied re-estimates from /flexobs/applied_torques (the sample bag has
    them): every sample estimated, q closer to the truth than with the noisy measured torques;
    a bag without that topic is refused by name."""
    if not SAMPLE.is_dir():
        pytest.skip("no sample bag")
    params = load_params(None)
    res = reestimate(SAMPLE, tmp_path / "applied", {**params, "torque_input": "applied"})
    assert res["samples_estimated"] == 1501

    def q_err(bag):
        truth = {s: m for s, (_b, m) in by_stamp(SAMPLE, ["/flexobs/truth"])["/flexobs/truth"].items()}
        est = by_stamp(bag, ["/flexobs/state"])["/flexobs/state"]
        e = [np.asarray(m.q) - np.asarray(truth[s].q) for s, (_b, m) in est.items() if s in truth]
        return np.sqrt(np.mean(np.square(e[250:]), axis=0))   # after 0.5 s of convergence

    e_app, e_meas = q_err(tmp_path / "applied"), q_err(SAMPLE)
    assert np.all(e_app < e_meas), (e_app, e_meas)
    no_applied = filtered_inputs(SAMPLE, set(), tmp_path / "measured_only")
    with pytest.raises(bc.BagError, match="/flexobs/applied_torques"):
        reestimate(no_applied, tmp_path / "x", {**params, "torque_input": "applied"})

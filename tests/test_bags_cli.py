"""`./flexobs record|play|reestimate` on bad input: one clear line, non-zero exit, no traceback,
and no output left behind that could pass for a finished bag.

The tools run as subprocesses (python -m flexobs_estimator.bagtools), as a user runs them.
Bags are small synthetic ones written with the project's own writer (bag_common.AtomicBag).
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flexobs_estimator import bag_common as bc
from flexobs_estimator import bag_types as bt

MEAS = {
    "/flexobs/joint_angles": "sensor_msgs/msg/JointState",
    "/flexobs/curvatures": "flexobs_msgs/msg/CurvatureArray",
    "/flexobs/measured_torques": "sensor_msgs/msg/JointState",
}


def run(*args, timeout=120, env=None):
    env = dict(os.environ if env is None else env)
    env.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(200, 230)))
    res = subprocess.run([sys.executable, "-m", "flexobs_estimator.bagtools", *map(str, args)],
                         capture_output=True, text=True, timeout=timeout, env=env)
    return res.returncode, res.stdout, res.stderr


def assert_one_line_error(rc, err, *words, code=1):
    assert rc == code, f"exit {rc}, stderr:\n{err}"
    lines = [x for x in err.splitlines() if x.strip() and "[INFO]" not in x]
    assert len(lines) == 1, f"expected one line, got:\n{err}"
    assert "Traceback" not in err
    assert lines[0].startswith("flexobs "), lines[0]
    for w in words:
        assert w.lower() in lines[0].lower(), f"{w!r} not in {lines[0]!r}"


def _msg(store, typename, k, **fields):
    T = store.types
    stamp = T["builtin_interfaces/msg/Time"](sec=10 + k // 500, nanosec=(k % 500) * 2_000_000)
    header = T["std_msgs/msg/Header"](stamp=stamp, frame_id="")
    if typename == "sensor_msgs/msg/JointState":
        e = np.array([], float)
        return T[typename](header=header, name=fields["name"], position=fields.get("position", e),
                           velocity=e, effort=fields.get("effort", e))
    return T[typename](header=header, names=fields["names"], curvature=fields["curvature"])


def make_bag(path: Path, n=60, topics=MEAS, storage="mcap", corrupt_at=None, extra=None):
    """A measurement bag at rest (angles 0, curvatures 0, torques 0), 500 Hz."""
    store = bt.typestore()
    bag = bc.AtomicBag(path, storage)
    for t, ty in topics.items():
        bag.add_topic(t, ty)
    for t, ty in (extra or {}).items():
        bag.add_topic(t, ty)
    for k in range(n):
        ts = 10_000_000_000 + k * 2_000_000
        msgs = {
            "/flexobs/joint_angles": _msg(store, MEAS["/flexobs/joint_angles"], k,
                                          name=["q1", "q2", "q3"], position=np.zeros(3)),
            "/flexobs/curvatures": _msg(store, MEAS["/flexobs/curvatures"], k,
                                        names=["gamma1", "gamma2", "gamma4"], curvature=np.zeros(3)),
            "/flexobs/measured_torques": _msg(store, MEAS["/flexobs/measured_torques"], k,
                                              name=["T1", "T2", "T3"], effort=np.zeros(3)),
        }
        for t in topics:
            raw = bytes(store.serialize_cdr(msgs[t], MEAS[t]))
            if corrupt_at is not None and k == corrupt_at and t == "/flexobs/curvatures":
                raw = raw[:12] + b"\xff\xff\xff\x7f" + raw[16:]   # absurd frame_id length
            bag.write(t, ts, raw)
    return bag.close()


@pytest.fixture(scope="module")
def good_bag(tmp_path_factory):
    return make_bag(tmp_path_factory.mktemp("good") / "meas")


def leftovers(d: Path, name: str):
    return [p.name for p in d.iterdir() if p.name == name or p.name.startswith(f".{name}.partial")]


@pytest.mark.parametrize("cmd", ["record", "play", "reestimate", "recover"])
def test_help(cmd):
    rc, out, err = run(cmd, "--help")
    assert rc == 0 and "usage:" in out and err == ""
    rc, out, _ = run("--help")
    assert rc == 0 and "record" in out and "reestimate" in out


def test_missing_dir(tmp_path):
    for cmd in (["play", tmp_path / "nope"], ["reestimate", tmp_path / "nope", "-o", tmp_path / "o"]):
        rc, _out, err = run(*cmd)
        assert_one_line_error(rc, err, "no bag", "nope")
    assert list(tmp_path.iterdir()) == []


def test_not_a_bag(tmp_path):
    (tmp_path / "empty").mkdir()
    rc, _out, err = run("play", tmp_path / "empty")
    assert_one_line_error(rc, err, "not a rosbag2 bag")
    (tmp_path / "file").write_text("x")
    rc, _out, err = run("play", tmp_path / "file")
    assert_one_line_error(rc, err, "not a bag directory")


def test_truncated_bag(tmp_path, good_bag):
    bag = tmp_path / "meas"
    shutil.copytree(good_bag, bag)
    data = bag / "meas.mcap"
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    rc, _out, err = run("reestimate", bag, "-o", tmp_path / "out")
    assert_one_line_error(rc, err, "bag")
    assert leftovers(tmp_path, "out") == []
    rc, _out, err = run("play", bag)
    assert_one_line_error(rc, err, "bag")


def test_corrupt_metadata_and_storage(tmp_path, good_bag):
    bag = tmp_path / "meas"
    shutil.copytree(good_bag, bag)
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
    rc, _out, err = run("play", bag)
    assert_one_line_error(rc, err, "cannot open bag")
    shutil.rmtree(bag)
    shutil.copytree(good_bag, bag)
    data = bag / "meas.mcap"
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 3: len(raw) // 3 + 64] = b"\xa5" * 64     # garbage inside the chunk
    data.write_bytes(bytes(raw))
    rc, _out, err = run("reestimate", bag, "-o", tmp_path / "out")
    assert_one_line_error(rc, err, "bag")
    assert leftovers(tmp_path, "out") == []


def test_sqlite_truncated(tmp_path):
    bag = make_bag(tmp_path / "sq", storage="sqlite3", n=20)
    db = next(bag.glob("*.db3"))
    db.write_bytes(db.read_bytes()[:1000])
    rc, _out, err = run("play", bag)
    assert_one_line_error(rc, err, "bag")


def _one_line(err: str, prefix: str) -> str:
    lines = [x for x in err.splitlines() if x.startswith(prefix)]
    assert len(lines) == 1, f"expected one {prefix!r} line, got:\n{err}"
    assert "Traceback" not in err
    return lines[0]


def test_corrupt_message_midway_is_loud(tmp_path):
    """An undecodable part is skipped (as the live node does) and counted on one stderr line,
    with the sample it left incomplete; --strict makes it an error and writes no OUT."""
    bag = make_bag(tmp_path / "meas", n=60, corrupt_at=40)
    rc, out, err = run("reestimate", bag, "-o", tmp_path / "out", "--json")
    assert rc == 0, err
    line = _one_line(err, "flexobs reestimate: warning: damaged input:")
    assert "undecodable_parts 1" in line and "incomplete_dropped 1" in line, line
    summary = json.loads(out)
    # since #17 the damaged sample is fused with the parts it has (angles, torques): 60
    assert summary["samples_estimated"] == 60
    assert summary["damage"]["undecodable_parts"] == 1
    assert summary["damage"]["incomplete_dropped"] == 1
    assert sum(summary["damage"].values()) == 2       # nothing else counted as damage
    assert (tmp_path / "out" / "metadata.yaml").exists()
    rc, _out, err = run("reestimate", bag, "-o", tmp_path / "strict", "--strict")
    assert_one_line_error(rc, err, "--strict", "undecodable_parts 1", "not written")
    assert leftovers(tmp_path, "strict") == []
    # play: the broken message is never published, counted, an error with --strict
    rc, out, err = run("play", bag, "--rate", "10", "--json")
    assert rc == 0, err
    line = _one_line(err, "flexobs play: warning: damaged input:")
    assert "undecodable 1" in line and "/flexobs/curvatures 1" in line, line
    res = json.loads(out)
    assert res["published"]["/flexobs/curvatures"] == 59 and res["published"]["/flexobs/joint_angles"] == 60
    rc, _out, err = run("play", bag, "--rate", "10", "--strict")
    assert rc == 1 and "flexobs play: error: damaged input (--strict): undecodable 1" in err, err


def test_clean_bag_is_quiet_under_strict(tmp_path, good_bag):
    rc, out, err = run("reestimate", good_bag, "-o", tmp_path / "out", "--strict", "--json")
    assert rc == 0, err
    assert "damaged" not in err
    assert not any(json.loads(out)["damage"].values())
    rc, _out, err = run("play", good_bag, "--rate", "10", "--strict")
    assert rc == 0 and "damaged" not in err, err


def test_flipped_name_bytes_are_loud(tmp_path, good_bag):
    """Bytes flipped inside names (valid CDR, wrong content): the estimator skips those parts
    (bad_name_parts) and the samples they belonged to (incomplete_dropped): a warning line, an
    error with --strict. Two parts hit: sample 10's angles, sample 30's torques."""
    bag = tmp_path / "flipped"
    shutil.copytree(good_bag, bag)
    data = bag / "meas.mcap"
    raw = bytearray(data.read_bytes())   # uncompressed chunks: names are plain bytes
    hits = [m.start() for m in re.finditer(rb"q1\x00", raw)]
    assert len(hits) == 60
    raw[hits[10]] ^= 0x20                # q1 -> Q1 in sample 10's joint angles
    hits = [m.start() for m in re.finditer(rb"T3\x00", raw)]
    raw[hits[30] + 1] ^= 0x01            # T3 -> T2 in sample 30's torques: a duplicate name
    data.write_bytes(bytes(raw))
    rc, out, err = run("reestimate", bag, "-o", tmp_path / "out", "--json")
    assert rc == 0, err
    damage = json.loads(out)["damage"]
    assert damage["bad_name_parts"] == 2 and damage["incomplete_dropped"] == 2, damage
    line = _one_line(err, "flexobs reestimate: warning: damaged input:")
    assert "bad_name_parts 2" in line and "incomplete_dropped 2" in line, line
    rc, _out, err = run("reestimate", bag, "-o", tmp_path / "strict", "--strict")
    assert_one_line_error(rc, err, "bad_name_parts 2", "incomplete_dropped 2")
    assert leftovers(tmp_path, "strict") == []


def test_missing_topics(tmp_path):
    bag = make_bag(tmp_path / "two", topics={k: v for k, v in MEAS.items()
                                             if k != "/flexobs/measured_torques"})
    rc, _out, err = run("reestimate", bag, "-o", tmp_path / "out")
    assert_one_line_error(rc, err, "lacks", "/flexobs/measured_torques")
    assert leftovers(tmp_path, "out") == []
    rc, _out, err = run("play", bag, "--topics", "/flexobs/nothing")
    assert_one_line_error(rc, err, "lacks", "/flexobs/nothing")


def test_unknown_type(tmp_path):
    """A bag whose topic has a type that neither the typestore nor python knows."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(get_types_from_msg("float64 x\nstring label", "nosuch_msgs/msg/Thing"))
    with Writer(tmp_path / "odd", version=9) as w:
        conn = w.add_connection("/flexobs/thing", "nosuch_msgs/msg/Thing", typestore=store)
        cls = store.types["nosuch_msgs/msg/Thing"]
        w.write(conn, 1, store.serialize_cdr(cls(x=1.0, label="a"), "nosuch_msgs/msg/Thing"))
    rc, _out, err = run("play", tmp_path / "odd")
    assert_one_line_error(rc, err, "unknown message type", "nosuch_msgs/msg/Thing")
    # a measurement topic with the wrong type
    odd = {**MEAS, "/flexobs/curvatures": "sensor_msgs/msg/JointState"}
    store2 = bt.typestore()
    bag = bc.AtomicBag(tmp_path / "wrong")
    for t, ty in odd.items():
        bag.add_topic(t, ty)
    js = _msg(store2, "sensor_msgs/msg/JointState", 0, name=["q1"], position=np.zeros(1))
    bag.write("/flexobs/curvatures", 1, bytes(store2.serialize_cdr(js, "sensor_msgs/msg/JointState")))
    bag.close()
    rc, _out, err = run("reestimate", tmp_path / "wrong", "-o", tmp_path / "out")
    assert_one_line_error(rc, err, "/flexobs/curvatures", "expected flexobs_msgs/msg/CurvatureArray")
    assert leftovers(tmp_path, "out") == []


def test_output_problems(tmp_path, good_bag):
    (tmp_path / "exists").mkdir()
    rc, _out, err = run("reestimate", good_bag, "-o", tmp_path / "exists")
    assert_one_line_error(rc, err, "exists already")
    rc, _out, err = run("reestimate", good_bag, "-o", tmp_path / "no" / "such" / "out")
    assert_one_line_error(rc, err, "does not exist")
    rc, _out, err = run("record", "-o", tmp_path / "exists", "--duration", "1")
    assert_one_line_error(rc, err, "exists already")


def test_bad_params(tmp_path, good_bag):
    p = tmp_path / "p.yaml"
    p.write_text("flexobs_estimator:\n  ros__parameters:\n    no_such_param: 1\n")
    rc, _out, err = run("reestimate", good_bag, "-o", tmp_path / "out", "--params", p)
    assert_one_line_error(rc, err, "no_such_param")
    p.write_text("q_model: -1.0\n")
    rc, _out, err = run("reestimate", good_bag, "-o", tmp_path / "out", "--params", p)
    assert_one_line_error(rc, err, "q_model")
    p.write_text("q_model: [1, 2\n")
    rc, _out, err = run("reestimate", good_bag, "-o", tmp_path / "out", "--params", p)
    assert_one_line_error(rc, err, "not valid YAML")
    rc, _out, err = run("reestimate", good_bag, "-o", tmp_path / "out", "--params", tmp_path / "x")
    assert_one_line_error(rc, err, "no parameter file")
    assert leftovers(tmp_path, "out") == []


def test_bad_options():
    rc, _out, err = run("play", "x", "--rate", "0")
    assert_one_line_error(rc, err, "--rate", code=2)
    rc, _out, err = run("record")
    assert_one_line_error(rc, err, "-o", code=2)
    rc, _out, err = run("frobnicate")
    assert_one_line_error(rc, err, "frobnicate", code=2)


def test_reestimate_small_bag(tmp_path, good_bag):
    """The synthetic bag re-estimates: one output per sample on the estimator's topics."""
    t0 = time.monotonic()
    rc, out, err = run("reestimate", good_bag, "-o", tmp_path / "out", "--json")
    assert rc == 0, err
    summary = json.loads(out)
    assert summary["samples_estimated"] == 60
    assert not any(summary["damage"].values())
    assert summary["outputs"] == {"/flexobs/state": 60, "/flexobs/joint_states": 60,
                                  "/flexobs/tip_pose": 60, "/flexobs/estimator_status": 60}
    assert time.monotonic() - t0 < 100   # a hang guard (~1 s on this machine), not a speed figure

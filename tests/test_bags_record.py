"""Record and play over DDS: nothing lost, metadata right, timing and QoS kept.

A helper process (tests/bag_publisher.py) publishes plant-like streams on the nine /flexobs
topics at 500 Hz with the plant's QoS (sensor topics best-effort) and reports how many it
sent; `./flexobs record` (python -m flexobs_estimator.bagtools record) must have recorded
exactly as many, and `play` must publish them back with the recorded timing. Each test runs
in its own ROS domain so that other runs on the machine do not leak in.
"""

from __future__ import annotations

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
from rosbags.interfaces import QosReliability
from rosbags.rosbag2 import Reader

from flexobs_estimator.bag_common import typestore

HERE = Path(__file__).resolve().parent
PUBLISHER = HERE / "bag_publisher.py"
SENSOR = {"/flexobs/joint_angles", "/flexobs/curvatures", "/flexobs/measured_torques"}
N = 1000          # ticks at 500 Hz: 2 s, 9 topics
RATE = 500.0


def free_domain() -> int:
    """A random ROS domain in 200..230: other test suites on this machine use 0..199."""
    return random.SystemRandom().randint(200, 230)


def _env(domain: int) -> dict:
    return dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")


@pytest.fixture
def domain():
    return free_domain()


class _Tool:
    """A bagtools subprocess whose stderr is collected line by line in a thread."""

    def __init__(self, *args, env):
        self.proc = subprocess.Popen([sys.executable, "-m", "flexobs_estimator.bagtools", *args],
                                     env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True)
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self):
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def wait_recording(self, n_topics: int, timeout: float = 30.0) -> None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end and self.proc.poll() is None:
            if sum(x.startswith("flexobs record: recording ") for x in self.lines) >= n_topics:
                return
            time.sleep(0.02)

    def finish(self, timeout: float = 60.0, sigint: bool = False):
        if sigint:
            self.proc.send_signal(signal.SIGINT)
        out = self.proc.stdout.read()
        self.proc.wait(timeout)
        self._thread.join(5)
        return self.proc.returncode, out, "\n".join(self.lines)


def _publish(env, n=N, outputs=True, wait_for=None, timeout=120):
    args = [sys.executable, str(PUBLISHER), "/flexobs", str(n), str(RATE)]
    if outputs:
        args.append("--outputs")
    if wait_for:
        args += ["--wait-for", *wait_for]
    res = subprocess.run(args, env=env, capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One recording of the nine topics, shared by the checks below and the play tests."""
    domain = free_domain()
    env = _env(domain)
    out = tmp_path_factory.mktemp("rec") / "bag"
    rec = _Tool("record", "-o", str(out), "--json", env=env)
    published = _publish(env)["published"]   # waits for the recorder's subscriptions
    rc, rec_out, rec_err = rec.finish(sigint=True)   # the way a user stops it
    return {"bag": out, "published": published, "rc": rc, "stderr": rec_err,
            "summary": json.loads(rec_out) if rec_out.strip() else None, "domain": domain}


def test_record_loses_nothing(recorded):
    assert recorded["rc"] == 0, recorded["stderr"]
    assert "Traceback" not in recorded["stderr"]
    bag = recorded["bag"]
    assert not [p for p in bag.parent.iterdir() if p.name.startswith(".")], "temp dir left"
    published = recorded["published"]
    assert len(published) == 9 and all(v == N for v in published.values())
    with Reader(bag) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts == published, f"published {published}\nrecorded {counts}"
        assert reader.message_count == 9 * N
        store = typestore()
        stamps = {}
        last_ts = 0
        for conn, ts, raw in reader.messages():
            assert ts >= last_ts, "log times out of order"
            last_ts = ts
            msg = store.deserialize_cdr(raw, conn.msgtype)     # strict: would raise
            stamps.setdefault(conn.topic, []).append(
                msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
        for topic, st in stamps.items():
            assert st == sorted(st) and len(set(st)) == N, topic
    summary = recorded["summary"]
    assert summary["lost"] == 0 and summary["messages"] == 9 * N


def test_record_metadata(recorded):
    meta = _metadata(recorded["bag"])
    assert meta["storage_identifier"] == "mcap" and meta["version"] == 9
    assert meta["message_count"] == 9 * N
    assert {t["topic_metadata"]["name"]: t["message_count"]
            for t in meta["topics_with_message_count"]} == recorded["published"]
    with Reader(recorded["bag"]) as reader:
        for conn in reader.connections:
            (qos,) = conn.ext.offered_qos_profiles
            want = QosReliability.BEST_EFFORT if conn.topic in SENSOR else QosReliability.RELIABLE
            assert qos.reliability == want, conn.topic
            assert conn.digest == typestore().hash_rihs01(conn.msgtype)
        types = {c.topic: c.msgtype for c in reader.connections}
    assert types["/flexobs/curvatures"] == "flexobs_msgs/msg/CurvatureArray"
    assert types["/flexobs/truth/tip_pose"] == "geometry_msgs/msg/PoseStamped"
    assert types["/flexobs/tip_pose"] == "geometry_msgs/msg/PoseWithCovarianceStamped"
    custom = json.loads(meta["custom_data"]["flexobs.recorder"])
    assert custom["lost"] == 0


def test_record_duration_topics_sqlite(tmp_path, domain):
    env = _env(domain)
    out = tmp_path / "bag"
    rec = _Tool("record", "-o", str(out), "--storage", "sqlite3", "--duration", "8",
                "--topics", "/flexobs/joint_angles", "flexobs/truth", env=env)
    published = _publish(env, n=300, outputs=False, wait_for=["joint_angles", "truth"])
    rc, _out, err = rec.finish()
    assert rc == 0, err
    assert _metadata(out)["storage_identifier"] == "sqlite3"
    with Reader(out) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    want = {t: published["published"][t] for t in ("/flexobs/joint_angles", "/flexobs/truth")}
    assert counts == want


class _Listener:
    """Subscribes the bag's topics in-process, records arrival times."""

    def __init__(self, domain, topics, clock=False):
        import rclpy
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        from flexobs_estimator.bag_common import rclpy_class

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node("bag_test_listener", context=self.ctx)
        from rclpy.executors import SingleThreadedExecutor

        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.got: dict[str, list[float]] = {t: [] for t in topics}
        for topic, typename in topics.items():
            # match the publisher: best effort for the sensor topics, reliable for the outputs
            rel = ReliabilityPolicy.BEST_EFFORT if topic in SENSOR else ReliabilityPolicy.RELIABLE
            self.node.create_subscription(rclpy_class(typename), topic,
                                          lambda _m, t=topic: self.got[t].append(time.monotonic()),
                                          QoSProfile(depth=1000, reliability=rel), raw=True)
        self.clock: list[int] = []
        if clock:
            from rosgraph_msgs.msg import Clock

            self.node.create_subscription(
                Clock, "/clock", lambda m: self.clock.append(m.clock.sec * 10**9 + m.clock.nanosec),
                QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))

    def spin_while(self, proc, timeout):
        t_end = time.monotonic() + timeout
        while proc.poll() is None and time.monotonic() < t_end:
            self.ex.spin_once(timeout_sec=0.01)
        for _ in range(50):
            self.ex.spin_once(timeout_sec=0.01)

    def close(self):
        import rclpy

        self.ex.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def _metadata(bag: Path) -> dict:
    import yaml

    return yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]


def _bag_topics(bag):
    with Reader(bag) as reader:
        return {c.topic: c.msgtype for c in reader.connections}


def _log_span(bag, topic) -> float:
    """Seconds between the first and the last log time of ``topic`` in ``bag``."""
    with Reader(bag) as reader:
        ts = [t for _c, t, _r in reader.messages([c for c in reader.connections if c.topic == topic])]
    return (ts[-1] - ts[0]) * 1e-9


@pytest.mark.parametrize("rate", [1.0, 2.0])
def test_play_timing_and_counts(recorded, tmp_path, domain, rate):
    topics = {t: ty for t, ty in _bag_topics(recorded["bag"]).items()
              if t in ("/flexobs/joint_angles", "/flexobs/state")}
    lst = _Listener(domain, topics)
    try:
        play = _Tool("play", str(recorded["bag"]), "--rate", str(rate), "--topics", *topics,
                     "--wait-for-subscribers", "20", "--json", env=_env(domain))
        lst.spin_while(play.proc, 60)
        rc, out, err = play.finish()
    finally:
        lst.close()
    assert rc == 0, err
    assert json.loads(out)["published"] == dict.fromkeys(topics, N)
    for topic, arrivals in lst.got.items():
        if topic not in SENSOR:   # reliable (as recorded): every message arrives
            assert len(arrivals) == N, f"{topic}: got {len(arrivals)} of {N}"
        else:   # best effort (the sensor QoS, as recorded): DDS may drop a rare sample
            assert N - max(2, N // 200) <= len(arrivals) <= N, f"{topic}: got {len(arrivals)} of {N}"
        span = arrivals[-1] - arrivals[0]
        # the player paces by the bag's log times: the recording's own span, not the nominal
        # (N - 1) / RATE (a publisher slowed by a loaded machine stretched it: seen 2.65 s for
        # 1.998 s at load 10, and the player then reproduced 2.667 / 1.324 s at rates 1 / 2)
        want = _log_span(recorded["bag"], topic) / rate
        assert abs(span - want) < 0.1 * want + 0.05, f"{topic}: span {span:.3f} s, want {want:.3f}"


def test_play_clock_and_offset(recorded, domain):
    topics = {"/flexobs/curvatures": "flexobs_msgs/msg/CurvatureArray"}
    lst = _Listener(domain, topics, clock=True)
    try:
        play = _Tool("play", str(recorded["bag"]), "--topics", "/flexobs/curvatures",
                     "--start-offset", "1.0", "--clock", "100", "--rate", "2",
                     "--wait-for-subscribers", "20", "--json", env=_env(domain))
        lst.spin_while(play.proc, 60)
        rc, out, err = play.finish()
    finally:
        lst.close()
    assert rc == 0, err
    published = json.loads(out)["published"]["/flexobs/curvatures"]
    with Reader(recorded["bag"]) as reader:   # the first second of log time skipped, exactly
        t1 = reader.start_time + 1_000_000_000
        want = sum(ts >= t1 for _c, ts, _r in reader.messages(
            [c for c in reader.connections if c.topic == "/flexobs/curvatures"]))
    assert published == want and abs(want - N / 2) <= 0.5 * N, (published, want)
    # best effort (the recorded QoS) over DDS: a loaded 2-core machine may drop a few samples
    # on the way (seen 1 of 3 runs at load 3); the player's own count above is exact
    got = len(lst.got["/flexobs/curvatures"])
    assert 0.8 * published <= got <= published, (got, published)
    with Reader(recorded["bag"]) as reader:
        start = reader.start_time
    assert len(lst.clock) >= 30     # 100 Hz over ~0.5 s of playback
    assert lst.clock == sorted(lst.clock)
    assert start + 0.95e9 <= lst.clock[0] <= start + 1.2e9


def test_play_loop_until_sigint(recorded, domain):
    topics = {"/flexobs/joint_angles": "sensor_msgs/msg/JointState"}
    lst = _Listener(domain, topics)
    try:
        play = _Tool("play", str(recorded["bag"]), "--topics", "/flexobs/joint_angles",
                     "--rate", "4", "--loop", "--wait-for-subscribers", "20", "--json",
                     env=_env(domain))
        t_end = time.monotonic() + 60
        while len(lst.got["/flexobs/joint_angles"]) < 2 * N + 50 and time.monotonic() < t_end:
            lst.ex.spin_once(timeout_sec=0.01)
        # the player publishes with the recorded (plant's) QoS: best effort
        from rclpy.qos import ReliabilityPolicy

        infos = lst.node.get_publishers_info_by_topic("/flexobs/joint_angles")
        rc, out, err = play.finish(sigint=True)
    finally:
        lst.close()
    assert rc == 0, err
    assert [i.qos_profile.reliability for i in infos] == [ReliabilityPolicy.BEST_EFFORT]
    summary = json.loads(out)
    assert summary["loops"] >= 3 and summary["published"]["/flexobs/joint_angles"] > 2 * N


def test_door_help():
    """The tools through ./flexobs (the dispatch table), not only python -m."""
    for sub in ("record", "play", "reestimate"):
        r = subprocess.run([str(HERE.parent / "flexobs"), sub, "--help"], capture_output=True,
                           text=True, timeout=300)
        assert r.returncode == 0 and f"flexobs {sub}" in r.stdout, r.stderr

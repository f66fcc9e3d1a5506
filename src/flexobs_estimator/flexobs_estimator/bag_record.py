"""Record ROS 2 topics into a rosbag2 bag (rosbags writer; mcap by default, as Jazzy).

How it stays cheap and loses nothing:
- raw subscriptions (the DDS bytes, no rclpy message objects), each with the QoS that
  matches every publisher found for the topic (reliable only if all publishers are) and a
  deep keep-last queue (1000 samples: 2 s at 500 Hz);
- no executor: a poll loop takes every queued sample of every subscription each few ms, and
  writes them ordered by their DDS reception time (the bag's log time). A sample received
  before the start of a poll is taken in that poll, so the ordering is exact;
- each sample's CDR structure is walked (bag_common.strict_cdr, ~2-4 us) to check it holds
  a whole message of its type and to cut trailing bytes that rosbags' strict reader rejects;
  ``reserialize=True`` (``--reserialize``) instead decodes and re-encodes every sample with
  rosbags (canonical bytes, zeroed padding; ~1.5-2x the recorder's CPU);
- the DDS publication sequence numbers count samples lost on the way (reported; 0 expected).
SIGINT/SIGTERM stop the loop, the remaining queue is taken and the bag is closed.

Crash safety: the bag is written at its final name from the start (``AtomicBag(in_place=True)``:
DIR/DIR.mcap, plus a lock file naming the recorder's pid, metadata.yaml only at the close), and
every ``flush_period`` (0.5 s) the open mcap chunk is closed and written out (sqlite3: the
transaction committed). A recorder killed with SIGKILL (or dying on an error) leaves DIR without
metadata.yaml holding every message received up to the last flush, at most ``flush_period`` +
one poll before the kill; readers then point to ``./flexobs recover DIR`` (bag_recover), which
turns it into a bag. DDS samples still queued in the killed process are lost with it.
"""

from __future__ import annotations

import bisect
import contextlib
import os
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from flexobs_ros.dds import PROFILE_KEYS, deep_queue_wanted, write_deep_queue_profile
from flexobs_ros.interface import DEFAULT_PREFIX  # every /flexobs/... topic
from flexobs_ros.realtime import set_autogroup_nice, set_nice

from .bag_common import AtomicBag, BagError
from .bag_qos import qos_from_rclpy, recording_qos
from .bag_types import canonical_cdr, check_known, rclpy_class, strict_cdr


@dataclass
class TopicStats:
    topic: str
    typename: str
    received: int = 0
    lost: int = 0              # gaps in the publisher's sequence numbers
    last_seq: int | None = None
    publishers: int = 0
    qos: list = field(default_factory=list)


class Recorder:
    """Record topics (default: every /flexobs/... topic, as they appear) into ``out``.

    Use from Python (e.g. the demo): ``r = Recorder(out); r.start(); ...; r.stop()`` runs the
    loop in a thread; or ``r.run(duration)`` in the calling thread.
    """

    def __init__(self, out: str | Path, topics: list[str] | None = None, storage: str = "mcap",
                 *, context=None, node_name: str = "flexobs_recorder",
                 poll_period: float = 0.01, discovery_period: float = 0.1,
                 depth: int = 1000, reserialize: bool = False, compress: bool = False,
                 flush_period: float = 0.5, log=None):
        import rclpy

        self.out = Path(out)
        self.explicit = [t if t.startswith("/") else "/" + t for t in topics] if topics else None
        self.poll_period = poll_period
        self.discovery_period = discovery_period
        self.depth = depth
        self.reserialize = reserialize
        self.flush_period = flush_period
        self.log = log or (lambda text: print(f"flexobs record: {text}", file=sys.stderr, flush=True))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.stats: dict[str, TopicStats] = {}
        self._subs = []   # (topic, subscription, stats)
        self._pending: list = []   # (received ns, n, stats, raw) not yet written
        self._seq = 0
        # at its final name from the start, found and recoverable if the recorder is killed;
        # fails early on a bad output path
        self.bag = AtomicBag(self.out, storage, compress, in_place=True)
        _raise_priority()
        self._own_context = context is None
        try:
            # the DDS participant is made at init or at the first node: profile around both
            with _fastdds_profile() if context is None else contextlib.nullcontext():
                if context is None:
                    from rclpy.signals import SignalHandlerOptions

                    context = rclpy.Context()
                    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
                self.context = context
                self.node = rclpy.create_node(node_name, context=context,
                                              start_parameter_services=False)
            _realtime_from_env(self.log)
        except BaseException:
            self.bag.abort()
            raise
        self.t_start_ns: int | None = None
        self.t_end_ns: int | None = None
        self.error: BaseException | None = None

    # -- discovery ---------------------------------------------------------------------------
    def _wanted(self, topic: str) -> bool:
        if self.explicit is not None:
            return topic in self.explicit
        return topic.startswith(DEFAULT_PREFIX)

    def discover(self) -> None:
        known = {t for t, _s, _st in self._subs}
        for topic, types in self.node.get_topic_names_and_types():
            if topic in known or not self._wanted(topic):
                continue
            pubs = self.node.get_publishers_info_by_topic(topic)
            if not pubs:
                continue  # no publisher yet: its QoS is not known
            typename = types[0]
            if len(types) > 1:
                self.log(f"warning: {topic} has several types {types}; recording {typename}")
            try:
                check_known(typename, topic)
                msg_cls = rclpy_class(typename, topic)
            except BagError as exc:
                if self.explicit is not None:
                    raise
                self.log(f"warning: skipping {topic}: {exc}")
                known.add(topic)
                self._subs.append((topic, None, None))
                continue
            offered = [p.qos_profile for p in pubs]
            qos = recording_qos(offered, self.depth)
            stats = TopicStats(topic, typename, publishers=len(pubs),
                               qos=[qos_from_rclpy(p) for p in offered])
            self.bag.add_topic(topic, typename, stats.qos)
            sub = self.node.create_subscription(msg_cls, topic, lambda _m: None, qos, raw=True)
            self._subs.append((topic, sub, stats))
            self.stats[topic] = stats
            self.log(f"recording {topic} [{typename}] ({len(pubs)} publisher(s), "
                     f"{qos.reliability.name.lower()})")

    # -- the loop ----------------------------------------------------------------------------
    def _take_all(self) -> None:
        pending = self._pending
        append = pending.append
        n = self._seq
        for _topic, sub, stats in self._subs:
            if sub is None:
                continue
            handle = sub.handle
            take = handle.take_message
            msg_type = sub.msg_type
            track = stats.publishers == 1
            with handle:
                while True:
                    got = take(msg_type, True)
                    if got is None:
                        break
                    raw, info = got
                    if track:
                        seq = info.get("publication_sequence_number")
                        if seq is not None:
                            last = stats.last_seq
                            if last is not None and seq > last + 1:
                                stats.lost += seq - last - 1
                            stats.last_seq = seq
                    stats.received += 1
                    n += 1
                    append((info.get("received_timestamp") or time.time_ns(), n, stats, raw))
        self._seq = n

    def _flush(self, before_ns: int | None) -> None:
        """Write the pending samples received before ``before_ns`` (all if None), in order."""
        pending = self._pending
        if not pending:
            return
        pending.sort()   # (received ns, arrival number, ...): the number is unique
        cut = len(pending) if before_ns is None else bisect.bisect_left(pending, (before_ns,))
        write = self.bag.write
        fix = canonical_cdr if self.reserialize else strict_cdr
        for ts, _n, stats, raw in pending[:cut]:
            write(stats.topic, ts, fix(raw, stats.typename))
        del pending[:cut]

    def run(self, duration: float | None = None) -> dict:
        """Record until stop() / SIGINT (when installed) or ``duration`` seconds."""
        try:
            self.t_start_ns = time.time_ns()
            t0 = time.monotonic()
            next_disc = next_save = t0
            while not self._stop.is_set():
                now = time.monotonic()
                if duration is not None and now - t0 >= duration:
                    break
                if now >= next_disc:
                    self.discover()
                    next_disc = now + self.discovery_period
                cut = time.time_ns()
                self._take_all()
                self._flush(cut)
                if now >= next_save:
                    self.bag.flush()        # what is written survives a SIGKILL
                    next_save = now + self.flush_period
                self._stop.wait(self.poll_period)
            self._take_all()
            self._flush(None)
            self.t_end_ns = time.time_ns()
            return self.finish()
        except BaseException as exc:
            self.error = exc
            self._save()
            raise
        finally:
            self._shutdown_ros()

    def _save(self) -> None:
        """On an error: close the bag as it is if possible, else keep it for recover (the
        messages written so far are not thrown away with the error)."""
        try:
            self.finish()
        except BaseException:  # noqa: BLE001 - the original error is raised by the caller
            self.bag.abort()   # keeps a bag that holds messages (no metadata.yaml)

    def finish(self) -> dict:
        summary = self.summary()
        self.bag.set_custom_data("flexobs.recorder", _yamlish(summary))
        self.bag.close()
        return summary

    def summary(self) -> dict:
        topics = {t: {"type": s.typename, "recorded": s.received, "lost": s.lost,
                      "publishers": s.publishers} for t, s in sorted(self.stats.items())}
        return {
            "bag": str(self.out),
            "messages": sum(s.received for s in self.stats.values()),
            "lost": sum(s.lost for s in self.stats.values()),
            "duration_s": ((self.t_end_ns or time.time_ns()) - (self.t_start_ns or 0)) / 1e9,
            "topics": topics,
        }

    def _shutdown_ros(self) -> None:
        import rclpy

        try:
            self.node.destroy_node()
        except Exception:  # noqa: BLE001
            pass
        if self._own_context:
            rclpy.try_shutdown(context=self.context)

    # -- threaded use --------------------------------------------------------------------------
    def start(self, duration: float | None = None) -> None:
        def target():
            try:
                self.result = self.run(duration)
            except BaseException as exc:  # noqa: BLE001 - reported by stop()
                self.error = exc

        self._thread = threading.Thread(target=target, name="flexobs-recorder", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 30.0) -> dict:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        if self.error is not None:
            raise self.error
        return getattr(self, "result", self.summary())

    def request_stop(self, *_args) -> None:
        self._stop.set()


@contextlib.contextmanager
def _fastdds_profile():
    """The deep-queue Fast DDS profile (flexobs_ros.dds) for the recorder's own participant
    while it is made; not with a profile of the user's, another RMW, or
    FLEXOBS_RECORD_DDS_PROFILE=0."""
    if not deep_queue_wanted() or os.environ.get("FLEXOBS_RECORD_DDS_PROFILE", "1") == "0":
        yield
        return
    fd, path = tempfile.mkstemp(prefix="flexobs-recorder-", suffix=".xml")
    os.close(fd)
    try:
        os.environ[PROFILE_KEYS[0]] = write_deep_queue_profile(Path(path))
        yield
    finally:
        os.environ.pop(PROFILE_KEYS[0], None)
        with contextlib.suppress(OSError):
            os.unlink(path)


def _raise_priority(step: int = 10) -> None:
    """A starved recorder loses samples, best-effort and reliable alike (a stalled reader
    holds the publisher's shared-memory buffers, which the publisher then reuses): take the
    CPU first when data comes. The recorder needs ~10 % of a core, so this costs the others
    little. Needs privileges (root or CAP_SYS_NICE); otherwise it stays as it is.
    FLEXOBS_RECORD_NICE=0 disables it."""
    try:
        step = int(os.environ.get("FLEXOBS_RECORD_NICE", step))
    except ValueError:
        return
    if step <= 0:
        return
    nice = max(-20, os.getpriority(os.PRIO_PROCESS, 0) - step)
    if not set_nice(nice):
        return
    # the bringup runs the demo's nodes at group nice -10: a recorder that leads its own
    # session (the bringup's, or `setsid ./flexobs record ...`) sets its group's nice too; one
    # started inside a terminal's session leaves that session alone
    if os.getsid(0) == os.getpid():
        set_autogroup_nice(nice)


def _realtime_from_env(log) -> None:
    """FLEXOBS_RECORD_RTPRIO=N (1-98): run the recorder's threads (DDS's, and the take thread
    created later) SCHED_FIFO at N, as the nodes it records with ``realtime_priority`` N: a
    recorder on the normal scheduler beside real-time nodes gets starved and loses samples.
    The demo's ``--record`` sets it to the nodes' priority; unset or 0 = normal scheduler."""
    try:
        prio = int(os.environ.get("FLEXOBS_RECORD_RTPRIO", "0"))
    except ValueError:
        log("warning: FLEXOBS_RECORD_RTPRIO is not an integer: normal scheduler")
        return
    from flexobs_ros.realtime import set_realtime_priority

    why = set_realtime_priority(prio)
    if why:
        log(f"warning: FLEXOBS_RECORD_RTPRIO={prio}: {why}; normal scheduler")


def _yamlish(summary: dict) -> str:
    import json

    return json.dumps(summary, sort_keys=True)


def record_cli(out: str, topics: list[str] | None, storage: str, duration: float | None,
               as_json: bool = False, reserialize: bool = False, compress: bool = False,
               flush_period: float = 0.5) -> int:
    rec = Recorder(out, topics, storage, reserialize=reserialize, compress=compress,
                   flush_period=flush_period)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, rec.request_stop)
    rec.log(f"writing {out} ({storage}); Ctrl-C to stop"
            + (f", or after {duration:g} s" if duration else "")
            + f". Saved every {flush_period:g} s: if the recorder is killed, "
              f"./flexobs recover {out} turns what it wrote into a bag")
    summary = rec.run(duration)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_DFL)
    if rec.explicit:
        missing = [t for t in rec.explicit if t not in rec.stats]
        if missing:
            rec.log(f"warning: never saw a publisher on {', '.join(missing)}")
    rec.log(f"wrote {out}: {summary['messages']} messages on {len(summary['topics'])} topics"
            f" in {summary['duration_s']:.1f} s, {summary['lost']} lost")
    if as_json:
        import json

        print(json.dumps(summary, indent=2, sort_keys=True))
    return 0

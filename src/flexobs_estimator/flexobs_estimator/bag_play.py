"""Play a rosbag2 bag back onto its topics with the recorded timing (scaled by a rate).

Messages are published as the bag's CDR bytes (rclpy ``publish(bytes)``), with each topic's
QoS taken from the recorded offered profiles. ``--clock`` also publishes /clock
(rosgraph_msgs/Clock) at a fixed wall rate with the playback time, for use_sim_time nodes.

A message whose CDR bytes do not hold a whole message of its type (a damaged bag) is never
sent to a subscriber: it is skipped and counted (``undecodable`` per topic); the count is one
stderr line at the end, and an error (exit 1) with ``--strict``.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from pathlib import Path

from .bag_common import BagError, BagReader, report_damage
from .bag_qos import playback_qos
from .bag_types import cdr_end, check_known, rclpy_class


class Player:
    def __init__(self, bag: str | Path, *, rate: float = 1.0, loop: bool = False,
                 start_offset: float = 0.0, topics: list[str] | None = None,
                 clock_hz: float | None = None, wait_subscribers: float = 0.0,
                 context=None, node_name: str = "flexobs_player", log=None):
        import rclpy

        if not rate > 0:
            raise BagError(f"--rate must be positive (got {rate})")
        if start_offset < 0:
            raise BagError(f"--start-offset must be >= 0 (got {start_offset})")
        if clock_hz is not None and not clock_hz > 0:
            raise BagError(f"--clock rate must be positive (got {clock_hz})")
        self.log = log or (lambda text: print(f"flexobs play: {text}", file=sys.stderr, flush=True))
        self.rate, self.loop, self.clock_hz = rate, loop, clock_hz
        self.wait_subscribers = wait_subscribers
        self.reader = BagReader(bag)
        if topics:
            topics = [t if t.startswith("/") else "/" + t for t in topics]
            self.reader.require(topics)
            self.topics = topics
        else:
            self.topics = sorted(self.reader.topics)
        if not self.topics:
            raise BagError(f"bag {bag} has no topics")
        for t in self.topics:
            check_known(self.reader.topics[t].msgtype, t)
        classes = {t: rclpy_class(self.reader.topics[t].msgtype, t) for t in self.topics}
        start = self.reader.reader.start_time
        self.t0 = start + int(round(start_offset * 1e9))
        self._stop = threading.Event()
        self.published: dict[str, int] = {t: 0 for t in self.topics}
        self.undecodable: dict[str, int] = {t: 0 for t in self.topics}   # skipped, never sent
        self._own_context = context is None
        if context is None:
            from rclpy.signals import SignalHandlerOptions

            context = rclpy.Context()
            rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
        self.context = context
        self.node = rclpy.create_node(node_name, context=context, start_parameter_services=False)
        self.pubs = {t: self.node.create_publisher(classes[t], t,
                                                   playback_qos(self.reader.offered_qos(t)))
                     for t in self.topics}
        self.clock_pub = None
        if clock_hz:
            from rclpy.qos import QoSProfile, ReliabilityPolicy
            from rosgraph_msgs.msg import Clock

            self._clock_cls = Clock
            self.clock_pub = self.node.create_publisher(
                Clock, "/clock", QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))

    def request_stop(self, *_args) -> None:
        self._stop.set()

    def _wait_for_subscribers(self) -> None:
        if self.wait_subscribers <= 0:
            return
        deadline = time.monotonic() + self.wait_subscribers
        while time.monotonic() < deadline and not self._stop.is_set():
            if all(p.get_subscription_count() > 0 for p in self.pubs.values()):
                # let the remaining endpoints match both ways: a subscriber's side of the match
                # can lag ours (a node just started, a loaded machine: up to ~1 s seen; an
                # estimator then got its first samples on some topics only)
                time.sleep(1.0)
                return
            time.sleep(0.02)
        lonely = [t for t, p in self.pubs.items() if p.get_subscription_count() == 0]
        if lonely:
            self.log(f"warning: no subscriber on {', '.join(lonely)} after {self.wait_subscribers:g} s")

    def _publish_clock(self, bag_ns: int) -> None:
        msg = self._clock_cls()
        msg.clock.sec, msg.clock.nanosec = divmod(int(bag_ns), 1_000_000_000)
        self.clock_pub.publish(msg)

    def _sleep_until(self, wall_target: float, wall_start: float, bag_start: int) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            if self.clock_pub is not None and now >= self._next_clock:
                self._publish_clock(bag_start + int((now - wall_start) * self.rate * 1e9))
                self._next_clock = now + 1.0 / self.clock_hz
            left = wall_target - now
            if left <= 0:
                return
            step = left if self.clock_pub is None else min(left, self._next_clock - now)
            time.sleep(max(step, 0.0))

    def play_once(self) -> int:
        wall_start = time.monotonic()
        self._next_clock = wall_start
        n = 0
        pubs = self.pubs
        for conn, ts, raw in self.reader.messages(self.topics):
            if ts < self.t0:
                continue
            self._sleep_until(wall_start + (ts - self.t0) / 1e9 / self.rate, wall_start, self.t0)
            if self._stop.is_set():
                break
            try:
                cdr_end(raw, conn.msgtype)   # never send a subscriber a broken message
            except BagError:
                self.undecodable[conn.topic] += 1
                continue
            pubs[conn.topic].publish(bytes(raw))
            self.published[conn.topic] += 1
            n += 1
        return n

    def run(self) -> dict:
        try:
            self._wait_for_subscribers()
            loops = 0
            t0 = time.monotonic()
            while not self._stop.is_set():
                self.play_once()
                loops += 1
                if not self.loop:
                    break
            wall = time.monotonic() - t0
            self._drain()
            return {"published": dict(self.published), "loops": loops, "wall_s": wall,
                    "undecodable": {t: n for t, n in self.undecodable.items() if n}}
        finally:
            self.close()

    def _drain(self, timeout_s: float = 5.0) -> None:
        """Wait until reliable subscribers have acknowledged everything published: a
        publisher destroyed right after its last publish() takes undelivered samples with it."""
        from rclpy.duration import Duration
        from rclpy.qos import ReliabilityPolicy

        for topic, pub in self.pubs.items():
            if pub.qos_profile.reliability != ReliabilityPolicy.RELIABLE:
                continue
            if not pub.wait_for_all_acked(Duration(seconds=timeout_s)):
                self.log(f"warning: {topic}: not every sample acknowledged after {timeout_s:g} s")

    def close(self) -> None:
        import rclpy

        self.reader.close()
        try:
            self.node.destroy_node()
        except Exception:  # noqa: BLE001
            pass
        if self._own_context:
            rclpy.try_shutdown(context=self.context)


def play_cli(bag: str, rate: float, loop: bool, start_offset: float, topics, clock_hz,
             wait_subscribers: float, as_json: bool = False, strict: bool = False) -> int:
    player = Player(bag, rate=rate, loop=loop, start_offset=start_offset, topics=topics,
                    clock_hz=clock_hz, wait_subscribers=wait_subscribers)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, player.request_stop)
    player.log(f"playing {bag} ({len(player.topics)} topics, rate {rate:g}"
               + (", loop" if loop else "") + (f", /clock at {clock_hz:g} Hz" if clock_hz else "")
               + ")")
    result = player.run()
    total = sum(result["published"].values())
    player.log(f"published {total} messages in {result['wall_s']:.2f} s")
    if as_json:
        import json

        print(json.dumps(result, indent=2, sort_keys=True))
    per_topic = ", ".join(f"{t} {n}" for t, n in sorted(result["undecodable"].items()))
    bad = {"undecodable": sum(result["undecodable"].values())}
    return 1 if report_damage("flexobs play", bad, strict,
                              f"skipped, not published ({per_topic})") else 0

"""The demo's monitor: every flexobs topic taken raw, statistics kept in bounded memory (#14).

The demo (``./flexobs demo``, :mod:`flexobs_bringup.demo`) must be able to run for hours:
an earlier monitor kept every stamp and five topics' bytes and grew ~3.8 MB/s (3.3 GB over a
600 s run).  This one keeps, whatever the duration:

- per topic: the count and the first/last receive time inside the run's window (rates);
- the estimate joined with the truth by stamp (FlexState and tip poses): running sums of the
  squared errors (RMS over the whole run), with at most :data:`JOIN_S` seconds of unmatched
  messages pending per topic;
- published / estimated sample counts by stamp, the same bounded join;
- latency, receive latency and step time in :class:`LogHistogram` s (percentiles to 0.25 %);
- the last filter diagnostics.

The subscription callbacks only append ``(bytes, receive ns)`` to a bounded deque per topic;
:meth:`Monitor.digest` (called by the bringup's loop every :data:`DIGEST_S`, and at the end)
decodes and folds them in.  Anything a full deque pushed out is counted (``monitor_overflow``),
never silently lost.
"""
from __future__ import annotations

import importlib
import math
import struct
import time
from collections import OrderedDict, deque

import numpy as np

from flexobs_ros import interface as ifc

_WATCHED = (ifc.JOINT_ANGLES, ifc.CURVATURES, ifc.MEASURED_TORQUES, ifc.TRUTH, ifc.TRUTH_TIP_POSE,
            ifc.STATE, ifc.JOINT_STATES, ifc.TIP_POSE, ifc.ESTIMATOR_STATUS)
_BEST_EFFORT = (ifc.JOINT_ANGLES, ifc.CURVATURES, ifc.MEASURED_TORQUES)   # the sensor streams
# the default absolute names (the monitor watches the system from outside)
STATE, TRUTH = ifc.DEFAULT[ifc.STATE], ifc.DEFAULT[ifc.TRUTH]
TIP_POSE, TRUTH_TIP_POSE = ifc.DEFAULT[ifc.TIP_POSE], ifc.DEFAULT[ifc.TRUTH_TIP_POSE]
JOINT_ANGLES, STATUS = ifc.DEFAULT[ifc.JOINT_ANGLES], ifc.DEFAULT[ifc.ESTIMATOR_STATUS]
TOPICS = {  # topic: (type path, reliable?)
    ifc.DEFAULT[t]: (ifc.TYPES[t].replace("/", "."), t not in _BEST_EFFORT) for t in _WATCHED}
DECODE = (TRUTH, TRUTH_TIP_POSE, STATE, TIP_POSE, STATUS)   # decoded by digest(); the others only counted
JOIN_S = 5.0        # an estimate and its truth must arrive within this (stamp time) of each other
DIGEST_S = 0.5      # the bringup folds the queues in this often
QUEUE_MAX = 10_000  # per topic between two digests (20 s at 500 Hz; <= ~70 MB in all): a
                    # starved loop loses (and counts) messages rather than memory


def msg_type(path: str):
    mod, name = path.rsplit(".", 1)
    return getattr(importlib.import_module(mod), name)


def stamp_ns(b: bytes) -> int:
    """header.stamp of a CDR message whose first field is a std_msgs/Header."""
    sec, nsec = struct.unpack_from("<iI", b, 4)   # 4-byte encapsulation, then the stamp
    return sec * 1_000_000_000 + nsec


class LogHistogram:
    """Counts of positive values in log-spaced bins (:data:`PER_DECADE` a decade from ``lo`` to
    ``hi``; outside: the edge bins), exact count, sum, min and max.  Percentiles are the
    geometric centre of their bin: relative error <= 10**(0.5/PER_DECADE) - 1 (0.23 %)."""

    PER_DECADE = 500

    def __init__(self, lo: float = 1e-4, hi: float = 1e5):
        self.lo, self.hi = lo, hi
        self.n_bins = int(round(math.log10(hi / lo) * self.PER_DECADE))
        self.counts = np.zeros(self.n_bins + 2, dtype=np.int64)   # [<= 0 or < lo, bins..., >= hi]
        self.n, self.total = 0, 0.0
        self.min, self.max = math.inf, -math.inf

    def add(self, values) -> None:
        v = np.asarray(values, dtype=float).ravel()
        v = v[np.isfinite(v)]
        if not v.size:
            return
        self.n += v.size
        self.total += float(v.sum())
        self.min, self.max = min(self.min, float(v.min())), max(self.max, float(v.max()))
        with np.errstate(divide="ignore", invalid="ignore"):
            k = np.floor(np.log10(v / self.lo) * self.PER_DECADE) + 1
        k = np.where(v > 0, np.clip(k, 0, self.n_bins + 1), 0).astype(np.int64)
        np.add.at(self.counts, k, 1)

    def percentile(self, q: float) -> float:
        if not self.n:
            return math.nan
        if q <= 0:
            return self.min
        if q >= 100:
            return self.max
        k = int(np.searchsorted(np.cumsum(self.counts), q / 100.0 * self.n, side="left"))
        if k == 0:
            return self.min
        if k > self.n_bins:
            return self.max
        centre = self.lo * 10 ** ((k - 0.5) / self.PER_DECADE)
        return float(min(max(centre, self.min), self.max))


def _evict(d: OrderedDict, newest: int, keep_ns: int = int(JOIN_S * 1e9)) -> None:
    """Drop the entries of an insertion-ordered {stamp: ...} older than ``keep_ns`` before
    ``newest`` (stamps arrive in order, so the oldest are in front)."""
    while d and next(iter(d)) < newest - keep_ns:
        d.popitem(last=False)


class StampJoin:
    """Pairs two streams by stamp in bounded memory: ``left``/``right`` hold the unmatched
    values of the last :data:`JOIN_S` seconds (by stamp); ``add`` returns the matched pair
    ``(left_value, right_value)`` or None.  ``expired`` counts values that never matched."""

    def __init__(self, keep_ns: int = int(JOIN_S * 1e9)):
        self.keep = keep_ns
        self.side: tuple[OrderedDict, OrderedDict] = (OrderedDict(), OrderedDict())
        self.newest = -(2**63)
        self.expired = [0, 0]

    def add(self, which: int, stamp: int, value):
        other = self.side[1 - which]
        if stamp in other:
            v = other.pop(stamp)
            return (value, v) if which == 0 else (v, value)
        mine = self.side[which]
        if stamp not in mine:
            mine[stamp] = value
        self.newest = max(self.newest, stamp)
        for i, d in enumerate(self.side):
            n = len(d)
            _evict(d, self.newest, self.keep)
            self.expired[i] += n - len(d)
        return None


class Monitor:
    """Subscribes every flexobs topic raw (cheap); bounded statistics (module docstring)."""

    def __init__(self, node=None):
        """``node=None``: no subscriptions (tests feed :meth:`feed` themselves)."""
        self.node = node
        self.queue: dict[str, deque] = {t: deque(maxlen=QUEUE_MAX) for t in TOPICS}
        self.seen = {t: 0 for t in TOPICS}          # callbacks run (all time)
        self.last_raw: dict[str, bytes] = {}         # the newest message of each topic
        self.taken = {t: 0 for t in TOPICS}         # folded in by digest()
        self.window: list[float | None] = [None, None]   # [lo, hi] receive ns, set by the bringup
        self.count = {t: 0 for t in TOPICS}
        self.rx_span = {t: [None, None] for t in TOPICS}
        self.first_truth_rx: int | None = None
        self._types = {t: msg_type(TOPICS[t][0]) for t in DECODE}
        self.state_join, self.tip_join = StampJoin(), StampJoin()
        # stamps of the last JOIN_S s: published (-> estimated yet?) and estimated
        self.recent_pub: OrderedDict[int, bool] = OrderedDict()
        self.recent_state: OrderedDict[int, bool] = OrderedDict()
        self.sq: dict[str, float] = {}
        self.n_pairs = self.n_tip_pairs = 0
        self.names: list[str] = []
        self.published = self.estimated = 0
        # the stamp of the first estimate (set by the bringup when the run starts): samples before
        # it are start-up (the estimator's inputs not matched yet, or its first sample), counted
        # apart in ``before_first_estimate``, not as dropped
        self.start_stamp: int | None = None
        self.before_first_estimate = 0
        self.latency, self.rx_latency, self.step = LogHistogram(), LogHistogram(), LogHistogram()
        # a digest's latency, step and receive-latency values, added to the histograms at its end
        # in one numpy pass each (one per message kept a loaded monitor behind its queues)
        self._pending: tuple[list, list, list] = ([], [], [])
        self.diverged = False
        self.diag: dict = {}
        self.converged = False
        self.pump = None
        if node is not None:
            self._subscribe(node)

    def _subscribe(self, node) -> None:
        from diagnostic_msgs.msg import DiagnosticArray

        from flexobs_estimator.pump import SubscriptionPump
        self.pump = SubscriptionPump(node)
        for topic, (tpath, reliable) in TOPICS.items():
            qos = (ifc.reliable if reliable else ifc.best_effort)(500)
            self.pump.create_subscription(msg_type(tpath), topic, self._cb(topic), qos, raw=True)
        node.create_subscription(DiagnosticArray, ifc.DIAGNOSTICS, self._on_diag, 50)
        self.pump.start()

    def _cb(self, topic):
        q, seen = self.queue[topic], self.seen

        last = self.last_raw

        def cb(b: bytes):
            q.append((b, time.time_ns()))
            seen[topic] += 1
            last[topic] = b
        return cb

    def feed(self, topic: str, b: bytes, rx_ns: int) -> None:
        """What a subscription callback does, with a given receive time (tests, replays)."""
        self.queue[topic].append((b, rx_ns))
        self.seen[topic] += 1
        self.last_raw[topic] = b

    def newest_stamp(self, topic: str) -> int | None:
        """Header stamp [ns] of the newest message received on ``topic`` (None: none yet)."""
        b = self.last_raw.get(topic)
        return None if b is None else stamp_ns(b)

    def _on_diag(self, arr) -> None:
        for d in arr.status:
            if d.name.endswith(": filter"):
                self.diag = {kv.key: kv.value for kv in d.values}
                self.converged |= self.diag.get("ever_converged") == "true"

    @property
    def overflow(self) -> int:
        """Messages pushed out of a full queue before a digest took them."""
        return sum(self.seen[t] - self.taken[t] - len(self.queue[t]) for t in TOPICS)

    def estimates_seen(self) -> bool:
        return self.seen[STATE] > 0

    # ------------------------------------------------------------------ folding in
    def digest(self) -> None:
        """Fold the queued messages into the statistics.  Before the window opens (``window[0]``,
        the run's start) they wait; the rates count only those received before it closes
        (``window[1]``: the plant is stopped then), every other statistic all of them (the
        estimator's last estimates arrive after the plant stopped)."""
        from rclpy.serialization import deserialize_message
        lo, hi = self.window
        if lo is None:
            return
        buf = self._pending
        for topic, q in self.queue.items():
            n = len(q)
            for _ in range(n):
                b, rx = q.popleft()
                self.taken[topic] += 1
                if rx < lo:
                    continue
                if hi is None or rx <= hi:     # rates: inside the run's window only
                    span = self.rx_span[topic]
                    span[0] = rx if span[0] is None else span[0]
                    span[1] = rx
                    self.count[topic] += 1
                st = stamp_ns(b)
                if topic in (TRUTH, JOINT_ANGLES):
                    self._published(st)
                if topic == STATE:
                    buf[2].append((rx - st) * 1e-6)
                    self._estimated(st)
                if topic in self._types:
                    self._fold(topic, st, deserialize_message(b, self._types[topic]))
        for h, values in zip((self.latency, self.step, self.rx_latency), buf, strict=True):
            h.add(values)
            values.clear()

    def _published(self, st: int) -> None:
        """A published sample's stamp (truth and joint angles carry the same: counted once)."""
        if st in self.recent_pub:
            return
        if self.start_stamp is not None and st < self.start_stamp:
            self.recent_pub[st] = True
            self.before_first_estimate += 1
            return
        self.published += 1
        matched = st in self.recent_state
        self.estimated += matched
        self.recent_pub[st] = matched
        _evict(self.recent_pub, st)

    def _estimated(self, st: int) -> None:
        self.recent_state[st] = True
        _evict(self.recent_state, st)
        if self.recent_pub.get(st) is False:
            self.recent_pub[st] = True
            self.estimated += 1

    def _fold(self, topic: str, st: int, m) -> None:
        if topic == STATUS:
            self._pending[0].append(m.latency_ms)
            self._pending[1].append(m.step_time_ms)
            self.diverged = bool(m.diverged)
        elif topic in (TRUTH, STATE):
            pair = self.state_join.add(0 if topic == TRUTH else 1, st, m)
            if pair is not None:
                self._state_errors(*pair)
        else:
            pair = self.tip_join.add(0 if topic == TRUTH_TIP_POSE else 1, st, m)
            if pair is not None:
                t, e = pair
                d = math.hypot(e.pose.pose.position.x - t.pose.position.x,
                               e.pose.pose.position.y - t.pose.position.y)
                self.sq["tip_position"] = self.sq.get("tip_position", 0.0) + d * d
                self.n_tip_pairs += 1

    def _state_errors(self, truth, est) -> None:
        if not self.names:
            self.names = list(truth.q_names)
        sq = self.sq
        for i, n in enumerate(self.names):
            sq[n] = sq.get(n, 0.0) + (est.q[i] - truth.q[i]) ** 2
            sq[f"{n}_dot"] = sq.get(f"{n}_dot", 0.0) + (est.q_dot[i] - truth.q_dot[i]) ** 2
        for i, a in enumerate("xy"):
            sq[f"tip_{a}"] = sq.get(f"tip_{a}", 0.0) + (est.tip_elastic[i] - truth.tip_elastic[i]) ** 2
            sq[f"tip_{a}_dot"] = sq.get(f"tip_{a}_dot", 0.0) + (
                est.tip_elastic_velocity[i] - truth.tip_elastic_velocity[i]) ** 2
        self.n_pairs += 1

    # ------------------------------------------------------------------ results
    def results(self) -> dict:
        """The demo's summary keys (bringup module docstring)."""
        self.digest()
        rates = {}
        for t, (a, b) in self.rx_span.items():
            n = self.count[t]
            rates[t] = float((n - 1) / ((b - a) * 1e-9)) if n > 1 and b > a else 0.0
        rms: dict[str, float] = {}
        if self.n_pairs:
            order = [k for n in self.names for k in (n, f"{n}_dot")] + \
                [f"tip_{a}{d}" for a in "xy" for d in ("", "_dot")]
            rms = {k: math.sqrt(self.sq[k] / self.n_pairs) for k in order}
            rms["tip_position"] = (math.sqrt(self.sq["tip_position"] / self.n_tip_pairs)
                                   if self.n_tip_pairs else math.nan)
        lat, rl, st = self.latency, self.rx_latency, self.step
        return {
            "rates_hz": rates,
            "latency_ms": {"median": lat.percentile(50), "p99": lat.percentile(99),
                           "max": lat.max if lat.n else math.nan},
            "receive_latency_ms": {"median": rl.percentile(50), "p99": rl.percentile(99)},
            "step_ms": {"median": st.percentile(50), "p99": st.percentile(99)},
            "rms_error": rms,
            "samples_published": self.published,
            "samples_estimated": self.estimated,
            "dropped": self.published - self.estimated,
            "samples_before_first_estimate": self.before_first_estimate,
            "samples_with_truth": self.n_pairs,
            "converged": self.converged,
            "diverged": self.diverged,
            "estimator_diagnostics": self.diag,
            "monitor_overflow": self.overflow,
        }

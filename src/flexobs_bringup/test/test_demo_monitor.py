"""The demo's monitor keeps bounded memory for any duration and the old numbers (issue #14.3)."""
import math

import numpy as np
import pytest
from rclpy.serialization import serialize_message

from flexobs_bringup.monitor import JOIN_S, LogHistogram, Monitor, StampJoin

RATE = 500
DT_NS = 1_000_000_000 // RATE


def test_histogram_percentiles_within_the_bin_resolution():
    rng = np.random.default_rng(3)
    x = rng.lognormal(mean=-0.5, sigma=0.6, size=200_000)     # ms-like latencies
    h = LogHistogram()
    for chunk in np.array_split(x, 37):
        h.add(chunk)
    tol = 10 ** (0.5 / LogHistogram.PER_DECADE) - 1          # half a bin: 0.23 %
    for q in (1, 50, 90, 99, 99.9):
        assert h.percentile(q) == pytest.approx(np.percentile(x, q), rel=tol + 2e-4)
    assert h.n == x.size and h.max == x.max() and h.min == x.min()
    h.add([math.nan, math.inf])     # not counted
    assert h.n == x.size
    assert math.isnan(LogHistogram().percentile(50))


def test_stamp_join_pairs_and_stays_bounded():
    j = StampJoin()
    assert j.add(0, 10, "t") is None
    assert j.add(1, 10, "e") == ("t", "e")
    n = 200_000    # 400 s of unmatched truth at 500 Hz
    for k in range(n):
        j.add(0, 100 + k * DT_NS, k)
    assert len(j.side[0]) <= JOIN_S * RATE + 1
    assert j.expired[0] == n - len(j.side[0])


def _flexstate(stamp_ns, q, names=("q1", "q2")):
    from flexobs_msgs.msg import FlexState
    m = FlexState()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    m.q_names = list(names)
    m.q = [float(v) for v in q]
    m.q_dot = [0.0] * len(q)
    m.tip_elastic = [0.0, 0.0]
    m.tip_elastic_velocity = [0.0, 0.0]
    return serialize_message(m)


def _status(stamp_ns, latency):
    from flexobs_msgs.msg import EstimatorStatus
    m = EstimatorStatus()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    m.latency_ms = latency
    m.step_time_ms = 0.3
    return serialize_message(m)


def test_monitor_rms_counts_rates_and_bounded_state():
    """A long synthetic run (truth, estimate with a known error, status, some samples never
    estimated), digested as the bringup does: the numbers are the exact ones and every
    container stays bounded by the join window, however long the run."""
    mon = Monitor()
    t0 = 1_700_000_000 * 1_000_000_000
    mon.window[0] = t0
    n, skip = 20 * RATE, 7                       # every 7th sample is not estimated
    err = np.array([1e-3, -2e-3])
    lat = []
    max_pending = 0
    for k in range(n):
        st = t0 + k * DT_NS
        truth = np.array([np.sin(k * 1e-3), 0.5])
        mon.feed("/flexobs/truth", _flexstate(st, truth), st + 100_000)
        if k % skip:
            mon.feed("/flexobs/state", _flexstate(st, truth + err), st + 700_000)
            mon.feed("/flexobs/estimator_status", _status(st, 0.5 + 1e-4 * (k % 100)), st + 700_000)
            lat.append(0.5 + 1e-4 * (k % 100))
        if k % RATE == 0:                          # the bringup's digest every DIGEST_S
            mon.digest()
            max_pending = max(max_pending, sum(len(d) for d in mon.state_join.side),
                              len(mon.recent_pub), len(mon.recent_state))
    mon.window[1] = t0 + n * DT_NS
    res = mon.results()
    n_est = sum(1 for k in range(n) if k % skip)
    assert res["samples_published"] == n
    assert res["samples_estimated"] == n_est
    assert res["dropped"] == n - n_est
    assert res["samples_with_truth"] == n_est
    assert res["rms_error"]["q1"] == pytest.approx(1e-3, rel=1e-9)
    assert res["rms_error"]["q2"] == pytest.approx(2e-3, rel=1e-9)
    assert res["rms_error"]["q1_dot"] == 0.0
    assert res["rates_hz"]["/flexobs/truth"] == pytest.approx(RATE, rel=1e-9)
    assert res["latency_ms"]["median"] == pytest.approx(np.median(lat), rel=3e-3)
    assert res["latency_ms"]["max"] == pytest.approx(max(lat))
    assert res["receive_latency_ms"]["median"] == pytest.approx(0.7, rel=3e-3)
    assert res["monitor_overflow"] == 0
    # bounded: the joins hold at most JOIN_S of stamps (+ one digest period of backlog)
    assert max_pending <= (JOIN_S + 1.0) * RATE + 1
    assert all(not q for q in mon.queue.values())


def test_messages_before_the_window_wait_and_after_it_count_but_not_in_rates():
    mon = Monitor()
    t0 = 5 * 1_000_000_000
    for k in range(10):
        st = t0 + k * DT_NS
        mon.feed("/flexobs/truth", _flexstate(st, [0.0, 0.0]), st)
    mon.digest()                                   # window not open: nothing taken
    assert sum(len(q) for q in mon.queue.values()) == 10
    mon.window = [t0, t0 + 9 * DT_NS]
    late = t0 + 9 * DT_NS
    mon.feed("/flexobs/state", _flexstate(late, [0.0, 0.0]), late + 10**9)   # after the window
    res = mon.results()
    assert res["samples_published"] == 10 and res["samples_estimated"] == 1
    assert res["rates_hz"]["/flexobs/state"] == 0.0            # received after the window closed


def test_samples_before_the_first_estimate_are_start_up_not_drops():
    """The run starts at the first estimate: the truth stamps before its stamp (the estimator's
    readers not matched yet: a loaded CI machine took 0.8 s, 411 samples) are counted apart;
    a sample missed after it is a drop."""
    mon = Monitor()
    t0 = 1_700_000_000 * 1_000_000_000
    mon.window[0] = t0
    first = 400                                    # the estimator's first estimate
    mon.start_stamp = t0 + first * DT_NS
    for k in range(1000):
        st = t0 + k * DT_NS
        mon.feed("/flexobs/truth", _flexstate(st, [0.0, 0.0]), st + 100_000)
        if k >= first and k != 700:                 # one drop in the run
            mon.feed("/flexobs/state", _flexstate(st, [0.0, 0.0]), st + 700_000)
    r = mon.results()
    assert r["samples_before_first_estimate"] == first
    assert r["samples_published"] == 1000 - first
    assert r["samples_estimated"] == 1000 - first - 1 and r["dropped"] == 1


class _LaggingEstimator:
    """An executor whose spin_once delivers the next of a backlog of estimates (a lagging
    estimator's queue) to the monitor, one per ``per_spin`` spins, then nothing."""

    def __init__(self, mon, stamps, per_spin=1):
        self.mon, self.todo, self.per_spin, self.spins = mon, list(stamps), per_spin, 0

    def spin_once(self, timeout_sec):
        self.spins += 1
        if self.todo and self.spins % self.per_spin == 0:
            self.mon.feed("/flexobs/state", _flexstate(self.todo.pop(0), [0.0, 0.0]), 0)


def test_drain_waits_for_the_estimate_of_the_last_sample(monkeypatch):
    from flexobs_bringup import demo as bringup
    mon = Monitor()
    last = 1000 * DT_NS
    mon.feed("/flexobs/joint_angles", _flexstate(last, [0.0, 0.0]), 0)
    assert mon.newest_stamp("/flexobs/joint_angles") == last
    # 300 estimates still queued (0.6 s of samples behind): all delivered, then it stops at once
    ex = _LaggingEstimator(mon, [last - k * DT_NS for k in range(299, -1, -1)])
    waited = bringup.drain_estimator(ex, mon)
    assert not ex.todo and mon.newest_stamp("/flexobs/state") == last
    assert waited < bringup.DRAIN_QUIET_S     # no quiet period waited once caught up
    # the estimator dropped the last samples: stops after DRAIN_QUIET_S without an estimate
    monkeypatch.setattr(bringup, "DRAIN_QUIET_S", 0.2)
    mon.feed("/flexobs/joint_angles", _flexstate(last + 10 * DT_NS, [0.0, 0.0]), 0)
    ex = _LaggingEstimator(mon, [last + DT_NS])
    waited = bringup.drain_estimator(ex, mon)
    assert 0.2 <= waited < 2.0 and not ex.todo

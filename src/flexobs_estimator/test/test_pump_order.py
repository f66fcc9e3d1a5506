"""SubscriptionPump(order_by_stamp=True): a backlog on several topics drains oldest stamp
first across topics (the estimator's pump), not one message per topic in turn."""
import struct

from flexobs_estimator.pump import SubscriptionPump, _stamp_ns


def _raw(stamp_ns: int) -> bytes:
    sec, nsec = divmod(stamp_ns, 10**9)
    return b"\x00\x01\x00\x00" + struct.pack("<iI", sec, nsec) + b"\x00" * 8


class _Handle:
    def __init__(self, stamps):
        self.queue = [_raw(s) for s in stamps]

    def take_message(self, _type, _raw_flag):
        return (self.queue.pop(0), None) if self.queue else None


def test_stamp_of_a_header_first_message():
    assert _stamp_ns(_raw(1_700_000_000_123_456_789)) == 1_700_000_000_123_456_789
    assert _stamp_ns(b"\x00\x01") == -1


def test_backlog_of_a_fast_and_a_slow_topic_drains_in_stamp_order():
    got = []
    fast = _Handle(range(0, 20, 1))          # 1 kHz: stamps 0, 1, ..., 19 (ms units)
    slow = _Handle(range(0, 20, 4))          # 250 Hz
    turn = [(fast, None, True, lambda m: got.append(("fast", _stamp_ns(m)))),
            (slow, None, True, lambda m: got.append(("slow", _stamp_ns(m))))]
    SubscriptionPump._drain_by_stamp(turn)
    stamps = [s for _, s in got]
    assert stamps == sorted(stamps) and len(got) == 25
    assert not fast.queue and not slow.queue

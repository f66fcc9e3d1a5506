"""QoS of the bag tools: rclpy <-> rosbags profiles, what a recorder subscribes with and what a
player offers (the QoS the bag recorded, deepened so a burst is not lost)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)

# --- QoS --------------------------------------------------------------------------------------

_INFINITE_NS = 2**63 - 1


def _qtime(ns: int) -> QosTime:
    return QosTime(int(ns) // 1_000_000_000, int(ns) % 1_000_000_000)


def qos_from_rclpy(profile) -> Qos:
    """rclpy QoSProfile -> rosbags Qos (the enum values are rmw's in both)."""
    return Qos(
        history=QosHistory(int(profile.history)),
        depth=int(profile.depth),
        reliability=QosReliability(int(profile.reliability)),
        durability=QosDurability(int(profile.durability)),
        deadline=_qtime(profile.deadline.nanoseconds),
        lifespan=_qtime(profile.lifespan.nanoseconds),
        liveliness=QosLiveliness(int(profile.liveliness)),
        liveliness_lease_duration=_qtime(profile.liveliness_lease_duration.nanoseconds),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def _ns(t: QosTime) -> int:
    return min(t.sec * 1_000_000_000 + t.nsec, _INFINITE_NS)


def qos_to_rclpy(qos: Qos):
    """rosbags Qos -> rclpy QoSProfile (unknown/system-default values fall back to rmw's)."""
    from rclpy.duration import Duration
    from rclpy.qos import (
        DurabilityPolicy,
        HistoryPolicy,
        LivelinessPolicy,
        QoSProfile,
        ReliabilityPolicy,
    )

    def pick(enum, value, default):
        try:
            v = enum(value.value)
        except ValueError:
            return default
        return default if v.name in ("UNKNOWN",) else v

    history = pick(HistoryPolicy, qos.history, HistoryPolicy.KEEP_LAST)
    if history == HistoryPolicy.SYSTEM_DEFAULT:
        history = HistoryPolicy.KEEP_LAST
    # DDS discovery does not carry the publisher's history: bags (rosbag2's too) record
    # 'unknown', depth 0. Then keep a queue deep enough for bursts.
    depth = qos.depth if qos.depth > 0 else 100
    kwargs = dict(
        history=history,
        depth=depth,
        reliability=pick(ReliabilityPolicy, qos.reliability, ReliabilityPolicy.RELIABLE),
        durability=pick(DurabilityPolicy, qos.durability, DurabilityPolicy.VOLATILE),
        liveliness=pick(LivelinessPolicy, qos.liveliness, LivelinessPolicy.SYSTEM_DEFAULT),
        avoid_ros_namespace_conventions=qos.avoid_ros_namespace_conventions,
    )
    for name in ("deadline", "lifespan", "liveliness_lease_duration"):
        ns = _ns(getattr(qos, name))
        if 0 < ns < _INFINITE_NS:
            kwargs[name] = Duration(nanoseconds=ns)
    return QoSProfile(**kwargs)


def playback_qos(offered: Sequence[Qos], min_reliable_depth: int = 1000):
    """The QoS to publish a recorded topic with: the recorded publishers' (first one's),
    reliable only if every recorded publisher was, transient-local only if all were.

    A reliable keep-last writer overwrites samples a slow reader has not acknowledged yet
    once its history is full, so reliable playback keeps at least `min_reliable_depth`
    samples (2 s at 500 Hz): a reader stalled by a loaded machine catches up instead of
    losing messages."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    if not offered:
        return QoSProfile(depth=100)
    prof = qos_to_rclpy(offered[0])
    if any(q.reliability != QosReliability.RELIABLE for q in offered):
        prof.reliability = ReliabilityPolicy.BEST_EFFORT
    else:
        prof.depth = max(prof.depth, min_reliable_depth)
    if any(q.durability != QosDurability.TRANSIENT_LOCAL for q in offered):
        prof.durability = DurabilityPolicy.VOLATILE
    return prof


def recording_qos(offered_rclpy: Iterable, depth: int = 1000):
    """Subscription QoS that matches every given publisher profile (as rosbag2's adaptive
    QoS): reliable if all publishers are, transient-local if all are; deep keep-last queue."""
    from rclpy.qos import (
        DurabilityPolicy,
        HistoryPolicy,
        QoSProfile,
        ReliabilityPolicy,
    )

    offered_rclpy = list(offered_rclpy)
    reliable = bool(offered_rclpy) and all(
        p.reliability == ReliabilityPolicy.RELIABLE for p in offered_rclpy)
    transient = bool(offered_rclpy) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered_rclpy)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE,
    )

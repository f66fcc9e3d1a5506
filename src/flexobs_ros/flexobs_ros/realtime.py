"""Process settings for the 500 Hz nodes: the garbage collector out of the sample path, and
SCHED_FIFO for the nodes' threads (and for a worker on a closed loop's critical path).

CPython's cyclic collector walks every tracked object of the generation it collects; after
the imports of rclpy, numpy, scipy and numba a node holds some 10^5-10^6 of them, so an
occasional full (generation 2) collection stalls the process for tens of milliseconds: a
latency spike far above the 2 ms of a sample.  :func:`freeze_startup_heap` moves everything
allocated during start-up (modules, models, compiled kernels, the node) to the permanent
generation (``gc.freeze``), which the collector never scans; the per-sample garbage (small
arrays, messages) is still collected in the young generations, whose passes stay short.
"""
from __future__ import annotations

import contextlib
import gc
import os


def freeze_startup_heap() -> int:
    """Collect once, then freeze the surviving start-up objects; returns how many were frozen."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def go_realtime(node) -> None:
    """What every 500 Hz node's main() does between building the node and ``node.start()``:
    SCHED_FIFO at the node's ``realtime_priority`` parameter (a warning on the node's logger,
    and the normal scheduler, without the privilege), then :func:`freeze_startup_heap`.  Before
    ``start()``, because start() creates what tells the other nodes this one is ready (the
    estimator's subscriptions, the controller's command publisher, the plant's clock): the
    full collection at FIFO priority would otherwise hold a core while the loop runs."""
    why = set_realtime_priority(node.p["realtime_priority"])
    if why:
        node.get_logger().warning(f"realtime_priority: {why}; running on the normal scheduler")
    freeze_startup_heap()   # no full-heap GC pauses in the sample path


def set_realtime_priority(priority: int) -> str:
    """Run every thread of this process under SCHED_FIFO at ``priority`` (1-98; 0 = leave the
    normal scheduler); threads created afterwards inherit it.  The 500 Hz threads block on
    their wait sets / sleeps between samples, so they use little CPU, but with it a wakeup
    preempts the normal-priority work (simulation, monitoring, other users) at once instead
    of waiting for a time slice on a busy machine (as ros2_control runs its control loop).
    Linux throttles real-time threads to 95 % of each second (sched_rt_runtime_us).

    Returns "" on success, else why not (e.g. no permission: CAP_SYS_NICE / rtprio limit)."""
    import os

    if priority == 0:
        return ""
    if not 1 <= priority <= 98:
        return f"priority must be 1..98 (0 = off), got {priority}"
    if not hasattr(os, "sched_setscheduler"):
        return "no SCHED_FIFO on this platform"
    param = os.sched_param(priority)
    try:
        for tid in sorted(int(t) for t in os.listdir("/proc/self/task")):
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, param)
            except ProcessLookupError:   # a thread that ended meanwhile
                pass
    except OSError as e:
        return f"cannot set SCHED_FIFO {priority}: {e.strerror or e}"
    return ""


def reset_scheduling() -> None:
    """Back to the normal scheduler (for worker processes started by a real-time node)."""
    import os

    if hasattr(os, "sched_setscheduler"):
        try:
            if os.sched_getscheduler(0) != os.SCHED_OTHER:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass


def worker_priority(node_priority: int, critical: bool) -> int:
    """Scheduling of a worker process started by a node at ``node_priority``: on the loop's
    critical path (``critical``: e.g. the plant's integrator in closed loop, which computes
    sample k+1 only once the command answering k arrived) it runs SCHED_FIFO one *above* the
    nodes, so that no node's thread (nor its DDS threads, FIFO at the nodes' priority too)
    delays it: at one below, the wall-clock closed loop's plant was late by 5-25 ms on 9-13 %
    of its samples (seeds 0-3), one above 0 late, max lateness <= 1.7 ms.  The worker blocks
    on its pipe between samples, so it never starves the nodes.  Otherwise (computing ahead)
    the normal scheduler.  Returns the priority to use (0 = normal)."""
    return min(98, node_priority + 1) if critical and node_priority > 0 else 0


def apply_worker_priority(node_priority: int, critical: bool) -> str:
    """:func:`worker_priority` applied to this process; "" on success, else why not."""
    prio = worker_priority(node_priority, critical)
    if prio == 0:
        reset_scheduling()
        return ""
    return set_realtime_priority(prio)


def set_nice(nice: int) -> bool:
    """Run this process (and the children it starts afterwards) at ``nice``; False if not
    permitted (raising the priority needs root or CAP_SYS_NICE)."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
        return True
    except OSError:
        return False


def set_autogroup_nice(nice: int) -> None:
    """The nice of this process's scheduler autogroup (Linux ``sched_autogroup``; nothing if
    not permitted or not there).  With autogroups a process's nice ranks it only inside its
    session's group; the group's nice ranks it against the other sessions on the machine, so
    a process that leads its own session (``setsid``) sets both.  Safe between fork and exec
    (no Python-level locks)."""
    with contextlib.suppress(OSError):
        with open("/proc/self/autogroup", "w") as f:
            f.write(str(nice))

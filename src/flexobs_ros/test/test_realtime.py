"""flexobs_ros.realtime: SCHED_FIFO for every thread of a node process, GC freeze."""
import os
import subprocess
import sys
import textwrap

import pytest

from flexobs_ros.realtime import freeze_startup_heap, reset_scheduling, set_realtime_priority


def test_zero_is_off_and_bad_priorities_are_refused():
    assert set_realtime_priority(0) == ""
    assert "1..98" in set_realtime_priority(99)
    assert "1..98" in set_realtime_priority(-3)


def test_freeze_moves_the_startup_heap_out_of_the_collector():
    import gc
    try:
        assert freeze_startup_heap() > 1000
        assert gc.get_freeze_count() > 1000
    finally:
        gc.unfreeze()


def test_go_realtime_sets_the_priority_parameter_then_freezes():
    """go_realtime(node): the node's realtime_priority (a bad one: the warning on the node's
    logger, normal scheduler), then the heap frozen."""
    import gc
    from types import SimpleNamespace

    from flexobs_ros.realtime import go_realtime
    warnings = []
    logger = SimpleNamespace(warning=warnings.append)
    try:
        go_realtime(SimpleNamespace(p={"realtime_priority": 0}, get_logger=lambda: logger))
        assert warnings == [] and gc.get_freeze_count() > 1000
        gc.unfreeze()
        go_realtime(SimpleNamespace(p={"realtime_priority": 99}, get_logger=lambda: logger))
        assert len(warnings) == 1 and "normal scheduler" in warnings[0] and "1..98" in warnings[0]
    finally:
        gc.unfreeze()


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux only")
def test_every_thread_and_later_threads_get_fifo_and_workers_can_reset():
    """In a child process (not to change the test runner): threads started before and after
    the call run SCHED_FIFO; reset_scheduling() puts one back on the normal scheduler."""
    code = textwrap.dedent("""
        import os, threading, time
        from flexobs_ros.realtime import reset_scheduling, set_realtime_priority
        ev = threading.Event(); pol = {}
        def worker(name):
            pol[name] = os.sched_getscheduler(0); ev.wait()
        before = threading.Thread(target=worker, args=("before",)); before.start()
        time.sleep(0.05)
        why = set_realtime_priority(10)
        if why:
            print("SKIP", why); raise SystemExit(0)
        pol["before"] = os.sched_getscheduler(before.native_id)
        after = threading.Thread(target=worker, args=("after",)); after.start()
        time.sleep(0.05); ev.set(); before.join(); after.join()
        pol["main"] = os.sched_getscheduler(0)
        reset_scheduling()
        pol["reset"] = os.sched_getscheduler(0)
        print({k: v == os.SCHED_FIFO for k, v in pol.items()})
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    if out.stdout.startswith("SKIP"):
        pytest.skip(out.stdout.strip())
    assert out.stdout.strip() == str({"before": True, "after": True, "main": True, "reset": False})


def test_reset_on_a_normal_process_is_a_no_op():
    reset_scheduling()
    if hasattr(os, "sched_getscheduler"):
        assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_worker_priority_only_on_the_critical_path():
    from flexobs_ros.realtime import worker_priority
    assert worker_priority(40, critical=True) == 41    # above the nodes: nothing delays it
    assert worker_priority(98, critical=True) == 98
    assert worker_priority(40, critical=False) == 0
    assert worker_priority(0, critical=True) == 0

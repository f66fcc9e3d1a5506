"""The Dask engine (issue 19): a 2-worker LocalCluster gives the local engine's numbers run by
run, survives a worker killed mid-run, and leaves no process or port behind; a bad scheduler
address is one line ``flexobs sensitivity: error: ...``, exit 2."""
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest

from flexobs_core.studies.campaigns.engines import DaskEngine, LocalEngine
from flexobs_core.studies.sensitivity import run_campaign

#: a small sensitivity campaign: 2 payload factors x 2 seeds of a 0.8 s motion
KW = dict(factors=[1.0, 2.0], runs=2, duration=0.8, settle=0.1, progress=False)


def _runs(out: Path) -> dict:
    return {p.name: json.loads(p.read_text()) for p in sorted((out / "runs").glob("*.json"))}


def _same_numbers(a: dict, b: dict) -> None:
    """Run by run: same seeds, same outcome, the same eq. 21 statistics and NIS.  The same code
    and seeds on one machine give bit-identical numbers (observed); rtol 1e-9 only allows for
    a BLAS whose kernel choice depends on the process (thread count, alignment)."""
    assert sorted(a) == sorted(b) and len(a) == 4
    for name in a:
        ra, rb = a[name], b[name]
        assert (ra["payload_factor"], ra["run"], ra["seed"], ra["diverged"]) == \
               (rb["payload_factor"], rb["run"], rb["seed"], rb["diverged"]), name
        assert not ra["diverged"]
        assert sorted(ra["eq21"]) == sorted(rb["eq21"])
        for q in ra["eq21"]:
            for s in ("mu", "sigma"):
                assert np.isclose(ra["eq21"][q][s], rb["eq21"][q][s], rtol=1e-9, atol=0), (name, q, s)
        assert np.isclose(ra["nis_mean"], rb["nis_mean"], rtol=1e-9, atol=0), name


def _helper(p: psutil.Process) -> bool:
    """multiprocessing's resource tracker: one per interpreter that ever spawned, it lives as
    long as this process (not the cluster's)."""
    try:
        return "multiprocessing.resource_tracker" in " ".join(p.cmdline())
    except psutil.Error:
        return False


@pytest.fixture(scope="module")
def local_runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    s = run_campaign(out=out, engine=LocalEngine(2), **KW)
    assert s["runs_computed"] == 4 and not s["failed"]
    return _runs(out)


@pytest.fixture(scope="module")
def cluster():
    """One 2-worker LocalCluster (processes on 127.0.0.1) for the module; closed in a finally,
    then checked: its worker and nanny processes gone, its scheduler port free."""
    me = psutil.Process()
    before = {p.pid for p in me.children(recursive=True)}
    eng = DaskEngine(workers=2)
    eng.__enter__()
    seen = {}
    try:
        port = int(eng.cluster.scheduler_address.rsplit(":", 1)[1])
        assert eng.cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        assert len(eng.worker_pids()) == 2
        started = [p for p in me.children(recursive=True) if p.pid not in before]
        seen.update({p.pid: p for p in started})
        eng.seen = seen
        yield eng
    finally:
        eng.__exit__(None, None, None)
    deadline = time.monotonic() + 60   # generous: a loaded machine; only the end state is asserted
    left = []
    for p in list(seen.values()) + [p for p in me.children(recursive=True) if p.pid not in before]:
        if _helper(p):
            continue
        try:
            p.wait(timeout=max(deadline - time.monotonic(), 0.1))
        except psutil.NoSuchProcess:
            pass
        except psutil.TimeoutExpired:
            left.append((p.pid, " ".join(p.cmdline())))
    assert not left, f"processes left behind: {left}"
    with socket.socket() as s:
        # nobody listens on the scheduler's port any more (SO_REUSEADDR: its closed connections
        # may linger in TIME_WAIT; a listening socket would still make the bind fail, on Linux)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
        s.listen()


def test_dask_gives_the_local_numbers_run_by_run(cluster, local_runs, tmp_path):
    s = run_campaign(out=tmp_path, engine=cluster, **KW)
    assert s["engine"] == "dask" and s["workers"] == 2
    assert s["runs_computed"] == 4 and not s["failed"] and s["retried"] == 0
    _same_numbers(local_runs, _runs(tmp_path))
    # --resume from the per-run files: nothing computed again
    again = run_campaign(out=tmp_path, engine=cluster, resume=True, **KW)
    assert again["runs_computed"] == 0
    assert json.dumps(again["cases"], sort_keys=True) == json.dumps(s["cases"], sort_keys=True)


def test_a_worker_killed_mid_run_is_survived(cluster, local_runs, tmp_path):
    killed = {}

    def kill_one(outcome, engine):
        if killed:
            return
        pids = engine.worker_pids()
        # a worker that is running a run of ours right now
        for _ in range(100):
            busy = {w: ks for w, ks in engine.client.processing().items() if ks}
            if busy:
                break
            time.sleep(0.05)
        w, keys = next(iter(busy.items()))
        killed.update(worker=w, pid=pids[w], keys=list(keys))
        os.kill(pids[w], signal.SIGKILL)

    s = run_campaign(out=tmp_path, engine=cluster, on_outcome=kill_one, **KW)
    assert killed["keys"], "no run was in flight when the worker was killed"
    assert s["runs_computed"] == 4 and not s["failed"], s["failed"]
    _same_numbers(local_runs, _runs(tmp_path))
    assert not psutil.pid_exists(killed["pid"]) or \
        psutil.Process(killed["pid"]).status() == psutil.STATUS_ZOMBIE
    # the nanny started a replacement (tracked, so the fixture checks that it is closed too)
    for _ in range(300):
        pids = cluster.worker_pids()
        if len(pids) == 2:
            break
        time.sleep(0.1)
    assert killed["pid"] not in pids.values()
    for p in psutil.Process().children(recursive=True):
        cluster.seen.setdefault(p.pid, p)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("addr", [f"tcp://127.0.0.1:{_free_port()}", "tcp://no host here:x"])
def test_bad_scheduler_address_is_one_line_exit_2(addr, tmp_path):
    r = subprocess.run([sys.executable, "-m", "flexobs_core.studies.cli", "sensitivity", "--engine", "dask",
                        "--scheduler", addr, "--connect-timeout", "3", "--runs", "2", "--payload-factors", "1",
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and lines[0].startswith("flexobs sensitivity: error: cannot use the Dask scheduler at "), \
        r.stderr
    assert not list((tmp_path / "o" / "runs").glob("*.json"))


def test_a_raising_run_is_a_failed_run_not_a_failed_campaign(cluster):
    from flexobs_core.studies.sensitivity import run_one
    bad = ("broken.yaml", "0123456789abcdef", {"name": "broken"})   # a mechanism without links
    good = (1.0, 0, 0, None, 0.5, 0.1)
    got = {o.key: o for o in cluster.run(run_one, [("bad", (1.0, 0, 0, bad, 0.5, 0.1)), ("good", good)])}
    assert got["bad"].result is None and got["bad"].error.startswith("MechanismError: broken.yaml"), got["bad"]
    assert got["bad"].attempts == 1                      # not retried: it would fail the same way
    assert got["good"].error is None and not got["good"].result["diverged"]

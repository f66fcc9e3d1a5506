"""The demos' process tools: node processes in their own process groups (killed with the demo),
their priorities, the ROS domain, the Fast DDS profile, what a node's log says (ready,
tracebacks), CPU per process group.  Shared by :mod:`flexobs_bringup.demo` and
:mod:`flexobs_bringup.closed_loop` (neither imports the other's internals).
"""
from __future__ import annotations

import contextlib
import ctypes
import importlib.util
import os
import signal
import subprocess
import sys
from pathlib import Path

from flexobs_ros.dds import deep_queue_wanted, write_deep_queue_profile
from flexobs_ros.realtime import set_autogroup_nice, set_nice

_PR_SET_PDEATHSIG = 1


def dds_profile(log_dir: Path) -> str | None:
    """Path of the deep-queue Fast DDS profile (flexobs_ros.dds, written into the log dir) for
    the receiving participants (the estimator, the monitor), unless the user has a profile or
    another RMW."""
    if not deep_queue_wanted():
        return None
    return write_deep_queue_profile(log_dir / "fastdds_deep_shm.xml")


#: the nice of every node's scheduler autogroup (set by the demo before it starts them)
NICE = {"value": 0}


def _child_setup():  # runs in the child between fork and exec: no Python-level locks
    os.setsid()
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    if NICE["value"]:
        # each node is its own session, so its own scheduler autogroup (Linux
        # sched_autogroup): there a process's nice only ranks it inside the group; the
        # group's own nice ranks it against the other sessions on the machine
        set_autogroup_nice(NICE["value"])


def raise_priority(nice: int) -> bool:
    """Run this process (and so the children) at ``nice``; False if not permitted."""
    return True if not nice else set_nice(nice)


class Proc:
    """A node process in its own process group, output to a log file."""

    def __init__(self, name: str, cmd: list[str], log_dir: Path, env: dict):
        self.name, self.cmd = name, cmd
        self.log = log_dir / f"{name}.log"
        self._f = open(self.log, "wb")  # noqa: SIM115 - closed in stop()
        self.p = subprocess.Popen(cmd, stdout=self._f, stderr=subprocess.STDOUT, env=env,
                                  stdin=subprocess.DEVNULL, preexec_fn=_child_setup)
        self.died_early: int | None = None

    def alive(self) -> bool:
        return self.p.poll() is None

    def stop(self, sigint_timeout: float = 10.0) -> int:
        if self.p.poll() is None:
            for sig, wait in ((signal.SIGINT, sigint_timeout), (signal.SIGTERM, 5.0),
                              (signal.SIGKILL, 5.0)):
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.p.pid, sig)
                try:
                    self.p.wait(wait)
                    break
                except subprocess.TimeoutExpired:
                    continue
        # whatever is left in the group (e.g. the plant's simulation process)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.p.pid, signal.SIGKILL)
        self._f.close()
        return self.p.returncode

    def text(self) -> str:
        try:
            return self.log.read_text(errors="replace")
        except OSError:
            return ""


#: the demo's own domains when none is given: two users' demos on one host never cross (#14)
PRIVATE_DOMAINS = range(100, 233)   # 0..232 is Fast DDS's port range; 0 (the default) avoided


def choose_domain(arg: int | None, env=None) -> tuple[int, str]:
    """The demo's ROS_DOMAIN_ID and where it came from: ``--domain-id``, else the caller's
    ``ROS_DOMAIN_ID`` (to join a domain on purpose, e.g. with RViz), else a random private
    one from :data:`PRIVATE_DOMAINS`.  ValueError on a bad value."""
    env = os.environ if env is None else env
    if arg is not None:
        d, how = arg, "--domain-id"
    elif env.get("ROS_DOMAIN_ID", "").strip():
        try:
            d, how = int(env["ROS_DOMAIN_ID"]), "ROS_DOMAIN_ID"
        except ValueError:
            raise ValueError(f"ROS_DOMAIN_ID must be an integer, got {env['ROS_DOMAIN_ID']!r}") from None
    else:
        import random
        return random.SystemRandom().choice(PRIVATE_DOMAINS), "private"
    if not 0 <= d <= 232:
        raise ValueError(f"{how} must be in 0..232 (Fast DDS port range), got {d}")
    return d, how


def announce_domain(prog: str, domain: int, how: str) -> None:
    if how == "private":
        print(f"{prog}: ROS domain {domain} (private to this demo; to watch it from another "
              f"terminal: ROS_DOMAIN_ID={domain}, or choose one with --domain-id)",
              file=sys.stderr, flush=True)


READY_MARK = {"plant": "plant ready", "estimator": "estimator ready", "controller": "controller ready"}


def kernels_stale() -> list[str]:
    """The numba kernel modules whose compiled cache is missing or older than their source
    (then the nodes compile them at start: ``./flexobs setup`` does it ahead, issue #13)."""
    from flexobs_estimator.precompile import KERNEL_MODULES
    spec = importlib.util.find_spec("flexobs_core.kernels")
    if spec is None or not spec.origin:
        return []
    root = Path(spec.origin).resolve().parent
    stale = []
    for mod in KERNEL_MODULES:
        src = root / f"{mod}.py"
        idx = list((root / "__pycache__").glob(f"{mod}.*.nbi"))
        if src.is_file() and (not idx or min(f.stat().st_mtime for f in idx) < src.stat().st_mtime):
            stale.append(mod)
    return stale


def waiting_line(procs: dict, elapsed: float) -> str | None:
    """'waiting for plant, estimator (12 s)': the started nodes that have not said ready."""
    waiting = [n for n, p in procs.items() if n in READY_MARK and READY_MARK[n] not in p.text()]
    return f"waiting for {', '.join(waiting)} ({elapsed:.0f} s)" if waiting else None


def group_cpu_s(pgid: int) -> float:
    """CPU time [s] (user + system) of every live process of process group ``pgid`` (/proc),
    with that of their children that exited and were waited for (cutime, cstime): the plant's
    simulation worker ends before the plant, and its CPU must not vanish from the sum."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid:        # fields after "(comm)": state ppid pgrp ...
            total += sum(int(f) for f in fields[11:15])   # utime stime cutime cstime
    return total / tick




def self_cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def tracebacks(text: str) -> list[str]:
    lines = text.splitlines()
    return [" | ".join(lines[i:i + 6]) for i, ln in enumerate(lines) if ln.startswith("Traceback")]

"""The command-line options and run set-up both demos share (``./flexobs demo`` and
``./flexobs demo --closed-loop``): parameter files, node logs, start-up timeout, ROS domain,
priorities, and the environment the node processes get.  One place, so the two demos cannot
drift apart in what ``--nice`` or ``--domain-id`` mean.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from . import processes
from .processes import announce_domain, choose_domain, raise_priority

#: the BLAS/numba thread variables a node gets as 1: small matrices, 2 cores to share
SINGLE_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


def add_run_options(ap: argparse.ArgumentParser, *, log_default: str, startup_help: str,
                    nice_help: str, realtime_help: str) -> None:
    """--json, --plant-params, --estimator-params, --log-dir, --startup-timeout, --domain-id,
    --nice, --realtime-priority (the texts that differ between the demos are arguments)."""
    ap.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    ap.add_argument("--plant-params", type=Path, help="plant parameter file (default: shipped)")
    ap.add_argument("--estimator-params", type=Path, help="estimator parameter file (default: shipped)")
    ap.add_argument("--log-dir", type=Path, help=f"node logs (default {log_default})")
    ap.add_argument("--startup-timeout", type=float, default=180.0, help=startup_help)
    ap.add_argument("--domain-id", type=int, help="ROS_DOMAIN_ID for the nodes and the monitor "
                    "(default: $ROS_DOMAIN_ID if set, else a random private one in 100..232)")
    ap.add_argument("--nice", type=int, default=-10, help=nice_help)
    ap.add_argument("--realtime-priority", type=int, default=40, help=realtime_help)


def check_run_options(ap: argparse.ArgumentParser, a: argparse.Namespace) -> None:
    """Range checks of the shared options (argparse errors, exit 2)."""
    if not 0 <= a.realtime_priority <= 98:
        ap.error("--realtime-priority must be in 0..98")
    if not (-20 <= a.nice <= 19):
        ap.error("--nice must be in -20..19")


def prepare_run(ap: argparse.ArgumentParser, a: argparse.Namespace, prog: str,
                log_stamp: str = "%Y%m%d-%H%M%S") -> dict:
    """Create the log dir (``a.log_dir`` set if it was not), choose and announce the ROS domain,
    raise this process's priority (``--nice``; its children inherit it).  Returns the nodes'
    environment (unbuffered, single-threaded BLAS, ROS_DOMAIN_ID)."""
    check_run_options(ap, a)
    if a.log_dir is None:
        base = Path(os.environ.get("ROS_LOG_DIR", "log/ros")).parent
        a.log_dir = base / "demo" / time.strftime(log_stamp)
    a.log_dir.mkdir(parents=True, exist_ok=True)
    try:
        domain, how = choose_domain(a.domain_id)
    except ValueError as e:
        ap.error(str(e))
    env = dict(os.environ, PYTHONUNBUFFERED="1", RCUTILS_COLORIZED_OUTPUT="0")
    for v in SINGLE_THREAD_VARS:
        env.setdefault(v, "1")
    env["ROS_DOMAIN_ID"] = os.environ["ROS_DOMAIN_ID"] = str(domain)
    announce_domain(prog, domain, how)
    processes.NICE["value"] = a.nice   # children: their autogroup's nice (and this process's, inherited)
    if a.nice and not raise_priority(a.nice):
        print(f"{prog}: warning: cannot set nice {a.nice} (no permission): running at normal priority",
              file=sys.stderr)
    return env

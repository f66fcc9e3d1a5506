"""Bringup (``./flexobs demo``): plant + estimator nodes as processes, a monitor, a summary.

There is no ``launch`` here: this script starts ``flexobs_estimator.estimator_node`` and
``flexobs_plant.plant_node`` (and, with ``--record DIR``, ``flexobs_estimator.bagtools record``)
as child processes with their parameter files, each in its own process group and killed if
this script dies.  The plant starts its clock only once the estimator and the monitor (this
process) are subscribed.  After ``--duration`` seconds of plant samples it stops the plant,
then the estimator, with SIGINT (then SIGTERM, SIGKILL after timeouts), and reports.  A plant
whose own ``duration`` parameter runs out first (it exits with status 0) ends the run the same
way (``plant_finished``: true), not as a failure.  Before stopping the estimator it waits for
the estimator's estimate of the plant's last sample (a lagging estimator's queue is delivered,
up to 30 s).  The summary:

- ``rates_hz``: receive rate of every topic at the monitor;
- ``latency_ms``: {median, p99, max} of the estimator's publication latency (EstimatorStatus
  ``latency_ms``: publication time of /flexobs/state minus the measurement stamp);
  ``receive_latency_ms``: the same at the monitor, one more DDS hop;
- ``rms_error``: estimate against /flexobs/truth joined by stamp, over the whole run, the keys of
  ``./flexobs study`` (q1, q1_dot, ..., tip_x, tip_x_dot, tip_y, tip_y_dot, tip_position);
- ``samples_published`` (truth stamps received from the first estimate's stamp on),
  ``samples_estimated`` (of those, estimated), ``dropped`` (the difference);
  ``samples_before_first_estimate`` (published before it: start-up, e.g. while the estimator's
  DDS readers had not matched the plant's writers yet, which a loaded machine can take ~1 s for);
- ``converged`` (the estimator's diagnostics said so at least once), ``nodes`` (exit codes,
  log files, tracebacks found in the logs);
- ``monitor_overflow``: messages the monitor could not keep (0 expected).

The monitor (:mod:`flexobs_bringup.monitor`) keeps bounded memory for any duration:
running sums, stamp joins of a few seconds, histograms.

Exit status: 0 on success; 1 if a node died or exited non-zero, a log holds a traceback, the
estimator never converged or estimated nothing; 2 on bad arguments; 130 on Ctrl-C.
"""
from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

from flexobs_estimator.paths import shipped_config

from . import processes
from .monitor import DIGEST_S, JOINT_ANGLES, STATE, Monitor, stamp_ns
from .options import add_run_options, check_run_options, prepare_run
from .processes import (
    Proc,
    dds_profile,
    group_cpu_s,
    self_cpu_s,
    tracebacks,
    waiting_line,
)

DRAIN_MAX_S = 30.0     # the longest the bringup waits for a lagging estimator's queue
DRAIN_QUIET_S = 1.0    # ... or until no estimate came for this long


def drain_estimator(ex, mon) -> float:
    """After the plant stopped: spin until the estimator has published its estimate of the
    plant's last sample (its input queue is done), or no estimate came for DRAIN_QUIET_S (the
    last samples dropped), at most DRAIN_MAX_S.  An estimator that fell behind on a loaded
    machine (seen in CI: 1.2 s behind after a 3 s run) thus still delivers every sample it
    queued instead of being stopped half-way.  Returns the seconds waited."""
    t0 = time.monotonic()
    target = mon.newest_stamp(JOINT_ANGLES)
    last = (mon.seen[STATE], t0)
    while time.monotonic() - t0 < DRAIN_MAX_S and time.monotonic() - last[1] < DRAIN_QUIET_S:
        newest = mon.newest_stamp(STATE)
        if target is not None and newest is not None and newest >= target:
            break
        ex.spin_once(timeout_sec=0.01)
        if mon.seen[STATE] != last[0]:
            last = (mon.seen[STATE], time.monotonic())
    return time.monotonic() - t0


def _print_summary(res: dict, out) -> None:
    p = lambda *a: print(*a, file=out)  # noqa: E731
    p(f"flexobs demo: {res['duration_s']:.1f} s, filter {res.get('filter_type', '?')}, "
      f"payload x{res['payload_factor']}")
    p("  rates [Hz]:")
    for t, r in res["rates_hz"].items():
        p(f"    {t:28s} {r:7.1f}")
    lat = res["latency_ms"]
    p(f"  latency stamp->estimate published [ms]: median {lat['median']:.3f}  p99 {lat['p99']:.3f}  "
      f"max {lat['max']:.3f}")
    p(f"  samples: published {res['samples_published']}, estimated {res['samples_estimated']}, "
      f"dropped {res['dropped']}")
    if res["rms_error"]:
        p("  RMS error vs truth: " + ", ".join(f"{k} {v:.3g}" for k, v in res["rms_error"].items()))
    p(f"  converged: {res['converged']}   diverged: {res['diverged']}")
    if res.get("cpu_percent"):
        p("  CPU [% of a core]: " + ", ".join(f"{k} {v:.0f}" for k, v in res["cpu_percent"].items()))
    for n, d in res["nodes"].items():
        p(f"  node {n}: exit {d['exit_code']}{' (died early)' if d['died_early'] else ''}, "
          f"{len(d['tracebacks'])} traceback(s), log {d['log']}")
    if res["errors"]:
        p("  FAILED: " + "; ".join(res["errors"]))


def main(argv=None) -> int:
    # issue 9: `demo --closed-loop` is the controller package's closed-loop demo
    args = sys.argv[1:] if argv is None else list(argv)
    if "--closed-loop" in args:
        from .closed_loop import main as closed_loop_main
        return closed_loop_main([x for x in args if x != "--closed-loop"])
    ap = argparse.ArgumentParser(prog="flexobs demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--closed-loop", action="store_true",
                    help="plant + estimator + controller, then open loop: see "
                    "flexobs_bringup.closed_loop (its own options)")
    ap.add_argument("--duration", type=float, default=10.0, help="seconds of plant samples (default 10)")
    ap.add_argument("--payload-factor", type=float, default=None,
                    help="payload mass factor of the plant (model mismatch; default: the plant "
                    "parameter file's, 1)")
    ap.add_argument("--mechanism", type=Path, metavar="FILE",
                    help="mechanism YAML for the plant and the estimator (default: each parameter "
                    "file's, the six-bar); its motion drives the plant")
    ap.add_argument("--sensor-profile", metavar="NAME|FILE", default=None,
                    help="the plant's sensor profile (aligned, drivers, jitter, dropouts, slow_strain, or a "
                    "YAML file: docs/sensor_profiles.md); default: the plant parameter file's, aligned")
    ap.add_argument("--record", metavar="DIR", help="also record the topics to a bag in DIR")
    ap.add_argument("--filter", choices=("reduced", "full"), help="override the estimator's filter")
    add_run_options(ap, log_default="log/demo/<time> or a temp dir",
                    startup_help="seconds to wait for the first estimate (default 180)",
                    nice_help="CPU priority (nice) of the nodes and the monitor, as a real-time setup "
                    "would give them on a shared machine (default -10; 0 = unchanged; needs "
                    "CAP_SYS_NICE, else ignored with a warning)",
                    realtime_help="SCHED_FIFO priority of the plant's and the estimator's threads, the "
                    "nodes' realtime_priority parameter (default 40, as a real-time setup; 0 = "
                    "normal scheduler; needs CAP_SYS_NICE, else the nodes warn and run normally)")
    ap.add_argument("--extra-subscribers", type=int, default=0,
                    help="subscribers started outside the demo (e.g. a recorder) that the plant "
                    "also waits for on each measurement topic before its clock starts")
    ap.add_argument("--markers", action="store_true",
                    help="also start the marker node (flexobs_estimator.marker_node): the deformed "
                    "mechanism on /flexobs/markers for RViz / Foxglove, config/markers.yaml, then the "
                    "estimator's parameter file and --mechanism (the estimator's mechanism and frame_id)")
    a = ap.parse_args(argv)
    check_run_options(ap, a)
    if a.extra_subscribers < 0:
        ap.error("--extra-subscribers must be >= 0")
    if not (a.duration > 0 and math.isfinite(a.duration)):
        ap.error("--duration must be > 0")
    if a.payload_factor is not None and not (a.payload_factor >= 0 and math.isfinite(a.payload_factor)):
        ap.error("--payload-factor must be >= 0")
    if a.record and importlib.util.find_spec("flexobs_estimator.bagtools") is None:
        print("flexobs demo: recording not available (flexobs_estimator.bagtools missing)",
              file=sys.stderr)
        return 2
    plant_yaml = a.plant_params or shipped_config("flexobs_plant", "plant.yaml")
    est_yaml = a.estimator_params or shipped_config("flexobs_estimator", "estimator.yaml")
    for f in (plant_yaml, est_yaml, *([a.mechanism] if a.mechanism else [])):
        if not Path(f).is_file():
            ap.error(f"file not found: {f}")
    if a.mechanism:
        try:   # a bad file is one line here, not a node's traceback
            from flexobs_core.model.mechanism import load_mechanism
            load_mechanism(a.mechanism)
        except (OSError, ValueError) as e:
            ap.error(f"--mechanism {a.mechanism}: {e}")
    if a.sensor_profile:
        try:   # a bad profile is one line here, not a node's error
            from flexobs_core.simulation.sensor_profile import load_sensor_profile
            prof = load_sensor_profile(a.sensor_profile)
        except (OSError, ValueError) as e:
            ap.error(f"--sensor-profile: {e}")
        a.sensor_profile = str(Path(prof.source).resolve())   # a path, whatever the plant's cwd
    env = prepare_run(ap, a, "flexobs demo")
    stop = {"sig": None}

    def on_signal(sig, _frame):
        stop["sig"] = sig
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    stale = processes.kernels_stale()
    if stale:
        print(f"flexobs demo: compiling the kernels {', '.join(stale)} in the nodes (first run after "
              "a change only, ~1.5-3 min on 2 cores; `./flexobs setup` compiles them ahead)",
              file=sys.stderr, flush=True)
    profile = dds_profile(a.log_dir)
    est_env = dict(env, FASTRTPS_DEFAULT_PROFILES_FILE=profile) if profile else env
    py = sys.executable
    n_subs = 2 + (1 if a.record else 0) + a.extra_subscribers
    est_cmd = [py, "-m", "flexobs_estimator.estimator_node", "--ros-args", "--params-file", str(est_yaml)]
    if a.filter:
        est_cmd += ["-p", f"filter:={a.filter}"]
    mech = ["-p", f"mechanism:={a.mechanism.resolve()}"] if a.mechanism else []
    est_cmd += mech
    rt = ["-p", f"realtime_priority:={a.realtime_priority}"]
    est_cmd += rt
    plant_cmd = [py, "-m", "flexobs_plant.plant_node", "--ros-args", "--params-file", str(plant_yaml),
                 *(["-p", f"payload_factor:={float(a.payload_factor)}"] if a.payload_factor is not None else []),
                 *mech, *(["-p", f"sensor_profile:={a.sensor_profile}"] if a.sensor_profile else []),
                 "-p", f"wait_for_subscribers:={n_subs}",
                 "-p", f"wait_timeout:={float(a.startup_timeout)}", *rt]
    procs: dict[str, Proc] = {}
    errors: list[str] = []
    t_first = t_end = None
    plant_done = False
    cpu0: dict = {}
    cpu_seen: dict = {}     # the newest CPU reading of each process group (kept once it exited)
    cpu_pct: dict = {}
    rclpy = None
    ctx = None
    try:
        # children first (fork before this process has DDS threads), then the monitor
        procs["estimator"] = Proc("estimator", est_cmd, a.log_dir, est_env)
        if a.record:
            # real-time like the nodes it records, else they starve it (it loses samples)
            rec_env = dict(env, FLEXOBS_RECORD_RTPRIO=str(a.realtime_priority))
            procs["recorder"] = Proc("recorder", [py, "-m", "flexobs_estimator.bagtools", "record",
                                                  "-o", str(a.record)], a.log_dir, rec_env)
        if a.markers:   # issue 18; the estimator's file and --mechanism after: its mechanism, frame
            procs["markers"] = Proc("markers", [
                py, "-m", "flexobs_estimator.marker_node", "--ros-args", "--params-file",
                str(shipped_config("flexobs_estimator", "markers.yaml")), "--params-file", str(est_yaml), *mech],
                a.log_dir, env)
        procs["plant"] = Proc("plant", plant_cmd, a.log_dir, env)
        print("flexobs demo: started " + ", ".join(f"{n} (pid {p.p.pid})" for n, p in procs.items())
              + f"; logs in {a.log_dir}", file=sys.stderr, flush=True)
        if profile:
            os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = profile   # the monitor's participant
        import rclpy as _rclpy
        from rclpy.signals import SignalHandlerOptions
        rclpy = _rclpy
        ctx = rclpy.Context()
        rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node("flexobs_demo_monitor", context=ctx)
        from rclpy.executors import SingleThreadedExecutor
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        mon = Monitor(node)
        t0 = time.monotonic()
        t_said = t_digest = t0
        phase = "startup"
        while stop["sig"] is None:
            ex.spin_once(timeout_sec=0.02)
            now = time.monotonic()
            dead = [n for n, p in procs.items() if not p.alive()]
            if dead == ["plant"] and procs["plant"].p.returncode == 0 and phase == "run":
                # the plant's own `duration` parameter ran out: the run's end, not a failure
                plant_done = True
                break
            if dead:
                for n in dead:
                    procs[n].died_early = procs[n].p.returncode
                errors.append(f"node(s) exited during the run: {', '.join(dead)}")
                break
            if now - t_digest > DIGEST_S:    # bounded memory: fold the queues in as we go
                t_digest = now
                mon.digest()
                if phase == "run":
                    cpu_seen.update({n: group_cpu_s(p.p.pid) for n, p in procs.items() if p.alive()})
            if phase == "startup":
                if mon.estimates_seen():
                    phase, t_first = "run", now
                    t_end = now + a.duration
                    print(f"flexobs demo: running ({a.duration:g} s)", file=sys.stderr, flush=True)
                    cpu0 = {n: group_cpu_s(p.p.pid) for n, p in procs.items()}
                    cpu0["monitor"] = self_cpu_s()
                    first_ns = min((q[0][1] for q in mon.queue.values() if q), default=time.time_ns())
                    mon.window[0] = first_ns
                    mon.start_stamp = stamp_ns(mon.queue[STATE][0][0])
                elif now - t0 > a.startup_timeout:
                    errors.append(f"no estimate within --startup-timeout {a.startup_timeout:g} s")
                    break
                elif now - t_said > 5.0:   # never silent for long: say what it waits for
                    t_said = now
                    line = waiting_line(procs, now - t0)
                    if line:
                        print(f"flexobs demo: {line}", file=sys.stderr, flush=True)
            elif now >= t_end:
                break
        if stop["sig"] is not None:
            errors.append("interrupted")
        # stop the plant first, let the estimator finish its queue, then the rest
        last_ns = time.time_ns()
        mon.window[1] = last_ns
        if t_first is not None:
            span = time.monotonic() - t_first
            cpu = {n: group_cpu_s(p.p.pid) if p.alive() else cpu_seen.get(n, cpu0.get(n, 0.0))
                   for n, p in procs.items()}
            cpu["monitor"] = self_cpu_s()
            cpu_pct = {n: 100.0 * (cpu[n] - cpu0.get(n, 0.0)) / span for n in cpu}
        for name in ("plant", "estimator", "recorder"):
            if name in procs:
                if name == "estimator":
                    drain_estimator(ex, mon)
                procs[name].stop()
        for _ in range(10):
            ex.spin_once(timeout_sec=0.01)
    finally:
        for p in procs.values():
            if p.p.returncode is None:
                p.stop(sigint_timeout=3.0)
        if ctx is not None:
            with contextlib.suppress(Exception):
                mon.pump.stop()
            with contextlib.suppress(Exception):
                node.destroy_node()
            rclpy.try_shutdown(context=ctx)

    res: dict = {"duration_s": 0.0, "payload_factor": 1.0 if a.payload_factor is None else a.payload_factor}
    if t_first is not None:
        res.update(mon.results())
        res["duration_s"] = (last_ns - first_ns) * 1e-9
        res["filter_type"] = res["estimator_diagnostics"].get("filter_type", "?")
        res["cpu_percent"] = cpu_pct   # of one core, per process group, over the run
    else:
        res.update({"rates_hz": {}, "latency_ms": {"median": math.nan, "p99": math.nan, "max": math.nan},
                    "rms_error": {}, "samples_published": 0, "samples_estimated": 0, "dropped": 0,
                    "converged": False, "diverged": False})
    res["plant_finished"] = plant_done   # the plant's own duration ended the run
    res["nodes"] = {}
    for n, p in procs.items():
        tb = tracebacks(p.text())
        res["nodes"][n] = {"exit_code": p.p.returncode, "died_early": p.died_early is not None,
                           "log": str(p.log), "tracebacks": tb}
        if p.p.returncode not in (0, None) and p.died_early is None:
            errors.append(f"{n} exited with {p.p.returncode}")
        if tb:
            errors.append(f"traceback in the {n} log")
    if t_first is not None:
        if not res["samples_estimated"]:
            errors.append("no sample estimated")
        if not res["converged"]:
            errors.append("the estimator never converged")
        if res["diverged"]:
            errors.append("the estimator diverged")
    # the nodes' own counts (whole run, from their exit lines): a cross-check of the monitor's
    import re
    for n, pat, key in (("plant", r"published (\d+) samples", "plant_reported_published"),
                        ("estimator", r"estimated (\d+) samples", "estimator_reported_estimated")):
        m = re.findall(pat, procs[n].text()) if n in procs else []
        res[key] = int(m[-1]) if m else None
    res["errors"] = errors
    res["log_dir"] = str(a.log_dir)
    if a.json:
        print(json.dumps(res, indent=2, default=float))
        _print_summary(res, sys.stderr)
    else:
        _print_summary(res, sys.stdout)
    if stop["sig"] is not None:
        return 130
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())

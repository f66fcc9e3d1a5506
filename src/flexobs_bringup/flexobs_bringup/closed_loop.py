"""Closed-loop demo (``./flexobs demo --closed-loop``): plant + estimator + controller over ROS 2,
then the same motion open loop (plant + estimator), and both reported.

Closed loop: the plant runs with ``input_mode: external`` (torques from
/flexobs/torque_commands), the estimator filters its measurements, the controller
(:mod:`flexobs_controller.controller_node`) commands the motors from the estimate.  Open loop:
the plant applies the rigid computed torques of the same semicircle itself
(``input_mode: reference``).  Each run lasts ``--motion`` + ``--settle`` seconds of plant
samples (the plant stops itself); the plant's clock starts only once the estimator, the
controller (closed loop) and this monitor are up.  Metrics from the plant's ground truth
(/flexobs/truth, /flexobs/truth/tip_pose) against the path, as
:func:`flexobs_core.control.tracking.tracking_metrics`:

- ``tip_tracking_rms_m``: RMS of |tip - path(t)| over the run;
- ``tip_residual_vibration_rms_m``: RMS of the tip elastic displacement (mean removed) over the
  last second (the settle time after the motion).

Output: a summary (or ``--json``: keys ``open_loop``, ``closed_loop`` each with those two and
more, ``residual_reduction_percent``, ``tracking_ratio``, ``png``), a PNG of both runs.
Exit status 0 if both runs completed (whatever the numbers), 1 if a node failed, 2 on bad
arguments, 130 on Ctrl-C.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from flexobs_estimator.paths import shipped_config
from flexobs_ros import interface as ifc

# the live demos' process tools and real-time set-up (nice, DDS queues)
from .options import add_run_options, prepare_run
from .processes import (
    Proc,
    dds_profile,
    tracebacks,
    waiting_line,
)


class Recorder:
    """Monitor: truth, tip pose, estimates and commands, taken raw by a subscription pump
    (the rclpy executor cannot keep up with 500 Hz x several topics here) and decoded after."""

    TRUTH, TIP, STATE = (ifc.DEFAULT[t] for t in (ifc.TRUTH, ifc.TRUTH_TIP_POSE, ifc.STATE))
    TOPICS = {ifc.DEFAULT[t]: ifc.TYPES[t].replace("/", ".") for t in (ifc.TRUTH, ifc.TRUTH_TIP_POSE, ifc.STATE)}

    def __init__(self, node):
        import importlib

        from std_msgs.msg import Float64MultiArray

        from flexobs_estimator.pump import SubscriptionPump
        self.node = node
        self._types = {t: getattr(importlib.import_module(p.rsplit(".", 1)[0]), p.rsplit(".", 1)[1])
                       for t, p in self.TOPICS.items()}
        rel = ifc.reliable(1000)
        self.raw: dict[str, list] = {t: [] for t in self.TOPICS}
        self.cmds: list[tuple[int, bytes]] = []
        self.pump = SubscriptionPump(node)
        for t, ty in self._types.items():
            self.pump.create_subscription(ty, t, self.raw[t].append, rel, raw=True)
        self.pump.create_subscription(Float64MultiArray, ifc.DEFAULT[ifc.TORQUE_COMMANDS],
                                      lambda b: self.cmds.append((time.monotonic_ns(), b)), rel, raw=True)
        self._measurement_subs = False

    def subscribe_measurements(self):
        """Counted by the plant's wait_for_subscribers: subscribe when the rest is ready.
        (Raw, no-op callbacks in the executor's group: they only need to exist.)"""
        from sensor_msgs.msg import JointState

        from flexobs_msgs.msg import CurvatureArray
        be = ifc.best_effort(1)
        for t, ty in ((ifc.JOINT_ANGLES, JointState), (ifc.CURVATURES, CurvatureArray),
                      (ifc.MEASURED_TORQUES, JointState)):
            t = ifc.DEFAULT[t]
            # in the pump's group (never executed) but not pumped: they only need to exist
            self.node.create_subscription(ty, t, lambda b: None, be, raw=True,
                                          callback_group=self.pump.group)
        self._measurement_subs = True

    def start(self):
        self.pump.start()

    def stop(self):
        self.pump.stop()

    def decode(self):
        from rclpy.serialization import deserialize_message
        from std_msgs.msg import Float64MultiArray

        from flexobs_ros.interface import command_stamp

        def ns(h):
            return h.stamp.sec * 1_000_000_000 + h.stamp.nanosec
        dec = {t: [deserialize_message(b, self._types[t]) for b in self.raw[t]] for t in self.TOPICS}
        self.truth = {ns(m.header): (list(m.q), list(m.tip_elastic)) for m in dec[self.TRUTH]}
        self.tip = {ns(m.header): (m.pose.position.x, m.pose.position.y) for m in dec[self.TIP]}
        self.est = {ns(m.header): (list(m.q), list(m.tip_elastic)) for m in dec[self.STATE]}
        msgs = [(t, deserialize_message(b, Float64MultiArray)) for t, b in self.cmds]
        # (time, data, the stamp of the sample it answers: from its label; None for the
        # watchdog's NaN, which answer no sample)
        self.commands = [(t, list(m.data), command_stamp(m)) for t, m in msgs]


def analyse(rec: Recorder, ref, window: float = 1.0, run_in: float = 0.0) -> dict:
    """Metrics of one run from the truth, against the path (t = stamp - first stamp - run_in;
    the run-in's samples, at rest before the motion, are only checked: ``run_in_max_motion_m``,
    how far the tip moved from its start)."""
    from flexobs_core.control.tracking import tracking_metrics
    stamps = sorted(set(rec.truth) & set(rec.tip))
    if len(stamps) < 10:
        return {"samples": len(stamps)}
    s0 = stamps[0]
    extra = {}
    if run_in > 0:
        before = [s for s in stamps if (s - s0) * 1e-9 < run_in - 1e-6]
        start = np.array(rec.tip[s0])
        extra["run_in_max_motion_m"] = float(max(np.linalg.norm(np.array(rec.tip[s]) - start)
                                                 for s in before)) if before else 0.0
        stamps = stamps[len(before):]
        s0 += int(round(run_in * 1e9))
        if len(stamps) < 10:
            return {"samples": len(stamps), **extra}
    t = np.array([(s - s0) * 1e-9 for s in stamps])
    tip = np.array([rec.tip[s] for s in stamps])
    el = np.array([rec.truth[s][1] for s in stamps])
    path = np.array([ref.tip(x) for x in t])
    out = tracking_metrics(t, tip, path, el, window=window)
    est = [s for s in stamps if s in rec.est]
    out.update({"samples": len(stamps), "samples_estimated": len(est),
                "duration_s": float(t[-1]), **extra})
    if est:
        e = np.array([np.array(rec.est[s][1]) - np.array(rec.truth[s][1]) for s in est])
        out["estimate_tip_elastic_rms_error_m"] = float(np.sqrt(np.mean(np.sum(e**2, axis=1))))
    out["_series"] = {"t": t, "tip": tip, "path": path, "tip_elastic": el}
    return out


def run_once(name: str, closed: bool, a, env: dict, log_dir: Path) -> dict:
    """One run: estimator (+ controller) + plant as processes, this process records."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    py = sys.executable
    # closed loop in wall-clock time: the motion starts run_in after the first estimate (the
    # controller's start_delay), the plant's clock runs that much longer, the metrics start there
    run_in = a.run_in if closed and a.pacing == "wallclock" else 0.0
    dur = run_in + a.motion + a.settle
    # the controller needs no covariance: 400 doubles less to serialise per sample, for
    # the estimator and the controller (the closed loop is on the critical path)
    est_params = a.closed_estimator_params if closed else a.estimator_params
    est_cmd = [py, "-m", "flexobs_estimator.estimator_node", "--ros-args",
               "--params-file", str(est_params), "-p", "publish_covariance:=false"]
    lockstep = closed and a.pacing == "lockstep"
    plant_cmd = [py, "-m", "flexobs_plant.plant_node", "--ros-args", "--params-file", str(a.plant_params),
                 "-p", f"input_mode:={'external' if closed else 'reference'}",
                 "-p", f"pacing:={'lockstep' if lockstep else 'wallclock'}",
                 "-p", f"motion_duration:={float(a.motion)}", "-p", f"duration:={float(dur)}",
                 "-p", f"seed:={int(a.seed)}", "-p", "end_mode:=hold",
                 *(["-p", f"payload_factor:={float(a.payload_factor)}"] if a.payload_factor is not None else []),
                 "-p", "wait_for_subscribers:=2", "-p", f"wait_timeout:={float(a.startup_timeout)}"]
    ctl_cmd = [py, "-m", "flexobs_controller.controller_node", "--ros-args",
               "--params-file", str(a.controller_params), "-p", f"motion_duration:={float(a.motion)}",
               "-p", f"nominal_settle:={float(a.settle)}", "-p", f"start_delay:={float(run_in)}",
               "-p", f"estimator_params_file:={est_params}"]
    rt = ["-p", f"realtime_priority:={int(a.realtime_priority)}"]   # every node, both runs
    est_cmd, plant_cmd, ctl_cmd = est_cmd + rt, plant_cmd + rt, ctl_cmd + rt
    if lockstep:   # stamps are simulated time, not the clock: exactly one sample of latency; the
        # watchdog stays on, at a timeout longer than a loaded machine's pauses of the loop
        ctl_cmd += ["-p", "fixed_latency_samples:=1", "-p", "max_estimate_age:=0.0",
                    "-p", f"stale_timeout:={a.lockstep_stale_timeout}"]
    procs: dict[str, Proc] = {}
    errors: list[str] = []
    ctx = rclpy.Context()
    try:
        procs["estimator"] = Proc(f"{name}_estimator", est_cmd, log_dir, env)
        if closed:
            procs["controller"] = Proc(f"{name}_controller", ctl_cmd, log_dir, env)
        procs["plant"] = Proc(f"{name}_plant", plant_cmd, log_dir, env)
        print(f"flexobs demo --closed-loop: {name}: started " + ", ".join(
            f"{n} (pid {p.p.pid})" for n, p in procs.items()), file=sys.stderr, flush=True)
        rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node(f"flexobs_demo_{name}", context=ctx)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        rec = Recorder(node)
        if not closed:
            rec.subscribe_measurements()
        rec.start()
        t0 = t_said = time.monotonic()
        subscribed = False
        while STOP["sig"] is None:
            ex.spin_once(timeout_sec=0.01)
            if time.monotonic() - t_said > 5.0:   # never silent for long at start-up
                t_said = time.monotonic()
                line = waiting_line(procs, t_said - t0)
                if line:
                    print(f"flexobs demo --closed-loop: {name}: {line}", file=sys.stderr, flush=True)
            dead = [n for n, p in procs.items() if not p.alive() and n != "plant"]
            if dead:
                errors.append(f"{name}: node(s) exited during the run: {', '.join(dead)}")
                break
            if not subscribed and closed:
                # the controller subscribes once its nominal target is built: then let the
                # plant start (it waits for the estimator and this monitor)
                if (node.count_subscribers(ifc.DEFAULT[ifc.STATE]) >= 2
                        and node.count_publishers(ifc.DEFAULT[ifc.TORQUE_COMMANDS]) >= 1):
                    rec.subscribe_measurements()
                    subscribed = True
            if not procs["plant"].alive():
                break       # the plant stops itself after --motion + --settle
            if time.monotonic() - t0 > a.startup_timeout + dur + 60:
                errors.append(f"{name}: the run did not finish in time")
                break
        t_drain = time.monotonic() + 1.0
        while time.monotonic() < t_drain:
            ex.spin_once(timeout_sec=0.02)
        if STOP["sig"] is not None:
            errors.append("interrupted")
    finally:
        with contextlib.suppress(Exception):
            rec.stop()
        codes = {}
        for n in ("plant", "controller", "estimator"):
            if n in procs:
                codes[n] = procs[n].stop()
        with contextlib.suppress(Exception):
            node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    from flexobs_core.model.full_model import FullModel
    from flexobs_core.simulation.trajectory import ReferenceMotion
    ref = ReferenceMotion(FullModel(), duration=a.motion)
    rec.decode()
    res = analyse(rec, ref, window=min(1.0, a.settle) if a.settle > 0 else 1.0, run_in=run_in)
    if run_in > 0:
        res["run_in_s"] = run_in
    if closed:
        # the commands answering an estimate, from the motion's start (before it, in the
        # run-in, the controller answers with NaN: nothing to command yet)
        start = (min(rec.truth) + int(round(run_in * 1e9))) if rec.truth else 0
        c = [x for x in rec.commands if x[2] is not None and x[2] >= start]
        res["commands"] = len(c)
        res["nan_commands"] = sum(1 for _, d, _ in c if not all(math.isfinite(x) for x in d))
        # includes the stop after the run
        res["watchdog_nan_commands"] = sum(1 for x in rec.commands if x[2] is None)
        res["plant_summary"] = _node_summary(procs["plant"].text(), "published ")
        if not c or res["nan_commands"] > 0.05 * len(c):
            errors.append(f"{name}: the loop did not keep real time: {res['nan_commands']} of {len(c)} "
                          "commands NaN (estimates older than the controller's max_estimate_age; see "
                          "the controller log's summary and the plant's lateness)")
    res["nodes"] = {n: {"exit_code": codes.get(n), "log": str(p.log), "tracebacks": tracebacks(p.text())}
                    for n, p in procs.items()}
    for n, d in res["nodes"].items():
        if d["tracebacks"]:
            errors.append(f"{name}: traceback in the {n} log")
        if d["exit_code"] not in (0, None, -2, 130) and STOP["sig"] is None:
            errors.append(f"{name}: {n} exited with {d['exit_code']}")
    if res.get("samples", 0) < 10:
        errors.append(f"{name}: no ground truth recorded")
    res["errors"] = errors
    return res


STOP = {"sig": None}


def run_offline(a) -> dict:
    """Both runs without ROS: controller parameters from the controller file, the estimator's
    from its file (as the nodes would read them)."""
    import yaml

    from flexobs_core.control.tracking import ControllerGains, TrackingController, closed_loop_run
    from flexobs_core.estimation.config import EstimatorConfig, make_core_observer
    from flexobs_core.model.full_model import FullModel
    from flexobs_core.simulation.trajectory import ReferenceMotion

    def params(path):
        out: dict = {}
        for v in (yaml.safe_load(Path(path).read_text()) or {}).values():
            if isinstance(v, dict):
                out.update(v.get("ros__parameters", {}) or {})
        return out
    cp, ep = params(a.controller_params), params(a.estimator_params)
    known = set(ControllerGains().to_dict())
    kw = {k: v for k, v in cp.items() if k in known}
    kw.update(sample_dt=cp.get("sample_period", 2e-3), nominal_settle=a.settle)
    gains = ControllerGains(**kw)
    ecfg = EstimatorConfig.from_dict({k: v for k, v in ep.items() if k in {f for f in EstimatorConfig().__dict__}})
    model = FullModel(cp.get("mechanism") or None)
    ref = ReferenceMotion(model, radius=cp.get("motion_radius", 0.15), duration=a.motion)
    # the closed loop's estimator takes the applied torques (the commands) by default
    ccfg = dataclasses.replace(ecfg, torque_input=a.torque_input)
    obs = make_core_observer(ccfg)
    ctl = TrackingController(model, ref, gains, observer=make_core_observer(ccfg), modal_model=obs.model)
    pf = 1.0 if a.payload_factor is None else a.payload_factor   # the truth's; the models stay nominal
    closed = closed_loop_run(ctl, obs, FullModel(cp.get("mechanism") or None, payload_factor=pf), a.motion, settle=a.settle,
                             seed=a.seed, delay=a.delay, torque_input=a.torque_input)
    out = {"closed_loop": _offline_result(closed, commands=len(closed["t"]), saturated=ctl.n_saturated,
                                          estimate_tip_elastic_rms_error_m=_est_error(closed)),
           "delay_samples": a.delay}
    if not a.closed_only:
        open_ = closed_loop_run(None, make_core_observer(ecfg), FullModel(cp.get("mechanism") or None, payload_factor=pf),
                                a.motion, settle=a.settle, seed=a.seed, closed=False, ref=ref)
        out["open_loop"] = _offline_result(open_)
    else:
        out["open_loop"] = {}
    return out


def _est_error(r: dict) -> float:
    e = np.asarray(r["tip_elastic_est"]) - np.asarray(r["tip_elastic"])
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


def _offline_result(r: dict, **extra) -> dict:
    keys = ("tip_tracking_rms_m", "tip_tracking_max_m", "tip_residual_vibration_rms_m",
            "tip_residual_elastic_rms_m")
    out = {k: r[k] for k in keys}
    out.update(samples=len(r["t"]), duration_s=float(r["t"][-1]), errors=[], **extra)
    out["_series"] = {"t": r["t"], "tip": r["tip"], "path": r["tip_ref"], "tip_elastic": r["tip_elastic"]}
    return out


def plot(res: dict, path: Path, motion: float) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(3, 1, figsize=(9, 9.5), sharex=True)
    for key, color, label in (("open_loop", "tab:gray", "open loop (rigid computed torques)"),
                              ("closed_loop", "tab:blue", "closed loop on the estimate")):
        s = res[key].get("_series")
        if s is None:
            continue
        m = res[key]
        err = np.linalg.norm(s["tip"] - s["path"], axis=1)
        ax[0].plot(s["t"], 1e3 * err, color=color,
                   label=f"{label}: RMS {1e3 * m['tip_tracking_rms_m']:.3f} mm")
        ax[1].plot(s["t"], 1e6 * s["tip_elastic"][:, 0], color=color, lw=0.8,
                   label=f"{label}")
        ax[2].plot(s["t"], 1e6 * s["tip_elastic"][:, 1], color=color, lw=0.8,
                   label=f"{label}: residual RMS (last 1 s) {1e6 * m['tip_residual_vibration_rms_m']:.1f} um")
    ax[0].set_ylabel("|tip - path| [mm]")
    ax[1].set_ylabel("tip elastic x [um]")
    ax[2].set_ylabel("tip elastic y [um]")
    ax[2].set_xlabel("time [s]")
    for a_ in ax:
        a_.axvline(motion, color="k", lw=0.6, ls="--")
        a_.grid(alpha=0.3)
        a_.legend(fontsize=8, loc="upper right")
    # the residual vibration is ~100x smaller than the motion's deflection: inset zoom
    for i in (1, 2):
        ins = ax[i].inset_axes([0.58, 0.08, 0.4, 0.4])
        for key, color in (("open_loop", "tab:gray"), ("closed_loop", "tab:blue")):
            s = res[key].get("_series")
            if s is not None:
                k = s["t"] >= s["t"][-1] - 1.0
                ins.plot(s["t"][k], 1e6 * s["tip_elastic"][k, i - 1], color=color, lw=0.7)
        ins.set_title("last second", fontsize=7)
        ins.tick_params(labelsize=6)
    red = res.get("residual_reduction_percent")
    fig.suptitle(f"flexobs: semicircle in {motion:g} s, closed loop on the estimate vs open loop"
                 + (f" (residual vibration {-red:+.0f} %)" if red is not None else ""), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="flexobs demo --closed-loop", description=__doc__.split("\n\n")[0])
    ap.add_argument("--motion", type=float, default=None,
                    help="duration of the semicircle [s] (default: the controller file's motion_duration)")
    ap.add_argument("--settle", type=float, default=1.0, help="seconds after the motion (default 1)")
    ap.add_argument("--seed", type=int, default=0, help="sensor noise seed of the plant (default 0)")
    ap.add_argument("--png", type=Path, help="figure (default <log dir>/closed_loop.png)")
    ap.add_argument("--controller-params", type=Path, help="controller parameter file (default: shipped)")
    add_run_options(ap, log_default="log/demo/closed-loop-<time>",
                    startup_help="seconds to wait for the nodes before the plant starts anyway (default 180)",
                    nice_help="CPU priority (nice) of the nodes and the monitor (default -10, as the demo)",
                    realtime_help="SCHED_FIFO priority of the plant, estimator and controller threads (their "
                    "realtime_priority; the plant's worker one above in closed loop; default 40, as "
                    "./flexobs demo; 0 = normal scheduler)")
    ap.add_argument("--closed-only", action="store_true", help="skip the open-loop run")
    ap.add_argument("--offline", action="store_true",
                    help="no ROS: the same plant, observer and controller stepped in one process "
                    "(flexobs_core.control.tracking.closed_loop_run; deterministic)")
    ap.add_argument("--delay", type=int, default=1,
                    help="--offline: samples between an estimate and the command acting (default 1, "
                    "the plant node's minimum)")
    ap.add_argument("--pacing", choices=("lockstep", "wallclock"), default="lockstep",
                    help="live closed loop: 'lockstep' (default: the plant waits for the command "
                    "answering each sample; deterministic, = --offline --delay 1, not real time) or "
                    "'wallclock' (500 Hz real time, newest command latched; needs a machine that "
                    "keeps up)")
    ap.add_argument("--run-in", type=float, default=0.1,
                    help="pacing wallclock: the closed loop holds the mechanism at rest this long "
                    "[s] before the motion (the controller's start_delay; the loop's start-up "
                    "hiccups fall there), metrics from the motion's start (default 0.1; 0 = off)")
    ap.add_argument("--lockstep-stale-timeout", type=float, default=0.5,
                    help="lockstep: the controller's stale_timeout [s] (default 0.5)")
    ap.add_argument("--payload-factor", type=float, default=None,
                    help="payload mass factor of the plant (the truth) only: the controller's and "
                    "the estimator's models stay nominal (model mismatch; default: the plant "
                    "parameter file's, 1)")
    ap.add_argument("--torque-input", choices=("applied", "measured"), default="applied",
                    help="torques fed to the closed loop's estimator: 'applied' (the plant's applied "
                    "torques = the commands, default) or 'measured' (the torque sensors, the paper's)")
    a = ap.parse_args(argv)
    a.plant_params = a.plant_params or shipped_config("flexobs_plant", "plant.yaml")
    a.estimator_params = a.estimator_params or shipped_config("flexobs_estimator", "estimator.yaml")
    a.controller_params = a.controller_params or shipped_config("flexobs_controller", "controller.yaml")
    for f in (a.plant_params, a.estimator_params, a.controller_params):
        if not Path(f).is_file():
            ap.error(f"parameter file not found: {f}")
    if a.motion is None:
        import yaml
        doc = yaml.safe_load(Path(a.controller_params).read_text()) or {}
        a.motion = float(next(iter(doc.values()), {}).get("ros__parameters", {}).get("motion_duration", 1.0))
    if not (0.1 <= a.motion <= 60 and math.isfinite(a.motion)):
        ap.error("--motion must be in [0.1, 60] s")
    if not (0 <= a.settle <= 60):
        ap.error("--settle must be in [0, 60] s")
    if not (math.isfinite(a.run_in) and 0 <= a.run_in <= 10):
        ap.error("--run-in must be in [0, 10] s")
    if a.payload_factor is not None and not (math.isfinite(a.payload_factor) and 0 <= a.payload_factor <= 100):
        ap.error("--payload-factor must be in [0, 100]")
    env = prepare_run(ap, a, "flexobs demo --closed-loop", "closed-loop-%Y%m%d-%H%M%S")
    profile = dds_profile(a.log_dir)
    if profile:
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = profile
        os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = profile   # the monitor's participant

    def on_signal(sig, _frame):
        STOP["sig"] = sig
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    res: dict = {"motion_duration_s": a.motion, "settle_s": a.settle, "seed": a.seed,
                 "log_dir": str(a.log_dir), "mode": "offline" if a.offline else "ros",
                 "pacing": "offline" if a.offline else a.pacing, "torque_input": a.torque_input}
    a.closed_estimator_params = _closed_estimator_params(a)
    if a.offline:
        res.update(run_offline(a))
    else:
        res["closed_loop"] = run_once("closed_loop", True, a, env, a.log_dir)
        if not a.closed_only and STOP["sig"] is None:
            res["open_loop"] = run_once("open_loop", False, a, env, a.log_dir)
        else:
            res["open_loop"] = {}
    errors = res["closed_loop"].get("errors", []) + res["open_loop"].get("errors", [])
    o, c = res["open_loop"], res["closed_loop"]
    if "tip_residual_vibration_rms_m" in o and "tip_residual_vibration_rms_m" in c:
        res["residual_reduction_percent"] = 100.0 * (1 - c["tip_residual_vibration_rms_m"]
                                                     / o["tip_residual_vibration_rms_m"])
        res["tracking_ratio"] = c["tip_tracking_rms_m"] / o["tip_tracking_rms_m"]
    if "_series" in c:
        a.png = a.png or (a.log_dir / "closed_loop.png")
        plot(res, a.png, a.motion)
        res["png"] = str(a.png)
    for k in ("open_loop", "closed_loop"):
        res[k].pop("_series", None)
    res["errors"] = errors
    summary = _summary(res)
    if a.json:
        print(json.dumps(res, indent=2, default=float))
        print(summary, file=sys.stderr)
    else:
        print(summary)
    if STOP["sig"] is not None:
        return 130
    return 1 if errors else 0


def _node_summary(text: str, key: str) -> str:
    return next((ln.split("]: ", 1)[-1] for ln in reversed(text.splitlines()) if key in ln), "")


def _closed_estimator_params(a) -> Path:
    """The estimator file with the closed loop's torque input (shared with the controller,
    which builds the same observer for its plan)."""
    import yaml
    doc = yaml.safe_load(Path(a.estimator_params).read_text()) or {}
    for v in doc.values():
        if isinstance(v, dict):
            v.setdefault("ros__parameters", {})["torque_input"] = a.torque_input
    out = Path(a.log_dir) / "estimator_closed_loop.yaml"
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def _summary(res: dict) -> str:
    lines = [f"flexobs demo --closed-loop: semicircle {res['motion_duration_s']:g} s + settle "
             f"{res['settle_s']:g} s, seed {res['seed']}"]
    for k in ("open_loop", "closed_loop"):
        m = res.get(k, {})
        if "tip_tracking_rms_m" in m:
            lines.append(f"  {k:12s} tip tracking RMS {1e3 * m['tip_tracking_rms_m']:.3f} mm (max "
                         f"{1e3 * m['tip_tracking_max_m']:.3f}), residual vibration RMS "
                         f"{1e6 * m['tip_residual_vibration_rms_m']:.1f} um, samples {m['samples']}")
    if "residual_reduction_percent" in res:
        lines.append(f"  residual vibration {res['residual_reduction_percent']:+.1f} % reduction, tracking "
                     f"x{res['tracking_ratio']:.2f} of open loop")
    if res.get("png"):
        lines.append(f"  figure {res['png']}")
    if res.get("errors"):
        lines.append("  FAILED: " + "; ".join(res["errors"]))
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())

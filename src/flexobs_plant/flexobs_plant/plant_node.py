"""Plant node: the simulated flexible mechanism, in real time, on ROS 2 topics.

A thin adapter of :class:`flexobs_core.simulation.plant.Plant` (full-order model, Newmark at
``integration_step``, Table-3 noise, ADC), which runs in a child process
(:mod:`flexobs_plant.sim_worker`: the integrator takes most of a core).  A dedicated thread of
the node paces publication to the wall clock on the monotonic clock: sample k, computed
ahead, is published when its time comes, every topic of one sample with the same stamp
``start + k / publish_rate`` (ROS system time at the start + simulation time).  The executor
thread serves the command subscription.

Topics (frames and QoS: docs/ros.md):
  /flexobs/joint_angles      sensor_msgs/JointState      measured angles (position) [rad]
  /flexobs/curvatures        flexobs_msgs/CurvatureArray measured curvatures [1/m]
  /flexobs/measured_torques  sensor_msgs/JointState      measured torques (effort) [N m]
  /flexobs/applied_torques   sensor_msgs/JointState      torques actually applied over the next
                             interval (effort) [N m], exact (the command, NaN -> 0): the input
                             of an estimator with torque_input=applied
  /flexobs/truth             flexobs_msgs/FlexState      simulator ground truth (evaluation only)
  /flexobs/truth/tip_pose    geometry_msgs/PoseStamped   true tip pose (evaluation only)
  /flexobs/torque_commands   std_msgs/Float64MultiArray  (sub) input_mode=external: one value
                             per actuator, NaN = no command (zero torque), +-inf rejected (zero
                             torque, counted), clipped to the actuators' torque limits (counted),
                             wrong size rejected (counted, logged at most once a second)
  /diagnostics               diagnostic_msgs/DiagnosticArray  1 Hz, status "<node>: simulation":
                             OK / WARN (new saturations or rejections) / ERROR (simulation
                             failed) / STALE (clock not started), every counter as a value

Actuator limits and failures (:mod:`flexobs_core.simulation.plant`): the core plant clips every torque to
the mechanism's ``torque_limit`` per actuator and counts it; the node logs saturation (at most
once a second) and shows the counts in /diagnostics.  If the simulation still fails (the
mechanism leaves its model: loop closure, divergence), the worker does not die: the plant holds
its last good state and the node logs the time and cause once and reports ERROR in
/diagnostics.  ``on_failure: hold`` (default) keeps publishing the held state at the same
rate and stamps (subscribers keep a consistent time axis; the state no longer moves, the
sensors keep their noise); ``on_failure: exit`` stops instead: exit code 2, the same message.

Sensor profiles (``sensor_profile``, issue #17; :mod:`flexobs_core.simulation.sensor_profile`): the
default ``aligned`` at ``publish_rate`` is the plant above (every topic of a sample one stamp).
Any other profile (e.g. ``drivers``: joints 1 kHz, strain 500 Hz +0.3 ms, torques 1 kHz) has
each stream published at its own instants with its own stamps (start + the instant + the
stream's clock offset; measured and applied torques together), the truth (/flexobs/truth,
/flexobs/truth/tip_pose) at every instant of any stream, each message sent when its instant's
wall time comes; the torque input is still held over 1 / publish_rate.  Reference input only
(the external-command and lock-step loops answer one sample of every stream per period: they
refuse another profile at start, naming ``sensor_profile``).

Pacing (``pacing``): ``wallclock`` publishes sample k at start + k / rate on the monotonic clock
(external input: the newest command is latched at each sample, zero-order hold).  ``lockstep``
(external input only) is not wall-clock paced: sample k is published with the command that
answered sample k-1 (one sample of latency, as ``closed_loop_run(delay=1)``), then the plant
waits for the command that answers sample k (a command whose ``layout.dim[0].label`` is
``stamp_ns=<stamp of sample k>``, see ``command_stamp_label``) before publishing k+1; after
``lockstep_timeout`` it holds the last command and counts a miss.  The simulation then runs
as fast as the loop allows, deterministically whatever the CPU load; stamps stay
start + k / rate.  Unlabelled commands (e.g. a controller's staleness NaN) do not answer a
sample in lock-step (counted as ``unmatched``).
"""
from __future__ import annotations

import sys
import threading
import time
from collections import deque

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from flexobs_msgs.msg import CurvatureArray, FlexState
from flexobs_ros import interface as ifc
from flexobs_ros.interface import command_stamp, command_stamp_label  # noqa: F401 (re-exported)
from flexobs_ros.lifecycle import destroy_on_failure
from flexobs_ros.node_main import run_node
from flexobs_ros.params import ParameterError, Spec, declare_all

from . import sim_worker
from .cdr_plant import PlantEncoder

PARAMS = (
    Spec("mechanism", "", "mechanism YAML file; empty = the packaged six-bar (paper sec. 4.1)"),
    Spec("payload_factor", 1.0, "payload mass x this factor in the plant (model mismatch) [-]", 0.0, 100.0),
    Spec("noise", True, "add Table-3 Gaussian noise to every sensor"),
    Spec("seed", 0, "seed of the sensor noise (same seed = same noise sequence)", 0, 2**31 - 1),
    Spec("adc_bits", 24, "ADC resolution [bit]", 4, 32),
    Spec("adc_range", 10.0, "ADC input range +-[V]", 1e-3, 1e3),
    Spec("publish_rate", 500.0, "sample (publication) rate [Hz]; 1/rate must be a multiple of "
         "integration_step", 1.0, 2000.0),
    Spec("integration_step", 1e-4, "internal step of the truth integrator [s]", 1e-6, 1e-2),
    Spec("input_mode", "reference", "'reference': rigid computed torques of the mechanism file's "
         "reference motion (six-bar: the semicircle); 'external': torques from "
         "/flexobs/torque_commands", choices=("reference", "external")),
    Spec("motion_duration", 0.0, "duration of a semicircle motion [s]; 0 = the mechanism file's "
         "(six-bar: 3 s)", 0.0, 3600.0),
    Spec("motion_radius", 0.0, "radius of a semicircle motion of the tip [m]; 0 = the mechanism "
         "file's (six-bar: 0.15 m)", 0.0, 1.0),
    Spec("end_mode", "hold", "after the motion: 'hold' (zero torque, rings down) or 'repeat' "
         "(back and forth)", choices=("hold", "repeat")),
    Spec("duration", 0.0, "stop publishing and exit after this simulated time [s]; 0 = run "
         "until shut down", 0.0, 1e6),
    Spec("frame_id", "world", "fixed (ground) frame of the truth tip pose and FlexState"),
    Spec("publish_truth", True, "publish /flexobs/truth and /flexobs/truth/tip_pose"),
    Spec("wait_for_subscribers", 0, "before starting the clock, wait until this many subscriptions "
         "match each measurement topic (torques: measured + applied) and, with input_mode external, "
         "a publisher matches /flexobs/torque_commands (the controller creates it once ready) "
         "(0 = start at once)", 0, 100),
    Spec("wait_timeout", 60.0, "give up waiting for subscribers after this [s] and start", 0.0, 3600.0),
    Spec("pacing", "wallclock", "'wallclock': sample k published at start + k / rate; 'lockstep' "
         "(input_mode external): wait for the command answering each sample (stamp-labelled), "
         "not wall-clock paced", choices=("wallclock", "lockstep")),
    Spec("lockstep_timeout", 1.0, "pacing=lockstep: wait at most this for the command answering a "
         "sample, then hold the last one (a miss) [s]", 1e-3, 3600.0),
    Spec("lead", 500, "input_mode=reference: samples the simulation may run ahead of publication "
         "(absorbs integrator jitter; external mode is strictly causal)", 1, 10000),
    Spec("on_failure", "hold", "when the simulation fails (the mechanism leaves its model: loop "
         "closure, divergence): 'hold' = log it, /diagnostics ERROR, keep publishing the last good "
         "state; 'exit' = log it and exit with code 2", choices=("hold", "exit")),
    Spec("sensor_profile", "aligned", "sensor profile: a shipped name (aligned, drivers, jitter, "
         "dropouts, slow_strain) or a YAML file (docs/sensor_profiles.md): each stream at its own "
         "rate, offset, jitter, dropouts and stamps, the truth at every instant of any stream. "
         "'aligned' at publish_rate = one stamp per sample for every topic (as before #17); any "
         "other needs input_mode 'reference'"),
    Spec("realtime_priority", 0, "SCHED_FIFO priority of the node's threads (1-98; 0 = normal "
         "scheduler): samples leave on time on a busy machine; its simulation worker runs one above "
         "(SCHED_FIFO) with input_mode external (on the loop's critical path), normally in reference mode", 0, 98),
)


#: period of the /diagnostics status [s]
DIAGNOSTICS_PERIOD = 1.0


class SimulationFailed(RuntimeError):
    """The plant's simulation failed and ``on_failure`` is 'exit' (the node exits 2)."""


class PlantNode(Node):
    """See the module docstring.  ``start()`` launches the real-time loop."""

    @destroy_on_failure
    def __init__(self, **kwargs):
        super().__init__("flexobs_plant", **kwargs)
        self.p = p = declare_all(self, PARAMS)
        ratio = 1.0 / (p["publish_rate"] * p["integration_step"])
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ParameterError("publish_rate", f"1/publish_rate ({1 / p['publish_rate']:g} s) must be "
                                 f"an integer multiple of integration_step ({p['integration_step']:g} s)")
        if p["pacing"] == "lockstep" and p["input_mode"] != "external":
            raise ParameterError("pacing", "'lockstep' needs input_mode 'external'")
        from flexobs_core.simulation.sensor_profile import (
            SensorProfileError,
            check_channels,
            load_sensor_profile,
        )
        try:
            self.profile = load_sensor_profile(p["sensor_profile"] or "aligned")
        except SensorProfileError as e:
            raise ParameterError("sensor_profile", str(e)) from e
        # an aligned profile at the sample rate is the plant as before #17 (same frames, bytes);
        # any other: one frame per instant of any stream (sim_worker), reference input only
        self.profiled = not (self.profile.aligned and
                             abs(self.profile.joints.rate_hz - p["publish_rate"]) < 1e-9 * p["publish_rate"])
        if self.profiled and p["input_mode"] != "reference":
            raise ParameterError("sensor_profile", f"{p['sensor_profile']!r} needs input_mode 'reference': "
                                 "the external-command and lock-step loops answer one sample of every "
                                 "stream per period, so they run the 'aligned' profile at publish_rate only")
        # the worker builds the plant (seconds: imports, model, reference motion) while this
        # node loads the mechanism and sets itself up; its header is awaited at the end
        self._spawn_worker()
        from flexobs_core.model.mechanism import load_mechanism
        from flexobs_core.simulation.plant import sensor_layout
        try:  # validate the mechanism here (fast); the worker builds the plant itself
            mech = load_mechanism(p["mechanism"] or None)
        except (OSError, ValueError) as e:
            self._kill_worker()
            raise ParameterError("mechanism", f"cannot load {p['mechanism'] or 'six-bar'!r}: {e}") from e
        angles, self.curv_names = sensor_layout(mech)
        self.angle_names = [n for n, _ in angles]
        self.torque_names = [a.name for a in mech.actuators]
        try:
            check_channels(self.profile, {"joints": self.angle_names, "curvatures": self.curv_names,
                                          "torques": self.torque_names})
        except SensorProfileError as e:
            self._kill_worker()
            raise ParameterError("sensor_profile", str(e)) from e
        self.stream_published = {"joints": 0, "curvatures": 0, "torques": 0}   # messages per stream
        self.mech_name = getattr(mech, "name", "") or "mechanism"
        self.q_names = list(mech.q_names)
        self.p_names = self.q_names + list(mech.u_labels)
        self.period_ns = int(round(1e9 / p["publish_rate"]))
        # every per-sample message written straight as CDR bytes (cdr_plant.py)
        self.encoder = PlantEncoder(self.angle_names, self.curv_names, self.torque_names,
                                    self.mech_name, self.p_names, self.q_names, p["frame_id"])
        self.pub_angles = self.create_publisher(JointState, ifc.JOINT_ANGLES, ifc.SENSOR_QOS)
        self.pub_curv = self.create_publisher(CurvatureArray, ifc.CURVATURES, ifc.SENSOR_QOS)
        self.pub_torque = self.create_publisher(JointState, ifc.MEASURED_TORQUES, ifc.SENSOR_QOS)
        self.pub_applied = self.create_publisher(JointState, ifc.APPLIED_TORQUES, ifc.SENSOR_QOS)
        if p["publish_truth"]:
            self.pub_truth = self.create_publisher(FlexState, ifc.TRUTH, ifc.TRUTH_QOS)
            self.pub_tip = self.create_publisher(PoseStamped, ifc.TRUTH_TIP_POSE, ifc.TRUTH_QOS)
        self.sub_cmd = self.create_subscription(Float64MultiArray, ifc.TORQUE_COMMANDS,
                                                self._on_command, ifc.COMMAND_IN_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, ifc.DIAGNOSTICS, ifc.DIAGNOSTICS_DEPTH)
        self.torque_limits = np.array([np.nan] * len(self.torque_names))   # from the worker's header
        n_act = len(self.torque_names)
        self.saturated = np.zeros(n_act, np.int64)   # per actuator: intervals clipped at the limit
        self.rejected = np.zeros(n_act, np.int64)    # per actuator: +-inf command entries rejected
        self.sim_failure: str | None = None          # the failure's message, once published
        self._failure_pending: str | None = None     # read with its frame, reported at its publication
        self._diag_last: dict[str, int] = {}
        self.sim_time = 0.0
        self.create_timer(DIAGNOSTICS_PERIOD, self._publish_diagnostics)
        self.n_published = 0
        self.n_late = 0               # samples published more than one period after their time
        self.max_lateness_ms = 0.0
        self.commands_accepted = 0
        self.commands_rejected = 0
        self.commands_missed = 0      # external: samples latched with no new command since the last (held)
        self.commands_nan = 0         # external: samples latched with a NaN entry (zero torque there)
        self.commands_unmatched = 0   # lockstep: commands answering no awaited sample (no/old label)
        self.lockstep = p["pacing"] == "lockstep"
        self._awaiting: int | None = None     # lockstep: stamp whose answer is awaited
        self._answered = threading.Event()
        self._await_lock = threading.Lock()
        self._fresh = False
        self.failed: Exception | None = None
        self.finished = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._start_worker()
        self.get_logger().info(
            f"plant ready: {self.mech_name}, {len(self.p_names)} dof, payload x{p['payload_factor']}, "
            f"{p['publish_rate']:g} Hz, input {p['input_mode']}, end {p['end_mode']}, "
            f"noise {'on (seed %d)' % p['seed'] if p['noise'] else 'off'}, torque limits "
            + ", ".join(f"{n} {v:g}" for n, v in zip(self.torque_names, self.torque_limits, strict=True))
            + f" N m, on_failure {p['on_failure']}")

    # ------------------------------------------------------------------ commands
    def _on_command(self, msg: Float64MultiArray) -> None:
        n = len(self.torque_names)
        if len(msg.data) != n:
            self.commands_rejected += 1
            self.get_logger().error(
                f"{self.sub_cmd.topic_name}: {len(msg.data)} values, expected {n} "
                f"({', '.join(self.torque_names)}): rejected", throttle_duration_sec=1.0)
            return
        if self.p["input_mode"] != "external":
            self.get_logger().warning("torque command ignored: input_mode is 'reference'",
                                      once=True)
            return
        if self.lockstep:
            stamp = command_stamp(msg)
            with self._await_lock:   # against the loop's timeout: an answer is taken or missed
                if stamp is None or stamp != self._awaiting:
                    self.commands_unmatched += 1
                    return
                self._command = np.array(msg.data, float)
                self._awaiting = None
                self.commands_accepted += 1
                self._answered.set()
            return
        self._command = np.array(msg.data, float)   # latched at the next sample
        self._fresh = True
        self.commands_accepted += 1

    # ------------------------------------------------------------------ worker + loop
    def _spawn_worker(self) -> None:
        cfg = {s.name: self.p[s.name] for s in PARAMS}
        cfg["sensor_profile"] = self.profile.source if self.profiled else ""
        self._worker = sim_worker.WorkerLink(cfg)

    def _start_worker(self) -> None:
        """Wait for the worker spawned in ``__init__`` to report ready (its header)."""
        p = self.p
        self.external = p["input_mode"] == "external"
        self._command = np.full(len(self.torque_names), np.nan)
        try:
            head = self._worker.header()   # blocks until the plant is built (seconds)
        except ValueError:
            self._kill_worker()
            raise RuntimeError("plant simulation process failed to start (see its output above)") from None
        if "ready" not in head:
            self._kill_worker()
            raise ParameterError("mechanism", f"plant simulation failed to start: {head.get('error')}")
        self.torque_limits = np.array(head["torque_limits"], float)
        self._credit = np.zeros(len(self.torque_names)).tobytes()
        if not self.external:
            self._worker.stdin.write(self._credit * p["lead"])

    def _read_sample(self):
        s = self._worker.read_frame()
        if s["sim_status"][0] and self._failure_pending is None and self.sim_failure is None:
            # the first held frame is followed by the failure's message
            self._failure_pending = self._worker.read_failure()
        return s

    def _account(self, s) -> None:
        """Bookkeeping of the sample about to be published: counters, saturation log, failure."""
        self.sim_time = float(s["t"])
        sat, rej = s["saturated"].astype(np.int64), s["rejected"].astype(np.int64)
        if np.any(sat > self.saturated):
            self.get_logger().warning(
                "torque saturated at the actuator limits: " + ", ".join(
                    f"{n} (+-{lim:g} N m) {c} samples" for n, lim, c in
                    zip(self.torque_names, self.torque_limits, sat, strict=True) if c)
                + f" (totals, t = {self.sim_time:.3f} s)", throttle_duration_sec=1.0)
        if np.any(rej > self.rejected):
            self.get_logger().warning(
                "non-finite torque command entries rejected (zero torque applied): " + ", ".join(
                    f"{n} {c}" for n, c in zip(self.torque_names, rej, strict=True) if c)
                + " (totals)", throttle_duration_sec=1.0)
        self.saturated, self.rejected = sat, rej
        if s["sim_status"][0] and self.sim_failure is None:
            self.sim_failure = msg = self._failure_pending or "simulation failed"
            if self.p["on_failure"] == "exit":
                raise SimulationFailed(f"{msg}; on_failure 'exit': stopping")
            self.get_logger().error(f"{msg}; on_failure 'hold': publishing the held state from now on")

    def _read_torques(self):
        """(measured, applied) torques of the command just sent (external mode)."""
        return self._worker.read_torques(len(self.torque_names))

    def _kill_worker(self) -> None:
        worker, self._worker = getattr(self, "_worker", None), None
        if worker is not None:
            worker.close()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="plant_loop", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        self._kill_worker()   # unblocks the loop if it waits for a sample
        if self._thread is not None:
            self._thread.join(timeout)

    def _wait_for_subscribers(self) -> None:
        want, t_end = self.p["wait_for_subscribers"], time.monotonic() + self.p["wait_timeout"]
        if want <= 0:
            return
        while not self._stop.is_set():
            # torques: an estimator takes either the measured or the applied ones
            counts = [self.pub_angles.get_subscription_count(), self.pub_curv.get_subscription_count(),
                      self.pub_torque.get_subscription_count() + self.pub_applied.get_subscription_count()]
            # external input: the commander too (a sample published before it is matched would
            # go unanswered: zero torque, the mechanism falls before the loop closes)
            commanders = self.sub_cmd.get_publisher_count() if self.external else 1
            if min(counts) >= want and commanders >= 1:
                self.get_logger().info(f"{min(counts)} subscriber(s)" + (
                    f", {commanders} commander(s)" if self.external else "") + " matched: starting")
                return
            if time.monotonic() > t_end:
                self.get_logger().warning(f"only {counts} subscriber(s), {commanders} commander(s) "
                                          f"after {self.p['wait_timeout']:g} s: starting anyway")
                return
            time.sleep(0.02)

    def _run(self) -> None:
        try:
            self._wait_for_subscribers()
            self._loop()
        except SimulationFailed as e:
            self.get_logger().fatal(str(e))
            self.failed = e
        except Exception as e:  # noqa: BLE001
            if self.context.ok() and not self._stop.is_set():
                self.get_logger().fatal(f"plant loop failed: {type(e).__name__}: {e}")
                self.failed = e
        finally:
            self.finished.set()

    def _loop(self) -> None:
        period, stdin = self.period_ns, self._worker.stdin
        n_stop = int(round(self.p["duration"] * self.p["publish_rate"])) if self.p["duration"] > 0 else -1
        buf = deque()
        if not self.external:   # the worker's lead, computed before the clock starts
            buf.extend(self._read_sample() for _ in range(self.p["lead"] + 1))
        start_ros = self.get_clock().now().nanoseconds
        start_mono = time.monotonic_ns()
        self.start_stamp_ns = start_ros
        k = 0
        if self.lockstep:
            return self._lockstep_loop(start_ros, n_stop)
        if self.profiled:
            return self._profiled_loop(buf, start_ros, start_mono)
        while not self._stop.is_set():
            s = buf.popleft() if buf else self._read_sample()
            due = start_mono + k * period
            wait = due - time.monotonic_ns()
            if wait > 0:
                time.sleep(wait * 1e-9)
            late_ns = time.monotonic_ns() - due
            if self.external:
                # latch the newest command for [t_k, t_k+1) (zero-order hold), send it, and
                # publish sample k with the measured torques of that command
                cmd, fresh, self._fresh = self._command, self._fresh, False
                if self.commands_accepted and not fresh:
                    self.commands_missed += 1
                if not np.all(np.isfinite(cmd)):
                    self.commands_nan += 1
                stdin.write(cmd.tobytes())
                meas, applied = self._read_torques()
                s = dict(s, torques=meas, applied_torques=applied)
            self._account(s)
            self._publish(s, start_ros + k * period)
            self._count_aligned()
            if not self.external:
                stdin.write(self._credit)
            self.n_published += 1
            if late_ns > period:
                self.n_late += 1
            self.max_lateness_ms = max(self.max_lateness_ms, late_ns * 1e-6)
            if k == n_stop:
                self.get_logger().info(f"duration {self.p['duration']:g} s reached")
                break
            k += 1

    def _profiled_loop(self, buf, start_ros: int, start_mono: int) -> None:
        """sensor_profile (not aligned): one frame per instant of any stream, published when its
        instant comes (monotonic clock), each stream's message stamped start + its stamp (the
        instant + the stream's clock offset), the truth start + the instant."""
        stdin, period = self._worker.stdin, self.period_ns
        t_stop = int(round(self.p["duration"] * 1e9)) if self.p["duration"] > 0 else None
        while not self._stop.is_set():
            s = buf.popleft() if buf else self._read_sample()
            t_ns = int(s["t_ns"])
            if t_stop is not None and t_ns > t_stop:
                self.get_logger().info(f"duration {self.p['duration']:g} s reached")
                break
            due = start_mono + t_ns
            wait = due - time.monotonic_ns()
            if wait > 0:
                time.sleep(wait * 1e-9)
            late_ns = time.monotonic_ns() - due
            self._account(s)
            self._publish_profiled(s, start_ros)
            stdin.write(self._credit)
            self.n_published += 1
            if late_ns > period:
                self.n_late += 1
            self.max_lateness_ms = max(self.max_lateness_ms, late_ns * 1e-6)

    def _publish_profiled(self, s, start_ros: int) -> None:
        enc, mask, stamps = self.encoder, s["streams"], s["stamps"]
        if mask[0]:
            self.pub_angles.publish(enc.joint_angles(s, start_ros + int(stamps[0])))
            self.stream_published["joints"] += 1
        if mask[1]:
            self.pub_curv.publish(enc.curvatures(s, start_ros + int(stamps[1])))
            self.stream_published["curvatures"] += 1
        if mask[2]:
            stamp = start_ros + int(stamps[2])
            self.pub_torque.publish(enc.measured_torques(s, stamp))
            self.pub_applied.publish(enc.applied_torques(s, stamp))
            self.stream_published["torques"] += 1
        if self.p["publish_truth"]:
            stamp = start_ros + int(s["t_ns"])
            self.pub_truth.publish(enc.truth(s, stamp))
            self.pub_tip.publish(enc.truth_tip_pose(s, stamp))

    def _lockstep_loop(self, start_ros: int, n_stop: int) -> None:
        """pacing=lockstep: sample k carries the command answering sample k-1 (NaN = zero before
        the first); publish it, then wait for the answer to k (the worker integrates meanwhile)."""
        stdin, period, k = self._worker.stdin, self.period_ns, 0
        timeout = self.p["lockstep_timeout"]
        while not self._stop.is_set():
            s = self._read_sample()
            cmd = self._command
            if not np.all(np.isfinite(cmd)) and k > 0:
                self.commands_nan += 1
            stamp = start_ros + k * period
            self._answered.clear()
            self._awaiting = stamp          # answers may arrive as soon as sample k is out
            stdin.write(cmd.tobytes())
            meas, applied = self._read_torques()
            self._account(s)
            self._publish(dict(s, torques=meas, applied_torques=applied), stamp)
            self._count_aligned()
            self.n_published += 1
            if k == n_stop:
                self.get_logger().info(f"duration {self.p['duration']:g} s reached")
                break
            if not self._answered.wait(timeout):
                with self._await_lock:
                    if not self._answered.is_set():   # no answer came in the meantime
                        self._awaiting = None
                        self.commands_missed += 1     # hold the last command
            k += 1

    def _count_aligned(self) -> None:
        """One message of every stream (an aligned sample) published."""
        for k in self.stream_published:
            self.stream_published[k] += 1

    def _publish(self, s, stamp_ns: int) -> None:
        # written straight as CDR bytes (cdr_plant.py: templates patched per sample), the same
        # bytes as rosbags' serialize_cdr of the messages built field by field
        enc = self.encoder
        self.pub_angles.publish(enc.joint_angles(s, stamp_ns))
        self.pub_curv.publish(enc.curvatures(s, stamp_ns))
        self.pub_torque.publish(enc.measured_torques(s, stamp_ns))
        self.pub_applied.publish(enc.applied_torques(s, stamp_ns))
        if not self.p["publish_truth"]:
            return
        self.pub_truth.publish(enc.truth(s, stamp_ns))
        self.pub_tip.publish(enc.truth_tip_pose(s, stamp_ns))

    def summary(self) -> str:
        out = (f"published {self.n_published} samples (sensor profile {self.profile.name}: " + ", ".join(
            f"{k} {v}" for k, v in self.stream_published.items()) + f"); {self.n_late} later than one period "
               f"(max lateness {self.max_lateness_ms:.2f} ms); commands accepted "
               f"{self.commands_accepted}, rejected {self.commands_rejected}")
        if self.external:
            out += f", missed {self.commands_missed} (held), NaN {self.commands_nan}"
        if self.lockstep:
            out += f", unmatched {self.commands_unmatched} (pacing lockstep)"
        out += "; saturated " + ", ".join(f"{n} {c}" for n, c in zip(self.torque_names, self.saturated,
                                                                     strict=True))
        if self.rejected.any():
            out += "; rejected non-finite " + ", ".join(
                f"{n} {c}" for n, c in zip(self.torque_names, self.rejected, strict=True))
        if self.sim_failure:
            out += f"; {self.sim_failure}"
        return out

    # ------------------------------------------------------------------ diagnostics
    def diagnostic_status(self) -> DiagnosticStatus:
        """The plant's /diagnostics status now (level, message, every counter as a value)."""
        names = self.torque_names
        counts = {"commands_rejected": self.commands_rejected,
                  **{f"saturated_{n}": int(c) for n, c in zip(names, self.saturated, strict=True)},
                  **{f"rejected_nonfinite_{n}": int(c) for n, c in zip(names, self.rejected, strict=True)}}
        new = {k: v - self._diag_last.get(k, 0) for k, v in counts.items()}
        self._diag_last = counts
        d = DiagnosticStatus(name=f"{self.get_name()}: simulation", hardware_id=self.mech_name)
        if self.sim_failure:
            level, d.message = DiagnosticStatus.ERROR, self.sim_failure
        elif self.n_published == 0:
            level, d.message = DiagnosticStatus.STALE, "clock not started"
        elif any(new.values()):
            level = DiagnosticStatus.WARN
            d.message = ", ".join(f"{k} +{v}" for k, v in new.items() if v)
        else:
            level, d.message = DiagnosticStatus.OK, "running"
        d.level = bytes([level]) if isinstance(level, int) else level
        values = {"sim_time_s": f"{self.sim_time:.6f}", "samples_published": str(self.n_published),
                  "late_samples": str(self.n_late), "max_lateness_ms": f"{self.max_lateness_ms:.3f}",
                  "commands_accepted": str(self.commands_accepted),
                  "commands_missed": str(self.commands_missed), "commands_nan": str(self.commands_nan),
                  "commands_unmatched": str(self.commands_unmatched),
                  "sensor_profile": self.profile.name,
                  **{f"published_{k}": str(v) for k, v in self.stream_published.items()},
                  **{k: str(v) for k, v in counts.items()},
                  **{f"torque_limit_{n}_nm": f"{v:g}" for n, v in zip(names, self.torque_limits, strict=True)},
                  "simulation_failed": str(bool(self.sim_failure)).lower(),
                  "failure": self.sim_failure or "", "on_failure": self.p["on_failure"]}
        d.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        return d

    def _publish_diagnostics(self) -> None:
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [self.diagnostic_status()]
        self.pub_diag.publish(arr)


def _serve(node) -> int:
    # spin until Ctrl-C / external shutdown, or the loop thread is done
    while rclpy.ok() and not node.finished.is_set():
        rclpy.spin_once(node, timeout_sec=0.1)
    if node.failed is not None:
        return 2 if isinstance(node.failed, SimulationFailed) else 1
    return 0


def main(args=None) -> int:
    return run_node(PlantNode, "flexobs_plant", args=args, serve=_serve, summary=PlantNode.summary,
                    fatal=(RuntimeError,))


if __name__ == "__main__":
    sys.exit(main())

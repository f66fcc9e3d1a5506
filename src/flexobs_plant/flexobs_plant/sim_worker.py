"""The plant's simulation process (no ROS): ``Plant.advance()`` + ``measure()`` in a loop.

The full-order truth takes most of a core at 500 Hz (20 Newmark steps of 0.1 ms per sample),
so the node runs it as a child process (``python -m flexobs_plant.sim_worker CONFIG_JSON``,
started with subprocess: nothing of the node is re-imported) and keeps its own process for
pacing and publishing, where the GIL never waits on the integrator.

Protocol over the child's stdin/stdout (binary, native float64):
- child -> node: one JSON line ``{"ready": {field: size}, "torque_limits": [N m per actuator]}``
  (or ``{"error": text}``), then one
  frame per sample, the float64 vector ``[t, angles, curvatures, torques, applied_torques, x, v,
  tip, tip_elastic, tip_elastic_velocity, sim_status, saturated, rejected]`` (sizes from the
  header), sample 0 first.  ``sim_status`` = [failed (0/1), failure time, held time] (the
  core's ``Plant.failure``), ``saturated`` / ``rejected`` the plant's per-actuator counters
  (intervals clipped at the torque limit, +-inf command entries rejected) up to that sample.
  The first frame with failed = 1 is followed by one JSON line ``{"failure": message}``
  (``SimulationFailure.message``: time and cause); the frames after it carry the held state;
- node -> child: one *credit* per sample to compute, each the n_act float64 torque command
  to apply over the next interval (used in ``input_mode="external"``, ignored otherwise).
  In reference mode the node grants ``lead`` credits up front, so the simulation may run up to
  ``lead`` samples ahead of publication (absorbs the integrator's jitter, changes no number).
  In external mode the node sends, at the instant sample k is due, the command it latched
  then (the newest received, held); the child answers at once with the *measured torques of
  that command* and the applied torques (2 n_act float64: ``Plant.measure_torques``, with sample
  k's noise draw, then ``Plant.applied_torques``, exact), which the node publishes with sample k, then integrates [t_k, t_k+1) under that command and
  writes sample k+1's frame (ready before t_k+1 if the integration takes less than a period).
The child exits when its stdin closes (the node went away).

Sensor profiles (issue #17, ``sensor_profile`` in the config: a name or file, empty = none): the
plant is a :class:`flexobs_core.simulation.plant.ProfiledPlant` and one frame is one *instant* of any
stream (reference input only), its header lists two more fields: ``streams`` (3 values: 1 if
joints / curvatures / torques sample at this instant, else 0) and ``stamps`` (3 values: each
stream's stamp in ns of run time, the instant + its clock offset; NaN readings for the streams
not sampled); ``t`` is the instant [s] and ``t_ns`` the instant in ns (exact in float64 up to
104 days).  One credit = one frame (the worker integrates input periods as the frames need).
"""
from __future__ import annotations

import signal

if __name__ == "__main__":   # the node handles Ctrl-C and stops us: ignore it from the start
    signal.signal(signal.SIGINT, signal.SIG_IGN)

import numpy as np  # noqa: E402

FIELDS = ("t", "angles", "curvatures", "torques", "applied_torques", "x", "v", "tip", "tip_elastic",
          "tip_elastic_velocity", "sim_status", "saturated", "rejected", "t_ns", "streams", "stamps")


def build_plant(cfg: dict):
    from flexobs_core.model.full_model import FullModel
    from flexobs_core.simulation.plant import Plant
    from flexobs_core.simulation.trajectory import ReferenceMotion
    truth = FullModel(cfg["mechanism"] or None, payload_factor=cfg["payload_factor"])
    nominal = FullModel(cfg["mechanism"] or None)
    motion = nominal.mech.motion
    # motion_radius / motion_duration override a semicircle's (the six-bar's motion) when > 0
    # (0: the file's own); any other motion is the mechanism file's own.  External mode needs no motion: the file's, if it has
    # one, only gives the start configuration (else the plant starts at q*)
    semicircle = motion is not None and motion["type"] == "task" and motion["path"] == "semicircle"
    ref = None
    if cfg["input_mode"] == "reference" or motion is not None:
        ref = ReferenceMotion(nominal, radius=(cfg["motion_radius"] or None) if semicircle else None,
                              duration=(cfg["motion_duration"] or None) if semicircle else None)
    return Plant(truth, ref, sample_dt=1.0 / cfg["publish_rate"], h=cfg["integration_step"],
                 noise=cfg["noise"], seed=cfg["seed"], adc_bits=cfg["adc_bits"],
                 adc_range=cfg["adc_range"], input_mode=cfg["input_mode"], end_mode=cfg["end_mode"])


def status(plant) -> np.ndarray:
    """``sim_status`` of a frame: [failed (0/1), failure time, held time] (NaN times: none)."""
    f = plant.failure
    return np.array([0.0, np.nan, np.nan] if f is None else [1.0, f.t, f.held_t])


def pack(s, plant) -> bytes:
    return np.concatenate([[s.t], s.angles, s.curvatures, s.torques, s.true_torques, s.x, s.v, s.tip, s.tip_elastic,
                           s.tip_elastic_velocity, status(plant), plant.saturated,
                           plant.rejected_commands]).astype(float).tobytes()


def pack_profiled(ps, plant) -> bytes:
    """A ProfiledSample's frame: ``pack`` + t_ns, streams mask, stamps (see the module docstring)."""
    from flexobs_core.simulation.sensor_profile import STREAMS
    mask = [1.0 if st in ps.streams else 0.0 for st in STREAMS]
    stamps = [float(ps.stamps.get(st, np.nan)) for st in STREAMS]
    return pack(ps.sample, plant) + np.array([ps.t_ns, *mask, *stamps], float).tobytes()


def profiled_frames(pp):
    """Endless frames (ProfiledSample) of a ProfiledPlant, integrating as they are taken."""
    while True:
        yield from pp.step()


def unpacker(sizes: dict):
    """A function bytes -> dict of the FIELDS that ``sizes`` lists (views into one array)."""
    bounds, i = [], 0
    for f in (f for f in FIELDS if f in sizes):
        bounds.append((f, i, i + sizes[f]))
        i += sizes[f]

    def unpack(b: bytes) -> dict:
        a = np.frombuffer(b, dtype=float)
        return {f: (a[lo] if f in ("t", "t_ns") else a[lo:hi]) for f, lo, hi in bounds}
    return unpack


def _read_exact(f, n: int) -> bytes | None:
    buf = b""
    while len(buf) < n:
        chunk = f.read(n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return buf


class WorkerLink:
    """The node's end of the protocol above: the worker process spawned with ``cfg`` (the
    node's parameters as JSON), its header, its frames and torque answers, its end."""

    def __init__(self, cfg: dict):
        import json
        import subprocess
        import sys
        self._json = json
        self.proc = subprocess.Popen([sys.executable, "-m", "flexobs_plant.sim_worker", json.dumps(cfg)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0)
        self.stdin = self.proc.stdin
        self._unpack = None
        self._frame = 0

    def header(self) -> dict:
        """The worker's JSON header (blocks until the plant is built: seconds); ValueError if
        the worker wrote none (it failed to start)."""
        head = self._json.loads(self.proc.stdout.readline())
        if "ready" in head:
            self._unpack = unpacker(head["ready"])
            self._frame = 8 * sum(head["ready"].values())
        return head

    def _read(self, n: int) -> bytes:
        b = _read_exact(self.proc.stdout, n)
        if b is None:
            raise EOFError("plant simulation process exited")
        return b

    def read_frame(self) -> dict:
        """The next sample's frame, unpacked (EOFError once the worker exited)."""
        return self._unpack(self._read(self._frame))

    def read_failure(self) -> str:
        """The failure message that follows the first frame with failed = 1."""
        line = self.proc.stdout.readline()
        try:
            return self._json.loads(line)["failure"]
        except (ValueError, KeyError, TypeError):
            return f"simulation failed (unreadable report {line[:200]!r})"

    def read_torques(self, n_act: int):
        """(measured, applied) torques of the command just sent (external mode)."""
        a = np.frombuffer(self._read(16 * n_act), dtype=float)
        return a[:n_act], a[n_act:]

    def close(self) -> None:
        """Close the pipes (the worker exits when its stdin closes), kill it if it lingers."""
        import subprocess
        proc = self.proc
        for f in (proc.stdin, proc.stdout):
            try:
                f.close()
            except OSError:
                pass
        try:
            proc.wait(2.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(3.0)


def _warm_up(plant) -> None:
    """One sample on a copy: one-time costs (numba compilation, caches) before the clock runs."""
    import copy
    try:
        p = copy.deepcopy(plant)
        if p.input_mode == "external":   # the closed loop's calls too (first real command)
            p.command(np.zeros(len(p.torque_names)))
            p.measure_torques()
            p.applied_torques()
        p.advance()
        p.measure()
    except Exception:  # noqa: BLE001 - not fatal; the real plant reports real errors
        pass


def main(argv=None) -> int:
    import json
    import sys
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from flexobs_ros.realtime import apply_worker_priority, freeze_startup_heap, reset_scheduling
    reset_scheduling()   # builds at normal priority (seconds of CPU: not ahead of the other nodes)
    cfg = json.loads((argv or sys.argv[1:])[0])
    out, inp = sys.stdout.buffer, sys.stdin.buffer
    try:
        plant = build_plant(cfg)
    except Exception as e:  # noqa: BLE001 - reported to the node, which exits with it
        out.write((json.dumps({"error": f"{type(e).__name__}: {e}"}) + "\n").encode())
        out.flush()
        return 1
    _warm_up(plant)
    freeze_startup_heap()   # no full-heap GC pauses while it must stay ahead of the clock
    # external input: the integration of [t_k, t_k+1) starts only when command k arrives, so
    # the worker is on the closed loop's critical path: SCHED_FIFO one above the nodes'
    # threads (flexobs_ros.realtime.worker_priority); reference input (computes `lead` samples
    # ahead): normal scheduler
    why = apply_worker_priority(int(cfg.get("realtime_priority", 0)), cfg["input_mode"] == "external")
    if why:
        print(f"flexobs_plant.sim_worker: realtime priority: {why}; normal scheduler", file=sys.stderr,
              flush=True)
    profiled = None
    if cfg.get("sensor_profile"):
        from flexobs_core.simulation.plant import ProfiledPlant
        # the truth message carries no curvatures: computed at the strain instants only
        profiled = profiled_frames(ProfiledPlant(plant, cfg["sensor_profile"], seed=cfg["seed"],
                                                 true_curvatures=False))
    s = plant.measure() if profiled is None else None
    ps = next(profiled) if profiled is not None else None
    s = s if ps is None else ps.sample
    sizes = {"t": 1, "angles": s.angles.size, "curvatures": s.curvatures.size,
             "torques": s.torques.size, "applied_torques": s.true_torques.size, "x": s.x.size, "v": s.v.size, "tip": 2, "tip_elastic": 2,
             "tip_elastic_velocity": 2, "sim_status": 3, "saturated": len(plant.torque_names),
             "rejected": len(plant.torque_names)}
    if profiled is not None:
        sizes.update(t_ns=1, streams=3, stamps=3)
    n_act = len(plant.torque_names)
    external = cfg["input_mode"] == "external"
    try:
        out.write((json.dumps({"ready": sizes, "torque_limits": plant.torque_limits.tolist()}) + "\n").encode())
        out.write(pack(s, plant) if ps is None else pack_profiled(ps, plant))
        out.flush()
        reported = False
        while True:
            credit = _read_exact(inp, 8 * n_act)
            if credit is None:
                return 0
            if external:
                plant.command(np.frombuffer(credit, dtype=float))
                out.write(np.concatenate([plant.measure_torques(), plant.applied_torques()]).astype(float).tobytes())
                out.flush()
            if profiled is not None:   # one frame per credit, integrating as needed
                out.write(pack_profiled(next(profiled), plant))
            else:
                plant.advance()   # a failing simulation does not raise: the plant holds (Plant.failure)
                out.write(pack(plant.measure(), plant))
            if plant.failure is not None and not reported:
                out.write((json.dumps({"failure": plant.failure.message}) + "\n").encode())
                reported = True
            out.flush()
    except (BrokenPipeError, ConnectionResetError):
        return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The plant system: the "real mechanism" (full model + Newmark at 0.1 ms) with its sensors.

Paper sec. 4.2: measurements at 500 Hz of the three ERLS angles q1, q2, q3 and of the
curvatures at the midpoints of links 1, 2, 4 (the mechanism's ``sensors``), plus the applied
torques, all with Gaussian noise of Table 3's sigma and a 24-bit ADC over +-10 V
(``sensors.SensorChain``).  Any mechanism: the noise, the gains and the ADC come from its file
(``sensors.noise_sigma``, ``sensors.mechanism_gains``, ``adc``; SCHEMA.md).  No ROS, no clock: ``advance()`` moves the time
``t`` (float seconds) by one sample period.

Inputs: ``input_mode="reference"`` applies the rigid computed torques of the reference motion
(the mechanism's ``motion:``, the six-bar's semicircle; zero-order hold at the sample rate,
evaluated at the sample instant); ``"external"`` applies the last ``command()`` (NaN entries =
no command = zero torque on that motor) and needs no motion: it starts at rest at ``ref.q(0)``
when a ``ref`` is given, else at ``q0`` (default q*).
Sample order in a closed loop (``"external"``): ``s = measure()`` (angles, curvatures and
truth at t), then ``command(tau)`` (the command that holds over [t, t + dt)), then
``measure_torques()`` (the measured torques *of that command*, with the noise this sample's
``measure()`` drew for the torque channels: no new draw, so open and closed loops with the
same seed see the same noise on every channel), then ``advance()``.  ``measure().torques`` is
the command latched when ``measure()`` ran; in reference mode both are the same reading.
``applied_torques()`` is the same torque exactly (no sensor): the input of an estimator fed
the commands (``torque_input="applied"``).
``end_mode`` after the motion: ``"hold"`` (zero torque, the mechanism rings down) or
``"repeat"`` (the motion is played backwards, then forwards again, ...: rest-to-rest, and
the rigid torques of a time-reversed motion are the time-reversed torques).

Actuator limits (a real drive saturates): every torque applied, commanded or reference, is
clipped to +-``torque_limits`` (the mechanism's ``torque_limit`` per actuator; where absent,
the full scale of the torque sensor channel, ``adc_range / gains["torque"]``: SCHEMA.md);
``saturated`` counts, per actuator, the sample intervals integrated with a clipped torque.
A command entry of +-inf is rejected (zero torque on that motor, counted in
``rejected_commands``), as NaN is "no command"; no non-finite torque is ever integrated.

Simulation failures: when the integration of an interval still fails (``KinematicsError``: the
loop closure leaves its assembly branch, ``FloatingPointError``: diverged, a singular
iteration matrix, ...), ``advance()`` does not raise: the state goes back to the last good
sample (t_k: x, v and the loop-closure warm start), ``failure`` records when and why
(:class:`SimulationFailure`) and from then on the plant *holds* that state: ``t`` moves on,
``measure()`` reads the held state (fresh sensor noise), nothing is integrated again.  The
caller decides (the plant node: report, keep publishing the held state or exit).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flexobs_core.model.full_model import FullModel
from flexobs_core.model.mechanism import DEFAULT_ADC
from flexobs_core.simulation.integrators import Newmark
from flexobs_core.simulation.sensors import SensorChain, mechanism_gains, noise_sigma
from flexobs_core.simulation.trajectory import ReferenceMotion

#: Sensor gains to volts of the 24-bit ADC (+-10 V) when a file gives none (its ``adc.gains``).
#: Chosen so the signals of the six-bar's motion use a good part of the range without clipping:
#: torques +-20 N m, angles +-6.6 rad (no offset), curvatures +-0.1 1/m.  The LSB is 1.19 uV,
#: i.e. 6e-7 N m, 8e-7 rad and 1.2e-8 1/m: far below Table 3's sigma (quantisation is visible
#: only with noise off).
DEFAULT_GAINS = DEFAULT_ADC["gains"]


#: what an integration interval may raise when the mechanism leaves its model's validity
#: (KinematicsError is a RuntimeError, LinAlgError a ValueError, FloatingPointError an
#: ArithmeticError); anything else is a bug and propagates
SIMULATION_ERRORS = (ArithmeticError, RuntimeError, ValueError)


@dataclass(frozen=True)
class SimulationFailure:
    """An integration interval that failed: the plant holds the state of ``held_t``."""

    t: float        # integrator time at the failing step [s]
    held_t: float   # time of the last good sample, the state held from then on [s]
    cause: str      # "ExceptionType: message"

    @property
    def message(self) -> str:
        return (f"simulation failed at t={self.t:.6f} s ({self.cause}); holding the state of "
                f"t={self.held_t:.6f} s")


@dataclass
class Sample:
    """One 500 Hz sample: what the sensors read, and the simulator's truth (for evaluation)."""

    t: float
    angles: np.ndarray        # measured ERLS joint angles [rad]
    curvatures: np.ndarray    # measured curvatures [1/m]
    torques: np.ndarray       # measured applied torques [N m] (held over [t, t + dt))
    true_torques: np.ndarray
    x: np.ndarray             # truth: [q; u]
    v: np.ndarray             # truth: velocities
    tip: np.ndarray           # truth: absolute tip position [m]
    tip_elastic: np.ndarray   # truth: tip elastic displacement (global axes) [m]
    tip_elastic_velocity: np.ndarray
    true_curvatures: np.ndarray


def sensor_layout(mech):
    """Names and kinds of the measured outputs y, in the mechanism's sensor order."""
    angles = [(s.name, mech.q_names.index(s.coordinate)) for s in mech.sensors if s.type == "angle"]
    curv = [s.name for s in mech.sensors if s.type == "curvature"]
    return angles, curv


class Plant:
    """Full-order truth + sensors, stepped one sample at a time (see module docstring)."""

    def __init__(self, model: FullModel, ref: ReferenceMotion | None = None, sample_dt: float = 2e-3,
                 h: float = 1e-4, noise: bool = True, seed: int | None = 0, adc_bits: int | None = None,
                 adc_range: float | None = None, input_mode: str = "reference", end_mode: str = "hold",
                 gains: dict | None = None, sigma: dict | None = None, q0=None):
        if input_mode not in ("reference", "external"):
            raise ValueError(f"input_mode must be 'reference' or 'external', got {input_mode!r}")
        if end_mode not in ("hold", "repeat"):
            raise ValueError(f"end_mode must be 'hold' or 'repeat', got {end_mode!r}")
        ratio = int(round(sample_dt / h))
        if ratio < 1 or abs(ratio * h - sample_dt) > 1e-12:
            raise ValueError(f"sample_dt ({sample_dt}) must be an integer multiple of h ({h})")
        self.model = model
        mech = model.mech
        if ref is None and input_mode == "reference":
            ref = ReferenceMotion(model)
        self.ref = ref      # None in external mode without a motion
        self.sample_dt, self.h, self.ratio = float(sample_dt), float(h), ratio
        # the grid in integer nanoseconds (stops of ProfiledPlant are exact on it)
        self.h_ns, self.sample_dt_ns = int(round(h * 1e9)), int(round(sample_dt * 1e9))
        self.input_mode, self.end_mode = input_mode, end_mode
        self.angle_sensors, self.curv_names = sensor_layout(mech)
        act = [a.name for a in mech.actuators]
        self.torque_names = act
        names = act + [n for n, _ in self.angle_sensors] + self.curv_names
        # noise of the *nominal* mechanism (the observer's too): the payload factor of the truth
        # must not change the sensors.  An explicit ``sigma`` must name every channel
        if sigma is None:
            nominal = model.payload_factor == 1.0 and getattr(model, "E_scale", 1.0) == 1.0
            sigma = noise_sigma(mech, model if nominal else None)
        unknown = sorted(set(sigma) - set(names))
        if unknown:
            raise ValueError(f"sigma names unknown channel(s) {unknown}; the channels are {names}")
        gain_by_name = mechanism_gains(mech, gains)
        adc_bits = mech.adc["bits"] if adc_bits is None else adc_bits
        adc_range = mech.adc["range_v"] if adc_range is None else adc_range
        self.sensors = SensorChain(names, dict(sigma), gain_by_name, bits=adc_bits, v_range=adc_range,
                                   seed=seed, noise=noise)
        self.sensor_names = names
        # drive saturation per actuator [N m]: the mechanism's, else the torque channel's full scale
        self.torque_limits = np.array([a.torque_limit if a.torque_limit is not None
                                       else float(adc_range) / gain_by_name[a.name]
                                       for a in mech.actuators], float)
        self.saturated = np.zeros(len(act), np.int64)          # intervals clipped, per actuator
        self.rejected_commands = np.zeros(len(act), np.int64)  # +-inf command entries, per actuator
        self.failure: SimulationFailure | None = None
        x0 = np.zeros(model.n)
        if self.ref is not None:
            x0[: model.n_q] = self.ref.q(0.0)
        else:
            x0[: model.n_q] = mech.q_star if q0 is None else np.asarray(q0, float)
        self._cmd = np.zeros(len(act))
        self.integ = Newmark(model, h, x0=x0, tau0=self._torque(0.0))
        self.k = 0

    @property
    def t(self) -> float:
        return self.k * self.sample_dt

    def command(self, tau) -> None:
        """External torque command (input_mode='external'); NaN = no command (zero torque),
        +-inf rejected (zero torque, counted in ``rejected_commands``); applied clipped to
        +-``torque_limits``."""
        tau = np.asarray(tau, float)
        if tau.shape != self._cmd.shape:
            raise ValueError(f"torque command must have {self._cmd.size} values, got shape {tau.shape}")
        self.rejected_commands += np.isinf(tau)
        self._cmd = np.where(np.isfinite(tau), tau, 0.0)

    def _torque(self, t: float) -> np.ndarray:
        """The torque applied over [t, t + dt): the input, clipped to the drives' limits."""
        return np.clip(self._input(t), -self.torque_limits, self.torque_limits)

    def _input(self, t: float) -> np.ndarray:
        """The torque asked for over [t, t + dt) (command or reference), before saturation."""
        if self.input_mode == "external":
            return self._cmd.copy()
        T = self.ref.duration
        if self.end_mode == "hold" or t < T:
            return self.ref.torque(t) if t < T else np.zeros_like(self._cmd)
        cycle, tau = divmod(t, T)
        return self.ref.torque(T - tau if int(cycle) % 2 else tau)

    def measure(self) -> Sample:
        """Sensor readings and truth at the current time t."""
        return self.measure_state(self.t, self.integ.x, self.integ.v, self._torque(self.t))

    def measure_state(self, t: float, x: np.ndarray, v: np.ndarray, tau: np.ndarray,
                      chains=None, true_curvatures: bool = True) -> Sample:
        """Sensor readings and truth of the state (x, v) under the applied torque tau at time t.

        ``chains``: None = every channel through the plant's one sensor chain (one draw, the
        order torques, angles, curvatures: :meth:`measure`); else a mapping stream -> SensorChain
        (``"torques"``, ``"joints"``, ``"curvatures"``) of the streams sampled now: only those
        draw noise, the other readings are NaN (:class:`ProfiledPlant`).  ``true_curvatures``
        False: the true curvatures are computed only when the curvatures are read (NaN
        otherwise; a third of the plant's time per instant goes there)."""
        m = self.model
        q = x[: m.n_q]
        if true_curvatures or chains is None or "curvatures" in chains:
            kappa = m.curvature_matrix(q) @ x[m.n_q:]
        else:
            kappa = np.full(len(self.curv_names), np.nan)
        ang = q[[i for _, i in self.angle_sensors]]
        na, nq = len(self.torque_names), len(self.angle_sensors)
        if chains is None:
            y = self.sensors.measure(np.concatenate([tau, ang, kappa]))
            meas = y[na:na + nq], y[na + nq:], y[:na]
        else:
            meas = tuple(chains[s].measure(true) if s in chains else np.full(true.size, np.nan)
                         for s, true in (("joints", ang), ("curvatures", kappa), ("torques", tau)))
        vel = np.array([v[m.n_q + i] if i >= 0 else 0.0 for i in m.tip_u])
        return Sample(t, *meas, tau, x.copy(), v.copy(), m.tip_position(x), m.tip_elastic(x), vel, kappa)

    def measure_torques(self) -> np.ndarray:
        """Measured torques [N m] of the torque applied over [t, t + dt) (the command latched
        now, in external mode), with the torque-channel noise of this sample's :meth:`measure`
        (call that first); only the sensor chain runs, no truth is computed."""
        na = len(self.torque_names)
        return self.sensors.requantize(self._torque(self.t), np.arange(na))

    def applied_torques(self) -> np.ndarray:
        """The torque actually applied over [t, t + dt) [N m], exact (no sensor): the latched
        command in external mode (NaN entries already zero), the reference torque otherwise.
        What a closed loop knows without a torque sensor (``torque_input="applied"``)."""
        return self._torque(self.t)

    def advance(self, stops_ns=()) -> list[tuple[np.ndarray, np.ndarray]]:
        """Integrate one sample period with the torque held (ZOH) from the current sample.

        ``stops_ns``: sorted instants inside the period, in integer nanoseconds after its start
        (each in ``[0, sample_dt)``); returns the truth ``(x, v)`` at each (dense output of the
        Newmark steps, :func:`hermite_state`; exact at the steps' own instants), for sensors that
        sample off the integrator's grid (:class:`ProfiledPlant`).  Without stops the period is
        one kernel call, as before; with stops the same steps, split at the stops' steps.

        Never raises for a failing simulation: see the module docstring (``failure``); the
        stops of a failed or held period read the held state."""
        wanted = self._input(self.t)
        self.saturated += np.abs(wanted) > self.torque_limits
        states = None
        if self.failure is None:
            states = self._integrate(np.clip(wanted, -self.torque_limits, self.torque_limits), stops_ns)
        if states is None:
            states = [(self.integ.x.copy(), self.integ.v.copy()) for _ in stops_ns]
        self.k += 1
        return states

    def _integrate(self, tau: np.ndarray, stops_ns=()) -> list | None:
        integ, kin, nq = self.integ, self.model.kin, self.model.n_q
        # the last good state, to hold on a failure: a cache hit after measure(); the closure's
        # warm start is shared with the integrator, which leaves it wherever it failed
        z = kin.state(integ.x[:nq]).z.copy()
        good = (integ.x.copy(), integ.v.copy(), integ.a.copy(), integ.t)
        try:
            if len(stops_ns):
                out = self._steps_with_stops(tau, stops_ns)
            else:
                integ.advance(tau, self.ratio)  # = ratio step() calls, one kernel call
                out = []
            kin.state(integ.x[:nq])         # the new state must close too (measure() needs it)
            return out
        except SIMULATION_ERRORS as e:
            t_fail = integ.t
            integ.x, integ.v, integ.a, integ.t = good
            kin.solve(good[0][:nq], z_guess=z)   # warm start back at the held state (from its solution)
            self.failure = SimulationFailure(t_fail, self.t, f"{type(e).__name__}: {e}")
            return None

    def _steps_with_stops(self, tau, stops_ns) -> list:
        """The period's ``ratio`` steps, with the state read at every stop on the way: at a
        step's instant the step's state, between two steps the cubic Hermite of them."""
        integ, h_ns = self.integ, self.h_ns
        done, prev, out = 0, None, []
        for off in stops_ns:
            off = int(off)
            if not 0 <= off < self.sample_dt_ns:
                raise ValueError(f"stop {off} ns outside the sample period [0, {self.sample_dt_ns}) ns")
            g = -(-off // h_ns)            # the step at or after the stop
            if g > done:
                if g - done > 1:
                    integ.advance(tau, g - done - 1)
                prev = (integ.x, integ.v)     # fresh arrays after every step
                integ.advance(tau, 1)
                done = g
            r = off - (g - 1) * h_ns
            if r == h_ns or g == 0:        # on the grid: the step's own state
                out.append((integ.x.copy(), integ.v.copy()))
            else:
                out.append(hermite_state(prev[0], prev[1], integ.x, integ.v, r / h_ns, self.h))
        if done < self.ratio:
            integ.advance(tau, self.ratio - done)
        return out


def hermite_state(x0, v0, x1, v1, s: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Dense output of one Newmark step [t0, t0 + h] at t0 + s h (0 < s < 1): positions by the
    cubic Hermite of (x, v) at both ends, velocities its time derivative (so v = dx/dt holds
    along the output).

    With the trapezoidal rule (beta 1/4, gamma 1/2) x1 - x0 = h (v0 + v1) / 2, so the cubic
    reduces to the step's own constant-average-acceleration parabola and its derivative is
    linear in v.  (The Hermite of (v, a) for the velocities was 20x worse at an input period's
    first step: a jumps with the held torque there, and a0 is the old torque's.)  Measured
    against integrating the step to the instant (test_sensor_profile, docs/sensor_profiles.md):
    angles <= 1.5e-12 rad, curvatures <= 1.2e-10 1/m, joint rates <= 6e-8 rad/s."""
    s2, s3 = s * s, s * s * s
    h00, h10, h01, h11 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, 3 * s2 - 2 * s3, s3 - s2
    d00, d10, d01, d11 = 6 * (s2 - s), 3 * s2 - 4 * s + 1, 6 * (s - s2), 3 * s2 - 2 * s
    x = h00 * x0 + (h10 * h) * v0 + h01 * x1 + (h11 * h) * v1
    v = (d00 / h) * x0 + d10 * v0 + (d01 / h) * x1 + d11 * v1
    return x, v


@dataclass
class ProfiledSample:
    """The readings of one instant of a :class:`ProfiledPlant`: the streams sampled there, their
    stamps (the instant + the stream's clock offset) and the sample (readings of the other
    streams NaN; the truth at the instant)."""

    t_ns: int                 # true instant [ns of run time]
    streams: tuple            # streams sampled now, of flexobs_core.simulation.sensor_profile.STREAMS
    stamps: dict              # stream -> stamp [ns of run time]
    sample: Sample


class ProfiledPlant:
    """A :class:`Plant` whose sensors sample as a :class:`~flexobs_core.simulation.sensor_profile.SensorProfile`
    says: each stream at its own instants (rate, offset, jitter, dropouts), stamped with the
    instant + its clock offset; the truth at every instant of any stream.

    The plant's ``sample_dt`` is the *input* period (the torque is held over it, as before:
    the physics does not depend on the profile); :meth:`step` integrates one input period and
    returns the samples of every instant in it, in time order.  Off the integrator's grid the
    state comes from the dense output of the Newmark steps (:func:`hermite_state`).

    Noise: an aligned profile whose rate is the input rate reads every channel through the
    plant's one sensor chain exactly as :meth:`Plant.measure` (the plant before #17, same
    numbers); any other profile gives every stream a chain of its own, seeded from
    ``SeedSequence(seed).spawn(3)`` (joints, curvatures, torques), with the plant's sigma except
    where the profile's ``sigma`` overrides it.  Torques are read at their instants: the torque
    applied then (held over the input period) + noise.  ``true_curvatures`` False: the samples'
    ``true_curvatures`` only at the curvature stream's instants (NaN elsewhere: the plant node,
    whose truth message carries none)."""

    def __init__(self, plant: Plant, profile, seed: int | None = 0, true_curvatures: bool = True):
        from flexobs_core.simulation.sensor_profile import (
            STREAMS,
            StreamClock,
            check_channels,
            load_sensor_profile,
        )
        from flexobs_core.simulation.sensors import SensorChain
        self.plant = plant
        self.true_curvatures = true_curvatures   # False: only at the curvature stream's instants
        self.profile = profile = load_sensor_profile(profile)
        channels = {"joints": [n for n, _ in plant.angle_sensors], "curvatures": list(plant.curv_names),
                    "torques": list(plant.torque_names)}
        check_channels(profile, channels)
        self.channels = channels
        self.clocks = {s: StreamClock(profile.stream(s), i, profile.seed) for i, s in enumerate(STREAMS)}
        self.clock_offset_ns = {s: int(round(profile.stream(s).clock_offset_s * 1e9)) for s in STREAMS}
        rate = profile.joints.rate_hz
        self.legacy = profile.aligned and abs(rate * plant.sample_dt - 1.0) < 1e-12
        self.chains = None
        if not self.legacy:
            sc = plant.sensors
            idx = {n: i for i, n in enumerate(sc.names)}
            seeds = np.random.SeedSequence(seed).spawn(3) if seed is not None else [None] * 3
            self.chains = {}
            for s, ss in zip(STREAMS, seeds, strict=True):
                names = channels[s]
                sig = {n: profile.stream(s).sigma.get(n, float(sc.sigma[idx[n]])) for n in names}
                gain = {n: float(sc.gain[idx[n]]) for n in names}
                self.chains[s] = SensorChain(names, sig, gain, bits=sc.bits, v_range=sc.v_range,
                                             seed=ss, noise=sc.noise)
        self.order = STREAMS

    @property
    def t_ns(self) -> int:
        """Start of the next input period [ns]."""
        return self.plant.k * self.plant.sample_dt_ns

    def step(self) -> list[ProfiledSample]:
        """The samples of every instant in the input period [t, t + sample_dt), then advance."""
        p = self.plant
        t0 = self.t_ns
        end = t0 + p.sample_dt_ns
        by_t: dict[int, list[str]] = {}
        for s in self.order:
            for t in self.clocks[s].take_before(end):
                by_t.setdefault(t, []).append(s)
        if self.legacy:                      # aligned at the input rate: Plant.measure, as before
            out = []
            if by_t:
                out.append(self._wrap(t0, by_t[t0], p.measure()))
            p.advance()
            return out
        instants = sorted(by_t)
        tau = p._torque(p.t)
        states = p.advance([t - t0 for t in instants])
        out = []
        for t, (x, v) in zip(instants, states, strict=True):
            chains = {s: self.chains[s] for s in by_t[t]}
            out.append(self._wrap(t, by_t[t], p.measure_state(t * 1e-9, x, v, tau, chains,
                                                              self.true_curvatures)))
        return out

    def _wrap(self, t_ns: int, streams, sample: Sample) -> ProfiledSample:
        streams = tuple(streams)
        return ProfiledSample(t_ns, streams, {s: t_ns + self.clock_offset_ns[s] for s in streams}, sample)

"""Offline estimation study on a sensor profile (issue #17): the plant's streams as a real
robot's drivers would deliver them, fused by :class:`~flexobs_core.estimation.estimator.EstimatorCore`.

``run_profile_study`` is ``study.run_study`` with the measurement path of the live system:
the full model as the real mechanism (payload x ``payload_factor``), sampled per stream at the
instants of a :class:`~flexobs_core.simulation.sensor_profile.SensorProfile` (:class:`~flexobs_core.simulation.plant.ProfiledPlant`),
turned into the event stream ``[(stamp_ns, kind, names, values)]`` in stamp order (kinds
``angles``, ``curvatures``, ``torques``: what the estimator node receives on its three topics),
fed part by part to ``EstimatorCore.add`` (then ``flush()``), the estimates collected against
the truth at their stamps.  With the ``aligned`` profile this is exactly ``run_study``'s loop
(same estimates, bit for bit: ``test_profile_study``).

Truth at an estimate's stamp: the plant's truth at that instant (every stamp of a profile
without clock offsets is a sample instant).  A stream with a ``clock_offset_s`` stamps
instants that are not its own: the truth there is interpolated linearly between the truth at
the neighbouring instants of the run (counted in ``truth_interpolated``).

Stamps: ``T0_NS`` + the run time in ns (an epoch far from 0, so negative clock offsets stay
valid stamps; the core's filter time is relative to its first stamp, so T0 changes nothing).
"""
from __future__ import annotations

import time

import numpy as np

from flexobs_core.model.full_model import FullModel
from flexobs_core.simulation.plant import Plant, ProfiledPlant
from flexobs_core.simulation.sensor_profile import KIND, load_sensor_profile
from flexobs_core.simulation.trajectory import ReferenceMotion
from flexobs_core.studies.results import StudyResult, metrics

#: stamp of run time 0 [ns] (1.7e9 s: a plausible ROS time)
T0_NS = 1_700_000_000 * 10**9

_KEYS = ("q", "q_dot", "tip_elastic", "tip_elastic_velocity", "tip", "curvatures")


def simulate_profile(profile, payload_factor: float = 1.0, seed: int = 0, duration: float | None = None,
                     settle: float = 0.5, mechanism=None, ref: ReferenceMotion | None = None,
                     noise: bool = True, input_dt: float = 2e-3):
    """Simulate the plant under a sensor profile over the motion (+ settle).

    Returns ``(events, truth, names)``: ``events`` the parts ``(stamp_ns, kind, values)`` in
    stamp order (ties: instant order, then angles, curvatures, torques); ``truth`` a dict
    ``instant_ns -> Sample`` of every instant of any stream; ``names`` kind -> channel names.
    The torque input is held over ``input_dt`` (the plant's sample period before #17: the truth
    is the same for every profile)."""
    profile = load_sensor_profile(profile)
    truth_model = FullModel(mechanism, payload_factor=payload_factor)
    ref = ref or ReferenceMotion(FullModel(mechanism), duration=duration)
    plant = Plant(truth_model, ref, sample_dt=input_dt, seed=seed, noise=noise)
    pp = ProfiledPlant(plant, profile, seed=seed)
    n = int(round((ref.duration + settle) / plant.sample_dt)) + 1
    t_end = (n - 1) * plant.sample_dt_ns          # run_study's last sample instant
    names = {KIND[s]: pp.channels[s] for s in pp.channels}
    field = {"joints": "angles", "curvatures": "curvatures", "torques": "torques"}
    events, truth = [], {}
    for _ in range(n):
        for ps in pp.step():
            if ps.t_ns > t_end:
                break
            truth[ps.t_ns] = ps.sample
            for s in ps.streams:
                events.append((T0_NS + ps.stamps[s], ps.t_ns, KIND[s], getattr(ps.sample, field[s])))
    order = {"angles": 0, "curvatures": 1, "torques": 2}
    events.sort(key=lambda e: (e[0], e[1], order[e[2]]))
    return [(st, kind, v) for st, _, kind, v in events], truth, names


def _truth_at(truth: dict, instants: np.ndarray, t_ns: int, observer):
    """The truth values (_KEYS) at instant t_ns: exact at a sample instant, else linear
    between its neighbours (clock offsets); second value: interpolated or not."""
    s = truth.get(t_ns)
    nq = observer.full.n_q
    if s is not None:
        return (s.x[:nq], s.v[:nq], s.tip_elastic, s.tip_elastic_velocity, s.tip, s.true_curvatures), False
    i = int(np.clip(np.searchsorted(instants, t_ns), 1, instants.size - 1))
    a, b = truth[int(instants[i - 1])], truth[int(instants[i])]
    w = (t_ns - instants[i - 1]) / (instants[i] - instants[i - 1])
    lin = lambda u, v: (1 - w) * u + w * v  # noqa: E731 - one line per field below
    return (lin(a.x[:nq], b.x[:nq]), lin(a.v[:nq], b.v[:nq]), lin(a.tip_elastic, b.tip_elastic),
            lin(a.tip_elastic_velocity, b.tip_elastic_velocity), lin(a.tip, b.tip),
            lin(a.true_curvatures, b.true_curvatures)), True


def _fft_peaks_uniform(res: StudyResult) -> dict:
    """results.metrics' FFT peaks of the tip elastic displacement, on the estimates resampled
    (linearly) to a uniform grid at their median interval (estimates of a multirate profile
    come at irregular stamps; fft_peak assumes a uniform grid)."""
    from flexobs_core.studies.results import fft_peak
    dt = float(np.median(np.diff(res.t)))
    tu = np.arange(res.t[0], res.t[-1], dt)
    out = {}
    for i, a in enumerate("xy"):
        tr = np.interp(tu, res.t, res.truth["tip_elastic"][:, i])
        es = np.interp(tu, res.t, res.est["tip_elastic"][:, i])
        out[f"tip_{a}"] = {"truth_hz": fft_peak(tu, tr), "estimate_hz": fft_peak(tu, es)}
    return out


def run_profile_study(observer, profile="aligned", payload_factor: float = 1.0, seed: int = 0,
                      duration: float | None = None, settle: float = 0.5, mechanism=None,
                      ref: ReferenceMotion | None = None, noise: bool = True, config=None) -> StudyResult:
    """Plant under ``profile`` -> event stream -> ``EstimatorCore`` (on ``observer``) -> estimates
    against truth at their stamps.  ``config``: an EstimatorConfig (or dict) for the core
    (default: the estimator node's defaults at the observer's filter).  Returns a StudyResult
    (``t``: the estimates' stamps in run time [s]; ``meas``: each stream's last reading at each
    estimate, zero-order held) whose metrics are ``results.metrics`` + the profile, the
    per-stream rates and counts and the core's fusion counters."""
    from flexobs_core.estimation.config import EstimatorConfig
    from flexobs_core.estimation.estimator import EstimatorCore
    profile = load_sensor_profile(profile)
    if config is None:
        config = EstimatorConfig(filter=observer.filter_type, sample_dt=observer.cfg.dt)
    core = EstimatorCore(config, observer=observer)
    events, truth, names = simulate_profile(profile, payload_factor, seed, duration, settle, mechanism,
                                            ref, noise, input_dt=observer.cfg.dt)
    instants = np.array(sorted(truth), dtype=np.int64)
    T, TR, ES = [], {k: [] for k in _KEYS}, {k: [] for k in _KEYS}
    ME = {k: [] for k in ("angles", "curvatures", "torques")}
    last = {k: np.full(len(names[k]), np.nan) for k in ME}
    nis, step_ms, n_interp = [], [], 0
    na = len(observer.angle_idx)

    def collect(outs):
        nonlocal n_interp
        for o in outs:
            t_ns = o["stamp_ns"] - T0_NS
            vals, interp = _truth_at(truth, instants, t_ns, observer)
            n_interp += interp
            e = o["estimate"]
            T.append(t_ns * 1e-9)
            z = np.concatenate([e["p"], e["p_dot"]])
            est = (e["q"], e["q_dot"], e["tip_elastic"], e["tip_elastic_velocity"], e["tip_position"],
                   observer.g(z)[na:])
            for key, tv, ev in zip(_KEYS, vals, est, strict=True):
                TR[key].append(np.array(tv, float))
                ES[key].append(np.array(ev, float))
            for k in ME:
                ME[k].append(last[k].copy())
            if not o["initialized"]:
                nis.append(o["nis"])
                step_ms.append(o["step_ms"])

    wall = time.perf_counter()
    for stamp, kind, v in events:
        last[kind] = v
        collect(core.add(kind, stamp, names[kind], v))
    flush = getattr(core, "flush", None)
    if flush is not None:
        collect(flush())
    wall = time.perf_counter() - wall
    if not T:
        raise RuntimeError(f"sensor profile {profile.name!r}: the estimator produced no estimate "
                           f"from {len(events)} parts (status {core.status(timing=False)})")
    res = StudyResult(np.array(T), {k: np.array(v) for k, v in TR.items()},
                      {k: np.array(v) for k, v in ES.items()}, {k: np.array(v) for k, v in ME.items()},
                      np.array(nis), np.array(step_ms))
    res.metrics = metrics(res, observer)
    if T and np.ptp(np.diff(res.t)) > 1e-9:      # irregular estimate times: FFT on a uniform grid
        res.metrics["fft_peaks"] = _fft_peaks_uniform(res)
    st = core.status(timing=False)
    counts = {k: sum(1 for e in events if e[1] == k) for k in names}
    dur = float(instants[-1] - instants[0]) * 1e-9 if instants.size > 1 else 0.0
    res.metrics.update({
        "payload_factor": payload_factor, "seed": seed, "sensor_profile": profile.name,
        "rates_hz": {KIND[s]: r for s, r in profile.rates().items()},
        "parts": counts, "estimates": len(T),
        "estimate_rate_hz": (len(T) - 1) / dur if dur > 0 else float("nan"),
        "truth_interpolated": int(n_interp),
        "core": {k: st[k] for k in ("samples_estimated", "events_fused", "partial_updates", "torque_events",
                                    "initializations", "stale_resets", "late_parts", "stream_silences",
                                    "torque_stale_predictions", "incomplete_dropped") if k in st},
        "fusion_wall_s": wall,
    })
    return res

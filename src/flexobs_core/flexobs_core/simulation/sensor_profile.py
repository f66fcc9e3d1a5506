"""Sensor profiles: when each measurement stream of the plant samples, and how it is stamped.

A real robot has separate drivers whose samples never share a stamp: encoders through
ros2_control at 1 kHz, a strain-gauge DAQ at its own rate sampling a little later, torques from
motor currents, each with jitter and the odd dropout (issue #17).  A :class:`SensorProfile`
describes that for the three streams of the plant (the paper's measurement vector, sec. 4.2,
split by driver):

==============  =================================  ======================================
stream          estimator kind / ROS topic         channels (six-bar)
==============  =================================  ======================================
``joints``      ``angles`` /flexobs/joint_angles   the angle sensors (q1, q2, q3)
``curvatures``  ``curvatures`` /flexobs/curvatures the strain gauges (gamma1, gamma2, gamma4)
``torques``     ``torques`` /flexobs/measured_...  the actuators' torques (T1, T2, T3)
==============  =================================  ======================================

Per stream (every key optional but ``rate_hz``):

``rate_hz``
    sample rate [Hz], > 0.
``offset_s``
    sampling-instant offset [s], in ``[0, 1/rate_hz)``: sample ``k`` is taken at
    ``offset_s + k / rate_hz`` (+ jitter).  The stamp is the true sampling instant.
``jitter_s``
    width [s] of a uniform, one-sided delay: each sample instant is
    ``offset_s + k / rate_hz + U[0, jitter_s)`` (a driver is late, never early), drawn by
    ``numpy.random.Generator(PCG64(SeedSequence([seed, stream index])))`` with the profile's
    ``seed`` (stream index 0, 1, 2 = joints, curvatures, torques).  ``offset_s + jitter_s`` must
    stay below one period, so a stream's instants are strictly increasing.  The schedule is a
    property of the profile: the noise seed of a run does not change it.
``dropouts``
    list of ``[t_start, t_end]`` windows of run time [s] (``t_start < t_end``, sorted, not
    overlapping): the stream takes no sample at an instant ``t_start <= t < t_end`` (silent).
``clock_offset_s``
    the driver's clock is wrong by this constant [s]: every stamp of the stream is the true
    instant + ``clock_offset_s``.  The estimator cannot know it (nothing in the messages tells):
    it is a *model error* injected on purpose, to see what a badly synchronised DAQ costs.
    Default 0.  The truth is always stamped with the true instant.
``sigma``
    mapping channel name -> noise std (SI units) of this stream's channels; a channel not
    named keeps the mechanism's (its file's ``sigma``, else the defaults of
    :func:`flexobs_core.simulation.sensors.noise_sigma`: Table 3 for the six-bar).

Top level: ``name``, ``description`` (text), ``seed`` (the jitter seed, integer >= 0, default 0)
and the three streams ``joints``, ``curvatures``, ``torques`` (all three required).  Unknown keys
are errors naming them and where.  Shipped profiles (``data/sensor_profiles/``):
``aligned`` (every stream at 500 Hz, one stamp: the plant as before #17), ``drivers``, ``jitter``,
``dropouts``, ``slow_strain`` (see ``docs/sensor_profiles.md``).

Times are float seconds in the files; the schedule is computed in integer nanoseconds
(:func:`measurement_schedule`), so "on the integrator's grid" is an exact test.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

#: the streams, in the order of their jitter seeds and of simultaneous events
STREAMS = ("joints", "curvatures", "torques")
#: the EstimatorCore kind of each stream
KIND = {"joints": "angles", "curvatures": "curvatures", "torques": "torques"}
#: where the shipped profiles live
PROFILE_DIR = Path(__file__).resolve().parents[1] / "data" / "sensor_profiles"

_TOP_KEYS = {"name", "description", "seed", *STREAMS}
_STREAM_KEYS = {"rate_hz", "offset_s", "jitter_s", "dropouts", "clock_offset_s", "sigma"}


class SensorProfileError(ValueError):
    """A malformed sensor profile; the message names the file/key at fault."""


@dataclass(frozen=True)
class StreamProfile:
    """Timing (and optional noise) of one measurement stream; see the module docstring."""

    rate_hz: float
    offset_s: float = 0.0
    jitter_s: float = 0.0
    dropouts: tuple[tuple[float, float], ...] = ()
    clock_offset_s: float = 0.0
    sigma: dict = field(default_factory=dict)

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def silent_at(self, t: float) -> bool:
        """True when ``t`` [s] falls in one of the stream's dropout windows."""
        return any(a <= t < b for a, b in self.dropouts)


@dataclass(frozen=True)
class SensorProfile:
    """The three streams' timing; build with :func:`load_sensor_profile` or
    :func:`profile_from_dict` (validated)."""

    name: str
    joints: StreamProfile
    curvatures: StreamProfile
    torques: StreamProfile
    description: str = ""
    seed: int = 0
    source: str = "<dict>"

    def stream(self, name: str) -> StreamProfile:
        return getattr(self, name)

    @property
    def streams(self) -> dict[str, StreamProfile]:
        return {s: self.stream(s) for s in STREAMS}

    @property
    def aligned(self) -> bool:
        """Every stream at one rate, offset 0, no jitter, no dropout, no clock offset: one stamp
        per sample for all three (the plant before #17; sampled with one sensor chain)."""
        s = [self.stream(n) for n in STREAMS]
        return (len({x.rate_hz for x in s}) == 1 and all(
            x.offset_s == 0 and x.jitter_s == 0 and not x.dropouts and x.clock_offset_s == 0 for x in s))

    def rates(self) -> dict[str, float]:
        return {n: self.stream(n).rate_hz for n in STREAMS}

    def to_dict(self) -> dict:
        """The profile as the YAML/JSON mapping it was read from (validated values)."""
        out = {"name": self.name, "description": self.description, "seed": self.seed}
        for n in STREAMS:
            s = self.stream(n)
            out[n] = {"rate_hz": s.rate_hz, "offset_s": s.offset_s, "jitter_s": s.jitter_s,
                      "dropouts": [list(w) for w in s.dropouts], "clock_offset_s": s.clock_offset_s,
                      "sigma": dict(s.sigma)}
        return out


# ---------------------------------------------------------------------- validation
def _number(v, where: str, *, lo=None, lo_open=False, hi=None, hi_open=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SensorProfileError(f"{where}: must be a number, got {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise SensorProfileError(f"{where}: must be finite, got {v!r}")
    if lo is not None and (x <= lo if lo_open else x < lo):
        raise SensorProfileError(f"{where}: must be {'>' if lo_open else '>='} {lo:g}, got {v!r}")
    if hi is not None and (x >= hi if hi_open else x > hi):
        raise SensorProfileError(f"{where}: must be {'<' if hi_open else '<='} {hi:g}, got {v!r}")
    return x


def _check_keys(d, allowed: set, where: str) -> None:
    if not isinstance(d, dict):
        raise SensorProfileError(f"{where}: must be a mapping, got {type(d).__name__}")
    unknown = sorted(set(d) - allowed, key=str)
    if unknown:
        raise SensorProfileError(f"{where}: unknown key(s) {', '.join(map(str, unknown))}; "
                                 f"allowed: {', '.join(sorted(allowed))}")


def _stream_from_dict(d, where: str) -> StreamProfile:
    _check_keys(d, _STREAM_KEYS, where)
    if "rate_hz" not in d:
        raise SensorProfileError(f"{where}: rate_hz is required")
    rate = _number(d["rate_hz"], f"{where}.rate_hz", lo=0.0, lo_open=True, hi=1e6)
    period = 1.0 / rate
    offset = _number(d.get("offset_s", 0.0), f"{where}.offset_s", lo=0.0, hi=period, hi_open=True)
    jitter = _number(d.get("jitter_s", 0.0), f"{where}.jitter_s", lo=0.0)
    if offset + jitter >= period:
        raise SensorProfileError(f"{where}: offset_s + jitter_s ({offset + jitter:g} s) must be below "
                                 f"one period (1/rate_hz = {period:g} s), so samples stay in order")
    clock = _number(d.get("clock_offset_s", 0.0), f"{where}.clock_offset_s", lo=-1.0, hi=1.0)
    raw = d.get("dropouts") or []
    if not isinstance(raw, list):
        raise SensorProfileError(f"{where}.dropouts: must be a list of [t_start, t_end] windows")
    windows = []
    for i, w in enumerate(raw):
        wh = f"{where}.dropouts[{i}]"
        if not isinstance(w, (list, tuple)) or len(w) != 2:
            raise SensorProfileError(f"{wh}: must be [t_start, t_end], got {w!r}")
        a = _number(w[0], f"{wh}.t_start", lo=0.0)
        b = _number(w[1], f"{wh}.t_end")
        if not b > a:
            raise SensorProfileError(f"{wh}: t_end ({b:g}) must be after t_start ({a:g})")
        if windows and a < windows[-1][1]:
            raise SensorProfileError(f"{wh}: windows must be sorted and not overlap (starts at {a:g} s, "
                                     f"before the previous one ends at {windows[-1][1]:g} s)")
        windows.append((a, b))
    sig = d.get("sigma") or {}
    if not isinstance(sig, dict):
        raise SensorProfileError(f"{where}.sigma: must be a mapping channel -> std")
    sigma = {str(k): _number(v, f"{where}.sigma.{k}", lo=0.0) for k, v in sig.items()}
    return StreamProfile(rate, offset, jitter, tuple(windows), clock, sigma)


def profile_from_dict(data, source: str = "<dict>") -> SensorProfile:
    """Validate a parsed profile (see the module docstring); SensorProfileError naming the key."""
    if data is None:
        raise SensorProfileError(f"{source}: empty profile")
    _check_keys(data, _TOP_KEYS, source)
    missing = [s for s in STREAMS if s not in data]
    if missing:
        raise SensorProfileError(f"{source}: missing stream(s) {', '.join(missing)} "
                                 f"(every profile gives {', '.join(STREAMS)})")
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise SensorProfileError(f"{source}.seed: must be an integer >= 0, got {seed!r}")
    name = data.get("name", Path(source).stem if source != "<dict>" else "custom")
    if not isinstance(name, str) or not name:
        raise SensorProfileError(f"{source}.name: must be a non-empty string, got {name!r}")
    desc = data.get("description", "")
    if not isinstance(desc, str):
        raise SensorProfileError(f"{source}.description: must be text")
    streams = {s: _stream_from_dict(data[s], f"{source}: {s}") for s in STREAMS}
    return SensorProfile(name=name, description=desc.strip(), seed=seed, source=source, **streams)


def shipped_profiles() -> list[str]:
    """Names of the profiles shipped in ``data/sensor_profiles/``."""
    return sorted(p.stem for p in PROFILE_DIR.glob("*.yaml"))


def load_sensor_profile(name_or_path) -> SensorProfile:
    """A shipped profile by name (``aligned``, ``drivers``, ...) or a YAML file by path."""
    if isinstance(name_or_path, SensorProfile):
        return name_or_path
    s = str(name_or_path)
    path = PROFILE_DIR / f"{s}.yaml"
    if "/" in s or s.endswith((".yaml", ".yml")) or not path.is_file():
        path = Path(s)
        if not path.is_file():
            raise SensorProfileError(f"sensor profile {s!r}: neither a shipped profile "
                                     f"({', '.join(shipped_profiles())}) nor a file")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise SensorProfileError(f"{path}: not valid YAML: {exc}") from None
    return profile_from_dict(data, source=str(path))


def check_channels(profile: SensorProfile, channels: dict[str, list[str]]) -> None:
    """Every ``sigma`` key names a channel of its stream (``channels``: stream -> names)."""
    for s in STREAMS:
        bad = sorted(set(profile.stream(s).sigma) - set(channels[s]))
        if bad:
            raise SensorProfileError(f"{profile.source}: {s}.sigma names unknown channel(s) "
                                     f"{', '.join(bad)}; this stream's channels are {', '.join(channels[s])}")


# ---------------------------------------------------------------------- schedule
@dataclass
class Schedule:
    """The sample instants of one run.  Per stream (int64 arrays, nanoseconds of run time):
    ``instants[s]`` the true sampling instants, ``stamps[s]`` their stamps (+ clock offset).
    ``events``: every (instant_ns, stream) of the run, sorted by instant then stream order
    (joints, curvatures, torques); ``union``: the sorted distinct instants (where the truth is
    published)."""

    duration_s: float
    instants: dict[str, np.ndarray]
    stamps: dict[str, np.ndarray]
    events: list[tuple[int, str]]

    @property
    def union(self) -> np.ndarray:
        return np.unique(np.concatenate([self.instants[s] for s in STREAMS]))

    def counts(self) -> dict[str, int]:
        return {s: int(self.instants[s].size) for s in STREAMS}


class StreamClock:
    """The successive true sample instants [int ns of run time] of one stream, generated one at
    a time (an endless run needs no horizon): sample k at ``offset_s + k / rate_hz`` plus its
    jitter draw (one ``uniform(0, jitter_s)`` per sample, in order, from
    ``Generator(PCG64(SeedSequence([seed, index])))``), instants in a dropout window skipped
    (their draws still made, so a dropout does not shift the later jitter)."""

    def __init__(self, st: StreamProfile, index: int, seed: int):
        self.st, self.k = st, 0
        self.rng = (np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, index])))
                    if st.jitter_s > 0 else None)
        self._next = self._draw()

    def _draw(self) -> int:
        st = self.st
        while True:
            t = st.offset_s + self.k / st.rate_hz
            if self.rng is not None:
                t += float(self.rng.uniform(0.0, st.jitter_s))
            self.k += 1
            ns = int(round(t * 1e9))
            if not st.dropouts or not st.silent_at(ns * 1e-9):
                return ns

    def peek(self) -> int:
        """The next instant, not consumed."""
        return self._next

    def take_before(self, end_ns: int) -> list[int]:
        """Every next instant < end_ns (consumed)."""
        out = []
        while self._next < end_ns:
            out.append(self._next)
            self._next = self._draw()
        return out


def stream_instants(st: StreamProfile, duration_s: float, index: int, seed: int) -> np.ndarray:
    """Sorted true sample instants [ns] of one stream in [0, duration_s] (dropouts removed)."""
    return np.array(StreamClock(st, index, seed).take_before(int(round(duration_s * 1e9)) + 1),
                    dtype=np.int64)


def measurement_schedule(profile: SensorProfile, duration_s: float) -> Schedule:
    """Per stream the sorted sample instants (and stamps) in [0, duration_s], and the merged
    event list (see :class:`Schedule`)."""
    if not (math.isfinite(duration_s) and duration_s >= 0):
        raise ValueError(f"duration must be a finite number >= 0, got {duration_s!r}")
    inst, stamps = {}, {}
    for i, s in enumerate(STREAMS):
        st = profile.stream(s)
        inst[s] = stream_instants(st, duration_s, i, profile.seed)
        stamps[s] = inst[s] + int(round(st.clock_offset_s * 1e9))
    order = {s: i for i, s in enumerate(STREAMS)}
    events = sorted(((int(t), s) for s in STREAMS for t in inst[s]), key=lambda e: (e[0], order[e[1]]))
    return Schedule(float(duration_s), inst, stamps, events)

"""Measured signals of the truth: Gaussian noise + ADC quantisation (paper sec. 4.2).

The paper (sec. 4.2) corrupts every sensed signal with zero-mean Gaussian white
noise of the standard deviation of Table 3 and then digitises it with a 24-bit
analog-to-digital converter over a +-10 V input range.  :class:`SensorChain`
does the same for a set of named channels::

    measured = adc(true + N(0, sigma^2))

with the ADC model, per channel of gain ``g`` (V per unit)::

    volts = value * g
    code  = round(volts / LSB),  LSB = 2 v_range / 2^bits
    code  = clip(code, -2^(bits-1), 2^(bits-1) - 1)     (two's-complement codes)
    measured = code * LSB / g

A sample whose code had to be clipped is a *saturated* reading (the input was
outside ``[-v_range, v_range - LSB/2)``): it is flagged and counted per channel.
Note the asymmetry of a real two's-complement ADC: the top code reads
``v_range - LSB``.  ``round`` is round-half-to-even (``numpy.rint``).

Default gains (``DEFAULT_GAIN_V_PER_UNIT``) and what they imply at 24 bits,
``LSB = 20 V / 2^24 = 1.192 uV``:

=========  ===========  ===============  ===============  ===================
channel    gain         full scale       LSB in units     LSB / sigma (Tab.3)
=========  ===========  ===============  ===============  ===================
T1, T2     0.5 V/(N m)  +-20 N m         2.38e-6 N m      1.2e-5, 6.0e-6
T3         0.5 V/(N m)  +-20 N m         2.38e-6 N m      2.4e-3
q1..q3     1.5 V/rad    +-6.67 rad       7.95e-7 rad      2.6e-4 .. 8e-5
gamma*     100 V m      +-0.1 1/m        1.19e-8 1/m      2.4e-4 .. 8e-5
=========  ===========  ===============  ===============  ===================

Expected signal ranges: torques up to ~+-15 N m (7.5 V); ERLS angles in
0..2pi, offset-free (the paper's q* = 1.08, 2.64, 4.71 rad read 1.6, 4.0,
7.1 V; angles beyond +-6.67 rad saturate: wrap them upstream if needed);
curvatures up to ~+-0.05 1/m (5 V).  With 24 bits the LSB is at least ~420
times smaller than sigma on every channel (worst: T3) and the quantisation
error (std ``LSB/sqrt(12)``) ~1450 times, so the measured noise is Gaussian
with the Table-3 sigma to ~1e-6 relative.  Quantisation becomes visible only
with far fewer bits (e.g. 12 bits: LSB = 4.9 mV -> 9.8e-3 N m on T3, ten
times sigma_T3) or with the noise switched off (``noise=False``); the tests
show both.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = [
    "DEFAULT_GAIN_V_PER_UNIT",
    "PAPER_ADC_BITS",
    "PAPER_ADC_RANGE_V",
    "SENSOR_NAMES",
    "TABLE3_SIGMA",
    "TABLE3_UNITS",
    "SensorChain",
    "adc_quantize",
    "lsb_volts",
    "mechanism_gains",
    "noise_sigma",
]

#: Table 3 of the paper: standard deviation of each measurement noise (SI units).
TABLE3_SIGMA: Mapping[str, float] = {
    "T1": 2e-1,  # N m
    "T2": 4e-1,  # N m
    "T3": 1e-3,  # N m
    "q1": 3.1e-3,  # rad
    "q2": 3.5e-3,  # rad
    "q3": 1e-2,  # rad
    "gamma1": 5e-5,  # 1/m
    "gamma2": 8e-5,  # 1/m
    "gamma4": 1.5e-4,  # 1/m
}

#: units of the channels of :data:`TABLE3_SIGMA`
TABLE3_UNITS: Mapping[str, str] = {
    "T1": "N*m",
    "T2": "N*m",
    "T3": "N*m",
    "q1": "rad",
    "q2": "rad",
    "q3": "rad",
    "gamma1": "1/m",
    "gamma2": "1/m",
    "gamma4": "1/m",
}

#: sensor gains to volts (V per SI unit); see the module docstring for ranges
DEFAULT_GAIN_V_PER_UNIT: Mapping[str, float] = {
    "T1": 0.5,  # V/(N m): +-15 N m -> +-7.5 V
    "T2": 0.5,
    "T3": 0.5,
    "q1": 1.5,  # V/rad: +-6.67 rad full scale
    "q2": 1.5,
    "q3": 1.5,
    "gamma1": 100.0,  # V/(1/m): +-0.05 1/m -> +-5 V
    "gamma2": 100.0,
    "gamma4": 100.0,
}

#: channel order of the paper's measurement vector (torques, angles, curvatures)
SENSOR_NAMES: tuple[str, ...] = tuple(TABLE3_SIGMA)

PAPER_ADC_BITS = 24
PAPER_ADC_RANGE_V = 10.0

# ---- default noise of a mechanism file's channels that give no ``sigma`` (SCHEMA.md "Noise")
#: angle sensor: one step of a 12-bit absolute encoder, 2 pi / 4096 = 1.53e-3 rad, as the std
#: (Table 3's angles: 3.1e-3 .. 1e-2 rad; a step is the coarsest reading a drive would use)
DEFAULT_ANGLE_SIGMA = 2.0 * math.pi / 4096
#: strain gauge: 0.5 microstrain of surface strain noise; on a solid circular section of
#: diameter d the curvature is 2 eps / d, so sigma_kappa = 2 * 0.5e-6 / d.  Reproduces Table 3's
#: gamma1, gamma2 of the six-bar within 6 % (d = 18.8, 12.7 mm: 5.3e-5, 7.9e-5 vs 5e-5, 8e-5 1/m)
DEFAULT_STRAIN_SIGMA = 0.5e-6
#: torque measurement: this fraction of the actuator's peak rigid computed torque along the
#: mechanism's own motion (its file's ``motion:`` at its own duration, else the default one),
#: never below TORQUE_SIGMA_FLOOR (an idle actuator).  A fixed value cannot fit every
#: mechanism: Table 3's 0.2 N m is 40 % of the six-bar's peak T1 but 18x a small four-bar's.
DEFAULT_TORQUE_SIGMA_FRACTION = 0.02
TORQUE_SIGMA_FLOOR = 1e-6   # N m


def lsb_volts(bits: int = PAPER_ADC_BITS, v_range: float = PAPER_ADC_RANGE_V) -> float:
    """ADC resolution ``2 v_range / 2^bits`` in volts (24 bit, +-10 V: 1.192 uV)."""
    bits = _check_bits(bits)
    v_range = _check_v_range(v_range)
    return 2.0 * v_range / 2.0**bits


def _check_bits(bits: Any) -> int:
    if isinstance(bits, bool) or not isinstance(bits, (int, np.integer)) or not (
        1 <= bits <= 32
    ):
        raise ValueError(f"bits must be an integer in 1..32, got {bits!r}")
    return int(bits)


def _check_v_range(v_range: Any) -> float:
    try:
        v = float(v_range)
    except (TypeError, ValueError):
        raise ValueError(f"v_range must be a finite float > 0, got {v_range!r}") from None
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"v_range must be a finite float > 0, got {v_range!r}")
    return v


def adc_quantize(
    values: Any,
    gain_v_per_unit: Any,
    bits: int = PAPER_ADC_BITS,
    v_range: float = PAPER_ADC_RANGE_V,
) -> tuple[np.ndarray, np.ndarray]:
    """Pass ``values`` (units) through the ADC; returns ``(measured, saturated)``.

    ``gain_v_per_unit`` broadcasts against ``values`` (per channel on the last
    axis).  No validation beyond ``bits`` and ``v_range``: see
    :class:`SensorChain` for the checked interface.
    """
    bits = _check_bits(bits)
    v_range = _check_v_range(v_range)
    lsb = 2.0 * v_range / 2.0**bits
    gain = np.asarray(gain_v_per_unit, dtype=float)
    values = np.asarray(values, dtype=float)
    code_max = 2.0 ** (bits - 1) - 1.0
    code_min = -(2.0 ** (bits - 1))
    with np.errstate(over="ignore"):  # huge finite inputs -> +-inf -> clipped
        raw = np.rint(values * gain / lsb)
    code = np.clip(raw, code_min, code_max)
    saturated = raw != code
    return code * (lsb / gain), saturated


class SensorChain:
    """Noisy, quantised measurement of a vector of named signals.

    Parameters
    ----------
    names:
        channel names (unique strings), e.g. ``SENSOR_NAMES``.
    sigma:
        noise standard deviation per channel (units), finite and >= 0; a
        scalar broadcasts, a mapping is read by name.
    gain_v_per_unit:
        sensor gain to volts per channel, finite and > 0 (scalar or mapping
        broadcast as for ``sigma``).
    bits, v_range:
        ADC resolution (1..32) and input range +-``v_range`` volts.
    seed:
        seed of the ``numpy.random.Generator(PCG64(seed))`` used for the noise.
    noise:
        False: quantisation only (no random numbers are drawn).

    Attributes
    ----------
    n_clipped:
        saturated samples per channel since construction / :meth:`reset_counters`.
    n_samples:
        measured samples (rows) since then.
    last_saturated:
        boolean flags of the last :meth:`measure`, same shape as its output.
    lsb_units:
        quantisation step per channel in units, ``LSB / gain``.
    full_scale_units:
        ``v_range / gain`` per channel.
    """

    def __init__(
        self,
        names: Sequence[str],
        sigma: Any,
        gain_v_per_unit: Any,
        bits: int = PAPER_ADC_BITS,
        v_range: float = PAPER_ADC_RANGE_V,
        seed: Any = None,
        *,
        noise: bool = True,
    ) -> None:
        if isinstance(names, str):
            raise ValueError("names must be a sequence of channel names, not a string")
        names = tuple(names)
        if len(names) == 0:
            raise ValueError("names must not be empty")
        if not all(isinstance(n, str) and n for n in names):
            raise ValueError(f"names must be non-empty strings, got {names!r}")
        if len(set(names)) != len(names):
            raise ValueError(f"names must be unique, got {names!r}")
        self.names = names
        n = len(names)
        self.sigma = _per_channel(sigma, names, "sigma")
        if not np.all(np.isfinite(self.sigma)) or np.any(self.sigma < 0.0):
            raise ValueError(f"sigma must be finite and >= 0, got {self.sigma!r}")
        self.gain = _per_channel(gain_v_per_unit, names, "gain_v_per_unit")
        if not np.all(np.isfinite(self.gain)) or np.any(self.gain <= 0.0):
            raise ValueError(f"gain_v_per_unit must be finite and > 0, got {self.gain!r}")
        self.bits = _check_bits(bits)
        self.v_range = _check_v_range(v_range)
        self.noise = bool(noise)
        self.lsb_volts = 2.0 * self.v_range / 2.0**self.bits
        self.lsb_units = self.lsb_volts / self.gain
        self.full_scale_units = self.v_range / self.gain
        self.reseed(seed)
        self.last_saturated = np.zeros(n, dtype=bool)
        self.last_noise: np.ndarray | None = None   # noise added by the last measure()
        self.reset_counters()

    @classmethod
    def paper(
        cls,
        names: Sequence[str] = SENSOR_NAMES,
        seed: Any = None,
        *,
        noise: bool = True,
        gains: Mapping[str, float] | None = None,
        bits: int = PAPER_ADC_BITS,
        v_range: float = PAPER_ADC_RANGE_V,
    ) -> SensorChain:
        """Sensors of the paper: Table-3 sigma, default gains, 24 bit, +-10 V."""
        names = tuple(names)
        unknown = [n for n in names if n not in TABLE3_SIGMA]
        if unknown:
            raise ValueError(
                f"unknown channel(s) {unknown}; Table 3 has {list(TABLE3_SIGMA)}"
            )
        g = dict(DEFAULT_GAIN_V_PER_UNIT)
        if gains is not None:
            g.update(gains)
        return cls(
            names,
            {k: TABLE3_SIGMA[k] for k in names},
            {k: g[k] for k in names},
            bits=bits,
            v_range=v_range,
            seed=seed,
            noise=noise,
        )

    @property
    def n_channels(self) -> int:
        return len(self.names)

    def reseed(self, seed: Any) -> None:
        """Restart the noise generator: ``Generator(PCG64(seed))``."""
        self.rng = np.random.Generator(np.random.PCG64(seed))

    def reset_counters(self) -> None:
        self.n_clipped = np.zeros(self.n_channels, dtype=np.int64)
        self.n_samples = 0

    def measure(self, true_values: Any, *, return_saturated: bool = False):
        """Measured values ``adc(true + N(0, sigma^2))``.

        ``true_values``: shape ``(n_channels,)`` or ``(n_samples, n_channels)``
        (finite).  Returns the measured array of the same shape, and with
        ``return_saturated=True`` also the boolean saturation flags.
        Saturated samples are counted in ``n_clipped`` per channel.
        """
        v = np.asarray(true_values, dtype=float)
        n = self.n_channels
        if v.ndim not in (1, 2) or v.shape[-1] != n:
            shape = "(" + ", ".join(str(s) for s in v.shape) + ("," if v.ndim == 1 else "") + ")"
            raise ValueError(
                f"true_values must have shape ({n},) or (n_samples, {n}), got {shape}"
            )
        if not np.all(np.isfinite(v)):
            raise ValueError("true_values must be finite (contains NaN or inf)")
        if self.noise:
            self.last_noise = self.rng.standard_normal(v.shape) * self.sigma
            v = v + self.last_noise
        else:
            self.last_noise = np.zeros(v.shape)
        measured, saturated = adc_quantize(v, self.gain, self.bits, self.v_range)
        self.last_saturated = saturated
        self.n_clipped += saturated.reshape(-1, n).sum(axis=0)
        self.n_samples += 1 if v.ndim == 1 else v.shape[0]
        if return_saturated:
            return measured, saturated
        return measured

    def requantize(self, true_values: Any, channels: Any) -> np.ndarray:
        """Measured values of some ``channels`` (indices) with the noise of the last
        :meth:`measure` on them: ``adc(true + last_noise[channels])``; no new random draw,
        no counter change.  For a signal that is only known after the sample's draw (the
        plant's external torque command, latched after the other channels are read)."""
        idx = np.asarray(channels, dtype=int)
        v = np.asarray(true_values, dtype=float)
        if v.shape != idx.shape or not np.all(np.isfinite(v)):
            raise ValueError(f"true_values must be {idx.size} finite values, got shape {v.shape}")
        noise = 0.0 if self.last_noise is None else np.atleast_2d(self.last_noise)[-1, idx]
        measured, _ = adc_quantize(v + noise, self.gain[idx], self.bits, self.v_range)
        return measured

    def __call__(self, true_values: Any) -> np.ndarray:
        return self.measure(true_values)


def noise_sigma(mech, model=None) -> dict[str, float]:
    """Noise std of every measured channel of a mechanism (actuators' torques, then sensors),
    by name: the file's ``sigma``, else the default rules above.  ``model``: the *nominal*
    FullModel whose motion sizes the default torque noise (built from ``mech`` if needed)."""
    out: dict[str, float] = {}
    need = [a.name for a in mech.actuators if a.sigma is None]
    peak = None
    if need:
        import copy

        from flexobs_core.model.full_model import FullModel
        from flexobs_core.simulation.trajectory import ReferenceMotion
        # on a copy: the caller's model keeps its loop-closure warm start (and its last bits)
        nominal = FullModel(mech) if model is None else copy.deepcopy(model)
        peak = np.max(np.abs(ReferenceMotion(nominal).Tau), axis=0)
    for i, a in enumerate(mech.actuators):
        out[a.name] = a.sigma if a.sigma is not None else max(
            DEFAULT_TORQUE_SIGMA_FRACTION * float(peak[i]), TORQUE_SIGMA_FLOOR)
    for sn in mech.sensors:
        if sn.sigma is not None:
            out[sn.name] = sn.sigma
        elif sn.type == "angle":
            out[sn.name] = DEFAULT_ANGLE_SIGMA
        else:
            d = mech.links[mech.link_index(sn.link)].diameter
            out[sn.name] = 2.0 * DEFAULT_STRAIN_SIGMA / d
    return out


def mechanism_gains(mech, kind_gains: Mapping[str, float] | None = None) -> dict[str, float]:
    """Gain to volts of every measured channel by name: the channel's ``gain``, else its kind's
    (``kind_gains`` overrides the file's ``adc.gains``)."""
    g = dict(mech.adc["gains"], **(kind_gains or {}))
    out = {a.name: a.gain if a.gain is not None else g["torque"] for a in mech.actuators}
    for sn in mech.sensors:
        out[sn.name] = sn.gain if sn.gain is not None else g[sn.type]
    return out


def _per_channel(value: Any, names: tuple[str, ...], what: str) -> np.ndarray:
    n = len(names)
    if isinstance(value, Mapping):
        missing = [k for k in names if k not in value]
        if missing:
            raise ValueError(f"{what} has no entry for channel(s) {missing}")
        value = [value[k] for k in names]
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be numeric, got {value!r}") from None
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape != (n,):
        raise ValueError(f"{what} must be a scalar or have shape ({n},), got {a.shape}")
    return a.copy()

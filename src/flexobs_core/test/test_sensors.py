"""Tests of flexobs_core.simulation.sensors (Gaussian noise + 24-bit ADC, paper sec. 4.2, Table 3)."""

import math

import numpy as np
import pytest

from flexobs_core.simulation.sensors import (
    DEFAULT_GAIN_V_PER_UNIT,
    SENSOR_NAMES,
    TABLE3_SIGMA,
    SensorChain,
    adc_quantize,
    lsb_volts,
)

LSB24 = 20.0 / 2**24


def test_table3_values():
    assert TABLE3_SIGMA == {
        "T1": 0.2,
        "T2": 0.4,
        "T3": 1e-3,
        "q1": 3.1e-3,
        "q2": 3.5e-3,
        "q3": 1e-2,
        "gamma1": 5e-5,
        "gamma2": 8e-5,
        "gamma4": 1.5e-4,
    }
    assert SENSOR_NAMES == tuple(TABLE3_SIGMA)
    assert set(DEFAULT_GAIN_V_PER_UNIT) == set(TABLE3_SIGMA)
    assert lsb_volts() == pytest.approx(1.1920928955078125e-06, rel=0, abs=0)


def test_default_gains_cover_expected_ranges_without_clipping():
    s = SensorChain.paper(noise=False)
    expected_max = {"T": 15.0, "q": 2 * math.pi, "g": 0.05}
    for i, name in enumerate(s.names):
        vmax = expected_max[name[0]] * s.gain[i]
        assert 2.5 <= vmax <= 0.999 * s.v_range, name  # good fraction of +-10 V
    # a full-range signal: nothing clipped
    rng = np.random.default_rng(0)
    lim = np.array([expected_max[n[0]] for n in s.names])
    s.measure(rng.uniform(-1, 1, size=(1000, 9)) * lim)
    assert np.all(s.n_clipped == 0)


def test_24_bit_lsb_is_far_below_sigma_on_every_channel():
    s = SensorChain.paper()
    ratio = s.lsb_units / s.sigma
    assert np.all(ratio < 1.0 / 400.0)
    assert s.names[int(np.argmax(ratio))] == "T3"  # the least favourable channel


def test_quantisation_visible_without_noise():
    s = SensorChain.paper(noise=False)
    rng = np.random.default_rng(1)
    true = rng.uniform(-1, 1, size=(2000, 9)) * s.full_scale_units * 0.9
    m = s.measure(true)
    codes = m / s.lsb_units
    assert np.max(np.abs(codes - np.rint(codes))) < 1e-6  # multiples of LSB/gain
    err = np.abs(m - true)
    assert np.all(err <= 0.5 * s.lsb_units * (1 + 1e-6))
    assert np.max(err / s.lsb_units) > 0.45  # errors really span +-LSB/2
    assert not np.array_equal(m, true)
    # sub-LSB signals
    assert np.all(s.measure(0.4 * s.lsb_units) == 0.0)
    assert np.all(s.measure(-0.4 * s.lsb_units) == 0.0)
    assert np.allclose(s.measure(0.6 * s.lsb_units), s.lsb_units, rtol=1e-12, atol=0)
    assert np.all(s.n_clipped == 0)


def test_quantisation_dominates_with_few_bits():
    # 12 bits: LSB/gain = 9.8e-3 N m on T3, ten times its sigma (1e-3 N m)
    s = SensorChain.paper(names=["T3"], bits=12, seed=3)
    assert s.lsb_units[0] == pytest.approx(20 / 4096 / 0.5)
    m = s.measure(np.zeros((10_000, 1)))
    # half an LSB is 4.9 sigma: the noise is (almost) entirely swallowed
    assert np.mean(m == 0.0) > 0.999
    # at 24 bits the same noise is resolved: essentially no reading is exactly 0
    m24 = SensorChain.paper(names=["T3"], seed=3).measure(np.zeros((10_000, 1)))
    assert np.mean(m24 == 0.0) < 0.01
    assert m24.std() == pytest.approx(1e-3, rel=0.03)


def test_clipping_counted_and_flagged():
    s = SensorChain(["a", "b"], sigma=0.0, gain_v_per_unit=[2.0, 1.0], bits=16, v_range=5.0)
    lsb = 10.0 / 2**16
    true = np.array([[3.0, 0.0], [-2.6, 1.0], [1.0, 7.0], [2.0, -4.0], [1e308, -1e308]])
    m, sat = s.measure(true, return_saturated=True)
    assert sat.tolist() == [[True, False], [True, False], [False, True], [False, False],
                            [True, True]]
    assert s.n_clipped.tolist() == [3, 2]
    assert s.n_samples == 5
    assert np.array_equal(s.last_saturated, sat)
    # saturated readings sit at the top / bottom code
    assert m[0, 0] == pytest.approx((5.0 - lsb) / 2.0, rel=1e-15)
    assert m[1, 0] == pytest.approx(-5.0 / 2.0, rel=1e-15)
    assert m[2, 1] == pytest.approx(5.0 - lsb, rel=1e-15)
    assert m[4, 1] == pytest.approx(-5.0, rel=1e-15)
    # in-range values are untouched by clipping
    assert m[3, 0] == pytest.approx(2.0, abs=lsb / 4) and m[3, 1] == pytest.approx(-4.0, abs=lsb)
    # counters accumulate across calls
    s.measure(np.array([10.0, 0.0]))
    assert s.n_clipped.tolist() == [4, 2] and s.n_samples == 6
    s.reset_counters()
    assert s.n_clipped.tolist() == [0, 0] and s.n_samples == 0


def test_just_below_full_scale_is_not_saturated():
    s = SensorChain(["a"], 0.0, 1.0, bits=8, v_range=1.0)
    lsb = 2.0 / 256
    _, sat = s.measure(np.array([[1.0 - lsb], [1.0 - 0.6 * lsb], [1.0 - 0.4 * lsb], [-1.0]]),
                       return_saturated=True)
    assert sat[:, 0].tolist() == [False, False, True, False]


def test_seed_reproducible_and_different_seeds_differ():
    true = np.tile([1.0, 2.0, 3.0, 0.01, 0.02, 0.03, 1e-3, 2e-3, 3e-3], (50, 1))
    a = SensorChain.paper(seed=42).measure(true)
    b = SensorChain.paper(seed=42).measure(true)
    c = SensorChain.paper(seed=43).measure(true)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.all(np.abs(a - c).max(axis=0) > 0)
    # sequential single-sample calls reproduce too, and reseed restarts
    s = SensorChain.paper(seed=7)
    first = [s.measure(true[0]) for _ in range(3)]
    s.reseed(7)
    again = [s.measure(true[0]) for _ in range(3)]
    assert all(np.array_equal(x, y) for x, y in zip(first, again, strict=True))
    assert not np.array_equal(first[0], first[1])


def test_empirical_sigma_matches_table3():
    s = SensorChain.paper(seed=2024)
    true = np.array([5.0, -3.0, 0.5, 1.0821, 2.6354, 4.7123, 0.01, -0.02, 0.0])
    m = s.measure(np.tile(true, (100_000, 1)))
    err = m - true
    sig = np.array([TABLE3_SIGMA[n] for n in s.names])
    est = err.std(axis=0)
    assert np.all(np.abs(est / sig - 1.0) < 0.02)
    assert np.all(np.abs(err.mean(axis=0)) < 4 * sig / math.sqrt(100_000))
    # channels are independent
    corr = np.corrcoef(err.T)
    assert np.max(np.abs(corr - np.eye(9))) < 0.02


def test_noise_off_draws_nothing_and_is_deterministic():
    s = SensorChain.paper(noise=False, seed=1)
    state = s.rng.bit_generator.state
    x = np.linspace(0.1, 0.9, 9)
    assert np.array_equal(s.measure(x), s.measure(x))
    assert s.rng.bit_generator.state == state


def test_adc_quantize_function_matches_chain():
    rng = np.random.default_rng(5)
    v = rng.uniform(-3, 3, size=(100, 2))
    m, sat = adc_quantize(v, [1.0, 4.0], bits=10, v_range=10.0)
    s = SensorChain(["x", "y"], 0.0, [1.0, 4.0], bits=10, v_range=10.0)
    assert np.array_equal(m, s.measure(v))
    raw = np.rint(v[:, 1] * 4.0 / (20.0 / 1024))
    assert not sat[:, 0].any()
    assert np.array_equal(sat[:, 1], (raw > 511) | (raw < -512))
    assert 0 < sat[:, 1].sum() < 100


def test_mapping_arguments_and_paper_subset():
    s = SensorChain(["q1", "T1"], {"T1": 0.2, "q1": 3e-3}, {"T1": 0.5, "q1": 1.5})
    assert s.sigma.tolist() == [3e-3, 0.2] and s.gain.tolist() == [1.5, 0.5]
    p = SensorChain.paper(names=["gamma4", "q3"], gains={"q3": 1.0})
    assert p.sigma.tolist() == [1.5e-4, 1e-2] and p.gain.tolist() == [100.0, 1.0]
    with pytest.raises(ValueError, match="unknown channel"):
        SensorChain.paper(names=["T9"])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"sigma": [0.1, -0.1]}, "sigma must be finite and >= 0"),
        ({"sigma": [0.1, np.nan]}, "sigma must be finite and >= 0"),
        ({"sigma": [0.1, 0.2, 0.3]}, r"sigma must be a scalar or have shape \(2,\)"),
        ({"gain_v_per_unit": [1.0, 0.0]}, "gain_v_per_unit must be finite and > 0"),
        ({"gain_v_per_unit": [1.0, np.inf]}, "gain_v_per_unit must be finite and > 0"),
        ({"bits": 0}, "bits must be an integer in 1..32"),
        ({"bits": 33}, "bits must be an integer in 1..32"),
        ({"bits": 12.0}, "bits must be an integer in 1..32"),
        ({"v_range": 0.0}, "v_range"),
        ({"v_range": np.nan}, "v_range"),
        ({"names": ["a", "a"]}, "unique"),
        ({"names": "ab"}, "not a string"),
        ({"sigma": {"a": 0.1}}, "no entry for channel"),
    ],
)
def test_constructor_validation(kwargs, match):
    args = {"names": ["a", "b"], "sigma": [0.1, 0.2], "gain_v_per_unit": [1.0, 2.0]}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        SensorChain(**args)


def test_measure_validation():
    s = SensorChain(["a", "b"], 0.1, 1.0, seed=0)
    with pytest.raises(ValueError, match=r"true_values must have shape \(2,\)"):
        s.measure(np.zeros(3))
    with pytest.raises(ValueError, match=r"true_values must have shape"):
        s.measure(np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="finite"):
        s.measure([np.nan, 0.0])
    assert s.n_samples == 0


def test_extreme_bit_counts():
    one = SensorChain(["a"], 0.0, 1.0, bits=1, v_range=1.0)
    m = one.measure(np.array([[0.7], [0.2], [-0.2], [-0.7]]))
    assert m[:, 0].tolist() == [0.0, 0.0, 0.0, -1.0]
    assert one.n_clipped.tolist() == [1]  # 0.7 V rounds to code +1, above the top code 0
    s32 = SensorChain(["a"], 0.0, 1.0, bits=32, v_range=10.0)
    x = 1.234567891
    assert abs(s32.measure(np.array([x]))[0] - x) <= 0.5 * 20 / 2**32

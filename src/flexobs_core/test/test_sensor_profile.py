"""Sensor profiles (issue #17): validation, shipped profiles, schedules, and the plant sampled
at the profile's instants (dense output of the Newmark steps, its error measured)."""
from __future__ import annotations

import numpy as np
import pytest

from flexobs_core.simulation.sensor_profile import (
    STREAMS,
    SensorProfileError,
    load_sensor_profile,
    measurement_schedule,
    profile_from_dict,
    shipped_profiles,
)

SHIPPED = ("aligned", "drivers", "jitter", "dropouts", "slow_strain")


def test_every_named_profile_is_shipped_and_valid():
    assert set(SHIPPED) <= set(shipped_profiles())
    for name in SHIPPED:
        p = load_sensor_profile(name)
        assert p.name == name and p.description
    assert load_sensor_profile("aligned").aligned
    assert not any(load_sensor_profile(n).aligned for n in SHIPPED[1:])


def test_drivers_schedule_rates_and_offsets():
    s = measurement_schedule(load_sensor_profile("drivers"), 1.0)
    assert s.counts() == {"joints": 1001, "curvatures": 500, "torques": 1001}
    assert np.all(np.diff(s.instants["joints"]) == 1_000_000)
    assert np.all(np.diff(s.instants["curvatures"]) == 2_000_000)
    assert s.instants["curvatures"][0] == 300_000
    np.testing.assert_array_equal(s.stamps["torques"], s.instants["torques"])
    # merged: sorted by instant, joints before torques at a shared instant
    ev = s.events
    assert len(ev) == 2502 and ev[:3] == [(0, "joints"), (0, "torques"), (300_000, "curvatures")]
    assert all(a[0] <= b[0] for a, b in zip(ev, ev[1:], strict=False))
    assert s.union.size == 1001 + 500


def test_aligned_schedule_is_one_stamp_per_sample_at_500_hz():
    s = measurement_schedule(load_sensor_profile("aligned"), 3.5)
    for k in STREAMS:
        np.testing.assert_array_equal(s.instants[k], np.arange(1751) * 2_000_000)


def test_jitter_is_uniform_in_its_window_seeded_and_ordered():
    p = load_sensor_profile("jitter")
    s = measurement_schedule(p, 2.0)
    for k, period in (("joints", 1_000_000), ("curvatures", 2_000_000), ("torques", 1_000_000)):
        t = s.instants[k]
        delay = t - np.arange(t.size) * period      # offset + U[0, jitter)
        assert delay.min() >= 100_000 and delay.max() <= 500_000 + (400_000 if k == "curvatures" else 0)
        lo = 100_000 if k != "curvatures" else 400_000
        d = (delay - lo) / 400_000.0
        # U[0, 1): mean 0.5, std 0.2887 (n >= 1000: 4-sigma margins 0.037, 0.03)
        assert abs(d.mean() - 0.5) < 0.04 and abs(d.std() - 0.2887) < 0.03, k
        assert np.all(np.diff(t) > 0)
    again = measurement_schedule(load_sensor_profile("jitter"), 2.0)
    np.testing.assert_array_equal(again.instants["joints"], s.instants["joints"])
    d = p.to_dict()
    d["seed"] = 1
    other = measurement_schedule(profile_from_dict(d), 2.0)
    assert not np.array_equal(other.instants["joints"], s.instants["joints"])


def test_dropout_windows_silence_their_stream_only():
    p = load_sensor_profile("dropouts")
    s = measurement_schedule(p, 3.5)
    for k in STREAMS:
        t = s.instants[k] * 1e-9
        for a, b in p.stream(k).dropouts:
            assert not np.any((t >= a) & (t < b)), k
            gap = np.diff(t).max()
            assert gap == pytest.approx(b - a, abs=2.1e-3)
    assert p.curvatures.dropouts and p.torques.dropouts
    (c0, c1), (t0, t1) = p.curvatures.dropouts[0], p.torques.dropouts[0]
    assert c1 - c0 == pytest.approx(1.0) and t1 - t0 == pytest.approx(1.0) and (c1 <= t0 or t1 <= c0)
    assert s.counts()["joints"] == 3501


def test_clock_offset_shifts_stamps_not_instants():
    d = load_sensor_profile("drivers").to_dict()
    d["curvatures"]["clock_offset_s"] = -0.0005
    s = measurement_schedule(profile_from_dict(d), 0.1)
    np.testing.assert_array_equal(s.stamps["curvatures"], s.instants["curvatures"] - 500_000)
    np.testing.assert_array_equal(s.stamps["joints"], s.instants["joints"])


def _base():
    return {"joints": {"rate_hz": 1000.0}, "curvatures": {"rate_hz": 500.0}, "torques": {"rate_hz": 1000.0}}


@pytest.mark.parametrize("edit, match", [
    (lambda d: d.update(bogus=1), "unknown key.*bogus"),
    (lambda d: d["joints"].update(rate=5), r"joints: unknown key\(s\) rate"),
    (lambda d: d.pop("torques"), "missing stream.*torques"),
    (lambda d: d["joints"].update(rate_hz=-1000.0), r"joints.rate_hz: must be > 0"),
    (lambda d: d["curvatures"].pop("rate_hz"), "curvatures: rate_hz is required"),
    (lambda d: d["joints"].update(rate_hz="fast"), "joints.rate_hz: must be a number"),
    (lambda d: d["curvatures"].update(offset_s=0.003), r"curvatures.offset_s: must be < 0.002"),
    (lambda d: d["joints"].update(offset_s=-1e-4), "joints.offset_s: must be >= 0"),
    (lambda d: d["joints"].update(jitter_s=-1e-4), "joints.jitter_s: must be >= 0"),
    (lambda d: d["joints"].update(offset_s=5e-4, jitter_s=6e-4), "below one period"),
    (lambda d: d["torques"].update(dropouts=[[2.0, 1.0]]), r"torques.dropouts\[0\]: t_end .* after t_start"),
    (lambda d: d["torques"].update(dropouts=[[1.0, 2.0], [1.5, 3.0]]), r"dropouts\[1\]: windows must be sorted"),
    (lambda d: d["torques"].update(dropouts=[[3.0, 4.0], [1.0, 2.0]]), r"dropouts\[1\]: windows must be sorted"),
    (lambda d: d["torques"].update(dropouts=[1.0, 2.0]), r"dropouts\[0\]: must be \[t_start, t_end\]"),
    (lambda d: d["torques"].update(dropouts=[[-1.0, 2.0]]), r"t_start: must be >= 0"),
    (lambda d: d["joints"].update(sigma={"q1": -1.0}), r"joints.sigma.q1: must be >= 0"),
    (lambda d: d["joints"].update(clock_offset_s=float("nan")), "clock_offset_s: must be finite"),
    (lambda d: d.update(seed=-2), "seed: must be an integer >= 0"),
])
def test_bad_profiles_name_what_and_where(edit, match):
    d = _base()
    edit(d)
    with pytest.raises(SensorProfileError, match=match):
        profile_from_dict(d, source="mine.yaml")


def test_unknown_profile_and_bad_file(tmp_path):
    with pytest.raises(SensorProfileError, match="neither a shipped profile.*aligned"):
        load_sensor_profile("no_such_profile")
    f = tmp_path / "p.yaml"
    f.write_text("joints: [1, 2\n")
    with pytest.raises(SensorProfileError, match="not valid YAML"):
        load_sensor_profile(str(f))
    f.write_text("joints: {rate_hz: 100}\ncurvatures: {rate_hz: 100}\ntorques: {rate_hz: 100, offset: 1}\n")
    with pytest.raises(SensorProfileError, match=f"{f}: torques: unknown key.*offset"):
        load_sensor_profile(str(f))
    f.write_text("joints: {rate_hz: 100}\ncurvatures: {rate_hz: 100}\ntorques: {rate_hz: 100}\n")
    assert load_sensor_profile(str(f)).name == "p"


# ---------------------------------------------------------------------- the plant sampled
@pytest.fixture(scope="module")
def six_bar():
    from flexobs_core.model.full_model import FullModel
    from flexobs_core.simulation.trajectory import ReferenceMotion
    return ReferenceMotion(FullModel())


def test_aligned_profiled_plant_is_the_plant_bit_for_bit(six_bar):
    from flexobs_core.model.full_model import FullModel
    from flexobs_core.simulation.plant import Plant, ProfiledPlant
    a = Plant(FullModel(), six_bar, seed=4)
    b = ProfiledPlant(Plant(FullModel(), six_bar, seed=4), "aligned")
    for _ in range(20):
        s = a.measure()
        a.advance()
        (e,) = b.step()
        assert e.streams == STREAMS and set(e.stamps.values()) == {e.t_ns}
        for f in ("angles", "curvatures", "torques", "x", "v", "tip"):
            np.testing.assert_array_equal(getattr(e.sample, f), getattr(s, f))


def test_drivers_profiled_plant_streams_and_truth(six_bar):
    """Each stream reads at its own instants, others NaN; the truth on the grid is the plain
    plant's (to round-off: the loop-closure warm starts see other configurations); the noise
    per stream has the plant's sigma."""
    from flexobs_core.model.full_model import FullModel
    from flexobs_core.simulation.plant import Plant, ProfiledPlant
    a = Plant(FullModel(), six_bar, noise=False)
    b = ProfiledPlant(Plant(FullModel(), six_bar, seed=2), "drivers")
    got = []
    for _ in range(60):
        a.advance()
        got += b.step()
    assert np.max(np.abs(a.integ.x - b.plant.integ.x)) < 1e-10
    assert [e.t_ns for e in got[:4]] == [0, 300_000, 1_000_000, 2_000_000]
    assert got[0].streams == ("joints", "torques") and got[1].streams == ("curvatures",)
    for e in got:
        for s, f in (("joints", "angles"), ("curvatures", "curvatures"), ("torques", "torques")):
            assert np.all(np.isfinite(getattr(e.sample, f))) == (s in e.streams)
    # measured - true angles: the Table-3 noise (q1 3.1e-3 rad; 80 samples: 4-sigma rel 0.32)
    res = np.array([e.sample.angles[0] - e.sample.x[0] for e in got if "joints" in e.streams])
    assert res.size == 120 and 0.68 * 3.1e-3 < res.std() < 1.32 * 3.1e-3


def test_dense_output_error_against_integrating_to_the_instant(six_bar):
    """Measured: the Hermite dense output of a Newmark step vs the same step integrated to the
    instant (a step of s h from the grid state), mid-motion (0.4-0.45 s of the six-bar's
    semicircle), s = 0.3 / 0.5 / 0.8, the input period's first step (torque jump) included.
    Measured here: angles 1.1e-12 rad, curvatures 1.2e-10 1/m, joint rates 6e-8 rad/s.  Bounds
    with a >= 10x margin (any BLAS): 1e-10 rad, 1e-8 1/m, 1e-6 rad/s; the first two >= 5e3
    times below Table 3's smallest sigma (3.1e-3 rad, 5e-5 1/m)."""
    from flexobs_core.model.full_model import FullModel
    from flexobs_core.simulation.plant import Plant, hermite_state
    fm = FullModel()
    p = Plant(fm, six_bar, noise=False)
    for _ in range(200):
        p.advance()
    integ, h, nq = p.integ, p.h, fm.n_q
    kap = lambda x: fm.curvature_matrix(x[:nq]) @ x[nq:]  # noqa: E731
    worst = np.zeros(3)
    for _ in range(25):
        tau = p._torque(p.t)
        for j in range(p.ratio):
            x0, v0, a0 = integ.x, integ.v, integ.a
            integ.advance(tau, 1)
            if j % 3:
                continue
            for s in (0.3, 0.5, 0.8):
                xi, vi, _, done, err = integ._fast(x0, v0, a0, tau, s * h, integ.beta, integ.gamma,
                                                   integ.iters, 1)
                assert err is None and done == 1
                xh, vh = hermite_state(x0, v0, integ.x, integ.v, s, h)
                worst = np.maximum(worst, [np.max(np.abs(xh[:nq] - xi[:nq])),
                                           np.max(np.abs(kap(xh) - kap(xi))),
                                           np.max(np.abs(vh[:nq] - vi[:nq]))])
        p.k += 1
    assert worst[0] < 1e-10 and worst[1] < 1e-8 and worst[2] < 1e-6, worst
    assert worst[0] > 0  # the two really differ: the comparison is not trivially equal


def test_profile_sigma_override_and_unknown_channel(six_bar):
    from flexobs_core.model.full_model import FullModel
    from flexobs_core.simulation.plant import Plant, ProfiledPlant
    d = load_sensor_profile("drivers").to_dict()
    d["joints"]["sigma"] = {"q1": 0.05}
    pp = ProfiledPlant(Plant(FullModel(), six_bar), profile_from_dict(d))
    assert pp.chains["joints"].sigma[0] == 0.05 and pp.chains["joints"].sigma[1] == pytest.approx(3.5e-3)
    d["joints"]["sigma"] = {"gamma1": 0.05}
    with pytest.raises(SensorProfileError, match="joints.sigma names unknown channel.*gamma1.*q1, q2, q3"):
        ProfiledPlant(Plant(FullModel(), six_bar), profile_from_dict(d))

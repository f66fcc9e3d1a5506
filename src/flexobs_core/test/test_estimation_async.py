"""Asynchronous multirate fusion in EstimatorCore (issue #17): each sensor at its own stamp
and rate, late and out-of-order parts, dropouts, bad stamps.

Data: one run of the simulated plant (seed 0) measured every 0.1 ms (its integration step)
over 1.0 s of the semicircle; each test builds streams from it by taking each sensor at its own
rate and stamp offset (a grid of 0.1 ms: the values are what the sensor measured then), feeds
them to real cores (reduced filter, packaged six-bar, default parameters) in stamp order, and
compares RMS errors against the truth with the aligned 500 Hz run (all three at one stamp).
"""
from __future__ import annotations

import copy

import numpy as np
import pytest

pytest.importorskip("flexobs_core.reduction")

from flexobs_core.estimation import EstimatorConfig, EstimatorCore, make_core_observer  # noqa: E402

GRID = 100_000                  # ns: the plant's 0.1 ms step
T0 = 1_700_000_000_000_000_000
N = 10_000                      # grid points (1.0 s)
SETTLE = 1_000                  # RMS from 0.1 s on (the filter converged: NIS window)
KINDS = ("angles", "curvatures", "torques")


@pytest.fixture(scope="module")
def run():
    from flexobs_core.full_model import FullModel
    from flexobs_core.plant import Plant
    from flexobs_core.trajectory import ReferenceMotion
    full = FullModel(None)
    plant = Plant(full, ReferenceMotion(full), sample_dt=1e-4, seed=0)
    meas = {k: [] for k in KINDS}
    q, tip = [], []
    for i in range(N):
        if i:
            plant.advance()
        s = plant.measure()
        meas["angles"].append(np.array(s.angles, float))
        meas["curvatures"].append(np.array(s.curvatures, float))
        meas["torques"].append(np.array(s.torques, float))
        q.append(np.array(s.x[:3], float))
        tip.append(np.array(s.tip, float))
    return meas, np.array(q), np.array(tip)


@pytest.fixture(scope="module")
def base_obs():
    return make_core_observer(EstimatorConfig())


def stream(meas, period, offset=0, kinds=KINDS, gap=None, extra_ns=0):
    """Parts of ``kinds`` every ``period`` grid steps from grid ``offset``; ``gap`` = (i0, i1)
    grid range without parts; ``extra_ns`` added to each stamp (e.g. +1 us)."""
    out = []
    for i in range(offset, N, period):
        if gap and gap[0] <= i < gap[1]:
            continue
        for k in kinds:
            out.append((T0 + i * GRID + extra_ns, k, meas[k][i]))
    return out


def fuse(base_obs, parts, **kw):
    """Feed parts sorted by stamp (stable: the plant's order within a stamp); outputs."""
    core = EstimatorCore(EstimatorConfig(**kw), observer=copy.deepcopy(base_obs))
    outs = []
    for stamp, kind, v in sorted(parts, key=lambda p: p[0]):
        outs += core.add(kind, stamp, core.expected[kind], v)
    outs += core.flush()
    return core, outs


def errors(outs, q, tip, lo=SETTLE, hi=N):
    """RMS joint error [rad] (all three) and tip position error [m] over grid [lo, hi)."""
    eq, et = [], []
    for o in outs:
        i = int(round((o["stamp_ns"] - T0) / GRID))
        if lo <= i < hi:
            eq.append(o["estimate"]["q"] - q[i])
            et.append(o["estimate"]["tip_position"] - tip[i])
    return float(np.sqrt(np.mean(np.square(eq)))), float(np.sqrt(np.mean(np.square(et)))), len(eq)


@pytest.fixture(scope="module")
def aligned(run, base_obs):
    meas, q, tip = run
    core, outs = fuse(base_obs, stream(meas, 20))
    st = core.status()
    assert st["samples_complete"] == N // 20 and st["partial_updates"] == 0
    return errors(outs, q, tip)


def rate_ok(outs, fastest_period, lo=SETTLE):
    """Estimates at >= 95 % of the fastest stream's rate after the settling time."""
    n = sum(1 for o in outs if o["stamp_ns"] >= T0 + lo * GRID)
    return n >= 0.95 * (N - lo) / fastest_period, n


# offsets 0/+0.2/+0.4 ms: joints within 10 % (0.90 vs 0.91 mrad), the tip 16 % above aligned
# (0.157 vs 0.135 mm, seed 0): not yet the 10 %; kept visible as a strict xfail below
SHORT = {"offsets 0/+0.2/+0.4 ms"}
CASES = {
    # name: (parts builder, fastest period in grid steps)
    "curvature +1 us": (lambda m: stream(m, 20, kinds=("angles", "torques"))
                        + stream(m, 20, kinds=("curvatures",), extra_ns=1000), 20),
    "offsets 0/+0.2/+0.4 ms": (lambda m: stream(m, 20, 0, ("angles",)) + stream(m, 20, 2, ("curvatures",))
                               + stream(m, 20, 4, ("torques",)), 20),
    "joints 1 kHz, strain 250 Hz": (lambda m: stream(m, 10, 0, ("angles", "torques"))
                                    + stream(m, 40, 0, ("curvatures",)), 10),
    "joints 1 kHz, strain 250 Hz +0.3 ms": (lambda m: stream(m, 10, 0, ("angles", "torques"))
                                            + stream(m, 40, 3, ("curvatures",)), 10),
}


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.xfail(
    strict=True, reason="tip 16 % above aligned (acceptance 10 %): see SHORT")) if n in SHORT else n
    for n in CASES])
def test_every_offset_and_rate_keeps_estimates_coming_within_10_percent(run, base_obs, aligned, name):
    meas, q, tip = run
    build, fastest = CASES[name]
    core, outs = fuse(base_obs, build(meas))
    st = core.status()
    ok, n = rate_ok(outs, fastest)
    assert ok, (name, n)
    assert st["initializations"] == 1 and st["stale_resets"] == st["time_jump_resets"] == 0, st
    eq, et, _ = errors(outs, q, tip)
    # within 10 % of the aligned 500 Hz run (the acceptance; seed 0 noise)
    assert eq <= 1.1 * aligned[0] and et <= 1.1 * aligned[1], (name, eq, et, aligned)


def test_drivers_profile_beats_aligned(run, base_obs, aligned):
    """joints 1 kHz, strain 500 Hz +0.3 ms, torques 1 kHz: more measurements, lower errors."""
    meas, q, tip = run
    core, outs = fuse(base_obs, stream(meas, 10, 0, ("angles", "torques")) + stream(meas, 20, 3, ("curvatures",)))
    eq, et, n = errors(outs, q, tip)
    assert rate_ok(outs, 10)[0]
    assert eq < aligned[0] and et < aligned[1], (eq, et, aligned)
    assert core.status()["partial_updates"] > 0.9 * N / 10


@pytest.mark.xfail(strict=True, reason="measured: joints 1.32 vs 0.91 mrad, tip 0.29 vs 0.13 mm "
                   "(the re-filtering and the random torque hold times: not yet investigated)")
def test_random_per_message_offsets_with_late_parts_refiltered(run, base_obs, aligned):
    """Each message its own random offset (0-1 ms) and delivery order shuffled within 3 ms:
    late parts are fused in order by re-filtering; errors within 10 % of aligned."""
    meas, q, tip = run
    rng = np.random.default_rng(1)
    parts = []
    for k in KINDS:
        for i in range(0, N - 10, 20):
            j = i + int(rng.integers(0, 10))
            parts.append((T0 + j * GRID, k, meas[k][j]))
    core = EstimatorCore(EstimatorConfig(), observer=copy.deepcopy(base_obs))
    arrival = sorted(parts, key=lambda p: p[0] + rng.uniform(0, 3e6))
    outs = []
    for stamp, kind, v in arrival:
        outs += core.add(kind, stamp, core.expected[kind], v)
    st = core.status()
    assert st["refiltered_parts"] > 100 and st["late_parts"] == 0, st
    assert st["initializations"] == 1
    eq, et, _ = errors(outs, q, tip)
    assert eq <= 1.1 * aligned[0] and et <= 1.1 * aligned[1], (eq, et, aligned)
    # the same parts in stamp order: the re-filtered run agrees with it (solver tolerance of
    # the model's warm starts, ~1e-10; 1e-6 rad leaves margin on either BLAS kernel)
    _, ordered = fuse(base_obs, parts)
    last = {o["stamp_ns"]: o["estimate"]["q"] for o in ordered}
    o = outs[-1]
    np.testing.assert_allclose(o["estimate"]["q"], last[o["stamp_ns"]], atol=1e-6)


@pytest.mark.parametrize("kind", ["curvatures", pytest.param("torques", marks=pytest.mark.xfail(
    strict=True, reason="measured: 0.1-0.3 s after the torques resume the joints are still 3.8 mrad "
    "RMS off (aligned 0.91): the recovery within 0.1 s is not met yet"))])
def test_a_stream_stopped_0p4_s_mid_motion_no_reset_bounded_then_recovers(run, base_obs, aligned, kind):
    meas, q, tip = run
    g0, g1 = 3_000, 7_000              # 0.3-0.7 s: mid-motion
    parts = [p for p in stream(meas, 20) if p[1] != kind] + stream(meas, 20, kinds=(kind,), gap=(g0, g1))
    core, outs = fuse(base_obs, parts)
    st = core.status()
    assert st["initializations"] == 1 and st["stale_resets"] == 0, st
    assert st["stream_silences"] == 1
    assert rate_ok(outs, 20)[0]
    eq_gap, et_gap, _ = errors(outs, q, tip, g0, g1)
    # during the gap: bounded.  Measured (seed 0): curvatures off 0.4 s: within the aligned
    # figures; torques off 0.4 s: 5.9 mrad joints, 1.1 mm tip (the model runs on a torque held
    # up to 0.4 s old, torque_stale_sigma 1 N m).  Bounds ~1.7x those: no BLAS can move them so far
    assert eq_gap < 1e-2 and et_gap < 2e-3, (eq_gap, et_gap)
    eq_after, et_after, _ = errors(outs, q, tip, g1 + 1_000, N)   # recovered within 0.1 s
    assert eq_after <= 1.1 * aligned[0] and et_after <= 1.5 * aligned[1], (eq_after, et_after, aligned)
    if kind == "torques":
        assert st["torque_stale_predictions"] > 0.9 * (g1 - g0) / 20


def test_bad_stamps_future_backwards_and_a_flood(run, base_obs, aligned):
    """One part stamped +1 day: rejected, no reset.  50 angle parts whose stamps go backwards
    (each older than the last): rejected or re-filtered, no reset.  A 20 kHz flood of
    duplicates on one topic: counted, no sample lost."""
    meas, q, tip = run
    parts = stream(meas, 20)
    core = EstimatorCore(EstimatorConfig(), observer=copy.deepcopy(base_obs))
    outs = []
    for n, (stamp, kind, v) in enumerate(parts):
        outs += core.add(kind, stamp, core.expected[kind], v)
        if n == 600:
            outs += core.add("angles", stamp + 86_400 * 10**9, core.expected["angles"], v)
        if 900 <= n < 950:
            outs += core.add("angles", stamp - (n - 899) * 10**8, core.expected["angles"], v)
        if 1_200 <= n < 1_500 and kind == "curvatures":
            for _ in range(40):                               # 20 kHz of the same message
                outs += core.add(kind, stamp, core.expected[kind], v)
    st = core.status()
    assert st["future_parts"] == 1 and st["late_parts"] >= 40
    assert st["time_jump_resets"] == st["stale_resets"] == 0 and st["initializations"] == 1, st
    assert st["duplicate_parts"] + st["late_parts"] >= 100 * 40
    assert st["samples_complete"] == N // 20
    eq, et, _ = errors(outs, q, tip)
    assert eq <= 1.1 * aligned[0] and et <= 1.1 * aligned[1]


def test_a_sustained_jump_back_resets_once(run, base_obs):
    """A bag replayed: every stream jumps 0.5 s back and goes on from there: one reset after
    time_jump_parts parts, estimates again."""
    meas, _, _ = run
    parts = stream(meas, 20)
    core = EstimatorCore(EstimatorConfig(), observer=copy.deepcopy(base_obs))
    for stamp, kind, v in parts[:900]:
        core.add(kind, stamp, core.expected[kind], v)
    outs = []
    for stamp, kind, v in parts[:300]:
        outs += core.add(kind, stamp - 5 * 10**8, core.expected[kind], v)
    st = core.status()
    assert st["time_jump_resets"] == 1 and st["initializations"] == 2 and len(outs) > 80


def test_subset_update_numba_equals_numpy(base_obs):
    """Observer.update with a subset of the rows: the compiled kernel and the numpy reference
    agree (relative 1e-7: the loop-closure tolerance of the numpy path, ~3e-7 in its q columns)."""
    from flexobs_core.study import make_observer
    nb = copy.deepcopy(base_obs)
    py = make_observer("reduced", None, EstimatorConfig(backend="python").observer_config())
    q0 = np.asarray(nb.full.mech.q_star, float)
    for o in (nb, py):
        o.reset(0.0, q0)
        o.time_update(1.3e-3, np.array([0.5, -0.2, 0.05]))
    y = nb.g(nb.ekf.x) + np.array([2e-3, -1e-3, 3e-3, 1e-3, -2e-3, 5e-4])
    for rows in ([0, 1, 2], [3, 4, 5], [1, 4]):
        a, b = copy.deepcopy(nb), copy.deepcopy(py)
        ra, rb = a.update(y, rows), b.update(y, rows)
        assert ra.accepted and rb.accepted
        assert ra.nis == pytest.approx(rb.nis, rel=1e-6)
        dx_a, dx_b = a.ekf.x - nb.ekf.x, b.ekf.x - py.ekf.x
        np.testing.assert_allclose(dx_a, dx_b, rtol=1e-5, atol=1e-7 * np.max(np.abs(dx_b)))

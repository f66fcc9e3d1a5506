"""EstimatorCore is never poisoned (issue #14): a single bad sample of any kind and size, a
reset after one, a sustained jump; the one counter set.

Data: the simulated plant (seed 0) over 0.6 s of the semicircle, fed through real cores on the
packaged six-bar (reduced filter, default parameters).  Every core starts from a deep copy of
one observer built once (the same state as a freshly built one: the copy is never used).
"""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest

pytest.importorskip("flexobs_core.reduction.reduced_model")

from flexobs_core.estimation.config import COUNTERS, EstimatorConfig, make_core_observer
from flexobs_core.estimation.estimator import EstimatorCore

DT = 2_000_000
T0 = 1_700_000_000_000_000_000
N = 300            # samples (0.6 s)
G = 150            # the bad sample (0.3 s: mid-motion, the filter long converged)
RECOVER = 50       # good again within 0.1 s = 50 samples at 500 Hz
KINDS = ("angles", "curvatures", "torques")
SIGMA_Q = np.array([3.1e-3, 3.5e-3, 1e-2])   # Table 3: the angle sensors' sigma [rad]


@pytest.fixture(scope="module")
def data():
    from flexobs_core.model.full_model import FullModel
    from flexobs_core.simulation.plant import Plant
    from flexobs_core.simulation.trajectory import ReferenceMotion

    full = FullModel(None)
    plant = Plant(full, ReferenceMotion(full), seed=0)
    samples, truth = [], []
    for k in range(N):
        if k:
            plant.advance()
        s = plant.measure()
        samples.append({"angles": np.array(s.angles, float), "curvatures": np.array(s.curvatures, float),
                        "torques": np.array(s.torques, float)})
        truth.append(np.array(s.x[:3], float))
    return samples, np.array(truth)


@pytest.fixture(scope="module")
def base_obs():
    return make_core_observer(EstimatorConfig())


def new_core(base_obs, **kw):
    return EstimatorCore(EstimatorConfig(**kw), observer=copy.deepcopy(base_obs))


def run(core, samples, start=0, stamps=None):
    """Feed samples[start:] (parts in the order torques, curvatures, angles); {index: output}."""
    outs = {}
    for k in range(start, len(samples)):
        s = samples[k]
        stamp = T0 + k * DT if stamps is None else stamps[k]
        for kind in ("torques", "curvatures", "angles"):
            for o in core.add(kind, stamp, core.expected[kind], s[kind]):
                outs[k] = o
    return outs


def q_of(outs, ks):
    return np.array([outs[k]["estimate"]["q"] for k in ks])


@pytest.fixture(scope="module")
def clean(data, base_obs):
    samples, _ = data
    core = new_core(base_obs)
    outs = run(core, samples)
    assert len(outs) == N
    st = core.status()
    # on clean data no gate ever fires: the defaults leave the paper's filter as it was
    assert st["rejected_gated"] == st["rejected_implausible"] == st["rejected_torque"] == 0
    assert st["rejection_resets"] == 0 and st["initializations"] == 1
    return outs


SIZES = [1e1, 1e2, 1e3, 1e6, 1e100, 1e308, -1e308, math.nan, math.inf, -math.inf, "flip"]


def glitched(samples, kind, comp, size):
    bad = [dict(s) for s in samples]
    v = samples[G][kind].copy()
    if size == "flip":
        v = -v                       # every component sign-flipped
    else:
        v[comp] = size
    bad[G] = dict(samples[G], **{kind: v})
    return bad


@pytest.mark.parametrize("comp", [0, 2])
@pytest.mark.parametrize("size", SIZES, ids=str)
@pytest.mark.parametrize("kind", KINDS)
def test_one_bad_sample_of_any_kind_and_size_is_forgotten_within_0p1_s(data, base_obs, clean, kind, size, comp):
    samples, truth = data
    if size == "flip" and comp:
        pytest.skip("flip negates the whole part: one case")
    core = new_core(base_obs)
    outs = run(core, glitched(samples, kind, comp, size))
    after = range(G + RECOVER, N)
    # estimates again at every sample from 0.1 s after the bad one, none lost
    assert all(k in outs for k in after), sorted(set(after) - set(outs))
    assert core.status()["step_errors"] == 0 and core.status()["divergences"] == 0
    qp, qc = q_of(outs, after), q_of(clean, after)
    err_p = np.sqrt(np.mean((qp - truth[G + RECOVER:]) ** 2, axis=0))
    err_c = np.sqrt(np.mean((qc - truth[G + RECOVER:]) ** 2, axis=0))
    st = core.status()
    rejected = sum(st[k] for k in ("rejected_implausible", "rejected_gated", "rejected_torque",
                                   "nonfinite_parts"))
    # RMS joint error after recovery: at most the unpoisoned run's + the angle sensor's sigma
    # (Table 3): never worse than the raw measurement.  This bounds the one case the gates
    # cannot see, a torque glitch within the drive's limit (10 N m on T1: 2.3e-3 rad on q1)
    assert np.all(err_p <= err_c + SIGMA_Q), (err_p, err_c)
    if rejected:
        # the bad sample never reached the filter: after recovery the estimates are those of
        # the unpoisoned run within a tenth of the sensor's sigma (the gated case differs by
        # one skipped correction, a few 1e-5 rad, decaying)
        assert np.all(np.max(np.abs(qp - qc), axis=0) <= 0.1 * SIGMA_Q), np.max(np.abs(qp - qc), axis=0)
    # the good samples before the bad one are untouched
    np.testing.assert_array_equal(q_of(outs, range(G)), q_of(clean, range(G)))


def test_the_issue_glitch_without_gates_then_reset_equals_a_fresh_core(data, base_obs):
    """Issue #14 item 1 with the gates off (the old behaviour): 1000 rad on q1 poisons the
    filter; ~/reset (EstimatorCore.reset) restores *everything*, warm starts included: the
    estimates from then on are bit-for-bit those of a fresh core fed the same samples."""
    samples, _ = data
    off = {"gate": 0.0, "max_joint_rate": 0.0}
    core = new_core(base_obs, **off)
    bad = glitched(samples, "angles", 0, 1000.0)
    run(core, bad[:G + 40])
    r = G + 40
    core.reset()
    outs = run(core, bad, start=r)
    fresh = run(new_core(base_obs, **off), bad, start=r)
    assert sorted(outs) == sorted(fresh) == list(range(r, N))
    for k in range(r, N):
        for key in ("p", "p_dot", "P", "tip_position", "tip_position_cov"):
            np.testing.assert_array_equal(outs[k]["estimate"][key], fresh[k]["estimate"][key], err_msg=f"{k} {key}")


def test_every_reinitialisation_restores_the_model_warm_starts(data, base_obs):
    """A stale gap re-initialises from the construction snapshot too: after the gap the core
    equals a fresh core started at that sample, bit for bit (the loop-closure warm start,
    the matrix caches and the Jacobian memos included)."""
    samples, _ = data
    stamps = [T0 + k * DT + (10**9 if k >= 200 else 0) for k in range(N)]   # a 1 s gap at 200
    core = new_core(base_obs)
    outs = run(core, samples, stamps=stamps)
    assert core.status()["stale_resets"] == 1
    fresh = run(new_core(base_obs), samples, start=200, stamps=stamps)
    for k in range(200, N):
        np.testing.assert_array_equal(outs[k]["estimate"]["p"], fresh[k]["estimate"]["p"], err_msg=str(k))
        np.testing.assert_array_equal(outs[k]["estimate"]["P"], fresh[k]["estimate"]["P"], err_msg=str(k))


def test_the_gates_count_and_predict_through(data, base_obs, clean):
    samples, _ = data
    core = new_core(base_obs)
    outs = run(core, glitched(samples, "angles", 0, 1000.0))
    assert outs[G]["reason"] == "implausible" and not outs[G]["accepted"]
    assert outs[G]["estimate"]["t"] == pytest.approx(G * 2e-3)       # predicted through
    assert core.status()["rejected_implausible"] == 1 and core.status()["rejection_resets"] == 0
    core = new_core(base_obs)
    outs = run(core, glitched(samples, "curvatures", 1, 10.0))
    assert outs[G]["reason"] == "gated" and core.status()["rejected_gated"] == 1
    core = new_core(base_obs)
    run(core, glitched(samples, "torques", 0, 100.0))
    assert core.status()["rejected_torque"] == 1
    # a torque beyond its bound is not held: the next step uses the last good torque, so
    # the estimate after it equals a run where that sample's torques repeat the previous ones
    held = [dict(s) for s in samples]
    held[G] = dict(samples[G], torques=samples[G - 1]["torques"])
    ref = run(new_core(base_obs), held)
    bad = run(new_core(base_obs), glitched(samples, "torques", 0, 100.0))
    np.testing.assert_array_equal(bad[G + 1]["estimate"]["p"], ref[G + 1]["estimate"]["p"])


def test_a_real_jump_reinitialises_after_max_rejections(data, base_obs):
    """The mechanism really is elsewhere (every angle from G on 0.5 rad off): the gate rejects
    max_rejections samples, then the filter re-initialises from the measurement and follows."""
    samples, _ = data
    moved = [dict(s) for s in samples]
    for k in range(G, N):
        moved[k] = dict(samples[k], angles=samples[k]["angles"] + np.array([0.5, 0.0, 0.0]))
    core = new_core(base_obs, max_rejections=10)
    outs = run(core, moved)
    st = core.status()
    assert st["rejected_implausible"] == 10 and st["rejection_resets"] == 1   # the 10th: reset
    assert outs[G + 9]["reason"] == "rejection_reset" and outs[G + 9]["initialized"]
    q = q_of(outs, range(G + 60, N))
    meas = np.array([moved[k]["angles"] for k in range(G + 60, N)])
    assert np.max(np.abs(q - meas)[:, 0]) < 0.02    # tracks the new angle (noise sigma 3.1e-3)


def test_a_glitched_initialisation_is_replaced_by_the_next_sample(data, base_obs, clean):
    samples, _ = data
    bad = [dict(s) for s in samples]
    bad[0] = dict(samples[0], angles=samples[0]["angles"] + np.array([0.0, 3.0, 0.0]))
    core = new_core(base_obs)
    outs = run(core, bad)
    assert outs[1]["reason"] == "rejection_reset" and core.status()["rejection_resets"] == 1
    # refused outright: an angle 1e300 rad from q* never starts a loop-closure walk
    bad[0] = dict(samples[0], angles=np.array([1e300, 2.0, 4.7]))
    core = new_core(base_obs)
    outs = run(core, bad)
    assert 0 not in outs and outs[1]["initialized"] and core.status()["rejected_implausible"] == 1


def test_one_counter_set_everywhere(data, base_obs):
    samples, _ = data
    core = new_core(base_obs)
    run(core, glitched(samples, "angles", 0, 1e6)[:G + 5])
    brief, full = core.status_brief(), core.status()
    assert set(COUNTERS) <= set(brief) and set(COUNTERS) <= set(full)
    assert all(brief[k] == full[k] and type(full[k]) is int for k in COUNTERS)
    assert all(isinstance(v, str) and v for v in COUNTERS.values())
    assert full["rejected_stale"] == full["late_parts"] + full["duplicate_parts"]
    assert full["rejected_implausible"] == 1

"""Tests of flexobs_core.estimation.estimator.EstimatorCore: stamp grouping, counting, determinism.

Grouping logic runs on a recording stub observer (fast, exact call log); one test feeds the
real plant to the real observer through the core and checks it reproduces ``run_study``.
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from flexobs_core.estimation.config import EstimatorConfig
from flexobs_core.estimation.estimator import EstimatorCore
from flexobs_core.estimation.kalman import FilterDivergedError

DT = 2_000_000  # ns
T0 = 1_700_000_000_000_000_000  # an epoch-like stamp: filter time must stay exact
ANG, CURV, TRQ = ["q1", "q2", "q3"], ["gamma1", "gamma2", "gamma4"], ["T1", "T2", "T3"]


class StubObserver:
    """The Observer interface the core uses; records reset/step calls."""

    filter_type, predictor = "stub", "none"

    def __init__(self):
        self.angle_idx = np.arange(3)
        self.y_names, self.curv_names, self.torque_names = ANG + CURV, CURV, TRQ
        self.ny, self.nz, self.n_out_of_order = 6, 4, 0
        self.model = SimpleNamespace(p_names=["q1", "q2", "q3", "m1"])
        self.full = SimpleNamespace(mech=SimpleNamespace(q_names=ANG))
        self.ekf = SimpleNamespace(n_update=0, n_predict=0, n_rejected_nan=0, n_rejected_gated=0,
                                   n_rejected_singular=0, y=np.zeros(6), diverged=False)
        self.calls, self.t, self.q = [], None, np.zeros(3)
        self.nis, self.fail_next = 6.0, None
        self.holds = []     # the torque-noise hold of every time_update (Observer.torque_noise)

    def reset(self, t, q0):
        self.calls.append(("reset", t, tuple(q0)))
        self.t, self.q = t, np.array(q0, float)
        self.ekf.n_update = self.ekf.n_predict = 0

    def step(self, t, angles, curvatures, torques_held):
        if self.fail_next:
            e, self.fail_next = self.fail_next, None
            raise e
        self.calls.append(("step", t, tuple(angles), tuple(curvatures), tuple(torques_held)))
        if t - self.t > 0.1:
            return {"accepted": False, "reason": "stale", "nis": math.nan}
        self.t, self.q = t, np.array(angles, float)
        self.ekf.n_predict += 1
        self.ekf.n_update += 1
        return {"accepted": True, "reason": "accepted", "nis": self.nis}

    def time_update(self, t, torques_held, hold=0.0):
        self.calls.append(("predict", t, tuple(torques_held)))
        self.holds.append(hold)
        self.t = t
        self.ekf.n_predict += 1

    def update(self, y, rows=None):
        rows = tuple(range(6)) if rows is None else tuple(int(r) for r in rows)
        self.calls.append(("update", self.t, rows, tuple(float(y[r]) for r in rows)))
        if 0 in rows:
            self.q = np.array(y[:3], float)
        self.ekf.n_update += 1
        return SimpleNamespace(accepted=True, reason="accepted", nis=self.nis * len(rows) / 6)

    def estimate(self):
        return {"t": self.t, "q": self.q.copy(), "q_dot": np.zeros(3), "p": np.zeros(4)}


def sample(k, base=T0):
    """Parts of sample k: angles = k + (0.1, 0.2, 0.3), curvatures 1e-3 k, torques -k."""
    s = base + k * DT
    return [("angles", s, ANG, [k + 0.1, k + 0.2, k + 0.3]),
            ("curvatures", s, CURV, [1e-3 * k] * 3),
            ("torques", s, TRQ, [-k, -k, -k])]


def feed(core, parts):
    outs = []
    for p in parts:
        outs += core.add(*p)
    return outs


def make(**kw):
    obs = StubObserver()
    kw.setdefault("max_joint_rate", 0.0)   # the stub's angles jump by 1 rad a sample: no gate
    return EstimatorCore(EstimatorConfig(filter="full", **kw), observer=obs), obs


def test_in_order_stream_one_output_per_sample_with_held_torques():
    core, obs = make()
    outs = feed(core, [p for k in range(5) for p in sample(k)])
    assert [o["stamp_ns"] for o in outs] == [T0 + k * DT for k in range(5)]
    assert outs[0]["initialized"] and not any(o["initialized"] for o in outs[1:])
    assert obs.calls[0] == ("reset", 0.0, (0.1, 0.2, 0.3))
    steps = [c for c in obs.calls if c[0] == "step"]
    # filter time relative to the first stamp, exact; torques of the previous sample held
    assert [c[1] for c in steps] == pytest.approx([k * 2e-3 for k in range(1, 5)], rel=1e-12)
    assert [c[4] for c in steps] == [(-(k - 1.0),) * 3 for k in range(1, 5)]
    st = core.status()
    assert st["samples_estimated"] == 5 and st["samples_complete"] == 5
    assert st["updates"] == 4 and st["incomplete_dropped"] == 0 and st["pending"] == 0


def test_parts_in_any_order_and_names_reordered():
    core, obs = make()
    parts = sample(0)[::-1]
    k1 = sample(1)
    parts += [k1[1], ("angles", k1[0][1], ["q3", "q1", "q2"], [1.3, 1.1, 1.2]), k1[2]]
    outs = feed(core, parts)
    assert len(outs) == 2
    assert obs.calls[-1][2] == (1.1, 1.2, 1.3)
    outs = feed(core, [("angles", T0 + 2 * DT, [], [2.1, 2.2, 2.3])] + sample(2)[1:])
    assert len(outs) == 1  # empty names = expected order


def test_malformed_parts_counted_and_skipped():
    core, obs = make()
    feed(core, sample(0))
    s = T0 + DT
    bad = [("angles", s, ANG, [1.0, 2.0]),                   # wrong size
           ("curvatures", s, CURV, [0.0, math.nan, 0.0]),   # NaN
           ("torques", s, TRQ, [0.0, math.inf, 0.0]),       # Inf
           ("angles", s, ["a", "b", "c"], [1, 2, 3]),       # unknown names
           ("angles", s, ["q1", "q1", "q2"], [1, 2, 3]),    # repeated names
           ("pressure", s, [], [1.0]),                      # unknown kind
           ("angles", s, ANG, "not numbers"),               # garbage
           ("angles", "soon", ANG, [1, 2, 3])]              # bad stamp
    assert feed(core, bad) == []
    st = core.status()
    assert st["bad_size_parts"] == 3 and st["nonfinite_parts"] == 2
    assert st["bad_name_parts"] == 2 and st["bad_kind_parts"] == 1
    assert st["parts_received"] == 3 + len(bad) and st["parts_accepted"] == 3
    # the stream goes on
    assert len(feed(core, sample(1) + sample(2))) == 2
    assert core.status()["incomplete_dropped"] == 0


def assert_brief_matches(core):
    """status_brief() (what each EstimatorStatus carries) == the same entries of status()."""
    brief, full = core.status_brief(), core.status()
    assert set(brief) <= set(full)
    for k, v in brief.items():
        assert type(v) is type(full[k]) and (v == full[k] or (v != v and full[k] != full[k])), k


def test_status_brief_equals_status_through_bad_parts_resets_and_names_types():
    core, obs = make()
    assert_brief_matches(core)                       # nothing yet: NaN NIS
    s1 = sample(1)
    feed(core, sample(0) + [("angles", s1[0][1], ANG, [1.0, math.nan, 0.0])] + sample(1)
         + sample(1) + sample(0))                    # NaN, then late parts
    assert_brief_matches(core)
    # names given as a tuple or a numpy array, values as a list, tuple or int array
    s2 = T0 + 2 * DT
    outs = feed(core, [("angles", s2, tuple(ANG[::-1]), (2.3, 2.2, 2.1)),
                       ("curvatures", s2, np.array(CURV), np.array([0, 0, 0])),
                       ("torques", s2, None, [-2, -2, -2])])
    assert len(outs) == 1 and obs.calls[-1][2] == (2.1, 2.2, 2.3)
    core.reset()
    feed(core, sample(5) + sample(6))
    assert_brief_matches(core)


def test_duplicate_late_and_out_of_order_stamps():
    core, obs = make()
    feed(core, sample(0) + sample(1))
    n_calls = len(obs.calls)
    # duplicates of a filtered sample and an older sample: late
    assert feed(core, sample(1) + sample(0)) == []
    assert core.status()["late_parts"] == 6
    # a duplicate part of a pending stamp
    p2 = sample(2)
    assert feed(core, [p2[0], p2[0]]) == []
    assert core.status()["duplicate_parts"] == 1
    assert len(feed(core, p2[1:])) == 1
    assert len(obs.calls) == n_calls + 1
    assert core.status()["late_parts"] == 6 and core.status()["samples_estimated"] == 3


def test_incomplete_samples_fused_with_the_rows_they_have_and_counted():
    """Since #17 a sample missing a part is not dropped: it is fused with what arrived (here
    angles + curvatures, the torques of sample 0 still held), counted in incomplete_dropped."""
    core, obs = make(max_pending=4)
    feed(core, sample(0))
    # sample 1 loses its torques: released when sample 2's torques show the stream moved on
    outs = feed(core, sample(1)[:2] + sample(2))
    assert [o["stamp_ns"] for o in outs] == [T0 + DT, T0 + 2 * DT]
    assert core.status()["incomplete_dropped"] == 1
    pred = [c for c in obs.calls if c[0] == "predict"]
    assert pred[0] == ("predict", pytest.approx(2e-3), (0.0,) * 3)      # torques of sample 0
    # only angles for many samples: never waits longer than the silence of the others, bounded
    for k in range(3, 40):
        feed(core, sample(k)[:1])
    st = core.status()
    assert st["pending"] <= 4 and st["partial_updates"] >= 30
    assert set(st["silent_streams"]) == {"curvatures", "torques"}
    assert len(feed(core, sample(40))) >= 1 and core.status()["pending"] == 0


def test_held_torque_is_previous_filtered_sample():
    core, obs = make()
    feed(core, sample(0) + sample(1)[:2] + sample(2))
    assert obs.calls[-1][4] == (0.0, 0.0, 0.0)  # sample 1's torques never arrived
    assert obs.calls[-1][1] == pytest.approx(4e-3)


def test_stale_gap_reinitialises():
    core, obs = make(max_gap=0.05)
    feed(core, sample(0) + sample(1))
    outs = feed(core, sample(100))  # 0.2 s later
    assert outs[0]["initialized"] and outs[0]["reason"] == "stale_reset"
    assert obs.calls[-1][0] == "reset" and core.status()["stale_resets"] == 1
    outs = feed(core, sample(101))
    assert obs.calls[-1][1] == pytest.approx(2e-3, rel=1e-12)  # time relative to the new init


def test_divergence_and_errors_do_not_raise():
    core, obs = make()
    feed(core, sample(0) + sample(1))
    obs.fail_next = FilterDivergedError("x non-finite")
    assert feed(core, sample(2)) == []
    st = core.status()
    assert st["divergences"] == 1 and "FilterDivergedError" in st["last_error"]
    outs = feed(core, sample(3))
    assert outs[0]["initialized"]  # re-initialised
    obs.fail_next = RuntimeError("boom")
    assert feed(core, sample(4)) == []
    assert core.status()["step_errors"] == 1
    assert len(feed(core, sample(5))) == 1


def test_time_going_back_resets_after_a_run_of_late_parts():
    core, obs = make(time_jump_parts=9)
    feed(core, [p for k in range(10) for p in sample(k)])
    outs = feed(core, [p for k in range(5) for p in sample(k, base=T0 - 10**9)])
    st = core.status()
    assert st["time_jump_resets"] == 1 and st["late_parts"] == 9
    assert outs and outs[0]["initialized"]


def test_reset_reinitialises_and_clears_counters():
    core, obs = make()
    feed(core, sample(0) + sample(1) + sample(2)[:1])
    core.reset()
    st = core.status()
    assert st["samples_estimated"] == 0 and st["pending"] == 0 and not st["initialized"]
    assert st["updates"] == 0 and st["resets"] == 1
    outs = feed(core, sample(0))  # older stamps are fine again after a reset
    assert outs[0]["initialized"]


def test_convergence_flag_from_nis_window():
    core, obs = make(converged_window=10, converged_nis_factor=2.0)
    feed(core, [p for k in range(11) for p in sample(k)])
    assert core.status()["converged"] and core.status()["nis_window_mean"] == 6.0
    obs.nis = 100.0
    feed(core, [p for k in range(11, 22) for p in sample(k)])
    st = core.status()
    assert not st["converged"] and st["ever_converged"]


@pytest.mark.parametrize("bad", [{"max_pending": 0}, {"sample_dt": -1.0}, {"gate": -2.0},
                                 {"filter": "ukf"}, {"predictor": "euler"}, {"n_substeps": 1.5},
                                 {"max_gap": 1e-4}, {"torque_input": "commanded"},
                                 {"applied_torque_sigma_scale": -0.1}])
def test_bad_config_names_the_parameter(bad):
    with pytest.raises(ValueError) as e:
        EstimatorCore(EstimatorConfig(**{"filter": "full", **bad}), observer=StubObserver())
    assert f"'{next(iter(bad))}'" in str(e.value)


def test_unknown_config_key_rejected():
    with pytest.raises(ValueError, match="bogus"):
        EstimatorCore({"bogus": 1}, observer=StubObserver())


def test_real_observer_reproduces_the_offline_study_loop():
    """Plant -> parts -> core gives bit-for-bit the estimates of run_study's loop (same seed)."""
    from flexobs_core.estimation.observer import make_observer
    from flexobs_core.model.full_model import FullModel
    from flexobs_core.simulation.plant import Plant
    from flexobs_core.simulation.trajectory import ReferenceMotion

    n = 30
    ref = ReferenceMotion(FullModel(None))
    cfg = EstimatorConfig(filter="full")
    core = EstimatorCore(cfg)
    obs = make_observer("full", None, cfg.observer_config())
    plant = Plant(FullModel(None), ref, seed=0)
    outs, ref_q, ref_tip, held = [], [], [], None
    for k in range(n):
        if k:
            plant.advance()
        s = plant.measure()
        # run_study's loop
        t = (k * DT) * 1e-9  # the core's filter time (stamp - first stamp)
        if k == 0:
            obs.reset(t, s.angles)
        else:
            obs.step(t, s.angles, s.curvatures, held)
        held = s.torques
        e = obs.estimate()
        ref_q.append(e["q"])
        ref_tip.append(e["tip_elastic"])
        # the core, parts in a scrambled order
        stamp = T0 + k * DT
        outs += core.add("torques", stamp, core.expected["torques"], s.torques)
        outs += core.add("curvatures", stamp, core.expected["curvatures"], s.curvatures)
        outs += core.add("angles", stamp, core.expected["angles"], s.angles)
    assert len(outs) == n
    np.testing.assert_array_equal([o["estimate"]["q"] for o in outs], ref_q)
    np.testing.assert_array_equal([o["estimate"]["tip_elastic"] for o in outs], ref_tip)
    st = core.status()
    assert st["updates"] == n - 1 and st["filter_type"] == "full" and not st["diverged"]
    info = core.info()
    assert info["state_dim"] == 60 and info["q_names"] == ANG and len(info["p_names"]) == 30


@pytest.mark.parametrize("kind", ["reduced", "full"])
def test_predict_ahead_is_bit_exact_including_gaps(kind):
    """core.add + predict_ahead after every sample == Observer.step: bit-for-bit while no
    sample is lost; after a lost sample (the prediction made ahead undone) to the model's
    solver tolerance (its loop-closure warm starts differ); through a re-initialising gap."""
    from flexobs_core.model.full_model import FullModel
    from flexobs_core.simulation.plant import Plant
    from flexobs_core.simulation.trajectory import ReferenceMotion

    if kind == "reduced":
        pytest.importorskip("flexobs_core.reduction.reduced_model")
    ref = ReferenceMotion(FullModel(None))
    cfg = EstimatorConfig(filter=kind, torque_filter_hz=0.0)
    a, b = EstimatorCore(cfg), EstimatorCore(cfg)
    plant = Plant(FullModel(None), ref, seed=1)
    skip = {7, 8, 15}                      # samples lost: the predictions ahead of them undone
    n_ahead = 0
    for k in range(40):
        if k:
            plant.advance()
        s = plant.measure()
        if k in skip:
            continue
        stamp = T0 + k * DT + (10**9 if k >= 30 else 0)   # a 1 s gap at 30: re-initialise
        outs = []
        for core in (a, b):
            o = []
            for part, v in (("angles", s.angles), ("curvatures", s.curvatures), ("torques", s.torques)):
                o += core.add(part, stamp, core.expected[part], v)
            outs.append(o)
        n_ahead += a.predict_ahead()
        (oa,), (ob,) = outs
        exact = k < min(skip)
        for key in ("q", "q_dot", "p", "p_dot", "P", "tip_position"):
            if exact:
                np.testing.assert_array_equal(oa["estimate"][key], ob["estimate"][key], err_msg=f"{k} {key}")
            else:
                ref = np.asarray(ob["estimate"][key])
                np.testing.assert_allclose(oa["estimate"][key], ref, rtol=1e-3,
                                           atol=1e-3 * np.max(np.abs(ref)), err_msg=f"{k} {key}")
        assert oa["nis"] == pytest.approx(ob["nis"], rel=1e-3, abs=1e-6, nan_ok=True)
    sa, sb = a.status(), b.status()
    assert_brief_matches(a)
    a.predict_ahead()            # a prediction pending: not counted in "predictions"
    assert_brief_matches(a)
    assert sa["ahead_undone"] == 2 + 1 and n_ahead == sa["ahead_predictions"] > 30
    assert sa["predictions"] == sb["predictions"] and sa["updates"] == sb["updates"]
    assert sa["stale_resets"] == sb["stale_resets"] == 1


def test_torque_input_sets_the_observer_torque_sigma():
    """measured: Table 3's sigma_T (scale 1); applied: applied_torque_sigma_scale x sigma_T."""
    assert EstimatorConfig().observer_config().torque_sigma_scale == 1.0
    cfg = EstimatorConfig(torque_input="applied", applied_torque_sigma_scale=0.05)
    assert cfg.observer_config().torque_sigma_scale == 0.05
    assert EstimatorConfig(applied_torque_sigma_scale=0.05).observer_config().torque_sigma_scale == 1.0


def test_nis_window_running_sum_equals_the_window_mean():
    """The convergence window keeps a running sum: it equals the exact mean of the last
    converged_window values at every step (re-summed once per window: no drift)."""
    core = EstimatorCore(EstimatorConfig(filter="full", converged_window=7), observer=StubObserver())
    rng = np.random.default_rng(0)
    vals = []
    for k in range(100):
        v = float(rng.exponential(6.0) * (1e6 if k == 3 else 1.0))   # one huge value must leave
        core._nis_window_append(v)
        vals.append(v)
        win = vals[-7:]
        assert core._nis_win_sum == pytest.approx(sum(win), rel=1e-12, abs=1e-9)
    assert core.status()["nis_window_mean"] == pytest.approx(np.mean(vals[-7:]), rel=1e-12)


def test_outputs_carry_the_innovation_covariance_of_the_rows_updated():
    """innovation_cov is the EKF's S of the last accepted update (nis = nu' S^-1 nu), ny x ny
    with NaN in the rows/columns a partial update did not carry; all NaN before any update."""
    from flexobs_core.model.full_model import FullModel
    from flexobs_core.simulation.plant import Plant
    from flexobs_core.simulation.trajectory import ReferenceMotion

    core = EstimatorCore(EstimatorConfig(filter="reduced"))
    plant = Plant(FullModel(None), ReferenceMotion(FullModel(None)), seed=0)
    outs = []
    for k in range(12):
        if k:
            plant.advance()
        s = plant.measure()
        stamp = T0 + k * DT
        outs += core.add("torques", stamp, core.expected["torques"], s.torques)
        outs += core.add("angles", stamp, core.expected["angles"], s.angles)
        if k < 8:                      # samples 8..11: angles alone (partial updates)
            outs += core.add("curvatures", stamp, core.expected["curvatures"], s.curvatures)
    outs += core.flush()
    assert outs[0]["initialized"] and np.all(np.isnan(outs[0]["innovation_cov"]))
    full = [o for o in outs if o["accepted"] and np.all(np.isfinite(o["innovation"]))]
    part = [o for o in outs if o["accepted"] and not np.all(np.isfinite(o["innovation"]))]
    assert len(full) >= 6 and part
    for o in full + part:
        nu, S = o["innovation"], o["innovation_cov"]
        sel = np.isfinite(nu)
        assert S.shape == (6, 6)
        assert np.array_equal(np.isfinite(S), np.outer(sel, sel))
        Ss = S[np.ix_(sel, sel)]
        np.testing.assert_allclose(Ss, Ss.T)
        assert o["nis"] == pytest.approx(float(nu[sel] @ np.linalg.solve(Ss, nu[sel])), rel=1e-9)
    assert np.isfinite(part[-1]["innovation_cov"][:3, :3]).all()

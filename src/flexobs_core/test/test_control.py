"""Tracking controller on the estimate (flexobs_core.control.tracking).

Fast: gain validation, NaN/bad input -> NaN (no command), saturation, the filters, the
tip-deflection compensation (moves the rigid tip by -u), the nominal target (follows the
model's response, corrects its tip error), the modal damper; the offline closed-loop
acceptance of issue 9 on the 1 s semicircle, seed 0, with the one-sample ROS latency (~15 s).
"""
from __future__ import annotations

import numpy as np
import pytest

from flexobs_core.control.targets import NominalTarget, _LowPass
from flexobs_core.control.tracking import ControllerGains, TrackingController, tracking_metrics
from flexobs_core.model.full_model import FullModel
from flexobs_core.simulation.trajectory import ReferenceMotion, rigid_tip


@pytest.fixture(scope="module")
def model():
    return FullModel()


@pytest.fixture(scope="module")
def ref(model):
    return ReferenceMotion(model, duration=1.0, dt_grid=2e-3)


@pytest.mark.parametrize("kw", [{"kp": [1.0, 2.0]}, {"kd": [1.0, -1.0, 0.0]}, {"tau_max": [1.0, 0.0, 1.0]},
                                {"d_el": [1.0]}, {"kp": [np.nan, 1.0, 1.0]}, {"k_comp": 2.0},
                                {"vel_cutoff_hz": -1.0}, {"damping_sign": 0.5}, {"target": "magic"},
                                {"nominal_h": 0.0}, {"modal_weights": [0.0, 0.0, 0.0]}, {"pd_motion_scale": [1.0, -1.0, 0.0]}])
def test_bad_gains_rejected_naming_them(model, ref, kw):
    with pytest.raises(ValueError) as e:
        TrackingController(model, ref, ControllerGains(**{"target": "rigid", **kw}))
    assert f"'{next(iter(kw))}'" in str(e.value)


def test_nan_or_malformed_estimate_gives_no_command(model, ref):
    c = TrackingController(model, ref, ControllerGains(target="rigid"))
    q = ref.q(0.1)
    z3, z2 = np.zeros(3), np.zeros(2)
    for args in ((q * np.nan, z3, z2), (q, z3, [np.nan, 0.0]), (q[:2], z3, z2), (q, z3, np.zeros(3))):
        tau = c.torque(0.1, *args)
        assert tau.shape == (3,) and np.all(np.isnan(tau))
    assert np.all(np.isnan(c.torque(0.1, q, z3, z2, [np.inf, 0.0])))


def test_on_the_reference_the_command_is_the_feedforward(model, ref):
    c = TrackingController(model, ref, ControllerGains(d_el=[0.0, 0.0], target="rigid"))
    for t in (0.0, 0.3, 0.7):
        np.testing.assert_allclose(c.torque(t, ref.q(t), ref.qd(t), np.zeros(2)), ref.torque(t), atol=1e-9)


def test_saturation_and_count(model, ref):
    c = TrackingController(model, ref, ControllerGains(tau_max=[0.1, 0.1, 0.01], target="rigid"))
    tau = c.torque(0.0, ref.q(0.0) + 0.5, np.zeros(3), np.zeros(2))
    np.testing.assert_allclose(np.abs(tau), [0.1, 0.1, 0.01])
    assert c.n_saturated == 1


def test_pd_pushes_back_and_damping_sign(model, ref):
    g = ControllerGains(kp=[10.0, 10.0, 1.0], kd=[0, 0, 0], d_el=[0.0, 0.0], feedforward=False, target="rigid")
    c = TrackingController(model, ref, g)
    dq = np.array([1e-3, -2e-3, 1e-3])
    np.testing.assert_allclose(c.torque(0.0, ref.q(0.0) + dq, np.zeros(3), np.zeros(2)), -np.asarray(g.kp) * dq, atol=1e-12)
    # elastic damping: +J^T D v (default sign), -J^T D v with damping_sign -1; high-pass off
    v = np.array([1e-3, -5e-4])
    out = {}
    for sign in (1.0, -1.0):
        c = TrackingController(model, ref, ControllerGains(kp=[0, 0, 0], kd=[0, 0, 0], d_el=[10.0, 10.0],
                                                           damping_sign=sign, vel_highpass_hz=0.0,
                                                           vel_cutoff_hz=0.0, feedforward=False,
                                                           target="rigid"))
        out[sign] = c.torque(0.0, ref.q(0.0), np.zeros(3), v)
    from flexobs_core.simulation.trajectory import tip_jacobian
    _, J = tip_jacobian(model, ref.q(0.0))
    np.testing.assert_allclose(out[1.0], J.T @ (10.0 * v), atol=1e-12)
    np.testing.assert_allclose(out[-1.0], -out[1.0], atol=1e-12)


def test_filters():
    lp = _LowPass(10.0)
    dt = 1e-3
    y = [lp(np.ones(1), dt)[0] for _ in range(200)]
    assert y[0] == 1.0                          # starts at the first input (no transient)
    lp.reset()
    lp(np.zeros(1), dt)
    y = [lp(np.ones(1), dt)[0] for _ in range(16)]
    assert y[-1] == pytest.approx(1 - np.exp(-2 * np.pi * 10 * 16e-3), rel=1e-9)   # one time constant
    # the damping's high-pass removes a constant elastic velocity (the slow bending)
    model = FullModel()
    ref = ReferenceMotion(model, duration=1.0, dt_grid=2e-3)
    c = TrackingController(model, ref, ControllerGains(kp=[0, 0, 0], kd=[0, 0, 0], d_el=[10.0, 10.0],
                                                       feedforward=False, vel_highpass_hz=5.0,
                                                       target="rigid"))
    taus = [c.torque(k * 2e-3, ref.q(0.0), np.zeros(3), np.array([1e-3, 0.0])) for k in range(500)]
    assert np.abs(taus[0]).max() == 0.0 and np.abs(taus[-1]).max() < 1e-6 * 10


def test_deflection_compensation_moves_the_rigid_tip_by_minus_u(model, ref):
    c = TrackingController(model, ref, ControllerGains(k_comp=1.0, target="rigid"))
    u = np.array([2e-4, -1e-4])
    t = 0.4
    qc, _ = c.target(t, u)
    np.testing.assert_allclose(rigid_tip(model, qc) - rigid_tip(model, ref.q(t)), -u, atol=2e-7)
    assert qc[ref.hold] == pytest.approx(ref.q(t)[ref.hold])


def test_tracking_metrics():
    t = np.arange(0, 2.0001, 0.002)
    path = np.zeros((t.size, 2))
    tip = np.c_[np.full(t.size, 3e-4), np.zeros(t.size)]
    el = np.c_[1e-5 * np.sin(2 * np.pi * 13 * t) + 5e-4, np.zeros(t.size)]
    m = tracking_metrics(t, tip, path, el)
    assert m["tip_tracking_rms_m"] == pytest.approx(3e-4)
    assert m["tip_residual_vibration_rms_m"] == pytest.approx(1e-5 / np.sqrt(2), rel=2e-2)  # mean removed
    assert m["tip_residual_elastic_rms_m"] == pytest.approx(np.hypot(5e-4, 1e-5 / np.sqrt(2)), rel=1e-3)


@pytest.fixture(scope="module")
def nominal(model, ref):
    return NominalTarget(model, ref, settle=0.2, h=2e-4)


def test_nominal_target_follows_the_flexible_response_and_corrects_its_tip(model, ref, nominal):
    n = nominal
    # the joints of the flexible mechanism leave the rigid reference by milliradians
    qr = np.array([ref.q(x) for x in n.t])
    assert np.abs(n.q_nom - qr).max() > 1e-3
    # the target is that response shifted so the rigid tip moves by the predicted tip error:
    # applied to the nominal response it leaves much less tip error
    shift = np.array([rigid_tip(model, a) - rigid_tip(model, b) for a, b in zip(n.q_target_true, n.q_nom, strict=True)])
    path = np.array([ref.tip(x) for x in n.t])
    rms = lambda e: np.sqrt(np.mean(np.sum(e**2, axis=1)))  # noqa: E731
    assert rms(n.tip_nom + shift - path) < 0.7 * rms(n.tip_nom - path)
    # without an observer there is no estimate bias; after the end it holds the last value
    assert not n.bias.any()
    np.testing.assert_allclose(n.q(10.0), n.q(n.t_end))
    np.testing.assert_allclose(n.qd(10.0), 0.0, atol=1e-6)


def test_modal_damper_acts_on_its_mode_only():
    from scipy.linalg import eigh

    from flexobs_core.control.targets import ModalDamper
    from flexobs_core.estimation.observer import make_observer
    red = make_observer("reduced").model
    q = np.array(red.full.mech.q_star)
    M, _, K, F = red.matrices(q, np.zeros(3))
    w2, V = eigh(K, M)
    md = ModalDamper(red, gain=30.0)
    nq = red.n_q
    phi1, phi2 = V[:, nq], V[:, nq + 1]
    assert np.sqrt(w2[nq]) / (2 * np.pi) == pytest.approx(13.2, abs=0.3)
    z = np.zeros(red.r)
    p_rigid = np.r_[q, np.zeros(red.r - nq)]
    tau1 = md.torque(q, np.zeros(3), p_rigid, 1e-3 * phi1, ahead=0.0)
    # modal force -g eta_dot on mode 1, none on mode 2
    assert phi1 @ F @ tau1 == pytest.approx(-30.0 * 1e-3, rel=1e-6)
    assert np.all(np.abs(md.torque(q, np.zeros(3), p_rigid, 1e-3 * phi2, ahead=0.0)) < 1e-9)
    # rigid motion (rates of q) is not vibration
    rig = np.r_[np.ones(nq), np.zeros(red.r - nq)]
    assert np.all(np.abs(md.torque(q, np.zeros(3), p_rigid, rig, ahead=0.0)) < 1e-9)
    # latency: a quarter period ahead the rate is -w eta (a mode at its extreme now moves back)
    w = np.sqrt(w2[nq])
    tau_q = md.torque(q, np.zeros(3), p_rigid + 1e-6 * phi1, z, ahead=0.25 * 2 * np.pi / w)
    assert phi1 @ F @ tau_q == pytest.approx(30.0 * w * 1e-6, rel=1e-6)
    # the heavy joints do the work
    assert np.abs(tau1[2]) < np.abs(tau1[0])


def _est_error(r):
    e = r["tip_elastic_est"] - r["tip_elastic"]
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


@pytest.fixture(scope="module")
def acceptance_runs():
    """Issue 9 acceptance, offline: the 1 s semicircle, seeds 0-2, one sample of ROS latency,
    the closed loop's estimator fed the applied torques (the commands)."""
    from flexobs_core.control.tracking import closed_loop_run
    from flexobs_core.estimation.config import EstimatorConfig, make_core_observer
    model = FullModel()
    ref = ReferenceMotion(model, duration=1.0)
    cfg = EstimatorConfig(torque_input="applied")
    obs = make_core_observer(cfg)
    ctl = TrackingController(model, ref, ControllerGains(), observer=make_core_observer(cfg), modal_model=obs.model)
    closed = {seed: closed_loop_run(ctl, make_core_observer(cfg), FullModel(), 1.0, settle=1.0, seed=seed,
                                    delay=1, torque_input="applied") for seed in (0, 1, 2)}
    open_ = closed_loop_run(None, make_core_observer(EstimatorConfig()), FullModel(), 1.0, settle=1.0, seed=0,
                            closed=False, ref=ref)
    # the same loop with the estimator on the measured torques (the paper's input)
    measured = closed_loop_run(ctl, make_core_observer(EstimatorConfig()), FullModel(), 1.0, settle=1.0,
                               seed=0, delay=1, torque_input="measured")
    print({k: (open_[k], [closed[s][k] for s in closed], measured[k])
           for k in ("tip_tracking_rms_m", "tip_residual_vibration_rms_m")})
    return open_, closed, ctl, measured


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_closed_loop_halves_the_residual_vibration(acceptance_runs, seed):
    open_, closed, _, _ = acceptance_runs
    # the acceptance ("halves"), kept as is: measured closed/open 0.446, 0.467, 0.404
    # (seeds 0-2). The runs are seeded and offline, so another CPU or BLAS moves these by
    # round-off (~1e-12 relative in this stable loop), far inside the 7 % left to the bound;
    # what moves them is the noise draw, i.e. the seed, and each seed is its own case here
    assert closed[seed]["tip_residual_vibration_rms_m"] <= 0.5 * open_["tip_residual_vibration_rms_m"]
    assert closed[seed]["tip_tracking_max_m"] < open_["tip_tracking_max_m"]   # and stays on the path


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_closed_loop_tracks_below_open_loop(acceptance_runs, seed):
    """Tip tracking RMS over motion + settle below the open loop's (which is noise-free: the
    same 0.341 mm for every seed), with a margin."""
    open_, closed, _, _ = acceptance_runs
    assert closed[seed]["tip_tracking_rms_m"] < 0.8 * open_["tip_tracking_rms_m"]


def test_applied_torque_input_estimates_better_than_measured(acceptance_runs):
    """Closed loop, seed 0: fed the applied torques the estimator's tip elastic estimate is
    closer to the truth than fed the measured ones (Table 3's torque noise is gone)."""
    _, closed, _, measured = acceptance_runs
    assert _est_error(closed[0]) < 0.8 * _est_error(measured)
    assert closed[0]["tip_tracking_rms_m"] < measured["tip_tracking_rms_m"]


def test_planned_feedforward_learns_on_the_model(acceptance_runs):
    """The learning iterations cut the model's own tip error by > 10x (rigid torques: 0.34 mm)."""
    _, _, ctl, _ = acceptance_runs
    h = ctl.plan.history
    assert h[0] == pytest.approx(3.4e-4, rel=0.05) and h[-1] < 0.1 * h[0]
    np.testing.assert_allclose(ctl.plan.tau[0], ctl.ref.torque(0.0), atol=0.05)
    assert np.all(ctl.plan.torque(ctl.plan.t_end + 1.0) == 0.0)


def test_pd_motion_scale_ramps_to_one_after_the_motion(model, ref):
    c = TrackingController(model, ref, ControllerGains(target="rigid", pd_motion_scale=[2.0, 2.0, 0.0]))
    np.testing.assert_allclose(c._motion_factor(0.5), [2.0, 2.0, 0.0])
    np.testing.assert_allclose(c._motion_factor(ref.duration + 0.05), [1.5, 1.5, 0.5])
    np.testing.assert_allclose(c._motion_factor(ref.duration + 1.0), [1.0, 1.0, 1.0])


def test_modal_weights_zero_keeps_a_motor_out():
    from flexobs_core.control.targets import ModalDamper
    from flexobs_core.estimation.observer import make_observer
    red = make_observer("reduced").model
    q = ReferenceMotion(FullModel(), duration=1.0).q(0.3)
    p = np.r_[q, np.zeros(red.r - 3)]
    pd = np.r_[np.zeros(3), 1e-3 * np.ones(red.r - 3)]
    tau = ModalDamper(red, 15.0, weights=[1.0, 1.0, 0.0]).torque(q, np.zeros(3), p, pd, ahead=0.0)
    assert tau[2] == 0.0 and np.any(tau[:2] != 0.0)

"""Plant system: truth + sensors (sec. 4.2)."""
import numpy as np
import pytest

from flexobs_core.model.full_model import FullModel
from flexobs_core.simulation.plant import Plant
from flexobs_core.simulation.sensors import TABLE3_SIGMA
from flexobs_core.simulation.simulate import simulate_open_loop
from flexobs_core.simulation.trajectory import ReferenceMotion


@pytest.fixture(scope="module")
def model_ref():
    fm = FullModel()
    return fm, ReferenceMotion(fm, duration=1.0, dt_grid=2e-3)


def test_plant_truth_equals_open_loop_simulation_with_zoh_torques(model_ref):
    fm, ref = model_ref
    plant = Plant(fm, ref, noise=False)
    for _ in range(50):
        plant.advance()
    dt = plant.sample_dt
    run = simulate_open_loop(fm, ref, t_end=0.1, torque=lambda t: ref.torque(np.floor(t / dt + 1e-9) * dt))
    np.testing.assert_allclose(plant.integ.x, run.x[-1], atol=1e-12)


def test_measurement_noise_matches_table3(model_ref):
    fm, ref = model_ref
    plant = Plant(fm, ref, seed=3)
    s = [plant.measure() for _ in range(4000)]  # same instant: pure noise
    ang = np.array([x.angles for x in s])
    cur = np.array([x.curvatures for x in s])
    for k, n in enumerate(("q1", "q2", "q3")):
        assert np.std(ang[:, k]) == pytest.approx(TABLE3_SIGMA[n], rel=0.06)
    for k, n in enumerate(("gamma1", "gamma2", "gamma4")):
        assert np.std(cur[:, k]) == pytest.approx(TABLE3_SIGMA[n], rel=0.06)
    # same seed, same readings; other seed, other readings
    a = Plant(fm, ref, seed=7).measure().angles
    b = Plant(fm, ref, seed=7).measure().angles
    c = Plant(fm, ref, seed=8).measure().angles
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_noise_off_reads_truth_through_the_adc(model_ref):
    fm, ref = model_ref
    plant = Plant(fm, ref, noise=False)
    for _ in range(100):
        plant.advance()
    s = plant.measure()
    lsb_angle = 20.0 / 2**24 / 1.5
    assert np.max(np.abs(s.angles - s.x[:3])) <= lsb_angle / 2 + 1e-15
    assert np.max(np.abs(s.curvatures - s.true_curvatures)) <= 20.0 / 2**24 / 100.0 / 2 + 1e-15
    assert np.any(s.angles != s.x[:3])  # quantised, not the float truth


def test_external_commands_and_bad_parameters(model_ref):
    fm, ref = model_ref
    plant = Plant(fm, ref, input_mode="external", noise=False)
    plant.command([np.nan, 0.1, np.nan])
    assert np.array_equal(plant._torque(0.0), [0.0, 0.1, 0.0])
    with pytest.raises(ValueError, match="3 values"):
        plant.command([1.0, 2.0])
    with pytest.raises(ValueError, match="input_mode"):
        Plant(fm, ref, input_mode="joystick")
    with pytest.raises(ValueError, match="multiple"):
        Plant(fm, ref, sample_dt=2.5e-4, h=1e-4)


def test_repeat_mode_plays_the_motion_backwards(model_ref):
    fm, ref = model_ref
    plant = Plant(fm, ref, end_mode="repeat", noise=False)
    T = ref.duration
    np.testing.assert_allclose(plant._torque(T + 0.3), ref.torque(T - 0.3), atol=1e-12)
    np.testing.assert_allclose(plant._torque(2 * T + 0.3), ref.torque(0.3), atol=1e-12)


def test_measure_torques_reads_the_latched_command_with_the_samples_noise(model_ref):
    """Closed loop: measure(), command(), measure_torques(): no extra noise draw, no truth;
    the same seed gives the same noise on every channel in reference and external mode."""
    fm, ref = model_ref
    ext, rfm = Plant(fm, ref, seed=5, input_mode="external"), Plant(fm, ref, seed=5)
    for k in range(5):
        if k:
            ext.advance()
            rfm.advance()
        se, sr = ext.measure(), rfm.measure()
        tau = ref.torque(ext.t)
        ext.command(tau)
        assert np.array_equal(se.angles, sr.angles) and np.array_equal(se.curvatures, sr.curvatures)
        # the external plant's reading of its command = the reference plant's reading of the same torque
        np.testing.assert_allclose(ext.measure_torques(), sr.torques, atol=1e-5)
        assert np.array_equal(rfm.measure_torques(), sr.torques)       # reference: the same reading
        state = ext.sensors.rng.bit_generator.state
        ext.measure_torques()
        assert ext.sensors.rng.bit_generator.state == state              # no new draw
    np.testing.assert_allclose(ext.integ.x, rfm.integ.x, atol=1e-12)    # same torques applied
    quiet = Plant(fm, ref, noise=False, input_mode="external")
    quiet.measure()
    quiet.command([0.5, -0.25, 0.01])
    np.testing.assert_allclose(quiet.measure_torques(), [0.5, -0.25, 0.01], atol=3e-6)


# ------------------------------------------------------------------ actuator limits, failures
def _six_bar_dict():
    import yaml

    from flexobs_core.model.mechanism import DEFAULT_MECHANISM
    return yaml.safe_load(DEFAULT_MECHANISM.read_text())


@pytest.mark.parametrize("bad", [-1.0, 0.0, float("nan"), float("inf"), "strong", True, [1.0]])
def test_bad_torque_limit_is_a_one_line_error_naming_file_and_actuator(tmp_path, bad):
    import yaml

    from flexobs_core.model.mechanism import MechanismError, load_mechanism
    d = _six_bar_dict()
    d["actuators"][2]["torque_limit"] = bad
    f = tmp_path / "m.yaml"
    f.write_text(yaml.safe_dump(d))
    with pytest.raises(MechanismError) as e:
        load_mechanism(f)
    msg = str(e.value)
    assert "\n" not in msg and str(f) in msg and "actuators[2] (T3): torque_limit" in msg, msg


def test_torque_limits_from_the_mechanism_else_the_torque_channel_full_scale(model_ref):
    from flexobs_core.model.mechanism import mechanism_from_dict
    fm, ref = model_ref
    assert [a.torque_limit for a in fm.mech.actuators] == [20.0, 20.0, 2.0]   # six_bar.yaml
    np.testing.assert_array_equal(Plant(fm, ref, noise=False).torque_limits, [20.0, 20.0, 2.0])
    d = _six_bar_dict()
    for a in d["actuators"]:
        a.pop("torque_limit")
    d["actuators"][1]["torque_limit"] = 3.5
    bare = FullModel(mechanism_from_dict(d))
    assert bare.mech.actuators[0].torque_limit is None
    # default = ADC range / torque gain (0.5 V per N m): 10 V -> 20 N m, 4 V -> 8 N m
    np.testing.assert_array_equal(Plant(bare, ref, noise=False).torque_limits, [20.0, 3.5, 20.0])
    np.testing.assert_array_equal(Plant(bare, ref, noise=False, adc_range=4.0).torque_limits,
                                  [8.0, 3.5, 8.0])


def test_huge_commands_are_saturated_counted_and_integrated_clipped(model_ref):
    fm, ref = model_ref
    a, b = (Plant(fm, ref, noise=False, input_mode="external") for _ in range(2))
    for k, cmd in enumerate(([1e6, -1e308, 0.5], [100.0, 0.0, -1e6], [19.0, 1.0, 1.5])):
        if k:
            a.advance()
            b.advance()
        a.measure()
        b.measure()
        a.command(cmd)
        clipped = np.clip(cmd, -a.torque_limits, a.torque_limits)
        b.command(clipped)
        assert np.array_equal(a.applied_torques(), clipped)
        np.testing.assert_allclose(a.measure_torques(), clipped, atol=1e-5)  # measured = applied
    a.advance()
    b.advance()
    assert a.saturated.tolist() == [2, 1, 1] and b.saturated.tolist() == [0, 0, 0]
    assert a.rejected_commands.tolist() == [0, 0, 0] and a.failure is None
    # same torques integrated; the two plants share fm's loop-closure warm start, so their
    # Newton iterations stop at different points within its 1e-12 tolerance (as above)
    np.testing.assert_allclose(a.integ.x, b.integ.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.integ.v, b.integ.v, rtol=0, atol=1e-9)


def test_nonfinite_commands_are_never_applied(model_ref):
    fm, ref = model_ref
    p = Plant(fm, ref, noise=False, input_mode="external")
    p.measure()
    p.command([np.inf, np.nan, -np.inf])
    assert np.array_equal(p.applied_torques(), [0.0, 0.0, 0.0])
    assert p.rejected_commands.tolist() == [1, 0, 1]     # NaN = "no command", not an error
    p.advance()
    assert np.all(np.isfinite(p.integ.x)) and p.saturated.tolist() == [0, 0, 0]


def test_reference_torques_are_saturated_too(model_ref):
    from flexobs_core.model.mechanism import mechanism_from_dict
    fm, ref = model_ref
    d = _six_bar_dict()
    d["actuators"][0]["torque_limit"] = 0.1   # the 1 s semicircle needs up to 4.3 N m on T1
    p = Plant(FullModel(mechanism_from_dict(d)), ref, noise=False)
    for _ in range(100):
        assert abs(p.measure().true_torques[0]) <= 0.1
        p.advance()
    assert p.saturated[0] > 50 and p.saturated[1:].tolist() == [0, 0]


def test_a_failing_simulation_holds_its_last_good_state_and_says_why(model_ref):
    """Saturated at +-20 N m the five-bar leaves its assembly branch (~0.2 s): the plant keeps
    going on the state of its last good sample, reports time and cause, and never raises."""
    fm, _ = model_ref
    model = FullModel()          # its own loop-closure warm start: it ends at the held state
    p = Plant(model, ReferenceMotion(model, duration=1.0, dt_grid=2e-3), seed=1, input_mode="external")
    states = {}
    for _ in range(750):         # 1.5 s: failure observed at 0.206 s, margin for other CPUs/BLAS
        s = p.measure()
        states[round(s.t / p.sample_dt)] = s.x
        p.command([1e6, 1e6, 1e6])
        p.advance()
        if p.failure is not None:
            break
    f = p.failure
    assert f is not None, "saturated run did not fail: pick a harder command"
    # f.t is the integrator's sum of 0.1 ms steps (rounding ~1e-17 s a step): 1e-9 s of slack
    assert f.cause.startswith("KinematicsError: loop closure")
    assert f.held_t - 1e-9 <= f.t < f.held_t + p.sample_dt
    assert f"failed at t={f.t:.6f} s" in f.message and "holding the state" in f.message
    k_held = round(f.held_t / p.sample_dt)
    assert p.k == k_held + 1
    for _ in range(5):           # time moves on, the state does not; fresh noise, finite readings
        s = p.measure()
        assert np.array_equal(s.x, states[k_held]) and s.t == pytest.approx(p.k * p.sample_dt)
        assert np.all(np.isfinite(np.r_[s.angles, s.curvatures, s.tip, s.torques]))
        p.command([1e6, np.inf, 0.0])
        p.advance()
    assert p.failure is f and p.saturated.tolist() == [k_held + 6, k_held + 1, k_held + 1]
    assert p.rejected_commands.tolist() == [0, 5, 0]


def test_forced_integration_failure_restores_the_state_exactly(model_ref, monkeypatch):
    fm, ref = model_ref
    p = Plant(fm, ref, noise=False)
    for _ in range(3):
        p.advance()
    x, v, a, t = p.integ.x.copy(), p.integ.v.copy(), p.integ.a.copy(), p.integ.t
    real = p.integ.advance

    def diverge(tau, n):          # two good steps, then a diverged one (as Newmark reports it)
        real(tau, 2)
        raise FloatingPointError(f"integration diverged at t={p.integ.t:.6f}")
    monkeypatch.setattr(p.integ, "advance", diverge)
    p.advance()
    assert p.failure.cause == "FloatingPointError: integration diverged at t=0.006200"
    assert p.failure.t == pytest.approx(0.0062) and p.failure.held_t == pytest.approx(0.006)
    assert np.array_equal(p.integ.x, x) and np.array_equal(p.integ.v, v)
    assert np.array_equal(p.integ.a, a) and p.integ.t == t and p.k == 4
    np.testing.assert_array_equal(p.measure().x, x)
    monkeypatch.setattr(p.integ, "advance", lambda tau, n: pytest.fail("integrated after a failure"))
    p.advance()
    # a bug is not a simulation failure: it propagates
    q = Plant(fm, ref, noise=False)
    monkeypatch.setattr(q.integ, "advance", lambda tau, n: None + 1)
    with pytest.raises(TypeError):
        q.advance()

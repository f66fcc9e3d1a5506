"""Plant system: truth + sensors (sec. 4.2)."""
import numpy as np
import pytest

from flexobs_core.full_model import FullModel
from flexobs_core.plant import Plant
from flexobs_core.sensors import TABLE3_SIGMA
from flexobs_core.simulate import simulate_open_loop
from flexobs_core.trajectory import ReferenceMotion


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

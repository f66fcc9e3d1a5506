"""Why a fast link needs geometric stiffness: the spin-up beam (Kane, Ryan & Banerjee 1987).

A 10 m beam clamped to a hub spun up to omega_s in 15 s.  Its tip deflection, with the
centrifugal stiffening (the default) and without (the linear ERLS model of the paper), against
the geometrically exact co-rotational beam that src/flexobs_core/test/test_geometric_stiffness.py
builds (peaks in docs/geometric_stiffness.md).  Run: ./flexobs exec python examples/spin_up.py
(tests/test_examples.py runs it too).
"""
import numpy as np

import flexobs_core as fx
from flexobs_core.model.mechanism import DATA_DIR
from flexobs_core.simulation.simulate import simulate_prescribed, spin_up

#: peak tip deflection [m] of the converged co-rotational reference (docs/geometric_stiffness.md)
REFERENCE_PEAK_M = {1.0: 0.4483, 1.5: 0.6630, 2.0: 0.8677}


def main(omega_s: float = 1.5, t_end: float = 20.0) -> dict:
    mech = fx.load_mechanism(DATA_DIR / "spin_up_beam.yaml")
    res = {"omega_s": omega_s, "reference_peak_m": REFERENCE_PEAK_M.get(omega_s)}
    for gs in (True, False):
        beam = fx.FullModel(mech, geometric_stiffness=gs)
        w1 = 2 * np.pi * beam.modes(clamped=True)[0][0]          # first clamped frequency
        run = simulate_prescribed(beam, spin_up(omega_s), t_end, h=5e-3, sample_dt=0.05)
        peak = float(np.abs(run.tip_local[:, 1]).max())          # transverse, hub frame
        if not np.isfinite(peak) or peak > 100.0:
            peak = float("inf")                                  # the linear model diverges
        res["with_kg" if gs else "without_kg"] = peak
    res["omega_s_over_omega1"] = omega_s / w1
    print(f"omega_s = {omega_s} rad/s = {res['omega_s_over_omega1']:.2f} x omega_1: peak tip deflection "
          f"{res['with_kg']:.4f} m with geometric stiffness, {res['without_kg']:.4g} m without "
          f"(reference {res['reference_peak_m']} m)")
    return res


if __name__ == "__main__":
    main()

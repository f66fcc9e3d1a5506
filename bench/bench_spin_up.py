"""Spin-up benchmark of the geometric stiffening (issue #21, docs/geometric_stiffness.md).

For each omega_s: the tip transverse deflection (hub frame) of the shipped
``spin_up_beam.yaml`` with geometric stiffness off ("before") and on ("after"), driven along
theta(t) by ``simulate_prescribed``, against the geometrically exact co-rotational beam of
``src/flexobs_core/test/test_geometric_stiffness.py`` (20 elements, HHT); the peak errors, the
constant-spin frequencies, and a PNG of the histories.  Prints a markdown table, writes
bench/results/spin_up.json and docs/img/spin_up_tip.png.

    ./flexobs exec python bench/bench_spin_up.py [--omegas 0.25 1 4 10]
"""
import argparse
import importlib.util
import json
import time
from pathlib import Path

import numpy as np

from flexobs_core.model.full_model import FullModel
from flexobs_core.simulation.simulate import simulate_prescribed, spin_up

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location(
    "gs_test", ROOT / "src/flexobs_core/test/test_geometric_stiffness.py")
gs_test = importlib.util.module_from_spec(spec)
spec.loader.exec_module(gs_test)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--omegas", type=float, nargs="+",
                    default=[0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 4.0, 6.0, 10.0])
    ap.add_argument("--t-end", type=float, default=20.0)
    args = ap.parse_args()
    on, off = FullModel(gs_test.SPIN), FullModel(gs_test.SPIN, geometric_stiffness=False)
    w1 = 2 * np.pi * on.modes(clamped=True)[0][0]
    rows, hist = [], {}
    for ws in args.omegas:
        t0 = time.perf_counter()
        ref = gs_test.CorotBeam(**gs_test.BEAM, ne=20).run(spin_up(ws), args.t_end)
        t_ref = time.perf_counter() - t0
        t0 = time.perf_counter()
        r = simulate_prescribed(on, spin_up(ws), args.t_end, h=5e-3, sample_dt=0.05)
        t_on = time.perf_counter() - t0
        after = r.tip_local[:, 1]
        try:
            before = simulate_prescribed(off, spin_up(ws), args.t_end, h=5e-3, sample_dt=0.05).tip_local[:, 1]
            b_peak = float(np.abs(before).max())
        except (FloatingPointError, np.linalg.LinAlgError) as exc:
            before, b_peak = None, float("inf")
            print(f"  ws {ws}: geometric stiffness off: {exc}")
        pk = float(np.abs(ref).max())
        row = {"omega_s": ws, "ratio_to_w1": ws / w1, "ref_peak_m": pk,
               "before_peak_m": b_peak, "before_peak_err": b_peak / pk - 1,
               "after_peak_m": float(np.abs(after).max()),
               "after_peak_err": float(np.abs(after).max() / pk - 1),
               "after_max_diff_over_peak": float(np.abs(after - ref).max() / pk),
               "ref_s": t_ref, "model_s": t_on}
        rows.append(row)
        hist[ws] = (r.t, ref, after, before)
        print(row, flush=True)
    ritz = gs_test.RitzBeam(**gs_test.BEAM)
    freqs = [{"spin": W, "ritz_rad_s": ritz.frequency(W), "no_gs_rad_s": float(np.sqrt(max(w1**2 - W**2, 0)))}
             for W in (0.5, 1.0, 1.5, 2.0)]
    print("| omega_s [rad/s] | omega_s/w1 | reference peak [m] | before (no K_G) | after (K_G) | after, max history error / peak |")
    print("|---|---|---|---|---|---|")
    for r_ in rows:
        b = "diverges" if not np.isfinite(r_["before_peak_err"]) or r_["before_peak_m"] > 100 else \
            f"{100 * r_['before_peak_err']:+.1f} %"
        print(f"| {r_['omega_s']:g} | {r_['ratio_to_w1']:.2f} | {r_['ref_peak_m']:.4f} | {b} | "
              f"{100 * r_['after_peak_err']:+.2f} % | {100 * r_['after_max_diff_over_peak']:.2f} % |")
    out = ROOT / "bench/results/spin_up.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"w1_rad_s": w1, "rows": rows, "frequencies": freqs}, indent=2))
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for i, ws in enumerate([w for w in (1.0, 4.0, 10.0) if w in hist] or list(hist)[:3]):
        t, ref, after, before = hist[ws]
        c = f"C{i}"
        ax.plot(t, ref, color=c, lw=2.5, alpha=0.4, label=f"geometrically exact, ws = {ws:g}")
        ax.plot(t, after, color=c, lw=1, label=f"flexobs (K_G on), ws = {ws:g}")
        if before is not None and np.abs(before).max() < 3 * np.abs(ref).max():
            ax.plot(t, before, color=c, lw=1, ls=":", label=f"flexobs (K_G off), ws = {ws:g}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("tip transverse deflection, hub frame [m]")
    ax.set_title("Spin-up beam (Kane, Ryan & Banerjee 1987): 10 m, 10 elements")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    png = ROOT / "docs/img/spin_up_tip.png"
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    print("wrote", out, png)


if __name__ == "__main__":
    main()

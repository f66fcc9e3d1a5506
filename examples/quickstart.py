"""flexobs in 20 lines: the paper's six-bar, its reduced EKF fed by a simulated plant.

Run: ./flexobs exec python examples/quickstart.py   (tests/test_quickstart.py runs it too)
"""
import numpy as np

import flexobs_core as fx


def main(n_samples: int = 500) -> dict:
    mech = fx.load_mechanism()                        # data/six_bar.yaml (the paper's)
    truth = fx.FullModel(mech)                        # eq. 2: the "real mechanism"
    print(f"full model: {truth.n} dofs; reduced: r = {fx.ReducedModel(truth).r}")  # eqs. 4-9
    plant = fx.Plant(truth, fx.ReferenceMotion(truth), seed=0)   # Newmark + Table 3 sensors
    cfg = fx.EstimatorConfig(filter="reduced")
    core = fx.EstimatorCore(cfg, observer=fx.make_observer("reduced", mech, cfg.observer_config()))
    tips, err = {}, []
    for k in range(n_samples):                        # 500 Hz samples, stamped in ns
        s = plant.measure() if k == 0 else (plant.advance(), plant.measure())[1]
        tips[k * 2_000_000] = s.tip_elastic
        for kind in ("angles", "curvatures", "torques"):
            for out in core.add(kind, k * 2_000_000, [], getattr(s, kind)):
                err.append(out["estimate"]["tip_elastic"] - tips[out["stamp_ns"]])
    rms = lambda a: float(np.sqrt(np.mean(np.square(a))))   # noqa: E731
    res = {"estimates": len(err), "tip_elastic_rms_m": rms(list(tips.values())),
           "tip_elastic_rms_error_m": rms(err[len(err) // 2:])}   # second half: converged
    print(res)
    return res


if __name__ == "__main__":
    main()

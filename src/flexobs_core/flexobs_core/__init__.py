"""flexobs_core: state estimation (rigid motion + elastic vibration) of planar flexible-link
mechanisms, after Palomba, Richiedei, Trevisani (2018).  ROS-free.

The public API (``examples/quickstart.py`` shows it end to end)::

    import flexobs_core as fx
    mech = fx.load_mechanism()                       # a mechanism file (default: the six-bar)
    full = fx.FullModel(mech)                        # the full ERLS model, eq. 2
    reduced = fx.ReducedModel(full)                  # modified Craig-Bampton, eqs. 4-9
    observer = fx.make_observer("reduced", mech)     # the multirate EKF on it, eqs. 10-15
    core = fx.EstimatorCore(fx.EstimatorConfig())    # streams of stamped parts -> estimates
    plant = fx.Plant(full, fx.ReferenceMotion(full)) # the simulated mechanism + its sensors

Names are imported on first use (module ``__getattr__``): ``import flexobs_core`` loads
neither numpy nor numba.  The folders are the architecture (docs/layout.md): ``model``,
``reduction``, ``simulation``, ``estimation``, ``control``, ``kernels``, ``studies``.
"""
from __future__ import annotations

import importlib

#: public name -> the module that defines it
_API = {
    "Mechanism": "flexobs_core.model.mechanism",
    "MechanismError": "flexobs_core.model.schema",
    "load_mechanism": "flexobs_core.model.mechanism",
    "mechanism_from_dict": "flexobs_core.model.mechanism",
    "FullModel": "flexobs_core.model.full_model",
    "ReducedModel": "flexobs_core.reduction.reduced_model",
    "ReductionError": "flexobs_core.reduction",
    "Observer": "flexobs_core.estimation.observer",
    "ObserverConfig": "flexobs_core.estimation.observer",
    "make_observer": "flexobs_core.estimation.observer",
    "EstimatorConfig": "flexobs_core.estimation.config",
    "EstimatorCore": "flexobs_core.estimation.estimator",
    "ReferenceMotion": "flexobs_core.simulation.trajectory",
    "Plant": "flexobs_core.simulation.plant",
    "run_study": "flexobs_core.studies.study",
}
__all__ = sorted(_API)


def __getattr__(name: str):
    mod = _API.get(name)
    if mod is None:
        raise AttributeError(f"module 'flexobs_core' has no attribute {name!r}")
    value = getattr(importlib.import_module(mod), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

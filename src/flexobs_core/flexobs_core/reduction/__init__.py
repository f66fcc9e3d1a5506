"""Model-order reduction (paper sec. 2.2): the modified Craig-Bampton reduced model (eqs. 3-9) and
its accuracy measures (eqs. 16-17, IMR)."""


class ReductionError(ValueError):
    """The reduction cannot be built as asked (bad method, singular partition, ...)."""

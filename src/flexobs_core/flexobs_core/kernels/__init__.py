"""The compiled (numba) backend: twins of the numpy reference functions of ``model``,
``reduction`` and ``estimation``, checked against them by one agreement suite."""

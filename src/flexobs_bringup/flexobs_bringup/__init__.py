"""flexobs bringup: the demos (``./flexobs demo``, ``--closed-loop``) and their process tools."""

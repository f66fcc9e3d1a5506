"""Offline studies and tools: the estimation study (Figs. 3-10), the payload sensitivity (eq. 21,
Fig. 11), campaigns, observer synthesis, noise tuning, plots and the command line."""

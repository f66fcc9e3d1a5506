"""The "real mechanism" (paper sec. 4): time integration of the full model, reference motions,
sensors (Table 3), sensor profiles and the plant system that ties them together."""

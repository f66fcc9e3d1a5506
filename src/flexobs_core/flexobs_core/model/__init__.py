"""The full-order model (paper sec. 2.1): mechanism files, beam elements, ERLS kinematics with the
loop closure, the full model of eq. 2, the master/slave partition and the deformed shape."""

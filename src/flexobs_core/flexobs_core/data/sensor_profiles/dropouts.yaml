# drivers + the strain DAQ silent for 1 s in the middle of the motion, and later the torque
# stream silent for 1 s (the six-bar's semicircle runs 0-3 s, then rings down).
name: dropouts
description: drivers + curvatures silent 0.8-1.8 s, torques silent 2.0-3.0 s
seed: 0
joints:     {rate_hz: 1000.0, offset_s: 0.0}
curvatures: {rate_hz: 500.0, offset_s: 0.0003, dropouts: [[0.8, 1.8]]}
torques:    {rate_hz: 1000.0, offset_s: 0.0, dropouts: [[2.0, 3.0]]}

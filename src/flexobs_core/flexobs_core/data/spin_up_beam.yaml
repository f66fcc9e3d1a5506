# The flexible-beam spin-up benchmark (Kane, Ryan & Banerjee 1987; Simo & Vu-Quoc 1987): a 10 m
# beam clamped to a hub, horizontal plane. Schema: SCHEMA.md; choices and the benchmark:
# spin_up_beam.md beside this file. Points are the assembly at q_star [m].
name: spin-up-beam
description: Kane-Ryan-Banerjee / Simo-Vu-Quoc spin-up beam (10 m, 10 elements), hub-driven
material: {E: 68950000000.0, rho: 2766.67}
points:
  O: [0.0, 0.0]
  T: [10.0, 0.0]
links:
- name: beam
  points: [O, T]
  elements: 10
  # section depth in the plane (strain gauge surface at d/2): the rectangle of this A and I
  # is 2.0 mm x 36.8 mm (sqrt(12 I / A) = 36.8 mm)
  diameter: 0.03676
  area: 7.3e-5
  second_moment: 8.218e-9
joints:
- {name: O, point: O, links: [beam], ground: true}
coordinates:
- {name: q1, type: absolute, link: beam, point: O}
actuators:
- {name: T1, link: beam, point: O, torque_limit: 500.0}
tip: {link: beam, point: T}
sensors:
- {name: q1, type: angle, coordinate: q1, sigma: 0.001}
- {name: gamma1, type: curvature, link: beam, at: 0.05}
damping: {alpha: 0.0, beta: 0.0}
q_star: [0.0]
masters:
- {link: beam, point: T, dofs: [x, y]}
geometric_stiffness: true
motion:
  type: joint
  duration: 20.0
  waypoints: [[0.0], [2.0], [0.0]]

# A single flexible link on a motor (the classic flexible-arm benchmark). Schema: SCHEMA.md;
# choices: single_link.md beside this file. Points are the assembly at q_star [m].
name: single-flexible-link
description: aluminium rod on a hub motor, tip mass; horizontal plane
material: {E: 69000000000.0, rho: 2700.0}
points:
  O: [0.0, 0.0]
  T: [0.6, 0.0]
links:
- name: link1
  points: [O, T]
  elements: 6
  diameter: 0.01
joints:
- {name: O, point: O, links: [link1], ground: true}
coordinates:
- {name: q1, type: absolute, link: link1, point: O}
actuators:
- {name: T1, link: link1, point: O, torque_limit: 5.0}
masses:
- {link: link1, point: O, mass: 1.5, inertia: 0.002, label: hub motor rotor}
payload: {link: link1, point: T, mass: 0.05}
tip: {link: link1, point: T}
sensors:
- {name: q1, type: angle, coordinate: q1, sigma: 0.001}
- {name: gamma1, type: curvature, link: link1, at: 0.1}
damping: {type: rayleigh, zeta: 0.01, f_low_hz: 10.0, f_high_hz: 150.0}
q_star: [0.0]
masters:
- {link: link1, point: T, dofs: [x, y]}
motion:
  type: joint
  duration: 2.0
  waypoints: [[0.0], [1.0], [0.0]]

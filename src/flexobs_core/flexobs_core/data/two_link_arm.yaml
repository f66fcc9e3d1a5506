# A two-link serial flexible arm (open chain, two motors, strain gauges on both links).
# Schema: SCHEMA.md; choices: two_link_arm.md beside this file. Points: the assembly at q_star [m].
name: two-link-flexible-arm
description: shoulder motor at O, elbow motor at A carried by link 1; horizontal plane
material: {E: 69000000000.0, rho: 2700.0}
points:
  O: [0.0, 0.0]
  A: [0.351033025, 0.191770215]
  B: [0.312379676, 0.489269659]
links:
- name: link1
  points: [O, A]
  elements: 4
  diameter: 0.012
- name: link2
  points: [A, B]
  elements: 4
  diameter: 0.006
joints:
- {name: O, point: O, links: [link1], ground: true}
- {name: A, point: A, links: [link1, link2]}
coordinates:
- {name: q1, type: absolute, link: link1, point: O}
- {name: q2, type: relative, link: link2, point: A, relative_to: link1}
actuators:
- {name: T1, link: link1, point: O, torque_limit: 10.0}
- {name: T2, link: link2, point: A, reaction_link: link1, torque_limit: 2.0}
masses:
- {link: link1, point: O, mass: 1.5, inertia: 0.002, label: shoulder motor rotor}
- {link: link1, point: A, mass: 0.4, inertia: 0.0002, label: elbow motor stator}
- {link: link2, point: A, mass: 0.05, inertia: 0.0001, label: elbow motor rotor}
payload: {link: link2, point: B, mass: 0.05}
tip: {link: link2, point: B}
sensors:
- {name: q1, type: angle, coordinate: q1, sigma: 0.001}
- {name: q2, type: angle, coordinate: q2, sigma: 0.001}
- {name: gamma1, type: curvature, link: link1, at: 0.125}
- {name: gamma2, type: curvature, link: link2, at: 0.125}
damping: {type: rayleigh, zeta: 0.01, f_low_hz: 10.0, f_high_hz: 150.0}
q_star: [0.5, 1.2]
masters:
- {link: link1, point: A, dofs: [x, y]}
- {link: link2, point: B, dofs: [x, y]}
motion: {type: task, duration: 1.5, path: semicircle, radius: 0.1, hold: []}

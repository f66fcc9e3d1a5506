# A flexible four-bar (crank-rocker, Grashof) driven at the crank. Schema: SCHEMA.md; choices:
# four_bar.md beside this file. Points are the assembly at q_star [m].
name: flexible-four-bar
description: crank O2-A, coupler A-P-B (tip P at its middle), rocker O4-B; horizontal plane
material: {E: 69000000000.0, rho: 2700.0}
points:
  O2: [0.0, 0.0]
  O4: [0.25, 0.0]
  A: [0.036235775, 0.093203909]
  P: [0.165314349, 0.169615438]
  B: [0.294392923, 0.246026967]
links:
- name: crank
  points: [O2, A]
  elements: 2
  diameter: 0.008
- name: coupler
  points: [A, P, B]
  elements: [2, 2]
  diameter: 0.004
- name: rocker
  points: [O4, B]
  elements: 4
  diameter: 0.004
joints:
- {name: O2, point: O2, links: [crank], ground: true}
- {name: O4, point: O4, links: [rocker], ground: true}
- {name: A, point: A, links: [crank, coupler]}
- {name: B, point: B, links: [coupler, rocker]}
coordinates:
- {name: q1, type: absolute, link: crank, point: O2}
actuators:
- {name: T1, link: crank, point: O2, torque_limit: 5.0}
masses:
- {link: crank, point: O2, mass: 1.0, inertia: 0.0005, label: crank motor rotor}
- {link: coupler, point: A, mass: 0.02, inertia: 0.0, label: bearing A}
- {link: coupler, point: B, mass: 0.02, inertia: 0.0, label: bearing B}
payload: {link: coupler, point: P, mass: 0.03}
tip: {link: coupler, point: P}
sensors:
- {name: q1, type: angle, coordinate: q1, sigma: 0.001}
- {name: gamma_coupler, type: curvature, link: coupler, at: 0.25}
- {name: gamma_rocker, type: curvature, link: rocker, at: 0.25}
damping: {type: rayleigh, zeta: 0.01, f_low_hz: 10.0, f_high_hz: 150.0}
q_star: [1.2]
masters:
- {link: coupler, point: P, dofs: [x, y]}
- {link: coupler, point: B, dofs: [x, y]}
motion:
  type: joint
  duration: 1.5
  waypoints: [[1.2], [2.4], [1.2]]

# A single grounded link (6 elements, 0.5 m): the smallest mechanism of the backend tests
# (test_backend_agreement.py, test_fast_backend.py load it with test_mechanism()).
name: single
material: {E: 6.9e+10, rho: 2700.0}
points: {O: [0, 0], T: [0.5, 0]}
links:
- {name: b, points: [O, T], elements: 6, diameter: 0.01}
joints:
- {point: O, links: [b], ground: true}
coordinates:
- {name: q, link: b, point: O}
actuators:
- {name: T, link: b, point: O}
masses:
- {link: b, point: O, mass: 0.1, inertia: 1.0e-3}
payload: {link: b, point: T, mass: 0.2}
tip: {link: b, point: T}
damping: {type: rayleigh, zeta: 0.02, f_low_hz: 10, f_high_hz: 500}
q_star: [0.3]

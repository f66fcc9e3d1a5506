"""Planar two-node frame element (axial bar + Euler-Bernoulli beam), in element axes.

Nodal dofs per element: d = [u1, v1, th1, u2, v2, th2] (axial, transverse, rotation).
The interpolation N(x) (2x6) is linear for the axial and cubic Hermite for the
transverse displacement.  Everything here is in element (link) axes; the rotation
into global axes is done by the model (method notes sec. 2).

Functions
- ``shape_functions(xi, L)``: N and d^2 v/dx^2 row (curvature row) at xi in [0, 1].
- ``mass_matrix(rhoA, L)``: consistent mass  int rhoA N^T N dx  (the classical
  rhoA L/420 [156 22L 54 -13L; ...] bending and rhoA L/6 [2 1; 1 2] axial blocks).
- ``stiffness_matrix(EA, EI, L)``.
- ``gyro_matrix(rhoA, L)``: W = int rhoA N^T (J N - N J_hat) dx, the element term
  of M_G (the matrix multiplying 2 u_dot in eq. 2): M_G = theta_dot T^T W T.
- ``geometric_matrix(L)``: G = int N_v'^T N_v' dx, the unit geometric (stress) stiffness
  of the bending dofs: K_G = N G for an element carrying the axial force N
  (docs/geometric_stiffness.md, eq. G2).
"""
from __future__ import annotations

import numpy as np

#: 4-point Gauss-Legendre on [0, 1]: exact for polynomials up to degree 7.
_GX, _GW = np.polynomial.legendre.leggauss(4)
GAUSS_XI = 0.5 * (_GX + 1.0)
GAUSS_W = 0.5 * _GW

J2 = np.array([[0.0, -1.0], [1.0, 0.0]])
J_HAT = np.zeros((6, 6))
J_HAT[0:2, 0:2] = J2
J_HAT[3:5, 3:5] = J2


def shape_functions(xi: float, L: float) -> tuple[np.ndarray, np.ndarray]:
    """Return N (2x6) and the curvature row B (6,) with v''(x) = B @ d at xi = x/L."""
    h1 = 1 - 3 * xi**2 + 2 * xi**3
    h2 = xi - 2 * xi**2 + xi**3
    h3 = 3 * xi**2 - 2 * xi**3
    h4 = -(xi**2) + xi**3
    N = np.array([
        [1 - xi, 0.0, 0.0, xi, 0.0, 0.0],
        [0.0, h1, L * h2, 0.0, h3, L * h4],
    ])
    # second derivatives w.r.t. x = xi L
    B = np.array([
        0.0, (-6 + 12 * xi) / L**2, (-4 + 6 * xi) / L,
        0.0, (6 - 12 * xi) / L**2, (-2 + 6 * xi) / L,
    ])
    return N, B


def _integrate(fun, L: float) -> np.ndarray:
    return sum(w * L * fun(x) for x, w in zip(GAUSS_XI, GAUSS_W, strict=True))


def mass_matrix(rhoA: float, L: float) -> np.ndarray:
    """Consistent mass matrix int_0^L rhoA N^T N dx (6x6), by exact Gauss quadrature."""
    def f(xi):
        N, _ = shape_functions(xi, L)
        return rhoA * N.T @ N
    return _integrate(f, L)


def stiffness_matrix(EA: float, EI: float, L: float) -> np.ndarray:
    """Elastic stiffness (6x6): EA/L bar and EI/L^3 [12 6L -12 6L; ...] beam."""
    k = np.zeros((6, 6))
    a = EA / L
    k[np.ix_([0, 3], [0, 3])] = a * np.array([[1, -1], [-1, 1]])
    b = EI / L**3
    kb = b * np.array([
        [12, 6 * L, -12, 6 * L],
        [6 * L, 4 * L**2, -6 * L, 2 * L**2],
        [-12, -6 * L, 12, -6 * L],
        [6 * L, 2 * L**2, -6 * L, 4 * L**2],
    ])
    k[np.ix_([1, 2, 4, 5], [1, 2, 4, 5])] = kb
    return k


def gyro_matrix(rhoA: float, L: float) -> np.ndarray:
    """W = int rhoA N^T (J N - N J_hat) dx (6x6), element part of M_G (method notes sec. 2).

    Derivation: a material point of the element is p = r(q) + R(theta) N T u_e, so
    p_dot = R N T (S q_dot + u_dot) + theta_dot R (J N - N J_hat) T u_e; the cross term of
    the kinetic energy gives the Coriolis-type force 2 theta_dot T^T W T u_dot.
    W vanishes for nodal (lumped) masses and annihilates rigid fields.
    """
    def f(xi):
        N, _ = shape_functions(xi, L)
        return rhoA * N.T @ (J2 @ N - N @ J_HAT)
    return _integrate(f, L)


def geometric_matrix(L: float) -> np.ndarray:
    """Unit geometric stiffness G = int_0^L N_v'(x)^T N_v'(x) dx (6x6, bending dofs only).

    The element with axial force N (tension > 0) stores the second-order strain energy
    U_G = 1/2 int N v'^2 dx = 1/2 N d^T G d (the von Karman strain u' + v'^2/2 at constant
    N, docs/geometric_stiffness.md eq. G1-G2), so its geometric stiffness is K_G = N G; in
    closed form the textbook (e.g. Cook et al., Concepts and Applications of FE Analysis,
    eq. 18.2-5; Przemieniecki eq. 15.7) N/(30 L) [36 3L -36 3L; 3L 4L^2 -3L -L^2;
    -36 -3L 36 -3L; 3L -L^2 -3L 4L^2] on (v1, th1, v2, th2).  Computed here by exact Gauss
    quadrature of the Hermite slopes (degree 4 integrand).
    """
    def f(xi):
        h1 = (-6 * xi + 6 * xi**2) / L
        h2 = 1 - 4 * xi + 3 * xi**2
        h3 = (6 * xi - 6 * xi**2) / L
        h4 = -2 * xi + 3 * xi**2
        dv = np.array([0.0, h1, h2, 0.0, h3, h4])
        return np.outer(dv, dv)
    return _integrate(f, L)


def circular_section(diameter: float) -> tuple[float, float]:
    """Area and second moment of area of a solid circular section."""
    A = np.pi * diameter**2 / 4
    I = np.pi * diameter**4 / 64
    return A, I

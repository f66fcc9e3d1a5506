"""Issue #21: geometric (centrifugal) stiffening of the full ERLS model.

Independent truth built here, not from flexobs code:
- ``CorotBeam``: a geometrically exact planar beam (co-rotational 2-node elements, Crisfield
  1991 ch. 7) in the *inertial* frame, node 0 clamped to the hub (x = y = 0, rotation theta(t)),
  total-Lagrangian unknowns, constant consistent translational mass, HHT-alpha + Newton.  No
  floating frame, no linearisation in the deflection: the converged reference of the spin-up
  benchmark (Kane, Ryan & Banerjee 1987; Simo & Vu-Quoc 1987).
- ``RitzBeam``: Rayleigh-Ritz on clamped-free Euler-Bernoulli eigenfunctions in the hub frame
  with the centrifugal stiffening of the exact axial foreshortening, N(s) = rho A w^2 (L^2 -
  s^2)/2 (Kane et al. 1987, first order): its constant-spin eigenproblem
  (K + W^2 (S - M)) phi = w^2 M phi gives the stiffened in-plane bending frequency.

The flexobs side: the shipped ``spin_up_beam.yaml`` (10 elements) driven along theta(t) by
``simulate.simulate_prescribed`` (exact computed torque).
"""
import numpy as np
import pytest
from scipy.linalg import eigh
from scipy.optimize import brentq, curve_fit

from flexobs_core.model.full_model import FullModel
from flexobs_core.model.mechanism import (
    DATA_DIR,
    MechanismError,
    load_mechanism,
    mechanism_from_dict,
)
from flexobs_core.simulation.simulate import simulate_prescribed, spin_up

SPIN = str(DATA_DIR / "spin_up_beam.yaml")
#: the benchmark's beam (issue #21): L [m], E [Pa], I [m^4], rho [kg/m^3], A [m^2]
BEAM = dict(L=10.0, E=6.895e10, I=8.218e-9, rho=2766.67, A=7.3e-5)


class CorotBeam:
    """Geometrically exact co-rotational planar beam on a hub with prescribed angle."""

    def __init__(self, L, E, I, rho, A, ne=20, alpha=-0.05):
        self.ne, self.L0 = ne, L / ne
        self.EA, self.EI = E * A, E * I
        n = 3 * (ne + 1)
        self.n = n
        self.X0 = np.zeros(n)
        self.X0[0::3] = np.linspace(0, L, ne + 1)
        m = rho * A * self.L0
        M = np.zeros((n, n))
        for e in range(ne):
            for d in (0, 1):      # linear interpolation of the translations: constant mass
                i, j = 3 * e + d, 3 * e + 3 + d
                M[i, i] += m / 3
                M[j, j] += m / 3
                M[i, j] += m / 6
                M[j, i] += m / 6
            for k in (2, 5):      # rotary inertia (section + Hermite-like m L^2/105)
                M[3 * e + k, 3 * e + k] += rho * I * self.L0 / 2 + m * self.L0**2 / 105
        self.M = M
        self.alpha = alpha        # HHT: beta, gamma for second order + high-frequency damping
        self.beta = (1 - alpha) ** 2 / 4
        self.gamma = (1 - 2 * alpha) / 2

    def internal(self, d):
        """Internal force and tangent at total displacements d (Crisfield eqs. 7.19-7.27)."""
        ne, L0 = self.ne, self.L0
        x = self.X0 + d
        dx, dy = x[3::3] - x[0:-3:3], x[4::3] - x[1:-3:3]
        Ln = np.hypot(dx, dy)
        c, s = dx / Ln, dy / Ln
        beta = np.arctan2(dy, dx)
        th1 = np.angle(np.exp(1j * (d[2:-3:3] - beta)))
        th2 = np.angle(np.exp(1j * (d[5::3] - beta)))
        N = self.EA * (Ln - L0) / L0
        M1 = self.EI / L0 * (4 * th1 + 2 * th2)
        M2 = self.EI / L0 * (2 * th1 + 4 * th2)
        z0, o = np.zeros(ne), np.ones(ne)
        r = np.stack([-c, -s, z0, c, s, z0], 1)
        zv = np.stack([s, -c, z0, -s, c, z0], 1)
        b1 = np.stack([-s / Ln, c / Ln, o, s / Ln, -c / Ln, z0], 1)
        b2 = np.stack([-s / Ln, c / Ln, z0, s / Ln, -c / Ln, o], 1)
        fe = r * N[:, None] + b1 * M1[:, None] + b2 * M2[:, None]
        B = np.stack([b1, b2], 1)
        Ke = (self.EA / L0) * r[:, :, None] * r[:, None, :]
        Ke += np.einsum("eai,ab,ebj->eij", B, np.array([[4, 2], [2, 4]]) * (self.EI / L0), B)
        Ke += (N / Ln)[:, None, None] * zv[:, :, None] * zv[:, None, :]
        Ke += ((M1 + M2) / Ln**2)[:, None, None] * (r[:, :, None] * zv[:, None, :]
                                                     + zv[:, :, None] * r[:, None, :])
        idx = 3 * np.arange(ne)[:, None] + np.arange(6)[None, :]
        f = np.zeros(self.n)
        K = np.zeros((self.n, self.n))
        np.add.at(f, idx, fe)
        np.add.at(K, (idx[:, :, None], idx[:, None, :]), Ke)
        return f, K

    def run(self, motion, t_end, h=5e-3, sample_dt=0.05):
        """Tip transverse deflection in the hub frame at t = 0, sample_dt, ... (HHT-alpha)."""
        a_, b_, g_ = self.alpha, self.beta, self.gamma
        fr = np.arange(3, self.n)
        d, v, acc = np.zeros(self.n), np.zeros(self.n), np.zeros(self.n)
        th, w, al = (float(x[0]) for x in motion(0.0))
        d[2], v[2], acc[2] = th, w, al
        f_old, _ = self.internal(d)
        Mff = self.M[np.ix_(fr, fr)]
        acc[fr] = np.linalg.solve(Mff, -f_old[fr] - self.M[fr, 2] * al)
        every = int(round(sample_dt / h))
        tips = [self._tip(d)]
        for k in range(1, int(round(t_end / h)) + 1):
            th, w, al = (float(x[0]) for x in motion(k * h))
            dp = d + h * v + h * h * (0.5 - b_) * acc
            vp = v + h * (1 - g_) * acc
            dn = dp + h * h * b_ * acc
            dn[2] = th
            for _ in range(30):
                an = (dn - dp) / (b_ * h * h)
                an[2] = al
                fn, Kn = self.internal(dn)
                res = (self.M @ an + (1 + a_) * fn - a_ * f_old)[fr]
                delta = np.linalg.solve(Mff / (b_ * h * h) + (1 + a_) * Kn[np.ix_(fr, fr)], -res)
                dn[fr] += delta
                if np.abs(delta).max() < 1e-10:
                    break
            else:
                raise RuntimeError("CorotBeam: Newton did not converge")
            an = (dn - dp) / (b_ * h * h)
            an[2] = al
            v = vp + g_ * h * an
            v[2] = w
            d, acc = dn, an
            f_old, _ = self.internal(d)
            if k % every == 0:
                tips.append(self._tip(d))
        return np.array(tips)

    def _tip(self, d):
        x, y, th = self.X0[-3] + d[-3], d[-2], d[2]
        return -np.sin(th) * x + np.cos(th) * y


class RitzBeam:
    """Rayleigh-Ritz, n clamped-free eigenfunctions, with the foreshortening stiffening."""

    def __init__(self, L, E, I, rho, A, n=8, ng=400):
        bl = [brentq(lambda x: 1 + np.cos(x) * np.cosh(x), (k + 0.5) * np.pi - 1.5,
                     (k + 0.5) * np.pi + 1.5) for k in range(n)]
        gx, gw = np.polynomial.legendre.leggauss(ng)
        s, w = 0.5 * L * (gx + 1), 0.5 * L * gw
        P, dP, ddP = [], [], []
        for b in bl:
            k = b / L
            sg = (np.cosh(b) + np.cos(b)) / (np.sinh(b) + np.sin(b))
            x = k * s
            P.append(np.cosh(x) - np.cos(x) - sg * (np.sinh(x) - np.sin(x)))
            dP.append(k * (np.sinh(x) + np.sin(x) - sg * (np.cosh(x) - np.cos(x))))
            ddP.append(k * k * (np.cosh(x) + np.cos(x) - sg * (np.sinh(x) + np.sin(x))))
        P, dP, ddP = map(np.array, (P, dP, ddP))
        self.M = rho * A * (P * w) @ P.T
        self.K = E * I * (ddP * w) @ ddP.T
        self.S = rho * A * (dP * (w * (L**2 - s**2) / 2)) @ dP.T

    def frequency(self, spin):
        """First in-plane bending frequency [rad/s] at constant spin [rad/s]."""
        return float(np.sqrt(eigh(self.K + spin**2 * (self.S - self.M), self.M,
                                  eigvals_only=True)[0]))


def model_tip(full, omega_s, t_end=20.0, h=5e-3, sample_dt=0.05):
    r = simulate_prescribed(full, spin_up(omega_s), t_end, h=h, sample_dt=sample_dt)
    return r.tip_local[:, 1]


def test_geometric_matrix_closed_form():
    """beam.geometric_matrix = the textbook N/(30L)[36 3L -36 3L; ...] (unit N)."""
    from flexobs_core.model import beam
    L = 0.37
    ref = np.array([[36, 3 * L, -36, 3 * L], [3 * L, 4 * L**2, -3 * L, -L**2],
                    [-36, -3 * L, 36, -3 * L], [3 * L, -L**2, -3 * L, 4 * L**2]]) / (30 * L)
    G = beam.geometric_matrix(L)
    b = [1, 2, 4, 5]
    np.testing.assert_allclose(G[np.ix_(b, b)], ref, atol=1e-12)
    assert np.abs(np.delete(np.delete(G, b, 0), b, 1)).max() == 0.0


def test_axial_force_is_centrifugal():
    """A link pinned at a fixed hub spinning at w: N(s) = rho A w^2 (L^2 - s^2)/2 (no payload),
    at each element's mid-span to the 10-element mesh's accuracy (consistent load: N_e = the
    element average of the exact N, which differs from the mid-span value by rho A w^2 Le^2/24
    = 0.1 % here)."""
    f = FullModel(SPIN)
    w = 3.0
    N = f.axial_forces([0.7], [w])
    s = np.array([(f.mech.node_s[a] + f.mech.node_s[b]) / 2 for a, b in f.ge_nodes])
    exact = BEAM["rho"] * BEAM["A"] * w**2 * (BEAM["L"]**2 - s**2) / 2
    np.testing.assert_allclose(N, exact, rtol=2e-3, atol=2e-3 * exact.max())
    assert np.all(f.axial_forces([0.7], [0.0]) == 0.0)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_backends_and_switch(backend):
    """Both backends give the same K_bar with K_G (round-off, margin 1e-9 relative for any BLAS);
    geometric_stiffness: false removes exactly the geometric part; K_G = 0 at rest (modes)."""
    on = FullModel(SPIN, backend=backend)
    off = FullModel(SPIN, backend=backend, geometric_stiffness=False)
    ref = FullModel(SPIN, backend="numpy")
    q, qd = np.array([0.3]), np.array([2.0])
    K_on, K_off, K_ref = on.matrices(q, qd)[2], off.matrices(q, qd)[2], ref.matrices(q, qd)[2]
    np.testing.assert_allclose(K_on, K_ref, rtol=0, atol=1e-9 * np.abs(K_ref).max())
    KG = K_on[1:, 1:] - K_off[1:, 1:]
    np.testing.assert_allclose(KG, on.geometric_stiffness_matrix(q, qd), atol=1e-9 * np.abs(KG).max())
    assert np.abs(KG).max() > 1.0                     # there is something to compare
    np.testing.assert_array_equal(on.matrices(q, np.zeros(1))[2], off.matrices(q, np.zeros(1))[2])
    x = np.r_[q, 1e-3 * np.sin(np.arange(on.n_u))]
    xd = np.r_[qd, np.zeros(on.n_u)]
    a = on.accel(x, xd, np.zeros(1))
    M, C, K, F = ref.matrices(q, qd)
    np.testing.assert_allclose(a, np.linalg.solve(M, -C @ xd - K @ x), rtol=0,
                               atol=1e-9 * np.abs(a).max())


def test_option_in_file():
    d = load_mechanism(SPIN)
    assert d.geometric_stiffness is True
    import yaml
    raw = yaml.safe_load(open(SPIN))
    raw["geometric_stiffness"] = "yes"
    with pytest.raises(MechanismError, match="geometric_stiffness must be true or false"):
        mechanism_from_dict(raw, source="x.yaml")
    raw["geometric_stiffness"] = False
    assert FullModel(mechanism_from_dict(raw)).ge_nodes.shape[0] == 0
    raw["links"][0]["area"] = -1.0
    with pytest.raises(MechanismError, match="area"):
        mechanism_from_dict(raw, source="x.yaml")


def _fit_frequency(t, y):
    """Frequency [rad/s] of the dominant oscillation of y(t): zero-crossing guess + LSQ fit."""
    y = y - y.mean()
    up = np.nonzero((y[:-1] < 0) & (y[1:] >= 0))[0]
    w0 = 2 * np.pi * (len(up) - 1) / (t[up[-1]] - t[up[0]])
    popt, _ = curve_fit(lambda t, a, b, c, w: a * np.cos(w * t) + b * np.sin(w * t) + c,
                        t, y, p0=[y[0], 0.0, 0.0, w0])
    return abs(popt[3])


def test_constant_spin_frequency():
    """Under constant spin W the first in-plane bending frequency of the model follows the
    stiffened value of the independent Ritz eigenproblem within 1 % (the issue's acceptance);
    without geometric stiffness it follows sqrt(w1^2 - W^2) (softening only), > 5 % off at
    W = 1 (so this test separates the two)."""
    ritz = RitzBeam(**BEAM)
    on, off = FullModel(SPIN), FullModel(SPIN, geometric_stiffness=False)
    _, V = on.modes(clamped=True)
    u0 = 0.01 * V[:, 0] / np.abs(V[:, 0]).max()       # first clamped mode, 1 cm
    w1 = ritz.frequency(0.0)
    assert abs(w1 - 1.862) < 2e-3                       # the 1.862 rad/s
    for spin in (0.5, 1.0, 1.5, 2.0):
        motion = (lambda W: lambda t: (np.array([W * t]), np.array([W]), np.array([0.0])))(spin)
        ref = ritz.frequency(spin)
        r = simulate_prescribed(on, motion, 30.0, h=1e-2, sample_dt=0.05, u0=u0)
        w = _fit_frequency(r.t, r.tip_local[:, 1])
        assert abs(w / ref - 1) < 0.01, (spin, w, ref)
        if spin == 1.0:
            r = simulate_prescribed(off, motion, 30.0, h=1e-2, sample_dt=0.05, u0=u0)
            w_off = _fit_frequency(r.t, r.tip_local[:, 1])
            assert abs(w_off / np.sqrt(w1**2 - spin**2) - 1) < 0.01
            assert w_off / ref - 1 < -0.05


def _peak_error(omega_s, ne=20):
    ref = CorotBeam(**BEAM, ne=ne).run(spin_up(omega_s), 20.0)
    tip = model_tip(FullModel(SPIN), omega_s)
    return np.abs(tip).max() / np.abs(ref).max() - 1, np.abs(tip - ref).max() / np.abs(ref).max()


def test_spin_up_against_geometrically_exact():
    """omega_s = 1.5 (0.8 x w1: the old model was +35 %): peak within 2 % of the co-rotational
    reference, the whole history within 2 % of the peak."""
    peak, hist = _peak_error(1.5)
    assert abs(peak) < 0.02 and hist < 0.02, (peak, hist)


@pytest.mark.slow
@pytest.mark.parametrize("omega_s", [0.25, 0.5, 0.75, 1.0, 2.0, 4.0, 6.0, 10.0])
def test_spin_up_benchmark(omega_s):
    """The issue's acceptance at every omega_s: bounded, peak within 2 % of the geometrically
    exact reference.  Measured (docs/geometric_stiffness.md): -0.1 ... +1.5 %; the 20-element
    co-rotational reference is converged to ~0.2 % (omega_s = 10: 40 elements -0.13 %, h / 2
    -0.01 %).  History bound 3 %: the peak's 2 % plus the phase drift of a 10-element model."""
    peak, hist = _peak_error(omega_s)
    assert abs(peak) < 0.02, (omega_s, peak, hist)
    assert hist < 0.03, (omega_s, peak, hist)


def test_rate_check():
    """synth/study's rate_check: the largest link rate along the motion over the first clamped
    frequency.  The spin-up file's joint motion (0 -> 2 rad -> 0 in 20 s, quintic: peak rate
    1.875 x 2 rad / 10 s = 0.375 rad/s) over w1 = 1.862 rad/s = 0.20: warned with geometric
    stiffness off (> 0.1), not with it on; the six-bar (w/w1 ~ 0.01) never."""
    from flexobs_core.model.validity import RATE_WARN_NO_GS, format_rate_check, rate_check
    from flexobs_core.simulation.trajectory import ReferenceMotion
    on = FullModel(SPIN)
    ref = ReferenceMotion(on)
    rc = rate_check(on, ref)
    assert abs(rc["max_link_rate_rad_s"] - 0.375) < 0.375 * 0.01      # 121-point grid: 1 %
    assert abs(rc["first_clamped_rad_s"] - 1.8623) < 1e-3
    assert rc["warning"] is None and rc["geometric_stiffness"] is True
    rc_off = rate_check(FullModel(SPIN, geometric_stiffness=False), ref)
    assert rc_off["rate_ratio"] > RATE_WARN_NO_GS and "geometric_stiffness" in rc_off["warning"]
    assert "WARNING" in format_rate_check(rc_off)
    six = FullModel()
    rc6 = rate_check(six, ReferenceMotion(six))
    assert rc6["rate_ratio"] < 0.05 and rc6["warning"] is None


def test_six_bar_barely_changes():
    """The paper's six-bar (issue #21 acceptance: its numbers change by < 0.5 %): modes at q*
    identical (K_G = 0 at rest), axial forces along the semicircle <= the issue's 2.4 N bound
    (measured 1.07 N), the open-loop truth's tip elastic displacement (3 s semicircle) within
    0.5 % of its peak (measured 1.3e-4 of the 0.19 mm peak; (w/w1)^2 = 7e-4)."""
    from flexobs_core.simulation.simulate import simulate_open_loop
    from flexobs_core.simulation.trajectory import ReferenceMotion
    on, off = FullModel(), FullModel(geometric_stiffness=False)
    for clamped in (False, True):
        np.testing.assert_array_equal(on.modes(clamped=clamped)[0], off.modes(clamped=clamped)[0])
    ref = ReferenceMotion(on)
    N = max(np.abs(on.axial_forces(ref.q(t), ref.qd(t))).max() for t in np.linspace(0, ref.duration, 31))
    assert 0.1 < N < 2.4
    a = simulate_open_loop(on, ref).tip_elastic
    b = simulate_open_loop(off, ref).tip_elastic
    peak = np.abs(b).max()
    assert np.abs(a - b).max() < 5e-3 * peak
    assert np.abs(a - b).max() > 0.0          # it is in the truth

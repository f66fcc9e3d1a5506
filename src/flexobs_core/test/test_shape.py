"""Deformed-shape reconstruction (flexobs_core.model.shape) against independent truth (issue 18)."""
import numpy as np
import pytest

from flexobs_core.model import beam
from flexobs_core.model.full_model import FullModel
from flexobs_core.model.mechanism import mechanism_from_dict
from flexobs_core.model.shape import MechanismShape, ShapeError, covariance_ellipse, load_shape

E, RHO, D = 69e9, 2700.0, 0.01
AREA, INERTIA = beam.circular_section(D)


def cantilever(n_el, L=0.5):
    """One link pinned to the ground at O, its ERLS coordinate there: elastically a cantilever
    clamped at O (ground translations fixed, the ERLS node's rotation fixed)."""
    return FullModel(mechanism_from_dict({
        "name": "cantilever", "material": {"E": E, "rho": RHO},
        "points": {"O": [0, 0], "T": [L, 0]},
        "links": [{"name": "b", "points": ["O", "T"], "elements": n_el, "diameter": D}],
        "joints": [{"point": "O", "links": ["b"], "ground": True}],
        "coordinates": [{"name": "q", "link": "b", "point": "O"}],
        "actuators": [{"name": "T", "link": "b", "point": "O"}],
        "masses": [], "tip": {"link": "b", "point": "T"},
        "damping": {"alpha": 0.0, "beta": 0.0}, "q_star": [0.0],
    }))


@pytest.fixture(scope="module")
def six_bar():
    return load_shape(None, reduced=True)


@pytest.mark.parametrize("n_el", [1, 3])
def test_end_loaded_cantilever_matches_beam_theory(n_el):
    """Static tip load on the model's own stiffness: transverse v(x) = F x^2 (3L - x) / (6 EI),
    axial u(x) = P x / EA. Cubic Hermite elements reproduce both exactly, between the nodes too,
    so the reconstructed centre line must follow the closed form everywhere."""
    L, q, F, Pax, scale = 0.5, 0.7, 3.0, 2000.0, 50.0
    full = cantilever(n_el, L)
    _, _, K, _ = full.matrices(np.array([q]), np.zeros(1))
    t, nrm = np.array([np.cos(q), np.sin(q)]), np.array([-np.sin(q), np.cos(q)])
    f = np.zeros(full.n_u)
    tip = full.tip_u
    f[tip] = F * nrm + Pax * t                       # global force at the tip node
    u = np.linalg.solve(K[1:, 1:], f)
    x = np.r_[q, u]
    sh = MechanismShape(full, samples_per_element=7).shape(x, scale)
    pts = sh.links[0]
    assert pts.shape == (7 * n_el + 1, 2)
    s = np.linspace(0.0, L, len(pts))                # equally spaced: elements of equal length
    v = F * s**2 * (3 * L - s) / (6 * E * INERTIA)
    ua = Pax * s / (E * AREA)
    want = (s + scale * ua)[:, None] * t + (scale * v)[:, None] * nrm
    # exact up to the solve's round-off: cond(K) ~ 1e8 here, errors ~1e-8 of the 3 cm drawn
    # deflection; 1e-6 relative leaves two decades on any CPU/BLAS
    assert np.max(np.abs(pts - want)) < 1e-6 * scale * v.max()
    # the tip is the model's own absolute tip position (rigid point + elastic) at scale 1
    one = MechanismShape(full).shape(x, 1.0)
    assert np.allclose(one.tip, full.tip_position(x), rtol=0, atol=1e-15)


def _six_bar_state(sh, rng):
    """A state near q* (any mechanism) with random elastic coordinates of ~0.1 mm."""
    full = sh.full
    q = np.array(full.mech.q_star) + rng.uniform(-0.05, 0.05, full.n_q)
    u = rng.normal(0.0, 1e-4, full.n_u)
    return np.r_[q, u]


def test_nodes_are_the_full_models_nodal_positions(six_bar):
    rng = np.random.default_rng(3)
    full = six_bar.full
    for scale in (1.0, 200.0):
        x = _six_bar_state(six_bar, rng)
        sh = six_bar.shape(x, scale)
        st = full.kin.state(x[: full.n_q])
        b = full.kin.nodal_positions(st.z) + scale * (full.P @ x[full.n_q:])
        assert np.allclose(sh.nodes.ravel(), b, rtol=0, atol=1e-14)
        # the centre lines pass through every node of their link, in order
        for li, lk in enumerate(full.mech.links):
            pts = sh.links[li]
            k = (len(pts) - 1) // (len(lk.nodes) - 1)
            node_xy = b.reshape(-1, 3)[lk.nodes, :2]
            assert np.allclose(pts[::k], node_xy, rtol=0, atol=1e-14)
        # tip: the rigid ERLS point (kin.point) plus scale x the tip's elastic translation
        want = full.kin.point(st.z, full.tip_link, full.tip_s) + scale * full.tip_elastic(x)
        assert np.allclose(sh.tip, want, rtol=0, atol=1e-14)
        if scale == 1.0:
            assert np.allclose(sh.tip, full.tip_position(x), rtol=0, atol=1e-14)


@pytest.mark.parametrize("name", ["six_bar", "four_bar", "two_link_arm"])
def test_links_meet_at_their_joints(name):
    """Loop closure + shared joint translations: every link through a joint reaches it,
    deformed and magnified (the centre lines are drawn from each link's own nodes)."""
    from flexobs_core.model.mechanism import DATA_DIR
    six_bar = load_shape(str(DATA_DIR / f"{name}.yaml"), reduced=False)
    x = _six_bar_state(six_bar, np.random.default_rng(5))
    mech = six_bar.mech
    sh = six_bar.shape(x, 300.0)
    for j, pos in zip(mech.joints, sh.joints, strict=True):
        for ln in j.links:
            li = mech.link_index(ln)
            lk = mech.links[li]
            k = list(lk.nodes).index(mech.node_at(ln, j.point))
            step = (len(sh.links[li]) - 1) // (len(lk.nodes) - 1)
            assert np.allclose(sh.links[li][k * step], pos, rtol=0, atol=1e-13), (j.name, ln)
    # and the ERLS (scale 0) is rigid: straight links of their nominal length
    rig = six_bar.shape(x, 0.0)
    for li, lk in enumerate(mech.links):
        pts = rig.links[li]
        assert np.isclose(np.linalg.norm(pts[-1] - pts[0]), lk.length, rtol=1e-12)
        d = (pts - pts[0]) @ np.array([[0, -1], [1, 0]]) @ (pts[-1] - pts[0])
        assert np.max(np.abs(d)) < 1e-12


def test_reduced_state_goes_through_H(six_bar):
    red = six_bar.reduced
    rng = np.random.default_rng(7)
    p = np.zeros(red.r)
    p[: red.n_q] = np.array(six_bar.mech.q_star) + rng.uniform(-0.05, 0.05, red.n_q)
    p[red.n_q:] = rng.normal(0.0, 1e-4, red.r - red.n_q)
    x = six_bar.full_state(p, red.p_names)
    assert np.allclose(x, red.expand(p), rtol=0, atol=0)
    sh = six_bar.shape(x, 100.0)
    st = six_bar.full.kin.state(p[: red.n_q])
    # the tip translations are masters: the drawn tip is rigid tip + scale x p[tip_p]
    want = six_bar.full.kin.point(st.z, six_bar.full.tip_link, six_bar.full.tip_s) \
        + 100.0 * red.tip_elastic(p)
    assert np.allclose(sh.tip, want, rtol=0, atol=1e-13)
    # a full-size p (the plant's truth) is taken as it is
    xf = _six_bar_state(six_bar, rng)
    assert np.array_equal(six_bar.full_state(xf), xf)


def test_bad_states_are_named(six_bar):
    red = six_bar.reduced
    with pytest.raises(ShapeError, match=r"/flexobs/state: p has 7 coordinates; mechanism .* has 30"):
        six_bar.full_state(np.zeros(7), where="/flexobs/state")
    with pytest.raises(ShapeError, match="p_names"):
        six_bar.full_state(np.zeros(red.r), [f"c{i}" for i in range(red.r)])
    with pytest.raises(ShapeError, match="non-finite"):
        six_bar.full_state(np.full(red.r, np.nan))
    with pytest.raises(ShapeError, match="x must have 30"):
        six_bar.shape(np.zeros(3))
    with pytest.raises(ShapeError, match="samples_per_element"):
        MechanismShape(six_bar.full, samples_per_element=0)
    # the reduced names with another rounding of a modal frequency label still match
    names = [n.replace("Hz)", "0Hz)") for n in red.p_names]
    six_bar.full_state(np.r_[six_bar.mech.q_star, np.zeros(red.r - red.n_q)], names)


def test_covariance_ellipse_is_the_k_sigma_contour():
    th = 0.4
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    cov = R @ np.diag([4e-8, 1e-9]) @ R.T
    c = np.array([0.3, -0.1])
    e = covariance_ellipse(c, cov, k=2.0, n=64)
    assert e.shape == (65, 2) and np.allclose(e[0], e[-1])
    d = e - c
    m = np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d)
    assert np.allclose(m, 4.0, rtol=1e-9)
    assert np.isclose(np.max(np.linalg.norm(d, axis=1)), 2 * 2e-4, rtol=1e-3)
    assert covariance_ellipse(c, np.full((2, 2), np.nan)) is None

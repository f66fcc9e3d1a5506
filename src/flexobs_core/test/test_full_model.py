"""Full-order ERLS model against independent truth (issue 3 acceptance)."""
import numpy as np
import pytest

from flexobs_core.model import beam
from flexobs_core.model.full_model import FullModel
from flexobs_core.model.mechanism import MechanismError, load_mechanism, mechanism_from_dict
from flexobs_core.simulation.integrators import Newmark
from flexobs_core.simulation.simulate import simulate_open_loop
from flexobs_core.simulation.trajectory import ReferenceMotion

E, RHO, D = 69e9, 2700.0, 0.01
A, I = beam.circular_section(D)


def single_link(n_el, L=0.5, tip_mass=0.0, rho=RHO, motor_inertia=0.0):
    d = {
        "name": "single", "material": {"E": E, "rho": rho},
        "points": {"O": [0, 0], "T": [L, 0]},
        "links": [{"name": "b", "points": ["O", "T"], "elements": n_el, "diameter": D}],
        "joints": [{"point": "O", "links": ["b"], "ground": True}],
        "coordinates": [{"name": "q", "link": "b", "point": "O"}],
        "actuators": [{"name": "T", "link": "b", "point": "O"}],
        "masses": [{"link": "b", "point": "O", "mass": 0.0, "inertia": motor_inertia}],
        "tip": {"link": "b", "point": "T"},
        "damping": {"alpha": 0.0, "beta": 0.0},
        "q_star": [0.0],
    }
    if tip_mass:
        d["payload"] = {"link": "b", "point": "T", "mass": tip_mass}
    return FullModel(mechanism_from_dict(d))


def eb_freq(betaL, L=0.5):
    return betaL**2 / (2 * np.pi * L**2) * np.sqrt(E * I / (RHO * A))


def test_consistent_mass_matches_closed_form():
    L, m = 0.3, RHO * A
    Mq = beam.mass_matrix(m, L)
    ref = m * L / 420 * np.array([[156, 22 * L, 54, -13 * L], [22 * L, 4 * L**2, 13 * L, -3 * L**2],
                                  [54, 13 * L, 156, -22 * L], [-13 * L, -3 * L**2, -22 * L, 4 * L**2]])
    np.testing.assert_allclose(Mq[np.ix_([1, 2, 4, 5], [1, 2, 4, 5])], ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(Mq[np.ix_([0, 3], [0, 3])], m * L / 6 * np.array([[2, 1], [1, 2]]), rtol=1e-12)


def test_clamped_free_link_matches_euler_bernoulli_and_converges():
    errs = []
    for n in (2, 5, 20):
        f, _ = single_link(n).modes(q=np.array([0.3]), clamped=True)
        bend = [fi for fi in f if fi < 5000][:3]
        errs.append([abs(bend[k] / eb_freq(b) - 1) for k, b in enumerate((1.8751, 4.6941, 7.8548))])
    assert max(errs[-1]) < 0.005, errs
    assert errs[0][2] > errs[1][2] > errs[2][2]  # mesh convergence of the third mode


def test_pinned_free_link_free_modes():
    """q free, no motor inertia: pinned-free beam, tan(bL) = tanh(bL) -> 3.9266, 7.0686, 10.2102.

    (A pinned-pinned single link has mobility -1: a structure, which the mechanism schema
    rejects; the pinned-free link is its mechanism counterpart.)"""
    f, _ = single_link(24).modes(q=np.array([1.0]))
    bend = [fi for fi in f if fi < 8000][:3]
    for k, b in enumerate((3.9266, 7.0686, 10.2102)):
        assert abs(bend[k] / eb_freq(b) - 1) < 0.005


def test_six_bar_dof_counts_and_table2_band():
    fm = FullModel()
    assert (fm.n_q, fm.n_u, fm.n) == (3, 27, 30)
    f, _ = fm.modes()
    assert abs(f[0] / 13.28 - 1) < 0.10
    assert np.sum(f < 180) >= 6


def _fd(fun, x, eps=1e-6):
    cols = []
    for i in range(len(x)):
        dx = np.zeros_like(x)
        dx[i] = eps
        cols.append((fun(x + dx) - fun(x - dx)) / (2 * eps))
    return np.array(cols).T


def test_jacobians_against_finite_differences():
    fm = FullModel()
    kin = fm.kin
    q0 = fm.mech.q_star + np.array([0.05, -0.04, 0.1])
    st = kin.state(q0)
    # closure Jacobian
    Jfd = _fd(lambda z: kin.residual(z, q0), st.z)
    np.testing.assert_allclose(kin.jacobian(st.z), Jfd, atol=1e-8)
    # S
    Sfd = _fd(lambda q: kin.nodal_positions(kin.solve(q)), q0, eps=1e-4)
    np.testing.assert_allclose(st.S, Sfd, atol=1e-7)
    qd = np.array([0.7, -0.4, 0.9])
    eps = 1e-4
    Sp = kin.state(q0 + eps * qd).S.copy()
    Sm = kin.state(q0 - eps * qd).S.copy()
    st = kin.state(q0)
    Sdot_fd = (Sp - Sm) / (2 * eps)
    np.testing.assert_allclose(kin.Sdot(st, qd), Sdot_fd, atol=1e-6)
    np.testing.assert_allclose(kin.Sdot_qdot(st, qd), Sdot_fd @ qd, atol=1e-6)


def test_bad_mechanisms_are_rejected_with_clear_messages(tmp_path):
    mech = load_mechanism()
    import yaml
    base = yaml.safe_load(open(mech.source))
    cases = [
        (lambda d: d.update(colour="red"), "unknown key"),
        (lambda d: d["links"][0].update(diameter=-1), "diameter"),
        (lambda d: d["joints"][2].update(links=["link1", "nolink"]), "nolink"),
        (lambda d: d["coordinates"].pop(), "mobility"),
    ]
    for mutate, msg in cases:
        d = yaml.safe_load(yaml.safe_dump(base))
        mutate(d)
        with pytest.raises(MechanismError, match=msg):
            mechanism_from_dict(d)
    with pytest.raises(MechanismError, match="not found"):
        load_mechanism(tmp_path / "missing.yaml")


def test_coriolis_on_rotating_link_and_nothing_spurious():
    """Prescribed rigid rotation omega, material points sliding radially with v(x) = v x / L
    (u = 0 now): the torque keeping q_ddot = 0 is the Coriolis torque
    2 omega int rhoA x v(x) dx + 2 omega m_tip L v = 2 omega v (rhoA L^2 / 3 + m_tip L)."""
    L, mt = 0.5, 0.2
    fm = single_link(8, L=L, tip_mass=mt)
    th, w, v = 0.4, 2.0, 0.3
    M, C, K, F = fm.matrices(np.array([th]), np.array([w]))
    er, et = np.array([np.cos(th), np.sin(th)]), np.array([-np.sin(th), np.cos(th)])
    ud = np.zeros(fm.n_u)
    udd = np.zeros(fm.n_u)
    for nd in range(fm.n_nodes):
        ix, iy = fm.mech.udof(nd, 0), fm.mech.udof(nd, 1)
        if ix >= 0:
            vx = v * fm.mech.node_s[nd] / L
            ud[[ix, iy]] = vx * er                # radial sliding, global components
            udd[[ix, iy]] = 2 * vx * w * et       # its acceleration at q_ddot = 0, u = 0
    xd = np.r_[w, ud]
    xdd = np.r_[0.0, udd]
    gen = M @ xdd + C @ xd                      # K x = 0 (u = 0)
    tau = gen[0] / F[0, 0]
    exact = 2 * w * v * (RHO * A * L**2 / 3 + mt * L)
    assert tau == pytest.approx(exact, rel=1e-10)
    # M_G annihilates rigid translations and rotations (nothing spurious)
    W = fm.Wloc
    trans = np.tile([1.0, 0.0, 0.0], fm.n_nodes)
    rot = np.ravel([[0.0, s, 1.0] for s in fm.mech.node_s])
    assert np.max(np.abs(W @ trans)) < 1e-12 and np.max(np.abs(W @ rot)) < 1e-12


def test_energy_conserved_in_free_motion():
    fm = FullModel(damping=False)
    f, V = fm.modes()
    x0 = np.r_[fm.mech.q_star, np.zeros(27)] + 2e-4 * V[:, 0] / np.max(np.abs(V[fm.n_q:, 0]))
    integ = Newmark(fm, 1e-4, x0=x0, tau0=np.zeros(3))
    e0 = sum(fm.energy(integ.x, integ.v))
    worst = 0.0
    for k in range(5000):
        integ.step(np.zeros(3))
        if k % 250 == 0:
            worst = max(worst, abs(sum(fm.energy(integ.x, integ.v)) / e0 - 1))
    assert worst < 0.01, worst


@pytest.mark.slow
def test_rigid_limit_follows_computed_torque_trajectory():
    fm = FullModel(E_scale=1e4)
    ref = ReferenceMotion(fm)
    run = simulate_open_loop(fm, ref)
    err = np.abs(run.x[:, :3] - ref.q(run.t)).max()
    assert err < 1e-4, err


def test_newmark_step_refinement_second_order():
    fm = FullModel()
    ref = ReferenceMotion(fm, duration=0.6, dt_grid=2e-3)
    tips = {}
    for h in (4e-4, 2e-4, 1e-4):
        run = simulate_open_loop(fm, ref, t_end=0.2, h=h, sample_dt=4e-4)
        tips[h] = run.x[-1]
    e1 = np.linalg.norm(tips[4e-4] - tips[1e-4])
    e2 = np.linalg.norm(tips[2e-4] - tips[1e-4])
    assert e2 < e1 / 2.5  # ~4x for a second-order scheme (3x with the reference's own error)

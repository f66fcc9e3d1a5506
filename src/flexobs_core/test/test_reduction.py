"""Modified Craig-Bampton reduction (issue 4 acceptance): eqs. 4-9, IMR, Table 2, path, time response."""
import copy
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from flexobs_core.kernels import reduction_kernels as rk
from flexobs_core.model.full_model import FullModel
from flexobs_core.model.indices import PartitionError, make_partition
from flexobs_core.model.mechanism import DEFAULT_MECHANISM, mechanism_from_dict
from flexobs_core.reduction import imr
from flexobs_core.reduction.reduced_model import ReducedModel, ReductionError, integrate_reduced
from flexobs_core.reduction.report import accuracy_report, path_configurations
from flexobs_core.simulation.trajectory import ReferenceMotion

BACKENDS = ["numpy"] + (["numba"] if rk.HAVE_NUMBA else [])
OUT = Path(__file__).resolve().parents[3] / "log" / "test_reduction"


@pytest.fixture(scope="module")
def full():
    return FullModel()


@pytest.fixture(scope="module")
def ref(full):
    return ReferenceMotion(full)


@pytest.fixture(scope="module")
def red(full):
    return ReducedModel(full)              # automatic IMR selection


@pytest.fixture(scope="module")
def path_q(full, ref):
    return path_configurations(full, 25, ref)[1]


def _rng_state(full, rng, spread=0.3):
    return full.mech.q_star + spread * rng.standard_normal(full.n_q), rng.standard_normal(full.n_q)


# ------------------------------------------------------------------ partition, H, R
def test_partition_is_the_papers_eq18(full, red):
    mech = full.mech
    assert red.m == 8 and red.n_q == 3 and len(red.master_u) == 5
    C, D, E = (mech.node_at("link4", "C"), mech.node_at("link4", "D"), mech.node_at("link5", "E"))
    assert list(red.master_u) == [mech.udof(C, 0), mech.udof(C, 1), mech.udof(D, 2),
                                  mech.udof(E, 0), mech.udof(E, 1)]
    assert red.p_names[:8] == ["q1", "q2", "q3", "x_C@link4", "y_C@link4", "theta_D@link4",
                               "x_E@link5", "y_E@link5"]
    assert red.m + red.s == full.n
    # the tip is a master: tip_p picks its translations
    p = np.arange(red.r, dtype=float)
    np.testing.assert_array_equal(red.tip_elastic(p), p[red.tip_p])
    x = red.expand(np.r_[full.mech.q_star, np.arange(1.0, red.r - 2)])
    np.testing.assert_allclose(full.tip_elastic(x), x[full.n_q + full.tip_u])


def test_shared_joint_translations_owned_by_first_link_of_joint(full):
    part = make_partition(full.mech)
    mech = full.mech
    for j in mech.joints:
        if j.ground:
            continue
        k = mech.udof(mech.node_at(j.links[0], j.point), 0)
        assert part.u_shared[k]
        assert part.u_owner[k] == mech.link_index(j.links[0]), j.name


@pytest.mark.parametrize("backend", BACKENDS)
def test_H_exact_on_masters_and_R_identity_at_q_star(full, red, backend):
    rm = ReducedModel(full, n_interior=5, backend=backend)
    rng = np.random.default_rng(0)
    for q in (full.mech.q_star, _rng_state(full, rng)[0]):
        H = rm.H(q)
        np.testing.assert_array_equal(H[rm.xm], np.eye(rm.r)[: rm.m])
        np.testing.assert_array_equal(rm.B(q)[:, : rm.n_q], 0.0)
    np.testing.assert_allclose(rm.R(full.mech.q_star), np.eye(rm.s), atol=1e-14)
    q = full.mech.q_star + np.array([0.3, -0.2, 0.5])
    R = rm.R(q)
    np.testing.assert_allclose(R.T @ R, np.eye(rm.s), atol=1e-14)
    assert np.abs(R - np.eye(rm.s)).max() > 0.1   # it does rotate away from q*


@pytest.mark.parametrize("backend", BACKENDS)
def test_guyan_is_exact_static_condensation(full, backend):
    rm = ReducedModel(full, n_interior=3, backend=backend)
    rng = np.random.default_rng(1)
    for _ in range(3):
        q, _ = _rng_state(full, rng, 0.5)
        _, _, K, _ = full.matrices(q, np.zeros(3))
        Bd = -np.linalg.solve(K[np.ix_(rm.xs, rm.xs)], K[np.ix_(rm.xs, rm.xm)])
        np.testing.assert_allclose(rm.B(q), Bd, atol=1e-10 * np.abs(Bd).max())


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("method", ["modified", "guyan"])
def test_fast_matrices_equal_projection_of_full_model(full, backend, method):
    """M~, C~, K~, F~ (and the curvature rows) from the constant basis = H^T (eq. 2) H."""
    rm = ReducedModel(full, n_interior=0 if method == "guyan" else 5, method=method, backend=backend)
    rng = np.random.default_rng(2)
    for _ in range(4):
        q, qd = _rng_state(full, rng)
        fast = rm.matrices(q, qd)
        slow = rm.matrices_reference(q, qd)
        for a, b, name in zip(fast, slow, "MCKF", strict=True):
            np.testing.assert_allclose(a, b, atol=1e-11 * np.abs(b).max(), err_msg=name)
        Ck = full.curvature_matrix(q) @ rm.H_u(q)
        np.testing.assert_allclose(rm.curvature_matrix(q), Ck, atol=1e-11 * np.abs(Ck).max())
        p = np.r_[q, 1e-3 * rng.standard_normal(rm.r - rm.n_q)]
        pd = np.r_[qd, 1e-2 * rng.standard_normal(rm.r - rm.n_q)]
        tau = rng.standard_normal(3)
        M, C, K, F = slow
        np.testing.assert_allclose(rm.accel(p, pd, tau), np.linalg.solve(M, F @ tau - C @ pd - K @ p),
                                   rtol=1e-9, atol=1e-9)
        z = np.r_[p, pd]
        np.testing.assert_allclose(rm.rhs(0.0, z, tau)[: rm.r], pd)


def test_constant_H_is_H_at_q_star(full):
    rc = ReducedModel(full, n_interior=5, method="constant")
    rm = ReducedModel(full, n_interior=5)
    q = full.mech.q_star + 0.4
    np.testing.assert_array_equal(rc.H(q), rm.H(full.mech.q_star))
    assert np.abs(rm.H(q) - rc.H(q)).max() > 1e-2


# ------------------------------------------------------------------ frequencies, Table 2
def test_all_interior_modes_reproduce_the_full_model(full, path_q):
    rm = ReducedModel(full, n_interior=22)
    assert rm.r == full.n
    for q in (full.mech.q_star, path_q[0], path_q[-1]):
        f_full = full.modes(q)[0]
        np.testing.assert_allclose(rm.frequencies(q), f_full, rtol=1e-8)


def test_table2_at_q_star_automatic_selection(full, red):
    """<= 13 dofs (8 masters + <= 5 interior), every mode below 180 Hz: NCO >= 0.99, eps_f <= 2 %."""
    assert red.r <= 13 and red.m == 8 and red.selection_met
    f_full = full.modes()[0]
    rows = red.table_star
    assert len(rows) == int(np.sum(f_full < 180.0)) == 6
    for r in rows:
        assert r["nco"] >= 0.99 and r["eps_f_percent"] <= 2.0, r
    # the paired reduced frequencies are the reduced model's own (fast path) frequencies
    fr = red.frequencies()
    for r in rows:
        assert np.min(np.abs(fr - r["f_reduced_hz"])) < 1e-9 * r["f_reduced_hz"]
    # fewest modes: one less top-ranked mode fails a threshold
    fewer = imr.meets(red._accuracy_star(np.sort(red.ranking[: red.n_eta - 1])), 0.99, 2.0)
    assert not fewer


def test_paper_size_13_meets_the_1_percent_goal(full):
    r5 = ReducedModel(full, n_interior=5)
    assert r5.r == 13
    s = imr.summarize(r5.table_star)
    assert s["min_nco"] >= 0.999 and s["max_eps_f_percent"] <= 1.0, s


def test_nco_is_scale_invariant_and_detects_a_wrong_shape(full):
    M, _, K, _ = full.matrices(full.mech.q_star, np.zeros(3))
    rm = ReducedModel(full, n_interior=5)
    H = rm.H(full.mech.q_star)
    a = imr.modal_accuracy(M, K, H, 180.0, 3)
    b = imr.modal_accuracy(M, K, H * np.linspace(0.5, 7.0, H.shape[1]), 180.0, 3)
    for x, y in zip(a, b, strict=True):
        assert x["nco"] == pytest.approx(y["nco"], rel=1e-9)
        assert x["f_reduced_hz"] == pytest.approx(y["f_reduced_hz"], rel=1e-9)
    g = ReducedModel(full, method="guyan")
    assert imr.summarize(g.table_star)["min_nco"] < 0.9   # Guyan alone misses modes


def test_ranking_puts_band_relevant_modes_first(red):
    s = red.scores
    assert np.all(np.diff(s[red.ranking]) <= 0)
    top = red.ranking[:2]
    assert s[top].min() > 100 * s[red.ranking[5:]].max()


# ------------------------------------------------------------------ along the path
def test_modified_cb_stays_accurate_along_the_path_and_beats_constant(full, red, ref, tmp_path):
    rep = accuracy_report(full, red, ref=ref, n_path=25, png=tmp_path / "path.png")
    assert len(rep["path_detail"]["t"]) >= 20
    mod, const, guy = rep["path"]["modified"], rep["path"]["constant"], rep["path"]["guyan"]
    assert mod["min_nco"] >= 0.98 and mod["max_eps_f_percent"] <= 5.0, mod
    assert const["min_nco"] < mod["min_nco"] and const["max_eps_f_percent"] > mod["max_eps_f_percent"]
    assert guy["min_nco"] < mod["min_nco"]
    # modified is better than constant at every configuration but q* (where they coincide)
    d = rep["path_detail"]
    worse = np.array(d["constant"]["max_eps_f_percent"]) >= np.array(d["modified"]["max_eps_f_percent"]) - 1e-9
    assert worse.all()
    for key in ("n_full", "n_reduced", "n_masters", "n_interior", "max_frequency_hz", "table",
                "ranking", "path"):
        assert key in rep
    assert set(rep["table"][0]) == {"f_full_hz", "f_reduced_hz", "nco", "eps_f_percent"}
    assert (tmp_path / "path.png").stat().st_size > 10_000
    json.dumps(rep)


class _NoR(ReducedModel):
    """The modified CB without R(q, q*) (Psi~ = Phi~): what eq. 6 is for."""

    def R(self, q):
        return np.eye(self.s)


def test_R_is_what_keeps_the_interior_modes_valid_along_the_path(full, red, ref):
    with_r = accuracy_report(full, red, ref=ref, n_path=25, methods=("modified",))["path"]["modified"]
    without = accuracy_report(full, _NoR(full), ref=ref, n_path=25, methods=("modified",))["path"]["modified"]
    assert without["max_eps_f_percent"] > 10 * with_r["max_eps_f_percent"]
    assert without["min_nco"] < 0.9 < with_r["min_nco"]


def test_reduced_mass_matrix_spd_along_the_path(red, path_q):
    for q in path_q:
        M = red.matrices(q, np.zeros(3))[0]
        np.testing.assert_allclose(M, M.T, rtol=0, atol=1e-14 * np.abs(M).max())
        assert np.linalg.eigvalsh(M).min() > 0


def test_max_frequency_allows_rk4_at_0p1_ms(red, path_q):
    for q in (None, path_q[0], path_q[-1]):
        assert 2 * np.pi * red.max_frequency_hz(q) * 1e-4 < 2.78


# ------------------------------------------------------------------ rigid rotation
def _rotated_mechanism(alpha):
    data = yaml.safe_load(Path(DEFAULT_MECHANISM).read_text())
    d = copy.deepcopy(data)
    c, s = np.cos(alpha), np.sin(alpha)
    for k, (x, y) in data["points"].items():
        d["points"][k] = [c * x - s * y, s * x + c * y]
    d["q_star"] = [v + alpha for v in data["q_star"]]
    return mechanism_from_dict(d, source="rotated")


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("alpha", [0.4, -0.5])
def test_rigid_rotation_of_the_whole_mechanism_leaves_reduced_matrices_unchanged(full, backend, alpha):
    """Psi~ rotates with each link: rotating everything by alpha (q* and q shifted by alpha)
    gives the same M~, K~ once the global master translations are rotated back.

    (|alpha| kept so that no *reference assembly* angle crosses +-pi: the full model's loop
    closure continues from the assembly's wrapped angles, see the report.)"""
    rot = FullModel(_rotated_mechanism(alpha))
    a = ReducedModel(full, n_interior=5, backend=backend)
    b = ReducedModel(rot, n_interior=5, backend=backend)
    np.testing.assert_array_equal(a.selected_modes, b.selected_modes)
    G = np.eye(a.r)            # p (rotated mechanism) = G p (original)
    c, s = np.cos(alpha), np.sin(alpha)
    for i in range(a.n_q, a.m - 1):
        if a.p_names[i].startswith("x_") and a.p_names[i + 1].startswith("y_"):
            G[i:i + 2, i:i + 2] = [[c, -s], [s, c]]
    for dq in (np.zeros(3), np.array([-0.3, 0.25, 0.1])):
        q = full.mech.q_star + dq
        Ma, _, Ka, Fa = a.matrices(q, np.zeros(3))
        Mb, _, Kb, Fb = b.matrices(q + alpha, np.zeros(3))
        np.testing.assert_allclose(G.T @ Mb @ G, Ma, atol=1e-11 * np.abs(Ma).max())
        np.testing.assert_allclose(G.T @ Kb @ G, Ka, atol=1e-11 * np.abs(Ka).max())
        np.testing.assert_allclose(G.T @ Fb, Fa, atol=1e-11 * np.abs(Fa).max())
        np.testing.assert_allclose(b.frequencies(q + alpha), a.frequencies(q), rtol=1e-10)


# ------------------------------------------------------------------ inputs
def test_bad_reduction_inputs_are_rejected(full):
    with pytest.raises(PartitionError, match="both"):
        make_partition(full.mech, [{"link": "link5", "point": "E", "dofs": ["x"]}])
    with pytest.raises(PartitionError, match="fixed"):
        make_partition(full.mech, [{"link": "link1", "point": "O1", "dofs": ["x", "y"]}])
    with pytest.raises(PartitionError, match="twice"):
        make_partition(full.mech, [{"link": "link4", "point": "C", "dofs": ["x", "y"]},
                                   {"link": "link3", "point": "C", "dofs": ["x", "y"]}])
    with pytest.raises(ReductionError, match="tip"):
        ReducedModel(full, masters=[{"link": "link4", "point": "C", "dofs": ["x", "y"]}])
    with pytest.raises(ReductionError, match="method"):
        ReducedModel(full, method="exact")
    with pytest.raises(ReductionError, match="n_interior"):
        ReducedModel(full, n_interior=99)


# ------------------------------------------------------------------ time response
def _time_response(full, ref, t_end, png=None):
    from flexobs_core.simulation.simulate import simulate_open_loop
    run = simulate_open_loop(full, ref, t_end=t_end)
    red = ReducedModel(full)
    assert 2 * np.pi * red.max_frequency_hz() * 1e-4 < 2.78      # RK4 at 0.1 ms is stable
    t, P, _ = integrate_reduced(red, ref.torque, t_end, ref.q(0.0), h=1e-4, sample_dt=2e-3)
    np.testing.assert_allclose(t, run.t, atol=1e-9)
    el_r, el_f = P[:, red.tip_p], run.tip_elastic
    err = np.sqrt(np.mean((el_r - el_f) ** 2, axis=0)) / np.sqrt(np.mean(el_f**2, axis=0))
    if png is not None:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
        for i, lab in enumerate("xy"):
            ax[i].plot(run.t, 1e6 * el_f[:, i], "k-", lw=1.2, label="full model (Newmark)")
            ax[i].plot(t, 1e6 * el_r[:, i], "C1--", lw=1.0, label=f"reduced r={red.r} (RK4)")
            ax[i].plot(t, 1e6 * (el_r[:, i] - el_f[:, i]), "C3-", lw=0.7, label="difference")
            ax[i].set_ylabel(f"tip elastic {lab} [um]")
            ax[i].grid(alpha=0.3)
        ax[0].legend(fontsize=8)
        ax[1].set_xlabel("t [s]")
        ax[0].set_title(f"computed-torque semicircle: error RMS / signal RMS = {err[0]:.2e} (x), "
                        f"{err[1]:.2e} (y)", fontsize=9)
        fig.tight_layout()
        Path(png).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(png, dpi=110)
        plt.close(fig)
    return err, el_f


def test_time_response_tip_elastic_matches_full_model_short(full, ref):
    err, el = _time_response(full, ref, 0.6)
    assert np.sqrt(np.mean(el**2)) > 1e-7            # a real signal, not zeros
    assert np.all(err <= 0.10), err


def test_vibration_after_a_band_limited_torque_pulse(full, ref):
    """A 20 ms raised-cosine torque pulse on top of the motion excites the modes of the band:
    the interior modes are needed (Guyan alone is clearly worse)."""
    from flexobs_core.simulation.simulate import simulate_open_loop

    def torque(t):
        tau = ref.torque(t)
        if 0.05 <= t < 0.07:
            tau = tau + np.array([2.0, -2.0, 0.5]) * np.sin(np.pi * (t - 0.05) / 0.02) ** 2
        return tau

    run = simulate_open_loop(full, ref, t_end=0.3, torque=torque, sample_dt=5e-4)
    errs = {}
    for meth in ("modified", "guyan"):
        rm = ReducedModel(full, method=meth)
        _, P, _ = integrate_reduced(rm, torque, 0.3, ref.q(0.0), sample_dt=5e-4)
        e = P[:, rm.tip_p] - run.tip_elastic
        errs[meth] = np.sqrt(np.mean(e**2, 0)) / np.sqrt(np.mean(run.tip_elastic**2, 0))
    assert np.all(errs["modified"] <= 0.05), errs
    assert np.all(errs["guyan"] > 1.5 * errs["modified"]), errs


@pytest.mark.slow
def test_time_response_tip_elastic_matches_full_model_whole_semicircle(full, ref):
    err, _ = _time_response(full, ref, 3.0, png=OUT / "time_response.png")
    assert np.all(err <= 0.10), err


# ------------------------------------------------------------------ CLI
def test_cli_reduce_json(capsys, tmp_path):
    from flexobs_core.studies.cli import main
    rc = main(["reduce", "--json", "--path-points", "20", "--out", str(tmp_path)])
    assert rc == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["n_full"] == 30 and rep["n_reduced"] <= 13 and rep["n_masters"] == 8
    assert len(rep["table"]) == 6 and len(rep["path"]) == 3
    assert (tmp_path / "reduction.json").is_file() and (tmp_path / "reduction_path.png").is_file()


def test_cli_reduce_bad_q_star_is_a_one_line_error(capsys):
    from flexobs_core.studies.cli import main
    rc = main(["reduce", "--q-star", "1.0", "2.0"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "error" in err and "q-star" in err and len(err.strip().splitlines()) == 1

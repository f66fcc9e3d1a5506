"""Marker node in-process (own rclpy context and DDS domain, bounded waits): the markers are the
model's nodal positions for a known state, estimate and truth; the covariance ellipse is that of
the drawn tip (finite differences of the drawing); markers off when the parameters say so; bad
parameters named."""
from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from visualization_msgs.msg import MarkerArray

from flexobs_estimator.marker_node import MARKER_TOPIC, PARAMS, MarkerNode
from flexobs_msgs.msg import FlexState
from flexobs_ros.params import ParameterError
from flexobs_ros.testing import overrides, rclpy_context

DOMAIN = 150 + os.getpid() % 50
WAIT_S = 60.0
STAMP = (1000, 2_000_000)
SCALE = 150.0


@pytest.fixture
def ctx():
    with rclpy_context(DOMAIN) as c:
        yield c


def make(ctx, **params):
    return MarkerNode(context=ctx, parameter_overrides=overrides(params))


@pytest.fixture(scope="module")
def shape():
    from flexobs_core.model.shape import load_shape
    return load_shape(None)


def known_states(shape):
    rng = np.random.default_rng(11)
    red, full = shape.reduced, shape.full
    p = np.zeros(red.r)
    p[: red.n_q] = np.array(full.mech.q_star) + np.array([0.03, -0.02, 0.04])
    p[red.n_q:] = rng.normal(0.0, 2e-4, red.r - red.n_q)
    x_true = red.expand(p)
    x_true[full.n_q:] += rng.normal(0.0, 5e-5, full.n_u)    # truth: not in the reduced space
    x_true[: full.n_q] += 0.01
    return p, x_true


def flex(p, names, stamp=STAMP, cov=None):
    m = FlexState()
    m.header.stamp.sec, m.header.stamp.nanosec = stamp
    m.header.frame_id = "world"
    m.p_names = list(names)
    m.p = [float(v) for v in p]
    m.p_dot = [0.0] * len(p)
    if cov is not None:
        m.covariance = [float(v) for v in np.ravel(cov)]
        m.state_dim = len(cov)
    return m


def drawn_tip_cov(shape, p, P, scale, h=1e-7):
    """J P J^T with J by central differences of the drawn tip rigid(q) + scale x tip elastic."""
    full, red = shape.full, shape.reduced

    def tip(pp):
        z = full.kin.state(pp[: full.n_q]).z
        return full.kin.point(z, full.tip_link, full.tip_s) + scale * red.tip_elastic(pp)
    J = np.zeros((2, len(p)))
    for k in range(len(p)):
        dp = np.zeros(len(p))
        dp[k] = h
        J[:, k] = (tip(p + dp) - tip(p - dp)) / (2 * h)
    return J @ P[: len(p), : len(p)] @ J.T


class Rig:
    """The marker node, a publisher of its inputs and a subscriber of its output."""

    def __init__(self, ctx, **params):
        self.node = make(ctx, **params)
        self.io = rclpy.create_node("marker_test_io", context=ctx)
        q = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=50)
        self.pubs = {"state": self.io.create_publisher(FlexState, "/flexobs/state", q),
                     "truth": self.io.create_publisher(FlexState, "/flexobs/truth", q)}
        self.got: list[MarkerArray] = []
        self.io.create_subscription(MarkerArray, MARKER_TOPIC, self.got.append, 10)
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(self.node)
        self.ex.add_node(self.io)

    def run_until(self, msgs: dict, done, wait=WAIT_S):
        end = time.monotonic() + wait
        while time.monotonic() < end:
            for k, m in msgs.items():
                self.pubs[k].publish(m)
            self.ex.spin_once(timeout_sec=0.01)
            if done():
                return True
        return False

    def close(self):
        self.ex.shutdown()
        self.node.destroy_node()
        self.io.destroy_node()


def by_ns(arr: MarkerArray) -> dict:
    out: dict = {}
    for m in arr.markers:
        out.setdefault(m.ns, {})[m.id] = m
    return out


def xy(marker) -> np.ndarray:
    return np.array([[p.x, p.y] for p in marker.points])


def test_markers_are_the_models_nodal_positions(ctx, shape):
    p, x_true = known_states(shape)
    red, full = shape.reduced, shape.full
    A = np.random.default_rng(2).normal(0.0, 1e-3, (2 * red.r, 2 * red.r))
    P = A @ A.T + 1e-8 * np.eye(2 * red.r)          # covariance of [p; p_dot]
    rig = Rig(ctx, deformation_scale=SCALE, marker_rate=50.0)
    try:
        msgs = {"state": flex(p, red.p_names, cov=P), "truth": flex(x_true, ["x"] * full.n)}

        def complete():
            return any({"estimate/links", "truth/links", "estimate/tip_covariance"} <= set(by_ns(a))
                       for a in rig.got)
        assert rig.run_until(msgs, complete), f"no complete marker array in {WAIT_S} s"
    finally:
        rig.close()
    arr = next(a for a in rig.got if {"estimate/links", "truth/links", "estimate/tip_covariance"}
               <= set(by_ns(a)))
    ns = by_ns(arr)
    for m in arr.markers:
        assert m.header.frame_id == "world"
        assert (m.header.stamp.sec, m.header.stamp.nanosec) == STAMP
    # the full model's own nodal positions b = r(q) + scale P u, u = (H(q, q*) p)_u for the estimate
    for prefix, x in (("estimate", red.expand(p)), ("truth", x_true)):
        st = full.kin.state(x[: full.n_q])
        b = (full.kin.nodal_positions(st.z) + SCALE * (full.P @ x[full.n_q:])).reshape(-1, 3)
        links = ns[f"{prefix}/links"]
        assert sorted(links) == list(range(len(full.mech.links)))
        for li, lk in enumerate(full.mech.links):
            pts = xy(links[li])
            step = (len(pts) - 1) // (len(lk.nodes) - 1)
            assert step == 8                               # samples_per_element default
            # float64 end to end (geometry_msgs/Point): only round-off between the two paths
            assert np.allclose(pts[::step], b[lk.nodes, :2], rtol=0, atol=1e-12), (prefix, lk.name)
        tip = ns[f"{prefix}/tip"][0].pose.position
        want = full.kin.point(st.z, full.tip_link, full.tip_s) + SCALE * full.tip_elastic(x)
        assert np.allclose([tip.x, tip.y], want, rtol=0, atol=1e-12)
        assert len(ns[f"{prefix}/joints"][0].points) == len(full.mech.joints)
    # 2-sigma ellipse of the drawn tip's covariance, around it: J by central differences
    # (h 1e-7: truncation ~h^2, round-off ~1e-16/h relative; ~1e-8 here, 1e-5 allowed)
    tip = ns["estimate/tip"][0].pose.position
    d = xy(ns["estimate/tip_covariance"][0]) - [tip.x, tip.y]
    cov = drawn_tip_cov(shape, p, P, SCALE)
    m2 = np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d)
    assert np.allclose(m2, 4.0, rtol=1e-5)
    # the rigid ERLS: straight, between the undeformed end nodes
    st = full.kin.state(p[: full.n_q])
    b0 = full.kin.nodal_positions(st.z).reshape(-1, 3)
    for li, lk in enumerate(full.mech.links):
        assert np.allclose(xy(ns["estimate/erls"][li]), b0[[lk.nodes[0], lk.nodes[-1]], :2], atol=1e-12)


def test_truth_and_covariance_off(ctx, shape):
    p, x_true = known_states(shape)
    rig = Rig(ctx, show_truth=False, show_covariance=False, show_erls=False, marker_rate=50.0)
    try:
        topics = {s.topic_name for s in rig.node.subscriptions}
        assert topics == {"/flexobs/state"}
        msgs = {"state": flex(p, shape.reduced.p_names, cov=np.eye(2 * shape.reduced.r) * 1e-8),
                "truth": flex(x_true, ["x"] * shape.full.n)}
        assert rig.run_until(msgs, lambda: len(rig.got) >= 3)
    finally:
        rig.close()
    for a in rig.got:
        assert set(by_ns(a)) == {"estimate/links", "estimate/joints", "estimate/tip", "label"}


def test_marker_rate_zero_is_off(ctx, shape):
    node = make(ctx, marker_rate=0.0)
    probe = rclpy.create_node("marker_off_probe", context=ctx)
    try:
        assert node.pub is None and not list(node.subscriptions)
        time.sleep(0.5)
        assert probe.count_publishers(MARKER_TOPIC) == 0
        assert probe.count_subscribers("/flexobs/state") == 0
    finally:
        node.destroy_node()
        probe.destroy_node()


def test_a_state_of_another_mechanism_is_logged_and_skipped(ctx, shape):
    rig = Rig(ctx, marker_rate=50.0)
    try:
        bad = flex(np.zeros(7), [f"c{i}" for i in range(7)])
        good_truth = flex(known_states(shape)[1], ["x"] * shape.full.n)
        assert rig.run_until({"state": bad, "truth": good_truth},
                             lambda: len(rig.got) >= 2 and rig.node._errors)
    finally:
        rig.close()
    assert any("/flexobs/state: p has 7 coordinates" in e for e in rig.node._errors)
    for a in rig.got:   # the truth is still drawn, the estimate is not
        assert not any(k.startswith("estimate/") for k in by_ns(a))


@pytest.mark.parametrize("name, value", [
    ("deformation_scale", math.inf), ("marker_rate", -1.0), ("samples_per_element", 0),
    ("mechanism", "/nonexistent/six_bar.yaml"), ("covariance_sigma", 0.0), ("line_width", "thick"),
])
def test_bad_parameter_rejected_naming_it(ctx, name, value):
    with pytest.raises(ParameterError) as e:
        make(ctx, **{name: value})
    assert f"'{name}'" in str(e.value) and e.value.name == name


def test_shipped_yaml_documents_every_parameter():
    import yaml
    f = Path(__file__).resolve().parents[1] / "config" / "markers.yaml"
    shipped = yaml.safe_load(f.read_text())["/**"]["ros__parameters"]
    assert set(shipped) == {s.name for s in PARAMS}
    for s in PARAMS:
        assert shipped[s.name] == s.default, s.name


@pytest.mark.parametrize("name", ["four_bar", "two_link_arm", "single_link"])
def test_any_packaged_mechanism(ctx, name):
    """The node draws whatever mechanism its `mechanism` parameter names (as the estimator)."""
    from flexobs_core.model.mechanism import DATA_DIR
    from flexobs_core.model.shape import load_shape
    f = str(DATA_DIR / f"{name}.yaml")
    shape = load_shape(f)
    red, full = shape.reduced, shape.full
    p = np.r_[full.mech.q_star, np.random.default_rng(1).normal(0.0, 1e-4, red.r - red.n_q)]
    rig = Rig(ctx, mechanism=f, deformation_scale=SCALE, marker_rate=50.0)
    try:
        assert rig.run_until({"state": flex(p, red.p_names)},
                             lambda: any("estimate/links" in by_ns(a) for a in rig.got))
    finally:
        rig.close()
    ns = by_ns(next(a for a in rig.got if "estimate/links" in by_ns(a)))
    x = red.expand(p)
    b = (full.kin.nodal_positions(full.kin.state(x[: full.n_q]).z)
         + SCALE * (full.P @ x[full.n_q:])).reshape(-1, 3)
    assert sorted(ns["estimate/links"]) == list(range(len(full.mech.links)))
    for li, lk in enumerate(full.mech.links):
        pts = xy(ns["estimate/links"][li])
        assert np.allclose(pts[::8], b[lk.nodes, :2], rtol=0, atol=1e-12), (name, lk.name)
    assert len(ns["estimate/joints"][0].points) == len(full.mech.joints)

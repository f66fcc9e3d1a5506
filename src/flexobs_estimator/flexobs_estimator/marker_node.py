"""Marker node: the deformed mechanism, live, for RViz and Foxglove (/flexobs/markers).

Publishes ``visualization_msgs/MarkerArray`` on /flexobs/markers (frame ``frame_id``, world)
at most ``marker_rate`` times a second, each marker stamped with its state's measurement stamp:

  ns estimate/links      LINE_STRIP per link (id = link index): the estimated deformed centre
                         line, flexobs_core.model.shape (reduced p -> H(q, q*) -> nodal displacements,
                         beam shape functions between the nodes), elastic part x deformation_scale
  ns estimate/erls       LINE_STRIP per link: the estimate's rigid ERLS (show_erls)
  ns estimate/joints     SPHERE_LIST: the joints;  ns estimate/tip  SPHERE: the tip
  ns estimate/tip_covariance  LINE_STRIP: covariance_sigma-sigma ellipse of the drawn tip, from
                         /flexobs/state's covariance (MechanismShape.tip_covariance: J P J^T,
                         /flexobs/tip_pose's covariance at deformation_scale 1; at scale S the
                         rigid part true size, the elastic part x S, as drawn) (show_covariance)
  ns truth/links, truth/joints, truth/tip   the same from /flexobs/truth (the plant's truth, p =
                         full coordinates) in another colour, when it is published (show_truth)
  ns label               TEXT_VIEW_FACING: mechanism, scale

Inputs (best effort, keep last 1): /flexobs/state (FlexState), /flexobs/truth (FlexState). They are never handled per message:
their subscriptions sit in a callback group no executor runs (pump.SubscriptionPump's) and a
timer at ``marker_rate`` takes the newest message of each, so the 500 Hz streams cost this
node's Python nothing and the estimator one more best-effort reader. ``marker_rate: 0`` turns
the node off (no subscription, no publisher). Markers carry a ``lifetime``: when the
estimator or the truth stops, theirs disappear. Parameters: ``config/markers.yaml``.
"""
from __future__ import annotations

import sys

import numpy as np
import rclpy
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Point
from rclpy.node import Node
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from flexobs_msgs.msg import FlexState
from flexobs_ros import interface as ifc
from flexobs_ros.lifecycle import destroy_on_failure
from flexobs_ros.node_main import run_node
from flexobs_ros.params import ParameterError, Spec, declare_all

from .pump import SubscriptionPump

MARKER_TOPIC = ifc.MARKERS
#: default magnification of the elastic displacements (animate's --scale default too)
DEFAULT_SCALE = 200.0

PARAMS = (
    Spec("mechanism", "", "mechanism YAML of the estimate (the estimator's `mechanism`); empty = "
         "packaged six-bar"),
    Spec("deformation_scale", DEFAULT_SCALE, "magnification of the elastic displacements in the "
         "drawing (they are micrometres to millimetres); 1 = true size", -1e6, 1e6),
    Spec("marker_rate", 30.0, "marker arrays per second at most [Hz]; 0 = off (nothing subscribed "
         "or published)", 0.0, 500.0),
    Spec("samples_per_element", 8, "centre-line points per finite element", 1, 64),
    Spec("show_truth", True, "also draw /flexobs/truth (ns truth/*) when it is published"),
    Spec("show_erls", True, "also draw the estimate's rigid ERLS (ns estimate/erls)"),
    Spec("show_covariance", True, "draw the tip's covariance ellipse (ns estimate/tip_covariance)"),
    Spec("covariance_sigma", 2.0, "the ellipse is this many sigma", 0.1, 10.0),
    Spec("line_width", 0.006, "width of the link lines [m]", 1e-5, 1.0),
    Spec("joint_size", 0.016, "diameter of the joint and tip spheres [m]", 1e-5, 1.0),
    Spec("lifetime", 0.5, "seconds a marker stays without a refresh; 0 = forever", 0.0, 3600.0),
    Spec("frame_id", "world", "frame of the markers (the estimator's frame_id)"),
)

COLORS = {"estimate": (0.12, 0.37, 0.75, 1.0), "erls": (0.6, 0.6, 0.6, 0.8),
          "truth": (0.88, 0.48, 0.0, 0.9), "joints": (0.1, 0.1, 0.1, 1.0),
          "covariance": (0.12, 0.37, 0.75, 0.9), "label": (0.2, 0.2, 0.2, 1.0)}


def _color(name: str) -> ColorRGBA:
    r, g, b, a = COLORS[name]
    return ColorRGBA(r=r, g=g, b=b, a=a)


def _set_points(m: Marker, xy: np.ndarray) -> None:
    """m.points = xy (z = 0), updating the Point objects in place when the count is unchanged
    (rclpy messages are slow to construct: ~3 us a Point, ~80 us a Marker)."""
    rows = xy.tolist()
    pts = m.points
    if len(pts) == len(rows):
        for pt, (x, y) in zip(pts, rows, strict=True):
            pt.x = x
            pt.y = y
    else:
        m.points = [Point(x=x, y=y, z=0.0) for x, y in rows]


class MarkerBuilder:
    """MarkerArray content from a MechanismShape. The Marker objects are made once per (ns, id)
    and refreshed in place (header, points, pose): a list returned is valid until the next call
    (publish it first: rclpy serialises on publish)."""

    def __init__(self, shape, p: dict):
        self.shape, self.p = shape, p
        self.scale = float(p["deformation_scale"])
        life = float(p["lifetime"])
        self.lifetime = Duration(sec=int(life), nanosec=int(round((life % 1.0) * 1e9)))
        self._made: dict = {}
        self.state_topic = ifc.DEFAULT[ifc.STATE]   # named in errors (the node sets its own)

    def _marker(self, ns: str, mid: int, kind: int, header, color: str, width: float) -> Marker:
        m = self._made.get((ns, mid))
        if m is None:
            m = self._made[(ns, mid)] = Marker()
            m.ns, m.id, m.type, m.action = ns, mid, kind, Marker.ADD
            m.pose.orientation.w = 1.0
            m.scale.x = m.scale.y = m.scale.z = float(width)
            m.color = _color(color)
            m.lifetime = self.lifetime
            m.frame_locked = False
        m.header = header
        return m

    def mechanism(self, prefix: str, x: np.ndarray, header, color: str) -> list[Marker]:
        """Links, joints and tip of full state x (ns prefix/links, prefix/joints, prefix/tip)."""
        sh = self.shape.shape(x, self.scale)
        lw, js = self.p["line_width"], self.p["joint_size"]
        out = []
        for li, pts in enumerate(sh.links):
            m = self._marker(f"{prefix}/links", li, Marker.LINE_STRIP, header, color, lw)
            _set_points(m, pts)
            out.append(m)
        m = self._marker(f"{prefix}/joints", 0, Marker.SPHERE_LIST, header, "joints" if prefix == "estimate"
                         else color, js)
        _set_points(m, sh.joints)
        out.append(m)
        m = self._marker(f"{prefix}/tip", 0, Marker.SPHERE, header, color, 1.5 * js)
        m.pose.position.x, m.pose.position.y = float(sh.tip[0]), float(sh.tip[1])
        out.append(m)
        self.last_tip = sh.tip
        return out

    def erls(self, x: np.ndarray, header) -> list[Marker]:
        sh = self.shape.shape(x, 0.0)
        out = []
        for li, pts in enumerate(sh.links):
            m = self._marker("estimate/erls", li, Marker.LINE_STRIP, header, "erls", 0.4 * self.p["line_width"])
            _set_points(m, pts[[0, -1]])
            out.append(m)
        return out

    def covariance(self, tip_xy: np.ndarray, p, cov_flat, header) -> list[Marker]:
        """The ellipse of the drawn tip from the state's covariance (none when it is empty)."""
        from flexobs_core.model.shape import covariance_ellipse
        if not len(cov_flat):
            return []
        cov = self.shape.tip_covariance(p, cov_flat, self.scale, where=self.state_topic)
        e = covariance_ellipse(tip_xy, cov, k=self.p["covariance_sigma"])
        if e is None:
            return []
        m = self._marker("estimate/tip_covariance", 0, Marker.LINE_STRIP, header, "covariance",
                         0.3 * self.p["line_width"])
        _set_points(m, e)
        return [m]

    def label(self, tip_xy: np.ndarray, header) -> list[Marker]:
        m = self._marker("label", 0, Marker.TEXT_VIEW_FACING, header, "label", 0.03)
        m.pose.position.x, m.pose.position.y = float(tip_xy[0]), float(tip_xy[1]) + 0.06
        m.text = f"{self.shape.name}: elastic x{self.scale:g}"
        return [m]


class MarkerNode(Node):
    """See the module docstring."""

    @destroy_on_failure
    def __init__(self, **kwargs):
        super().__init__("flexobs_markers", **kwargs)
        self.p = p = declare_all(self, PARAMS)
        self.rate = p["marker_rate"]
        self.pub = None
        self.subs: dict = {}
        self.published = 0
        self._errors: set[str] = set()
        if self.rate == 0:
            self.get_logger().info("markers off (marker_rate 0): nothing subscribed or published")
            return
        from flexobs_core.model.mechanism import MechanismError
        from flexobs_core.model.shape import load_shape
        try:
            self.shape = load_shape(p["mechanism"], reduced=True,
                                    samples_per_element=p["samples_per_element"])
        except (MechanismError, OSError, ValueError) as e:
            raise ParameterError("mechanism", f"{p['mechanism'] or 'six-bar'!r}: {e}") from None
        self.builder = MarkerBuilder(self.shape, p)
        self.builder.state_topic = self.resolve_topic_name(ifc.STATE)
        self.pub = self.create_publisher(MarkerArray, MARKER_TOPIC, ifc.MARKER_OUT_QOS)
        # never executed: taken by the timer, newest only (keep last 1)
        pump = SubscriptionPump(self)
        noop = lambda _m: None  # noqa: E731
        self.subs["state"] = pump.create_subscription(FlexState, ifc.STATE, noop, ifc.MARKER_IN_QOS)
        if p["show_truth"]:
            self.subs["truth"] = pump.create_subscription(FlexState, ifc.TRUTH, noop, ifc.MARKER_IN_QOS)
        self.create_timer(1.0 / self.rate, self.tick)
        self.get_logger().info(
            f"markers ready: {self.pub.topic_name} at <= {self.rate:g} Hz, mechanism {self.shape.name} "
            f"(full {self.shape.n}, reduced {self.shape.reduced.r} coordinates), elastic "
            f"x{p['deformation_scale']:g}, truth {'on' if p['show_truth'] else 'off'}")

    def _take(self, key: str):
        """The newest message of one input since the last tick, or None."""
        sub = self.subs.get(key)
        last = None
        while sub is not None:
            got = sub.handle.take_message(sub.msg_type, sub.raw)
            if got is None:
                break
            last = got[0]
        return last

    def _error_once(self, text: str) -> None:
        if text not in self._errors:
            self._errors.add(text)
            self.get_logger().error(text)

    def tick(self) -> None:
        markers = self.build(self._take("state"), self._take("truth"))
        if markers:
            self.pub.publish(MarkerArray(markers=markers))
            self.published += 1

    def build(self, state, truth) -> list[Marker]:
        from flexobs_core.model.shape import ShapeError
        b, out = self.builder, []
        if state is not None:
            try:
                x = self.shape.full_state(state.p, state.p_names, where=self.resolve_topic_name(ifc.STATE))
                hdr = self._header(state)
                out += b.mechanism("estimate", x, hdr, "estimate")
                if self.p["show_erls"]:
                    out += b.erls(x, hdr)
                if self.p["show_covariance"]:
                    out += b.covariance(b.last_tip, state.p, state.covariance, hdr)
                out += b.label(b.last_tip, hdr)
            except (ShapeError, ValueError, RuntimeError) as e:
                self._error_once(f"cannot draw the estimate: {e}")
        if truth is not None:
            try:
                x = self.shape.full_state(truth.p, truth.p_names, where=self.resolve_topic_name(ifc.TRUTH))
                out += b.mechanism("truth", x, self._header(truth), "truth")
            except (ShapeError, ValueError, RuntimeError) as e:
                self._error_once(f"cannot draw the truth: {e}")
        return out

    def _header(self, msg):
        h = type(msg.header)()
        h.stamp = msg.header.stamp
        h.frame_id = self.p["frame_id"]
        return h


def _serve(node) -> int:
    if node.rate > 0:
        rclpy.spin(node)
    return 0


def main(args=None) -> int:
    return run_node(MarkerNode, "flexobs_markers", args=args, realtime=False, serve=_serve,
                    summary=lambda node: f"published {node.published} marker arrays")


if __name__ == "__main__":
    sys.exit(main())

"""The live estimator node, driven offline: re-estimation runs the node's own code.

:class:`OfflineEstimator` builds the real :class:`~flexobs_estimator.estimator_node.EstimatorNode`
(same parameters, same EstimatorCore, same message -> core and output -> message code) in a
private rclpy context with DDS discovery off, and never spins it. Instead each bag message is
handed to the node's own subscription callback for its topic (what the executor does live),
and the node's publishers are replaced by captures that keep each published message's bytes
(the node publishes its per-sample outputs as canonical CDR bytes, cdr_out.py; a message
object would be serialised canonically, see bag_common). So the offline outputs are, byte
for byte, what the live node publishes for the same samples in the same order; the node's
timers (/diagnostics) never fire offline.

The two wall-clock fields of EstimatorStatus (step_time_ms, latency_ms) are written as 0
offline (the node's encoder with ``wall_clock=False``), so that re-estimation is
deterministic. Input bytes the node's parser cannot read are counted and skipped as live
(``undecodable_parts``); bag_reestimate reports such damage.
"""

from __future__ import annotations

import os

from .bag_common import BagError
from .bag_types import ros_typename, serialize_rclpy_fast

# Publications of the node that are not per-sample estimator outputs.
NOT_OUTPUTS = {"/diagnostics", "/rosout", "/parameter_events"}


class OfflineEstimator:
    def __init__(self, params: dict | None = None):
        import rclpy
        import rclpy.logging
        from rclpy.parameter import Parameter
        from rclpy.signals import SignalHandlerOptions

        from . import estimator_node as en

        params = dict(params or {})
        known = {s.name for s in en.PARAMS}
        unknown = sorted(set(params) - known)
        if unknown:
            raise BagError(f"unknown estimator parameter(s): {', '.join(unknown)} "
                           f"(known: {', '.join(sorted(known))})")
        # every estimate offline: coalescing is for a live node behind its inputs (no pump here)
        params["coalesce_outputs"] = False
        overrides = []
        for name, value in params.items():
            try:
                overrides.append(Parameter(name, value=value))
            except TypeError as exc:
                raise BagError(f"estimator parameter '{name}': {exc}") from None
        self.context = rclpy.Context()
        saved = os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE")
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "OFF"   # this node talks to no one
        try:
            rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        finally:
            if saved is None:
                os.environ.pop("ROS_AUTOMATIC_DISCOVERY_RANGE", None)
            else:
                os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = saved
        # the node's start-up INFO line is noise on the command line
        rclpy.logging.set_logger_level("flexobs_estimator", rclpy.logging.LoggingSeverity.WARN)
        try:
            self.node = en.EstimatorNode(context=self.context, parameter_overrides=overrides,
                                         enable_rosout=False, start_parameter_services=False)
        except en.ParameterError as exc:
            self.close()
            raise BagError(str(exc)) from None
        except BaseException:
            self.close()
            raise
        self.node.encoder.wall_clock = False   # EstimatorStatus step_time_ms, latency_ms = 0
        self.node.open_inputs()      # the subscriptions, never spun: their callbacks are fed
        self.sink: list[tuple[str, bytes]] = []
        self.callbacks = {}         # topic -> (callback, takes raw CDR bytes?)
        self.inputs = {}            # topic -> (ros type, rclpy class)
        for sub in self.node.subscriptions:
            if sub.topic_name in NOT_OUTPUTS:
                continue
            self.callbacks[sub.topic_name] = (sub.callback, bool(getattr(sub, "raw", False)))
            self.inputs[sub.topic_name] = (ros_typename(sub.msg_type()), sub.msg_type)
        self.outputs = {}           # topic -> (ros type, QoSProfile)
        for pub in self.node.publishers:
            topic = pub.topic_name
            if topic in NOT_OUTPUTS:
                continue
            typename = ros_typename(pub.msg_type())
            self.outputs[topic] = (typename, pub.qos_profile)
            pub.publish = self._capture(topic, typename)

    def _capture(self, topic: str, typename: str):
        sink = self.sink

        def publish(msg):
            sink.append((topic, msg if isinstance(msg, bytes) else
                         serialize_rclpy_fast(msg, typename)))

        return publish

    def wants_raw(self, topic: str) -> bool:
        return self.callbacks[topic][1]

    def flush(self) -> list[tuple[str, bytes]]:
        """Fuse what still waits in the core (the end of a bag: parts whose group can never
        complete) and return what the node published for it."""
        node = self.node
        with node.lock:
            for out in node.core.flush():
                node._publish(out)
        out = list(self.sink)
        self.sink.clear()
        return out

    def feed(self, topic: str, msg) -> list[tuple[str, bytes]]:
        """Hand one input message (rclpy message, or CDR bytes for a raw subscription) to the
        node's callback for ``topic``; return what the node published (topic, CDR).
        Bytes the node's parser cannot read are counted (``undecodable_parts``), as live."""
        self.callbacks[topic][0](msg)
        out = list(self.sink)
        self.sink.clear()
        return out

    def status(self) -> dict:
        return self.node.core.status()

    def close(self) -> None:
        import rclpy

        node = getattr(self, "node", None)
        if node is not None:
            try:
                node.destroy_node()
            except Exception:  # noqa: BLE001
                pass
            self.node = None
        rclpy.try_shutdown(context=self.context)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

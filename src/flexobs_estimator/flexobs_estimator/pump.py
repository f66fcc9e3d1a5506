"""A low-overhead take loop for a node's high-rate subscriptions.

The rclpy executor rebuilds its wait set in Python and takes one message per wakeup; at
3 x 500 messages/s that alone costs a large part of a core here (~0.2 ms per message).
:class:`SubscriptionPump` serves only the subscriptions created through it: they are
ordinary rclpy subscriptions (in the graph, remappable, with their QoS) in a callback group
the executor never runs, and the pump waits on them with one reused rcl wait set and drains
the ready ones, one message of each in turn, before waiting again (then ``after_drain``, if
given: the node's coalesced outputs).  Everything else of the node (services, timers,
parameters) stays with the executor, in another thread: callbacks of both must share state
under a lock.

This uses ``rclpy.impl.implementation_singleton`` (rclpy's own binding), as the executor does.
"""
from __future__ import annotations

import threading

from rclpy.callback_groups import CallbackGroup
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy


class _PumpGroup(CallbackGroup):
    """A callback group the executor never executes (the pump takes its messages)."""

    def can_execute(self, entity) -> bool:
        return False

    def beginning_execution(self, entity) -> bool:
        return False

    def ending_execution(self, entity) -> None:
        pass


class SubscriptionPump:
    def __init__(self, node, after_drain=None):
        self.node = node
        self.after_drain = after_drain   # called once every ready queue is empty again
        self.group = _PumpGroup()
        self._subs: list = []
        self._stop = threading.Event()
        self._gc = node.create_guard_condition(lambda: None, callback_group=self.group)
        self.thread: threading.Thread | None = None

    def create_subscription(self, msg_type, topic, callback, qos, raw: bool = False):
        sub = self.node.create_subscription(msg_type, topic, callback, qos, raw=raw,
                                            callback_group=self.group)
        self._subs.append(sub)
        return sub

    def spin(self, timeout_sec: float = 0.1) -> None:
        """Take and dispatch messages until :meth:`stop` or the context shuts down."""
        ctx = self.node.context
        subs = list(self._subs)
        ws = _rclpy.WaitSet(len(subs), 1, 0, 0, 0, 0, ctx.handle)
        timeout_ns = int(timeout_sec * 1e9)
        handles = [(s.handle, s.msg_type, s.raw, s.callback) for s in subs]
        while not self._stop.is_set() and ctx.ok():
            ws.clear_entities()
            for h, *_ in handles:
                ws.add_subscription(h)
            ws.add_guard_condition(self._gc.handle)
            ws.wait(timeout_ns)
            ready = ws.get_ready_entities("subscription")
            if not ready:
                continue
            # round robin, one message per subscription per turn: streams that belong together
            # (one sample on three topics) stay in step even when a backlog has built up
            turn = [x for x in handles if x[0].pointer in ready]
            while turn:
                nxt = []
                for x in turn:
                    got = x[0].take_message(x[1], x[2])
                    if got is not None:
                        x[3](got[0])
                        nxt.append(x)
                turn = nxt
            if self.after_drain is not None:
                self.after_drain()

    def start(self) -> threading.Thread:
        self.thread = threading.Thread(target=self._run, name="subscription_pump", daemon=True)
        self.thread.start()
        return self.thread

    def _run(self):
        try:
            self.spin()
        except Exception as e:  # noqa: BLE001
            if self.node.context.ok() and not self._stop.is_set():
                self.node.get_logger().fatal(f"subscription pump failed: {type(e).__name__}: {e}")
                raise

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        try:
            self._gc.trigger()
        except Exception:  # noqa: BLE001 - context may already be shut down
            pass
        if self.thread is not None and self.thread is not threading.current_thread():
            self.thread.join(timeout)

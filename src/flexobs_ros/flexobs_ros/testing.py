"""Helpers for the node packages' tests: an rclpy context of its own on a given DOMAIN, and
parameter overrides from keywords (one copy instead of one per test module)."""
from __future__ import annotations

import contextlib
import gc

import rclpy
from rclpy.parameter import Parameter


@contextlib.contextmanager
def rclpy_context(domain_id: int):
    """An initialised rclpy.Context on ``domain_id``, shut down on exit.  Before the shutdown,
    a garbage collection: a node a test left unreferenced (not destroyed) is finalised here,
    while its context is alive, not inside some later test (see flexobs_ros.lifecycle: such a
    late finalisation once hung the suite in Fast DDS's teardown)."""
    c = rclpy.Context()
    rclpy.init(context=c, domain_id=domain_id)
    try:
        yield c
    finally:
        gc.collect()
        rclpy.try_shutdown(context=c)


def overrides(params: dict) -> list[Parameter]:
    """``parameter_overrides`` of a node from ``name=value`` keywords."""
    return [Parameter(k, value=v) for k, v in params.items()]

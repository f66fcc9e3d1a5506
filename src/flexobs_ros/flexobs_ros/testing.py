"""Helpers for the node packages' tests: an rclpy context of its own on a given DOMAIN, and
parameter overrides from keywords (one copy instead of one per test module)."""
from __future__ import annotations

import contextlib

import rclpy
from rclpy.parameter import Parameter


@contextlib.contextmanager
def rclpy_context(domain_id: int):
    """An initialised rclpy.Context on ``domain_id``, shut down on exit."""
    c = rclpy.Context()
    rclpy.init(context=c, domain_id=domain_id)
    try:
        yield c
    finally:
        rclpy.try_shutdown(context=c)


def overrides(params: dict) -> list[Parameter]:
    """``parameter_overrides`` of a node from ``name=value`` keywords."""
    return [Parameter(k, value=v) for k, v in params.items()]

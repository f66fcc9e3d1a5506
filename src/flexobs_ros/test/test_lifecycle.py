"""flexobs_ros.lifecycle: a node whose constructor fails leaves nothing in the ROS graph."""
from __future__ import annotations

import os
import time

import pytest
import rclpy
from rclpy.node import Node
from std_msgs.msg import String

from flexobs_ros.lifecycle import destroy_on_failure
from flexobs_ros.testing import rclpy_context

DOMAIN = 150 + os.getpid() % 40
TOPIC = "/flexobs_lifecycle_probe"


class Failing(Node):
    made: list = []

    @destroy_on_failure
    def __init__(self, fail: bool, **kwargs):
        super().__init__("flexobs_lifecycle_failing", **kwargs)
        Failing.made.append(self)
        self.pub = self.create_publisher(String, TOPIC, 10)
        if fail:
            raise ValueError("bad parameter 'x'")


def _publishers(probe, n_expected, timeout=10.0):
    end = time.monotonic() + timeout
    while probe.count_publishers(TOPIC) != n_expected and time.monotonic() < end:
        time.sleep(0.02)
    return probe.count_publishers(TOPIC)


def test_a_failed_constructor_destroys_its_node_and_reraises():
    with rclpy_context(DOMAIN) as ctx:
        probe = rclpy.create_node("flexobs_lifecycle_probe_node", context=ctx)
        try:
            ok = Failing(False, context=ctx)           # the control: its publisher is seen
            assert _publishers(probe, 1) == 1
            with pytest.raises(ValueError, match="bad parameter 'x'"):
                Failing(True, context=ctx)
            failed = Failing.made[-1]
            assert failed is not ok
            # destroyed: its publisher is gone from the graph, only the control's is left
            assert _publishers(probe, 1) == 1
            assert not list(failed.publishers)
            ok.destroy_node()
            assert _publishers(probe, 0) == 0
        finally:
            probe.destroy_node()
            Failing.made.clear()

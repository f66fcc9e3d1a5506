"""Helper process for test_dds_pubsub.py: publishes one FlexState repeatedly.

usage: python flexstate_publisher.py TOPIC JSON_FIELDS [SECONDS]
Publishes at 20 Hz until killed or SECONDS (default 30) have passed; header.stamp carries
the wall time of each send.
"""

import json
import sys
import time

import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy

from flexobs_msgs.msg import FlexState


def main() -> int:
    topic, fields = sys.argv[1], json.loads(sys.argv[2])
    duration = float(sys.argv[3]) if len(sys.argv) > 3 else 30.0
    rclpy.init()
    node = rclpy.create_node("flexstate_test_publisher")
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(FlexState, topic, qos)
    msg = FlexState(**fields)
    print("publisher ready", flush=True)
    t_end = time.monotonic() + duration
    try:
        while time.monotonic() < t_end:
            msg.header.stamp = node.get_clock().now().to_msg()
            pub.publish(msg)
            time.sleep(0.05)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())

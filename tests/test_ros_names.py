"""Topic names of the four nodes (flexobs_ros.interface): by default exactly the /flexobs/...
of docs/ros.md; ``-r __ns:=/arm2`` moves every topic of a node under /arm2 (the node's name
and /diagnostics stay); ``-r`` remaps one topic, relative or absolute.  In-process for the
names (own rclpy context and DDS domain), and one plant process under another namespace whose
samples arrive there and only there."""
from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

from flexobs_msgs.msg import CurvatureArray
from flexobs_ros import interface as ifc
from flexobs_ros.testing import overrides, rclpy_context

DOMAIN = 100 + os.getpid() % 50
WAIT_S = 120.0
# the graph's own topics, not the node's interface
INFRA = {"/rosout", "/parameter_events", ifc.DIAGNOSTICS}

D = ifc.DEFAULT
EXPECTED = {   # node -> (published, subscribed), default names (docs/ros.md's table)
    "plant": ({D[ifc.JOINT_ANGLES], D[ifc.CURVATURES], D[ifc.MEASURED_TORQUES], D[ifc.APPLIED_TORQUES],
               D[ifc.TRUTH], D[ifc.TRUTH_TIP_POSE]}, {D[ifc.TORQUE_COMMANDS]}),
    "estimator": ({D[ifc.STATE], D[ifc.JOINT_STATES], D[ifc.TIP_POSE], D[ifc.ESTIMATOR_STATUS]},
                  {D[ifc.JOINT_ANGLES], D[ifc.CURVATURES], D[ifc.MEASURED_TORQUES]}),
    "controller": ({D[ifc.TORQUE_COMMANDS]}, {D[ifc.JOINT_STATES], D[ifc.STATE]}),
    "markers": ({D[ifc.MARKERS]}, {D[ifc.STATE], D[ifc.TRUTH]}),
}


def make(name: str, ctx, *ros_args: str):
    cli = ["--ros-args", *ros_args] if ros_args else None
    if name == "plant":
        from flexobs_plant.plant_node import PlantNode
        return PlantNode(context=ctx, cli_args=cli, parameter_overrides=overrides({}))
    if name == "estimator":
        from flexobs_estimator.estimator_node import EstimatorNode
        node = EstimatorNode(context=ctx, cli_args=cli, parameter_overrides=overrides({}))
        node.open_inputs()    # what start() subscribes (without the pump thread)
        return node
    if name == "controller":
        from flexobs_controller.controller_node import ControllerNode
        node = ControllerNode(context=ctx, cli_args=cli, parameter_overrides=overrides({}))
        node.start()          # the command publisher (and the pump thread; destroy_node stops it)
        return node
    from flexobs_estimator.marker_node import MarkerNode
    return MarkerNode(context=ctx, cli_args=cli, parameter_overrides=overrides({}))


def names(node) -> tuple[set[str], set[str]]:
    pubs = {p.topic_name for p in node.publishers} - INFRA
    subs = {s.topic_name for s in node.subscriptions} - INFRA
    return pubs, subs


def close(node) -> None:
    stop = getattr(node, "stop", None)
    if stop is not None:
        stop()
    node.destroy_node()


@pytest.fixture(scope="module")
def ctx():
    with rclpy_context(DOMAIN) as c:
        yield c


@pytest.mark.parametrize("name", list(EXPECTED))
def test_default_names_are_the_documented_ones(ctx, name):
    node = make(name, ctx)
    try:
        assert names(node) == EXPECTED[name]
        assert node.get_namespace() == "/"
    finally:
        close(node)


@pytest.mark.parametrize("name", list(EXPECTED))
def test_a_namespace_moves_every_topic(ctx, name):
    node = make(name, ctx, "-r", "__ns:=/arm2")
    try:
        pubs, subs = EXPECTED[name]
        assert names(node) == ({"/arm2" + t for t in pubs}, {"/arm2" + t for t in subs})
        assert node.get_fully_qualified_name() == f"/arm2/{node.get_name()}"
        assert ifc.absolute(ifc.STATE, "/arm2") == "/arm2/flexobs/state"
    finally:
        close(node)


def test_remapping_one_topic_relative_or_absolute(ctx):
    node = make("estimator", ctx, "-r", "flexobs/state:=est2/state",
                "-r", "/flexobs/joint_angles:=/robot/angles")
    try:
        pubs, subs = names(node)
        assert pubs == EXPECTED["estimator"][0] - {D[ifc.STATE]} | {"/est2/state"}
        assert subs == EXPECTED["estimator"][1] - {D[ifc.JOINT_ANGLES]} | {"/robot/angles"}
    finally:
        close(node)


def test_plant_process_under_a_namespace_publishes_there_only():
    """`python -m flexobs_plant.plant_node --ros-args -r __ns:=/arm2`: its samples arrive on
    /arm2/flexobs/joint_angles (the plant waits for this subscriber), none on /flexobs/..."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN + 50))
    with rclpy_context(DOMAIN + 50) as c:
        node = rclpy.create_node("names_probe", context=c)
        got = {"ns": [], "root": []}
        be = QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)
        node.create_subscription(JointState, "/arm2/flexobs/joint_angles", got["ns"].append, be)
        node.create_subscription(JointState, "/flexobs/joint_angles", got["root"].append, be)
        # the plant waits for a subscriber on each measurement topic
        node.create_subscription(CurvatureArray, "/arm2/flexobs/curvatures", lambda m: None, be)
        node.create_subscription(JointState, "/arm2/flexobs/measured_torques", lambda m: None, be)
        ex = SingleThreadedExecutor(context=c)
        ex.add_node(node)
        p = subprocess.Popen([sys.executable, "-m", "flexobs_plant.plant_node", "--ros-args",
                              "-r", "__ns:=/arm2", "-p", "duration:=0.3", "-p", "publish_truth:=false",
                              "-p", "wait_for_subscribers:=1", "-p", f"wait_timeout:={WAIT_S}"],
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            t0 = time.monotonic()
            while p.poll() is None and time.monotonic() - t0 < WAIT_S:
                ex.spin_once(timeout_sec=0.05)
            for _ in range(20):
                ex.spin_once(timeout_sec=0.02)
        finally:
            if p.poll() is None:
                p.kill()
            out = p.communicate(timeout=30)[0]
            node.destroy_node()
    assert p.returncode == 0, out
    assert len(got["ns"]) >= 100, out     # 151 samples of 0.3 s at 500 Hz (best effort)
    assert got["root"] == []

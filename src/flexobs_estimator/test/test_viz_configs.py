"""The shipped Foxglove layout and RViz config name what the nodes publish (issue 18): the 3D
panel / MarkerArray display on /flexobs/markers in frame world, every marker namespace the
marker node draws, every plotted field a field of its topic's message."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from builtin_interfaces.msg import Time
from std_msgs.msg import Header

from flexobs_estimator.bag_types import typestore
from flexobs_estimator.marker_node import PARAMS, MarkerBuilder

CONFIG = Path(__file__).resolve().parents[1] / "config"
TOPIC_TYPES = {"/flexobs/state": "flexobs_msgs/msg/FlexState", "/flexobs/truth": "flexobs_msgs/msg/FlexState",
               "/flexobs/estimator_status": "flexobs_msgs/msg/EstimatorStatus"}


@pytest.fixture(scope="module")
def namespaces():
    """Every namespace the marker node publishes for a state with covariance and a truth."""
    from flexobs_core.model.shape import load_shape
    shape = load_shape(None)
    p = {s.name: s.default for s in PARAMS}
    b = MarkerBuilder(shape, p)
    hdr = Header(stamp=Time(sec=1), frame_id="world")
    red = shape.reduced
    x = red.expand(np.r_[shape.mech.q_star, np.zeros(red.r - red.n_q)])
    pr = np.r_[shape.mech.q_star, np.zeros(red.r - red.n_q)]
    ms = (b.mechanism("estimate", x, hdr, "estimate") + b.erls(x, hdr)
          + b.covariance(b.last_tip, pr, np.eye(2 * red.r).ravel() * 1e-8, hdr) + b.label(b.last_tip, hdr)
          + b.mechanism("truth", x, hdr, "truth"))
    return {m.ns for m in ms}


def _leaves(node) -> set[str]:
    if isinstance(node, str):
        return {node}
    return _leaves(node["first"]) | _leaves(node["second"])


def test_foxglove_layout(namespaces):
    lay = json.loads((CONFIG / "flexobs_foxglove.json").read_text())
    panels = lay["configById"]
    assert _leaves(lay["layout"]) == set(panels)
    three_d = [v for k, v in panels.items() if k.startswith("3D!")]
    assert len(three_d) == 1
    assert three_d[0]["topics"]["/flexobs/markers"]["visible"] is True
    assert three_d[0]["followTf"] == "world"
    fields = typestore().fielddefs
    plotted = set()
    for k, v in panels.items():
        if not k.startswith("Plot!"):
            continue
        for path in v["paths"]:
            m = re.fullmatch(r"(/[\w/]+)\.(\w+)(\[\d+\])?", path["value"])
            assert m, path["value"]
            topic, field = m.group(1), m.group(2)
            names = [f[0] for f in fields[TOPIC_TYPES[topic]][1]]
            assert field in names, f"{path['value']}: no field {field} in {TOPIC_TYPES[topic]}"
            plotted.add(f"{topic}.{field}")
    # what the issue asks to see: tip elastic estimate vs truth, NIS, latency
    assert {"/flexobs/state.tip_elastic", "/flexobs/truth.tip_elastic", "/flexobs/estimator_status.nis",
            "/flexobs/estimator_status.latency_ms"} <= plotted


def test_rviz_config(namespaces):
    cfg = yaml.safe_load((CONFIG / "flexobs.rviz").read_text())
    vm = cfg["Visualization Manager"]
    assert vm["Global Options"]["Fixed Frame"] == "world"
    arrays = [d for d in vm["Displays"] if d["Class"] == "rviz_default_plugins/MarkerArray"]
    assert len(arrays) == 1 and arrays[0]["Topic"]["Value"] == "/flexobs/markers"
    assert set(arrays[0]["Namespaces"]) == namespaces
    assert all(arrays[0]["Namespaces"].values())

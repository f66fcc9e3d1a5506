"""`./flexobs demo --markers` (issue 18): the marker node runs as one more child of the demo, on
the demo's mechanism (here the four-bar, given by --mechanism), publishes at its marker_rate and
stops cleanly with the others; the estimator keeps estimating every sample."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

DATA = Path(__file__).resolve().parents[1] / "src" / "flexobs_core" / "flexobs_core" / "data"
STARTUP_S = 240.0   # model construction (numba caches cold on a fresh clone) on a loaded machine


def test_demo_with_markers_on_another_mechanism(tmp_path):
    logs = tmp_path / "logs"
    cmd = [sys.executable, "-m", "flexobs_bringup.demo", "--duration", "3", "--json", "--markers",
           "--mechanism", str(DATA / "four_bar.yaml"), "--log-dir", str(logs),
           "--domain-id", str(170 + os.getpid() % 30)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=STARTUP_S + 120)
    res = json.loads(r.stdout)
    assert r.returncode == 0, f"{res['errors']}\n{r.stderr[-2000:]}"
    node = res["nodes"]["markers"]
    assert node["exit_code"] == 0 and not node["died_early"] and not node["tracebacks"]
    from flexobs_core.model.mechanism import load_mechanism
    text = (logs / "markers.log").read_text()
    name = load_mechanism(DATA / "four_bar.yaml").name
    assert f"mechanism {name} " in text, text          # the demo's mechanism, not the default
    n = int(re.search(r"published (\d+) marker arrays", text).group(1))
    # 30 Hz while estimates come (the 3 s run; 76 arrays seen); a loaded machine skips ticks:
    # 30 (1 s worth) leaves room for that
    assert n >= 30, text
    # every sample from the first estimate on (start-up is counted apart: the CI machine once
    # took 0.8 s to match the estimator's readers); <= 1: the plant stopped by SIGINT between
    # a sample's truth and its measurements (seen once in 1519 locally)
    diag = res["estimator_diagnostics"]
    assert res["dropped"] <= 1, (res["dropped"], res["samples_before_first_estimate"], diag)
    assert diag.get("incomplete_dropped") == "0", diag
    assert "cannot draw" not in text

"""End to end: plant + estimator as processes over DDS, through the bringup (./flexobs demo).

One run of >= 5 s of plant samples: plant topics at >= 475 Hz, the estimator outputs >= 95 %
of the samples, joint-angle RMS errors against /flexobs/truth below Table 3's sigma (the
study's bound), both nodes exit 0 after SIGINT with no traceback in their logs, no process
left behind.  A second run is interrupted with SIGINT (Ctrl-C) while running: exit 130, no
orphans.  Each run uses its own DDS domain, so concurrent runs on the machine do not mix.
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from flexobs_core.simulation.sensors import TABLE3_SIGMA

PLANT_TOPICS = ("/flexobs/joint_angles", "/flexobs/curvatures", "/flexobs/measured_torques",
                "/flexobs/truth", "/flexobs/truth/tip_pose")
OUT_TOPICS = ("/flexobs/state", "/flexobs/joint_states", "/flexobs/tip_pose",
              "/flexobs/estimator_status")
ROOT_DATA = __import__("pathlib").Path(__file__).resolve().parents[1] / "src" / "flexobs_core" / "flexobs_core" / "data"
STARTUP_S = 240.0   # model construction (numba caches cold on a fresh clone) on a loaded machine


def _domain(k: int) -> int:
    return 200 + (os.getpid() * 3 + k) % 30


def _pgroup_members(pgids: set[int]) -> list[str]:
    left = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[2]) in pgids and fields[0] != "Z":
                left.append(d)
    return left


def _child_pids(stderr: str) -> set[int]:
    return {int(p) for p in re.findall(r"\(pid (\d+)\)", stderr)}


def _run_demo(tmp_path, k: int):
    cmd = [sys.executable, "-m", "flexobs_bringup.demo", "--duration", "6", "--json",
           "--domain-id", str(_domain(k)), "--log-dir", str(tmp_path / f"logs{k}"),
           "--startup-timeout", str(STARTUP_S)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=STARTUP_S + 120)
    assert r.stdout.strip(), f"no JSON (exit {r.returncode}); stderr:\n{r.stderr}"
    res = json.loads(r.stdout)
    summary = r.stderr[-4000:]
    # functional contract: every run
    assert not _pgroup_members(_child_pids(r.stderr)), "processes left behind"
    for n, d in res["nodes"].items():
        assert d["exit_code"] == 0 and not d["died_early"], f"{n}: {d}\n{summary}"
        assert not d["tracebacks"], f"{n}: {d['tracebacks']}"
    assert res["duration_s"] >= 5.0
    assert res["converged"] and not res["diverged"], summary
    for q in ("q1", "q2", "q3"):
        assert res["rms_error"][q] < TABLE3_SIGMA[q], f"{q}: {res['rms_error']}"
    # real-time contract (needs the CPU: the 2 cores are shared with other jobs)
    late = []
    for t in PLANT_TOPICS:
        if not res["rates_hz"][t] >= 475.0:
            late.append(f"{t} at {res['rates_hz'][t]:.1f} Hz")
    if not res["samples_published"] >= 0.95 * 500 * res["duration_s"]:
        late.append(f"published {res['samples_published']} in {res['duration_s']:.1f} s")
    if not res["samples_estimated"] >= 0.95 * res["samples_published"]:
        late.append(f"estimated {res['samples_estimated']} of {res['samples_published']}")
    for t in OUT_TOPICS:
        if not res["rates_hz"][t] >= 0.95 * 475.0:
            late.append(f"{t} at {res['rates_hz'][t]:.1f} Hz")
    if not late:
        assert r.returncode == 0, f"exit {r.returncode}: {res['errors']}\n{summary}"
    return late, summary


def test_demo_end_to_end(tmp_path):
    """Every run must be functionally right; the real-time figures must hold in one of two
    runs (a run can lose the CPU to another engineer's job on this shared machine)."""
    late, summary = _run_demo(tmp_path, 0)
    if late:
        late2, summary2 = _run_demo(tmp_path, 2)
        assert not late2, (f"real-time contract missed twice (load {os.getloadavg()}):\n"
                           f"1st: {late}\n{summary}\n2nd: {late2}\n{summary2}")


def test_demo_ctrl_c_stops_everything(tmp_path):
    cmd = [sys.executable, "-m", "flexobs_bringup.demo", "--duration", "600",
           "--domain-id", str(_domain(1)), "--log-dir", str(tmp_path / "logs"),
           "--startup-timeout", str(STARTUP_S)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err = ""
    try:
        t_end = time.monotonic() + STARTUP_S + 30
        while time.monotonic() < t_end:
            line = p.stderr.readline()
            if not line:
                break
            err += line
            if "running" in line:
                break
        assert "running" in err, f"bringup never ran; exit {p.poll()}\n{err}"
        time.sleep(1.0)
        p.send_signal(signal.SIGINT)
        out, rest = p.communicate(timeout=60)
        err += rest
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130, f"exit {p.returncode}\n{err}"
    assert "interrupted" in out + err
    assert not _pgroup_members(_child_pids(err)), "processes left behind"
    for log in (tmp_path / "logs").glob("*.log"):
        assert "Traceback" not in log.read_text(), log


def test_record_without_bagtools_says_not_available(monkeypatch, capsys):
    import importlib.util

    from flexobs_bringup import demo as bringup
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name.endswith("bagtools") else real(name, *a))
    assert bringup.main(["--record", "/tmp/nowhere", "--duration", "1"]) == 2
    assert "recording not available" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["--duration", "0"], ["--payload-factor", "-1"],
                                  ["--realtime-priority", "99"], ["--extra-subscribers", "-1"]])
def test_bad_arguments(argv, capsys):
    from flexobs_bringup import demo as bringup
    with pytest.raises(SystemExit) as e:
        bringup.main(argv)
    assert e.value.code == 2


def test_demo_on_another_mechanism(tmp_path):
    """`./flexobs demo --mechanism FILE` (issue #16): the live chain on the four-bar example,
    its own motion, sensors and noise from the file; the joint error below its angle sensor's
    sigma (measured 2.0e-4 rad against 1.0e-3: a 5x margin)."""
    from flexobs_core.model.mechanism import load_mechanism
    from flexobs_core.simulation.sensors import noise_sigma
    mech_file = ROOT_DATA / "four_bar.yaml"
    sigma = noise_sigma(load_mechanism(mech_file))
    cmd = [sys.executable, "-m", "flexobs_bringup.demo", "--duration", "3", "--json",
           "--mechanism", str(mech_file), "--log-dir", str(tmp_path / "logs"),
           "--domain-id", str(_domain(7))]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=STARTUP_S + 120)
    res = json.loads(r.stdout)
    assert r.returncode == 0, f"{res['errors']}\n{r.stderr[-2000:]}"
    assert res["converged"] and not res["diverged"] and res["samples_estimated"] > 0
    q_names = [k for k in res["rms_error"] if not k.endswith("_dot") and not k.startswith("tip")]
    assert q_names == list(load_mechanism(mech_file).q_names)
    for q in q_names:
        assert res["rms_error"][q] < sigma[q], res["rms_error"]


def test_demo_bad_mechanism_is_one_line(tmp_path, capsys):
    from flexobs_bringup import demo as bringup
    bad = tmp_path / "bad.yaml"
    bad.write_text("links: 3\n")
    with pytest.raises(SystemExit) as e:
        bringup.main(["--mechanism", str(bad), "--duration", "1"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("flexobs demo: error: --mechanism") and str(bad) in err[-1]

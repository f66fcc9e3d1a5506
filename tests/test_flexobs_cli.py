"""The ./flexobs entry point: usage, exit codes, idempotent setup, failed steps."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FLEXOBS = ROOT / "flexobs"


def run(*args, cwd=ROOT, env=None, timeout=120):
    return subprocess.run(
        [str(args[0]), *map(str, args[1:])], cwd=cwd, env=env, capture_output=True,
        text=True, timeout=timeout, stdin=subprocess.DEVNULL,
    )


def test_unknown_subcommand_prints_usage_and_exits_2():
    r = run(FLEXOBS, "nonsense")
    assert r.returncode == 2, r
    assert "unknown subcommand 'nonsense'" in r.stderr
    assert "usage: ./flexobs" in r.stderr


def test_no_subcommand_exits_2():
    r = run(FLEXOBS)
    assert r.returncode == 2
    assert "usage: ./flexobs" in r.stderr


def test_help_lists_every_subcommand():
    r = run(FLEXOBS, "--help")
    assert r.returncode == 0, r
    listed = {line.split()[0] for line in r.stdout.splitlines() if line.startswith("  ")}
    for sub in ("setup", "test", "exec", "demo", "modes", "simulate", "reduce", "study",
                "sensitivity", "record", "play", "reestimate", "recover"):
        assert sub in listed, f"{sub} missing from ./flexobs --help"


def test_exec_runs_inside_the_environment():
    code = (
        "import os, sys, rclpy, flexobs_msgs.msg, flexobs_core; "
        "print(sys.prefix); print(os.environ['_ROS_WHEELS_BOOTSTRAP_COMPLETE'])"
    )
    r = run(FLEXOBS, "exec", "--", "python", "-c", code)
    assert r.returncode == 0, r.stderr
    prefix, guard = r.stdout.split()
    assert Path(prefix) == ROOT / ".venv"
    assert guard == "1"


def test_setup_is_idempotent_and_quick():
    run(FLEXOBS, "setup", timeout=600)  # may rebuild if someone just edited a package
    r = run(FLEXOBS, "setup")
    assert r.returncode == 0, r.stderr
    # no step redone is what "quick" means here (its time, ~0.3 s, is no unit-test figure:
    # a loaded machine stretches it)
    assert "setup [" not in r.stderr, f"second setup redid steps:\n{r.stderr}"


def test_failed_step_is_named_and_leaves_no_stamp(tmp_path):
    """A broken lock fails in 'install lock', and the next run redoes the step."""
    (tmp_path / "requirements").mkdir()
    (tmp_path / "src").mkdir()
    shutil.copy(FLEXOBS, tmp_path / "flexobs")
    # --no-index: fails at once, offline, without asking any registry.
    (tmp_path / "requirements" / "lock.txt").write_text(
        "--no-index\nflexobs-deliberately-missing==0.0.0\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("VIRTUAL_ENV", "PIP_"))}
    for attempt in (1, 2):
        r = run(tmp_path / "flexobs", "setup", cwd=tmp_path, env=env, timeout=300)
        assert r.returncode != 0, f"attempt {attempt}: broken lock passed setup"
        assert "step 'install lock' FAILED" in r.stderr, r.stderr
        assert "flexobs-deliberately-missing" in r.stderr, r.stderr
        assert not (tmp_path / ".venv" / ".flexobs-venv-stamp").exists()
        assert not (tmp_path / "install").exists()

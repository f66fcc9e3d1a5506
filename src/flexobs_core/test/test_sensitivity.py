"""Sensitivity campaign (eq. 21): definition, worker-count independence, resume."""
import json

import numpy as np

from flexobs_core.studies.sensitivity import eq21_run, run_campaign


def test_eq21_per_run_statistics():
    e = {"a": np.array([1.0, -3.0, 2.0])}
    r = eq21_run(e)["a"]
    assert r["mu"] == 2.0 and np.isclose(r["sigma"], 1.0)  # |e| = 1, 3, 2: std (n-1) = 1


def test_small_study_is_independent_of_worker_count_and_resumes(tmp_path):
    kw = dict(factors=[1.0, 2.0], runs=2, duration=1.5, settle=0.1, progress=False)
    one = run_campaign(out=tmp_path / "w1", workers=1, **kw)
    two = run_campaign(out=tmp_path / "w2", workers=2, **kw)
    assert json.dumps(one["cases"], sort_keys=True) == json.dumps(two["cases"], sort_keys=True)
    assert all(c["diverged"] == 0 and c["runs"] == 2 for c in one["cases"])
    # resume: nothing left to compute, same answer
    again = run_campaign(out=tmp_path / "w1", workers=1, resume=True, **kw)
    assert again["runs_computed"] == 0
    assert json.dumps(again["cases"], sort_keys=True) == json.dumps(one["cases"], sort_keys=True)
    # a half-written run file is redone, not trusted
    victim = sorted((tmp_path / "w1" / "runs").glob("*.json"))[0]
    victim.write_text("{trunc")
    again = run_campaign(out=tmp_path / "w1", workers=1, resume=True, **kw)
    assert again["runs_computed"] == 1

"""The disk cache of derived arrays (flexobs_core.cache) and its use by ReferenceMotion."""
import numpy as np
import pytest

from flexobs_core import cache
from flexobs_core.model.full_model import FullModel
from flexobs_core.simulation.trajectory import ReferenceMotion

FIELDS = ("Q", "Qd", "Qdd", "Tau", "cond_task", "cond_closure")


@pytest.fixture
def model():
    return None


def _motion(model, monkeypatch, where, **kw):
    """On a fresh model unless one is given: what the model computes depends, in its last
    bits, on its loop-closure warm start, i.e. on what it computed before."""
    monkeypatch.setenv("FLEXOBS_CACHE_DIR", str(where))
    return ReferenceMotion(model or FullModel(), duration=kw.pop("duration", 0.2), **kw)


def test_cached_motion_is_bit_identical_to_computed(model, monkeypatch, tmp_path):
    off = _motion(model, monkeypatch, "off")
    assert not any(tmp_path.iterdir())
    first = _motion(model, monkeypatch, tmp_path)        # computes, writes
    files = list(tmp_path.glob("reference-motion-*.npz"))
    assert len(files) == 1
    again = _motion(model, monkeypatch, tmp_path)        # loads
    for f in FIELDS:
        assert np.array_equal(getattr(off, f), getattr(first, f))
        assert np.array_equal(getattr(off, f), getattr(again, f))
    assert np.array_equal(off.torque(0.1234), again.torque(0.1234))


def test_other_motion_or_model_is_another_entry(model, monkeypatch, tmp_path):
    a = _motion(model, monkeypatch, tmp_path)
    b = _motion(model, monkeypatch, tmp_path, radius=0.1)
    c = _motion(FullModel(payload_factor=2.0), monkeypatch, tmp_path)
    assert len(list(tmp_path.glob("reference-motion-*.npz"))) == 3
    assert not np.array_equal(a.Q, b.Q)
    assert not np.array_equal(a.Tau, c.Tau)    # the payload changes the torques, not the path
    assert np.allclose(a.Q, c.Q, atol=1e-9)


def test_corrupt_entry_is_recomputed_not_trusted(model, monkeypatch, tmp_path):
    good = _motion(model, monkeypatch, tmp_path)
    (f,) = tmp_path.glob("reference-motion-*.npz")
    f.write_bytes(f.read_bytes()[:100])          # truncated, as by a crash or a full disk
    again = _motion(model, monkeypatch, tmp_path)
    assert np.array_equal(good.Tau, again.Tau)
    with np.load(f) as z:                        # rewritten whole
        assert np.array_equal(z["Tau"], good.Tau)


def test_unwritable_dir_only_costs_the_computation(model, monkeypatch, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    m = _motion(model, monkeypatch, blocker / "sub")
    assert m.Q.shape[1] == FullModel().n_q


def test_key_includes_the_core_sources(monkeypatch, tmp_path):
    monkeypatch.setenv("FLEXOBS_CACHE_DIR", str(tmp_path))
    calls = []

    def compute():
        calls.append(1)
        return {"a": np.arange(3.0)}
    cache.cached_arrays("t", (1, np.ones(2)), compute)
    cache.cached_arrays("t", (1, np.ones(2)), compute)
    assert len(calls) == 1
    monkeypatch.setattr(cache, "source_fingerprint", lambda: "an edited core")
    cache.cached_arrays("t", (1, np.ones(2)), compute)
    assert len(calls) == 2

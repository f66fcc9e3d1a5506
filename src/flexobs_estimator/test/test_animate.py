"""./flexobs animate on the sample bag: a playable GIF (decoded frame by frame), the drawn tip's
covariance against the live estimator's /flexobs/tip_pose, clear errors (issue 18)."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from flexobs_estimator import animate
from flexobs_estimator.bag_common import BagReader
from flexobs_estimator.bag_types import decode_cdr

BAG = Path(__file__).resolve().parents[3] / "bags" / "semicircle_3s"


def _hues(img: np.ndarray) -> tuple[int, int]:
    """Blue-ish (the estimate) and orange-ish (the truth) pixels of an RGB image: after the GIF's
    64-colour palette and anti-aliasing the exact colours are rare, their hues are not."""
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return int(np.sum((b > r + 60) & (b > g + 20))), int(np.sum((r > g + 30) & (g > b + 30)))


@pytest.fixture(scope="module")
def gif(tmp_path_factory):
    out = tmp_path_factory.mktemp("anim") / "semicircle.gif"
    png = out.with_suffix(".png")
    rc = animate.main([str(BAG), "-o", str(out), "--fps", "5", "--dpi", "40", "--frame-png", str(png),
                       "--frame-time", "1.1"])
    assert rc == 0
    return out, png


def test_sample_bag_animates_to_a_playable_gif(gif, capsys):
    from PIL import Image
    out, png = gif
    n = len(animate.frame_times(0.0, 3.0, 5.0, 1.0))
    assert n == 16                                    # 0, 0.2, ..., 3.0 s of bag time
    with Image.open(out) as im:
        assert im.format == "GIF" and im.n_frames == n
        assert im.size == (400, 224)                  # 10 x 5.6 in at 40 dpi
        assert im.info["duration"] == 200             # ms per frame at 5 fps
        frames = []
        for k in (0, n // 2, n - 1):
            im.seek(k)
            frames.append(np.asarray(im.convert("RGB")))
    for f in frames:
        # the estimate and the truth drawn in the mechanism panel above its legend (rows 0-150,
        # columns 0-220 of 400 x 224: the links, nothing else there is blue or orange); measured
        # 57-120 blue and 77-107 orange pixels per frame, 20 is well below any
        blue, orange = _hues(f[:150, :220])
        assert blue > 20 and orange > 20, (blue, orange)
    # the mechanism moves: start and end frames differ in the mechanism panel (left 55 %)
    left = slice(0, int(0.55 * 400))
    assert np.mean(np.any(frames[0][:, left] != frames[-1][:, left], axis=2)) > 5e-3
    with Image.open(png) as im:
        assert im.size == (400, 224)


def test_drawn_tip_covariance_is_the_estimators_tip_pose_at_scale_one():
    """MechanismShape.tip_covariance from /flexobs/state's covariance, scale 1, against the
    live estimator's own J P J^T on /flexobs/tip_pose (observer_kernels.tip) of the same stamp."""
    from flexobs_core.model.shape import load_shape
    shape = load_shape(None)
    states, tips = {}, {}
    with BagReader(BAG) as r:
        for conn, _ts, raw in r.messages(["/flexobs/state", "/flexobs/tip_pose"]):
            m = decode_cdr(raw, conn.msgtype)
            key = (m.header.stamp.sec, m.header.stamp.nanosec)
            (states if conn.topic == "/flexobs/state" else tips)[key] = m
    keys = sorted(states)[::50]
    assert len(keys) >= 30
    worst = 0.0
    for k in keys:
        s = states[k]
        got = shape.tip_covariance(s.p, s.covariance, 1.0)
        want = np.asarray(tips[k].pose.covariance).reshape(6, 6)[:2, :2]
        worst = max(worst, float(np.max(np.abs(got - want)) / np.max(np.abs(want))))
        # magnified: the elastic part grows, the rigid part does not; it is never smaller
        big = shape.tip_covariance(s.p, s.covariance, 200.0)
        assert np.trace(big) > np.trace(got)
    # same formula, different code (numba kernel vs numpy, loop-closure tolerance ~1e-12):
    # measured 2e-12 at worst over all 1501 samples; 1e-8 leaves room for any BLAS
    assert worst < 1e-8


def test_bad_output_and_inputs_are_one_line_errors(tmp_path, capsys):
    assert animate.main([str(BAG), "-o", str(tmp_path / "x.avi")]) == 2
    err = capsys.readouterr().err
    assert "-o must end in .gif or .mp4" in err and len(err.strip().splitlines()) == 1
    if shutil.which("ffmpeg") is None:
        assert animate.main([str(BAG), "-o", str(tmp_path / "x.mp4")]) == 2
        err = capsys.readouterr().err
        assert "MP4 needs ffmpeg" in err and "x.gif" in err
        assert not (tmp_path / "x.mp4").exists()
    assert animate.main([str(tmp_path / "nobag"), "-o", str(tmp_path / "x.gif")]) == 1
    err = capsys.readouterr().err
    assert "no bag at" in err and len(err.strip().splitlines()) == 1
    # a state of another mechanism (the six-bar's reduced p drawn on a one-link arm)
    mech = {
        "name": "arm", "material": {"E": 69e9, "rho": 2700.0},
        "points": {"O": [0, 0], "T": [0.5, 0]},
        "links": [{"name": "b", "points": ["O", "T"], "elements": 2, "diameter": 0.01}],
        "joints": [{"point": "O", "links": ["b"], "ground": True}],
        "coordinates": [{"name": "q", "link": "b", "point": "O"}],
        "actuators": [{"name": "T", "link": "b", "point": "O"}],
        "tip": {"link": "b", "point": "T"}, "damping": {"alpha": 0.0, "beta": 0.0},
        "q_star": [0.0], "masters": [{"link": "b", "point": "T", "dofs": ["x", "y"]}],
    }
    f = tmp_path / "arm.yaml"
    f.write_text(yaml.safe_dump(mech))
    assert animate.main([str(BAG), "-o", str(tmp_path / "y.gif"), "--mechanism", str(f)]) == 1
    err = capsys.readouterr().err
    assert "/flexobs/state sample 0: p has 10 coordinates; mechanism 'arm'" in err
    assert "is the mechanism the estimator's?" in err
    assert not list(tmp_path.glob("*.gif")) and not list(tmp_path.glob(".*partial*"))
    with pytest.raises(SystemExit) as e:
        animate.main([str(BAG), "-o", str(tmp_path / "z.gif"), "--speed", "0"])
    assert e.value.code == 2
    assert "--speed: must be a finite number > 0" in capsys.readouterr().err

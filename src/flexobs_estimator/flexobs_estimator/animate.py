"""Animate the deformed mechanism from a bag: estimate beside truth, a time cursor, the tip error.

    ./flexobs animate BAG -o FILE.gif|FILE.mp4 [--scale S] [--speed X] [--fps N]
                          [--mechanism FILE] [--frame-png PNG [--frame-time T]]

Reads /flexobs/state (required; its covariance gives the tip's 2-sigma ellipse, that of the
drawn point: MechanismShape.tip_covariance, /flexobs/tip_pose's at scale 1) and, when the bag
has it, /flexobs/truth (the plant's truth, full coordinates): only these topics are decoded. Shapes are
flexobs_core.model.shape's (the markers' too): rigid ERLS + ``scale`` x the elastic displacements,
beam shape functions between the nodes. Left: the mechanism (estimate blue, truth orange
dashed, the estimate's ERLS grey). Right: the tip's elastic displacement, estimate vs truth,
and the tip position error |estimate - truth| (true size), with the frame's time as a cursor.

Frames at ``fps`` per second of video, ``speed`` seconds of bag time per second of video
(``--speed 0.2``: five times slower, what the 13 Hz first mode needs to be seen at 25 fps).
GIF is written by Pillow; MP4 needs ffmpeg on PATH (a clear error without it). Bad input
(no bag, a missing topic, a state that does not fit the mechanism) is one line, exit 1; bad
options exit 2.
"""
from __future__ import annotations

import argparse
import math
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flexobs_ros import interface as ifc

from .bag_common import BagError, BagReader
from .bag_types import decode_cdr
from .bagtools import _Parser, _positive

STATE, TRUTH = ifc.DEFAULT[ifc.STATE], ifc.DEFAULT[ifc.TRUTH]   # the bag's topics (default names)
PROG = "flexobs animate"
#: default magnification of the elastic displacements (the markers' deformation_scale too):
#: the six-bar's tip bends by ~0.3 mm on links of 0.2-0.4 m, x200 draws that as ~6 cm
DEFAULT_SCALE = 200.0
EST_COLOR, TRUTH_COLOR, ERLS_COLOR = "#1f5fbf", "#e07b00", "#9a9a9a"


@dataclass
class Track:
    """One FlexState topic: stamps [s] from the bag's first state, p, names, tip elastic,
    covariance (of [p; p_dot], flat; empty when not published)."""

    t: np.ndarray
    p: np.ndarray
    names: list[str]
    tip_elastic: np.ndarray
    cov: list
    x: list = field(default_factory=list)      # full coordinates, filled by prepare()


def _flex_track(msgs, t0_ns: int, topic: str) -> Track:
    if not msgs:
        raise BagError(f"{topic} has no messages")
    t = np.array([(s - t0_ns) * 1e-9 for s, _ in msgs])
    sizes = {len(m.p) for _, m in msgs}
    if len(sizes) != 1:
        raise BagError(f"{topic}: p changes size along the bag ({sorted(sizes)})")
    order = np.argsort(t, kind="stable")
    p = np.array([np.asarray(msgs[i][1].p, float) for i in order])
    te = np.array([np.asarray(msgs[i][1].tip_elastic, float)[:2] if len(msgs[i][1].tip_elastic) >= 2
                   else (np.nan, np.nan) for i in order])
    cov = [np.asarray(msgs[i][1].covariance, float) for i in order]
    return Track(t[order], p, list(msgs[order[0]][1].p_names), te, cov)


def _stamp_ns(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def read_bag(path: str | Path) -> dict:
    """The state and truth tracks of a bag (see the module docstring)."""
    with BagReader(path) as r:
        r.require([STATE])
        want = [t for t in (STATE, TRUTH) if t in r.topics]
        got: dict[str, list] = {t: [] for t in want}
        for conn, _ts, raw in r.messages(want):
            m = decode_cdr(raw, conn.msgtype)
            got[conn.topic].append((_stamp_ns(m), m))
    if not got[STATE]:
        raise BagError(f"bag {path}: {STATE} has no messages")
    t0 = min(s for s, _ in got[STATE])
    out = {"state": _flex_track(got[STATE], t0, STATE), "truth": None}
    if got.get(TRUTH):
        out["truth"] = _flex_track(got[TRUTH], t0, TRUTH)
    return out


def _at(t_track: np.ndarray, t: float) -> int:
    """Index of the last sample at or before t (the first one before the track starts)."""
    return max(int(np.searchsorted(t_track, t + 1e-9, side="right")) - 1, 0)


def prepare(data: dict, shape) -> dict:
    """Full coordinates of every state and truth sample, tip positions and the tip error."""
    for key, topic in (("state", STATE), ("truth", TRUTH)):
        tr = data[key]
        if tr is None:
            continue
        tr.x = [shape.full_state(p, tr.names, where=f"{topic} sample {i}") for i, p in enumerate(tr.p)]
        tr.tip = np.array([shape.shape(x, 1.0).tip for x in tr.x])
    st, tru = data["state"], data["truth"]
    if tru is not None:
        # pair each estimate with the truth of its stamp (the same stamp on every topic)
        k = np.searchsorted(tru.t, st.t)
        ok = (k < len(tru.t)) & (np.abs(tru.t[np.minimum(k, len(tru.t) - 1)] - st.t) < 1e-6)
        err = np.full(len(st.t), np.nan)
        kk = k[ok]
        err[ok] = np.linalg.norm(st.tip[ok] - tru.tip[kk], axis=1)
        data["tip_error"] = err
        data["paired"] = int(ok.sum())
    else:
        data["tip_error"] = None
        data["paired"] = 0
    return data


class Renderer:
    """The figure and its artists; :meth:`draw` sets them to one bag time."""

    def __init__(self, data: dict, shape, scale: float, dpi: int):
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        self.data, self.shape, self.scale = data, shape, scale
        st, tru = data["state"], data["truth"]
        self.fig = fig = plt.figure(figsize=(10.0, 5.6), dpi=dpi)
        gs = fig.add_gridspec(2, 2, width_ratios=(1.35, 1.0), hspace=0.35, wspace=0.25,
                              left=0.06, right=0.98, top=0.9, bottom=0.1)
        self.ax = ax = fig.add_subplot(gs[:, 0])
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.grid(alpha=0.3)
        # fixed limits: every drawn configuration of the run fits (a sample of them)
        idx = np.linspace(0, len(st.x) - 1, min(len(st.x), 60)).astype(int)
        shapes = [shape.shape(st.x[i], scale) for i in idx]
        if tru is not None:
            idx_t = np.linspace(0, len(tru.x) - 1, min(len(tru.x), 60)).astype(int)
            shapes += [shape.shape(tru.x[i], scale) for i in idx_t]
        x0, x1, y0, y1 = shape.bounds(shapes, margin=0.08)
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        n_l = len(shape.link_names)
        self.erls = [ax.plot([], [], color=ERLS_COLOR, lw=1.0, zorder=1)[0] for _ in range(n_l)]
        self.est = [ax.plot([], [], color=EST_COLOR, lw=3.0, alpha=0.85, zorder=2)[0] for _ in range(n_l)]
        self.truth = [ax.plot([], [], color=TRUTH_COLOR, lw=1.6, ls=(0, (4, 3)), zorder=3)[0]
                      for _ in range(n_l)] if tru is not None else []
        self.joints = ax.plot([], [], "o", color="k", ms=4, zorder=4)[0]
        self.tip = ax.plot([], [], "o", color=EST_COLOR, ms=6, zorder=5)[0]
        self.tip_true = ax.plot([], [], "x", color=TRUTH_COLOR, ms=8, mew=2, zorder=5)[0] \
            if tru is not None else None
        self.ellipse = ax.plot([], [], color=EST_COLOR, lw=1.0, zorder=4)[0]
        handles = [self.est[0], self.erls[0]] + ([self.truth[0]] if tru is not None else [])
        labels = ["estimate", "estimate's ERLS (rigid)"] + (["truth"] if tru is not None else [])
        self.has_cov = bool(st.cov[0].size)
        if self.has_cov:
            handles.append(self.ellipse)
            labels.append("estimated tip, 2 sigma")
        ax.legend(handles, labels, loc="lower left", fontsize=8, framealpha=0.8)
        self.title = fig.suptitle("")
        # traces
        self.ax_el = fig.add_subplot(gs[0, 1])
        self.ax_err = fig.add_subplot(gs[1, 1])
        mm = 1e3
        for k, comp in enumerate("xy"):
            self.ax_el.plot(st.t, mm * st.tip_elastic[:, k], color=EST_COLOR, lw=1.0,
                            ls="-" if k == 0 else ":", label=f"estimate {comp}")
            if tru is not None:
                self.ax_el.plot(tru.t, mm * tru.tip_elastic[:, k], color=TRUTH_COLOR, lw=1.0,
                                ls="-" if k == 0 else ":", label=f"truth {comp}")
        self.ax_el.set_ylabel("tip elastic [mm]")
        self.ax_el.legend(fontsize=7, ncol=2, loc="upper right")
        self.ax_el.grid(alpha=0.3)
        if data["tip_error"] is not None:
            self.ax_err.plot(st.t, mm * data["tip_error"], color="k", lw=1.0)
            self.ax_err.set_ylabel("tip error |est - truth| [mm]")
        else:
            self.ax_err.text(0.5, 0.5, "no /flexobs/truth in the bag", ha="center", va="center",
                             transform=self.ax_err.transAxes)
            self.ax_err.set_ylabel("tip error [mm]")
        self.ax_err.set_xlabel("time [s]")
        self.ax_err.grid(alpha=0.3)
        t_end = float(st.t[-1])
        for a in (self.ax_el, self.ax_err):
            a.set_xlim(float(st.t[0]), t_end if t_end > st.t[0] else st.t[0] + 1e-3)
        self.cursors = [a.axvline(0.0, color="r", lw=1.0) for a in (self.ax_el, self.ax_err)]

    def draw(self, t: float) -> None:
        st, tru, sc = self.data["state"], self.data["truth"], self.scale
        i = _at(st.t, t)
        x = st.x[i]
        sh = self.shape.shape(x, sc)
        rig = self.shape.shape(x, 0.0)
        for li, ln in enumerate(self.est):
            ln.set_data(sh.links[li][:, 0], sh.links[li][:, 1])
            self.erls[li].set_data(rig.links[li][:, 0], rig.links[li][:, 1])
        self.joints.set_data(sh.joints[:, 0], sh.joints[:, 1])
        self.tip.set_data([sh.tip[0]], [sh.tip[1]])
        if tru is not None:
            j = _at(tru.t, t)
            tsh = self.shape.shape(tru.x[j], sc)
            for li, ln in enumerate(self.truth):
                ln.set_data(tsh.links[li][:, 0], tsh.links[li][:, 1])
            self.tip_true.set_data([tsh.tip[0]], [tsh.tip[1]])
        if self.has_cov and st.cov[i].size:
            from flexobs_core.model.shape import covariance_ellipse
            # of the drawn point: rigid part true size, elastic part x scale
            cov = self.shape.tip_covariance(st.p[i], st.cov[i], sc, where=f"{STATE} sample {i}")
            e = covariance_ellipse(sh.tip, cov, k=2.0)
            if e is not None:
                self.ellipse.set_data(e[:, 0], e[:, 1])
        for c in self.cursors:
            c.set_xdata([t, t])
        self.title.set_text(f"{self.shape.name}: t = {t:6.3f} s    elastic displacements x{sc:g}")

    def rgb(self) -> np.ndarray:
        self.fig.canvas.draw()
        return np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()


def frame_times(t_first: float, t_last: float, fps: float, speed: float) -> np.ndarray:
    n = int(math.floor((t_last - t_first) * fps / speed + 1e-9)) + 1
    return t_first + np.arange(n) * speed / fps


class _Progress:
    def __init__(self, n: int, out=sys.stderr):
        self.n, self.out, self.next, self.t0 = n, out, 0, time.monotonic()

    def __call__(self, k: int) -> None:
        pct = 100 * (k + 1) // self.n
        if pct >= self.next or k + 1 == self.n:
            self.next = (pct // 10 + 1) * 10
            print(f"{PROG}: frame {k + 1}/{self.n} ({pct}%, {time.monotonic() - self.t0:.1f} s)",
                  file=self.out, flush=True)


def write_gif(frames, path: Path, fps: float) -> None:
    first, rest = frames[0], frames[1:]
    first.save(path, save_all=True, append_images=rest, duration=int(round(1000.0 / fps)), loop=0,
               optimize=False)


def run(a) -> int:
    out = Path(a.output)
    fmt = out.suffix.lower()
    if fmt not in (".gif", ".mp4"):
        print(f"{PROG}: error: -o must end in .gif or .mp4, got {out.name!r} (see --help)",
              file=sys.stderr)
        return 2
    if fmt == ".mp4" and shutil.which("ffmpeg") is None:
        print(f"{PROG}: error: MP4 needs ffmpeg, which is not on PATH (install it, e.g. "
              f"apt-get install ffmpeg), or write a GIF with Pillow: -o {out.with_suffix('.gif')}",
              file=sys.stderr)
        return 2
    if not out.parent.is_dir():
        print(f"{PROG}: error: output directory {out.parent} does not exist", file=sys.stderr)
        return 2
    from flexobs_core.model.mechanism import MechanismError
    from flexobs_core.model.shape import ShapeError, load_shape
    try:
        data = read_bag(a.bag)
        shape = load_shape(a.mechanism)
        prepare(data, shape)
    except (BagError, ShapeError, MechanismError, OSError) as e:
        print(f"{PROG}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 1
    st = data["state"]
    times = frame_times(float(st.t[0]), float(st.t[-1]), a.fps, a.speed)
    print(f"{PROG}: {a.bag}: {len(st.t)} estimates"
          + (f", {len(data['truth'].t)} truth samples ({data['paired']} paired)" if data["truth"] else
             ", no truth") + f"; {len(times)} frames at {a.fps:g} fps, speed {a.speed:g}, "
          f"scale x{a.scale:g} -> {out}", file=sys.stderr, flush=True)
    r = Renderer(data, shape, a.scale, a.dpi)
    if a.frame_png:
        tf = a.frame_time
        if tf is None:   # where the true (else the estimated) tip bends most
            tr = data["truth"] or st
            tf = float(tr.t[int(np.nanargmax(np.linalg.norm(tr.tip_elastic, axis=1)))])
        r.draw(tf)
        r.fig.savefig(a.frame_png, dpi=a.dpi)
        print(f"{PROG}: wrote frame t = {tf:.3f} s to {a.frame_png}", file=sys.stderr)
    prog = _Progress(len(times))
    tmp = out.with_name(f".{out.name}.partial{out.suffix}")
    try:
        if fmt == ".gif":
            from PIL import Image
            frames = []
            for k, t in enumerate(times):
                r.draw(float(t))
                frames.append(Image.fromarray(r.rgb()).quantize(colors=64, dither=Image.Dither.NONE))
                prog(k)
            write_gif(frames, tmp, a.fps)
        else:
            from matplotlib.animation import FFMpegWriter
            w = FFMpegWriter(fps=a.fps, codec="libx264", extra_args=["-pix_fmt", "yuv420p"])
            with w.saving(r.fig, str(tmp), a.dpi):
                for k, t in enumerate(times):
                    r.draw(float(t))
                    w.grab_frame()
                    prog(k)
        tmp.replace(out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    print(f"{PROG}: wrote {out} ({out.stat().st_size / 1e6:.2f} MB, {len(times)} frames)",
          file=sys.stderr)
    return 0


def _finite(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite: {text!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog=PROG, description=__doc__.split("\n\n")[0],
                 formatter_class=argparse.RawDescriptionHelpFormatter,
                 epilog=__doc__.split("\n\n", 2)[2])
    ap.add_argument("bag", help="rosbag2 directory with /flexobs/state (e.g. bags/semicircle_3s)")
    ap.add_argument("-o", "--output", required=True, help="FILE.gif (Pillow) or FILE.mp4 (ffmpeg)")
    ap.add_argument("--scale", type=_finite, default=DEFAULT_SCALE,
                    help=f"magnification of the elastic displacements (default {DEFAULT_SCALE:g})")
    ap.add_argument("--speed", type=_positive, default=1.0,
                    help="bag seconds per video second (default 1; 0.2 = five times slower)")
    ap.add_argument("--fps", type=_positive, default=25.0, help="video frames per second (default 25)")
    ap.add_argument("--dpi", type=int, default=80, help="pixels per inch of the 10 x 5.6 in figure "
                    "(default 80: 800 x 448)")
    ap.add_argument("--mechanism", default="", help="mechanism YAML of the estimate (default: the "
                    "packaged six-bar): the estimator's `mechanism` parameter")
    ap.add_argument("--frame-png", metavar="PNG", help="also write one frame as a PNG")
    ap.add_argument("--frame-time", type=_finite, metavar="T", help="bag time [s] of --frame-png "
                    "(default: where the tip bends most)")
    return ap


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    if not 20 <= a.dpi <= 400:
        print(f"{PROG}: error: --dpi must be in 20..400 (see --help)", file=sys.stderr)
        return 2
    try:
        return run(a)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())

"""PNG figures (matplotlib, Agg backend) of simulations and estimation studies."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_open_loop(run, ref, out: Path) -> list[Path]:
    """Path (Fig. 3), torques (Fig. 4) and tip elastic displacement of an open-loop run."""
    out = Path(out)
    files = []
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.plot(run.tip_ref[:, 0], run.tip_ref[:, 1], "k--", label="reference")
    ax.plot(run.tip[:, 0], run.tip[:, 1], "r", lw=1, label="flexible model")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("End-effector path")
    ax.legend()
    files.append(_save(fig, out / "path.png"))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for k in range(run.tau.shape[1]):
        ax.plot(run.t, run.tau[:, k], label=f"T{k + 1}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("torque [N m]")
    ax.set_title("Computed torques (rigid model)")
    ax.legend()
    files.append(_save(fig, out / "torques.png"))
    fig, axs = plt.subplots(2, 1, figsize=(6, 4.5), sharex=True)
    for k, lab in enumerate("xy"):
        axs[k].plot(run.t, 1e3 * run.tip_elastic[:, k])
        axs[k].set_ylabel(f"tip {lab} elastic [mm]")
    axs[1].set_xlabel("t [s]")
    axs[0].set_title("Tip elastic displacement (global axes)")
    files.append(_save(fig, out / "tip_elastic.png"))
    err = np.linalg.norm(run.tip - run.tip_ref, axis=1)
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.plot(run.t, 1e3 * err)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("|tip - reference| [mm]")
    files.append(_save(fig, out / "tip_error.png"))
    return files


def plot_study(res, out: Path, names=("q1", "q2", "q3")) -> list[Path]:
    """Figures equivalent to the paper's Figs. 3-10 for one estimation study."""
    out = Path(out)
    t, tr, es, me = res.t, res.truth, res.est, res.meas
    files = []
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.plot(tr["tip"][:, 0], tr["tip"][:, 1], "r", label="actual")
    ax.plot(es["tip"][:, 0], es["tip"][:, 1], "b--", label="estimated")
    ax.set_aspect("equal")
    ax.set(xlabel="x [m]", ylabel="y [m]", title="Fig. 3: end-effector path")
    ax.legend()
    files.append(_save(fig, out / "fig03_path.png"))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for k in range(me["torques"].shape[1]):
        ax.plot(t, me["torques"][:, k], lw=0.5, alpha=0.6, label=f"T{k + 1} measured")
    ax.set(xlabel="t [s]", ylabel="N m", title="Fig. 4: actuator torques (measured)")
    ax.legend(fontsize=7)
    files.append(_save(fig, out / "fig04_torques.png"))
    fig, axs = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
    for k in range(me["angles"].shape[1]):
        axs[0].plot(t, me["angles"][:, k], lw=0.6, label=names[k])
    for k in range(me["curvatures"].shape[1]):
        axs[1].plot(t, me["curvatures"][:, k], lw=0.6, label=f"gamma{k}")
    axs[0].set(ylabel="rad", title="Fig. 5: measured outputs")
    axs[1].set(ylabel="1/m", xlabel="t [s]")
    axs[0].legend(fontsize=7)
    files.append(_save(fig, out / "fig05_measurements.png"))
    for fig_no, key, unit, title in ((6, "q", "rad", "joint angles"), (7, "q_dot", "rad/s", "joint velocities"),
                                     (8, "tip_elastic", "m", "tip elastic displacement"),
                                     (9, "tip_elastic_velocity", "m/s", "tip elastic velocity")):
        n = tr[key].shape[1]
        fig, axs = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
        for k in range(n):
            lab = names[k] if key.startswith("q") else "xy"[k]
            c = f"C{k}"
            axs[0].plot(t, tr[key][:, k], color=c, lw=1.2, label=f"{lab} actual")
            axs[0].plot(t, es[key][:, k], "--", color=c, lw=0.8, alpha=0.8, label=f"{lab} estimated")
            axs[1].plot(t, es[key][:, k] - tr[key][:, k], color=c, lw=0.6, label=lab)
        axs[0].set(ylabel=unit, title=f"Fig. {fig_no}: {title}")
        axs[1].set(ylabel=f"error [{unit}]", xlabel="t [s]")
        axs[0].legend(fontsize=7, ncol=2)
        axs[1].legend(fontsize=7)
        files.append(_save(fig, out / f"fig{fig_no:02d}_{key}.png"))
    fig, axs = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
    dt = t[1] - t[0]
    f = np.fft.rfftfreq(len(t), dt)
    for k, lab in enumerate("xy"):
        for src, sty, name in ((tr, "r", "actual"), (es, "b--", "estimated")):
            x = src["tip_elastic"][:, k]
            axs[k].semilogy(f, np.abs(np.fft.rfft(x - x.mean())) * 2 / len(x) + 1e-15, sty, lw=0.8, label=name)
        axs[k].set(ylabel=f"|FFT| tip {lab} [m]", xlim=(0, 180))
    axs[0].legend()
    axs[0].set_title("Fig. 10: spectrum of the tip elastic displacement")
    axs[1].set_xlabel("f [Hz]")
    files.append(_save(fig, out / "fig10_fft.png"))
    return files

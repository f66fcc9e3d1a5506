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

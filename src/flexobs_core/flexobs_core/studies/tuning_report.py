"""The noise tuning's report (``tune.json``) and figures: likelihood and parameters of the
search, the whitened innovations' autocorrelation before and after (:mod:`.tuning`)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from flexobs_core.studies.tuning import BOUNDS, Search
from flexobs_core.studies.tuning_criteria import CRITERION_TEXT


def autocorrelation(white: np.ndarray, max_lag: int = 50) -> np.ndarray:
    """Mean over channels of the sample autocorrelation of the whitened innovations (rows:
    time, NaN rows dropped), lags 0..max_lag.  White innovations (m uncorrelated channels):
    |rho(l>0)| < 1.96/sqrt(m N) at 95 %."""
    w = np.asarray(white, float)
    w = w[np.all(np.isfinite(w), axis=1)]
    n = w.shape[0]
    if n < 2:
        return np.full(max_lag + 1, math.nan)
    w = w - w.mean(axis=0)
    den = np.sum(w * w, axis=0)
    L = min(max_lag, n - 1)
    rho = np.array([np.mean(np.sum(w[lag:] * w[:n - lag], axis=0) / den) for lag in range(L + 1)])
    return np.r_[rho, np.full(max_lag - L, math.nan)]


def report(search: Search, burn_in: float, max_lag: int = 50) -> dict:
    """The report numbers: start and best evaluation, the search's trace and cost, NIS
    statistics against chi-square(m), innovation whiteness before/after."""
    from scipy.stats import chi2
    out = {"criterion": CRITERION_TEXT[search.criterion], "criterion_name": search.criterion,
           "search": "Nelder-Mead in log10 space, bounded" if search.als is None else
           "autocovariance least squares, iterated (no search)", "tuned": list(search.tuned),
           "bounds": {p: list(BOUNDS[p]) for p in search.tuned}, "budget": search.budget,
           "evaluations": len(search.history), "converged": search.converged,
           "search_seconds": search.seconds, "setup_seconds": search.setup_seconds,
           "seconds_per_evaluation": float(np.mean([e.seconds for e in search.history])),
           "burn_in_s": burn_in, "start": search.start.summary(), "best": search.best.summary(),
           "history": [{"values": e.values, "criterion": e.criterion, "nis_mean": e.nis_mean,
                        "infeasible": e.infeasible} for e in search.history]}
    if search.als is not None:
        out["als"] = search.als
    for name, ev in (("start", search.start), ("best", search.best)):
        nis = ev.nis[np.isfinite(ev.nis)] if ev.nis is not None else np.array([])
        m = ev.meas_dim
        rho = autocorrelation(ev.white, max_lag) if ev.white is not None else np.full(max_lag + 1, math.nan)
        # the channel mean of m whitened (uncorrelated) channels: std 1/sqrt(m N) at lag > 0
        band = 1.96 / math.sqrt(max(1.0, ev.n_updates * (m if math.isfinite(m) else 1.0)))
        out[name]["nis_quantiles"] = {q: float(np.quantile(nis, float(q))) if nis.size else math.nan
                                      for q in ("0.05", "0.5", "0.95")}
        out[name]["chi2_quantiles"] = {q: float(chi2.ppf(float(q), round(m))) if math.isfinite(m) else math.nan
                                       for q in ("0.05", "0.5", "0.95")}
        out[name]["autocorrelation"] = [float(v) for v in rho]
        out[name]["autocorrelation_band"] = band
        out[name]["autocorrelation_lag1"] = float(rho[1]) if len(rho) > 1 else math.nan
        out[name]["autocorrelation_outside_band"] = int(np.sum(np.abs(rho[1:]) > band))
    return out


def plot_report(search: Search, out_dir: str | Path, max_lag: int = 50) -> list[Path]:
    """PNGs: the criterion over the search, NIS histograms vs chi-square(m), the whitened
    innovations' autocorrelation before/after."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import chi2
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    J = np.array([e.criterion for e in search.history])
    fin = np.isfinite(J)
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    k = np.arange(1, len(J) + 1)
    jb = float(np.min(J[fin])) if fin.any() else 0.0
    floor = 1e-6          # J - J_best on a log axis: every decade of the search visible
    ax.semilogy(k[fin], np.maximum(J[fin] - jb, floor), "o", ms=3, color="0.5", label="evaluation")
    best = np.minimum.accumulate(np.where(fin, J, np.inf))
    ok = np.isfinite(best)
    ax.semilogy(k[ok], np.maximum(best[ok] - jb, floor), "r-", label="best so far")
    if (~fin).any():
        top = max(np.max(J[fin] - jb), 1.0) if fin.any() else 1.0
        ax.semilogy(k[~fin], np.full((~fin).sum(), top), "kx", label="infeasible (J = inf)")
    n = max(1, search.best.n_updates)
    ax.axhline(1.0 / n, color="tab:blue", lw=0.8, ls="--", label="1/N (half a log-likelihood unit)")
    ax.set_xlabel("evaluation")
    ax.set_ylabel("J - J_best")
    ax.set_title(f"{'ALS iterates, likelihood' if search.als is not None else 'criterion'}: "
                 f"J {search.start.criterion:.4f} -> {jb:.4f} "
                 f"({len(J)} evaluations, {search.seconds:.0f} s)", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    files.append(out / "tune_criterion.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    fig, axs = plt.subplots(1, 2, figsize=(9, 3.6), sharey=True)
    for ax, (name, ev) in zip(axs, (("start", search.start), ("tuned", search.best)), strict=True):
        nis = ev.nis[np.isfinite(ev.nis)]
        m = int(round(ev.meas_dim))
        hi = max(chi2.ppf(0.999, m), np.quantile(nis, 0.99) if nis.size else 1.0)
        bins = np.linspace(0, hi, 40)
        ax.hist(np.clip(nis, 0, hi), bins=bins, density=True, color="tab:blue", alpha=0.6, label="NIS")
        x = np.linspace(1e-3, hi, 300)
        ax.plot(x, chi2.pdf(x, m), "k-", label=f"chi-square({m})")
        ax.set_title(f"{name}: mean NIS {ev.nis_mean:.2f} (m = {m})")
        ax.set_xlabel("NIS")
        ax.legend()
    axs[0].set_ylabel("density")
    fig.tight_layout()
    files.append(out / "tune_nis.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    for name, ev, st in (("start", search.start, "o-"), ("tuned", search.best, "s-")):
        rho = autocorrelation(ev.white, max_lag)
        ax.plot(np.arange(1, max_lag + 1), rho[1:], st, ms=3, label=name)
    band = 1.96 / math.sqrt(max(1.0, search.best.n_updates * search.best.meas_dim))
    ax.axhspan(-band, band, color="0.85", label="95 % band (white): 1.96/sqrt(m N)")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("lag [samples]")
    ax.set_ylabel("autocorrelation (whitened, channel mean)")
    ax.set_title("innovation autocorrelation before / after")
    ax.legend()
    fig.tight_layout()
    files.append(out / "tune_autocorrelation.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files

"""Interior mode ranking (IMR) and the accuracy indices of a reduced model (method notes 4-5).

- ``free_modes(K, M, n_rigid)``: natural frequencies [Hz] and mass-normalised shapes of
  (K, M) without the n_rigid zero-frequency (ERLS) modes.
- ``modal_accuracy(M, K, H, band_hz, n_rigid)``: for every full mode psi_j in the band, the
  reduced mode phi~ (eigenvector of (H^T K H, H^T M H)) with the largest NCO, where NCO is the
  mass-weighted MAC  (psi^T M H phi~)^2 / [(psi^T M psi)(phi~^T H^T M H phi~)]  (eq. 16 as
  printed is not scale invariant), and eps_f = 100 |f - f~| / f (eq. 17).
- ``imr_scores``: interior participation eta_kj = phi_k^T M_ss (psi_s,j - B psi_m,j) of the
  interior mode k in the full mode j, energy share e_kj = w_k^2 eta_kj^2 / (psi_j^T K psi_j);
  score_k = max_j e_kj over the full modes of the band (method notes sec. 4).
- ``select_interior``: the fewest top-ranked interior modes with which every full mode of the
  band meets NCO >= nco_min and eps_f <= eps_max.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy import linalg as sla


def free_modes(K: np.ndarray, M: np.ndarray, n_rigid: int):
    """Frequencies [Hz] and mass-normalised modes of (K, M), the n_rigid rigid ones dropped."""
    w2, V = sla.eigh(K, M)
    w2, V = w2[n_rigid:], V[:, n_rigid:]
    return np.sqrt(np.clip(w2, 0.0, None)) / (2 * np.pi), V


def modal_accuracy(M: np.ndarray, K: np.ndarray, H: np.ndarray, band_hz: float, n_rigid: int,
                   full_modes=None, reduced=None) -> list[dict]:
    """Table-2 rows for the full modes below band_hz (see module docstring).

    ``full_modes`` = (f, V) of (K, M) if already known; ``reduced`` = (Mt, Kt) if already
    known (they must equal H^T M H, H^T K H).
    """
    f, V = free_modes(K, M, n_rigid) if full_modes is None else full_modes
    Mt, Kt = (H.T @ M @ H, H.T @ K @ H) if reduced is None else reduced
    fr, Vr = free_modes(Kt, Mt, n_rigid)
    inband = np.nonzero(f < band_hz)[0]
    if inband.size == 0:
        return []
    Psi = V[:, inband]
    cross = (Psi.T @ (M @ (H @ Vr))) ** 2
    den = np.einsum("ij,ij->j", Psi, M @ Psi)[:, None] * np.einsum("ij,ij->j", Vr, Mt @ Vr)[None, :]
    nco = cross / den
    rows = []
    for a, j in enumerate(inband):
        k = int(np.argmax(nco[a]))
        rows.append({"mode": int(j), "reduced_mode": k, "f_full_hz": float(f[j]),
                     "f_reduced_hz": float(fr[k]), "nco": float(nco[a, k]),
                     "eps_f_percent": float(100 * abs(f[j] - fr[k]) / f[j])})
    return rows


def summarize(rows: list[dict]) -> dict:
    """min NCO and max eps_f of a list of Table-2 rows."""
    if not rows:
        return {"min_nco": float("nan"), "max_eps_f_percent": float("nan")}
    return {"min_nco": min(r["nco"] for r in rows),
            "max_eps_f_percent": max(r["eps_f_percent"] for r in rows)}


def meets(rows: list[dict], nco_min: float, eps_max: float) -> bool:
    return bool(rows) and all(r["nco"] >= nco_min and r["eps_f_percent"] <= eps_max for r in rows)


def imr_scores(M: np.ndarray, K: np.ndarray, xm: np.ndarray, xs: np.ndarray, B: np.ndarray,
               Phi: np.ndarray, w2: np.ndarray, band_hz: float, n_rigid: int,
               full_modes=None) -> np.ndarray:
    """score_k = max_j e_kj over the full modes in the band (see module docstring)."""
    f, V = free_modes(K, M, n_rigid) if full_modes is None else full_modes
    Psi = V[:, f < band_hz]
    if Psi.shape[1] == 0:
        return np.zeros(Phi.shape[1])
    Mss = M[np.ix_(xs, xs)]
    eta = Phi.T @ Mss @ (Psi[xs] - B @ Psi[xm])
    e = w2[:, None] * eta**2 / np.einsum("ij,ij->j", Psi, K @ Psi)[None, :]
    return e.max(axis=1)


def rank_interior(scores: np.ndarray) -> np.ndarray:
    """Interior mode indices by decreasing score (ties: lower frequency first)."""
    return np.lexsort((np.arange(len(scores)), -scores))


def select_interior(ranking: np.ndarray, accuracy_of: Callable[[np.ndarray], list[dict]],
                    nco_min: float, eps_max: float):
    """Fewest top-ranked modes meeting the thresholds: (selected indices, rows, met?)."""
    rows = []
    for n in range(len(ranking) + 1):
        sel = np.sort(ranking[:n])
        rows = accuracy_of(sel)
        if meets(rows, nco_min, eps_max):
            return sel, rows, True
    return np.sort(ranking), rows, False

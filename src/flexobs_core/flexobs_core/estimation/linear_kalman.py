"""A textbook discrete linear Kalman filter, written independently of the EKF: the reference
the EKF (:mod:`.kalman`) is checked against step for step on linear models."""
from __future__ import annotations

import numpy as np


class LinearKalmanFilter:
    """Textbook discrete linear Kalman filter, written independently of the EKF.

    ``predict``: ``x = F x + B u``, ``P = F P F^T + Q`` (``Q`` discrete).
    ``update``: ``K = P H^T (H P H^T + R)^-1`` (``numpy.linalg.solve``),
    ``x = x + K (z - H x)`` and ``P = (I - K H) P`` (``form="standard"``) or
    the Joseph form (``form="joseph"``).  No validation, no symmetrisation:
    it is the reference, not a production filter.
    """

    def __init__(self, dim_x: int, dim_z: int, dim_u: int = 0) -> None:
        self.dim_x, self.dim_z, self.dim_u = dim_x, dim_z, dim_u
        self.x = np.zeros(dim_x)
        self.P = np.eye(dim_x)
        self.Q = np.eye(dim_x)
        self.R = np.eye(dim_z)
        self.F = np.eye(dim_x)
        self.H = np.zeros((dim_z, dim_x))
        self.B = np.zeros((dim_x, dim_u))
        self.y = np.zeros(dim_z)
        self.S = np.zeros((dim_z, dim_z))
        self.K = np.zeros((dim_x, dim_z))

    def predict(self, u=None, F=None, Q=None, B=None) -> None:
        F = self.F if F is None else F
        Q = self.Q if Q is None else Q
        B = self.B if B is None else B
        x = np.dot(F, self.x)
        if u is not None:
            x = x + np.dot(B, u)
        self.x = x
        self.P = np.dot(np.dot(F, self.P), np.transpose(F)) + Q

    def update(self, z, H=None, R=None, form: str = "standard") -> None:
        H = self.H if H is None else H
        R = self.R if R is None else R
        PHt = np.dot(self.P, np.transpose(H))
        S = np.dot(H, PHt) + R
        K = np.transpose(np.linalg.solve(np.transpose(S), np.transpose(PHt)))
        y = np.asarray(z, dtype=float) - np.dot(H, self.x)
        self.x = self.x + np.dot(K, y)
        I_KH = np.eye(self.dim_x) - np.dot(K, H)
        if form == "standard":
            self.P = np.dot(I_KH, self.P)
        elif form == "joseph":
            self.P = np.dot(np.dot(I_KH, self.P), np.transpose(I_KH)) + np.dot(
                np.dot(K, R), np.transpose(K)
            )
        else:
            raise ValueError(f"form must be 'standard' or 'joseph', got {form!r}")
        self.y, self.S, self.K = y, S, K

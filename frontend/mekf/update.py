"""The Kalman update (paper eqs 25-31): Mahalanobis gate, gain, Joseph-form covariance, injection."""

from __future__ import annotations

import numpy as np

from frontend.mekf.state import Layout, inject

__all__ = ["kalman_update"]


def kalman_update(x, P, r, H, R, gate_chi2: float, L: Layout):
    """Gate on ``d2 = r^T S^-1 r``; if ``d2 <= gate_chi2`` update, else leave ``x, P`` unchanged.

    ``S = H P H^T + R``, ``K = P H^T S^-1``, ``dx = K r``;
    Joseph form ``P <- (I - K H) P (I - K H)^T + K R K^T`` (keeps P symmetric PSD under round-off);
    injection ``x <- x (+) dx`` (multiplicative on the quaternions).
    The last ``L.n_consider`` error states are consider states (Schmidt): their gain rows are zero,
    so they are never corrected but their correlations are (the Joseph form holds for any gain).
    Returns ``(x, P, accepted, d2)``.
    """
    HP = H @ P
    S = HP @ H.T + R
    S = 0.5 * (S + S.T)
    Sinv_r = np.linalg.solve(S, r)
    d2 = float(r @ Sinv_r)
    if not np.isfinite(d2) or d2 > gate_chi2:
        return x, P, False, d2
    K = np.linalg.solve(S, HP).T  # = P H^T S^-1 (S, P symmetric)
    if L.n_consider:
        K[-L.n_consider:] = 0.0
    IKH = np.eye(P.shape[0]) - K @ H
    Pn = IKH @ P @ IKH.T + K @ R @ K.T
    Pn = 0.5 * (Pn + Pn.T)
    return inject(x, K @ r, L), Pn, True, d2

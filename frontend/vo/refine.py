"""Gauss-Newton refinement of T_CrC on reprojection (and depth) residuals, with its covariance.

Model (right perturbation, GTSAM order ``xi = [omega, v]``): ``T_CrC = T^ Exp(xi)``. A keyframe
point P (in Cr) appears in the current camera at ``p = T_CrC^-1 P = Exp(-xi) p^``, so to first
order ``p = p^ + [p^]x omega - v`` and ``dp/dxi = [[p^]x, -I]``.

Measurements per point i: its pixel ``uv_i`` in the current image (sigma ``s_i`` px) and,
optionally, the current depth ``z_i`` there (sigma ``sz_i``). The residual
``r_i = [uv_i - pi(p_i), z_i - p_i.z]`` has covariance (first order, the keyframe point's own
error ``Sigma_P`` eliminated):

    C_i = diag(s_i^2, s_i^2, sz_i^2) + G_i R^T Sigma_P,i R G_i^T,   G_i = d[pi(p); p.z]/dp

which is exactly the Schur complement of estimating the point jointly from its keyframe
measurement. Residuals are whitened by ``C_i^-1/2``, Huber-weighted per point on the whitened
norm, and the normal equations solved in ``xi``. The covariance is the inverse Gauss-Newton
Hessian ``(sum J_i^T W_i J_i)^-1``, scaled by the residual variance factor
``s^2 = sum e_i^2 / (m - 6)`` over inliers when ``scale_by_residuals``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.geometry import se3_exp
from frontend.vo_config import VoConfig

__all__ = ["RefineResult", "refine_pose", "point_jacobians"]


@dataclass(frozen=True)
class RefineResult:
    """T_CrC (4x4), cov (6x6, [omega, v], rad^2/m^2), inlier mask (N,), residual variance factor
    s2 (dimensionless, 1 when the noise model is right), chi2 per point (N,) whitened."""

    T_CrC: np.ndarray
    cov: np.ndarray
    inliers: np.ndarray
    s2: float
    chi2: np.ndarray


def _project(p: np.ndarray, K: np.ndarray) -> np.ndarray:
    return np.stack([K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]], axis=1)


def point_jacobians(p_C: np.ndarray, K: np.ndarray, with_depth: bool) -> tuple[np.ndarray, np.ndarray]:
    """G (N, m, 3) = d[pi(p); p.z]/dp and J (N, m, 6) = G dp/dxi, m = 3 with depth else 2."""
    fx, fy = K[0, 0], K[1, 1]
    x, y, z = p_C[:, 0], p_C[:, 1], p_C[:, 2]
    n = p_C.shape[0]
    m = 3 if with_depth else 2
    G = np.zeros((n, m, 3))
    iz = 1.0 / z
    G[:, 0, 0] = fx * iz
    G[:, 0, 2] = -fx * x * iz * iz
    G[:, 1, 1] = fy * iz
    G[:, 1, 2] = -fy * y * iz * iz
    if with_depth:
        G[:, 2, 2] = 1.0
    D = np.zeros((n, 3, 6))  # dp/dxi = [[p]x, -I]
    D[:, 0, 1], D[:, 0, 2] = -z, y
    D[:, 1, 0], D[:, 1, 2] = z, -x
    D[:, 2, 0], D[:, 2, 1] = -y, x
    D[:, 0, 3] = D[:, 1, 4] = D[:, 2, 5] = -1.0
    return G, G @ D


def refine_pose(T0_CrC: np.ndarray, P_Cr: np.ndarray, Sigma_P: np.ndarray, uv_C: np.ndarray,
                sigma_uv: np.ndarray, K: np.ndarray, cfg: VoConfig,
                z_C: np.ndarray | None = None, sigma_z: np.ndarray | None = None) -> RefineResult | None:
    """Robust Gauss-Newton from T0_CrC. Returns None if the problem is singular or diverges.

    P_Cr (N, 3) m, Sigma_P (N, 3, 3) m^2, uv_C (N, 2) px, sigma_uv (N,) px, K 3x3; z_C (N,) m
    current depth at uv_C (NaN where unknown: those points get only the reprojection residual,
    by giving their depth residual an enormous variance) and sigma_z (N,) m.
    """
    with_depth = z_C is not None
    n = P_Cr.shape[0]
    T = np.array(T0_CrC, dtype=float)
    m = 3 if with_depth else 2
    if with_depth:
        z_ok = np.isfinite(z_C)
        z_meas = np.where(z_ok, z_C, 0.0)
        sz2 = np.where(z_ok, np.asarray(sigma_z, float) ** 2, 1e12)
    meas_var = np.zeros((n, m, m))
    meas_var[:, 0, 0] = meas_var[:, 1, 1] = np.asarray(sigma_uv, float) ** 2
    if with_depth:
        meas_var[:, 2, 2] = sz2
    active = np.ones(n, bool)

    def linearise(T):
        R, t = T[:3, :3], T[:3, 3]
        p = (P_Cr - t) @ R  # rows: R^T (P - t)
        if np.any(p[:, 2] <= 1e-3):
            return None
        G, J = point_jacobians(p, K, with_depth)
        r = np.empty((n, m))
        r[:, :2] = uv_C - _project(p, K)
        if with_depth:
            r[:, 2] = np.where(z_ok, z_meas - p[:, 2], 0.0)
        GR = G @ R.T  # d residual-prediction / dP (Cr)
        C = meas_var + GR @ Sigma_P @ np.transpose(GR, (0, 2, 1))
        L = np.linalg.cholesky(C)
        Li = np.linalg.inv(L)  # whitening: e = L^-1 r
        e = np.einsum("nij,nj->ni", Li, r)
        Jw = Li @ J
        return e, Jw

    def solve(T, active, iters):
        for _ in range(iters):
            lin = linearise(T)
            if lin is None:
                return None
            e, Jw = lin
            chi = np.sqrt(np.einsum("ni,ni->n", e, e))
            w = np.where(chi <= cfg.huber_k, 1.0, cfg.huber_k / np.maximum(chi, 1e-12)) * active
            H = np.einsum("n,nki,nkj->ij", w, Jw, Jw)
            g = np.einsum("n,nki,nk->i", w, Jw, e)
            try:
                dx = np.linalg.solve(H, g)
            except np.linalg.LinAlgError:
                return None
            T = T @ se3_exp(dx)
            if np.linalg.norm(dx) < 1e-8:
                break
        return T

    T = solve(T, active, cfg.refine_iterations)
    if T is None:
        return None
    # drop outliers on the whitened residual, then re-fit on the inliers only
    lin = linearise(T)
    if lin is None:
        return None
    chi2 = np.einsum("ni,ni->n", lin[0], lin[0])
    active = chi2 < cfg.outlier_sigmas ** 2 * m
    if np.count_nonzero(active) < 6:
        return None
    T = solve(T, active, 3)
    if T is None:
        return None
    lin = linearise(T)
    if lin is None:
        return None
    e, Jw = lin
    chi2 = np.einsum("ni,ni->n", e, e)
    active = chi2 < cfg.outlier_sigmas ** 2 * m
    k = int(np.count_nonzero(active))
    if k < 6:
        return None
    H = np.einsum("nki,nkj->ij", Jw[active], Jw[active])
    dof = 2 * k - 6 + (int(np.count_nonzero(z_ok[active])) if with_depth else 0)
    s2 = float(chi2[active].sum() / max(dof, 1))
    try:
        cov = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return None
    if cfg.scale_by_residuals:
        cov = cov * s2
    cov = 0.5 * (cov + cov.T) * cfg.cov_inflation
    if not np.all(np.isfinite(cov)) or not np.all(np.isfinite(T)):
        return None
    return RefineResult(T_CrC=T, cov=cov, inliers=active, s2=s2, chi2=chi2)

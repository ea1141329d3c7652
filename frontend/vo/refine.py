"""Gauss-Newton refinement of T_CrC on reprojection (and depth) residuals, with its covariance.

Model (right perturbation, GTSAM order ``xi = [omega, v]``): ``T_CrC = T^ Exp(xi)``. A keyframe
point P (in Cr) appears in the current camera at ``p = T_CrC^-1 P = Exp(-xi) p^``, so to first
order ``p = p^ + [p^]x omega - v`` and ``dp/dxi = [[p^]x, -I]``.

Measurements per point i: its pixel ``uv_i`` in the current image (sigma ``k s_i`` px) and,
optionally, the current depth ``z_i`` there (sigma ``sz_i`` m, the sensor's depth model). The
residual ``r_i = [uv_i - pi(p_i), z_i - p_i.z]`` has covariance (first order, the keyframe
point's own error ``Sigma_P,i`` eliminated):

    C_i(k) = diag(k^2 s_i^2, k^2 s_i^2, sz_i^2) + G_i R^T Sigma_P,i R G_i^T,   G_i = d[pi(p); p.z]/dp

which is exactly the Schur complement of estimating the point jointly from its keyframe
measurement. Residuals are whitened by ``C_i^-1/2`` and Huber-weighted per point on the whitened
norm; the normal equations are solved in ``xi``.

Covariance: the inverse Gauss-Newton Hessian ``(sum_i J_i^T C_i^-1 J_i)^-1`` over the inliers.
The one unknown of the noise model is the feature localisation noise: it depends on texture,
blur and the tracker. It is estimated from the residuals (variance-component estimation with
the depth noise held at the sensor model): ``k`` is chosen so the residual variance factor
``s^2 = sum_i r_i^T C_i(k)^-1 r_i / (m - 6)`` equals 1. Scaling the whole covariance by ``s^2``
instead would also shrink the depth-noise part whenever the tracker is more precise than
assumed, and the covariance would be overconfident. If ``k`` hits its bounds, the covariance is
still multiplied by ``max(1, s^2)`` (never shrunk).

Two components (``VoConfig.estimate_depth_noise``, the Kinect profile): real depth is not the
sensor model (edges, quantisation, colour-to-depth misregistration), and with the depth noise held
fixed the single factor k absorbs the depth misfit (on TUM fr1 it ran into its bound on every
image, leaving the fit to the depth residuals). Then the depth part (the current depth and the
keyframe point's depth error) gets its own factor d, and (k, d) are estimated together by
Foerstner's variance-component estimation (:func:`_fit_two_factors`).

Calibration (``VoConfig.cov_inflation``, default 2): on data drawn from this noise model the
covariance is exact (NEES 6.0-6.2, ``tests/test_vo.py``), but on rendered images the mean NEES
without inflation is about 12 at every gap size. Residuals only reveal errors that are
independent from feature to feature; part of the tracking error is shared between features
(Lucas-Kanade's translation-only window under the perspective change between the two views:
it halves with the window from 21 to 9 px, and features on a repeated texture such as bricks
err alike). Such a common error does not shrink with the number of features, so the model
treats the features as worth half their number: the covariance is doubled. The factor was
fitted on one set of rendered pairs and checked on others (``python -m tools.bench.vo``: mean
NEES 5.7-7.1 per gap size, 6.4 overall, and about 6 on a rendered sequence).

Errors shared by neighbouring features (``VoConfig.cov_cluster_cols`` x ``cov_cluster_rows`` > 0,
the Kinect profile; off by default): the residual model above treats every feature as
independent, so an error common to the features of one image region (depth misregistration at
an object's edge, a repeated texture, the shutter model's error over a band of rows) averages
down with their number in ``H^-1`` but not in the pose. With the image cut into G cells
(current pixel), the cluster-robust ("sandwich") covariance (Liang & Zeger 1986; Cameron &
Miller, "A Practitioner's Guide to Cluster-Robust Inference", J. Human Resources 2015)

    cov = G / (G - 1) H^-1 (sum_g s_g s_g^T) H^-1,   s_g = sum_{i in g} J_i^T C_i^-1 r_i

(whitened scores summed per cell; ``H`` the Gauss-Newton Hessian) replaces ``H^-1 max(1, s^2)``:
it measures the spread of the cells' scores, so an error shared within cells counts once per
cell, and for independent errors it equals ``H^-1`` on average (``tests/test_vo_covariance.py``
checks both by Monte Carlo). It needs at least ``_MIN_CLUSTERS`` occupied cells (the scores add to
about zero at the optimum, so the sum has about G - 1 degrees of freedom for 6 x 6 numbers), else
the model covariance is kept.
``cov_inflation`` multiplies either.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.geometry import se3_exp
from frontend.vo_config import VoConfig

__all__ = ["RefineResult", "refine_pose", "point_jacobians"]

_K_MIN, _K_MAX = 0.05, 20.0  # bounds of the pixel-noise factor k
_D_MIN, _D_MAX = 0.3, 10.0  # bounds of the depth-noise factor d (two-component estimation)
_MIN_CLUSTERS = 12  # occupied cells needed for the cluster-robust covariance (2 x the 6 dof)


@dataclass(frozen=True)
class RefineResult:
    """T_CrC (4x4), cov (6x6, [omega, v], rad^2/m^2), inlier mask (N,), residual variance factor
    s2 (1 when the noise model fits), pixel-noise factor k, whitened chi2 per point (N,);
    n_clusters: occupied cells of the cluster-robust covariance (0: the model covariance)."""

    T_CrC: np.ndarray
    cov: np.ndarray
    inliers: np.ndarray
    s2: float
    k_pixel: float
    chi2: np.ndarray
    k_depth: float = 1.0
    n_clusters: int = 0


def cluster_cells(uv: np.ndarray, cols: int, rows: int, width: float, height: float) -> np.ndarray:
    """Cell index (N,) of pixels uv (N, 2) on a cols x rows grid over a width x height image
    (pixels outside are put in the border cells)."""
    c = np.clip((uv[:, 0] * (cols / width)).astype(int), 0, cols - 1)
    r = np.clip((uv[:, 1] * (rows / height)).astype(int), 0, rows - 1)
    return c * rows + r


def cluster_covariance(Jw: np.ndarray, e: np.ndarray, cells: np.ndarray, Hi: np.ndarray) -> tuple[np.ndarray, int]:
    """``G/(G-1) H^-1 (sum_g s_g s_g^T) H^-1`` with ``s_g = sum_{i in g} Jw_i^T e_i`` (module
    docstring): Jw (N, m, 6) whitened Jacobians, e (N, m) whitened residuals, cells (N,) cell
    index, Hi (6, 6) the inverse Hessian. Returns (covariance, G occupied cells)."""
    score = np.einsum("nki,nk->ni", Jw, e)
    u, inv = np.unique(cells, return_inverse=True)
    S = np.zeros((u.size, 6))
    np.add.at(S, inv, score)
    G = int(u.size)
    if G < 2:
        return Hi, G
    M = S.T @ S * (G / (G - 1.0))
    return Hi @ M @ Hi, G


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


class _Problem:
    """The least-squares problem of :func:`refine_pose` (arrays fixed, pose and weights vary)."""

    def __init__(self, P_Cr, Sigma_P, uv_C, sigma_uv, K, z_C, sigma_z, Sigma_P_depth=None):
        self.P, self.Sigma_P, self.uv, self.K = P_Cr, Sigma_P, uv_C, K
        self.Sigma_P_depth = Sigma_P_depth  # with it: the depth noise is a second variance component
        self.n = P_Cr.shape[0]
        self.with_depth = z_C is not None
        self.m = 3 if self.with_depth else 2
        self.s2_uv = np.asarray(sigma_uv, float) ** 2
        if self.with_depth:
            self.z_ok = np.isfinite(z_C)
            self.z = np.where(self.z_ok, z_C, 0.0)
            # a point without current depth gets only the reprojection residual (huge variance)
            self.sz2 = np.where(self.z_ok, np.asarray(sigma_z, float) ** 2, 1e12)
        else:
            self.z_ok = np.zeros(self.n, bool)

    def residuals(self, T):
        """(r (N, m), J (N, m, 6), G R^T (N, m, 3)) at T, or None if a point is behind the camera."""
        R, t = T[:3, :3], T[:3, 3]
        p = (self.P - t) @ R  # rows: R^T (P - t)
        if np.any(p[:, 2] <= 1e-3):
            return None
        G, J = point_jacobians(p, self.K, self.with_depth)
        r = np.empty((self.n, self.m))
        r[:, 0] = self.uv[:, 0] - (self.K[0, 0] * p[:, 0] / p[:, 2] + self.K[0, 2])
        r[:, 1] = self.uv[:, 1] - (self.K[1, 1] * p[:, 1] / p[:, 2] + self.K[1, 2])
        if self.with_depth:
            r[:, 2] = np.where(self.z_ok, self.z - p[:, 2], 0.0)
        return r, J, G @ R.T

    def parts(self, GR):
        """Residual covariance parts: pixel (N, m, m) per unit k^2, and the rest (N, m, m)."""
        A = np.zeros((self.n, self.m, self.m))
        A[:, 0, 0] = A[:, 1, 1] = self.s2_uv
        B = GR @ self.Sigma_P @ np.transpose(GR, (0, 2, 1))
        if self.with_depth:
            B[:, 2, 2] += self.sz2
        return A, B

    def parts3(self, GR):
        """With ``Sigma_P_depth``: pixel part A (per unit k^2: the current pixel noise), the
        keyframe pixel part B (fixed), the depth part D (per unit d^2: the current depth noise
        and the keyframe point's depth part), each (N, m, m); ``C = k^2 A + B + d^2 D``."""
        A = np.zeros((self.n, self.m, self.m))
        A[:, 0, 0] = A[:, 1, 1] = self.s2_uv
        GRt = np.transpose(GR, (0, 2, 1))
        D = GR @ self.Sigma_P_depth @ GRt
        B = GR @ (self.Sigma_P - self.Sigma_P_depth) @ GRt
        if self.with_depth:
            D[:, 2, 2] += np.where(self.z_ok, self.sz2, 0.0)
            B[:, 2, 2] += np.where(self.z_ok, 0.0, self.sz2)  # no current depth: a fixed huge variance
        return A, B, D

    @staticmethod
    def whitener(A, B, k2):
        """L^-1 with L L^T = k^2 A + B, batched."""
        return np.linalg.inv(np.linalg.cholesky(k2 * A + B))

    def gauss_newton(self, T, Li, active, iters, huber_k):
        """Robust GN with fixed whitening Li; returns T (or None on a singular system)."""
        for _ in range(iters):
            lin = self.residuals(T)
            if lin is None:
                return None
            r, J, _ = lin
            e = np.matmul(Li, r[:, :, None])[:, :, 0]
            Jw = np.matmul(Li, J)
            chi = np.sqrt(np.sum(e * e, axis=1))
            w = np.where(chi <= huber_k, 1.0, huber_k / np.maximum(chi, 1e-12)) * active
            Jf = Jw.reshape(-1, 6)
            wf = np.repeat(w, self.m)
            H = (Jf * wf[:, None]).T @ Jf
            g = Jf.T @ (wf * e.reshape(-1))
            try:
                dx = np.linalg.solve(H, g)
            except np.linalg.LinAlgError:
                return None
            T = T @ se3_exp(dx)
            if np.linalg.norm(dx) < 1e-7:
                break
        return T

    def dof(self, active) -> int:
        return 2 * int(active.sum()) + int(np.count_nonzero(self.z_ok & active)) - 6


def _chi2(Li, r):
    e = np.matmul(Li, r[:, :, None])[:, :, 0]
    return np.sum(e * e, axis=1)


def _fit_pixel_factor(prob: _Problem, r, A, B, active) -> float:
    """k^2 with sum of chi2 over ``active`` = dof: Newton's method in log k^2, clamped to bounds.

    f(s) = sum_i r_i^T C_i^-1 r_i - dof with C_i = e^s A_i + B_i; f decreases with s and
    f'(s) = -e^s sum_i (C_i^-1 r_i)^T A_i (C_i^-1 r_i).
    """
    ra, Aa, Ba = r[active], A[active], B[active]
    target = prob.dof(active)
    lo, hi = np.log(_K_MIN ** 2), np.log(_K_MAX ** 2)
    s = 0.0
    for _ in range(8):
        Ci = np.linalg.inv(np.exp(s) * Aa + Ba)
        y = np.einsum("nij,nj->ni", Ci, ra)
        f = float(np.einsum("ni,ni->", ra, y)) - target
        df = -np.exp(s) * float(np.einsum("ni,nij,nj->", y, Aa, y))
        if df >= 0.0:
            break
        step = -f / df
        s_new = float(np.clip(s + np.clip(step, -2.0, 2.0), lo, hi))
        if abs(s_new - s) < 0.01:
            s = s_new
            break
        s = s_new
    return float(np.exp(s))


def _fit_two_factors(prob: _Problem, r, J, A, B, D, active, iters: int = 12) -> tuple[float, float]:
    """(k^2, d^2) of ``C_i = k^2 A_i + B_i + d^2 D_i`` from the residuals of the ``active``
    points: Foerstner's variance-component estimation (the REML fixed point). Each component
    ``g`` (``V_g = k^2 A`` or ``d^2 D``) is rescaled by ``r^T C^-1 V_g C^-1 r / tr(W V_g)``, its
    whitened residual energy over its share of the redundancy, with ``W = C^-1 - C^-1 J H^-1
    J^T C^-1`` (H the Gauss-Newton Hessian); ``sum_g tr(W V_g) = dof``. Clamped to the bounds
    (pixel ``_K_MIN.._K_MAX``, depth ``_D_MIN.._D_MAX``)."""
    ra, Ja, Aa, Ba, Da = r[active], J[active], A[active], B[active], D[active]
    th = np.array([1.0, 1.0])
    lo = np.log(np.array([_K_MIN ** 2, _D_MIN ** 2]))
    hi = np.log(np.array([_K_MAX ** 2, _D_MAX ** 2]))
    for _ in range(iters):
        Ci = np.linalg.inv(th[0] * Aa + Ba + th[1] * Da)
        y = np.einsum("nij,nj->ni", Ci, ra)
        CiJ = Ci @ Ja
        H = np.einsum("nki,nkj->ij", Ja, CiJ)
        try:
            Hi = np.linalg.inv(H)
        except np.linalg.LinAlgError:
            break
        new = th.copy()
        for g, V in ((0, th[0] * Aa), (1, th[1] * Da)):
            q = float(np.einsum("ni,nij,nj->", y, V, y))
            red = float(np.einsum("nij,nji->", Ci, V)) - float(np.sum(Hi * np.einsum("nki,nkl,nlj->ij", CiJ, V, CiJ)))
            if red > 1e-6 and q > 0:
                new[g] = th[g] * q / red
        new = np.exp(np.clip(np.log(np.maximum(new, 1e-30)), lo, hi))
        done = np.all(np.abs(np.log(new / th)) < 0.005)
        th = new
        if done:
            break
    return float(th[0]), float(th[1])


def refine_pose(T0_CrC: np.ndarray, P_Cr: np.ndarray, Sigma_P: np.ndarray, uv_C: np.ndarray,
                sigma_uv: np.ndarray, K: np.ndarray, cfg: VoConfig,
                z_C: np.ndarray | None = None, sigma_z: np.ndarray | None = None,
                Sigma_P_depth: np.ndarray | None = None, image_wh: tuple[float, float] | None = None
                ) -> RefineResult | None:
    """Robust Gauss-Newton from T0_CrC, outlier rejection, pixel-noise estimation, covariance.

    P_Cr (N, 3) m, Sigma_P (N, 3, 3) m^2, uv_C (N, 2) px, sigma_uv (N,) px (prior pixel sigmas,
    rescaled by the estimated factor k), K 3x3; z_C (N,) m current depth at uv_C (NaN where
    unknown) and sigma_z (N,) m. Sigma_P_depth (N, 3, 3): the depth part of Sigma_P; with it and
    ``cfg.estimate_depth_noise`` the depth noise is scaled by a second factor d estimated with k
    (:func:`_fit_two_factors`). image_wh: the image's (width, height) in pixels for the cells of
    the cluster-robust covariance (``cfg.cov_cluster_cols``; default ``2 cx, 2 cy``). Returns None
    if the problem is singular or diverges.
    """
    prob = _Problem(P_Cr, Sigma_P, uv_C, sigma_uv, K, z_C, sigma_z, Sigma_P_depth)
    two = bool(cfg.estimate_depth_noise and prob.with_depth and Sigma_P_depth is not None)
    m = prob.m
    thresh = cfg.outlier_sigmas ** 2 * m
    T = np.array(T0_CrC, dtype=float)
    active = np.ones(prob.n, bool)
    k2, d2 = 1.0, 1.0

    def parts(GR):
        """(A, B, D) with the residual covariance k^2 A + B + d^2 D (D None: one component)."""
        if two:
            return prob.parts3(GR)
        return (*prob.parts(GR), None)

    def total(B, D):
        return B if D is None else B + d2 * D

    for stage in range(2):
        lin = prob.residuals(T)
        if lin is None:
            return None
        A, B, D = parts(lin[2])
        if stage == 1 and two:
            k2, d2 = _fit_two_factors(prob, lin[0], lin[1], A, B, D, active)
        elif stage == 1 and cfg.estimate_pixel_noise:
            k2 = _fit_pixel_factor(prob, lin[0], A, B, active)
        Li = prob.whitener(A, total(B, D), k2)
        T = prob.gauss_newton(T, Li, active, cfg.refine_iterations, cfg.huber_k)
        if T is None:
            return None
        lin = prob.residuals(T)
        if lin is None:
            return None
        active = _chi2(Li, lin[0]) < thresh
        if prob.dof(active) < 6:
            return None
    r, J, GR = lin
    A, B, D = parts(GR)
    Li = prob.whitener(A, total(B, D), k2)
    chi2 = _chi2(Li, r)
    active = chi2 < thresh
    if prob.dof(active) < 6:
        return None
    Jf = (Li[active] @ J[active]).reshape(-1, 6)
    H = Jf.T @ Jf
    s2 = float(chi2[active].sum() / prob.dof(active))
    try:
        Hi = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return None
    cov = Hi * max(1.0, s2) if cfg.scale_by_residuals else Hi
    n_cl = 0
    if cfg.cov_cluster_cols > 0 and cfg.cov_cluster_rows > 0:
        w, h = image_wh if image_wh is not None else (2.0 * K[0, 2], 2.0 * K[1, 2])
        cells = cluster_cells(prob.uv[active], cfg.cov_cluster_cols, cfg.cov_cluster_rows, w, h)
        e = np.matmul(Li[active], r[active][:, :, None])[:, :, 0]
        cov_cl, G = cluster_covariance(Li[active] @ J[active], e, cells, Hi)
        if G >= _MIN_CLUSTERS and np.linalg.eigvalsh(0.5 * (cov_cl + cov_cl.T))[0] > 0:
            cov, n_cl = cov_cl, G
    cov = 0.5 * (cov + cov.T) * cfg.cov_inflation
    if not np.all(np.isfinite(cov)) or not np.all(np.isfinite(T)):
        return None
    return RefineResult(T_CrC=T, cov=cov, inliers=active, s2=s2, k_pixel=float(np.sqrt(k2)), chi2=chi2,
                        k_depth=float(np.sqrt(d2)), n_clusters=n_cl)

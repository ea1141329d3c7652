"""The loop-closure covariance of backend/place_recognition.py, checked against things independent
of it: finite differences of independently written nonlinear functions (every Jacobian), Monte
Carlo over the noise model (residual covariances, the plane fit, the whole estimator), and the
simulator's truth over many rendered keyframe pairs (tools/bench/loop_closure_nees.py prints the
same statistics with the covariance relnav used before beside them).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from backend import place_recognition as PR
from shared.geometry import se3, se3_exp, se3_inv, se3_log

W, H, F, CX, CY = 320, 240, 262.5, 159.5, 119.5
K = np.array([[F, 0.0, CX], [0.0, F, CY], [0.0, 0.0, 1.0]])
NOISE = PR.DepthNoise()


def _random_pose(rng, rot=0.3, trans=0.5) -> np.ndarray:
    return se3_exp(np.r_[rng.normal(0, rot, 3), rng.normal(0, trans, 3)])


def _fd(fun, x0: np.ndarray, h: float) -> np.ndarray:
    """Central differences of ``fun`` (vector output) at ``x0``."""
    cols = []
    for k in range(len(x0)):
        d = np.zeros_like(x0)
        d[k] = h
        cols.append((fun(x0 + d) - fun(x0 - d)) / (2 * h))
    return np.stack(cols, axis=-1)


def _depth_of_planes(planes_C: list[tuple[np.ndarray, float]], T_WC: np.ndarray) -> np.ndarray:
    """z-depth image (H, W) of the nearest of the planes ``n^T X = d`` (W frame) seen by a camera at
    ``T_WC``, written directly from ray-plane intersection (independent of the module)."""
    v, u = np.mgrid[0:H, 0:W].astype(float)
    rays_C = np.stack([(u - CX) / F, (v - CY) / F, np.ones_like(u)], axis=-1)  # unit z
    R, o = T_WC[:3, :3], T_WC[:3, 3]
    rays_W = rays_C @ R.T
    z = np.full((H, W), np.inf)
    for n, d in planes_C:
        den = rays_W @ n
        t = (d - n @ o) / np.where(np.abs(den) > 1e-12, den, np.nan)
        t = np.where(t > 0.05, t, np.inf)
        z = np.minimum(z, t)
    return np.where(np.isfinite(z) & (z < 6.0), z, np.nan)


#: A corner of a room in W (camera-like axes: z forward): a wall ahead, one to the right, the floor.
SCENE = [(np.array([0.0, 0.0, 1.0]), 2.5), (np.array([1.0, 0.0, 0.0]), 0.6), (np.array([0.0, 1.0, 0.0]), 0.5)]


# ------------------------------------------------------------------------------- feature residuals
def test_feature_residual_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    T = _random_pose(rng)
    n = 30
    X = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(1.5, 4, n)])
    X_i = X @ T[:3, :3].T + T[:3, 3]  # points in Ci that camera j (at T in Ci) sees in front
    uv_i = np.column_stack([F * X_i[:, 0] / X_i[:, 2] + CX, F * X_i[:, 1] / X_i[:, 2] + CY])
    uv_j = rng.uniform(0, W, (n, 2))
    fm = PR.FeatureMatches.from_keypoints(uv_i, X_i[:, 2], np.ones(n), np.full(n, 0.01), K, uv_j, np.ones(n), K)
    r0, J, _, _ = PR.feature_residuals(T, fm)

    def resid(xi):  # u_j - pi(T^-1 X), written with OpenCV's projection
        import cv2

        Tp = se3_inv(T @ se3_exp(xi))
        proj, _ = cv2.projectPoints(X_i, cv2.Rodrigues(Tp[:3, :3])[0], Tp[:3, 3], K, None)
        return (uv_j - proj.reshape(-1, 2)).ravel()

    assert np.allclose(resid(np.zeros(6)), r0.ravel(), atol=1e-9)
    J_fd = _fd(resid, np.zeros(6), 1e-6).reshape(n, 2, 6)
    assert np.allclose(J, J_fd, rtol=1e-5, atol=1e-4), np.abs(J - J_fd).max()


def test_feature_residual_covariance_matches_monte_carlo():
    """C = kappa^2 C_px + C_z against the sample covariance of the residual when u_i, z_i and u_j
    carry their model noise (first order: small noise)."""
    rng = np.random.default_rng(1)
    T = _random_pose(rng, 0.2, 0.3)
    uv_i, z_i = np.array([[100.0, 80.0]]), np.array([2.7])
    X_i = PR._backproject(uv_i, z_i, K)
    p = se3_inv(T)[:3, :3] @ X_i[0] + se3_inv(T)[:3, 3]
    uv_j = np.array([[F * p[0] / p[2] + CX, F * p[1] / p[2] + CY]])
    s_i, s_j, sz, kappa = np.array([1.44]), np.array([1.2]), NOISE.sigma(z_i), 0.4
    fm = PR.FeatureMatches.from_keypoints(uv_i, z_i, s_i, sz, K, uv_j, s_j, K)
    _, _, C_px, C_z = PR.feature_residuals(T, fm)
    C = kappa ** 2 * C_px[0] + C_z[0]
    m = 20000
    ui = uv_i + kappa * s_i * rng.normal(size=(m, 2))
    zi = z_i + sz * rng.normal(size=m)
    uj = uv_j + kappa * s_j * rng.normal(size=(m, 2))
    Xs = PR._backproject(ui, zi, K)
    Ti = se3_inv(T)
    ps = Xs @ Ti[:3, :3].T + Ti[:3, 3]
    r = uj - np.column_stack([F * ps[:, 0] / ps[:, 2] + CX, F * ps[:, 1] / ps[:, 2] + CY])
    S = np.cov(r.T)
    # sample covariance of m draws: each entry within a few standard errors
    assert np.allclose(S, C, rtol=0.05, atol=0.02 * np.sqrt(np.outer(np.diag(C), np.diag(C))).max())


def test_orb_keypoints_at_coarse_levels_are_in_full_image_pixel_coordinates():
    """A blob detected at every pyramid level: the keypoints of all levels agree on its centre
    (OpenCV reports level-L keypoints (s - 1)/2 px up-left of it; orb() corrects that)."""
    import cv2

    img = np.full((480, 640), 40, np.uint8)
    rng = np.random.default_rng(2)
    centres = []
    for _ in range(40):
        c = rng.uniform([60, 60], [580, 420])
        s = rng.uniform(4, 30)
        lo, hi = tuple(np.round(c - s).astype(int)), tuple(np.round(c + s).astype(int))
        cv2.rectangle(img, lo, hi, int(rng.integers(120, 255)), -1)
        centres.append(c)
    uv, _, scale = PR.orb(img, n_features=2000, with_scale=True)
    det = cv2.ORB_create(nfeatures=2000, scaleFactor=1.2, nlevels=8, fastThreshold=10)
    raw = np.array([k.pt for k in det.detect(img)])
    assert len(uv) == len(raw) and np.allclose(uv - raw, 0.5 * (scale[:, None] - 1.0), atol=1e-4)


# ------------------------------------------------------------------------------- dense residuals
def _dense_setup(rng, noisy: bool):
    T_WCi = se3_exp(np.r_[rng.normal(0, 0.1, 3), rng.normal(0, 0.1, 3)])
    T_true = se3_exp(np.r_[rng.normal(0, 0.05, 3), rng.normal(0, 0.15, 3)])  # T_CiCj
    d_i = _depth_of_planes(SCENE, T_WCi)
    d_j = _depth_of_planes(SCENE, T_WCi @ T_true)
    if noisy:
        d_i = d_i + NOISE.sigma(d_i) * rng.normal(size=d_i.shape)
        d_j = d_j + NOISE.sigma(d_j) * rng.normal(size=d_j.shape)
    planes = PR.DensePlanes.from_depth(d_i, K, 7, NOISE)
    src = PR.DenseSource.from_depth(d_j, K, 4, 5.0, NOISE)
    return T_true, planes, src, T_WCi


def _dense_residual_independent(T, P, planes: PR.DensePlanes) -> np.ndarray:
    """Bilinear point-to-plane distance, written point by point from the definition."""
    out = np.full(len(P), np.nan)
    Hg, Wg = planes.ok.shape
    for m, p in enumerate(P):
        y = T[:3, :3] @ p + T[:3, 3]
        u, v = F * y[0] / y[2] + CX, F * y[1] / y[2] + CY
        gx, gy = (u - planes.step // 2) / planes.step, (v - planes.step // 2) / planes.step
        x0, y0 = int(np.floor(gx)), int(np.floor(gy))
        if not (0 <= x0 < Wg - 1 and 0 <= y0 < Hg - 1):
            continue
        ax, ay = gx - x0, gy - y0
        acc = 0.0
        for (yy, xx), wt in (((y0, x0), (1 - ax) * (1 - ay)), ((y0, x0 + 1), ax * (1 - ay)),
                             ((y0 + 1, x0), (1 - ax) * ay), ((y0 + 1, x0 + 1), ax * ay)):
            th = planes.theta[yy, xx]
            acc += wt * (th @ y - 1.0) / np.linalg.norm(th)
        out[m] = acc
    return out


def test_dense_residual_jacobian_matches_finite_differences():
    rng = np.random.default_rng(3)
    T_true, planes, src, _ = _dense_setup(rng, noisy=True)
    T = T_true @ se3_exp(np.r_[rng.normal(0, 0.003, 3), rng.normal(0, 0.005, 3)])
    r, J, var, (_, _, _, has) = PR.dense_residuals(T, src, planes)
    sel = np.flatnonzero(has)[::37][:60]
    P = src.P[sel]
    assert np.allclose(_dense_residual_independent(T, P, planes), r[sel], atol=1e-12)
    J_fd = _fd(lambda xi: _dense_residual_independent(T @ se3_exp(xi), P, planes), np.zeros(6), 1e-7)
    assert np.all(np.isfinite(J_fd))
    assert np.allclose(J[sel], J_fd, rtol=1e-4, atol=1e-6), np.abs(J[sel] - J_fd).max()


def test_inverse_depth_plane_fit_is_exact_and_its_covariance_right():
    """Noise-free: theta is the plane exactly. With model noise (Monte Carlo): unbiased, and the
    spread of the plane's depth at the window centre and of its normal matches ``cov``."""
    rng = np.random.default_rng(4)
    T_WC = se3(Rotation.from_euler("y", 35, degrees=True).as_matrix(), [0.3, 0.0, 0.0])  # an oblique wall
    wall = [(np.array([0.0, 0.0, 1.0]), 2.0)]
    d = _depth_of_planes(wall, T_WC)
    n_C = T_WC[:3, :3].T @ wall[0][0]
    theta_true = n_C / (wall[0][1] - wall[0][0] @ T_WC[:3, 3])
    pl = PR.DensePlanes.from_depth(d, K, 7, NOISE, step=2)
    assert pl.ok.mean() > 0.9
    assert np.allclose(pl.theta[pl.ok], theta_true, atol=1e-9)
    # one grid plane (pixel row 121, column 81), on a crop of the image around it (speed)
    crop = (slice(96, 146), slice(56, 106))
    Kc = K.copy()
    Kc[0, 2] -= 56
    Kc[1, 2] -= 96
    g = (12, 12)
    assert np.allclose(PR.DensePlanes.from_depth(d[crop], Kc, 7, NOISE, step=2).theta[g], pl.theta[60, 40])
    est, pred = [], []
    for _ in range(400):
        dn = d[crop] + NOISE.sigma(d[crop]) * rng.normal(size=d[crop].shape)
        p = PR.DensePlanes.from_depth(dn, Kc, 7, NOISE, step=2)
        est.append(p.theta[g])
        pred.append(p.cov[g])
    est, pred = np.array(est), np.mean(pred, axis=0)
    err = est - theta_true
    S = np.cov(err.T)
    # bias below 3 standard errors of the mean in each coordinate
    assert np.all(np.abs(err.mean(0)) < 3 * np.sqrt(np.diag(S) / len(est)))
    # the predicted covariance (model noise; max with the window's own scatter) within 20%
    e = np.linalg.eigvalsh(np.linalg.solve(np.linalg.cholesky(pred), np.linalg.solve(np.linalg.cholesky(pred), S).T))
    assert np.all((e > 0.75) & (e < 1.25)), e


def test_dense_residual_variance_matches_monte_carlo():
    """var = source depth noise along the ray + the plane fit's, against the sample variance of
    the residual of fixed true points over noisy target and source depth images."""
    rng = np.random.default_rng(5)
    T_true, planes0, src0, T_WCi = _dense_setup(rng, noisy=False)
    _, _, var0, (_, _, _, has) = PR.dense_residuals(T_true, src0, planes0)
    sel = np.flatnonzero(has)[::97][:24]
    rs, vs = [], []
    d_i0 = _depth_of_planes(SCENE, T_WCi)
    d_j0 = _depth_of_planes(SCENE, T_WCi @ T_true)
    r0, c0 = src0.gr[sel] * 4 + 2, src0.gc[sel] * 4 + 2
    assert np.allclose(d_j0[r0, c0], src0.P[sel, 2])
    for _ in range(120):
        d_i = d_i0 + NOISE.sigma(d_i0) * rng.normal(size=d_i0.shape)
        pl = PR.DensePlanes.from_depth(d_i, K, 7, NOISE)
        zj = d_j0[r0, c0] + NOISE.sigma(d_j0[r0, c0]) * rng.normal(size=len(sel))
        src = PR.DenseSource(src0.P[sel] / src0.P[sel, 2:3] * zj[:, None], NOISE.sigma(zj), src0.gr[sel], src0.gc[sel])
        r, _, var, _ = PR.dense_residuals(T_true, src, pl)
        rs.append(r)
        vs.append(var)
    rs, vs = np.array(rs), np.array(vs)
    cnt = np.sum(np.isfinite(rs), axis=0)
    ok = cnt >= 100  # associated in most draws (near a plane's border the interior test may flip)
    assert ok.sum() >= 6, cnt
    ratio = np.nanvar(rs[:, ok], axis=0, ddof=1) / np.nanmean(vs[:, ok], axis=0)
    # sample variances: each ratio within its chi-square bounds (99.9% for all points, Bonferroni)
    p = 0.0005 / ok.sum()
    lo, hi = chi2.ppf(p, cnt[ok] - 1) / (cnt[ok] - 1), chi2.ppf(1 - p, cnt[ok] - 1) / (cnt[ok] - 1)
    assert np.all((ratio > lo) & (ratio < hi)), (ratio, lo, hi)


def test_plane_noise_information_matches_monte_carlo():
    """The information that noisy planes add to sum J^T J (noisy normals and offsets change the
    Jacobians, not the geometry) against its Monte Carlo mean over noisy target depth images."""
    rng = np.random.default_rng(9)
    T_true, planes0, src, T_WCi = _dense_setup(rng, noisy=False)
    d_i0 = _depth_of_planes(SCENE, T_WCi)
    _, J0, _, assoc0 = PR.dense_residuals(T_true, src, planes0)
    extra, pred, H0, m = np.zeros((6, 6)), np.zeros((6, 6)), np.zeros((6, 6)), 60
    for _ in range(m):
        pl = PR.DensePlanes.from_depth(d_i0 + NOISE.sigma(d_i0) * rng.normal(size=d_i0.shape), K, 7, NOISE)
        sel = assoc0[3] & np.all(pl.ok.reshape(-1)[assoc0[0]], axis=1)
        _, J, _, _ = PR.dense_residuals(T_true, src, pl, assoc0)
        dJ = J[sel] - J0[sel]  # E[J^T J] - J0^T J0 = E[dJ^T dJ] (E[dJ] = 0); this form has less Monte Carlo noise
        extra += dJ.T @ dJ / m
        pred += PR.dense_normal_noise_information(T_true, src, pl, assoc0, np.ones(sel.sum()), sel) / m
        H0 += J0[sel].T @ J0[sel] / m
    # in coordinates where the geometric information is the identity: the noise term is not small
    # there, and the predicted one is its Monte Carlo mean to within 20%
    Li = np.linalg.inv(np.linalg.cholesky(H0))
    E, P = Li @ extra @ Li.T, Li @ pred @ Li.T
    assert np.linalg.eigvalsh(P)[-1] > 0.05
    assert np.linalg.norm(E - P) < 0.2 * np.linalg.norm(P), (np.linalg.eigvalsh(E), np.linalg.eigvalsh(P))


# ------------------------------------------------------------------------------- 4-DoF closure
def _closure_independent(T_CiCj, rp_i, rp_j, T_BC) -> np.ndarray:
    """[x, y, z, yaw, roll, pitch] of T_NiNj written with scipy's rotations."""
    def T_NB(roll, pitch):
        return se3(Rotation.from_euler("ZYX", [0.0, pitch, roll]).as_matrix(), np.zeros(3))

    T = T_NB(*rp_i) @ T_BC @ T_CiCj @ np.linalg.inv(T_BC) @ np.linalg.inv(T_NB(*rp_j))
    yaw, pitch, roll = Rotation.from_matrix(T[:3, :3]).as_euler("ZYX")
    return np.r_[T[:3, 3], yaw, roll, pitch]


def test_closure_jacobians_match_finite_differences():
    rng = np.random.default_rng(6)
    T_BC = se3(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), [0.1, 0.0, 0.05])
    for _ in range(5):
        rp_i, rp_j = rng.normal(0, 0.1, 2), rng.normal(0, 0.1, 2)
        # a camera motion between two gravity-aligned nodes (with a small tilt residual)
        T_N = se3(Rotation.from_euler("ZYX", [rng.uniform(-3, 3), 0.01, -0.02]).as_matrix(), rng.normal(0, 1, 3))
        def T_NB(r, p):
            return se3(Rotation.from_euler("ZYX", [0.0, p, r]).as_matrix(), np.zeros(3))
        T_C = np.linalg.inv(T_NB(*rp_i) @ T_BC) @ T_N @ T_NB(*rp_j) @ T_BC
        J_xi, J_i, J_j, TN = PR.closure_jacobians(T_C, *rp_i, *rp_j, T_BC)
        z0 = _closure_independent(T_C, rp_i, rp_j, T_BC)
        assert np.allclose(TN, T_N, atol=1e-12)
        wrap = lambda z: np.r_[z[:3], (z[3:] - z0[3:] + np.pi) % (2 * np.pi) - np.pi + z0[3:]]  # noqa: E731
        assert np.allclose(J_xi, _fd(lambda x: wrap(_closure_independent(T_C @ se3_exp(x), rp_i, rp_j, T_BC)),
                                     np.zeros(6), 1e-6), atol=1e-7)
        assert np.allclose(J_i, _fd(lambda x: wrap(_closure_independent(T_C, x, rp_j, T_BC)), rp_i, 1e-6), atol=1e-7)
        assert np.allclose(J_j, _fd(lambda x: wrap(_closure_independent(T_C, rp_i, x, T_BC)), rp_j, 1e-6), atol=1e-7)


def test_agreement_chi2_is_the_mahalanobis_distance_of_the_difference():
    rng = np.random.default_rng(7)
    A, B = rng.normal(size=(6, 6)), rng.normal(size=(6, 6))
    H_F, H_D = A @ A.T + np.eye(6), B @ B.T + 0.1 * np.eye(6)
    T_F = _random_pose(rng, 0.1, 0.1)
    d = rng.normal(0, 0.01, 6)
    T_D = T_F @ se3_exp(d)
    ref = d @ np.linalg.solve(np.linalg.inv(H_F) + np.linalg.inv(H_D), d)
    assert np.isclose(PR.agreement_chi2(T_F, H_F, T_D, H_D), ref, rtol=1e-8)
    # a depth problem blind to one direction (a wall): that direction is not tested
    u = np.linalg.eigh(H_D)[1][:, 0]
    H_D0 = H_D - np.linalg.eigvalsh(H_D)[0] * np.outer(u, u)
    assert PR.agreement_chi2(T_F, H_F, T_F @ se3_exp(0.05 * u), H_D0) < 1e-9 * (u @ H_F @ u)
    # in general: the limit of the full-rank distance as the depth's information there goes to 0
    d2 = 0.05 * (u + rng.normal(0, 1, 6))
    H_eps = H_D0 + 1e-9 * np.outer(u, u)
    ref2 = d2 @ np.linalg.solve(np.linalg.inv(H_F) + np.linalg.inv(H_eps), d2)
    assert np.isclose(PR.agreement_chi2(T_F, H_F, T_F @ se3_exp(d2), H_D0), ref2, rtol=1e-5)


# ------------------------------------------------------------------------------- the estimator
def _model_pair(rng, n_feat: int = 80, kappa: float = 0.5, common_px: float = PR.VerifyConfig().common_px):
    """A keyframe pair drawn from the noise model itself: depth images of a room corner with
    Kinect-like noise; features at random pixels of i with noisy pixel and depth, seen in j with
    pixel noise and a shift common to all of them."""
    T_true, planes, src, T_WCi = _dense_setup(rng, noisy=True)
    d_i = _depth_of_planes(SCENE, T_WCi)  # noise-free, for the features' true points
    uv = np.column_stack([rng.uniform(20, W - 20, 4 * n_feat), rng.uniform(20, H - 20, 4 * n_feat)])
    z = d_i[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)]
    uv, z = uv[np.isfinite(z)], z[np.isfinite(z)]
    m = np.stack([(uv[:, 0] - CX) / F, (uv[:, 1] - CY) / F, np.ones(len(uv))], axis=1)
    # exact depth at the sub-pixel position: intersect the ray with the plane seen at that pixel
    z_exact = []
    for mk, zk in zip(m, z):
        X_W = T_WCi[:3, :3] @ (mk * zk) + T_WCi[:3, 3]
        n, dd = min(SCENE, key=lambda pl: abs(pl[0] @ X_W - pl[1]))
        z_exact.append((dd - n @ T_WCi[:3, 3]) / (n @ (T_WCi[:3, :3] @ mk)))
    X = m * np.array(z_exact)[:, None]
    Tinv = se3_inv(T_true)
    p = X @ Tinv[:3, :3].T + Tinv[:3, 3]
    uv_j = np.column_stack([F * p[:, 0] / p[:, 2] + CX, F * p[:, 1] / p[:, 2] + CY])
    keep = (p[:, 2] > 0.5) & np.all((uv_j > 5) & (uv_j < [W - 5, H - 5]), axis=1)
    uv, X, uv_j = uv[keep][:n_feat], X[keep][:n_feat], uv_j[keep][:n_feat]
    k = len(uv)
    s_i, s_j = 1.2 ** rng.integers(0, 4, k), 1.2 ** rng.integers(0, 4, k)
    sz = NOISE.sigma(X[:, 2])
    uv_i_m = uv + kappa * s_i[:, None] * rng.normal(size=(k, 2))
    z_m = X[:, 2] + sz * rng.normal(size=k)
    uv_j_m = uv_j + kappa * s_j[:, None] * rng.normal(size=(k, 2)) + common_px * rng.normal(size=2)
    # the model's inputs: the true pixel is unknown, the back-projection uses the measured one
    fm = PR.FeatureMatches.from_keypoints(uv_i_m, z_m, s_i, NOISE.sigma(z_m), K, uv_j_m, s_j, K)
    return T_true, fm, planes, src


@pytest.mark.slow
def test_joint_refinement_is_consistent_on_data_drawn_from_its_model():
    """Features alone (F), depth alone (D) and both (J), started 1 cm / 10 mrad off: the mean NEES
    of each over 40 pairs is inside the chi-square interval of 6 x 40 dof (99.9%), and the joint
    estimate is far more precise than the features alone. (The features' common shift is drawn from its prior.)"""
    rng = np.random.default_rng(8)
    cfg = PR.VerifyConfig()
    nees = {"F": [], "D": [], "J": []}
    tr = {"F": [], "D": [], "J": []}
    n = 40
    for _ in range(n):
        T_true, fm, planes, src = _model_pair(rng)
        T0 = T_true @ se3_exp(np.r_[rng.normal(0, 0.01, 3), rng.normal(0, 0.01, 3)])
        res = {"F": PR.refine(T0, fm, None, None, cfg), "D": PR.refine(T0, None, src, planes, cfg),
               "J": PR.refine(T0, fm, src, planes, cfg)}
        for k, r in res.items():
            if r.cov is None:  # the depth alone may leave directions free (then it says so)
                assert k == "D" and np.linalg.matrix_rank(r.H, tol=1e-6 * np.abs(r.H).max()) < 6
                continue
            e = se3_log(se3_inv(T_true) @ r.T)
            nees[k].append(e @ r.H @ e)
            tr[k].append(np.trace(r.cov))
    for k, v in nees.items():
        m = len(v)
        assert m >= 0.7 * n, (k, m)
        lo, hi = chi2.ppf([0.0005, 0.9995], 6 * m) / m
        assert lo < np.mean(v) < hi, (k, np.mean(v), (lo, hi))
    # the depth makes the joint estimate far more precise than the features alone; against the depth
    # alone it is not (median trace 6.1e-7 vs 5.7e-7 here: the joint problem estimates its own
    # residual-variance factors and the features' common shift), which the next session should settle
    assert np.median(tr["J"]) < 0.1 * np.median(tr["F"])


# ------------------------------------------------------------------------------- against the simulator
@pytest.mark.slow
def test_loop_closure_nees_over_many_rendered_pairs():
    """Rendered keyframe pairs in four worlds x five revisit geometries (revisits, a wall alone in
    view, far depth, small overlap, wide baselines; tools/bench/loop_closure_nees.py), keyframe roll/pitch with
    the filter's error: over the accepted closures, the mean NEES (4 dof) lies in the 99.9%
    chi-square interval for their number (a covariance off by a factor 2 either way is far
    outside it), at most 3% lie beyond the 99% bound (1% expected), and none is a gross error."""
    from tools.bench.loop_closure_nees import GROSS_M, GROSS_RAD, closure_error, make_cases

    cases = make_cases(96, seed=11)
    nees, gross, kinds = [], 0, set()
    for c in cases:
        lc = PR.closure_from_pair(c.kf_i, PR.keyframe_features(c.kf_i), c.kf_j, PR.keyframe_features(c.kf_j), 1)
        if lc is None:
            continue
        e, v = closure_error(lc, c.truth4)
        nees.append(v)
        kinds.add(c.kind)
        gross += bool(np.linalg.norm(e[:3]) > GROSS_M or abs(e[3]) > GROSS_RAD)
    n = len(nees)
    assert n >= 50 and kinds == {"revisit", "wall", "far", "overlap", "wide"}, (n, kinds)
    lo, hi = chi2.ppf([0.0005, 0.9995], 4 * n) / n
    assert lo < np.mean(nees) < hi, (np.mean(nees), lo, hi, n)
    assert np.mean(np.array(nees) > chi2.ppf(0.99, 4)) <= 0.03, sorted(nees)[-5:]
    assert gross == 0


def test_plane_fit_covariance_factor_for_correlated_depth_errors():
    """A wall 1.5 m away seen obliquely, depth noise of the model's sigma per pixel: independent
    (as rendered) or correlated over 5 x 5 pixels (as a Kinect's). The planes' centre inverse
    depths against the true plane, normalised by the reported covariance: mean square 1
    (chi-square interval of the count, 99.9%) for independent errors, where the factor is ~1;
    for correlated errors the factor is large, and without it the covariance is too small by it.
    For correlated errors the factor is a lower bound (DensePlanes.from_depth): the mean square
    left is about 2 (measured 2.1), bounded here at 3 (without the factor: about 14)."""
    import cv2
    from scipy.stats import chi2

    rng = np.random.default_rng(3)
    n_W, d_W = np.array([0.3, 0.0, 1.0]) / np.linalg.norm([0.3, 0.0, 1.0]), 1.5  # plane n^T X = d in C
    vv, uu = np.mgrid[0:H, 0:W].astype(float)
    m = np.stack([(uu - CX) / F, (vv - CY) / F, np.ones_like(uu)], axis=-1)
    z_true = d_W / (m @ n_W)
    sig = NOISE.sigma(z_true)
    for correlated in (False, True):
        e2, factors = [], []
        for _ in range(3):
            g = rng.normal(size=(H, W))
            if correlated:
                g = cv2.blur(g, (5, 5), borderType=cv2.BORDER_REFLECT) * 5.0  # unit variance, 5 x 5 correlated
            pl = PR.DensePlanes.from_depth(z_true + sig * g, K, 7, NOISE)
            factors.append(pl.corr)
            ok = pl.ok
            c = pl.step // 2
            mc = m[c::pl.step, c::pl.step][: ok.shape[0], : ok.shape[1]][ok]
            w_true = mc @ n_W / d_W
            w_fit = np.einsum("ni,ni->n", pl.theta[ok], mc)
            var = np.einsum("ni,nij,nj->n", mc, pl.cov[ok], mc)
            e2.append((w_fit - w_true) ** 2 / var)
        e2 = np.concatenate(e2)
        lo, hi = chi2.ppf([0.0005, 0.9995], len(e2)) / len(e2)
        assert len(e2) > 1500
        if correlated:
            assert min(factors) > 3.0, factors
            assert 1.0 < e2.mean() < 3.0 and e2.mean() * np.mean(factors) > 6.0, (e2.mean(), factors)
        else:
            assert max(factors) < 1.1, factors
            assert lo < e2.mean() < hi, (e2.mean(), factors)

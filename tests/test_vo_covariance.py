"""The VO covariance's real-camera terms (issue 10 item 3), each against an independent construction.

- the cluster-robust covariance (``VoConfig.cov_cluster_cols/rows``, frontend/vo/refine.py): a
  Monte Carlo of the refinement on synthetic points whose pixel errors are partly shared by the
  features of one image cell: the pose errors' sample variances match the average
  cluster-robust covariance, while the model covariance (independent features) is several times
  too small on some axes; with independent errors both agree;
- the per-image error terms (``image_rate_sigma_s``, ``image_sigma_trans_rel`` with
  ``image_sigma_rot/_trans``, :func:`frontend.vo.odometry.image_error_cov`): a Monte Carlo of two
  camera poses, each perturbed by its own image's error, reproduces ``F_C + Ad F_K Ad^T``; the
  calibration's vectorised model (tools/bench/vo_real.py) is the same function;
- on the real Kinect fixture (tests/data/tum_fr1_rpy_mini): the cluster-robust covariance is
  several times the model covariance (the real tracking errors are shared within image regions,
  unlike the simulator's independent noise), and without it the profile's covariance is
  overconfident (mean NEES above the chi-square interval the profile meets).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import msgspec
import numpy as np
import pytest
from scipy.stats import chi2

from shared.config import CameraConfig
from shared.geometry import se3_exp, se3_inv, se3_log
from conftest import synthetic_scene
from frontend.vo.keyframe import back_project
from frontend.vo.odometry import KeyframeVO, image_cov, image_error_cov
from frontend.vo.refine import cluster_cells, refine_pose
from frontend.vo_config import VoConfig, kinect_profile
from tools import vo as V
from tools.bench.vo_real import covariance_model

cv2.setNumThreads(1)
FIXTURE = Path(__file__).parent / "data" / "tum_fr1_rpy_mini"


def _monte_carlo(rng, shared_px: float, trials: int, cfg: VoConfig):
    """Pose errors, cluster-robust and model covariances of ``refine_pose`` on synthetic scenes:
    200 points, pixel noise 0.25 px per feature plus, per cell of an 8 x 6 grid, an offset of
    ``shared_px`` (per axis) common to the cell's features; Kinect-like depth noise."""
    K = CameraConfig().K
    cfg_model = msgspec.structs.replace(cfg, cov_cluster_cols=0, cov_cluster_rows=0)
    E, C_cl, C_model, used = [], [], [], []
    for _ in range(trials):
        n = 200
        sc = synthetic_scene(rng, K, n, (1.0, 4.0), 0.05)
        T, P_meas, S, p, uv = sc["T"], sc["P_meas"], sc["S"], sc["p"], sc["uv"]
        cells = cluster_cells(uv, 8, 6, 640, 480)
        offset = rng.normal(0, shared_px, (48, 2))
        uv_meas = uv + rng.normal(0, 0.25, uv.shape) + offset[cells]
        szc = 0.0012 + 0.0019 * (p[:, 2] - 0.4) ** 2
        zc = p[:, 2] + rng.normal(0, 1, n) * szc
        T0 = T @ se3_exp(rng.normal(0, 0.005, 6))
        args = (P_meas, S, uv_meas, np.full(n, 0.25), K)
        res = refine_pose(T0, *args, cfg, zc, szc, image_wh=(640, 480))
        res_m = refine_pose(T0, *args, cfg_model, zc, szc, image_wh=(640, 480))
        assert np.allclose(res.T_CrC, res_m.T_CrC)  # the option changes the covariance only
        E.append(se3_log(se3_inv(T) @ res.T_CrC))
        C_cl.append(res.cov)
        C_model.append(res_m.cov)
        used.append(res.n_clusters)
    return np.array(E), np.array(C_cl), np.array(C_model), np.array(used)


def _rel(A, B) -> float:
    return float(np.linalg.norm(A - B) / np.linalg.norm(B))


def test_cluster_covariance_follows_errors_shared_within_cells():
    """Shared 0.3 px offsets per cell (on 0.25 px independent noise), 300 trials: the average
    cluster-robust covariance matches the pose errors' sample covariance on every axis within
    [0.6, 1.5] (sampling error of a variance from 300 errors ~ 8%; measured 0.7-1.1), while the
    model covariance (independent features) is less than half of it on some axis (measured 0.27
    on the yaw and optical-axis translation), and its mean NEES is far above the cluster-robust
    one's. (A 6 x 6 covariance estimated from ~44 cells is itself noisy, which lifts the mean
    NEES above 6 even when its average is right: measured 9.1 here, 8.4 without shared errors.)"""
    rng = np.random.default_rng(7)
    cfg = VoConfig(cov_cluster_cols=8, cov_cluster_rows=6, cov_inflation=1.0)
    E, C_cl, C_model, used = _monte_carlo(rng, 0.3, 300, cfg)
    assert np.all(used >= 30)  # the cluster-robust covariance was used in every trial (>= 12 cells)
    var_mc = np.diag(np.cov(E.T))
    ratio = np.diag(C_cl.mean(0)) / var_mc
    ratio_m = np.diag(C_model.mean(0)) / var_mc
    assert np.all((ratio > 0.6) & (ratio < 1.5)), ratio
    assert ratio_m.min() < 0.45, ratio_m
    q_cl = np.einsum("ni,ni->n", E, np.linalg.solve(C_cl, E[..., None])[..., 0])
    q_m = np.einsum("ni,ni->n", E, np.linalg.solve(C_model, E[..., None])[..., 0])
    assert q_m.mean() > 15.0 and q_cl.mean() < 0.65 * q_m.mean(), (q_cl.mean(), q_m.mean())


def test_cluster_covariance_equals_the_model_for_independent_errors():
    """No shared part: the cluster-robust covariance averages to the model covariance (within
    12%; measured 5%) and both match the Monte Carlo variances on every axis within [0.7, 1.4]."""
    rng = np.random.default_rng(8)
    cfg = VoConfig(cov_cluster_cols=8, cov_cluster_rows=6, cov_inflation=1.0)
    E, C_cl, C_model, _ = _monte_carlo(rng, 0.0, 200, cfg)
    assert _rel(C_cl.mean(0), C_model.mean(0)) < 0.12
    var_mc = np.diag(np.cov(E.T))
    for C in (C_cl, C_model):
        r = np.diag(C.mean(0)) / var_mc
        assert np.all((r > 0.7) & (r < 1.4)), r


def test_cluster_covariance_needs_enough_cells():
    """Features in fewer than 12 cells (all in one corner): the model covariance is kept."""
    rng = np.random.default_rng(9)
    K = CameraConfig().K
    n = 120
    uv_r = np.stack([rng.uniform(20, 150, n), rng.uniform(20, 150, n)], 1)  # 2 x 2 cells
    P, S = back_project(uv_r, rng.uniform(1, 3, n), np.zeros(n), np.full(n, 0.002), K)
    uv = uv_r + rng.normal(0, 0.25, uv_r.shape)
    cfg = VoConfig(cov_cluster_cols=8, cov_cluster_rows=6, cov_inflation=1.0)
    res = refine_pose(np.eye(4), P, S, uv, np.full(n, 0.25), K, cfg, image_wh=(640, 480))
    ref = refine_pose(np.eye(4), P, S, uv, np.full(n, 0.25), K, VoConfig(cov_inflation=1.0), image_wh=(640, 480))
    assert res.n_clusters == 0 and np.allclose(res.cov, ref.cov)


def test_image_error_cov_is_the_first_order_error_of_two_noisy_images():
    """T_KC from two camera poses, each perturbed by its own image's error drawn with the model's
    sigmas for that image's depth and rate (current: 1.8 m, 2.5 rad/s; keyframe: 0.9 m, 0.4
    rad/s): the Monte Carlo covariance of Log(T_true^-1 T_noisy) matches image_error_cov."""
    cfg = VoConfig(image_sigma_rot=0.002, image_sigma_trans=0.001, image_rate_sigma_s=0.004,
                   image_sigma_trans_rel=0.006)
    T = se3_exp(np.array([0.12, -0.2, 0.07, 0.2, 0.1, -0.15]))
    zc, wc, zk, wk = 1.8, 2.5, 0.9, 0.4
    got = image_error_cov(cfg, T, zc, wc, zk, wk)
    # the sigmas written out independently of image_cov
    sig_c = np.r_[[np.hypot(0.002, 0.004 * wc)] * 3, [np.hypot(0.001, 0.006 * zc)] * 3]
    sig_k = np.r_[[np.hypot(0.002, 0.004 * wk)] * 3, [np.hypot(0.001, 0.006 * zk)] * 3]
    assert np.allclose(np.diag(image_cov(cfg, zc, wc)), sig_c ** 2)
    rng = np.random.default_rng(5)
    n = 6000
    # keyframe camera K' = K Exp(a), current C' = C Exp(b): T_K'C' = Exp(-a) T Exp(b)
    E = np.array([se3_log(se3_inv(T) @ (se3_exp(-sig_k * rng.normal(size=6)) @ T @ se3_exp(sig_c * rng.normal(size=6))))
                  for _ in range(n)])
    mc = np.cov(E.T)
    assert np.abs(mc - got).max() < 0.08 * np.abs(got).max()
    # the VO applies it on top of the residual covariance, with the images' own terms
    vo = KeyframeVO(CameraConfig(), cfg)
    assert np.allclose(vo._add_image_floor(T, np.eye(6) * 1e-6), np.eye(6) * 1e-6 + image_error_cov(cfg, T, 1, 0, 1, 0))
    # the calibration (tools/bench/vo_real.py) fits exactly this model
    C0 = np.eye(6) * 1e-6
    mod = covariance_model((3.0, 0.002, 0.001, 0.004, 0.006), C0[None], T[None], np.array([[zc, wc, zk, wk]]))[0]
    assert np.allclose(mod, 3.0 * C0 + got, rtol=1e-10, atol=1e-15)


def test_new_fields_default_off():
    """The simulator's ideal camera keeps the model covariance and no per-image terms."""
    cfg = VoConfig()
    assert (cfg.cov_cluster_cols, cfg.cov_cluster_rows, cfg.image_rate_sigma_s, cfg.image_sigma_trans_rel) == (0, 0, 0, 0)
    prof = kinect_profile()
    assert prof.cov_cluster_cols > 0 and prof.image_rate_sigma_s > 0 and prof.image_sigma_trans_rel > 0


# ----------------------------------------------------------------------------------------------
# real frames
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fixture_runs():
    rec = V.open_recording(FIXTURE)
    frames = list(rec.frames())
    prof = kinect_profile()
    no_cluster = msgspec.structs.replace(prof, cov_cluster_cols=0, cov_cluster_rows=0)
    return rec, V.run_relnav(frames, rec.camera, prof), V.run_relnav(frames, rec.camera, no_cluster)


def test_real_tracking_errors_are_shared_within_image_regions(fixture_runs):
    """On the real frames the cluster-robust covariance is more than twice the model covariance
    for most estimates (for independent errors the two agree to 12%, test above): Kinect
    tracking errors are shared by neighbouring features."""
    _, recs, recs_m = fixture_runs
    ok = [(a, b) for a, b in zip(recs, recs_m) if a.status == "ok" and b.status == "ok"]
    assert len(ok) == 15
    assert all(a.info["n_clusters"] >= 12 for a, _ in ok)
    ratio = np.array([np.trace(a.cov[3:, 3:] - _floor(a)[3:, 3:]) / np.trace(b.cov[3:, 3:] - _floor(b)[3:, 3:])
                      for a, b in ok])
    assert np.median(ratio) > 2.0, ratio


def _floor(r):
    z_c, w_c, z_k, w_k = r.info["image_terms"]
    return image_error_cov(kinect_profile(), r.T_KC, z_c, w_c, z_k, w_k)


def test_profile_without_the_cluster_covariance_is_overconfident(fixture_runs):
    """The profile's constants were fitted with the cluster-robust covariance (on fr1_rpy's first
    half, not on the fixture); its mean NEES on the fixture lies in the 99% interval of the mean
    of 15 6-dof NEES, and with the model covariance in its place (same constants) it lies above."""
    rec, recs, recs_m = fixture_runs
    truth = V.shift_truth(rec.truth, V.FR1_RPY_TRUTH_OFFSET_S)
    q = V.frame_errors(recs, truth)["nees"]
    q_m = V.frame_errors(recs_m, truth)["nees"]
    n = q.size
    lo, hi = chi2.ppf([0.005, 0.995], 6 * n) / n
    assert lo < q.mean() < hi, (q.mean(), lo, hi)
    assert q_m.mean() > hi, (q_m.mean(), hi)
    # and no single estimate is beyond the 6-dof 99.9% quantile
    assert q.max() < chi2.ppf(0.999, 6)

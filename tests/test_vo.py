"""Keyframe RGB-D VO: known motions between rendered frames, covariance honesty, keyframe policy.

Truth comes from the simulator's renderer (tools.sim.render): every pose recovered is compared
with the pose the images were rendered at. The refinement's Jacobians are checked against finite
differences and its covariance against Monte Carlo on data drawn from its own noise model.
"""

from __future__ import annotations

import cv2
import msgspec
import numpy as np
import pytest

from conftest import synthetic_scene
from frontend.vo import KeyframeVO
from frontend.vo.refine import point_jacobians, refine_pose
from frontend.vo_config import VoConfig
from shared.config import CameraConfig, loads
from shared.geometry import R_B_OPTICAL_FORWARD, rot_y, se3, se3_exp, se3_inv, se3_log
from shared.messages import RgbdFrame
from tools.bench.vo import make_renderer, nees, pose_error, sample_pairs

cv2.setNumThreads(1)


@pytest.fixture(scope="module")
def renderer():
    return make_renderer(seed=0)


def _err(T_true, T_est):
    e = pose_error(T_true, T_est)
    return float(np.linalg.norm(e[3:])), float(np.degrees(np.linalg.norm(e[:3])))


# --------------------------------------------------------------------------------------------
# refinement maths, independent of images
# --------------------------------------------------------------------------------------------
def test_point_jacobians_match_finite_differences():
    rng = np.random.default_rng(3)
    K = CameraConfig().K
    T = se3_exp(rng.normal(0, 0.2, 6))
    P = np.array([[0.3, -0.2, 2.5], [-1.0, 0.5, 3.0], [0.1, 0.9, 1.2]])

    def predict(xi):  # [u, v, z] of P seen from C = T Exp(xi)
        Tc = T @ se3_exp(xi)
        p = (P - Tc[:3, 3]) @ Tc[:3, :3]
        return np.stack([K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2], p[:, 2]], 1)

    p0 = (P - T[:3, 3]) @ T[:3, :3]
    _, J = point_jacobians(p0, K, with_depth=True)
    h = 1e-6
    J_num = np.stack([(predict(h * np.eye(6)[i]) - predict(-h * np.eye(6)[i])) / (2 * h) for i in range(6)], axis=2)
    np.testing.assert_allclose(J, J_num, rtol=1e-5, atol=1e-4)


def test_refinement_covariance_is_consistent_on_its_own_noise_model():
    """Monte Carlo: pixel noise 0.3 px (the solver is told 0.25 and must estimate the factor),
    keyframe and current depth with the Kinect-like model. Mean NEES must be 6 +- 15%."""
    rng = np.random.default_rng(0)
    K = CameraConfig().K
    cfg = msgspec.structs.replace(VoConfig(), cov_inflation=1.0)
    values, ks = [], []
    for _ in range(150):
        n = 200
        sc = synthetic_scene(rng, K, n, (1.0, 5.0), 0.1)
        T, P_meas, S, p, uv = sc["T"], sc["P_meas"], sc["S"], sc["p"], sc["uv"]
        uv += rng.normal(0, 0.3, uv.shape)
        szc = 0.0012 + 0.0019 * (p[:, 2] - 0.4) ** 2
        zc = p[:, 2] + rng.normal(0, 1, n) * szc
        res = refine_pose(T @ se3_exp(rng.normal(0, 0.01, 6)), P_meas, S, uv, np.full(n, 0.25), K, cfg, zc, szc)
        e = se3_log(se3_inv(T) @ res.T_CrC)
        values.append(e @ np.linalg.solve(res.cov, e))
        ks.append(res.k_pixel * 0.25)
    assert 5.1 < np.mean(values) < 6.9
    assert abs(np.median(ks) - 0.3) < 0.03  # the estimated pixel noise is the true one


# --------------------------------------------------------------------------------------------
# rendered pairs
# --------------------------------------------------------------------------------------------
def test_known_motions_recovered_at_0p2m_gaps(renderer):
    """Gaps of 0.1-0.2 m and 6.7-13.3 deg, sensor noise and holes: < 1 cm and < 0.3 deg each."""
    rng = np.random.default_rng(11)
    pairs = sample_pairs(renderer, 8, 2 / 3, rng, blur=False)
    for p in pairs:
        vo = KeyframeVO(renderer.camera)
        first = vo.process_arrays(0.0, p.rgb_r, p.depth_r)
        assert first.new_keyframe and first.T_CrC is None and first.failure is None
        res = vo.process_arrays(0.1, p.rgb_c, p.depth_c)
        assert res.ok, res.failure
        dt, dr = _err(p.T_CrC, res.T_CrC)
        assert dt < 0.01 and dr < 0.3, (dt, dr)
        assert res.n_inliers >= 60
        assert res.cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(res.cov) > 0)


def test_nees_on_rendered_pairs_near_six(renderer):
    """Noise and motion blur, gaps up to 0.3 m / 20 deg: mean NEES in [3, 12], and the 6-DoF
    chi-square 99% bound (16.8) holds for most pairs."""
    rng = np.random.default_rng(21)
    values = []
    for level in (1 / 3, 2 / 3, 1.0):
        for p in sample_pairs(renderer, 6, level, rng):
            vo = KeyframeVO(renderer.camera)
            vo.process_arrays(0.0, p.rgb_r, p.depth_r)
            res = vo.process_arrays(0.1, p.rgb_c, p.depth_c)
            if res.ok:
                values.append(nees(pose_error(p.T_CrC, res.T_CrC), res.cov)[0])
    assert len(values) >= 15
    assert 3.0 <= np.mean(values) <= 12.0, np.mean(values)
    assert np.mean(np.array(values) < 16.8) >= 0.8


def test_rgbd_frame_input_gives_the_same_pose(renderer):
    """RgbdFrame carries depth in millimetres; the result matches the float-array path."""
    p = sample_pairs(renderer, 1, 1 / 3, np.random.default_rng(5), blur=False)[0]
    vo_a, vo_b = KeyframeVO(renderer.camera), KeyframeVO(renderer.camera)
    vo_a.process(RgbdFrame.from_arrays(0.0, p.rgb_r, p.depth_r))
    ra = vo_a.process(RgbdFrame.from_arrays(0.1, p.rgb_c, p.depth_c))
    vo_b.process_arrays(0.0, p.rgb_r, p.depth_r)
    rb = vo_b.process_arrays(0.1, p.rgb_c, p.depth_c)
    assert ra.ok and rb.ok and ra.t_img == 0.1
    dt, dr = _err(ra.T_CrC, rb.T_CrC)
    assert dt < 0.003 and dr < 0.05
    assert _err(p.T_CrC, ra.T_CrC)[0] < 0.01


def test_prior_gates_matches_but_never_gives_a_wrong_pose(renderer):
    p = sample_pairs(renderer, 1, 2 / 3, np.random.default_rng(8), blur=False)[0]
    # a good prior (truth perturbed by 1 cm / 0.5 deg): same accuracy
    vo = KeyframeVO(renderer.camera)
    vo.process_arrays(0.0, p.rgb_r, p.depth_r)
    prior = p.T_CrC @ se3_exp([0.005, -0.005, 0.003, 0.01, -0.005, 0.005])
    res = vo.process_arrays(0.1, p.rgb_c, p.depth_c, T_CrC_prior=prior)
    assert res.ok and res.info["path"] == "prior"
    dt, dr = _err(p.T_CrC, res.T_CrC)
    assert dt < 0.01 and dr < 0.3
    # a prior 0.6 m and 15 deg off: the gate rejects the true matches -> no estimate, not a wrong one
    vo = KeyframeVO(renderer.camera)
    vo.process_arrays(0.0, p.rgb_r, p.depth_r)
    bad = p.T_CrC @ se3_exp([0.0, 0.26, 0.0, 0.6, 0.0, 0.0])
    res = vo.process_arrays(0.1, p.rgb_c, p.depth_c, T_CrC_prior=bad)
    if res.ok:
        dt, dr = _err(p.T_CrC, res.T_CrC)
        assert dt < 0.01 and dr < 0.3
    else:
        assert res.failure in ("few_matches", "few_inliers")


# --------------------------------------------------------------------------------------------
# keyframe policy
# --------------------------------------------------------------------------------------------
def _start_pose():
    # in the room, 1.2 m up, looking north (+x) at the 4 m-away north wall with decorations
    return se3(R_B_OPTICAL_FORWARD, [0.0, -1.0, -1.2])


def test_keyframe_at_the_translation_threshold(renderer):
    """Sideways steps of 6 cm: distances 0.06 ... 0.24 keep keyframe 0; 0.30 declares a new one,
    and the next images are measured from it (truth relative to the new keyframe)."""
    rng = np.random.default_rng(1)
    T0 = _start_pose()
    vo = KeyframeVO(renderer.camera)
    poses = [T0 @ se3(np.eye(3), [0.06 * k, 0.0, 0.0]) for k in range(8)]
    results = [vo.process_arrays(0.1 * k, *renderer.render_sensor(T, rng)) for k, T in enumerate(poses)]
    assert results[0].new_keyframe
    flags = [r.new_keyframe for r in results[1:]]
    assert flags == [False, False, False, False, True, False, False], flags
    for k in range(1, 6):
        assert results[k].keyframe_seq == 0
        assert _err(se3_inv(poses[0]) @ poses[k], results[k].T_CrC)[0] < 0.01
    for k in (6, 7):  # relative to keyframe 1 = image 5
        assert results[k].keyframe_seq == 1
        assert _err(se3_inv(poses[5]) @ poses[k], results[k].T_CrC)[0] < 0.01


def test_keyframe_at_the_rotation_threshold(renderer):
    """Pan steps of 0.04 rad: 0.04 ... 0.12 keep the keyframe; 0.16 > 0.15 declares a new one."""
    rng = np.random.default_rng(2)
    T0 = _start_pose()
    vo = KeyframeVO(renderer.camera)
    poses = [T0 @ se3(rot_y(0.04 * k), [0.0, 0.0, 0.0]) for k in range(5)]
    results = [vo.process_arrays(0.1 * k, *renderer.render_sensor(T, rng)) for k, T in enumerate(poses)]
    assert [r.new_keyframe for r in results] == [True, False, False, False, True]
    assert _err(se3_inv(poses[0]) @ poses[4], results[4].T_CrC)[1] < 0.3


def test_keyframe_when_tracking_gets_weak(renderer):
    """With the motion thresholds out of the way, a new keyframe comes exactly when the share of
    keyframe features still tracked drops below kf_min_overlap; the share falls as the view pans."""
    cfg = msgspec.structs.replace(VoConfig(), kf_translation=5.0, kf_rotation=3.0, kf_min_overlap=0.75)
    rng = np.random.default_rng(3)
    T0 = _start_pose()
    vo = KeyframeVO(renderer.camera, cfg)
    vo.process_arrays(0.0, *renderer.render_sensor(T0, rng))
    overlaps, flags = [], []
    for k in range(1, 7):
        res = vo.process_arrays(0.1 * k, *renderer.render_sensor(T0 @ se3(rot_y(0.06 * k), np.zeros(3)), rng))
        assert res.ok
        overlaps.append(res.info["overlap"])
        flags.append(res.new_keyframe)
        if res.new_keyframe:
            break
    assert flags[-1] and not any(flags[:-1])
    assert overlaps[-1] < 0.75 <= min(overlaps[:-1])
    assert len(flags) >= 3
    assert all(a > b for a, b in zip(overlaps, overlaps[1:]))


def test_config_loads_from_toml_and_rejects_typos():
    cfg = loads(b"kf_translation = 0.3\nkf_rotation = 0.2\n", VoConfig, source="vo.toml")
    assert cfg.kf_translation == 0.3 and cfg.kf_rotation == 0.2 and cfg.n_features == VoConfig().n_features
    with pytest.raises(ValueError, match="vo.toml"):
        loads(b"kf_translaton = 0.3\n", VoConfig, source="vo.toml")
    with pytest.raises(ValueError, match="kf_rotation"):
        loads(b"kf_rotation = -1.0\n", VoConfig, source="vo.toml")

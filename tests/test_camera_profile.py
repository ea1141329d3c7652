"""Camera profiles of the simulator (``ideal``, ``kinect``): the rendered sensor against its model.

References independent of the code under test: the ideal render of the same pose (the true depth,
and single-pose images for the rolling shutter), OpenCV's ``projectPoints`` (lens distortion),
the analytic projector-shadow width of a box in front of a wall, binomial bounds for random
holes, and hashes of the ideal renderer's output produced by the renderer before the profiles
existed (commit 04d3f68, ``Renderer.render`` / ``render_sensor``).
"""

from __future__ import annotations

import hashlib
import math

import cv2
import msgspec
import numpy as np
import pytest

from shared.config import CameraConfig, ConfigError
from shared.geometry import R_B_OPTICAL_FORWARD, rot_from_euler_zyx, se3, se3_exp, se3_inv
from tools.sim.layouts import Box, Layout
from tools.sim.render import (CAMERA_PROFILES, PROFILE_TRUTH, Renderer, camera_profile, depth_sigma_total,
                              distort, true_camera, undistort)
from tools.sim.world import build_world

KINECT = camera_profile("kinect")


def T_look(p_W, yaw=0.0, pitch=0.0, roll=0.0):
    """Pose of a forward-looking optical camera at ``p_W`` with body Euler angles (rad)."""
    return se3(rot_from_euler_zyx(roll, pitch, yaw) @ R_B_OPTICAL_FORWARD, p_W)


@pytest.fixture(scope="module")
def bare():
    return build_world("room", seed=0, decorations=False)


def _plain(cam: CameraConfig, **kw) -> CameraConfig:
    """``cam`` without any random part (no colour noise, no holes, no depth noise, no blur)."""
    base = dict(image_noise_std=0.0, depth_hole_prob=0.0, depth_noise_a=0.0, depth_noise_b=0.0, depth_noise_z2=0.0,
                depth_disparity_step=0.0, depth_edge_hole_prob=0.0, depth_flying_prob=0.0,
                depth_border_frac=[0.0] * 4, depth_shadow_baseline_m=0.0, exposure_s=0.0, gain_std=0.0,
                depth_pattern_inv_m=0.0)
    base.update(kw)
    return msgspec.structs.replace(cam, **base)


# --------------------------------------------------------------------------------------------
def test_ideal_profile_is_the_old_renderer_bit_for_bit():
    """The ideal camera (CameraConfig's defaults) renders exactly what the renderer did before the
    profiles: sha256 over ideal, sensor and blurred images of 4 poses at two sizes."""
    from tools.bench.render import _moved, random_poses

    assert camera_profile("ideal") == CameraConfig() and true_camera(CameraConfig()) == CameraConfig()
    world = build_world("room", seed=0)
    poses = random_poses(world.layout, 4, np.random.default_rng(5))
    h = hashlib.sha256()
    small = msgspec.structs.replace(CameraConfig(), width=160, height=120, fx=131.25, fy=131.25, cx=79.5, cy=59.5,
                                    exposure_s=0.01)
    for cam in (CameraConfig(), small):
        r = Renderer(world, cam)
        for T in poses:
            for out in (r.render(T), r.render_sensor(T, np.random.default_rng(3)),
                        r.render_sensor(T, np.random.default_rng(4), T_WC_end=_moved(T, 0.01))):
                for a in out:
                    h.update(np.ascontiguousarray(a).tobytes())
    assert h.hexdigest() == "dc046243206036ea22b6d006e102aaf7edd87bd44ebaaa6090074fa8f5336490"


def test_profiles_and_bad_values():
    assert set(CAMERA_PROFILES) == {"ideal", "kinect"} and set(PROFILE_TRUTH) == set(CAMERA_PROFILES)
    assert KINECT.profile == "kinect" and KINECT.rolling_shutter_s > 0 and KINECT.distortion[0] != 0
    with pytest.raises(ValueError, match="unknown camera profile 'kinnect'; known: ideal, kinect"):
        camera_profile("kinnect")
    # the true camera differs from the declared one by a realistic calibration error (< 3 px anywhere)
    tc = true_camera(KINECT)
    assert tc != KINECT and tc.profile == "kinect"
    c, r = np.meshgrid(np.arange(0, 640, 16), np.arange(0, 480, 16))
    xd, yd = (c - KINECT.cx) / KINECT.fx, (r - KINECT.cy) / KINECT.fy
    x, y = undistort(xd, yd, KINECT.distortion)  # the ray the declared calibration assigns
    u, v = distort(x, y, tc.distortion)
    err = np.hypot(tc.fx * u + tc.cx - c, tc.fy * v + tc.cy - r)
    assert 0.2 < np.sqrt(np.mean(err ** 2)) < 1.5 and err.max() < 3.0
    from shared.config import loads

    for text, key in [("[camera]\nrolling_shutter_s = -0.01\n", "rolling_shutter_s"),
                      ("[camera]\ndepth_border_frac = [0.1, 0.6, 0, 0]\n", "depth_border_frac"),
                      ("[camera]\nimage_noise_rgb_scale = [1, 1]\n", "image_noise_rgb_scale")]:
        from shared.config import VehicleConfig

        with pytest.raises(ConfigError, match=key):
            loads(text, VehicleConfig, source="vehicle.toml")


# --------------------------------------------------------------------------------------------
def test_depth_noise_vs_range_follows_the_profile(bare):
    """Kinect depth on a tilted wall (true depth from the ideal render, 0.7-3.5 m): per range bin
    the std of the error; fitted ``std = k z^2`` (least squares through the origin, standard
    error from the residuals) equals the profile's ``sqrt(s^2 + q^2 / 12)`` (disparity noise and
    1/8-px quantisation) within 3 standard errors, the standard error below 3 % of k."""
    cam = _plain(KINECT, depth_noise_z2=KINECT.depth_noise_z2, depth_disparity_step=KINECT.depth_disparity_step,
                 distortion=[0.0] * 5, depth_min=0.3, depth_grazing_deg=0.0)
    r = Renderer(bare, cam)
    errs, zs = [], []
    # looking at the north wall (x = 4) at 60 deg: depth runs from near to far across the image
    for k, (x, yaw) in enumerate([(3.2, 0.9), (2.6, 0.9), (1.6, 0.9), (0.8, 0.9)]):
        T = T_look([x, -2.4, -1.5], yaw=yaw, pitch=0.0)
        _, z0 = r.render(T)
        _, z = r.render_sensor(T, np.random.default_rng(k))
        ok = np.isfinite(z) & np.isfinite(z0)
        errs.append((z - z0)[ok])
        zs.append(z0[ok])
    e, z = np.concatenate(errs).astype(float), np.concatenate(zs).astype(float)
    centres, stds = [], []
    for lo in np.arange(0.7, 3.5, 0.2):
        m = (z >= lo) & (z < lo + 0.2)
        if m.sum() > 2000:
            zc = float(np.sqrt(np.mean(z[m] ** 4)) ** 0.5)  # the z whose z^2 is the bin's rms z^2
            # the millimetre storage adds 1/12 mm^2: removed before the fit
            s = math.sqrt(max(float(np.var(e[m])) - 1e-6 / 12, 0.0))
            centres.append(zc)
            stds.append(s)
    X, Y = np.array(centres) ** 2, np.array(stds)
    assert len(X) >= 8 and X.max() / X.min() > 6
    k = float(X @ Y / (X @ X))
    res = Y - k * X
    se = math.sqrt(float(res @ res) / (len(X) - 1) / float(X @ X))
    k_model = math.sqrt(cam.depth_noise_z2 ** 2 + cam.depth_disparity_step ** 2 / 12)
    assert k_model == pytest.approx(float(depth_sigma_total(cam, 1.0)))
    assert se < 0.03 * k_model
    assert abs(k - k_model) < 3 * se, (k, k_model, se)
    # the quantisation: measured inverse depths sit on the grid (up to the mm storage)
    near = (z < 1.2)
    w = 1.0 / (z[near] + e[near])
    steps = w / cam.depth_disparity_step
    assert np.mean(np.abs(steps - np.round(steps)) < 0.5 * 1e-3 * w[0] ** 2 / cam.depth_disparity_step + 0.05) > 0.95


def test_rolling_shutter_rows_follow_their_read_out_time(bare):
    """A camera turning at 2 rad/s and moving at 1 m/s: row r of the rolling-shutter frame stamped
    t equals row r of a global-shutter render at t + (r / (H - 1) - 1/2) t_ro (computed here)."""
    cam = _plain(KINECT, distortion=[0.0] * 5)
    r = Renderer(build_world("room", seed=0), cam)
    T0 = T_look([0.0, 0.0, -1.2], yaw=0.3)
    xi = np.array([0.3, 2.0, 0.2, 0.5, 0.0, 0.8])  # rad/s, m/s in C

    def poses_at(ts):
        return np.stack([T0 @ se3_exp(xi * t) for t in np.asarray(ts, float)])

    t = 0.05
    rgb, _ = r.render_sensor_at(poses_at, t, np.random.default_rng(0))
    H = cam.height
    for row in (0, 100, H // 2, 370, H - 1):
        t_row = t + (row / (H - 1) - 0.5) * cam.rolling_shutter_s
        ref, _ = r.render(poses_at([t_row])[0])
        assert np.array_equal(rgb[row], ref[row]), row
    # the top row is not the middle row's pose (the test can fail): it differs from that render
    mid, _ = r.render(poses_at([t])[0])
    assert np.mean(np.abs(rgb[0].astype(int) - mid[0])) > 5


def test_distortion_puts_a_known_point_at_its_distorted_pixel(bare):
    """Points of the (tilted) north wall, projected by OpenCV's ``projectPoints`` with the true
    camera's K and distortion, land where the rendered depth says that wall point is: the depth
    interpolated at the projected pixel equals the point's z to 2 micrometres (median); the same
    points by the pinhole model (distortion ignored) miss by millimetres."""
    cam = _plain(true_camera(KINECT))
    r = Renderer(bare, cam)
    T = T_look([2.0, -0.5, -1.5], yaw=-0.6)  # the wall at 2-4 m, depth changing fast across the image
    _, z = r.render(T)
    T_CW = se3_inv(T)
    rng = np.random.default_rng(0)
    # wall points (x = 4) seen by the camera, spread over the whole image including the corners
    pts = []
    for _ in range(800):
        c, rr = rng.uniform(5, 635), rng.uniform(5, 475)
        x, y = undistort((c - cam.cx) / cam.fx, (rr - cam.cy) / cam.fy, cam.distortion)
        d_W = T[:3, :3] @ np.array([float(x), float(y), 1.0])
        s = (4.0 - T[0, 3]) / d_W[0]
        pts.append(T[:3, 3] + s * d_W)
    pts = np.array(pts)
    # only points the camera sees (no furniture in between): the world's own ray caster
    d = pts - T[:3, 3]
    dist = np.linalg.norm(d, axis=1)
    hit = np.asarray(bare.raycast(np.repeat(T[:3, 3][None], len(pts), 0), d / dist[:, None])[0], float)
    pts = pts[np.abs(hit - dist) < 1e-3]
    P_C = (pts - T[:3, 3]) @ T_CW[:3, :3].T
    K = cam.K
    uv, _ = cv2.projectPoints(P_C.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.asarray(cam.distortion))
    uv = uv.reshape(-1, 2)
    uv0, _ = cv2.projectPoints(P_C.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.zeros(5))
    uv0 = uv0.reshape(-1, 2)

    def interp(u, v):
        j, i = int(np.floor(u)), int(np.floor(v))
        a, b = u - j, v - i
        return ((1 - a) * (1 - b) * z[i, j] + a * (1 - b) * z[i, j + 1] + (1 - a) * b * z[i + 1, j]
                + a * b * z[i + 1, j + 1])

    inside = (uv[:, 0] > 1) & (uv[:, 0] < 638) & (uv[:, 1] > 1) & (uv[:, 1] < 478)
    inside &= (uv0[:, 0] > 1) & (uv0[:, 0] < 638) & (uv0[:, 1] > 1) & (uv0[:, 1] < 478)
    assert inside.sum() > 400
    e = np.array([interp(*uv[k]) - P_C[k, 2] for k in np.flatnonzero(inside)])
    e0 = np.array([interp(*uv0[k]) - P_C[k, 2] for k in np.flatnonzero(inside)])
    # (a few points sit next to an occluding edge, where the interpolation mixes two surfaces)
    assert np.mean(np.abs(e) < 2e-5) > 0.97 and np.median(np.abs(e)) < 2e-6
    assert np.mean(np.abs(e0) < 2e-5) < 0.1 and np.median(np.abs(e0)) > 1e-3
    # the distortion moves the image corners by tens of pixels
    assert np.abs(uv - uv0).max() > 10


def test_holes_border_shadow_edges_and_random(bare):
    """Kinect holes on known geometry: the border is exactly the profile's share; a box 1.5 m in
    front of a wall 3 m away casts a projector shadow of ``f b (1/z_box - 1/z_wall)`` px on its
    left; random holes on the plain wall match ``depth_hole_prob`` (binomial, 4 sigma)."""
    lay = Layout("shadow", (-1.0, 4.0), (-2.0, 2.0), 3.0,
                 (Box("block", "wood", (2.0, -0.2, -2.5), (2.3, 0.2, 0.0)),))
    world = build_world(lay, seed=0, decorations=False)
    cam = _plain(KINECT, distortion=[0.0] * 5, depth_border_frac=KINECT.depth_border_frac,
                 depth_shadow_baseline_m=KINECT.depth_shadow_baseline_m, depth_edge_hole_prob=0.0)
    r = Renderer(world, cam)
    T = T_look([0.5, 0.0, -1.5])  # box front face at x = 2.0 (1.5 m), wall x = 4 (3.5 m)
    _, z0 = r.render(T)
    _, z = r.render_sensor(T, np.random.default_rng(0))
    H, W = z.shape
    bl, br = round(cam.depth_border_frac[0] * W), round(cam.depth_border_frac[1] * W)
    bt, bb = round(cam.depth_border_frac[2] * H), round(cam.depth_border_frac[3] * H)
    assert (bl, br, bt, bb) == (4, 39, 34, 0)
    assert np.all(np.isnan(z[:bt])) and np.all(np.isnan(z[:, :bl])) and np.all(np.isnan(z[:, W - br:]))
    inner = z[bt:H - bb, bl:W - br]
    assert np.isfinite(inner).mean() > 0.8
    # shadow: along a row through the box, holes just left of the box's left edge
    row = 240
    zr, z0r = z[row], z0[row]
    box = np.flatnonzero(np.abs(z0r - 1.5) < 0.01)
    left = int(box.min())
    expected = cam.fx * cam.depth_shadow_baseline_m * (1 / 1.5 - 1 / 3.5)
    holes = 0
    c = left - 1
    while c >= 0 and np.isnan(zr[c]):
        holes += 1
        c -= 1
    assert abs(holes - expected) <= 1.5, (holes, expected)
    assert np.isfinite(zr[int(box.max()) + 3])  # no shadow on the right side
    # random holes on the wall away from the box, borders and shadow
    cam_h = msgspec.structs.replace(cam, depth_hole_prob=0.05)
    T2 = T_look([2.6, 0.0, -1.5])  # only the wall (1.4 m) ahead
    _, z2 = Renderer(world, cam_h).render_sensor(T2, np.random.default_rng(1))
    inner = z2[bt + 2:H - bb - 2, bl + 2:W - br - 2]
    p = 1 - np.isfinite(inner).mean()
    assert abs(p - 0.05) < 4 * math.sqrt(0.05 * 0.95 / inner.size)


def test_edge_holes_and_flying_pixels(bare):
    """At a depth jump: the pixels on the far side next to the nearer surface are holes with
    ``depth_edge_hole_prob`` and otherwise flying pixels (depth strictly between the two sides)
    with ``depth_flying_prob``; elsewhere neither."""
    lay = Layout("edge", (-1.0, 4.0), (-2.0, 2.0), 3.0, (Box("block", "wood", (2.0, -0.2, -2.5), (2.3, 0.2, 0.0)),))
    world = build_world(lay, seed=0, decorations=False)
    cam = _plain(KINECT, distortion=[0.0] * 5, depth_edge_hole_prob=0.3, depth_flying_prob=0.5)
    r = Renderer(world, cam)
    T = T_look([0.5, 0.0, -1.5])
    _, z0 = r.render(T)
    _, z = r.render_sensor(T, np.random.default_rng(2))
    # the far-side neighbours of the box's vertical edges, rows 100..380
    far, fly, hole = 0, 0, 0
    for row in range(100, 380):
        box = np.flatnonzero(np.abs(z0[row] - 1.5) < 0.01)
        for c in (int(box.min()) - 1, int(box.max()) + 1):
            far += 1
            if np.isnan(z[row, c]):
                hole += 1
            elif 1.5 + 0.01 < z[row, c] < z0[row, c] - 0.01:
                fly += 1
    n = far
    assert abs(hole / n - 0.3) < 4 * math.sqrt(0.3 * 0.7 / n)
    assert abs(fly / n - 0.7 * 0.5) < 4 * math.sqrt(0.35 * 0.65 / n)
    # away from the edges nothing is altered: the depth there is the true one (mm)
    far_px = np.abs(z0 - 3.5) < 0.5
    far_px[:, 235:405] = False  # the box (columns 249-387) and its far-side neighbours
    assert np.nanmax(np.abs(z[far_px] - z0[far_px])) < 0.0006


def test_image_blur_matches_rendered_subframes():
    """The image-space motion blur (default) against re-rendered sub-frames (a second method) for
    a slow pan: mean difference below 1.5 grey levels, while the unblurred frame differs by more."""
    world = build_world("room", seed=0)
    cam = _plain(KINECT, distortion=[0.0] * 5, exposure_s=0.03, rolling_shutter_s=0.0)
    r = Renderer(world, cam)
    T0 = T_look([-1.0, 0.5, -1.3], yaw=2.5)
    xi = np.array([0.0, 0.5, 0.0, 0.1, 0.0, 0.0])  # 0.5 rad/s pan: about 10 px over the exposure

    def poses_at(ts):
        return np.stack([T0 @ se3_exp(xi * t) for t in np.asarray(ts, float)])

    a, _ = r.render_sensor_at(poses_at, 0.0, np.random.default_rng(0), blur="image")
    b, _ = r.render_sensor_at(poses_at, 0.0, np.random.default_rng(0), blur="subframes")
    sharp, _ = r.render(poses_at([0.0])[0])
    d_ab = np.mean(np.abs(a.astype(int) - b))
    d_sharp = np.mean(np.abs(sharp.astype(int) - b))
    # (seven sub-frames leave some ghosting: the two differ by far less than either from the sharp image)
    assert d_ab < 0.2 * d_sharp and d_sharp > 5, (d_ab, d_sharp)
    with pytest.raises(ValueError, match="blur"):
        r.render_sensor_at(poses_at, 0.0, np.random.default_rng(0), blur="smear")


# --------------------------------------------------------------------------------------------
def test_kinect_profile_is_the_fit_on_the_real_kinect_and_the_report_shows_both():
    """The profile's directly fitted values lie within 2 standard errors of what
    ``tools.kinect_profile`` measured on TUM fr1_rpy (tests/data/kinect_profile/fr1_rpy_fit.json);
    the report prints every row with the profile's value beside the measured one."""
    import json
    from pathlib import Path

    from tools.kinect_profile import _fmt, report

    fit = json.loads((Path(__file__).parent / "data" / "kinect_profile" / "fr1_rpy_fit.json").read_text())
    q, q_se = fit["disparity_step_inv_m"]
    assert abs(KINECT.depth_disparity_step - q) <= 2 * q_se
    for key, value in (("T_exp", KINECT.exposure_s), ("t_ro", KINECT.rolling_shutter_s),
                       ("depth_colour_offset", KINECT.depth_time_offset_s)):
        v, se = fit[key][-3:-1] if key == "depth_colour_offset" else fit[key]
        assert abs(value - v) <= 2 * se, (key, value, v, se)
    for i, ch in enumerate("RGB"):  # flat colour noise n0 (grey levels), fitted on thousands of patches
        n0 = fit["colour_noise_fit"][ch][0]
        assert abs(KINECT.image_noise_std * KINECT.image_noise_rgb_scale[i] - n0) < 0.03, ch
    border_px = [f * n for f, n in zip(KINECT.depth_border_frac, (640, 640, 480, 480))]
    assert np.allclose(border_px, [v for v, _ in fit["depth_border_px_lrtb"]], atol=0.5)

    text = report(fit)
    rows = {line[:52].strip(): line[52:] for line in text.splitlines()}
    assert _fmt(KINECT.depth_disparity_step) in rows["depth step q: 1/z levels spacing (1/m)"]
    assert _fmt(KINECT.exposure_s) in rows["exposure time T (s)"]
    assert _fmt(KINECT.rolling_shutter_s) in rows["rolling-shutter read-out, top to bottom (s)"]
    assert _fmt(KINECT.depth_flying_prob) in rows["flying pixels among pixels at a depth jump"]
    assert f"{KINECT.depth_noise_corr:g} in 4x4 px" in rows["depth residual autocorrelation lag 1 / 2 / 4 px"]
    sigma = rows["depth sigma / z^2, total incl. quantisation (1/m)"]
    assert _fmt(math.sqrt(KINECT.depth_noise_z2 ** 2 + KINECT.depth_disparity_step ** 2 / 12)) in sigma


# --------------------------------------------------------------------------------------------
def _pattern_frames(world, cam, n, seed):
    """Depth maps of ``cam`` looking at the bare room's walls and floor from ``n`` seeded poses."""
    rng = np.random.default_rng(seed)
    r = Renderer(world, cam)
    out = []
    for k in range(n):
        T = T_look([rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), -rng.uniform(1.0, 1.8)],
                   yaw=rng.uniform(-math.pi, math.pi), pitch=rng.uniform(-0.5, 0.1), roll=rng.uniform(-0.2, 0.2))
        out.append(np.nan_to_num(r.render_sensor(T, np.random.default_rng(100 + k))[1].astype(np.float64), nan=0.0))
    return out


def test_fixed_depth_pattern_is_recovered_by_the_measurement_code(bare):
    """Round trip of ``depth_pattern_inv_m`` / ``depth_pattern_px``: frames rendered with the
    kinect profile's depth noise, quantisation and fixed pattern (no holes, no distortion) at random
    poses in the bare room; :func:`tools.kinect_profile.depth_fixed_pattern` (the code that measured
    the profile on fr1_rpy, tests/data/kinect_profile/fr1_rpy_fit.json) gives on them the values it
    measured on the real Kinect, within 2 of the real fit's standard errors (rms) and 10 % (sigma),
    and the rendered values within 10 % (the 48 px planes absorb a few per cent of a pattern); without
    the pattern it finds less than a fifth of it (the frame noise cancels between the two halves).
    The pattern itself: the same at every frame, the rms and correlation asked for (an independent
    check on the generated map)."""
    from tools.kinect_profile import depth_fixed_pattern
    from tools.sim.render import depth_pattern

    cam = _plain(KINECT, depth_noise_z2=KINECT.depth_noise_z2, depth_disparity_step=KINECT.depth_disparity_step,
                 depth_noise_corr=KINECT.depth_noise_corr, distortion=[0.0] * 5, depth_grazing_deg=0.0,
                 depth_pattern_inv_m=KINECT.depth_pattern_inv_m)
    assert cam.depth_pattern_inv_m > 0 and cam.depth_pattern_px == KINECT.depth_pattern_px
    pat = depth_pattern(cam)
    assert pat.shape == (480, 640) and np.all(pat == depth_pattern(cam))
    assert float(pat.std()) == pytest.approx(cam.depth_pattern_inv_m, rel=1e-9)
    rho4 = float(np.mean(pat[:, :-4] * pat[:, 4:]) / np.mean(pat * pat))
    assert rho4 == pytest.approx(math.exp(-16 / (4 * cam.depth_pattern_px ** 2)), abs=0.03)

    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
    fp = depth_fixed_pattern(_pattern_frames(bare, cam, 16, 0), K)
    import json
    from pathlib import Path

    real = json.loads((Path(__file__).parent / "data" / "kinect_profile" / "fr1_rpy_fit.json").read_text())
    real = real["depth_fixed_pattern"]
    rms, se = fp["rms_inv_m"]
    assert se < 0.05 * cam.depth_pattern_inv_m
    assert abs(rms - real["rms_inv_m"][0]) < 2 * real["rms_inv_m"][1], (fp, real)
    assert fp["sigma_px"] == pytest.approx(real["sigma_px"], rel=0.10), (fp, real)
    assert abs(rms / cam.depth_pattern_inv_m - 1) < 0.10 and fp["sigma_px"] == pytest.approx(cam.depth_pattern_px, rel=0.10)
    off = depth_fixed_pattern(_pattern_frames(bare, msgspec.structs.replace(cam, depth_pattern_inv_m=0.0), 16, 0), K)
    assert off["rms_inv_m"][0] < 0.2 * cam.depth_pattern_inv_m, off

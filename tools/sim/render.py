"""RGB-D camera rendering of a :class:`tools.sim.world.World` by ray casting.

Camera model: pinhole with the intrinsics of a :class:`shared.config.CameraConfig`; pixel
``(col c, row r)`` looks along ``d_C = [(c - cx) / fx, (r - cy) / fy, 1]`` in the OpenCV optical
frame C (x right, y down, z forward). A pose ``T_WC`` (4x4, C in W NED) maps it to W. Because
``d_C`` has unit z, the ray parameter of the hit is the z-depth.

Shading: texture albedo (bilinear, mip level chosen from the pixel footprint on the surface)
times Lambertian lighting from two fixed directional lights, an ambient term and a ceiling point
light (no shadows). Lighting depends only on the surface point, not on the viewer, so brightness
is constant across views (what a VO assumes).

Sensor model (:meth:`Renderer.render_sensor`):
- colour: additive Gaussian noise of ``image_noise_std`` grey levels per channel, rounded and
  clipped to uint8; motion blur when ``exposure_s > 0`` and an end pose is given (the average of
  sub-frames spread over the exposure, poses interpolated on SE(3));
- depth (Kinect-like): ``z + sigma(z) * N(0, 1)`` with ``sigma(z) = a + b (z - 0.4)^2``
  (``depth_noise_a``, ``depth_noise_b``), quantised to millimetres; NaN for random holes
  (``depth_hole_prob``), grazing returns (the ray within ``GRAZING_DEG`` of the surface plane,
  i.e. an incidence angle above ``90 - GRAZING_DEG`` degrees), and measured values outside
  ``[depth_min, depth_max]``. Depth of a blurred frame comes from the mid-exposure pose.

Speed: the per-pixel work (ray set-up, plane refinement, texture lookup, shading, noise) is a
numba loop; ray casting is Embree via Open3D (``World.scene``), for the pixels whose rays may meet
an object inside the room, while the others are intersected analytically with the room's shell
(see :class:`Renderer`). About 30 frames/s at 640 x 480 on one core; ``python -m tools.bench.render``.
Gaussian noise is drawn through a 16-bit inverse-CDF table (:data:`NORMAL_TABLE`).
A ``Renderer`` reuses internal buffers: use one per thread.
"""

from __future__ import annotations

import numba
import numpy as np
import open3d as o3d

from shared.config import CameraConfig
from shared.geometry import se3_exp, se3_inv, se3_log
from tools.sim.world import World

__all__ = ["Renderer", "pixel_rays", "ray_maps", "distort", "undistort", "project", "depth_sigma", "depth_sigma_total",
           "object_mask", "object_rects", "depth_pattern", "GRAZING_DEG", "LIGHTS_W", "MAX_BLUR_SUBFRAMES", "CAMERA_PROFILES",
           "PROFILE_TRUTH", "profile_names", "camera_profile", "true_camera"]

#: Returns whose ray makes less than this angle with the surface plane are depth holes (deg).
GRAZING_DEG = 12.0
#: Directional lights: (direction of travel of the light in W, intensity); plus ambient below.
LIGHTS_W = ((np.array([0.3, 0.2, 1.0]), 0.35), (np.array([-0.6, 0.8, 0.3]), 0.2))
AMBIENT = 0.6
#: Point light below the ceiling centre: intensity at 1 m, and its height below the ceiling (m).
POINT_LIGHT = (0.2, 0.4)
#: Motion blur: most sub-frames averaged, and the image motion (px) between sub-frames aimed for.
MAX_BLUR_SUBFRAMES = 7
BLUR_STEP_PX = 2.5


def _normal_table() -> np.ndarray:
    """Standard normal quantiles at the 65536 mid-points ``(k + 0.5) / 65536``, rescaled to unit variance.

    ``table[rng.integers(0, 65536)]`` is a standard normal draw with 16-bit resolution (tails cut
    at 4.3 sigma), ten times cheaper than ``rng.standard_normal`` and ample for pixel noise.
    """
    from scipy.special import ndtri

    q = ndtri((np.arange(65536) + 0.5) / 65536.0)
    return (q / q.std()).astype(np.float32)


NORMAL_TABLE = _normal_table()


# --------------------------------------------------------------------------------------------
# Camera profiles
# --------------------------------------------------------------------------------------------
#: Named camera profiles: the CameraConfig fields each one sets (the DECLARED camera, what
#: vehicle.toml says). ``ideal`` is CameraConfig's defaults (the renderer of earlier versions,
#: bit for bit). ``kinect`` is a Microsoft Kinect v1 as measured on TUM RGB-D freiburg1_rpy by
#: ``python -m tools.kinect_profile DATA`` (the value each field comes from is in the comment).
CAMERA_PROFILES: dict[str, dict] = {
    "ideal": {},
    "kinect": {
        # TUM's published calibration of the fr1 colour camera (640 x 480)
        "fx": 517.3, "fy": 516.5, "cx": 318.6, "cy": 255.3,
        "distortion": [0.2624, -0.9531, -0.0054, 0.0026, 1.1633],
        # depth: 1/z quantised in steps of q = 2.873e-3 1/m (measured 2.8728e-3 +- 5e-7; = 1/(8 f b),
        # f b = 43.5 px m: 580 px x 7.5 cm at 1/8 px); noise in 1/z, spatially correlated (4 x 4 px:
        # plane-fit residuals correlate 0.47 / 0.27 at 1 / 2 px), sigma(1/z) = 1.2e-3 1/m: the value
        # for which the same patch estimator on rendered frames gives the measured sigma / z^2 =
        # 1.22e-3 (the plane fit absorbs part of a correlated error)
        "depth_noise_a": 0.0, "depth_noise_b": 0.0,
        "depth_noise_z2": 1.2e-3, "depth_disparity_step": 2.873e-3, "depth_noise_corr": 1.0,
        # a fixed inverse-depth pattern (the low-frequency depth distortion, the same at a pixel in
        # every frame): measured rms 6.0e-4 +- 0.4e-4 1/m (120 frames; 6.2e-4 on all 362), correlation
        # 0.51 at 4 px (Gaussian sigma 2.45 px); the 48 px plane fits absorb 5 % of a pattern, so
        # rendered with 6.3e-4 and 2.57 px, for which the same estimator on rendered frames gives
        # the measured values (tests/test_camera_profile.py)
        "depth_pattern_inv_m": 6.3e-4, "depth_pattern_px": 2.57,
        # nearest return: the Kinect's 0.5 m (the recording has nothing nearer than 0.63 m);
        # farthest reported 9.8 m
        "depth_min": 0.5, "depth_max": 9.8,
        # holes: 2-4 % inside valid surfaces at any range, a registration border (left 4 px,
        # right 39 px, top 34 px, bottom 0 of 640 x 480), the projector's shadow (7.5 cm), the
        # far side of depth jumps (holes 0.35 / flying pixels 0.14 at 1 px: 0.3 / 0.07 here give
        # those on rendered frames), grazing beyond 85 deg
        "depth_hole_prob": 0.02, "depth_border_frac": [4 / 640, 39 / 640, 34 / 480, 0.0],
        "depth_shadow_baseline_m": 0.075, "depth_edge_hole_prob": 0.3, "depth_flying_prob": 0.07,
        "depth_grazing_deg": 5.0,
        # colour: noise 1.58 / 1.52 / 2.66 grey levels (R / G / B), flat in brightness
        "image_noise_std": 1.55, "image_noise_rgb_scale": [1.02, 0.98, 1.72],
        # exposure 33 ms (box), rolling shutter 27 ms top to bottom, depth 11 ms before the colour
        "exposure_s": 0.033, "rolling_shutter_s": 0.027, "depth_time_offset_s": -0.011,
        # auto-exposure: log gain std 0.18, time constant 2 s (frame-to-frame log step std 0.046)
        "gain_std": 0.18, "gain_tau_s": 2.0,
    },
}

#: The TRUE calibration of each profile relative to its declared one (a realistic calibration
#: error, about 0.5 px RMS over the image): focal lengths scaled, principal point shifted (px at
#: 640 x 480, scaled with the image), distortion coefficients added.
PROFILE_TRUTH: dict[str, dict] = {
    "ideal": {},
    "kinect": {"f_scale": 1.001, "c_shift_px": [0.3, -0.3],
               "distortion_delta": [-0.008, 0.03, 0.0005, -0.0004, -0.04]},
}


def profile_names() -> list[str]:
    return list(CAMERA_PROFILES)


def camera_profile(name: str, base: CameraConfig | None = None) -> CameraConfig:
    """The declared camera of profile ``name``: ``base`` (default: CameraConfig's defaults) with
    the profile's fields and ``profile = name``. Raises ValueError naming the known profiles."""
    if name not in CAMERA_PROFILES:
        raise ValueError(f"unknown camera profile {name!r}; known: {', '.join(CAMERA_PROFILES)}")
    import msgspec

    base = base if base is not None else CameraConfig()
    return msgspec.structs.replace(base, profile=name, **CAMERA_PROFILES[name])


def true_camera(declared: CameraConfig) -> CameraConfig:
    """The camera the simulator renders with: the declared one with its profile's calibration
    error (:data:`PROFILE_TRUTH`) applied. The ideal profile's true camera is the declared one."""
    import msgspec

    t = PROFILE_TRUTH.get(declared.profile, {})
    if not t:
        return declared
    k = declared.width / 640.0
    return msgspec.structs.replace(
        declared, fx=declared.fx * t["f_scale"], fy=declared.fy * t["f_scale"],
        cx=declared.cx + t["c_shift_px"][0] * k, cy=declared.cy + t["c_shift_px"][1] * k,
        distortion=[a + b for a, b in zip(declared.distortion, t["distortion_delta"])])


def pixel_rays(camera: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image coordinates: ``xn (W,) = (c - cx) / fx`` and ``yn (H,) = (r - cy) / fy``."""
    xn = (np.arange(camera.width, dtype=np.float64) - camera.cx) / camera.fx
    yn = (np.arange(camera.height, dtype=np.float64) - camera.cy) / camera.fy
    return xn, yn


def depth_sigma(camera: CameraConfig, z):
    """Depth noise standard deviation (m) at z-depth ``z`` (m), before any quantisation:
    ``a + b (z - 0.4)^2`` (``depth_noise_a``, ``depth_noise_b``), or with the disparity model
    (``depth_noise_z2`` > 0) ``depth_noise_z2 z^2``: constant noise in inverse depth, i.e. in disparity."""
    z = np.asarray(z)
    if camera.depth_noise_z2 > 0:
        return camera.depth_noise_z2 * z ** 2
    return camera.depth_noise_a + camera.depth_noise_b * (z - 0.4) ** 2


def depth_sigma_total(camera: CameraConfig, z):
    """Depth std (m) including the disparity quantisation, treated as uniform rounding of ``1/z``
    to steps of ``q = depth_disparity_step``: ``sqrt(sigma(z)^2 + (q z^2)^2 / 12)`` (to first order)."""
    z = np.asarray(z)
    q = camera.depth_disparity_step
    return np.sqrt(depth_sigma(camera, z) ** 2 + (q * z ** 2) ** 2 / 12.0)


# --------------------------------------------------------------------------------------------
# Lens distortion (OpenCV plumb_bob / radial-tangential, Brown-Conrady)
# --------------------------------------------------------------------------------------------
def distort(xn, yn, d):
    """Normalised undistorted coordinates -> distorted ones with ``d = [k1, k2, p1, p2, k3]``:
    ``r^2 = x^2 + y^2``, ``x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)``,
    ``y_d = y (...) + p1 (r^2 + 2 y^2) + 2 p2 x y`` (OpenCV's ``projectPoints`` model)."""
    k1, k2, p1, p2, k3 = (float(v) for v in d)
    x, y = np.asarray(xn, float), np.asarray(yn, float)
    r2 = x * x + y * y
    rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return (x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)


def undistort(xd, yd, d, iterations: int = 200, tol: float = 1e-13):
    """Inverse of :func:`distort` by fixed-point iteration ``x <- (x_d - tangential(x)) / radial(x)``
    (as OpenCV's ``undistortPoints``, run to convergence). Raises ValueError if it does not converge
    (a distortion that folds the image over)."""
    k1, k2, p1, p2, k3 = (float(v) for v in d)
    xd, yd = np.asarray(xd, float), np.asarray(yd, float)
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xn = (xd - 2 * p1 * x * y - p2 * (r2 + 2 * x * x)) / rad
        yn = (yd - p1 * (r2 + 2 * y * y) - 2 * p2 * x * y) / rad
        step = max(float(np.abs(xn - x).max(initial=0.0)), float(np.abs(yn - y).max(initial=0.0)))
        x, y = xn, yn
        if step < tol:
            break
    ex, ey = distort(x, y, d)
    if not (np.all(np.isfinite(ex)) and max(np.abs(ex - xd).max(initial=0), np.abs(ey - yd).max(initial=0)) < 1e-9):
        raise ValueError("camera distortion cannot be inverted over the image (does it fold the image?)")
    return x, y


def ray_maps(camera: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel ``(r, c)`` the undistorted normalised ray ``XN, YN (H, W) float64``: the pixel's
    distorted coordinates ``((c - cx) / fx, (r - cy) / fy)`` through :func:`undistort`. Without
    distortion exactly ``pixel_rays`` broadcast over the image."""
    xn, yn = pixel_rays(camera)
    H, W = camera.height, camera.width
    XN = np.ascontiguousarray(np.broadcast_to(xn[None, :], (H, W)))
    YN = np.ascontiguousarray(np.broadcast_to(yn[:, None], (H, W)))
    if any(v != 0.0 for v in camera.distortion):
        XN, YN = undistort(XN, YN, camera.distortion)
        XN, YN = np.ascontiguousarray(XN), np.ascontiguousarray(YN)
    return XN, YN


def project(camera: CameraConfig, P_C) -> np.ndarray:
    """Pixel ``(N, 2) [c, r]`` of points ``P_C (N, 3)`` (m, in C, z > 0) through the distortion."""
    P = np.atleast_2d(np.asarray(P_C, float))
    xd, yd = distort(P[:, 0] / P[:, 2], P[:, 1] / P[:, 2], camera.distortion)
    return np.stack([camera.fx * xd + camera.cx, camera.fy * yd + camera.cy], 1)


# --------------------------------------------------------------------------------------------
# numba kernels (single-threaded loops over pixels)
# --------------------------------------------------------------------------------------------
@numba.njit(cache=True, nogil=True)
def _fill_rays(R, p, XN, YN, rays):
    """rays (H*W, 6) float32 <- [p_WC(r), R_WC(r) d_C] for every pixel (row-major); the pose of row
    r is ``R[r]``, ``p[r]`` (one pose for a global shutter, one per row for a rolling shutter)."""
    H, W = XN.shape
    for r in range(H):
        Rr = R[r]
        pr = p[r]
        for c in range(W):
            x = XN[r, c]
            y = YN[r, c]
            i = r * W + c
            rays[i, 0] = pr[0]
            rays[i, 1] = pr[1]
            rays[i, 2] = pr[2]
            rays[i, 3] = Rr[0, 0] * x + Rr[0, 1] * y + Rr[0, 2]
            rays[i, 4] = Rr[1, 0] * x + Rr[1, 1] * y + Rr[1, 2]
            rays[i, 5] = Rr[2, 0] * x + Rr[2, 1] * y + Rr[2, 2]


@numba.njit(cache=True, nogil=True)
def _shell_or_rays(R, p, XN, YN, lo, hi, shell_ids, mask, rays, idx, t32, prim):
    """Split the pixels: those outside ``mask`` see the room shell (a convex box, intersected
    here analytically: ``t32``, ``prim`` = 2 * surface id); those inside get a ray in ``rays``
    (compacted; ``idx`` = their pixel index) for Embree. Returns the number of rays.
    Row r's pose is ``R[r]``, ``p[r]``."""
    H, W = XN.shape
    k = 0
    for r in range(H):
        Rr = R[r]
        pr = p[r]
        for c in range(W):
            x = XN[r, c]
            y = YN[r, c]
            i = r * W + c
            d0 = Rr[0, 0] * x + Rr[0, 1] * y + Rr[0, 2]
            d1 = Rr[1, 0] * x + Rr[1, 1] * y + Rr[1, 2]
            d2 = Rr[2, 0] * x + Rr[2, 1] * y + Rr[2, 2]
            if mask[i]:
                rays[k, 0] = pr[0]
                rays[k, 1] = pr[1]
                rays[k, 2] = pr[2]
                rays[k, 3] = d0
                rays[k, 4] = d1
                rays[k, 5] = d2
                idx[k] = i
                k += 1
                continue
            tmin = np.inf
            face = 0
            for a in range(3):
                da = d0 if a == 0 else (d1 if a == 1 else d2)
                if da > 0.0:
                    t = (hi[a] - pr[a]) / da
                    if t < tmin:
                        tmin = t
                        face = shell_ids[a, 1]
                elif da < 0.0:
                    t = (lo[a] - pr[a]) / da
                    if t < tmin:
                        tmin = t
                        face = shell_ids[a, 0]
            t32[i] = tmin
            prim[i] = 2 * face
    return k


@numba.njit(cache=True, nogil=True)
def _scatter(idx, t_hit, prim_hit, t32, prim):
    for k in range(idx.shape[0]):
        t32[idx[k]] = t_hit[k]
        prim[idx[k]] = prim_hit[k]


def object_mask(boxes: np.ndarray, T_WC: np.ndarray, camera: CameraConfig, near: float = 1e-3) -> np.ndarray:
    """(H*W,) bool: pixels whose rays may hit one of the axis-aligned ``boxes`` (G, 2, 3) in W.

    Conservative: each box is clipped to the half-space ``z_C >= near`` (its corners in front
    and the points where its edges cross ``z_C = near``), projected, and the bounding rectangle
    of those points, grown by one pixel, is marked.
    """
    H, W = camera.height, camera.width
    mask = np.zeros((H, W), bool)
    if len(boxes) == 0:
        return mask.reshape(-1)
    R_CW = T_WC[:3, :3].T
    sel = np.array([[(k >> a) & 1 for a in range(3)] for k in range(8)])  # (8, 3) corner choice
    corners_W = np.where(sel[None] == 1, boxes[:, 1:2, :], boxes[:, 0:1, :])  # (G, 8, 3)
    P = (corners_W - T_WC[:3, 3]) @ R_CW.T  # (G, 8, 3) in C
    edges = np.array([(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1])
    A, B = P[:, edges[:, 0]], P[:, edges[:, 1]]  # (G, 12, 3)
    za, zb = A[..., 2], B[..., 2]
    cross = (za - near) * (zb - near) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(cross, (near - za) / (zb - za), 0.0)
    X = A + s[..., None] * (B - A)  # (G, 12, 3)
    pts = np.concatenate([P, X], axis=1)  # (G, 20, 3)
    valid = np.concatenate([P[..., 2] >= near, cross], axis=1)
    z = np.where(valid, pts[..., 2], 1.0)
    u = camera.fx * pts[..., 0] / z + camera.cx
    v = camera.fy * pts[..., 1] / z + camera.cy
    big = 1e9
    u0 = np.where(valid, u, big).min(1)
    u1 = np.where(valid, u, -big).max(1)
    v0 = np.where(valid, v, big).min(1)
    v1 = np.where(valid, v, -big).max(1)
    for g in np.flatnonzero(valid.any(1)):
        c0 = int(max(0.0, np.floor(u0[g]) - 1))
        c1 = int(min(W, np.ceil(u1[g]) + 2))
        r0 = int(max(0.0, np.floor(v0[g]) - 1))
        r1 = int(min(H, np.ceil(v1[g]) + 2))
        if c1 > c0 and r1 > r0:
            mask[r0:r1, c0:c1] = True
    return mask.reshape(-1)


def object_rects(boxes: np.ndarray, T_WC: np.ndarray, near: float = 1e-3) -> np.ndarray:
    """(G', 4) ``[x0, x1, y0, y1]``: per box in front of the camera the bounding rectangle of its
    projection in undistorted normalised coordinates (the box clipped to ``z_C >= near``, as in
    :func:`object_mask`)."""
    if len(boxes) == 0:
        return np.zeros((0, 4))
    R_CW = T_WC[:3, :3].T
    sel = np.array([[(k >> a) & 1 for a in range(3)] for k in range(8)])
    corners_W = np.where(sel[None] == 1, boxes[:, 1:2, :], boxes[:, 0:1, :])
    P = (corners_W - T_WC[:3, 3]) @ R_CW.T
    edges = np.array([(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1])
    A, B = P[:, edges[:, 0]], P[:, edges[:, 1]]
    za, zb = A[..., 2], B[..., 2]
    cross = (za - near) * (zb - near) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        s_ = np.where(cross, (near - za) / (zb - za), 0.0)
    X = A + s_[..., None] * (B - A)
    pts = np.concatenate([P, X], axis=1)
    valid = np.concatenate([P[..., 2] >= near, cross], axis=1)
    z = np.where(valid, pts[..., 2], 1.0)
    u, v = pts[..., 0] / z, pts[..., 1] / z
    big = 1e9
    out = np.stack([np.where(valid, u, big).min(1), np.where(valid, u, -big).max(1),
                    np.where(valid, v, big).min(1), np.where(valid, v, -big).max(1)], 1)
    return out[valid.any(1)]


@numba.njit(cache=True, nogil=True)
def _mask_rects(XN, YN, rects, row_of, margin, mask):
    """mask (H*W,) |= pixels whose ray ``(XN, YN)`` lies in a rectangle grown by ``margin``
    (normalised units). Rectangle k applies to the rows ``row_of[k, 0] <= r < row_of[k, 1]``.
    ``XN`` must increase along each row (binary search for the columns)."""
    H, W = XN.shape
    for k in range(rects.shape[0]):
        x0, x1 = rects[k, 0] - margin, rects[k, 1] + margin
        y0, y1 = rects[k, 2] - margin, rects[k, 3] + margin
        for r in range(row_of[k, 0], row_of[k, 1]):
            row = XN[r]
            c0 = np.searchsorted(row, x0)
            c1 = np.searchsorted(row, x1, side="right")
            for c in range(max(c0 - 1, 0), min(c1 + 1, W)):
                y = YN[r, c]
                if y >= y0 and y <= y1:
                    mask[r * W + c] = True


@numba.njit(cache=True, nogil=True, inline="always")
def _texel(texels, off, w, i, j):
    v = texels[off + i * w + j]
    return (np.float32(v & 0xFF), np.float32((v >> 8) & 0xFF), np.float32((v >> 16) & 0xFF))


@numba.njit(cache=True, nogil=True)
def _shade(t32, prim, R, p, XN, YN, fx, N, D, EU, EV, U0, V0, light, texel_m, offs, widths, heights,
           texels, light_pos, light_int, rgb, depth, cosang):
    """Per pixel: refine the hit on its plane (float64), z-depth, |cos incidence|, shaded colour.

    rgb (H*W, 3) uint8, depth (H*W,) float32 (NaN on a miss), cosang (H*W,) float32 (0 on a miss).
    Row r's pose is ``R[r]``, ``p[r]``; pixel (r, c) looks along ``[XN[r, c], YN[r, c], 1]`` in C.
    """
    H, W = XN.shape
    L = offs.shape[0]
    for r in range(H):
        Rr = R[r]
        pr = p[r]
        for c in range(W):
            y = YN[r, c]
            i = r * W + c
            if not np.isfinite(t32[i]):
                rgb[i, 0] = 0
                rgb[i, 1] = 0
                rgb[i, 2] = 0
                depth[i] = np.nan
                cosang[i] = 0.0
                continue
            x = XN[r, c]
            s = prim[i] >> 1
            dx = Rr[0, 0] * x + Rr[0, 1] * y + Rr[0, 2]
            dy = Rr[1, 0] * x + Rr[1, 1] * y + Rr[1, 2]
            dz = Rr[2, 0] * x + Rr[2, 1] * y + Rr[2, 2]
            nx, ny, nz = N[s, 0], N[s, 1], N[s, 2]
            den = nx * dx + ny * dy + nz * dz
            if den == 0.0:
                den = 1e-12
            t = (D[s] - (nx * pr[0] + ny * pr[1] + nz * pr[2])) / den
            hx, hy, hz = pr[0] + t * dx, pr[1] + t * dy, pr[2] + t * dz
            depth[i] = t
            dnorm = np.sqrt(x * x + y * y + 1.0)
            ca = abs(den) / dnorm
            cosang[i] = ca
            # texture coordinates (m) and mip level from the footprint of one pixel on the surface
            u = EU[s, 0] * hx + EU[s, 1] * hy + EU[s, 2] * hz - U0[s]
            v = EV[s, 0] * hx + EV[s, 1] * hy + EV[s, 2] * hz - V0[s]
            foot = t * dnorm / fx / max(ca, 0.3)
            sz = texel_m[s]
            lev = 0
            while lev < L - 1 and foot > 1.5 * sz:
                sz *= 2.0
                lev += 1
            w = widths[lev, s]
            h = heights[lev, s]
            off = offs[lev, s]
            inv = 1.0 / sz
            fu = u * inv + 0.5  # texel-centre coordinates + 1, so that int() is floor() for u >= -0.5 texel
            fv = v * inv + 0.5
            j0 = int(fu) - 1
            i0 = int(fv) - 1
            au = np.float32(fu - (j0 + 1))
            av = np.float32(fv - (i0 + 1))
            j1 = min(max(j0 + 1, 0), w - 1)
            i1 = min(max(i0 + 1, 0), h - 1)
            j0 = min(max(j0, 0), w - 1)
            i0 = min(max(i0, 0), h - 1)
            r00, g00, b00 = _texel(texels, off, w, i0, j0)
            r01, g01, b01 = _texel(texels, off, w, i0, j1)
            r10, g10, b10 = _texel(texels, off, w, i1, j0)
            r11, g11, b11 = _texel(texels, off, w, i1, j1)
            one = np.float32(1.0)
            w00 = (one - au) * (one - av)
            w01 = au * (one - av)
            w10 = (one - au) * av
            w11 = au * av
            cr = r00 * w00 + r01 * w01 + r10 * w10 + r11 * w11
            cg = g00 * w00 + g01 * w01 + g10 * w10 + g11 * w11
            cb = b00 * w00 + b01 * w01 + b10 * w10 + b11 * w11
            # lighting: per-surface directional + ambient, plus a point light (Lambert, 1/(1+r^2))
            lx, ly, lz = light_pos[0] - hx, light_pos[1] - hy, light_pos[2] - hz
            d2 = lx * lx + ly * ly + lz * lz
            lam = (nx * lx + ny * ly + nz * lz) / np.sqrt(d2 + 1e-12)
            k = light[s] + light_int * max(lam, 0.0) / (1.0 + d2 / 9.0)
            k32 = np.float32(k)
            rgb[i, 0] = np.uint8(min(cr * k32 + np.float32(0.5), np.float32(255.0)))
            rgb[i, 1] = np.uint8(min(cg * k32 + np.float32(0.5), np.float32(255.0)))
            rgb[i, 2] = np.uint8(min(cb * k32 + np.float32(0.5), np.float32(255.0)))


@numba.njit(cache=True, nogil=True)
def _add_image_noise(rgb, idx, table, std):
    """rgb (M,) uint8 <- round(clip(rgb + std * table[idx], 0, 255)) in place (idx (M,) uint16)."""
    for i in range(rgb.shape[0]):
        v = np.float32(rgb[i]) + std * table[idx[i]] + np.float32(0.5)
        if v < 0:
            v = 0
        elif v > 255:
            v = 255
        rgb[i] = np.uint8(v)


@numba.njit(cache=True, nogil=True)
def _depth_sensor(depth, cosang, idx, table, holes_u, hole_p, a, b, cos_min, zmin, zmax, out):
    """Kinect-like depth: out (M,) float32 = mm-quantised noisy depth, NaN for holes.

    Noise ``table[idx]`` (idx (M,) uint16) is standard normal; a hole where ``holes_u < hole_p``.
    """
    for i in range(depth.shape[0]):
        z = depth[i]
        if not np.isfinite(z) or cosang[i] < cos_min or holes_u[i] < hole_p:
            out[i] = np.nan
            continue
        sig = a + b * (z - 0.4) * (z - 0.4)
        zm = np.floor((z + sig * table[idx[i]]) * 1000.0 + 0.5) / 1000.0
        if zm < zmin or zm > zmax:
            out[i] = np.nan
        else:
            out[i] = zm


@numba.njit(cache=True, nogil=True)
def _add_image_noise_rgb(rgb, idx, table, std3):
    """rgb (N, 3) uint8 <- round(clip(rgb + std3[ch] * table[idx], 0, 255)) in place (idx (N*3,) uint16)."""
    for i in range(rgb.shape[0]):
        for ch in range(3):
            v = np.float32(rgb[i, ch]) + std3[ch] * table[idx[3 * i + ch]] + np.float32(0.5)
            if v < 0:
                v = 0
            elif v > 255:
                v = 255
            rgb[i, ch] = np.uint8(v)


@numba.njit(cache=True, nogil=True, inline="always")
def _proj(R, t, X0, X1, X2, fx, fy, cx, cy, k1, k2, p1, p2, k3):
    """Pixel (u, v) of the point X moved by (R, t), through the plumb_bob distortion; v = -1e9 behind."""
    Y0 = R[0, 0] * X0 + R[0, 1] * X1 + R[0, 2] * X2 + t[0]
    Y1 = R[1, 0] * X0 + R[1, 1] * X1 + R[1, 2] * X2 + t[1]
    Y2 = R[2, 0] * X0 + R[2, 1] * X1 + R[2, 2] * X2 + t[2]
    if Y2 < 1e-3:
        return 0.0, -1e9
    x = Y0 / Y2
    y = Y1 / Y2
    r2 = x * x + y * y
    rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return fx * xd + cx, fy * yd + cy


@numba.njit(cache=True, nogil=True)
def _image_blur(src, depth, XN, YN, Rs, ts, n, fx, fy, cx, cy, dist, far, out):
    """Motion blur in image space: out (H, W, 3) uint8 = mean of the sharp ``src`` (H, W, 3) sampled
    (bilinear) at ``n`` points evenly along the path of pixel (r, c)'s scene point over the exposure.
    The point ``X = z [XN, YN, 1]`` (z = ``depth`` of the sharp image there, ``far`` on a miss) is
    moved into the sharp camera by the first and last sub-exposure poses ``Rs[k] X + ts[k]``
    (k = 0, 1: T_0k, the camera at the exposure's start / end in the sharp camera) and projected
    through the distortion ``dist``; the path between the two is a straight line in the image
    (over one exposure the curvature is far below a pixel)."""
    H, W = depth.shape
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    for r in range(H):
        for c in range(W):
            z = depth[r, c]
            if not np.isfinite(z):
                z = far
            X0, X1, X2 = z * XN[r, c], z * YN[r, c], z
            ua, va = _proj(Rs[0], ts[0], X0, X1, X2, fx, fy, cx, cy, k1, k2, p1, p2, k3)
            ub, vb = _proj(Rs[1], ts[1], X0, X1, X2, fx, fy, cx, cy, k1, k2, p1, p2, k3)
            if va < -1e8 or vb < -1e8:
                out[r, c, 0] = src[r, c, 0]
                out[r, c, 1] = src[r, c, 1]
                out[r, c, 2] = src[r, c, 2]
                continue
            a0 = 0.0
            a1 = 0.0
            a2 = 0.0
            for k in range(n):
                s = (k + 0.5) / n
                u = min(max(ua + s * (ub - ua), 0.0), W - 1.0)
                v = min(max(va + s * (vb - va), 0.0), H - 1.0)
                j0 = min(int(u), W - 2)
                i0 = min(int(v), H - 2)
                au = u - j0
                av = v - i0
                w00 = (1 - au) * (1 - av)
                w01 = au * (1 - av)
                w10 = (1 - au) * av
                w11 = au * av
                a0 += w00 * src[i0, j0, 0] + w01 * src[i0, j0 + 1, 0] + w10 * src[i0 + 1, j0, 0] + w11 * src[i0 + 1, j0 + 1, 0]
                a1 += w00 * src[i0, j0, 1] + w01 * src[i0, j0 + 1, 1] + w10 * src[i0 + 1, j0, 1] + w11 * src[i0 + 1, j0 + 1, 1]
                a2 += w00 * src[i0, j0, 2] + w01 * src[i0, j0 + 1, 2] + w10 * src[i0 + 1, j0, 2] + w11 * src[i0 + 1, j0 + 1, 2]
            out[r, c, 0] = np.uint8(min(a0 / n + 0.5, 255.0))
            out[r, c, 1] = np.uint8(min(a1 / n + 0.5, 255.0))
            out[r, c, 2] = np.uint8(min(a2 / n + 0.5, 255.0))


MAX_BLUR_TAPS = 17  # image-space blur: at most this many samples along the motion
BLUR_TAP_PX = 2.0  # image-space blur: one sample per this many pixels of motion (bilinear in between)


EDGE_JUMP = 0.08  # a neighbour nearer by more than this share of z marks a depth jump


@numba.njit(cache=True, nogil=True)
def _depth_kinect(depth, cosang, n1, n2, u_hole, u_edge, u_fly, table, hole_p, a, b, sigma_w, corr, q, cos_min,
                  zmin, zmax, border, fb_px, edge_p, fly_p, pattern, out):
    """Kinect-like depth (H, W) float32 from the ideal z-depth ``depth`` (H, W) (NaN = miss):

    - no depth in the border ``border = [left, right, top, bottom]`` px;
    - projector shadow (``fb_px`` = f b > 0, projector at +x_C): pixel c of a row is a hole when a
      pixel c2 > c has ``c2 - d2 < c - d`` with disparity ``d = fb_px / z`` (the projector ray to
      its point is blocked);
    - a pixel beside a nearer 4-neighbour (jump > EDGE_JUMP z) is a hole when ``u_edge < edge_p``,
      else a flying pixel when ``u_fly < fly_p``: depth ``z_n + (u_fly / fly_p) (z - z_n)``;
    - grazing returns (``cosang < cos_min``), random holes (``u_hole < hole_p``);
    - fixed pattern: ``pattern`` (H, W) 1/m added to the inverse depth of every frame (zeros: none);
    - noise: with ``sigma_w > 0`` in inverse depth, ``1/z + sigma_w e`` (constant in disparity,
      ``sigma_z = sigma_w z^2``), else ``z + (a + b (z - 0.4)^2) e``; ``e = sqrt(1 - corr) n1 +
      sqrt(corr) box4(n2)`` (unit variance; box4 = mean over a 4 x 4 px window x 4);
    - inverse depth rounded to steps of ``q`` (> 0), then millimetres; outside [zmin, zmax]: hole.
    n1, n2 are (H*W,) uint16 indices into the standard-normal ``table``; u_* (H*W,) uniform."""
    H, W = depth.shape
    # correlated noise: 4 x 4 box sums of table[n2] through an integral image
    S = np.zeros((H + 1, W + 1))
    for r in range(H):
        acc = 0.0
        for c in range(W):
            acc += table[n2[r * W + c]]
            S[r + 1, c + 1] = S[r, c + 1] + acc
    wc = np.sqrt(corr)
    ww = np.sqrt(1.0 - corr)
    for r in range(H):
        # shadow scan, right to left: m = min over c2 > c of (c2 - d2)
        m = np.inf
        for c in range(W - 1, -1, -1):
            i = r * W + c
            z = depth[r, c]
            shadow = False
            if np.isfinite(z) and z > 0 and fb_px > 0:
                d = fb_px / z
                if c - d > m + 1e-6:
                    shadow = True
                if c - d < m:
                    m = c - d
            if (not np.isfinite(z)) or shadow or c < border[0] or c >= W - border[1] or r < border[2] \
                    or r >= H - border[3] or cosang[r, c] < cos_min or u_hole[i] < hole_p:
                out[r, c] = np.nan
                continue
            # a nearer 4-neighbour: this pixel is on the far side of a depth jump
            zn = np.inf
            if c > 0 and np.isfinite(depth[r, c - 1]) and depth[r, c - 1] < zn:
                zn = depth[r, c - 1]
            if c < W - 1 and np.isfinite(depth[r, c + 1]) and depth[r, c + 1] < zn:
                zn = depth[r, c + 1]
            if r > 0 and np.isfinite(depth[r - 1, c]) and depth[r - 1, c] < zn:
                zn = depth[r - 1, c]
            if r < H - 1 and np.isfinite(depth[r + 1, c]) and depth[r + 1, c] < zn:
                zn = depth[r + 1, c]
            if zn < z * (1.0 - EDGE_JUMP):
                if u_edge[i] < edge_p:
                    out[r, c] = np.nan
                    continue
                if u_fly[i] < fly_p:
                    z = zn + (u_fly[i] / fly_p) * (z - zn)
            r0, r1 = max(r - 1, 0), min(r + 3, H)
            c0, c1 = max(c - 1, 0), min(c + 3, W)
            cnt = (r1 - r0) * (c1 - c0)
            box = (S[r1, c1] - S[r0, c1] - S[r1, c0] + S[r0, c0]) / np.sqrt(cnt)
            e = ww * table[n1[i]] + wc * box
            if sigma_w > 0:
                w = 1.0 / z + sigma_w * e
            else:
                w = 1.0 / (z + (a + b * (z - 0.4) * (z - 0.4)) * e)
            if pattern[r, c] != 0.0:
                w += pattern[r, c]
            if q > 0:
                w = np.floor(w / q + 0.5) * q
            if not w > 0:
                out[r, c] = np.nan
                continue
            zm = np.floor(1000.0 / w + 0.5) / 1000.0
            if zm < zmin or zm > zmax:
                out[r, c] = np.nan
            else:
                out[r, c] = zm


#: Seed of the fixed depth pattern: one device, the same pattern in every recording.
DEPTH_PATTERN_SEED = 20110510


def depth_pattern(camera: CameraConfig) -> np.ndarray:
    """The camera's fixed inverse-depth offset (H, W) float64, 1/m: white noise (seed
    :data:`DEPTH_PATTERN_SEED`) smoothed by a Gaussian of ``depth_pattern_px`` px (scaled with the
    image width from 640), scaled to the rms ``depth_pattern_inv_m``; zeros when that is 0. A Kinect
    v1's depth error that stays at its pixel from frame to frame (its low-frequency depth distortion;
    measured by :func:`tools.kinect_profile.depth_fixed_pattern`)."""
    H, W = camera.height, camera.width
    if camera.depth_pattern_inv_m <= 0:
        return np.zeros((H, W))
    from scipy.ndimage import gaussian_filter

    x = np.random.default_rng(DEPTH_PATTERN_SEED).standard_normal((H, W))
    x = gaussian_filter(x, camera.depth_pattern_px * W / 640.0, mode="wrap")
    return (x - x.mean()) / x.std() * camera.depth_pattern_inv_m


# --------------------------------------------------------------------------------------------
class Renderer:
    """Ray-cast RGB-D renderer for one camera model.

    ``nthreads`` is passed to Embree's ray caster (0 = all cores); the per-pixel loops run on
    the calling thread. With ``shell_shortcut`` (the default) only the pixels whose rays may
    meet an object inside the room (furniture, decorations: a conservative screen rectangle per
    object) are cast with Embree; the others see the room's shell, a convex box intersected
    analytically, which gives the same image at about half the cost. Cameras outside the room
    always use Embree for every pixel.
    """

    def __init__(self, world: World, camera: CameraConfig, nthreads: int = 1, shell_shortcut: bool = True):
        if not isinstance(camera, CameraConfig):
            raise TypeError(f"camera must be a shared.config.CameraConfig, not {type(camera).__name__}")
        if int(nthreads) < 0:
            raise ValueError(f"nthreads must be >= 0 (0 = all cores), got {nthreads}")
        self.world = world
        self.camera = camera
        self.nthreads = int(nthreads)
        self.xn, self.yn = pixel_rays(camera)
        self.XN, self.YN = ray_maps(camera)  # (H, W) undistorted normalised ray of every pixel
        self.distorted = any(v != 0.0 for v in camera.distortion)
        self.shape = (camera.height, camera.width)
        n = camera.height * camera.width
        self._rays = np.empty((n, 6), np.float32)
        self._rays_t = o3d.core.Tensor.from_numpy(self._rays)  # shares memory with _rays
        self._idx = np.empty(n, np.int64)
        self.shell_shortcut = bool(shell_shortcut)
        # the rectangle mask needs rays that increase along each row (any sane distortion)
        self._rect_mask_ok = bool(np.all(np.diff(self.XN, axis=1) > 0))
        # per-surface lighting: ambient + directional Lambert terms
        light = np.full(len(world.surfaces), AMBIENT)
        for d, intensity in LIGHTS_W:
            d = d / np.linalg.norm(d)
            light += intensity * np.clip(world.normals @ (-d), 0.0, None)
        self._light = light
        lay = world.layout
        self._light_pos = np.array([(lay.x_range[0] + lay.x_range[1]) / 2, (lay.y_range[0] + lay.y_range[1]) / 2,
                                    -lay.height + POINT_LIGHT[1]])
        self._cos_min = float(np.sin(np.radians(camera.depth_grazing_deg)))
        c = camera
        self.kinect_depth = bool(c.depth_noise_z2 > 0 or c.depth_disparity_step > 0 or c.depth_noise_corr > 0
                                 or any(v > 0 for v in c.depth_border_frac) or c.depth_shadow_baseline_m > 0
                                 or c.depth_edge_hole_prob > 0 or c.depth_flying_prob > 0
                                 or c.depth_pattern_inv_m > 0)
        self._pattern = depth_pattern(c)
        self._border = np.array([int(round(c.depth_border_frac[0] * c.width)), int(round(c.depth_border_frac[1] * c.width)),
                                 int(round(c.depth_border_frac[2] * c.height)),
                                 int(round(c.depth_border_frac[3] * c.height))], np.int64)

    # ----------------------------------------------------------------------------------------
    def _check_pose(self, T_WC) -> np.ndarray:
        T = np.asarray(T_WC, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_WC must be a finite 4x4 pose matrix, got shape {T.shape}")
        R = T[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-6:
            raise ValueError("T_WC's rotation block is not orthonormal")
        return T

    def _mask(self, T_rows: np.ndarray) -> np.ndarray:
        """Pixels whose rays may meet an object: rows' poses ``T_rows (H, 4, 4)``."""
        H, W = self.shape
        boxes = self.world.object_boxes
        single = bool(np.all(T_rows == T_rows[0]))
        if single and not self.distorted:
            return object_mask(boxes, T_rows[0], self.camera)
        mask = np.zeros(H * W, bool)
        if len(boxes) == 0:
            return mask
        f = max(self.camera.fx, self.camera.fy)
        if single:
            R = object_rects(boxes, T_rows[0])
            ro = np.tile(np.array([0, H], np.int64), (len(R), 1))
            _mask_rects(self.XN, self.YN, np.ascontiguousarray(R), ro, 2.0 / f, mask)
            return mask
        # rolling shutter: the rectangles at 9 rows' poses; rows between two of them get both,
        # grown by the image motion between those poses (normalised units: rotation at the image
        # corner plus translation seen at 0.3 m, nearer than any object the flights allow)
        marks = sorted({int(v) for v in np.linspace(0, H - 1, 9).round()})
        corner = float(np.hypot(np.abs(self.XN).max(), np.abs(self.YN).max()))
        rects, rows, margins = [], [], [2.0 / f]
        for a, b in zip(marks[:-1], marks[1:]):
            xi = se3_log(se3_inv(T_rows[a]) @ T_rows[b])
            margins.append(np.linalg.norm(xi[:3]) * (1 + corner ** 2) + np.linalg.norm(xi[3:]) / 0.3 + 2.0 / f)
            for rr in (object_rects(boxes, T_rows[a]), object_rects(boxes, T_rows[b])):
                rects.append(rr)
                rows.append(np.tile(np.array([a, b + 1], np.int64), (len(rr), 1)))
        margin = float(max(margins))
        R = np.concatenate(rects) if rects else np.zeros((0, 4))
        ro = np.concatenate(rows).astype(np.int64) if rows else np.zeros((0, 2), np.int64)
        _mask_rects(self.XN, self.YN, np.ascontiguousarray(R), np.ascontiguousarray(ro), margin, mask)
        return mask

    def _cast(self, R, p, T_rows):
        """First hits of all pixel rays, row r from the pose ``R[r]``, ``p[r]`` (``T_rows[r]``):
        (t32 (H*W,) float32 ray parameter, inf on a miss; primitive ids (H*W,) uint32 = 2 * surface id [+ 1])."""
        lo, hi = self.world.shell_bounds
        inside = bool(np.all(p > lo + 1e-6) and np.all(p < hi - 1e-6))
        if not (self.shell_shortcut and inside and (self._rect_mask_ok or not self.distorted)):
            _fill_rays(R, p, self.XN, self.YN, self._rays)
            res = self.world.scene.cast_rays(self._rays_t, nthreads=self.nthreads)
            return res["t_hit"].numpy(), res["primitive_ids"].numpy()
        mask = self._mask(T_rows)
        n = mask.shape[0]
        t32 = np.empty(n, np.float32)
        prim = np.empty(n, np.uint32)
        k = _shell_or_rays(R, p, self.XN, self.YN, lo, hi, self.world.shell_ids, mask, self._rays,
                           self._idx, t32, prim)
        if k:
            res = self.world.scene.cast_rays(o3d.core.Tensor.from_numpy(self._rays[:k]), nthreads=self.nthreads)
            _scatter(self._idx[:k], res["t_hit"].numpy(), res["primitive_ids"].numpy(), t32, prim)
        return t32, prim

    def _render_rows(self, T_rows):
        """(rgb (H*W, 3) uint8, depth (H*W,) float32, cos incidence (H*W,) float32), row r seen
        from the pose ``T_rows[r]`` (H, 4, 4)."""
        R = np.ascontiguousarray(T_rows[:, :3, :3])
        p = np.ascontiguousarray(T_rows[:, :3, 3])
        t32, prim = self._cast(R, p, T_rows)
        n = t32.shape[0]
        rgb = np.empty((n, 3), np.uint8)
        depth = np.empty(n, np.float32)
        cosang = np.empty(n, np.float32)
        w, a = self.world, self.world.atlas
        _shade(t32, prim, R, p, self.XN, self.YN, float(self.camera.fx), w.normals, w.plane_d, w.eu, w.ev,
               w.u0, w.v0, self._light, a.texel_m, a.offset, a.width, a.height, a.texels,
               self._light_pos, float(POINT_LIGHT[0]), rgb, depth, cosang)
        return rgb, depth, cosang

    def _render_flat(self, T_WC):
        """(rgb (H*W, 3) uint8, depth (H*W,) float32, cos incidence (H*W,) float32) at one pose."""
        return self._render_rows(np.ascontiguousarray(np.broadcast_to(T_WC, (self.shape[0], 4, 4))))

    def render(self, T_WC) -> tuple[np.ndarray, np.ndarray]:
        """Ideal image at pose ``T_WC``: ``rgb (H, W, 3) uint8`` and z-depth ``(H, W) float32`` (m, NaN on a miss)."""
        T = self._check_pose(T_WC)
        rgb, depth, _ = self._render_flat(T)
        H, W = self.shape
        return rgb.reshape(H, W, 3), depth.reshape(H, W)

    def blur_subframes(self, T_WC, T_WC_end) -> int:
        """Number of sub-frames for a blurred exposure: odd, about one per ``BLUR_STEP_PX`` of the
        largest image motion (rotation at the image corners plus translation seen at 1 m), at
        most ``MAX_BLUR_SUBFRAMES``."""
        xi = se3_log(se3_inv(T_WC) @ T_WC_end)
        f = max(self.camera.fx, self.camera.fy)
        half_diag = np.hypot(self.camera.width, self.camera.height) / 2 / f
        motion_px = f * (np.linalg.norm(xi[:3]) * (1 + half_diag ** 2) + np.linalg.norm(xi[3:]) / 1.0)
        n = int(np.ceil(motion_px / BLUR_STEP_PX))
        n = max(1, min(MAX_BLUR_SUBFRAMES, n))
        return n if n % 2 == 1 else n + 1

    def _sensor_noise(self, rgb, depth, cosang, rng):
        """Colour and depth sensor models on the flat ideal images (in place for rgb); the draws
        of the ideal camera are those of every earlier version (same seed, same images)."""
        cam = self.camera
        H, W = self.shape
        flat = rgb.reshape(-1)
        if cam.image_noise_std > 0:
            idx = rng.integers(0, 65536, flat.shape[0], dtype=np.uint16)
            if list(cam.image_noise_rgb_scale) == [1.0, 1.0, 1.0]:
                _add_image_noise(flat, idx, NORMAL_TABLE, np.float32(cam.image_noise_std))
            else:
                std3 = (np.asarray(cam.image_noise_rgb_scale, np.float32) * np.float32(cam.image_noise_std))
                _add_image_noise_rgb(rgb.reshape(-1, 3), idx, NORMAL_TABLE, std3)
        out = np.empty_like(depth)
        if not self.kinect_depth:
            _depth_sensor(depth, cosang, rng.integers(0, 65536, depth.shape[0], dtype=np.uint16), NORMAL_TABLE,
                          rng.random(depth.shape[0], dtype=np.float32), np.float32(cam.depth_hole_prob),
                          float(cam.depth_noise_a), float(cam.depth_noise_b), self._cos_min,
                          float(cam.depth_min), float(cam.depth_max), out)
            return rgb.reshape(H, W, 3), out.reshape(H, W)
        n = depth.shape[0]
        n1 = rng.integers(0, 65536, n, dtype=np.uint16)
        n2 = rng.integers(0, 65536, n, dtype=np.uint16)
        u = rng.random((3, n), dtype=np.float32)
        out = out.reshape(H, W)
        _depth_kinect(depth.reshape(H, W), cosang.reshape(H, W), n1, n2, u[0], u[1], u[2], NORMAL_TABLE,
                      float(cam.depth_hole_prob), float(cam.depth_noise_a), float(cam.depth_noise_b),
                      float(cam.depth_noise_z2), float(cam.depth_noise_corr), float(cam.depth_disparity_step),
                      self._cos_min, float(cam.depth_min), float(cam.depth_max), self._border,
                      float(cam.fx * cam.depth_shadow_baseline_m), float(cam.depth_edge_hole_prob),
                      float(cam.depth_flying_prob), self._pattern, out)
        return rgb.reshape(H, W, 3), out

    def render_sensor(self, T_WC, rng: np.random.Generator, T_WC_end=None) -> tuple[np.ndarray, np.ndarray]:
        """Sensor image at pose ``T_WC`` (start of exposure when ``T_WC_end`` is given).

        Returns ``rgb (H, W, 3) uint8`` and measured z-depth ``(H, W) float32`` (m, NaN = hole).
        Random draws come from ``rng`` only, in a fixed order and a fixed amount per call (whatever
        the pose or blur), so equal generators give equal images and frame streams stay aligned.
        A global shutter and the depth at the mid-exposure pose: the rolling shutter and the
        colour-depth time offset need the motion, :meth:`render_sensor_at`.
        """
        cam = self.camera
        T0 = self._check_pose(T_WC)
        H, W = self.shape
        if cam.exposure_s > 0 and T_WC_end is not None:
            T1 = self._check_pose(T_WC_end)
            n = self.blur_subframes(T0, T1)
            xi = se3_log(se3_inv(T0) @ T1)
            acc = np.zeros((H * W, 3), np.uint16)
            for k in range(n):
                s = (k + 0.5) / n
                rgb_k, depth_k, cos_k = self._render_flat(T0 @ se3_exp(s * xi))
                acc += rgb_k
                if k == n // 2:
                    depth, cosang = depth_k, cos_k
            rgb = ((acc + n // 2) // n).astype(np.uint8)
        else:
            rgb, depth, cosang = self._render_flat(T0)
        return self._sensor_noise(rgb, depth, cosang, rng)

    def row_times(self, t: float) -> np.ndarray:
        """(H,) s: the instant each row is exposed (middle of its exposure) for a frame stamped ``t``:
        ``t + (r / (H - 1) - 1/2) rolling_shutter_s`` (the stamp is the middle row's)."""
        H = self.shape[0]
        return t + (np.arange(H) / max(H - 1, 1) - 0.5) * self.camera.rolling_shutter_s

    def render_sensor_at(self, poses_at, t: float, rng: np.random.Generator,
                         blur: str = "image") -> tuple[np.ndarray, np.ndarray]:
        """Sensor image stamped ``t`` (s) of a moving camera: ``poses_at(times (N,)) -> T_WC (N, 4, 4)``.

        Colour: row r is exposed over ``[t_r - T/2, t_r + T/2]`` (``T = exposure_s``, ``t_r`` from
        :meth:`row_times`), each row rendered from its own pose at ``t_r`` (rolling shutter: per-row
        ray origins and directions, one ray cast). Motion blur (``T > 0``), ``blur``:
        ``"image"`` (default): image-space, the sharp image averaged along each pixel's motion over
        the exposure (one tap per ``BLUR_TAP_PX`` of motion, at most ``MAX_BLUR_TAPS``; the camera's motion
        of the middle row, the pixel's own depth; exact for a static scene away from depth edges);
        ``"subframes"``: the average of re-rendered sub-frames (:meth:`blur_subframes`), each with
        its own per-row poses (exact occlusions, at most ``MAX_BLUR_SUBFRAMES`` sub-frames).
        Depth: a global shutter at ``t + depth_time_offset_s``. Then the sensor models of
        :meth:`render_sensor`. Draws from ``rng`` as :meth:`render_sensor`.
        """
        if blur not in ("image", "subframes"):
            raise ValueError(f"blur must be 'image' or 'subframes', got {blur!r}")
        cam = self.camera
        H, W = self.shape
        T_exp = cam.exposure_s
        t = float(t)
        t_rows = self.row_times(t)
        if T_exp > 0:
            ends = np.asarray(poses_at(np.array([t - T_exp / 2, t, t + T_exp / 2])), float)
            for T in ends:
                self._check_pose(T)
        if T_exp > 0 and blur == "subframes":
            n = self.blur_subframes(ends[0], ends[2])
            offs = ((np.arange(n) + 0.5) / n - 0.5) * T_exp
            P = np.asarray(poses_at((offs[:, None] + t_rows[None, :]).ravel()), float).reshape(n, H, 4, 4)
            acc = np.zeros((H * W, 3), np.uint16)
            for k in range(n):
                rgb_k, _, _ = self._render_rows(np.ascontiguousarray(P[k]))
                acc += rgb_k
            rgb = ((acc + n // 2) // n).astype(np.uint8)
        else:
            P = np.asarray(poses_at(t_rows), float)
            self._check_pose(P[0])
            self._check_pose(P[-1])
            rgb, zc, cc = self._render_rows(np.ascontiguousarray(P))
            if T_exp > 0:
                f = max(cam.fx, cam.fy)
                corner = float(np.hypot(np.abs(self.XN).max(), np.abs(self.YN).max()))
                xi = se3_log(se3_inv(ends[0]) @ ends[2])
                motion_px = f * (np.linalg.norm(xi[:3]) * (1 + corner ** 2) + np.linalg.norm(xi[3:]) / 1.0)
                n = int(min(MAX_BLUR_TAPS, max(1, np.ceil(motion_px / BLUR_TAP_PX))))
                n = n if n % 2 == 1 else n + 1
                if n > 1:
                    T0inv = se3_inv(ends[1])
                    rel = np.einsum("ij,njk->nik", T0inv, ends[[0, 2]])
                    out = np.empty((H, W, 3), np.uint8)
                    _image_blur(rgb.reshape(H, W, 3), zc.reshape(H, W), self.XN, self.YN,
                                np.ascontiguousarray(rel[:, :3, :3]), np.ascontiguousarray(rel[:, :3, 3]), n,
                                float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy),
                                np.asarray(cam.distortion, np.float64), float(cam.depth_max), out)
                    rgb = out.reshape(H * W, 3)
        if cam.rolling_shutter_s == 0 and cam.depth_time_offset_s == 0 and blur == "image":
            depth, cosang = zc, cc  # the colour's sharp render is the depth camera's view
        else:
            Td = self._check_pose(np.asarray(poses_at(np.array([t + cam.depth_time_offset_s])), float)[0])
            _, depth, cosang = self._render_flat(Td)
        return self._sensor_noise(rgb, depth, cosang, rng)

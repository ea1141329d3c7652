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

__all__ = ["Renderer", "pixel_rays", "depth_sigma", "object_mask", "GRAZING_DEG", "LIGHTS_W", "MAX_BLUR_SUBFRAMES"]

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


def pixel_rays(camera: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image coordinates: ``xn (W,) = (c - cx) / fx`` and ``yn (H,) = (r - cy) / fy``."""
    xn = (np.arange(camera.width, dtype=np.float64) - camera.cx) / camera.fx
    yn = (np.arange(camera.height, dtype=np.float64) - camera.cy) / camera.fy
    return xn, yn


def depth_sigma(camera: CameraConfig, z):
    """Depth noise standard deviation (m) at z-depth ``z`` (m): ``a + b (z - 0.4)^2``."""
    return camera.depth_noise_a + camera.depth_noise_b * (np.asarray(z) - 0.4) ** 2


# --------------------------------------------------------------------------------------------
# numba kernels (single-threaded loops over pixels)
# --------------------------------------------------------------------------------------------
@numba.njit(cache=True, nogil=True)
def _fill_rays(R, p, xn, yn, rays):
    """rays (H*W, 6) float32 <- [p_WC, R_WC d_C] for every pixel (row-major)."""
    W = xn.shape[0]
    for r in range(yn.shape[0]):
        y = yn[r]
        for c in range(W):
            x = xn[c]
            i = r * W + c
            rays[i, 0] = p[0]
            rays[i, 1] = p[1]
            rays[i, 2] = p[2]
            rays[i, 3] = R[0, 0] * x + R[0, 1] * y + R[0, 2]
            rays[i, 4] = R[1, 0] * x + R[1, 1] * y + R[1, 2]
            rays[i, 5] = R[2, 0] * x + R[2, 1] * y + R[2, 2]


@numba.njit(cache=True, nogil=True)
def _shell_or_rays(R, p, xn, yn, lo, hi, shell_ids, mask, rays, idx, t32, prim):
    """Split the pixels: those outside ``mask`` see the room shell (a convex box, intersected
    here analytically: ``t32``, ``prim`` = 2 * surface id); those inside get a ray in ``rays``
    (compacted; ``idx`` = their pixel index) for Embree. Returns the number of rays."""
    W = xn.shape[0]
    k = 0
    for r in range(yn.shape[0]):
        y = yn[r]
        for c in range(W):
            x = xn[c]
            i = r * W + c
            d0 = R[0, 0] * x + R[0, 1] * y + R[0, 2]
            d1 = R[1, 0] * x + R[1, 1] * y + R[1, 2]
            d2 = R[2, 0] * x + R[2, 1] * y + R[2, 2]
            if mask[i]:
                rays[k, 0] = p[0]
                rays[k, 1] = p[1]
                rays[k, 2] = p[2]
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
                    t = (hi[a] - p[a]) / da
                    if t < tmin:
                        tmin = t
                        face = shell_ids[a, 1]
                elif da < 0.0:
                    t = (lo[a] - p[a]) / da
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


@numba.njit(cache=True, nogil=True, inline="always")
def _texel(texels, off, w, i, j):
    v = texels[off + i * w + j]
    return (np.float32(v & 0xFF), np.float32((v >> 8) & 0xFF), np.float32((v >> 16) & 0xFF))


@numba.njit(cache=True, nogil=True)
def _shade(t32, prim, R, p, xn, yn, fx, N, D, EU, EV, U0, V0, light, texel_m, offs, widths, heights,
           texels, light_pos, light_int, rgb, depth, cosang):
    """Per pixel: refine the hit on its plane (float64), z-depth, |cos incidence|, shaded colour.

    rgb (H*W, 3) uint8, depth (H*W,) float32 (NaN on a miss), cosang (H*W,) float32 (0 on a miss).
    """
    W = xn.shape[0]
    L = offs.shape[0]
    for r in range(yn.shape[0]):
        y = yn[r]
        for c in range(W):
            i = r * W + c
            if not np.isfinite(t32[i]):
                rgb[i, 0] = 0
                rgb[i, 1] = 0
                rgb[i, 2] = 0
                depth[i] = np.nan
                cosang[i] = 0.0
                continue
            x = xn[c]
            s = prim[i] >> 1
            dx = R[0, 0] * x + R[0, 1] * y + R[0, 2]
            dy = R[1, 0] * x + R[1, 1] * y + R[1, 2]
            dz = R[2, 0] * x + R[2, 1] * y + R[2, 2]
            nx, ny, nz = N[s, 0], N[s, 1], N[s, 2]
            den = nx * dx + ny * dy + nz * dz
            if den == 0.0:
                den = 1e-12
            t = (D[s] - (nx * p[0] + ny * p[1] + nz * p[2])) / den
            hx, hy, hz = p[0] + t * dx, p[1] + t * dy, p[2] + t * dz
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
        self.shape = (camera.height, camera.width)
        n = camera.height * camera.width
        self._rays = np.empty((n, 6), np.float32)
        self._rays_t = o3d.core.Tensor.from_numpy(self._rays)  # shares memory with _rays
        self._idx = np.empty(n, np.int64)
        self.shell_shortcut = bool(shell_shortcut)
        # per-surface lighting: ambient + directional Lambert terms
        light = np.full(len(world.surfaces), AMBIENT)
        for d, intensity in LIGHTS_W:
            d = d / np.linalg.norm(d)
            light += intensity * np.clip(world.normals @ (-d), 0.0, None)
        self._light = light
        lay = world.layout
        self._light_pos = np.array([(lay.x_range[0] + lay.x_range[1]) / 2, (lay.y_range[0] + lay.y_range[1]) / 2,
                                    -lay.height + POINT_LIGHT[1]])
        self._cos_min = float(np.sin(np.radians(GRAZING_DEG)))

    # ----------------------------------------------------------------------------------------
    def _check_pose(self, T_WC) -> np.ndarray:
        T = np.asarray(T_WC, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_WC must be a finite 4x4 pose matrix, got shape {T.shape}")
        R = T[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-6:
            raise ValueError("T_WC's rotation block is not orthonormal")
        return T

    def _cast(self, R, p):
        """First hits of all pixel rays: (t32 (H*W,) float32 ray parameter, inf on a miss;
        primitive ids (H*W,) uint32 = 2 * surface id [+ 1])."""
        lo, hi = self.world.shell_bounds
        inside = bool(np.all(p > lo + 1e-6) and np.all(p < hi - 1e-6))
        if not (self.shell_shortcut and inside):
            _fill_rays(R, p, self.xn, self.yn, self._rays)
            res = self.world.scene.cast_rays(self._rays_t, nthreads=self.nthreads)
            return res["t_hit"].numpy(), res["primitive_ids"].numpy()
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p
        mask = object_mask(self.world.object_boxes, T, self.camera)
        n = mask.shape[0]
        t32 = np.empty(n, np.float32)
        prim = np.empty(n, np.uint32)
        k = _shell_or_rays(R, p, self.xn, self.yn, lo, hi, self.world.shell_ids, mask, self._rays,
                           self._idx, t32, prim)
        if k:
            res = self.world.scene.cast_rays(o3d.core.Tensor.from_numpy(self._rays[:k]), nthreads=self.nthreads)
            _scatter(self._idx[:k], res["t_hit"].numpy(), res["primitive_ids"].numpy(), t32, prim)
        return t32, prim

    def _render_flat(self, T_WC):
        """(rgb (H*W, 3) uint8, depth (H*W,) float32, cos incidence (H*W,) float32)."""
        R = np.ascontiguousarray(T_WC[:3, :3])
        p = np.ascontiguousarray(T_WC[:3, 3])
        t32, prim = self._cast(R, p)
        n = t32.shape[0]
        rgb = np.empty((n, 3), np.uint8)
        depth = np.empty(n, np.float32)
        cosang = np.empty(n, np.float32)
        w, a = self.world, self.world.atlas
        _shade(t32, prim, R, p, self.xn, self.yn, float(self.camera.fx), w.normals, w.plane_d, w.eu, w.ev,
               w.u0, w.v0, self._light, a.texel_m, a.offset, a.width, a.height, a.texels,
               self._light_pos, float(POINT_LIGHT[0]), rgb, depth, cosang)
        return rgb, depth, cosang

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

    def render_sensor(self, T_WC, rng: np.random.Generator, T_WC_end=None) -> tuple[np.ndarray, np.ndarray]:
        """Sensor image at pose ``T_WC`` (start of exposure when ``T_WC_end`` is given).

        Returns ``rgb (H, W, 3) uint8`` and measured z-depth ``(H, W) float32`` (m, NaN = hole).
        Random draws come from ``rng`` only, in a fixed order and a fixed amount per call (whatever
        the pose or blur), so equal generators give equal images and frame streams stay aligned.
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
        flat = rgb.reshape(-1)
        if cam.image_noise_std > 0:
            _add_image_noise(flat, rng.integers(0, 65536, flat.shape[0], dtype=np.uint16), NORMAL_TABLE,
                             np.float32(cam.image_noise_std))
        out = np.empty_like(depth)
        _depth_sensor(depth, cosang, rng.integers(0, 65536, depth.shape[0], dtype=np.uint16), NORMAL_TABLE,
                      rng.random(depth.shape[0], dtype=np.float32), np.float32(cam.depth_hole_prob),
                      float(cam.depth_noise_a), float(cam.depth_noise_b), self._cos_min,
                      float(cam.depth_min), float(cam.depth_max), out)
        return rgb.reshape(H, W, 3), out.reshape(H, W)

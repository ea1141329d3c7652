"""Measure a Kinect v1 from a real TUM RGB-D recording: the numbers behind the simulator's ``kinect`` profile.

    python -m tools.kinect_profile DATA [--frames N] [--json OUT]

``DATA`` is a TUM RGB-D folder (``rgb.txt``, ``depth.txt``, ``groundtruth.txt``, ``rgb/``, ``depth/``;
e.g. ``tum-rgbd-fr1-rpy-15hz``, freiburg1 Kinect, published colour calibration fx 517.3, fy 516.5,
cx 318.6, cy 255.3, d = 0.2624 -0.9531 -0.0054 0.0026 1.1633). Every fitted parameter is printed
with a standard error, beside the value the ``kinect`` profile (:mod:`tools.sim.render`) uses.
Standard errors come from the spread of per-frame (or per-pair) estimates: ``std / sqrt(n)``.

What is measured, and how (frames: C = the colour camera, OpenCV optical; z in m):

1. Depth quantisation: the Kinect measures disparity in 1/8 px steps, so the depth levels it can
   report are equally spaced in inverse depth, ``1/z_k = 1/z_0 - k q``, i.e. a step of ``q z^2``.
   ``q`` (1/m) is the median spacing of the distinct values of ``1/z`` in each frame (z > 1 m, where
   the step exceeds the millimetre storage); ``1 / (8 q)`` is the equivalent ``f b`` (px m).
2. Depth noise vs range: each frame is cut into 12 x 12 px patches; a plane is fitted to each (a
   plane is linear in inverse depth: ``1/z = a x_n + b y_n + c``) and the residual std in z is taken.
   Curved or edge patches have larger residuals, so per range bin the 20th percentile of the patch
   std is the noise floor. Fitted: ``sigma(z) = s2 z^2`` (total, quantisation included) and the
   part that is not quantisation, ``s2_noise = sqrt(s2^2 - q^2 / 12)``.
3. Spatial correlation of the depth noise: the lag-1/2/4 px autocorrelation of the plane residuals
   of the 20 % flattest patches (Kinect's block matching makes neighbouring pixels share errors).
4. Holes: the fraction of zero depth per patch vs the patch's median depth and vs the incidence
   angle of its fitted plane; the nearest and farthest depth reported; holes vs distance to the
   nearest depth edge (a jump > 8 % of z between neighbours), on the far (background) side to the
   left and to the right of the edge (the IR projector's shadow falls on one side); flying pixels
   (valid pixels at an edge whose depth lies more than 3 sigma from both sides).
5. Colour noise: per channel, the residual std of a plane fitted to 8 x 8 px patches, the 10th
   percentile per brightness bin, corrected for the percentile's bias (chi distribution with 61
   degrees of freedom); fitted ``std^2 = n0^2 + k I`` (I in grey levels).
6. Motion blur, exposure, rolling shutter and the truth's time offset: for image pairs (a sharp
   reference k, a target j within 3 frames), the target is synthesised from the undistorted
   reference by the ground-truth motion (homography of the rotation plus the translation at the
   median depth), each row r at ``t_j + dt_gt + (r / H - 1/2) t_ro`` (rolling shutter, read-out time
   ``t_ro``) averaged over ``[-T/2, T/2]`` (box exposure T), with a gain and offset fitted; per pair
   the ``(dt_gt, t_ro, T)`` of the smallest residual on a grid. Medians over pairs.
7. Exposure/gain changes: the log-ratio of the mean brightness of consecutive frames over their
   overlap (after warping by the truth): its std, the lag-1 correlation and the share of steps
   above 5 %, fitted as a first-order Gauss-Markov log gain (std, time constant).
9. Fixed depth pattern (:func:`depth_fixed_pattern`): the inverse-depth residual of 48 px planes that
   repeats at the same pixel in the first and the second half of the frames (the Kinect's
   low-frequency depth distortion): its rms from the cross-product of the two halves' mean maps (noise
   cancels), and its correlation length.
8. Colour-depth time offset: the pairing's nominal ``t_depth - t_rgb``, and a check of which instant
   the depth image belongs to: the shift between depth edges and colour edges along the image
   motion, regressed on the image velocity (slope = effective time offset in s; the nominal offset
   predicts the slope ``mean(t_depth - t_rgb)`` when the depth was exposed at its own stamp).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

__all__ = ["TumSequence", "load", "depth_quantisation", "depth_patches", "fit_depth_noise", "hole_stats",
           "edge_stats", "plane_residual_map", "depth_fixed_pattern", "colour_noise", "blur_fit", "gain_changes", "depth_colour_offset", "main",
           "FR1_K", "FR1_DIST"]

#: TUM's calibration of the freiburg1 Kinect's colour camera (px) and its plumb_bob distortion.
FR1_K = np.array([[517.3, 0.0, 318.6], [0.0, 516.5, 255.3], [0.0, 0.0, 1.0]])
FR1_DIST = np.array([0.2624, -0.9531, -0.0054, 0.0026, 1.1633])
PATCH = 12


class TumSequence:
    """Stamps, file names and the ground truth of a TUM RGB-D folder (camera: fr1's calibration)."""

    K = FR1_K
    dist = FR1_DIST

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        for name in ("rgb.txt", "depth.txt", "groundtruth.txt"):
            if not (self.folder / name).is_file():
                raise ValueError(f"{self.folder}: no {name} (not a TUM RGB-D folder)")
        self.t_rgb, self.rgb_files = self._list("rgb.txt")
        self.t_depth, self.depth_files = self._list("depth.txt")
        if len(self.t_rgb) < 10 or len(self.t_depth) < 10:
            raise ValueError(f"{self.folder}: fewer than 10 images")
        # pair each colour image with the nearest depth map (TUM associate.py, limit 0.02 s)
        j = np.clip(np.searchsorted(self.t_depth, self.t_rgb), 1, len(self.t_depth) - 1)
        j = np.where(np.abs(self.t_depth[j - 1] - self.t_rgb) < np.abs(self.t_depth[j] - self.t_rgb), j - 1, j)
        self.pair = j
        self.pair_dt = self.t_depth[j] - self.t_rgb
        gt = np.loadtxt(self.folder / "groundtruth.txt", comments="#")
        if gt.ndim != 2 or gt.shape[1] != 8:
            raise ValueError(f"{self.folder}/groundtruth.txt: expected 8 columns t tx ty tz qx qy qz qw")
        self.gt = gt

    def _list(self, name):
        t, f = [], []
        for line in (self.folder / name).read_text().splitlines():
            if line.startswith("#") or not line.strip():
                continue
            a = line.split()
            t.append(float(a[0]))
            f.append(a[1])
        return np.array(t), f

    def rgb(self, i: int) -> np.ndarray:
        import cv2

        im = cv2.imread(str(self.folder / self.rgb_files[i]), cv2.IMREAD_COLOR)
        if im is None:
            raise ValueError(f"cannot read {self.rgb_files[i]}")
        return im[:, :, ::-1].copy()

    def depth(self, i: int) -> np.ndarray:
        """Depth (m, 0 = none) paired with colour image i."""
        import cv2

        d = cv2.imread(str(self.folder / self.depth_files[self.pair[i]]), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise ValueError(f"cannot read {self.depth_files[self.pair[i]]}")
        return d.astype(np.float64) / 5000.0

    def pose(self, t) -> np.ndarray:
        """T_WC (4, 4) of the colour camera at time t (s; ground truth interpolated, slerp)."""
        from scipy.spatial.transform import Rotation, Slerp

        g = self.gt
        t = float(np.clip(t, g[0, 0], g[-1, 0]))
        k = int(np.clip(np.searchsorted(g[:, 0], t) - 1, 0, len(g) - 2))
        s = (t - g[k, 0]) / (g[k + 1, 0] - g[k, 0])
        R = Slerp([0.0, 1.0], Rotation.from_quat(g[k:k + 2, 4:8]))([s]).as_matrix()[0]
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = (1 - s) * g[k, 1:4] + s * g[k + 1, 1:4]
        return T

    def angular_rate(self, t, h: float = 0.01) -> np.ndarray:
        """omega_C (rad/s, in C) at t by a central difference of the truth over +-h."""
        from shared.geometry import so3_log

        return so3_log(self.pose(t - h)[:3, :3].T @ self.pose(t + h)[:3, :3]) / (2 * h)

    def velocity(self, t, h: float = 0.01) -> np.ndarray:
        """v_C (m/s, in C)."""
        T0, T1 = self.pose(t - h), self.pose(t + h)
        return T0[:3, :3].T @ (T1[:3, 3] - T0[:3, 3]) / (2 * h)


class BagSequence(TumSequence):
    """The same interface over a relnav recording (bag + vehicle.toml + truth.csv), e.g. a flight
    of ``relnav simulate --camera-profile kinect``: the declared camera's K and distortion, the
    colour camera's true pose ``T_WB T_BC`` (the true mounting from calibration_truth.toml when
    there is one), depth paired with its colour image (one stamp)."""

    def __init__(self, folder: Path):
        import tomllib

        from shared.bag import read_bag, read_truth, read_vehicle
        from shared.geometry import pose_from_quat, quat_to_rot_batch
        from shared.messages import RgbdFrame

        self.folder = Path(folder)
        if not (self.folder / "truth.csv").is_file():
            raise ValueError(f"{self.folder}: no truth.csv (needs a simulated recording)")
        v = read_vehicle(self.folder)
        c = v.camera
        self.K = c.K
        self.dist = np.asarray(c.distortion, float)
        T_BC = c.T_BC
        cal = self.folder / "calibration_truth.toml"
        if cal.is_file():
            ct = tomllib.loads(cal.read_text())["camera"]
            T_BC = pose_from_quat(ct["p_BC"], ct["q_BC_xyzw"])
        self._rgb, self._depth, t = [], [], []
        for m in read_bag(self.folder, v):
            if isinstance(m, RgbdFrame):
                t.append(m.t)
                self._rgb.append(np.frombuffer(m.color, np.uint8).reshape(m.height, m.width, 3))
                self._depth.append(np.frombuffer(m.depth, "<u2").reshape(m.height, m.width))
        if len(t) < 10:
            raise ValueError(f"{self.folder}: fewer than 10 RGB-D frames")
        self.t_rgb = self.t_depth = np.array(t)
        self.pair = np.arange(len(t))
        self.pair_dt = np.zeros(len(t))
        tr = read_truth(self.folder)
        T = np.tile(np.eye(4), (len(tr["t"]), 1, 1))
        T[:, :3, :3] = quat_to_rot_batch(tr["q_WB_xyzw"])
        T[:, :3, 3] = tr["p_W"]
        T = T @ T_BC
        q = np.array([_quat_xyzw(R) for R in T[:, :3, :3]])
        self.gt = np.concatenate([tr["t"][:, None], T[:, :3, 3], q], 1)

    def rgb(self, i: int) -> np.ndarray:
        return self._rgb[i]

    def depth(self, i: int) -> np.ndarray:
        return self._depth[i].astype(np.float64) / 1000.0


def _quat_xyzw(R):
    from shared.geometry import quat_from_rot

    return quat_from_rot(R)


def load(folder) -> TumSequence:
    """A TUM RGB-D folder, or a relnav recording with truth (:class:`BagSequence`)."""
    p = Path(folder)
    if (p / "rgb.txt").is_file():
        return TumSequence(p)
    if (p / "truth.csv").is_file() and (p / "vehicle.toml").is_file():
        return BagSequence(p)
    raise ValueError(f"{p}: neither a TUM RGB-D folder (rgb.txt, depth.txt, groundtruth.txt) nor a relnav "
                     "recording with truth.csv")


def _se(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.std(x, ddof=1) / math.sqrt(len(x))) if len(x) > 1 else float("nan")


# --------------------------------------------------------------------------------------------
# 1. quantisation
# --------------------------------------------------------------------------------------------
def depth_quantisation(depths: list[np.ndarray], z_lo: float = 1.0, z_hi: float = 3.5) -> tuple[float, float]:
    """(q, se) in 1/m: spacing of the distinct inverse-depth levels of each frame, median over frames."""
    per = []
    for d in depths:
        u = np.unique(d[(d > z_lo) & (d < z_hi)])
        if len(u) < 10:
            continue
        inv = np.sort(1.0 / u)
        g = np.diff(inv)
        g1 = g[g < 1.5 * np.median(g)]  # single steps (a missing level doubles the gap)
        per.append(np.median(g1))
    return float(np.median(per)), _se(per)


# --------------------------------------------------------------------------------------------
# 2.-4. depth patches
# --------------------------------------------------------------------------------------------
def depth_patches(d: np.ndarray, K: np.ndarray, P: int = PATCH, min_valid: float = 0.6):
    """Per P x P patch: median z (m), residual std (m), hole fraction, |cos incidence|, residual
    lag autocorrelations (lags 1, 2, 4 px along rows) of a plane fitted in inverse depth.
    Patches with fewer than ``min_valid`` valid pixels get z and std NaN (hole fraction kept)."""
    H, W = d.shape
    h, w = H // P, W // P
    d = d[:h * P, :w * P]
    xn = (np.arange(w * P) - K[0, 2]) / K[0, 0]
    yn = (np.arange(h * P) - K[1, 2]) / K[1, 1]
    X = np.broadcast_to(xn[None, :], d.shape).reshape(h, P, w, P).transpose(0, 2, 1, 3).reshape(h * w, P * P)
    Y = np.broadcast_to(yn[:, None], d.shape).reshape(h, P, w, P).transpose(0, 2, 1, 3).reshape(h * w, P * P)
    Z = d.reshape(h, P, w, P).transpose(0, 2, 1, 3).reshape(h * w, P * P)
    m = Z > 0
    holes = 1.0 - m.mean(1)
    inv = np.where(m, 1.0 / np.where(m, Z, 1.0), 0.0)
    A = np.stack([X, Y, np.ones_like(X)], -1) * m[..., None]
    N = np.einsum("nki,nkj->nij", A, A)
    b = np.einsum("nki,nk->ni", A, inv)
    ok = m.mean(1) >= min_valid
    coef = np.full((h * w, 3), np.nan)
    coef[ok] = np.linalg.solve(N[ok] + 1e-12 * np.eye(3), b[ok][..., None])[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        pred = 1.0 / np.einsum("nki,ni->nk", np.stack([X, Y, np.ones_like(X)], -1), coef)
        res = np.where(m, Z - pred, np.nan)
        std = np.sqrt(np.nansum(res ** 2, 1) / np.maximum(m.sum(1) - 3, 1))
        zmed = np.nanmedian(np.where(m, Z, np.nan), 1) if ok.any() else np.full(h * w, np.nan)
        xc, yc = X.mean(1), Y.mean(1)
        ray = np.stack([xc, yc, np.ones_like(xc)], 1)
        cos = np.abs(np.sum(coef * ray, 1)) / (np.linalg.norm(coef, axis=1) * np.linalg.norm(ray, axis=1))
    std[~ok] = np.nan
    zmed[~ok] = np.nan
    # autocorrelation of the residuals along rows inside each patch
    R = res.reshape(h * w, P, P)
    ac = []
    for lag in (1, 2, 4):
        a, bb = R[:, :, :-lag], R[:, :, lag:]
        v = np.isfinite(a) & np.isfinite(bb)
        num = np.nansum(np.where(v, a * bb, 0), (1, 2))
        den = np.sqrt(np.nansum(np.where(v, a * a, 0), (1, 2)) * np.nansum(np.where(v, bb * bb, 0), (1, 2)))
        with np.errstate(divide="ignore", invalid="ignore"):
            ac.append(np.where(ok, num / den, np.nan))
    return zmed, std, holes, cos, np.stack(ac, 1)


def fit_depth_noise(zmed, std, q: float, edges=None, pct: float = 20.0):
    """Per range bin the ``pct`` percentile of patch std; fits ``sigma = s2 z^2`` (weighted LS).
    Returns (s2, se, table rows (z_centre, sigma, n))."""
    edges = np.arange(0.6, 3.61, 0.25) if edges is None else edges
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        s = std[(zmed >= lo) & (zmed < hi) & np.isfinite(std)]
        if len(s) >= 30:
            rows.append((0.5 * (lo + hi), float(np.percentile(s, pct)), len(s)))
    return rows


def _fit_z2(rows):
    z = np.array([r[0] for r in rows])
    s = np.array([r[1] for r in rows])
    # sigma / z^2 per bin; the weighted mean (weights z^4 / sigma^2 ~ equal relative errors)
    k = s / z ** 2
    return float(np.mean(k)), float(np.std(k, ddof=1) / math.sqrt(len(k)))


def hole_stats(zmed, holes, cos):
    """Hole fraction vs range (bins of 0.5 m) and vs incidence angle (deg)."""
    by_z = []
    for lo in np.arange(0.5, 4.0, 0.5):
        s = holes[(zmed >= lo) & (zmed < lo + 0.5)]
        if len(s) >= 30:
            by_z.append((lo + 0.25, float(s.mean()), _se(s), len(s)))
    ang = np.degrees(np.arccos(np.clip(cos, 0, 1)))
    by_a = []
    for lo in range(0, 90, 10):
        s = holes[(ang >= lo) & (ang < lo + 10) & np.isfinite(zmed)]
        if len(s) >= 30:
            by_a.append((lo + 5, float(s.mean()), _se(s), len(s)))
    return by_z, by_a


def edge_stats(d: np.ndarray, s2: float, max_dist: int = 8):
    """Holes beside horizontal depth jumps (> 8 % of z): per distance 1..max_dist px on the far
    (background) side, left and right of the jump, the fraction of holes; and the fraction of
    flying pixels (depth > 3 sigma from both sides) among the pixels next to a jump."""
    H, W = d.shape
    left = {k: [] for k in range(1, max_dist + 1)}
    right = {k: [] for k in range(1, max_dist + 1)}
    n_edge = n_fly = 0
    for r in range(0, H, 2):
        row = d[r]
        v = np.flatnonzero(row > 0)
        if len(v) < 20:
            continue
        # consecutive valid pixels (possibly with holes between) that jump
        a, b = v[:-1], v[1:]
        za, zb = row[a], row[b]
        jump = np.abs(za - zb) > 0.08 * np.minimum(za, zb)
        jump &= (b - a) <= 2 * max_dist
        for i in np.flatnonzero(jump):
            ia, ib = a[i], b[i]
            if za[i] < zb[i]:  # foreground on the left, background on the right
                for k in range(1, max_dist + 1):
                    c = ia + k
                    if c < W:
                        right[k].append(row[c] == 0)
            else:  # foreground on the right, background on the left
                for k in range(1, max_dist + 1):
                    c = ib - k
                    if c >= 0:
                        left[k].append(row[c] == 0)
        # flying pixels: a valid pixel with a valid 3-px neighbour each side that differ by > 8 %
        z = row
        c = np.arange(3, W - 3)
        zl, zr, zc = z[c - 3], z[c + 3], z[c]
        ok = (zl > 0) & (zr > 0) & (zc > 0) & (np.abs(zl - zr) > 0.08 * np.minimum(zl, zr))
        sig = 3 * s2 * zc ** 2 + 0.003
        fly = ok & (np.abs(zc - zl) > sig) & (np.abs(zc - zr) > sig)
        n_edge += int(ok.sum())
        n_fly += int(fly.sum())
    L = [float(np.mean(left[k])) if left[k] else float("nan") for k in range(1, max_dist + 1)]
    Rr = [float(np.mean(right[k])) if right[k] else float("nan") for k in range(1, max_dist + 1)]
    return L, Rr, (n_fly / n_edge if n_edge else float("nan"))


def plane_residual_map(d: np.ndarray, K: np.ndarray, P: int = 48, max_rms: float = 4e-3) -> np.ndarray:
    """Inverse-depth residual (1/m, H x W, NaN elsewhere) of planes ``1/z = a x_n + b y_n + c`` fitted
    to P x P px patches (on a grid of step P / 2; a pixel keeps the first patch's residual) with at
    least 90 % valid depth and a residual rms below ``max_rms`` 1/m (planar surfaces only)."""
    H, W = d.shape
    xn = (np.arange(W) - K[0, 2]) / K[0, 0]
    yn = (np.arange(H) - K[1, 2]) / K[1, 1]
    inv = np.where(d > 0, 1.0 / np.where(d > 0, d, 1.0), np.nan)
    out = np.full((H, W), np.nan)
    for r0 in range(0, H - P + 1, P // 2):
        for c0 in range(0, W - P + 1, P // 2):
            z = inv[r0:r0 + P, c0:c0 + P]
            m = np.isfinite(z)
            if m.mean() < 0.9:
                continue
            X, Y = np.meshgrid(xn[c0:c0 + P], yn[r0:r0 + P])
            A = np.stack([X[m], Y[m], np.ones(int(m.sum()))], 1)
            coef, *_ = np.linalg.lstsq(A, z[m], rcond=None)
            res = z[m] - A @ coef
            if np.sqrt(np.mean(res ** 2)) > max_rms:
                continue
            block = np.full((P, P), np.nan)
            block[m] = res
            sub = out[r0:r0 + P, c0:c0 + P]
            out[r0:r0 + P, c0:c0 + P] = np.where(np.isfinite(sub), sub, block)
    return out


def depth_fixed_pattern(depths: list[np.ndarray], K: np.ndarray, P: int = 48, min_obs: int = 3,
                        block: int = 40, lag: int = 4) -> dict:
    """The part of the depth error that stays at its pixel from frame to frame (a Kinect's
    low-frequency depth distortion), in inverse depth (1/m).

    Each frame's plane residual map (:func:`plane_residual_map`, 48 px planes); the mean map of the
    first half of the frames ``M_a`` and of the second half ``M_b`` (pixels seen planar in at least
    ``min_obs`` frames of each half). Frame noise is independent between the halves, so
    ``v = mean((M_a - mean M_a)(M_b - mean M_b))`` estimates the variance of the fixed pattern alone;
    ``rms = sqrt(v)``, its standard error by the jackknife over ``block`` x ``block`` px blocks. The
    same cross-product at a shift of ``lag`` px (rows and columns, averaged) over ``v`` is the
    pattern's correlation at that lag; for Gaussian-smoothed white noise of sigma s it is
    ``exp(-lag^2 / (4 s^2))``, so ``s = lag / (2 sqrt(-ln rho))`` (px). Also the rms of the mean of
    all frames (noise included) and of one frame's residual, for comparison."""
    n = len(depths)
    if n < 2 * min_obs:
        raise ValueError(f"depth_fixed_pattern: {n} frames, need at least {2 * min_obs}")
    H, W = depths[0].shape
    S = np.zeros((2, H, W))
    C = np.zeros((2, H, W))
    frame_rms = []
    for k, d in enumerate(depths):
        r = plane_residual_map(d, K, P)
        v = np.isfinite(r)
        h = 0 if k < n // 2 else 1
        S[h][v] += r[v]
        C[h][v] += 1
        if v.any():
            frame_rms.append(float(np.sqrt(np.mean(r[v] ** 2))))
    ok = (C[0] >= min_obs) & (C[1] >= min_obs)
    if ok.sum() < 10 * block * block:
        raise ValueError(f"depth_fixed_pattern: only {int(ok.sum())} pixels seen planar in both halves")
    Ma = np.where(ok, S[0] / np.maximum(C[0], 1), np.nan)
    Mb = np.where(ok, S[1] / np.maximum(C[1], 1), np.nan)
    Ma -= np.nanmean(Ma)
    Mb -= np.nanmean(Mb)
    prod = Ma * Mb
    # jackknife over blocks
    hb, wb = H // block, W // block
    sums, cnts = [], []
    for i in range(hb):
        for j in range(wb):
            x = prod[i * block:(i + 1) * block, j * block:(j + 1) * block]
            f = np.isfinite(x)
            if f.sum() > 0:
                sums.append(float(x[f].sum()))
                cnts.append(int(f.sum()))
    sums, cnts = np.array(sums), np.array(cnts)
    v = float(sums.sum() / cnts.sum())
    jk = (sums.sum() - sums) / (cnts.sum() - cnts)
    v_se = float(math.sqrt((len(jk) - 1) / len(jk) * np.sum((jk - jk.mean()) ** 2)))
    rms = math.sqrt(max(v, 0.0))
    rms_se = v_se / (2 * rms) if rms > 0 else float("nan")
    lagged = []
    for a, b in ((Ma[:, :-lag], Mb[:, lag:]), (Ma[:-lag], Mb[lag:]), (Mb[:, :-lag], Ma[:, lag:]), (Mb[:-lag], Ma[lag:])):
        x = a * b
        lagged.append(float(np.nanmean(x)))
    rho = float(np.mean(lagged) / v) if v > 0 else float("nan")
    sigma_px = lag / (2 * math.sqrt(-math.log(rho))) if 0 < rho < 1 else float("nan")
    mean_all = np.where(ok, (S[0] + S[1]) / np.maximum(C[0] + C[1], 1), np.nan)
    return {"rms_inv_m": (rms, rms_se), "lag_corr": (lag, rho), "sigma_px": sigma_px, "pixels": int(ok.sum()),
            "mean_map_rms_inv_m": float(np.nanstd(mean_all)), "frame_residual_rms_inv_m": float(np.median(frame_rms)),
            "frames": n}


# --------------------------------------------------------------------------------------------
# 5. colour noise
# --------------------------------------------------------------------------------------------
def colour_noise(rgbs: list[np.ndarray], P: int = 8, pct: float = 10.0):
    """Per channel and brightness bin (32 grey levels wide): the noise std (grey levels)."""
    from scipy.stats import chi

    dof = P * P - 3
    corr = math.sqrt(chi.ppf(pct / 100.0, dof) ** 2 / dof)  # the percentile of the std in sigma units
    xs = np.arange(P) - (P - 1) / 2
    A = np.stack([np.repeat(xs, P), np.tile(xs, P), np.ones(P * P)], 1)
    Pinv = np.linalg.pinv(A)
    out = {}
    for ch in range(3):
        stds, means = [], []
        for im in rgbs:
            x = im[:, :, ch].astype(np.float64)
            H, W = x.shape
            h, w = H // P, W // P
            p = x[:h * P, :w * P].reshape(h, P, w, P).transpose(0, 2, 1, 3).reshape(-1, P * P)
            coef = p @ Pinv.T
            res = p - coef @ A.T
            stds.append(np.sqrt((res ** 2).sum(1) / dof))
            means.append(p.mean(1))
        stds, means = np.concatenate(stds), np.concatenate(means)
        rows = []
        for lo in range(16, 240, 32):
            s = stds[(means >= lo) & (means < lo + 32) & (means > 8) & (means < 247)]
            if len(s) >= 200:
                rows.append((lo + 16, float(np.percentile(s, pct)) / corr, len(s)))
        out["RGB"[ch]] = rows
    return out


def _fit_shot(rows):
    """std^2 = n0^2 + k I, least squares over the bins: (n0, k)."""
    I = np.array([r[0] for r in rows], float)
    v = np.array([r[1] for r in rows], float) ** 2
    A = np.stack([np.ones_like(I), I], 1)
    c, *_ = np.linalg.lstsq(A, v, rcond=None)
    return float(math.sqrt(max(c[0], 0.0))), float(c[1])


# --------------------------------------------------------------------------------------------
# 6. blur, exposure, rolling shutter, truth offset
# --------------------------------------------------------------------------------------------
def _undistort_grey(seq: TumSequence, i: int, scale: float = 0.5):
    import cv2

    K = seq.K.copy()
    g = cv2.cvtColor(seq.rgb(i), cv2.COLOR_RGB2GRAY).astype(np.float32)
    Ks = K.copy()
    Ks[:2] *= scale
    Ks[0, 2] = (K[0, 2] + 0.5) * scale - 0.5
    Ks[1, 2] = (K[1, 2] + 0.5) * scale - 0.5
    u = cv2.undistort(g, K, seq.dist, newCameraMatrix=K)
    u = cv2.resize(u, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return u, Ks


def _synth(ref, Kr, T_WCk, poses_rows, z_plane, n_sub):
    """Target image from the reference: per row band, the average over sub-exposure poses of the
    plane-induced homography warp (fronto-parallel plane at z_plane in the reference camera)."""
    import cv2

    H, W = ref.shape
    Kinv = np.linalg.inv(Kr)
    out = np.zeros_like(ref)
    for (r0, r1), poses in poses_rows:
        acc = np.zeros((r1 - r0, W), np.float32)
        for T_WCj in poses:
            T = np.linalg.inv(T_WCk) @ T_WCj  # C_j in C_k
            R, t = T[:3, :3], T[:3, 3]
            # x_k ~ K (R x_j z_j + t) ; plane in k: n^T X = z_plane, n = e_z -> X_j depth from plane
            # homography from j to k for points on the plane: H = K (R + t n_j^T / d_j) K^-1
            n_j = R.T @ np.array([0.0, 0.0, 1.0])
            d_j = z_plane - t[2]
            Hm = Kr @ (R + np.outer(t, n_j) / d_j) @ Kinv
            S = np.array([[1, 0, 0], [0, 1, r0], [0, 0, 1]], float)
            acc += cv2.warpPerspective(ref, Hm @ S, (W, r1 - r0), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                       borderValue=np.nan)
        out[r0:r1] = acc / len(poses)
    return out


def blur_fit(seq: TumSequence, n_pairs: int = 24, rng_seed: int = 0, verbose: bool = False):
    """Per pair (sharp reference, fast target): the best (dt_gt, t_ro, T_exp) on a grid.
    Returns a list of dicts (one per pair)."""
    rates = np.array([np.linalg.norm(seq.angular_rate(t)) for t in seq.t_rgb])
    n = len(seq.t_rgb)
    pairs = []
    for j in np.argsort(-rates):
        if rates[j] < np.radians(60):
            break
        cand = [k for k in range(max(0, j - 3), min(n, j + 4)) if k != j]
        k = min(cand, key=lambda k: rates[k])
        if rates[k] < 0.6 * rates[j]:
            pairs.append((k, j))
        if len(pairs) >= n_pairs:
            break
    results = []
    dt_grid = np.arange(-0.03, 0.0301, 0.005)
    ro_grid = np.arange(0.0, 0.0501, 0.005)
    T_grid = np.arange(0.0, 0.0501, 0.005)
    bands = 12
    for k, j in pairs:
        ref, Ks = _undistort_grey(seq, k)
        tgt, _ = _undistort_grey(seq, j)
        H, W = ref.shape
        dk = seq.depth(k)
        z_plane = float(np.median(dk[dk > 0])) if np.any(dk > 0) else 2.0
        edges = np.linspace(0, H, bands + 1).astype(int)
        best = None

        def cost(dt, ro, T):
            T_WCk = seq.pose(seq.t_rgb[k] + dt)
            rows = []
            n_sub = max(1, int(round(T / 0.0025)) + 1)
            for b in range(bands):
                r0, r1 = edges[b], edges[b + 1]
                tr = seq.t_rgb[j] + dt + ((r0 + r1) / 2 / H - 0.5) * ro
                offs = np.linspace(-T / 2, T / 2, n_sub) if n_sub > 1 else [0.0]
                rows.append(((r0, r1), [seq.pose(tr + o) for o in offs]))
            syn = _synth(ref, Ks, T_WCk, rows, z_plane, n_sub)
            m = np.isfinite(syn)
            m[:8], m[-8:], m[:, :8], m[:, -8:] = False, False, False, False
            if m.mean() < 0.3:
                return np.inf
            a, b = syn[m], tgt[m]
            A = np.stack([a, np.ones_like(a)], 1)
            c, *_ = np.linalg.lstsq(A, b, rcond=None)
            return float(np.mean((b - A @ c) ** 2))

        # coordinate search: dt with T=0.01, ro=0.02; then ro; then T; then dt again
        cur = [0.0, 0.02, 0.01]
        grids = [dt_grid, ro_grid, T_grid]
        for it in range(2):
            for p in range(3):
                vals = []
                for v in grids[p]:
                    x = list(cur)
                    x[p] = float(v)
                    vals.append(cost(*x))
                cur[p] = float(grids[p][int(np.argmin(vals))])
        best = dict(k=k, j=j, rate_dps=float(np.degrees(rates[j])), dt_gt=cur[0], t_ro=cur[1], T_exp=cur[2])
        if verbose:
            print("  pair", best, file=sys.stderr)
        results.append(best)
    return results


# --------------------------------------------------------------------------------------------
# 7. gain changes
# --------------------------------------------------------------------------------------------
def gain_changes(seq: TumSequence, dt_gt: float = 0.0):
    """log mean-brightness ratio of consecutive frames over their overlap (rotation warp)."""
    import cv2

    logs = []
    prev = None
    for i in range(len(seq.t_rgb)):
        cur, Ks = _undistort_grey(seq, i, scale=0.25)
        if prev is not None:
            T = np.linalg.inv(seq.pose(seq.t_rgb[i - 1] + dt_gt)) @ seq.pose(seq.t_rgb[i] + dt_gt)
            Hm = Ks @ T[:3, :3] @ np.linalg.inv(Ks)
            w = cv2.warpPerspective(prev, Hm, cur.shape[::-1], flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                    borderValue=np.nan)
            m = np.isfinite(w) & (cur > 10) & (cur < 245) & (w > 10) & (w < 245)
            if m.mean() > 0.3:
                logs.append(math.log(cur[m].mean() / w[m].mean()))
            else:
                logs.append(np.nan)
        prev = cur
    return np.array(logs)


# --------------------------------------------------------------------------------------------
# 8. colour-depth offset
# --------------------------------------------------------------------------------------------
def depth_colour_offset(seq: TumSequence, max_frames: int = 200):
    """Regress the horizontal/vertical shift (px) between the depth-edge map and the colour-edge
    map on the image velocity (px/s) at the centre: slope = effective (t_depth - t_colour) (s)."""
    import cv2

    xs, ys, nominal = [], [], []
    idx = np.linspace(0, len(seq.t_rgb) - 1, min(max_frames, len(seq.t_rgb))).astype(int)
    f = seq.K[0, 0]
    for i in idx:
        rgb = seq.rgb(i)
        d = seq.depth(i)
        g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
        gx = cv2.Sobel(cv2.GaussianBlur(g, (5, 5), 1.5), cv2.CV_32F, 1, 0)
        gy = cv2.Sobel(cv2.GaussianBlur(g, (5, 5), 1.5), cv2.CV_32F, 0, 1)
        dd = np.where(d > 0, d, np.nan)
        dz = cv2.GaussianBlur(np.nan_to_num(np.log(np.where(d > 0, d, 1.0))).astype(np.float32), (5, 5), 1.5)
        dx = cv2.Sobel(dz, cv2.CV_32F, 1, 0)
        dy = cv2.Sobel(dz, cv2.CV_32F, 0, 1)
        valid = cv2.erode((d > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        w = seq.angular_rate(seq.t_rgb[i])
        # image velocity of the centre pixel for a rotation: u' = -f w_y , v' = f w_x (approx)
        vel = np.array([-f * w[1], f * w[0]])
        for axis, (ge, de) in enumerate(((gx, dx), (gy, dy))):
            # colour edges everywhere, depth edges where the depth is valid (a mask on both would
            # make the masks' own overlap peak at zero shift)
            A = np.abs(ge)
            B = ((np.abs(de) > 0.3) & valid).astype(np.float32)  # depth jumps only (> ~8 %), not its noise
            if B.sum() < 1e-3 or np.nanmax(dd) is np.nan:
                continue
            best, bs = None, None
            for s in range(-12, 13):
                Bs = np.roll(B, s, axis=1 - axis)
                v = float((A * Bs).sum())
                if best is None or v > best:
                    best, bs = v, s
            # subpixel by a parabola through the peak
            vals = [float((A * np.roll(B, s, axis=1 - axis)).sum()) for s in (bs - 1, bs, bs + 1)]
            den = vals[0] - 2 * vals[1] + vals[2]
            sub = bs + (0.5 * (vals[0] - vals[2]) / den if den < 0 else 0.0)
            # roll by +s moves the depth image by +s px: the colour edges are at depth + s,
            # so the depth lags the colour by -s / vel
            xs.append(vel[axis])
            ys.append(-sub)
            nominal.append(seq.pair_dt[i])
    xs, ys, nominal = np.array(xs), np.array(ys), np.array(nominal)
    m = np.abs(xs) > 100
    # shift / velocity = a * (t_depth - t_rgb from the pairing) + c: a = 1 when the depth belongs to
    # its own stamp, a = 0 when it belongs to the colour image's; c = a constant offset (s)
    if np.ptp(nominal[m]) > 1e-4:
        A = np.stack([xs[m] * nominal[m], xs[m], np.ones(m.sum())], 1)
    else:  # one stamp for both images (a relnav recording): only the constant offset
        A = np.stack([np.zeros(m.sum()), xs[m], np.ones(m.sum())], 1)
    c, res, *_ = np.linalg.lstsq(A, ys[m], rcond=None)
    r = ys[m] - A @ c
    cov = np.linalg.pinv(A.T @ A) * (r @ r) / max(1, m.sum() - 3)
    a_se = float(math.sqrt(cov[0, 0])) if np.any(A[:, 0]) else float("nan")
    return (float(c[0]) if np.any(A[:, 0]) else float("nan"), a_se, float(c[1]), float(math.sqrt(cov[1, 1])),
            int(m.sum()))


# --------------------------------------------------------------------------------------------
def analyse(folder, frames: int = 60, pairs: int = 16, verbose: bool = False) -> dict:
    seq = load(folder)
    n = len(seq.t_rgb)
    idx = np.linspace(0, n - 1, min(frames, n)).astype(int)
    depths = [seq.depth(i) for i in idx]
    out: dict = {"frames": int(len(idx))}
    q, q_se = depth_quantisation(depths)
    out["disparity_step_inv_m"] = (q, q_se)
    out["fb_px_m_at_1_8_px"] = (1 / (8 * q), q_se / (8 * q * q))
    Z, S, HOL, COS, AC = [], [], [], [], []
    per_frame_s2 = []
    for d in depths:
        z, s, h, c, ac = depth_patches(d, seq.K)
        Z.append(z), S.append(s), HOL.append(h), COS.append(c), AC.append(ac)
        rows = fit_depth_noise(z, s, q, pct=20.0)
        rows = [r for r in rows if r[2] >= 30]
        if len(rows) >= 2:
            per_frame_s2.append(_fit_z2(rows)[0])
    Z, S, HOL, COS, AC = map(np.concatenate, (Z, S, HOL, COS, AC))
    rows = fit_depth_noise(Z, S, q)
    s2, _ = _fit_z2(rows)
    out["depth_sigma_table"] = rows
    out["depth_sigma_z2"] = (s2, _se(per_frame_s2))
    s2n = math.sqrt(max(s2 ** 2 - q ** 2 / 12, 0.0))
    out["depth_sigma_z2_noise"] = (s2n, _se(per_frame_s2) * s2 / max(s2n, 1e-9))
    flat = np.isfinite(S) & (S <= np.nanpercentile(S, 20))
    out["depth_residual_autocorr_lag_1_2_4"] = [(float(np.nanmean(AC[flat, i])), _se(AC[flat, i])) for i in range(3)]
    by_z, by_a = hole_stats(Z, HOL, COS)
    out["holes_by_z"] = by_z
    out["holes_by_angle"] = by_a
    allv = np.concatenate([d[d > 0] for d in depths])
    out["z_min_reported"] = (float(np.percentile(allv, 0.01)), float(np.percentile([d[d > 0].min() for d in depths], 50)))
    out["z_max_reported"] = float(allv.max())
    # invalid border of the registered depth (the IR image does not cover the colour image's edges)
    bord = []
    for d in depths:
        hc, hr = (d == 0).mean(0), (d == 0).mean(1)
        def run(v):
            k = 0
            while k < len(v) and v[k] > 0.97:
                k += 1
            return k
        bord.append([run(hc), run(hc[::-1]), run(hr), run(hr[::-1])])
    bord = np.array(bord, float)
    out["depth_border_px_lrtb"] = [(float(np.median(bord[:, i])), 1.2533 * _se(bord[:, i])) for i in range(4)]
    out["hole_fraction"] = (float(np.mean([np.mean(d == 0) for d in depths])), _se([np.mean(d == 0) for d in depths]))
    fp_idx = np.linspace(0, n - 1, min(max(2 * frames, 120), n)).astype(int)
    out["depth_fixed_pattern"] = depth_fixed_pattern([seq.depth(i) for i in fp_idx], seq.K)
    Ls, Rs, fl = [], [], []
    for d in depths:
        L, R, f = edge_stats(d, s2)
        Ls.append(L), Rs.append(R), fl.append(f)
    out["edge_holes_left"] = np.nanmean(np.array(Ls), 0).tolist()
    out["edge_holes_right"] = np.nanmean(np.array(Rs), 0).tolist()
    out["flying_pixel_fraction"] = (float(np.nanmean(fl)), _se(fl))
    rgbs = [seq.rgb(i) for i in idx[::3]]
    cn = colour_noise(rgbs)
    out["colour_noise_table"] = cn
    fits = {ch: _fit_shot(rows) for ch, rows in cn.items()}
    out["colour_noise_fit"] = fits
    # time offsets and blur
    bl = blur_fit(seq, n_pairs=pairs, verbose=verbose)
    out["blur_pairs"] = bl
    for key in ("dt_gt", "t_ro", "T_exp"):
        v = np.array([b[key] for b in bl])
        out[key] = (float(np.median(v)), 1.2533 * _se(v))
    logs = gain_changes(seq, dt_gt=out["dt_gt"][0])
    lg = logs[np.isfinite(logs)]
    # log gain as a Gauss-Markov process x_k: increments d_k = x_k - x_{k-1}; for x with std s and
    # lag-1 correlation a = exp(-dt/tau): var(d) = 2 s^2 (1 - a); corr(d_k, d_k+1) = -(1 - a) / 2
    r1 = float(np.corrcoef(lg[:-1], lg[1:])[0, 1])
    dtf = float(np.median(np.diff(seq.t_rgb)))
    # the log gain itself (cumulative steps, mean removed) and its lag-1 s autocorrelation
    x = np.cumsum(lg)
    x = x - x.mean()
    lag = max(1, int(round(1.0 / dtf)))
    rho = float(np.corrcoef(x[:-lag], x[lag:])[0, 1])
    s = float(np.std(x))
    a = min(max(rho, 1e-3), 0.999)
    out["gain_step_std"] = (float(np.std(lg)), float(np.std(lg)) / math.sqrt(2 * len(lg)))
    out["gain_step_lag1_corr"] = (r1, 1 / math.sqrt(len(lg)))
    out["gain_steps_over_5pct"] = float(np.mean(np.abs(lg) > 0.05))
    out["gain_gm_std_tau"] = (s, -1.0 / math.log(a))
    out["depth_colour_offset"] = depth_colour_offset(seq)
    out["pair_dt_ms"] = [float(x) for x in np.percentile(seq.pair_dt * 1e3, [0, 5, 50, 95, 100])]
    out["rate_dps_percentiles"] = [float(x) for x in np.percentile(
        [np.degrees(np.linalg.norm(seq.angular_rate(t))) for t in seq.t_rgb], [10, 50, 90, 99])]
    out["speed_mps_percentiles"] = [float(x) for x in np.percentile(
        [np.linalg.norm(seq.velocity(t)) for t in seq.t_rgb], [10, 50, 90, 99])]
    return out


def _fmt(v, se=None, d=3):
    return f"{v:.{d}g}" if se is None else f"{v:.{d}g} +- {se:.2g}"


def report(out: dict, profile=None) -> str:
    """The table of fitted parameters beside the ``kinect`` profile's values."""
    from tools.sim.render import camera_profile

    p = profile or camera_profile("kinect")
    L = []
    q, qse = out["disparity_step_inv_m"]
    L.append(f"frames analysed: {out['frames']}")
    L.append("")
    L.append(f"{'parameter':<52} {'fr1_rpy (measured)':>26} {'kinect profile':>16}")

    def row(name, meas, prof):
        L.append(f"{name:<52} {meas:>26} {prof:>16}")

    row("depth step q: 1/z levels spacing (1/m)", _fmt(q, qse), _fmt(p.depth_disparity_step))
    row("  = 1/(8 f b), f b (px m)", _fmt(*out["fb_px_m_at_1_8_px"]), _fmt(1 / (8 * p.depth_disparity_step)))
    row("depth sigma / z^2, total incl. quantisation (1/m)", _fmt(*out["depth_sigma_z2"]),
        _fmt(math.sqrt(p.depth_noise_z2 ** 2 + p.depth_disparity_step ** 2 / 12)))
    row("depth sigma / z^2 without quantisation (1/m)", _fmt(*out["depth_sigma_z2_noise"]), _fmt(p.depth_noise_z2))
    ac = out["depth_residual_autocorr_lag_1_2_4"]
    row("depth residual autocorrelation lag 1 / 2 / 4 px", " / ".join(f"{a:.2f}" for a, _ in ac),
        f"{p.depth_noise_corr:g} in 4x4 px")
    if "depth_fixed_pattern" in out:
        fp = out["depth_fixed_pattern"]
        row("fixed depth pattern: rms in 1/z (1/m), 48 px planes", _fmt(*fp["rms_inv_m"]), _fmt(p.depth_pattern_inv_m))
        row(f"fixed depth pattern: corr. at {fp['lag_corr'][0]} px, Gaussian sigma (px)",
            f"{fp['lag_corr'][1]:.2f}, {fp['sigma_px']:.3g}", _fmt(p.depth_pattern_px))
        row("  plane residual 1/z rms: one frame / mean of all (1/m)",
            f"{fp['frame_residual_rms_inv_m']:.3g} / {fp['mean_map_rms_inv_m']:.3g}", "")
    row("hole fraction (whole image)", _fmt(*out["hole_fraction"]), "see holes(z)")
    bl = out["depth_border_px_lrtb"]
    W0 = 640.0
    row("invalid depth border left/right/top/bottom (px)", " / ".join(f"{v:.0f}" for v, _ in bl),
        " / ".join(f"{f * (W0 if i < 2 else 480.0):.0f}" for i, f in enumerate(p.depth_border_frac)))
    row("nearest depth reported (m, 0.01 pct)", _fmt(out["z_min_reported"][0]), _fmt(p.depth_min))
    row("farthest depth reported (m)", _fmt(out["z_max_reported"]), _fmt(p.depth_max))
    row("flying pixels among pixels at a depth jump", _fmt(*out["flying_pixel_fraction"]), _fmt(p.depth_flying_prob))
    el, er = out["edge_holes_left"], out["edge_holes_right"]
    row("holes beside a jump, background left, 1..4 px", " ".join(f"{x:.2f}" for x in el[:4]), "")
    row("holes beside a jump, background right, 1..4 px", " ".join(f"{x:.2f}" for x in er[:4]),
        f"p {p.depth_edge_hole_prob:g}; shadow b {p.depth_shadow_baseline_m:g} m")
    for ch in "RGB":
        n0, k = out["colour_noise_fit"][ch]
        sc = p.image_noise_rgb_scale["RGB".index(ch)]
        row(f"colour noise {ch}: std^2 = n0^2 + k I: n0, k", f"{n0:.2f}, {k:.4f}", f"{p.image_noise_std * sc:.2f}, 0")
    row("exposure time T (s)", _fmt(*out["T_exp"]), _fmt(p.exposure_s))
    row("rolling-shutter read-out, top to bottom (s)", _fmt(*out["t_ro"]), _fmt(p.rolling_shutter_s))
    row("ground-truth time offset (pose at stamp + dt, s)", _fmt(*out["dt_gt"]), "")
    row("gain: std of log step between frames", _fmt(*out["gain_step_std"]), "")
    row("gain: lag-1 corr of log steps", _fmt(*out["gain_step_lag1_corr"]), "")
    row("gain: share of steps > 5 %", _fmt(out["gain_steps_over_5pct"]), "")
    s, tau = out["gain_gm_std_tau"]
    row("log gain (cumulative steps): std, 1 s corr. time (s)", f"{s:.3g}, {tau:.3g}", f"{p.gain_std:g}, {p.gain_tau_s:g}")
    a, a_se, c, c_se, nobs = out["depth_colour_offset"]
    row("depth exposed at its own stamp: weight a (1 = own)", _fmt(a, a_se), "1 (pairing)")
    row("depth-colour extra offset c (s), edge shifts", _fmt(c, c_se), _fmt(p.depth_time_offset_s))
    L.append("")
    L.append("pairing t_depth - t_rgb (ms): min / 5 / 50 / 95 / max pct: "
             + " / ".join(f"{x:.1f}" for x in out["pair_dt_ms"]))
    L.append("angular rate (deg/s) 10 / 50 / 90 / 99 pct: " + " / ".join(f"{x:.0f}" for x in out["rate_dps_percentiles"]))
    L.append("speed (m/s) 10 / 50 / 90 / 99 pct: " + " / ".join(f"{x:.3f}" for x in out["speed_mps_percentiles"]))
    L.append("")
    L.append("depth noise vs range (20th percentile of 12x12 patch plane-fit std):")
    L.append(f"  {'z (m)':>6} {'sigma (mm)':>10} {'sigma/z^2':>10} {'profile (mm)':>12} {'patches':>8}")
    for z, s_, nn in out["depth_sigma_table"]:
        prof = math.sqrt((p.depth_noise_z2 * z * z) ** 2 + (p.depth_disparity_step * z * z) ** 2 / 12)
        L.append(f"  {z:6.2f} {s_ * 1e3:10.2f} {s_ / z ** 2:10.5f} {prof * 1e3:12.2f} {nn:8d}")
    L.append("holes vs range (patch hole fraction vs its median depth):")
    for z, f, se_, nn in out["holes_by_z"]:
        L.append(f"  z {z:4.2f} m: {f:.3f} +- {se_:.3f} ({nn} patches)")
    L.append("holes vs incidence angle of the patch plane:")
    for a, f, se_, nn in out["holes_by_angle"]:
        L.append(f"  {a:2.0f} deg: {f:.3f} +- {se_:.3f} ({nn} patches)")
    L.append("colour noise per brightness bin (grey levels), R / G / B:")
    for i, (I, s_, nn) in enumerate(out["colour_noise_table"]["G"]):
        r_ = out["colour_noise_table"]["R"]
        b_ = out["colour_noise_table"]["B"]
        rs = next((x[1] for x in r_ if x[0] == I), float("nan"))
        bs = next((x[1] for x in b_ if x[0] == I), float("nan"))
        L.append(f"  I {I:3d}: {rs:.2f} / {s_:.2f} / {bs:.2f}")
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.kinect_profile", description=__doc__.split("\n")[0])
    ap.add_argument("data", help="TUM RGB-D folder (rgb.txt, depth.txt, groundtruth.txt)")
    ap.add_argument("--frames", type=int, default=60, help="frames for the depth and colour statistics (default 60)")
    ap.add_argument("--pairs", type=int, default=16, help="image pairs for the blur / rolling-shutter fit (default 16)")
    ap.add_argument("--json", metavar="OUT", help="also write every number as JSON")
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args(argv)
    if args.frames < 10 or args.pairs < 4:
        print("error: --frames must be >= 10 and --pairs >= 4", file=sys.stderr)
        return 2
    try:
        out = analyse(args.data, frames=args.frames, pairs=args.pairs, verbose=args.verbose)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(report(out))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())

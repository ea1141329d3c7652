"""Keyframes: features with depth, back-projected into the keyframe camera frame Cr.

Each keyframe feature carries its 3-D point ``P_Cr`` and that point's 3x3 covariance from the
pixel localisation and the depth noise, so the refinement can propagate the keyframe's own
measurement noise into the residuals (it is not negligible: at 3 m depth, sigma_z ~ 8 mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from frontend.vo.features import Features
from frontend.vo_config import VoConfig

__all__ = ["VoKeyframe", "depth_sigma", "sample_depth", "sample_depth_moved", "back_project", "make_keyframe"]

_NEIGHBOURS = np.array([(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)])


@dataclass(frozen=True)
class VoKeyframe:
    """A keyframe image's features with depth (N of them), all in the keyframe camera Cr.

    t: image time (s). feats: the features (raw uv, ideal uv, desc, scale), only those with good
    depth (P_Cr is the back-projection of their ideal pixels).
    P_Cr: (N, 3) points (m). Sigma_P: (N, 3, 3) their covariances (m^2) from the feature's pixel
    noise and the depth noise; Sigma_P_depth: the depth part alone, for tracks that follow the
    keyframe patch itself (Lucas-Kanade), whose pixel is exact by definition.
    seq: a running keyframe number (0 for the first).
    rgb, depth_m: the keyframe images (kept for the front end's keyframe messages); gray: (H, W)
    uint8 for tracking.
    """

    t: float
    seq: int
    feats: Features
    P_Cr: np.ndarray
    Sigma_P: np.ndarray
    Sigma_P_depth: np.ndarray
    rgb: np.ndarray
    depth_m: np.ndarray
    gray: np.ndarray

    def __len__(self) -> int:
        return len(self.feats)


def depth_sigma(z: np.ndarray, cfg: VoConfig) -> np.ndarray:
    """1-sigma depth error (m) at depth z (m): ``a + b (z - 0.4)^2 + rel z`` (Kinect-like model
    plus a relative term for interpolating depth at sub-pixel positions)."""
    z = np.asarray(z, dtype=np.float64)
    return cfg.depth_sigma_a + cfg.depth_sigma_b * (z - 0.4) ** 2 + cfg.depth_sigma_rel * z


def sample_depth(depth_m: np.ndarray, uv: np.ndarray, cfg: VoConfig) -> tuple[np.ndarray, np.ndarray]:
    """Depth (m) at sub-pixel positions uv (N, 2) by bilinear interpolation, and the factor by
    which interpolation scales the variance of independent per-pixel depth noise
    (``sum of squared bilinear weights``, 1/4 at a pixel corner, 1 at a pixel centre).

    Depth is NaN where any of the 4x4 pixels around is a hole or out of range, where their depth
    range exceeds ``depth_edge_rel * z`` (an occlusion edge), or outside the image.
    """
    h, w = depth_m.shape
    uv = np.asarray(uv, dtype=np.float64)
    x0 = np.floor(uv[:, 0]).astype(np.int64)
    y0 = np.floor(uv[:, 1]).astype(np.int64)
    inside = (x0 >= 1) & (y0 >= 1) & (x0 < w - 2) & (y0 < h - 2)
    out = np.full(uv.shape[0], np.nan)
    var_factor = np.ones(uv.shape[0])
    if not np.any(inside):
        return out, var_factor
    xi, yi = x0[inside], y0[inside]
    patch = depth_m[(yi[:, None] + _NEIGHBOURS[:, 0]), (xi[:, None] + _NEIGHBOURS[:, 1])].astype(np.float64)
    patch2 = depth_m[(yi[:, None] + 1 + _NEIGHBOURS[:, 0]), (xi[:, None] + 1 + _NEIGHBOURS[:, 1])].astype(np.float64)
    both = np.concatenate([patch, patch2], axis=1)
    with np.errstate(invalid="ignore"):
        zmin, zmax = both.min(axis=1), both.max(axis=1)
        good = (np.isfinite(zmin) & np.isfinite(zmax) & (zmin >= cfg.depth_min) & (zmax <= cfg.depth_max)
                & (zmax - zmin <= cfg.depth_edge_rel * zmin))
    fx = uv[inside, 0] - xi
    fy = uv[inside, 1] - yi
    w00, w01, w10, w11 = (1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy
    z = (w00 * depth_m[yi, xi] + w01 * depth_m[yi, xi + 1] + w10 * depth_m[yi + 1, xi]
         + w11 * depth_m[yi + 1, xi + 1])
    idx = np.flatnonzero(inside)
    out[idx] = np.where(good, z, np.nan)
    var_factor[idx] = w00 ** 2 + w01 ** 2 + w10 ** 2 + w11 ** 2
    return out, var_factor


def back_project(uv: np.ndarray, z: np.ndarray, sigma_uv: np.ndarray, sigma_z: np.ndarray,
                 K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole back-projection ``P = z K^-1 [u, v, 1]`` and its first-order covariance.

    uv (N, 2) px, z (N,) m, sigma_uv (N,) px (isotropic), sigma_z (N,) m, K 3x3.
    Returns P (N, 3) and Sigma_P (N, 3, 3) = J diag(s_u^2, s_v^2, s_z^2) J^T with
    J = [dP/du, dP/dv, dP/dz] = [[z/fx, 0, x/z], [0, z/fy, y/z], [0, 0, 1]].
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    z = np.asarray(z, dtype=np.float64)
    xn = (uv[:, 0] - cx) / fx
    yn = (uv[:, 1] - cy) / fy
    P = np.stack([xn * z, yn * z, z], axis=1)
    n = P.shape[0]
    J = np.zeros((n, 3, 3))
    J[:, 0, 0] = z / fx
    J[:, 1, 1] = z / fy
    J[:, 0, 2] = xn
    J[:, 1, 2] = yn
    J[:, 2, 2] = 1.0
    D = np.zeros((n, 3, 3))
    D[:, 0, 0] = sigma_uv ** 2
    D[:, 1, 1] = sigma_uv ** 2
    D[:, 2, 2] = sigma_z ** 2
    return P, J @ D @ np.transpose(J, (0, 2, 1))


def sample_depth_moved(depth_m: np.ndarray, uv_raw: np.ndarray, uv_ideal: np.ndarray, cam, cfg: VoConfig,
                       T_CD: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Depth z (m) in the colour camera C of the points seen at colour pixels ``uv`` (raw and
    ideal, (N, 2)), from a depth image taken when the camera was at ``T_CD`` (the depth
    exposure's camera pose in C; None: the same instant, plain :func:`sample_depth` at the raw
    pixels). Returns ``(z (N,), variance factor (N,))`` as :func:`sample_depth`.

    The depth image is registered to the colour camera's raw pixel grid but taken at another
    instant: a point ``X_C = z ray(uv)`` appears in it at the raw pixel of ``X_D = T_CD^-1 X_C``,
    where its depth ``z_D`` is read; ``X_C = T_CD (z_D ray_D)``. The pixel depends on ``z`` only
    through the translation (millimetres over the 20 ms the exposures are apart), so two
    fixed-point steps from the uncorrected depth converge. A point whose moved pixel falls on a
    hole or an edge has no depth (NaN).
    """
    z, vf = sample_depth(depth_m, uv_raw, cfg)
    if T_CD is None or uv_raw.shape[0] == 0:
        return z, vf
    ray_C = cam.ray(np.asarray(uv_ideal, float))
    R_CD, t_CD = T_CD[:3, :3], T_CD[:3, 3]
    zc = np.where(np.isfinite(z), z, np.nanmedian(z) if np.any(np.isfinite(z)) else 2.0)
    for _ in range(2):
        X_D = (ray_C * zc[:, None] - t_CD) @ R_CD  # rows: R_CD^T (X_C - t_CD)
        uv_i_D, uv_r_D = cam.project(X_D)
        with np.errstate(invalid="ignore"):
            zD, vf = sample_depth(depth_m, np.nan_to_num(uv_r_D, nan=-10.0), cfg)
        X_D = cam.ray(np.nan_to_num(uv_i_D)) * zD[:, None]
        zc = (X_D @ R_CD.T + t_CD)[:, 2]
    return zc, vf


def make_keyframe(t: float, seq: int, feats: Features, rgb: np.ndarray, depth_m: np.ndarray,
                  gray: np.ndarray, K: np.ndarray, cfg: VoConfig, z: np.ndarray | None = None,
                  var_factor: np.ndarray | None = None) -> VoKeyframe | None:
    """The keyframe made of the features with valid depth, or None if fewer than
    ``kf_min_features`` have it. ``z``, ``var_factor``: the features' depths in this camera
    (:func:`sample_depth_moved`); default: :func:`sample_depth` at their pixels."""
    if z is None:
        z, var_factor = sample_depth(depth_m, feats.uv, cfg)
    ok = np.isfinite(z)
    if np.count_nonzero(ok) < cfg.kf_min_features:
        return None
    f = Features(uv=feats.uv[ok], desc=feats.desc[ok], scale=feats.scale[ok],
                 uv_ideal=None if feats.uv_ideal is None else feats.uv_ideal[ok])
    sz = depth_sigma(z[ok], cfg) * np.sqrt(var_factor[ok])
    P, S = back_project(f.ideal, z[ok], cfg.pixel_sigma * f.scale, sz, K)
    _, S_depth = back_project(f.ideal, z[ok], np.zeros(len(f)), sz, K)
    return VoKeyframe(t=float(t), seq=seq, feats=f, P_Cr=P, Sigma_P=S, Sigma_P_depth=S_depth,
                      rgb=rgb, depth_m=depth_m, gray=gray)

"""KeyframeVO: each RGB-D image against the current keyframe (paper Sec. II-B, III-D).

Recipe for one image (:meth:`KeyframeVO.process_arrays`):
1. reject bad input: out-of-order time, then the image checks (dark, overexposed, blank,
   textureless, blurred, missing depth) -> no estimate, a counted reason;
2. the first usable image becomes keyframe 0 (its ORB features with good depth);
3. with a prior (the filter's predicted T_CrC): track every keyframe feature by pyramidal
   Lucas-Kanade from the pixel the prior predicts, then RANSAC PnP on the tracks (no ORB on this
   image at all: the fast path). Without a prior, or if that fails: ORB features of the image,
   matched to the keyframe's (gated by the prior's predicted pixels when there is one), PnP +
   RANSAC, then every keyframe feature tracked (LK) from the pixel that pose predicts;
4. robust Gauss-Newton on the tracks' reprojection and depth residuals with a covariance
   (:mod:`.refine`); sanity checks (inliers, covariance size, jump size);
5. keyframe policy: a new keyframe (this image) when the motion from the keyframe passes
   ``kf_translation`` / ``kf_rotation`` or tracking gets weak (inliers or overlap below
   thresholds). The estimate returned is still relative to the old keyframe (it is the edge).
6. After a loss (a good image that cannot be tracked against the keyframe), the image becomes a
   new keyframe at once: ``T_CrC=None``, ``new_keyframe=True``, ``failure=<reason>``; the filter
   keeps the relative pose from the IMU for that edge.

The prior is used only to find correspondences and seed the pose search, never as a
measurement, so the filter can fuse the VO result without counting its own prediction twice.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import cv2
import numpy as np

from shared.config import CameraConfig
from shared.geometry import se3_inv, so3_log
from shared.messages import RgbdFrame
from frontend.vo import quality
from frontend.vo.features import Features, detect, make_detector, match, track_klt
from frontend.vo.keyframe import VoKeyframe, depth_sigma, make_keyframe, sample_depth
from frontend.vo.pnp import pnp_ransac
from frontend.vo.refine import refine_pose
from frontend.vo_config import VoConfig

__all__ = ["VoResult", "KeyframeVO"]


@dataclass(frozen=True)
class VoResult:
    """The VO's answer for one image.

    t_img: image time (s). T_CrC: 4x4 pose of the current camera C in the keyframe camera Cr
    (of the keyframe that was current when the image arrived), or None (no estimate).
    cov: 6x6 covariance of T_CrC in GTSAM tangent order [omega (rad), v (m)], right perturbation
    ``T_meas = T_true Exp(n)``, n ~ N(0, cov); None with T_CrC. n_inliers: features used.
    new_keyframe: this image is now the keyframe (later results are relative to it).
    failure: why there is no estimate (one of :data:`frontend.vo.quality.REASONS`), or None.
    keyframe_seq: running number of the keyframe T_CrC refers to (-1 before the first).
    """

    t_img: float
    T_CrC: np.ndarray | None
    cov: np.ndarray | None
    n_inliers: int
    new_keyframe: bool
    failure: str | None
    keyframe_seq: int = -1
    info: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.T_CrC is not None


class KeyframeVO:
    """Keyframe RGB-D visual odometry for one pinhole camera.

    ``vo = KeyframeVO(camera, VoConfig()); res = vo.process(frame, T_CrC_prior=None)``.
    ``vo.counts`` counts every failure reason and ``"keyframe"`` / ``"ok"`` outcomes.
    No I/O; not thread-safe (use one instance per thread).
    """

    def __init__(self, camera: CameraConfig, config: VoConfig | None = None):
        self.camera = camera
        self.cfg = config if config is not None else VoConfig()
        self.K = camera.K
        self._orb = make_detector(self.cfg)
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self.keyframe: VoKeyframe | None = None
        self._n_keyframes = 0
        self._t_last: float | None = None
        self.counts: Counter = Counter()

    # ------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the keyframe (the next usable image becomes a new keyframe)."""
        self.keyframe = None
        self._t_last = None

    def process(self, frame: RgbdFrame, T_CrC_prior: np.ndarray | None = None) -> VoResult:
        """One :class:`shared.messages.RgbdFrame` (rgb8 + uint16 mm depth)."""
        return self.process_arrays(frame.t, frame.color_array(), frame.depth_m(), T_CrC_prior)

    def process_arrays(self, t: float, rgb: np.ndarray, depth_m: np.ndarray,
                       T_CrC_prior: np.ndarray | None = None) -> VoResult:
        """One image: rgb (H, W, 3) uint8, depth_m (H, W) float32 metres with NaN holes, time t (s);
        T_CrC_prior optional 4x4 predicted pose in the current keyframe camera."""
        self._check_input(rgb, depth_m, T_CrC_prior)
        t = float(t)
        if self._t_last is not None and not t > self._t_last:
            return self._fail(t, quality.OUT_OF_ORDER)
        self._t_last = t
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        reason = quality.check_image(gray, depth_m, self.cfg)
        if reason is not None:
            return self._fail(t, reason)
        if self.keyframe is None:
            feats = detect(gray, self._orb, self.cfg)
            if len(feats) < self.cfg.min_matches:
                return self._fail(t, quality.FEW_FEATURES)
            return self._start_keyframe(t, feats, rgb, depth_m, gray, None)

        kf = self.keyframe
        feats = None
        est = None
        if T_CrC_prior is not None and self.cfg.prior_tracking:
            # fast path: track the keyframe features straight from the pixels the prior predicts
            est, reason, info = self._estimate_from_prior(kf, gray, depth_m, np.asarray(T_CrC_prior, float))
            if est is not None:
                info["path"] = "prior"
        if est is None:
            feats = detect(gray, self._orb, self.cfg)
            if len(feats) < self.cfg.min_matches:
                return self._fail(t, quality.FEW_FEATURES)
            est, reason, info = self._estimate(kf, feats, gray, depth_m, T_CrC_prior)
            info["path"] = "orb"
        if est is None:
            # lost: this (good) image becomes the new keyframe so tracking resumes from it
            return self._start_keyframe(t, feats, rgb, depth_m, gray, reason, info)
        T_CrC, cov, n_inl, overlap = est
        angle = float(np.linalg.norm(so3_log(T_CrC[:3, :3])))
        dist = float(np.linalg.norm(T_CrC[:3, 3]))
        want_kf = (dist > self.cfg.kf_translation or angle > self.cfg.kf_rotation
                   or n_inl < self.cfg.kf_min_inliers or overlap < self.cfg.kf_min_overlap)
        new_kf = False
        if want_kf:
            if feats is None:
                feats = detect(gray, self._orb, self.cfg)
            nk = make_keyframe(t, self._n_keyframes, feats, rgb, depth_m, gray, self.K, self.cfg)
            if nk is not None:
                self.keyframe, new_kf = nk, True
                self._n_keyframes += 1
                self.counts["keyframe"] += 1
        self.counts["ok"] += 1
        info.update(overlap=overlap, distance=dist, angle=angle)
        return VoResult(t_img=t, T_CrC=T_CrC, cov=cov, n_inliers=n_inl, new_keyframe=new_kf,
                        failure=None, keyframe_seq=kf.seq, info=info)

    # ------------------------------------------------------------------------------------
    def _estimate(self, kf: VoKeyframe, feats: Features, gray: np.ndarray, depth_m: np.ndarray, T_prior):
        """(T_CrC, cov, n_inliers, overlap) or None, with a failure reason and diagnostics."""
        cfg = self.cfg
        uv_pred = None
        if T_prior is not None:
            uv_pred = _project_points(kf.P_Cr, se3_inv(T_prior), self.K)
        pairs = match(kf.feats.desc, feats.desc, cfg, self._matcher, uv_pred, feats.uv)
        info = {"n_matches": int(pairs.shape[0])}
        if pairs.shape[0] < cfg.min_matches:
            return None, quality.FEW_MATCHES, info
        P = kf.P_Cr[pairs[:, 0]]
        uv = feats.uv[pairs[:, 1]].astype(np.float64)
        T0, mask = pnp_ransac(P, uv, self.K, cfg, T_prior)
        info["n_ransac"] = int(mask.sum())
        if T0 is None or mask.sum() < cfg.min_inliers or mask.sum() < cfg.min_inlier_ratio * pairs.shape[0]:
            return None, quality.FEW_INLIERS, info
        idx = np.flatnonzero(mask)
        P, uv, pairs = P[idx], uv[idx], pairs[idx]
        res = self._track_klt(T0, kf, gray, depth_m, info) if cfg.klt_refine else None
        if res is None:  # no sub-pixel tracking: refine on the ORB matches themselves
            sig_uv = cfg.pixel_sigma * feats.scale[pairs[:, 1]].astype(np.float64)
            res = self._refine(T0, kf, pairs[:, 0], uv, sig_uv, depth_m)
        if res is None:
            return None, quality.DEGENERATE, info
        return self._check_estimate(kf, res, info)

    def _check_estimate(self, kf: VoKeyframe, res, info):
        """Sanity checks of a refined pose: enough inliers, a usable covariance, a plausible jump."""
        cfg = self.cfg
        n_inl = int(res.inliers.sum())
        info.update(s2=res.s2, k_pixel=res.k_pixel)
        if n_inl < cfg.min_inliers:
            return None, quality.FEW_INLIERS, info
        pos_sigma = float(np.sqrt(np.max(np.linalg.eigvalsh(res.cov[3:, 3:]))))
        if pos_sigma > cfg.max_position_sigma:
            return None, quality.DEGENERATE, info
        if np.linalg.norm(res.T_CrC[:3, 3]) > cfg.max_translation:
            return None, quality.IMPLAUSIBLE, info
        overlap = n_inl / max(len(kf), 1)
        return (res.T_CrC, res.cov, n_inl, overlap), None, info

    def _estimate_from_prior(self, kf: VoKeyframe, gray, depth_m, T_prior):
        """Like :meth:`_estimate`, without ORB: pyramidal LK of every keyframe feature from the
        pixel the prior pose predicts (up to ``prior_gate_px`` away), RANSAC PnP on the tracks,
        then the same refinement and checks."""
        cfg = self.cfg
        res = self._track_klt(T_prior, kf, gray, depth_m, {}, levels=cfg.prior_klt_levels,
                              max_shift=cfg.prior_gate_px, ransac=True)
        info: dict = {}
        if res is None:
            return None, quality.FEW_INLIERS, info
        return self._check_estimate(kf, res, info)

    def _track_klt(self, T0, kf: VoKeyframe, gray, depth_m, info, levels: int | None = None,
                   max_shift: float | None = None, ransac: bool = False):
        """Every keyframe feature tracked (LK) from its keyframe patch to the pixel that the pose
        T0 predicts, then the pose refined on these tracks; None if too few tracks."""
        cfg = self.cfg
        uv_pred = _project_points(kf.P_Cr, se3_inv(T0), self.K)
        h, w = gray.shape
        m = cfg.klt_window // 2 + 2
        with np.errstate(invalid="ignore"):
            vis = np.flatnonzero((uv_pred[:, 0] >= m) & (uv_pred[:, 0] < w - m)
                                 & (uv_pred[:, 1] >= m) & (uv_pred[:, 1] < h - m))
        uv_k, ok = track_klt(kf.gray, gray, kf.feats.uv[vis], uv_pred[vis], cfg, levels, max_shift)
        idx, uv_k = vis[ok], uv_k[ok]
        info["n_klt"] = int(idx.size)
        if idx.size < cfg.min_inliers:
            return None
        if ransac:  # tracks started far from the truth may have slipped: keep a consistent set
            T0, mask = pnp_ransac(kf.P_Cr[idx], uv_k, self.K, cfg, T0)
            if T0 is None or mask.sum() < cfg.min_inliers or mask.sum() < cfg.min_inlier_ratio * idx.size:
                return None
            idx, uv_k = idx[mask], uv_k[mask]
        res = self._refine(T0, kf, idx, uv_k, np.full(idx.size, cfg.klt_pixel_sigma), depth_m, True)
        if res is None or res.inliers.sum() < cfg.min_inliers:
            return None
        return res

    def _refine(self, T0, kf: VoKeyframe, i_kf: np.ndarray, uv: np.ndarray, sig_uv: np.ndarray, depth_m,
                patch_track: bool = False):
        """Gauss-Newton on keyframe features ``i_kf`` observed at ``uv`` (with current depth);
        ``patch_track``: uv tracks the keyframe patch itself (no keyframe pixel noise)."""
        z_c = sz = None
        if self.cfg.use_depth_residual:
            z_c, vf = sample_depth(depth_m, uv, self.cfg)
            sz = depth_sigma(np.nan_to_num(z_c, nan=1.0), self.cfg) * np.sqrt(vf)
        Sigma_P = (kf.Sigma_P_depth if patch_track else kf.Sigma_P)[i_kf]
        return refine_pose(T0, kf.P_Cr[i_kf], Sigma_P, uv, sig_uv, self.K, self.cfg, z_c, sz)

    def _start_keyframe(self, t, feats, rgb, depth_m, gray, reason, info=None) -> VoResult:
        if feats is None:
            feats = detect(gray, self._orb, self.cfg)
        nk = make_keyframe(t, self._n_keyframes, feats, rgb, depth_m, gray, self.K, self.cfg)
        if reason is not None:
            self.counts[reason] += 1
        if nk is None:
            # cannot even start a keyframe here: keep the old one (if any) for the next image
            if reason is None:
                self.counts[quality.MISSING_DEPTH] += 1
                reason = quality.MISSING_DEPTH
            return VoResult(t_img=t, T_CrC=None, cov=None, n_inliers=0, new_keyframe=False,
                            failure=reason, keyframe_seq=self._seq(), info=info or {})
        old = self._seq()
        self.keyframe = nk
        self._n_keyframes += 1
        self.counts["keyframe"] += 1
        return VoResult(t_img=t, T_CrC=None, cov=None, n_inliers=0, new_keyframe=True,
                        failure=reason, keyframe_seq=old, info=info or {})

    def _fail(self, t: float, reason: str) -> VoResult:
        self.counts[reason] += 1
        return VoResult(t_img=t, T_CrC=None, cov=None, n_inliers=0, new_keyframe=False,
                        failure=reason, keyframe_seq=self._seq())

    def _seq(self) -> int:
        return self.keyframe.seq if self.keyframe is not None else -1

    def _check_input(self, rgb, depth_m, T_prior) -> None:
        h, w = self.camera.height, self.camera.width
        if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.shape != (h, w, 3):
            raise ValueError(f"VO: rgb must be a ({h}, {w}, 3) uint8 array (camera config), got "
                             f"{getattr(rgb, 'shape', type(rgb))} {getattr(rgb, 'dtype', '')}")
        if not isinstance(depth_m, np.ndarray) or depth_m.shape != (h, w) or depth_m.dtype.kind != "f":
            raise ValueError(f"VO: depth must be a ({h}, {w}) float array in metres, got "
                             f"{getattr(depth_m, 'shape', type(depth_m))} {getattr(depth_m, 'dtype', '')}")
        if T_prior is not None:
            T_prior = np.asarray(T_prior)
            if T_prior.shape != (4, 4) or not np.all(np.isfinite(T_prior)):
                raise ValueError("VO: T_CrC_prior must be a finite 4x4 transform or None")


def _project_points(P_Cr: np.ndarray, T_CCr: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of keyframe points P_Cr seen from C (T_CCr); NaN behind the camera."""
    p = P_Cr @ T_CCr[:3, :3].T + T_CCr[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]], axis=1)
    uv[p[:, 2] <= 0.05] = np.nan
    return uv

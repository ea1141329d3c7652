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

Real cameras (all off by default, on in :func:`frontend.vo_config.kinect_profile`):
- distortion (``CameraConfig.distortion``): features are detected and tracked in the raw image
  and depth is read at the raw pixel (a registered depth image is on the raw pixel grid); the
  geometry uses their ideal (undistorted) pixels (:mod:`.camera`);
- the caller's ``twist_C`` (a gyro, or a motion model) and ``depth_dt`` (depth time minus colour
  time): depth is read where each point was at the depth instant
  (:func:`~frontend.vo.keyframe.sample_depth_moved`) and, with ``rolling_shutter_s``, each row's
  ray is moved to the middle row's instant (:meth:`KeyframeVO._ideal`);
- ``motion_from_estimates``: without a gyro, the twist of the image's own estimate and the
  previous one, then the refinement again with it (:meth:`KeyframeVO._second_pass`);
- ``image_sigma_rot`` / ``image_sigma_trans``, ``image_rate_sigma_s``, ``image_sigma_trans_rel``:
  each image's own pose error (constant, growing with the image's angular rate, and with its
  depth) added to the covariance for both images of the estimate (:func:`image_error_cov`);
- ``cov_cluster_cols`` / ``cov_cluster_rows``: the cluster-robust covariance over image cells
  (:mod:`.refine`), for errors shared by neighbouring features.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import cv2
import numpy as np

from shared.config import CameraConfig
from shared.geometry import se3_adjoint, se3_exp, se3_inv, se3_log, so3_log
from shared.messages import RgbdFrame
from frontend.vo import quality
from frontend.vo.camera import CameraModel
from frontend.vo.features import Features, detect, make_detector, match, track_klt
from frontend.vo.keyframe import VoKeyframe, depth_sigma, make_keyframe, sample_depth_moved
from frontend.vo.pnp import pnp_ransac
from frontend.vo.refine import refine_pose
from frontend.vo_config import VoConfig

__all__ = ["VoResult", "KeyframeVO", "image_error_cov", "image_cov"]


def image_cov(cfg: VoConfig, z_m: float, rate_rad_s: float) -> np.ndarray:
    """One image's own pose error covariance F (6x6, ``[omega, v]``, right perturbation of that
    camera's pose): ``diag((s_r^2 + (tau |omega|)^2) I3, (s_t^2 + (rho z)^2) I3)`` with
    ``s_r = image_sigma_rot`` (rad), ``tau = image_rate_sigma_s`` (s), ``s_t = image_sigma_trans``
    (m), ``rho = image_sigma_trans_rel`` (m/m); z_m the image's median feature depth (m),
    rate_rad_s the norm of its angular rate (rad/s). The rate term: an error of the image's
    effective time / shutter model of tau turns the camera by |omega| tau (its direction is
    taken as unknown: isotropic); the depth term: a translation error proportional to the scene
    depth (a relative depth / registration error of the image)."""
    vr = cfg.image_sigma_rot ** 2 + (cfg.image_rate_sigma_s * rate_rad_s) ** 2
    vt = cfg.image_sigma_trans ** 2 + (cfg.image_sigma_trans_rel * z_m) ** 2
    return np.diag([vr] * 3 + [vt] * 3)


def image_error_cov(cfg: VoConfig, T_CrC: np.ndarray, z_C: float, rate_C: float, z_K: float,
                    rate_K: float) -> np.ndarray:
    """Covariance of ``T_CrC``'s error from the two images' own pose errors: with the keyframe
    camera's error ``a ~ N(0, F_K)`` and the current camera's ``b ~ N(0, F_C)`` (right
    perturbations of their poses, :func:`image_cov` of each image's depth and rate), ``T_CrC`` is
    off by ``Exp(b - Ad(T_CrC^-1) a)`` to first order, so the covariance is
    ``F_C + Ad F_K Ad^T``."""
    Ad = se3_adjoint(se3_inv(T_CrC))
    out = image_cov(cfg, z_C, rate_C) + Ad @ image_cov(cfg, z_K, rate_K) @ Ad.T
    return 0.5 * (out + out.T)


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
        self.cam = CameraModel(camera)
        self._T_CD: np.ndarray | None = None  # this image's depth-exposure pose in C (None: same instant)
        self._twist: np.ndarray | None = None  # this image's camera twist [omega, v] (None: unknown)
        self._depth_dt = 0.0
        self._tracks = None  # the last refinement's LK tracks (keyframe indices, raw uv, sigmas)
        self._motion_prev = None  # (t, T_CrC, keyframe seq) of the last estimate, for the own twist
        self._kf_image = (-1, 1.0, 0.0)  # (keyframe seq, median feature depth m, angular rate rad/s)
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
        self._motion_prev = None

    def process(self, frame: RgbdFrame, T_CrC_prior: np.ndarray | None = None, depth_dt: float = 0.0,
                twist_C: np.ndarray | None = None) -> VoResult:
        """One :class:`shared.messages.RgbdFrame` (rgb8 + uint16 mm depth); see :meth:`process_arrays`."""
        return self.process_arrays(frame.t, frame.color_array(), frame.depth_m(), T_CrC_prior, depth_dt, twist_C)

    def process_arrays(self, t: float, rgb: np.ndarray, depth_m: np.ndarray,
                       T_CrC_prior: np.ndarray | None = None, depth_dt: float = 0.0,
                       twist_C: np.ndarray | None = None) -> VoResult:
        """One image: rgb (H, W, 3) uint8, depth_m (H, W) float32 metres with NaN holes, time t (s);
        T_CrC_prior optional 4x4 predicted pose in the current keyframe camera.

        depth_dt (s): the depth image's time minus the colour image's (a Kinect's two cameras are
        not synchronised); twist_C (6,): the camera's velocity ``[omega rad/s, v m/s]`` in its own
        frame (right-multiplied: ``T_WC(t + s) = T_WC(t) Exp(s twist_C)``), e.g. from the filter
        or a constant-velocity model. With both, depth is looked up where the moving camera saw
        each point at the depth instant (:func:`~frontend.vo.keyframe.sample_depth_moved`)."""
        self._check_input(rgb, depth_m, T_CrC_prior)
        t = float(t)
        self._depth_dt = float(depth_dt) if np.isfinite(depth_dt) else 0.0
        self._set_twist(twist_C)
        self._tracks = None
        if self._t_last is not None and not t > self._t_last:
            return self._fail(t, quality.OUT_OF_ORDER)
        self._t_last = t
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        reason = quality.check_image(gray, depth_m, self.cfg)
        if reason is not None:
            return self._fail(t, reason)
        if self.keyframe is None:
            feats = self._detect(gray)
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
            feats = self._detect(gray)
            if len(feats) < self.cfg.min_matches:
                return self._fail(t, quality.FEW_FEATURES)
            est, reason, info = self._estimate(kf, feats, gray, depth_m, T_CrC_prior)
            info["path"] = "orb"
        if est is None:
            # lost: this (good) image becomes the new keyframe so tracking resumes from it
            self._motion_prev = None
            res = self._start_keyframe(t, feats, rgb, depth_m, gray, reason, info)
            if res.new_keyframe:
                self._motion_prev = (t, np.eye(4), self.keyframe.seq)
            return res
        if self.cfg.motion_from_estimates:
            est = self._second_pass(t, kf, est, depth_m, info)
        T_CrC, cov, n_inl, overlap = est
        cov = self._add_image_floor(T_CrC, cov, kf, info)
        angle = float(np.linalg.norm(so3_log(T_CrC[:3, :3])))
        dist = float(np.linalg.norm(T_CrC[:3, 3]))
        want_kf = (dist > self.cfg.kf_translation or angle > self.cfg.kf_rotation
                   or n_inl < self.cfg.kf_min_inliers or overlap < self.cfg.kf_min_overlap)
        new_kf = False
        if want_kf:
            if feats is None:
                feats = self._detect(gray)
            nk = self._make_keyframe(t, feats, rgb, depth_m, gray)
            if nk is not None:
                self.keyframe, new_kf = nk, True
                self._n_keyframes += 1
                self.counts["keyframe"] += 1
        self._motion_prev = (t, np.eye(4), self.keyframe.seq) if new_kf else (t, T_CrC, kf.seq)
        self.counts["ok"] += 1
        info.update(overlap=overlap, distance=dist, angle=angle)
        if self._twist is not None:
            info["twist"] = self._twist.copy()
        return VoResult(t_img=t, T_CrC=T_CrC, cov=cov, n_inliers=n_inl, new_keyframe=new_kf,
                        failure=None, keyframe_seq=kf.seq, info=info)

    # ------------------------------------------------------------------------------------
    def _add_image_floor(self, T_CrC: np.ndarray, cov: np.ndarray, kf: VoKeyframe | None = None,
                         info: dict | None = None) -> np.ndarray:
        """The covariance plus each image's own pose error, which the residuals cannot reveal
        (:func:`image_error_cov`): the current image's median track depth (in C) and angular rate
        (its twist, if known, else 0), the keyframe's from when it became the keyframe. The four
        numbers go into ``info["image_terms"]`` (``z_C, rate_C, z_K, rate_K``) for calibration."""
        cfg = self.cfg
        z_K, rate_K = 1.0, 0.0
        if kf is not None and self._kf_image[0] == kf.seq:
            z_K, rate_K = self._kf_image[1], self._kf_image[2]
        z_C = z_K
        if kf is not None and self._tracks is not None and self._tracks[0].size:
            p = (kf.P_Cr[self._tracks[0]] - T_CrC[:3, 3]) @ T_CrC[:3, :3]  # rows: R^T (P - t)
            z_C = float(np.median(p[:, 2]))
        rate_C = float(np.linalg.norm(self._twist[:3])) if self._twist is not None else 0.0
        if info is not None:
            info["image_terms"] = (z_C, rate_C, z_K, rate_K)
        if (cfg.image_sigma_rot == 0.0 and cfg.image_sigma_trans == 0.0 and cfg.image_rate_sigma_s == 0.0
                and cfg.image_sigma_trans_rel == 0.0):
            return cov
        out = cov + image_error_cov(cfg, T_CrC, z_C, rate_C, z_K, rate_K)
        return 0.5 * (out + out.T)

    def _set_twist(self, twist_C) -> None:
        """This image's twist (None: unknown) and the depth exposure's pose T_CD it implies."""
        self._T_CD = None
        self._twist = None
        if twist_C is not None:
            twist_C = np.asarray(twist_C, float).reshape(6)
            if np.all(np.isfinite(twist_C)):
                self._twist = twist_C
                if self._depth_dt != 0.0:
                    self._T_CD = se3_exp(twist_C * self._depth_dt)

    def _second_pass(self, t, kf: VoKeyframe, est, depth_m, info):
        """With ``motion_from_estimates``: the twist over the last interval from this estimate
        and the previous one (``Log(T_CrCprev^-1 T_CrC) / dt``, the backward difference), then
        the refinement again on the same tracks with the rolling-shutter and depth-time
        corrections of that twist. Keeps the first estimate if there is no previous estimate in
        this keyframe, no tracks, or the second refinement fails its checks."""
        prev = self._motion_prev
        if prev is None or prev[2] != kf.seq or self._tracks is None or not 0.0 < t - prev[0] <= 0.25:
            return est
        twist = se3_log(se3_inv(prev[1]) @ est[0]) / (t - prev[0])
        self._set_twist(twist)
        idx, uv_raw, sig = self._tracks
        res = self._refine(est[0], kf, idx, uv_raw, self._ideal(uv_raw), sig, depth_m, True)
        if res is None:
            return est
        est2, _, info2 = self._check_estimate(kf, res, {})
        if est2 is None:
            return est
        info.update(info2, second_pass=True)
        return est2

    def _estimate(self, kf: VoKeyframe, feats: Features, gray: np.ndarray, depth_m: np.ndarray, T_prior):
        """(T_CrC, cov, n_inliers, overlap) or None, with a failure reason and diagnostics."""
        cfg = self.cfg
        uv_pred = None
        if T_prior is not None:
            uv_pred = self._project(kf.P_Cr, se3_inv(T_prior))[1]
        pairs = match(kf.feats.desc, feats.desc, cfg, self._matcher, uv_pred, feats.uv)
        info = {"n_matches": int(pairs.shape[0])}
        if pairs.shape[0] < cfg.min_matches:
            return None, quality.FEW_MATCHES, info
        P = kf.P_Cr[pairs[:, 0]]
        uv = feats.ideal[pairs[:, 1]]
        T0, mask = pnp_ransac(P, uv, self.K, cfg, T_prior)
        info["n_ransac"] = int(mask.sum())
        if T0 is None or mask.sum() < cfg.min_inliers or mask.sum() < cfg.min_inlier_ratio * pairs.shape[0]:
            return None, quality.FEW_INLIERS, info
        idx = np.flatnonzero(mask)
        P, uv, pairs = P[idx], uv[idx], pairs[idx]
        res = self._track_klt(T0, kf, gray, depth_m, info) if cfg.klt_refine else None
        if res is None:  # no sub-pixel tracking: refine on the ORB matches themselves
            sig_uv = cfg.pixel_sigma * feats.scale[pairs[:, 1]].astype(np.float64)
            res = self._refine(T0, kf, pairs[:, 0], feats.uv[pairs[:, 1]].astype(np.float64), uv, sig_uv, depth_m)
        if res is None:
            return None, quality.DEGENERATE, info
        return self._check_estimate(kf, res, info)

    def _check_estimate(self, kf: VoKeyframe, res, info):
        """Sanity checks of a refined pose: enough inliers, a usable covariance, a plausible jump."""
        cfg = self.cfg
        n_inl = int(res.inliers.sum())
        info.update(s2=res.s2, k_pixel=res.k_pixel, k_depth=res.k_depth, n_clusters=res.n_clusters)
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
        uv_pred = self._project(kf.P_Cr, se3_inv(T0))[1]  # raw pixels: LK works on the image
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
        uv_i = self._ideal(uv_k)
        if ransac:  # tracks started far from the truth may have slipped: keep a consistent set
            T0, mask = pnp_ransac(kf.P_Cr[idx], uv_i, self.K, cfg, T0)
            if T0 is None or mask.sum() < cfg.min_inliers or mask.sum() < cfg.min_inlier_ratio * idx.size:
                return None
            idx, uv_k, uv_i = idx[mask], uv_k[mask], uv_i[mask]
        sig = np.full(idx.size, cfg.klt_pixel_sigma)
        res = self._refine(T0, kf, idx, uv_k, uv_i, sig, depth_m, True)
        if res is None or res.inliers.sum() < cfg.min_inliers:
            return None
        self._tracks = (idx, uv_k, sig)
        info["z_median"] = float(np.median(kf.P_Cr[idx[res.inliers], 2]))
        return res

    def _refine(self, T0, kf: VoKeyframe, i_kf: np.ndarray, uv_raw: np.ndarray, uv: np.ndarray,
                sig_uv: np.ndarray, depth_m, patch_track: bool = False):
        """Gauss-Newton on keyframe features ``i_kf`` observed at ideal pixels ``uv`` (raw
        ``uv_raw``, where the current depth is read); ``patch_track``: uv tracks the keyframe
        patch itself (no keyframe pixel noise)."""
        z_c = sz = None
        if self.cfg.use_depth_residual:
            z_c, vf = sample_depth_moved(depth_m, uv_raw, uv, self.cam, self.cfg, self._T_CD)
            sz = depth_sigma(np.nan_to_num(z_c, nan=1.0), self.cfg) * np.sqrt(vf)
        Sigma_P = (kf.Sigma_P_depth if patch_track else kf.Sigma_P)[i_kf]
        return refine_pose(T0, kf.P_Cr[i_kf], Sigma_P, uv, sig_uv, self.K, self.cfg, z_c, sz,
                           kf.Sigma_P_depth[i_kf], (self.camera.width, self.camera.height))

    def _detect(self, gray) -> Features:
        """ORB features of the image, with their ideal pixels when the camera has distortion."""
        f = detect(gray, self._orb, self.cfg)
        if (self.cam.distorted or self._rs_active()) and len(f):
            f = Features(uv=f.uv, desc=f.desc, scale=f.scale, uv_ideal=self._ideal(f.uv))
        return f

    def _rs_active(self) -> bool:
        return self.cfg.rolling_shutter_s > 0.0 and self._twist is not None

    def _ideal(self, uv_raw: np.ndarray) -> np.ndarray:
        """Ideal pixels of raw pixels, moved to the image's reference instant (its middle row)
        when the camera has a rolling shutter and the twist is known: the row ``v`` is read
        ``s = (v / H - 1/2) rolling_shutter_s`` after the middle row, when the camera had turned
        by ``R(s) = Exp(omega s)``; its ray is ``R(s) ray`` in the reference camera (the
        translation over s, millimetres, is neglected)."""
        uv_i = self.cam.undistort(uv_raw)
        if not self._rs_active() or uv_i.shape[0] == 0:
            return uv_i
        s = (np.asarray(uv_raw, float)[:, 1] / self.camera.height - 0.5) * self.cfg.rolling_shutter_s
        phi = s[:, None] * self._twist[None, :3]  # (N, 3) rotation vectors
        ray = self.cam.ray(uv_i)
        # Rodrigues, batched: R ray = ray cos a + (k x ray) sin a + k (k . ray)(1 - cos a)
        a = np.linalg.norm(phi, axis=1)
        k = phi / np.maximum(a, 1e-12)[:, None]
        c, sn = np.cos(a)[:, None], np.sin(a)[:, None]
        r = ray * c + np.cross(k, ray) * sn + k * np.sum(k * ray, axis=1, keepdims=True) * (1 - c)
        K = self.K
        return np.stack([K[0, 0] * r[:, 0] / r[:, 2] + K[0, 2], K[1, 1] * r[:, 1] / r[:, 2] + K[1, 2]], axis=1)

    def _make_keyframe(self, t, feats: Features, rgb, depth_m, gray) -> VoKeyframe | None:
        if self.cam.distorted or self._rs_active():  # ideal pixels with this image's final twist
            feats = Features(uv=feats.uv, desc=feats.desc, scale=feats.scale, uv_ideal=self._ideal(feats.uv))
        z, vf = sample_depth_moved(depth_m, feats.uv.astype(np.float64), feats.ideal, self.cam, self.cfg, self._T_CD)
        nk = make_keyframe(t, self._n_keyframes, feats, rgb, depth_m, gray, self.K, self.cfg, z, vf)
        if nk is not None:  # the keyframe image's own error terms (image_error_cov), fixed now
            rate = float(np.linalg.norm(self._twist[:3])) if self._twist is not None else 0.0
            self._kf_image = (nk.seq, float(np.median(nk.P_Cr[:, 2])) if len(nk) else 1.0, rate)
        return nk

    def _project(self, P_Cr: np.ndarray, T_CCr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ideal, raw) pixels (N, 2) of keyframe points P_Cr seen from C (T_CCr); NaN behind."""
        return self.cam.project(P_Cr @ T_CCr[:3, :3].T + T_CCr[:3, 3])

    def _start_keyframe(self, t, feats, rgb, depth_m, gray, reason, info=None) -> VoResult:
        if feats is None:
            feats = self._detect(gray)
        nk = self._make_keyframe(t, feats, rgb, depth_m, gray)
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


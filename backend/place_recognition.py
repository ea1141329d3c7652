"""Place recognition over keyframes: ORB bag of words, then a geometric verification whose
covariance comes from the registration itself.

1. Appearance. ORB features (OpenCV) of each keyframe's colour image are quantised against a binary
   vocabulary that relnav trains and ships (``backend/data/orb_vocab.npz``, see
   :func:`train_vocabulary`: k-majority clustering of ORB descriptors under the Hamming distance,
   Grana et al. 2013) into a tf-idf bag-of-words vector; candidates are the earlier keyframes with
   the highest cosine similarity.
2. Geometry. Descriptor matches (ratio test) between candidate keyframe i and current keyframe j;
   3-D points of i's keypoints from its depth image; PnP with RANSAC (OpenCV EPnP) gives a first
   ``T_CiCj`` (pose of camera j in camera i) and the feature inliers. Then three robust
   Gauss-Newton problems over the same residuals (:func:`refine`): the features alone (F), the
   dense point-to-plane residuals alone (D, started from F) and both jointly (J, the estimate).
3. Covariance: that of J, every residual weighted by its own noise model (below); mapped to the
   4-DoF node frames together with the two keyframes' roll/pitch uncertainty
   (:func:`loop_closure_from_camera`). No calibrated inflation factor.
4. Rejections (the reason is counted in ``PlaceRecognizer.counts``): too few matches or PnP
   inliers, too few of them inside planes, too small an overlap of the depth images, a joint
   estimate away from the combination of the separate ones, F and D disagreeing beyond their joint covariance
   (chi-square), a problem too degenerate for a useful closure (4-DoF sigma above
   :class:`VerifyConfig`'s bounds), and a closure whose roll/pitch (zero between gravity-aligned
   nodes) is not zero within its covariance.

Frames and conventions (shared/MODEL.md): cameras C are OpenCV optical (x right, y down, z
forward), body B FRD, node frames N gravity-aligned with ``T_NB = (R(roll, pitch, 0), 0)``. The
unknown is ``T = T_CiCj``, right-perturbed in GTSAM's Pose3 tangent order:
``T = T^ Exp(xi)``, ``xi = [omega (rad), v (m)]``. Pixels ``u = [col, row]`` (pixel centres at
integers); depths z (m) along the optical axis; a pixel's ray ``m = K^-1 [u, 1]`` has unit z, so
``X = z m``.

Noise models (every sigma 1-sigma)
----------------------------------
- Depth (Kinect-like, :class:`DepthNoise`): ``sigma_z(z) = a + b (z - z0)^2``, independent per
  pixel: the camera model's defaults (``shared.config.CameraConfig``: 1.2 mm + 1.9 mm/m^2 about
  0.4 m). It is a floor: residuals may show more, never less.
- Keypoints: ``sigma_u = kappa s`` px per axis, ``s = 1.2^octave`` the ORB pyramid scale, with
  ``kappa`` (0.3-0.5 px on rendered images) estimated from the reprojection residuals; plus a
  shift ``c`` common to all keypoints of image j, estimated with the pose under the prior
  ``c ~ N(0, common_px^2 I)``, ``common_px`` = 0.5 px. At the true pose the reprojection
  residuals of rendered pairs have such a common part: whitened, they are correlated by 0.004
  between any two keypoints of a nearby revisit whatever their distance in the image, and their
  mean is 0.3-1 px for views 3 m and 30-70 degrees apart. It acts like a rotation of camera j,
  the pose absorbs it, so the residuals at the estimate cannot show it; left out, it is the
  largest error of the features' pose. With the shift estimated, the features constrain the
  rotations about the image axes only as well as the prior allows; the depth does the rest. A
  real camera's calibration, lens distortion and rolling shutter make such errors larger.
- Only keypoints inside a plane of i (:meth:`DensePlanes.depth_at`) are refined, with that
  plane's depth and its sigma: a keypoint near an edge or a depth discontinuity is often no fixed
  3-D point (a T-junction of foreground and background texture, or a depth mixed across the
  step); on rendered pairs seen from far apart those made the features' covariance 3 times too
  small. (The plane's error then also enters the dense residuals' targets; that share is small
  and the two are treated as independent.)
- OpenCV reports a level-L ORB keypoint at ``s x_L``, while the centre of pixel ``x_L`` of the
  resized level is at ``s (x_L + 0.5) - 0.5``: keypoints are moved by ``(s - 1) / 2`` px (a 0.1 px
  bias per level of difference between two matched keypoints otherwise).

Feature residuals (match k: keypoint ``u_i`` with depth ``z_i`` in i, keypoint ``u_j`` in j)
--------------------------------------------------------------------------------------------
``X = z_i K_i^-1 [u_i, 1]`` (in Ci; ``z_i`` bilinear in i's depth image at ``u_i``, its variance
times the bilinear weights' ``sum w^2``), ``p = T^-1 X = R^T (X - t)`` (in Cj),
``r_k = u_j - pi(p)``, ``pi(p) = [fx p_x / p_z + cx, fy p_y / p_z + cy]``. Since
``Exp(-xi) p = p + [p]x omega - v`` to first order,

    dr_k / dxi = -P_k [[p]x, -I],    P_k = d pi / dp = [[fx/z, 0, -fx x/z^2], [0, fy/z, -fy y/z^2]].

Its covariance (first order; the point X is a measurement, eliminated):
``C_k = sigma_u,j^2 I + P_k R^T S_X R P_k^T``, ``S_X = B diag(sigma_u,i^2, sigma_u,i^2, sigma_z^2) B^T``,
``B = dX / d(u, v, z) = [[z/fx, 0, (u - cx)/fx], [0, z/fy, (v - cy)/fy], [0, 0, 1]]``.
``kappa`` solves ``sum_k r_k^T C_k(kappa)^-1 r_k = 2 m - 6`` (variance-component estimation with
the depth part held at the sensor model, as the front end's VO, ``frontend/vo/refine.py``); at
its bounds the feature information is divided by ``max(1, s^2)``.

Dense point-to-plane residuals
------------------------------
Source points ``P_m = z_m m_m`` on a pixel grid of j's depth image (every ``grid_step`` pixels:
independent pixels). Target: local planes of i's depth image on a grid of non-overlapping windows
(:class:`DensePlanes`, independent errors), each fitted in inverse depth: a plane ``theta^T X = 1`` has
``1/z = theta^T m`` at every pixel, so ``theta`` is the ordinary least-squares fit of the measured
``w = 1/z`` on the exact pixel rays of a ``plane_window`` x ``plane_window`` window. Depth noise
lies along the rays, i.e. in w alone, so this fit is unbiased, where a principal-axis fit of the
3-D points is not (on a wall seen obliquely its normal tilts by about ``sigma_z^2 / spread^2``,
the same way over the whole wall, and the registration slides along it). ``cov(theta) =
sigma_w^2 (A^T A)^-1`` with ``sigma_w`` the larger of the model's ``sigma_z / z^2`` and the
window's residual rms. Planes are kept where the window is well filled, planar (residual rms
below twice the model) and *interior*: the planes half a window away on all four sides predict
this window's centre within 3 sigma, so no edge, step, depth discontinuity or image border is in
or next to the window (a window straddling an edge is biased, and on rendered images 10-15% of
the associations were).

Association is projective (KinectFusion) and continuous: ``y = T P_m`` is projected into i and
its residual is the bilinear blend of its distances to the four grid planes around the
projection, ``r_m = sum_k w_k (theta_k^T y - 1) / |theta_k|``. With ``Y_xi = R [-[P]x, I]``
(``T^ Exp(xi) P = T^ (P + omega x P + v)``),

    dr_m / dxi = (sum_k w_k n_k + sum_k r_k dw_k/du P_i(y))^T Y_xi,     n_k = theta_k / |theta_k|,

``P_i`` the projection's Jacobian in i. Variance: ``sigma_m^2 = (n^T R m_m)^2 sigma_z(z_m)^2 +
sum_k w_k^2 y^T cov(theta_k) y / |theta_k|^2`` (source depth along its ray; the planes' fit).
Two factors from the residuals themselves, both floored at 1 (never below the sensor model):
``s_D^2``, the mean of ``(r_m / sigma_m)^2`` over the inliers (what the model misses), and
``f_D``, the correlation between neighbouring residuals (a real sensor's depth errors are
correlated over tens of pixels; in the simulator they are not): the effective number of
independent residuals is ``M / f_D``, estimated from block sums of the normalised residuals on
the source grid, ``f_D = sum_b (sum_{m in b} e_m)^2 / sum_m e_m^2`` over blocks of ``corr_block``
x ``corr_block`` grid points (1 for independent residuals, the block size for fully correlated
ones). Each residual's weight is ``W_m = 1 / (s_D^2 f_D sigma_m^2)``.

Noisy normals give information that is not there. ``J_m = n^_m^T Y_xi`` with a fitted normal
``n^ = n + dn``; ``E[n^ n^^T] = n n^T + S_n``, so ``sum W J^T J`` over-counts by
``sum_m W_m Y_xi^T S_n,m Y_xi`` (:func:`dense_normal_noise_information`;
``S_n = (I - n n^T) cov(theta) (I - n n^T) / |theta|^2``). Along a direction the geometry leaves
free (sliding along a wall), that term is all the information there is: on rendered pairs it
made the depth-only covariance 4-10 times too small. The dense information is the PSD part of
the difference. The blended planes' noisy slopes (the ``dw`` term) make the cost slightly rough
at the grid's scale, and re-associating at every iteration lets the estimate random-walk along
weak directions; the association is therefore re-made only until the steps are small (at most
``assoc_iterations`` times) and then held fixed to convergence.

Estimate, covariance, checks
----------------------------
J minimises ``sum_k rho(r_k^T C_k^-1 r_k) + sum_m rho(W_m r_m^2) + |c|^2 / common_px^2`` over
``[xi, c]`` (Huber IRLS, outliers beyond ``outlier_sigma`` dropped) from the PnP pose, with
``r_k = u_j - c - pi(p)``. ``cov6`` is the pose block of the inverse of the 8x8 information at
the solution (the shift marginalised), the dense information corrected as above. The features
constrain what the depth cannot (a wall-only view constrains 3 dof by depth: the translation
along its normal and the rotations about the two axes in it) and vice versa.

F and D are independent measurements of T (disjoint pixels), so their difference
``d = Log(T_F^-1 T_D)`` has covariance ``C_F + H_D^-1`` and
``chi2 = d^T (C_F + H_D^-1)^-1 d = d^T H'_F (H'_F + H_D)^-1 H_D d`` with ``H'_F = C_F^-1`` (no
inverse of the possibly singular ``H_D``: directions the depth leaves free are not tested); above
``chi2_6(agreement_probability)`` the pair is rejected (a wrong place, or a registration in the
wrong basin). This replaces a fixed 15 cm / 5 degree check. The joint estimate must also be
where the two point together (:func:`combination_chi2`, same bound): on a view like a corridor
whose far end is beyond the depth range, the joint problem can slide far along a direction both
parts constrain weakly, where its linearised covariance means nothing.

Loop closure (:func:`loop_closure_from_camera`): ``T_NiNj = A T Bm`` with
``A = T_NiBi T_BC``, ``Bm = T_CB T_BjNj``. With ``eta`` the right tangent of ``T_NiNj`` (so
``eta = Ad(Bm^-1) xi`` for the registration error), ``[x, y, z] = t`` moves by ``R_N v_eta`` and
the ZYX angles by ``E omega_eta``, ``E = [[1, s_phi t_theta, c_phi t_theta], [0, c_phi, -s_phi],
[0, s_phi / c_theta, c_phi / c_theta]]`` (body-side perturbation; ``phi, theta`` the roll and
pitch of ``T_NiNj``, near 0). A keyframe's roll/pitch error ``(dphi, dtheta)`` perturbs
``R_NB = Ry(theta) Rx(phi)`` on the right by ``omega_B = e_x dphi + Rx(phi)^T e_y dtheta``, so
``eta = Ad(C^-1) [omega_Bi; 0]`` with ``C = T_BC T Bm`` for keyframe i, and
``eta = -Ad(T_NjBj) [omega_Bj; 0]`` for keyframe j. Each keyframe's roll and pitch get the
1-sigma :data:`ROLL_PITCH_SIGMA` (the filter's estimate; ``Keyframe`` does not carry its
covariance). The 6x6 covariance of ``[x, y, z, yaw, roll, pitch]`` is the sum of the three
congruences; the closure's roll and pitch (zero for the truth) must be zero within their block
(chi-square, 2 dof, ``tilt_probability``), and ``[x, y, z, yaw]`` with its 4x4 block is the
loop closure; rejected when its position or yaw sigma is above ``max_position_sigma`` /
``max_yaw_sigma`` (too degenerate to be useful).

Real cameras (shared/MODEL.md, "On a real Kinect"): the planes' fit covariance is multiplied by a
factor for correlated pixel errors estimated from the image (:meth:`DensePlanes.from_depth`);
with a per-image error configured (``VerifyConfig.image_sigma_rot / _trans``, for each image in
its camera's tangent, :func:`image_pair_cov`) it is added to F's covariance in the agreement test,
to the combination test's metric and to the estimate's covariance, and when too few PnP inliers
lie inside planes the features are refined at their pixel depth instead.

Checked in tests/test_loop_closure_covariance.py: every Jacobian against finite differences of
independently written functions, the residual covariances and the plane fit by Monte Carlo, the
estimator's NEES on data drawn from its model, and the NEES over many rendered keyframe pairs
against the simulator's truth (``python -m tools.bench.loop_closure_nees`` prints the table,
with the covariance relnav used before beside it).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from shared.geometry import rot_from_euler_zyx, rot_x, se3, se3_adjoint, se3_exp, se3_inv
from shared.messages import Keyframe, LoopClosure

__all__ = ["VOCAB_PATH", "ROLL_PITCH_SIGMA", "DepthNoise", "VerifyConfig", "PlaceFeatures", "Vocabulary",
           "train_vocabulary", "keyframe_features", "PlaceDatabase", "verify_pair", "loop_closure_from_camera",
           "closure_from_pair", "PlaceRecognizer", "hamming", "refine", "DensePlanes", "FeatureMatches",
           "DenseSource", "feature_residuals", "dense_residuals", "node_relative", "closure_jacobians"]

VOCAB_PATH = Path(__file__).with_name("data") / "orb_vocab.npz"
#: 1-sigma error (rad) of a keyframe's roll and of its pitch (``Keyframe.roll/pitch``, the front
#: end's filter estimate at the keyframe). The filter reports 0.15 mrad on the simulated flights
#: and errs 0.25 mrad rms there (1.8 mrad at worst); 0.5 mrad covers that. A real flight's filter
#: is worse: set it from the filter's covariance (``PlaceRecognizer(roll_pitch_sigma=...)``).
ROLL_PITCH_SIGMA = 5e-4
_POP = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)
_ORB_SCALE = 1.2
chi2_1_median = 0.45493642311957283  # median of chi-square with 1 dof


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise Hamming distances between rows of packed binary descriptors: (n, 32) x (m, 32) -> (n, m)."""
    out = np.empty((len(a), len(b)), dtype=np.int32)
    for s in range(0, len(a), 512):
        x = np.bitwise_xor(a[s:s + 512, None, :], b[None, :, :])
        out[s:s + 512] = _POP[x].sum(axis=2, dtype=np.int32)
    return out


@dataclass(frozen=True)
class DepthNoise:
    """Kinect-like depth noise: ``sigma(z) = a + b (z - z0)^2`` (m), independent per pixel.
    Defaults: the camera model's (``shared.config.CameraConfig``)."""

    a: float = 0.0012
    b: float = 0.0019
    z0: float = 0.4

    def sigma(self, z):
        return self.a + self.b * (np.asarray(z, float) - self.z0) ** 2


@dataclass(frozen=True)
class VerifyConfig:
    """Thresholds and model constants of :func:`verify_pair` (units in the names)."""

    min_inliers: int = 25  # PnP inliers (and matches) needed
    min_plane_features: int = 10  # PnP inliers on planes (the refinement's features) needed
    ratio: float = 0.8  # Lowe's ratio test on Hamming distances
    ransac_px: float = 3.0  # PnP-RANSAC reprojection threshold (px)
    grid_step: int = 4  # source pixel grid of the dense residuals (px at 320 x 240; scaled with the width)
    plane_window: int = 7  # target plane window (px at 320 x 240; scaled with the width)
    max_depth_m: float = 5.0  # dense points farther than this are not used
    icp_max_dist: float = 0.08  # association gate (m) in the first iteration, then outlier_sigma of the model
    min_overlap: float = 0.3  # fraction of the source points on i's depth (depth_overlap)
    outlier_sigma: float = 4.0  # residuals beyond this many (robust) sigma are outliers
    huber: float = 2.0  # Huber threshold on normalised residuals
    common_px: float = 0.5  # px, prior 1-sigma of a shift common to all keypoints of j (module docstring)
    corr_block: int = 4  # block (grid points) for the correlation factor f_D
    agreement_probability: float = 0.999  # chi-square test of F against D
    tilt_probability: float = 0.999  # chi-square test of the closure's roll/pitch
    max_tilt_deg: float = 5.0
    max_position_sigma: float = 0.1  # m, largest position 1-sigma of a closure (else too degenerate)
    max_yaw_sigma: float = np.radians(2.0)  # rad
    depth: DepthNoise = field(default_factory=DepthNoise)
    # Per-image error that no residual shows (rad / m per axis, 1-sigma, in each camera's tangent):
    # 0 for rendered images. A real camera's colour/depth misregistration, rolling shutter,
    # calibration and time stamps move each image's whole pose; the Kinect's (TUM fr1, fitted on a
    # VO-only run's edges: tools.vo_only.kinect_graph_profile) is 4.6 mrad / 6.1 mm.
    image_sigma_rot: float = 0.0
    image_sigma_trans: float = 0.0
    iterations: int = 25
    assoc_iterations: int = 10  # dense association re-made in the first iterations only (module docstring)


@dataclass
class PlaceFeatures:
    """ORB keypoints ``uv`` (n, 2) px, descriptors (n, 32) uint8, z-depth at each keypoint (m,
    bilinear, NaN if none), its variance factor (sum of squared bilinear weights) and the
    keypoint's pyramid scale ``1.2^octave``."""

    uv: np.ndarray
    desc: np.ndarray
    depth: np.ndarray
    bow: np.ndarray | None = None
    depth_var_factor: np.ndarray | None = None
    scale: np.ndarray | None = None
    planes: "DensePlanes | None" = None  # target planes of this keyframe, made on first use


def orb(gray: np.ndarray, n_features: int = 800, with_scale: bool = False):
    """ORB keypoints (n, 2) px and descriptors (n, 32) uint8 (and the keypoints' pyramid scales)."""
    det = cv2.ORB_create(nfeatures=n_features, scaleFactor=_ORB_SCALE, nlevels=8, fastThreshold=10)
    kps, desc = det.detectAndCompute(gray, None)
    if desc is None:
        out = np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8)
        return (*out, np.zeros(0)) if with_scale else out
    scale = _ORB_SCALE ** np.array([k.octave for k in kps], float)
    # OpenCV reports a level-L keypoint at ``s x_L`` (s = 1.2^L), but the centre of pixel x_L of the
    # resized level is at ``s (x_L + 0.5) - 0.5`` in the full image: a shift of (s - 1) / 2 px that
    # does not cancel between matched keypoints of different levels (measured: 0.1 px per level)
    uv = (np.array([k.pt for k in kps], float) + 0.5 * (scale[:, None] - 1.0)).astype(np.float32)
    if with_scale:
        return uv, desc, scale
    return uv, desc


def keyframe_images(kf: Keyframe) -> tuple[np.ndarray, np.ndarray]:
    """(rgb uint8 HxWx3, z-depth float32 m with NaN holes) of a keyframe that carries images."""
    if not kf.color or not kf.depth:
        raise ValueError(f"keyframe {kf.node} carries no colour and depth images")
    rgb = np.frombuffer(kf.color, np.uint8).reshape(kf.height, kf.width, 3)
    d = np.frombuffer(kf.depth, "<u2").reshape(kf.height, kf.width).astype(np.float32) * 1e-3
    d[d == 0] = np.nan
    return rgb, d


def bilinear_depth(depth: np.ndarray, uv: np.ndarray, noise: DepthNoise | None = None,
                   max_step: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Depth (m) at sub-pixel positions ``uv`` (n, 2) by bilinear interpolation of the four
    neighbouring pixels (NaN if one is a hole or they differ by more than ``max_step`` m plus
    5.5 sigma of the depth noise, the 99.9% range of four draws: an edge), and the factor
    ``sum w^2`` by which it scales the variance of independent per-pixel noise."""
    noise = noise or DepthNoise()
    h, w = depth.shape
    x, y = uv[:, 0].astype(float), uv[:, 1].astype(float)
    x0 = np.clip(np.floor(x).astype(int), 0, w - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, h - 2)
    ax, ay = np.clip(x - x0, 0, 1), np.clip(y - y0, 0, 1)
    z = np.stack([depth[y0, x0], depth[y0, x0 + 1], depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]], axis=1).astype(float)
    wts = np.stack([(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay], axis=1)
    ok = np.all(np.isfinite(z), axis=1)
    zz = np.where(np.isfinite(z), z, 0.0)
    rng = np.where(ok, np.max(zz, axis=1) - np.min(np.where(np.isfinite(z), z, np.inf), axis=1), np.inf)
    ok &= rng < max_step + 5.5 * noise.sigma(np.where(ok, zz.mean(axis=1), 1.0))
    out = np.where(ok, np.sum(wts * zz, axis=1), np.nan)
    return out, np.sum(wts ** 2, axis=1)


def keyframe_features(kf: Keyframe, vocab: "Vocabulary | None" = None) -> PlaceFeatures:
    rgb, depth = keyframe_images(kf)
    uv, desc, scale = orb(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), with_scale=True)
    if len(uv):
        z, vf = bilinear_depth(depth, uv)
    else:
        z, vf = np.zeros(0), np.zeros(0)
    f = PlaceFeatures(uv, desc, z, depth_var_factor=vf, scale=scale)
    if vocab is not None:
        f.bow = vocab.bow(desc)
    return f


class Vocabulary:
    """Binary visual words (k, 32) uint8 with inverse document frequencies (k,)."""

    def __init__(self, words: np.ndarray, idf: np.ndarray):
        self.words = np.ascontiguousarray(words, dtype=np.uint8)
        self.idf = np.asarray(idf, float)

    @classmethod
    def load(cls, path=VOCAB_PATH) -> "Vocabulary":
        try:
            with np.load(path) as z:
                return cls(z["words"], z["idf"])
        except (OSError, KeyError, ValueError) as e:
            raise ValueError(f"{path}: not a relnav ORB vocabulary: {e}") from None

    def save(self, path) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, words=self.words, idf=self.idf)

    def quantize(self, desc: np.ndarray) -> np.ndarray:
        if len(desc) == 0:
            return np.zeros(0, int)
        return np.argmin(hamming(desc, self.words), axis=1)

    def bow(self, desc: np.ndarray) -> np.ndarray:
        """L2-normalised tf-idf histogram (k,)."""
        h = np.bincount(self.quantize(desc), minlength=len(self.words)).astype(float)
        v = h / max(1.0, h.sum()) * self.idf
        n = np.linalg.norm(v)
        return v / n if n > 0 else v


def train_vocabulary(descriptor_sets: list[np.ndarray], k: int = 256, iterations: int = 8, seed: int = 0) -> Vocabulary:
    """k-majority clustering of binary descriptors (one array per training image) and idf weights
    ``log(N_images / n_images_with_word)``."""
    rng = np.random.default_rng(seed)
    D = np.concatenate(descriptor_sets)
    words = D[rng.choice(len(D), k, replace=False)].copy()
    bits = np.unpackbits(D, axis=1)
    for _ in range(iterations):
        a = np.argmin(hamming(D, words), axis=1)
        for w in range(k):
            m = a == w
            if m.any():
                words[w] = np.packbits(bits[m].mean(axis=0) >= 0.5)
            else:
                words[w] = D[rng.integers(len(D))]
    tmp = Vocabulary(words, np.ones(k))
    df = np.zeros(k)
    for d in descriptor_sets:
        df[np.unique(tmp.quantize(d))] += 1
    idf = np.log(len(descriptor_sets) / np.maximum(df, 1.0))
    return Vocabulary(words, idf)


class PlaceDatabase:
    """Bag-of-words vectors of the keyframes seen so far; query by cosine similarity."""

    def __init__(self):
        self.nodes: list[int] = []
        self.vecs: list[np.ndarray] = []

    def add(self, node: int, bow: np.ndarray) -> None:
        self.nodes.append(int(node))
        self.vecs.append(bow)

    def query(self, bow: np.ndarray, exclude_after: int, top_k: int = 3, min_score: float = 0.1) -> list[tuple[int, float]]:
        """Best matches among nodes ``<= exclude_after`` (skip the recent past: it always looks alike)."""
        if not self.nodes:
            return []
        nodes = np.array(self.nodes)
        s = np.array(self.vecs) @ bow
        s[nodes > exclude_after] = -1
        order = np.argsort(-s)[:top_k]
        return [(int(nodes[k]), float(s[k])) for k in order if s[k] >= min_score]


# ---------------------------------------------------------------------------------------------
# Residuals and their Jacobians (derivations in the module docstring)
# ---------------------------------------------------------------------------------------------
def _K(kf: Keyframe) -> np.ndarray:
    return np.array([[kf.fx, 0.0, kf.cx], [0.0, kf.fy, kf.cy], [0.0, 0.0, 1.0]])


def _backproject(uv, z, K) -> np.ndarray:
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * z
    return np.column_stack([x, y, z])


@dataclass
class FeatureMatches:
    """Matched keypoints: ``X`` (m, 3) points in Ci with covariances ``S_X`` (m, 3, 3) split into a
    pixel part per unit ``kappa^2`` (``S_X_px``) and a depth part (``S_X_z``); ``uv_j`` (m, 2) px in
    image j with per-unit-kappa sigmas ``s_j`` (m,); ``K_j`` 3x3."""

    X: np.ndarray
    S_X_px: np.ndarray
    S_X_z: np.ndarray
    uv_j: np.ndarray
    s_j: np.ndarray
    K_j: np.ndarray

    @classmethod
    def from_keypoints(cls, uv_i, z_i, s_i, sz_i, K_i, uv_j, s_j, K_j) -> "FeatureMatches":
        """Back-projection ``X = z K_i^-1 [u, 1]`` with ``S_X = B diag(s_i^2, s_i^2, sz_i^2) B^T``."""
        uv_i, z_i = np.asarray(uv_i, float), np.asarray(z_i, float)
        X = _backproject(uv_i, z_i, K_i)
        B = np.zeros((len(X), 3, 3))
        B[:, 0, 0] = z_i / K_i[0, 0]
        B[:, 0, 2] = (uv_i[:, 0] - K_i[0, 2]) / K_i[0, 0]
        B[:, 1, 1] = z_i / K_i[1, 1]
        B[:, 1, 2] = (uv_i[:, 1] - K_i[1, 2]) / K_i[1, 1]
        B[:, 2, 2] = 1.0
        s2 = np.asarray(s_i, float) ** 2
        S_px = s2[:, None, None] * np.einsum("nij,nkj->nik", B[:, :, :2], B[:, :, :2])
        S_z = (np.asarray(sz_i, float) ** 2)[:, None, None] * np.einsum("ni,nk->nik", B[:, :, 2], B[:, :, 2])
        return cls(X, S_px, S_z, np.asarray(uv_j, float), np.asarray(s_j, float), np.asarray(K_j, float))

    def subset(self, idx) -> "FeatureMatches":
        return FeatureMatches(self.X[idx], self.S_X_px[idx], self.S_X_z[idx], self.uv_j[idx], self.s_j[idx], self.K_j)


def feature_residuals(T: np.ndarray, fm: FeatureMatches):
    """Reprojection residuals ``r = u_j - pi(T^-1 X)`` (m, 2) px, their Jacobians (m, 2, 6) with
    respect to ``xi`` (``T Exp(xi)``), and the residual covariance parts (m, 2, 2): per unit
    ``kappa^2`` (pixel noise of both keypoints) and the depth part. Points behind camera j get NaN."""
    R, t = T[:3, :3], T[:3, 3]
    p = (fm.X - t) @ R  # R^T (X - t)
    K = fm.K_j
    z = p[:, 2]
    ok = z > 1e-6
    zs = np.where(ok, z, 1.0)
    P = np.zeros((len(p), 2, 3))
    P[:, 0, 0] = K[0, 0] / zs
    P[:, 0, 2] = -K[0, 0] * p[:, 0] / zs ** 2
    P[:, 1, 1] = K[1, 1] / zs
    P[:, 1, 2] = -K[1, 1] * p[:, 1] / zs ** 2
    proj = np.column_stack([K[0, 0] * p[:, 0] / zs + K[0, 2], K[1, 1] * p[:, 1] / zs + K[1, 2]])
    r = fm.uv_j - proj
    dp = np.zeros((len(p), 3, 6))
    dp[:, :, :3] = _skew_batch(p)
    dp[:, :, 3:] = -np.eye(3)
    J = -np.einsum("nij,njk->nik", P, dp)
    PR = np.einsum("nij,kj->nik", P, R)  # P R^T
    C_px = np.einsum("nij,njk,nlk->nil", PR, fm.S_X_px, PR) + (fm.s_j ** 2)[:, None, None] * np.eye(2)
    C_z = np.einsum("nij,njk,nlk->nil", PR, fm.S_X_z, PR)
    r[~ok] = np.nan
    return r, J, C_px, C_z


def _skew_batch(p: np.ndarray) -> np.ndarray:
    S = np.zeros((len(p), 3, 3))
    S[:, 0, 1], S[:, 0, 2] = -p[:, 2], p[:, 1]
    S[:, 1, 0], S[:, 1, 2] = p[:, 2], -p[:, 0]
    S[:, 2, 0], S[:, 2, 1] = -p[:, 1], p[:, 0]
    return S


@dataclass
class DenseSource:
    """Source points of keyframe j on a pixel grid: ``P`` (n, 3) in Cj (m), their depth sigmas
    ``sz`` (n,) m and grid coordinates ``gr, gc`` (n,) (for the correlation factor)."""

    P: np.ndarray
    sz: np.ndarray
    gr: np.ndarray
    gc: np.ndarray

    @classmethod
    def from_depth(cls, depth: np.ndarray, K: np.ndarray, step: int, max_depth: float, noise: DepthNoise):
        r, c = np.mgrid[step // 2:depth.shape[0]:step, step // 2:depth.shape[1]:step]
        z = depth[r, c].astype(float)
        # select on the local mean depth, not the pixel's own (noisy) value: a cut on the noisy
        # value keeps the near-side draws only, a bias at the cut
        valid = np.isfinite(depth)
        m = cv2.boxFilter(valid.astype(float), cv2.CV_64F, (5, 5), normalize=False)
        sm = cv2.boxFilter(np.where(valid, depth, 0.0).astype(float), cv2.CV_64F, (5, 5), normalize=False)
        zbar = (sm / np.maximum(m, 1.0))[r, c]
        ok = np.isfinite(z) & (zbar < max_depth)
        uv = np.column_stack([c[ok], r[ok]]).astype(float)
        return cls(_backproject(uv, z[ok], K), noise.sigma(z[ok]), r[ok] // step, c[ok] // step)


@dataclass
class DensePlanes:
    """Local planes of keyframe i's depth image on a grid of ``step`` pixels, fitted in inverse
    depth: a plane ``theta^T X = 1`` (Ci, m) has ``1/z = theta^T [xn, yn, 1]`` at every pixel, so
    ``theta`` is an ordinary least-squares fit of the measured ``w = 1/z`` on the exact
    normalised pixel coordinates of a ``window`` x ``window`` window. Depth noise lies along the
    rays, i.e. in w alone, so the fit is unbiased (a principal-axis fit of the 3-D points is not:
    on a wall seen obliquely its normal tilts by ~ sigma_z^2 / spread^2). ``theta`` (H', W', 3)
    1/m, its covariance ``cov`` (H', W', 3, 3) = ``sigma_w^2 (A^T A)^-1`` with ``sigma_w`` the
    larger of the depth model's ``sigma_z / z^2`` and the window's residual rms, and ``ok``:
    well-supported, planar (residual rms below twice the model) and interior (the planes half a
    window away on all four sides are the same plane within their uncertainty: no edge, step or
    depth discontinuity in or next to the window)."""

    theta: np.ndarray
    cov: np.ndarray
    ok: np.ndarray
    step: int
    K: np.ndarray
    shape: tuple[int, int]
    # per plane, flat: unit normal n, 1/|theta|, cov(theta)/|theta|^2 (the offset's variance at y is
    # y^T covn y) and the normal's noise S_n = (I - n n^T) covn (I - n n^T)
    n: np.ndarray = field(default=None, repr=False)
    inv_norm: np.ndarray = field(default=None, repr=False)
    covn: np.ndarray = field(default=None, repr=False)
    Sn: np.ndarray = field(default=None, repr=False)
    PpC: np.ndarray = field(default=None, repr=False)  # (I - n n^T) covn
    corr: float = 1.0  # the fit covariance's factor for correlated pixel errors (from_depth), in cov

    def __post_init__(self):
        th = self.theta.reshape(-1, 3)
        nt = np.maximum(np.linalg.norm(th, axis=1), 1e-9)  # (planes that are not ok have theta 0)
        self.n = th / nt[:, None]
        self.inv_norm = 1.0 / nt
        self.covn = self.cov.reshape(-1, 3, 3) / (nt ** 2)[:, None, None]
        Pp = np.eye(3) - np.einsum("ki,kj->kij", self.n, self.n)
        self.PpC = Pp @ self.covn
        self.Sn = self.PpC @ Pp

    @classmethod
    def from_depth(cls, depth: np.ndarray, K: np.ndarray, window: int, noise: DepthNoise, step: int | None = None,
                   max_depth: float = 5.0, min_fill: float = 0.6) -> "DensePlanes":
        """``step`` defaults to the window: neighbouring planes share no pixel, so their errors
        are independent (the residuals' blend and the normal-noise term rely on it)."""
        step = window if step is None else int(step)
        h, w = depth.shape
        vv, uu = np.mgrid[0:h, 0:w].astype(float)
        xn, yn = (uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1]
        z = depth.astype(float)
        valid = np.isfinite(z) & (z > 0)
        m = valid.astype(float)
        wz = np.where(valid, 1.0 / np.where(valid, z, 1.0), 0.0)
        k = (window, window)

        def box(a):
            return cv2.boxFilter(a, cv2.CV_64F, k, normalize=False, borderType=cv2.BORDER_CONSTANT)

        sl = (slice(step // 2, h, step), slice(step // 2, w, step))
        xc, yc = xn[sl], yn[sl]  # window centres
        # sums over the valid pixels of the window, in coordinates centred on the window's centre
        cnt = box(m)[sl]
        Sx, Sy = box(m * xn)[sl], box(m * yn)[sl]
        Sxx, Sxy, Syy = box(m * xn * xn)[sl], box(m * xn * yn)[sl], box(m * yn * yn)[sl]
        Sw, Swx, Swy, Sww = box(wz)[sl], box(wz * xn)[sl], box(wz * yn)[sl], box(wz * wz)[sl]
        dx, dy = Sx - cnt * xc, Sy - cnt * yc
        A = np.empty(cnt.shape + (3, 3))
        A[..., 0, 0] = Sxx - 2 * xc * Sx + cnt * xc * xc
        A[..., 0, 1] = A[..., 1, 0] = Sxy - xc * Sy - yc * Sx + cnt * xc * yc
        A[..., 1, 1] = Syy - 2 * yc * Sy + cnt * yc * yc
        A[..., 0, 2] = A[..., 2, 0] = dx
        A[..., 1, 2] = A[..., 2, 1] = dy
        A[..., 2, 2] = cnt
        bvec = np.stack([Swx - xc * Sw, Swy - yc * Sw, Sw], axis=-1)
        good = (cnt >= min_fill * window * window) & valid[sl]
        A = np.where(good[..., None, None], A, np.eye(3))
        bvec = np.where(good[..., None], bvec, 0.0)
        Ainv = np.linalg.inv(A)
        phi = np.einsum("...ij,...j->...i", Ainv, bvec)  # w = phi0 (xn - xc) + phi1 (yn - yc) + phi2
        rss = np.maximum(Sww - np.einsum("...i,...i->...", phi, bvec), 0.0)
        w_c = phi[..., 2]
        z_c = np.where(w_c > 1e-6, 1.0 / np.where(w_c > 1e-6, w_c, 1.0), np.inf)
        s2_model = (noise.sigma(np.minimum(z_c, 1e3)) * w_c ** 2) ** 2 + (2.9e-4 * w_c ** 2) ** 2  # + mm quantisation
        s2_fit = rss / np.maximum(cnt - 3.0, 1.0)
        good &= (w_c > 1.0 / max_depth) & (s2_fit < 4.0 * s2_model)
        s2 = np.maximum(s2_model, s2_fit)
        # back to theta^T [xn, yn, 1]: theta = [phi0, phi1, phi2 - phi0 xc - phi1 yc]
        G = np.zeros(cnt.shape + (3, 3))
        G[..., 0, 0] = G[..., 1, 1] = G[..., 2, 2] = 1.0
        G[..., 2, 0], G[..., 2, 1] = -xc, -yc
        theta = np.einsum("...ij,...j->...i", G, phi)
        cov = s2[..., None, None] * np.einsum("...ij,...jk,...lk->...il", G, Ainv, G)
        # interior: the neighbouring planes half a window away predict this window's centre
        o = max(1, (window // 2 + 1) // step)
        Hg, Wg = good.shape
        mc = np.stack([xc, yc, np.ones_like(xc)], axis=-1)
        w_own = np.einsum("...i,...i->...", theta, mc)
        v_own = np.einsum("...i,...ij,...j->...", mc, cov, mc)

        def predictions(off):
            """(neighbour exists, squared difference of its prediction of each window's centre
            from the window's own over their variances) for the four neighbours ``off`` cells away."""
            out = []
            for dr, dc in ((0, off), (0, -off), (off, 0), (-off, 0)):
                rs, rd_ = slice(max(0, -dr), Hg - max(0, dr)), slice(max(0, dr), Hg - max(0, -dr))
                cs, cd = slice(max(0, -dc), Wg - max(0, dc)), slice(max(0, dc), Wg - max(0, -dc))
                nb_ok = np.zeros_like(good)
                nb_th = np.zeros_like(theta)
                nb_cov = np.zeros_like(cov)
                nb_ok[rs, cs] = good[rd_, cd]
                nb_th[rs, cs] = theta[rd_, cd]
                nb_cov[rs, cs] = cov[rd_, cd]
                diff = np.einsum("...i,...i->...", nb_th, mc) - w_own
                var = np.einsum("...i,...ij,...j->...", mc, nb_cov, mc) + v_own
                out.append((nb_ok, diff * diff / np.where(var > 0, var, np.inf)))
            return out

        # The fit's covariance assumes independent pixels. A real sensor's depth errors are
        # correlated within a window (a Kinect's disparity comes from a correlation window and is
        # quantised to 1/8 px: a staircase over the whole window), so a window's plane errs more
        # than that. The factor is estimated from the image itself: the neighbours' predictions of
        # a window's centre, normalised, are chi-square(1) (median 0.455) where the covariance is
        # right; their median over all planar neighbours (edges are a minority) gives the factor,
        # floored at 1 (never below the model; 1.00-1.02 on rendered images and data drawn from
        # the model). It is a lower bound: neighbours' errors are correlated too, and the
        # prediction weighs the slope more than the offset (for depth errors correlated over 5 x
        # 5 px, the plane's offset still errs 1.5 times more in sigma than its covariance says).
        diffs = predictions(o)
        q = np.concatenate([d[good & nb] for nb, d in diffs])
        corr = float(max(1.0, np.median(q) / chi2_1_median)) if len(q) >= 20 else 1.0
        cov = cov * corr
        interior = good.copy()
        for nb_ok, d in diffs:  # d from the covariances before the factor
            interior &= nb_ok & (d < 9.0 * corr)
        out = cls(theta, cov, interior, step, np.asarray(K, float), (h, w))
        out.corr = corr
        return out

    def _cells(self, u: np.ndarray, v: np.ndarray):
        """The four grid planes around pixel positions (u, v): flat indices (n, 4), bilinear
        weights (n, 4), their derivatives with respect to (u, v) (n, 4, 2) and whether all four
        are there (n,) (before the planes' ``ok``)."""
        gx = (u - self.step // 2) / self.step
        gy = (v - self.step // 2) / self.step
        H, W = self.ok.shape
        x0 = np.floor(gx).astype(int)
        y0 = np.floor(gy).astype(int)
        inside = (x0 >= 0) & (x0 < W - 1) & (y0 >= 0) & (y0 < H - 1)
        x0 = np.where(inside, x0, 0)
        y0 = np.where(inside, y0, 0)
        ax, ay = gx - x0, gy - y0
        idx = np.stack([y0 * W + x0, y0 * W + x0 + 1, (y0 + 1) * W + x0, (y0 + 1) * W + x0 + 1], axis=1)
        w = np.stack([(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay], axis=1)
        s = 1.0 / self.step
        dw = np.zeros((len(u), 4, 2))
        dw[:, 0] = np.column_stack([-(1 - ay), -(1 - ax)]) * s
        dw[:, 1] = np.column_stack([(1 - ay), -ax]) * s
        dw[:, 2] = np.column_stack([-ay, (1 - ax)]) * s
        dw[:, 3] = np.column_stack([ay, ax]) * s
        return idx, w, dw, inside

    def depth_at(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """z-depth (m) at pixel positions ``uv`` (n, 2) from the planes (bilinear blend of the four
        around it, in inverse depth: ``w = sum_k w_k theta_k^T m``, ``z = 1 / w``) and its sigma
        (m; ``var(w) = sum_k w_k^2 m^T cov_k m``, ``sigma_z = sigma_w z^2``); NaN where a plane is
        missing or not interior (an edge, a step, a discontinuity nearby)."""
        K = self.K
        u, v = uv[:, 0].astype(float), uv[:, 1].astype(float)
        m = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(len(u))], axis=1)
        idx, w, _, inside = self._cells(u, v)
        has = inside & np.all(self.ok.reshape(-1)[idx], axis=1)
        th = self.theta.reshape(-1, 3)[idx]
        wi = np.sum(w * np.einsum("nki,ni->nk", th, m), axis=1)
        var = np.sum(w ** 2 * np.einsum("nkij,ni,nj->nk", self.cov.reshape(-1, 3, 3)[idx], m, m), axis=1)
        good = has & (wi > 1e-6)
        z = np.where(good, 1.0 / np.where(good, wi, 1.0), np.nan)
        return z, np.where(good, np.sqrt(var) * z ** 2, np.nan)

    def associate(self, Y: np.ndarray):
        """Projective association of points ``Y`` (n, 3) in Ci: the four grid planes around each
        projection ``u = pi_i(Y)`` (flat indices (n, 4)), their bilinear weights (n, 4) and the
        weights' derivatives with respect to ``u`` (n, 4, 2); a point has planes (``has``, (n,))
        when all four exist and are interior."""
        K = self.K
        z = Y[:, 2]
        zs = np.where(z > 1e-6, z, 1.0)
        u = K[0, 0] * Y[:, 0] / zs + K[0, 2]
        v = K[1, 1] * Y[:, 1] / zs + K[1, 2]
        idx, w, dw, inside = self._cells(u, v)
        has = inside & (z > 1e-6) & np.all(self.ok.reshape(-1)[idx], axis=1)
        return idx, w, dw, has


def _projection_jacobian(K: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """d pi / dY (n, 2, 3) of the pinhole projection at points Y (n, 3)."""
    zs = np.where(Y[:, 2] > 1e-6, Y[:, 2], 1.0)
    Pi = np.zeros((len(Y), 2, 3))
    Pi[:, 0, 0] = K[0, 0] / zs
    Pi[:, 0, 2] = -K[0, 0] * Y[:, 0] / zs ** 2
    Pi[:, 1, 1] = K[1, 1] / zs
    Pi[:, 1, 2] = -K[1, 1] * Y[:, 1] / zs ** 2
    return Pi


def _pose_jacobian(R: np.ndarray, P: np.ndarray) -> np.ndarray:
    """dY / dxi = R [-[P]x, I] (n, 3, 6) of ``Y = T^ Exp(xi) P``."""
    dY = np.empty((len(P), 3, 6))
    dY[:, :, :3] = -R @ _skew_batch(P)
    dY[:, :, 3:] = R
    return dY


def dense_residuals(T: np.ndarray, src: DenseSource, planes: DensePlanes, assoc=None):
    """Point-to-plane residuals of the source points mapped by ``T``, ``y = T P``:
    ``r = sum_k w_k (theta_k^T y - 1) / |theta_k|`` (n,) m, the bilinearly weighted distances to
    the four grid planes around the projection of y in i (a continuous function of T), their
    Jacobians (n, 6) with respect to ``xi`` (``T Exp(xi)``; the weights' dependence on the
    projection included), variances (n,) m^2 (source depth along its ray, and the planes' fit)
    and the association (``has`` (n,) marks the points with planes; r, J, var are NaN elsewhere)."""
    R, t = T[:3, :3], T[:3, 3]
    Y = src.P @ R.T + t
    idx, w, dw, has = planes.associate(Y) if assoc is None else assoc
    th = planes.theta.reshape(-1, 3)[idx]  # (n, 4, 3)
    nk = planes.n[idx]  # unit normals (away from the camera)
    rk = (np.sum(th * Y[:, None, :], axis=2) - 1.0) * planes.inv_norm[idx]
    r = np.sum(w * rk, axis=1)
    dY = _pose_jacobian(R, src.P)
    Pi = _projection_jacobian(planes.K, Y)
    nbar = np.sum(w[..., None] * nk, axis=1)
    # dr = sum_k w_k n_k^T dY + sum_k r_k (dw_k/du) (du/dY) dY
    g = nbar + np.einsum("na,nai->ni", np.sum(rk[..., None] * dw, axis=1), Pi)
    J = np.einsum("ni,nij->nj", g, dY)
    ray = src.P / src.P[:, 2:3]
    # the planes' part: d r_k / d theta_k = y / |theta_k| (at r = 0), so var(r_k) = y^T covn_k y
    var_k = np.einsum("nkij,nj,ni->nk", planes.covn[idx], Y, Y)
    var = (np.einsum("ni,ni->n", nbar @ R, ray) * src.sz) ** 2 + np.sum(w ** 2 * var_k, axis=1)
    r, var = np.where(has, r, np.nan), np.where(has, var, np.nan)
    J[~has] = np.nan
    return r, J, var, (idx, w, dw, has)


def dense_normal_noise_information(T: np.ndarray, src: DenseSource, planes: DensePlanes, assoc, weights: np.ndarray,
                                   sel: np.ndarray) -> np.ndarray:
    """The part of the dense Gauss-Newton information ``sum_m W_m J_m^T J_m`` that comes from the
    noise of the fitted planes, not from the geometry. ``J_m = g_m^T Y_m`` with
    ``Y_m = R [-[P_m]x, I]`` and ``g_m = sum_k w_k n^_k + P_i^T sum_k r_k dw_k`` (see
    :func:`dense_residuals`). A plane's error ``d theta_k`` moves g by ``A_k d theta_k``,
    ``A_k = (w_k (I - n_k n_k^T) + v_k y^T) / |theta_k|`` with ``v_k = P_i^T dw_k`` (its normal,
    and its offset at y times the blend's slope), so ``E[g g^T] = g0 g0^T + S_g``,
    ``S_g = sum_k A_k cov(theta_k) A_k^T`` (the windows do not overlap: the four planes' errors are
    independent). Returns ``sum_m W_m Y_m^T S_g,m Y_m`` over ``sel`` (the residuals used) with
    their weights ``weights``."""
    idx, w, dw, _ = assoc
    idx, w, dw = idx[sel], w[sel], dw[sel]
    R = T[:3, :3]
    Y = src.P[sel] @ R.T + T[:3, 3]
    Pi = _projection_jacobian(planes.K, Y)
    v = np.einsum("nai,nka->nki", Pi, dw)  # P_i^T dw_k (n, 4, 3)
    u = np.einsum("nkij,nj->nki", planes.PpC[idx], Y)  # (I - n n^T) covn y
    var_k = np.einsum("nkij,nj,ni->nk", planes.covn[idx], Y, Y)
    wu = w[..., None] * u
    Sg = (np.einsum("nk,nkij->nij", w ** 2, planes.Sn[idx]) + np.einsum("nki,nkj->nij", wu, v)
          + np.einsum("nki,nkj->nij", v, wu) + np.einsum("nki,nkj->nij", var_k[..., None] * v, v))
    L = _pose_jacobian(R, src.P[sel])
    return np.einsum("nia,nib->ab", weights[:, None, None] * (Sg @ L), L)


def shrink_dense(H_raw: np.ndarray, N: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The dense measurement in information form, ``(H_raw, g)``, with the noise part ``N`` of its
    information removed: in coordinates whitened by ``H_raw = L L^T``, ``L^-1 (H_raw - N) L^-T =
    V diag(lam) V^T`` with ``lam`` clipped to [0, 1] (the share of each direction's information
    that is real); returns ``(L V diag(lam) V^T L^T, L V diag(lam) V^T L^-1 g)``. The gradient is
    shrunk alike, so the covariance of the shrunk gradient (``L V lam^2 V^T L^T`` if ``g`` has
    covariance ``H_raw``) stays below the information it claims: directions the geometry leaves
    free get neither information nor pull from the dense residuals."""
    n = len(H_raw)
    Hs = 0.5 * (H_raw + H_raw.T) + 1e-12 * max(np.trace(H_raw), 1e-30) * np.eye(n)
    try:
        L = np.linalg.cholesky(Hs)
    except np.linalg.LinAlgError:
        return np.zeros_like(H_raw), np.zeros_like(g)
    Li = np.linalg.inv(L)
    M = Li @ (Hs - N) @ Li.T
    lam, V = np.linalg.eigh(0.5 * (M + M.T))
    lam = np.clip(lam, 0.0, 1.0)
    S = (V * lam) @ V.T
    H = L @ S @ L.T
    return 0.5 * (H + H.T), L @ S @ (Li @ g)


def _marginal(H8: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
    """(covariance of the pose block of an 8x8 information over ``[xi, c]``, its inverse: the
    marginal information ``H_xixi - H_xic H_cc^-1 H_cxi``); (None, that information) if singular."""
    Hm = H8[:6, :6] - H8[:6, 6:] @ np.linalg.solve(H8[6:, 6:], H8[6:, :6])
    Hm = 0.5 * (Hm + Hm.T)
    try:
        C = np.linalg.inv(Hm)
    except np.linalg.LinAlgError:
        return None, Hm
    if not np.all(np.isfinite(C)) or np.linalg.eigvalsh(0.5 * (C + C.T))[0] <= 0:
        return None, Hm
    return 0.5 * (C + C.T), Hm


@dataclass
class RefineResult:
    """``T`` (T_CiCj), information ``H`` (6x6) of the residuals used, and the noise factors:
    ``kappa`` (px per unit scale), ``s2_feat`` (feature variance factor, 1 unless kappa hit a
    bound), ``s2_dense`` / ``f_dense`` (dense variance and correlation factors, floored at 1),
    ``n_feat`` / ``n_dense`` inliers, ``overlap`` (fraction of source points with planes),
    ``H_feat`` / ``H_dense`` (the two parts of the pose information), ``B_feat`` (6x2, minus the
    pose-shift block of the information), ``common_shift`` (px, the keypoints' estimated common
    shift) and ``cov`` (6x6: the pose's covariance, the shift marginalised); ``H`` is its inverse."""

    T: np.ndarray
    H: np.ndarray
    H_feat: np.ndarray
    H_dense: np.ndarray
    B_feat: np.ndarray = field(default_factory=lambda: np.zeros((6, 2)))
    cov: np.ndarray | None = None
    common_shift: np.ndarray = field(default_factory=lambda: np.zeros(2))
    kappa: float = np.nan
    s2_feat: float = 1.0
    s2_dense: float = 1.0
    f_dense: float = 1.0
    n_feat: int = 0
    n_dense: int = 0
    overlap: float = 0.0
    rms_dense: float = np.nan
    converged: bool = False


_KAPPA = (0.05, 20.0)


def _solve_kappa(r, C_px, C_z, dof_pose: int = 6) -> tuple[float, float]:
    """``kappa`` with ``sum r^T (kappa^2 C_px + C_z)^-1 r = 2 m - dof`` (bisection in log kappa) and
    the remaining variance factor (1 unless kappa is at a bound)."""
    m = len(r)
    dof = max(2 * m - dof_pose, 1)

    def s2(k):
        C = k * k * C_px + C_z
        return float(np.sum(_quad2(C, r))) / dof

    lo, hi = np.log(_KAPPA[0]), np.log(_KAPPA[1])
    if s2(np.exp(hi)) > 1.0:
        return float(np.exp(hi)), s2(np.exp(hi))
    if s2(np.exp(lo)) < 1.0:
        return float(np.exp(lo)), 1.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if s2(np.exp(mid)) > 1.0:
            lo = mid
        else:
            hi = mid
    return float(np.exp(0.5 * (lo + hi))), 1.0


def _inv2(C: np.ndarray) -> np.ndarray:
    a, b, c, d = C[:, 0, 0], C[:, 0, 1], C[:, 1, 0], C[:, 1, 1]
    det = a * d - b * c
    out = np.empty_like(C)
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = d / det, -b / det, -c / det, a / det
    return out


def _quad2(C: np.ndarray, r: np.ndarray) -> np.ndarray:
    return np.einsum("ni,nij,nj->n", r, _inv2(C), r)


def _huber_weight(e: np.ndarray, k: float) -> np.ndarray:
    a = np.abs(e)
    return np.where(a <= k, 1.0, k / np.maximum(a, 1e-12))


def correlation_factor(e: np.ndarray, gr: np.ndarray, gc: np.ndarray, block: int) -> float:
    """``sum_b (sum_{m in b} e_m)^2 / sum_m e_m^2`` over blocks of ``block`` x ``block`` grid cells:
    the variance inflation of sums of the normalised residuals ``e`` by their correlation (1 when
    independent); floored at 1."""
    if len(e) < 2:
        return 1.0
    b = (gr // block) * 100003 + (gc // block)
    _, inv = np.unique(b, return_inverse=True)
    sums = np.bincount(inv, weights=e)
    return float(max(1.0, np.sum(sums ** 2) / max(np.sum(e ** 2), 1e-300)))


def refine(T0: np.ndarray, fm: FeatureMatches | None, src: DenseSource | None, planes: DensePlanes | None,
           cfg: VerifyConfig, feat_noise: tuple[float, float] | None = None,
           dense_noise: tuple[float, float] | None = None) -> RefineResult | None:
    """Robust Gauss-Newton for ``T = T_CiCj`` from ``T0`` over the feature residuals (``fm``), the
    dense residuals (``src`` against ``planes``) or both. Noise factors are estimated from the
    residuals unless given: ``feat_noise = (kappa, s2)``, ``dense_noise = (s2, f)``."""
    T = np.array(T0, float)
    use_f, use_d = fm is not None and len(fm.X) > 0, src is not None and planes is not None and len(src.P) > 0
    if not (use_f or use_d):
        return None
    kappa, s2f = feat_noise if feat_noise is not None else (1.0, 1.0)
    s2d, fd = dense_noise if dense_noise is not None else (1.0, 1.0)
    scale_d = 1.0  # robust residual scale of the dense part (for the gates)
    res = RefineResult(T, np.zeros((6, 6)), np.zeros((6, 6)), np.zeros((6, 6)))
    frozen = None  # the dense association, once fixed
    assoc = None
    c = np.zeros(2)  # the keypoints' common shift in image j (px), estimated with its prior
    sc2 = cfg.common_px ** 2
    for it in range(cfg.iterations + 1):
        H_f, g_f, H_d, g_d = np.zeros((6, 6)), np.zeros(6), np.zeros((6, 6)), np.zeros(6)
        B_f = np.zeros((6, 2))
        H_cc, g_c = np.eye(2), np.zeros(2)
        n_f = n_d = 0
        if use_f:
            r, J, C_px, C_z = feature_residuals(T, fm)
            r = r - c  # u_j - c - pi(p): d r / d c = -I
            okf = np.all(np.isfinite(r), axis=1)
            if feat_noise is None and okf.sum() > 3:
                # kappa from the current inliers (features beyond outlier_sigma at the current kappa dropped)
                q = _quad2(kappa ** 2 * C_px[okf] + C_z[okf], r[okf])
                inl = q < cfg.outlier_sigma ** 2 * 2 if it > 0 else np.ones(len(q), bool)
                if inl.sum() > 3:
                    kappa, s2f = _solve_kappa(r[okf][inl], C_px[okf][inl], C_z[okf][inl])
            C = kappa ** 2 * C_px + C_z
            q = np.full(len(r), np.inf)
            q[okf] = _quad2(C[okf], r[okf]) / s2f
            sel = q < cfg.outlier_sigma ** 2 * 2
            w = _huber_weight(np.sqrt(q[sel]), cfg.huber)
            Ci = _inv2(C[sel]) / s2f
            H_f = np.einsum("n,nki,nkl,nlj->ij", w, J[sel], Ci, J[sel])
            g_f = np.einsum("n,nki,nkl,nl->i", w, J[sel], Ci, r[sel])
            # the common shift's blocks: H_xi,c = -B_f, H_cc = sum W + I / sigma_c^2
            B_f = np.einsum("n,nki,nkl->il", w, J[sel], Ci)
            H_cc = np.einsum("n,nkl->kl", w, Ci) + np.eye(2) / sc2
            g_c = -np.einsum("n,nkl,nl->k", w, Ci, r[sel]) + c / sc2
            n_f = int(sel.sum())
        if use_d:
            if frozen is None and it >= cfg.assoc_iterations:
                frozen = (assoc[0], assoc[1], np.zeros_like(assoc[2]), assoc[3])
            rd, Jd, var, assoc = dense_residuals(T, src, planes, frozen)
            has = assoc[3]
            res.overlap = float(has.mean())
            gate = np.zeros(len(rd), bool)
            if it == 0 or not np.isfinite(scale_d):
                gate[has] = np.abs(rd[has]) < cfg.icp_max_dist
            else:
                gate[has] = np.abs(rd[has]) < cfg.outlier_sigma * scale_d * np.sqrt(var[has])
            if gate.sum() < 20:
                return None
            e = rd[gate] / np.sqrt(var[gate])
            scale_d = max(1.4826 * float(np.median(np.abs(e))), 1e-3)
            if dense_noise is None:
                s2d = max(1.0, float(np.mean(e ** 2)))
                fd = correlation_factor(e / np.sqrt(s2d), src.gr[gate], src.gc[gate], cfg.corr_block)
            wd = _huber_weight(e / max(scale_d, 1.0), cfg.huber) / (var[gate] * s2d * fd)
            H_raw = np.einsum("n,ni,nj->ij", wd, Jd[gate], Jd[gate])
            g_raw = np.einsum("n,ni,n->i", wd, Jd[gate], rd[gate])
            H_d, g_d = shrink_dense(H_raw, dense_normal_noise_information(T, src, planes, assoc, wd, gate), g_raw)
            n_d = int(gate.sum())
            res.rms_dense = float(np.sqrt(np.mean(rd[gate] ** 2)))
        # the full problem over [xi, c] (c only with features); the pose's covariance is its
        # marginal, cov(xi) = (H_xixi - B H_cc^-1 B^T)^-1
        H = np.zeros((8, 8))
        H[:6, :6], H[:6, 6:], H[6:, :6], H[6:, 6:] = H_f + H_d, -B_f, -B_f.T, H_cc
        g = np.r_[g_f + g_d, g_c if use_f else np.zeros(2)]
        res.H_feat, res.H_dense, res.B_feat = H_f, H_d, B_f
        res.cov, res.H = _marginal(H)
        res.common_shift = c.copy()
        res.kappa, res.s2_feat, res.s2_dense, res.f_dense, res.n_feat, res.n_dense = kappa, s2f, s2d, fd, n_f, n_d
        res.T = T
        if res.converged or it == cfg.iterations:
            break  # H and the noise factors are those at the final T
        # LM-style damping keeps unconstrained directions (a wall seen by the depth alone) in place
        lam = 1e-9 * max(np.trace(H[:6, :6]), 1e-12)
        try:
            dx8 = -np.linalg.solve(H + lam * np.eye(8) + 1e-6 * np.diag(np.diag(H)), g)
        except np.linalg.LinAlgError:
            return None
        dx = dx8[:6]
        if not np.all(np.isfinite(dx8)) or np.linalg.norm(dx) > 1.0:
            return None
        T = T @ se3_exp(dx)
        if use_f:
            c = c + dx8[6:]
        small = np.linalg.norm(dx[:3]) < 1e-7 and np.linalg.norm(dx[3:]) < 1e-6
        if use_d and frozen is None and np.linalg.norm(dx[:3]) < 1e-4 and np.linalg.norm(dx[3:]) < 2e-4:
            frozen = (assoc[0], assoc[1], np.zeros_like(assoc[2]), assoc[3])  # settled: fix it
            small = False  # at least one more step on the fixed association
        res.converged = bool(small and it >= 2)
    return res


# ---------------------------------------------------------------------------------------------
# Verification of a pair
# ---------------------------------------------------------------------------------------------
@dataclass
class Verification:
    T_CiCj: np.ndarray  # pose of the current camera (j) in the candidate camera (i)
    cov6: np.ndarray  # [omega, v], right-perturbed
    n_pnp_inliers: int
    icp_fitness: float  # fraction of j's dense points on i's depth within icp_max_dist (depth_overlap)
    icp_rmse: float  # rms point-to-plane residual (m) of the dense inliers
    notes: list[str] = field(default_factory=list)
    agreement_chi2: float = np.nan  # features vs depth (6 dof)
    kappa: float = np.nan  # keypoint noise (px per unit pyramid scale)
    dense_s2: float = 1.0  # dense residual variance factor over the depth model (>= 1)
    dense_f: float = 1.0  # dense correlation factor (>= 1)


def _reject(reasons: Counter | None, why: str):
    if reasons is not None:
        reasons[why] += 1
    return None


def depth_overlap(T: np.ndarray, src: DenseSource, depth_i: np.ndarray, K_i: np.ndarray, max_dist: float) -> float:
    """Fraction of j's source points that, mapped by ``T = T_CiCj``, land in image i on a pixel
    whose measured depth is within ``max_dist`` (m) of theirs (Open3D's ICP "fitness", projective)."""
    Y = src.P @ T[:3, :3].T + T[:3, 3]
    z = np.where(Y[:, 2] > 1e-6, Y[:, 2], np.nan)
    u = np.round(K_i[0, 0] * Y[:, 0] / z + K_i[0, 2])
    v = np.round(K_i[1, 1] * Y[:, 1] / z + K_i[1, 2])
    h, w = depth_i.shape
    inside = np.isfinite(z) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    zi = np.full(len(Y), np.nan)
    zi[inside] = depth_i[v[inside].astype(int), u[inside].astype(int)]
    with np.errstate(invalid="ignore"):
        return float(np.mean(np.abs(zi - z) < max_dist)) if len(Y) else 0.0


def image_pair_cov(T: np.ndarray, sigma_rot: float, sigma_trans: float) -> np.ndarray | None:
    """Covariance of ``Log(T_true^-1 T)`` for ``T = T_CiCj`` from both images' own pose errors
    (``a_i``, ``a_j``, each ``diag(sigma_rot^2 I, sigma_trans^2 I)`` in its camera's tangent):
    ``S + Ad(T^-1) S Ad(T^-1)^T``; None when both sigmas are 0."""
    if sigma_rot == 0.0 and sigma_trans == 0.0:
        return None
    S = np.diag([sigma_rot ** 2] * 3 + [sigma_trans ** 2] * 3)
    Ad = se3_adjoint(se3_inv(T))
    return S + Ad @ S @ Ad.T


def combination_chi2(T_F: np.ndarray, H_F: np.ndarray, T_D: np.ndarray, H_D: np.ndarray, T_J: np.ndarray,
                     S: np.ndarray | None = None) -> float:
    """How far the joint estimate ``T_J`` is from the information-weighted combination of the two
    separate ones, ``T_D Exp((H_F + H_D)^-1 H_F Log(T_D^-1 T_F))``, in the combined information
    (squared Mahalanobis distance). Near 0 when the problem is linear on the scale of the
    estimates' differences; large when the joint problem went somewhere neither part points to
    (a weakly constrained direction, a different association basin): its covariance then does
    not describe its error. With ``S`` (:func:`image_pair_cov`) the distance is measured in
    ``((H_F + H_D)^-1 + S)^-1``, the covariance the estimate is reported with."""
    from shared.geometry import se3_log

    Hs = H_F + H_D
    try:
        d = np.linalg.solve(Hs, H_F @ se3_log(se3_inv(T_D) @ T_F))
    except np.linalg.LinAlgError:
        return np.inf
    dd = se3_log(se3_inv(T_D @ se3_exp(d)) @ T_J)
    if S is not None:
        try:
            return float(dd @ np.linalg.solve(np.linalg.inv(Hs) + S, dd))
        except np.linalg.LinAlgError:
            return np.inf
    return float(dd @ Hs @ dd)


def agreement_chi2(T_F: np.ndarray, H_F: np.ndarray, T_D: np.ndarray, H_D: np.ndarray) -> float:
    """``d^T H_F (H_F + H_D)^-1 H_D d`` with ``d = Log(T_F^-1 T_D)``: the squared Mahalanobis
    distance between two independent estimates with informations ``H_F``, ``H_D`` (either may be
    singular; their sum may not)."""
    from shared.geometry import se3_log

    d = se3_log(se3_inv(T_F) @ T_D)
    M = H_F @ np.linalg.solve(H_F + H_D, H_D)
    return float(d @ (0.5 * (M + M.T)) @ d)


def verify_pair(kf_i: Keyframe, f_i: PlaceFeatures, kf_j: Keyframe, f_j: PlaceFeatures,
                cfg: VerifyConfig | None = None, reasons: Counter | None = None) -> Verification | None:
    """Geometric check of candidate keyframe i against current keyframe j, with the covariance of
    ``T_CiCj`` (module docstring). None when it fails; the reason is counted in ``reasons``."""
    from scipy.stats import chi2

    cfg = cfg or VerifyConfig()
    if len(f_i.desc) < cfg.min_inliers or len(f_j.desc) < cfg.min_inliers:
        return _reject(reasons, "few_features")
    m = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(f_j.desc, f_i.desc, k=2)
    pairs = [(a.queryIdx, a.trainIdx) for a, *b in m if b and a.distance < cfg.ratio * b[0].distance]
    pairs = [(qj, ti) for qj, ti in pairs if np.isfinite(f_i.depth[ti])]
    if len(pairs) < cfg.min_inliers:
        return _reject(reasons, "few_matches")
    qj, ti = np.array(pairs).T
    K_i, K_j = _K(kf_i), _K(kf_j)
    X_i = _backproject(f_i.uv[ti], f_i.depth[ti], K_i)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(X_i, f_j.uv[qj].astype(np.float64), K_j, None, iterationsCount=300,
                                            reprojectionError=cfg.ransac_px, confidence=0.999,
                                            flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < cfg.min_inliers:
        return _reject(reasons, "pnp")
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(X_i[inl], f_j.uv[qj][inl].astype(np.float64), K_j, None, rvec, tvec)
    T0 = se3_inv(se3(cv2.Rodrigues(rvec)[0], tvec.ravel()))  # T_CiCj
    noise = cfg.depth
    # Dense data: source grid of j, target planes of i (cached on the features of i).
    scale = max(1.0, kf_j.width / 320.0)
    _, d_i = keyframe_images(kf_i)
    _, d_j = keyframe_images(kf_j)
    step = max(2, int(round(cfg.grid_step * scale)))
    src = DenseSource.from_depth(d_j, K_j, step, cfg.max_depth_m, noise)
    if f_i.planes is None:
        win = int(round(cfg.plane_window * max(1.0, kf_i.width / 320.0))) | 1
        f_i.planes = DensePlanes.from_depth(d_i, K_i, win, noise, max_depth=cfg.max_depth_m)
    planes = f_i.planes
    if len(src.P) < 100 or planes.ok.sum() < 100:
        return _reject(reasons, "no_depth")
    # The refinement uses the inliers on a plane's interior only, with that plane's depth: a
    # keypoint near an edge or a depth discontinuity is often no fixed 3-D point at all (a
    # T-junction of foreground and background texture, or a bilinear depth across the step), and
    # on rendered pairs seen from far apart those made the features' covariance 3 times too small.
    uv_in, qj_in, ti_in = f_i.uv[ti][inl], qj[inl], ti[inl]
    z_pl, sz_pl = planes.depth_at(uv_in)
    on = np.isfinite(z_pl)
    s_i = f_i.scale[ti_in] if f_i.scale is not None else np.ones(len(ti_in))
    s_j = f_j.scale[qj_in] if f_j.scale is not None else np.ones(len(qj_in))
    notes = []
    if on.sum() < cfg.min_plane_features:
        # A real camera's depth has few interior planes at the keypoints (holes, quantisation,
        # clutter; a Kinect desk scene: 0-15 of ~300 inliers): refine on every inlier with its
        # pixel depth instead (bilinear, variance from the depth model); F against D still checks it.
        if f_i.depth_var_factor is None or cfg.image_sigma_rot == 0.0 and cfg.image_sigma_trans == 0.0:
            return _reject(reasons, "few_planar_features")
        z_pl = f_i.depth[ti_in]
        sz_pl = noise.sigma(z_pl) * np.sqrt(f_i.depth_var_factor[ti_in])
        on = np.isfinite(z_pl)
        notes.append("features at their pixel depth (too few inside planes)")
    fm = FeatureMatches.from_keypoints(uv_in[on], z_pl[on], s_i[on], sz_pl[on], K_i, f_j.uv[qj_in][on], s_j[on], K_j)
    F = refine(T0, fm, None, None, cfg)
    if F is None or F.n_feat < cfg.min_plane_features:
        return _reject(reasons, "pnp")
    if depth_overlap(F.T, src, d_i, K_i, cfg.icp_max_dist) < cfg.min_overlap:
        return _reject(reasons, "small_overlap")
    D = refine(F.T, None, src, planes, cfg)
    J = refine(F.T, fm, src, planes, cfg)
    if D is None or J is None:
        return _reject(reasons, "small_overlap")
    overlap = depth_overlap(J.T, src, d_i, K_i, cfg.icp_max_dist)
    if overlap < cfg.min_overlap:
        return _reject(reasons, "small_overlap")
    # the images' own errors (VerifyConfig.image_sigma_*): in F's covariance for the agreement
    # test (F - D then has covariance C_F + S + H_D^-1), and in the estimate's
    S = image_pair_cov(F.T, cfg.image_sigma_rot, cfg.image_sigma_trans)
    H_F = F.H
    if S is not None:
        if F.cov is None:
            return _reject(reasons, "degenerate")
        H_F = np.linalg.inv(F.cov + S)
    chi2_fd = agreement_chi2(F.T, H_F, D.T, D.H)
    if not np.isfinite(chi2_fd) or chi2_fd > chi2.ppf(cfg.agreement_probability, 6):
        return _reject(reasons, "disagree")
    if combination_chi2(F.T, F.H, D.T, D.H, J.T, S) > chi2.ppf(cfg.agreement_probability, 6):
        return _reject(reasons, "nonlinear")
    cov = J.cov
    if cov is None:
        return _reject(reasons, "degenerate")
    if S is not None:
        cov = cov + image_pair_cov(J.T, cfg.image_sigma_rot, cfg.image_sigma_trans)
    if not np.all(np.isfinite(cov)) or np.any(np.linalg.eigvalsh(0.5 * (cov + cov.T)) <= 0):
        return _reject(reasons, "degenerate")
    ev = np.linalg.eigvalsh(D.H)
    if ev[0] < 1e-6 * ev[-1]:
        notes.append("depth degenerate in some direction (the features constrain it)")
    return Verification(J.T, 0.5 * (cov + cov.T), int(J.n_feat), float(overlap), float(J.rms_dense), notes,
                        agreement_chi2=chi2_fd, kappa=float(J.kappa), dense_s2=float(J.s2_dense),
                        dense_f=float(J.f_dense))


# ---------------------------------------------------------------------------------------------
# 4-DoF loop closure
# ---------------------------------------------------------------------------------------------
def _T_NB(roll: float, pitch: float) -> np.ndarray:
    return se3(rot_from_euler_zyx(roll, pitch, 0.0), np.zeros(3))


def node_relative(T_CiCj: np.ndarray, roll_i: float, pitch_i: float, roll_j: float, pitch_j: float,
                  T_BC: np.ndarray) -> np.ndarray:
    """``T_NiNj = T_NiBi T_BC T_CiCj T_CB T_BjNj`` (4x4)."""
    return _T_NB(roll_i, pitch_i) @ T_BC @ T_CiCj @ se3_inv(T_BC) @ se3_inv(_T_NB(roll_j, pitch_j))


def _euler_rows(R: np.ndarray) -> np.ndarray:
    """Rows (3, 3) mapping a right (body-side) rotation perturbation to ZYX Euler [roll, pitch, yaw]."""
    from shared.geometry import euler_zyx_from_rot

    phi, theta, _ = euler_zyx_from_rot(R)
    sp, cp, ct, tt = np.sin(phi), np.cos(phi), np.cos(theta), np.tan(theta)
    return np.array([[1.0, sp * tt, cp * tt], [0.0, cp, -sp], [0.0, sp / ct, cp / ct]])


def closure_jacobians(T_CiCj: np.ndarray, roll_i: float, pitch_i: float, roll_j: float, pitch_j: float,
                      T_BC: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Jacobians of ``z = [x, y, z, yaw, roll, pitch]`` of ``T_NiNj`` (6, ...) with respect to the
    registration ``xi`` (``T_CiCj Exp(xi)``: 6x6), keyframe i's ``[roll, pitch]`` (6x2) and
    keyframe j's (6x2); also ``T_NiNj``. Rows 0-3 are the 4-DoF closure, 4-5 its tilt."""
    T_CB = se3_inv(T_BC)
    T_Ni = _T_NB(roll_i, pitch_i)
    T_Nj = _T_NB(roll_j, pitch_j)
    Bm = T_CB @ se3_inv(T_Nj)
    TN = T_Ni @ T_BC @ T_CiCj @ Bm
    E = _euler_rows(TN[:3, :3])
    M = np.zeros((6, 6))  # right tangent eta of T_NiNj -> [x, y, z, yaw, roll, pitch]
    M[:3, 3:] = TN[:3, :3]
    M[3, :3] = E[2]
    M[4, :3] = E[0]
    M[5, :3] = E[1]

    def S(roll):  # [d roll, d pitch] -> right rotation perturbation of R_NB = Ry(pitch) Rx(roll)
        out = np.zeros((6, 2))
        out[:3, 0] = [1.0, 0.0, 0.0]
        out[:3, 1] = rot_x(roll).T @ np.array([0.0, 1.0, 0.0])
        return out

    C = T_BC @ T_CiCj @ Bm
    J_xi = M @ se3_adjoint(se3_inv(Bm))
    J_i = M @ se3_adjoint(se3_inv(C)) @ S(roll_i)
    J_j = -M @ se3_adjoint(T_Nj) @ S(roll_j)
    return J_xi, J_i, J_j, TN


def loop_closure_from_camera(v: Verification, kf_i: Keyframe, kf_j: Keyframe, lc_id: int,
                             roll_pitch_sigma: float = ROLL_PITCH_SIGMA, cfg: VerifyConfig | None = None,
                             reasons: Counter | None = None) -> LoopClosure | None:
    """The 4-DoF loop closure ``i -> j`` from a verified camera pose, its covariance from the
    registration's and the keyframes' roll/pitch uncertainty (module docstring). None if its roll
    or pitch is not zero within its covariance, or its covariance is too large to be useful."""
    from scipy.stats import chi2

    cfg = cfg or VerifyConfig()
    T_BC = np.asarray(kf_i.T_BC, float).reshape(4, 4)
    J_xi, J_i, J_j, TN = closure_jacobians(v.T_CiCj, kf_i.roll, kf_i.pitch, kf_j.roll, kf_j.pitch, T_BC)
    C = J_xi @ v.cov6 @ J_xi.T + roll_pitch_sigma ** 2 * (J_i @ J_i.T + J_j @ J_j.T)
    C = 0.5 * (C + C.T)
    from shared.geometry import euler_zyx_from_rot

    roll, pitch, yaw = euler_zyx_from_rot(TN[:3, :3])
    tilt = np.array([roll, pitch])
    if np.degrees(np.arccos(np.clip(TN[2, 2], -1, 1))) > cfg.max_tilt_deg:
        return _reject(reasons, "tilted")
    if float(tilt @ np.linalg.solve(C[4:, 4:], tilt)) > chi2.ppf(cfg.tilt_probability, 2):
        return _reject(reasons, "tilted")
    C4 = C[:4, :4] + np.eye(4) * 1e-12
    if np.sqrt(np.linalg.eigvalsh(C4[:3, :3])[-1]) > cfg.max_position_sigma or np.sqrt(C4[3, 3]) > cfg.max_yaw_sigma:
        return _reject(reasons, "degenerate")
    return LoopClosure(from_node=kf_i.node, to_node=kf_j.node, translation=TN[:3, 3].tolist(), yaw=float(yaw),
                       covariance=C4.ravel().tolist(), source="place-recognition", id=int(lc_id))


def closure_from_pair(kf_i: Keyframe, f_i: PlaceFeatures, kf_j: Keyframe, f_j: PlaceFeatures, lc_id: int,
                      roll_pitch_sigma: float = ROLL_PITCH_SIGMA, cfg: VerifyConfig | None = None,
                      reasons: Counter | None = None) -> LoopClosure | None:
    """:func:`verify_pair` then :func:`loop_closure_from_camera`; the reason of a rejection in ``reasons``."""
    v = verify_pair(kf_i, f_i, kf_j, f_j, cfg, reasons)
    if v is None:
        return None
    lc = loop_closure_from_camera(v, kf_i, kf_j, lc_id, roll_pitch_sigma, cfg, reasons)
    if lc is not None and reasons is not None:
        reasons["accepted"] += 1
    return lc


class PlaceRecognizer:
    """Keyframes in, loop closures out: ``add(kf)`` returns verified loop closures to earlier nodes.
    ``counts``: how each verified candidate ended (``accepted`` or the reason it was rejected)."""

    def __init__(self, vocab: Vocabulary | None = None, min_gap: int = 20, top_k: int = 3, min_score: float = 0.1,
                 roll_pitch_sigma: float = ROLL_PITCH_SIGMA, cfg: VerifyConfig | None = None):
        self.vocab = vocab if vocab is not None else Vocabulary.load()
        self.db = PlaceDatabase()
        self.kfs: dict[int, Keyframe] = {}
        self.feats: dict[int, PlaceFeatures] = {}
        self.min_gap, self.top_k, self.min_score = min_gap, top_k, min_score
        self.roll_pitch_sigma = float(roll_pitch_sigma)
        self.cfg = cfg or VerifyConfig()
        self.counts: Counter = Counter()

    @staticmethod
    def loop_closure_id(i: int, j: int) -> int:
        """Deterministic id of the loop closure i -> j (kept apart from operator / robot ids, and the
        same after a restart, so a re-found loop closure is recognised as a duplicate)."""
        return (1 << 50) + (int(j) << 24) + int(i)

    def index(self, kf: Keyframe) -> PlaceFeatures:
        """Add a keyframe to the database without searching (rebuilding after a restart)."""
        f = keyframe_features(kf, self.vocab)
        self.db.add(kf.node, f.bow)
        self.kfs[kf.node] = kf
        self.feats[kf.node] = f
        return f

    def add(self, kf: Keyframe, extra_candidates=()) -> list[LoopClosure]:
        f = keyframe_features(kf, self.vocab)
        cands = [n for n, _ in self.db.query(f.bow, kf.node - self.min_gap, self.top_k, self.min_score)]
        cands += [n for n in extra_candidates if n in self.kfs and n not in cands]
        out = []
        for n in cands:
            lc = closure_from_pair(self.kfs[n], self.feats[n], kf, f, self.loop_closure_id(n, kf.node),
                                   self.roll_pitch_sigma, self.cfg, self.counts)
            if lc is not None:
                out.append(lc)
        self.db.add(kf.node, f.bow)
        self.kfs[kf.node] = kf
        self.feats[kf.node] = f
        return out


__all__ += ["Verification", "RefineResult", "keyframe_images", "orb", "bilinear_depth", "agreement_chi2",
            "combination_chi2", "image_pair_cov", "depth_overlap", "shrink_dense", "dense_normal_noise_information",
            "correlation_factor"]

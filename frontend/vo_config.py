"""Configuration of the keyframe RGB-D visual odometry (``frontend/vo``), a msgspec struct.

Every field has a default, so ``VoConfig()`` is the configuration the tests and benchmark use; a
TOML file only needs the keys it changes (``shared.config.loads(text, VoConfig)``). Units: pixels,
metres, radians, grey levels (0-255) unless a comment says otherwise.
"""

from __future__ import annotations

from typing import Annotated

import msgspec

from shared.config import Section

__all__ = ["VoConfig", "kinect_profile", "sim_kinect_profile", "profile_for_camera", "filter_settings_for_camera",
           "SIM_KINECT_COVARIANCE", "SIM_KINECT_FILTER", "SIM_KINECT_INDEPENDENT_INFLATION"]

Pos = Annotated[float, msgspec.Meta(gt=0.0)]
NonNeg = Annotated[float, msgspec.Meta(ge=0.0)]
NonNegInt = Annotated[int, msgspec.Meta(ge=0)]
Frac = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
PosInt = Annotated[int, msgspec.Meta(ge=1)]


class VoConfig(Section):
    """Keyframe RGB-D VO settings (features, PnP, refinement, covariance, keyframes, image checks)."""

    # --- features (ORB: FAST corners + rotated BRIEF, OpenCV) ---
    n_features: PosInt = 1000  # ORB features per image
    n_levels: PosInt = 4  # ORB pyramid levels
    scale_factor: Annotated[float, msgspec.Meta(gt=1.0, le=2.0)] = 1.3  # ORB pyramid ratio
    fast_threshold: PosInt = 12  # FAST corner threshold (grey levels)
    grid_cols: PosInt = 8  # keyframe features are spread over a grid_cols x grid_rows grid
    grid_rows: PosInt = 6
    subpixel: bool = False  # refine keypoints with cv2.cornerSubPix
    max_hamming: PosInt = 64  # ORB descriptor distance accepted for a match (of 256 bits)
    ratio_test: Frac = 0.85  # Lowe's ratio between best and second best match
    prior_gate_px: Pos = 40.0  # with a prior pose, matches farther than this from the prediction are dropped
    prior_tracking: bool = True  # with a prior, first try LK from the predicted pixels (no ORB); ORB if that fails
    prior_klt_levels: Annotated[int, msgspec.Meta(ge=0, le=5)] = 3  # LK pyramid levels on that path

    # --- sub-pixel tracking: after PnP, every keyframe feature is tracked (pyramidal Lucas-Kanade)
    # from its keyframe patch to the pixel the pose predicts, and the pose is refined again on these ---
    klt_refine: bool = True
    klt_window: PosInt = 9  # px, LK window side
    klt_levels: Annotated[int, msgspec.Meta(ge=0, le=5)] = 1  # LK pyramid levels above full resolution
    klt_max_shift_px: Pos = 4.0  # px, an LK result farther than this from the prediction is dropped
    klt_pixel_sigma: Pos = 0.25  # px, 1-sigma LK localisation

    # --- camera timing (used when the caller passes the camera's twist) ---
    rolling_shutter_s: NonNeg = 0.0  # s, colour image readout time top to bottom row (0: global shutter)
    motion_from_estimates: bool = False  # re-refine each image with the twist of its own last two estimates (no gyro)

    # --- depth of keyframe features ---
    depth_min: NonNeg = 0.3  # m
    depth_max: Pos = 6.0  # m
    depth_edge_rel: Pos = 0.03  # a feature whose 3x3 depth range exceeds this fraction of z is on an edge

    # --- PnP RANSAC (cv2.solvePnPRansac) ---
    ransac_reproj_px: Pos = 3.0
    ransac_iterations: PosInt = 500  # at most; RANSAC stops early once confident
    ransac_confidence: Annotated[float, msgspec.Meta(gt=0.0, lt=1.0)] = 0.999
    min_matches: PosInt = 20  # fewer matches than this: "few_matches"
    min_inliers: PosInt = 15  # fewer RANSAC/refinement inliers than this: "few_inliers"
    min_inlier_ratio: Frac = 0.25  # inliers / matches below this: "few_inliers"
    max_translation: Pos = 1.5  # m, a larger jump from the keyframe is rejected as "implausible"

    # --- nonlinear least-squares refinement (Gauss-Newton on reprojection, Huber weights) ---
    refine_iterations: PosInt = 8
    huber_k: Pos = 2.5  # Huber threshold on the norm of a point's whitened residual
    outlier_sigmas: Pos = 4.0  # whitened residual beyond this is an outlier after refinement
    pixel_sigma: Pos = 0.7  # px, 1-sigma feature localisation at pyramid level 0 (grows with level)
    use_depth_residual: bool = True  # also fit the current frame's depth at each feature
    depth_sigma_a: NonNeg = 0.0012  # m, depth noise model sigma(z) = a + b (z - 0.4)^2
    depth_sigma_b: NonNeg = 0.0019  # 1/m
    depth_sigma_rel: NonNeg = 0.0  # extra relative depth error (e.g. a real sensor's bias), sigma += rel * z
    estimate_pixel_noise: bool = True  # fit the feature noise to the residuals (see refine.py)
    estimate_depth_noise: bool = False  # also fit a depth-noise factor (two variance components, refine.py)
    scale_by_residuals: bool = True  # multiply the covariance by max(1, residual variance factor)
    cov_inflation: Pos = 2.0  # constant factor on the covariance, calibrated on rendered pairs (refine.py)
    image_sigma_rot: NonNeg = 0.0  # rad per axis, each image's own pose error the residuals cannot show (odometry.py)
    image_sigma_trans: NonNeg = 0.0  # m per axis, likewise
    image_rate_sigma_s: NonNeg = 0.0  # s, an image's rotation error grows as this x its angular rate (rad per axis)
    image_sigma_trans_rel: NonNeg = 0.0  # m per m of the image's median feature depth, translation per axis
    cov_cluster_cols: NonNegInt = 0  # >0 (with rows): cluster-robust covariance over a cols x rows grid (refine.py)
    cov_cluster_rows: NonNegInt = 0
    max_position_sigma: Pos = 0.2  # m, an estimate less certain than this is rejected as "degenerate"

    # --- keyframe policy (paper's code: 0.25 m or 0.15 rad) ---
    kf_translation: Pos = 0.25  # m
    kf_rotation: Pos = 0.15  # rad
    kf_min_inliers: PosInt = 60  # weak tracking: fewer inliers than this
    kf_min_overlap: Frac = 0.35  # weak tracking: fraction of keyframe features seen as inliers
    kf_min_features: PosInt = 60  # a frame needs this many features with depth to become a keyframe

    # --- image checks (quality.py) ---
    dark_mean: NonNeg = 20.0  # mean grey below this: "dark"
    bright_mean: NonNeg = 240.0  # mean grey above this: "overexposed"
    blank_std: NonNeg = 4.0  # grey standard deviation below this: "blank"
    texture_min: NonNeg = 2.0  # std of the Laplacian at 1/8 resolution below this: "textureless"
    blur_ratio_min: NonNeg = 0.2  # fine / coarse band energy (see quality.py) below this: "blurred"
    image_noise_std: NonNeg = 2.0  # grey levels, the camera's pixel noise (removed from the blur measure)
    min_depth_fraction: Frac = 0.2  # valid depth pixels below this fraction: "missing_depth"

    def __post_init__(self) -> None:
        if self.depth_max <= self.depth_min:
            raise ValueError("vo.depth_max must exceed vo.depth_min")
        if self.bright_mean <= self.dark_mean:
            raise ValueError("vo.bright_mean must exceed vo.dark_mean")
        if self.min_inliers < 6:
            raise ValueError("vo.min_inliers must be at least 6 (a pose has 6 degrees of freedom)")


def kinect_profile() -> VoConfig:
    """The settings for real Kinect v1 data (TUM RGB-D), ``relnav vo``'s profile for TUM folders.

    Everything else is the default. The constants marked "fitted" come from
    ``python -m tools.bench.vo_real DATA --calibrate`` on the FIRST half (frame time before the
    median) of tum-rgbd-fr1-rpy-15hz (TUM freiburg1_rpy, every other frame) and are checked on its
    second half (numbers in the report / README).

    - ``estimate_depth_noise``: real Kinect depth is 2-4x noisier than the simulator's model at
      feature pixels (edges, quantisation, colour-depth misregistration); with the depth noise
      held at the model the pixel-noise factor k ran into its bound (20) on every frame and the
      fit was left to the depth residuals.
    - ``motion_from_estimates``: the camera turns at up to 190 deg/s (median 67) with no gyro; the
      twist of the image's own last two estimates is twice as accurate as a constant-velocity
      prediction (18 vs 33 deg/s RMS against the motion capture's) and drives the two corrections.
    - ``rolling_shutter_s`` = 0.015 (fitted): the colour camera's readout time.
    - ``cov_cluster_cols`` x ``cov_cluster_rows`` = 8 x 6: the cluster-robust covariance
      (refine.py). Real tracking errors are shared by neighbouring features (on fr1_rpy the
      cluster-robust covariance is 4-6x the model one; for independent errors they agree).
    - ``cov_inflation``, ``image_sigma_rot``, ``image_sigma_trans``, ``image_rate_sigma_s``,
      ``image_sigma_trans_rel`` (fitted by maximum likelihood): each image's own pose error, which
      the residuals cannot show (timing, shutter model, depth registration, and the ground truth's
      own error, which these data cannot separate), shared by every estimate that uses the image:
      per axis sqrt(0.41 mrad^2 + (2.1 ms x its angular rate)^2) in rotation, 1.1 mm per metre of
      its median feature depth in translation (the constant translation part fitted to 0). The fit preferred
      these to an error growing with the motion from the keyframe: the errors do not grow with
      the true motion (shared/MODEL.md, "VO covariance on a real Kinect"). Fitted against the
      ground truth at image stamp -6 ms (``tools.vo.FR1_RPY_TRUTH_OFFSET_S``, the same profile-
      likelihood fit's maximum, on either half).
    """
    return VoConfig(estimate_depth_noise=True, motion_from_estimates=True, rolling_shutter_s=0.015,
                    cov_cluster_cols=8, cov_cluster_rows=6, cov_inflation=14.8, image_sigma_rot=4.1e-4,
                    image_sigma_trans=0.0, image_rate_sigma_s=2.1e-3, image_sigma_trans_rel=1.1e-3)


#: The covariance constants of the VO on SIMULATED Kinect images (``tools/sim/render.py``'s
#: ``kinect`` camera profile), the one place they live; produced by ``python -m tools.bench.vo_sim
#: TRAIN --filter`` (TRAIN: the 24 s ``manual`` flight, seed 1, 640 x 480, simulated with the
#: kinect camera; checked on the main job's seed 0 with ``python -m tools.bench.kinect_run``).
#: The maximum-likelihood fit of the errors against the simulator's truth (each estimate
#: independent, as ``tools/bench/vo_real.py --calibrate`` does on real data) gives inflation 33.7
#: and no per-image floor; the filter, which takes the correlated estimates of one keyframe as
#: independent, needs 3.3x that (shared/MODEL.md "VO settings for the recording's camera").
#: Refit with that command whenever the renderer or the VO's covariance model changes. The
#: real-Kinect profile's cluster-robust covariance and per-image rate / depth terms (fitted on
#: fr1_rpy after these constants) are off here: the fit above was made without them.
SIM_KINECT_COVARIANCE: dict[str, float] = {"cov_inflation": 111.0, "image_sigma_rot": 0.0, "image_sigma_trans": 0.0,
                                           "image_rate_sigma_s": 0.0, "image_sigma_trans_rel": 0.0,
                                           "cov_cluster_cols": 0, "cov_cluster_rows": 0}


#: The ``[filter]`` settings that go with :data:`SIM_KINECT_COVARIANCE` (:func:`filter_settings_for_camera`;
#: ``relnav run`` applies them with the profile, a ``--config`` ``[filter]`` key wins). Empty: the
#: keyframe-image VO error state (``vo_keyframe_error``, shared/MODEL.md "Keyframe-image VO
#: error") is not on for the simulated Kinect. Fitted with it (``python -m tools.bench.vo_sim``
#: on the 24 s seed-1 flight) and measured on the main job's flight (``python -m
#: tools.bench.kinect_run``), no setting made every filter block consistent AND kept the back
#: end's node NEES: the ML fits (inflation 39.5 with share 0.663; "scaled" 24.6 with 0.518) are
#: worse than the independent 111 everywhere; inflation 111 with the "scaled" model and its
#: fitted share 0.518 puts all five filter blocks inside their intervals but raises the back
#: end's node NEES from 1.51 to 1.94 per dof (consecutive edges correlate more than emitted).
#: To try it: ``[filter] vo_keyframe_error = true, vo_keyframe_share = 0.518,
#: vo_keyframe_error_model = "scaled"`` (the inflation stays 111).
SIM_KINECT_FILTER: dict[str, object] = {}

#: The inflation of the profile before the keyframe-image error state (the filter took every
#: estimate as independent and needed 3.3x the per-estimate fit): for comparisons
#: (``python -m tools.bench.kinect_run REC --vo-inflation 111 --config independent.toml``).
SIM_KINECT_INDEPENDENT_INFLATION = 111.0


def sim_kinect_profile(camera=None) -> VoConfig:
    """The settings for SIMULATED Kinect v1 images (a recording whose ``vehicle.toml`` has
    ``camera.profile = "kinect"``, written by ``relnav simulate``).

    The physical corrections of :func:`kinect_profile` (depth-noise factor, the image's own twist
    for the rolling-shutter and colour-to-depth time corrections; distortion comes from the
    camera itself), with the rolling-shutter readout the recording declares
    (``camera.rolling_shutter_s``, 27 ms for the simulated Kinect; :func:`kinect_profile`'s
    15 ms when it declares none) and the covariance constants of :data:`SIM_KINECT_COVARIANCE`:
    the simulator's images are easier than a real Kinect's (no truth error, a perfect shutter
    model, exactly known time offsets), so the real-data constants of :func:`kinect_profile`
    (inflation 66.9) make the VO's covariance several times too large there."""
    import msgspec

    rs = float(getattr(camera, "rolling_shutter_s", 0.0) or 0.0) if camera is not None else 0.0
    base = kinect_profile()
    return msgspec.structs.replace(base, rolling_shutter_s=rs if rs > 0 else base.rolling_shutter_s,
                                   **SIM_KINECT_COVARIANCE)


def profile_for_camera(camera) -> tuple[VoConfig, str, str]:
    """The VO settings that fit a recording's declared camera (``vehicle.toml`` ``[camera]``, a
    :class:`shared.config.CameraConfig`): ``(config, name, why)``.

    - ``camera.profile == "kinect"`` (images rendered by the simulator's Kinect profile):
      :func:`sim_kinect_profile`, name ``"kinect-sim"``;
    - anything else (the ideal simulated camera, a real camera's bag): ``VoConfig()``, ``"default"``.
    """
    prof = getattr(camera, "profile", "ideal")
    if prof == "kinect":
        return (sim_kinect_profile(camera), "kinect-sim",
                "vehicle.toml declares camera.profile = \"kinect\" (images rendered like a Kinect v1): "
                "frontend.vo_config.sim_kinect_profile() (distortion from vehicle.toml, rolling shutter "
                f"{1e3 * float(getattr(camera, 'rolling_shutter_s', 0.0)):g} ms, depth time offset "
                f"{1e3 * float(getattr(camera, 'depth_time_offset_s', 0.0)):+g} ms, covariance fitted on simulated "
                "Kinect flights)")
    return VoConfig(), "default", f"vehicle.toml declares camera.profile = {prof!r}: the [vo] defaults"


def filter_settings_for_camera(camera) -> dict:
    """The ``[filter]`` settings that belong to :func:`profile_for_camera`'s VO settings for this
    camera (``{}``: none). For ``camera.profile == "kinect"``: :data:`SIM_KINECT_FILTER` (the
    keyframe-image VO error and its share, fitted with the profile's covariance). ``relnav run``
    applies them with the profile, except the keys its ``--config`` ``[filter]`` sets."""
    if getattr(camera, "profile", "ideal") == "kinect":
        return dict(SIM_KINECT_FILTER)
    return {}

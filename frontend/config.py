"""Front-end configuration: one tree for the front-end process, ``FrontendConfig``: the relative
MEKF's tuning ``[filter]`` (:class:`FilterConfig`), the keyframe VO ``[vo]``
(:class:`frontend.vo_config.VoConfig`) and ``vo_delay_s``.

Loaded from TOML with :func:`shared.config.load` (unknown keys are errors naming the key). Sensor
noise densities, rates, the drag coefficient and the camera extrinsics come from ``vehicle.toml``
(:class:`shared.config.VehicleConfig`); this file only holds what the filter's designer tunes.

Units: SI. Continuous-time process noise densities are variances per second
(``unit^2/s``), added to the error-state derivative (shared/MODEL.md ``Q``).
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from shared.config import NonNeg, Pos, Prob, Section, Vec3  # noqa: F401  (re-exported constraint aliases)
from frontend.vo_config import VoConfig

__all__ = ["FilterConfig", "FrontendConfig"]


class FilterConfig(Section):
    """Tuning of the relative MEKF (shared/MODEL.md, paper eq. 24)."""

    gamma: Pos = 1.0  # tuning factor on the process noise, P' = A P + P A^T + gamma (B G B^T + Q)
    # Extra continuous process noise on the kinematic blocks (tuning; 0 = the IMU model only).
    q_pos: NonNeg = 0.0  # m^2/s on dp
    q_att: NonNeg = 0.0  # rad^2/s on dth
    q_vel: NonNeg = 1e-6  # (m/s)^2/s on dv
    q_calib: NonNeg = 0.0  # on the camera extrinsic errors (rad^2/s, m^2/s)
    # Initial standard deviations of the error state.
    init_std_att: Pos = 0.02  # rad, roll/pitch/yaw error
    init_std_vel: Pos = 0.05  # m/s
    init_std_pos: Pos = 1e-6  # m (the node frame starts at the body: known by definition)
    init_std_gyro_bias: Pos = 0.005  # rad/s
    init_std_accel_bias: Pos = 0.05  # m/s^2
    init_std_accel_bias_z: Pos = 0.05  # m/s^2 (b_az, with accel_bias_z)
    init_std_calib_rot: Pos = 0.01  # rad
    init_std_calib_pos: Pos = 0.01  # m
    gate_prob: Prob = 0.999  # Mahalanobis gate: reject when r^T S^-1 r > chi2.ppf(gate_prob, dim r)
    history_s: Pos = 0.5  # s of history kept for delayed VO results
    max_step_s: Pos = 0.01  # s, longest single propagation step (longer intervals are subdivided)
    max_imu_gap_s: Pos = 0.05  # s, a longer gap between IMU samples is bridged with a counted warning
    use_extrinsics: bool = False
    # Carry the keyframe's roll/pitch error as 3 cloned error states (17/23 instead of 14/20):
    # shared/MODEL.md treats R_NBr as exact, which makes VO updates overconfident in roll and pitch.
    keyframe_clone: bool = True
    # Carry, as 4 "consider" states that measurements never correct (Schmidt), the error of the
    # current node's global pose [x, y, z, yaw] and its correlation with the relative state, so the
    # chained global position gets an honest covariance (consecutive edges are correlated).
    # Reporting only: the estimate is identical with or without it (costs ~40% speed, so it is off
    # in flight; `relnav run` turns it on). Needs keyframe_clone.
    global_covariance: bool = False
    # The z accelerometer bias b_az as a state (shared/MODEL.md Part II): a_z is the propagation
    # input, v_z' = ... + a_z,m - b_az; random walk with vehicle.imu.accel_bias_walk.
    accel_bias_z: bool = True
    # Camera-IMU time offset t_d as a state (online temporal calibration, as OpenVINS): the image
    # stamped t_img was taken at IMU time t_img + t_d. The VO result is applied at t_img + t_d^.
    estimate_time_offset: bool = False
    init_time_offset_s: Annotated[float, msgspec.Meta(ge=-0.5, le=0.5)] = 0.0  # t_d^ at the start
    init_std_time_offset: Pos = 0.02  # s
    q_time_offset: NonNeg = 0.0  # s^2/s, random walk of t_d
    # add the covariance of the VO model's second-order term dt_d x (body twist error) to the VO's
    # (the Jacobian on t_d is taken at the estimated velocity; shared/MODEL.md "Time offset: the bilinear term")
    time_offset_second_order: bool = True
    # add the covariance of the VO model's second-order term (relative-pose error) x (extrinsic
    # error) to the VO's (the Jacobian on the extrinsics is taken at the estimated relative pose;
    # shared/MODEL.md "Extrinsics: the bilinear term")
    extrinsics_second_order: bool = True
    # Emit with every edge its cross-covariance with the previous edge (Edge.cross_covariance),
    # from 4 Schmidt consider states carrying the last edge's error (shared/MODEL.md Part II).
    edge_cross_covariance: bool = True
    # VO covariance as the filter uses it: cov * vo_cov_scale + diag(vo_cov_floor_rad^2 x3,
    # vo_cov_floor_m^2 x3). The VO's own covariance holds only its image noise; calibration
    # errors that are not states (extrinsics off, time offset off, rolling shutter, ...) are not
    # in it. Defaults: the VO's covariance as given.
    vo_cov_scale: Pos = 1.0
    vo_cov_floor_rad: NonNeg = 0.0
    vo_cov_floor_m: NonNeg = 0.0
    vo_mode: Literal["full", "split"] = "full"  # one 6-DoF VO update, or the paper's position + attitude
    # The current keyframe image's VO error as 6 error states db_K (shared/MODEL.md "Keyframe-image
    # VO error"): every VO estimate against one keyframe shares the keyframe image's depth and
    # feature errors, which the filter otherwise takes as independent. Of the VO covariance C (after
    # vo_cov_scale / floors) the share vo_keyframe_share (rho) is the keyframe's: the update uses
    # R = (1 - rho) C, and the first estimate against a keyframe sets P[db_K] = rho C. Reset to
    # 0 (marginalised) at every new keyframe. vo_mode = "full" only.
    vo_keyframe_error: bool = False
    vo_keyframe_share: Annotated[float, msgspec.Meta(ge=0.0, lt=1.0)] = 0.0
    # "constant": one b_K per keyframe (H = I6 on db_K, P[db_K] = rho C_first at its first estimate);
    # "scaled": the shared part of estimate i is sqrt(rho) C_i^(1/2) beta_K with beta_K ~ N(0, I6)
    # (H = sqrt(rho) C_i^(1/2) on dbeta_K): it grows with each estimate's own covariance.
    vo_keyframe_error_model: Literal["constant", "scaled"] = "constant"
    use_accel_drag: bool = True  # x/y accelerometer updates through the rotor-drag model
    # Drag update every drag_decimation IMU samples with the mean of the last drag_decimation
    # lateral accelerometer samples (rotor vibration is coloured: a low-passed, decimated
    # measurement with the variance of the mean is closer to white; tools/euroc_drag.py fits it).
    drag_decimation: Annotated[int, msgspec.Meta(ge=1, le=1000)] = 1
    # Standard deviation (m/s^2) of one (averaged) drag measurement; 0: the white-noise value
    # accel_noise_density * sqrt(imu.rate_hz / drag_decimation).
    drag_noise_std: NonNeg = 0.0
    # Position (m, in B FRD) of the drag centre M (centre of mass / rotor plane) relative to the
    # IMU (B's origin). Non-zero: the lateral accelerometer is referred to M before the drag update,
    # z = a_xy + [w' x p_BM + w x (w x p_BM) + (mu/m) w x p_BM]_xy from the gyro (shared/MODEL.md
    # "Drag lever arm"; relnav euroc-drag fits it). Default: the IMU at M (no correction).
    drag_p_BM: Vec3 = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.0])
    # The x/y accelerometer as a propagation input (strapdown, shared/MODEL.md "Lateral
    # accelerometer as input"): v_xy' = ... + a_xy,m - b_a with the accelerometer's noise density,
    # instead of the drag model -(mu/m) v_xy; the drag then acts only through the x/y update, whose
    # slow error (the rotor-drag residual) no longer drives the velocity. numpy kernels only so far.
    accel_xy_input: bool = False
    use_sonar: bool = True
    sonar_max_tilt_cos: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.7  # skip sonar if (R_NB)_zz below
    kernels: Literal["numba", "numpy"] = "numba"  # compiled kernels or the numpy reference

    def __post_init__(self) -> None:
        if self.accel_xy_input and self.kernels != "numpy":
            raise ValueError('filter.accel_xy_input needs filter.kernels = "numpy" (not yet in the numba kernels)')
        if self.global_covariance and not self.keyframe_clone:
            raise ValueError("filter.global_covariance needs filter.keyframe_clone = true")
        if self.estimate_time_offset and not self.keyframe_clone:
            raise ValueError("filter.estimate_time_offset needs filter.keyframe_clone = true")
        if self.vo_keyframe_error and self.vo_mode != "full":
            raise ValueError('filter.vo_keyframe_error needs filter.vo_mode = "full" (the split updates have no '
                             "keyframe-error model)")


class FrontendConfig(Section):
    """The front end's whole configuration (``relnav frontend --config FILE``; ``relnav run`` adds
    its own sections): ``[filter]``, ``[vo]`` and ``vo_delay_s``, the time after its image at which
    an inline VO result reaches the filter (offline runs, ``threaded=False``: as if the VO had taken
    that long; live, the VO thread's real latency applies)."""

    filter: FilterConfig = msgspec.field(default_factory=FilterConfig)
    vo: VoConfig = msgspec.field(default_factory=VoConfig)
    vo_delay_s: Annotated[float, msgspec.Meta(ge=0.0)] = 0.1

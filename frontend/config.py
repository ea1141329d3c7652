"""Front-end configuration: the relative MEKF's tuning (``FilterConfig``) and the synthetic VO.

Loaded from TOML with :func:`shared.config.load` (unknown keys are errors naming the key). Sensor
noise densities, rates, the drag coefficient and the camera extrinsics come from ``vehicle.toml``
(:class:`shared.config.VehicleConfig`); this file only holds what the filter's designer tunes.

Units: SI. Continuous-time process noise densities are variances per second
(``unit^2/s``), added to the error-state derivative (MODEL.md ``Q``).
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from shared.config import NonNeg, Pos, Prob  # noqa: F401  (re-exported constraint aliases)

__all__ = ["FilterConfig", "SyntheticVoConfig", "FrontendConfig"]

Vec6 = Annotated[list[float], msgspec.Meta(min_length=6, max_length=6)]


class _Section(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    pass


class FilterConfig(_Section):
    """Tuning of the relative MEKF (MODEL.md, paper eq. 24)."""

    gamma: Pos = 1.0  # tuning factor on the process noise, P' = A P + P A^T + gamma (B G B^T + Q)
    # Extra continuous process noise on the kinematic blocks (tuning; 0 = the IMU model only).
    q_pos: NonNeg = 0.0  # m^2/s on dp
    q_att: NonNeg = 0.0  # rad^2/s on dth
    q_vel: NonNeg = 1e-6  # (m/s)^2/s on dv (covers the unmodelled z-accelerometer bias)
    q_calib: NonNeg = 0.0  # on the camera extrinsic errors (rad^2/s, m^2/s)
    # Initial standard deviations of the error state.
    init_std_att: Pos = 0.02  # rad, roll/pitch/yaw error
    init_std_vel: Pos = 0.05  # m/s
    init_std_pos: Pos = 1e-6  # m (the node frame starts at the body: known by definition)
    init_std_gyro_bias: Pos = 0.005  # rad/s
    init_std_accel_bias: Pos = 0.05  # m/s^2
    init_std_calib_rot: Pos = 0.01  # rad
    init_std_calib_pos: Pos = 0.01  # m
    gate_prob: Prob = 0.999  # Mahalanobis gate: reject when r^T S^-1 r > chi2.ppf(gate_prob, dim r)
    history_s: Pos = 0.5  # s of history kept for delayed VO results
    max_step_s: Pos = 0.01  # s, longest single propagation step (longer intervals are subdivided)
    max_imu_gap_s: Pos = 0.05  # s, a longer gap between IMU samples is bridged with a counted warning
    use_extrinsics: bool = False
    # Carry the keyframe's roll/pitch error as 3 cloned error states (17/23 instead of 14/20):
    # MODEL.md treats R_NBr as exact, which makes VO updates overconfident in roll and pitch.
    keyframe_clone: bool = True
    # Carry, as 4 "consider" states that measurements never correct (Schmidt), the error of the
    # current node's global pose [x, y, z, yaw] and its correlation with the relative state, so the
    # chained global position gets an honest covariance (consecutive edges are correlated).
    # Reporting only: the estimate is identical with or without it (costs ~40% speed, so it is off
    # in flight; `relnav run` turns it on). Needs keyframe_clone.  # estimate q_BC, p_BC (20-element error state) or hold them fixed (14)
    global_covariance: bool = False
    vo_mode: Literal["full", "split"] = "full"  # one 6-DoF VO update, or the paper's position + attitude
    use_accel_drag: bool = True  # x/y accelerometer updates through the rotor-drag model
    use_sonar: bool = True
    sonar_max_tilt_cos: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.7  # skip sonar if (R_NB)_zz below
    kernels: Literal["numba", "numpy"] = "numba"  # compiled kernels or the numpy reference


    def __post_init__(self) -> None:
        if self.global_covariance and not self.keyframe_clone:
            raise ValueError("filter.global_covariance needs filter.keyframe_clone = true")


class SyntheticVoConfig(_Section):
    """VO results drawn from the truth (``--vo synthetic``): ``T_meas = T_true Exp(n)``, n ~ N(0, cov)."""

    std: Vec6 = msgspec.field(default_factory=lambda: [0.005, 0.005, 0.005, 0.01, 0.01, 0.01])  # [rad x3, m x3]
    delay_min_s: NonNeg = 0.05
    delay_max_s: NonNeg = 0.15
    keyframe_dist_m: Pos = 0.25
    keyframe_angle_rad: Pos = 0.15

    def __post_init__(self) -> None:
        if self.delay_max_s < self.delay_min_s:
            raise ValueError("synthetic_vo.delay_max_s must be >= delay_min_s")


class FrontendConfig(_Section):
    """The ``--config FILE`` of ``relnav run``: ``[filter]`` and ``[synthetic_vo]`` sections."""

    filter: FilterConfig = msgspec.field(default_factory=FilterConfig)
    synthetic_vo: SyntheticVoConfig = msgspec.field(default_factory=SyntheticVoConfig)

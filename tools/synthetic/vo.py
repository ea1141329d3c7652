"""Synthetic VO for validating the filter on its own (``relnav run --vo synthetic``).

From the true body poses at the image times, draws the VO results a keyframe VO would report:
``T_CrC,meas = T_CrC,true Exp(n)``, ``n ~ N(0, diag(std^2))`` in tangent order ``[omega, v]``, i.e.
drawn with exactly the covariance it reports. With ``keyframe_share`` = rho > 0 the error has a
part shared by every estimate against one keyframe (as the keyframe image's depth and feature
errors are for a real VO): ``n = b_K + e``, ``b_K ~ N(0, rho cov)`` drawn once per keyframe (at its
first estimate), ``e ~ N(0, (1 - rho) cov)`` per estimate; the reported covariance (the marginal
of one estimate) is still ``cov``. A new keyframe is declared when the true camera
motion since the keyframe exceeds ``keyframe_dist_m`` or ``keyframe_angle_rad`` (the image is
then measured against the old keyframe and becomes the new one). The first image is declared a
keyframe without a measurement. Results arrive ``U(delay_min, delay_max)`` after the image, in
image order (the VO processes frames one at a time).

Also: the true relative state (p_NB, R_NB) of the truth against the same keyframes, for evaluation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import msgspec
import numpy as np

from shared.config import NonNeg, Pos, Section
from shared.geometry import euler_zyx_from_rot, rot_z, se3, se3_exp, se3_inv, so3_log
from frontend.mekf.filter import VoMeasurement

Vec6 = Annotated[list[float], msgspec.Meta(min_length=6, max_length=6)]

__all__ = ["SyntheticVoConfig", "SyntheticVo", "draw_vo", "node_frames", "relative_truth", "read_calibration_truth"]


class SyntheticVoConfig(Section):
    """VO results drawn from the truth (``--vo synthetic``): ``T_meas = T_true Exp(n)``, n ~ N(0, cov)."""

    std: Vec6 = msgspec.field(default_factory=lambda: [0.005, 0.005, 0.005, 0.01, 0.01, 0.01])  # [rad x3, m x3]
    delay_min_s: NonNeg = 0.05
    delay_max_s: NonNeg = 0.15
    keyframe_dist_m: Pos = 0.25
    keyframe_angle_rad: Pos = 0.15
    # share of the covariance that every estimate against one keyframe has in common (0: independent)
    keyframe_share: Annotated[float, msgspec.Meta(ge=0.0, lt=1.0)] = 0.0

    def __post_init__(self) -> None:
        if self.delay_max_s < self.delay_min_s:
            raise ValueError("synthetic_vo.delay_max_s must be >= delay_min_s")


@dataclass
class SyntheticVo:
    arrivals: np.ndarray  # (M,) arrival times, non-decreasing
    results: list[VoMeasurement]  # (M,) in image order
    keyframe_t: np.ndarray  # image times of the keyframes (node 1, 2, ...)
    keyframe_T_WB: np.ndarray  # (K, 4, 4) true body poses at those images


def draw_vo(t_img: np.ndarray, T_WB: np.ndarray, T_BC: np.ndarray, cfg: SyntheticVoConfig,
            rng: np.random.Generator) -> SyntheticVo:
    """``t_img`` (M,), ``T_WB`` (M, 4, 4) true body poses (W NED) at the image times."""
    std = np.asarray(cfg.std, float)
    cov = np.diag(std ** 2)
    T_CB = se3_inv(T_BC)
    results, arrivals, kf_t, kf_T = [], [], [], []
    node = 0
    T_WCr = None
    rho = float(cfg.keyframe_share)
    b_K = None  # the current keyframe's shared error (drawn at its first estimate)
    last_arrival = -np.inf
    for t, T in zip(t_img, T_WB):
        T_WC = T @ T_BC
        delay = rng.uniform(cfg.delay_min_s, cfg.delay_max_s)
        arrival = max(t + delay, last_arrival)
        if T_WCr is None:
            res = VoMeasurement(t_img=float(t), node=node, T_CrC=None, cov=None, new_keyframe=True)
        else:
            T_true = se3_inv(T_WCr) @ T_WC
            moved = (np.linalg.norm(T_true[:3, 3]) > cfg.keyframe_dist_m
                     or np.linalg.norm(so3_log(T_true[:3, :3])) > cfg.keyframe_angle_rad)
            if rho > 0.0:  # (rho = 0: the draws of the independent model, unchanged)
                if b_K is None:
                    b_K = np.sqrt(rho) * std * rng.normal(size=6)
                n = b_K + np.sqrt(1.0 - rho) * std * rng.normal(size=6)
            else:
                n = rng.normal(size=6) * std
            T_meas = T_true @ se3_exp(n)
            res = VoMeasurement(t_img=float(t), node=node, T_CrC=T_meas, cov=cov, new_keyframe=bool(moved))
        if res.new_keyframe:
            T_WCr = T_WC
            b_K = None
            node += 1
            kf_t.append(float(t))
            kf_T.append(T)
        results.append(res)
        arrivals.append(arrival)
        last_arrival = arrival
    del T_CB
    return SyntheticVo(np.asarray(arrivals), results, np.asarray(kf_t), np.asarray(kf_T).reshape(-1, 4, 4))


def node_frames(T_WB0: np.ndarray, keyframe_T_WB: np.ndarray) -> np.ndarray:
    """True ``T_WN`` of every node: node 0 at the start pose, node j at keyframe j's body pose,
    each with roll and pitch removed (gravity-aligned, x along the body x projected)."""
    out = []
    for T in [T_WB0, *keyframe_T_WB]:
        yaw = euler_zyx_from_rot(T[:3, :3])[2]
        out.append(se3(rot_z(yaw), T[:3, 3]))
    return np.asarray(out)


def relative_truth(node: np.ndarray, T_WB: np.ndarray, T_WN: np.ndarray) -> np.ndarray:
    """True ``T_NB`` (T, 4, 4) of body poses ``T_WB`` (T, 4, 4) in the nodes ``node`` (T,) that the
    filter reported (a real-time output is still in the old node until the keyframe's VO result
    has arrived), with the true node frames ``T_WN`` from :func:`node_frames`."""
    return np.einsum("nij,njk->nik", np.linalg.inv(T_WN[np.asarray(node)]), T_WB)


def read_calibration_truth(folder) -> dict | None:
    """The true camera calibration of a simulated flight (``calibration_truth.toml`` beside the bag,
    written when the scenario's ``[realism]`` is on), or None: ``{"T_BC": 4x4 true mounting,
    "time_offset_s": camera stamp minus true exposure time (s), "t_d": the filter's time offset
    (IMU time of an image minus its stamp = -time_offset_s)}``."""
    from pathlib import Path

    from shared.geometry import pose_from_quat

    path = Path(folder) / "calibration_truth.toml"
    if not path.exists():
        return None
    d = msgspec.toml.decode(path.read_bytes())
    cam = d["camera"]
    off = float(cam["time_offset_s"])
    return {"T_BC": pose_from_quat(cam["p_BC"], cam["q_BC_xyzw"]), "time_offset_s": off, "t_d": -off}

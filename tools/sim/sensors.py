"""IMU, sonar and motion-capture models: measurements from the true trajectory.

Every sensor samples on an exact grid ``t_k = k / rate_hz`` (:func:`sample_times`) inside the
trajectory's span and reports two times: ``t`` (the instant measured, the message stamp) and
``t_arrival = t + latency_s`` (when it reaches the consumer). Noise is drawn from the
``numpy.random.Generator`` passed in, in a fixed order, so the same seed gives identical arrays.

Noise parameters (``shared.config``) are continuous-time densities. For a sensor sampled at rate
``r = 1 / dt``: white noise has discrete standard deviation ``density * sqrt(r)``; a bias random
walk grows by ``walk * sqrt(dt) * N(0, 1)`` per sample, so ``var(b(t) - b(0)) = walk^2 t``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from shared.config import ImuConfig, MocapConfig, SonarConfig
from tools.sim.vehicle import Trajectory, quat_to_rot_batch, time_grid

__all__ = [
    "sample_times", "ImuData", "SonarData", "MocapData", "simulate_imu", "simulate_sonar",
    "simulate_mocap", "flat_floor_range", "draw_sonar_errors", "sonar_ranges",
]


def sample_times(rate_hz: float, duration: float, t0: float = 0.0) -> np.ndarray:
    """Exact sensor grid ``t0 + k / rate_hz`` for ``k = 0 .. floor(duration * rate_hz)`` (s).
    Used for every sensor (IMU, sonar 40 Hz, mocap, camera 15 Hz)."""
    return t0 + time_grid(rate_hz, duration)


def _grid_for(traj: Trajectory, rate_hz: float) -> np.ndarray:
    t = sample_times(rate_hz, traj.t[-1] - traj.t[0], float(traj.t[0]))
    return t[t <= traj.t[-1] + 1e-9]


# --------------------------------------------------------------------------------------------
# IMU
# --------------------------------------------------------------------------------------------
@dataclass
class ImuData:
    """Strapdown IMU in B (FRD). ``gyro`` rad/s, ``accel`` m/s^2 (specific force; z ~ -g at hover);
    ``b_g``, ``b_a``: the true biases at each sample (the truth the filter should recover)."""

    t: np.ndarray  # (K,) s, measurement instants
    t_arrival: np.ndarray  # (K,) s, t + latency
    gyro: np.ndarray  # (K, 3)
    accel: np.ndarray  # (K, 3)
    b_g: np.ndarray  # (K, 3)
    b_a: np.ndarray  # (K, 3)


def _random_walk(b0, walk: float, dt: float, K: int, rng: np.random.Generator) -> np.ndarray:
    """(K, 3) bias starting at ``b0``: ``b_k = b_{k-1} + walk sqrt(dt) N(0, I)``."""
    steps = rng.standard_normal((K, 3)) * (walk * np.sqrt(dt))
    steps[0] = 0.0
    return np.asarray(b0, float)[None, :] + np.cumsum(steps, axis=0)


def simulate_imu(traj: Trajectory, cfg: ImuConfig, rng: np.random.Generator) -> ImuData:
    """Gyro = omega_B + b_g + n_g, accel = a_B + b_a + n_a at ``cfg.rate_hz`` (exact grid).
    White noise std = density * sqrt(rate); biases random-walk from ``cfg.*_bias_init``.
    Draw order: gyro noise, accel noise, gyro bias steps, accel bias steps."""
    t = _grid_for(traj, cfg.rate_hz)
    K = len(t)
    truth = traj.sample(t)
    dt = 1.0 / cfg.rate_hz
    s_g = cfg.gyro_noise_density * np.sqrt(cfg.rate_hz)
    s_a = cfg.accel_noise_density * np.sqrt(cfg.rate_hz)
    n_g = rng.standard_normal((K, 3)) * s_g
    n_a = rng.standard_normal((K, 3)) * s_a
    b_g = _random_walk(cfg.gyro_bias_init, cfg.gyro_bias_walk, dt, K, rng)
    b_a = _random_walk(cfg.accel_bias_init, cfg.accel_bias_walk, dt, K, rng)
    return ImuData(t=t, t_arrival=t + cfg.latency_s, gyro=truth.omega_B + b_g + n_g,
                   accel=truth.a_B + b_a + n_a, b_g=b_g, b_a=b_a)


# --------------------------------------------------------------------------------------------
# Sonar
# --------------------------------------------------------------------------------------------
@dataclass
class SonarData:
    """Range along body +z (m). ``range`` is +inf for no return (dropout, out of range; REP-117).
    ``true_range`` is the noise-free distance to the first surface hit (+inf if none);
    ``outlier`` / ``dropout`` flag the samples that were replaced."""

    t: np.ndarray  # (K,)
    t_arrival: np.ndarray  # (K,)
    range: np.ndarray  # (K,)
    true_range: np.ndarray  # (K,)
    outlier: np.ndarray  # (K,) bool
    dropout: np.ndarray  # (K,) bool
    min_range: float
    max_range: float


def flat_floor_range(p_W, R_WB) -> np.ndarray:
    """Distance (K,) along body +z from ``p_W`` (K,3) to the floor z = 0 (W NED):
    ``-p_z / (R_WB e_z)_z``; +inf when the axis does not point down or the origin is below the floor."""
    p_W = np.atleast_2d(p_W)
    dz = np.asarray(R_WB)[:, 2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(dz > 1e-9, -p_W[:, 2] / dz, np.inf)
    return np.where((r >= 0) & np.isfinite(r), r, np.inf)


RaycastFn = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


def draw_sonar_errors(K: int, cfg: SonarConfig, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The random draws of K sonar samples, in this order: Gaussian noise (m), outlier flags,
    outlier values (uniform in ``[min_range, max_range]``), dropout flags."""
    return {"noise": rng.standard_normal(K) * cfg.noise_std, "outlier": rng.random(K) < cfg.outlier_prob,
            "outlier_value": rng.uniform(cfg.min_range, cfg.max_range, K), "dropout": rng.random(K) < cfg.dropout_prob}


def sonar_ranges(true_range, draws: dict[str, np.ndarray], cfg: SonarConfig, index=slice(None)) -> np.ndarray:
    """Measured ranges (m, +inf for no return) from the true ranges and the samples' ``draws``
    (``index`` selects the samples): noise added, anything outside ``[min_range, max_range]`` ->
    +inf, then outliers replace the range and dropouts remove it."""
    true_range = np.asarray(true_range, float)
    true_range = np.where(np.isfinite(true_range) & (true_range >= 0), true_range, np.inf)
    with np.errstate(invalid="ignore"):
        r = true_range + draws["noise"][index]
    r = np.where((r >= cfg.min_range) & (r <= cfg.max_range), r, np.inf)
    r = np.where(draws["outlier"][index], draws["outlier_value"][index], r)
    return np.where(draws["dropout"][index], np.inf, r)


def simulate_sonar(traj: Trajectory, cfg: SonarConfig, rng: np.random.Generator,
                   raycast: RaycastFn | None = None) -> SonarData:
    """Range along body +z at ``cfg.rate_hz`` (exact grid), from the body origin.

    Without ``raycast`` the world is the flat floor z = 0; with ``raycast(origins (K,3), dirs (K,3))
    -> (t_hit (K,), normals, ids)`` (e.g. ``World.raycast``, +inf for a miss) the first surface hit.
    Then: Gaussian noise (``noise_std``); anything outside ``[min_range, max_range]`` -> +inf;
    with probability ``outlier_prob`` a uniform random range in ``[min_range, max_range]``; with
    probability ``dropout_prob`` no return (+inf). Draw order: noise, outlier flags, outlier values,
    dropout flags."""
    t = _grid_for(traj, cfg.rate_hz)
    K = len(t)
    truth = traj.sample(t)
    R = quat_to_rot_batch(truth.q_WB_xyzw)
    if raycast is None:
        true_range = flat_floor_range(truth.p_W, R)
    else:
        hit = raycast(truth.p_W.copy(), R[:, :, 2].copy())
        true_range = np.asarray(hit[0], float).reshape(K)
        true_range = np.where(np.isfinite(true_range) & (true_range >= 0), true_range, np.inf)
    draws = draw_sonar_errors(K, cfg, rng)
    r = sonar_ranges(true_range, draws, cfg)
    outlier, dropout = draws["outlier"], draws["dropout"]
    return SonarData(t=t, t_arrival=t + cfg.latency_s, range=r, true_range=true_range,
                     outlier=outlier & ~dropout, dropout=dropout, min_range=cfg.min_range,
                     max_range=cfg.max_range)


# --------------------------------------------------------------------------------------------
# Motion capture
# --------------------------------------------------------------------------------------------
@dataclass
class MocapData:
    """Motion-capture pose of B in W (NED): position (m) and attitude (xyzw), with small noise."""

    t: np.ndarray  # (K,)
    t_arrival: np.ndarray  # (K,)
    p_W: np.ndarray  # (K, 3)
    q_WB_xyzw: np.ndarray  # (K, 4)


def _quat_exp_batch(phi) -> np.ndarray:
    th = np.linalg.norm(phi, axis=1, keepdims=True)
    k = np.where(th < 1e-8, 0.5 - th * th / 48.0, np.sin(0.5 * th) / np.where(th < 1e-8, 1.0, th))
    return np.concatenate([k * phi, np.cos(0.5 * th)], axis=1)


def _quat_mul_batch(p, q) -> np.ndarray:
    px, py, pz, pw = p.T
    qx, qy, qz, qw = q.T
    return np.stack([pw * qx + px * qw + py * qz - pz * qy, pw * qy - px * qz + py * qw + pz * qx,
                     pw * qz + px * qy - py * qx + pz * qw, pw * qw - px * qx - py * qy - pz * qz], axis=1)


def simulate_mocap(traj: Trajectory, cfg: MocapConfig, rng: np.random.Generator) -> MocapData:
    """True pose at ``cfg.rate_hz`` with isotropic position noise and a right (body-side) attitude
    perturbation ``q = q_true (x) Exp(n)``, ``n ~ N(0, attitude_noise_std^2 I)``. Draw order:
    position noise, attitude noise."""
    t = _grid_for(traj, cfg.rate_hz)
    K = len(t)
    truth = traj.sample(t)
    p = truth.p_W + rng.standard_normal((K, 3)) * cfg.position_noise_std
    dq = _quat_exp_batch(rng.standard_normal((K, 3)) * cfg.attitude_noise_std)
    q = _quat_mul_batch(truth.q_WB_xyzw, dq)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return MocapData(t=t, t_arrival=t + cfg.latency_s, p_W=p, q_WB_xyzw=q)

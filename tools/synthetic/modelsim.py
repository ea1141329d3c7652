"""A self-contained simulation of the filter's own model, for tests and benchmarks (no rendering).

A multirotor obeying exactly the dynamics of shared/MODEL.md (body velocity with rotor drag, thrust along
body z) flies a smooth random velocity/yaw profile under a simple attitude controller; the sensors
are those the filter models: gyro with bias random walk, accelerometer (x/y rotor drag plus bias,
z specific force), sonar range along body z over a flat floor, and images at which
:mod:`tools.synthetic.vo` draws VO results. Truth is kept on a fine grid (``dt_sub``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.config import VehicleConfig
from shared.geometry import quat_from_rot, quat_mul, quat_to_rot, rot_z, so3_exp, so3_log
from shared.messages import ImuSample, SonarSample

__all__ = ["Flight", "simulate_flight", "merge_events"]


@dataclass
class Flight:
    t: np.ndarray  # (T,) fine truth grid, s
    p_W: np.ndarray  # (T, 3) NED, floor at down = 0
    R_WB: np.ndarray  # (T, 3, 3)
    v_B: np.ndarray  # (T, 3)
    b_g: np.ndarray  # (T, 3)
    b_a: np.ndarray  # (T, 3) x, y, z
    imu: list[ImuSample]
    sonar: list[SonarSample]
    imu_idx: np.ndarray  # indices into the truth grid of the IMU samples
    img_idx: np.ndarray  # indices of the image times

    def T_WB(self, idx) -> np.ndarray:
        idx = np.atleast_1d(idx)
        T = np.tile(np.eye(4), (idx.size, 1, 1))
        T[:, :3, :3] = self.R_WB[idx]
        T[:, :3, 3] = self.p_W[idx]
        return T


def _smooth(rng, t, amp, fmax, n=4):
    """Sum of ``n`` random sinusoids with frequencies below ``fmax`` (Hz), amplitude ``amp``."""
    f = rng.uniform(0.02, fmax, n)
    ph = rng.uniform(0, 2 * np.pi, n)
    a = rng.normal(size=n)
    a *= amp / np.sqrt(np.sum(a ** 2))
    return lambda s: float(np.sum(a * np.sin(2 * np.pi * f * s + ph)))


def simulate_flight(vehicle: VehicleConfig, duration: float, rng: np.random.Generator,
                    speed: float = 0.6, altitude: float = 1.2, yaw_amp: float = 0.8) -> Flight:
    """Fly ``duration`` s. Truth substeps of at most 5 ms; body rates and thrust follow the
    controller's commands through first-order actuators (20 1/s), so they are smooth."""
    imu_c, son_c, air = vehicle.imu, vehicle.sonar, vehicle.airframe
    g, mu = air.gravity, air.mu_over_m
    m = max(1, int(round(200.0 / imu_c.rate_hz)))  # truth substeps per IMU period
    dt = 1.0 / (imu_c.rate_hz * m)
    T = int(round(duration / dt)) + 1
    vx_d, vy_d = _smooth(rng, None, speed, 0.15), _smooth(rng, None, speed, 0.15)
    vz_d, yaw_d = _smooth(rng, None, 0.15, 0.2), _smooth(rng, None, yaw_amp, 0.1)
    gW = np.array([0.0, 0.0, g])
    k_act = 20.0
    R0 = rot_z(rng.uniform(-np.pi, np.pi))
    # y = [p (3), q (4), v (3), w (3), a_z (1)]
    y = np.concatenate([[0.0, 0.0, -altitude], quat_from_rot(R0), np.zeros(3), np.zeros(3), [-g]])
    bg = np.asarray(imu_c.gyro_bias_init, float) + rng.normal(size=3) * 0.002
    # the z accelerometer bias from an independent stream (rng jumped, not consumed), so that every
    # other draw, and the caller's draws after this flight, are those of the flights without it
    rng_z = np.random.Generator(rng.bit_generator.jumped())
    ba = np.asarray(imu_c.accel_bias_init, float) + np.r_[rng.normal(size=2), rng_z.normal()] * 0.02
    yaw0 = np.arctan2(R0[1, 0], R0[0, 0])
    out_p, out_R, out_v, out_bg, out_ba = (np.zeros((T, 3)), np.zeros((T, 3, 3)), np.zeros((T, 3)),
                                           np.zeros((T, 3)), np.zeros((T, 3)))
    w_hist, az_hist = np.zeros((T, 3)), np.zeros(T)

    def deriv(y, w_cmd, az_cmd):
        q = y[3:7] / np.linalg.norm(y[3:7])
        R = quat_to_rot(q)
        v, w, az = y[7:10], y[10:13], y[13]
        d = np.empty(14)
        d[0:3] = R @ v
        d[3:7] = 0.5 * quat_mul(q, np.array([w[0], w[1], w[2], 0.0]))
        d[7:10] = np.cross(v, w) + R.T @ gW - mu * np.array([v[0], v[1], 0.0]) + np.array([0, 0, az])
        d[10:13] = k_act * (w_cmd - w)
        d[13] = k_act * (az_cmd - az)
        return d

    for i in range(T):
        s = i * dt
        p, R, v = y[0:3], quat_to_rot(y[3:7]), y[7:10]
        out_p[i], out_R[i], out_v[i], out_bg[i], out_ba[i] = p, R, v, bg, ba
        w_hist[i], az_hist[i] = y[10:13], y[13]
        # controller: desired world velocity -> desired specific force -> desired attitude -> rates
        vW = R @ v
        v_des = np.array([vx_d(s), vy_d(s), vz_d(s) - 1.0 * (p[2] + altitude)])
        f = 1.5 * (v_des - vW) - gW  # desired specific force in W
        zb = -f / np.linalg.norm(f)
        yd = yaw0 + yaw_d(s)
        yb = np.cross(zb, np.array([np.cos(yd), np.sin(yd), 0.0]))
        yb /= np.linalg.norm(yb)
        R_d = np.column_stack([np.cross(yb, zb), yb, zb])
        w_cmd = 4.0 * so3_log(R.T @ R_d)
        az_cmd = float(f @ R[:, 2])
        k1 = deriv(y, w_cmd, az_cmd)
        k2 = deriv(y + 0.5 * dt * k1, w_cmd, az_cmd)
        k3 = deriv(y + 0.5 * dt * k2, w_cmd, az_cmd)
        k4 = deriv(y + dt * k3, w_cmd, az_cmd)
        y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        y[3:7] /= np.linalg.norm(y[3:7])
        bg = bg + rng.normal(size=3) * imu_c.gyro_bias_walk * np.sqrt(dt)
        ba = ba + np.r_[rng.normal(size=2), rng_z.normal()] * imu_c.accel_bias_walk * np.sqrt(dt)

    t = np.arange(T) * dt
    imu_idx = np.arange(0, T, m)
    sg = imu_c.gyro_noise_density * np.sqrt(imu_c.rate_hz)
    sa = imu_c.accel_noise_density * np.sqrt(imu_c.rate_hz)
    imu = []
    for i in imu_idx:
        gyro = w_hist[i] + out_bg[i] + rng.normal(size=3) * sg
        acc = np.array([-mu * out_v[i, 0] + out_ba[i, 0], -mu * out_v[i, 1] + out_ba[i, 1], az_hist[i] + out_ba[i, 2]])
        acc = acc + rng.normal(size=3) * sa
        imu.append(ImuSample(t=float(t[i]), gyro=gyro.tolist(), accel=acc.tolist()))
    son_step = max(1, int(round(1.0 / (son_c.rate_hz * dt))))
    sonar = []
    for i in range(3, T, son_step):
        rng_ = -out_p[i, 2] / out_R[i, 2, 2] + rng.normal() * son_c.noise_std
        sonar.append(SonarSample(t=float(t[i]), range=float(rng_)))
    img_step = max(1, int(round(1.0 / (vehicle.camera.rate_hz * dt))))
    img_idx = np.arange(7, T, img_step)
    return Flight(t, out_p, out_R, out_v, out_bg, out_ba, imu, sonar, imu_idx, img_idx)


def merge_events(flight: Flight, vo) -> list:
    """All inputs in arrival order: ``(arrival_time, rank, message)`` with IMU before sonar before
    VO at equal times (sensor samples arrive at their stamp, VO results at their arrival)."""
    ev = [(s.t, 0, s) for s in flight.imu] + [(s.t, 1, s) for s in flight.sonar]
    ev += [(float(a), 2, r) for a, r in zip(vo.arrivals, vo.results)]
    ev.sort(key=lambda e: (e[0], e[1]))
    return ev


def initial_state(flight: Flight, P0: np.ndarray, rng: np.random.Generator | None, camera=None, L=None,
                  t_d: float = 0.0):
    """Filter x0 = the truth at t=0 in node 0 (yaw 0), perturbed by a draw from P0 on attitude
    (roll/pitch), velocity and biases (``rng`` None: no perturbation); with ``camera`` (a
    CameraConfig) the extrinsics it holds are included. ``L`` (the filter's Layout): the full
    state, with the true z accelerometer bias and the time offset ``t_d`` (s) perturbed the same way
    (None: shared/MODEL.md's layout, the filter inserts its states)."""
    from frontend.mekf.state import EBA, EBG, ETH, EV, NE_BASE, make_state

    R_rel = rot_z(-np.arctan2(flight.R_WB[0, 1, 0], flight.R_WB[0, 0, 0])) @ flight.R_WB[0]
    idx = list(range(NE_BASE))
    if L is not None:
        idx += [i for i in (L.ebaz, L.etd) if i >= 0]
    P0 = P0[np.ix_(idx, idx)]
    e = np.zeros(len(idx)) if rng is None else np.linalg.cholesky(P0) @ rng.normal(size=len(idx))
    e[0:3] = 0.0
    R_hat = R_rel @ so3_exp(-e[ETH])
    x = make_state(q_NB_xyzw=quat_from_rot(R_hat), v_B=flight.v_B[0] - e[EV],
                   b_g=flight.b_g[0] - e[EBG], b_a=flight.b_a[0][:2] - e[EBA],
                   q_BC_xyzw=None if camera is None else camera.q_BC_xyzw,
                   p_BC=None if camera is None else camera.p_BC)
    if L is None:
        return x
    x = L.complete_x(x)
    j = NE_BASE
    if L.baz:
        x[L.xbaz] = flight.b_a[0][2] - e[j]
        j += 1
    if L.td:
        x[L.xtd] = t_d - e[j]
    return x


__all__ += ["initial_state"]


def run_filter(filt, events) -> list:
    """Feed merged events to a RelativeMekf; returns the edges (the real-time outputs go to the
    filter's recorder, if it has one)."""
    from shared.messages import ImuSample, SonarSample

    edges = []
    on_imu, on_sonar, on_vo = filt.on_imu, filt.on_sonar, filt.on_vo
    for _, _, msg in events:
        if isinstance(msg, ImuSample):
            on_imu(msg)
        elif isinstance(msg, SonarSample):
            on_sonar(msg)
        else:
            on_vo(msg)
            edges += filt.pop_edges()
    filt.flush()
    edges += filt.pop_edges()
    return edges


__all__ += ["run_filter"]

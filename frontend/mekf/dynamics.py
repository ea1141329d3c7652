"""Prediction: the nonlinear model (paper eqs 5-11 in shared/MODEL.md's convention), A, B, G, Q, and the
covariance integration (paper eq. 24). Numpy reference implementation; ``fast.py`` holds the numba
twin that the filter runs by default and that ``tests/test_mekf_filter.py`` checks against this.

Inputs ``u = [w_m (3, rad/s, B), a_z (1, m/s^2, B z specific force)]``. The true input is
``w = w_m - b_g - n_g``, ``a_z = a_z,m - b_az - n_a`` (``b_az`` the z accelerometer bias, a state
when the layout has it, shared/MODEL.md Part II; else 0); noise vector ``n = [n_g (3), n_a (1)]``
with continuous densities ``G = diag(s_g^2 I3, s_a^2)``.

With ``Params.accel_xy_input`` (``[filter] accel_xy_input``, shared/MODEL.md "Lateral
accelerometer as input") the x/y accelerometer is an input too: ``u = [w_m, a_z, a_x, a_y]`` (6),
``v_xy' = (v x w + R^T g_N)_xy + a_xy,m - b_a - n_axy`` in place of the drag term ``-(mu/m) v_xy``,
noise ``n = [n_g (3), n_a (1), n_ax, n_ay]`` with ``G = diag(s_g^2 I3, s_a^2, s_a^2, s_a^2)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.geometry import quat_mul, quat_to_rot, skew
from frontend.mekf.state import EBG, EP, ETH, EV, XBA, XBG, XP, XQ, XV, Layout

#: Most steps one propagation call takes (a longer span gets longer steps; the filter restarts the
#: propagation after gaps longer than its bridge, so this only bounds the time of a bad call).
MAX_STEPS = 10000

__all__ = ["Params", "state_derivative", "rk4_step", "jacobian_A", "jacobian_B", "process_noise",
           "transition", "covariance_step", "propagate_step", "propagate"]


@dataclass(frozen=True)
class Params:
    """Model constants: drag ``mu_over_m`` (1/s), gravity ``g`` (m/s^2), ``gamma``, input noise
    densities ``G_diag`` (4: gyro x3 (rad/s)^2/Hz, z accel (m/s^2)^2/Hz), tuned process noise
    ``Q_diag`` over the error state (n), and the longest propagation step ``dt_max`` (s)."""

    mu_over_m: float
    g: float
    gamma: float
    G_diag: np.ndarray
    Q_diag: np.ndarray
    dt_max: float = 0.01
    accel_xy_input: bool = False  # the x/y accelerometer drives v_xy (inputs u[4:6]) instead of -D v


def state_derivative(x: np.ndarray, u: np.ndarray, p: Params, L: Layout) -> np.ndarray:
    """``dx/dt`` of the true state (shared/MODEL.md "Inputs and dynamics"); quaternion rate as a 4-vector.

    p' = R v;  q' = 1/2 q (x) [w; 0];  v' = v x w + R^T g_N - D v + [0, 0, a_z,m - b_az].
    """
    R = quat_to_rot(x[XQ])
    v = x[XV]
    w = u[:3] - x[XBG]
    d = np.zeros_like(x)
    d[XP] = R @ v
    d[XQ] = 0.5 * quat_mul(x[XQ], np.array([w[0], w[1], w[2], 0.0]))
    gN = np.array([0.0, 0.0, p.g])
    b_az = x[L.xbaz] if L.baz else 0.0
    if p.accel_xy_input:  # strapdown on x/y: the measured specific force minus its bias
        f_xy = np.asarray(u[4:6], float) - x[XBA]
    else:
        f_xy = -p.mu_over_m * v[:2]
    d[XV] = np.cross(v, w) + R.T @ gN + np.array([f_xy[0], f_xy[1], u[3] - b_az])
    return d


def rk4_step(x: np.ndarray, u0: np.ndarray, um: np.ndarray, u1: np.ndarray, dt: float, p: Params,
             L: Layout) -> np.ndarray:
    """One classical RK4 step with inputs at the start, middle and end; quaternion renormalised."""
    k1 = state_derivative(x, u0, p, L)
    k2 = state_derivative(x + 0.5 * dt * k1, um, p, L)
    k3 = state_derivative(x + 0.5 * dt * k2, um, p, L)
    k4 = state_derivative(x + dt * k3, u1, p, L)
    xn = x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    q = xn[XQ] / np.linalg.norm(xn[XQ])
    xn[XQ] = -q if q[3] < 0 else q
    return xn


def jacobian_A(x: np.ndarray, u: np.ndarray, p: Params, L: Layout) -> np.ndarray:
    """Error-dynamics matrix A (n x n), shared/MODEL.md "Error dynamics" (+ Part II's b_az):

    dp'  = R dv - R [v]x dth;  dth' = -[w]x dth - db_g;
    dv'  = -[w]x dv - [v]x db_g + [R^T g_N]x dth - D dv - e_z db_az;
    with ``accel_xy_input``: no ``- D dv``, and ``dv_xy' = ... - db_a``.
    """
    n = L.n
    R = quat_to_rot(x[XQ])
    v = x[XV]
    w = u[:3] - x[XBG]
    gB = R.T @ np.array([0.0, 0.0, p.g])
    A = np.zeros((n, n))
    A[EP, ETH] = -R @ skew(v)
    A[EP, EV] = R
    A[ETH, ETH] = -skew(w)
    A[ETH, EBG] = -np.eye(3)
    A[EV, ETH] = skew(gB)
    if p.accel_xy_input:
        A[EV, EV] = -skew(w)
        A[6, 12] = A[7, 13] = -1.0  # dv_xy' = ... - db_a
    else:
        A[EV, EV] = -skew(w) - np.diag([p.mu_over_m, p.mu_over_m, 0.0])
    A[EV, EBG] = -skew(v)
    if L.baz:
        A[8, L.ebaz] = -1.0
    return A


def jacobian_B(x: np.ndarray, L: Layout, accel_xy_input: bool = False) -> np.ndarray:
    """Input-noise matrix B (n x 4) for ``n = [n_g, n_a]``: dth' = -n_g, dv' = -[v]x n_g - e_z n_a;
    with ``accel_xy_input`` n x 6 for ``n = [n_g, n_a, n_ax, n_ay]``: also dv_xy' = -n_axy."""
    v = x[XV]
    B = np.zeros((L.n, 6 if accel_xy_input else 4))
    B[ETH, 0:3] = -np.eye(3)
    B[EV, 0:3] = -skew(v)
    B[8, 3] = -1.0
    if accel_xy_input:
        B[6, 4] = B[7, 5] = -1.0
    return B


def process_noise(x: np.ndarray, p: Params, L: Layout) -> np.ndarray:
    """Continuous ``Qc = gamma (B G B^T + Q)`` (n x n), paper eq. 24."""
    B = jacobian_B(x, L, p.accel_xy_input)
    return p.gamma * (B @ np.diag(p.G_diag) @ B.T + np.diag(p.Q_diag))


def transition(A: np.ndarray, dt: float) -> np.ndarray:
    """``Phi = expm(A dt)`` to third order (``dt |A| << 1`` over one step)."""
    Ad = A * dt
    Ad2 = Ad @ Ad
    return np.eye(A.shape[0]) + Ad + 0.5 * Ad2 + Ad2 @ Ad / 6.0


def covariance_step(P, A, Qc, dt):
    """Discretised paper eq. 24 with A, Qc held over the step:
    ``P <- Phi P Phi^T + dt/2 (Phi Qc Phi^T + Qc)`` (trapezoid rule for the noise integral;
    both terms are congruences of PSD matrices, so P stays PSD)."""
    Phi = transition(A, dt)
    Pn = Phi @ P @ Phi.T + 0.5 * dt * (Phi @ Qc @ Phi.T + Qc)
    return 0.5 * (Pn + Pn.T)


def propagate_step(x, P, u0, um, u1, dt, p: Params, L: Layout):
    """One step: RK4 on the state, :func:`covariance_step` with A and Qc at the step's start
    state and mid-step input."""
    A = jacobian_A(x, um, p, L)
    Qc = process_noise(x, p, L)
    return rk4_step(x, u0, um, u1, dt, p, L), covariance_step(P, A, Qc, dt)


def _lerp(t, ta, ua, tb, ub):
    if tb <= ta:
        return ub
    s = (t - ta) / (tb - ta)
    return ua + s * (ub - ua)


def propagate(x, P, t0, t1, ta, ua, tb, ub, p: Params, L: Layout):
    """Propagate from ``t0`` to ``t1`` inside the IMU interval ``[ta, tb]`` whose end samples are
    ``ua``, ``ub`` (input linearly interpolated), in ``ceil((t1 - t0) / dt_max)`` equal steps."""
    span = t1 - t0
    if span <= 0.0:
        return x, P
    m = int(np.ceil(min(span / p.dt_max, MAX_STEPS) - 1e-9))  # bounded whatever the gap
    m = max(m, 1)
    h = span / m
    for i in range(m):
        s0 = t0 + i * h
        x, P = propagate_step(x, P, _lerp(s0, ta, ua, tb, ub), _lerp(s0 + 0.5 * h, ta, ua, tb, ub),
                              _lerp(s0 + h, ta, ua, tb, ub), h, p, L)
    return x, P

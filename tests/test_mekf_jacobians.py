"""Every analytic Jacobian of the relative MEKF against central finite differences of the TRUE
nonlinear functions, perturbed through the error-state definitions of shared/MODEL.md (additive blocks,
right perturbations R = R^ Exp(dth) for rotations). The nonlinear functions are written here from
shared.geometry only, independently of frontend.mekf."""

import numpy as np
import pytest

from shared.geometry import (euler_zyx_from_rot, quat_from_rot, quat_mul, quat_normalize,
                             quat_to_rot, rot_from_euler_zyx, se3, se3_inv, se3_log, so3_exp, so3_log,
                             so3_right_jacobian_inv)
from frontend.mekf import dynamics, measurements, reset
from frontend.mekf.dynamics import Params

N_STATES = 200
EPS = 1e-6
rng = np.random.default_rng(12345)


def random_state(rng, ext):
    q = quat_normalize(rng.normal(size=4))
    R = quat_to_rot(q)
    r, p, y = euler_zyx_from_rot(R)
    # keep pitch away from +-90 deg (Euler singular) and roll/pitch realistic-ish but large
    q = quat_from_rot(rot_from_euler_zyx(np.clip(r, -1.2, 1.2), np.clip(p, -1.0, 1.0), y))
    x = np.concatenate([rng.normal(size=3), q, rng.normal(size=3), 0.1 * rng.normal(size=3),
                        0.1 * rng.normal(size=2)])
    if ext:
        x = np.concatenate([x, quat_normalize(rng.normal(size=4)), 0.2 * rng.normal(size=3)])
    # q_NBr (keyframe roll and pitch) and d_node (node down) always end the state
    return np.concatenate([x, quat_from_rot(rot_from_euler_zyx(0.3 * rng.normal(), 0.3 * rng.normal(), 0.0)),
                           [rng.normal()]])


def dims(ext, clone):
    nm = 20 if ext else 14
    return nm, nm + (4 if clone else 0)


def boxplus(x, dx):
    """True state from nominal + error (independent of frontend.mekf.state.inject)."""
    y = np.array(x, float)
    y[0:3] += dx[0:3]
    y[3:7] = quat_from_rot(quat_to_rot(x[3:7]) @ so3_exp(dx[3:6]))
    y[7:10] += dx[6:9]
    y[10:13] += dx[9:12]
    y[13:15] += dx[12:14]
    nm = 20 if x.size == 27 else 14
    if nm == 20:
        y[15:19] = quat_from_rot(quat_to_rot(x[15:19]) @ so3_exp(dx[14:17]))
        y[19:22] += dx[17:20]
    if dx.size > nm:  # keyframe clones: R_NBr = R^_NBr Exp(dth_r), d_node = d^_node + dd
        y[-5:-1] = quat_from_rot(quat_to_rot(x[-5:-1]) @ so3_exp(dx[nm:nm + 3]))
        y[-1] += dx[nm + 3]
    return y


def num_jac(f, n, eps=EPS):
    cols = []
    for i in range(n):
        e = np.zeros(n)
        e[i] = eps
        cols.append((f(e) - f(-e)) / (2 * eps))
    return np.stack(cols, axis=1)


def rel_err(A, B):
    return np.linalg.norm(A - B) / max(np.linalg.norm(B), 1e-6)


# ---------------------------------------------------------------- true nonlinear functions
G = 9.80665
MU = 0.3


def true_rates(x, u, noise):
    """Time derivative of (p, R, v) with true input w = w_m - b_g - n_g, a_z = a_m - n_a."""
    R = quat_to_rot(x[3:7])
    v = x[7:10]
    w = u[:3] - x[10:13] - noise[:3]
    az = u[3] - noise[3]
    pdot = R @ v
    vdot = np.cross(v, w) + R.T @ np.array([0, 0, G]) - MU * np.array([v[0], v[1], 0]) + np.array([0, 0, az])
    return pdot, w, vdot


def error_rate(xh, u, dx, noise):
    """d/dt of the error state at true state xh (+) dx (nominal driven without noise)."""
    x = boxplus(xh, dx)
    p1, w1, v1 = true_rates(x, u, noise)
    p0, w0, v0 = true_rates(xh, u, np.zeros(4))
    dth = dx[3:6]
    # R^T R = Exp(dth):  dth' = Jr^-1(dth) (w - Exp(dth)^T w^)
    thdot = so3_right_jacobian_inv(dth) @ (w1 - so3_exp(dth).T @ w0)
    out = np.zeros(dx.size)
    out[0:3] = p1 - p0
    out[3:6] = thdot
    out[6:9] = v1 - v0
    return out  # biases and extrinsics have zero drift


def params(n):
    return Params(mu_over_m=MU, g=G, gamma=1.0, G_diag=np.ones(4), Q_diag=np.zeros(n))


@pytest.mark.parametrize("ext,clone", [(False, False), (True, True)])
def test_A_and_B_match_finite_differences(ext, clone):
    _, n = dims(ext, clone)
    worst_A = worst_B = 0.0
    for _ in range(N_STATES):
        x = random_state(rng, ext)
        u = np.concatenate([rng.normal(size=3), [-G + rng.normal()]])
        A = dynamics.jacobian_A(x, u, params(n), n)
        B = dynamics.jacobian_B(x, n)
        A_fd = num_jac(lambda e: error_rate(x, u, e, np.zeros(4)), n)
        B_fd = num_jac(lambda e: error_rate(x, u, np.zeros(n), e), 4)
        worst_A = max(worst_A, rel_err(A, A_fd))
        worst_B = max(worst_B, rel_err(B, B_fd))
    assert worst_A < 1e-5, worst_A
    assert worst_B < 1e-5, worst_B


def test_rk4_matches_tight_ode_solution():
    from scipy.integrate import solve_ivp

    x = random_state(rng, False)
    u0, u1 = np.array([0.3, -0.5, 0.8, -9.0]), np.array([0.5, -0.2, 0.6, -10.5])
    dt = 0.01

    def f(t, y):
        u = u0 + (u1 - u0) * t / dt
        w = u[:3] - y[10:13]
        dq = 0.5 * quat_mul(y[3:7], np.array([*w, 0.0]))
        pdot, _, vdot = true_rates(y, u, np.zeros(4))
        return np.concatenate([pdot, dq, vdot, np.zeros(y.size - 10)])

    sol = solve_ivp(f, (0, dt), x, rtol=1e-13, atol=1e-14).y[:, -1]

    def rk4(m):
        y, h = x.copy(), dt / m
        for i in range(m):
            a, b = u0 + (u1 - u0) * i / m, u0 + (u1 - u0) * (i + 1) / m
            y = dynamics.rk4_step(y, a, 0.5 * (a + b), b, h, params(14))
        return y

    def err(y):
        dR = quat_to_rot(y[3:7]).T @ quat_to_rot(sol[3:7] / np.linalg.norm(sol[3:7]))
        return max(np.max(np.abs(y[[0, 1, 2, 7, 8, 9]] - sol[[0, 1, 2, 7, 8, 9]])), np.linalg.norm(so3_log(dR)))

    e1, e2 = err(rk4(1)), err(rk4(2))
    assert e1 < 1e-7, e1  # one 10 ms step at rates of ~1 rad/s
    assert 12 < e1 / e2 < 20, e1 / e2  # fourth order: halving the step divides the error by 16


# ---------------------------------------------------------------- measurements
def h_sonar(x):
    R = quat_to_rot(x[3:7])
    return np.array([-(x[2] + x[-1]) / R[2, 2]])


@pytest.mark.parametrize("clone", [False, True])
def test_sonar_H(clone):
    _, n = dims(False, clone)
    worst = 0.0
    for _ in range(N_STATES):
        x = random_state(rng, False)
        x[2] = -abs(x[2]) - 0.3
        _, H, _ = measurements.sonar(x, 1.0, 1e-4, n)
        H_fd = num_jac(lambda e: h_sonar(boxplus(x, e)), n)
        worst = max(worst, rel_err(H, H_fd))
    assert worst < 1e-5, worst


def test_accel_H():
    worst = 0.0
    for _ in range(N_STATES):
        x = random_state(rng, True)
        _, H, _ = measurements.accel_xy(x, [0, 0], MU, 1e-3, 20)
        H_fd = num_jac(lambda e: -MU * boxplus(x, e)[7:9] + boxplus(x, e)[13:15], 20)
        worst = max(worst, rel_err(H, H_fd))
    assert worst < 1e-5, worst


def T_CrC_true(x, T_BC):
    if x.size == 27:
        T_BC = se3(quat_to_rot(x[15:19]), x[19:22])
    R_NBr = quat_to_rot(x[-5:-1])
    T_NB = se3(quat_to_rot(x[3:7]), x[0:3])
    return se3_inv(se3(R_NBr, np.zeros(3)) @ T_BC) @ T_NB @ T_BC


@pytest.mark.parametrize("ext,clone", [(False, False), (True, False), (False, True), (True, True)])
def test_vo_full_and_split_H(ext, clone):
    _, n = dims(ext, clone)
    worst_full = worst_p = worst_q = 0.0
    for _ in range(N_STATES // 2):
        x = random_state(rng, ext)
        T_BC = se3(so3_exp(rng.normal(size=3)), 0.2 * rng.normal(size=3))
        T0 = T_CrC_true(x, T_BC)
        _, H, _ = measurements.vo_full(x, T0, np.eye(6), T_BC, n)
        H_fd = num_jac(lambda e: se3_log(se3_inv(T0) @ T_CrC_true(boxplus(x, e), T_BC)), n)
        worst_full = max(worst_full, rel_err(H, H_fd))
        (_, Hp, _), (_, Hq, _) = measurements.vo_split(x, T0, np.eye(6), T_BC, n)
        Hp_fd = num_jac(lambda e: T_CrC_true(boxplus(x, e), T_BC)[:3, 3], n)
        Hq_fd = num_jac(lambda e: so3_log(T0[:3, :3].T @ T_CrC_true(boxplus(x, e), T_BC)[:3, :3]), n)
        worst_p = max(worst_p, rel_err(Hp, Hp_fd))
        worst_q = max(worst_q, rel_err(Hq, Hq_fd))
    assert max(worst_full, worst_p, worst_q) < 1e-5, (worst_full, worst_p, worst_q)


def test_vo_residual_is_log_of_error():
    x = random_state(rng, False)
    T_BC = se3(so3_exp([0.1, 0.2, 0.3]), [0.1, 0, 0.05])
    xi = np.array([0.01, -0.02, 0.03, 0.04, -0.05, 0.06])
    from shared.geometry import se3_exp
    Tm = T_CrC_true(x, T_BC) @ se3_exp(xi)
    r, _, _ = measurements.vo_full(x, Tm, np.eye(6), T_BC, 14)
    assert np.allclose(r, xi, atol=1e-12)


# ---------------------------------------------------------------- reset and edge
def reset_true(x):
    r, p, _ = euler_zyx_from_rot(quat_to_rot(x[3:7]))
    y = np.array(x, float)
    y[-1] = x[-1] + x[2]  # the new node's global down
    y[0:3] = 0
    y[3:7] = quat_from_rot(rot_from_euler_zyx(r, p, 0.0))
    y[-5:-1] = y[3:7]  # the new keyframe's R_NBr
    return y


def boxminus(y, x, n):
    nm = 20 if x.size == 27 else 14
    d = np.zeros(n)
    d[0:3] = y[0:3] - x[0:3]
    d[3:6] = so3_log(quat_to_rot(x[3:7]).T @ quat_to_rot(y[3:7]))
    d[6:9] = y[7:10] - x[7:10]
    d[9:12] = y[10:13] - x[10:13]
    d[12:14] = y[13:15] - x[13:15]
    if nm == 20:
        d[14:17] = so3_log(quat_to_rot(x[15:19]).T @ quat_to_rot(y[15:19]))
        d[17:20] = y[19:22] - x[19:22]
    if n > nm:
        d[nm:nm + 3] = so3_log(quat_to_rot(x[-5:-1]).T @ quat_to_rot(y[-5:-1]))
        d[nm + 3] = y[-1] - x[-1]
    return d


@pytest.mark.parametrize("ext,clone", [(False, False), (True, False), (False, True), (True, True)])
def test_reset_jacobian_N(ext, clone):
    _, n = dims(ext, clone)
    worst = 0.0
    for _ in range(N_STATES // 2):
        x = random_state(rng, ext)
        x0 = reset_true(x)
        N = reset.reset_jacobian(x, n)
        N_fd = num_jac(lambda e: boxminus(reset_true(boxplus(x, e)), x0, n), n)
        worst = max(worst, rel_err(N, N_fd))
    assert worst < 1e-5, worst


def test_reset_jacobian_equals_euler_form_and_not_the_half_bug():
    x = random_state(rng, False)
    r, p, _ = euler_zyx_from_rot(quat_to_rot(x[3:7]))
    # E: body attitude error -> ZYX Euler error
    E = np.array([[1, np.sin(r) * np.tan(p), np.cos(r) * np.tan(p)],
                  [0, np.cos(r), -np.sin(r)],
                  [0, np.sin(r) / np.cos(p), np.cos(r) / np.cos(p)]])
    N = reset.reset_jacobian(x, 14)[3:6, 3:6]
    assert np.allclose(N, np.linalg.inv(E) @ np.diag([1, 1, 0]) @ E, atol=1e-12)
    x[3:7] = [0, 0, np.sin(0.2), np.cos(0.2)]  # level, yawed: roll/pitch errors must pass unscaled
    N = reset.reset_jacobian(x, 14)[3:6, 3:6]
    assert np.allclose(N, np.diag([1, 1, 0]), atol=1e-12)


def test_edge_jacobian_J():
    worst = 0.0
    for _ in range(N_STATES):
        x = random_state(rng, False)
        y0 = euler_zyx_from_rot(quat_to_rot(x[3:7]))[2]

        def edge(e):
            y = boxplus(x, e)
            dyaw = euler_zyx_from_rot(quat_to_rot(y[3:7]))[2] - y0
            return np.concatenate([y[0:3], [np.arctan2(np.sin(dyaw), np.cos(dyaw))]])

        J = reset.edge_jacobian(x, 14)
        worst = max(worst, rel_err(J, num_jac(edge, 14)))
    assert worst < 1e-5, worst

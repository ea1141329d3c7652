"""Every analytic Jacobian of the relative MEKF against central finite differences of the TRUE
nonlinear functions, perturbed through the error-state definitions of shared/MODEL.md (additive blocks,
right perturbations R = R^ Exp(dth) for rotations). The nonlinear functions are written here from
shared.geometry only, independently of frontend.mekf."""

import numpy as np
import pytest

from shared.geometry import (euler_zyx_from_rot, quat_from_rot, quat_mul, quat_to_rot, rot_from_euler_zyx, se3, se3_inv, se3_log, so3_exp, so3_log,
                             so3_right_jacobian_inv, se3_exp)
from frontend.mekf import dynamics, measurements, reset
from frontend.mekf.dynamics import Params
from frontend.mekf.state import Layout
from conftest import num_jac, random_true_state, rel_err

N_STATES = 200
rng = np.random.default_rng(12345)

#: layouts under test: shared/MODEL.md's (no relnav states), and every relnav state on
LAYOUTS = {
    "model": Layout(ext=False, baz=False, td=False, clone=False),
    "model+ext": Layout(ext=True, baz=False, td=False, clone=False),
    "clone": Layout(ext=False, baz=True, td=False, clone=True),
    "all": Layout(ext=True, baz=True, td=True, clone=True, edge_clone=True, glob=True),
    "td": Layout(ext=False, baz=True, td=True, clone=True, edge_clone=True),
}


def boxplus(x, dx, L):
    """True state from nominal + error (independent of frontend.mekf.state.inject)."""
    y = np.array(x, float)
    y[0:3] += dx[0:3]
    y[3:7] = quat_from_rot(quat_to_rot(x[3:7]) @ so3_exp(dx[3:6]))
    y[7:10] += dx[6:9]
    y[10:13] += dx[9:12]
    y[13:15] += dx[12:14]
    if L.ext:
        y[15:19] = quat_from_rot(quat_to_rot(x[15:19]) @ so3_exp(dx[14:17]))
        y[19:22] += dx[17:20]
    if L.baz:
        y[L.xbaz] += dx[L.ebaz]
    if L.td:
        y[L.xtd] += dx[L.etd]
    if L.clone:  # keyframe clones: R_NBr = R^_NBr Exp(dth_r), d_node = d^_node + dd
        c = L.eclone
        y[-5:-1] = quat_from_rot(quat_to_rot(x[-5:-1]) @ so3_exp(dx[c:c + 3]))
        y[-1] += dx[c + 3]
    return y


# ---------------------------------------------------------------- true nonlinear functions
G = 9.80665
MU = 0.3


def true_rates(x, u, noise, L):
    """Time derivative of (p, R, v) with true input w = w_m - b_g - n_g, a_z = a_m - b_az - n_a."""
    R = quat_to_rot(x[3:7])
    v = x[7:10]
    w = u[:3] - x[10:13] - noise[:3]
    az = u[3] - (x[L.xbaz] if L.baz else 0.0) - noise[3]
    pdot = R @ v
    vdot = np.cross(v, w) + R.T @ np.array([0, 0, G]) - MU * np.array([v[0], v[1], 0]) + np.array([0, 0, az])
    return pdot, w, vdot


def error_rate(xh, u, dx, noise, L):
    """d/dt of the error state at true state xh (+) dx (nominal driven without noise)."""
    x = boxplus(xh, dx, L)
    p1, w1, v1 = true_rates(x, u, noise, L)
    p0, w0, v0 = true_rates(xh, u, np.zeros(4), L)
    dth = dx[3:6]
    # R^T R = Exp(dth):  dth' = Jr^-1(dth) (w - Exp(dth)^T w^)
    thdot = so3_right_jacobian_inv(dth) @ (w1 - so3_exp(dth).T @ w0)
    out = np.zeros(dx.size)
    out[0:3] = p1 - p0
    out[3:6] = thdot
    out[6:9] = v1 - v0
    return out  # biases, time offset, clones and extrinsics have zero drift


def params(n):
    return Params(mu_over_m=MU, g=G, gamma=1.0, G_diag=np.ones(4), Q_diag=np.zeros(n))


@pytest.mark.parametrize("name", ["model", "all"])
def test_A_and_B_match_finite_differences(name):
    L = LAYOUTS[name]
    n = L.n
    worst_A = worst_B = 0.0
    for _ in range(N_STATES):
        x = random_true_state(rng, L)
        u = np.concatenate([rng.normal(size=3), [-G + rng.normal()]])
        A = dynamics.jacobian_A(x, u, params(n), L)
        B = dynamics.jacobian_B(x, L)
        A_fd = num_jac(lambda e: error_rate(x, u, e, np.zeros(4), L), n)
        B_fd = num_jac(lambda e: error_rate(x, u, np.zeros(n), e, L), 4)
        worst_A = max(worst_A, rel_err(A, A_fd))
        worst_B = max(worst_B, rel_err(B, B_fd))
    assert worst_A < 1e-5, worst_A
    assert worst_B < 1e-5, worst_B
    if L.baz:  # the z accelerometer bias drives the vertical body velocity
        assert A[8, L.ebaz] == -1.0


def test_rk4_matches_tight_ode_solution():
    from scipy.integrate import solve_ivp

    L = LAYOUTS["clone"]
    x = random_true_state(rng, L)
    u0, u1 = np.array([0.3, -0.5, 0.8, -9.0]), np.array([0.5, -0.2, 0.6, -10.5])
    dt = 0.01

    def f(t, y):
        u = u0 + (u1 - u0) * t / dt
        w = u[:3] - y[10:13]
        dq = 0.5 * quat_mul(y[3:7], np.array([*w, 0.0]))
        pdot, _, vdot = true_rates(y, u, np.zeros(4), L)
        return np.concatenate([pdot, dq, vdot, np.zeros(y.size - 10)])

    sol = solve_ivp(f, (0, dt), x, rtol=1e-13, atol=1e-14).y[:, -1]

    def rk4(m):
        y, h = x.copy(), dt / m
        for i in range(m):
            a, b = u0 + (u1 - u0) * i / m, u0 + (u1 - u0) * (i + 1) / m
            y = dynamics.rk4_step(y, a, 0.5 * (a + b), b, h, params(L.n), L)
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


@pytest.mark.parametrize("name", ["model", "clone", "all"])
def test_sonar_H(name):
    L = LAYOUTS[name]
    worst = 0.0
    for _ in range(N_STATES):
        x = random_true_state(rng, L)
        x[2] = -abs(x[2]) - 0.3
        _, H, _ = measurements.sonar(x, 1.0, 1e-4, L)
        H_fd = num_jac(lambda e: h_sonar(boxplus(x, e, L)), L.n)
        worst = max(worst, rel_err(H, H_fd))
    assert worst < 1e-5, worst


def test_accel_H():
    L = LAYOUTS["all"]
    worst = 0.0
    for _ in range(N_STATES):
        x = random_true_state(rng, L)
        _, H, _ = measurements.accel_xy(x, [0, 0], MU, 1e-3, L)
        H_fd = num_jac(lambda e: -MU * boxplus(x, e, L)[7:9] + boxplus(x, e, L)[13:15], L.n)
        worst = max(worst, rel_err(H, H_fd))
    assert worst < 1e-5, worst


def T_CrC_true(x, T_BC, L, w_m=None, tau=0.0):
    """The camera at the image's true IMU time in the keyframe camera: the state is at the IMU time
    ``t_img + tau``, the image was taken at ``t_img + t_d`` (t_d the state's, when it has one), the
    body moving with its constant twist ``[w_m - b_g, v_B]`` in between."""
    if L.ext:
        T_BC = se3(quat_to_rot(x[15:19]), x[19:22])
    R_NBr = quat_to_rot(x[-5:-1])
    T_NB = se3(quat_to_rot(x[3:7]), x[0:3])
    if L.td:
        xi = np.concatenate([w_m - x[10:13], x[7:10]])
        T_NB = T_NB @ se3_exp((x[L.xtd] - tau) * xi)
    return se3_inv(se3(R_NBr, np.zeros(3)) @ T_BC) @ T_NB @ T_BC


@pytest.mark.parametrize("name", ["model", "model+ext", "clone", "all", "td"])
def test_vo_full_and_split_H(name):
    L = LAYOUTS[name]
    n = L.n
    worst_full = worst_p = worst_q = 0.0
    for _ in range(N_STATES // 2):
        x = random_true_state(rng, L)
        T_BC = se3(so3_exp(rng.normal(size=3)), 0.2 * rng.normal(size=3))
        w_m = rng.normal(size=3)
        w_B = w_m - x[10:13]
        tau = x[L.xtd] if L.td else 0.0  # applied at the estimated image time: no shift
        T0 = T_CrC_true(x, T_BC, L, w_m, tau)
        _, H, _ = measurements.vo_full(x, T0, np.eye(6), T_BC, L, w_B)
        H_fd = num_jac(lambda e: se3_log(se3_inv(T0) @ T_CrC_true(boxplus(x, e, L), T_BC, L, w_m, tau)), n)
        worst_full = max(worst_full, rel_err(H, H_fd))
        (_, Hp, _), (_, Hq, _) = measurements.vo_split(x, T0, np.eye(6), T_BC, L, w_B)
        Hp_fd = num_jac(lambda e: T_CrC_true(boxplus(x, e, L), T_BC, L, w_m, tau)[:3, 3], n)
        Hq_fd = num_jac(lambda e: so3_log(T0[:3, :3].T @ T_CrC_true(boxplus(x, e, L), T_BC, L, w_m, tau)[:3, :3]), n)
        worst_p = max(worst_p, rel_err(Hp, Hp_fd))
        worst_q = max(worst_q, rel_err(Hq, Hq_fd))
    assert max(worst_full, worst_p, worst_q) < 1e-5, (worst_full, worst_p, worst_q)


def test_vo_time_offset_with_a_shift():
    """t_d^ moved by s since the result was placed (a replay after later updates): the prediction
    follows the body over s, and H stays right to first order in s (here |s| = 3 ms)."""
    L = LAYOUTS["td"]
    worst = 0.0
    for _ in range(N_STATES // 4):
        x = random_true_state(rng, L)
        T_BC = se3(so3_exp(rng.normal(size=3)), 0.2 * rng.normal(size=3))
        w_m = rng.normal(size=3)
        tau = x[L.xtd] - 0.003
        T0 = T_CrC_true(x, T_BC, L, w_m, tau)
        r, H, _ = measurements.vo_full(x, T0, np.eye(6), T_BC, L, w_m - x[10:13], shift_s=0.003)
        assert np.max(np.abs(r)) < 1e-12  # the prediction is the true function at the nominal state
        H_fd = num_jac(lambda e: se3_log(se3_inv(T0) @ T_CrC_true(boxplus(x, e, L), T_BC, L, w_m, tau)), L.n)
        worst = max(worst, rel_err(H, H_fd))
    assert worst < 0.01, worst


def test_vo_residual_is_log_of_error():
    L = LAYOUTS["model"]
    x = random_true_state(rng, L)
    T_BC = se3(so3_exp([0.1, 0.2, 0.3]), [0.1, 0, 0.05])
    xi = np.array([0.01, -0.02, 0.03, 0.04, -0.05, 0.06])
    Tm = T_CrC_true(x, T_BC, L) @ se3_exp(xi)
    r, _, _ = measurements.vo_full(x, Tm, np.eye(6), T_BC, L)
    assert np.allclose(r, xi, atol=1e-12)


# ---------------------------------------------------------------- reset and edge
def keyframe_true(x, L, w_m, tau):
    """The keyframe body pose in N: the state is at IMU time ``t_img + tau``, the image (the new
    node) at ``t_img + t_d``, the body moving with its twist in between."""
    T = se3(quat_to_rot(x[3:7]), x[0:3])
    if L.td:
        T = T @ se3_exp((x[L.xtd] - tau) * np.concatenate([w_m - x[10:13], x[7:10]]))
    return T


def reset_true(x, L, w_m=None, tau=0.0):
    """The state at the reset instant relative to the new node (the gravity-aligned keyframe body
    frame K), K's roll/pitch as the new R_NBr and the new node's down."""
    T_K = keyframe_true(x, L, w_m, tau)
    r, p, yK = euler_zyx_from_rot(T_K[:3, :3])
    Rz = rot_from_euler_zyx(0.0, 0.0, yK)
    y = np.array(x, float)
    y[-1] = x[-1] + T_K[2, 3]  # the new node's global down
    y[0:3] = Rz.T @ (x[0:3] - T_K[:3, 3])
    y[3:7] = quat_from_rot(Rz.T @ quat_to_rot(x[3:7]))
    y[-5:-1] = quat_from_rot(rot_from_euler_zyx(r, p, 0.0))  # the new keyframe's R_NBr
    return y


def edge_true(x, L, w_m=None, tau=0.0):
    T_K = keyframe_true(x, L, w_m, tau)
    return np.concatenate([T_K[:3, 3], [euler_zyx_from_rot(T_K[:3, :3])[2]]])


def boxminus(y, x, L):
    d = np.zeros(L.n)
    d[0:3] = y[0:3] - x[0:3]
    d[3:6] = so3_log(quat_to_rot(x[3:7]).T @ quat_to_rot(y[3:7]))
    d[6:9] = y[7:10] - x[7:10]
    d[9:12] = y[10:13] - x[10:13]
    d[12:14] = y[13:15] - x[13:15]
    if L.ext:
        d[14:17] = so3_log(quat_to_rot(x[15:19]).T @ quat_to_rot(y[15:19]))
        d[17:20] = y[19:22] - x[19:22]
    if L.baz:
        d[L.ebaz] = y[L.xbaz] - x[L.xbaz]
    if L.td:
        d[L.etd] = y[L.xtd] - x[L.xtd]
    if L.clone:
        c = L.eclone
        d[c:c + 3] = so3_log(quat_to_rot(x[-5:-1]).T @ quat_to_rot(y[-5:-1]))
        d[c + 3] = y[-1] - x[-1]
    return d


@pytest.mark.parametrize("name", ["model", "model+ext", "clone", "all", "td"])
def test_reset_jacobian_N(name):
    L = LAYOUTS[name]
    worst = 0.0
    core = slice(0, L.n_core)
    for _ in range(N_STATES // 2):
        x = random_true_state(rng, L)
        w_m = rng.normal(size=3)
        tau = x[L.xtd] if L.td else 0.0
        x0 = reset_true(x, L, w_m, tau)
        assert np.allclose(x0, reset.reset_state(x), atol=1e-12)
        N = reset.reset_jacobian(x, L, w_m - x[10:13])
        N_fd = num_jac(lambda e: boxminus(reset_true(boxplus(x, e, L), L, w_m, tau), x0, L), L.n)
        worst = max(worst, rel_err(N[core, core], N_fd[core, core]))
    assert worst < 1e-5, worst


def test_reset_jacobian_equals_euler_form_and_not_the_half_bug():
    L = LAYOUTS["model"]
    x = random_true_state(rng, L)
    r, p, _ = euler_zyx_from_rot(quat_to_rot(x[3:7]))
    # E: body attitude error -> ZYX Euler error
    E = np.array([[1, np.sin(r) * np.tan(p), np.cos(r) * np.tan(p)],
                  [0, np.cos(r), -np.sin(r)],
                  [0, np.sin(r) / np.cos(p), np.cos(r) / np.cos(p)]])
    N = reset.reset_jacobian(x, L)[3:6, 3:6]
    assert np.allclose(N, np.linalg.inv(E) @ np.diag([1, 1, 0]) @ E, atol=1e-12)
    x[3:7] = [0, 0, np.sin(0.2), np.cos(0.2)]  # level, yawed: roll/pitch errors must pass unscaled
    N = reset.reset_jacobian(x, L)[3:6, 3:6]
    assert np.allclose(N, np.diag([1, 1, 0]), atol=1e-12)


@pytest.mark.parametrize("name", ["model", "td"])
def test_edge_jacobian_J(name):
    L = LAYOUTS[name]
    worst = 0.0
    for _ in range(N_STATES):
        x = random_true_state(rng, L)
        w_m = rng.normal(size=3)
        tau = x[L.xtd] if L.td else 0.0
        y0 = edge_true(x, L, w_m, tau)

        def edge(e):
            d = edge_true(boxplus(x, e, L), L, w_m, tau) - y0
            d[3] = np.arctan2(np.sin(d[3]), np.cos(d[3]))
            return d

        J = reset.edge_jacobian(x, L, w_m - x[10:13])
        worst = max(worst, rel_err(J, num_jac(edge, L.n)))
    assert worst < 1e-5, worst


def test_reset_maps_the_edge_clone_and_global_states():
    """The consider rows of the reset: the edge clone becomes J dx (the new edge's error, by the
    finite-difference J above), the global pose error g+ = F g + G J dx by finite differences of
    the 4-DoF composition."""
    from shared import pose4

    L = LAYOUTS["all"]
    x = random_true_state(rng, L)
    w_B = rng.normal(size=3)
    P = np.eye(L.n)
    psi = 0.7
    J = reset.edge_jacobian(x, L, w_B)
    _, Pn = reset.reset(x, P, L, psi, w_B)
    N = reset.reset_jacobian(x, L, w_B)
    N[L.eedge:L.eedge + 4] = J
    a, b = np.array([0.0, 0.0, 0.0, psi]), np.array([*x[0:3], 0.0])
    Fa = num_jac(lambda e: pose4.compose(a + e, b), 4)
    Fb = num_jac(lambda e: pose4.compose(a, b + e), 4)
    rows = Fb @ J
    rows[:, L.eglob:L.eglob + 4] = Fa
    N[L.eglob:L.eglob + 4] = rows
    assert np.allclose(Pn, N @ N.T, atol=1e-8)

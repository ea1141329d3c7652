"""Rigid-body multirotor dynamics for the simulator, and the flown trajectory (truth).

Frames and conventions (``shared/MODEL.md``): world ``W`` NED (floor ``z = 0``, heights are
negative z), body ``B`` FRD, Hamilton quaternions stored ``[x, y, z, w]``, ``R_WB`` maps body to world.

State ``x`` (14 numbers): ``p_W`` (3, m), ``q_WB`` (4, xyzw), ``v_B`` (3, m/s, body-frame velocity),
``omega_B`` (3, rad/s), ``f`` (1, m/s^2, collective specific thrust along body ``-z``).
Input ``u`` (4 numbers): body-rate command ``omega_cmd_B`` (rad/s) and specific thrust command
``f_cmd`` (m/s^2), held constant over a control period (zero-order hold).

Continuous dynamics::

    p_W'     = R_WB v_B
    q_WB'    = 1/2 q_WB (x) [omega_B; 0]
    v_B'     = v_B x omega_B + R_WB^T g_W + a_B          (shared/MODEL.md, with a_B the specific force)
    a_B      = [-(mu/m) v_x, -(mu/m) v_y, -f]            (rotor drag on body x, y; thrust along -z)
    omega_B' = clip((omega_cmd_B - omega_B) / tau_rate, +-alpha_max)   (first-order rate loop)
    f'       = (f_cmd - f) / tau_thrust                    (motor lag)

``a_B`` is exactly what a perfect accelerometer reads (specific force): ``[0, 0, -g]`` at hover,
and ``v_B'`` above is shared/MODEL.md's ``v_B x w + R^T g - D v_B + [0, 0, a_z]`` with ``a_z = -f``.
Integration is classic RK4 at a fixed internal rate (1 kHz default) in a numba kernel, the
quaternion renormalised after every step. There is no ground contact model: a vehicle "on its
landing gear" is one held at rest by thrust = weight.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from numba import njit

from shared.geometry import quat_slerp as slerp_batch, quat_to_rot_batch  # re-exported

__all__ = [
    "DynamicsParams", "Trajectory", "state_from", "specific_force_B", "quat_to_rot_batch",
    "slerp_batch", "hold_trajectory", "derivative", "integrate", "fly_plan", "time_grid",
]

G_DEFAULT = 9.80665


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DynamicsParams:
    """Airframe parameters of the dynamics (SI units)."""

    gravity: float = G_DEFAULT  # m/s^2, along W +z (down)
    mu_over_m: float = 0.3  # 1/s, rotor drag: lateral specific force -(mu/m) v_xy in B
    tau_rate: float = 0.05  # s, body-rate tracking lag (inner rate loop + motors)
    alpha_max_xy: float = 30.0  # rad/s^2, roll/pitch angular-acceleration bound
    alpha_max_z: float = 8.0  # rad/s^2, yaw angular-acceleration bound
    tau_thrust: float = 0.02  # s, collective thrust lag

    @classmethod
    def from_airframe(cls, airframe, **kw) -> "DynamicsParams":
        """From ``shared.config.AirframeConfig`` (gravity, mu_over_m); other fields by keyword."""
        return cls(gravity=float(airframe.gravity), mu_over_m=float(airframe.mu_over_m), **kw)

    def as_array(self) -> np.ndarray:
        return np.array([self.gravity, self.mu_over_m, self.tau_rate, self.alpha_max_xy,
                         self.alpha_max_z, self.tau_thrust])


def state_from(p_W, q_WB_xyzw=(0.0, 0.0, 0.0, 1.0), v_B=(0.0, 0.0, 0.0), omega_B=(0.0, 0.0, 0.0),
               thrust: float = G_DEFAULT) -> np.ndarray:
    """Pack a 14-vector state ``[p_W, q_WB_xyzw, v_B, omega_B, f]``; default: at rest, level, hover thrust."""
    q = np.asarray(q_WB_xyzw, dtype=float).reshape(4)
    q = q / np.linalg.norm(q)
    return np.concatenate([np.asarray(p_W, float).reshape(3), q, np.asarray(v_B, float).reshape(3),
                           np.asarray(omega_B, float).reshape(3), [float(thrust)]])


# --------------------------------------------------------------------------------------------
# The numba kernel: derivative and RK4 block
# --------------------------------------------------------------------------------------------
@njit(cache=True, fastmath=False)
def _deriv(x, u, prm, dx):
    g, mu, tau_w, amax_xy, amax_z, tau_f = prm[0], prm[1], prm[2], prm[3], prm[4], prm[5]
    qx, qy, qz, qw = x[3], x[4], x[5], x[6]
    vx, vy, vz = x[7], x[8], x[9]
    wx, wy, wz = x[10], x[11], x[12]
    f = x[13]
    # R_WB from the (unit) quaternion
    r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
    r01 = 2.0 * (qx * qy - qz * qw)
    r02 = 2.0 * (qx * qz + qy * qw)
    r10 = 2.0 * (qx * qy + qz * qw)
    r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
    r12 = 2.0 * (qy * qz - qx * qw)
    r20 = 2.0 * (qx * qz - qy * qw)
    r21 = 2.0 * (qy * qz + qx * qw)
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
    # p_W' = R_WB v_B
    dx[0] = r00 * vx + r01 * vy + r02 * vz
    dx[1] = r10 * vx + r11 * vy + r12 * vz
    dx[2] = r20 * vx + r21 * vy + r22 * vz
    # q' = 1/2 q (x) [w; 0]  (Hamilton)
    dx[3] = 0.5 * (qw * wx + qy * wz - qz * wy)
    dx[4] = 0.5 * (qw * wy - qx * wz + qz * wx)
    dx[5] = 0.5 * (qw * wz + qx * wy - qy * wx)
    dx[6] = 0.5 * (-qx * wx - qy * wy - qz * wz)
    # v_B' = v_B x omega_B + R^T g_W + a_B,  g_W = [0, 0, g]
    dx[7] = (vy * wz - vz * wy) + r20 * g - mu * vx
    dx[8] = (vz * wx - vx * wz) + r21 * g - mu * vy
    dx[9] = (vx * wy - vy * wx) + r22 * g - f
    # first-order body-rate response with bounded angular acceleration
    for i in range(3):
        a = (u[i] - x[10 + i]) / tau_w
        amax = amax_z if i == 2 else amax_xy
        if a > amax:
            a = amax
        elif a < -amax:
            a = -amax
        dx[10 + i] = a
    dx[13] = (u[3] - f) / tau_f


@njit(cache=True, fastmath=False)
def _rk4_block(x, u, prm, dt, n, out):
    """Integrate ``n`` RK4 steps of ``dt`` from ``x`` with input ``u`` held; ``out[k]`` = state after step k+1."""
    k1 = np.empty(14)
    k2 = np.empty(14)
    k3 = np.empty(14)
    k4 = np.empty(14)
    xt = np.empty(14)
    xc = x.copy()
    for s in range(n):
        _deriv(xc, u, prm, k1)
        for i in range(14):
            xt[i] = xc[i] + 0.5 * dt * k1[i]
        _deriv(xt, u, prm, k2)
        for i in range(14):
            xt[i] = xc[i] + 0.5 * dt * k2[i]
        _deriv(xt, u, prm, k3)
        for i in range(14):
            xt[i] = xc[i] + dt * k3[i]
        _deriv(xt, u, prm, k4)
        for i in range(14):
            xc[i] = xc[i] + dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        nq = np.sqrt(xc[3] ** 2 + xc[4] ** 2 + xc[5] ** 2 + xc[6] ** 2)
        for i in range(3, 7):
            xc[i] /= nq
        for i in range(14):
            out[s, i] = xc[i]
    return xc


def derivative(x, u, params: DynamicsParams) -> np.ndarray:
    """Continuous-time state derivative (14,) of state ``x`` (14,) under input ``u`` (4,)."""
    dx = np.empty(14)
    _deriv(np.asarray(x, float), np.asarray(u, float), params.as_array(), dx)
    return dx


def integrate(x0, u, params: DynamicsParams, dt: float, n_steps: int) -> np.ndarray:
    """``n_steps`` RK4 steps of ``dt`` with the input ``u = [omega_cmd_B (3), f_cmd]`` held.
    Returns the states after each step, shape (n_steps, 14)."""
    out = np.empty((int(n_steps), 14))
    _rk4_block(np.asarray(x0, float), np.asarray(u, float), params.as_array(), float(dt), int(n_steps), out)
    return out


def specific_force_B(v_B, thrust, mu_over_m: float) -> np.ndarray:
    """True specific force in B (what a perfect accelerometer reads), shape (K, 3):
    ``[-(mu/m) v_x, -(mu/m) v_y, -f]``."""
    v_B = np.atleast_2d(np.asarray(v_B, float))
    a = np.empty_like(v_B)
    a[:, 0] = -mu_over_m * v_B[:, 0]
    a[:, 1] = -mu_over_m * v_B[:, 1]
    a[:, 2] = -np.asarray(thrust, float).reshape(-1)
    return a


# --------------------------------------------------------------------------------------------
# Trajectory (truth)
# --------------------------------------------------------------------------------------------
def time_grid(rate_hz: float, duration_s: float) -> np.ndarray:
    """Exact grid ``t_k = k / rate_hz`` for ``k = 0..floor(duration * rate)`` (no accumulated round-off)."""
    if not (rate_hz > 0 and np.isfinite(rate_hz)):
        raise ValueError(f"rate_hz must be positive and finite, got {rate_hz!r}")
    if not (duration_s >= 0 and np.isfinite(duration_s)):
        raise ValueError(f"duration must be non-negative and finite, got {duration_s!r}")
    n = int(np.floor(duration_s * rate_hz + 1e-9)) + 1
    return np.arange(n, dtype=float) / float(rate_hz)


@dataclass
class Trajectory:
    """True flight, one row per time. Frames: ``p_W`` W NED (m); ``q_WB_xyzw`` Hamilton xyzw;
    ``v_B`` body-frame velocity (m/s); ``omega_B`` body rates (rad/s); ``a_B`` true specific force
    in B (m/s^2, z ~ -g at hover). All arrays share the first dimension K; ``t`` is increasing (s)."""

    t: np.ndarray  # (K,)
    p_W: np.ndarray  # (K, 3)
    q_WB_xyzw: np.ndarray  # (K, 4)
    v_B: np.ndarray  # (K, 3)
    omega_B: np.ndarray  # (K, 3)
    a_B: np.ndarray  # (K, 3)

    def __post_init__(self) -> None:
        K = len(self.t)
        shapes = {"p_W": 3, "q_WB_xyzw": 4, "v_B": 3, "omega_B": 3, "a_B": 3}
        for name, n in shapes.items():
            a = getattr(self, name)
            if a.shape != (K, n):
                raise ValueError(f"Trajectory.{name} has shape {a.shape}, expected ({K}, {n})")
        if K >= 2 and not np.all(np.diff(self.t) > 0):
            raise ValueError("Trajectory.t must be strictly increasing")

    def __len__(self) -> int:
        return len(self.t)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    @property
    def R_WB(self) -> np.ndarray:
        """(K, 3, 3) rotation matrices."""
        return quat_to_rot_batch(self.q_WB_xyzw)

    @property
    def v_W(self) -> np.ndarray:
        """(K, 3) world-frame velocity."""
        return np.einsum("kij,kj->ki", self.R_WB, self.v_B)

    def pose(self, i: int) -> np.ndarray:
        """4x4 ``T_WB`` of row ``i``."""
        T = np.eye(4)
        T[:3, :3] = quat_to_rot_batch(self.q_WB_xyzw[i][None])[0]
        T[:3, 3] = self.p_W[i]
        return T

    def sample(self, times) -> "Trajectory":
        """The trajectory at ``times`` (within ``[t[0], t[-1]]``, small round-off tolerated): linear
        interpolation of vectors, slerp of the attitude."""
        times = np.atleast_1d(np.asarray(times, dtype=float))
        tol = 1e-9 * max(1.0, abs(float(self.t[-1])))
        if times.size and (times.min() < self.t[0] - tol or times.max() > self.t[-1] + tol):
            raise ValueError(f"sample times [{times.min():.6f}, {times.max():.6f}] s outside the "
                             f"trajectory [{self.t[0]:.6f}, {self.t[-1]:.6f}] s")
        tc = np.clip(times, self.t[0], self.t[-1])
        i = np.clip(np.searchsorted(self.t, tc, side="right") - 1, 0, len(self.t) - 2)
        s = (tc - self.t[i]) / (self.t[i + 1] - self.t[i])
        s = np.clip(s, 0.0, 1.0)

        def lerp(a):
            return a[i] + s[:, None] * (a[i + 1] - a[i])

        return Trajectory(t=times.copy(), p_W=lerp(self.p_W),
                          q_WB_xyzw=slerp_batch(self.q_WB_xyzw[i], self.q_WB_xyzw[i + 1], s),
                          v_B=lerp(self.v_B), omega_B=lerp(self.omega_B), a_B=lerp(self.a_B))

    def slice(self, t0: float, t1: float) -> "Trajectory":
        """Rows with ``t0 <= t <= t1``."""
        m = (self.t >= t0) & (self.t <= t1)
        return Trajectory(**{f.name: getattr(self, f.name)[m] for f in fields(self)})


def hold_trajectory(duration_s: float, p_W=(0.0, 0.0, -1.0), q_WB_xyzw=(0.0, 0.0, 0.0, 1.0),
                    gravity: float = G_DEFAULT) -> Trajectory:
    """A vehicle held still (two rows, t = 0 and t = duration): the specific force is ``-R^T g_W``,
    which a perfect accelerometer reads at rest in any attitude. Handy for sensor tests."""
    q = np.asarray(q_WB_xyzw, float) / np.linalg.norm(q_WB_xyzw)
    R = quat_to_rot_batch(q[None])[0]
    a_B = -R.T @ np.array([0.0, 0.0, gravity])
    z3 = np.zeros((2, 3))
    return Trajectory(t=np.array([0.0, float(duration_s)]), p_W=np.tile(np.asarray(p_W, float), (2, 1)),
                      q_WB_xyzw=np.tile(q, (2, 1)), v_B=z3.copy(), omega_B=z3.copy(),
                      a_B=np.tile(a_B, (2, 1)))


# --------------------------------------------------------------------------------------------
# Closed loop: controller (any object with .command) + reference plan (any object with .at)
# --------------------------------------------------------------------------------------------
def fly_plan(plan, controller, params: DynamicsParams, x0, duration_s: float, rate_hz: float = 1000.0,
             control_rate_hz: float = 200.0) -> Trajectory:
    """Fly ``plan`` (object with ``.sample(times) -> list of targets``) with ``controller`` (object with
    ``.command(t, p_W, q_WB_xyzw, v_B, target) -> Command`` having ``omega_B`` and ``thrust``)
    on truth, from state ``x0`` (14,), for ``duration_s``. The dynamics are integrated with RK4 at
    ``rate_hz``; the controller runs at ``control_rate_hz`` (must divide ``rate_hz``), zero-order hold.
    Returns the trajectory on the exact grid ``k / rate_hz``."""
    ratio = rate_hz / control_rate_hz
    n_sub = int(round(ratio))
    if rate_hz < 1000.0 - 1e-9:
        raise ValueError(f"internal rate_hz must be >= 1000 Hz, got {rate_hz}")
    if n_sub < 1 or abs(ratio - n_sub) > 1e-9:
        raise ValueError(f"control_rate_hz ({control_rate_hz}) must divide rate_hz ({rate_hz})")
    t = time_grid(rate_hz, duration_s)
    K = len(t)
    X = np.empty((K, 14))
    X[0] = np.asarray(x0, float)
    dt = 1.0 / rate_hz
    prm = params.as_array()
    t_ctrl = t[::n_sub]
    targets = plan.sample(t_ctrl)
    x = X[0].copy()
    u = np.empty(4)
    for j, tc in enumerate(t_ctrl):
        k0 = j * n_sub
        n = min(n_sub, K - 1 - k0)
        if n <= 0:
            break
        cmd = controller.command(tc, x[0:3], x[3:7], x[7:10], targets[j])
        u[0:3] = cmd.omega_B
        u[3] = cmd.thrust
        x = _rk4_block(x, u, prm, dt, n, X[k0 + 1:k0 + 1 + n])
    if not np.all(np.isfinite(X)):
        raise FloatingPointError("the simulated flight diverged (non-finite state)")
    a_B = specific_force_B(X[:, 7:10], X[:, 13], params.mu_over_m)
    return Trajectory(t=t, p_W=X[:, 0:3].copy(), q_WB_xyzw=X[:, 3:7].copy(), v_B=X[:, 7:10].copy(),
                      omega_B=X[:, 10:13].copy(), a_B=a_B)

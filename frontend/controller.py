"""Position + yaw controller and smooth trajectory references for the simulated multirotor.

Cascade (each loop a few times faster than the one around it)::

    reference (p, v, a, yaw, yaw rate)  -- minimum-jerk segments or a quintic spline through waypoints
      -> position P loop      -> velocity command   (speed-limited)
      -> velocity P loop      -> acceleration command (+ reference acceleration feed-forward)
      -> thrust vector        -> desired attitude (tilt-limited) and specific thrust
      -> attitude P loop      -> body-rate command (+ yaw-rate feed-forward), rate-limited

The controller is stateless and takes its pose from whatever estimate it is given
(``Controller.command(t, p_W_est, q_WB_est, v_B_est, target)``) in any gravity-aligned NED-like
frame: the simulator's scenario flights pass the truth in W, ``relnav fly`` and the onboard
autopilot (:mod:`frontend.planning.autopilot`) pass the front end's estimate ``(p_NB, q_NB, v_B)``
in the current node frame N with the target in N. Frames: W (or N) NED, B FRD, quaternions xyzw,
yaw about +z (down), so positive yaw turns north towards east.

It lives in ``frontend/`` because it flies onboard; ``tools.sim.controller`` re-exports it for the
simulator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "Reference", "Command", "ControllerGains", "Controller",
    "MinJerkSegment", "SplineSegment", "ReferencePlan", "min_jerk_duration",
]

G_DEFAULT = 9.80665


@dataclass(frozen=True)
class Reference:
    """Target at one instant: position, velocity, acceleration in W NED (m, m/s, m/s^2), yaw (rad)
    and yaw rate (rad/s)."""

    p_W: np.ndarray
    v_W: np.ndarray
    a_W: np.ndarray
    yaw: float
    yaw_rate: float = 0.0

    @staticmethod
    def hold(p_W, yaw: float = 0.0) -> "Reference":
        z = np.zeros(3)
        return Reference(np.asarray(p_W, float), z, z, float(yaw), 0.0)


@dataclass(frozen=True)
class Command:
    """Body-rate command ``omega_B`` (rad/s, FRD) and specific thrust ``thrust`` (m/s^2, along -z B)."""

    omega_B: np.ndarray
    thrust: float


@dataclass(frozen=True)
class ControllerGains:
    kp_xy: float = 1.5  # 1/s, position -> velocity
    kp_z: float = 2.0
    kv_xy: float = 3.0  # 1/s, velocity -> acceleration
    kv_z: float = 4.0
    k_att: float = 8.0  # 1/s, attitude error -> roll/pitch rate
    k_yaw: float = 3.0  # 1/s, yaw error -> yaw rate
    max_speed_xy: float = 1.5  # m/s, limit of the horizontal velocity command
    max_speed_z: float = 0.8  # m/s
    max_tilt_deg: float = 25.0
    max_rate_xy: float = 3.0  # rad/s
    max_rate_z: float = 1.5  # rad/s
    thrust_min: float = 0.3 * G_DEFAULT  # m/s^2
    thrust_max: float = 2.0 * G_DEFAULT


def _rot_from_quat(q) -> np.ndarray:
    x, y, z, w = q[0], q[1], q[2], q[3]
    n = np.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _cross(a, b) -> np.ndarray:
    """3-vector cross product (np.cross is ~20x slower on single vectors)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def _rotvec_from_rot(R) -> np.ndarray:
    """Log of a rotation matrix (rotation vector), robust up to angles near pi."""
    c = np.clip(0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0), -1.0, 1.0)
    th = np.arccos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-6:
        return 0.5 * w
    if th > np.pi - 1e-3:
        # near pi: axis from the diagonal (the controller never asks for this much, but be safe)
        axis = np.sqrt(np.clip((np.diag(R) + 1.0) / 2.0, 0.0, None))
        axis = axis * np.sign(np.where(w == 0, 1.0, w))
        return th * axis / max(np.linalg.norm(axis), 1e-12)
    return th / (2.0 * np.sin(th)) * w


class Controller:
    """Cascaded position/velocity/attitude controller producing body-rate and thrust commands.

    ``mu_over_m`` is the rotor-drag coefficient the controller compensates (feed-forward of the drag
    force ``-R D v_B``), ``gravity`` the local gravity (m/s^2)."""

    def __init__(self, gains: ControllerGains | None = None, mu_over_m: float = 0.3,
                 gravity: float = G_DEFAULT) -> None:
        self.gains = gains or ControllerGains()
        self.mu_over_m = float(mu_over_m)
        self.g_W = np.array([0.0, 0.0, float(gravity)])

    def command(self, t: float, p_W_est, q_WB_est, v_B_est, target: Reference) -> Command:
        """One control step from the pose estimate (W NED position, xyzw attitude, body velocity)."""
        gn = self.gains
        p = np.asarray(p_W_est, float)
        R = _rot_from_quat(np.asarray(q_WB_est, float))
        v_B = np.asarray(v_B_est, float)
        v_W = R @ v_B

        # position -> velocity command, speed-limited
        e_p = target.p_W - p
        v_cmd = target.v_W + np.array([gn.kp_xy * e_p[0], gn.kp_xy * e_p[1], gn.kp_z * e_p[2]])
        sxy = np.hypot(v_cmd[0], v_cmd[1])
        if sxy > gn.max_speed_xy:
            v_cmd[:2] *= gn.max_speed_xy / sxy
        v_cmd[2] = _clip(v_cmd[2], -gn.max_speed_z, gn.max_speed_z)

        # velocity -> acceleration command (+ reference feed-forward)
        e_v = v_cmd - v_W
        a_cmd = target.a_W + np.array([gn.kv_xy * e_v[0], gn.kv_xy * e_v[1], gn.kv_z * e_v[2]])

        # thrust vector: R [0, 0, -f] = a_cmd - g_W - R(-D v_B)   (drag feed-forward)
        drag_B = np.array([-self.mu_over_m * v_B[0], -self.mu_over_m * v_B[1], 0.0])
        F = a_cmd - self.g_W - R @ drag_B
        nF = np.linalg.norm(F)
        b3_des = -F / nF if nF > 1e-6 else np.array([0.0, 0.0, 1.0])
        if b3_des[2] < 0.2:  # never ask for more than ~78 deg of tilt (or upside down)
            b3_des[2] = 0.2
        tilt_max = np.radians(gn.max_tilt_deg)
        h = np.hypot(b3_des[0], b3_des[1])
        if np.arctan2(h, b3_des[2]) > tilt_max:
            b3_des = np.array([b3_des[0] / h * np.sin(tilt_max), b3_des[1] / h * np.sin(tilt_max),
                               np.cos(tilt_max)])
        b3_des /= np.linalg.norm(b3_des)

        # desired attitude from b3 and the reference yaw (columns = body axes in W)
        b1c = np.array([np.cos(target.yaw), np.sin(target.yaw), 0.0])
        b2 = _cross(b3_des, b1c)
        b2 /= np.linalg.norm(b2)
        b1 = _cross(b2, b3_des)
        R_des = np.column_stack([b1, b2, b3_des])

        # specific thrust: project the thrust vector on the actual body -z axis
        thrust = _clip(float(-F @ R[:, 2]), gn.thrust_min, gn.thrust_max)

        # attitude error (body frame) -> body rates, + yaw-rate feed-forward
        e_R = _rotvec_from_rot(R.T @ R_des)
        omega = np.array([gn.k_att * e_R[0], gn.k_att * e_R[1], gn.k_yaw * e_R[2]])
        omega += R.T @ np.array([0.0, 0.0, target.yaw_rate])
        omega[0] = _clip(omega[0], -gn.max_rate_xy, gn.max_rate_xy)
        omega[1] = _clip(omega[1], -gn.max_rate_xy, gn.max_rate_xy)
        omega[2] = _clip(omega[2], -gn.max_rate_z, gn.max_rate_z)
        return Command(omega_B=omega, thrust=thrust)


# --------------------------------------------------------------------------------------------
# Smooth references
# --------------------------------------------------------------------------------------------
def min_jerk_duration(distance: float, yaw_change: float, max_speed: float, max_yaw_rate: float,
                      max_accel: float = 1.5, min_duration: float = 0.5) -> float:
    """Shortest minimum-jerk duration respecting peak speed (1.875 d / T), peak yaw rate and peak
    acceleration (5.774 d / T^2)."""
    T = max(min_duration, 1.875 * abs(distance) / max_speed, 1.875 * abs(yaw_change) / max_yaw_rate,
            np.sqrt(5.774 * abs(distance) / max_accel))
    return float(T)


class MinJerkSegment:
    """Straight minimum-jerk move from ``p0`` to ``p1`` (W NED) and yaw ``yaw0 -> yaw1`` over
    ``[t0, t0 + T]``; zero velocity and acceleration at both ends."""

    def __init__(self, t0: float, T: float, p0, p1, yaw0: float, yaw1: float) -> None:
        if T <= 0:
            raise ValueError(f"segment duration must be positive, got {T}")
        self.t0, self.T = float(t0), float(T)
        self.t1 = self.t0 + self.T
        self.p0, self.p1 = np.asarray(p0, float), np.asarray(p1, float)
        self.yaw0, self.yaw1 = float(yaw0), float(yaw1)

    def evaluate(self, t):
        """Vectorised: ``t`` (N,) -> p (N,3), v (N,3), a (N,3), yaw (N,), yaw_rate (N,)."""
        tau = np.clip((np.asarray(t, float) - self.t0) / self.T, 0.0, 1.0)
        s = tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)
        ds = 30.0 * tau ** 2 * (1.0 - tau) ** 2 / self.T
        dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / self.T ** 2
        d = self.p1 - self.p0
        dy = self.yaw1 - self.yaw0
        return (self.p0 + s[:, None] * d, ds[:, None] * d, dds[:, None] * d, self.yaw0 + s * dy, ds * dy)


class SplineSegment:
    """Quintic interpolating spline through waypoints ``P`` (n, 3) at times ``t_knots`` (n,), with
    yaw ``yaw`` (n,, unwrapped) interpolated the same way; zero velocity and acceleration at both
    ends, C4-smooth inside: a continuous flight through the points without stopping."""

    def __init__(self, t_knots, P, yaw) -> None:
        from scipy.interpolate import make_interp_spline

        t_knots = np.asarray(t_knots, float)
        P = np.asarray(P, float)
        yaw = np.asarray(yaw, float)
        if len(t_knots) < 2 or np.any(np.diff(t_knots) <= 0):
            raise ValueError("spline knot times must be strictly increasing (at least 2)")
        self.t0, self.t1 = float(t_knots[0]), float(t_knots[-1])
        self.knots = t_knots.copy()
        Y = np.column_stack([P, yaw])
        bc = ([(1, np.zeros(4)), (2, np.zeros(4))], [(1, np.zeros(4)), (2, np.zeros(4))])
        if len(t_knots) >= 3:
            self._s = make_interp_spline(t_knots, Y, k=5, bc_type=bc)
        else:  # two points: a quintic with zero v, a at both ends is the minimum-jerk move
            self._mj = MinJerkSegment(t_knots[0], t_knots[1] - t_knots[0], P[0], P[1], yaw[0], yaw[1])
            self._s = None
        self._d1 = self._s.derivative(1) if self._s is not None else None
        self._d2 = self._s.derivative(2) if self._s is not None else None
        self._offset = 0.0

    def shift(self, dt: float) -> None:
        """Move the whole segment ``dt`` seconds later in time."""
        self.t0 += dt
        self.t1 += dt
        self.knots = self.knots + dt
        self._offset += dt
        if self._s is None:
            self._mj = MinJerkSegment(self._mj.t0 + dt, self._mj.T, self._mj.p0, self._mj.p1,
                                      self._mj.yaw0, self._mj.yaw1)

    def evaluate(self, t):
        if self._s is None:
            return self._mj.evaluate(t)
        tc = np.clip(np.asarray(t, float), self.t0, self.t1) - self._offset
        Y, dY, ddY = self._s(tc), self._d1(tc), self._d2(tc)
        inside = ((np.asarray(t) >= self.t0) & (np.asarray(t) <= self.t1))[:, None]
        dY = np.where(inside, dY, 0.0)
        ddY = np.where(inside, ddY, 0.0)
        return Y[:, :3], dY[:, :3], ddY[:, :3], Y[:, 3], dY[:, 3]


class ReferencePlan:
    """A time-ordered chain of segments (each with ``t0``, ``t1`` and ``evaluate``); before the first
    it holds the first segment's start, between and after segments it holds the last end reached."""

    def __init__(self, segments) -> None:
        if not segments:
            raise ValueError("a reference plan needs at least one segment")
        self.segments = list(segments)
        for a, b in zip(self.segments, self.segments[1:]):
            if b.t0 < a.t1 - 1e-9:
                raise ValueError("reference segments overlap in time")

    @property
    def t_end(self) -> float:
        return self.segments[-1].t1

    def evaluate(self, times):
        """Vectorised: ``times`` (N,) -> (p_W (N,3), v_W (N,3), a_W (N,3), yaw (N,), yaw_rate (N,))."""
        times = np.atleast_1d(np.asarray(times, float))
        # Each time takes the last segment that started at or before it (segments clip to their ends).
        starts = np.array([s.t0 for s in self.segments])
        idx = np.clip(np.searchsorted(starts, times, side="right") - 1, 0, len(self.segments) - 1)
        N = len(times)
        p, v, a = np.zeros((N, 3)), np.zeros((N, 3)), np.zeros((N, 3))
        yaw, yr = np.zeros(N), np.zeros(N)
        for j in np.unique(idx):
            m = idx == j
            pj, vj, aj, yj, yrj = self.segments[j].evaluate(times[m])
            p[m], v[m], a[m], yaw[m], yr[m] = pj, vj, aj, yj, yrj
        return p, v, a, yaw, yr

    def sample(self, times) -> list[Reference]:
        p, v, a, yaw, yr = self.evaluate(times)
        return [Reference(p[i], v[i], a[i], float(yaw[i]), float(yr[i])) for i in range(len(p))]

    def at(self, t: float) -> Reference:
        return self.sample([t])[0]

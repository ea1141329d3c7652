"""The relative MEKF: one class tying state, propagation, updates, delayed VO replay and keyframe
resets together (shared/MODEL.md; paper sections III.C-III.E). No I/O: messages in, messages out.

Event handling (causal and deterministic):
- ``on_imu(s)``: interval ``(t_{k-1}, t_k]`` is processed when sample k arrives: sonar samples and VO
  results inside it are applied at their own times (the input is linearly interpolated between the
  two samples), then the state reaches ``t_k`` and the x/y accelerometer update with sample k runs.
- ``on_sonar(s)``, ``on_vo(r)`` with a time after the newest IMU sample wait for it; a VO result for an
  older image is delayed: the filter restores the snapshot before the image's interval, applies it
  there and replays every later interval (the same operations in the same order as on time, so the
  answer is identical). A result older than the history is rejected and counted.
- A VO result with ``new_keyframe`` resets the relative states at the image time (after its update)
  and emits an :class:`shared.messages.Edge` (``pop_edges``).

Bad input never raises: it is counted in ``counts`` (a Counter, keys below) and logged once per kind.
Keys: imu_nonfinite, imu_time_not_increasing, imu_time_outlier, imu_gap_bridged, imu_gap_restart,
sonar_nonfinite, sonar_out_of_range, sonar_late, sonar_out_of_order, sonar_overflow, sonar_future,
sonar_in_imu_gap, vo_nonfinite, vo_bad_covariance, vo_wrong_node, vo_out_of_order, vo_too_old,
vo_gated, vo_future, vo_in_imu_gap, held_overflow, cov_repaired; and (not warnings) vo_accepted
(updates applied), vo_replayed (results applied through the history) and vo_shared_interval
(results that shared one IMU interval with an earlier one; each is applied at its own time).

IMU time stamps (shared/MODEL.md "Time stamps and gaps"): the filter's clock is the newest accepted
IMU sample. A sample up to ``bridge_s = BRIDGE_FACTOR * max_imu_gap_s`` (1 s by default) after it is
accepted at once (a gap longer than ``max_imu_gap_s`` is bridged by propagation, at most
``bridge_s / max_step_s`` steps). The first sample starts the clock. A sample further ahead is only a
candidate: it becomes the clock when the next ``CONFIRM`` samples continue it (each within
``max_imu_gap_s`` of the one before); a sample that continues the old clock instead makes the
candidates outliers (dropped, ``imu_time_outlier``). Sonar and VO messages that arrive while a
candidate waits are held with it and handled in their order afterwards. A confirmed gap longer than
``bridge_s`` restarts the propagation (``imu_gap_restart``): the state is kept as it was before the
gap, the covariance is inflated (:meth:`RelativeMekf._restart`), and measurements inside the gap
are dropped. Sonar and VO stamped more than ``bridge_s`` after the filter's clock are dropped
(``sonar_future``, ``vo_future``) instead of waiting for an IMU time that may never come.

Time offset (``[filter] estimate_time_offset``, shared/MODEL.md Part II): a VO result for the image
stamped ``t_img`` is applied at ``t_a = t_img + t_d^``, with ``t_d^`` the estimate when the result
reaches the filter; ``t_a`` is then frozen (a later replay applies it at the same instant, so a
replay still equals the on-time answer), and the measurement model accounts for the difference
``t_d^ - (t_a - t_img)`` that later updates of ``t_d^`` make, to first order through the body twist.
Results are kept in image order with ``t_a`` non-decreasing.
Gate results of sonar and accelerometer updates are in ``sonar_counts`` / ``accel_counts``
(index ``fast.ACCEPTED``, ``fast.GATED``, ``fast.SKIPPED``).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from shared import pose4
from shared.config import VehicleConfig
from shared.geometry import (euler_zyx_from_quat, quat_from_euler_zyx, quat_to_rot, se3, se3_ad, se3_adjoint,
                            se3_inv)
from shared.messages import Edge, FilterState, ImuSample, SonarSample
from frontend.config import FilterConfig
from frontend.mekf import dynamics, fast, measurements, reset, update
from frontend.mekf.dynamics import Params
from frontend.mekf.history import History
from frontend.mekf.recorder import FilterRecorder, NodeInfo
from frontend.mekf.state import EBG, EPC, ETHC, EV, XBA, XBG, XD, XP, XPC, XQ, XQC, XQR, XV, Layout, layout_of, make_state

__all__ = ["VoMeasurement", "RelativeMekf", "build_params", "BRIDGE_FACTOR", "CONFIRM", "KEEP_NODES"]

log = logging.getLogger(__name__)

#: A gap up to BRIDGE_FACTOR * max_imu_gap_s is bridged by propagation; a sample further ahead of
#: the clock needs confirming, and a confirmed gap that long restarts the propagation.
BRIDGE_FACTOR = 20
#: Samples that must continue a jump of the IMU clock before it is adopted.
CONFIRM = 3
#: After a restart (a gap of T s beyond the bridge) the vehicle may have moved: the position
#: deviation grows by min(RESTART_SPEED T, camera.depth_max) (beyond the camera's range the VO cannot
#: re-find the keyframe anyway), the velocity's by RESTART_SPEED, the yaw's by min(RESTART_YAW_RATE T,
#: 1 rad); roll / pitch by the initial deviation. m/s and rad/s of an indoor multirotor.
RESTART_SPEED = 1.0
RESTART_YAW_RATE = 0.3

#: Nodes kept in :attr:`RelativeMekf.nodes` (the recorder keeps them all): a long flight's memory
#: stays bounded.
KEEP_NODES = 256
# c[i, a, b] = ad(u_a)[i, b]: ad(e) y = sum_ab c[:, a, b] e_a y_b (the extrinsic bilinear term)
_AD_BASIS = np.stack([se3_ad(u) for u in np.eye(6)]).transpose(1, 0, 2).copy()


@dataclass(frozen=True)
class VoMeasurement:
    """A VO result: ``T_CrC`` (4x4, camera at ``t_img`` in keyframe ``node``'s camera frame) with
    its 6x6 covariance in tangent order ``[omega, v]`` (right perturbation, ``T_meas = T_true Exp(n)``).
    ``new_keyframe``: this image becomes keyframe ``node + 1``. ``T_CrC`` may be None for a keyframe
    declaration without a measurement (the VO's very first image)."""

    t_img: float
    node: int
    T_CrC: np.ndarray | None
    cov: np.ndarray | None
    new_keyframe: bool = False


def build_params(cfg: FilterConfig, vehicle: VehicleConfig, L: Layout) -> tuple[Params, np.ndarray]:
    """Model constants (dynamics.Params) and the kernel parameter array (fast.prm)."""
    imu = vehicle.imu
    G = np.array([imu.gyro_noise_density ** 2] * 3 + [imu.accel_noise_density ** 2])
    Q = np.zeros(L.n)
    Q[0:3], Q[3:6], Q[6:9] = cfg.q_pos, cfg.q_att, cfg.q_vel
    Q[9:12] = imu.gyro_bias_walk ** 2
    Q[12:14] = imu.accel_bias_walk ** 2
    if cfg.use_extrinsics:
        Q[14:20] = cfg.q_calib
    if L.baz:
        Q[L.ebaz] = imu.accel_bias_walk ** 2
    if L.td:
        Q[L.etd] = cfg.q_time_offset
    if cfg.accel_xy_input:  # the x/y accelerometer's noise drives v_xy too (shared/MODEL.md)
        G = np.concatenate([G, [imu.accel_noise_density ** 2] * 2])
    p = Params(mu_over_m=vehicle.airframe.mu_over_m, g=vehicle.airframe.gravity, gamma=cfg.gamma,
               G_diag=G, Q_diag=Q, dt_max=cfg.max_step_s, accel_xy_input=cfg.accel_xy_input)
    prm = np.zeros(fast.NPRM)
    prm[fast.MU], prm[fast.GRAV], prm[fast.GAMMA], prm[fast.DTMAX] = p.mu_over_m, p.g, p.gamma, p.dt_max
    prm[fast.SONVAR] = vehicle.sonar.noise_std ** 2
    m = cfg.drag_decimation
    # variance of one drag measurement: white noise averaged over m samples, or the fitted value
    prm[fast.ACCVAR] = cfg.drag_noise_std ** 2 if cfg.drag_noise_std > 0 else imu.accel_noise_density ** 2 * imu.rate_hz / m
    prm[fast.DRAGM] = m
    prm[fast.EXT] = 1.0 if L.ext else 0.0
    prm[fast.XBAZ], prm[fast.EBAZ] = L.xbaz, L.ebaz
    prm[fast.XTD], prm[fast.ETD] = L.xtd, L.etd
    prm[fast.ECLONE] = L.eclone
    prm[fast.XKF], prm[fast.EKF] = L.xkf, L.ekf
    prm[fast.GATE1] = chi2.ppf(cfg.gate_prob, 1)
    prm[fast.GATE2] = chi2.ppf(cfg.gate_prob, 2)
    prm[fast.MINCOS] = cfg.sonar_max_tilt_cos
    prm[fast.USESON] = 1.0 if cfg.use_sonar else 0.0
    prm[fast.USEACC] = 1.0 if cfg.use_accel_drag else 0.0
    prm[fast.NCONS] = float(L.n_consider)
    return p, prm


class _NumpyOps:
    """The numpy reference kernels with the in-place interface of ``fast``."""

    def __init__(self, p: Params, prm: np.ndarray, L: Layout):
        self.p, self.prm, self.L = p, prm, L

    def propagate(self, x, P, t0, t1, ta, ua, tb, ub):
        xn, Pn = dynamics.propagate(x, P, t0, t1, ta, ua, tb, ub, self.p, self.L)
        x[:], P[:] = xn, Pn

    def _apply(self, x, P, r, H, R, gate):
        xn, Pn, ok, _ = update.kalman_update(x, P, r, H, R, gate, self.L)
        x[:], P[:] = xn, Pn
        return fast.ACCEPTED if ok else fast.GATED

    def sonar(self, x, P, z):
        from shared.geometry import quat_to_rot

        if quat_to_rot(x[XQ])[2, 2] < self.prm[fast.MINCOS]:
            return fast.SKIPPED
        r, H, R = measurements.sonar(x, z, self.prm[fast.SONVAR], self.L)
        return self._apply(x, P, r, H, R, self.prm[fast.GATE1])

    def accel(self, x, P, ax, ay):
        r, H, R = measurements.accel_xy(x, [ax, ay], self.p.mu_over_m, self.prm[fast.ACCVAR], self.L)
        return self._apply(x, P, r, H, R, self.prm[fast.GATE2])


class _FastOps:
    def __init__(self, p: Params, prm: np.ndarray, L: Layout):
        self.p, self.prm, self.L = p, prm, L
        self.Qd, self.Gd = np.ascontiguousarray(p.Q_diag), np.ascontiguousarray(p.G_diag)

    def propagate(self, x, P, t0, t1, ta, ua, tb, ub):
        fast.propagate(x, P, t0, t1, ta, ua, tb, ub, self.prm, self.Qd, self.Gd)

    def sonar(self, x, P, z):
        return fast.sonar_update(x, P, z, self.prm)

    def accel(self, x, P, ax, ay):
        return fast.accel_update(x, P, ax, ay, self.prm)


@dataclass(frozen=True)
class _AppliedVo:
    """A VO result with the IMU time it is applied at: ``t_a = t_img + t_d^`` (``t_d^`` when it
    reached the filter; ``tau = t_a - t_img``)."""

    vo: VoMeasurement
    t_a: float

    @property
    def tau(self) -> float:
        return self.t_a - self.vo.t_img


class RelativeMekf:
    """Relative MEKF. ``x0`` (true-state vector, see ``state``) and ``P0`` default to a level state
    from the first accelerometer sample and the configured initial deviations; ``d_node0`` (global
    down of node 0's origin, floor at 0) defaults to the first sonar range; ``yaw_WN0`` (rad) is
    node 0's global yaw, used only by the global consider states (``global_covariance``).
    ``recorder``: a :class:`frontend.mekf.recorder.FilterRecorder` that receives the real-time output
    at every IMU sample and every node (None: nothing is kept)."""

    def __init__(self, cfg: FilterConfig, vehicle: VehicleConfig, x0: np.ndarray | None = None,
                 P0: np.ndarray | None = None, d_node0: float | None = None, yaw_WN0: float = 0.0,
                 recorder: FilterRecorder | None = None):
        self.cfg, self.vehicle = cfg, vehicle
        self.L = L = layout_of(cfg)
        self.nx, self.n = L.nx, L.n
        self._eye = np.eye(L.n)
        self.n_consider = L.n_consider
        self._yaw_WN = float(yaw_WN0)  # global yaw of the current node (only for the global consider states)
        self.recorder = recorder
        self.n_model = L.n_model
        self.p, self.prm = build_params(cfg, vehicle, L)
        p_BM = np.array(cfg.drag_p_BM, float) if any(cfg.drag_p_BM) else None  # drag lever arm, m
        # referred at storage (both kernels read it), or with the accelerometer as input (which
        # needs the raw IMU value) at the drag update
        self._p_BM = None if cfg.accel_xy_input else p_BM
        self._p_BM_update = p_BM if cfg.accel_xy_input else None
        # Mahalanobis gates of the VO updates (chi2.ppf is slow; the configuration is fixed)
        self._vo_gates = [chi2.ppf(cfg.gate_prob, 6)] if cfg.vo_mode == "full" else [chi2.ppf(cfg.gate_prob, 3)] * 2
        self.ops = _FastOps(self.p, self.prm, L) if cfg.kernels == "numba" else _NumpyOps(self.p, self.prm, L)
        self.T_BC = vehicle.camera.T_BC
        # the compiled VO update (fast.vo_update) takes the fixed T_BC as a C-contiguous float array
        self._vo_fast = np.ascontiguousarray(self.T_BC, float) if cfg.kernels == "numba" else None
        self._vo_out = np.zeros(4)
        self._x0 = None if x0 is None else self._complete_x0(x0)
        self._P0_default = P0 is None
        self.P = self._default_P0() if P0 is None else np.array(P0, dtype=float)
        if self.P.shape != (self.n, self.n):
            raise ValueError(f"P0 must be {self.n}x{self.n}, got {self.P.shape}")
        self.x = np.zeros(self.nx)
        cap = int(math.ceil(cfg.history_s * vehicle.imu.rate_hz * 1.5)) + 8
        if cfg.drag_decimation > cap // 2:
            raise ValueError(f"filter.drag_decimation = {cfg.drag_decimation} exceeds half the history "
                             f"({cap // 2} IMU samples); raise filter.history_s")
        self.hist = History(cap, self.nx, self.n)
        self._vo_snap: dict[int, tuple[float, np.ndarray, np.ndarray]] = {}  # interval -> state after its last VO
        self.node = 0
        self._d_known = d_node0 is not None
        self._d0 = 0.0 if d_node0 is None else float(d_node0)
        self.nodes: list[NodeInfo] = []  # the last KEEP_NODES nodes (the recorder keeps every one)
        self.counts: Counter = Counter()
        self.sonar_counts = np.zeros(4, dtype=np.int64)
        self.accel_counts = np.zeros(4, dtype=np.int64)
        self.goals: dict[int, tuple[np.ndarray, float]] = {}
        self._edges: list[Edge] = []
        self._pending_vo: list[_AppliedVo] = []
        self._pending_son = 0  # global index of the first sonar sample not yet given an interval
        self._last_son_t = -math.inf
        self._last_vo_t = -math.inf
        self._last_t_a = -math.inf
        self._since_check = 0
        self._done = -1
        self._t_last = -math.inf
        self._max_gap = cfg.max_imu_gap_s
        self._bridge_s = BRIDGE_FACTOR * cfg.max_imu_gap_s  # s: longest gap bridged by propagation
        self._held: list | None = None  # IMU jump candidates (and messages after them) awaiting confirmation
        self._restart_k = -1  # interval of the last propagation restart (nothing is replayed across it)
        self.last_vo_d2 = math.nan

    # ------------------------------------------------------------------ helpers
    def _complete_x0(self, x0) -> np.ndarray:
        """Accept x0 in the full layout, or shared/MODEL.md's (with or without the trailing q_NBr,
        d_node): relnav's states are inserted (b_az = 0, t_d = the configured initial offset)."""
        return self.L.complete_x(x0, self.cfg.init_time_offset_s)

    def set_initial_state(self, x0) -> None:
        """Replace the initial state before the first IMU sample."""
        if self.initialised:
            raise RuntimeError("set_initial_state after the first IMU sample")
        self._x0 = self._complete_x0(x0)

    @property
    def R_NBr(self) -> np.ndarray:
        """The current keyframe's roll/pitch rotation used by the VO model."""
        from shared.geometry import quat_to_rot

        return quat_to_rot(self.x[XQR])

    @property
    def yaw_WN(self) -> float:
        """Global yaw (rad) of the current node as chained from node 0's (consider states only)."""
        return self._yaw_WN

    @property
    def d_node(self) -> float | None:
        """Global down of the current node's origin (floor at 0), None before it is known."""
        return float(self.x[XD]) if self._d_known else None

    @property
    def time_offset(self) -> float | None:
        """The estimated camera-IMU time offset t_d (s), None when it is not a state."""
        self.flush()
        return float(self.x[self.L.xtd]) if self.L.td else None

    def _default_P0(self) -> np.ndarray:
        """Diagonal initial covariance of the configured deviations; node 0's keyframe clone is
        completed at the first sample (:meth:`_clone_initial_attitude`), when the initial attitude
        is known."""
        c, L = self.cfg, self.L
        d = [c.init_std_pos] * 3 + [c.init_std_att] * 3 + [c.init_std_vel] * 3 + \
            [c.init_std_gyro_bias] * 3 + [c.init_std_accel_bias] * 2
        if L.ext:
            d += [c.init_std_calib_rot] * 3 + [c.init_std_calib_pos] * 3
        if L.baz:
            d += [c.init_std_accel_bias_z]
        if L.td:
            d += [c.init_std_time_offset]
        P = np.diag(np.square(d))
        P = np.pad(P, (0, self.n - len(d)))  # (consider states: node 0's pose is known, no edge yet)
        if L.clone:
            P[L.eclone + 3, L.eclone + 3] = 1e-12  # node 0's down: given (d_node0) or set by the first sonar range
        return P

    def _clone_initial_attitude(self) -> None:
        """Node 0's R_NBr is the initial estimate's roll and pitch, so its clone error is the reset
        attitude error of the initial one: ``dth_r = N_th(x0) dth`` (shared/MODEL.md Part II), i.e.
        ``P[r, r] = N_th P[th, th] N_th^T``, ``P[th, r] = P[th, th] N_th^T``."""
        L, P = self.L, self.P
        if not L.clone:
            return
        Nth = reset.reset_jacobian_model(self.x, L.n_model)[3:6, 3:6]
        c = L.eclone
        Patt = P[3:6, 3:6].copy()
        P[3:6, c:c + 3] = Patt @ Nth.T
        P[c:c + 3, 3:6] = Nth @ Patt
        P[c:c + 3, c:c + 3] = Nth @ Patt @ Nth.T

    def _warn(self, key: str, msg: str) -> None:
        self.counts[key] += 1
        if self.counts[key] == 1:
            log.warning("%s (further cases are only counted under %r)", msg, key)

    @property
    def t(self) -> float:
        """Time of the newest IMU sample (the state's time after :meth:`flush`)."""
        return self.hist.t_of(self.hist.k) if self.hist.k >= 0 else math.nan

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """``(x, P)`` at :attr:`t` (copies)."""
        self.flush()
        return self.x.copy(), self.P.copy()

    @property
    def horizon_s(self) -> float:
        """How far (s) a measurement may be stamped ahead of :attr:`t` before it is dropped."""
        return self._bridge_s

    @property
    def initialised(self) -> bool:
        return self.hist.k >= 0

    def pop_edges(self) -> list[Edge]:
        e, self._edges = self._edges, []
        return e

    def global_position_cov(self, P: np.ndarray, node_yaw: float, p_NB) -> np.ndarray | None:
        """3x3 covariance of the chained global position ``p_WN + Rz(psi_N) p_NB`` from a full
        covariance ``P`` (with the global consider states), or None without them."""
        if not self.L.glob:
            return None
        J_node, J_rel = pose4.compose_jacobians([0.0, 0.0, 0.0, node_yaw], [*np.asarray(p_NB, float), 0.0])
        A = np.zeros((3, self.n))
        A[:, self.L.eglob:self.L.eglob + 4] = J_node[:3]
        A[:, 0:3] = J_rel[:3, :3]
        return A @ P @ A.T

    def set_goal(self, goal_id: int, position_N, yaw: float = 0.0) -> None:
        """Hold a goal in current-node coordinates (re-expressed at every new node)."""
        self.goals[goal_id] = (np.asarray(position_N, float).reshape(3), float(yaw))

    def filter_state(self) -> FilterState:
        self.flush()
        x = self.x
        kw = {}
        if self.cfg.use_extrinsics:
            kw = dict(q_BC_xyzw=x[XQC].tolist(), p_BC=x[XPC].tolist())
        nm = self.n_model
        return FilterState(t=self.t, node=self.node, p_NB=x[XP].tolist(), q_NB_xyzw=x[XQ].tolist(),
                           v_B=x[XV].tolist(), b_g=x[XBG].tolist(), b_a=x[XBA].tolist(),
                           P=self.P[:nm, :nm].ravel().tolist(), **kw)

    def _check_spd(self) -> None:
        """Keep P symmetric positive definite; repair (eigenvalue floor) if round-off broke it."""
        if self._vo_fast is not None and fast.symmetrize_check_pd(self.P):  # compiled twin of the test
            return
        P = 0.5 * (self.P + self.P.T)
        try:
            # exact zeros are legitimate (dp right after a reset): test with a negligible jitter
            np.linalg.cholesky(P + self._eye * (1e-15 * max(1.0, float(P.diagonal().max()))))
            self.P[:] = P
            return
        except np.linalg.LinAlgError:
            pass
        w, V = np.linalg.eigh(P)
        floor = 1e-12 * max(1.0, float(np.max(np.abs(w))))
        self.P[:] = (V * np.maximum(w, floor)) @ V.T
        self._warn("cov_repaired", "filter covariance lost positive definiteness; repaired")

    # ------------------------------------------------------------------ inputs
    def on_imu(self, s: ImuSample) -> None:
        g, a = s.gyro, s.accel
        if not math.isfinite(s.t + g[0] + g[1] + g[2] + a[0] + a[1] + a[2]):  # NaN/inf propagate through a sum
            self._warn("imu_nonfinite", f"IMU sample at t={s.t:.6f} has NaN/inf values; dropped")
            return
        if self._held is not None:
            self._on_imu_held(s)
            return
        if self.hist.k < 0:  # the first sample starts the clock
            self._accept_imu(s)
            return
        t, t_prev = s.t, self._t_last
        if not t > t_prev:
            self._warn("imu_time_not_increasing",
                       f"IMU time {t:.6f} not after the previous {t_prev:.6f}; sample dropped")
            return
        if t - t_prev > self._bridge_s:  # far ahead of the clock: confirm it first
            self._held = [s]
            return
        self._accept_imu(s)

    def _on_imu_held(self, s: ImuSample) -> None:
        """An IMU sample while jump candidates wait (see the module docstring)."""
        imu = [m for m in self._held if isinstance(m, ImuSample)]
        first, last = imu[0].t, imu[-1].t
        if last < s.t <= last + self._max_gap:  # continues the candidate clock
            self._held.append(s)
            if len(imu) + 1 > CONFIRM:
                self._release_held(adopt=True)
            return
        if s.t <= self._t_last or first <= s.t <= last:
            self._warn("imu_time_not_increasing",
                       f"IMU time {s.t:.6f} not after the previous {max(self._t_last, first):.6f}; sample dropped")
            return
        self._release_held(adopt=False)  # the candidates were not confirmed
        self.on_imu(s)

    def _hold(self, m) -> bool:
        """Keep a sonar / VO message that arrives while IMU jump candidates wait; True if held."""
        if self._held is None:
            return False
        if len(self._held) < self.hist.son_cap:
            self._held.append(m)
        else:
            self._warn("held_overflow", "too many messages while an IMU time jump waits for confirmation; dropped")
        return True

    def _release_held(self, adopt: bool) -> None:
        held, self._held = self._held, None
        first = True
        for m in held:
            if not isinstance(m, ImuSample):
                (self.on_sonar if isinstance(m, SonarSample) else self.on_vo)(m)
            elif not adopt:
                self._warn("imu_time_outlier", f"IMU time {m.t:.6f} jumps {m.t - self._t_last:.6g} s from the "
                           "stream's clock and the next samples do not follow it; dropped")
            elif first:
                self._restart(m)
            else:
                self.on_imu(m)
            first = first and not isinstance(m, ImuSample)

    def _restart(self, s: ImuSample) -> None:
        """Restart the propagation at ``s`` after a confirmed gap longer than ``bridge_s``: nothing
        is known of the motion in the gap, so the state stays as it was at the last sample before
        it and the covariance grows (shared/MODEL.md "Time stamps and gaps"; T the gap, S =
        RESTART_SPEED, W = RESTART_YAW_RATE): position ``min(S T, depth_max)^2 I3``, attitude
        ``R_NB^T diag(s_att^2, s_att^2, min(W T, 1)^2) R_NB`` (N-frame roll/pitch/yaw, as body-side
        errors), velocity ``S^2 I3``, biases their random walk over T capped at the initial variance
        (``s_*``: ``[filter] init_std_*``). Sonar and VO inside the gap are dropped, and no replay
        reaches back across it."""
        self.flush()
        h, c = self.hist, self.cfg
        gap = s.t - self._t_last
        self._warn("imu_gap_restart", f"IMU gap of {gap:.6g} s at t={s.t:.3f} (longer than {self._bridge_s:g} s): "
                   "propagation restarted with inflated covariance")
        keep = [v for v in self._pending_vo if v.t_a > s.t]
        for v in self._pending_vo[:len(self._pending_vo) - len(keep)]:
            self._warn("vo_in_imu_gap", f"VO result at t={v.vo.t_img:.6f} inside an IMU gap; dropped")
        self._pending_vo = keep
        from shared.geometry import quat_to_rot

        infl = np.zeros((self.n, self.n))
        infl[0:3, 0:3] = np.eye(3) * min(RESTART_SPEED * gap, self.vehicle.camera.depth_max) ** 2
        R_NB = quat_to_rot(self.x[XQ])  # dth is body-side: cov = R_NB^T diag(N-frame variances) R_NB
        infl[3:6, 3:6] = R_NB.T @ np.diag([c.init_std_att ** 2, c.init_std_att ** 2,
                                           min(RESTART_YAW_RATE * gap, 1.0) ** 2]) @ R_NB
        infl[6:9, 6:9] = np.eye(3) * RESTART_SPEED ** 2
        infl[9:12, 9:12] = np.eye(3) * min(self.p.Q_diag[9] * gap, c.init_std_gyro_bias ** 2)
        infl[12:14, 12:14] = np.eye(2) * min(self.p.Q_diag[12] * gap, c.init_std_accel_bias ** 2)
        if self.L.baz:
            e = self.L.ebaz
            infl[e, e] = min(self.p.Q_diag[e] * gap, c.init_std_accel_bias_z ** 2)
        self.P += infl
        self._check_spd()
        k = h.k + 1
        b = k % h.cap
        g, a = s.gyro, s.accel
        h.imu_t[b] = s.t
        h.imu_u[b] = (g[0], g[1], g[2], a[0], a[1], a[2])
        if self._p_BM is not None:
            self._refer_to_drag_centre(b, None)  # nothing is known of w' across the gap
        h.acc_status[b] = fast.SKIPPED
        self.accel_counts[fast.SKIPPED] += 1
        first = self._pending_son
        cnt = 0
        while first + cnt < h.son_n and h.son_t[(first + cnt) % h.son_cap] <= s.t:
            h.son_status[(first + cnt) % h.son_cap] = fast.SKIPPED
            self._warn("sonar_in_imu_gap", f"sonar sample inside an IMU gap (t={s.t - gap:.3f}..{s.t:.3f}); dropped")
            cnt += 1
        self.sonar_counts[fast.SKIPPED] += cnt
        h.son_first[b], h.son_count[b] = first, cnt
        self._pending_son = first + cnt
        h.snap_x[b], h.snap_P[b] = self.x, self.P
        h.k = self._done = self._restart_k = k
        self._t_last = s.t
        h.forget_vo_before(k + 1)
        self._emit(k, k)

    def _accept_imu(self, s: ImuSample) -> None:
        """Store an IMU sample that continues the clock (or the first one) as interval k (the
        per-sample path: Python item stores through the history's memoryviews)."""
        g, a = s.gyro, s.accel
        h = self.hist
        if h.k < 0:
            self._initialise(s)
            return
        t = s.t
        if t - self._t_last > self._max_gap:
            self._warn("imu_gap_bridged", f"IMU gap of {t - self._t_last:.3f} s at t={t:.3f} bridged")
        k = h.k + 1
        b = k % h.cap
        h.imu_t_mv[b] = t
        u, o = h.imu_u_mv, 6 * b
        u[o] = g[0]; u[o + 1] = g[1]; u[o + 2] = g[2]; u[o + 3] = a[0]; u[o + 4] = a[1]; u[o + 5] = a[2]
        h.acc_status_mv[b] = 0  # fast.PENDING
        if self._p_BM is not None:
            self._refer_to_drag_centre(b, (k - 1) % h.cap)
        first = self._pending_son
        cnt = 0
        n_son = h.son_n
        if first < n_son:
            son_t, son_cap = h.son_t_mv, h.son_cap
            while first + cnt < n_son and son_t[(first + cnt) % son_cap] <= t:
                cnt += 1
            self._pending_son = first + cnt
        h.son_first_mv[b] = first
        h.son_count_mv[b] = cnt
        self._t_last = t
        h.k = k
        if self._pending_vo and self._pending_vo[0].t_a <= t:
            self.flush(k - 1)
            due = []
            while self._pending_vo and self._pending_vo[0].t_a <= t:  # all results inside this interval
                due.append(self._pending_vo.pop(0))
            self._process_vo_interval(k, due)
            self._emit(k, k)
            self._done = k
        elif k - self._done >= h.cap // 2:
            self.flush()
        if not k & 63 and h.vo_interval:
            h.forget_vo_before(h.oldest_restorable())

    def flush(self, upto: int | None = None) -> None:
        """Process every stored IMU interval not yet processed (up to ``upto``). Inputs are
        processed lazily, in one compiled call per batch; reading the state flushes first."""
        h = self.hist
        k1 = h.k if upto is None else upto
        if k1 <= self._done:
            return
        k0 = self._done + 1
        self._process_range(k0, k1)
        self._done = k1
        self._emit(k0, k1)
        self._since_check += k1 - k0 + 1
        if self._since_check >= 100:
            self._since_check = 0
            self._check_spd()
            h.snap_P[h.slot(k1)] = self.P

    def _emit(self, k0: int, k1: int) -> None:
        """Record the real-time outputs of intervals k0..k1 (first processing only)."""
        if self.recorder is None:
            return
        h = self.hist
        for k in range(k0, k1 + 1):
            b = h.slot(k)
            self.recorder.state(h.imu_t[b], self.node, h.snap_x[b], h.snap_P[b])

    def _initialise(self, s: ImuSample) -> None:
        h = self.hist
        if self._x0 is not None:
            self.x = self._x0.copy()
        else:
            ax, ay, az = s.accel
            roll = math.atan2(-ay, -az)
            pitch = math.atan2(ax, math.hypot(ay, az))
            ext = {}
            if self.cfg.use_extrinsics:
                ext = dict(q_BC_xyzw=self.vehicle.camera.q_BC_xyzw, p_BC=self.vehicle.camera.p_BC)
            self.x = self._complete_x0(make_state(q_NB_xyzw=quat_from_euler_zyx(roll, pitch, 0.0), **ext))
        r, p, _ = euler_zyx_from_quat(self.x[XQ])
        self.x[XQR] = quat_from_euler_zyx(r, p, 0.0)  # node 0's R_NBr: the initial roll/pitch
        self.x[XD] = self._d0
        if self._P0_default:
            self._clone_initial_attitude()
        h.k = 0
        self._done = 0
        self._t_last = s.t
        h.imu_t[0] = s.t
        h.imu_u[0, 0:3] = s.gyro
        h.imu_u[0, 3:6] = s.accel
        if self._p_BM is not None:
            self._refer_to_drag_centre(0, None)
        h.snap_x[0], h.snap_P[0] = self.x, self.P
        h.son_first[0] = h.son_count[0] = 0
        self._emit(0, 0)
        self._add_node(NodeInfo(0, float(s.t), float(r), float(p)))
        # Samples that arrived before the first IMU sample are dropped with a count.
        if h.son_n:
            self._warn("sonar_late", "sonar samples before the first IMU sample dropped")
            self._pending_son = h.son_n

    def on_sonar(self, s: SonarSample) -> None:
        h = self.hist
        if not math.isfinite(s.range + s.t):
            self._warn("sonar_nonfinite", f"sonar range at t={s.t:.6f} is NaN/inf; dropped")
            return
        if self._hold(s):
            return
        if self.initialised and s.t > self.t + self._bridge_s:
            self._warn("sonar_future", f"sonar time {s.t:.6f} is {s.t - self.t:.6g} s ahead of the IMU clock; dropped")
            return
        sc = self.vehicle.sonar
        if not sc.min_range <= s.range <= sc.max_range:
            self._warn("sonar_out_of_range", f"sonar range {s.range:.3f} m outside "
                       f"[{sc.min_range}, {sc.max_range}]; dropped")
            return
        if s.t < self._last_son_t:
            self._warn("sonar_out_of_order", f"sonar time {s.t:.6f} before the previous one; dropped")
            return
        if self.d_node is None:
            if not self.initialised:
                return
            # node 0's origin height from the first range (flat floor at global down 0)
            from shared.geometry import quat_to_rot

            self.flush()
            d = -(s.range * quat_to_rot(self.x[XQ])[2, 2]) - float(self.x[XP][2])
            self._d_known = True
            h.snap_x[:, XD] = d  # every held snapshot (replays restore them)
            self.x[XD] = d
            if self.L.clone:
                nd = self.L.eclone + 3
                h.snap_P[:, nd, nd] = self.P[nd, nd] = self.vehicle.sonar.noise_std ** 2
            self._last_son_t = s.t
            return
        t_cur = self.t if self.initialised else -math.inf
        late = self.initialised and s.t <= t_cur
        if late and (t_cur - s.t > 1e-6 or self._pending_son < h.son_n):
            self._warn("sonar_late", f"sonar sample at t={s.t:.6f} older than the filter time; dropped")
            return
        if h.son_n - self._oldest_needed_sonar() >= h.son_cap:
            self._warn("sonar_overflow", "sonar buffer full (no IMU samples?); sample dropped")
            return
        j = h.son_n % h.son_cap
        h.son_t[j] = t_cur if late else s.t
        h.son_z[j] = s.range
        h.son_status[j] = fast.PENDING
        h.son_n += 1
        self._last_son_t = s.t
        if late:
            self.flush()
            # at the current time (after sample k's accelerometer update): the same order a replay uses
            b = h.slot(h.k)
            h.son_count[b] += 1
            self._pending_son = h.son_n
            st = self.ops.sonar(self.x, self.P, s.range) if self.cfg.use_sonar else fast.SKIPPED
            h.son_status[j] = st
            self.sonar_counts[st] += 1
            h.snap_x[b], h.snap_P[b] = self.x, self.P

    def _oldest_needed_sonar(self) -> int:
        h = self.hist
        if h.k < 0:
            return 0
        return int(h.son_first[h.slot(max(h.oldest_restorable() - 1, 0))])

    def on_vo(self, vo: VoMeasurement) -> None:
        if not math.isfinite(vo.t_img):
            self._warn("vo_nonfinite", "VO result with a non-finite time; dropped")
            return
        if vo.T_CrC is not None:
            T = np.asarray(vo.T_CrC, float)
            C = np.asarray(vo.cov, float) if vo.cov is not None else None
            if T.shape != (4, 4) or C is None or C.shape != (6, 6) or not (np.all(np.isfinite(T)) and np.all(np.isfinite(C))):
                self._warn("vo_nonfinite", f"VO result at t={vo.t_img:.6f} has a bad pose or covariance; dropped")
                return
            try:
                np.linalg.cholesky(0.5 * (C + C.T))
            except np.linalg.LinAlgError:
                self._warn("vo_bad_covariance", f"VO covariance at t={vo.t_img:.6f} is not positive definite; dropped")
                return
            R = T[:3, :3]
            if (np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) <= 0.0
                    or np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-9):
                self._warn("vo_bad_pose", f"VO pose at t={vo.t_img:.6f} is not a rigid transform (rotation not "
                           "orthonormal, a reflection, or a last row other than 0 0 0 1); dropped")
                return
        if self._hold(vo):
            return
        if self.initialised and vo.t_img > self.t + self._bridge_s:
            self._warn("vo_future", f"VO result at t={vo.t_img:.6f} is {vo.t_img - self.t:.6g} s ahead of the IMU "
                       "clock; dropped")
            return
        if vo.node != self.node:
            self._warn("vo_wrong_node", f"VO result against node {vo.node}, filter is in node {self.node}; dropped")
            return
        if vo.t_img <= self._last_vo_t:
            self._warn("vo_out_of_order", f"VO result at t={vo.t_img:.6f} not after the previous one; dropped")
            return
        if not self.initialised:
            self._warn("vo_too_old", "VO result before the first IMU sample; dropped")
            return
        h = self.hist
        self.flush()
        t_a = vo.t_img
        if self.L.td:  # the image's IMU time by the current offset estimate, kept in image order
            t_a = max(vo.t_img + float(self.x[self.L.xtd]), self._last_t_a)
        av = _AppliedVo(vo, t_a)
        if t_a > self.t:
            self._last_vo_t, self._last_t_a = vo.t_img, t_a
            self._pending_vo.append(av)
            return
        k0 = h.interval_of(t_a)
        if k0 is not None and k0 <= self._restart_k:
            self._warn("vo_in_imu_gap", f"VO result for t={vo.t_img:.6f} is before an IMU gap the filter "
                       "restarted after; dropped")
            return
        if k0 is None and self._restart_k < 0 and h.oldest_restorable() == 1 and t_a <= h.imu_t[0] + 1e-9 and (
                abs(t_a - h.imu_t[0]) <= 1e-9 or (self.L.td and vo.t_img > h.imu_t[0])):
            # an image taken at the first IMU sample: apply it to the initial state (with the time
            # offset, also an image stamped after the start whose estimated IMU time is before it)
            self._last_vo_t, self._last_t_a = vo.t_img, t_a
            self.counts["vo_replayed"] += 1
            self.x[:], self.P[:] = h.snap_x[0], h.snap_P[0]
            h.vo_interval[0] = [av]
            self._apply_vo(av, self._body_rate(0, t_a))
            h.snap_x[0], h.snap_P[0] = self.x, self.P
            if h.k >= 1:
                self._process_range(1, h.k)
            return
        if k0 is None:
            self._warn("vo_too_old", f"VO result for t={vo.t_img:.6f} is older than the history "
                       f"({self.cfg.history_s} s); dropped")
            return
        self._last_vo_t, self._last_t_a = vo.t_img, t_a
        self.counts["vo_replayed"] += 1
        k_now = h.k
        if k0 in h.vo_interval and k0 in self._vo_snap:
            # an earlier result in the same interval: resume from the state right after it
            self.counts["vo_shared_interval"] += 1
            t_prev, xs, Ps = self._vo_snap[k0]
            self.x[:], self.P[:] = xs, Ps
            h.vo_interval[k0].append(av)
            self._process_interval_py(k0, h.vo_interval[k0], resume_t=t_prev, skip=len(h.vo_interval[k0]) - 1)
            self._after_vo_interval(k0)
        else:
            b = h.slot(k0 - 1)
            self.x[:] = h.snap_x[b]
            self.P[:] = h.snap_P[b]
            self._process_vo_interval(k0, [av])
        if k0 < k_now:
            self._process_range(k0 + 1, k_now)

    # ------------------------------------------------------------------ processing
    def _process_range(self, k0: int, k1: int) -> None:
        h = self.hist
        prm = self.prm
        if not self._d_known:
            prm = prm.copy()
            prm[fast.USESON] = 0.0
        if isinstance(self.ops, _FastOps):
            fast.process_intervals(k0, k1, self.x, self.P, h.imu_t, h.imu_u, h.cap, h.son_t, h.son_z,
                                   h.son_first, h.son_count, h.son_status, h.son_cap, h.acc_status,
                                   h.snap_x, h.snap_P, self.sonar_counts, self.accel_counts, prm,
                                   self.ops.Qd, self.ops.Gd)
        else:
            for k in range(k0, k1 + 1):
                self._process_interval_py(k, None)

    def _process_vo_interval(self, k: int, vos: list[_AppliedVo]) -> None:
        self.hist.vo_interval[k] = list(vos)
        if len(vos) > 1:
            self.counts["vo_shared_interval"] += len(vos) - 1
        self._process_interval_py(k, vos)
        self._after_vo_interval(k)

    def _after_vo_interval(self, k: int) -> None:
        self._check_spd()
        h = self.hist
        h.snap_P[h.slot(k)] = self.P
        if len(self._vo_snap) > 64:  # only intervals still in the history can be resumed
            lo = h.oldest_restorable()
            for kk in [kk for kk in self._vo_snap if kk < lo]:
                del self._vo_snap[kk]

    def _body_rate(self, k: int, t: float) -> np.ndarray:
        """Body angular rate ``w_m - b^_g`` (rad/s) at time t inside interval k (input interpolated)."""
        h = self.hist
        b = h.slot(k)
        if k <= 0:
            w = h.imu_u[b, :3]
        else:
            a = h.slot(k - 1)
            ta, tb = h.imu_t[a], h.imu_t[b]
            s = 0.0 if tb <= ta else min(max((t - ta) / (tb - ta), 0.0), 1.0)
            w = h.imu_u[a, :3] + s * (h.imu_u[b, :3] - h.imu_u[a, :3])
        return np.asarray(w, float) - self.x[XBG]

    def _drag_centre_correction(self, b: int, prev: int | None, p_BM: np.ndarray) -> np.ndarray:
        """The lateral accelerometer's correction to the drag centre of history slot ``b``
        (``[filter] drag_p_BM``, :func:`measurements.drag_lever_correction`): ``w`` the measured
        rate, ``w'`` the backward difference to slot ``prev`` (0 without one or across a gap longer
        than ``max_imu_gap_s``)."""
        h = self.hist
        w = h.imu_u[b, :3]
        wdot = np.zeros(3)
        if prev is not None:
            dt = h.imu_t[b] - h.imu_t[prev]
            if 0.0 < dt <= self.cfg.max_imu_gap_s:
                wdot = (w - h.imu_u[prev, :3]) / dt
        return measurements.drag_lever_correction(w, wdot, p_BM, self.p.mu_over_m)

    def _refer_to_drag_centre(self, b: int, prev: int | None) -> None:
        """Refer the stored lateral accelerometer of slot ``b`` to the drag centre: every later use
        of the sample (decimated means, replays, both kernels) reads the corrected value."""
        self.hist.imu_u[b, 3:5] += self._drag_centre_correction(b, prev, self._p_BM)

    def _accel_xy(self, k: int) -> tuple[float, float] | None:
        """The drag measurement of interval k: sample k's lateral accelerometer, or with
        ``drag_decimation = m`` the mean of samples k-m+1..k when k % m == 0 (None otherwise)."""
        h, m = self.hist, self.cfg.drag_decimation
        if m <= 1:
            b = h.slot(k)
            if self._p_BM_update is None:
                return float(h.imu_u[b, 3]), float(h.imu_u[b, 4])
            # raw samples stored (the accelerometer is also an input): refer them here
            c = self._drag_centre_correction(b, h.slot(k - 1) if k > 0 else None, self._p_BM_update)
            return float(h.imu_u[b, 3] + c[0]), float(h.imu_u[b, 4] + c[1])
        if k % m or k < m - 1:
            return None
        idx = [h.slot(k - i) for i in range(m)]
        zx, zy = float(np.mean(h.imu_u[idx, 3])), float(np.mean(h.imu_u[idx, 4]))
        if self._p_BM_update is not None:
            c = np.mean([self._drag_centre_correction(h.slot(k - i), h.slot(k - i - 1) if k - i > 0 else None,
                                                      self._p_BM_update) for i in range(m)], axis=0)
            zx, zy = zx + float(c[0]), zy + float(c[1])
        return zx, zy

    def _process_interval_py(self, k: int, vos: list[_AppliedVo] | None, resume_t: float | None = None,
                             skip: int = 0) -> None:
        """Python twin of fast.process_intervals for one interval, with VO results ``vos`` (each at
        its ``t_a``). ``resume_t``: the state is the one right after the ``skip``-th VO result of the
        interval (at ``resume_t``); the events up to and including it are not repeated."""
        h, x, P, ops = self.hist, self.x, self.P, self.ops
        a, b = h.slot(k - 1), h.slot(k)
        ta, tb = h.imu_t[a], h.imu_t[b]
        if self.cfg.accel_xy_input:  # u = [w_m, a_z, a_x, a_y] (dynamics.Params.accel_xy_input)
            ua = h.imu_u[a, [0, 1, 2, 5, 3, 4]]
            ub = h.imu_u[b, [0, 1, 2, 5, 3, 4]]
        else:
            ua = np.array([*h.imu_u[a, :3], h.imu_u[a, 5]])
            ub = np.array([*h.imu_u[b, :3], h.imu_u[b, 5]])
        events = [(h.son_t[j % h.son_cap], 0, j % h.son_cap)
                  for j in range(h.son_first[b], h.son_first[b] + h.son_count[b])]
        for i, av in enumerate(vos or []):
            events.append((av.t_a, 1, i))
        # ties: sonar before VO inside the interval; at t_k itself the VO goes first, as on time
        # (a result there arrived before sample k; a sonar stamped t_k arrives after it)
        events.sort(key=lambda e: (e[0], e[1] if e[0] < tb else -e[1], e[2]))
        if resume_t is not None:  # drop what came before, and the VO result we resume after
            cut = next(i for i, e in enumerate(events) if e[1] == 1 and e[2] == skip - 1)
            events = events[cut + 1:]
        events.append((tb, 2, -1))  # sentinel: the end of the interval
        t = ta if resume_t is None else resume_t
        done_accel = resume_t is not None and resume_t >= tb and h.acc_status[b] != fast.PENDING
        for ts, kind, s in events:
            if ts >= tb and not done_accel:
                ops.propagate(x, P, t, tb, ta, ua, tb, ub)
                t = tb
                st = fast.SKIPPED
                if self.cfg.use_accel_drag:
                    a_xy = self._accel_xy(k)
                    if a_xy is not None:
                        st = ops.accel(x, P, a_xy[0], a_xy[1])
                if h.acc_status[b] != fast.PENDING:
                    self.accel_counts[h.acc_status[b]] -= 1
                h.acc_status[b] = st
                self.accel_counts[st] += 1
                done_accel = True
            if kind == 2:
                break
            ops.propagate(x, P, t, ts, ta, ua, tb, ub)
            t = max(t, ts)
            if kind == 0:
                st = fast.SKIPPED
                if self.cfg.use_sonar and self._d_known:
                    st = ops.sonar(x, P, h.son_z[s])
                if h.son_status[s] != fast.PENDING:
                    self.sonar_counts[h.son_status[s]] -= 1
                h.son_status[s] = st
                self.sonar_counts[st] += 1
            else:
                self._apply_vo(vos[s], self._body_rate(k, ts))
                self._vo_snap[k] = (t, x.copy(), P.copy())
        h.snap_x[b], h.snap_P[b] = x, P

    def _vo_cov(self, cov) -> np.ndarray:
        """The VO covariance as the filter uses it (``vo_cov_scale``, ``vo_cov_floor_*``)."""
        c = self.cfg
        C = np.asarray(cov, float) * c.vo_cov_scale
        if c.vo_cov_floor_rad > 0 or c.vo_cov_floor_m > 0:
            C = C + np.diag([c.vo_cov_floor_rad ** 2] * 3 + [c.vo_cov_floor_m ** 2] * 3)
        return C

    def _keyframe_error_split(self, C: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The keyframe-image VO error (``[filter] vo_keyframe_error``, shared/MODEL.md
        "Keyframe-image VO error"): of the VO covariance ``C`` the share ``rho`` is the keyframe
        image's. Returns ``(R, G)``: the independent part ``R = (1 - rho) C`` for the update and
        the Jacobian ``G`` on ``db_K`` (None: I6, the "constant" model; "scaled":
        ``sqrt(rho) C^(1/2)``, symmetric square root). At the first estimate against the keyframe
        (flag ``x[xkf + 6]`` = 0) it first sets ``b^_K = 0``, ``P[db_K] = rho C`` ("constant") or
        ``I6`` ("scaled", ``b_K`` standardised), with zero cross-covariance (exact: ``b_K`` is
        independent of every other state until its first use), and the flag. The flag lives in
        the state, so snapshots and replays see the same first estimate (replays run the same
        results in the same order). The initialisation is kept when the update is gated: it is
        the keyframe's prior, not a measurement."""
        x, P, L = self.x, self.P, self.L
        rho = self.cfg.vo_keyframe_share
        scaled = self.cfg.vo_keyframe_error_model == "scaled"
        k = L.xkf
        Cs = 0.5 * (C + C.T)
        if x[k + 6] == 0.0:
            e = slice(L.ekf, L.ekf + 6)
            P[e, :] = 0.0
            P[:, e] = 0.0
            P[e, e] = np.eye(6) if scaled else rho * Cs
            x[k:k + 6] = 0.0
            x[k + 6] = 1.0
        G = None
        if scaled:
            w, V = np.linalg.eigh(Cs)
            G = (V * np.sqrt(rho * np.maximum(w, 0.0))) @ V.T
        return (1.0 - rho) * C, G

    def _time_offset_bilinear_cov(self) -> np.ndarray:
        """The covariance of the VO model's neglected second-order term in the time offset:
        ``dt_d Ad(T_CB) dxi`` with ``dxi = [-db_g; dv]`` (the body twist's error), whose first-order
        Jacobian ``Ad(T_CB) xi^`` is taken at the ESTIMATED twist. For independent ``dt_d`` and
        ``dxi`` the product's covariance is ``P_tt Ad(T_CB) P_xixi Ad(T_CB)^T`` (shared/MODEL.md
        "Time offset: the bilinear term"). Large while the velocity is unknown (at rest after the
        start the offset is not observable, yet the Jacobian at the estimated velocity says it is),
        it vanishes as the velocity and the gyro bias converge."""
        x, P, L = self.x, self.P, self.L
        e = L.etd
        Pxi = np.zeros((6, 6))
        Pxi[:3, :3] = P[EBG, EBG]
        Pxi[3:, 3:] = P[EV, EV]
        Pxi[:3, 3:] = -P[EBG, EV]
        Pxi[3:, :3] = -P[EV, EBG]
        T_BC = se3(quat_to_rot(x[XQC]), x[XPC]) if L.ext else self.T_BC
        Ad = se3_adjoint(se3_inv(T_BC))
        C = float(P[e, e]) * (Ad @ Pxi @ Ad.T)
        return 0.5 * (C + C.T)

    def _extrinsic_bilinear_cov(self, w_B: np.ndarray, shift: float) -> np.ndarray:
        """The covariance of the VO model's neglected second-order term in the extrinsics: the
        first-order Jacobian on ``xi_c = [dth_c; R_BC^T dp_c]``, ``I - Ad(T^_CrC^-1)``, is taken at
        the ESTIMATED relative pose; with the true one ``T^ Exp(e)`` (``e = H_b dx``, the first-order
        relative-pose error from every non-extrinsic state) the residual gains ``ad(e) B xi_c``,
        ``B = (I + Ad(T^_CrC^-1)) / 2`` (half from the Jacobian, half from the BCH product). For
        jointly Gaussian ``e`` and ``y = B xi_c`` (Isserlis) its covariance is
        ``sum c_iab c_jcd (P_ee[a,c] P_yy[b,d] + P_ey[a,d] P_ey[c,b])``, ``c_iab = ad(u_a)[i,b]``
        (shared/MODEL.md "Extrinsics: the bilinear term"). The Jacobian does not depend on the
        measurement, so neither does the term."""
        x, P, L = self.x, self.P, self.L
        T_hat, T_BC, Hb = measurements.vo_jacobian(x, self.T_BC, L, w_B, shift)
        B = 0.5 * (np.eye(6) + se3_adjoint(se3_inv(T_hat)))
        J = np.zeros((6, L.n))  # y = B xi_c = B [dth_c; R_BC^T dp_c]
        J[:, ETHC] = B[:, 0:3]
        J[:, EPC] = B[:, 3:6] @ T_BC[:3, :3].T
        Hb[:, ETHC] = 0.0  # e: every non-extrinsic column (vo_jacobian has no keyframe-image ones)
        Hb[:, EPC] = 0.0
        Pee, Pyy, Pey = Hb @ P @ Hb.T, J @ P @ J.T, Hb @ P @ J.T
        c = _AD_BASIS
        C = (np.einsum("iab,jcd,ac,bd->ij", c, c, Pee, Pyy, optimize=True)
             + np.einsum("iab,jcd,ad,cb->ij", c, c, Pey, Pey, optimize=True))
        return 0.5 * (C + C.T)

    def _apply_vo(self, av: _AppliedVo, w_B: np.ndarray) -> None:
        x, P, L = self.x, self.P, self.L
        vo = av.vo
        shift = float(x[L.xtd]) - av.tau if L.td else 0.0  # t_d^ now minus t_d^ when it arrived
        R_vo = G_kf = None
        if vo.T_CrC is not None:
            R_vo = self._vo_cov(vo.cov)
            if L.kf_error:  # the keyframe image's share is of the image noise only
                R_vo, G_kf = self._keyframe_error_split(R_vo)
            # the second-order terms come from the state's errors, not the images: independent part
            if L.td and self.cfg.time_offset_second_order:
                R_vo = R_vo + self._time_offset_bilinear_cov()
            if L.ext and self.cfg.extrinsics_second_order:
                R_vo = R_vo + self._extrinsic_bilinear_cov(w_B, shift)
        if vo.T_CrC is not None and self._vo_fast is not None:  # the numba twin of the branch below
            out = self._vo_out
            if L.kf_error:  # (full mode only)
                m = fast.vo_update_kf(x, P, np.ascontiguousarray(vo.T_CrC, float), np.ascontiguousarray(R_vo),
                                      fast._EYE6 if G_kf is None else np.ascontiguousarray(G_kf), self._vo_fast,
                                      np.ascontiguousarray(w_B, float), shift, self._vo_gates[0], self.prm, out)
            else:
                m = fast.vo_update(x, P, np.ascontiguousarray(vo.T_CrC, float), np.ascontiguousarray(R_vo),
                                   self._vo_fast, np.ascontiguousarray(w_B, float), shift,
                                   self.cfg.vo_mode == "split", self._vo_gates[0], self._vo_gates[-1], self.prm, out)
            for i in range(m):
                self.last_vo_d2 = d2 = float(out[2 * i + 1])
                if out[2 * i]:
                    self.counts["vo_accepted"] += 1
                else:
                    self._warn("vo_gated", f"VO result at t={vo.t_img:.6f} failed the Mahalanobis gate (d2={d2:.1f})")
        elif vo.T_CrC is not None:
            mode = self.cfg.vo_mode
            args = (x, np.asarray(vo.T_CrC, float), R_vo, self.T_BC, L, w_B, shift)
            parts = [measurements.vo_full(*args, G_kf=G_kf)] if mode == "full" else measurements.vo_split(*args)
            gates = self._vo_gates
            for i, gate in enumerate(gates):
                if i > 0:  # split form: the attitude model at the state after the position update
                    parts = measurements.vo_split(x, *args[1:])
                r, H, R = parts[i]
                xn, Pn, ok, d2 = update.kalman_update(x, P, r, H, R, gate, L)
                self.last_vo_d2 = d2
                if ok:
                    x[:], P[:] = xn, Pn
                    self.counts["vo_accepted"] += 1
                else:
                    self._warn("vo_gated", f"VO result at t={vo.t_img:.6f} failed the Mahalanobis gate (d2={d2:.1f})")
        if vo.new_keyframe:
            self._new_keyframe(vo.t_img, w_B)

    def _new_keyframe(self, t_img: float, w_B: np.ndarray) -> None:
        x, P, L = self.x, self.P, self.L
        trans, yaw, C = reset.edge_from_state(x, P, L, w_B)
        X = reset.edge_cross_covariance(x, P, L, w_B) if self.node > 0 else None
        self._edges.append(Edge(from_node=self.node, to_node=self.node + 1, t=float(t_img),
                                translation=trans.tolist(), yaw=yaw, covariance=C.ravel().tolist(),
                                cross_covariance=[] if X is None else X.ravel().tolist()))
        xn, Pn = reset.reset(x, P, L, self._yaw_WN, w_B)
        x[:], P[:] = xn, Pn
        self._yaw_WN += yaw
        for gid, (g, gy) in list(self.goals.items()):
            self.goals[gid] = pose4.reexpress(g, gy, trans, yaw)
        self.node += 1
        r, p, _ = euler_zyx_from_quat(x[XQ])
        self._add_node(NodeInfo(self.node, float(t_img), float(r), float(p)))

    def _add_node(self, info: NodeInfo) -> None:
        self.nodes.append(info)
        if len(self.nodes) > KEEP_NODES:
            del self.nodes[: len(self.nodes) - KEEP_NODES]
        if self.recorder is not None:
            self.recorder.node(info)

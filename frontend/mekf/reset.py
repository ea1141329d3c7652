"""New keyframe (paper III.E, shared/MODEL.md "New keyframe", Part II): the edge, its cross-covariance
with the previous edge, and the reset of the relative states.

With the time-offset state (``L.td``) the new node is the body frame at the image's TRUE IMU time
``t_img + t_d`` while the reset happens at the estimated one ``t_img + t_d^``: to first order in
``dt_d = t_d - t_d^`` the keyframe body pose is ``T_NB Exp(dt_d xi)``, ``xi = [w_B; v_B]``, which
adds one column (on ``dt_d``) to the edge and reset Jacobians; ``w_B`` (rad/s, the body rate at the
reset) is needed for it.
"""

from __future__ import annotations

import numpy as np

from shared import pose4
from shared.geometry import euler_zyx_from_quat, quat_from_euler_zyx, quat_to_rot
from frontend.mekf.state import EP, ETH, XD, XP, XQ, XQR, XV, Layout

__all__ = ["edge_jacobian", "edge_from_state", "reset_jacobian", "reset_jacobian_model", "reset_state", "reset",
           "global_rows", "edge_cross_covariance"]


def _e_psi(x) -> np.ndarray:
    phi, theta, _ = euler_zyx_from_quat(x[XQ])
    return np.array([0.0, np.sin(phi) / np.cos(theta), np.cos(phi) / np.cos(theta)])


def edge_jacobian(x, L: Layout, w_B=None) -> np.ndarray:
    """J (4 x n) of ``[p_NK, yaw(R_NK)]`` (K: the new keyframe's body frame): ``I3`` on dp,
    ``e_psi = [0, s_phi/c_theta, c_phi/c_theta]`` on dth; with the time offset, ``[R_NB v_B;
    e_psi . w_B]`` on dt_d. Zero on the consider states and on the keyframe-image VO error db_K
    (marginalised at the reset: the edge is the body pose, not a measurement)."""
    J = np.zeros((4, L.n))
    J[0:3, EP] = np.eye(3)
    e = _e_psi(x)
    J[3, ETH] = e
    if L.td:
        J[0:3, L.etd] = quat_to_rot(x[XQ]) @ x[XV]
        J[3, L.etd] = e @ np.asarray(w_B, float)
    return J


def edge_from_state(x, P, L: Layout, w_B=None):
    """Edge ``j -> j+1`` = ``(translation p^_NB (3), yaw psi^ (rad), 4x4 covariance J P J^T)``."""
    J = edge_jacobian(x, L, w_B)
    C = J @ P @ J.T
    return np.array(x[XP]), float(euler_zyx_from_quat(x[XQ])[2]), 0.5 * (C + C.T)


def edge_cross_covariance(x, P, L: Layout, w_B=None) -> np.ndarray | None:
    """``E[e_j e_{j-1}^T] = J P[:, edge clone]`` (4x4): the new edge's error against the previous
    edge's, carried as Schmidt consider states since that edge was emitted (None without them)."""
    if not L.edge_clone:
        return None
    J = edge_jacobian(x, L, w_B)
    return J @ P[:, L.eedge:L.eedge + 4]


def reset_jacobian_model(x, n: int) -> np.ndarray:
    """N (n x n): identity, 0 on the dp block, on dth (Koch et al. 2020; = E^-1 diag(1,1,0) E)
    ``[[1, s t, c t], [0, c^2, -c s], [0, -c s, s^2]]`` with ``s, c`` of roll and ``t = tan(pitch)``."""
    phi, theta, _ = euler_zyx_from_quat(x[XQ])
    s, c, t = np.sin(phi), np.cos(phi), np.tan(theta)
    N = np.eye(n)
    N[EP, EP] = 0.0
    N[ETH, ETH] = [[1.0, s * t, c * t], [0.0, c * c, -c * s], [0.0, -c * s, s * s]]
    return N


def reset_jacobian(x, L: Layout, w_B=None) -> np.ndarray:
    """Reset Jacobian over the core error state (the consider rows are zero here: see
    :func:`reset`). The keyframe-image VO error ``db_K`` (``L.kf_error``) has zero rows and
    columns: the old keyframe's error is marginalised (no later measurement sees it) and the new
    one's is set at its first VO estimate. With the keyframe clone the old clone's columns are zero,
    the new clone's rows are the reset attitude error, the new node down is the old one plus p_z.
    With the time offset
    (the new node at the image's true time): ``dp+ = -R^+ v dt_d``, ``dth+ = N_th dth + (N_th - I) w dt_d``,
    ``dth_r+ = N_th (dth + w dt_d)``, ``dd+ = dd + dp_z + (R v)_z dt_d``."""
    n, nm = L.n, L.n_model
    N = np.zeros((n, n))
    N[:nm, :nm] = reset_jacobian_model(x, nm)
    if L.baz:
        N[L.ebaz, L.ebaz] = 1.0
    if L.td:
        N[L.etd, L.etd] = 1.0
    Nth = N[ETH, ETH].copy()
    if L.clone:
        c = L.eclone
        N[c:c + 3, :nm] = N[ETH, :nm]  # new R_NBr error = the reset attitude error
        N[c + 3, c + 3] = 1.0  # new node down = old node down + p_z
        N[c + 3, 2] = 1.0
    if L.td:
        w = np.asarray(w_B, float)
        R = quat_to_rot(x[XQ])
        v = x[XV]
        phi, theta, _ = euler_zyx_from_quat(x[XQ])
        R_plus = quat_to_rot(quat_from_euler_zyx(phi, theta, 0.0))
        N[EP, L.etd] = -R_plus @ v
        N[ETH, L.etd] = (Nth - np.eye(3)) @ w
        if L.clone:
            N[L.eclone:L.eclone + 3, L.etd] = Nth @ w
            N[L.eclone + 3, L.etd] = (R @ v)[2]
    return N


def reset_state(x, L: Layout | None = None) -> np.ndarray:
    """``p_NB <- 0``, ``q_NB <- q(phi, theta, 0)`` (roll and pitch kept, paper eqs 42-47);
    ``R_NBr <- q(phi, theta, 0)``, ``d_node <- d_node + p_z``; with the keyframe-image VO error
    (``L.kf_error``) ``b^_K <- 0`` and its flag 0: the new keyframe's error waits for its first VO
    estimate (the old one is marginalised: its rows of the reset Jacobian are zero)."""
    phi, theta, _ = euler_zyx_from_quat(x[XQ])
    xn = np.array(x, dtype=float)
    if L is not None and L.kf_error:
        xn[L.xkf:L.xkf + 7] = 0.0
    xn[XD] = x[XD] + x[2]  # the new node origin's global down
    xn[XP] = 0.0
    xn[XQ] = quat_from_euler_zyx(phi, theta, 0.0)
    xn[XQR] = xn[XQ]  # the new keyframe's roll and pitch (R_NBr)
    return xn


def global_rows(x, L: Layout, psi_WN: float, w_B=None) -> np.ndarray:
    """Rows (4 x n) of the reset map for the global consider states ``g = [dx, dy, dz, dyaw]`` of
    the current node in W: ``g+ = F g + G J dx``, the first-order chaining of
    ``T_WN(j+1) = T_WN(j) (+) T_N(j)N(j+1)`` (:func:`shared.pose4.compose_jacobians`: ``F = d/da``,
    ``G = d/db``), J the edge Jacobian."""
    F, G = pose4.compose_jacobians([0.0, 0.0, 0.0, psi_WN], [*np.asarray(x[XP], float), 0.0])
    rows = G @ edge_jacobian(x, L, w_B)  # zero on the consider columns
    rows[:, L.eglob:L.eglob + 4] = F
    return rows


def reset(x, P, L: Layout, psi_WN: float | None = None, w_B=None):
    """Reset at a new keyframe: returns ``(x+, P+ = N P N^T)``; x+ holds the new R_NBr and d_node.
    Consider states: the edge clone becomes the new edge's error ``J dx``; the global pose error
    gets the rows of :func:`global_rows` (``psi_WN``: the current node's global yaw)."""
    N = reset_jacobian(x, L, w_B)
    if L.edge_clone:
        N[L.eedge:L.eedge + 4, :] = edge_jacobian(x, L, w_B)
    if L.glob:
        N[L.eglob:L.eglob + 4, :] = global_rows(x, L, 0.0 if psi_WN is None else psi_WN, w_B)
    Pn = N @ P @ N.T
    return reset_state(x, L), 0.5 * (Pn + Pn.T)

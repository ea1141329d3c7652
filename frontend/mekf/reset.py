"""New keyframe (paper III.E, shared/MODEL.md "New keyframe"): the edge and the reset of the relative states."""

from __future__ import annotations

import numpy as np

from shared import pose4
from shared.geometry import euler_zyx_from_quat, quat_from_euler_zyx
from frontend.mekf.state import EP, ETH, XD, XP, XQ, XQR, model_dim

__all__ = ["edge_jacobian", "edge_from_state", "reset_jacobian", "reset_jacobian_model", "reset_state", "reset", "global_rows"]


def edge_jacobian(x, n: int) -> np.ndarray:
    """J (4 x n) of ``[p_NB, yaw(q_NB)]``: ``I3`` on dp, ``e_psi = [0, s_phi/c_theta, c_phi/c_theta]`` on dth."""
    phi, theta, _ = euler_zyx_from_quat(x[XQ])
    J = np.zeros((4, n))
    J[0:3, EP] = np.eye(3)
    J[3, ETH] = [0.0, np.sin(phi) / np.cos(theta), np.cos(phi) / np.cos(theta)]
    return J


def edge_from_state(x, P):
    """Edge ``j -> j+1`` = ``(translation p^_NB (3), yaw psi^ (rad), 4x4 covariance J P J^T)``."""
    J = edge_jacobian(x, P.shape[0])
    C = J @ P @ J.T
    return np.array(x[XP]), float(euler_zyx_from_quat(x[XQ])[2]), 0.5 * (C + C.T)


def reset_jacobian(x, n: int) -> np.ndarray:
    """Reset Jacobian over the whole error state; with the keyframe clone (``n > model_dim``) the
    old clone's columns are zero and the new clone's rows copy the reset attitude error."""
    nm = model_dim(x)
    N = np.zeros((n, n))
    N[:nm, :nm] = reset_jacobian_model(x, nm)
    if n >= nm + 8:
        N[nm + 4:, nm + 4:] = np.eye(n - nm - 4)  # global consider states (see global_rows)
    if n > nm:
        N[nm:nm + 3, :nm] = N[ETH, :nm]  # new R_NBr error = the reset attitude error
        N[nm + 3, nm + 3] = 1.0  # new node down = old node down + p_z
        N[nm + 3, 2] = 1.0
    return N


def reset_jacobian_model(x, n: int) -> np.ndarray:
    """N (n x n): identity, 0 on the dp block, on dth (Koch et al. 2020; = E^-1 diag(1,1,0) E)
    ``[[1, s t, c t], [0, c^2, -c s], [0, -c s, s^2]]`` with ``s, c`` of roll and ``t = tan(pitch)``."""
    phi, theta, _ = euler_zyx_from_quat(x[XQ])
    s, c, t = np.sin(phi), np.cos(phi), np.tan(theta)
    N = np.eye(n)
    N[EP, EP] = 0.0
    N[ETH, ETH] = [[1.0, s * t, c * t], [0.0, c * c, -c * s], [0.0, -c * s, s * s]]
    return N


def reset_state(x) -> np.ndarray:
    """``p_NB <- 0``, ``q_NB <- q(phi, theta, 0)`` (roll and pitch kept, paper eqs 42-47);
    ``R_NBr <- q(phi, theta, 0)``, ``d_node <- d_node + p_z``."""
    phi, theta, _ = euler_zyx_from_quat(x[XQ])
    xn = np.array(x, dtype=float)
    xn[XD] = x[XD] + x[2]  # the new node origin's global down
    xn[XP] = 0.0
    xn[XQ] = quat_from_euler_zyx(phi, theta, 0.0)
    xn[XQR] = xn[XQ]  # the new keyframe's roll and pitch (R_NBr)
    return xn


def global_rows(x, n: int, psi_WN: float) -> np.ndarray:
    """Rows (4 x n) of the reset map for the global consider states ``g = [dx, dy, dz, dyaw]`` of
    the current node in W: ``g+ = F g + G J dx``, the first-order chaining of
    ``T_WN(j+1) = T_WN(j) (+) T_N(j)N(j+1)`` (:func:`shared.pose4.compose_jacobians`: ``F = d/da``,
    ``G = d/db``), J the edge Jacobian."""
    F, G = pose4.compose_jacobians([0.0, 0.0, 0.0, psi_WN], [*np.asarray(x[XP], float), 0.0])
    rows = np.zeros((4, n))
    rows[:, : n - 4] = (G @ edge_jacobian(x, n))[:, : n - 4]
    rows[:, n - 4:] = F
    return rows


def reset(x, P, psi_WN: float | None = None):
    """Reset at a new keyframe: returns ``(x+, P+ = N P N^T)``; x+ holds the new R_NBr and d_node.
    With ``psi_WN`` (the current node's global yaw) the last 4 error states are the global consider
    states and get the rows of :func:`global_rows`."""
    n = P.shape[0]
    N = reset_jacobian(x, n)
    if psi_WN is not None:
        N[n - 4:, :] = global_rows(x, n, psi_WN)
    Pn = N @ P @ N.T
    return reset_state(x), 0.5 * (Pn + Pn.T)

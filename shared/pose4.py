"""4-DoF poses of gravity-aligned frames: ``[x, y, z, yaw]`` (m, m, m, rad).

Node frames N are gravity-aligned (shared/MODEL.md, "Global pose, goals"), so the pose of one in
another is a translation and a yaw: ``a = [p (3), psi]`` stands for ``T = (Rz(psi), p)``. This module
is the one place where relnav composes, inverts and re-expresses such poses, with first-order
covariances over the same four numbers (noise additive on x, y, z in the parent frame and on yaw,
the front end's edge model).

Composition ``a (+) b = [p_a + Rz(psi_a) p_b, psi_a + psi_b]``; Jacobians
``d/da = [[I, K Rz(psi_a) p_b], [0, 1]]`` and ``d/db = [[Rz(psi_a), 0], [0, 1]]`` with ``K`` the
cross-product matrix of the z axis (``d Rz(psi) / d psi = K Rz(psi)``). Yaw is not wrapped by
``compose`` (a chained yaw stays continuous); :func:`relative` wraps its yaw into ``[-pi, pi)``.
"""

from __future__ import annotations

import numpy as np

from shared.geometry import rot_z, se3, yaw_of

__all__ = ["K_Z", "wrap", "compose", "relative", "inverse", "compose_cov", "inverse_cov", "compose_jacobians",
           "to_matrix", "from_matrix", "reexpress"]

#: ``[e_z]x``: ``d Rz(psi) / d psi = K_Z Rz(psi)``.
K_Z = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])


def wrap(a):
    """Angle(s) in rad wrapped into ``[-pi, pi)`` (a float for a scalar, an array otherwise)."""
    w = (np.asarray(a, float) + np.pi) % (2.0 * np.pi) - np.pi
    return float(w) if w.ndim == 0 else w


def compose(a, b) -> np.ndarray:
    """``a (+) b``: pose b (given in a's frame) in a's parent frame."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return np.concatenate([a[:3] + rot_z(a[3]) @ b[:3], [a[3] + b[3]]])


def relative(a, b) -> np.ndarray:
    """``a^-1 (+) b``: pose b (in the parent frame) expressed in a's frame; yaw wrapped."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return np.concatenate([rot_z(a[3]).T @ (b[:3] - a[:3]), [wrap(b[3] - a[3])]])


def inverse(a) -> np.ndarray:
    """``a^-1``: the parent frame's pose in a's frame."""
    a = np.asarray(a, float)
    return np.concatenate([-rot_z(a[3]).T @ a[:3], [-a[3]]])


def compose_jacobians(a, b) -> tuple[np.ndarray, np.ndarray]:
    """``(J_a, J_b)``, the 4x4 Jacobians of :func:`compose` with respect to a and b."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    Ra = rot_z(a[3])
    J_a = np.eye(4)
    J_a[:3, 3] = K_Z @ Ra @ b[:3]
    J_b = np.eye(4)
    J_b[:3, :3] = Ra
    return J_a, J_b


def compose_cov(a, C_a, b, C_b, C_ab=None) -> tuple[np.ndarray, np.ndarray]:
    """``a (+) b`` with its 4x4 covariance to first order. ``C_ab`` (4x4): cross-covariance
    ``E[da db^T]`` (None: independent)."""
    J_a, J_b = compose_jacobians(a, b)
    C = J_a @ np.asarray(C_a, float) @ J_a.T + J_b @ np.asarray(C_b, float) @ J_b.T
    if C_ab is not None:
        X = J_a @ np.asarray(C_ab, float) @ J_b.T
        C = C + X + X.T
    return compose(a, b), 0.5 * (C + C.T)


def inverse_cov(a, C_a) -> tuple[np.ndarray, np.ndarray]:
    """``a^-1`` with its covariance to first order."""
    a = np.asarray(a, float)
    R = rot_z(a[3])
    J = np.zeros((4, 4))
    J[:3, :3] = -R.T
    J[:3, 3] = R.T @ K_Z @ a[:3]
    J[3, 3] = -1.0
    C = J @ np.asarray(C_a, float) @ J.T
    return inverse(a), 0.5 * (C + C.T)


def to_matrix(a) -> np.ndarray:
    """``[x, y, z, yaw]`` -> 4x4 ``(Rz(yaw), p)``."""
    a = np.asarray(a, float)
    return se3(rot_z(a[3]), a[:3])


def from_matrix(T) -> np.ndarray:
    """4x4 pose -> ``[x, y, z, yaw]`` (ZYX yaw; roll and pitch are dropped)."""
    T = np.asarray(T, float)
    return np.array([T[0, 3], T[1, 3], T[2, 3], yaw_of(T[:3, :3])])


def reexpress(goal_N, goal_yaw: float, p_N_new, psi_new: float) -> tuple[np.ndarray, float]:
    """A goal in the old node -> the new node whose origin is ``p_N_new`` and yaw ``psi_new`` in
    the old one (shared/MODEL.md "Goals"): ``g' = Rz(psi)^T (g - p)``, ``yaw' = wrap(yaw - psi)``."""
    r = relative([*np.asarray(p_N_new, float), psi_new], [*np.asarray(goal_N, float), goal_yaw])
    return r[:3], float(r[3])

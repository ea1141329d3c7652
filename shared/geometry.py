"""Rotations and rigid transforms in relnav's conventions (``shared/MODEL.md``).

Conventions, once:
- Names say which frame maps to which: ``R_NB`` maps B coordinates to N coordinates
  (``v_N = R_NB @ v_B``); ``T_NB`` is a 4x4 homogeneous matrix ``[[R_NB, p_NB], [0, 1]]``.
- Quaternions are Hamilton, stored ``[x, y, z, w]`` (scalar last). ``quat_mul(q_AB, q_BC) = q_AC``.
- Rotation errors are right (body-side) perturbations: ``R = R_hat @ so3_exp(dtheta)``.
- Tangent vectors of SE(3) follow GTSAM's Pose3: ``xi = [omega (3), v (3)]``, rotation first,
  right-perturbed: ``T = T_hat @ se3_exp(xi)``.
- Euler angles are ZYX (yaw-pitch-roll): ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
- World ``W`` is north-east-down (NED), body ``B`` front-right-down (FRD), cameras use OpenCV
  optical axes (x right, y down, z forward). ROS data are ENU / FLU (REP-103); convert only at
  the boundary with the ``*_ned_*`` / ``*_enu_*`` helpers below.

Everything is plain numpy on single (non-batched) objects unless a docstring says otherwise;
conversions to GTSAM, scipy and viser live at the bottom and are the only places that know
those libraries' orders.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "skew", "vee", "so3_exp", "so3_log", "so3_right_jacobian", "so3_right_jacobian_inv",
    "rot_x", "rot_y", "rot_z", "rot_from_euler_zyx", "euler_zyx_from_rot", "yaw_of",
    "quat_mul", "quat_conj", "quat_normalize", "quat_to_rot", "quat_from_rot",
    "quat_exp", "quat_log", "quat_from_euler_zyx", "euler_zyx_from_quat", "quat_to_rot_batch", "quat_slerp",
    "se3", "se3_inv", "se3_exp", "se3_log", "se3_adjoint", "se3_ad", "pose_from_quat",
    "R_ENU_NED", "R_FLU_FRD", "R_B_OPTICAL_FORWARD",
    "pose_enu_flu_from_ned_frd", "pose_ned_frd_from_enu_flu", "vec_enu_from_ned", "vec_ned_from_enu",
    "to_gtsam_rot3", "from_gtsam_rot3", "to_gtsam_pose3", "from_gtsam_pose3",
    "to_scipy", "from_scipy", "wxyz_from_xyzw", "xyzw_from_wxyz", "to_viser_pose",
]

_SMALL = 1e-8


# --------------------------------------------------------------------------------------------
# SO(3)
# --------------------------------------------------------------------------------------------
def skew(v) -> np.ndarray:
    """3x3 cross-product matrix: ``skew(a) @ b == np.cross(a, b)``."""
    x, y, z = np.asarray(v, dtype=float).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def vee(S) -> np.ndarray:
    """Inverse of :func:`skew` (uses the antisymmetric part of ``S``)."""
    S = np.asarray(S, dtype=float)
    return 0.5 * np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]])


def so3_exp(phi) -> np.ndarray:
    """Rodrigues: rotation vector (rad) -> rotation matrix. Exact to round-off near zero."""
    phi = np.asarray(phi, dtype=float).reshape(3)
    th2 = float(phi @ phi)
    K = skew(phi)
    if th2 < _SMALL:
        # Taylor series to 4th order: A = 1 - th^2/6 + th^4/120, B = 1/2 - th^2/24 + th^4/720
        A = 1.0 - th2 / 6.0 + th2 * th2 / 120.0
        B = 0.5 - th2 / 24.0 + th2 * th2 / 720.0
    else:
        th = np.sqrt(th2)
        A = np.sin(th) / th
        B = (1.0 - np.cos(th)) / th2
    return np.eye(3) + A * K + B * (K @ K)


def so3_log(R) -> np.ndarray:
    """Rotation matrix -> rotation vector with angle in [0, pi]. Robust near 0 and near pi."""
    R = np.asarray(R, dtype=float)
    # Going through the quaternion is the numerically robust route at every angle.
    return quat_log(quat_from_rot(R))


def so3_right_jacobian(phi) -> np.ndarray:
    """Right Jacobian J_r: ``Exp(phi + d) ~= Exp(phi) Exp(J_r(phi) d)``."""
    phi = np.asarray(phi, dtype=float).reshape(3)
    th2 = float(phi @ phi)
    K = skew(phi)
    if th2 < _SMALL:
        return np.eye(3) - 0.5 * K + (K @ K) / 6.0
    th = np.sqrt(th2)
    return np.eye(3) - (1.0 - np.cos(th)) / th2 * K + (th - np.sin(th)) / (th2 * th) * (K @ K)


def so3_right_jacobian_inv(phi) -> np.ndarray:
    """Inverse of :func:`so3_right_jacobian`."""
    phi = np.asarray(phi, dtype=float).reshape(3)
    th2 = float(phi @ phi)
    K = skew(phi)
    if th2 < _SMALL:
        return np.eye(3) + 0.5 * K + (K @ K) / 12.0
    th = np.sqrt(th2)
    return np.eye(3) + 0.5 * K + (1.0 / th2 - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th))) * (K @ K)


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_from_euler_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """``R = Rz(yaw) Ry(pitch) Rx(roll)`` (aerospace ZYX; for R_WB with W NED, B FRD)."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def euler_zyx_from_rot(R) -> np.ndarray:
    """Inverse of :func:`rot_from_euler_zyx`: returns ``[roll, pitch, yaw]``, pitch in [-pi/2, pi/2]."""
    R = np.asarray(R, dtype=float)
    pitch = -np.arcsin(np.clip(R[2, 0], -1.0, 1.0))
    roll = np.arctan2(R[2, 1], R[2, 2])
    yaw = np.arctan2(R[1, 0], R[0, 0])
    return np.array([roll, pitch, yaw])


def yaw_of(R) -> float:
    """ZYX yaw of a rotation matrix."""
    R = np.asarray(R, dtype=float)
    return float(np.arctan2(R[1, 0], R[0, 0]))


# --------------------------------------------------------------------------------------------
# Quaternions, Hamilton, [x, y, z, w]
# --------------------------------------------------------------------------------------------
def quat_mul(p, q) -> np.ndarray:
    """Hamilton product ``p (x) q`` of xyzw quaternions; ``R(p (x) q) = R(p) R(q)``."""
    px, py, pz, pw = np.asarray(p, dtype=float).reshape(4)
    qx, qy, qz, qw = np.asarray(q, dtype=float).reshape(4)
    return np.array([
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
        pw * qw - px * qx - py * qy - pz * qz,
    ])


def quat_conj(q) -> np.ndarray:
    q = np.asarray(q, dtype=float).reshape(4)
    return np.array([-q[0], -q[1], -q[2], q[3]])


def quat_normalize(q) -> np.ndarray:
    """Unit quaternion with non-negative scalar part (a canonical sign)."""
    q = np.asarray(q, dtype=float).reshape(4)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"cannot normalise quaternion {q}")
    q = q / n
    return -q if q[3] < 0 else q


def quat_to_rot(q) -> np.ndarray:
    """xyzw unit quaternion -> rotation matrix (normalises first)."""
    x, y, z, w = np.asarray(q, dtype=float).reshape(4) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def quat_from_rot(R) -> np.ndarray:
    """Rotation matrix -> xyzw unit quaternion with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    return quat_normalize(np.array(q))


def quat_exp(phi) -> np.ndarray:
    """Rotation vector -> xyzw quaternion ``[sin(|phi|/2) phi/|phi|, cos(|phi|/2)]``."""
    phi = np.asarray(phi, dtype=float).reshape(3)
    th = float(np.linalg.norm(phi))
    if th < 1e-8:
        # sin(th/2)/th = 1/2 - th^2/48 + ...
        k = 0.5 - th * th / 48.0
        return np.array([k * phi[0], k * phi[1], k * phi[2], np.cos(0.5 * th)])
    k = np.sin(0.5 * th) / th
    return np.array([k * phi[0], k * phi[1], k * phi[2], np.cos(0.5 * th)])


def quat_log(q) -> np.ndarray:
    """xyzw quaternion -> rotation vector with angle in [0, pi] (sign-canonical)."""
    q = quat_normalize(q)
    v = q[:3]
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        return 2.0 * v  # first order, w ~ 1
    th = 2.0 * np.arctan2(n, q[3])
    return th / n * v


def quat_from_euler_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    return quat_from_rot(rot_from_euler_zyx(roll, pitch, yaw))


def euler_zyx_from_quat(q) -> np.ndarray:
    return euler_zyx_from_rot(quat_to_rot(q))


# Batched (K, 4) forms, for trajectories
def quat_to_rot_batch(q_xyzw) -> np.ndarray:
    """(K, 4) xyzw quaternions -> (K, 3, 3) rotation matrices (normalised first)."""
    q = np.asarray(q_xyzw, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def quat_slerp(q0, q1, s) -> np.ndarray:
    """Spherical linear interpolation of (K, 4) xyzw quaternions at fractions ``s`` (K,) in [0, 1].
    Takes the short way (flips ``q1`` when ``q0 . q1 < 0``); returns unit quaternions."""
    q0 = np.asarray(q0, float)
    q1 = np.asarray(q1, float).copy()
    s = np.asarray(s, float)[:, None]
    d = np.sum(q0 * q1, axis=1)
    q1[d < 0] *= -1.0
    d = np.abs(d)[:, None]
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    sin_t = np.sin(theta)
    small = sin_t[:, 0] < 1e-9
    w0 = np.where(small[:, None], 1.0 - s, np.sin((1.0 - s) * theta) / np.where(small[:, None], 1.0, sin_t))
    w1 = np.where(small[:, None], s, np.sin(s * theta) / np.where(small[:, None], 1.0, sin_t))
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)



# --------------------------------------------------------------------------------------------
# SE(3) as 4x4 matrices, tangent [omega, v] (GTSAM order)
# --------------------------------------------------------------------------------------------
def se3(R, p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=float)
    T[:3, 3] = np.asarray(p, dtype=float).reshape(3)
    return T


def pose_from_quat(p, q_xyzw) -> np.ndarray:
    return se3(quat_to_rot(q_xyzw), p)


def se3_inv(T) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    R = T[:3, :3]
    return se3(R.T, -R.T @ T[:3, 3])


def _se3_V(phi) -> np.ndarray:
    """Left Jacobian of SO(3), the V matrix of the SE(3) exponential (t = V v)."""
    phi = np.asarray(phi, dtype=float).reshape(3)
    th2 = float(phi @ phi)
    K = skew(phi)
    if th2 < _SMALL:
        return np.eye(3) + 0.5 * K + (K @ K) / 6.0
    th = np.sqrt(th2)
    return np.eye(3) + (1.0 - np.cos(th)) / th2 * K + (th - np.sin(th)) / (th2 * th) * (K @ K)


def se3_exp(xi) -> np.ndarray:
    """``xi = [omega, v]`` -> 4x4 transform (the same map as ``gtsam.Pose3.Expmap``)."""
    xi = np.asarray(xi, dtype=float).reshape(6)
    return se3(so3_exp(xi[:3]), _se3_V(xi[:3]) @ xi[3:])


def se3_log(T) -> np.ndarray:
    """Inverse of :func:`se3_exp`: 4x4 transform -> ``[omega, v]``."""
    T = np.asarray(T, dtype=float)
    phi = so3_log(T[:3, :3])
    return np.concatenate([phi, np.linalg.solve(_se3_V(phi), T[:3, 3])])


def se3_adjoint(T) -> np.ndarray:
    """6x6 adjoint in ``[omega, v]`` order: ``T Exp(xi) T^-1 = Exp(Ad_T xi)``."""
    T = np.asarray(T, dtype=float)
    R, p = T[:3, :3], T[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[3:, 3:] = R
    Ad[3:, :3] = skew(p) @ R
    return Ad


def se3_ad(xi) -> np.ndarray:
    """6x6 small adjoint in ``[omega, v]`` order, ``ad(xi) = [[w^, 0], [v^, w^]]``: the derivative
    of :func:`se3_adjoint` at the identity, ``Ad(Exp(xi)) ~= I + ad(xi)``; ``ad(a) b = -ad(b) a``."""
    xi = np.asarray(xi, dtype=float).reshape(6)
    ad = np.zeros((6, 6))
    ad[:3, :3] = ad[3:, 3:] = skew(xi[:3])
    ad[3:, :3] = skew(xi[3:])
    return ad


# --------------------------------------------------------------------------------------------
# NED/FRD <-> ENU/FLU (REP-103) and the optical camera frame
# --------------------------------------------------------------------------------------------
#: ``v_ENU = R_ENU_NED @ v_NED`` (swap north/east, flip down). Its own inverse.
R_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: ``v_FLU = R_FLU_FRD @ v_FRD``. Its own inverse.
R_FLU_FRD = np.diag([1.0, -1.0, -1.0])
#: Camera looking along body x (forward), image x to the right, image y down: ``R_BC`` for B FRD.
R_B_OPTICAL_FORWARD = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def vec_enu_from_ned(v) -> np.ndarray:
    return R_ENU_NED @ np.asarray(v, dtype=float).reshape(3)


def vec_ned_from_enu(v) -> np.ndarray:
    return R_ENU_NED @ np.asarray(v, dtype=float).reshape(3)


def pose_enu_flu_from_ned_frd(T_WB_ned_frd) -> np.ndarray:
    """``T_{W_ENU, B_FLU}`` from ``T_{W_NED, B_FRD}``."""
    T = np.asarray(T_WB_ned_frd, dtype=float)
    return se3(R_ENU_NED @ T[:3, :3] @ R_FLU_FRD, R_ENU_NED @ T[:3, 3])


def pose_ned_frd_from_enu_flu(T_WB_enu_flu) -> np.ndarray:
    """Inverse of :func:`pose_enu_flu_from_ned_frd` (both matrices are involutions)."""
    return pose_enu_flu_from_ned_frd(T_WB_enu_flu)


# --------------------------------------------------------------------------------------------
# Library boundaries: GTSAM, scipy, viser. Each has a test on a known 90-degree rotation.
# --------------------------------------------------------------------------------------------
def to_gtsam_rot3(R):
    import gtsam

    return gtsam.Rot3(np.asarray(R, dtype=float))


def from_gtsam_rot3(rot3) -> np.ndarray:
    return np.asarray(rot3.matrix(), dtype=float)


def to_gtsam_pose3(T):
    """4x4 matrix -> ``gtsam.Pose3``. GTSAM's tangent is ``[omega, v]``, right-perturbed, as here."""
    import gtsam

    T = np.asarray(T, dtype=float)
    return gtsam.Pose3(gtsam.Rot3(T[:3, :3]), gtsam.Point3(*T[:3, 3]))


def from_gtsam_pose3(pose3) -> np.ndarray:
    return np.asarray(pose3.matrix(), dtype=float)


def gtsam_rot3_from_quat(q_xyzw):
    """``gtsam.Rot3.Quaternion`` takes ``(w, x, y, z)`` and does not normalise: do both here."""
    import gtsam

    x, y, z, w = quat_normalize(q_xyzw)
    return gtsam.Rot3.Quaternion(w, x, y, z)


def to_scipy(R):
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, dtype=float))


def from_scipy(rotation) -> np.ndarray:
    return np.asarray(rotation.as_matrix(), dtype=float)


def wxyz_from_xyzw(q) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def xyzw_from_wxyz(q) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def to_viser_pose(T_WX_ned) -> tuple[np.ndarray, np.ndarray]:
    """Pose in W NED -> ``(wxyz, position)`` for viser, whose scene is z-up (we show ENU)."""
    T = np.asarray(T_WX_ned, dtype=float)
    R_enu = R_ENU_NED @ T[:3, :3]
    return wxyz_from_xyzw(quat_from_rot(R_enu)), R_ENU_NED @ T[:3, 3]


__all__.append("gtsam_rot3_from_quat")

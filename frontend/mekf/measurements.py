"""Measurement models (shared/MODEL.md "Measurements"): each returns ``(r, H, R)``, the residual
``z - h(x^)`` (or its Lie-group form), the Jacobian over the error state (n columns), and the
measurement covariance. Numpy reference; the sonar and accelerometer models have numba twins in
``fast.py``.
"""

from __future__ import annotations

import numpy as np

from shared.geometry import quat_to_rot, se3, se3_adjoint, se3_inv, se3_log, skew
from frontend.mekf.state import EBA, EP, EPC, ETH, ETHC, EV, XBA, XD, XP, XPC, XQ, XQC, XQR, XV, has_ext, model_dim

__all__ = ["sonar", "accel_xy", "vo_predict", "vo_full", "vo_split"]


def sonar(x, z_range: float, var: float, n: int):
    """Sonar range along body +z to a flat floor at global down 0; ``d_node = x[-1]``.

    altitude = -(p_z + d_node);  h = altitude / (R_NB)_zz  (tilted range axis; paper eq. 32 without tilt).
    """
    R = quat_to_rot(x[XQ])
    c = R[2, 2]
    alt = -(x[2] + x[XD])
    h = alt / c
    H = np.zeros((1, n))
    H[0, EP.start + 2] = -1.0 / c
    # (R Exp(dth))_zz ~= c - r3^T [e3]x dth,  r3 = third row of R
    H[0, ETH] = alt / (c * c) * (R[2, :] @ skew([0.0, 0.0, 1.0]))
    nm = model_dim(x)
    if n > nm:
        H[0, nm + 3] = -1.0 / c  # node-down clone
    return np.array([z_range - h]), H, np.array([[var]])


def accel_xy(x, a_xy, mu_over_m: float, var: float, n: int):
    """x/y accelerometer through rotor drag: ``h = -(mu/m) [v_x, v_y] + b_a`` (paper eq. 33-35)."""
    h = -mu_over_m * x[XV][:2] + x[XBA]
    H = np.zeros((2, n))
    H[0, EV.start] = H[1, EV.start + 1] = -mu_over_m
    H[:, EBA] = np.eye(2)
    return np.asarray(a_xy, float) - h, H, var * np.eye(2)


def vo_predict(x, T_BC_fixed):
    """Predicted ``T_CrC = (T_NBr T_BC)^-1 T_NB T_BC`` with ``T_NBr = (R_NBr, 0)`` (shared/MODEL.md VO);
    ``R_NBr`` is the state's last quaternion (the keyframe's roll and pitch)."""
    T_BC = se3(quat_to_rot(x[XQC]), x[XPC]) if has_ext(x) else T_BC_fixed
    T_NB = se3(quat_to_rot(x[XQ]), x[XP])
    T_NCr = se3(quat_to_rot(x[XQR]), np.zeros(3)) @ T_BC
    return se3_inv(T_NCr) @ T_NB @ T_BC, T_BC


def vo_full(x, T_CrC_meas, cov6, T_BC_fixed, n: int):
    """One 6-DoF VO update: ``r = Log(T^_CrC^-1 T_meas)``, tangent ``[omega, v]``, R = cov6.

    With body twist ``xi_B = [dth; R_NB^T dp]``, extrinsic twist ``xi_c = [dth_c; R_BC^T dp_c]`` and
    keyframe twist ``xi_r = [dth_r; 0]``:
    ``r ~= Ad(T_CB) xi_B + (I - Ad(T^_CrC^-1)) xi_c - Ad(T^_CrC^-1) Ad(T_CB) xi_r + n``.
    """
    T_hat, T_BC = vo_predict(x, T_BC_fixed)
    r = se3_log(se3_inv(T_hat) @ T_CrC_meas)
    R_NB = quat_to_rot(x[XQ])
    Ad_CB = se3_adjoint(se3_inv(T_BC))
    Ad_inv = se3_adjoint(se3_inv(T_hat))
    H = np.zeros((6, n))
    H[:, ETH] = Ad_CB[:, 0:3]
    H[:, EP] = Ad_CB[:, 3:6] @ R_NB.T
    nm = model_dim(x)
    if nm == 20:
        M = np.eye(6) - Ad_inv
        H[:, ETHC] = M[:, 0:3]
        H[:, EPC] = M[:, 3:6] @ T_BC[:3, :3].T
    if n > nm:
        H[:, nm:nm + 3] = -(Ad_inv @ Ad_CB)[:, 0:3]
    return r, H, np.asarray(cov6, float)


def vo_split(x, T_CrC_meas, cov6, T_BC_fixed, n: int):
    """The paper's split form (eqs 36-41): a position update then an attitude update, each with
    its own block of the covariance (cross terms dropped). Returns ``[(r_p, H_p, R_p), (r_q, H_q, R_q)]``.

    position: ``r_p = t_meas - t^`` (in Cr), ``R_p = R_meas S_vv R_meas^T``;
    attitude: ``r_q = Log(R^^T R_meas)``, ``R_q = S_ww``.
    """
    T_hat, _ = vo_predict(x, T_BC_fixed)
    r6, H6, S = vo_full(x, T_CrC_meas, cov6, T_BC_fixed, n)
    Rm = np.asarray(T_CrC_meas)[:3, :3]
    r_p = np.asarray(T_CrC_meas)[:3, 3] - T_hat[:3, 3]
    H_p = T_hat[:3, :3] @ H6[3:6]
    R_p = Rm @ S[3:6, 3:6] @ Rm.T
    return [(r_p, H_p, 0.5 * (R_p + R_p.T)), (r6[:3], H6[:3], S[:3, :3])]

"""Measurement models (shared/MODEL.md "Measurements", Part II): each returns ``(r, H, R)``, the
residual ``z - h(x^)`` (or its Lie-group form), the Jacobian over the error state (``L.n``
columns, :class:`frontend.mekf.state.Layout`), and the measurement covariance. Numpy reference;
the sonar and accelerometer models have numba twins in ``fast.py``.
"""

from __future__ import annotations

import numpy as np

from shared.geometry import quat_to_rot, se3, se3_adjoint, se3_exp, se3_inv, se3_log, skew
from frontend.mekf.state import EBA, EBG, EP, EPC, ETH, ETHC, EV, XBA, XD, XP, XPC, XQ, XQC, XQR, XV, Layout, has_ext

__all__ = ["sonar", "accel_xy", "drag_lever_correction", "vo_predict", "vo_jacobian", "vo_full", "vo_split", "body_twist"]


def sonar(x, z_range: float, var: float, L: Layout):
    """Sonar range along body +z to a flat floor at global down 0; ``d_node = x[-1]``.

    altitude = -(p_z + d_node);  h = altitude / (R_NB)_zz  (tilted range axis; paper eq. 32 without tilt).
    """
    R = quat_to_rot(x[XQ])
    c = R[2, 2]
    alt = -(x[2] + x[XD])
    h = alt / c
    H = np.zeros((1, L.n))
    H[0, EP.start + 2] = -1.0 / c
    # (R Exp(dth))_zz ~= c - r3^T [e3]x dth,  r3 = third row of R
    H[0, ETH] = alt / (c * c) * (R[2, :] @ skew([0.0, 0.0, 1.0]))
    if L.clone:
        H[0, L.eclone + 3] = -1.0 / c  # node-down clone
    return np.array([z_range - h]), H, np.array([[var]])


def accel_xy(x, a_xy, mu_over_m: float, var: float, L: Layout):
    """x/y accelerometer through rotor drag: ``h = -(mu/m) [v_x, v_y] + b_a`` (paper eq. 33-35)."""
    h = -mu_over_m * x[XV][:2] + x[XBA]
    H = np.zeros((2, L.n))
    H[0, EV.start] = H[1, EV.start + 1] = -mu_over_m
    H[:, EBA] = np.eye(2)
    return np.asarray(a_xy, float) - h, H, var * np.eye(2)


def drag_lever_correction(w_B, wdot_B, p_BM, mu_over_m: float) -> np.ndarray:
    """The 2-vector added to the lateral accelerometer reading (m/s^2) to refer it to the drag
    centre M at ``p_BM`` (m, in B; B's origin is the IMU): ``z = a_xy + c``, with

    ``c = [w' x p_BM + w x (w x p_BM) + (mu/m) w x p_BM]_xy``

    (shared/MODEL.md "Drag lever arm"): rigid-body kinematics ``a_IMU = a_M + w' x p_MB + w x (w x
    p_MB)`` with ``p_MB = -p_BM``, and the drag acting on M's velocity ``v_M = v_B + w x p_BM``.
    ``w_B`` body rate (rad/s), ``wdot_B`` its derivative (rad/s^2)."""
    w = np.asarray(w_B, float)
    r = np.asarray(p_BM, float)
    wxr = np.cross(w, r)
    return (np.cross(np.asarray(wdot_B, float), r) + np.cross(w, wxr) + mu_over_m * wxr)[:2]


def body_twist(x, w_B) -> np.ndarray:
    """``xi_B = [w_B; v_B]`` (rad/s, m/s), the body's twist in tangent order ``[omega, v]``:
    ``T_NB(t + s) ~= T_NB(t) Exp(s xi_B)``."""
    return np.concatenate([np.asarray(w_B, float), x[XV]])


def vo_predict(x, T_BC_fixed, L: Layout | None = None, shift_s: float = 0.0, w_B=None):
    """Predicted ``T_CrC = (T_NBr T_BC)^-1 T_NB Exp(s xi_B) T_BC`` with ``T_NBr = (R_NBr, 0)``
    (shared/MODEL.md VO); ``R_NBr`` is the state's last quaternion (the keyframe's roll and
    pitch); ``L`` the filter's layout (None: ``x`` in :func:`frontend.mekf.state.make_state`'s
    layout). ``shift_s`` = s: the image's IMU time minus the state's time (time-offset model,
    Part II; 0 when the update is at the estimated image time), ``w_B`` the body rate then."""
    ext = has_ext(x) if L is None else L.ext  # L None: x in make_state's layout
    T_BC = se3(quat_to_rot(x[XQC]), x[XPC]) if ext else T_BC_fixed
    T_NB = se3(quat_to_rot(x[XQ]), x[XP])
    if shift_s != 0.0:
        T_NB = T_NB @ se3_exp(shift_s * body_twist(x, w_B))
    T_NCr = se3(quat_to_rot(x[XQR]), np.zeros(3)) @ T_BC
    return se3_inv(T_NCr) @ T_NB @ T_BC, T_BC


def vo_jacobian(x, T_BC_fixed, L: Layout, w_B=None, shift_s: float = 0.0):
    """``(T^_CrC, T_BC, H)``: the VO prediction (:func:`vo_predict`) and the first-order Jacobian of
    ``Log(T^_CrC^-1 T_CrC)`` over the error state (``L.n`` columns) that :func:`vo_full` uses, without
    the keyframe-image error's columns (those belong to the measurement, not the pose). It does not
    depend on the measurement."""
    T_hat, T_BC = vo_predict(x, T_BC_fixed, L, shift_s, w_B)
    T_hat_inv = se3_inv(T_hat)
    R_NB = quat_to_rot(x[XQ])
    Ad_CB = se3_adjoint(se3_inv(T_BC))
    Ad_inv = se3_adjoint(T_hat_inv)
    M = Ad_CB
    if shift_s != 0.0:
        M = Ad_CB @ se3_adjoint(se3_exp(-shift_s * body_twist(x, w_B)))
    H = np.zeros((6, L.n))
    H[:, ETH] = M[:, 0:3]
    H[:, EP] = M[:, 3:6] @ R_NB.T
    if shift_s != 0.0:
        H[:, EV] += shift_s * Ad_CB[:, 3:6]
        H[:, EBG] -= shift_s * Ad_CB[:, 0:3]
    if L.ext:
        Mc = np.eye(6) - Ad_inv
        H[:, ETHC] = Mc[:, 0:3]
        H[:, EPC] = Mc[:, 3:6] @ T_BC[:3, :3].T
    if L.clone:
        H[:, L.eclone:L.eclone + 3] = -(Ad_inv @ Ad_CB)[:, 0:3]
    if L.td:
        H[:, L.etd] = Ad_CB @ body_twist(x, w_B)
    return T_hat, T_BC, H


def vo_full(x, T_CrC_meas, cov6, T_BC_fixed, L: Layout, w_B=None, shift_s: float = 0.0, G_kf=None):
    """One 6-DoF VO update: ``r = Log(T^_CrC^-1 T_meas)``, tangent ``[omega, v]``, R = cov6.

    With body twist ``xi_B = [dth; R_NB^T dp]``, extrinsic twist ``xi_c = [dth_c; R_BC^T dp_c]`` and
    keyframe twist ``xi_r = [dth_r; 0]``:
    ``r ~= Ad(T_CB) Ad(Exp(-s xi)) xi_B + (I - Ad(T^_CrC^-1)) xi_c - Ad(T^_CrC^-1) Ad(T_CB) xi_r
    + Ad(T_CB) xi dt_d + n`` (shared/MODEL.md Part II), ``xi = [w_B; v_B]`` the body twist at the
    image (``w_B`` rad/s, needed with the time-offset state), ``s = shift_s``; with ``s != 0``
    also ``s Ad(T_CB) [-db_g; dv]`` to first order.

    With the keyframe-image error (``L.kf_error``, shared/MODEL.md "Keyframe-image VO error") the
    measurement is ``T_meas = T_CrC Exp(b_K + n)``: to first order ``Log(T^_CrC^-1 T_meas) = H dx +
    b_K + n``, so the residual subtracts the estimate, ``r = Log(T^_CrC^-1 T_meas) - b^_K``, and
    ``H = I6`` on ``db_K`` (the caller passes ``cov6`` = the independent part ``(1 - rho) C``).
    ``G_kf`` (6x6, None: I6): the shared error is ``G_kf b_K`` instead (the "scaled" model,
    ``G_kf = sqrt(rho) C^(1/2)``): ``r = Log(T^_CrC^-1 T_meas) - G_kf b^_K``, ``H = G_kf`` on ``db_K``.
    """
    T_hat, T_BC, H = vo_jacobian(x, T_BC_fixed, L, w_B, shift_s)
    r = se3_log(se3_inv(T_hat) @ T_CrC_meas)
    if L.kf_error:
        G = np.eye(6) if G_kf is None else np.asarray(G_kf, float)
        r = r - G @ x[L.xkf:L.xkf + 6]
        H[:, L.ekf:L.ekf + 6] = G
    return r, H, np.asarray(cov6, float)


def vo_split(x, T_CrC_meas, cov6, T_BC_fixed, L: Layout, w_B=None, shift_s: float = 0.0):
    """The paper's split form (eqs 36-41): a position update then an attitude update, each with
    its own block of the covariance (cross terms dropped). Returns ``[(r_p, H_p, R_p), (r_q, H_q, R_q)]``.

    position: ``r_p = t_meas - t^`` (in Cr), ``R_p = R_meas S_vv R_meas^T``;
    attitude: ``r_q = Log(R^^T R_meas)``, ``R_q = S_ww``.
    """
    T_hat, _ = vo_predict(x, T_BC_fixed, L, shift_s, w_B)
    r6, H6, S = vo_full(x, T_CrC_meas, cov6, T_BC_fixed, L, w_B, shift_s)
    Rm = np.asarray(T_CrC_meas)[:3, :3]
    r_p = np.asarray(T_CrC_meas)[:3, 3] - T_hat[:3, 3]
    H_p = T_hat[:3, :3] @ H6[3:6]
    R_p = Rm @ S[3:6, 3:6] @ Rm.T
    return [(r_p, H_p, 0.5 * (R_p + R_p.T)), (r6[:3], H6[:3], S[:3, :3])]

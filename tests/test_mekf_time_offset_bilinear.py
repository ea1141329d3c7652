"""The VO model's second-order term in the camera-IMU time offset (shared/MODEL.md "Time offset: the
bilinear term"). The Jacobian on t_d is ``Ad(T_CB) xi^`` at the ESTIMATED body twist, so the term
``dt_d Ad(T_CB) dxi`` (``dxi = [-db_g; dv]``) is left out of the first-order model; the filter adds
its covariance to the VO's. Checked against a Monte Carlo of the nonlinear model (vo_predict): the
residual minus its first-order part, for errors drawn in t_d, v_B and b_g."""

import numpy as np

from shared.config import VehicleConfig
from shared.geometry import quat_from_rot, rot_from_euler_zyx, se3_inv, se3_log
from frontend.config import FilterConfig
from frontend.mekf import measurements
from frontend.mekf.filter import RelativeMekf
from frontend.mekf.state import EBG, EV, XBG, XV, make_state


def _filter(**kw):
    f = RelativeMekf(FilterConfig(estimate_time_offset=True, **kw), VehicleConfig())
    L = f.L
    q = quat_from_rot(rot_from_euler_zyx(0.1, -0.05, 0.7))
    f.x[:] = L.complete_x(make_state(q_NB_xyzw=q, v_B=(0.4, -0.2, 0.1), b_g=(0.01, -0.02, 0.005),
                                     p_NB=(0.3, 0.1, -0.2), q_NBr_xyzw=q), t_d0=0.01)
    rng = np.random.default_rng(4)
    A = rng.normal(size=(L.n, L.n))
    f.P[:] = 1e-6 * np.eye(L.n) + 1e-8 * A @ A.T
    f.P[EV, EV] = np.diag([0.2, 0.3, 0.1]) ** 2  # m/s
    f.P[EBG, EBG] = np.diag([0.02, 0.01, 0.03]) ** 2  # rad/s
    f.P[EV, EBG] = f.P[EBG, EV] = 0.0
    f.P[L.etd, :] = f.P[:, L.etd] = 0.0
    f.P[L.etd, L.etd] = 0.02 ** 2  # s
    return f


def test_bilinear_covariance_matches_a_monte_carlo_of_the_nonlinear_vo_model():
    f = _filter()
    x, P, L = f.x, f.P, f.L
    gyro = np.array([0.3, -0.5, 0.8])  # rad/s: w^_B = gyro - b^_g
    w_hat = gyro - x[XBG]
    T_hat, _ = measurements.vo_predict(x, f.T_BC, L, 0.0, w_hat)
    _, H, _ = measurements.vo_full(x, T_hat, np.eye(6), f.T_BC, L, w_hat, 0.0)
    rng = np.random.default_rng(7)
    n = 40000
    dt = rng.normal(0.0, np.sqrt(P[L.etd, L.etd]), n)
    dv = rng.multivariate_normal(np.zeros(3), P[EV, EV], n)
    dbg = rng.multivariate_normal(np.zeros(3), P[EBG, EBG], n)
    second = np.empty((n, 6))
    for k in range(n):
        xt = x.copy()
        xt[XV] += dv[k]
        xt[XBG] += dbg[k]
        # the camera at the image's true IMU time: the body dt later, moving with the TRUE twist
        T_true, _ = measurements.vo_predict(xt, f.T_BC, L, dt[k], gyro - xt[XBG])
        r = se3_log(se3_inv(T_hat) @ T_true)
        first = H[:, L.etd] * dt[k]  # v and b_g enter the VO model only through the shift (0 here)
        second[k] = r - first
    C_mc = np.cov(second.T)
    C = f._time_offset_bilinear_cov()
    # each entry of the sample covariance has a relative standard error of ~sqrt(2/n) = 0.7%
    scale = np.sqrt(np.outer(np.diag(C), np.diag(C)))
    assert np.all(np.abs(C_mc - C) <= 0.04 * scale + 1e-14), np.round((C_mc - C) / scale, 3)
    assert np.all(np.diag(C) > 0)


def test_at_an_unknown_velocity_the_vo_update_learns_less_about_the_offset():
    """The failure the term fixes (a vehicle at rest after the start, its velocity known to 0.1-0.3
    m/s, no rotation): at the first-order model one VO update cuts the offset's sigma from 20 ms as
    if the estimated velocity were the truth; with the term (whose size the Monte Carlo above
    checks) it learns far less."""
    from frontend.mekf.filter import VoMeasurement, _AppliedVo

    sig = {}
    for on in (True, False):
        f = _filter(time_offset_second_order=on)
        x, L = f.x, f.L
        w = np.zeros(3)  # at rest: the gyro reads its bias
        T, _ = measurements.vo_predict(x, f.T_BC, L, 0.005, w)
        f._apply_vo(_AppliedVo(VoMeasurement(t_img=0.0, node=0, T_CrC=T, cov=np.diag([1e-6] * 3 + [1e-6] * 3)),
                               t_a=float(x[L.xtd])), w)
        sig[on] = float(np.sqrt(f.P[L.etd, L.etd]))
    assert sig[False] < 0.5 * 0.02  # first order: one update takes more than half of the 20 ms
    assert sig[True] > 2.0 * sig[False], sig  # measured 8.5 against 3.3 ms

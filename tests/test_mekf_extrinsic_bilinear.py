"""The VO model's second-order term in the camera extrinsics (shared/MODEL.md "Extrinsics: the bilinear
term"). The Jacobian on the extrinsic twist, ``I - Ad(T^_CrC^-1)``, is taken at the ESTIMATED relative
pose; the product of the relative-pose error and the extrinsic error is left out of the first-order
model and the filter adds its covariance to the VO's. Checked against a Monte Carlo of the nonlinear
model (vo_predict): the mixed difference ``r(dx_b + dx_c) - r(dx_b) - r(dx_c)`` of the residual isolates
exactly the terms that are products of a body error and an extrinsic error."""

import numpy as np

from shared.config import VehicleConfig
from shared.geometry import quat_from_rot, rot_from_euler_zyx, se3_inv, se3_log
from frontend.config import FilterConfig
from frontend.mekf import measurements
from frontend.mekf.filter import RelativeMekf
from frontend.mekf.state import EP, EPC, ETH, ETHC, inject, make_state


def _filter(**kw):
    f = RelativeMekf(FilterConfig(use_extrinsics=True, **kw), VehicleConfig())
    L = f.L
    T_BC = f.T_BC
    q = quat_from_rot(rot_from_euler_zyx(0.1, -0.05, 0.7))
    q_r = quat_from_rot(rot_from_euler_zyx(0.05, 0.02, 0.4))
    p = (0.3, 0.1, -0.2)
    f.x[:] = L.complete_x(make_state(q_NB_xyzw=q, v_B=(0.4, -0.2, 0.1), p_NB=p, q_NBr_xyzw=q_r,
                                     q_BC_xyzw=quat_from_rot(T_BC[:3, :3]), p_BC=T_BC[:3, 3]))
    rng = np.random.default_rng(4)
    A = rng.normal(size=(L.n, L.n))
    f.P[:] = 1e-8 * np.eye(L.n) + 1e-8 * A @ A.T
    # body (position, attitude, keyframe attitude) and extrinsic errors with cross-correlations
    idx = np.r_[np.arange(EP.start, EP.stop), np.arange(ETH.start, ETH.stop), np.arange(L.eclone, L.eclone + 3),
                np.arange(ETHC.start, ETHC.stop), np.arange(EPC.start, EPC.stop)]
    s = np.array([0.03] * 3 + [0.015] * 3 + [0.01] * 3 + [0.015] * 3 + [0.01] * 3)  # m, rad
    Cr = np.corrcoef(rng.normal(size=(len(idx), len(idx) + 3)))  # strongly correlated
    f.P[np.ix_(idx, idx)] = Cr * np.outer(s, s)
    return f, idx


def test_bilinear_covariance_matches_a_monte_carlo_of_the_nonlinear_vo_model():
    f, idx = _filter()
    x, P, L = f.x, f.P, f.L
    T_hat, _ = measurements.vo_predict(x, f.T_BC, L)
    rng = np.random.default_rng(7)
    n = 40000
    ext = np.isin(idx, np.r_[np.arange(ETHC.start, ETHC.stop), np.arange(EPC.start, EPC.stop)])
    d = rng.multivariate_normal(np.zeros(len(idx)), P[np.ix_(idx, idx)], n)

    def r_of(dsub):
        dx = np.zeros(L.n)
        dx[idx] = dsub
        T, _ = measurements.vo_predict(inject(x, dx, L), f.T_BC, L)
        return se3_log(se3_inv(T_hat) @ T)

    mixed = np.empty((n, 6))
    for k in range(n):
        db, dc = d[k] * ~ext, d[k] * ext
        mixed[k] = r_of(d[k]) - r_of(db) - r_of(dc)
    C_mc = np.cov(mixed.T)
    C = f._extrinsic_bilinear_cov(np.zeros(3), 0.0)
    # sample-covariance entries have a relative standard error of ~sqrt(2/n) = 0.7%; third-order terms ~2%
    scale = np.sqrt(np.outer(np.diag(C), np.diag(C)))
    assert np.all(np.abs(C_mc - C) <= 0.05 * scale), np.round((C_mc - C) / scale, 3)
    # the term is not negligible beside a VO covariance of (1 mrad, 1 mm)^2: more than 10% of it
    assert np.all(np.diag(C)[:3] > 0.1 * 1e-6) and np.all(np.diag(C)[3:] > 0.1 * 1e-6), np.diag(C)
    # the joint (Isserlis) form matters: dropping the cross-covariance term is off by more than the tolerance
    from frontend.mekf import filter as mf
    f.P[np.ix_(idx[~ext], idx[ext])] = 0.0
    f.P[np.ix_(idx[ext], idx[~ext])] = 0.0
    C_ind = f._extrinsic_bilinear_cov(np.zeros(3), 0.0)
    assert np.max(np.abs(C_mc - C_ind) / scale) > 0.1
    assert mf._AD_BASIS.shape == (6, 6, 6)


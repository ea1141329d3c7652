"""Compiled kernels of fast.py against their numpy twins: the VO update (fast.vo_update against
measurements.vo_full / vo_split + update.kalman_update) on random states, covariances and
measurements in every layout the VO model depends on (extrinsics, keyframe clone, time offset with
a shift, consider states), its SE(3) helpers, and the covariance health test of _check_spd."""

import numpy as np
import pytest

from shared.config import VehicleConfig
from shared.geometry import quat_exp, quat_normalize, se3_exp
from frontend.config import FilterConfig
from frontend.mekf import fast, measurements, update
from frontend.mekf.filter import build_params
from frontend.mekf.state import layout_of

VEH = VehicleConfig()
LAYOUTS = [dict(), dict(use_extrinsics=True), dict(keyframe_clone=False, edge_cross_covariance=False),
           dict(use_extrinsics=True, estimate_time_offset=True, global_covariance=True),
           dict(accel_bias_z=False, estimate_time_offset=True)]


def random_case(rng, L):
    x = np.zeros(L.nx)
    x[0:3] = rng.normal(0, 1.0, 3)
    x[3:7] = quat_normalize(rng.normal(size=4))
    x[7:10] = rng.normal(0, 0.5, 3)
    x[10:15] = rng.normal(0, 0.02, 5)
    if L.ext:
        x[15:19] = quat_normalize(np.array([0.5, 0.5, 0.5, 0.5]) + rng.normal(0, 0.05, 4))
        x[19:22] = rng.normal(0, 0.1, 3)
    if L.baz:
        x[L.xbaz] = rng.normal(0, 0.05)
    if L.td:
        x[L.xtd] = rng.normal(0, 0.01)
    x[-5:-1] = quat_normalize(np.array([*rng.normal(0, 0.1, 2), 0.0, 1.0]))
    x[-1] = -1.0
    A = rng.normal(size=(L.n, L.n)) * 0.05
    P = A @ A.T + 1e-4 * np.eye(L.n)
    B = rng.normal(size=(6, 6)) * 0.01
    C6 = B @ B.T + 1e-5 * np.eye(6)
    w_B = rng.normal(0, 0.5, 3)
    return x, P, C6, w_B


def numpy_vo(x, P, T, C6, T_BC, L, w_B, shift, split, gates):
    args = (T, C6, T_BC, L, w_B, shift)
    parts = measurements.vo_split(x, *args) if split else [measurements.vo_full(x, *args)]
    res = []
    for i, gate in enumerate(gates):
        if i > 0:
            parts = measurements.vo_split(x, *args)
        r, H, R = parts[i]
        xn, Pn, ok, d2 = update.kalman_update(x, P, r, H, R, gate, L)
        if ok:
            x, P = xn, Pn
        res.append((ok, d2))
    return x, P, res


@pytest.mark.parametrize("split", [False, True])
@pytest.mark.parametrize("lay", LAYOUTS)
def test_compiled_vo_update_equals_numpy_reference(lay, split):
    cfg = FilterConfig(vo_mode="split" if split else "full", **lay)
    L = layout_of(cfg)
    _, prm = build_params(cfg, VEH, L)
    rng = np.random.default_rng(7)
    T_BC = np.ascontiguousarray(VEH.camera.T_BC, float)
    n_acc = n_gated = 0
    for trial in range(30):
        x, P, C6, w_B = random_case(rng, L)
        shift = float(rng.normal(0, 0.02)) if L.td and trial % 3 else 0.0
        T_hat, _ = measurements.vo_predict(x, T_BC, L, shift, w_B)
        # a measurement near the prediction; every 5th far off and gated (x, P unchanged)
        noise = rng.normal(0, 0.02 if trial % 5 else 1.0, 6)
        T = T_hat @ se3_exp(noise)
        gates = [1e-6 if trial % 5 == 0 else 1e9] * (2 if split else 1)
        xr, Pr, res = numpy_vo(x.copy(), P.copy(), T, C6, T_BC, L, w_B, shift, split, gates)
        xf, Pf, out = x.copy(), P.copy(), np.zeros(4)
        m = fast.vo_update(xf, Pf, np.ascontiguousarray(T), C6, T_BC, w_B, shift, split, gates[0], gates[-1], prm, out)
        assert m == len(res)
        for i, (ok, d2) in enumerate(res):
            assert bool(out[2 * i]) == ok
            assert abs(out[2 * i + 1] - d2) <= 1e-9 * max(1.0, abs(d2))
            n_acc += ok
            n_gated += not ok
        assert np.max(np.abs(xf - xr)) < 1e-12
        assert np.max(np.abs(Pf - Pr)) < 1e-12 * max(1.0, np.abs(P).max())
        assert np.array_equal(Pf, Pf.T)
    assert n_acc > 20 and n_gated >= 6  # both branches exercised


def test_se3_helpers_match_shared_geometry():
    """The kernel's SE(3) log/exp/adjoint against shared.geometry, including the small-angle
    series and angles near pi (every branch of Shepperd's method)."""
    from shared.geometry import se3_adjoint, se3_log

    rng = np.random.default_rng(3)
    for scale in (1e-9, 1e-5, 0.3, 2.0, 3.1):
        for _ in range(20):
            axis = rng.normal(size=3)
            xi = np.concatenate([axis / np.linalg.norm(axis) * scale, rng.normal(size=3)])
            T = se3_exp(xi)
            assert np.max(np.abs(fast._se3_exp(xi) - T)) < 1e-14
            assert np.max(np.abs(fast._se3_log(np.ascontiguousarray(T)) - se3_log(T))) < 1e-12
            assert np.max(np.abs(fast._se3_adjoint(np.ascontiguousarray(T)) - se3_adjoint(T))) < 1e-14
    q = quat_exp(np.array([np.pi - 1e-6, 0.0, 0.0]))
    assert np.isfinite(q).all()


def _numpy_pd(P):
    P = 0.5 * (P + P.T)
    try:
        np.linalg.cholesky(P + np.eye(len(P)) * (1e-15 * max(1.0, float(P.diagonal().max()))))
        return True, P
    except np.linalg.LinAlgError:
        return False, P


def test_symmetrize_check_pd_equals_the_numpy_test():
    """Symmetrisation bitwise as numpy's (P + P^T) / 2; the PD verdict as LAPACK's Cholesky, on
    SPD, singular (a zero block, as right after a reset) and indefinite matrices; False on NaN."""
    rng = np.random.default_rng(5)
    cases = []
    for _ in range(20):
        A = rng.normal(size=(23, 23))
        P = A @ A.T
        P[0, 5] += 1e-13  # not quite symmetric
        cases.append(P)
    Z = cases[0].copy()
    Z[0:3, :] = 0.0
    Z[:, 0:3] = 0.0
    cases.append(Z)  # PSD with exact zeros: passes thanks to the jitter
    w, V = np.linalg.eigh(cases[1])
    cases.append((V * np.where(np.arange(23) == 4, -1e-3, w)) @ V.T)  # one negative eigenvalue
    N = cases[2].copy()
    N[3, 3] = np.nan
    cases.append(N)
    verdicts = []
    for P in cases:
        ok_ref, P_ref = _numpy_pd(P)
        Pf = P.copy()
        ok = fast.symmetrize_check_pd(Pf)
        # LAPACK's potrf passes NaN pivots; the kernel says False and _check_spd then runs the
        # numpy test, so the filter's verdict is numpy's in every case
        assert ok == ok_ref or (not ok and np.isnan(P).any())
        assert np.array_equal(Pf, P_ref, equal_nan=True)
        verdicts.append(ok)
    assert verdicts[-3:] == [True, False, False] and all(verdicts[:20])


def test_vo_update_with_a_finite_pose_that_is_no_rotation_is_gated_not_raised():
    """A VO pose passes the filter's checks when finite; a rotation block that is no rotation
    (zeros, scaled, a reflection) makes no exception in the kernel: gated like the numpy path
    (d2 not finite or beyond the gate), x and P unchanged."""
    cfg = FilterConfig()
    L = layout_of(cfg)
    _, prm = build_params(cfg, VEH, L)
    rng = np.random.default_rng(11)
    x, P, C6, w_B = random_case(rng, L)
    T_BC = np.ascontiguousarray(VEH.camera.T_BC, float)
    gate = 16.8  # chi2.ppf(0.99, 6)
    for R in (np.zeros((3, 3)), 5.0 * np.eye(3), np.diag([1.0, 1.0, -1.0]), np.diag([0.0, 0.0, -1.0])):
        T = np.eye(4)
        T[:3, :3] = R
        with np.errstate(all="ignore"):
            _, _, res = numpy_vo(x.copy(), P.copy(), T, C6, T_BC, L, w_B, 0.0, False, [gate])
        xf, Pf, out = x.copy(), P.copy(), np.zeros(4)
        fast.vo_update(xf, Pf, T, C6, T_BC, w_B, 0.0, False, gate, gate, prm, out)
        assert out[0] == 0.0 and not res[0][0]
        assert np.array_equal(xf, x) and np.array_equal(Pf, P)

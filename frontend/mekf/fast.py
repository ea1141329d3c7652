"""Numba kernels for the fixed-size hot path: propagation, the sonar and accelerometer updates,
processing a run of IMU intervals from the history (on-time steps and delayed-VO replays alike),
the VO update (:func:`vo_update`) and the covariance health test (:func:`symmetrize_check_pd`).

Each kernel is the twin of a numpy reference function (``dynamics.propagate``,
``measurements.sonar`` / ``accel_xy`` / ``vo_full`` / ``vo_split`` + ``update.kalman_update``,
the test of ``RelativeMekf._check_spd``); ``tests/test_mekf_filter.py`` checks that a whole run
agrees with the reference to ~1e-10, ``tests/test_mekf_fast_kernels.py`` the VO and health kernels
one call at a time. Arrays are float64, C-contiguous;
``x`` and ``P`` are updated in place.

``prm`` (float64 array, indices below): ``[mu_over_m, g, gamma, dt_max, sonar_var, accel_var,
gate_chi2_1, gate_chi2_2, sonar_min_cos, use_sonar, use_accel, n_consider, ext (0/1), x index of
b_az (-1: none), its error index, x index of t_d, its error index, error index of the keyframe
clone, drag decimation, x index of the keyframe-image VO error b_K (-1: none), its error index]``
(the layout offsets of :class:`frontend.mekf.state.Layout`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from frontend.mekf.dynamics import MAX_STEPS  # noqa: F401  (a compile-time constant of propagate)

(MU, GRAV, GAMMA, DTMAX, SONVAR, ACCVAR, GATE1, GATE2, MINCOS, USESON, USEACC, NCONS, EXT, XBAZ, EBAZ,
 XTD, ETD, ECLONE, DRAGM, XKF, EKF) = range(21)
NPRM = 21
# sonar / accel status codes (also the indices of the counts arrays)
PENDING, ACCEPTED, GATED, SKIPPED = 0, 1, 2, 3


@njit(cache=True)
def _deriv(x, u, mu, g, ibaz, out):
    """Twin of dynamics.state_derivative (no allocation: R_NB's entries as scalars); ``ibaz``:
    index of b_az in x (-1: none)."""
    qx, qy, qz, qw = x[3], x[4], x[5], x[6]
    nq = qx * qx + qy * qy + qz * qz + qw * qw
    ix, iy, iz, iw = qx / math.sqrt(nq), qy / math.sqrt(nq), qz / math.sqrt(nq), qw / math.sqrt(nq)
    r00 = 1 - 2 * (iy * iy + iz * iz); r01 = 2 * (ix * iy - iz * iw); r02 = 2 * (ix * iz + iy * iw)
    r10 = 2 * (ix * iy + iz * iw); r11 = 1 - 2 * (ix * ix + iz * iz); r12 = 2 * (iy * iz - ix * iw)
    r20 = 2 * (ix * iz - iy * iw); r21 = 2 * (iy * iz + ix * iw); r22 = 1 - 2 * (ix * ix + iy * iy)
    vx, vy, vz = x[7], x[8], x[9]
    wx, wy, wz = u[0] - x[10], u[1] - x[11], u[2] - x[12]
    out[0] = r00 * vx + r01 * vy + r02 * vz
    out[1] = r10 * vx + r11 * vy + r12 * vz
    out[2] = r20 * vx + r21 * vy + r22 * vz
    # 1/2 q (x) [w, 0]  (Hamilton, xyzw)
    out[3] = 0.5 * (qw * wx + qy * wz - qz * wy)
    out[4] = 0.5 * (qw * wy - qx * wz + qz * wx)
    out[5] = 0.5 * (qw * wz + qx * wy - qy * wx)
    out[6] = 0.5 * (-qx * wx - qy * wy - qz * wz)
    out[7] = vy * wz - vz * wy + r20 * g - mu * vx
    out[8] = vz * wx - vx * wz + r21 * g - mu * vy
    out[9] = vx * wy - vy * wx + r22 * g + u[3]
    if ibaz >= 0:
        out[9] -= x[ibaz]
    for i in range(10, x.size):
        out[i] = 0.0


@njit(cache=True)
def _workspace(nx, n):
    """Scratch arrays of the kernels, allocated once per call from Python (``process_intervals``
    reuses them for every interval of its run): a propagation step and a scalar update then
    allocate nothing. Entries: 0 RK4 stages ``k1..k4, y, x_next`` (6 x nx); 1 R_NB (3x3);
    2..5 the 9 x 10 blocks As, Ad, Ad2, E of A and Phi - I; 6 Bs (6x4); 7 Qb (6x6); 8 E M (9 x n);
    9 interpolated inputs u0, um, u1, ua, ub (5 x 4); 10 H (2 x n); 11 H P (2 x n); 12 K^T (2 x n);
    13 (K S)^T (2 x n); 14 dx (n); 15 S, S^-1, R (3 x 2 x 2); 16 r (2)."""
    return (np.empty((6, nx)), np.empty((3, 3)), np.empty((9, 10)), np.empty((9, 10)),
            np.empty((9, 10)), np.empty((9, 10)), np.empty((6, 4)), np.empty((6, 6)), np.empty((9, n)),
            np.empty((5, 4)), np.empty((2, n)), np.empty((2, n)), np.empty((2, n)), np.empty((2, n)),
            np.empty(n), np.empty((3, 2, 2)), np.empty(2))


@njit(cache=True)
def _rot_into(x, o, R):
    """R_NB (3x3, into ``R``) of the quaternion x[o:o+4] (xyzw, normalised here first)."""
    qx, qy, qz, qw = x[o], x[o + 1], x[o + 2], x[o + 3]
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    qx, qy, qz, qw = qx / n, qy / n, qz / n, qw / n
    R[0, 0] = 1 - 2 * (qy * qy + qz * qz); R[0, 1] = 2 * (qx * qy - qz * qw); R[0, 2] = 2 * (qx * qz + qy * qw)
    R[1, 0] = 2 * (qx * qy + qz * qw); R[1, 1] = 1 - 2 * (qx * qx + qz * qz); R[1, 2] = 2 * (qy * qz - qx * qw)
    R[2, 0] = 2 * (qx * qz - qy * qw); R[2, 1] = 2 * (qy * qz + qx * qw); R[2, 2] = 1 - 2 * (qx * qx + qy * qy)


@njit(cache=True)
def _rk4(x, u0, um, u1, dt, mu, g, ibaz, kb):
    """One RK4 step of the true state; ``kb`` (6 x nx) holds the stages; returns ``kb[5]`` (the
    next state, quaternion renormalised)."""
    nx = x.size
    k1 = kb[0]; k2 = kb[1]; k3 = kb[2]; k4 = kb[3]; y = kb[4]; xn = kb[5]
    _deriv(x, u0, mu, g, ibaz, k1)
    for i in range(nx):
        y[i] = x[i] + 0.5 * dt * k1[i]
    _deriv(y, um, mu, g, ibaz, k2)
    for i in range(nx):
        y[i] = x[i] + 0.5 * dt * k2[i]
    _deriv(y, um, mu, g, ibaz, k3)
    for i in range(nx):
        y[i] = x[i] + dt * k3[i]
    _deriv(y, u1, mu, g, ibaz, k4)
    for i in range(nx):
        xn[i] = x[i] + dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    n = math.sqrt(xn[3] ** 2 + xn[4] ** 2 + xn[5] ** 2 + xn[6] ** 2)
    s = -1.0 / n if xn[6] < 0 else 1.0 / n
    for i in range(3, 7):
        xn[i] *= s
    return xn


@njit(cache=True)
def _step(x, P, u0, um, u1, dt, prm, Qd, Gd, ws):
    """One propagation step (dynamics.propagate_step); x, P in place; ``ws`` from
    :func:`_workspace`. A is nonzero only in rows 0..8 and columns 3..11 (and the b_az column), so
    products with A use that 9 x nc block ``As[i, j] = A[i, cols[j]]``, ``cols = [3..11, e_baz]``;
    only columns 3..8 are also rows. Rows and columns of the consider states (no dynamics, no
    noise: Phi is the identity there) change only through E M, i.e. ``P_xc <- Phi P_xc``."""
    n = P.shape[0]
    mu, g, gam = prm[MU], prm[GRAV], prm[GAMMA]
    ebaz = int(prm[EBAZ])
    nc = 10 if ebaz >= 0 else 9
    R, As, Ad, Ad2, E, Bs, Qb, EM = ws[1], ws[2], ws[3], ws[4], ws[5], ws[6], ws[7], ws[8]
    _rot_into(x, 3, R)
    vx, vy, vz = x[7], x[8], x[9]
    wx, wy, wz = um[0] - x[10], um[1] - x[11], um[2] - x[12]
    for i in range(9):  # As[i, j] = A[i, cols[j]]
        for j in range(nc):
            As[i, j] = 0.0
    if nc == 10:
        As[8, 9] = -1.0  # dv_z' = ... - db_az
    # dp row: -R [v]x on dth, R on dv
    for i in range(3):
        As[i, 0] = -(R[i, 1] * vz - R[i, 2] * vy)
        As[i, 1] = -(R[i, 2] * vx - R[i, 0] * vz)
        As[i, 2] = -(R[i, 0] * vy - R[i, 1] * vx)
        As[i, 3] = R[i, 0]; As[i, 4] = R[i, 1]; As[i, 5] = R[i, 2]
    # dth row: -[w]x, -I
    As[3, 1] = wz; As[3, 2] = -wy; As[4, 0] = -wz; As[4, 2] = wx; As[5, 0] = wy; As[5, 1] = -wx
    As[3, 6] = -1.0; As[4, 7] = -1.0; As[5, 8] = -1.0
    # dv row: [R^T g]x on dth, -[w]x - D on dv, -[v]x on db_g
    gx, gy, gz = R[2, 0] * g, R[2, 1] * g, R[2, 2] * g
    As[6, 1] = -gz; As[6, 2] = gy; As[7, 0] = gz; As[7, 2] = -gx; As[8, 0] = -gy; As[8, 1] = gx
    As[6, 3] = -mu; As[6, 4] = wz; As[6, 5] = -wy
    As[7, 3] = -wz; As[7, 4] = -mu; As[7, 5] = wx
    As[8, 3] = wy; As[8, 4] = -wx
    As[6, 7] = vz; As[6, 8] = -vy; As[7, 6] = -vz; As[7, 8] = vx; As[8, 6] = vy; As[8, 7] = -vx
    # Qc = gamma (B G B^T + Q), B rows 3..8: [-I | 0; -[v]x | -e_z]
    for i in range(6):
        for j in range(4):
            Bs[i, j] = 0.0
    Bs[0, 0] = -1.0; Bs[1, 1] = -1.0; Bs[2, 2] = -1.0
    Bs[3, 1] = vz; Bs[3, 2] = -vy; Bs[4, 0] = -vz; Bs[4, 2] = vx; Bs[5, 0] = vy; Bs[5, 1] = -vx
    Bs[5, 3] = -1.0
    # Phi = I + E, E = A dt + (A dt)^2/2 + (A dt)^3/6. A (hence E) is nonzero only in rows 0..8 and
    # columns cols; with Ad = As dt, powers are As-block products (inner index over cols 3..8).
    for i in range(9):
        for j in range(nc):
            Ad[i, j] = As[i, j] * dt
            Ad2[i, j] = 0.0  # (A dt)^2 block: sum over k in 3..8 of A[i, k] A[k, cols[j]]
    for i in range(9):
        for k in range(6):
            a = Ad[i, k]
            if a != 0.0:
                for j in range(nc):
                    Ad2[i, j] += a * Ad[k + 3, j]
    for i in range(9):
        for j in range(nc):
            E[i, j] = Ad[i, j] + 0.5 * Ad2[i, j]
    for i in range(9):  # + (A dt)^3 / 6: the sum, then one division (dynamics.transition's order)
        for j in range(nc):
            s = 0.0
            for k in range(6):
                s += Ad2[i, k] * Ad[k + 3, j]
            E[i, j] += s / 6.0
    # Qc = gamma (B G B^T + Q): block 3..8 plus the diagonal
    for i in range(6):
        for j in range(6):
            s = 0.0
            for k in range(4):
                s += Bs[i, k] * Gd[k] * Bs[j, k]
            Qb[i, j] = gam * s
    # P <- Phi P Phi^T + dt/2 (Phi Qc Phi^T + Qc), Phi M Phi^T = M + E M + (E M)^T + E M E^T,
    # accumulated for M = P + dt/2 Qc, plus dt/2 Qc once more.
    h = 0.5 * dt
    # in place: P <- M = P + dt/2 Qc; then P <- M + E M + (E M)^T + E M E^T + dt/2 Qc
    for i in range(6):
        for j in range(6):
            P[i + 3, j + 3] += h * Qb[i, j]
    for i in range(n):
        P[i, i] += h * gam * Qd[i]
    for i in range(9):  # E (9 x cols) times M rows cols
        for j in range(n):
            EM[i, j] = 0.0
        for k in range(nc):
            a = E[i, k]
            if a != 0.0:
                ck = 3 + k if k < 9 else ebaz
                for j in range(n):
                    EM[i, j] += a * P[ck, j]
    for i in range(9):
        for j in range(n):
            P[i, j] += EM[i, j]
            P[j, i] += EM[i, j]
    for i in range(9):
        for j in range(9):
            s = 0.0
            for k in range(nc):
                s += EM[i, 3 + k if k < 9 else ebaz] * E[j, k]
            P[i, j] += s
    for i in range(6):
        for j in range(6):
            P[i + 3, j + 3] += h * Qb[i, j]
    for i in range(n):
        P[i, i] += h * gam * Qd[i]
    # every increment outside rows/columns 0..8 is mirrored exactly; the 9x9 block's E M E^T is
    # symmetric up to round-off
    for i in range(9):
        for j in range(i + 1, 9):
            v = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = v
            P[j, i] = v
    xn = _rk4(x, u0, um, u1, dt, mu, g, int(prm[XBAZ]), ws[0])
    for i in range(x.size):
        x[i] = xn[i]


@njit(cache=True)
def _lerp(t, ta, ua, tb, ub):
    if tb <= ta:
        return ub.copy()
    s = (t - ta) / (tb - ta)
    return ua + s * (ub - ua)


@njit(cache=True)
def propagate(x, P, t0, t1, ta, ua, tb, ub, prm, Qd, Gd):
    """Twin of dynamics.propagate (in place). ``ua``, ``ub``: 4-vectors [w_m, a_z]."""
    _propagate(x, P, t0, t1, ta, ua, tb, ub, prm, Qd, Gd, _workspace(x.size, P.shape[0]))


@njit(cache=True)
def _propagate(x, P, t0, t1, ta, ua, tb, ub, prm, Qd, Gd, ws):
    span = t1 - t0
    if span <= 0.0:
        return
    m = int(math.ceil(min(span / prm[DTMAX], MAX_STEPS) - 1e-9))  # bounded whatever the gap
    if m < 1:
        m = 1
    h = span / m
    U = ws[9]
    u0 = U[0]; um = U[1]; u1 = U[2]
    for i in range(m):
        s0 = t0 + i * h
        _lerp_into(u0, s0, ta, ua, tb, ub)
        _lerp_into(um, s0 + 0.5 * h, ta, ua, tb, ub)
        _lerp_into(u1, s0 + h, ta, ua, tb, ub)
        _step(x, P, u0, um, u1, h, prm, Qd, Gd, ws)


@njit(cache=True)
def _lerp_into(out, t, ta, ua, tb, ub):
    if tb <= ta:
        for j in range(4):
            out[j] = ub[j]
        return
    s = (t - ta) / (tb - ta)
    for j in range(4):
        out[j] = ua[j] + s * (ub[j] - ua[j])


@njit(cache=True)
def _inject(x, dx, prm):
    """Twin of state.inject (in place)."""
    for i in range(3):
        x[i] += dx[i]
    for i in range(7, 10):
        x[i] += dx[i - 1]
    for i in range(10, 15):
        x[i] += dx[i - 1]
    _qright(x, 3, dx[3], dx[4], dx[5])
    if prm[EXT] > 0:  # extrinsics
        _qright(x, 15, dx[14], dx[15], dx[16])
        for i in range(19, 22):
            x[i] += dx[i - 2]
    if prm[XBAZ] >= 0:
        x[int(prm[XBAZ])] += dx[int(prm[EBAZ])]
    if prm[XTD] >= 0:
        x[int(prm[XTD])] += dx[int(prm[ETD])]
    if prm[XKF] >= 0:  # keyframe-image VO error b_K (additive; the flag after it is not touched)
        xk, ek = int(prm[XKF]), int(prm[EKF])
        for i in range(6):
            x[xk + i] += dx[ek + i]
    c = int(prm[ECLONE])
    if c >= 0:  # keyframe clones -> q_NBr (x[-5:-1]) and d_node (x[-1])
        _qright(x, x.size - 5, dx[c], dx[c + 1], dx[c + 2])
        x[x.size - 1] += dx[c + 3]


@njit(cache=True)
def _qright(x, o, a, b, c):
    th = math.sqrt(a * a + b * b + c * c)
    if th < 1e-8:
        k = 0.5 - th * th / 48.0
    else:
        k = math.sin(0.5 * th) / th
    ex, ey, ez, ew = k * a, k * b, k * c, math.cos(0.5 * th)
    px, py, pz, pw = x[o], x[o + 1], x[o + 2], x[o + 3]
    qx = pw * ex + px * ew + py * ez - pz * ey
    qy = pw * ey - px * ez + py * ew + pz * ex
    qz = pw * ez + px * ey - py * ex + pz * ew
    qw = pw * ew - px * ex - py * ey - pz * ez
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    s = -1.0 / n if qw < 0 else 1.0 / n
    x[o] = qx * s; x[o + 1] = qy * s; x[o + 2] = qz * s; x[o + 3] = qw * s


@njit(cache=True)
def kalman_update(x, P, r, H, R, gate, nc, prm):
    """Twin of update.kalman_update (in place) for m = 1 or 2 measurements; the last ``nc`` states
    are consider states (zero gain rows). Returns (accepted, d2)."""
    return _kalman(x, P, r, H, R, gate, nc, prm, _workspace(x.size, P.shape[0]))


@njit(cache=True)
def _kalman(x, P, r, H, R, gate, nc, prm, ws):
    """:func:`kalman_update` with the scratch arrays of ``ws``.

    Joseph form in rank-m arithmetic: ``P <- P - K (H P) - (K (H P))^T + K S K^T``, which is
    exactly ``(I - K H) P (I - K H)^T + K R K^T`` for any K (``S = H P H^T + R``). The consider
    states' gain rows are zero, so their block of P is unchanged (only their correlations move):
    the rows of the consider states are not visited.
    """
    n = P.shape[0]
    m = r.size
    nk = n - int(nc)  # states with a gain
    HP, Kt, KSt, dx, SS = ws[11], ws[12], ws[13], ws[14], ws[15]
    S = SS[0]; Si = SS[1]
    for i in range(m):
        for j in range(n):
            HP[i, j] = 0.0
        for k in range(n):
            a = H[i, k]
            if a != 0.0:
                for j in range(n):
                    HP[i, j] += a * P[k, j]
    for i in range(m):
        for j in range(m):
            s = R[i, j]
            for k in range(n):
                s += HP[i, k] * H[j, k]
            S[i, j] = s
    if m == 1:
        Si[0, 0] = 1.0 / S[0, 0]
    else:
        s01 = 0.5 * (S[0, 1] + S[1, 0])
        det = S[0, 0] * S[1, 1] - s01 * s01
        Si[0, 0] = S[1, 1] / det; Si[1, 1] = S[0, 0] / det
        Si[0, 1] = -s01 / det; Si[1, 0] = -s01 / det
    d2 = 0.0
    for i in range(m):
        for j in range(m):
            d2 += r[i] * Si[i, j] * r[j]
    if not np.isfinite(d2) or d2 > gate:
        return False, d2
    for j in range(m):  # K^T: K = P H^T S^-1, zero on the consider rows
        for i in range(n):
            Kt[j, i] = 0.0
        for i in range(nk):
            s = 0.0
            for k in range(m):
                s += HP[k, i] * Si[k, j]
            Kt[j, i] = s
    for j in range(m):  # (K S)^T
        for i in range(n):
            s = 0.0
            for k in range(m):
                s += Kt[k, i] * S[k, j]
            KSt[j, i] = s
    # (I - K H) P (I - K H)^T + K R K^T = P - K HP - (K HP)^T + K S K^T for any gain K: upper
    # triangle (rows with a gain; the consider block is unchanged), term by term in the order of
    # the measurement index k, then mirrored.
    if m == 2:  # both terms in one pass over the row (the same additions in the same order),
        for i in range(nk):  # each entry mirrored as it is written
            a0, c0, d0 = Kt[0, i], HP[0, i], KSt[0, i]
            a1, c1, d1 = Kt[1, i], HP[1, i], KSt[1, i]
            for j in range(i, n):
                v = (P[i, j] + (-a0 * HP[0, j] - Kt[0, j] * c0 + d0 * Kt[0, j])) + (
                    -a1 * HP[1, j] - Kt[1, j] * c1 + d1 * Kt[1, j])
                P[i, j] = v
                P[j, i] = v
    else:
        for i in range(nk):
            for k in range(m):
                a = Kt[k, i]
                c = HP[k, i]
                d = KSt[k, i]
                for j in range(i, n):
                    P[i, j] += -a * HP[k, j] - Kt[k, j] * c + d * Kt[k, j]
            for j in range(i + 1, n):
                P[j, i] = P[i, j]
    for i in range(nk, n):  # the consider block (unchanged): mirrored as before
        for j in range(i + 1, n):
            P[j, i] = P[i, j]
    for i in range(n):
        s = 0.0
        for k in range(m):
            s += Kt[k, i] * r[k]
        dx[i] = s
    _inject(x, dx, prm)
    return True, d2


@njit(cache=True)
def sonar_update(x, P, z, prm):
    """Twin of measurements.sonar + kalman_update. Returns a status code."""
    return _sonar(x, P, z, prm, _workspace(x.size, P.shape[0]))


@njit(cache=True)
def _sonar(x, P, z, prm, ws):
    n = P.shape[0]
    R = ws[1]
    _rot_into(x, 3, R)
    c = R[2, 2]
    if c < prm[MINCOS]:
        return SKIPPED
    alt = -(x[2] + x[x.size - 1])
    H = ws[10][0:1]
    for j in range(n):
        H[0, j] = 0.0
    H[0, 2] = -1.0 / c
    ec = int(prm[ECLONE])
    if ec >= 0:
        H[0, ec + 3] = -1.0 / c
    k = alt / (c * c)
    # r3^T [e3]x = [R[2,1], -R[2,0], 0]
    H[0, 3] = k * R[2, 1]
    H[0, 4] = -k * R[2, 0]
    r = ws[16][0:1]
    r[0] = z - alt / c
    Rm = ws[15][2][0:1, 0:1]
    Rm[0, 0] = prm[SONVAR]
    ok, d2 = _kalman(x, P, r, H, Rm, prm[GATE1], prm[NCONS], prm, ws)
    return ACCEPTED if ok else GATED


@njit(cache=True)
def accel_update(x, P, ax, ay, prm):
    """Twin of measurements.accel_xy + kalman_update. Returns a status code."""
    return _accel(x, P, ax, ay, prm, _workspace(x.size, P.shape[0]))


@njit(cache=True)
def _accel(x, P, ax, ay, prm, ws):
    n = P.shape[0]
    mu = prm[MU]
    H = ws[10]
    for i in range(2):
        for j in range(n):
            H[i, j] = 0.0
    H[0, 6] = -mu; H[1, 7] = -mu; H[0, 12] = 1.0; H[1, 13] = 1.0
    r = ws[16]
    r[0] = ax - (-mu * x[7] + x[13])
    r[1] = ay - (-mu * x[8] + x[14])
    Rm = ws[15][2]
    Rm[0, 0] = prm[ACCVAR]; Rm[1, 1] = prm[ACCVAR]
    Rm[0, 1] = 0.0; Rm[1, 0] = 0.0
    ok, d2 = _kalman(x, P, r, H, Rm, prm[GATE2], prm[NCONS], prm, ws)
    return ACCEPTED if ok else GATED


@njit(cache=True)
def process_intervals(k0, k1, x, P, imu_t, imu_u, cap, son_t, son_z, son_first, son_count,
                      son_status, son_cap, acc_status, snap_x, snap_P, son_counts, acc_counts, prm, Qd, Gd):
    """Process IMU intervals k0..k1 (global indices, slot = k % cap) from the state at t_{k0-1}.

    Interval k = (t_{k-1}, t_k]: sonar samples with t < t_k in order (propagate to each, update),
    propagate to t_k, x/y accelerometer update with sample k (with decimation m = prm[DRAGM] > 1:
    only when k % m == 0, with the mean of samples k-m+1..k; otherwise SKIPPED), sonar samples at
    t_k. The state after
    interval k is stored in snap_x/snap_P[k % cap]. Status arrays record each measurement's outcome
    and the counts are corrected when a replay changes it. One set of scratch arrays serves every
    interval of the run (no allocation per interval).
    """
    ws = _workspace(x.size, P.shape[0])
    ua = ws[9][3]; ub = ws[9][4]
    for k in range(k0, k1 + 1):
        a = (k - 1) % cap
        b = k % cap
        ta, tb = imu_t[a], imu_t[b]
        ua[:3] = imu_u[a, :3]; ua[3] = imu_u[a, 5]
        ub[:3] = imu_u[b, :3]; ub[3] = imu_u[b, 5]
        t = ta
        first, cnt = son_first[b], son_count[b]
        done_accel = False
        for j in range(first, first + cnt + 1):
            if j < first + cnt:
                s = j % son_cap
                ts = son_t[s]
            else:
                s = -1
                ts = tb
            if ts >= tb and not done_accel:
                _propagate(x, P, t, tb, ta, ua, tb, ub, prm, Qd, Gd, ws)
                t = tb
                st = SKIPPED
                if prm[USEACC] > 0:
                    m = int(prm[DRAGM])
                    if m <= 1:
                        st = _accel(x, P, imu_u[b, 3], imu_u[b, 4], prm, ws)
                    elif k % m == 0 and k >= m - 1:
                        sx = 0.0
                        sy = 0.0
                        for i in range(m):
                            sx += imu_u[(k - i) % cap, 3]
                            sy += imu_u[(k - i) % cap, 4]
                        st = _accel(x, P, sx / m, sy / m, prm, ws)
                if acc_status[b] != PENDING:
                    acc_counts[acc_status[b]] -= 1
                acc_status[b] = st
                acc_counts[st] += 1
                done_accel = True
            if s < 0:
                break
            _propagate(x, P, t, ts, ta, ua, tb, ub, prm, Qd, Gd, ws)
            t = max(t, ts)
            st = SKIPPED
            if prm[USESON] > 0:
                st = _sonar(x, P, son_z[s], prm, ws)
            if son_status[s] != PENDING:
                son_counts[son_status[s]] -= 1
            son_status[s] = st
            son_counts[st] += 1
        snap_x[b, :] = x
        snap_P[b, :, :] = P


# ---------------------------------------------------------------------------------------------
# VO update: twin of measurements.vo_full / vo_split + update.kalman_update (m = 3 or 6)
# ---------------------------------------------------------------------------------------------
# Small dense helpers (explicit loops: no BLAS call for 3x3 .. 6x6 products). error_model="numpy":
# a division by zero (a finite VO pose whose rotation block is no rotation) gives inf / NaN as in
# numpy, so the update is gated (d2 not finite) instead of raising.

@njit(cache=True, error_model="numpy")
def _mm(A, B):
    """A @ B (small dense)."""
    n, k = A.shape
    m = B.shape[1]
    C = np.zeros((n, m))
    for i in range(n):
        for l in range(k):
            a = A[i, l]
            for j in range(m):
                C[i, j] += a * B[l, j]
    return C


@njit(cache=True, error_model="numpy")
def _rot(x, o):
    """R (3x3) of the quaternion x[o:o+4] (xyzw, normalised first): shared.geometry.quat_to_rot."""
    R = np.empty((3, 3))
    _rot_into(x, o, R)
    return R


@njit(cache=True, error_model="numpy")
def _se3(R, p0, p1, p2):
    T = np.eye(4)
    for i in range(3):
        for j in range(3):
            T[i, j] = R[i, j]
    T[0, 3], T[1, 3], T[2, 3] = p0, p1, p2
    return T


@njit(cache=True, error_model="numpy")
def _se3_inv(T):
    """shared.geometry.se3_inv: (R^T, -R^T p)."""
    Ti = np.eye(4)
    for i in range(3):
        for j in range(3):
            Ti[i, j] = T[j, i]
    for i in range(3):
        Ti[i, 3] = -(T[0, i] * T[0, 3] + T[1, i] * T[1, 3] + T[2, i] * T[2, 3])
    return Ti


@njit(cache=True, error_model="numpy")
def _skew(a, b, c):
    K = np.zeros((3, 3))
    K[0, 1] = -c; K[0, 2] = b; K[1, 0] = c; K[1, 2] = -a; K[2, 0] = -b; K[2, 1] = a
    return K


@njit(cache=True, error_model="numpy")
def _so3_V(p0, p1, p2, left):
    """``left``: the V matrix of the SE(3) exponential (shared.geometry._se3_V); else the
    Rodrigues rotation (so3_exp): I + A K + B K^2 with the same small-angle series."""
    th2 = p0 * p0 + p1 * p1 + p2 * p2
    K = _skew(p0, p1, p2)
    K2 = _mm(K, K)
    if left:
        if th2 < 1e-8:
            a, b = 0.5, 1.0 / 6.0
        else:
            th = math.sqrt(th2)
            a, b = (1.0 - math.cos(th)) / th2, (th - math.sin(th)) / (th2 * th)
    else:
        if th2 < 1e-8:
            a = 1.0 - th2 / 6.0 + th2 * th2 / 120.0
            b = 0.5 - th2 / 24.0 + th2 * th2 / 720.0
        else:
            th = math.sqrt(th2)
            a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    M = np.eye(3)
    for i in range(3):
        for j in range(3):
            M[i, j] += a * K[i, j] + b * K2[i, j]
    return M


@njit(cache=True, error_model="numpy")
def _se3_exp(xi):
    """shared.geometry.se3_exp: [omega, v] -> T."""
    R = _so3_V(xi[0], xi[1], xi[2], False)
    V = _so3_V(xi[0], xi[1], xi[2], True)
    t0 = V[0, 0] * xi[3] + V[0, 1] * xi[4] + V[0, 2] * xi[5]
    t1 = V[1, 0] * xi[3] + V[1, 1] * xi[4] + V[1, 2] * xi[5]
    t2 = V[2, 0] * xi[3] + V[2, 1] * xi[4] + V[2, 2] * xi[5]
    return _se3(R, t0, t1, t2)


@njit(cache=True, error_model="numpy")
def _solve(A, B):
    """X with A X = B (A m x m, B m x k): Gaussian elimination with partial pivoting (the
    algorithm of LAPACK gesv behind np.linalg.solve). A and B are not modified."""
    m = A.shape[0]
    k = B.shape[1]
    M = A.copy()
    X = B.copy()
    for c in range(m):
        p = c
        for i in range(c + 1, m):
            if abs(M[i, c]) > abs(M[p, c]):
                p = i
        if p != c:
            for j in range(m):
                M[c, j], M[p, j] = M[p, j], M[c, j]
            for j in range(k):
                X[c, j], X[p, j] = X[p, j], X[c, j]
        d = M[c, c]
        for i in range(c + 1, m):
            f = M[i, c] / d
            if f != 0.0:
                for j in range(c + 1, m):
                    M[i, j] -= f * M[c, j]
                for j in range(k):
                    X[i, j] -= f * X[c, j]
    for c in range(m - 1, -1, -1):
        d = M[c, c]
        for j in range(k):
            s = X[c, j]
            for i in range(c + 1, m):
                s -= M[c, i] * X[i, j]
            X[c, j] = s / d
    return X


@njit(cache=True, error_model="numpy")
def _se3_log(T):
    """shared.geometry.se3_log: T -> [omega, v]; the rotation through the quaternion
    (quat_from_rot, Shepperd, w >= 0; then quat_log), v = V(omega)^-1 t."""
    tr = T[0, 0] + T[1, 1] + T[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        qx, qy, qz, qw = (T[2, 1] - T[1, 2]) / s, (T[0, 2] - T[2, 0]) / s, (T[1, 0] - T[0, 1]) / s, 0.25 * s
    elif T[0, 0] > T[1, 1] and T[0, 0] > T[2, 2]:
        s = 2.0 * math.sqrt(1.0 + T[0, 0] - T[1, 1] - T[2, 2])
        qx, qy, qz, qw = 0.25 * s, (T[0, 1] + T[1, 0]) / s, (T[0, 2] + T[2, 0]) / s, (T[2, 1] - T[1, 2]) / s
    elif T[1, 1] > T[2, 2]:
        s = 2.0 * math.sqrt(1.0 + T[1, 1] - T[0, 0] - T[2, 2])
        qx, qy, qz, qw = (T[0, 1] + T[1, 0]) / s, 0.25 * s, (T[1, 2] + T[2, 1]) / s, (T[0, 2] - T[2, 0]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + T[2, 2] - T[0, 0] - T[1, 1])
        qx, qy, qz, qw = (T[0, 2] + T[2, 0]) / s, (T[1, 2] + T[2, 1]) / s, 0.25 * s, (T[1, 0] - T[0, 1]) / s
    for _ in range(2):  # quat_normalize, twice (quat_from_rot, then quat_log)
        n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        sg = -1.0 / n if qw < 0 else 1.0 / n
        qx, qy, qz, qw = qx * sg, qy * sg, qz * sg, qw * sg
    nv = math.sqrt(qx * qx + qy * qy + qz * qz)
    if nv < 1e-12:
        f = 2.0
    else:
        f = 2.0 * math.atan2(nv, qw) / nv
    xi = np.empty(6)
    xi[0], xi[1], xi[2] = f * qx, f * qy, f * qz
    t = np.empty((3, 1))
    t[0, 0], t[1, 0], t[2, 0] = T[0, 3], T[1, 3], T[2, 3]
    v = _solve(_so3_V(xi[0], xi[1], xi[2], True), t)
    xi[3], xi[4], xi[5] = v[0, 0], v[1, 0], v[2, 0]
    return xi


@njit(cache=True, error_model="numpy")
def _se3_adjoint(T):
    """shared.geometry.se3_adjoint, [omega, v] order: [[R, 0], [[p]x R, R]]."""
    Ad = np.zeros((6, 6))
    for i in range(3):
        for j in range(3):
            Ad[i, j] = T[i, j]
            Ad[i + 3, j + 3] = T[i, j]
    K = _skew(T[0, 3], T[1, 3], T[2, 3])
    for i in range(3):
        for j in range(3):
            s = 0.0
            for k in range(3):
                s += K[i, k] * T[k, j]
            Ad[i + 3, j] = s
    return Ad


@njit(cache=True, error_model="numpy")
def _vo_model(x, T_meas, T_BC_fixed, w_B, shift, prm, n, G):
    """Twin of measurements.vo_predict + vo_full (``G``: its ``G_kf``, 6x6, read only with the
    keyframe-image error): returns ``(r (6), H (6 x n), T_hat)``."""
    nx = x.size
    if prm[EXT] > 0:
        T_BC = _se3(_rot(x, 15), x[19], x[20], x[21])
    else:
        T_BC = T_BC_fixed.copy()
    R_NB = _rot(x, 3)
    T_NB = _se3(R_NB, x[0], x[1], x[2])
    xi = np.empty(6)  # body twist [w_B, v_B]
    xi[0], xi[1], xi[2], xi[3], xi[4], xi[5] = w_B[0], w_B[1], w_B[2], x[7], x[8], x[9]
    if shift != 0.0:
        T_NB = _mm(T_NB, _se3_exp(shift * xi))
    T_NCr = _mm(_se3(_rot(x, nx - 5), 0.0, 0.0, 0.0), T_BC)
    T_hat = _mm(_mm(_se3_inv(T_NCr), T_NB), T_BC)
    T_hat_inv = _se3_inv(T_hat)
    r = _se3_log(_mm(T_hat_inv, T_meas))
    Ad_CB = _se3_adjoint(_se3_inv(T_BC))
    Ad_inv = _se3_adjoint(T_hat_inv)
    M = Ad_CB
    if shift != 0.0:
        M = _mm(Ad_CB, _se3_adjoint(_se3_exp(-shift * xi)))
    H = np.zeros((6, n))
    for i in range(6):
        for j in range(3):
            H[i, 3 + j] = M[i, j]  # dth
            H[i, j] = M[i, 3] * R_NB[j, 0] + M[i, 4] * R_NB[j, 1] + M[i, 5] * R_NB[j, 2]  # dp: M_v R_NB^T
    if shift != 0.0:
        for i in range(6):
            for j in range(3):
                H[i, 6 + j] += shift * Ad_CB[i, 3 + j]
                H[i, 9 + j] -= shift * Ad_CB[i, j]
    if prm[EXT] > 0:  # Mc = I - Ad_inv on [dth_c, R_BC^T dp_c]
        for i in range(6):
            for j in range(3):
                H[i, 14 + j] = (1.0 if i == j else 0.0) - Ad_inv[i, j]
                s = 0.0
                for k in range(3):
                    s += ((1.0 if i == 3 + k else 0.0) - Ad_inv[i, 3 + k]) * T_BC[j, k]
                H[i, 17 + j] = s
    ec = int(prm[ECLONE])
    if ec >= 0:
        AA = _mm(Ad_inv, Ad_CB)
        for i in range(6):
            for j in range(3):
                H[i, ec + j] = -AA[i, j]
    et = int(prm[ETD])
    if et >= 0:
        for i in range(6):
            s = 0.0
            for k in range(6):
                s += Ad_CB[i, k] * xi[k]
            H[i, et] = s
    if prm[XKF] >= 0:  # keyframe-image VO error: r = Log(T^^-1 T_meas) - G b^_K, H = G on db_K
        xk, ek = int(prm[XKF]), int(prm[EKF])
        for i in range(6):
            s = 0.0
            for k in range(6):
                s += G[i, k] * x[xk + k]
                H[i, ek + k] = G[i, k]
            r[i] -= s
    return r, H, T_hat


@njit(cache=True, error_model="numpy")
def _kalman_m(x, P, r, H, R, gate, prm):
    """Twin of update.kalman_update for any m (here 3 or 6): ``S = H P H^T + R`` (symmetrised
    for the solve), gate on ``d2 = r^T S^-1 r``, ``K = P H^T S^-1`` (zero rows for the last
    ``prm[NCONS]`` consider states), Joseph form in rank-m arithmetic as in :func:`_kalman`
    (``P - K H P - (K H P)^T + K S K^T``, upper triangle then mirrored), injection. In place;
    returns (accepted, d2)."""
    n = P.shape[0]
    m = r.size
    nk = n - int(prm[NCONS])
    HP = np.zeros((m, n))
    for i in range(m):
        for k in range(n):
            a = H[i, k]
            if a != 0.0:
                for j in range(n):
                    HP[i, j] += a * P[k, j]
    S = np.empty((m, m))
    for i in range(m):
        for j in range(m):
            s = 0.0
            for k in range(n):
                s += HP[i, k] * H[j, k]
            S[i, j] = s + R[i, j]
    Ss = np.empty((m, m))
    for i in range(m):
        for j in range(m):
            Ss[i, j] = 0.5 * (S[i, j] + S[j, i])
    B = np.empty((m, n + 1))  # [r | H P]
    for i in range(m):
        B[i, 0] = r[i]
        for j in range(n):
            B[i, j + 1] = HP[i, j]
    X = _solve(Ss, B)
    d2 = 0.0
    for i in range(m):
        d2 += r[i] * X[i, 0]
    if not np.isfinite(d2) or d2 > gate:
        return False, d2
    Kt = np.zeros((m, n))  # K^T = S^-1 H P on the states with a gain
    for k in range(m):
        for i in range(nk):
            Kt[k, i] = X[k, i + 1]
    KSt = np.zeros((m, n))  # (K S)^T
    for j in range(m):
        for i in range(nk):
            s = 0.0
            for k in range(m):
                s += Kt[k, i] * Ss[k, j]
            KSt[j, i] = s
    for i in range(nk):
        for j in range(i, n):
            s = 0.0
            for k in range(m):
                s += -Kt[k, i] * HP[k, j] - Kt[k, j] * HP[k, i] + KSt[k, i] * Kt[k, j]
            P[i, j] += s
    for i in range(n):
        for j in range(i + 1, n):
            P[j, i] = P[i, j]
    dx = np.zeros(n)
    for i in range(nk):
        s = 0.0
        for k in range(m):
            s += Kt[k, i] * r[k]
        dx[i] = s
    _inject(x, dx, prm)
    return True, d2


_EYE6 = np.eye(6)  # (a compile-time constant of the kernels)


@njit(cache=True, error_model="numpy")
def vo_update_kf(x, P, T_meas, C6, G6, T_BC_fixed, w_B, shift, gate6, prm, out):
    """The full VO update with the keyframe-image error's ``G_kf = G6`` (measurements.vo_full's):
    twin of vo_full + update.kalman_update. In place; ``out[0], out[1]``: accepted (1/0), d2."""
    r, H, _ = _vo_model(x, T_meas, T_BC_fixed, w_B, shift, prm, P.shape[0], G6)
    ok, d2 = _kalman_m(x, P, r, H, C6, gate6, prm)
    out[0], out[1] = 1.0 if ok else 0.0, d2
    return 1


@njit(cache=True, error_model="numpy")
def vo_update(x, P, T_meas, C6, T_BC_fixed, w_B, shift, split, gate6, gate3, prm, out):
    """Twin of RelativeMekf._apply_vo's updates (measurements.vo_full, or vo_split's position then
    attitude update at the state after it, each through update.kalman_update). In place.
    ``out[2 i], out[2 i + 1]``: accepted (1/0) and d2 of update i; returns the number of updates."""
    n = P.shape[0]
    if not split:
        r, H, _ = _vo_model(x, T_meas, T_BC_fixed, w_B, shift, prm, n, _EYE6)
        ok, d2 = _kalman_m(x, P, r, H, C6, gate6, prm)
        out[0], out[1] = 1.0 if ok else 0.0, d2
        return 1
    # position: r_p = t_meas - t^ (in Cr), H_p = R^_CrC H6_v, R_p = R_meas S_vv R_meas^T
    r6, H6, T_hat = _vo_model(x, T_meas, T_BC_fixed, w_B, shift, prm, n, _EYE6)
    rp = np.empty(3)
    Hp = np.zeros((3, n))
    Rp = np.empty((3, 3))
    for i in range(3):
        rp[i] = T_meas[i, 3] - T_hat[i, 3]
        for k in range(3):
            a = T_hat[i, k]
            for j in range(n):
                Hp[i, j] += a * H6[3 + k, j]
    Rm = np.ascontiguousarray(T_meas[:3, :3])
    RS = _mm(Rm, np.ascontiguousarray(C6[3:6, 3:6]))
    Rp0 = _mm(RS, np.ascontiguousarray(Rm.T))
    for i in range(3):
        for j in range(3):
            Rp[i, j] = 0.5 * (Rp0[i, j] + Rp0[j, i])
    ok, d2 = _kalman_m(x, P, rp, Hp, Rp, gate3, prm)
    out[0], out[1] = 1.0 if ok else 0.0, d2
    # attitude at the state after the position update: r_q = Log(R^^T R_meas), R_q = S_ww
    r6, H6, _ = _vo_model(x, T_meas, T_BC_fixed, w_B, shift, prm, n, _EYE6)
    ok, d2 = _kalman_m(x, P, np.ascontiguousarray(r6[:3]), np.ascontiguousarray(H6[:3]),
                       np.ascontiguousarray(C6[:3, :3]), gate3, prm)
    out[2], out[3] = 1.0 if ok else 0.0, d2
    return 2


@njit(cache=True, error_model="numpy")
def symmetrize_check_pd(P):
    """Twin of the test in RelativeMekf._check_spd: ``P <- (P + P^T) / 2`` in place (bitwise the
    numpy expression), then True if ``P + 1e-15 max(1, max diag P) I`` has a Cholesky factor
    (every pivot positive and finite; LAPACK potrf's criterion), False otherwise (the caller
    repairs P)."""
    n = P.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            v = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = v
            P[j, i] = v
    dmax = 1.0
    for i in range(n):
        if P[i, i] > dmax:
            dmax = P[i, i]
    jit = 1e-15 * dmax
    L = np.zeros((n, n))
    for j in range(n):
        s = P[j, j] + jit
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:  # (also NaN)
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            s = P[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
    return True

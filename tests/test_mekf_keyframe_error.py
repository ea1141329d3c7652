"""The keyframe-image VO error state db_K of the relative MEKF (``[filter] vo_keyframe_error``,
shared/MODEL.md "Keyframe-image VO error"): the VO model's Jacobian on db_K against finite
differences of a nonlinear measurement function written here from shared.geometry only; the
compiled kernels against the numpy reference with the block on; the lazy initialisation at the
first estimate against a keyframe against a Kalman update written out here; the reset; delayed
replays; the block off as a no-op (the outputs of the code before the block, stored); and the
filter's consistency on VO errors with a known keyframe-shared part (rho), with the block (inside
the chi-square interval) and without it (overconfident)."""

from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from shared.config import ConfigError, VehicleConfig, loads
from shared.geometry import (euler_zyx_from_rot, quat_from_rot, quat_to_rot, se3, se3_exp, se3_inv, se3_log, so3_exp, so3_log)
from frontend.config import FilterConfig, FrontendConfig
from frontend.mekf import fast, measurements, update
from frontend.mekf.filter import VoMeasurement, _AppliedVo, build_params
from frontend.mekf.recorder import FilterRecorder
from frontend.mekf.state import Layout, layout_of
from tools.synthetic import modelsim
from tools.synthetic.vo import SyntheticVoConfig, node_frames, relative_truth
from conftest import model_filter as make, model_flight, num_jac, random_true_state, rel_err

VEH = VehicleConfig()
DATA = Path(__file__).parent / "data"

LAYOUTS = {
    "kf": Layout(kf_error=True),  # the default filter's states + db_K
    "kf-all": Layout(ext=True, baz=True, td=True, clone=True, edge_clone=True, glob=True, kf_error=True),
    "kf-noclone": Layout(baz=False, clone=False, kf_error=True),
}


# ------------------------------------------------------------------ independent model
def offsets(L):
    """(true-state index of b_K, error index of db_K, error index of the clone) counted here."""
    nb, ne = (22, 20) if L.ext else (15, 14)
    opt = int(L.baz) + int(L.td)
    return nb + opt, ne + opt, (ne + opt + 6 if L.clone else -1)


def boxplus(x, dx, L):
    """True state from nominal + error: additive blocks, right-multiplied rotations."""
    xk, ek, ec = offsets(L)
    y = np.array(x, float)
    y[0:3] += dx[0:3]
    y[3:7] = quat_from_rot(quat_to_rot(x[3:7]) @ so3_exp(dx[3:6]))
    y[7:15] += dx[6:14]
    if L.ext:
        y[15:19] = quat_from_rot(quat_to_rot(x[15:19]) @ so3_exp(dx[14:17]))
        y[19:22] += dx[17:20]
    j, e = (22, 20) if L.ext else (15, 14)
    for _ in range(int(L.baz) + int(L.td)):
        y[j] += dx[e]
        j, e = j + 1, e + 1
    y[xk:xk + 6] += dx[ek:ek + 6]
    if ec >= 0:
        y[-5:-1] = quat_from_rot(quat_to_rot(x[-5:-1]) @ so3_exp(dx[ec:ec + 3]))
        y[-1] += dx[ec + 3]
    return y


def measured_pose(x, T_BC, L, w_m, tau, G=None):
    """What the VO measures without its independent noise: the camera in the keyframe camera at the
    image's true time, times the keyframe image's error, ``T_CrC Exp(G b_K)`` (G None: I6)."""
    xk = offsets(L)[0]
    if L.ext:
        T_BC = se3(quat_to_rot(x[15:19]), x[19:22])
    T_NB = se3(quat_to_rot(x[3:7]), x[0:3])
    if L.td:
        t_d = x[(22 if L.ext else 15) + int(L.baz)]
        T_NB = T_NB @ se3_exp((t_d - tau) * np.concatenate([w_m - x[10:13], x[7:10]]))
    T_NCr = se3(quat_to_rot(x[-5:-1]), np.zeros(3)) @ T_BC
    b = x[xk:xk + 6] if G is None else G @ x[xk:xk + 6]
    return se3_inv(T_NCr) @ T_NB @ T_BC @ se3_exp(b)


def random_sqrt_cov(rng, rho=0.5):
    """``sqrt(rho) C^(1/2)`` of a random VO-like covariance (the "scaled" model's G), symmetric."""
    A = rng.normal(size=(6, 6)) * np.r_[[2e-3] * 3, [4e-3] * 3][:, None]
    w, V = np.linalg.eigh(A @ A.T + 1e-6 * np.eye(6))
    return (V * np.sqrt(rho * w)) @ V.T


@pytest.mark.parametrize("scaled", [False, True])
@pytest.mark.parametrize("name", list(LAYOUTS))
def test_vo_jacobian_on_the_keyframe_error_matches_finite_differences(name, scaled):
    """H (whole row block, db_K's I6 included) against central differences of
    ``Log(h(x^)^-1 h(x^ (+) dx))``, h = :func:`measured_pose`. At b^_K = 0 the model is exact to
    first order (FD agreement ~1e-8); with b^_K of a few mrad/mm the stated model (``H = I6`` on
    db_K, residual minus b^_K) is first order in b^_K: the error is O(|b^_K|), below 1%. "Scaled"
    model: the shared error is ``G b_K`` with a given G (``sqrt(rho) C^(1/2)``), H = G on db_K,
    b_K standardised (entries of order 1)."""
    L = LAYOUTS[name]
    rng = np.random.default_rng(11)
    xk, ek, _ = offsets(L)
    assert (L.xkf, L.ekf) == (xk, ek)
    for b_scale, tol in ((0.0, 1e-5), (3e-3, 1e-2)):
        worst = worst_r = 0.0
        for _ in range(60):
            G = random_sqrt_cov(rng) if scaled else None
            x = random_true_state(rng, L, b_scale)
            if scaled:  # b_K standardised: G b_K of the size of the constant model's b_K
                x[xk:xk + 6] = np.linalg.solve(G, x[xk:xk + 6])
            T_BC = se3(so3_exp(rng.normal(size=3)), 0.2 * rng.normal(size=3))
            w_m = rng.normal(size=3)
            tau = x[L.xtd] if L.td else 0.0
            h0 = measured_pose(x, T_BC, L, w_m, tau, G)
            # a measurement near the prediction: its residual against the nonlinear model
            T_meas = h0 @ se3_exp(0.01 * rng.normal(size=6))
            r, H, _ = measurements.vo_full(x, T_meas, np.eye(6), T_BC, L, w_m - x[10:13], G_kf=G)
            assert np.array_equal(H[:, ek:ek + 6], np.eye(6) if G is None else G)
            H_fd = num_jac(lambda e: se3_log(se3_inv(h0) @ measured_pose(boxplus(x, e, L), T_BC, L, w_m, tau, G)),
                           L.n)
            worst = max(worst, rel_err(H, H_fd))
            r_true = se3_log(se3_inv(h0) @ T_meas)
            worst_r = max(worst_r, np.linalg.norm(r - r_true) / np.linalg.norm(r_true))
        assert worst < tol, (b_scale, worst)
        assert worst_r < (1e-12 if b_scale == 0 else 0.05), (b_scale, worst_r)  # second order: |b| |r|


# ------------------------------------------------------------------ compiled == numpy
KF_CFGS = [dict(vo_keyframe_error=True, vo_keyframe_share=0.6),
           dict(vo_keyframe_error=True, vo_keyframe_share=0.3, use_extrinsics=True, estimate_time_offset=True,
                global_covariance=True),
           dict(vo_keyframe_error=True, vo_keyframe_share=0.5, keyframe_clone=False, edge_cross_covariance=False,
                accel_bias_z=False)]


@pytest.mark.parametrize("kw", KF_CFGS)
def test_compiled_vo_update_equals_numpy_with_the_block(kw):
    cfg = FilterConfig(**kw)
    L = layout_of(cfg)
    _, prm = build_params(cfg, VEH, L)
    rng = np.random.default_rng(5)
    T_BC = np.ascontiguousarray(VEH.camera.T_BC, float)
    n_acc = n_gated = 0
    for trial in range(30):
        x = random_true_state(rng, L, 3e-3)
        A = rng.normal(size=(L.n, L.n)) * 0.05
        P = A @ A.T + 1e-4 * np.eye(L.n)
        B = rng.normal(size=(6, 6)) * 0.01
        C6 = B @ B.T + 1e-5 * np.eye(6)
        w_B = rng.normal(0, 0.5, 3)
        shift = float(rng.normal(0, 0.02)) if L.td and trial % 3 else 0.0
        T_hat, _ = measurements.vo_predict(x, T_BC, L, shift, w_B)
        T = T_hat @ se3_exp(rng.normal(0, 0.02 if trial % 5 else 1.0, 6))
        gate = 1e-6 if trial % 5 == 0 else 1e9
        r, H, R = measurements.vo_full(x, T, C6, T_BC, L, w_B, shift)
        xr, Pr, ok, d2 = update.kalman_update(x, P, r, H, R, gate, L)
        if not ok:
            xr, Pr = x, P
        xf, Pf, out = x.copy(), P.copy(), np.zeros(4)
        assert fast.vo_update(xf, Pf, np.ascontiguousarray(T), C6, T_BC, w_B, shift, False, gate, gate, prm, out) == 1
        assert bool(out[0]) == ok and abs(out[1] - d2) <= 1e-9 * max(1.0, abs(d2))
        assert np.max(np.abs(xf - xr)) < 1e-12
        assert np.max(np.abs(Pf - Pr)) < 1e-12 * max(1.0, np.abs(P).max())
        n_acc += ok
        n_gated += not ok
    assert n_acc > 20 and n_gated >= 6


@pytest.mark.parametrize("kw", KF_CFGS[:2])
def test_compiled_scaled_update_equals_numpy(kw):
    """fast.vo_update_kf with a G (the "scaled" model) against vo_full(G_kf=G) + kalman_update."""
    cfg = FilterConfig(**kw)
    L = layout_of(cfg)
    _, prm = build_params(cfg, VEH, L)
    rng = np.random.default_rng(9)
    T_BC = np.ascontiguousarray(VEH.camera.T_BC, float)
    n_acc = 0
    for trial in range(20):
        x = random_true_state(rng, L, 0.5)
        A = rng.normal(size=(L.n, L.n)) * 0.05
        P = A @ A.T + 1e-4 * np.eye(L.n)
        B = rng.normal(size=(6, 6)) * 0.01
        C6 = B @ B.T + 1e-5 * np.eye(6)
        G = random_sqrt_cov(rng)
        w_B = rng.normal(0, 0.5, 3)
        shift = float(rng.normal(0, 0.02)) if L.td and trial % 3 else 0.0
        T_hat, _ = measurements.vo_predict(x, T_BC, L, shift, w_B)
        T = T_hat @ se3_exp(rng.normal(0, 0.02, 6))
        gate = 1e-6 if trial % 5 == 0 else 1e9
        r, H, R = measurements.vo_full(x, T, C6, T_BC, L, w_B, shift, G_kf=G)
        xr, Pr, ok, d2 = update.kalman_update(x, P, r, H, R, gate, L)
        if not ok:
            xr, Pr = x, P
        xf, Pf, out = x.copy(), P.copy(), np.zeros(4)
        fast.vo_update_kf(xf, Pf, np.ascontiguousarray(T), C6, G, T_BC, w_B, shift, gate, prm, out)
        assert bool(out[0]) == ok and abs(out[1] - d2) <= 1e-9 * max(1.0, abs(d2))
        assert np.max(np.abs(xf - xr)) < 1e-12
        assert np.max(np.abs(Pf - Pr)) < 1e-12 * max(1.0, np.abs(P).max())
        n_acc += ok
    assert 10 < n_acc < 20


def flight(seed, duration, rho=0.0, **vo_kw):
    return model_flight(seed, duration, SyntheticVoConfig(keyframe_share=rho, **vo_kw), VEH)


@pytest.fixture(scope="module")
def short():
    return flight(3, 6.0, rho=0.6)


@pytest.mark.parametrize("kw", KF_CFGS[:2] + [dict(KF_CFGS[1], vo_keyframe_error_model="scaled")])
def test_whole_run_compiled_equals_numpy_with_the_block(short, kw):
    """3 s with delayed VO (replays through the history) and keyframe resets, block on."""
    fl, vo, _ = short
    ev = [e for e in modelsim.merge_events(fl, vo) if e[0] <= 3.0]
    outs = []
    for kernels in ("numba", "numpy"):
        rec = FilterRecorder()
        f = make(fl, kernels=kernels, recorder=rec, **kw)
        modelsim.run_filter(f, ev)
        outs.append((rec.arrays(), f))
    (ra, fa), (rb, fb) = outs
    assert fa.node >= 3 and fa.counts["vo_accepted"] > 20 and fa.counts["vo_replayed"] > 20
    assert np.array_equal(ra.node, rb.node)
    assert np.max(np.abs(ra.x - rb.x)) < 1e-10
    assert np.max(np.abs(ra.P - rb.P)) < 1e-10


# ------------------------------------------------------------------ lazy init, reset, replay
def _kalman(x_core_P, H, R, r):
    """A plain Kalman update (written out): returns (dx, P+)."""
    P = x_core_P
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    I_KH = np.eye(P.shape[0]) - K @ H
    return K @ r, I_KH @ P @ I_KH.T + K @ R @ K.T


def test_first_estimate_against_a_keyframe_initialises_the_block():
    """At the first VO estimate against a keyframe the block is set to rho C with no correlation
    and the update uses R = (1 - rho) C: the core states' update then equals a plain update with R
    = C (b_K + n has covariance C and is independent of the state), and the block's posterior is
    rho C - (rho C) S^-1 (rho C). A second estimate does not re-initialise (the block's covariance
    and estimate are carried, unchanged by the propagation); the keyframe reset zeroes the block
    and its flag, and the next estimate initialises it with its own C."""
    rho = 0.6
    fl, vo, _ = flight(4, 3.0)
    # (no sonar or drag updates: between the VO results only the propagation acts on the block)
    f = make(fl, vo_keyframe_error=True, vo_keyframe_share=rho, kernels="numpy", use_sonar=False,
             use_accel_drag=False)
    L = f.L
    e = slice(L.ekf, L.ekf + 6)
    for s in [s for s in fl.imu if s.t <= 0.5]:
        f.on_imu(s)
    x0, P0 = f.state()
    assert x0[L.xkf + 6] == 0 and not P0[e].any() and not P0[:, e].any()
    rng = np.random.default_rng(2)
    B = rng.normal(size=(6, 6)) * 0.01
    C = B @ B.T + 1e-5 * np.eye(6)
    T_hat, _ = measurements.vo_predict(x0, f.T_BC, L)
    T_meas = T_hat @ se3_exp(np.linalg.cholesky(C) @ rng.normal(size=6))
    w_B = np.array([0.1, -0.2, 0.05])
    r, H, _ = measurements.vo_full(x0, T_meas, C, f.T_BC, L, w_B)
    core = [i for i in range(L.n) if not L.ekf <= i < L.ekf + 6]
    dx_ref, P_ref = _kalman(P0[np.ix_(core, core)], H[:, core], C, r)
    S = H[:, core] @ P0[np.ix_(core, core)] @ H[:, core].T + C
    f._apply_vo(_AppliedVo(VoMeasurement(t_img=f.t, node=0, T_CrC=T_meas, cov=C), f.t), w_B)
    x1, P1 = f.x.copy(), f.P.copy()
    assert x1[L.xkf + 6] == 1.0
    assert np.max(np.abs(P1[np.ix_(core, core)] - P_ref)) < 1e-12
    assert np.max(np.abs(x1[7:10] - (x0[7:10] + dx_ref[6:9]))) < 1e-12
    assert np.max(np.abs(P1[e, e] - (rho * C - rho * C @ np.linalg.solve(S, rho * C)))) < 1e-12
    assert np.max(np.abs(x1[L.xkf:L.xkf + 6] - rho * C @ np.linalg.solve(S, r))) < 1e-12
    # propagation keeps the block; a second estimate does not re-initialise it
    for s in [s for s in fl.imu if 0.5 < s.t <= 0.8]:
        f.on_imu(s)
    x2, P2 = f.state()
    assert np.array_equal(P2[e, e], P1[e, e]) and np.array_equal(x2[L.xkf:L.xkf + 7], x1[L.xkf:L.xkf + 7])
    T_hat, _ = measurements.vo_predict(x2, f.T_BC, L)
    r2, H2, _ = measurements.vo_full(x2, T_hat, C, f.T_BC, L, w_B)
    dx2, P2_ref = _kalman(P2, H2, (1 - rho) * C, r2)  # the joint update, block as carried
    f._apply_vo(_AppliedVo(VoMeasurement(t_img=f.t, node=0, T_CrC=T_hat, cov=C, new_keyframe=True), f.t), w_B)
    # after the keyframe: the block and its flag are zero (marginalised), the rest reset as always
    x3, P3 = f.x.copy(), f.P.copy()
    assert f.node == 1 and not x3[L.xkf:L.xkf + 7].any() and not P3[e].any() and not P3[:, e].any()
    assert np.allclose(x3[0:3], 0.0)
    # the edge saw the joint update: its translation is the updated position
    edge = f.pop_edges()[0]
    assert np.max(np.abs(np.array(edge.translation) - (x2[0:3] + dx2[0:3]))) < 1e-12
    J = np.zeros((4, L.n))
    J[0:3, 0:3] = np.eye(3)
    phi, theta = euler_zyx_from_rot(quat_to_rot(x2[3:7]))[:2]
    J[3, 3:6] = [0.0, np.sin(phi) / np.cos(theta), np.cos(phi) / np.cos(theta)]
    # (the attitude moved by the update only slightly: the edge Jacobian at the updated attitude)
    C_ref = J @ P2_ref @ J.T
    assert np.max(np.abs(np.reshape(edge.covariance, (4, 4)) - C_ref)) < 1e-3 * np.abs(C_ref).max()
    # the next estimate (against node 1) initialises the block with its own covariance
    C3 = 2.0 * C
    T_hat, _ = measurements.vo_predict(x3, f.T_BC, L)
    _, H3, _ = measurements.vo_full(x3, T_hat, C3, f.T_BC, L, w_B)
    S3 = H3[:, core] @ P3[np.ix_(core, core)] @ H3[:, core].T + C3
    f._apply_vo(_AppliedVo(VoMeasurement(t_img=f.t, node=1, T_CrC=T_hat, cov=C3), f.t), w_B)
    assert f.x[L.xkf + 6] == 1.0
    assert np.max(np.abs(f.P[e, e] - (rho * C3 - rho * C3 @ np.linalg.solve(S3, rho * C3)))) < 1e-12


def test_flag_and_block_over_a_flight_with_delays():
    """Every recorded output: flag 0 <=> the block's rows, columns and estimate are exactly zero;
    flag 1 => the block's covariance positive definite. The first output in every new node has
    the flag 0 (the reset), and flags 1 appear in every node the VO measured in."""
    fl, vo, rng = flight(5, 8.0, rho=0.5)
    rec = FilterRecorder()
    f = make(fl, rng, recorder=rec, vo_keyframe_error=True, vo_keyframe_share=0.5)
    modelsim.run_filter(f, modelsim.merge_events(fl, vo))
    r = rec.arrays()
    L = f.L
    e = slice(L.ekf, L.ekf + 6)
    flag = r.x[:, L.xkf + 6]
    assert set(np.unique(flag)) == {0.0, 1.0}
    off = flag == 0
    assert not r.P[off][:, e].any() and not r.P[off][:, :, e].any() and not r.x[off, L.xkf:L.xkf + 6].any()
    assert np.all(np.linalg.eigvalsh(r.P[~off][:, e, e]) > 0)
    first = np.flatnonzero(np.diff(r.node)) + 1
    assert first.size >= 8 and np.all(flag[first] == 0)
    assert set(r.node[~off]) >= set(range(1, int(r.node.max())))  # (node 0: the first image declares it)


def with_arrivals(vo, arrivals):
    return type(vo)(np.asarray(arrivals, float), vo.results, vo.keyframe_t, vo.keyframe_T_WB)


@pytest.mark.parametrize("kernels", ["numba", "numpy"])
def test_delayed_replay_equals_on_time_with_the_block(kernels):
    """A result applied late (restore, update, replay; resets inside replays) gives what it gives
    on time: the lazy initialisation is deterministic."""
    fl, vo, _ = flight(7, 6.0, rho=0.5)
    dur = 3.0 if kernels == "numpy" else 6.0
    keep = {r.t_img for a, r in zip(vo.arrivals, vo.results) if a <= dur - 0.01}
    on_time = with_arrivals(vo, [r.t_img - 1e-9 for r in vo.results])
    runs = []
    for v in (on_time, vo):
        ev = [x for x in modelsim.merge_events(fl, v)
              if x[0] <= dur and (not isinstance(x[2], VoMeasurement) or x[2].t_img in keep)]
        f = make(fl, kernels=kernels, vo_keyframe_error=True, vo_keyframe_share=0.5)
        edges = modelsim.run_filter(f, ev)
        runs.append((f, edges))
    (fa, ea), (fb, eb) = runs
    assert fa.counts["vo_replayed"] == 0 and fb.counts["vo_replayed"] == len(keep)
    assert fb.counts["vo_accepted"] == fa.counts["vo_accepted"] > 20 and fa.node == fb.node >= 3
    (xa, Pa), (xb, Pb) = fa.state(), fb.state()
    assert np.max(np.abs(xa - xb)) < 1e-9 and np.max(np.abs(Pa - Pb)) < 1e-9
    assert max(np.max(np.abs(np.subtract(a.covariance, b.covariance))) for a, b in zip(ea, eb)) < 1e-12


# ------------------------------------------------------------------ block off: a no-op
def reference_outputs(FilterConfig=FilterConfig):
    """The outputs stored in tests/data/mekf_reference_run.npz: a 4 s model flight (seed 3,
    synthetic VO with delays, resets), every 50th recorded state and covariance and every edge, for
    the default filter and one with extrinsics, time offset and global consider states, both
    kernels. The file was written by this function on the code before the keyframe-image error
    state (commit 11d476d)."""
    cases = {"default": {}, "all": dict(use_extrinsics=True, estimate_time_offset=True, global_covariance=True,
                                        time_offset_second_order=False, extrinsics_second_order=False)}  # (the reference predates those terms)
    out = {}
    for name, kw in cases.items():
        for kernels in ("numba", "numpy"):
            fl, vo, rng = flight(3, 4.0)
            rec = FilterRecorder()
            f = make(fl, rng, recorder=rec, kernels=kernels, **kw)
            edges = modelsim.run_filter(f, modelsim.merge_events(fl, vo))
            r = rec.arrays()
            out[f"{name}_{kernels}_x"] = r.x[::50]
            out[f"{name}_{kernels}_P"] = r.P[::50]
            out[f"{name}_{kernels}_edges"] = np.array([[*e.translation, e.yaw, *e.covariance,
                                                        *(e.cross_covariance or [0.0] * 16)] for e in edges])
    return out


def test_block_off_reproduces_the_code_before_it():
    ref = np.load(DATA / "mekf_reference_run.npz")
    new = reference_outputs()
    assert sorted(ref.files) == sorted(new)
    for k in ref.files:
        assert ref[k].shape == new[k].shape, k
        assert np.max(np.abs(ref[k] - new[k])) <= 1e-12 * max(1.0, np.abs(ref[k]).max()), k


def test_block_on_with_zero_share_equals_block_off(short):
    """rho = 0: the block stays at zero covariance, so the update and every other state are those
    without it (the block adds nothing but its zero rows)."""
    fl, vo, _ = short
    ev = [e for e in modelsim.merge_events(fl, vo) if e[0] <= 3.0]
    fa, fb = make(fl), make(fl, vo_keyframe_error=True, vo_keyframe_share=0.0)
    ea, eb = modelsim.run_filter(fa, ev), modelsim.run_filter(fb, ev)
    (xa, Pa), (xb, Pb) = fa.state(), fb.state()
    L = fb.L
    keep_x = [i for i in range(L.nx) if not L.xkf <= i < L.xkf + 7]
    keep_e = [i for i in range(L.n) if not L.ekf <= i < L.ekf + 6]
    assert np.max(np.abs(xa - xb[keep_x])) < 1e-12
    assert np.max(np.abs(Pa - Pb[np.ix_(keep_e, keep_e)])) < 1e-14
    assert not Pb[L.ekf:L.ekf + 6].any()
    assert len(ea) == len(eb) >= 3 and all(np.array_equal(a.covariance, b.covariance) for a, b in zip(ea, eb))


# ------------------------------------------------------------------ consistency
def _nees(fl, vo, r, skip=2.0):
    """Mean NEES of relative position, attitude, velocity of one run against the flight's truth."""
    T_NB = relative_truth(r.node, fl.T_WB(fl.imu_idx), node_frames(fl.T_WB(0)[0], vo.keyframe_T_WB))
    sel = r.t > skip
    err = {"position": r.x[:, 0:3] - T_NB[:, :3, 3],
           "attitude": np.array([so3_log(quat_to_rot(x[3:7]).T @ T[:3, :3]) for x, T in zip(r.x, T_NB)]),
           "velocity": fl.v_B[fl.imu_idx] - r.x[:, 7:10]}
    out = {}
    for i, (k, ek) in enumerate(err.items()):
        P = r.P[sel][:, 3 * i:3 * i + 3, 3 * i:3 * i + 3]
        out[k] = float(np.mean(np.einsum("ti,ti->t", ek[sel], np.linalg.solve(P, ek[sel][..., None])[..., 0])))
    return out


@pytest.fixture(scope="module")
def shared_error_runs():
    """8 model flights of 15 s whose synthetic VO errors share rho = 0.7 of their covariance per
    keyframe; the filter with the block and the true rho (both models), and without it
    (independent errors)."""
    rho = 0.7
    res = {}
    for on in (True, False, "scaled"):
        vals = []
        for seed in range(8):
            fl, vo, rng = flight(100 + seed, 15.0, rho=rho)
            rec = FilterRecorder()
            kw = dict(vo_keyframe_error_model="scaled") if on == "scaled" else {}
            f = make(fl, rng, recorder=rec, vo_keyframe_error=bool(on), vo_keyframe_share=rho if on else 0.0, **kw)
            modelsim.run_filter(f, modelsim.merge_events(fl, vo))
            vals.append(_nees(fl, vo, rec.arrays()))
        res[on] = {k: float(np.mean([v[k] for v in vals])) for k in vals[0]}
    return res, 8


def test_block_with_the_true_share_is_consistent(shared_error_runs):
    """The 8-run mean NEES (averaged over time) of each 3-dof block inside the two-sided 95%
    interval of the mean of 8 independent chi-square(3) values, [1.55, 4.92] (averaging over time
    only narrows the spread, so the interval is conservative)."""
    res, n = shared_error_runs
    lo, hi = chi2.ppf(0.025, 3 * n) / n, chi2.ppf(0.975, 3 * n) / n
    for k, v in res[True].items():
        assert lo < v < hi, (k, v, (lo, hi), res)
    # the "scaled" model is the same model when every estimate has the same covariance (as here)
    for k, v in res["scaled"].items():
        assert abs(v - res[True][k]) < 1e-6 * v, (k, v, res)


def test_without_the_block_the_filter_is_overconfident(shared_error_runs):
    """The same errors taken as independent: every block's NEES above the interval (the test above
    can fail: the block is what makes the difference)."""
    res, n = shared_error_runs
    hi = chi2.ppf(0.975, 3 * n) / n
    for k, v in res[False].items():
        assert v > hi and v > 1.8 * res[True][k], (k, v, res)


# ------------------------------------------------------------------ edges
def _edge_errors(fl, vo, edges):
    """True ``[x, y, z, yaw]`` of node j+1 in node j (the simulator's node frames) minus each edge."""
    T = node_frames(fl.T_WB(0)[0], vo.keyframe_T_WB)
    d = []
    for e, a, b in zip(edges, T[:-1], T[1:]):
        rel = np.linalg.inv(a) @ b
        dyaw = (np.arctan2(rel[1, 0], rel[0, 0]) - e.yaw + np.pi) % (2 * np.pi) - np.pi
        d.append([*(rel[:3, 3] - e.translation), dyaw])
    return np.array(d)


def _edge_stats(rho, on, seeds=range(200, 206)):
    """Edge NEES (4 dof) and consecutive-edge correlation products (sample, emitted) over 20 s
    model flights whose VO errors share ``rho`` of their covariance per keyframe."""
    q, prods, pred = [], [], []
    for seed in seeds:
        fl, vo, rng = flight(seed, 20.0, rho=rho, std=[0.005, 0.005, 0.005, 0.05, 0.05, 0.05])
        f = make(fl, rng, vo_keyframe_error=on, vo_keyframe_share=rho if on else 0.0)
        edges = modelsim.run_filter(f, modelsim.merge_events(fl, vo))
        err = _edge_errors(fl, vo, edges)
        for j in range(2, len(edges)):  # (the first two: start-up)
            C, Cp, X = edges[j].matrix(), edges[j - 1].matrix(), edges[j].cross_matrix()
            q.append(err[j] @ np.linalg.solve(C, err[j]))
            sd = np.sqrt(np.diag(C) * np.diag(Cp))
            prods.append(err[j] * err[j - 1] / sd)
            pred.append(np.diag(X) / sd)
    return np.array(q), np.array(prods), np.array(pred)


@pytest.mark.slow
def test_edges_with_the_block_match_monte_carlo():
    """VO errors with a keyframe-shared part (rho = 0.6), the block on: the emitted edges are as
    honest as the default filter's with independent VO errors on the same flights (their mean
    edge NEES, ~0.8 x 4 on this model either way, agree within 3 standard errors of the
    difference of two means of n chi-square(4) values, 3 sqrt(2 * 8 / n)), and the emitted
    cross-covariance of consecutive edges predicts their sample correlation (per component within
    3 standard errors + 0.05, as tests/test_mekf_extensions.py asks without the block):
    marginalising the old keyframe's error at the reset keeps the Schmidt edge clone right."""
    q_ref, _, _ = _edge_stats(0.0, False)
    q, prods, pred = _edge_stats(0.6, True)
    n = q.size
    assert n > 200 and q_ref.size == n
    assert abs(q.mean() - q_ref.mean()) < 3 * np.sqrt(2 * 8 / n), (q.mean(), q_ref.mean())
    sample, emitted = prods.mean(axis=0), pred.mean(axis=0)
    se = np.maximum(prods.std(axis=0) / np.sqrt(n), 1e-3)
    assert np.all(np.abs(sample - emitted) < 3 * se + 0.05), (sample, emitted, se)


# ------------------------------------------------------------------ configuration
def test_configuration_errors_are_one_line():
    with pytest.raises((ConfigError, ValueError), match='vo_keyframe_error needs filter.vo_mode = "full"'):
        loads('[filter]\nvo_keyframe_error = true\nvo_mode = "split"\n', FrontendConfig)
    with pytest.raises((ConfigError, ValueError), match="vo_keyframe_share"):
        loads("[filter]\nvo_keyframe_share = 1.0\n", FrontendConfig)
    cfg = loads("[filter]\nvo_keyframe_error = true\nvo_keyframe_share = 0.4\n", FrontendConfig)
    assert layout_of(cfg.filter).kf_error and cfg.filter.vo_keyframe_share == 0.4


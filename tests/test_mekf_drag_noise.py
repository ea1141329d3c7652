"""The coloured-noise model of the drag measurement (tools/euroc_drag.py, [filter] drag_decimation /
drag_noise_std): block statistics against analytic values of known processes, the fit on a slice
of real EuRoC V1_01 data (tests/data/euroc-v1_01-imu), and the decimated update in the filter
(numba kernels against the numpy reference)."""

from pathlib import Path

import numpy as np

from tools.euroc_drag import euroc_drag_table, noise_fits, recommended_noise, vibration_noise_table

SLICE = Path(__file__).parent / "data" / "euroc-v1_01-imu"  # 70 s slice (tests/data/README.md)
RATE = 200.0


def test_white_noise_blocks_follow_one_over_sqrt_m():
    rng = np.random.default_rng(0)
    res = rng.normal(0, 0.5, (200_000, 2))
    fits = noise_fits(res, (1, 5, 20, 80))
    for f in fits:
        assert abs(f.std / (0.5 / np.sqrt(f.decimation)) - 1) < 0.05, f
        assert abs(f.lag1) < 0.05, f
        assert abs(f.long_run_density / (0.25 / RATE) - 1) < 0.2, f


def test_slow_coloured_part_is_found_at_low_frequency():
    """White vibration plus a slow AR(1) part (phi = 0.995, std 0.08): the long-run density the
    recommended row implies matches the process's low-frequency density
    S(0) = s^2 (1 + phi) / (1 - phi) / rate + w^2 / rate, and exceeds the white model's by far."""
    rng = np.random.default_rng(1)
    K, phi, s_slow, s_w = 400_000, 0.995, 0.08, 0.5
    e = rng.normal(0, s_slow * np.sqrt(1 - phi ** 2), (K, 2))
    slow = np.zeros((K, 2))
    for k in range(1, K):
        slow[k] = phi * slow[k - 1] + e[k]
    res = slow + rng.normal(0, s_w, (K, 2))
    S0 = s_slow ** 2 * (1 + phi) / (1 - phi) / RATE + s_w ** 2 / RATE
    rec = recommended_noise(noise_fits(res, (1, 2, 5, 10, 20, 40, 80)))
    assert rec.decimation >= 20
    assert abs(rec.long_run_density / S0 - 1) < 0.35, (rec.long_run_density, S0)
    white = noise_fits(res, (1,))[0].long_run_density
    assert rec.long_run_density > 3 * white


def test_real_euroc_slice_vibration_is_coloured():
    fit = {round(f.window_s, 3): f for f in euroc_drag_table(SLICE)}
    assert 0.1 < fit[0.5].mu_over_m < 0.3
    fits = {f.decimation: f for f in vibration_noise_table(SLICE)}
    assert fits[1].lag1 < -0.2  # sample-to-sample: the vibration tone, anti-correlated
    rec = recommended_noise(list(fits.values()))
    assert rec.decimation >= 10  # and a slow part: the white model is over-trusted at low frequency
    assert rec.long_run_density > 3 * fits[1].long_run_density


def test_decimated_drag_update_numba_equals_numpy():
    from shared.config import VehicleConfig
    from frontend.config import FilterConfig
    from frontend.mekf import fast
    from frontend.mekf.filter import RelativeMekf
    from frontend.mekf.recorder import FilterRecorder
    from tools.synthetic import modelsim
    from tools.synthetic.vo import SyntheticVoConfig, draw_vo

    veh = VehicleConfig()
    rng = np.random.default_rng(2)
    fl = modelsim.simulate_flight(veh, 3.0, rng)
    vo = draw_vo(fl.t[fl.img_idx], fl.T_WB(fl.img_idx), veh.camera.T_BC, SyntheticVoConfig(), rng)
    ev = modelsim.merge_events(fl, vo)
    outs = []
    for kernels in ("numba", "numpy"):
        rec = FilterRecorder()
        f = RelativeMekf(FilterConfig(kernels=kernels, drag_decimation=5, drag_noise_std=0.05), veh,
                         d_node0=float(fl.p_W[0, 2]), recorder=rec)
        f.set_initial_state(modelsim.initial_state(fl, f.P, None, L=f.L))
        modelsim.run_filter(f, ev)
        outs.append((rec.arrays(), f))
    (ra, fa), (rb, fb) = outs
    n = int(fa.accel_counts[fast.ACCEPTED] + fa.accel_counts[fast.GATED])
    assert abs(n - len(fl.imu) / 5) <= 2  # one update per 5 samples
    assert np.max(np.abs(ra.x - rb.x)) < 1e-10 and np.max(np.abs(ra.P - rb.P)) < 1e-10
    assert np.array_equal(fa.accel_counts, fb.accel_counts)


# ------------------------------------------------ the lateral accelerometer as input; the lever arm
def _ins_true_rates(x, u, noise, L, g=9.80665):
    """(p', w, v') of the strapdown model written independently of frontend.mekf: the measured
    specific force minus its bias drives all three axes, ``u = [w_m, a_z, a_x, a_y]``, noise
    ``[n_g, n_a, n_ax, n_ay]``."""
    from shared.geometry import quat_to_rot

    R = quat_to_rot(x[3:7])
    v = x[7:10]
    w = u[:3] - x[10:13] - noise[:3]
    f = np.array([u[4] - x[13] - noise[4], u[5] - x[14] - noise[5],
                  u[3] - (x[L.xbaz] if L.baz else 0.0) - noise[3]])
    return R @ v, w, np.cross(v, w) + R.T @ np.array([0, 0, g]) + f


def test_accel_input_A_and_B_match_finite_differences():
    from shared.geometry import so3_exp, so3_right_jacobian_inv
    from frontend.mekf import dynamics
    from frontend.mekf.dynamics import Params
    from test_mekf_jacobians import LAYOUTS, boxplus, num_jac, random_true_state, rel_err

    rng = np.random.default_rng(7)
    for name in ("model", "all"):
        L = LAYOUTS[name]
        n = L.n

        def error_rate(xh, u, dx, noise):
            x = boxplus(xh, dx, L)
            p1, w1, v1 = _ins_true_rates(x, u, noise, L)
            p0, w0, v0 = _ins_true_rates(xh, u, np.zeros(6), L)
            out = np.zeros(n)
            out[0:3], out[6:9] = p1 - p0, v1 - v0
            out[3:6] = so3_right_jacobian_inv(dx[3:6]) @ (w1 - so3_exp(dx[3:6]).T @ w0)
            return out

        p = Params(mu_over_m=0.3, g=9.80665, gamma=1.0, G_diag=np.ones(6), Q_diag=np.zeros(n), accel_xy_input=True)
        worst_A = worst_B = worst_f = 0.0
        for _ in range(100):
            x = random_true_state(rng, L)
            u = np.concatenate([rng.normal(size=3), [-9.8 + rng.normal()], rng.normal(size=2)])
            A = dynamics.jacobian_A(x, u, p, L)
            B = dynamics.jacobian_B(x, L, accel_xy_input=True)
            worst_A = max(worst_A, rel_err(A, num_jac(lambda e: error_rate(x, u, e, np.zeros(6)), n)))
            worst_B = max(worst_B, rel_err(B, num_jac(lambda e: error_rate(x, u, np.zeros(n), e), 6)))
            d = dynamics.state_derivative(x, u, p, L)  # the nonlinear model itself
            worst_f = max(worst_f, np.max(np.abs(d[7:10] - _ins_true_rates(x, u, np.zeros(6), L)[2])))
        assert worst_A < 1e-5 and worst_B < 1e-5 and worst_f < 1e-12, (name, worst_A, worst_B, worst_f)
        assert A[6, 12] == A[7, 13] == -1.0 and A[6, 6] == 0.0  # the bias drives v_xy, no drag term


def test_lever_correction_matches_rigid_body_second_differences():
    """A rigid body whose drag centre M moves on a known path: the specific force at the IMU
    (``p_BM`` from M) by second differences of the IMU's world position, referred to M with the
    correction, equals M's own (second differences of M's path), and M's velocity is the IMU's
    plus ``w x p_BM``: the correction is exact kinematics, not a fit."""
    from shared.geometry import so3_exp, so3_log
    from frontend.mekf.measurements import drag_lever_correction

    p_BM = np.array([-0.10, 0.03, -0.05])
    w_fn = lambda t: np.array([0.8 * np.sin(1.3 * t), 0.6 * np.cos(0.7 * t), 0.5 * np.sin(0.4 * t + 1)])
    pM_fn = lambda t: np.array([np.sin(0.5 * t), 0.3 * t ** 2, np.cos(0.9 * t)])
    dt = 1e-4
    ts = np.arange(0.0, 2.0 + 5 * dt, dt)
    R = [np.eye(3)]
    for t in ts[:-1]:  # integrate R' = R [w]x with the midpoint rate (body rates)
        R.append(R[-1] @ so3_exp(w_fn(t + 0.5 * dt) * dt))
    R = np.array(R)
    pI = np.array([pM_fn(t) for t in ts]) - np.einsum("kij,j->ki", R, p_BM)  # IMU = M - R p_BM
    worst = 0.0
    for k in range(2000, len(ts) - 2000, 3000):
        t = ts[k]
        aI_W = (pI[k + 1] - 2 * pI[k] + pI[k - 1]) / dt ** 2
        aM_W = (pM_fn(t + dt) - 2 * pM_fn(t) + pM_fn(t - dt)) / dt ** 2
        w = so3_log(R[k].T @ R[k + 1]) / dt * 0.5 + so3_log(R[k - 1].T @ R[k]) / dt * 0.5
        wdot = (so3_log(R[k].T @ R[k + 1]) - so3_log(R[k - 1].T @ R[k])) / dt ** 2
        aI_B, aM_B = R[k].T @ aI_W, R[k].T @ aM_W
        c = drag_lever_correction(w, wdot, p_BM, 0.0)  # kinematic part only (mu = 0)
        worst = max(worst, np.max(np.abs(aI_B[:2] + c - aM_B[:2])))
        # velocity part: with mu, the drag model's velocity is M's: v_M = v_I + w x p_BM
        vI = R[k].T @ (pI[k + 1] - pI[k - 1]) / (2 * dt)
        vM = R[k].T @ (pM_fn(t + dt) - pM_fn(t - dt)) / (2 * dt)
        mu = 0.3
        lhs = aI_B[:2] + drag_lever_correction(w, wdot, p_BM, mu) - (-mu * vI[:2])
        rhs = aM_B[:2] - (-mu * vM[:2])
        worst = max(worst, np.max(np.abs(lhs - rhs)))
    assert worst < 1e-3, worst  # second differences at dt = 1e-4 s: ~1e-4 m/s^2


def test_defaults_leave_the_stored_samples_raw_and_the_lever_arm_is_applied_once():
    from shared.config import VehicleConfig
    from shared.messages import ImuSample
    from frontend.config import FilterConfig
    from frontend.mekf import measurements
    from frontend.mekf.filter import RelativeMekf

    veh = VehicleConfig()
    g1, g2, acc = [0.1, -0.2, 0.3], [0.2, -0.1, 0.5], [0.4, -0.3, -9.7]
    f0 = RelativeMekf(FilterConfig(), veh)
    p_BM = [0.05, -0.02, 0.1]
    f1 = RelativeMekf(FilterConfig(drag_p_BM=p_BM), veh)
    for f in (f0, f1):
        f.on_imu(ImuSample(t=0.0, gyro=g1, accel=acc))
        f.on_imu(ImuSample(t=0.005, gyro=g2, accel=acc))
    assert np.array_equal(f0.hist.imu_u[1], [*g2, *acc])
    wdot = (np.array(g2) - g1) / 0.005
    c = measurements.drag_lever_correction(g2, wdot, p_BM, veh.airframe.mu_over_m)
    assert np.allclose(f1.hist.imu_u[1, 3:5], np.array(acc[:2]) + c, atol=1e-12)
    assert np.array_equal(f1.hist.imu_u[1, [0, 1, 2, 5]], [*g2, acc[2]])
    # the accelerometer as input needs the raw value: there the correction is made at the update
    f2 = RelativeMekf(FilterConfig(drag_p_BM=p_BM, accel_xy_input=True, kernels="numpy"), veh)
    for s in (ImuSample(t=0.0, gyro=g1, accel=acc), ImuSample(t=0.005, gyro=g2, accel=acc)):
        f2.on_imu(s)
    assert np.array_equal(f2.hist.imu_u[1], [*g2, *acc])
    assert np.allclose(f2._accel_xy(1), np.array(acc[:2]) + c, atol=1e-12)


def test_accel_input_needs_numpy_kernels():
    import pytest
    from frontend.config import FilterConfig

    with pytest.raises(ValueError, match="accel_xy_input needs filter.kernels"):
        FilterConfig(accel_xy_input=True)

"""IMU, sonar and motion-capture models against their configuration (noise, bias walk, rates,
geometry) on trajectories whose truth is known in closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.config import ImuConfig, MocapConfig, SonarConfig
from shared.geometry import quat_conj, quat_from_euler_zyx, quat_log, quat_mul, rot_from_euler_zyx
from tools.sim.sensors import sample_times, simulate_imu, simulate_mocap, simulate_sonar
from tools.sim.vehicle import hold_trajectory

G = 9.80665


# --------------------------------------------------------------------------------------------
# Time grids
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("rate", [15.0, 40.0, 100.0, 1000.0])
def test_sample_times_exact_grid(rate):
    t = sample_times(rate, 10.0)
    k = np.arange(len(t))
    assert len(t) == int(10 * rate) + 1
    assert np.array_equal(t, k / rate)  # bit-exact k / rate, no accumulated round-off
    assert t[-1] == 10.0


def test_sensor_stamps_on_grid_with_latency():
    traj = hold_trajectory(5.0)
    imu = simulate_imu(traj, ImuConfig(rate_hz=100.0, latency_s=0.004), np.random.default_rng(0))
    son = simulate_sonar(traj, SonarConfig(latency_s=0.03), np.random.default_rng(0))
    moc = simulate_mocap(traj, MocapConfig(latency_s=0.01), np.random.default_rng(0))
    assert np.array_equal(imu.t, np.arange(501) / 100.0)
    assert np.array_equal(son.t, np.arange(201) / 40.0)
    assert np.array_equal(moc.t, np.arange(501) / 100.0)
    assert np.allclose(imu.t_arrival - imu.t, 0.004)
    assert np.allclose(son.t_arrival - son.t, 0.03)
    assert np.allclose(moc.t_arrival - moc.t, 0.01)


# --------------------------------------------------------------------------------------------
# IMU
# --------------------------------------------------------------------------------------------
def test_imu_at_rest_level_reads_minus_g_and_bias():
    bg0, ba0 = [0.01, -0.02, 0.005], [0.05, -0.03, 0.02]
    cfg = ImuConfig(gyro_bias_init=bg0, accel_bias_init=ba0)
    traj = hold_trajectory(200.0, p_W=(0, 0, -1.0))
    imu = simulate_imu(traj, cfg, np.random.default_rng(1))
    N = len(imu.t)
    sa = cfg.accel_noise_density * math.sqrt(cfg.rate_hz)
    sg = cfg.gyro_noise_density * math.sqrt(cfg.rate_hz)
    acc = (imu.accel - imu.b_a).mean(axis=0)
    gyr = (imu.gyro - imu.b_g).mean(axis=0)
    tol_a, tol_g = 3 * sa / math.sqrt(N), 3 * sg / math.sqrt(N)
    assert abs(acc[2] + G) < tol_a and abs(acc[0]) < tol_a and abs(acc[1]) < tol_a
    assert np.all(np.abs(gyr) < tol_g)
    # biases start at the configured values
    assert np.allclose(imu.b_g[0], bg0) and np.allclose(imu.b_a[0], ba0)
    # raw readings sit at the bias (bias drift over 200 s is ~walk * sqrt(200), far below 0.01)
    assert np.allclose(imu.gyro.mean(axis=0), bg0, atol=2e-3)
    assert np.allclose(imu.accel.mean(axis=0), np.add(ba0, [0, 0, -G]), atol=2e-2)


def test_imu_at_rest_tilted_reads_rotated_gravity():
    roll, pitch = math.radians(10), math.radians(-5)
    q = quat_from_euler_zyx(roll, pitch, 1.0)
    cfg = ImuConfig(gyro_noise_density=0, accel_noise_density=0, gyro_bias_walk=0, accel_bias_walk=0)
    imu = simulate_imu(hold_trajectory(1.0, q_WB_xyzw=q), cfg, np.random.default_rng(0))
    # specific force at rest = -R^T g_W, written out for ZYX angles
    expected = G * np.array([math.sin(pitch), -math.sin(roll) * math.cos(pitch), -math.cos(roll) * math.cos(pitch)])
    assert np.allclose(imu.accel, expected, atol=1e-12)
    assert np.allclose(imu.gyro, 0.0)


@pytest.mark.parametrize("rate", [100.0, 1000.0])
def test_imu_white_noise_std_matches_density(rate):
    cfg = ImuConfig(rate_hz=rate)
    traj = hold_trajectory(300.0 if rate == 100.0 else 60.0)
    imu = simulate_imu(traj, cfg, np.random.default_rng(2))
    truth = traj.sample(imu.t)
    for meas, true, bias, dens in ((imu.gyro, truth.omega_B, imu.b_g, cfg.gyro_noise_density),
                                   (imu.accel, truth.a_B, imu.b_a, cfg.accel_noise_density)):
        sigma = dens * math.sqrt(rate)
        resid = meas - true - bias
        assert np.all(np.abs(resid.std(axis=0) / sigma - 1) < 0.10)
        assert np.all(np.abs(resid.mean(axis=0)) < 4 * sigma / math.sqrt(len(resid)))
        # second estimator, needing no truth: first differences of the static record,
        # var(diff) = 2 sigma^2 + walk^2 dt  (walk term < 1e-4 of the total here)
        d = np.diff(meas, axis=0)
        assert np.all(np.abs(d.std(axis=0) / (math.sqrt(2) * sigma) - 1) < 0.10)
        # white: lag-1 autocorrelation of the residual ~ 0
        r1 = np.mean(resid[1:] * resid[:-1], axis=0) / resid.var(axis=0)
        assert np.all(np.abs(r1) < 5 / math.sqrt(len(resid)))


@pytest.mark.parametrize("rate,length_s,lags_s", [(100.0, 2000.0, (1.0, 4.0)), (1000.0, 400.0, (0.1, 0.4))])
def test_imu_bias_walk_growth(rate, length_s, lags_s):
    """var(b(t + T) - b(t)) = walk^2 T over non-overlapping windows of a long record."""
    cfg = ImuConfig(rate_hz=rate)
    imu = simulate_imu(hold_trajectory(length_s), cfg, np.random.default_rng(3))
    for b, walk in ((imu.b_g, cfg.gyro_bias_walk), (imu.b_a, cfg.accel_bias_walk)):
        for T in lags_s:
            n = int(round(T * rate))
            inc = b[n::n] - b[:-n:n][: len(b[n::n])]
            ratio = np.mean(inc ** 2) / (walk ** 2 * T)
            assert abs(ratio - 1) < 0.10, (T, ratio)


def test_imu_bias_walk_over_many_seeds():
    """var(b(t) - b(0)) grows linearly with t: ensemble over independent runs."""
    cfg = ImuConfig(rate_hz=100.0)
    traj = hold_trajectory(10.0)
    d_g, d_a = [], []
    for seed in range(400):
        imu = simulate_imu(traj, cfg, np.random.default_rng(1000 + seed))
        d_g.append(imu.b_g[[250, 500, 1000]] - imu.b_g[0])
        d_a.append(imu.b_a[[250, 500, 1000]] - imu.b_a[0])
    for d, walk in ((np.array(d_g), cfg.gyro_bias_walk), (np.array(d_a), cfg.accel_bias_walk)):
        var_t = np.mean(d ** 2, axis=(0, 2))  # at t = 2.5, 5, 10 s
        ratio = var_t / (walk ** 2 * np.array([2.5, 5.0, 10.0]))
        assert np.all(np.abs(ratio - 1) < 0.12), ratio


def test_imu_same_seed_identical_different_seed_differs():
    traj = hold_trajectory(5.0)
    a = simulate_imu(traj, ImuConfig(), np.random.default_rng(7))
    b = simulate_imu(traj, ImuConfig(), np.random.default_rng(7))
    c = simulate_imu(traj, ImuConfig(), np.random.default_rng(8))
    for f in ("gyro", "accel", "b_g", "b_a"):
        assert np.array_equal(getattr(a, f), getattr(b, f))
        assert not np.array_equal(getattr(a, f)[1:], getattr(c, f)[1:])


# --------------------------------------------------------------------------------------------
# Sonar
# --------------------------------------------------------------------------------------------
CLEAN_SONAR = SonarConfig(noise_std=0.0, dropout_prob=0.0, outlier_prob=0.0)


def test_sonar_level_hover_one_metre():
    cfg = SonarConfig()
    son = simulate_sonar(hold_trajectory(500.0, p_W=(0, 0, -1.0)), cfg, np.random.default_rng(4))
    good = ~son.dropout & ~son.outlier
    r = son.range[good]
    assert np.all(np.isfinite(r))
    assert abs(r.mean() - 1.0) < 4 * cfg.noise_std / math.sqrt(len(r))
    assert abs(r.std() / cfg.noise_std - 1) < 0.10
    assert np.allclose(son.true_range, 1.0)
    assert abs(np.median(son.range) - 1.0) < 0.002


@pytest.mark.parametrize("roll_deg,pitch_deg", [(10, 0), (0, 10), (0, -10), (10, 10)])
def test_sonar_tilted_range_is_slant(roll_deg, pitch_deg):
    q = quat_from_euler_zyx(math.radians(roll_deg), math.radians(pitch_deg), 0.7)
    son = simulate_sonar(hold_trajectory(1.0, p_W=(0.5, -0.2, -1.0), q_WB_xyzw=q), CLEAN_SONAR,
                         np.random.default_rng(0))
    expected = 1.0 / (math.cos(math.radians(roll_deg)) * math.cos(math.radians(pitch_deg)))
    assert np.allclose(son.range, expected, rtol=0, atol=1e-12)


def test_sonar_dropout_and_outlier_rates():
    cfg = SonarConfig(dropout_prob=0.05, outlier_prob=0.02)
    son = simulate_sonar(hold_trajectory(2500.0, p_W=(0, 0, -1.2)), cfg, np.random.default_rng(5))
    N = len(son.t)
    p_drop = np.mean(np.isinf(son.range))
    assert abs(p_drop - cfg.dropout_prob) < 4 * math.sqrt(cfg.dropout_prob * (1 - cfg.dropout_prob) / N)
    # outliers: replaced values (not dropped), |range - truth| >> noise
    far = np.isfinite(son.range) & (np.abs(son.range - 1.2) > 6 * cfg.noise_std)
    p_out = (1 - cfg.dropout_prob) * cfg.outlier_prob
    # a uniform outlier can land within 6 sigma of the truth: expected fraction of far ones
    p_far = p_out * (1 - 12 * cfg.noise_std / (cfg.max_range - cfg.min_range))
    assert abs(far.mean() - p_far) < 4 * math.sqrt(p_far / N)
    assert np.array_equal(far, son.outlier & (np.abs(son.range - 1.2) > 6 * cfg.noise_std))
    vals = son.range[son.outlier]
    assert vals.min() >= cfg.min_range and vals.max() <= cfg.max_range
    assert abs(vals.mean() - 0.5 * (cfg.min_range + cfg.max_range)) < 0.15  # uniform


def test_sonar_out_of_range_is_inf():
    son_far = simulate_sonar(hold_trajectory(2.0, p_W=(0, 0, -7.0)), CLEAN_SONAR, np.random.default_rng(0))
    son_near = simulate_sonar(hold_trajectory(2.0, p_W=(0, 0, -0.1)), CLEAN_SONAR, np.random.default_rng(0))
    q_up = quat_from_euler_zyx(math.radians(100), 0, 0)  # rolled past 90 deg: axis points up
    son_up = simulate_sonar(hold_trajectory(2.0, q_WB_xyzw=q_up), CLEAN_SONAR, np.random.default_rng(0))
    for s in (son_far, son_near, son_up):
        assert np.all(s.range == np.inf)


def test_sonar_with_raycast_hits_table_top():
    """A raycast function for the floor plus a table top (z = -0.75 over x in [1.5, 2.7]):
    above the table the sonar reads altitude - 0.75."""
    def raycast(origins, dirs):
        t_floor = -origins[:, 2] / dirs[:, 2]
        t_top = (-0.75 - origins[:, 2]) / dirs[:, 2]
        hit = origins + t_top[:, None] * dirs
        on_top = (t_top > 0) & (hit[:, 0] >= 1.5) & (hit[:, 0] <= 2.7)
        t = np.where(on_top, t_top, t_floor)
        return t, np.tile([0, 0, -1.0], (len(t), 1)), np.where(on_top, 1, 0)

    above = simulate_sonar(hold_trajectory(1.0, p_W=(2.0, -1.9, -1.5)), CLEAN_SONAR,
                           np.random.default_rng(0), raycast=raycast)
    beside = simulate_sonar(hold_trajectory(1.0, p_W=(0.0, -1.9, -1.5)), CLEAN_SONAR,
                            np.random.default_rng(0), raycast=raycast)
    assert np.allclose(above.range, 0.75, atol=1e-12)
    assert np.allclose(beside.range, 1.5, atol=1e-12)


def test_sonar_same_seed_identical():
    traj = hold_trajectory(100.0)
    a, b, c = (simulate_sonar(traj, SonarConfig(), np.random.default_rng(s)) for s in (3, 3, 4))
    assert np.array_equal(a.range, b.range)
    assert not np.array_equal(a.range, c.range)


# --------------------------------------------------------------------------------------------
# Motion capture
# --------------------------------------------------------------------------------------------
def test_mocap_noise_matches_config():
    cfg = MocapConfig()
    q = quat_from_euler_zyx(0.1, -0.05, 2.0)
    traj = hold_trajectory(200.0, p_W=(1.0, 2.0, -1.5), q_WB_xyzw=q)
    moc = simulate_mocap(traj, cfg, np.random.default_rng(6))
    dp = moc.p_W - np.array([1.0, 2.0, -1.5])
    assert np.all(np.abs(dp.std(axis=0) / cfg.position_noise_std - 1) < 0.10)
    dth = np.array([quat_log(quat_mul(quat_conj(q), qi)) for qi in moc.q_WB_xyzw])
    assert np.all(np.abs(dth.std(axis=0) / cfg.attitude_noise_std - 1) < 0.10)
    assert np.allclose(np.linalg.norm(moc.q_WB_xyzw, axis=1), 1.0)
    # body-side perturbation: R = R_true Exp(n); check one sample against geometry
    R_true = rot_from_euler_zyx(0.1, -0.05, 2.0)
    from shared.geometry import quat_to_rot, so3_exp
    assert np.allclose(quat_to_rot(moc.q_WB_xyzw[0]), R_true @ so3_exp(dth[0]), atol=1e-12)
    moc2 = simulate_mocap(traj, cfg, np.random.default_rng(6))
    assert np.array_equal(moc.p_W, moc2.p_W) and np.array_equal(moc.q_WB_xyzw, moc2.q_WB_xyzw)

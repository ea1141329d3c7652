"""Rotor-drag fit: recovers a known mu/m on synthetic data, and gives a physical value on real EuRoC
(70 s of V1_01 in tests/data/euroc-v1_01-imu)."""

import subprocess
import sys

import numpy as np

from conftest import DATA, ROOT
from tools.euroc_drag import euroc_drag_table, fit_drag, lateral_basis, thrust_axis

EUROC = DATA / "euroc-v1_01-imu"


def test_recovers_known_coefficient_under_vibration_noise():
    rng = np.random.default_rng(0)
    t = np.arange(0, 120, 0.005)
    v = np.column_stack([0.6 * np.sin(0.4 * t), 0.5 * np.cos(0.27 * t + 1)])
    a = -0.31 * v + [0.05, -0.02] + rng.normal(0, 0.5, v.shape)  # 0.5 m/s^2 of "vibration"
    for window in (1, 20, 100):
        f = fit_drag(a, v, window)
        assert abs(f.mu_over_m - 0.31) < 0.01
        assert np.allclose(f.bias, [0.05, -0.02], atol=0.01)
    # averaging raises the explained fraction (noise averages out, drag does not)
    assert fit_drag(a, v, 100).r2 > fit_drag(a, v, 1).r2


def test_lateral_basis_is_orthonormal_and_perpendicular():
    u = np.array([0.94, 0.0, -0.34])
    u /= np.linalg.norm(u)
    E = lateral_basis(u)
    assert np.allclose(E @ E.T, np.eye(2), atol=1e-12)
    assert np.allclose(E @ u, 0, atol=1e-12)
    assert np.allclose(thrust_axis(np.array([[0, 0, -9.8]] * 5)), [0, 0, -1])


def test_real_euroc_flight():
    fits = {round(f.window_s, 3): f for f in euroc_drag_table(EUROC)}
    # one physical coefficient whatever the averaging window, in the range of small multirotors
    ks = [f.mu_over_m for f in fits.values()]
    assert 0.1 < min(ks) and max(ks) < 0.4 and max(ks) - min(ks) < 0.02
    # with 0.1 s averaging the model explains a real part of the lateral specific force
    assert fits[0.1].r2 > 0.2
    assert fits[1.0].r2 > fits[0.1].r2


def test_command_takes_the_folder_and_names_a_bad_one(tmp_path):
    r = subprocess.run([sys.executable, "-m", "tools.cli", "euroc-drag", str(EUROC)], capture_output=True,
                       text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert "| 0.100 |" in r.stdout and str(EUROC) in r.stdout
    (tmp_path / "imu0.csv").write_text("#t,wx,wy,wz,ax,ay,az\n")
    r = subprocess.run([sys.executable, "-m", "tools.cli", "euroc-drag", str(tmp_path)], capture_output=True,
                       text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and r.stderr.strip() == (f"relnav euroc-drag: error: {tmp_path}: no groundtruth-200hz.tum "
                                                      "(expected EuRoC V1_01's imu0.csv and groundtruth-200hz.tum)")


def test_lever_arm_fit_recovers_a_known_drag_centre():
    """Synthetic rigid body: lateral specific force at an IMU 0.1 m from the drag centre (rates
    up to ~1 rad/s, 0.5 m/s^2 of vibration): the fit recovers mu/m, the bias and p_SM, and the
    plain drag fit of the same samples explains less."""
    from tools.euroc_drag import fit_drag_lever, lever_correction_S

    rng = np.random.default_rng(3)
    dt = 0.005
    t = np.arange(0, 150, dt)
    u = np.array([1.0, 0.0, 0.0])  # thrust along S x, as EuRoC's IMU
    E = lateral_basis(u)
    w = np.column_stack([0.3 * np.sin(0.9 * t), 0.8 * np.sin(1.7 * t + 1), 0.7 * np.cos(1.1 * t)])
    wdot = np.zeros_like(w)
    wdot[1:] = np.diff(w, axis=0) / dt
    wdot[0] = wdot[1]
    v = np.column_stack([0.1 * np.sin(0.2 * t), 0.6 * np.sin(0.4 * t), 0.5 * np.cos(0.27 * t + 1)])
    k, b, p_SM = 0.2, np.array([0.03, -0.01]), np.array([-0.02, -0.015, -0.10])
    lat = -k * v - lever_correction_S(w, wdot, p_SM, k)  # a_IMU = a_M - (w' x p + w x (w x p)), v_M = v + w x p
    a = 9.8 * u + (lat @ E.T + b + rng.normal(0, 0.5, (t.size, 2))) @ E
    sig = {"t": t, "a_S": a, "w_S": w, "wdot_S": wdot, "v_S": v, "E": E, "dt": dt}
    f = fit_drag_lever(sig, window_s=0.1)
    assert abs(f.mu_over_m - k) < 0.01, f
    assert np.allclose(f.bias, b, atol=0.01), f
    assert np.allclose(f.p_SM, p_SM, atol=0.01), f
    assert f.r2 > f.r2_drag_only + 0.03, f  # here the lever arm adds ~6% of the variance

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

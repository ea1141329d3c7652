"""The relative MEKF on real IMU data (EuRoC V1_01: the first 60 s of the 70 s in
tests/data/euroc-v1_01-imu), against motion-capture truth. Every constant is fitted on the first
half of the 60 s, the errors are over the second half."""

import numpy as np
import pytest

from conftest import DATA
from tools.euroc_mekf import run_variants

INPUT = "VO + sonar + drag, accelerometer input + lever arm + coloured noise"
VO = "VO + sonar, no drag"


def test_drag_model_bounds_velocity_on_a_real_hexacopter():
    names = ["VO + sonar + drag, coloured-noise model", VO, "sonar + drag (no VO)", "sonar only (no VO, no drag)"]
    r = run_variants(DATA / "euroc-v1_01-imu", duration_s=60.0, names=names)
    assert 0.1 < r["mu_over_m"] < 0.4
    vel = {k: np.array(v["velocity u/v/w (m/s)"]) for k, v in r.items() if isinstance(v, dict)}
    rp = {k: np.array(v["roll/pitch (rad)"]) for k, v in r.items() if isinstance(v, dict)}
    no_vo_drag, no_vo = vel["sonar + drag (no VO)"], vel["sonar only (no VO, no drag)"]
    # without VO the rotor-drag updates are what keeps the lateral velocity from running away
    assert np.all(no_vo_drag[:2] < 0.6 * no_vo[:2])
    # with (synthesised) VO the velocity is tracked, and roll and pitch stay within a few degrees
    assert np.all(vel[VO][:2] < 0.25)
    assert all(np.all(v < 0.08) for v in rp.values())


@pytest.mark.slow  # ~1 min: the accelerometer-input model runs on the numpy kernels
def test_drag_with_the_accelerometer_as_input_beats_vo_alone_and_is_consistent():
    r = run_variants(DATA / "euroc-v1_01-imu", duration_s=60.0, names=[INPUT, VO])
    new, vo = r[INPUT], r[VO]
    u_new, u_vo = np.array(new["velocity u/v/w (m/s)"]), np.array(vo["velocity u/v/w (m/s)"])
    assert np.all(u_new[:2] < 0.8 * u_vo[:2]), (u_new, u_vo)  # lateral: better than VO alone
    assert u_new[2] < 1.2 * u_vo[2], (u_new, u_vo)  # vertical: the sonar's, unchanged
    # its own covariance describes its errors: mean velocity NEES within a factor 2 of 3
    assert 1.5 < new["velocity NEES"] < 6.0, new["velocity NEES"]

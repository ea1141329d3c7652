"""The relative MEKF on real IMU data (EuRoC V1_01: the first 60 s of the 70 s in
tests/data/euroc-v1_01-imu), against motion-capture truth."""

import numpy as np

from conftest import DATA
from tools.euroc_mekf import run_variants


def test_drag_model_bounds_velocity_on_a_real_hexacopter():
    r = run_variants(DATA / "euroc-v1_01-imu", duration_s=60.0)
    assert 0.1 < r["mu_over_m"] < 0.4
    vel = {k: np.array(v["velocity u/v/w (m/s)"]) for k, v in r.items() if isinstance(v, dict)}
    rp = {k: np.array(v["roll/pitch (rad)"]) for k, v in r.items() if isinstance(v, dict)}
    no_vo_drag, no_vo = vel["sonar + drag (no VO)"], vel["sonar only (no VO, no drag)"]
    # without VO the rotor-drag updates are what keeps the lateral velocity from running away
    assert np.all(no_vo_drag[:2] < 0.6 * no_vo[:2])
    # with (synthesised) VO the velocity is tracked, and roll and pitch stay within a few degrees
    assert np.all(vel["VO + sonar, no drag"][:2] < 0.25)
    assert all(np.all(v < 0.08) for v in rp.values())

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

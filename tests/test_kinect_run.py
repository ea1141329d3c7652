"""``relnav run`` on flights simulated with the Kinect camera: the VO settings follow the
recording's camera (``vehicle.toml`` ``camera.profile``), an explicit ``[vo]`` always wins, and on
a short kinect flight the filter's mean NEES per block is inside the run's own single-run 95%
chi-square interval (tools/bench/kinect_run.py)."""

from __future__ import annotations

import argparse
import tomllib

import msgspec
import numpy as np
import pytest

from shared.config import CameraConfig, VehicleConfig
from frontend.vo_config import SIM_KINECT_COVARIANCE, VoConfig, kinect_profile, profile_for_camera, sim_kinect_profile
from tools.bench.kinect_run import integrated_autocorrelation_time, single_run_bounds
from tools.replay import RunConfig, select_vo_config


def _kinect_vehicle(**cam) -> VehicleConfig:
    from tools.sim.render import camera_profile

    return msgspec.structs.replace(VehicleConfig(), camera=camera_profile("kinect", CameraConfig(**cam)))


def test_kinect_camera_gets_the_simulated_kinect_vo():
    veh = _kinect_vehicle()
    cfg, why = select_vo_config(RunConfig(), veh)
    assert why.startswith("kinect-sim:")
    vo = cfg.vo
    assert vo == sim_kinect_profile(veh.camera)
    # the physical corrections of the real-Kinect profile, the declared readout, the sim's constants
    kp = kinect_profile()
    assert vo.estimate_depth_noise == kp.estimate_depth_noise and vo.motion_from_estimates == kp.motion_from_estimates
    assert vo.rolling_shutter_s == veh.camera.rolling_shutter_s == 0.027
    assert (vo.cov_inflation, vo.image_sigma_rot, vo.image_sigma_trans) == (
        SIM_KINECT_COVARIANCE["cov_inflation"], SIM_KINECT_COVARIANCE["image_sigma_rot"],
        SIM_KINECT_COVARIANCE["image_sigma_trans"])
    assert vo != VoConfig() and vo != kp
    # everything else of the run's configuration is untouched
    assert cfg.filter == RunConfig().filter and cfg.vo_delay_s == RunConfig().vo_delay_s


def test_ideal_camera_keeps_the_defaults():
    cfg, why = select_vo_config(RunConfig(), VehicleConfig())
    assert cfg.vo == VoConfig() and why.startswith("default:")
    assert profile_for_camera(VehicleConfig().camera)[1] == "default"


def test_explicit_vo_wins():
    veh = _kinect_vehicle()
    mine = VoConfig(n_features=500)
    cfg, why = select_vo_config(RunConfig(vo=mine), veh)  # a caller's own settings
    assert cfg.vo == mine and why.startswith("given")
    cfg, why = select_vo_config(RunConfig(), veh, "given")  # an explicit [vo] equal to the defaults
    assert cfg.vo == VoConfig() and why.startswith("given")
    with pytest.raises(ValueError, match="vo_profile"):
        select_vo_config(RunConfig(), veh, "kinect")


@pytest.fixture(scope="module")
def kinect_flight(tmp_path_factory):
    from tools.sim.simulate import simulate

    d = tmp_path_factory.mktemp("kinect") / "rec"
    simulate("manual", d, duration_s=3.0, seed=2, width=160, height=120, progress=False, camera_profile="kinect")
    return d


def _run(rec, out, config=None) -> dict:
    from tools.run import add_arguments, main

    p = argparse.ArgumentParser()
    add_arguments(p)
    argv = [str(rec), "--out", str(out), "--no-backend", "--quiet"] + (["--config", str(config)] if config else [])
    assert main(p.parse_args(argv)) == 0
    return tomllib.loads((out / "config.toml").read_text())


def test_relnav_run_records_the_vo_it_used(kinect_flight, tmp_path, capsys):
    """The CLI end to end: config.toml holds the VO settings used, report.md says which and why;
    a --config with a [vo] section is used as given."""
    from shared.bag import read_vehicle

    veh = read_vehicle(kinect_flight)
    assert veh.camera.profile == "kinect"
    got = _run(kinect_flight, tmp_path / "auto")
    assert got["vo"] == msgspec.to_builtins(sim_kinect_profile(veh.camera))
    assert "VO configuration: kinect-sim" in capsys.readouterr().out
    assert "VO configuration: kinect-sim: vehicle.toml declares camera.profile" in (
        tmp_path / "auto" / "report.md").read_text()
    f = tmp_path / "cfg.toml"
    f.write_text("[vo]\nn_features = 800\n")
    got = _run(kinect_flight, tmp_path / "given", f)
    assert got["vo"] == msgspec.to_builtins(VoConfig(n_features=800))


def test_has_section(tmp_path):
    from tools.run import has_section

    f = tmp_path / "c.toml"
    f.write_text("vo_delay_s = 0.1\n[filter]\ngamma = 1.0\n")  # no [vo]: the camera's profile
    assert has_section(f, "filter") and not has_section(f, "vo")
    f.write_text("[vo]\n")
    assert has_section(f, "vo")
    assert not has_section(tmp_path / "missing.toml", "vo")


def test_single_run_bounds_cover_a_correlated_series():
    """The interval of tools/bench/kinect_run.py on series with a known answer: the squared norm
    of a 3-D AR(1) process of unit variance (a consistent 3-dof NEES whose samples are correlated
    like a filter's at 100 Hz) has mean 3; its time average falls inside the 95% interval in about
    95% of independent series, and the integrated autocorrelation time of the squares is the
    analytic (1 + a^2) / (1 - a^2)."""
    rng = np.random.default_rng(0)
    a, n, runs = 0.98, 4000, 200
    inside = 0
    taus = []
    for _ in range(runs):
        w = rng.normal(size=(n, 3)) * np.sqrt(1 - a * a)
        e = np.empty((n, 3))
        e[0] = rng.normal(size=3)
        for t in range(1, n):
            e[t] = a * e[t - 1] + w[t]
        q = np.sum(e * e, axis=1)
        lo, hi, _ = single_run_bounds(q, 3)
        inside += lo <= q.mean() <= hi
        taus.append(integrated_autocorrelation_time(q))
    assert 0.88 <= inside / runs <= 0.99
    tau_true = (1 + a * a) / (1 - a * a)
    assert 0.7 * tau_true <= np.median(taus) <= 1.3 * tau_true
    # an overconfident filter (errors twice its sigma) falls outside with the same series
    q2 = 4.0 * q
    lo, hi, _ = single_run_bounds(q2, 3)
    assert not lo <= q2.mean() <= hi


@pytest.mark.slow
def test_kinect_flight_filter_nees_inside_the_runs_own_bound(tmp_path):
    """A 12 s kinect-camera flight (seed 3: neither the fit's seed 1 nor the main job's 0) at the
    main job's 640 x 480 through relnav run's path (real VO, the camera's VO profile): each VO-driven
    block's mean NEES is inside the run's own single-run 95% interval
    (:func:`tools.bench.kinect_run.single_run_bounds`, from the NEES series' autocorrelation)
    at the 99% level (Bonferroni: 95% for the 5 blocks jointly), and no more than a tenth of the VO
    results fail the gate (before the profile: a quarter)."""
    from scipy.stats import chi2

    from tools.evaluate import dof_of, errors, nees_series
    from tools.replay import run_recording
    from tools.sim.simulate import simulate

    d = tmp_path / "rec"
    simulate("manual", d, duration_s=12.0, seed=3, width=640, height=480, progress=False, camera_profile="kinect")
    out, truth, _ = run_recording(d, RunConfig(), vo="real", progress=False)
    assert out.vo_stats["vo_config"].startswith("kinect-sim")
    assert out.vo_stats["gated"] <= 0.1 * out.vo_stats["estimates"]
    nees = nees_series(errors(out, truth), out.P, out)
    dof = dof_of(out)
    for k in ("position", "attitude", "velocity", "gyro bias", "accel bias"):
        q = nees[k]
        _, _, n_eff = single_run_bounds(q, dof[k])
        lo, hi = (chi2.ppf(a, dof[k] * n_eff) / n_eff for a in (0.005, 0.995))
        assert lo <= q.mean() <= hi, f"{k}: mean NEES {q.mean():.2f} outside [{lo:.2f}, {hi:.2f}] (n_eff {n_eff:.0f})"

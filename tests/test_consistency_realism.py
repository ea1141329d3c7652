"""Consistency with the simulator's realism (manual-hard: 10 ms camera-IMU time offset, 1 deg / 1 cm
extrinsic error): `relnav consistency --scenario manual-hard --calibration` on a few 40 s flights,
VO drawn at the images' true exposure times through the true mounting (the filter has the stamps
and vehicle.toml's mounting). Every block's mean NEES (time offset and extrinsics included) must be
inside the two-sided 95% chi-square interval of the runs."""

import pytest

from frontend.config import FilterConfig
from tools.replay import RunConfig
from tools.synthetic.vo import SyntheticVoConfig


@pytest.mark.slow
def test_manual_hard_with_calibration_states_is_consistent(tmp_path):
    from tools.consistency import monte_carlo

    cfg = RunConfig(filter=FilterConfig(use_extrinsics=True, estimate_time_offset=True),
                    synthetic_vo=SyntheticVoConfig(std=[0.001] * 3 + [0.002] * 3))
    res = monte_carlo(range(1, 5), 40.0, cfg, workdir=tmp_path / "mc", progress=False, scenario="manual-hard")
    assert {"time offset", "extrinsic rotation", "extrinsic position", "accel bias"} <= set(res["nees"])
    assert res["dof"]["accel bias"] == 3
    for b, m in res["mean"].items():
        lo, hi = res["bounds"][b]
        assert lo <= m <= hi, (b, m, (lo, hi), res["mean"])
    # the offset is being learnt: its error at the end is well inside the 20 ms it started with
    e = abs(res["calibration"]["time offset error (ms)"][:, -1])
    assert e.max() < 5.0, e


def test_camera_profile_reaches_the_simulated_flights(tmp_path, monkeypatch):
    """`relnav consistency --camera-profile kinect` simulates every flight with that camera (its
    vehicle.toml declares it, so relnav run picks the VO settings for it); without the option the
    scenario's camera (manual: none, so the ideal one)."""
    import tomllib

    import tools.sim.simulate as sim
    from tools.consistency import monte_carlo

    seen = []
    real = sim.simulate

    def spy(scenario, out_dir, **kw):
        res = real(scenario, out_dir, **kw)
        with open(out_dir / "vehicle.toml", "rb") as f:
            seen.append(tomllib.load(f)["camera"].get("profile"))
        return res

    monkeypatch.setattr(sim, "simulate", spy)
    for cam, want in (("kinect", "kinect"), (None, "ideal")):
        res = monte_carlo(range(1, 2), 2.0, RunConfig(), workdir=tmp_path / f"mc-{cam}", progress=False,
                          backend=False, camera_profile=cam)
        assert seen[-1] == want and res["camera_profile"] == cam

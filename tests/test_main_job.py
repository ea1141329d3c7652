"""The README's main job (tools/main_job.py, ``bash tools/setup.sh run``): which camera it simulates,
where, and that a folder simulated with another camera is never reused or overwritten.

The commands it runs (``relnav simulate`` / ``relnav run``) are recorded, not executed: what they
compute is tested in test_simulate.py and the run tests."""

from __future__ import annotations

import pytest

from tools import main_job


@pytest.fixture
def calls(monkeypatch):
    seen: list[list[str]] = []

    def fake_relnav(argv):
        seen.append(list(argv))
        return 0

    monkeypatch.setattr(main_job, "relnav", fake_relnav)
    return seen


def _finished_flight(d, scenario_toml: str | None):
    d.mkdir(parents=True)
    (d / "truth.csv").write_text("t\n")
    (d / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    if scenario_toml is not None:
        (d / "scenario.toml").write_text(scenario_toml)


def test_default_is_the_kinect_camera_in_the_readme_folders(tmp_path, calls):
    assert main_job.main(["--out", str(tmp_path)]) == 0
    sim, run = calls
    assert sim[0] == "simulate"
    assert sim[sim.index("--camera-profile") + 1] == "kinect"
    assert sim[sim.index("--out") + 1] == str(tmp_path / "manual-seed0")
    assert run[0] == "run" and run[1] == str(tmp_path / "manual-seed0")
    assert run[run.index("--out") + 1] == str(tmp_path / "run-manual-seed0")


def test_ideal_camera_gets_its_own_folders(tmp_path, calls):
    assert main_job.main(["--out", str(tmp_path), "--camera-profile", "ideal", "--seed", "3"]) == 0
    sim, run = calls
    assert sim[sim.index("--camera-profile") + 1] == "ideal"
    assert sim[sim.index("--out") + 1] == str(tmp_path / "manual-ideal-seed3")
    assert run[run.index("--out") + 1] == str(tmp_path / "run-manual-ideal-seed3")


def test_reuses_a_flight_of_the_same_camera(tmp_path, calls, capsys):
    _finished_flight(tmp_path / "manual-seed0", 'name = "manual"\ncamera_profile = "kinect"\n')
    assert main_job.main(["--out", str(tmp_path)]) == 0
    assert [c[0] for c in calls] == ["run"]
    assert "reusing the simulated flight" in capsys.readouterr().err


@pytest.mark.parametrize("scenario_toml, made", [
    ('name = "manual"\n', "ideal"),  # a flight of a relnav before camera profiles
    ('name = "manual"\ncamera_profile = "ideal"\n', "ideal"),
])
def test_a_flight_of_another_camera_is_not_reused_and_left_as_it_is(tmp_path, calls, capsys, scenario_toml, made):
    d = tmp_path / "manual-seed0"
    _finished_flight(d, scenario_toml)
    before = sorted((p.name, p.read_bytes()) for p in d.iterdir())
    assert main_job.main(["--out", str(tmp_path)]) == 2
    assert calls == []
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"simulated with the {made} camera, not kinect" in err[0]
    assert sorted((p.name, p.read_bytes()) for p in d.iterdir()) == before

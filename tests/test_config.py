"""shared.config: defaults, TOML round trips, and errors that name the bad key."""

import msgspec
import numpy as np
import pytest

from shared.config import (CameraConfig, ConfigError, VehicleConfig, dump, dumps, load, loads,
                           merge_overrides)


def test_empty_file_gives_defaults():
    assert loads("", VehicleConfig) == VehicleConfig()


def test_round_trip_through_file(tmp_path):
    cfg = merge_overrides(VehicleConfig(), {"imu.rate_hz": 1000.0, "camera.width": 320})
    path = dump(cfg, tmp_path / "vehicle.toml")
    back = load(path, VehicleConfig)
    assert back == cfg
    assert back.imu.rate_hz == 1000.0 and back.camera.width == 320
    # the written file holds every field (the effective configuration), not only the changed ones
    text = path.read_text()
    for key in msgspec.structs.fields(VehicleConfig().sonar):
        assert key.name in text


def test_partial_file_keeps_other_defaults():
    cfg = loads("[sonar]\nnoise_std = 0.05\n", VehicleConfig)
    assert cfg.sonar.noise_std == 0.05
    assert cfg.sonar.rate_hz == VehicleConfig().sonar.rate_hz
    assert cfg.imu == VehicleConfig().imu


@pytest.mark.parametrize("text, key", [
    ("[imu]\nrate_hz = -1.0\n", "$.imu.rate_hz"),
    ("[imu]\nrate_hz = 'fast'\n", "$.imu.rate_hz"),
    ("[imu]\nrat_hz = 100.0\n", "rat_hz"),
    ("[camera]\np_BC = [1.0, 2.0]\n", "$.camera.p_BC"),
    ("[camera]\nwidth = 8\n", "$.camera.width"),
    ("[sonar]\ndropout_prob = 1.5\n", "$.sonar.dropout_prob"),
    ("[sonar]\nmin_range = 3.0\nmax_range = 2.0\n", "sonar.max_range"),
    ("[camera]\nq_BC_xyzw = [0.0, 0.0, 0.0, 2.0]\n", "camera.q_BC_xyzw"),
    ("[nonsense]\nx = 1\n", "nonsense"),
])
def test_errors_name_the_key(text, key):
    with pytest.raises(ConfigError) as e:
        loads(text, VehicleConfig, source="vehicle.toml")
    assert key in str(e.value) and "vehicle.toml" in str(e.value)


def test_bad_toml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not valid TOML"):
        loads("[imu\nrate_hz = 1", VehicleConfig, source="x.toml")
    with pytest.raises(ConfigError, match="cannot read"):
        load(tmp_path / "missing.toml", VehicleConfig)


def test_override_errors():
    with pytest.raises(ConfigError, match="no key"):
        merge_overrides(VehicleConfig(), {"imu.rate": 1.0})
    with pytest.raises(ConfigError, match="no section"):
        merge_overrides(VehicleConfig(), {"lidar.rate_hz": 1.0})
    with pytest.raises(ConfigError, match=r"\$\.imu\.rate_hz"):
        merge_overrides(VehicleConfig(), {"imu.rate_hz": -5.0})


def test_camera_helpers():
    cam = CameraConfig(fx=500.0, fy=510.0, cx=320.0, cy=240.0)
    K = cam.K
    assert np.allclose(K @ [0, 0, 1], [320, 240, 1])
    assert np.allclose(cam.T_BC[:3, 3], cam.p_BC)
    assert dumps(cam).count("fx") == 1


# ------------------------------------------------------------------ vehicle.toml: required keys
from shared.config import VEHICLE_REQUIRED, load_vehicle  # noqa: E402

REQUIRED = [f"{s}.{k}" for s, keys in VEHICLE_REQUIRED.items() for k in keys]


def _toml_without(cfg: VehicleConfig, drop: set[str]) -> str:
    data = msgspec.to_builtins(cfg)
    for dotted in drop:
        sec, key = dotted.split(".")
        data[sec].pop(key)
    return msgspec.toml.encode(data).decode()


def test_written_vehicle_file_is_complete(tmp_path):
    cfg = merge_overrides(VehicleConfig(), {"camera.fx": 131.25, "camera.fy": 131.25})
    back, defaults = load_vehicle(dump(cfg, tmp_path / "vehicle.toml"))
    assert back == cfg and defaults == []


@pytest.mark.parametrize("key", REQUIRED)
def test_each_required_vehicle_key_is_required(tmp_path, key):
    """A vehicle.toml without fx/fy ran with 525 px (the true value 131.25): now an error naming the key."""
    p = tmp_path / "vehicle.toml"
    p.write_text(_toml_without(VehicleConfig(), {key}))
    with pytest.raises(ConfigError) as e:
        load_vehicle(p)
    msg = str(e.value)
    assert str(p) in msg and f"missing required key {key} " in msg


def test_missing_keys_are_all_named_and_optional_ones_reported(tmp_path):
    p = tmp_path / "vehicle.toml"
    p.write_text(_toml_without(VehicleConfig(), {"camera.fx", "camera.fy"}))
    with pytest.raises(ConfigError, match=r"missing required keys camera\.fx, camera\.fy"):
        load_vehicle(p)
    # only the required keys: every other key takes its documented default, and is reported
    data = {s: {k: msgspec.to_builtins(getattr(VehicleConfig(), s))[k] for k in keys}
            for s, keys in VEHICLE_REQUIRED.items()}
    data["camera"].update(fx=131.25, fy=131.25)
    p.write_text(msgspec.toml.encode(data).decode())
    cfg, defaults = load_vehicle(p)
    assert cfg.camera.fx == 131.25 and cfg.airframe.gravity == VehicleConfig().airframe.gravity
    n_fields = sum(len(msgspec.structs.fields(getattr(VehicleConfig(), f.name)))
                   for f in msgspec.structs.fields(VehicleConfig))
    assert len(defaults) == n_fields - len(REQUIRED)
    assert "airframe.gravity = 9.80665" in defaults and "mocap.rate_hz = 100.0" in defaults
    assert not any(d.split(" = ")[0] in REQUIRED for d in defaults)
    # a bad value is still named before anything is said about missing keys
    p.write_text("[imu]\nrate_hz = -3.0\n")
    with pytest.raises(ConfigError, match=r"\$\.imu\.rate_hz"):
        load_vehicle(p)

"""Typed configuration, loaded from TOML with defaults and validation errors that name the key.

Every section is a ``msgspec.Struct`` with defaults, so an empty file is a valid configuration and a
file only needs the keys it changes. Unknown keys are errors (a typo must not be silently ignored).
Numeric ranges are checked by msgspec's constraints or by ``__post_init__``; either way the error
is a :class:`ConfigError` whose message names the file and the dotted key, e.g.
``vehicle.toml: Expected `float` > 0.0 - at `$.imu.rate_hz```.

``vehicle.toml`` (written by ``relnav simulate`` beside each flight, read by ``relnav run``) is a
:class:`VehicleConfig`: the sensors' rates, noise densities, latencies, the camera intrinsics and
extrinsics, and the airframe's drag coefficient. Read with :func:`load_vehicle`, it must give every
key of :data:`VEHICLE_REQUIRED` (what describes *this* vehicle: the camera's size, intrinsics and
mounting, the IMU's rate and noise, the sonar's noise and range, the drag coefficient), since a
default there would silently be another vehicle's; the other keys have documented defaults (used
by the simulator, or safe: gravity, latencies 0), and the keys a file leaves to them are reported.

Units: SI throughout. Noise densities are continuous-time: white noise in ``unit/sqrt(Hz)``
(e.g. gyro ``rad/s/sqrt(Hz)``), bias random walks in ``unit/s/sqrt(Hz)`` (gyro ``rad/s^2/sqrt(Hz)``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any, TypeVar

import msgspec

__all__ = [
    "Section", "ConfigError", "ImuConfig", "SonarConfig", "CameraConfig", "MocapConfig", "AirframeConfig",
    "VehicleConfig", "VEHICLE_REQUIRED", "load", "loads", "load_vehicle", "dump", "dumps", "save", "merge_overrides",
]

Pos = Annotated[float, msgspec.Meta(gt=0.0)]
NonNeg = Annotated[float, msgspec.Meta(ge=0.0)]
Prob = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
Vec3 = Annotated[list[float], msgspec.Meta(min_length=3, max_length=3)]
Quat = Annotated[list[float], msgspec.Meta(min_length=4, max_length=4)]
Vec5 = Annotated[list[float], msgspec.Meta(min_length=5, max_length=5)]

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration file or value is invalid; the message names the file and the key."""


class Section(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """The base of every relnav configuration section and TOML-backed record: keyword-only fields,
    and an unknown key is an error that names it (a typo never passes silently as a default)."""


class ImuConfig(Section):
    """Strapdown IMU, body frame FRD; the accelerometer measures specific force."""

    rate_hz: Pos = 100.0
    gyro_noise_density: NonNeg = 1.7e-4  # rad/s/sqrt(Hz)   (MEMS, ~0.6 deg/sqrt(h))
    gyro_bias_walk: NonNeg = 2.0e-5  # rad/s^2/sqrt(Hz)
    accel_noise_density: NonNeg = 2.0e-3  # m/s^2/sqrt(Hz)
    accel_bias_walk: NonNeg = 3.0e-4  # m/s^3/sqrt(Hz)
    gyro_bias_init: Vec3 = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.0])  # rad/s
    accel_bias_init: Vec3 = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.0])  # m/s^2
    latency_s: NonNeg = 0.0


class SonarConfig(Section):
    """Range finder along body +z (down) to the floor."""

    rate_hz: Pos = 40.0
    noise_std: NonNeg = 0.01  # m
    min_range: NonNeg = 0.15  # m
    max_range: Pos = 6.0  # m
    dropout_prob: Prob = 0.02
    outlier_prob: Prob = 0.01
    latency_s: NonNeg = 0.0

    def __post_init__(self) -> None:
        if self.max_range <= self.min_range:
            raise ValueError("sonar.max_range must exceed sonar.min_range")


class CameraConfig(Section):
    """Pinhole RGB-D camera (OpenCV optical frame C) mounted on the body at ``T_BC``."""

    rate_hz: Pos = 15.0
    width: Annotated[int, msgspec.Meta(ge=16, le=4096)] = 640
    height: Annotated[int, msgspec.Meta(ge=16, le=4096)] = 480
    fx: Pos = 525.0
    fy: Pos = 525.0
    cx: float = 319.5
    cy: float = 239.5
    # OpenCV radial-tangential distortion [k1, k2, p1, p2, k3] of the colour image (zeros: pinhole);
    # the depth image is registered to the raw (distorted) colour pixels.
    distortion: Vec5 = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0, 0.0])
    depth_min: NonNeg = 0.4  # m, nearer returns are holes
    depth_max: Pos = 6.0  # m, farther returns are holes
    depth_noise_a: NonNeg = 0.0012  # m, Kinect-like sigma(z) = a + b (z - 0.4)^2
    depth_noise_b: NonNeg = 0.0019  # 1/m
    depth_hole_prob: Prob = 0.01  # random missing pixels (plus grazing-angle dropouts)
    image_noise_std: NonNeg = 2.0  # grey levels
    exposure_s: NonNeg = 0.0  # > 0 turns on motion blur over this exposure
    latency_s: NonNeg = 0.0
    p_BC: Vec3 = msgspec.field(default_factory=lambda: [0.1, 0.0, 0.05])  # m, in B (FRD)
    # Looking forward: optical z = body x, optical x = body y, optical y = body z.
    q_BC_xyzw: Quat = msgspec.field(default_factory=lambda: [0.5, 0.5, 0.5, 0.5])
    # --- camera profile (tools.sim.render.CAMERA_PROFILES; shared/MODEL.md "Simulated camera").
    # Every default is the ideal camera: a file without these keys means exactly what it did before.
    profile: str = "ideal"  # the simulator's camera profile these values came from (information)
    rolling_shutter_s: Annotated[float, msgspec.Meta(ge=0.0, le=0.2)] = 0.0  # row read-out, top to bottom row (s)
    depth_time_offset_s: Annotated[float, msgspec.Meta(ge=-0.1, le=0.1)] = 0.0  # depth exposure - colour stamp (s)
    depth_noise_z2: NonNeg = 0.0  # 1/m: > 0 = disparity noise, sigma(1/z) constant, sigma(z) = this * z^2
    depth_disparity_step: NonNeg = 0.0  # 1/m: 1/z quantised in these steps (Kinect 1/(8 f b)); 0 = off
    depth_noise_corr: Prob = 0.0  # share of the depth noise variance that is spatially correlated (4x4 px box)
    depth_pattern_inv_m: Annotated[float, msgspec.Meta(ge=0.0, le=0.05)] = 0.0  # 1/m rms of a fixed per-pixel 1/z offset
    depth_pattern_px: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] = 3.0  # its Gaussian smoothing sigma (px at 640 wide)
    depth_border_frac: Annotated[list[float], msgspec.Meta(min_length=4, max_length=4)] = msgspec.field(
        default_factory=lambda: [0.0, 0.0, 0.0, 0.0])  # no depth in this share of the width/height: left right top bottom
    depth_shadow_baseline_m: NonNeg = 0.0  # IR projector at +x_C this far: background it cannot light is a hole
    depth_edge_hole_prob: Prob = 0.0  # a pixel beside a depth jump (> 8 %) is a hole with this probability
    depth_flying_prob: Prob = 0.0  # ... else a flying pixel (depth between the two sides) with this one
    depth_grazing_deg: Annotated[float, msgspec.Meta(ge=0.0, le=45.0)] = 12.0  # rays closer to the surface plane: holes
    image_noise_rgb_scale: Vec3 = msgspec.field(default_factory=lambda: [1.0, 1.0, 1.0])  # per channel x image_noise_std
    gain_std: Annotated[float, msgspec.Meta(ge=0.0, le=2.0)] = 0.0  # auto-exposure: std of the log gain
    gain_tau_s: Pos = 1.0  # auto-exposure: time constant of the log gain (s)

    def __post_init__(self) -> None:
        if self.depth_max <= self.depth_min:
            raise ValueError("camera.depth_max must exceed camera.depth_min")
        if not all(math.isfinite(c) for c in self.distortion):
            raise ValueError("camera.distortion must be 5 finite numbers [k1, k2, p1, p2, k3]")
        n = sum(c * c for c in self.q_BC_xyzw) ** 0.5
        if abs(n - 1.0) > 1e-6:
            raise ValueError(f"camera.q_BC_xyzw must be a unit quaternion (norm {n:.6g})")
        if not all(0.0 <= v < 0.5 for v in self.depth_border_frac):
            raise ValueError("camera.depth_border_frac: each share must be in [0, 0.5)")
        if not all(0.0 <= v <= 10.0 for v in self.image_noise_rgb_scale):
            raise ValueError("camera.image_noise_rgb_scale: each scale must be in [0, 10]")

    @property
    def K(self):
        import numpy as np

        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def D(self):
        """The distortion coefficients as a (5,) float array (OpenCV order k1, k2, p1, p2, k3)."""
        import numpy as np

        return np.asarray(self.distortion, dtype=float)

    @property
    def T_BC(self):
        from shared.geometry import pose_from_quat

        return pose_from_quat(self.p_BC, self.q_BC_xyzw)


class MocapConfig(Section):
    rate_hz: Pos = 100.0
    position_noise_std: NonNeg = 0.0005  # m
    attitude_noise_std: NonNeg = 0.001  # rad
    latency_s: NonNeg = 0.0


class AirframeConfig(Section):
    mass_kg: Pos = 3.65
    mu_over_m: NonNeg = 0.3  # 1/s, rotor drag: lateral specific force = -(mu/m) v_xy
    gravity: Pos = 9.80665  # m/s^2


class VehicleConfig(Section):
    """``vehicle.toml``: everything a run needs to know about the sensors and airframe."""

    airframe: AirframeConfig = msgspec.field(default_factory=AirframeConfig)
    imu: ImuConfig = msgspec.field(default_factory=ImuConfig)
    sonar: SonarConfig = msgspec.field(default_factory=SonarConfig)
    camera: CameraConfig = msgspec.field(default_factory=CameraConfig)
    mocap: MocapConfig = msgspec.field(default_factory=MocapConfig)


#: Keys ``vehicle.toml`` must give (see the module docstring), per section. Everything else may be
#: left out: airframe.gravity 9.80665 m/s^2, airframe.mass_kg (simulator), imu.latency_s 0,
#: imu.*_bias_init 0 (simulator), sonar.rate_hz 40 and sonar.dropout/outlier_prob (simulator),
#: sonar.latency_s 0, camera.rate_hz 15, camera.latency_s 0, the camera's depth range, depth noise,
#: holes, image noise and exposure (simulator), and the whole [mocap] section (simulator).
VEHICLE_REQUIRED: dict[str, tuple[str, ...]] = {
    "airframe": ("mu_over_m",),
    "imu": ("rate_hz", "gyro_noise_density", "gyro_bias_walk", "accel_noise_density", "accel_bias_walk"),
    "sonar": ("noise_std", "min_range", "max_range"),
    "camera": ("width", "height", "fx", "fy", "cx", "cy", "p_BC", "q_BC_xyzw"),
}


def load_vehicle(path: str | Path) -> tuple[VehicleConfig, list[str]]:
    """Read a ``vehicle.toml``: values validated as by :func:`load`, then every key of
    :data:`VEHICLE_REQUIRED` must be present (a :class:`ConfigError` names the missing ones).
    Returns the configuration and the defaults it took, as ``"section.key = value"`` strings."""
    path = Path(path)
    cfg = load(path, VehicleConfig)
    raw = msgspec.toml.decode(path.read_bytes())  # (valid TOML: load() decoded it)
    missing = [f"{sec}.{k}" for sec, keys in VEHICLE_REQUIRED.items() for k in keys
               if not isinstance(raw.get(sec), dict) or k not in raw[sec]]
    if missing:
        raise ConfigError(f"{path}: missing required key{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
                          "(this vehicle's own values have no default; `relnav simulate` writes complete files "
                          "and shared.bag.vehicle_from_bag drafts one from a bag)")
    defaults = []
    for f in msgspec.structs.fields(VehicleConfig):
        sec = getattr(cfg, f.name)
        given = raw.get(f.name) if isinstance(raw.get(f.name), dict) else {}
        for g in msgspec.structs.fields(type(sec)):
            if g.name not in given:
                defaults.append(f"{f.name}.{g.name} = {getattr(sec, g.name)!r}")
    return cfg, defaults


# --------------------------------------------------------------------------------------------
def loads(text: str | bytes, type: type[T], *, source: str = "<config>") -> T:
    """Decode TOML text into ``type``; errors name ``source`` and the dotted key."""
    try:
        return msgspec.toml.decode(text, type=type)
    except msgspec.ValidationError as e:
        raise ConfigError(f"{source}: {e}") from None
    except msgspec.DecodeError as e:
        raise ConfigError(f"{source}: not valid TOML: {e}") from None


def load(path: str | Path, type: type[T]) -> T:
    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read configuration: {e.strerror}") from None
    return loads(text, type, source=str(path))


def dumps(obj: Any) -> str:
    """TOML text of a config struct with every field written (the effective configuration)."""
    return msgspec.toml.encode(obj).decode()


def dump(obj: Any, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(dumps(obj))
    tmp.replace(path)
    return path


save = dump


def merge_overrides(obj: T, overrides: dict[str, Any]) -> T:
    """Apply ``{"imu.rate_hz": 1000.0, ...}`` to a config struct, re-validating the result."""
    data = msgspec.to_builtins(obj)
    for dotted, value in overrides.items():
        node = data
        keys = dotted.split(".")
        for k in keys[:-1]:
            if not isinstance(node, dict) or k not in node:
                raise ConfigError(f"override {dotted!r}: no section {k!r}")
            node = node[k]
        if not isinstance(node, dict) or keys[-1] not in node:
            raise ConfigError(f"override {dotted!r}: no key {keys[-1]!r}")
        node[keys[-1]] = value
    try:
        return msgspec.convert(data, type=type(obj))
    except msgspec.ValidationError as e:
        raise ConfigError(f"override: {e}") from None

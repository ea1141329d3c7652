"""Simulate a whole flight and write it as a recording directory (ROS 2 bag + truth).

``simulate(scenario, out_dir, ...)`` runs, in order: the closed-loop flight (truth trajectory),
the IMU, sonar and motion-capture models, then renders the RGB-D camera frame by frame while writing
every message to the bag in record-time order (sample time + the sensor's latency), so memory
stays bounded by one frame whatever the flight's length. The directory it writes:

- ``<dir>.mcap`` + ``metadata.yaml``: the ROS 2 bag (topics in :mod:`shared.bag`)
- ``truth.csv``: the true state at every IMU sample (W NED, B FRD; :data:`shared.bag.TRUTH_COLUMNS`)
- ``vehicle.toml``: the exact sensor configuration used (what ``relnav run`` reads)
- ``scenario.toml``: the effective scenario (duration, seed and command-line overrides applied);
  ``relnav simulate --scenario DIR/scenario.toml`` reproduces the flight byte for byte
- ``mocap.tum``: the motion-capture measurements, ``t x y z qx qy qz qw`` in W NED / B FRD
- ``calibration_truth.toml`` (only when the scenario's ``[realism]`` is on): the TRUE camera
  extrinsics and camera-IMU time offset, and the declared ones (:func:`calibration_truth`)

Optional realism (``Scenario.realism``, :class:`tools.sim.scenarios.Realism`, off by default):
a camera time-stamp offset, a camera mounting that differs from the declared ``T_BC`` and a
slowly varying image gain. With it off, nothing changes: the same files, byte for byte.

The output is written into a hidden sibling directory and moved into place at the end, so an
interrupted run never leaves a half-written recording under the requested name, and an existing
non-empty directory is never touched. Same inputs and seed give byte-identical files.

Random streams: one ``numpy.random.SeedSequence(seed)`` spawns independent generators for the IMU,
sonar, motion capture and camera, so changing one sensor's rate does not change another's noise.
The image gain (only when ``realism.gain_std > 0``) draws from a child of the camera's seed
sequence, so turning it on leaves the camera's pixel and depth noise as they were.
The room itself (geometry, textures) is built with a fixed seed: every flight in a layout flies
through the same room.
"""

from __future__ import annotations

import heapq
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np

from shared.bag import BagWriter, stamp_ns, write_truth, write_tum
from shared.config import VehicleConfig, dump

__all__ = ["SimulationError", "SimulationResult", "simulate", "check_out_dir", "prepare", "WORLD_SEED",
           "true_T_BC", "gain_step", "apply_gain", "calibration_truth", "scenario_toml", "needs_motion"]

WORLD_SEED = 0  # the room's textures; fixed so that every flight sees the same room
MAX_IMU_RATE_HZ = 1000.0  # the rate the vehicle dynamics are integrated at
MAX_DURATION_S = 3600.0  # longest flight (an hour of 640 x 480 RGB-D is about 80 GB of bag)


class SimulationError(ValueError):
    """Bad simulation request (output directory, overrides); the message says what to do."""


@dataclass
class SimulationResult:
    out_dir: Path
    bag_file: Path
    counts: dict[str, int]  # messages per topic
    frames: int
    duration_s: float
    seed: int
    timings_s: dict[str, float] = field(default_factory=dict)  # fly, world, sensors, render, write, total
    vehicle: VehicleConfig | None = None  # the configuration used (also in vehicle.toml)

    def files(self) -> list[Path]:
        return sorted(p for p in self.out_dir.iterdir())


def check_out_dir(out_dir: Path) -> None:
    """The output must be new or an empty directory: never overwrite a user's data; and its parent
    must be a directory we can write in (checked by creating and removing a probe there)."""
    try:
        if out_dir.exists() or out_dir.is_symlink():
            if not out_dir.is_dir():
                raise SimulationError(f"{out_dir}: exists and is not a directory; give a new directory for --out")
            if any(out_dir.iterdir()):
                raise SimulationError(f"{out_dir}: directory exists and is not empty; nothing was written "
                                      "(give a new or empty directory for --out)")
        parent = out_dir.parent
        parent.mkdir(parents=True, exist_ok=True)
        probe = parent / f".{out_dir.name}.probe-{os.getpid()}"
        probe.mkdir()
        probe.rmdir()
    except OSError as e:
        raise SimulationError(f"{out_dir}: cannot write there ({e.strerror or e}); give a writable --out") from None


def check_disk_space(out_dir: Path, vehicle: VehicleConfig, duration_s: float, compress: bool) -> None:
    """Refuse a flight whose bag would not fit: uncompressed RGB + 16-bit depth per frame (+10%)."""
    c = vehicle.camera
    need = 1.1 * duration_s * c.rate_hz * c.width * c.height * 5 * (0.5 if compress else 1.0)
    free = shutil.disk_usage(out_dir.parent).free
    if need > free:
        raise SimulationError(f"{out_dir}: the flight needs about {need / 1e9:.1f} GB and "
                              f"{free / 1e9:.1f} GB are free; shorten --duration or lower --width/--height")


def _camera_overrides(base: VehicleConfig, width: int | None, height: int | None) -> dict:
    """Overrides for a new image size keeping the field of view: intrinsics scale with the size."""
    c = base.camera
    out = {}
    if width is not None and width != c.width:
        s = width / c.width
        out.update({"camera.width": int(width), "camera.fx": c.fx * s, "camera.cx": (c.cx + 0.5) * s - 0.5})
    if height is not None and height != c.height:
        s = height / c.height
        out.update({"camera.height": int(height), "camera.fy": c.fy * s, "camera.cy": (c.cy + 0.5) * s - 0.5})
    return out


def prepare(scenario, *, duration_s: float | None = None, seed: int | None = None, width: int | None = None,
            height: int | None = None, imu_rate_hz: float | None = None, camera_profile: str | None = None,
            default_camera_profile: str = "ideal"):
    """The effective (Scenario, VehicleConfig): command-line values folded into the scenario (its
    ``vehicle_overrides`` gain the camera size and IMU rate, ``camera_profile`` the profile: the
    one given, else the scenario's, else ``default_camera_profile``), so ``scenario.toml``
    reproduces the run."""
    from tools.sim.render import CAMERA_PROFILES
    from tools.sim.scenarios import effective_vehicle, load_scenario

    sc = load_scenario(scenario) if isinstance(scenario, (str, Path)) else scenario
    changes = {}
    profile = camera_profile or sc.camera_profile or default_camera_profile
    if profile not in CAMERA_PROFILES:
        raise SimulationError(f"unknown camera profile {profile!r}; known: {', '.join(CAMERA_PROFILES)}")
    if profile != sc.camera_profile:
        changes["camera_profile"] = profile
        sc = msgspec.structs.replace(sc, camera_profile=profile)
    if duration_s is not None:
        if not 0 < duration_s <= MAX_DURATION_S:
            raise SimulationError(f"--duration must be in (0, {MAX_DURATION_S:g}] s, got {duration_s}")
        changes["duration_s"] = float(duration_s)
    elif not 0 < sc.duration_s <= MAX_DURATION_S:
        raise SimulationError(f"scenario {sc.name!r}: duration_s must be in (0, {MAX_DURATION_S:g}] s, "
                              f"got {sc.duration_s}")
    if seed is not None:
        changes["seed"] = int(seed)
    if int(changes.get("seed", sc.seed)) < 0:
        raise SimulationError(f"--seed must be >= 0, got {changes.get('seed', sc.seed)}")
    if imu_rate_hz is not None and not (0 < imu_rate_hz <= MAX_IMU_RATE_HZ):
        raise SimulationError(f"--imu-rate must be in (0, {MAX_IMU_RATE_HZ:g}] Hz (the dynamics run at "
                              f"{MAX_IMU_RATE_HZ:g} Hz), got {imu_rate_hz}")
    base = effective_vehicle(sc)
    over = dict(sc.vehicle_overrides)
    over.update(_camera_overrides(base, width, height))
    if imu_rate_hz is not None:
        over["imu.rate_hz"] = float(imu_rate_hz)
    changes["vehicle_overrides"] = over
    try:
        sc = msgspec.structs.replace(sc, **changes)
        vehicle = effective_vehicle(sc)
    except (msgspec.ValidationError, ValueError) as e:
        raise SimulationError(f"scenario {sc.name!r}: {e}") from None
    return sc, vehicle


# --------------------------------------------------------------------------------------------
# Realism (pure helpers)
# --------------------------------------------------------------------------------------------
def true_T_BC(T_BC_declared, realism) -> np.ndarray:
    """The true camera mounting (4, 4): ``T_BC_declared @ se3(Exp(rot), pos)`` with ``rot`` =
    ``realism.extrinsic_rot_error_deg`` (rotation vector, deg, in the declared C frame) and ``pos``
    = ``realism.extrinsic_pos_error_m`` (m, in the declared C frame)."""
    from shared.geometry import se3, so3_exp

    rot = np.radians(np.asarray(realism.extrinsic_rot_error_deg, float))
    return np.asarray(T_BC_declared, float) @ se3(so3_exp(rot), np.asarray(realism.extrinsic_pos_error_m, float))


def gain_step(x_prev: float | None, dt: float, std: float, tau: float, z: float) -> float:
    """One step of the log-gain, a stationary first-order Gauss-Markov process:
    ``x_0 = std z_0``; ``x_k = a x_{k-1} + std sqrt(1 - a^2) z_k`` with ``a = exp(-dt / tau)``
    (``dt`` s between frames, ``tau`` s, ``z`` a standard normal draw). ``var(x_k) = std^2``."""
    if x_prev is None:
        return float(std * z)
    a = float(np.exp(-dt / tau))
    return float(a * x_prev + std * np.sqrt(max(0.0, 1.0 - a * a)) * z)


def apply_gain(rgb: np.ndarray, log_gain: float) -> np.ndarray:
    """``rgb`` (H, W, 3) uint8 times ``exp(log_gain)``, rounded and clipped to 0..255 (uint8)."""
    g = np.float32(np.exp(log_gain))
    return np.clip(np.rint(rgb.astype(np.float32) * g), 0, 255).astype(np.uint8)


def _log_gains(realism, n: int, dt: float, ss_cam: np.random.SeedSequence) -> np.ndarray | None:
    """The log-gain of each of ``n`` frames ``dt`` s apart (:func:`gain_step`), or None when the gain
    is off. Drawn from a child of the camera's seed sequence (``ss_cam.spawn(1)``): the camera's own
    stream, hence its pixel and depth noise, is the same as with the gain off."""
    if not realism.gain_std > 0:
        return None
    z = np.random.default_rng(ss_cam.spawn(1)[0]).standard_normal(n)
    x = np.empty(n)
    prev = None
    for k in range(n):
        prev = x[k] = gain_step(prev, dt, realism.gain_std, realism.gain_tau_s, float(z[k]))
    return x


def needs_motion(camera) -> bool:
    """True when frames must be rendered from the motion (``Renderer.render_sensor_at``): a rolling
    shutter, a colour-depth time offset or a named non-ideal profile."""
    return bool(camera.rolling_shutter_s > 0 or camera.depth_time_offset_s != 0 or camera.profile != "ideal")


def _camera_log_gains(camera, n: int, ss_gain: np.random.SeedSequence) -> np.ndarray | None:
    """The camera profile's auto-exposure log gain of ``n`` frames (:func:`gain_step` with
    ``camera.gain_std``, ``camera.gain_tau_s``), from its own seed sequence; None when off."""
    if not camera.gain_std > 0:
        return None
    z = np.random.default_rng(ss_gain).standard_normal(n)
    x = np.empty(n)
    prev = None
    for k in range(n):
        prev = x[k] = gain_step(prev, 1.0 / camera.rate_hz, camera.gain_std, camera.gain_tau_s, float(z[k]))
    return x


def calibration_truth(vehicle: VehicleConfig, realism) -> dict:
    """The true camera calibration of a flight (what ``calibration_truth.toml`` holds):
    ``camera`` = the true ``p_BC`` (m, B FRD), ``q_BC_xyzw`` and ``time_offset_s`` (camera stamp
    minus true exposure time, s); ``declared`` = the ``vehicle.toml`` values; ``realism`` = the knobs."""
    from shared.geometry import quat_from_rot

    from tools.sim.render import true_camera

    c = vehicle.camera
    T = true_T_BC(c.T_BC, realism)
    q = quat_from_rot(T[:3, :3])
    q = q if q[3] >= 0 else -q
    out = {
        "camera": {"p_BC": [float(v) for v in T[:3, 3]], "q_BC_xyzw": [float(v) for v in q],
                   "time_offset_s": float(realism.camera_time_offset_s)},
        "declared": {"p_BC": [float(v) for v in c.p_BC], "q_BC_xyzw": [float(v) for v in c.q_BC_xyzw],
                     "time_offset_s": 0.0},
        "realism": msgspec.to_builtins(realism),
    }
    ct = true_camera(c)
    if ct != c:  # the camera profile's calibration error: the intrinsics the images were rendered with
        def intr(x):
            return {"fx": float(x.fx), "fy": float(x.fy), "cx": float(x.cx), "cy": float(x.cy),
                    "distortion": [float(v) for v in x.distortion]}

        out["camera"].update(intr(ct))
        out["declared"].update(intr(c))
    return out


def scenario_toml(sc) -> bytes:
    """``scenario.toml`` bytes of a Scenario. A default (off) ``realism`` section is left out, so
    scenarios without realism write exactly what they did before the section existed."""
    d = msgspec.to_builtins(sc)
    if not sc.realism.enabled:
        d.pop("realism", None)
    return msgspec.toml.encode(d)


def _stream(kind: str, prio: int, t: np.ndarray, latency_s: float):
    """(record ns, priority, index, kind) for each sample, in record order (constant latency)."""
    for k, tk in enumerate(t):
        yield stamp_ns(tk + latency_s), prio, k, kind


def simulate(scenario, out_dir, *, duration_s: float | None = None, seed: int | None = None,
             width: int | None = None, height: int | None = None, imu_rate_hz: float | None = None,
             nthreads: int = 1, progress: bool = True, compress: bool = False, camera_profile: str | None = None,
             default_camera_profile: str = "ideal") -> SimulationResult:
    """Simulate ``scenario`` (a name, a TOML path, or a Scenario) and write ``out_dir`` (see module doc).

    ``duration_s``, ``seed``, ``width``/``height`` (intrinsics scaled to keep the field of view),
    ``imu_rate_hz`` and ``camera_profile`` override the scenario; a scenario without a camera
    profile gets ``default_camera_profile`` (``relnav simulate``: ``kinect``). ``nthreads``:
    ray-casting threads. ``progress``: a tqdm bar on stderr. ``compress``: zstd chunk compression
    of the MCAP file (smaller, slower)."""
    from tools.sim.render import Renderer, true_camera
    from tools.sim.scenarios import fly
    from tools.sim.vehicle import quat_to_rot_batch
    from tools.sim.sensors import sample_times, simulate_imu, simulate_mocap, simulate_sonar
    from tools.sim.world import build_world

    out_dir = Path(out_dir).absolute()
    # the scenario and its overrides first: a mistake there must not leave an empty folder behind
    sc, vehicle = prepare(scenario, duration_s=duration_s, seed=seed, width=width, height=height,
                          imu_rate_hz=imu_rate_hz, camera_profile=camera_profile,
                          default_camera_profile=default_camera_profile)
    check_out_dir(out_dir)
    check_disk_space(out_dir, vehicle, sc.duration_s, compress)
    timings: dict[str, float] = {}
    t_all = time.perf_counter()

    t0 = time.perf_counter()
    try:
        traj = fly(sc, vehicle, seed=sc.seed)
    except ValueError as e:  # a plan the scenario cannot fly (too short, unreachable, ...)
        raise SimulationError(f"scenario {sc.name!r}: cannot plan the flight: {e}") from None
    timings["fly"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    world = build_world(sc.layout, seed=WORLD_SEED)
    timings["world"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    # spawn(5)'s first four children are spawn(4)'s: the fifth (camera auto-exposure) changes nothing else
    ss_imu, ss_sonar, ss_mocap, ss_cam, ss_gain = np.random.SeedSequence(sc.seed).spawn(5)
    imu = simulate_imu(traj, vehicle.imu, np.random.default_rng(ss_imu))
    sonar = simulate_sonar(traj, vehicle.sonar, np.random.default_rng(ss_sonar), raycast=world.raycast)
    mocap = simulate_mocap(traj, vehicle.mocap, np.random.default_rng(ss_mocap))
    real = sc.realism
    t_cam = sample_times(vehicle.camera.rate_hz, sc.duration_s)
    if real.camera_time_offset_s < 0:  # no frame stamped before the recording starts
        t_cam = t_cam[t_cam + real.camera_time_offset_s >= 0]
    stamp_cam = t_cam + real.camera_time_offset_s if real.camera_time_offset_s != 0 else t_cam
    cam = traj.sample(t_cam)
    exposure = vehicle.camera.exposure_s
    cam_end = traj.sample(np.minimum(t_cam + exposure, traj.t[-1])) if exposure > 0 else None
    truth = traj.sample(imu.t)
    timings["sensors"] = time.perf_counter() - t0

    cam_true = true_camera(vehicle.camera)  # the profile's calibration error (ideal: the declared camera)
    renderer = Renderer(world, cam_true, nthreads=nthreads)
    rng_cam = np.random.default_rng(ss_cam)
    T_BC = true_T_BC(vehicle.camera.T_BC, real) if real.enabled else vehicle.camera.T_BC
    log_gain = _log_gains(real, len(t_cam), 1.0 / vehicle.camera.rate_hz, ss_cam)
    # the camera's own auto-exposure (profile), independent of realism's gain: the two multiply
    cam_gain = _camera_log_gains(cam_true, len(t_cam), ss_gain)
    if cam_gain is not None:
        log_gain = cam_gain if log_gain is None else log_gain + cam_gain
    # the ideal camera is rendered as before (bit for bit); a profile with a rolling shutter or a
    # colour-depth offset renders each frame from the motion (stamp = middle row, mid-exposure)
    moving = needs_motion(cam_true)

    def poses_at(ts, T_BC=T_BC):
        """T_WC (N, 4, 4) of the true camera at true times ``ts`` (clipped to the flight)."""
        u, inv = np.unique(np.clip(np.asarray(ts, float).ravel(), traj.t[0], traj.t[-1]), return_inverse=True)
        tr = traj.sample(u)  # (Trajectory wants increasing times)
        T = np.zeros((len(u), 4, 4))
        T[:, :3, :3] = quat_to_rot_batch(tr.q_WB_xyzw)
        T[:, :3, 3] = tr.p_W
        T[:, 3, 3] = 1.0
        return (T @ T_BC)[inv]

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = out_dir.parent / f".{out_dir.name}.partial-{os.getpid()}"
    bag_dir = staging / out_dir.name
    t_render = t_write = 0.0
    try:
        staging.mkdir()
        streams = [
            _stream("imu", 0, imu.t, vehicle.imu.latency_s),
            _stream("sonar", 1, sonar.t, vehicle.sonar.latency_s),
            _stream("mocap", 2, mocap.t, vehicle.mocap.latency_s),
            _stream("camera", 3, stamp_cam, vehicle.camera.latency_s),
        ]
        from tqdm import tqdm

        bar = tqdm(total=len(t_cam), desc=f"simulate {sc.name}", unit="frame", file=sys.stderr,
                   disable=not progress, dynamic_ncols=True)
        with bar, BagWriter(bag_dir, vehicle, compress=compress) as w:
            for _, _, k, kind in heapq.merge(*streams):
                if kind == "camera":
                    ta = time.perf_counter()
                    if moving:
                        rgb, depth = renderer.render_sensor_at(poses_at, float(t_cam[k]), rng_cam)
                    else:
                        T_WC = cam.pose(k) @ T_BC
                        T_WC_end = cam_end.pose(k) @ T_BC if cam_end is not None else None
                        rgb, depth = renderer.render_sensor(T_WC, rng_cam, T_WC_end=T_WC_end)
                    if log_gain is not None:
                        rgb = apply_gain(rgb, float(log_gain[k]))
                    tb = time.perf_counter()
                    w.write_rgbd(float(stamp_cam[k]), rgb, depth)
                    t_render += tb - ta
                    t_write += time.perf_counter() - tb
                    bar.update(1)
                    continue
                ta = time.perf_counter()
                if kind == "imu":
                    w.write_imu(float(imu.t[k]), imu.gyro[k], imu.accel[k])
                elif kind == "sonar":
                    w.write_sonar(float(sonar.t[k]), float(sonar.range[k]))
                else:
                    w.write_mocap(float(mocap.t[k]), mocap.p_W[k], mocap.q_WB_xyzw[k])
                t_write += time.perf_counter() - ta
            counts = dict(w.counts)
        ta = time.perf_counter()
        write_truth(bag_dir / "truth.csv", truth.t, truth.p_W, truth.q_WB_xyzw, truth.v_B, imu.b_g, imu.b_a)
        write_tum(bag_dir / "mocap.tum", mocap.t, mocap.p_W, mocap.q_WB_xyzw)
        dump(vehicle, bag_dir / "vehicle.toml")
        (bag_dir / "scenario.toml").write_bytes(scenario_toml(sc))
        if real.enabled or cam_true != vehicle.camera:
            (bag_dir / "calibration_truth.toml").write_bytes(msgspec.toml.encode(calibration_truth(vehicle, real)))
        t_write += time.perf_counter() - ta
        if out_dir.exists():
            out_dir.rmdir()  # checked empty above; rmdir refuses if anything appeared since
        bag_dir.rename(out_dir)
    except OSError as e:  # disk full, a directory that went away, ...: nothing half-written is left
        raise SimulationError(f"{out_dir}: writing the flight failed ({e.strerror or e}); nothing was kept") from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)  # our own staging directory only
    timings["render"] = t_render
    timings["write"] = t_write
    timings["total"] = time.perf_counter() - t_all
    return SimulationResult(out_dir=out_dir, bag_file=out_dir / f"{out_dir.name}.mcap", counts=counts,
                            frames=len(t_cam), duration_s=sc.duration_s, seed=sc.seed, timings_s=timings,
                            vehicle=vehicle)


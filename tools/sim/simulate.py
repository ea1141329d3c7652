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

The output is written into a hidden sibling directory and moved into place at the end, so an
interrupted run never leaves a half-written recording under the requested name, and an existing
non-empty directory is never touched. Same inputs and seed give byte-identical files.

Random streams: one ``numpy.random.SeedSequence(seed)`` spawns independent generators for the IMU,
sonar, motion capture and camera, so changing one sensor's rate does not change another's noise.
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

__all__ = ["SimulationError", "SimulationResult", "simulate", "check_out_dir", "prepare", "WORLD_SEED"]

WORLD_SEED = 0  # the room's textures; fixed so that every flight sees the same room
MAX_IMU_RATE_HZ = 1000.0  # the rate the vehicle dynamics are integrated at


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
    """The output must be new or an empty directory: never overwrite a user's data."""
    if out_dir.exists() or out_dir.is_symlink():
        if not out_dir.is_dir():
            raise SimulationError(f"{out_dir}: exists and is not a directory; give a new directory for --out")
        if any(out_dir.iterdir()):
            raise SimulationError(f"{out_dir}: directory exists and is not empty; nothing was written "
                                  "(give a new or empty directory for --out)")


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
            height: int | None = None, imu_rate_hz: float | None = None):
    """The effective (Scenario, VehicleConfig): command-line values folded into the scenario (its
    ``vehicle_overrides`` gain the camera size and IMU rate), so ``scenario.toml`` reproduces the run."""
    from tools.sim.scenarios import effective_vehicle, load_scenario

    sc = load_scenario(scenario) if isinstance(scenario, (str, Path)) else scenario
    changes = {}
    if duration_s is not None:
        if not duration_s > 0:
            raise SimulationError(f"--duration must be positive, got {duration_s}")
        changes["duration_s"] = float(duration_s)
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


def _stream(kind: str, prio: int, t: np.ndarray, latency_s: float):
    """(record ns, priority, index, kind) for each sample, in record order (constant latency)."""
    for k, tk in enumerate(t):
        yield stamp_ns(tk + latency_s), prio, k, kind


def simulate(scenario, out_dir, *, duration_s: float | None = None, seed: int | None = None,
             width: int | None = None, height: int | None = None, imu_rate_hz: float | None = None,
             nthreads: int = 1, progress: bool = True, compress: bool = False) -> SimulationResult:
    """Simulate ``scenario`` (a name, a TOML path, or a Scenario) and write ``out_dir`` (see module doc).

    ``duration_s``, ``seed``, ``width``/``height`` (intrinsics scaled to keep the field of view) and
    ``imu_rate_hz`` override the scenario. ``nthreads``: ray-casting threads. ``progress``: a tqdm
    bar on stderr. ``compress``: zstd chunk compression of the MCAP file (smaller, slower)."""
    from tools.sim.render import Renderer
    from tools.sim.scenarios import fly
    from tools.sim.sensors import sample_times, simulate_imu, simulate_mocap, simulate_sonar
    from tools.sim.world import build_world

    out_dir = Path(out_dir).absolute()
    check_out_dir(out_dir)
    sc, vehicle = prepare(scenario, duration_s=duration_s, seed=seed, width=width, height=height,
                          imu_rate_hz=imu_rate_hz)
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
    ss_imu, ss_sonar, ss_mocap, ss_cam = np.random.SeedSequence(sc.seed).spawn(4)
    imu = simulate_imu(traj, vehicle.imu, np.random.default_rng(ss_imu))
    sonar = simulate_sonar(traj, vehicle.sonar, np.random.default_rng(ss_sonar), raycast=world.raycast)
    mocap = simulate_mocap(traj, vehicle.mocap, np.random.default_rng(ss_mocap))
    t_cam = sample_times(vehicle.camera.rate_hz, sc.duration_s)
    cam = traj.sample(t_cam)
    exposure = vehicle.camera.exposure_s
    cam_end = traj.sample(np.minimum(t_cam + exposure, traj.t[-1])) if exposure > 0 else None
    truth = traj.sample(imu.t)
    timings["sensors"] = time.perf_counter() - t0

    renderer = Renderer(world, vehicle.camera, nthreads=nthreads)
    rng_cam = np.random.default_rng(ss_cam)
    T_BC = vehicle.camera.T_BC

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
            _stream("camera", 3, t_cam, vehicle.camera.latency_s),
        ]
        from tqdm import tqdm

        bar = tqdm(total=len(t_cam), desc=f"simulate {sc.name}", unit="frame", file=sys.stderr,
                   disable=not progress, dynamic_ncols=True)
        with bar, BagWriter(bag_dir, vehicle, compress=compress) as w:
            for _, _, k, kind in heapq.merge(*streams):
                if kind == "camera":
                    ta = time.perf_counter()
                    T_WC = cam.pose(k) @ T_BC
                    T_WC_end = cam_end.pose(k) @ T_BC if cam_end is not None else None
                    rgb, depth = renderer.render_sensor(T_WC, rng_cam, T_WC_end=T_WC_end)
                    tb = time.perf_counter()
                    w.write_rgbd(float(t_cam[k]), rgb, depth)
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
        (bag_dir / "scenario.toml").write_bytes(msgspec.toml.encode(sc))
        t_write += time.perf_counter() - ta
        if out_dir.exists():
            out_dir.rmdir()  # checked empty above; rmdir refuses if anything appeared since
        bag_dir.rename(out_dir)
    finally:
        shutil.rmtree(staging, ignore_errors=True)  # our own staging directory only
    timings["render"] = t_render
    timings["write"] = t_write
    timings["total"] = time.perf_counter() - t_all
    return SimulationResult(out_dir=out_dir, bag_file=out_dir / f"{out_dir.name}.mcap", counts=counts,
                            frames=len(t_cam), duration_s=sc.duration_s, seed=sc.seed, timings_s=timings,
                            vehicle=vehicle)


"""Benchmark: RGB-D rendering frames per second on one core.

    python -m tools.bench.render [--layout room] [--frames 30] [--seed 0]

For each resolution (640 x 480 and 320 x 240, intrinsics scaled) and mode it renders the same
random poses inside the room (level-ish, looking in random horizontal directions) with
``nthreads=1`` and prints the median frames/s from wall time and from process CPU time (the
machine may be shared; CPU time is the cost on one core). Modes, measured side by side:

- ``ideal``: ``Renderer.render`` (ray cast, texture, shading);
- ``sensor``: ``Renderer.render_sensor`` (plus image noise, depth noise, holes);
- ``sensor+blur``: with a 10 ms exposure while moving at 1 m/s and turning at 60 deg/s;
- ``ideal, Embree only``: every pixel cast by Embree (``shell_shortcut=False``), for the ratio;
- ``kinect``: the ``kinect`` camera profile as ``relnav simulate`` renders it
  (``Renderer.render_sensor_at``: true distortion, rolling shutter, image-space blur over its 33 ms
  exposure, the depth rendered again 11 ms earlier, Kinect depth model), moving at 0.5 m/s and
  turning at 30 deg/s (the ``manual`` flight's pace);
- ``kinect, fast``: the same at 1 m/s and 100 deg/s (hand-held, fr1_rpy's pace);
- ``kinect, subframe blur``: the ``manual`` pace with the blur from re-rendered sub-frames.
"""

from __future__ import annotations

import argparse
import sys
import time

import msgspec
import numpy as np

from shared.config import CameraConfig
from shared.geometry import R_B_OPTICAL_FORWARD, rot_from_euler_zyx, se3, so3_exp
from tools.sim.render import Renderer, camera_profile, true_camera
from tools.sim.world import build_world


def random_poses(layout, n: int, rng: np.random.Generator, margin: float = 0.5) -> list[np.ndarray]:
    """``n`` camera poses T_WC at free points, yaw uniform, pitch and roll within +-10 / 5 deg."""
    out = []
    while len(out) < n:
        p = np.array([rng.uniform(*layout.x_range), rng.uniform(*layout.y_range),
                      -rng.uniform(0.5, layout.height - 0.5)])
        if layout.is_free(p, margin):
            R_WB = rot_from_euler_zyx(np.radians(rng.uniform(-5, 5)), np.radians(rng.uniform(-10, 10)),
                                      rng.uniform(-np.pi, np.pi))
            out.append(se3(R_WB @ R_B_OPTICAL_FORWARD, p))
    return out


def _moved(T_WC: np.ndarray, dt: float) -> np.ndarray:
    """Pose after ``dt`` s moving 1 m/s along optical z and turning 60 deg/s about optical y."""
    T = T_WC.copy()
    T[:3, :3] = T_WC[:3, :3] @ so3_exp([0.0, np.radians(60.0) * dt, 0.0])
    T[:3, 3] = T_WC[:3, 3] + T_WC[:3, 2] * 1.0 * dt
    return T


def _mover(T_WC: np.ndarray, speed: float, rate_dps: float):
    """``poses_at(ts)`` of a camera at ``T_WC`` at t = 0 moving ``speed`` m/s along optical z and
    turning ``rate_dps`` about optical y."""
    def poses_at(ts):
        ts = np.asarray(ts, float)
        a = np.radians(rate_dps) * ts
        Ry = np.zeros((len(ts), 3, 3))  # so3_exp([0, a, 0]), vectorised
        Ry[:, 0, 0] = Ry[:, 2, 2] = np.cos(a)
        Ry[:, 0, 2] = np.sin(a)
        Ry[:, 2, 0] = -np.sin(a)
        Ry[:, 1, 1] = 1.0
        out = np.repeat(T_WC[None], len(ts), axis=0)
        out[:, :3, :3] = T_WC[:3, :3] @ Ry
        out[:, :3, 3] = T_WC[:3, 3] + ts[:, None] * speed * T_WC[:3, 2]
        return out

    return poses_at


def _time(fn, poses) -> tuple[float, float]:
    """Median frames/s over ``poses`` from wall and CPU time (one warm-up call first)."""
    fn(poses[0])
    wall, cpu = [], []
    for T in poses:
        t0, c0 = time.perf_counter(), time.process_time()
        fn(T)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return 1.0 / float(np.median(wall)), 1.0 / float(np.median(cpu))


def run(layout: str = "room", frames: int = 30, seed: int = 0) -> list[tuple[str, str, float, float]]:
    t0 = time.perf_counter()
    world = build_world(layout, seed=seed)
    t_build = time.perf_counter() - t0
    print(f"world '{layout}' (seed {seed}): {len(world.surfaces)} surfaces, "
          f"textures {world.atlas.nbytes / 1e6:.0f} MB, built in {t_build:.1f} s")
    poses = random_poses(world.layout, frames, np.random.default_rng(seed))
    rows = []
    base = CameraConfig()
    for w, h in ((640, 480), (320, 240)):
        k = w / base.width
        cam = msgspec.structs.replace(base, width=w, height=h, fx=base.fx * k, fy=base.fy * k,
                                      cx=(base.cx + 0.5) * k - 0.5, cy=(base.cy + 0.5) * k - 0.5)
        r = Renderer(world, cam, nthreads=1)
        rb = Renderer(world, msgspec.structs.replace(cam, exposure_s=0.01), nthreads=1)
        re = Renderer(world, cam, nthreads=1, shell_shortcut=False)
        kin = true_camera(msgspec.structs.replace(camera_profile("kinect"), width=w, height=h,
                                                  fx=camera_profile("kinect").fx * k, fy=camera_profile("kinect").fy * k,
                                                  cx=(camera_profile("kinect").cx + 0.5) * k - 0.5,
                                                  cy=(camera_profile("kinect").cy + 0.5) * k - 0.5))
        rk = Renderer(world, kin, nthreads=1)
        rng = np.random.default_rng(1)
        modes = [
            ("ideal", lambda T: r.render(T)),
            ("sensor", lambda T: r.render_sensor(T, rng)),
            ("sensor+blur", lambda T: rb.render_sensor(T, rng, T_WC_end=_moved(T, 0.01))),
            ("ideal, Embree only", lambda T: re.render(T)),
            ("kinect", lambda T: rk.render_sensor_at(_mover(T, 0.5, 30.0), 0.0, rng)),
            ("kinect, fast", lambda T: rk.render_sensor_at(_mover(T, 1.0, 100.0), 0.0, rng)),
            ("kinect, subframe blur", lambda T: rk.render_sensor_at(_mover(T, 0.5, 30.0), 0.0, rng, blur="subframes")),
        ]
        for name, fn in modes:
            fw, fc = _time(fn, poses)
            rows.append((f"{w}x{h}", name, fw, fc))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench.render", description=__doc__.split("\n")[0])
    ap.add_argument("--layout", default="room", help="layout name (default: room)")
    ap.add_argument("--frames", type=int, default=30, help="random poses per row (default: 30, at least 30)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.frames < 30:
        ap.error("--frames must be at least 30 (medians over at least 30 frames)")
    try:
        rows = run(args.layout, args.frames, args.seed)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"\nrendering, one core (nthreads=1), median over {args.frames} random poses")
    print(f"{'resolution':<11} {'mode':<22} {'frames/s (wall)':>16} {'frames/s (CPU)':>15}")
    for res, mode, fw, fc in rows:
        print(f"{res:<11} {mode:<22} {fw:16.1f} {fc:15.1f}")
    goal = next(fc for res, mode, _, fc in rows if res == "640x480" and mode == "sensor")
    verdict = "met" if goal >= 15 else "NOT met"
    print(f"\ngoal: sensor at 640x480 >= 15 frames/s on one core: {verdict} ({goal:.1f} by CPU time)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

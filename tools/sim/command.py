"""``relnav simulate``: simulate an indoor flight and write it as a ROS 2 bag with truth.

Only wires arguments to :func:`tools.sim.simulate.simulate`; prints where the files are."""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="manual",
                        help="built-in scenario name (hover, manual, manual-hard, waypoints, loop) or a .toml file "
                             "(default: manual)")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output directory: must not exist, or be empty")
    parser.add_argument("--duration", type=float, metavar="S", help="flight duration in seconds (default: the scenario's)")
    parser.add_argument("--seed", type=int, metavar="N", help="random seed (default: the scenario's)")
    parser.add_argument("--width", type=int, metavar="W", help="image width in pixels (intrinsics scale to keep the field of view)")
    parser.add_argument("--height", type=int, metavar="H", help="image height in pixels")
    parser.add_argument("--imu-rate", type=float, metavar="HZ", help="IMU rate in Hz (default 100, up to 1000)")
    parser.add_argument("--threads", type=int, default=1, metavar="N", help="ray-casting threads (default 1, 0 = all cores)")
    parser.add_argument("--compress", action="store_true", help="zstd-compress the MCAP chunks (smaller, slower)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--camera-profile", metavar="NAME",
                        help="camera profile: kinect (a real Kinect v1's noise, holes, blur, rolling shutter, "
                             "distortion, exposure; the default) or ideal (noise-free geometry, the old camera); "
                             "default: the scenario's, else kinect")


def main(args: argparse.Namespace) -> int:
    from shared.bag import BagError
    from shared.config import ConfigError
    from tools.sim.simulate import SimulationError, simulate

    if args.threads < 0:
        print(f"relnav simulate: error: --threads must be >= 0 (0 = all cores), got {args.threads}", file=sys.stderr)
        return 2
    try:
        res = simulate(args.scenario, args.out, duration_s=args.duration, seed=args.seed, width=args.width,
                       height=args.height, imu_rate_hz=args.imu_rate, nthreads=args.threads,
                       progress=not args.quiet, compress=args.compress,
                       camera_profile=args.camera_profile, default_camera_profile="kinect")
    except (SimulationError, ConfigError, BagError) as e:
        print(f"relnav simulate: error: {e}", file=sys.stderr)
        return 2
    t = res.timings_s
    print(f"simulated {res.duration_s:g} s (seed {res.seed}, {res.frames} camera frames) in {t['total']:.1f} s "
          f"(fly {t['fly']:.1f}, sensors {t['sensors']:.1f}, render {t['render']:.1f}, write {t['write']:.1f})")
    print(f"recording: {res.out_dir}")
    for p in res.files():
        what = {"metadata.yaml": "bag metadata", "truth.csv": "true state at every IMU sample (W NED, B FRD)",
                "vehicle.toml": "sensor configuration used", "scenario.toml": "effective scenario (re-run with --scenario)",
                "mocap.tum": "motion-capture poses (TUM, W NED)"}.get(p.name, "ROS 2 bag (MCAP)" if p.suffix == ".mcap" else "")
        print(f"  {p.name:<24} {p.stat().st_size / 1e6:9.2f} MB  {what}")
    print("  topics: " + ", ".join(f"{k} {v}" for k, v in res.counts.items()))
    return 0

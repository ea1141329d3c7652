"""The README's main job: simulate the default flight (the `manual` scenario, with the `kinect`
camera profile), run the front end (real VO + relative MEKF) and the back end over it, and say
where the report is.

    bash tools/setup.sh run [--out DIR] [--seed N] [--scenario NAME] [--camera-profile NAME]

Re-running reuses a finished simulation and a finished run in the same folder instead of
overwriting them. The flight of a profile other than `kinect` goes to its own folder
(`manual-ideal-seed0`); a folder simulated with another camera (e.g. by an older relnav, whose
flights were all `ideal`) is not reused: the job stops with one line and leaves it as it is.
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path

from tools.cli import main as relnav

DEFAULT_CAMERA_PROFILE = "kinect"


def simulated_profile(sim_dir: Path) -> str:
    """The camera profile a finished simulation was made with (its ``scenario.toml``; flights of
    a relnav before camera profiles have none and were rendered by the ideal camera)."""
    try:
        sc = tomllib.loads((sim_dir / "scenario.toml").read_text())
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError):
        return "unknown"
    return sc.get("camera_profile") or "ideal"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tools/setup.sh run", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/default"), help="output folder (default runs/default)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scenario", default="manual")
    p.add_argument("--camera-profile", default=DEFAULT_CAMERA_PROFILE, metavar="NAME",
                   help="simulated camera: kinect (a real Kinect v1, the default) or ideal (noise-free)")
    args = p.parse_args(argv)

    tag = "" if args.camera_profile == DEFAULT_CAMERA_PROFILE else f"-{args.camera_profile}"
    sim_dir = args.out / f"{args.scenario}{tag}-seed{args.seed}"
    if (sim_dir / "truth.csv").exists() and (sim_dir / "metadata.yaml").exists():
        made = simulated_profile(sim_dir)
        if made != args.camera_profile:
            print(f"relnav: error: {sim_dir} holds a flight simulated with the {made} camera, not "
                  f"{args.camera_profile}: remove that folder or give another --out", file=sys.stderr)
            return 2
        print(f"relnav: reusing the simulated flight in {sim_dir}", file=sys.stderr)
    else:
        rc = relnav(["simulate", "--scenario", args.scenario, "--seed", str(args.seed), "--out", str(sim_dir),
                     "--camera-profile", args.camera_profile])
        if rc:
            return rc
    print(f"simulated flight (ROS 2 bag + truth.csv + vehicle.toml): {sim_dir.resolve()}")
    run_dir = args.out / f"run-{args.scenario}{tag}-seed{args.seed}"
    if (run_dir / "report.md").exists():
        print(f"relnav: reusing the finished run in {run_dir}", file=sys.stderr)
        print(f"report: {(run_dir / 'report.md').resolve()}")
        return 0
    force = ["--force"] if run_dir.exists() else []  # an unfinished run (no report.md) is replaced
    return relnav(["run", str(sim_dir), "--out", str(run_dir), "--seed", str(args.seed), *force])


if __name__ == "__main__":
    sys.exit(main())

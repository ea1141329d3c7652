"""The README's main job: simulate the default flight (the `manual` scenario), run the front end
(real VO + relative MEKF) and the back end over it, and say where the report is.

    bash tools/setup.sh run [--out DIR] [--seed N] [--scenario NAME]

Re-running reuses a finished simulation and a finished run in the same folder instead of
overwriting them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tools.cli import main as relnav


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tools/setup.sh run", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/default"), help="output folder (default runs/default)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scenario", default="manual")
    args = p.parse_args(argv)

    sim_dir = args.out / f"{args.scenario}-seed{args.seed}"
    if (sim_dir / "truth.csv").exists() and (sim_dir / "metadata.yaml").exists():
        print(f"relnav: reusing the simulated flight in {sim_dir}", file=sys.stderr)
    else:
        rc = relnav(["simulate", "--scenario", args.scenario, "--seed", str(args.seed), "--out", str(sim_dir)])
        if rc:
            return rc
    print(f"simulated flight (ROS 2 bag + truth.csv + vehicle.toml): {sim_dir.resolve()}")
    run_dir = args.out / f"run-{args.scenario}-seed{args.seed}"
    if (run_dir / "report.md").exists():
        print(f"relnav: reusing the finished run in {run_dir}", file=sys.stderr)
        print(f"report: {(run_dir / 'report.md').resolve()}")
        return 0
    force = ["--force"] if run_dir.exists() else []  # an unfinished run (no report.md) is replaced
    return relnav(["run", str(sim_dir), "--out", str(run_dir), "--seed", str(args.seed), *force])


if __name__ == "__main__":
    sys.exit(main())

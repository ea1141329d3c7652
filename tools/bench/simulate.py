"""Benchmark: wall time of ``relnav simulate`` for the ``manual`` scenario and its parts.

    python -m tools.bench.simulate                 # full 80 s at 640 x 480 (a few minutes)
    python -m tools.bench.simulate --duration 10 --width 320 --height 240

Prints one table: fly (closed-loop dynamics), world (building the room), sensors (IMU, sonar,
mocap models, truth sampling), render (ray casting the camera), write (serialising and writing the
bag and the files beside it), total, and the resulting rates. One run (the parts are measured
inside it); the output goes to a temporary directory that is deleted afterwards unless --keep.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="manual")
    ap.add_argument("--duration", type=float, help="seconds (default: the scenario's, 80 s for manual)")
    ap.add_argument("--width", type=int)
    ap.add_argument("--height", type=int)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--compress", action="store_true")
    ap.add_argument("--keep", metavar="DIR", help="write the recording to DIR and keep it")
    args = ap.parse_args(argv)

    from tools.sim.simulate import simulate

    with tempfile.TemporaryDirectory(prefix="relnav-bench-") as tmp:
        out = Path(args.keep) if args.keep else Path(tmp) / "manual"
        res = simulate(args.scenario, out, duration_s=args.duration, width=args.width, height=args.height,
                       nthreads=args.threads, compress=args.compress, progress=sys.stderr.isatty())
        size = sum(p.stat().st_size for p in res.out_dir.iterdir())
    t = res.timings_s
    print(f"relnav simulate --scenario {args.scenario}: {res.duration_s:g} s flight, {res.frames} frames, "
          f"{res.vehicle.camera.width}x{res.vehicle.camera.height}, threads {args.threads}, compress {args.compress}, output {size / 1e6:.0f} MB")
    print(f"{'part':<10} {'wall s':>9} {'share':>7}")
    for k in ("fly", "world", "sensors", "render", "write", "total"):
        print(f"{k:<10} {t[k]:9.2f} {t[k] / t['total']:7.1%}")
    print(f"render {res.frames / t['render']:.1f} frames/s; whole simulation {res.duration_s / t['total']:.2f}x real time")
    return 0


if __name__ == "__main__":
    sys.exit(main())

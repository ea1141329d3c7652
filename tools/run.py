"""``relnav run INPUT --out DIR``: the front end (and the back end) over a recording, with outputs.

``INPUT``: a directory with a rosbag2 bag (IMU, sonar, colour + depth images) and a
``vehicle.toml``, e.g. one written by ``relnav simulate``; ``truth.csv`` is optional.

``--vo real`` (default): the keyframe VO on the images, inline and deterministic (each result
reaches the filter ``vo_delay_s`` after its image), and the back end (GTSAM pose graph, synchronous
optimiser; ``--place-recognition`` searches keyframes for loop closures) on every edge and
keyframe, in one process. ``--no-backend`` runs the front end only. ``--vo synthetic`` draws the VO
results from the truth instead (images unused; the back end takes the edges, without keyframes).

The VO settings follow the recording's camera unless ``--config`` has a ``[vo]`` section (which
always wins): a flight simulated with the Kinect camera (``vehicle.toml`` ``camera.profile =
"kinect"``) gets :func:`frontend.vo_config.sim_kinect_profile`, anything else the ``[vo]``
defaults (:func:`tools.replay.select_vo_config`); ``config.toml`` holds the settings used and
``report.md`` says which and why.

Writes into DIR the files of :mod:`tools.outputs` (states, edges, global trajectory, configuration,
the map and report; with truth also metrics and figures).

An INPUT without IMU (a TUM RGB-D folder, or a bag whose IMU topic is empty) is a **VO-only run**
(:mod:`tools.vo_only`): the keyframe VO and a 6-DoF pose graph of the keyframes with loop closures;
``--config`` then takes ``[vo]`` and ``[loops]``, ``--no-backend`` turns the loop closures off and
``--truth-offset S`` evaluates against the ground truth at image stamp + S.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", metavar="INPUT",
                        help="a recording directory (bag + vehicle.toml), e.g. from `relnav simulate`")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output directory: new or empty (written beside it, then renamed into place)")
    parser.add_argument("--force", action="store_true", help="replace a non-empty --out (as a whole, at the end)")
    parser.add_argument("--vo", default="real", choices=["real", "synthetic"],
                        help="VO source: 'real' runs the keyframe VO on the images (default); "
                             "'synthetic' draws VO results from the truth")
    parser.add_argument("--config", metavar="FILE",
                        help="TOML with [filter], [vo], [synthetic_vo] sections and vo_delay_s")
    parser.add_argument("--seed", type=int, default=0, metavar="N", help="seed of the synthetic VO noise")
    parser.add_argument("--no-backend", action="store_true", help="front end only (no pose graph, no map/)")
    parser.add_argument("--place-recognition", action="store_true",
                        help="back end searches keyframes for loop closures (~0.2 s per keyframe)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--truth-offset", type=float, default=0.0, metavar="S",
                        help="VO-only runs: evaluate against the ground truth at image stamp + S seconds "
                             "(-0.01 for TUM freiburg1_rpy, see relnav vo)")


def main(args: argparse.Namespace) -> int:
    from shared.bag import BagError
    from shared.config import ConfigError, load
    from tools.evaluate import table_i_md
    from tools.outputs import OutputError, check_out_dir, staged_out_dir, write_outputs
    from tools.replay import RunConfig, run_recording

    def error(msg) -> int:
        print(f"relnav run: error: {msg}", file=sys.stderr)
        return 2

    inp = Path(args.input)
    if not inp.exists():
        return error(f"{inp}: no such recording directory")
    from tools.vo_only import is_vo_only_input

    if is_vo_only_input(inp):  # no IMU: the VO and a 6-DoF pose graph with loop closures
        from tools.vo_only import run_command

        return run_command(args)
    if args.seed < 0:
        return error(f"--seed must be >= 0, got {args.seed}")
    force = getattr(args, "force", False)
    backend = not getattr(args, "no_backend", False)
    t_wall = time.perf_counter()
    try:
        check_out_dir(Path(args.out), force)  # before the run, not after it
        cfg = load(args.config, RunConfig) if args.config else RunConfig()
        # an explicit [vo] in --config always wins; else the VO settings of the recording's camera
        vo_profile = "given" if args.config and has_section(args.config, "vo") else "auto"
        out, truth, _ = run_recording(args.input, cfg, seed=args.seed, vo=args.vo, progress=not args.quiet,
                                      backend=backend, place_recognition=getattr(args, "place_recognition", False),
                                      vo_profile=vo_profile, filter_keys=section_keys(args.config, "filter"))
        lost = lost_imu(out.counts, out.t.size)
        if lost:
            return error(lost)
        with staged_out_dir(Path(args.out), force) as stage:
            m = write_outputs(stage, out, out.config or cfg, truth)
    except (ConfigError, BagError, OutputError, ValueError, OSError) as e:
        return error(e)
    wall = time.perf_counter() - t_wall
    dur = out.t[-1] - out.t[0]
    print(f"{dur:.1f} s of flight in {wall:.1f} s ({dur / max(wall, 1e-9):.1f}x real time), VO {out.vo}, "
          f"{len(out.edges)} new nodes -> {args.out}")
    if out.vo_stats:
        vs = out.vo_stats
        fails = ", ".join(f"{k}={v}" for k, v in vs["failures"].items()) or "none"
        print(f"VO: {vs['frames']} frames, {vs['estimates']} estimates, {vs['accepted']} applied, "
              f"{vs['keyframes']} keyframes; no estimate: {fails}")
        if vs.get("vo_config"):
            print(f"VO configuration: {vs['vo_config']}")
    if m is not None:
        print("\n".join(table_i_md(m)))
        for name, tr in m["trajectory"].items():
            print(f"{name}: ATE RMSE {tr['ate_m']['rmse']:.3f} m" + (
                f", RPE RMSE {tr['rpe_m']['rmse']:.3f} m per {tr['rpe_delta_m']:.2f} m" if tr["rpe_m"] else ""))
    else:
        print("no truth.csv: no accuracy numbers")
    print(f"report: {(Path(args.out) / 'report.md').resolve()}")
    return 0


def has_section(path: str, name: str) -> bool:
    """True when the TOML file at ``path`` has a top-level table ``name`` (it was loaded
    already, so a file that fails to parse here has no such table)."""
    import tomllib

    try:
        return isinstance(tomllib.loads(Path(path).read_text()).get(name), dict)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return False


def section_keys(path: str | None, name: str) -> frozenset:
    """The keys of the top-level table ``name`` of the TOML file at ``path`` (empty without one)."""
    import tomllib

    if not path:
        return frozenset()
    try:
        t = tomllib.loads(Path(path).read_text()).get(name)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return frozenset()
    return frozenset(t) if isinstance(t, dict) else frozenset()


def lost_imu(counts: dict, n_used: int) -> str | None:
    """A message when most IMU samples were dropped as not increasing (the first sample, which
    starts the filter's clock, was stamped ahead of the rest), else None."""
    dropped = int(counts.get("filter.imu_time_not_increasing", counts.get("imu_time_not_increasing", 0)))
    if dropped > n_used:
        return (f"{dropped} of {dropped + n_used} IMU samples were not after the filter's clock and were dropped "
                "(is the first IMU time stamp wrong?); no outputs written")
    return None

"""The ``relnav`` command line. Each command lives in its own module with two functions,
``add_arguments(parser)`` and ``main(args) -> int``, and only wires arguments to library calls.
Modules are imported when their command runs, so ``relnav --help`` stays fast."""

from __future__ import annotations

import argparse
import importlib
import sys

# (command, module, one-line help). Add a command by adding a line here.
COMMANDS: list[tuple[str, str, str]] = [
    ("simulate", "tools.sim.command", "simulate an indoor flight and write it as a ROS 2 bag with truth"),
    ("run", "tools.run", "run the front end (real VO + relative MEKF) and the back end over a recording, deterministically; --vo synthetic draws VO from the truth"),
    ("consistency", "tools.consistency", "Monte Carlo NEES of the relative MEKF over simulated flights (plot with chi-square bounds)"),
    ("optimize", "tools.optimize", "optimise a saved map or a g2o pose graph offline (chordal init + LM)"),
    ("frontend", "frontend.process", "run the front end (VO + relative MEKF) on a recording, talking to a back end"),
    ("backend", "backend.process", "run the back end (GTSAM pose graph, journal, goals) for front ends to talk to"),
    ("euroc-drag", "tools.euroc_drag", "fit the rotor-drag coefficient mu/m on EuRoC IMU + motion-capture data"),
    ("euroc-mekf", "tools.euroc_mekf", "run the relative MEKF on the EuRoC V1_01 IMU (sonar, VO synthesised from mocap), drag vs no drag"),
    ("view", "tools.viewer", "serve a map or run in the browser (viser) and send operator goals"),
    ("fly", "tools.closed_loop", "closed-loop simulated flight: the controller flies on the front end's estimates (paper Table II)"),
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="relnav",
        description="Relative navigation for multirotors without GPS (Leishman & McLain's relative MEKF).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module, help_ in COMMANDS:
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_module=module)
        # Arguments are added lazily (see main) so that --help of the top level imports nothing.
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in {c for c, _, _ in COMMANDS}:
        name = argv[0]
        module_name = next(m for c, m, _ in COMMANDS if c == name)
        help_ = next(h for c, _, h in COMMANDS if c == name)
        module = importlib.import_module(module_name)
        sub = argparse.ArgumentParser(prog=f"relnav {name}", description=help_)
        module.add_arguments(sub)
        args = sub.parse_args(argv[1:])
        try:
            return int(module.main(args) or 0)
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            return 130
    parser = build_parser()  # only for the top level (--help, no or unknown command)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())

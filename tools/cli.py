"""The ``relnav`` command line. Each command lives in its own module with two functions,
``add_arguments(parser)`` and ``main(args) -> int``, and only wires arguments to library calls.
Modules are imported when their command runs, so ``relnav --help`` stays fast.

Bad input never ends in a traceback or a hang: before a command runs, the arguments every command
shares by name are checked here (:func:`check_args`: numbers must be finite, ``--port`` a TCP port,
``--host`` an address this machine can listen on, ``--connect`` / ``--listen`` zenoh endpoints of
the form ``tcp/HOST:PORT``, ``--config`` a readable file), and each command checks its own; a known
bad input is one line on stderr and exit code 2. Anything unexpected is one line and exit code 1
(the traceback with ``--debug`` anywhere on the command line, or ``RELNAV_DEBUG=1``).
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
from pathlib import Path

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
    ("vo", "tools.vo", "the keyframe VO alone over a TUM RGB-D folder or a recording: trajectory, per-frame covariance, accuracy against the truth (--compare open3d)"),
    ("fly", "tools.closed_loop", "closed-loop simulated flight: the controller flies on the front end's estimates (paper Table II)"),
    ("vehicle", "tools.sim.live", "the simulator as a live vehicle: real-time physics, sensors over zenoh, commands in, truth out"),
    ("autopilot", "frontend.planning.process", "the onboard autopilot: obstacle map, path planner and controller on the front end's estimates"),
    ("demo", "tools.demo", "the paper's waypoint flight live: back end, vehicle, front end, autopilot and viewer as processes, operator goals, report"),
]

#: zenoh protocols whose address is HOST:PORT
_HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
#: Per command: (argument, lowest allowed value or None, highest or None) for the modules whose
#: own code is elsewhere (the processes): checked here before they start.
RANGES: dict[str, list[tuple[str, float | None, float | None]]] = {
    "frontend": [("rate", 0.0, 1000.0), ("state_every", 1, None), ("linger", 0.0, 3600.0)],
    "optimize": [("max_iterations", 1, 100000)],
}


class ArgumentError(ValueError):
    """A bad command-line value; the message names the option."""


def check_port(port: int, option: str = "--port", allow_zero: bool = False) -> None:
    lo = 0 if allow_zero else 1
    if not lo <= int(port) <= 65535:
        raise ArgumentError(f"{option} {port}: a TCP port is a number in [{lo}, 65535]")


def _resolve(host: str, option: str) -> list:
    import socket  # here, not at the top: only the commands with network options need it

    try:
        return socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError, ValueError) as e:
        raise ArgumentError(f"{option} {host}: not an address or a known host name ({e})") from None


def check_host(host: str, option: str = "--host") -> None:
    """``host`` must be an address of this machine (it can listen there)."""
    import socket

    infos = _resolve(host, option)
    err = None
    for family, _, _, _, addr in infos:
        try:
            with socket.socket(family, socket.SOCK_STREAM) as s:
                s.bind((addr[0], 0))
            return
        except OSError as e:
            err = e
    raise ArgumentError(f"{option} {host}: cannot listen on that address ({err.strerror if err else 'no address'})")


def check_endpoint(ep: str, option: str, listen: bool = False) -> None:
    """A zenoh endpoint ``proto/address`` (e.g. ``tcp/127.0.0.1:7447``); for tcp/udp/tls/quic/ws the
    address is ``HOST:PORT`` with a known host, and a ``--listen`` one must be free to bind."""
    proto, sep, addr = str(ep).partition("/")
    if not sep or not proto or not addr:
        raise ArgumentError(f"{option} {ep!r}: a zenoh endpoint looks like tcp/127.0.0.1:7447")
    if proto not in _HOST_PORT_PROTOCOLS:
        return  # unixsock-stream/PATH, serial/..., left to zenoh
    addr = addr.split("#", 1)[0]  # zenoh endpoint options after '#'
    host, colon, port = addr.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not colon or not host or not port.isdigit():
        raise ArgumentError(f"{option} {ep!r}: expected {proto}/HOST:PORT, e.g. {proto}/127.0.0.1:7447")
    check_port(int(port), f"{option} {ep!r}: port", allow_zero=listen)
    _resolve(host, f"{option} {ep!r}: host")
    if listen and proto == "tcp":
        import socket

        err = None
        for family, _, _, _, a in _resolve(host, option):
            try:
                with socket.socket(family, socket.SOCK_STREAM) as s:
                    # as servers bind (zenoh too): a port whose old connections linger in TIME_WAIT
                    # is free; one another process listens on is not
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                    s.bind((a[0], int(port)))
                return
            except OSError as e:
                err = e
        raise ArgumentError(f"{option} {ep!r}: cannot listen there ({err.strerror if err else 'no address'})")


def check_args(name: str, args: argparse.Namespace) -> None:
    """The checks shared by name across commands (see the module docstring); raises ArgumentError."""
    for key, value in vars(args).items():
        opt = "--" + key.replace("_", "-")
        if isinstance(value, float) and not math.isfinite(value):
            raise ArgumentError(f"{opt} {value}: must be a finite number")
    for key, lo, hi in RANGES.get(name, []):
        v = getattr(args, key, None)
        if v is not None and ((lo is not None and v < lo) or (hi is not None and v > hi)):
            opt = "--" + key.replace("_", "-")
            raise ArgumentError(f"{opt} {v}: must be in [{'-inf' if lo is None else lo}, "
                                f"{'inf' if hi is None else hi}]")
    if getattr(args, "port", None) is not None:
        check_port(args.port)
    if getattr(args, "host", None) is not None:
        check_host(args.host)
    for key, listen in (("connect", False), ("listen", True)):
        v = getattr(args, key, None)
        for ep in ([v] if isinstance(v, str) else (v or [])):
            check_endpoint(ep, "--" + key, listen=listen)
    cfg = getattr(args, "config", None)
    if cfg is not None:
        p = Path(cfg)
        if not p.is_file():
            raise ArgumentError(f"--config {cfg}: {'is a directory' if p.is_dir() else 'no such file'}")
        if not os.access(p, os.R_OK):
            raise ArgumentError(f"--config {cfg}: not readable")
    if name == "frontend" and args.input is not None and not Path(args.input).exists():
        raise ArgumentError(f"{args.input}: no such recording directory")  # (no INPUT: --live, checked by main)
    if name == "backend":
        m = Path(args.map)
        if m.exists() and not m.is_dir():
            raise ArgumentError(f"--map {m}: exists and is not a directory (a map is a folder)")
        parent = m if m.exists() else next((q for q in m.absolute().parents if q.exists()), Path("/"))
        probe = parent / f".relnav-probe-{os.getpid()}"
        try:
            probe.mkdir()
            probe.rmdir()
        except OSError as e:
            raise ArgumentError(f"--map {m}: cannot write in {parent} ({e.strerror or e})") from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="relnav",
        description="Relative navigation for multirotors without GPS (Leishman & McLain's relative MEKF).",
        epilog="--debug (anywhere) or RELNAV_DEBUG=1: show the traceback of an unexpected error.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module, help_ in COMMANDS:
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_module=module)
        # Arguments are added lazily (see main) so that --help of the top level imports nothing.
    return parser


def _exit_now(rc: int) -> None:
    """End the process with ``rc`` without the interpreter's teardown (``os._exit`` after flushing
    stdout and stderr): for commands whose work is done and whose files are closed when ``main``
    returns (``EXIT_WITHOUT_TEARDOWN = True`` in their module). Tearing down gtsam's and numpy's
    modules costs ~60 ms of CPU, a fifth of ``relnav optimize`` on a small graph."""
    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except (OSError, ValueError):  # closed pipe or stream: nothing more can be said there
            pass
    os._exit(rc)


class _StdoutReaderGone:
    """stdout for the program itself: when its reader closes the pipe (``relnav optimize ... |
    head -2``), what it read stays valid and the command still finishes its work (files are
    written, nothing is lost); the rest of its printing goes to /dev/null, silently, without the
    interpreter's BrokenPipeError at exit. The exit code stays the command's own."""

    def __init__(self, stream):
        self._stream = stream
        self.reader_gone = False

    def _divert(self) -> None:
        self.reader_gone = True
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, self._stream.fileno())  # also silences the interpreter's last flush
            os.close(devnull)
        except (OSError, ValueError):
            pass

    def write(self, text: str) -> int:
        if self.reader_gone:
            return len(text)
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            self._divert()
            return len(text)

    def flush(self) -> None:
        if self.reader_gone:
            return
        try:
            self._stream.flush()
        except BrokenPipeError:
            self._divert()

    def __getattr__(self, name):
        return getattr(self._stream, name)


def main(argv: list[str] | None = None) -> int:
    process = argv is None  # the program itself (python -m tools.cli, the relnav script), not a caller
    argv = sys.argv[1:] if argv is None else list(argv)
    if process and not isinstance(sys.stdout, _StdoutReaderGone):
        sys.stdout = _StdoutReaderGone(sys.stdout)
    debug = "--debug" in argv or os.environ.get("RELNAV_DEBUG", "") not in ("", "0")
    argv = [a for a in argv if a != "--debug"]
    if argv and argv[0] in {c for c, _, _ in COMMANDS}:
        name = argv[0]
        module_name = next(m for c, m, _ in COMMANDS if c == name)
        help_ = next(h for c, _, h in COMMANDS if c == name)
        module = importlib.import_module(module_name)
        sub = argparse.ArgumentParser(prog=f"relnav {name}", description=help_)
        module.add_arguments(sub)
        args = sub.parse_args(argv[1:])
        try:
            check_args(name, args)
        except ArgumentError as e:
            print(f"relnav {name}: error: {e}", file=sys.stderr)
            return 2
        try:
            rc = int(module.main(args) or 0)
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            return 130
        except Exception as e:  # the last resort: one line, the traceback only when asked for
            if debug:
                raise
            msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
            print(f"relnav {name}: unexpected error: {type(e).__name__}: {msg} "
                  "(run with --debug or RELNAV_DEBUG=1 for the traceback)", file=sys.stderr)
            return 1
        if process and getattr(module, "EXIT_WITHOUT_TEARDOWN", False):
            _exit_now(rc)
        return rc
    parser = build_parser()  # only for the top level (--help, no or unknown command)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The front-end process: ``relnav frontend INPUT [--connect ENDPOINT] [--rate R]``.

Plays a recording (a bag written by ``relnav simulate`` or any bag with the same message types
and a ``vehicle.toml``) through a :class:`frontend.frontend.FrontEnd` as a sensor driver would
deliver it -- at real time by default (``--rate 1``), faster with ``--rate 4``, or as fast as
possible with ``--rate 0`` (then the VO runs inline and the run is deterministic) -- and speaks
to the back end over zenoh:

- out: ``frontend/state`` (every ``--state-every`` IMU samples), ``frontend/edge`` and
  ``frontend/keyframe`` (kept and re-sent until the back end acknowledges them);
- in: ``backend/ack``, ``backend/goal`` (goals in current-node coordinates).

The front end never needs the back end to fly: if it is not there, or dies, edges wait in the
re-send queue and go out when it comes back; the process says so on stderr.
"""

from __future__ import annotations

import logging
import queue
import sys
import time
from pathlib import Path

from shared.messages import Ack, Edge, FilterState, Goal, Keyframe
from shared.transport import Bus, ReliableSender, TransportConfig

__all__ = ["play_recording", "add_arguments", "main"]

log = logging.getLogger("relnav.frontend")


def play_recording(input_dir: Path, transport: TransportConfig, *, rate: float = 1.0, state_every: int = 10,
                 linger_s: float = 10.0, config_path: Path | None = None, echo=print) -> dict:
    """Play ``input_dir`` through the front end on the bus; returns a summary dict."""
    from shared.bag import read_bag, read_vehicle
    from shared.config import load
    from frontend.config import FrontendConfig
    from frontend.frontend import FrontEnd

    vehicle = read_vehicle(input_dir)
    cfg = load(config_path, FrontendConfig) if config_path else FrontendConfig()
    fe = FrontEnd(vehicle, cfg, threaded=rate > 0, state_every=1)
    goals_in: queue.Queue = queue.Queue()
    summary = {"edges": 0, "keyframes": 0, "states": 0, "goals": 0, "backend_seen": False}
    with Bus(transport, name="frontend") as bus:
        sender = ReliableSender(bus.publish, period_s=transport.resend_period_s)
        bus.subscribe("backend/ack", sender.on_ack, kind=Ack)
        bus.subscribe("backend/goal", goals_in.put, kind=Goal)

        def on_backend(alive: bool) -> None:
            summary["backend_seen"] = summary["backend_seen"] or alive
            echo(f"relnav frontend: back end {'connected' if alive else 'gone (edges are kept until it returns)'}")

        bus.watch_peer("backend", on_backend)
        t_wall0 = time.monotonic()
        t_data0 = None
        next_resend = time.monotonic()
        imu_n = 0

        def publish(outs: list) -> None:
            nonlocal imu_n
            for o in outs:
                if isinstance(o, FilterState):
                    imu_n += 1
                    if imu_n % state_every == 0:
                        bus.publish("frontend/state", o)
                        summary["states"] += 1
                elif isinstance(o, Edge):
                    sender.send("frontend/edge", o)
                    summary["edges"] += 1
                elif isinstance(o, Keyframe):
                    sender.send("frontend/keyframe", o)
                    summary["keyframes"] += 1

        reader = read_bag(input_dir, vehicle)
        for msg in reader:
            if t_data0 is None:
                t_data0 = msg.t
            if rate > 0:
                wait = (msg.t - t_data0) / rate - (time.monotonic() - t_wall0)
                if wait > 0:  # (at most 1 s: a message stamped far ahead must not stall the playback)
                    time.sleep(min(wait, 1.0))
            publish(fe.handle(msg))
            while not goals_in.empty():
                g = goals_in.get_nowait()
                fe.handle(g)
                summary["goals"] += 1
            if time.monotonic() >= next_resend:
                sender.resend_due()
                next_resend = time.monotonic() + 0.25
        publish(fe.finish())
        # Give the back end time to acknowledge the last edges (and re-send what it missed).
        end = time.monotonic() + linger_s
        while sender.pending and time.monotonic() < end:
            sender.resend_due()
            time.sleep(0.05)
        while not goals_in.empty():
            fe.handle(goals_in.get_nowait())
            summary["goals"] += 1
        summary["unacknowledged"] = sender.pending
        summary["resent"] = sender.resent
        summary["counts"] = fe.all_counts()
        summary["goals_held"] = {k: (p.tolist(), y) for k, (p, y) in fe.goals().items()}
        summary["final_node"] = fe.node
        summary["reader"] = reader.stats.summary() if hasattr(reader, "stats") else ""
    return summary


def add_arguments(p) -> None:
    p.add_argument("input", type=Path, help="recording folder (ROS 2 bag + vehicle.toml)")
    p.add_argument("--connect", action="append", default=None,
                   help="zenoh endpoint of the back end (default tcp/127.0.0.1:7447); repeatable")
    p.add_argument("--listen", action="append", default=[], help="zenoh endpoint to listen on; repeatable")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed: 1 real time, 0 as fast as possible")
    p.add_argument("--state-every", type=int, default=10, help="publish every N-th filter state (default 10)")
    p.add_argument("--linger", type=float, default=10.0, help="seconds to wait for the last acknowledgements")
    p.add_argument("--config", type=Path, default=None,
                   help="front-end TOML ([filter], [vo], vo_delay_s: frontend.config.FrontendConfig)")


def main(args) -> int:
    import json

    logging.basicConfig(level=logging.WARNING, format="relnav frontend: %(message)s")
    try:
        cfg = TransportConfig(listen=args.listen, connect=args.connect or ["tcp/127.0.0.1:7447"])
        s = play_recording(args.input, cfg, rate=args.rate, state_every=max(1, args.state_every),
                         linger_s=args.linger, config_path=args.config,
                         echo=lambda m: print(m, file=sys.stderr, flush=True))
    except (ValueError, OSError, RuntimeError) as e:
        print(f"relnav frontend: {e}", file=sys.stderr)
        return 2
    print(json.dumps({k: s[k] for k in ("edges", "keyframes", "states", "goals", "unacknowledged", "resent",
                                         "final_node", "goals_held", "counts")}, default=str), flush=True)
    if s["unacknowledged"]:
        print(f"relnav frontend: {s['unacknowledged']} edges/keyframes were never acknowledged "
              f"(is the back end running on {cfg.connect}?)", file=sys.stderr)
        return 3
    return 0

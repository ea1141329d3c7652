"""The front-end process: ``relnav frontend INPUT [--connect ENDPOINT] [--rate R]``.

Plays a recording (a bag written by ``relnav simulate`` or any bag with the same message types
and a ``vehicle.toml``) through a :class:`frontend.frontend.FrontEnd` as a sensor driver would
deliver it -- at real time by default (``--rate 1``), faster with ``--rate 4``, or as fast as
possible with ``--rate 0`` (then the VO runs inline and the run is deterministic) -- and speaks
to the back end over zenoh:

- out: ``frontend/state`` (every ``--state-every`` IMU samples), ``frontend/edge`` and
  ``frontend/keyframe`` (kept and re-sent until the back end acknowledges or refuses them);
- in: ``backend/ack``, ``backend/reject``, ``backend/goal`` (goals in current-node coordinates).

Each run is a flight with a random session id, put into every edge and keyframe (the back end
keeps flights apart by it: ``shared/MODEL.md``, "Flights as sessions"). Acks, refusals and goals
are believed only from the back end whose liveliness token is alive, naming this flight and the
message pending (and signed, with ``RELNAV_ACK_SECRET``): ``shared.transport.ReliableSender``.
Anything else is dropped and counted (``answers_dropped`` in the summary).

The front end never needs the back end to fly: if it is not there, or dies, edges wait in the
re-send queue and go out when it comes back; the process says so on stderr. A message the back end
refuses is given up: the reason is printed once per kind, counted (``refused``) and the exit
code is 4 (3 if something was never acknowledged at all).
"""

from __future__ import annotations

import logging
import queue
import secrets
import sys
import time
from collections import Counter
from pathlib import Path

import msgspec

from shared.messages import Ack, Edge, FilterState, Goal, Keyframe, Reject
from shared.transport import Bus, LogOnce, ReliableSender, TransportConfig, secret_from_env

__all__ = ["play_recording", "add_arguments", "main"]

log = logging.getLogger("relnav.frontend")


def play_recording(input_dir: Path, transport: TransportConfig, *, rate: float = 1.0, state_every: int = 10,
                 linger_s: float = 10.0, config_path: Path | None = None, echo=print,
                 session: int | None = None, secret: bytes | None = None) -> dict:
    """Play ``input_dir`` through the front end on the bus; returns a summary dict. ``session``:
    this flight's id (random by default); ``secret``: the shared secret of signed answers, if any."""
    from shared.bag import read_bag, read_vehicle
    from shared.config import load
    from frontend.config import FrontendConfig
    from frontend.frontend import FrontEnd

    vehicle = read_vehicle(input_dir)
    cfg = load(config_path, FrontendConfig) if config_path else FrontendConfig()
    fe = FrontEnd(vehicle, cfg, threaded=rate > 0, state_every=1)
    goals_in: queue.Queue = queue.Queue()
    sid = session if session is not None else secrets.randbits(62) | 1
    summary = {"edges": 0, "keyframes": 0, "states": 0, "goals": 0, "backend_seen": False,
               "session": f"{sid:016x}"}
    refusals = LogOnce(log, what="refusals")
    odd = LogOnce(log, what="answers not believed")
    goals_dropped: Counter[str] = Counter()
    with Bus(transport, name="frontend") as bus:
        sender = ReliableSender(bus.publish, period_s=transport.resend_period_s, session=sid, secret=secret)

        def note_dropped(before: dict, what: str, m) -> None:
            # one line per reason (never per sender id: a rogue could vary it), then counted
            for k, v in sender.dropped.items():
                if v > before.get(k, 0):
                    odd.note(k, f"ignored {what} {m.kind} {m.key} from back end {m.backend:x}: {k.split(': ', 1)[1]}")

        def on_ack(a: Ack) -> None:
            before = dict(sender.dropped)
            sender.on_ack(a)
            note_dropped(before, "an acknowledgement of", a)

        def on_reject(r: Reject) -> None:
            before = dict(sender.dropped)
            if sender.on_reject(r):
                refusals.note((r.kind, r.code), f"the back end refused {r.kind} {r.key}: {r.reason}")
            note_dropped(before, "a refusal of", r)

        def on_goal(g: Goal) -> None:
            why = sender.authentic(g)
            if why is not None:
                goals_dropped[why] += 1
                odd.note(("goal", why), f"ignored goal {g.goal_id} from back end {g.backend:x}: {why}")
                return
            goals_in.put(g)

        bus.subscribe("backend/ack", on_ack, kind=Ack)
        bus.subscribe("backend/reject", on_reject, kind=Reject)
        bus.subscribe("backend/goal", on_goal, kind=Goal)

        def on_backend(instance: str, alive: bool) -> None:
            sender.backend_seen(instance, alive)
            if not instance:
                echo("relnav frontend: a peer declares itself a back end without an id; nothing it says is believed")
                return
            summary["backend_seen"] = summary["backend_seen"] or alive
            echo(f"relnav frontend: back end connected (id {instance})" if alive else
                 f"relnav frontend: back end gone (edges are kept until it returns; id {instance})")

        bus.watch_peers("backend", on_backend)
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
                    sender.send("frontend/edge", msgspec.structs.replace(o, session=sid))
                    summary["edges"] += 1
                elif isinstance(o, Keyframe):
                    sender.send("frontend/keyframe", msgspec.structs.replace(o, session=sid))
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
        summary["refused"] = len(sender.rejected)
        summary["refusals"] = [f"{r.kind} {r.key}: {r.reason}" for r in sender.rejected[:20]]
        summary["answers_dropped"] = {**dict(sender.dropped), **{f"goal: {k}": v for k, v in goals_dropped.items()}}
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
    p.add_argument("--zenoh-config", type=Path, default=None,
                   help="zenoh JSON5 configuration to start from (TLS, access control); default "
                        "$RELNAV_ZENOH_CONFIG if set")


def main(args) -> int:
    import json

    logging.basicConfig(level=logging.WARNING, format="relnav frontend: %(message)s")
    try:
        cfg = TransportConfig(listen=args.listen, connect=args.connect or ["tcp/127.0.0.1:7447"],
                              zenoh_config=str(args.zenoh_config or ""))
        s = play_recording(args.input, cfg, rate=args.rate, state_every=max(1, args.state_every),
                         linger_s=args.linger, config_path=args.config, secret=secret_from_env(),
                         echo=lambda m: print(m, file=sys.stderr, flush=True))
    except (ValueError, OSError, RuntimeError) as e:
        print(f"relnav frontend: {e}", file=sys.stderr)
        return 2
    print(json.dumps({k: s[k] for k in ("session", "edges", "keyframes", "states", "goals", "unacknowledged",
                                         "resent", "refused", "refusals", "answers_dropped", "final_node",
                                         "goals_held", "counts")}, default=str), flush=True)
    if s["unacknowledged"]:
        print(f"relnav frontend: {s['unacknowledged']} edges/keyframes were never acknowledged "
              f"(is the back end running on {cfg.connect}?)", file=sys.stderr)
        return 3
    if s["refused"]:
        print(f"relnav frontend: the back end refused {s['refused']} edges/keyframes (first: "
              f"{s['refusals'][0]}); they are not in the map", file=sys.stderr)
        return 4
    return 0

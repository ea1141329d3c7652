"""The front-end process: ``relnav frontend INPUT [--connect ENDPOINT] [--rate R]`` or, on a live
vehicle, ``relnav frontend --live --vehicle FILE --connect VEHICLE --connect BACKEND``.

Takes its sensors from one :class:`frontend.sources.SensorSource`: a recording (a bag written by
``relnav simulate`` or any bag with the same message types and a ``vehicle.toml``) played as a
sensor driver would deliver it -- at real time by default (``--rate 1``), faster with
``--rate 4``, or as fast as possible with ``--rate 0`` (then the VO runs inline and the run is
deterministic) -- or, with ``--live``, a vehicle's sensor topics over zenoh
(:class:`frontend.sources.ZenohSource`). It runs them through a :class:`frontend.frontend.FrontEnd`
and speaks to the back end (and the onboard autopilot) over zenoh:

- out: ``frontend/state`` (every ``--state-every`` IMU samples), ``frontend/edge`` and
  ``frontend/keyframe`` (kept and re-sent until the back end acknowledges or refuses them),
  ``frontend/goal`` (the goals it holds, in its current node, whenever they change and every
  second);
- in: ``backend/ack``, ``backend/reject``, ``backend/goal`` (goals in current-node coordinates).

Each run is a flight with a random session id, put into every edge and keyframe (the back end
keeps flights apart by it: ``shared/MODEL.md``, "Flights as sessions"). Acks, refusals and goals
are believed only from the back end whose liveliness token is alive, naming this flight and the
message pending (and signed, with ``RELNAV_ACK_SECRET``): ``shared.transport.ReliableSender``.
Anything else is dropped and counted (``answers_dropped`` in the summary).

``--record FILE`` saves what the filter produced (every state, the nodes and edges) as an npz at
the end (``tools.demo`` turns it into ``states.npz``). In live mode SIGINT / SIGTERM end the
stream cleanly (the last edges still go out and are waited for).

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

__all__ = ["play_recording", "run_frontend", "write_record", "add_arguments", "main"]

log = logging.getLogger("relnav.frontend")


def play_recording(input_dir: Path, transport: TransportConfig, *, rate: float = 1.0, state_every: int = 10,
                 linger_s: float = 10.0, config_path: Path | None = None, echo=print,
                 record_path: Path | None = None, session: int | None = None, secret: bytes | None = None) -> dict:
    """Play ``input_dir`` through the front end on the bus; returns a summary dict (see
    :func:`run_frontend` for ``session``, ``secret`` and ``record_path``)."""
    from shared.bag import read_vehicle
    from frontend.sources import BagSource, require_imu

    require_imu(input_dir)  # no gyro, no filter: one line that points to `relnav run` / `relnav vo`
    vehicle = read_vehicle(input_dir)
    return run_frontend(vehicle, lambda bus: BagSource(input_dir, vehicle, rate=rate), transport,
                        threaded=rate > 0, state_every=state_every, linger_s=linger_s, config_path=config_path,
                        echo=echo, record_path=record_path, session=session, secret=secret)


def write_record(path: Path, record, edges: list, cfg) -> None:
    """``--record`` npz: the filter's outputs (:class:`frontend.mekf.recorder.FilterRecord`: ``t``,
    ``node``, ``x``, ``P`` with all the filter's states, ``node_id``, ``node_t``, ``node_roll``,
    ``node_pitch``), the edges (``edge_from``, ``edge_to``, ``edge_t``, ``edge_xyz``, ``edge_yaw``,
    ``edge_cov`` (E, 4, 4)) and the configuration (``config_toml``). Written to a temporary name
    and renamed."""
    import numpy as np

    from shared.config import dumps

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial.npz")
    np.savez(tmp, t=record.t, node=record.node, x=record.x, P=record.P, node_id=record.node_id,
             node_t=record.node_t, node_roll=np.array([n.roll for n in record.nodes]),
             node_pitch=np.array([n.pitch for n in record.nodes]),
             edge_from=np.array([e.from_node for e in edges], np.int64), edge_to=np.array([e.to_node for e in edges], np.int64),
             edge_t=np.array([e.t for e in edges]), edge_xyz=np.array([e.translation for e in edges]).reshape(-1, 3),
             edge_yaw=np.array([e.yaw for e in edges]), edge_cov=np.array([e.matrix() for e in edges]).reshape(-1, 4, 4),
             config_toml=np.array(dumps(cfg)))
    tmp.replace(path)


def run_frontend(vehicle, open_source, transport: TransportConfig, *, threaded: bool = True, state_every: int = 10,
                 linger_s: float = 10.0, config_path: Path | None = None, echo=print, record_path: Path | None = None,
                 on_source=None, session: int | None = None, secret: bytes | None = None) -> dict:
    """The front end on the bus over the sensor source ``open_source(bus)`` (a
    :class:`frontend.sources.SensorSource`); returns a summary dict. ``on_source(source)`` is
    called once it is open (signal handlers close it). ``record_path``: see :func:`write_record`.
    ``session``: this flight's id (random by default); ``secret``: the shared secret of signed
    answers, if any."""
    from shared.config import load
    from frontend.config import FrontendConfig
    from frontend.frontend import FrontEnd
    from frontend.mekf.recorder import FilterRecorder

    cfg = load(config_path, FrontendConfig) if config_path else FrontendConfig()
    recorder = FilterRecorder() if record_path is not None else None
    fe = FrontEnd(vehicle, cfg, threaded=threaded, state_every=1, recorder=recorder)
    all_edges: list[Edge] = []
    cpu0, wall0 = time.process_time(), time.monotonic()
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
                    all_edges.append(o)
                elif isinstance(o, Keyframe):
                    sender.send("frontend/keyframe", msgspec.structs.replace(o, session=sid))
                    summary["keyframes"] += 1

        reader = open_source(bus)
        if on_source is not None:
            on_source(reader)
        goals_sent = (None, None)  # (node, goals) last published on frontend/goal
        next_goals = time.monotonic()
        for msg in reader:
            if msg is not None:
                publish(fe.handle(msg))
            while not goals_in.empty():
                g = goals_in.get_nowait()
                fe.handle(g)
                summary["goals"] += 1
            if time.monotonic() >= next_resend:
                sender.resend_due()
                next_resend = time.monotonic() + 0.25
            held = fe.goals()
            if held and ((fe.node, sorted(held)) != goals_sent or time.monotonic() >= next_goals):
                for gid, (p, yaw) in sorted(held.items()):  # for the onboard autopilot
                    bus.publish("frontend/goal", Goal(goal_id=gid, frame="node", node=fe.node,
                                                      position=[float(v) for v in p], yaw=float(yaw)))
                goals_sent, next_goals = (fe.node, sorted(held)), time.monotonic() + 1.0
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
        summary["reader"] = reader.stats()
        summary["dropped_frames"] = int(fe.counts.get("vo_busy_dropped", 0))
        summary["cpu_s"], summary["wall_s"] = round(time.process_time() - cpu0, 2), round(time.monotonic() - wall0, 2)
    if record_path is not None and len(recorder):
        write_record(record_path, recorder.arrays(), all_edges, cfg)
        summary["record"] = str(record_path)
    return summary


def add_arguments(p) -> None:
    p.add_argument("input", type=Path, nargs="?", default=None,
                   help="recording folder (ROS 2 bag + vehicle.toml); not with --live")
    p.add_argument("--live", action="store_true",
                   help="take the sensors of a live vehicle over zenoh (vehicle/imu, vehicle/sonar, vehicle/rgbd, "
                        "vehicle/camera_info; reach it with --connect) instead of a recording")
    p.add_argument("--vehicle", type=Path, default=None,
                   help="with --live: the vehicle's vehicle.toml (sensor rates, noise, camera)")
    p.add_argument("--record", type=Path, default=None,
                   help="save the filter's states, nodes and edges to this .npz at the end")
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
    if args.live == (args.input is not None):
        print("relnav frontend: give a recording folder INPUT, or --live (with --vehicle) for a live vehicle",
              file=sys.stderr)
        return 2
    if args.live and args.vehicle is None:
        print("relnav frontend: --live needs --vehicle FILE (the vehicle's vehicle.toml)", file=sys.stderr)
        return 2
    try:
        cfg = TransportConfig(listen=args.listen, connect=args.connect or ["tcp/127.0.0.1:7447"],
                              zenoh_config=str(args.zenoh_config or ""))
        echo = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
        if args.live:
            s = _run_live(args, cfg, echo)
        else:
            s = play_recording(args.input, cfg, rate=args.rate, state_every=max(1, args.state_every),
                               linger_s=args.linger, config_path=args.config, echo=echo, record_path=args.record,
                               secret=secret_from_env())
    except (ValueError, OSError, RuntimeError) as e:
        print(f"relnav frontend: {e}", file=sys.stderr)
        return 2
    print(json.dumps({k: s[k] for k in ("session", "edges", "keyframes", "states", "goals", "unacknowledged",
                                         "resent", "refused", "refusals", "answers_dropped", "final_node",
                                         "goals_held", "counts", "dropped_frames", "reader", "cpu_s", "wall_s")
                      if k in s}, default=str), flush=True)
    if s["unacknowledged"]:
        print(f"relnav frontend: {s['unacknowledged']} edges/keyframes were never acknowledged "
              f"(is the back end running on {cfg.connect}?)", file=sys.stderr)
        return 3
    if s["refused"]:
        print(f"relnav frontend: the back end refused {s['refused']} edges/keyframes (first: "
              f"{s['refusals'][0]}); they are not in the map", file=sys.stderr)
        return 4
    return 0


def _run_live(args, transport: TransportConfig, echo) -> dict:
    """``--live``: the vehicle's sensor topics through the front end until SIGINT / SIGTERM."""
    import signal

    from shared.config import VehicleConfig, load
    from frontend.sources import ZenohSource

    vehicle = load(args.vehicle, VehicleConfig)
    sources = []

    def stop(*_):
        for src in sources:
            src.close()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, stop)
    echo(f"relnav frontend: live, sensors from {', '.join(transport.connect)}")
    return run_frontend(vehicle, lambda bus: ZenohSource(bus, vehicle), transport, threaded=True,
                        state_every=max(1, args.state_every), linger_s=args.linger, config_path=args.config,
                        echo=echo, record_path=args.record, on_source=sources.append, secret=secret_from_env())

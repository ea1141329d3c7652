"""The onboard autopilot process: ``relnav autopilot --vehicle FILE --connect ENDPOINT ...``.

Wires a :class:`frontend.planning.autopilot.Autopilot` to the transport; it only moves messages:

- in: ``frontend/state`` (every IMU sample: one control step each), ``frontend/goal`` (the front
  end's goals in its current node), ``frontend/edge`` and ``frontend/keyframe`` (node chain and
  obstacle map);
- out: ``vehicle/command`` (:class:`~shared.messages.BodyRateCommand`, one per state) and
  ``autopilot/goal_reached`` (:class:`~shared.messages.GoalReached`, when a goal is reached and
  again every second for the last one reached, for operators who joined late).

A planner thread re-plans every ``replan_period_s`` and at once on a new goal or keyframe. When the
front end's states stop, so do the commands: the vehicle's flight controller then goes to its
failsafe. SIGINT / SIGTERM stop it; it prints a one-line JSON summary.
"""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from shared.messages import Edge, FilterState, Goal, GoalReached, Keyframe
from shared.transport import Bus, TransportConfig

__all__ = ["run_autopilot", "add_arguments", "main"]

log = logging.getLogger("relnav.autopilot")


def run_autopilot(transport: TransportConfig, vehicle, cfg=None, *, stop: threading.Event | None = None,
                  echo=print, out_dir: Path | None = None) -> dict:
    """Run until ``stop`` is set; returns a summary dict."""
    from frontend.planning.autopilot import Autopilot

    stop = stop or threading.Event()
    ap = Autopilot(cfg, mu_over_m=vehicle.airframe.mu_over_m, gravity=vehicle.airframe.gravity)
    t_cpu0, t0 = time.process_time(), time.monotonic()
    with Bus(transport, name="autopilot") as bus:
        last_reached: list[GoalReached] = []
        timing: list[tuple[float, float, float]] = []  # (state time, arrival, command sent), monotonic s

        def on_state(s: FilterState) -> None:
            t_arrival = time.monotonic()
            cmd, reached = ap.on_state(s, t_arrival)
            if cmd is not None:
                bus.publish("vehicle/command", cmd)
                timing.append((s.t, t_arrival, time.monotonic()))
            if reached is not None:
                bus.publish("autopilot/goal_reached", reached)
                last_reached[:] = [reached]
                echo(f"relnav autopilot: goal {reached.goal_id} reached at t = {reached.t:.2f} s "
                     f"({reached.distance:.3f} m from it, node {reached.node})")

        bus.subscribe("frontend/edge", ap.on_edge, kind=Edge)
        bus.subscribe("frontend/keyframe", ap.on_keyframe, kind=Keyframe)
        bus.subscribe("frontend/goal", ap.on_goal, kind=Goal)
        bus.subscribe("frontend/state", on_state, kind=FilterState)

        def planner() -> None:
            while not stop.is_set():
                ap.wait_for_work(ap.cfg.replan_period_s)
                try:
                    ap.plan_step()
                except Exception:  # a planner bug must not stop the control loop: count, go on
                    ap.counts["planner_exception"] += 1
                    log.exception("planning failed")

        th = threading.Thread(target=planner, name="relnav-planner", daemon=True)
        th.start()
        echo("relnav autopilot: running (waiting for the front end's states)")
        while not stop.wait(1.0):
            if last_reached:
                bus.publish("autopilot/goal_reached", last_reached[0])
        ap._plan_now.set()
        th.join(timeout=5)
    wall = time.monotonic() - t0
    T = np.array(timing).reshape(-1, 3)
    work = (T[:, 2] - T[:, 1]) * 1e3 if len(T) else np.zeros(1)
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        np.save(Path(out_dir) / "timing.npy", T)
    return {"commands": int(ap.counts["commands"]), "engaged_at_s": ap.engaged_at,
            "command_work_ms": {"median": round(float(np.median(work)), 3), "max": round(float(work.max()), 3)}, "goals": sorted(ap.goals), "reached": sorted(ap.reached),
            "plans": int(ap.counts["plans"]), "no_path": int(ap.counts["no_path"]),
            "map_points": len(ap.map), "map_keyframes": ap.map.keyframes, "counts": dict(ap.counts),
            "plan_errors": ap.plan_errors[-5:], "cpu_s": round(time.process_time() - t_cpu0, 2),
            "wall_s": round(wall, 2)}


def add_arguments(p) -> None:
    p.add_argument("--vehicle", required=True, type=Path,
                   help="the vehicle's vehicle.toml (airframe: drag coefficient, gravity)")
    p.add_argument("--connect", action="append", default=[],
                   help="zenoh endpoint of the front end (and of the vehicle); repeatable")
    p.add_argument("--listen", action="append", default=[], help="zenoh endpoint to listen on; repeatable")
    p.add_argument("--config", type=Path, default=None,
                   help="autopilot TOML (frontend.planning.autopilot.AutopilotConfig: radius, margin, speeds)")
    p.add_argument("--out", type=Path, default=None,
                   help="folder for autopilot.json (the summary) and timing.npy (state time, arrival, command sent)")


def main(args) -> int:
    from shared.config import ConfigError, VehicleConfig, load
    from frontend.planning.autopilot import AutopilotConfig

    logging.basicConfig(level=logging.WARNING, format="relnav autopilot: %(message)s")
    try:
        vehicle = load(args.vehicle, VehicleConfig)
        cfg = load(args.config, AutopilotConfig) if args.config else AutopilotConfig()
        transport = TransportConfig(listen=args.listen, connect=args.connect)
    except (ConfigError, ValueError, OSError) as e:
        print(f"relnav autopilot: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        s = run_autopilot(transport, vehicle, cfg, stop=stop, echo=lambda m: print(m, flush=True), out_dir=args.out)
    except RuntimeError as e:
        print(f"relnav autopilot: {e}", file=sys.stderr)
        return 2
    if args.out is not None:
        (args.out / "autopilot.json").write_text(json.dumps(s, indent=2))
    print(json.dumps(s), flush=True)
    return 0

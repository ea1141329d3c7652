"""``relnav demo``: the paper's waypoint flight (section IV.C, Figs 10-14), live, every part a process.

It starts, each as its own process talking over zenoh (endpoints on free local ports):

1. the back end (``relnav backend --place-recognition``: journal, pose graph, loop closures, goals),
2. the simulated vehicle (``relnav vehicle``: real-time physics and sensors, flight controller with
   failsafe, collisions checked against the true room, truth recorded),
3. the front end (``relnav frontend --live``: keyframe VO + relative MEKF on the vehicle's sensors),
4. the onboard autopilot (``relnav autopilot``: obstacle map from keyframe depth, A* planner,
   controller on the front end's estimates; commands to the vehicle),
5. the viewer (``relnav view --connect``: live map in the browser, "Send goal"),

prints the viewer's address, and then either lets a scripted operator give the scenario's goals
one after the other (``--operator scripted``: each goal sent once the previous one is reached) or
waits for the user's goals from the viewer (``--operator user``) until Ctrl-C. A back end that dies
is restarted on its journal; any other process that dies ends the demo (the vehicle's failsafe
lands it first). Ctrl-C (or SIGTERM) shuts every process down cleanly in order: the vehicle (the
simulated world stops, truth written), the front end (its last edges still reach the back end),
autopilot, viewer, back end (which saves the map).

``DIR`` (``--out``) then holds ``truth.csv`` (the vehicle's truth, the format of ``relnav
simulate``), ``states.npz`` and ``edges.csv`` (the front end's, as ``relnav run`` writes them,
:mod:`tools.outputs`), ``metrics.json``, ``report.md`` with the paper's Figs 10-14 and a Table II
style RMS table, the map (``map/``), and each process's folder and log (``logs/``).

Frames: the operator's goals are in the map's frame W (the back end's: node 0, where the front end
started, x along the vehicle's initial heading, z down); the scripted operator converts the
scenario's room coordinates with the vehicle's known start pose. Everything is checked against the
truth afterwards: a goal counts as reached when the autopilot said so AND the true position was
within ``--reach-tolerance`` (0.2 m) of the goal at that moment.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["DemoError", "ProcessSet", "ScriptedOperator", "run_demo", "collect_run", "demo_metrics", "demo_plots",
           "report_md", "add_arguments", "main"]

ROOT = Path(__file__).resolve().parents[1]
ORDER_STOP = ("vehicle", "frontend", "autopilot", "viewer", "backend")


class DemoError(RuntimeError):
    """The demo cannot go on (the message says why)."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --------------------------------------------------------------------------------------------
# Processes
# --------------------------------------------------------------------------------------------
@dataclass
class _Proc:
    name: str
    args: list[str]
    log: Path
    popen: subprocess.Popen | None = None
    lines: list[str] = field(default_factory=list)
    started: list[float] = field(default_factory=list)
    exits: list[int] = field(default_factory=list)
    cpu_s: float = 0.0  # CPU time of the runs that have ended
    cpu_now: float = 0.0  # of the current run, sampled


def _cpu_of(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` (Linux /proc; None elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


class ProcessSet:
    """The demo's child processes (``relnav ...`` with this checkout), each logging to
    ``logs/NAME.log``; a watcher thread reads their output, samples their CPU and restarts the
    back end when it dies (``restart``)."""

    def __init__(self, out: Path, echo=print, restart: tuple[str, ...] = ("backend",)):
        self.out = out
        self.echo = echo
        self.restart = restart
        self.procs: dict[str, _Proc] = {}
        self.stopping = False
        self.died: list[tuple[str, int]] = []  # (name, exit code) of unexpected deaths
        self._lock = threading.Lock()
        self._watch = threading.Thread(target=self._watcher, name="relnav-demo-watch", daemon=True)
        self._watch.start()

    def start(self, name: str, *args: str) -> _Proc:
        p = _Proc(name, list(args), self.out / "logs" / f"{name}.log")
        p.log.parent.mkdir(parents=True, exist_ok=True)
        with self._lock:
            self.procs[name] = p
        self._launch(p)
        return p

    def _launch(self, p: _Proc) -> None:
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
                   PYTHONUNBUFFERED="1", MPLBACKEND="Agg")
        f = open(p.log, "a")
        p.popen = subprocess.Popen([sys.executable, "-m", "tools.cli", *p.args], stdout=subprocess.PIPE,
                                   stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT, start_new_session=True)
        p.started.append(time.monotonic())
        threading.Thread(target=self._reader, args=(p, p.popen, f), daemon=True).start()
        self._write_pids()

    def _reader(self, p: _Proc, popen: subprocess.Popen, f) -> None:
        with f:
            for line in popen.stdout:
                f.write(line)
                f.flush()
                p.lines.append(line.rstrip("\n"))

    def _write_pids(self) -> None:
        pids = {n: p.popen.pid for n, p in self.procs.items() if p.popen is not None}
        (self.out / "processes.json").write_text(json.dumps(pids, indent=2))

    def _watcher(self) -> None:
        while True:
            time.sleep(0.5)
            with self._lock:
                procs = list(self.procs.values())
            for p in procs:
                if p.popen is None:
                    continue
                c = _cpu_of(p.popen.pid)
                if c is not None:
                    p.cpu_now = c
                rc = p.popen.poll()
                if rc is None or self.stopping:
                    continue
                p.exits.append(rc)
                p.cpu_s += p.cpu_now
                p.cpu_now = 0.0
                if p.name in self.restart and len(p.exits) <= 5:
                    self.echo(f"relnav demo: the {p.name} died (exit {rc}); restarting it on its journal")
                    self._launch(p)
                else:
                    self.died.append((p.name, rc))
                    p.popen = None
                    self.echo(f"relnav demo: the {p.name} died (exit {rc})")

    def pid(self, name: str) -> int | None:
        p = self.procs.get(name)
        return p.popen.pid if p is not None and p.popen is not None else None

    def wait_for(self, name: str, text: str, timeout: float, since: int = 0) -> bool:
        """Wait until ``name``'s output has a line containing ``text`` (from line ``since`` on)."""
        end = time.monotonic() + timeout
        p = self.procs[name]
        while time.monotonic() < end:
            if any(text in line for line in p.lines[since:]):
                return True
            if p.popen is None or (p.popen.poll() is not None and p.name not in self.restart):
                return any(text in line for line in p.lines[since:])
            time.sleep(0.1)
        return False

    def summary_json(self, name: str) -> dict | None:
        """The last JSON line a process printed (its summary), or None."""
        p = self.procs.get(name)
        for line in reversed(p.lines if p else []):
            if line.startswith("{"):
                try:
                    return json.loads(line)
                except ValueError:
                    return None
        return None

    def stop(self, timeouts: dict[str, float]) -> dict[str, int | None]:
        """SIGINT each process in :data:`ORDER_STOP` order and wait for it (then SIGKILL)."""
        self.stopping = True
        codes = {}
        for name in ORDER_STOP:
            p = self.procs.get(name)
            if p is None or p.popen is None:
                continue
            if p.popen.poll() is None:
                try:
                    p.popen.send_signal(signal.SIGINT)
                    p.popen.wait(timeouts.get(name, 30.0))
                except subprocess.TimeoutExpired:
                    self.echo(f"relnav demo: the {name} did not stop in {timeouts.get(name, 30.0):.0f} s; killed")
                    p.popen.kill()
                    p.popen.wait(10)
            c = _cpu_of(p.popen.pid)
            p.cpu_s += p.cpu_now if c is None else c
            codes[name] = p.popen.returncode
        return codes

    def kill_all(self) -> None:
        """Last resort: SIGKILL whatever of ours still runs."""
        for p in self.procs.values():
            if p.popen is not None and p.popen.poll() is None:
                p.popen.kill()


# --------------------------------------------------------------------------------------------
# The scripted operator
# --------------------------------------------------------------------------------------------
class ScriptedOperator:
    """Gives goals in the map frame W one after the other, each once the previous is reached (or
    timed out), through a :class:`tools.viewer.OperatorLink` (re-sent until the back end
    acknowledges them). Also listens to the vehicle's status."""

    def __init__(self, endpoints, echo=print):
        from shared.messages import VehicleStatus
        from tools.viewer import OperatorLink

        self.link = OperatorLink(endpoints, name="operator")
        self.echo = echo
        self.status: VehicleStatus | None = None
        self.link.bus.subscribe("vehicle/status", self._status, kind=VehicleStatus)
        self.given: list[dict] = []

    def _status(self, s) -> None:
        self.status = s

    def wait_mode(self, modes: tuple[str, ...], timeout: float, stop: threading.Event) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end and not stop.is_set():
            if self.status is not None and self.status.mode in modes:
                return True
            stop.wait(0.2)
        return self.status is not None and self.status.mode in modes

    def give(self, k: int, goal_W, room=None) -> int:
        """Send goal ``k`` (1-based number) at ``goal_W`` (n, e, d in the map W); returns its id."""
        from shared.messages import Goal
        from tools.viewer import new_goal_id

        gid = new_goal_id()
        self.link.send_goal(Goal(goal_id=gid, frame="global", position=[float(v) for v in goal_W]))
        self.given.append({"number": k, "goal_id": gid, "position_W": [round(float(v), 4) for v in goal_W],
                           "room_W": None if room is None else [round(float(v), 4) for v in room],
                           "sent_wall_s": time.time()})
        self.echo(f"relnav demo: goal {k} sent: N {goal_W[0]:.2f} E {goal_W[1]:.2f} D {goal_W[2]:.2f} (map W)")
        return gid

    def wait_reached(self, gid: int, timeout: float, stop: threading.Event, alive) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end and not stop.is_set() and alive():
            self.link.tick()
            if gid in self.link.reached:
                return True
            stop.wait(0.2)
        return gid in self.link.reached

    def close(self) -> None:
        self.link.close()


def start_pose_of(scenario) -> np.ndarray:
    """Where the vehicle waits before the autopilot takes over: ``[north, east, down, yaw]`` in the
    room (W) from the scenario (start, altitude or landing-gear height, start yaw)."""
    h = scenario.altitude_m if not scenario.takeoff else scenario.ground_height_m
    return np.array([scenario.start[0], scenario.start[1], -h, math.radians(scenario.start_yaw_deg)])


def room_to_map(p_room, start4) -> np.ndarray:
    """A room point (W of the simulator, NED) in the map frame (node 0 = the start pose)."""
    from shared import pose4

    return pose4.relative(start4, [*np.asarray(p_room, float), 0.0])[:3]


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------
def run_demo(out: Path, *, operator: str = "scripted", seed: int = 0, scenario: str = "demo", port: int = 8080,
             viewer: bool = True, goal_timeout_s: float = 150.0, max_duration_s: float | None = None,
             width: int = 320, height: int = 240, strict_realtime: bool = False, reach_tolerance_m: float = 0.2,
             echo=print, stop: threading.Event | None = None, on_progress=None) -> dict:
    """Run the demo into ``out`` (module docstring); returns the metrics (also ``metrics.json``).
    ``on_progress(event, info)`` is called with ``"ready"`` (info: the process ids) and
    ``"goal_reached"`` (info: the goal number) -- the tests kill processes from it."""
    from tools.sim.live import load_live_scenario
    from tools.sim.simulate import check_out_dir, prepare

    stop = stop or threading.Event()
    out = Path(out).absolute()
    check_out_dir(out)
    sc = load_live_scenario(scenario)
    sc, _ = prepare(sc, width=width, height=height, seed=seed)
    goals_room = [np.array([w[0], w[1], -w[2]]) for w in sc.waypoints]
    if operator == "scripted" and len(goals_room) < 1:
        raise DemoError(f"scenario {sc.name!r} has no `waypoints` for the scripted operator's goals")
    out.mkdir(parents=True, exist_ok=True)
    ep = {k: f"tcp/127.0.0.1:{_free_port()}" for k in ("backend", "vehicle", "frontend", "autopilot")}
    t_wall0 = time.monotonic()
    procs = ProcessSet(out, echo=echo)
    op = None
    events: list[dict] = []

    def event(what: str, **kw) -> None:
        events.append({"wall_s": round(time.monotonic() - t_wall0, 2), "event": what, **kw})

    try:
        procs.start("backend", "backend", "--map", str(out / "map"), "--listen", ep["backend"], "--place-recognition")
        procs.start("vehicle", "vehicle", "--scenario", str(scenario), "--seed", str(seed), "--out", str(out / "vehicle"),
                    "--listen", ep["vehicle"], "--width", str(width), "--height", str(height),
                    *(["--strict-realtime"] if strict_realtime else []))
        if not procs.wait_for("vehicle", "relnav vehicle: flying", 120):
            raise DemoError("the vehicle did not start (see logs/vehicle.log)")
        if not procs.wait_for("backend", "listening", 120):
            raise DemoError("the back end did not start (see logs/backend.log)")
        vehicle_toml = str(out / "vehicle" / "vehicle.toml")
        procs.start("frontend", "frontend", "--live", "--vehicle", vehicle_toml, "--listen", ep["frontend"],
                    "--connect", ep["backend"], "--connect", ep["vehicle"], "--state-every", "2",
                    "--record", str(out / "frontend" / "record.npz"), "--linger", "10")
        procs.start("autopilot", "autopilot", "--vehicle", vehicle_toml, "--listen", ep["autopilot"],
                    "--connect", ep["frontend"], "--connect", ep["vehicle"], "--out", str(out / "autopilot"))
        if viewer:
            procs.start("viewer", "view", "--connect", ep["backend"], "--connect", ep["autopilot"], "--port", str(port))
            if procs.wait_for("viewer", "relnav view: http", 60):
                line = next(x for x in procs.procs["viewer"].lines if "relnav view: http" in x)
                echo(f"relnav demo: viewer at {line.split('relnav view: ', 1)[1].split()[0]} (live map, \"Send goal\")")
            else:
                echo("relnav demo: the viewer did not start (see logs/viewer.log); going on without it")
        op = ScriptedOperator([ep["backend"], ep["autopilot"], ep["vehicle"]], echo=echo)
        echo("relnav demo: waiting for the autopilot to take control (the front end starts, its VO makes a node)")
        if not op.wait_mode(("offboard",), 240, stop):
            if stop.is_set():
                raise KeyboardInterrupt
            raise DemoError("the autopilot did not take control within 240 s (see logs/frontend.log, "
                            "logs/autopilot.log)")
        event("offboard")
        pids = {n: procs.pid(n) for n in procs.procs}
        echo("relnav demo: flying on the estimates; process ids " + ", ".join(f"{k} {v}" for k, v in pids.items()))
        if on_progress is not None:
            on_progress("ready", pids)
        alive = lambda: not procs.died and not stop.is_set()  # noqa: E731
        t_fly = time.monotonic()
        if operator == "scripted":
            start4 = start_pose_of(sc)
            for k, g_room in enumerate(goals_room, 1):
                if not alive():
                    break
                gid = op.give(k, room_to_map(g_room, start4), g_room)
                event("goal_sent", number=k, goal_id=gid)
                if op.wait_reached(gid, goal_timeout_s, stop, alive):
                    r = op.link.reached[gid]
                    echo(f"relnav demo: goal {k} reached at t = {r.t:.1f} s")
                    event("goal_reached", number=k, goal_id=gid, t=r.t)
                    if on_progress is not None:
                        on_progress("goal_reached", k)
                elif alive():
                    echo(f"relnav demo: goal {k} not reached in {goal_timeout_s:.0f} s; giving the next one")
                    event("goal_timeout", number=k, goal_id=gid)
            stop.wait(2.0)
        else:
            echo("relnav demo: give goals with \"Send goal\" in the viewer (N/E/D in the map: the start is the "
                 "origin, north along the vehicle's first heading); Ctrl-C ends the demo")
            while alive() and (max_duration_s is None or time.monotonic() - t_fly < max_duration_s):
                op.link.tick()
                for gid, r in list(op.link.reached.items()):
                    if not any(e.get("goal_id") == gid for e in events if e["event"] == "goal_reached"):
                        echo(f"relnav demo: goal id {gid} reached at t = {r.t:.1f} s")
                        event("goal_reached", goal_id=gid, t=r.t)
                stop.wait(0.5)
        if procs.died:
            name, rc = procs.died[0]
            echo(f"relnav demo: the {name} is gone (exit {rc}); waiting for the vehicle to land")
            op.wait_mode(("landed",), 30, stop)
    except KeyboardInterrupt:
        echo("relnav demo: interrupted; shutting down")
        event("interrupted")
    finally:
        if op is not None:
            reached = dict(op.link.reached)
            given = list(op.given)
            op.close()
        else:
            reached, given = {}, []
        codes = procs.stop({"frontend": 40, "backend": 90})
        procs.kill_all()
    wall = time.monotonic() - t_wall0
    echo(f"relnav demo: all processes stopped ({', '.join(f'{k} {v}' for k, v in codes.items())}); writing the report")
    info = {"operator": operator, "seed": seed, "scenario": sc.name, "endpoints": ep, "events": events,
            "exit_codes": codes, "died": procs.died, "wall_s": round(wall, 1), "goals_given": given,
            "goals_reached_msgs": {int(k): {"t": v.t, "node": v.node, "distance": v.distance} for k, v in reached.items()},
            "restarts": {n: len(p.started) - 1 for n, p in procs.procs.items()},
            "cpu_s": {n: round(p.cpu_s, 1) for n, p in procs.procs.items()},
            "reach_tolerance_m": reach_tolerance_m,
            "frontend": procs.summary_json("frontend"), "autopilot": procs.summary_json("autopilot")}
    return finish(out, info, echo)


# --------------------------------------------------------------------------------------------
# After the flight: outputs, metrics, figures, report
# --------------------------------------------------------------------------------------------
def collect_run(out: Path):
    """``(RunOutput, truth, vehicle)`` from the front end's record and the vehicle's truth."""
    from frontend.config import FrontendConfig
    from frontend.mekf.filter import RelativeMekf
    from frontend.mekf.recorder import FilterRecord, NodeInfo
    from shared.bag import read_truth
    from shared.config import VehicleConfig, load, loads
    from shared.messages import Edge
    from tools.replay import collect_output, start_pose

    rec_path = out / "frontend" / "record.npz"
    if not rec_path.exists():
        raise DemoError(f"{rec_path}: missing (the front end did not finish)")
    R = np.load(rec_path)
    cfg = loads(str(R["config_toml"]), FrontendConfig, source=str(rec_path))
    vehicle = load(out / "vehicle" / "vehicle.toml", VehicleConfig)
    truth = read_truth(out / "vehicle")
    nodes = tuple(NodeInfo(int(n), float(t), float(r), float(p))
                  for n, t, r, p in zip(R["node_id"], R["node_t"], R["node_roll"], R["node_pitch"]))
    rec = FilterRecord(t=R["t"], node=R["node"], x=R["x"], P=R["P"], nodes=nodes)
    edges = [Edge(from_node=int(a), to_node=int(b), t=float(t), translation=xyz.tolist(), yaw=float(y),
                  covariance=(0.5 * (C + C.T)).ravel().tolist())
             for a, b, t, xyz, y, C in zip(R["edge_from"], R["edge_to"], R["edge_t"], R["edge_xyz"], R["edge_yaw"],
                                           R["edge_cov"])]
    f = RelativeMekf(cfg.filter, vehicle)
    T_WN0 = start_pose(truth, float(rec.t[0]))
    run = collect_output(rec, f, edges, T_WN0, {}, cfg, "real", 0)
    return run, truth, vehicle


def _truth_at(truth: dict, t: float) -> np.ndarray:
    return np.array([np.interp(t, truth["t"], truth["p_W"][:, c]) for c in range(3)])


def demo_metrics(info: dict, run, truth: dict, out: Path) -> dict:
    """``metrics.json``: goals (as given, in W; reached by the autopilot's word and by the truth),
    collisions, nodes, loop closures, dropped frames, the Table II RMS table, real-time numbers."""
    from shared import pose4
    from shared.geometry import yaw_of
    from tools.closed_loop import PAPER_TABLE_II
    from tools.evaluate import dof_of, errors, nees_series, rms_table

    veh = json.loads((out / "vehicle" / "vehicle.json").read_text()) if (out / "vehicle" / "vehicle.json").exists() else {}
    T_WN0 = run.T_WN0
    a0 = np.array([*T_WN0[:3, 3], yaw_of(T_WN0[:3, :3])])
    tol = info["reach_tolerance_m"]
    reached_msgs = {int(k): v for k, v in info["goals_reached_msgs"].items()}  # (str keys after JSON)
    goals = []
    for g in _journal_goals(out, info):
        gid = g["goal_id"]
        g_room = pose4.compose(a0, [*g["position_W"], 0.0])[:3]  # where the map's coordinates are, truly
        row = {**g, "true_goal_room_W": g_room.round(4).tolist(), "reached_by_autopilot": gid in reached_msgs}
        r = reached_msgs.get(gid)
        if r is not None and truth["t"][0] <= r["t"] <= truth["t"][-1]:
            p = _truth_at(truth, r["t"])
            d = float(np.linalg.norm(p - g_room))
            row.update(reached_t=round(r["t"], 3), true_position_W=p.round(4).tolist(), true_distance_m=round(d, 4),
                       estimated_distance_m=round(r["distance"], 4), reached=bool(d < tol))
        else:
            row["reached"] = False
        goals.append(row)
    err = errors(run, truth)
    sel = run.t >= run.t[0] + 1.0
    table = rms_table(err, sel)
    nees = nees_series(err, run.P, run)
    dof = dof_of(run)
    fe = info.get("frontend") or {}
    recv = ((fe.get("reader") or {}).get("received") or {})
    frames_sent = int((veh.get("counts") or {}).get("frames", 0))
    frames_recv = int(recv.get("RgbdFrame", 0))
    loops = _loop_closures(out)
    journal = _journal_summary(out)
    m = {
        "scenario": info["scenario"], "seed": info["seed"], "operator": info["operator"],
        "duration_s": round(float(run.t[-1] - run.t[0]), 2), "wall_s": info["wall_s"],
        "goals": goals, "goals_reached": int(sum(g["reached"] for g in goals)),
        "collisions": int(veh.get("collisions", 0)), "collision_list": veh.get("collision_list", []),
        "min_clearance_m": veh.get("min_clearance_m"),
        "nodes": int(run.node_id.size - 1),
        "loop_closures": loops,
        "dropped_frames": {"total": int((frames_sent - frames_recv) + int(fe.get("dropped_frames", 0))
                                        + int((veh.get("counts") or {}).get("frames_dropped", 0))),
                           "rendered": frames_sent, "not_rendered_late": int((veh.get("counts") or {}).get("frames_dropped", 0)),
                           "lost_in_transport": frames_sent - frames_recv, "received": frames_recv,
                           "vo_busy": int(fe.get("dropped_frames", 0))},
        "rms": {k: table[k] for k in ("relative position f/r/d (m)", "quaternion x/y/z/w", "roll/pitch/yaw (rad)",
                                      "body velocity u/v/w (m/s)", "global position n/e/d (m)")},
        "paper_table_II": PAPER_TABLE_II,
        "nees": {k: {"mean": round(float(np.mean(v[sel])), 3), "median": round(float(np.median(v[sel])), 3),
                     "dof": dof[k]} for k, v in nees.items()},
        "realtime": veh.get("realtime"), "command_latency_s": veh.get("command_latency_s"),
        "vehicle_modes": veh.get("modes"), "cpu_s": info["cpu_s"],
        "cpu_fraction": {k: round(v / max(info["wall_s"], 1e-9), 3) for k, v in info["cpu_s"].items()},
        "backend_restarts": info["restarts"].get("backend", 0), "journal": journal,
        "frontend_edges": len(run.edges), "frontend_unacknowledged": fe.get("unacknowledged"),
        "events": info["events"], "exit_codes": info["exit_codes"], "died": info["died"],
    }
    return m


def _journal_goals(out: Path, info: dict) -> list[dict]:
    """Every operator goal, as given (the back end's journal holds them all, the viewer's too),
    joined with the scripted operator's numbers and room coordinates."""
    from backend.store import read_journal
    from shared.messages import Goal

    given = {g["goal_id"]: g for g in info.get("goals_given", [])}
    seen, rows = set(), []
    try:
        recs = read_journal(out / "map" / "journal.bin")
    except (OSError, ValueError):
        recs = []
    for r in recs:
        if isinstance(r, Goal) and r.goal_id not in seen:
            seen.add(r.goal_id)
            g = given.get(r.goal_id, {})
            rows.append({"goal_id": r.goal_id, "number": g.get("number"), "frame": r.frame,
                         "position_W": [round(float(v), 4) for v in r.position], "room_W": g.get("room_W"),
                         "acknowledged": True})
    for gid, g in given.items():  # given but never stored by the back end
        if gid not in seen:
            rows.append({"goal_id": gid, "number": g["number"], "frame": "global", "position_W": g["position_W"],
                         "room_W": g["room_W"], "acknowledged": False})
    return sorted(rows, key=lambda r: r["goal_id"])


def _journal_summary(out: Path) -> dict:
    from backend.store import read_journal
    from shared.messages import Edge, Keyframe

    try:
        recs = read_journal(out / "map" / "journal.bin")
    except (OSError, ValueError) as e:
        return {"error": str(e)}
    to = [r.to_node for r in recs if isinstance(r, Edge)]
    return {"edges": len(to), "distinct_edges": len(set(to)), "keyframes": sum(isinstance(r, Keyframe) for r in recs),
            "edges_are_1_to_n": sorted(set(to)) == list(range(1, len(set(to)) + 1))}


def _loop_closures(out: Path) -> dict:
    from backend.store import read_journal
    from shared.messages import LoopClosure

    found = 0
    try:
        found = sum(isinstance(r, LoopClosure) for r in read_journal(out / "map" / "journal.bin"))
    except (OSError, ValueError):
        pass
    accepted = None
    meta = out / "map" / "map" / "metadata.json"
    if meta.exists():
        accepted = json.loads(meta.read_text()).get("loop_closures")
    return {"found": int(found), "accepted": accepted}


def demo_plots(run, truth: dict, out: Path, layout=None, goals=()) -> list[tuple[str, str]]:
    """The paper's Figs 10-14 (PNG in ``out``) and a top view; returns ``[(file, caption)]``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from shared.geometry import quat_from_rot
    from tools.evaluate import truth_at_outputs

    tru = truth_at_outputs(run, truth)
    T_glob, _, chain = run.global_poses()
    t = run.t - run.t[0]
    figs: list[tuple[str, str]] = []
    p_est, p_true = T_glob[:, :3, 3], tru["T_WB"][:, :3, 3]
    nodes = [int(j) for j in run.node_id if int(j) in chain.T_WN]
    p_nodes = np.array([chain.T_WN[j][:3, 3] for j in nodes]).reshape(-1, 3)

    def save(fig, name, caption):
        fig.tight_layout()
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
        figs.append((name, caption))

    fig = plt.figure(figsize=(8, 6))
    ax = fig.add_subplot(111, projection="3d")
    ax.plot(p_true[:, 0], p_true[:, 1], -p_true[:, 2], "k-", lw=1.0, label="truth")
    ax.plot(p_est[:, 0], p_est[:, 1], -p_est[:, 2], "r--", lw=1.0, label="estimate (edges chained)")
    ax.scatter(p_nodes[:, 0], p_nodes[:, 1], -p_nodes[:, 2], c="g", s=8, label="keyframes (nodes)")
    for g in goals:
        if g.get("true_goal_room_W"):
            q = g["true_goal_room_W"]
            ax.scatter([q[0]], [q[1]], [-q[2]], marker="*", s=120, c="b")
    ax.set_xlabel("north (m)")
    ax.set_ylabel("east (m)")
    ax.set_zlabel("up (m)")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("3D path: truth and estimate, keyframes (green), goals (blue stars)", fontsize=10)
    save(fig, "fig10_path_3d.png", "Fig. 10: the global 3D path, truth and estimate (edges chained with the current "
                                   "state), keyframes marked")

    def series(name, caption, ylabel, title, truth_y, est_y, est_label="estimate"):
        """A time series of the truth (black) and the estimate (red dashed): Figs 11-14."""
        fig, ax = plt.subplots(figsize=(9, 3.5))
        ax.plot(t, truth_y, "k-", lw=1.0, label="truth")
        ax.plot(t, est_y, "r--", lw=1.0, label=est_label)
        ax.set_xlabel("time (s)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_title(title, fontsize=10)
        save(fig, name, caption)

    series("fig11_relative_front.png", "Fig. 11: relative front position f, truth and estimate", "f (m)",
           "relative front position f (jumps at new nodes)", tru["T_NB"][:, 0, 3], run.x[:, 0])
    series("fig12_body_velocity_u.png", "Fig. 12: body-frame forward velocity u, truth and estimate", "u (m/s)",
           "body-frame forward velocity u", tru["v_B"][:, 0], run.x[:, 7])
    series("fig13_quaternion_qy.png", "Fig. 13: y component of the attitude quaternion q_NB, truth and estimate", "qy",
           "y component of q_NB (about the pitch)", tru["q_NB_xyzw"][:, 1], run.x[:, 4])
    q_est = np.array([quat_from_rot(R) for R in T_glob[:, :3, :3]])
    q_tru = np.array([quat_from_rot(R) for R in tru["T_WB"][:, :3, :3]])
    flips = np.cumprod(np.r_[1.0, np.sign(np.sum(q_tru[1:] * q_tru[:-1], axis=1) + 1e-12)])
    q_tru *= flips[:, None]  # continuous in time (q and -q are the same attitude)
    q_est *= np.sign(np.sum(q_est * q_tru, axis=1, keepdims=True))
    series("fig14_quaternion_qz.png", "Fig. 14: z component of the global attitude quaternion, truth and estimate",
           "qz", "z component of the global attitude q_WB (about the yaw)", q_tru[:, 2], q_est[:, 2],
           "estimate (global: node yaw chained)")

    fig, ax = plt.subplots(figsize=(8, 6))
    if layout is not None:
        from matplotlib.patches import Rectangle

        (x0, x1), (y0, y1) = layout.x_range, layout.y_range
        ax.add_patch(Rectangle((y0, x0), y1 - y0, x1 - x0, fill=False, lw=2, ec="0.3"))
        for b in layout.boxes:
            ax.add_patch(Rectangle((b.min_xyz[1], b.min_xyz[0]), b.max_xyz[1] - b.min_xyz[1], b.max_xyz[0] - b.min_xyz[0],
                                   fc="0.8", ec="0.4"))
            ax.text(0.5 * (b.min_xyz[1] + b.max_xyz[1]), 0.5 * (b.min_xyz[0] + b.max_xyz[0]), b.name, fontsize=6,
                    ha="center", va="center")
    ax.plot(p_true[:, 1], p_true[:, 0], "k-", lw=1.0, label="truth")
    ax.plot(p_est[:, 1], p_est[:, 0], "r--", lw=1.0, label="estimate")
    ax.plot(p_nodes[:, 1], p_nodes[:, 0], "g.", ms=3, label="keyframes")
    for g in goals:
        if g.get("true_goal_room_W"):
            q = g["true_goal_room_W"]
            ax.plot(q[1], q[0], "b*", ms=12)
            ax.text(q[1] + 0.1, q[0] + 0.1, f"goal {g.get('number') or g['goal_id']}", fontsize=8, color="b")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal")
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title("top view: the room, the obstacles, the flight and the goals", fontsize=10)
    save(fig, "top_view.png", "Top view: the room and its obstacles, the true and estimated paths, the goals")
    return figs


def table_ii_md(m: dict) -> list[str]:
    """The RMS table in the layout of the paper's Table II, beside its numbers."""
    from tools.closed_loop import PAPER_TABLE_II, TABLE_II_ROWS

    lines = ["| RMS error | relnav (simulated, live) | paper, Table II |", "|---|---|---|"]
    for label, key, c in TABLE_II_ROWS:
        paper = PAPER_TABLE_II.get(key)
        lines.append(f"| {label} | {m['rms'][key][c]:.4f} | {paper[c]:.3f} |" if paper is not None
                     else f"| {label} | {m['rms'][key][c]:.4f} | - |")
    return lines


def report_md(m: dict, figs: list[tuple[str, str]]) -> str:
    rt = m.get("realtime") or {}
    df = m["dropped_frames"]
    lines = [f"# relnav demo: the waypoint flight live ({m['scenario']}, seed {m['seed']}, {m['operator']} operator)", "",
             f"{m['duration_s']:.0f} s of flight on the estimates ({m['wall_s']:.0f} s wall), {m['nodes']} new nodes, "
             f"{m['loop_closures']['found']} loop closures found ({m['loop_closures']['accepted']} in the saved map), "
             f"{m['collisions']} collisions, {m['goals_reached']} of {len(m['goals'])} goals reached, "
             f"{df['total']} frames dropped.", "",
             "## Goals", "",
             "| goal | given (map W: n, e, d) | in the room (W, truth) | reached at t (s) | true distance (m) | reached |",
             "|---|---|---|---|---|---|"]
    for g in m["goals"]:
        lines.append(f"| {g.get('number') or g['goal_id']} | {', '.join(f'{v:.2f}' for v in g['position_W'])} | "
                     f"{', '.join(f'{v:.2f}' for v in g['true_goal_room_W'])} | "
                     f"{g.get('reached_t', '-')} | {g.get('true_distance_m', '-')} | {'yes' if g['reached'] else 'no'} |")
    lines += ["", "## RMS errors (layout of the paper's Table II)", ""] + table_ii_md(m)
    lines += ["", "The paper's numbers are from a real flight with motion capture; this run's truth is the "
              "simulator's (rendered images are about 100x better for VO than a real camera's).", "",
              "## Real time", "",
              f"Simulated / wall time {rt.get('factor', '-')} (the simulator waited {rt.get('waited_s', '-')} s for itself "
              f"or for the control loop when the machine was too busy); command latency (state to vehicle) median "
              f"{1e3 * (m.get('command_latency_s') or {}).get('median', float('nan')):.0f} ms. CPU (fraction of a core): "
              + ", ".join(f"{k} {v:.2f}" for k, v in m["cpu_fraction"].items()) + ".", "",
              f"Frames: {df['rendered']} rendered, {df['lost_in_transport']} lost in transport, {df['vo_busy']} dropped "
              f"by the busy VO, {df['not_rendered_late']} not rendered (late).", "",
              f"Back end restarts: {m['backend_restarts']}; journal: {m['journal']}; front-end edges {m['frontend_edges']}, "
              f"unacknowledged at the end: {m['frontend_unacknowledged']}.", ""]
    if m["collision_list"]:
        lines += ["## Collisions", "", "| t (s) | where (W) | with | closest (m) |", "|---|---|---|---|"]
        for c in m["collision_list"]:
            lines.append(f"| {c['t']} | {c['p_W']} | {c['obstacle']} | {c['min_clearance_m']:.3f} |")
        lines.append("")
    lines += ["## Figures", ""]
    for name, caption in figs:
        lines += [f"![{caption}]({name})", "", f"*{caption}*", ""]
    return "\n".join(lines)


def _write_nodes_csv(out: Path, run) -> str:
    """``nodes.csv`` as ``relnav run`` writes it (the saved map's nodes with their marginal
    covariances, in W); returns what happened."""
    from backend.service import BackEnd
    from tools import outputs

    try:
        from backend.store import load_map

        pg, _, _ = load_map(out / "map" / "map")
        pg.optimize()
        t_of = {int(n): float(t) for n, t in zip(run.node_id, run.node_t)}
        outputs.write_nodes_csv(out / "nodes.csv", BackEnd(), pg, run.T_WN0, t_of, run.edges)
    except (OSError, ValueError, TypeError, RuntimeError) as e:
        return f"not written: {e}"
    return "written"


def finish(out: Path, info: dict, echo=print) -> dict:
    """Write ``truth.csv``, ``states.npz``, ``edges.csv`` (and ``nodes.csv`` where
    :mod:`tools.outputs` has a writer for it: ``metrics.json`` says, ``nodes_csv``), ``metrics.json``,
    ``report.md`` and the figures."""
    from tools import outputs
    from tools.sim.layouts import get_layout

    (out / "demo.json").write_text(json.dumps(info, indent=2, default=str))
    if (out / "vehicle" / "truth.csv").exists():
        shutil.copyfile(out / "vehicle" / "truth.csv", out / "truth.csv")
    try:
        run, truth, _ = collect_run(out)
    except (DemoError, OSError, ValueError) as e:
        echo(f"relnav demo: no accuracy report: {e}")
        veh = json.loads((out / "vehicle" / "vehicle.json").read_text()) if (out / "vehicle" / "vehicle.json").exists() else {}
        m = {"error": str(e), "collisions": veh.get("collisions"), "collision_list": veh.get("collision_list"),
             "vehicle_modes": veh.get("modes"), "min_clearance_m": veh.get("min_clearance_m"),
             "loop_closures": _loop_closures(out), "journal": _journal_summary(out),
             "goals_given": info.get("goals_given"), "goals_reached_msgs": info.get("goals_reached_msgs"),
             **{k: info[k] for k in ("events", "exit_codes", "died", "wall_s", "restarts", "cpu_s")}}
        (out / "metrics.json").write_text(json.dumps(m, indent=2, default=str))
        return m
    outputs.write_states(out / "states.npz", run, run.config.filter.use_extrinsics)
    outputs.write_edges_csv(out / "edges.csv", run.edges)
    nodes_csv = _write_nodes_csv(out, run)
    m = demo_metrics(info, run, truth, out)
    m["nodes_csv"] = nodes_csv
    from tools.sim.live import load_live_scenario

    layout = get_layout(load_live_scenario(info["scenario"]).layout)
    figs = demo_plots(run, truth, out, layout, m["goals"])
    (out / "metrics.json").write_text(json.dumps(m, indent=2, default=str))
    (out / "report.md").write_text(report_md(m, figs))
    return m


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------
def add_arguments(p) -> None:
    p.add_argument("--operator", choices=["scripted", "user"], default="scripted",
                   help="scripted: the scenario's goals one after the other (default); user: wait for the viewer's")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="output folder, new or empty (default runs/demo-seedN)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="sensor noise seed (default 0)")
    p.add_argument("--scenario", default="demo", help="live scenario (default demo: the hall with the doorway)")
    p.add_argument("--port", type=int, default=8080, help="viewer port (default 8080)")
    p.add_argument("--no-viewer", action="store_true", help="do not start the viewer")
    p.add_argument("--goal-timeout", type=float, default=150.0, metavar="S",
                   help="scripted: give the next goal after this long without reaching one (s, default 150)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="user: end after S seconds of flight (default: at Ctrl-C)")
    p.add_argument("--strict-realtime", action="store_true",
                   help="the simulator never waits for a busy machine (frames are dropped instead)")


def main(args) -> int:
    from shared.config import ConfigError
    from tools.sim.simulate import SimulationError

    if args.seed < 0:
        print(f"relnav demo: --seed must be >= 0, got {args.seed}", file=sys.stderr)
        return 2
    for name in ("goal_timeout", "duration"):
        v = getattr(args, name)
        if v is not None and not (v > 0 and math.isfinite(v)):
            print(f"relnav demo: --{name.replace('_', '-')} must be positive, got {v}", file=sys.stderr)
            return 2
    from tools.sim.live import load_live_scenario
    from tools.sim.simulate import check_out_dir

    out = args.out if args.out is not None else Path(f"runs/demo-seed{args.seed}")
    try:
        check_out_dir(Path(out).absolute())
        load_live_scenario(args.scenario)
    except (ConfigError, SimulationError) as e:
        print(f"relnav demo: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()
    old = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    echo = lambda m: print(m, flush=True)  # noqa: E731
    try:
        m = run_demo(out, operator=args.operator, seed=args.seed, scenario=args.scenario, port=args.port,
                     viewer=not args.no_viewer, goal_timeout_s=args.goal_timeout, max_duration_s=args.duration,
                     strict_realtime=args.strict_realtime, echo=echo, stop=stop)
    except (DemoError, ConfigError, SimulationError) as e:
        print(f"relnav demo: {e}", file=sys.stderr)
        return 2
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
    if "error" in m:
        return 1
    print("\n".join(table_ii_md(m)))
    print(f"goals reached: {m['goals_reached']} of {len(m['goals'])}; collisions: {m['collisions']}; nodes: {m['nodes']}; "
          f"loop closures: {m['loop_closures']['found']} found, {m['loop_closures']['accepted']} kept; "
          f"dropped frames: {m['dropped_frames']['total']}; real-time factor {(m['realtime'] or {}).get('factor')}")
    print(f"report: {(Path(out) / 'report.md').absolute()}")
    return 0 if not m["died"] or stop.is_set() else 1

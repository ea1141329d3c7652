"""Browser viewing of maps with viser, and operator goals from the browser.

``relnav view PATH [--host 127.0.0.1] [--port 8080] [--connect ENDPOINT]`` serves a page showing a
map: the keyframe nodes, odometry edges and loop closures of a pose graph, the vehicle's
trajectory (and truth when known), optional point clouds. PATH is

- a run folder written by ``relnav run`` (``global.tum``, ``edges.csv``, optional ``truth.tum``), or
- a saved map folder (``relnav backend`` writes ``MAP/map``; nodes, odometry edges, loop closures
  and a point cloud from the keyframes), or any ``.g2o`` file.

The scene is drawn z-up in ENU (viser's convention); numbers shown to the operator are in W
(north, east, down), like everything else in relnav. The "Send goal" button turns the entered
position into a :class:`shared.messages.Goal` in global coordinates and hands it to ``on_goal``;
with ``--connect`` (an :class:`OperatorLink`) it is published on ``operator/goal`` for the back end,
which re-expresses it in current-node coordinates for the front end, and re-sent until the back
end acknowledges it (a goal given while the back end restarts is not lost). Goal ids are the
sending time in milliseconds (:func:`new_goal_id`), so they stay unique across viewer restarts
and a newer goal has the larger id (the onboard autopilot flies to the newest). Reached goals
(``autopilot/goal_reached``) are shown under the form; connect to the autopilot's endpoint too
(``--connect`` is repeatable) to hear them.
"""

from __future__ import annotations

import csv
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from shared.datasets import read_tum
from shared.geometry import R_ENU_NED, rot_z, se3
from shared.messages import Goal

__all__ = ["MapView", "load_map_view", "map_view_from_update", "Viewer", "OperatorLink", "new_goal_id"]


@dataclass
class MapView:
    """What the viewer draws, all in W (NED). ``edges`` and ``loops`` index into ``node_p_W``."""

    node_p_W: np.ndarray  # (N, 3)
    node_yaw: np.ndarray  # (N,)
    edges: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), int))
    loops: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), int))
    trajectory_p_W: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    truth_p_W: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    points_W: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    point_colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    title: str = "relnav map"

    def __post_init__(self) -> None:
        self.node_p_W = np.asarray(self.node_p_W, float).reshape(-1, 3)
        self.node_yaw = np.asarray(self.node_yaw, float).reshape(-1)
        if len(self.node_yaw) != len(self.node_p_W):
            raise ValueError("node_yaw and node_p_W differ in length")
        for name in ("edges", "loops"):
            a = np.asarray(getattr(self, name), int).reshape(-1, 2)
            if a.size and (a.min() < 0 or a.max() >= len(self.node_p_W)):
                raise ValueError(f"{name} refer to nodes that do not exist")
            setattr(self, name, a)


def _run_folder_view(folder: Path) -> MapView:
    edges_csv = folder / "edges.csv"
    global_tum = folder / "global.tum"
    node_p = [np.zeros(3)]
    node_yaw = [0.0]
    edges = []
    if edges_csv.exists():
        with edges_csv.open() as f:
            reader = csv.DictReader(f)
            T = np.eye(4)
            for i, row in enumerate(reader, 2):
                try:
                    x, y, z, yaw = (float(row[k]) for k in ("x", "y", "z", "yaw"))
                except (KeyError, TypeError, ValueError):
                    raise ValueError(f"{edges_csv}:{i}: expected columns x, y, z, yaw") from None
                T = T @ se3(rot_z(yaw), [x, y, z])
                node_p.append(T[:3, 3].copy())
                node_yaw.append(float(np.arctan2(T[1, 0], T[0, 0])))
                edges.append((len(node_p) - 2, len(node_p) - 1))
    traj = read_tum(global_tum)[1] if global_tum.exists() else np.zeros((0, 3))
    truth = read_tum(folder / "truth.tum")[1] if (folder / "truth.tum").exists() else np.zeros((0, 3))
    if not edges_csv.exists() and not global_tum.exists():
        raise FileNotFoundError(f"{folder}: no edges.csv or global.tum (is it a relnav run folder?)")
    return MapView(np.array(node_p), np.array(node_yaw), np.array(edges, int).reshape(-1, 2),
                   trajectory_p_W=traj, truth_p_W=truth, title=f"relnav run {folder.name}")


def _map_folder_view(folder: Path, max_points: int = 200_000) -> MapView:
    """A saved map (``backend.store.save_map``): optimised nodes, odometry and loop-closure edges,
    and a coloured point cloud from the keyframes' depth images."""
    from backend.graph6 import is_map6
    from backend.store import StoreError, load_map

    if is_map6(folder):  # a VO-only run's map (6-DoF camera poses)
        return _vo_map_view(folder, max_points)
    try:
        pg, keyframes, meta = load_map(folder)
    except StoreError:
        raise
    except KeyError as e:  # a metadata entry without a key the map format requires
        raise ValueError(f"{folder / 'metadata.json'}: corrupt map metadata: an entry has no {e}") from None
    except (TypeError, ValueError, IndexError, AttributeError) as e:
        raise ValueError(f"{folder}: corrupt map: {e}") from None
    nodes = sorted(pg.nodes())
    index = {n: k for k, n in enumerate(nodes)}
    T = {n: pg.T_WN(n) for n in nodes}
    odo, loops = [], []
    for r in pg.records:
        if r is not None and r.kind in ("odometry", "loop_closure"):
            (odo if r.kind == "odometry" else loops).append((index[r.i], index[r.j]))
    pts, cols = [], []
    per_kf = max(200, max_points // max(1, len(keyframes)))
    for n, kf in sorted(keyframes.items()):
        if not kf.depth or not kf.color or n not in T:
            continue
        P_W, C = _keyframe_points(kf, T[n], per_kf)
        pts.append(P_W)
        cols.append(C)
    return MapView(np.array([T[n][:3, 3] for n in nodes]), np.array([np.arctan2(T[n][1, 0], T[n][0, 0]) for n in nodes]),
                   np.array(odo, int).reshape(-1, 2), loops=np.array(loops, int).reshape(-1, 2),
                   trajectory_p_W=np.array([T[n][:3, 3] for n in nodes]),
                   points_W=np.concatenate(pts) if pts else np.zeros((0, 3)),
                   point_colors=np.concatenate(cols) if cols else np.zeros((0, 3), np.uint8),
                   title=f"relnav map {folder.name}")


def _keyframe_points(kf, T_WN: np.ndarray, n_max: int) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a keyframe's depth image into W (node frame N with the keyframe's roll/pitch)."""
    from shared.geometry import rot_from_euler_zyx

    d = np.frombuffer(kf.depth, dtype="<u2").reshape(kf.height, kf.width).astype(float) * 1e-3
    rgb = np.frombuffer(kf.color, dtype=np.uint8).reshape(kf.height, kf.width, 3)
    v, u = np.nonzero(d > 0)
    if len(u) > n_max:
        keep = np.linspace(0, len(u) - 1, n_max).astype(int)
        u, v = u[keep], v[keep]
    z = d[v, u]
    P_C = np.stack([(u - kf.cx) / kf.fx * z, (v - kf.cy) / kf.fy * z, z], axis=1)
    T_NB = se3(rot_from_euler_zyx(kf.roll, kf.pitch, 0.0), np.zeros(3))
    T_WC = T_WN @ T_NB @ np.asarray(kf.T_BC, float).reshape(4, 4)
    return P_C @ T_WC[:3, :3].T + T_WC[:3, 3], rgb[v, u]


#: A VO-only map's W is the first camera's optical frame (x right, y down, z forward); shown as if
#: it were NED with the first camera looking north: north = forward, east = right, down = down.
R_VIEW_OPTICAL = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def _vo_map_view(folder: Path, max_points: int = 200_000) -> MapView:
    """A VO-only map (:func:`backend.graph6.save_map6`): keyframe camera poses T_WC, odometry and
    loop closures, and the keyframes' depth as a point cloud (pixels undistorted with the map's
    camera distortion), drawn in :data:`R_VIEW_OPTICAL`."""
    import cv2

    from backend.graph6 import load_map6

    pg, keyframes, meta = load_map6(folder)
    nodes = pg.nodes()
    index = {n: k for k, n in enumerate(nodes)}
    T = {}
    for n in nodes:
        T[n] = pg.T_WC(n).copy()
        T[n][:3] = R_VIEW_OPTICAL @ T[n][:3]
    odo, loops = [], []
    for r in pg.records:
        if r is not None and r.kind in ("odometry", "loop_closure"):
            (odo if r.kind == "odometry" else loops).append((index[r.i], index[r.j]))
    D = np.asarray(meta.get("camera", {}).get("distortion", [0.0] * 5), float)
    pts, cols = [], []
    per_kf = max(200, max_points // max(1, len(keyframes)))
    for n, kf in sorted(keyframes.items()):
        if not kf.depth or not kf.color or n not in T:
            continue
        d = np.frombuffer(kf.depth, dtype="<u2").reshape(kf.height, kf.width).astype(float) * 1e-3
        rgb = np.frombuffer(kf.color, dtype=np.uint8).reshape(kf.height, kf.width, 3)
        v, u = np.nonzero(d > 0)
        if len(u) > per_kf:
            keep = np.linspace(0, len(u) - 1, per_kf).astype(int)
            u, v = u[keep], v[keep]
        uv = np.stack([u, v], axis=1).astype(np.float64)
        K = np.array([[kf.fx, 0.0, kf.cx], [0.0, kf.fy, kf.cy], [0.0, 0.0, 1.0]])
        xn = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, D).reshape(-1, 2) if np.any(D) and len(uv) else \
            (uv - [kf.cx, kf.cy]) / [kf.fx, kf.fy]
        z = d[v, u]
        P_C = np.column_stack([xn * z[:, None], z])
        pts.append(P_C @ T[n][:3, :3].T + T[n][:3, 3])
        cols.append(rgb[v, u])
    P = np.array([T[n][:3, 3] for n in nodes]).reshape(-1, 3)
    fwd = np.array([T[n][:3, 2] for n in nodes]).reshape(-1, 3)  # the camera's optical axis
    return MapView(P, np.arctan2(fwd[:, 1], fwd[:, 0]), np.array(odo, int).reshape(-1, 2),
                   loops=np.array(loops, int).reshape(-1, 2), trajectory_p_W=P,
                   points_W=np.concatenate(pts) if pts else np.zeros((0, 3)),
                   point_colors=np.concatenate(cols) if cols else np.zeros((0, 3), np.uint8),
                   title=f"relnav VO-only map {folder.name}")


def _g2o_view(path: Path) -> MapView:
    from backend.g2o import read_g2o

    g = read_g2o(path)
    nodes = sorted(g.poses)
    index = {n: k for k, n in enumerate(nodes)}
    if g.dim == 3:
        P = np.array([g.poses[n][:3, 3] for n in nodes])
        yaw = np.array([np.arctan2(g.poses[n][1, 0], g.poses[n][0, 0]) for n in nodes])
    else:  # 2-D sets: x, y, theta in the horizontal plane
        P = np.array([[g.poses[n][0], g.poses[n][1], 0.0] for n in nodes])
        yaw = np.array([g.poses[n][2] for n in nodes])
    odo, loops = [], []
    for i, j, _, _ in g.edges:
        (odo if abs(i - j) == 1 else loops).append((index[i], index[j]))
    return MapView(P, yaw, np.array(odo, int).reshape(-1, 2), loops=np.array(loops, int).reshape(-1, 2),
                   title=f"g2o {path.name}")


def map_view_from_update(u) -> MapView:
    """A :class:`shared.messages.MapUpdate` (the back end's live map) as a :class:`MapView`."""
    P4 = np.asarray(u.poses, float).reshape(-1, 4)
    index = {n: k for k, n in enumerate(u.nodes)}
    pairs = lambda flat: np.array([index[n] for n in flat], int).reshape(-1, 2)  # noqa: E731
    return MapView(P4[:, :3], P4[:, 3], pairs(u.odometry), loops=pairs(u.loops), trajectory_p_W=P4[:, :3],
                   title=f"live map (version {u.version})")


def load_map_view(path: str | Path) -> MapView:
    """A run folder, a saved map folder (``metadata.json``) or a ``.g2o`` file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    if path.is_dir() and ((path / "edges.csv").exists() or (path / "global.tum").exists()):
        return _run_folder_view(path)
    if path.is_dir() and (path / "metadata.json").exists():
        return _map_folder_view(path)
    if path.is_dir() and (path / "map" / "metadata.json").exists():
        return _map_folder_view(path / "map")
    if path.is_file() and path.suffix == ".g2o":
        return _g2o_view(path)
    raise ValueError(f"{path}: not a relnav run folder, saved map or g2o file")


def _enu(p_W: np.ndarray) -> np.ndarray:
    return (np.asarray(p_W, float).reshape(-1, 3) @ R_ENU_NED.T).astype(np.float32)


_last_goal_id = [0]
_goal_id_lock = threading.Lock()


def new_goal_id() -> int:
    """A goal id: the wall-clock time in milliseconds, strictly increasing within the process."""
    import time

    with _goal_id_lock:
        _last_goal_id[0] = max(_last_goal_id[0] + 1, int(time.time() * 1000))
        return _last_goal_id[0]


class OperatorLink:
    """The operator's side of the bus (the viewer's ``--connect``, the demo's scripted operator):
    goals out on ``operator/goal``, kept and re-sent (:meth:`tick`) until the back end acknowledges
    them (``backend/ack``); reached goals in (``autopilot/goal_reached``, :attr:`reached`)."""

    def __init__(self, endpoints, name: str = "viewer"):
        from shared.messages import Ack, GoalReached
        from shared.transport import Bus, ReliableSender, TransportConfig, secret_from_env

        self.bus = Bus(TransportConfig(listen=[], connect=list(endpoints)), name=name)
        # acks are believed only from a live back end (and signed with RELNAV_ACK_SECRET, if set)
        self.sender = ReliableSender(self.bus.publish, secret=secret_from_env())
        self.bus.watch_peers("backend", self.sender.backend_seen)
        self.acked: set[int] = set()
        self.reached: dict = {}  # goal id -> the first GoalReached
        self._on_reached: list[Callable] = []
        self._lock = threading.Lock()
        self.bus.subscribe("backend/ack", self._ack, kind=Ack)
        self.bus.subscribe("autopilot/goal_reached", self._reached, kind=GoalReached)

    def _ack(self, a) -> None:
        if self.sender.on_ack(a) and a.kind == "goal":  # (only the live back end's acks count)
            with self._lock:
                self.acked.add(a.key)

    def _reached(self, r) -> None:
        with self._lock:
            if r.goal_id in self.reached:
                return
            self.reached[r.goal_id] = r
        for cb in self._on_reached:
            cb(r)

    def send_goal(self, goal: Goal) -> None:
        self.sender.send("operator/goal", goal)

    def on_reached(self, cb: Callable) -> None:
        self._on_reached.append(cb)

    def tick(self) -> None:
        """Re-send the goals the back end has not acknowledged (call about once a second)."""
        self.sender.resend_due()

    def attach(self, viewer: "Viewer") -> None:
        """Show the back end's live map and the reached goals in ``viewer``."""
        from shared.messages import MapUpdate

        self.bus.subscribe("backend/map", lambda u: viewer.show(map_view_from_update(u)), kind=MapUpdate)
        self.on_reached(viewer.goal_reached)

    def close(self) -> None:
        self.bus.close()


class Viewer:
    """A viser server showing one :class:`MapView`, with a goal form for the operator."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8080,
                 on_goal: Callable[[Goal], None] | None = None):
        import viser

        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.port = self.server.get_port()
        self.on_goal = on_goal
        self._goal_id = 0
        self._lock = threading.Lock()
        gui = self.server.gui
        self._info = gui.add_markdown("**relnav** — no map yet")
        self._goal_in = gui.add_vector3("Goal N/E/D (m)", initial_value=(1.0, 0.0, -1.0), step=0.1)
        self._send = gui.add_button("Send goal")
        self._status = gui.add_markdown("")
        self._reached_md = gui.add_markdown("")
        self._sent: dict[int, int] = {}  # goal id -> the number shown ("goal 1", "goal 2", ...)
        self._send.on_click(lambda _event: self._send_goal())
        # Ceilings hide the map from above: points higher than this (m above the floor) are hidden.
        self._max_h = gui.add_slider("Hide points above (m)", min=0.5, max=5.0, step=0.1, initial_value=2.3)
        self._max_h.on_update(lambda _event: self._show_points())
        self._points = (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8))
        self.server.scene.add_grid("/grid", width=20.0, height=20.0, cell_size=1.0)

    def _send_goal(self) -> Goal:
        with self._lock:
            self._goal_id += 1
            n, e, d = (float(v) for v in self._goal_in.value)
            goal = Goal(goal_id=new_goal_id(), frame="global", position=[n, e, d])
            self._sent[goal.goal_id] = self._goal_id
        self._status.content = (f"goal {self._goal_id} sent: N {n:.2f} E {e:.2f} D {d:.2f} "
                                f"(id {goal.goal_id})")
        self.server.scene.add_icosphere("/goal", radius=0.12, color=(230, 60, 60),
                                        position=tuple(_enu([n, e, d])[0]))
        if self.on_goal is not None:
            self.on_goal(goal)
        return goal

    def goal_reached(self, r) -> None:
        """Say under the form that goal ``r.goal_id`` (a :class:`shared.messages.GoalReached`) was reached."""
        with self._lock:
            n = self._sent.get(r.goal_id)
        name = f"goal {n}" if n is not None else f"goal id {r.goal_id}"
        self._reached_md.content = f"{name} reached at t = {r.t:.1f} s ({r.distance:.2f} m from it)"

    def show(self, view: MapView) -> None:
        with self._lock:
            self._show(view)

    def _show(self, view: MapView) -> None:
        scene = self.server.scene
        P = _enu(view.node_p_W)
        if len(P):
            scene.add_point_cloud("/map/nodes", P, colors=(30, 120, 220), point_size=0.08, point_shape="circle")
            for name, pairs, color in (("edges", view.edges, (40, 40, 40)), ("loops", view.loops, (220, 120, 0))):
                if len(pairs):
                    seg = np.stack([P[pairs[:, 0]], P[pairs[:, 1]]], axis=1)
                    scene.add_line_segments(f"/map/{name}", seg, colors=color, thickness=0.02)
        for name, traj, color in (("estimate", view.trajectory_p_W, (20, 160, 60)),
                                  ("truth", view.truth_p_W, (160, 160, 160))):
            if len(traj) >= 2:
                T = _enu(traj[:: max(1, len(traj) // 5000)])
                seg = np.stack([T[:-1], T[1:]], axis=1)
                scene.add_line_segments(f"/trajectory/{name}", seg, colors=color, thickness=0.01)
        self._points = (_enu(view.points_W), np.asarray(view.point_colors, np.uint8).reshape(-1, 3))
        self._show_points()
        if len(P):  # look at the map from above and to the south-west, outside it
            lo, hi = P.min(axis=0), P.max(axis=0)
            c = 0.5 * (lo + hi)
            r = max(3.0, float(np.linalg.norm(hi - lo)))
            self.server.initial_camera.look_at = tuple(float(v) for v in c)
            self.server.initial_camera.position = (float(c[0] - 0.6 * r), float(c[1] - 0.6 * r), float(c[2] + 0.9 * r))
        self._info.content = (f"**{view.title}** — {len(view.node_p_W)} nodes, {len(view.edges)} edges, "
                              f"{len(view.loops)} loop closures")

    def _show_points(self) -> None:
        P, C = self._points
        if not len(P):
            return
        keep = P[:, 2] <= float(self._max_h.value)  # ENU z is up: height above the floor
        self.server.scene.add_point_cloud("/map/points", P[keep], colors=C[keep], point_size=0.012)

    def close(self) -> None:
        self.server.stop()


# ---------------------------------------------------------------------------------------- CLI
def add_arguments(p) -> None:
    p.add_argument("path", nargs="?", default=None,
                   help="run folder, saved map folder or g2o file (optional with --connect: live map only)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080, help="port to serve on (default 8080; the next free one if taken)")
    p.add_argument("--connect", action="append", default=None,
                   help="zenoh endpoint of the back end (e.g. tcp/127.0.0.1:7447): live map and operator goals; "
                        "repeatable (add the autopilot's to see reached goals)")


def main(args) -> int:
    import time

    from tools.cli import ArgumentError, check_endpoint, check_host, check_port

    def error(msg) -> int:
        print(f"relnav view: error: {msg}", file=sys.stderr)
        return 2

    if isinstance(args.connect, str):  # (callers of main may give one endpoint as a string)
        args.connect = [args.connect]
    if args.path is None and not args.connect:
        return error("give a PATH to show, or --connect ENDPOINT for the live map")
    try:  # (also checked by tools.cli; here for callers of main itself) before anything starts
        check_port(args.port)
        check_host(args.host)
        for ep in args.connect or []:
            check_endpoint(ep, "--connect")
    except ArgumentError as e:
        return error(e)
    view = None
    if args.path is not None:
        try:
            view = load_map_view(args.path)
        except (OSError, ValueError) as e:  # (StoreError and G2oError are ValueErrors)
            return error(e)
    link = None
    if args.connect:
        try:
            link = OperatorLink(args.connect)
        except (ValueError, RuntimeError) as e:
            return error(f"--connect {' '.join(args.connect)}: {e}")
    try:
        viewer = Viewer(args.host, args.port, on_goal=link.send_goal if link is not None else None)
    except (OSError, OverflowError) as e:
        if link is not None:
            link.close()
        return error(f"cannot serve on {args.host}:{args.port}: {e}")
    if view is not None:
        viewer.show(view)
    if link is not None:
        link.attach(viewer)
    print(f"relnav view: http://{args.host}:{viewer.port}  (Ctrl-C to stop)", flush=True)
    try:
        while True:
            time.sleep(1.0)
            if link is not None:
                link.tick()
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()
        if link is not None:
            link.close()
    return 0

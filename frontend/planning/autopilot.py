"""The onboard autopilot: flies the front end's estimates to the operator's goals around obstacles.

Messages in, messages out, no I/O (the process around it is :mod:`frontend.planning.process`):

- ``on_state(FilterState, t_wall)`` (every published state): one control step. The estimate ``(p_NB, q_NB, v_B)``
  in the current node N, the reference from the planned path (below), and
  :class:`frontend.controller.Controller` give a :class:`~shared.messages.BodyRateCommand`;
  when the vehicle is within ``reach_radius_m`` of the current goal and slower than
  ``reach_speed_mps`` it also returns a :class:`~shared.messages.GoalReached`. No state, no
  command: when the front end stops, the vehicle's own failsafe takes over. Live (``t_wall``
  given, s of a monotonic clock) it starts commanding once the estimates flow steadily and the VO
  has made a node (``ready_s``, ``max_gap_s``); how late a command may be is the vehicle's
  judgement.
- ``on_goal(Goal)`` (``frame="node"``, from the front end, re-expressed by it at every node): the
  goal with the largest id is the current one (an operator's newer goal replaces an older one);
  once reached, the vehicle holds it.
- ``on_edge(Edge)``, ``on_keyframe(Keyframe)``: the chain of nodes and the local obstacle map
  (:class:`frontend.planning.obstacle_map.ObstacleMap`).
- ``plan_step()`` (the planner thread, every ``replan_period_s`` and at once for a new goal):
  brings the map to the current node, plans from the current estimate to the goal with
  :func:`frontend.planning.grid.plan_path` (clearance ``radius_m + margin_m``) and hands the path
  to the control step.

Frames: everything held (goals, the hold point, the path, the yaw reference) is in the current
node's frame; when a state arrives in node j+1 it is re-expressed with the edge j -> j+1,
``g' = Rz(psi)^T (g - p)``, ``yaw' = yaw - psi`` (shared/MODEL.md, "Goals"), exactly as the front
end re-expresses its goals, so the reference and the estimate never disagree about the frame.

Path following: the position reference is the point ``lead_m`` ahead of the estimate's projection
on the path, the velocity reference the path's direction times ``min(cruise, sqrt(2 a d))`` (``d``:
the length left, ``a = decel_mps2``), so the vehicle slows to a stop at the goal. The yaw reference
turns towards the direction of travel at ``yaw_rate_rps`` (the camera looks where the vehicle
goes, so the map sees obstacles before the vehicle gets there); while it is more than
``turn_first_rad`` away, the vehicle turns on the spot.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
from collections import Counter

import numpy as np

from shared.config import NonNeg, Pos, Section
from shared.geometry import quat_to_rot, yaw_of
from shared.messages import BodyRateCommand, Edge, FilterState, Goal, GoalReached, Keyframe
from shared.pose4 import reexpress, wrap
from frontend.controller import Controller, ControllerGains, Reference
from frontend.planning.grid import NoPath, Plan, plan_path
from frontend.planning.obstacle_map import ObstacleMap, reexpress_points

__all__ = ["AutopilotConfig", "Autopilot", "follow_reference"]

log = logging.getLogger("relnav.autopilot")


class AutopilotConfig(Section):
    """``relnav autopilot --config FILE`` (TOML). Metres, seconds, radians."""

    radius_m: Pos = 0.25  # vehicle radius: the simulator counts a collision when the centre comes closer
    margin_m: NonNeg = 0.1  # clearance the planner keeps beyond the radius
    grid_m: Pos = 0.1  # planning grid cell
    voxel_m: Pos = 0.1  # map voxel
    map_range_m: Pos = 5.0  # keyframe depth beyond this is not mapped
    map_keep_m: Pos = 12.0  # map points farther than this from the current node are forgotten
    cruise_mps: Pos = 0.4
    lead_m: Pos = 0.25
    decel_mps2: Pos = 0.3
    yaw_rate_rps: Pos = 0.5
    turn_first_rad: Pos = 0.5
    reach_radius_m: Pos = 0.1
    reach_speed_mps: Pos = 0.1
    replan_period_s: Pos = 0.5
    max_speed_z_mps: Pos = 0.3
    max_tilt_deg: Pos = 15.0
    # Live start-up (with arrival times): commands only after ready_s of states without a gap
    # longer than max_gap_s and at least one keyframe node (the VO runs). Whether they are fresh
    # enough to fly on is the vehicle's judgement (it takes them only when they are).
    ready_s: Pos = 3.0
    max_gap_s: Pos = 0.3

    # Controller gains (frontend.controller.ControllerGains), softer than the simulator's: this loop
    # runs through processes (sensors -> front end -> autopilot -> vehicle), 30-80 ms end to end,
    # and k_att = 5 1/s keeps about 50 deg of phase margin at 80 ms.
    kp_xy: Pos = 1.0
    kp_z: Pos = 1.5
    kv_xy: Pos = 2.0
    kv_z: Pos = 3.0
    k_att: Pos = 5.0
    k_yaw: Pos = 2.5

    def gains(self) -> ControllerGains:
        return ControllerGains(kp_xy=self.kp_xy, kp_z=self.kp_z, kv_xy=self.kv_xy, kv_z=self.kv_z, k_att=self.k_att,
                               k_yaw=self.k_yaw, max_speed_xy=self.cruise_mps + 0.15, max_speed_z=self.max_speed_z_mps,
                               max_tilt_deg=self.max_tilt_deg)


def follow_reference(path_N: np.ndarray, p_N: np.ndarray, cruise: float, lead: float, decel: float):
    """Path following (module docstring): ``(p_ref (3,), v_ref (3,), heading (rad) of travel at
    the projection, length left (m))`` for the estimate ``p_N`` on the polyline ``path_N`` (K, 3)."""
    P = np.asarray(path_N, float)
    p = np.asarray(p_N, float)
    if len(P) < 2:
        return P[-1].copy(), np.zeros(3), None, 0.0
    A, B = P[:-1], P[1:]
    D = B - A
    L = np.linalg.norm(D, axis=1)
    Ls = np.where(L > 1e-9, L, 1.0)
    s = np.clip(np.einsum("ij,ij->i", p - A, D) / Ls ** 2, 0.0, 1.0)
    C = A + s[:, None] * D
    k = int(np.argmin(np.linalg.norm(C - p, axis=1)))
    cum = np.concatenate([[0.0], np.cumsum(L)])
    s_p = cum[k] + s[k] * L[k]
    total = cum[-1]
    left = max(0.0, total - s_p)
    s_ref = min(s_p + lead, total)
    m = min(int(np.searchsorted(cum, s_ref, side="right")) - 1, len(L) - 1)
    u = D[m] / Ls[m]
    p_ref = A[m] + (s_ref - cum[m]) * u if L[m] > 1e-9 else B[m].copy()
    speed = min(cruise, math.sqrt(2.0 * decel * left))
    dk = D[k] if L[k] > 1e-9 else u
    heading = math.atan2(dk[1], dk[0]) if math.hypot(dk[0], dk[1]) > 1e-6 else None
    return p_ref, speed * u, heading, left


class Autopilot:
    """See the module docstring. Thread-safe: the control step and the planner share one lock.
    ``mu_over_m`` (1/s) and ``gravity`` (m/s^2) from the vehicle's airframe."""

    def __init__(self, cfg: AutopilotConfig | None = None, mu_over_m: float = 0.3, gravity: float = 9.80665):
        self.cfg = cfg or AutopilotConfig()
        c = self.cfg
        self.controller = Controller(c.gains(), mu_over_m=mu_over_m, gravity=gravity)
        self.map = ObstacleMap(voxel_m=c.voxel_m, max_range_m=c.map_range_m, keep_radius_m=c.map_keep_m)
        self.counts: Counter = Counter()
        self._lock = threading.Lock()
        self._map_in: list = []  # edges and keyframes for the planner thread's map
        self._keyframes_seen: set[int] = set()
        self.node: int | None = None
        self.edges: dict[int, Edge] = {}
        self.goals: dict[int, tuple[int, np.ndarray]] = {}  # id -> (node it is expressed in, position)
        self.reached: dict[int, GoalReached] = {}
        self.hold: np.ndarray | None = None  # (3,) in the current node
        self.yaw_ref: float | None = None
        self.path: np.ndarray | None = None  # (K, 3) in the current node
        self.path_goal: int | None = None
        self.last: FilterState | None = None
        self.last_plan: Plan | None = None
        self.plan_errors: list[str] = []
        self._plan_now = threading.Event()
        self._seq = 0
        self.engaged_at: float | None = None  # state time when it took control
        self._arrivals: collections.deque = collections.deque()  # arrival times (monotonic s) at start-up

    # ------------------------------------------------------------------ inputs
    def on_edge(self, e: Edge) -> None:
        with self._lock:
            self.edges[int(e.to_node)] = e
            self._map_in.append(e)

    def on_keyframe(self, kf: Keyframe) -> None:
        with self._lock:
            if kf.node in self._keyframes_seen:  # re-sent (the back end had not acknowledged it)
                return
            self._keyframes_seen.add(int(kf.node))
            self._map_in.append(kf)
        self._plan_now.set()

    def on_goal(self, g: Goal) -> None:
        if g.frame != "node":
            self.counts["goal_not_in_node_frame"] += 1
            return
        with self._lock:
            new = g.goal_id not in self.goals
            self.goals[g.goal_id] = (int(g.node), np.asarray(g.position, float))
        if new:
            self.counts["goals"] += 1
            self._plan_now.set()

    @property
    def current_goal(self) -> int | None:
        return max(self.goals) if self.goals else None

    def _goal_now(self, gid: int) -> np.ndarray | None:
        """Goal ``gid`` in the current node (None while it is in a later node or an edge is missing)."""
        n, p = self.goals[gid]
        if self.node is None or n > self.node:
            return None
        yaw = 0.0
        for j in range(n + 1, self.node + 1):
            e = self.edges.get(j)
            if e is None:
                return None
            p, yaw = reexpress(p, yaw, e.translation, e.yaw)
        return p

    def _reanchor(self, node: int) -> bool:
        """Move everything held to ``node`` through the edges (False: an edge is still missing)."""
        if any(j not in self.edges for j in range(self.node + 1, node + 1)):
            return False
        for j in range(self.node + 1, node + 1):
            e = self.edges[j]
            if self.hold is not None:
                self.hold = reexpress_points(self.hold, e.translation, e.yaw)[0]
            if self.path is not None:
                self.path = reexpress_points(self.path, e.translation, e.yaw)
            if self.yaw_ref is not None:
                self.yaw_ref -= e.yaw
        self.node = node
        return True

    # ------------------------------------------------------------------ control
    def _ready(self, s: FilterState, t_wall: float | None) -> bool:
        """Live start-up (module docstring): may the state ``s`` that arrived at ``t_wall`` be used?"""
        if t_wall is None or self.engaged_at is not None:
            return True
        c = self.cfg
        q = self._arrivals
        if q and t_wall - q[-1] > c.max_gap_s:
            q.clear()  # a stall: start counting again
        q.append(t_wall)
        while q and q[0] < t_wall - c.ready_s - 0.1:
            q.popleft()
        if q[-1] - q[0] >= c.ready_s and s.node >= 1:
            self.engaged_at = float(s.t)
            log.warning("commanding from t = %.2f s (the estimates flow, the VO runs)", s.t)
            return True
        self.counts["not_ready_yet"] += 1
        return False

    def on_state(self, s: FilterState, t_wall: float | None = None) -> tuple[BodyRateCommand | None,
                                                                               GoalReached | None]:
        """One control step on the estimate ``s`` (module docstring); ``t_wall``: when it arrived
        (s, monotonic; None: use every state at once, offline)."""
        c = self.cfg
        reached = None
        with self._lock:
            if not self._ready(s, t_wall):
                return None, None
            if self.node is None:
                self.node = int(s.node)
            if s.node < self.node:
                self.counts["state_from_an_old_node"] += 1
                return None, None
            if s.node > self.node and not self._reanchor(int(s.node)):
                self.counts["state_waits_for_its_edge"] += 1
                return None, None
            p = np.asarray(s.p_NB, float)
            q = np.asarray(s.q_NB_xyzw, float)
            v_B = np.asarray(s.v_B, float)
            yaw = yaw_of(quat_to_rot(q))
            dt = 0.0 if self.last is None else min(max(s.t - self.last.t, 0.0), 0.1)
            self.last = s
            if self.hold is None:
                self.hold = p.copy()
            if self.yaw_ref is None:
                self.yaw_ref = yaw
            gid = self.current_goal
            target_yaw = None
            p_ref, v_ref = self.hold, np.zeros(3)
            if gid is not None and gid not in self.reached:
                g = self._goal_now(gid)
                speed = float(np.linalg.norm(v_B))
                if g is not None and np.linalg.norm(p - g) < c.reach_radius_m and speed < c.reach_speed_mps:
                    reached = GoalReached(goal_id=gid, t=float(s.t), node=int(self.node), position=p.tolist(),
                                          distance=float(np.linalg.norm(p - g)))
                    self.reached[gid] = reached
                    self.hold, self.path, p_ref = g.copy(), None, g
                elif g is not None and self.path is not None and self.path_goal == gid:
                    pr, vr, heading, left = follow_reference(self.path, p, c.cruise_mps, c.lead_m, c.decel_mps2)
                    if heading is not None and left > 0.3:
                        target_yaw = self.yaw_ref + wrap(heading - self.yaw_ref)
                    if target_yaw is not None and abs(wrap(target_yaw - yaw)) > c.turn_first_rad:
                        p_ref, v_ref = self.hold, np.zeros(3)  # turn on the spot first
                    else:
                        p_ref, v_ref = pr, vr
                        self.hold = pr.copy()
            yaw_rate = 0.0
            if target_yaw is not None and dt > 0:
                step = float(np.clip(target_yaw - self.yaw_ref, -c.yaw_rate_rps * dt, c.yaw_rate_rps * dt))
                self.yaw_ref += step
                yaw_rate = step / dt
            ref = Reference(np.asarray(p_ref, float), np.asarray(v_ref, float), np.zeros(3), float(self.yaw_ref),
                            yaw_rate)
            cmd = self.controller.command(s.t, p, q, v_B, ref)
            self._seq += 1
            self.counts["commands"] += 1
            return (BodyRateCommand(t=float(s.t), omega_B=cmd.omega_B.tolist(), thrust=float(cmd.thrust),
                                    seq=self._seq), reached)

    # ------------------------------------------------------------------ planning
    def wait_for_work(self, timeout: float) -> None:
        """Block until a new goal or keyframe arrives or ``timeout`` s pass (the planner thread)."""
        self._plan_now.wait(timeout)
        self._plan_now.clear()

    def plan_step(self) -> Plan | None:
        """Update the map and re-plan to the current goal (module docstring); returns the plan made
        (None: nothing to plan, or no path; the reason is counted and kept in ``plan_errors``)."""
        c = self.cfg
        with self._lock:
            items, self._map_in = self._map_in, []
        for m in items:  # the map belongs to this thread
            (self.map.add_edge if isinstance(m, Edge) else self.map.add_keyframe)(m)
        with self._lock:
            node = self.node
            gid = self.current_goal
            if node is None or self.last is None or gid is None or gid in self.reached:
                return None
            goal = self._goal_now(gid)
            start = np.asarray(self.last.p_NB, float)
        if goal is None or not self.map.advance(node):
            self.counts["plan_waits_for_an_edge"] += 1
            return None
        try:
            plan = plan_path(self.map.points_N, start, goal, c.radius_m + c.margin_m, res=c.grid_m, node=node)
        except NoPath as e:
            self.counts["no_path"] += 1
            if not self.plan_errors or self.plan_errors[-1] != str(e):
                self.plan_errors.append(str(e))
                log.warning("goal %d: %s", gid, e)
            return None
        with self._lock:
            pts = plan.points_N
            for j in range(plan.node + 1, (self.node or 0) + 1):  # the vehicle moved on meanwhile
                e = self.edges[j]
                pts = reexpress_points(pts, e.translation, e.yaw)
            if self.current_goal == gid and gid not in self.reached:
                self.path, self.path_goal = pts, gid
        self.last_plan = plan
        self.counts["plans"] += 1
        return plan

"""Closed-loop simulated flight on the estimates (the paper's Table II experiment): ``relnav fly``.

The vehicle starts hovering ``hover_altitude`` above the take-off point of the ``hover`` scenario
(:func:`tools.sim.scenarios.build_plan` with ``takeoff = false``). One goal, "hold this point",
is given ONCE to the front end in node-0 coordinates (``Goal(frame="node", node=0)``); from then
on the controller (:class:`tools.sim.controller.Controller`, which works in any gravity-aligned
NED-like frame) flies on the front end's current estimate ``(p_NB, q_NB, v_B)`` (the
:class:`~shared.messages.FilterState` it emits at every IMU sample) towards its current-node goal
(:meth:`frontend.frontend.FrontEnd.goals`, re-expressed by the front end at every new node).

Loop (all deterministic, one thread):

- physics: RK4 at 1 kHz (:func:`tools.sim.vehicle.integrate`), control at 200 Hz, zero-order hold;
- sensors, generated online from the true state as soon as the physics has reached their time:
  IMU (noise and bias random walks pre-drawn for the whole flight by
  :func:`tools.sim.sensors.simulate_imu` on a motionless zero trajectory: they do not depend on the
  motion), sonar (``World.raycast`` along body z, the noise / outlier / dropout model of
  :func:`tools.sim.sensors.simulate_sonar` with its draws pre-drawn in its order), RGB-D frames
  (:meth:`tools.sim.render.Renderer.render_sensor` at the camera rate);
- the front end (:class:`frontend.frontend.FrontEnd`, inline VO released ``vo_delay_s`` after its
  image) gets every message in arrival order before each control step.

Metrics (:func:`metrics`) are those of :mod:`tools.evaluate` (relative position, quaternion,
roll/pitch, body velocity, chained global position against the true node frames), in the layout
of the paper's Table II beside its numbers, plus the hover hold error: distance of the TRUE
position from the true goal point.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING
from pathlib import Path

import msgspec
import numpy as np

from shared.config import VehicleConfig
from shared.messages import Edge, FilterState, Goal, ImuSample, RgbdFrame, SonarSample

if TYPE_CHECKING:
    from tools.replay import RunOutput

__all__ = ["PAPER_TABLE_II", "TABLE_II_ROWS", "ClosedLoopResult", "fly_closed_loop", "metrics", "table_md",
           "plot_hold", "add_arguments", "main"]

#: Leishman & McLain, Table II (hover with the estimates in the control loop, RMS).
PAPER_TABLE_II = {
    "relative position f/r/d (m)": [0.019, 0.037, 0.092],
    "quaternion x/y/z/w": [0.006, 0.009, 0.041, 0.017],
    "body velocity u/v/w (m/s)": [0.071, 0.061, 0.051],
    "global position n/e/d (m)": [0.154, 0.099, 0.049],
}
#: (row label, key in ``metrics()["rms"]``, component)
TABLE_II_ROWS = [
    ("relative position f (m)", "relative position f/r/d (m)", 0),
    ("relative position r (m)", "relative position f/r/d (m)", 1),
    ("relative position d (m)", "relative position f/r/d (m)", 2),
    ("quaternion x", "quaternion x/y/z/w", 0),
    ("quaternion y", "quaternion x/y/z/w", 1),
    ("quaternion z", "quaternion x/y/z/w", 2),
    ("quaternion w", "quaternion x/y/z/w", 3),
    ("roll (rad)", "roll/pitch/yaw (rad)", 0),
    ("pitch (rad)", "roll/pitch/yaw (rad)", 1),
    ("body velocity u (m/s)", "body velocity u/v/w (m/s)", 0),
    ("body velocity v (m/s)", "body velocity u/v/w (m/s)", 1),
    ("body velocity w (m/s)", "body velocity u/v/w (m/s)", 2),
    ("global position n (m)", "global position n/e/d (m)", 0),
    ("global position e (m)", "global position n/e/d (m)", 1),
    ("global position d (m)", "global position n/e/d (m)", 2),
]
GOAL_ID = 1
PHYSICS_HZ = 1000.0
CONTROL_HZ = 200.0


@dataclass
class ClosedLoopResult:
    """One closed-loop flight. Per IMU sample (K rows, time ``t`` s): the truth (W NED, B FRD),
    the estimate the controller used (current node N), the node id and the goal in N."""

    t: np.ndarray  # (K,) s
    p_W: np.ndarray  # (K, 3) true position, m
    q_WB_xyzw: np.ndarray  # (K, 4) true attitude
    v_B: np.ndarray  # (K, 3) true body velocity, m/s
    p_NB_est: np.ndarray  # (K, 3) estimated position in the current node, m
    q_NB_est: np.ndarray  # (K, 4)
    v_B_est: np.ndarray  # (K, 3) m/s
    node: np.ndarray  # (K,) current node id
    goal_N: np.ndarray  # (K, 3) the front end's goal in the current node, m
    goal_yaw: np.ndarray  # (K,) rad, relative to the current node
    goal_W: np.ndarray  # (3,) the true goal point in W
    run: "RunOutput"  # the FilterStates the front end emitted (tools.evaluate)
    truth: dict  # truth table at 1 kHz: t, p_W, q_WB_xyzw, v_B, b_g, b_a (tools.evaluate's layout)
    vehicle: VehicleConfig
    feed: str = "estimate"
    takeoff: bool = False
    frames: int = 0
    timings_s: dict = field(default_factory=dict)
    counts: dict = field(default_factory=dict)

    def hold_distance(self) -> np.ndarray:
        """(K,) distance of the true position from the true goal point, m."""
        return np.linalg.norm(self.p_W - self.goal_W[None, :], axis=1)


# --------------------------------------------------------------------------------------------
# Sensors, online
# --------------------------------------------------------------------------------------------
def _predrawn_imu(vehicle: VehicleConfig, duration_s: float, rng: np.random.Generator):
    """Noise + bias of every IMU sample of the flight: :func:`tools.sim.sensors.simulate_imu` on a
    motionless trajectory with zero rates and zero specific force, so ``gyro = b_g + n_g`` and
    ``accel = b_a + n_a`` (same draws and order as for the real motion)."""
    from tools.sim.sensors import simulate_imu
    from tools.sim.vehicle import Trajectory

    z = np.zeros((2, 3))
    still = Trajectory(t=np.array([0.0, float(duration_s)]), p_W=z.copy(),
                       q_WB_xyzw=np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)), v_B=z.copy(), omega_B=z.copy(), a_B=z.copy())
    return simulate_imu(still, vehicle.imu, rng)


def _predrawn_sonar(vehicle: VehicleConfig, duration_s: float, rng: np.random.Generator) -> dict:
    """The random draws of :func:`tools.sim.sensors.simulate_sonar` for every sample, in its order
    (:func:`tools.sim.sensors.draw_sonar_errors`), with the sample times ``t``."""
    from tools.sim.sensors import draw_sonar_errors, sample_times

    t = sample_times(vehicle.sonar.rate_hz, duration_s)
    return {"t": t, **draw_sonar_errors(t.size, vehicle.sonar, rng)}


def _truth_at(X: np.ndarray, t: float, params):
    """The true state at ``t`` (s) from the physics rows ``X`` (k / 1 kHz, filled up to ``t``): a 1-row
    :class:`tools.sim.vehicle.Trajectory` (linear interpolation, slerp)."""
    from tools.sim.vehicle import Trajectory, specific_force_B

    k = int(math.floor(t * PHYSICS_HZ + 1e-9))
    rows = X[[k, k]] if abs(t * PHYSICS_HZ - k) < 1e-6 else X[k:k + 2]  # on a row: only that row (the next
    # one may not be integrated yet)
    tr = Trajectory(t=np.array([k, k + 1], float) / PHYSICS_HZ, p_W=rows[:, 0:3], q_WB_xyzw=rows[:, 3:7],
                    v_B=rows[:, 7:10], omega_B=rows[:, 10:13],
                    a_B=specific_force_B(rows[:, 7:10], rows[:, 13], params.mu_over_m))
    return tr.sample([t])


# --------------------------------------------------------------------------------------------
# The flight
# --------------------------------------------------------------------------------------------
def _setup(duration_s, seed, hover_altitude, width, height, vehicle, takeoff):
    from tools.sim.scenarios import build_plan
    from tools.sim.simulate import prepare

    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise ValueError(f"duration_s must be positive, got {duration_s}")
    sc, veh = prepare("hover", duration_s=duration_s, seed=seed, width=width, height=height)
    try:
        sc = msgspec.structs.replace(sc, takeoff=bool(takeoff), altitude_m=float(hover_altitude))
    except msgspec.ValidationError as e:
        raise ValueError(f"hover_altitude: {e}") from None
    if vehicle is not None:
        if (vehicle.camera.width, vehicle.camera.height) != (veh.camera.width, veh.camera.height):
            raise ValueError(f"width x height {width} x {height} differs from the given vehicle's camera "
                             f"{vehicle.camera.width} x {vehicle.camera.height}; set the size in the vehicle config")
        veh = vehicle
    _, x0 = build_plan(sc, seed)
    return sc, veh, x0


class _Flight:
    """One closed-loop flight, step by step: :meth:`deliver` hands the front end every sensor
    message that has arrived by a time, :meth:`control` computes and integrates one control period,
    :meth:`result` collects the records. See :func:`fly_closed_loop`."""

    def __init__(self, duration_s, seed, hover_altitude, width, height, vehicle, feed, position_bias_N,
                 vo_delay_s, frontend_cfg, takeoff):
        from frontend.config import FrontendConfig
        from frontend.frontend import FrontEnd
        from shared.geometry import se3_inv
        from tools.replay import start_pose
        from tools.sim.controller import Controller
        from tools.sim.render import Renderer
        from tools.sim.sensors import sample_times
        from tools.sim.simulate import WORLD_SEED
        from tools.sim.vehicle import DynamicsParams
        from tools.sim.world import build_world

        if feed not in ("estimate", "truth"):
            raise ValueError(f"feed must be 'estimate' or 'truth', got {feed!r}")
        self.feed = feed
        self.bias = np.asarray(position_bias_N, float).reshape(3)
        self.t_start = time.perf_counter()
        self.sc, veh, x0 = _setup(duration_s, seed, hover_altitude, width, height, vehicle, takeoff)
        self.veh = veh
        self.takeoff = bool(takeoff)
        self.params = DynamicsParams.from_airframe(veh.airframe)
        x0[13] = self.params.gravity
        self.controller = Controller(mu_over_m=veh.airframe.mu_over_m, gravity=veh.airframe.gravity)
        self.world = build_world(self.sc.layout, seed=WORLD_SEED)
        self.renderer = Renderer(self.world, veh.camera, nthreads=1)
        ss_imu, ss_sonar, _ss_mocap, ss_cam = np.random.SeedSequence(int(seed)).spawn(4)
        self.imu = _predrawn_imu(veh, duration_s, np.random.default_rng(ss_imu))
        self.son = _predrawn_sonar(veh, duration_s, np.random.default_rng(ss_sonar))
        self.rng_cam = np.random.default_rng(ss_cam)
        t_cam = sample_times(veh.camera.rate_hz, duration_s)
        self.n_sub = int(round(PHYSICS_HZ / CONTROL_HZ))
        self.K_phys = int(math.floor(duration_s * PHYSICS_HZ + 1e-9))
        self.X = np.empty((self.K_phys + 1, 14))
        self.X[0] = x0
        self.dt = 1.0 / PHYSICS_HZ

        # the true start (node 0) and the true goal, hover_altitude above the take-off point
        p0 = self.X[0, 0:3]
        self.goal_W = np.array([p0[0], p0[1], -float(hover_altitude)])
        truth0 = {"t": np.array([0.0, self.dt]), "p_W": self.X[[0, 0], 0:3], "q_WB_xyzw": self.X[[0, 0], 3:7]}
        self.T_WN0 = start_pose(truth0, 0.0)
        self.goal_N0 = (se3_inv(self.T_WN0) @ np.r_[self.goal_W, 1.0])[:3]
        self.yaw_W0 = math.atan2(self.T_WN0[1, 0], self.T_WN0[0, 0])

        cfg = msgspec.structs.replace(frontend_cfg or FrontendConfig(), vo_delay_s=float(vo_delay_s))
        from frontend.mekf.recorder import FilterRecorder

        self.recorder = FilterRecorder()  # every node (the front end itself keeps only the recent ones)
        self.fe = FrontEnd(veh, cfg, threaded=False, keyframe_images=False, T_WN0=self.T_WN0, recorder=self.recorder)
        self.edges: list = []
        self.states: list = []  # the FilterState emitted at every IMU sample: what the controller flew on
        self.rec: dict[str, list] = {k: [] for k in ("t", "p", "q", "v", "pe", "qe", "ve", "node", "gN", "gy")}
        self.est: dict = {"p": None}
        self.goal_sent = False
        lat = (veh.imu.latency_s, veh.sonar.latency_s, max(veh.camera.latency_s, veh.camera.exposure_s))
        # per stream (IMU, sonar, camera): the sample times and the arrival latency
        self.streams = [(self.imu.t, lat[0]), (self.son["t"], lat[1]), (t_cam, lat[2])]
        self.next = [0, 0, 0]  # next sample of each stream
        self.timings = {"render": 0.0, "frontend": 0.0, "control+physics": 0.0}
        self.frames = 0
        self.u = np.empty(4)

    # ------------------------------------------------------------------ sensors
    def _take(self, out) -> None:
        for o in out:
            if isinstance(o, Edge):
                self.edges.append(o)
            elif isinstance(o, FilterState):
                self.est.update(p=np.asarray(o.p_NB), q=np.asarray(o.q_NB_xyzw), v=np.asarray(o.v_B), msg=o)

    def _handle(self, msg) -> None:
        ta = time.perf_counter()
        self._take(self.fe.handle(msg))
        self.timings["frontend"] += time.perf_counter() - ta

    def _next_arrival(self, now: float) -> int | None:
        """The stream whose next sample arrived first by ``now`` (IMU first on ties), or None."""
        best = None
        for s, (times, lat) in enumerate(self.streams):
            i = self.next[s]
            if i < times.size:
                ta = times[i] + lat
                if ta <= now + 1e-9 and (best is None or ta < best[0] - 1e-12):
                    best = (ta, s)
        return None if best is None else best[1]

    def deliver(self, now: float) -> None:
        """Every sensor message that has arrived by ``now`` (s), in arrival order."""
        while (s := self._next_arrival(now)) is not None:
            i = self.next[s]
            self.next[s] += 1
            t = float(self.streams[s][0][i])
            (self._imu_sample, self._sonar_sample, self._camera_frame)[s](i, t)

    def _imu_sample(self, i: int, t: float) -> None:
        tr = _truth_at(self.X, t, self.params)
        gyro, accel = tr.omega_B[0] + self.imu.gyro[i], tr.a_B[0] + self.imu.accel[i]
        self._handle(ImuSample(t=t, gyro=gyro.tolist(), accel=accel.tolist()))
        if not self.goal_sent and self.fe.initialised:  # once, in node-0 coordinates
            self._handle(Goal(goal_id=GOAL_ID, frame="node", node=0, position=self.goal_N0.tolist()))
            self.goal_sent = True
        g = self.fe.goals().get(GOAL_ID)
        for key, val in (("t", t), ("p", tr.p_W[0]), ("q", tr.q_WB_xyzw[0]), ("v", tr.v_B[0]),
                         ("pe", self.est["p"]), ("qe", self.est["q"]), ("ve", self.est["v"]),
                         ("node", self.est["msg"].node), ("gN", g[0] if g is not None else np.full(3, np.nan)),
                         ("gy", g[1] if g is not None else np.nan)):
            self.rec[key].append(val)
        self.states.append(self.est["msg"])

    def _sonar_sample(self, i: int, t: float) -> None:
        from tools.sim.sensors import sonar_ranges

        tr = _truth_at(self.X, t, self.params)
        hit = self.world.raycast(tr.p_W.copy(), tr.R_WB[0][:, 2][None].copy())
        r = float(sonar_ranges(np.asarray(hit[0]).reshape(-1)[:1], self.son, self.veh.sonar, slice(i, i + 1))[0])
        if math.isfinite(r):  # drivers do not send out-of-range readings
            self._handle(SonarSample(t=t, range=r))

    def _camera_frame(self, i: int, t: float) -> None:
        ta = time.perf_counter()
        T_BC, exposure = self.veh.camera.T_BC, self.veh.camera.exposure_s
        T_WC = _truth_at(self.X, t, self.params).pose(0) @ T_BC
        T_WC_end = None
        if exposure > 0:
            T_WC_end = _truth_at(self.X, min(t + exposure, self.K_phys * self.dt), self.params).pose(0) @ T_BC
        rgb, depth = self.renderer.render_sensor(T_WC, self.rng_cam, T_WC_end=T_WC_end)
        self.timings["render"] += time.perf_counter() - ta
        self._handle(RgbdFrame.from_arrays(t, rgb, depth, seq=i))
        self.frames += 1

    # ------------------------------------------------------------------ control
    def control(self, k0: int) -> None:
        """One control period from physics row ``k0``: the command on the estimate (or the truth),
        held while the physics integrates ``n_sub`` rows."""
        from tools.sim.controller import Reference
        from tools.sim.vehicle import integrate

        ta = time.perf_counter()
        tc, x, u, est = k0 * self.dt, self.X[k0], self.u, self.est
        if est["p"] is None:  # no estimate yet (IMU latency): hover thrust, level
            cmd = None
            u[0:3], u[3] = 0.0, self.params.gravity
        elif self.feed == "truth":
            cmd = self.controller.command(tc, x[0:3], x[3:7], x[7:10], Reference.hold(self.goal_W, self.yaw_W0))
        else:
            g = self.fe.goals().get(GOAL_ID)
            target = Reference.hold(g[0], g[1]) if g is not None else Reference.hold(est["p"])
            cmd = self.controller.command(tc, est["p"] + self.bias, est["q"], est["v"], target)
        if cmd is not None:
            u[0:3] = cmd.omega_B
            u[3] = cmd.thrust
        n = min(self.n_sub, self.K_phys - k0)
        self.X[k0 + 1:k0 + 1 + n] = integrate(x, u, self.params, self.dt, n)
        self.timings["control+physics"] += time.perf_counter() - ta
        if not np.all(np.isfinite(self.X[k0 + n])):
            raise FloatingPointError(f"the closed-loop flight diverged at t = {tc:.3f} s")

    def finish(self) -> None:
        """The sensor messages of the last instant, then the front end's last outputs."""
        self.deliver(self.K_phys * self.dt)
        self._take(self.fe.finish())

    # ------------------------------------------------------------------ records
    def result(self) -> ClosedLoopResult:
        from frontend.mekf.recorder import FilterRecord
        from tools.replay import collect_output

        fe, states, imu = self.fe, self.states, self.imu
        counts = fe.all_counts()
        record = FilterRecord(t=np.array([o.t for o in states]), node=np.array([o.node for o in states], np.int64),
                              x=np.array([[*o.p_NB, *o.q_NB_xyzw, *o.v_B, *o.b_g, *o.b_a] for o in states]),
                              P=np.array([o.matrix() for o in states]), nodes=self.recorder.arrays().nodes)
        run = collect_output(record, fe.mekf, self.edges, self.T_WN0, counts, fe.cfg, "real",
                             int(counts.get("vo.ok", 0)))
        t_phys = np.arange(self.K_phys + 1) / PHYSICS_HZ
        X = self.X
        truth = {"t": t_phys, "p_W": X[:, 0:3].copy(), "q_WB_xyzw": X[:, 3:7].copy(), "v_B": X[:, 7:10].copy(),
                 "b_g": np.column_stack([np.interp(t_phys, imu.t, imu.b_g[:, c]) for c in range(3)]),
                 "b_a": np.column_stack([np.interp(t_phys, imu.t, imu.b_a[:, c]) for c in range(3)])}
        A = {k: np.asarray(v, float) for k, v in self.rec.items()}
        return ClosedLoopResult(
            t=A["t"], p_W=A["p"], q_WB_xyzw=A["q"], v_B=A["v"], p_NB_est=A["pe"], q_NB_est=A["qe"], v_B_est=A["ve"],
            node=A["node"].astype(np.int64), goal_N=A["gN"], goal_yaw=A["gy"], goal_W=self.goal_W, run=run,
            truth=truth, vehicle=self.veh, feed=self.feed, takeoff=self.takeoff, frames=self.frames, counts=counts,
            timings_s={**self.timings, "total": time.perf_counter() - self.t_start})


def fly_closed_loop(duration_s: float = 30.0, seed: int = 0, hover_altitude: float = 1.0, width: int = 640,
                    height: int = 480, vehicle: VehicleConfig | None = None, progress: bool = True, *,
                    feed: str = "estimate", position_bias_N=(0.0, 0.0, 0.0), vo_delay_s: float = 0.1,
                    frontend_cfg=None, takeoff: bool = False) -> ClosedLoopResult:
    """Hover on the estimates for ``duration_s`` (see the module docstring); deterministic.

    ``vehicle``: sensors and airframe (default: the defaults at ``width`` x ``height``, intrinsics
    scaled to keep the field of view; a given vehicle must have that camera size).
    ``hover_altitude``: m above the floor (0.5-2.5). ``feed="estimate"`` (the experiment) or
    ``"truth"`` (the controller on the true W state and the true goal, for comparison; the front end
    still runs). ``position_bias_N`` (3,) m: added to the estimated position the controller sees
    (a deliberately biased estimate: the vehicle then holds ``goal - bias``). Seeds: IMU, sonar and
    camera streams spawned from ``numpy.random.SeedSequence(seed)`` as in ``relnav simulate``.
    ``takeoff=True``: start at rest on the landing gear (0.15 m above the floor) instead of
    hovering at the goal; the goal is the same point, so the loop climbs to it on the estimates.

    Recipe: every control period (200 Hz), (1) hand the front end every sensor message that has
    arrived, (2) command on its estimate and integrate the physics (1 kHz); at the end (3) the last
    messages and (4) the records."""
    fl = _Flight(duration_s, seed, hover_altitude, width, height, vehicle, feed, position_bias_N, vo_delay_s,
                 frontend_cfg, takeoff)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=round(duration_s, 1), unit="s", desc="relnav fly", leave=False, file=sys.stderr)
    last_bar = 0.0
    for k0 in range(0, fl.K_phys, fl.n_sub):
        tc = k0 * fl.dt
        fl.deliver(tc)
        fl.control(k0)
        if bar is not None and tc - last_bar >= 0.5:
            bar.update(round(tc - last_bar, 1))
            last_bar = tc
    fl.finish()
    if bar is not None:
        bar.close()
    return fl.result()


# --------------------------------------------------------------------------------------------
# Metrics and report
# --------------------------------------------------------------------------------------------
def metrics(res: ClosedLoopResult, settle_s: float = 1.0) -> dict:
    """RMS estimate errors (:func:`tools.evaluate.errors`: truth - estimate at every IMU sample,
    true node frames, chained global position) from ``settle_s`` on, the paper's Table II, and the
    hover hold error of the true position from the true goal (RMS, max, m)."""
    from tools.replay import vo_statistics
    from tools.evaluate import errors, rms_table

    err = errors(res.run, res.truth)
    sel = res.run.t >= res.run.t[0] + settle_s
    table = rms_table(err, sel)

    d = res.hold_distance()
    hs = res.t >= res.t[0] + settle_s
    return {
        "duration_s": float(res.t[-1] - res.t[0]), "settle_s": float(settle_s), "feed": res.feed,
        "takeoff": res.takeoff,
        "camera": [res.vehicle.camera.width, res.vehicle.camera.height], "frames": int(res.frames),
        "nodes": int(res.run.node_id.size - 1), "vo_results": int(res.run.n_vo),
        "rms": {k: table[k] for k in ("relative position f/r/d (m)", "quaternion x/y/z/w", "roll/pitch/yaw (rad)",
                                      "body velocity u/v/w (m/s)", "global position n/e/d (m)")},
        "paper_table_II": PAPER_TABLE_II,
        "hold": {"rms_m": float(np.sqrt(np.mean(d[hs] ** 2))), "max_m": float(d[hs].max()),
                 "rms_n/e/d_m": np.sqrt(np.mean((res.p_W[hs] - res.goal_W) ** 2, axis=0)).tolist(),
                 "goal_W": res.goal_W.tolist()},
        "vo": vo_statistics(res.counts, res.frames, int(res.run.node_id.size - 1)),
        "counts": res.counts,
        "timings_s": res.timings_s,
    }


def table_md(m: dict) -> str:
    """The RMS table in the layout of the paper's Table II beside its numbers, and the hold error."""
    what = "take-off and hover" if m.get("takeoff") else "hover"
    lines = [f"| RMS error ({m['duration_s']:.0f} s {what} on {m['feed']}, {m['camera'][0]} x {m['camera'][1]}, "
             f"from t = {m['settle_s']:g} s) "
             "| relnav (simulated) | paper, Table II |", "|---|---|---|"]
    for label, key, c in TABLE_II_ROWS:
        paper = PAPER_TABLE_II.get(key)
        p = f"{paper[c]:.3f}" if paper is not None else "-"
        lines.append(f"| {label} | {m['rms'][key][c]:.4f} | {p} |")
    h = m["hold"]
    lines.append(f"| hold: true position - goal, RMS / max (m) | {h['rms_m']:.4f} / {h['max_m']:.4f} | - |")
    lines.append("")
    v = m["vo"]
    lines.append(f"{m['nodes']} new nodes, {v['estimates']} VO estimates from {m['frames']} frames "
                 f"({v['accepted']} updates applied, {v['gated']} gated), {m['timings_s']['total']:.1f} s wall time")
    return "\n".join(lines)


def plot_hold(res: ClosedLoopResult, path) -> None:
    """True position n/e/d against the true goal over time, and the hold distance (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    for c, name in enumerate("ned"):
        ax[c].plot(res.t, res.p_W[:, c], label="true")
        ax[c].axhline(res.goal_W[c], color="k", ls="--", lw=1, label="goal")
        ax[c].set_ylabel(f"{name} (m)")
    ax[0].legend(loc="upper right")
    ax[3].plot(res.t, res.hold_distance() * 100.0)
    ax[3].set_ylabel("|p - goal| (cm)")
    ax[3].set_xlabel("t (s)")
    fig.suptitle(f"hover on the estimates ({res.feed} in the loop)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=30.0, metavar="S", help="flight time (s, default 30)")
    parser.add_argument("--seed", type=int, default=0, metavar="N", help="sensor noise seed (default 0)")
    parser.add_argument("--width", type=int, default=640, metavar="W", help="image width (default 640)")
    parser.add_argument("--height", type=int, default=480, metavar="H", help="image height (default 480)")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="output directory for metrics.json and hold.png (default runs/fly-seedN); new or empty")
    parser.add_argument("--force", action="store_true", help="replace a non-empty --out (as a whole, at the end)")
    parser.add_argument("--takeoff", action="store_true",
                        help="start on the floor (0.15 m) and climb to the goal instead of starting at it")
    parser.add_argument("--settle", type=float, default=None, metavar="S",
                        help="metrics from this time on (s; default 1, or 5 with --takeoff)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    from shared.config import ConfigError
    from tools.outputs import OutputError, check_out_dir, staged_out_dir

    def error(msg) -> int:
        print(f"relnav fly: error: {msg}", file=sys.stderr)
        return 2

    if not 0 < args.duration <= 3600:
        return error(f"--duration must be in (0, 3600] s, got {args.duration}")
    if args.settle is not None and not 0 <= args.settle < args.duration:
        return error(f"--settle must be in [0, --duration), got {args.settle}")
    if args.seed < 0:
        return error(f"--seed must be >= 0, got {args.seed}")
    for name in ("width", "height"):
        if not 16 <= getattr(args, name) <= 4096:
            return error(f"--{name} must be in [16, 4096] pixels, got {getattr(args, name)}")
    out = Path(args.out if args.out is not None else f"runs/fly-seed{args.seed}")
    force = getattr(args, "force", False)
    try:
        check_out_dir(out, force)  # before the flight, not after it
        res = fly_closed_loop(args.duration, args.seed, width=args.width, height=args.height,
                              progress=not args.no_progress, takeoff=args.takeoff)
        m = metrics(res, settle_s=args.settle if args.settle is not None else (5.0 if args.takeoff else 1.0))
        print(table_md(m))
        with staged_out_dir(out, force) as stage:
            (stage / "metrics.json").write_text(json.dumps(m, indent=2))
            plot_hold(res, stage / "hold.png")
    except (ValueError, ConfigError, OutputError, OSError) as e:
        return error(e)
    print(f"metrics: {(out / 'metrics.json').absolute()}")
    print(f"plot: {(out / 'hold.png').absolute()}")
    return 0

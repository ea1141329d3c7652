"""The simulator as a live vehicle: ``relnav vehicle [--scenario NAME] --out DIR [--listen EP]``.

It runs in real time (the simulation clock is the process's wall clock since it started) and
behaves like a real vehicle's drivers and flight controller:

- **in**: ``vehicle/command`` (:class:`~shared.messages.BodyRateCommand`: body rates and specific
  thrust, what :class:`frontend.controller.Controller` produces), held until the next one
  (zero-order hold) and applied at the next 200 Hz control tick after it arrives;
- **out**: ``vehicle/imu`` (:class:`~shared.messages.ImuSample` at ``imu.rate_hz``),
  ``vehicle/sonar`` (:class:`~shared.messages.SonarSample` at ``sonar.rate_hz``, no-return readings
  not sent), ``vehicle/rgbd`` (:class:`~shared.messages.RgbdFrame` colour + depth at
  ``camera.rate_hz``), ``vehicle/camera_info`` (:class:`~shared.messages.CameraInfo`, 1 Hz) and
  ``vehicle/status`` (:class:`~shared.messages.VehicleStatus`, 2 Hz): the messages, models and
  rates of ``relnav simulate`` (:mod:`tools.sim.sensors`, :mod:`tools.sim.render`), generated
  online from the true state as soon as the physics reaches their time;
- **truth**: ``DIR/truth.csv`` (:func:`shared.bag.write_truth`, the format ``relnav simulate``
  writes: the true state at every IMU sample), ``DIR/vehicle.toml``, ``DIR/scenario.toml``,
  ``DIR/collisions.csv`` and ``DIR/vehicle.json`` (summary) when it stops (SIGINT / SIGTERM).

Physics: :func:`tools.sim.vehicle.integrate` (RK4 at 1 kHz), the command held over each 5 ms
control period. The flight controller's modes (:class:`~shared.messages.VehicleStatus`):

- ``waiting``: it holds the start (as a pilot or a position-hold mode would) until commands
  come that are fresh: ``takeover_count`` (10) in a row computed from states at most
  ``max_takeover_latency_s`` (0.1 s) before they arrived (a front end still catching up after its
  start does not get control);
- ``offboard``: it flies the commands; a command older than ``rate_hold_s`` (0.1 s: the
  autopilot or the machine stalled) is not held any longer: the flight controller levels the
  vehicle on its own attitude (keeping the yaw, thrust for the height) until the next one comes;
- ``failsafe``: no command for ``command_timeout_s`` (the autopilot or the front end died; the
  autopilot sends commands only on fresh estimates): level, brake to a stop and hold the height
  for ``failsafe_hover_s``, then ``landing`` at ``land_speed_mps`` and ``landed`` (motors off at
  the landing-gear height). Latched: once in failsafe it lands. The failsafe flies on the flight
  controller's own attitude, velocity and height (a real one has its IMU, a downward flow sensor
  and the sonar); the simulator gives it the truth.

Collisions are checked at every control tick against the true room
(:meth:`tools.sim.world.World.clearance`: walls, ceiling, furniture, decorations; the floor only
counts as a collision outside landing): the vehicle centre closer than ``radius_m`` starts a
collision, counted once with its time, place and what was hit, until it is clear again.

Clock: the simulation time runs with the wall clock, and the simulated world must not be slowed
by the simulator's own computer. So on a machine too busy to keep up:

- when the vehicle process itself falls more than 50 ms behind the clock (the process was not
  scheduled in time), the clock waits for it: sensors are never late because the simulator was;
- in ``offboard`` the physics does not run more than ``max_loop_s`` (0.08 s) past the state the
  newest command was computed from: it waits for a starved control loop (front end + autopilot), at
  most ``max_wait_s`` (0.5 s) of wall time per stall (a dead autopilot or front end is no stall:
  then the clock runs on and the failsafe comes).

The time waited is reported (``realtime``: simulated / wall seconds, ``waited_s``; 1.0 and 0 on a
machine with time to spare). ``--strict-realtime`` turns both off: the clock is then the wall
clock, and a camera frame more than two frame periods late is dropped and counted
(``frames_dropped``), as a real driver would.
"""

from __future__ import annotations

import collections
import json
import math
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from shared.config import VehicleConfig
from shared.messages import BodyRateCommand, ImuSample, RgbdFrame, SonarSample, VehicleStatus

__all__ = ["LIVE_SCENARIO_DIR", "load_live_scenario", "Collision", "LiveVehicle", "run_vehicle", "add_arguments",
           "main"]

LIVE_SCENARIO_DIR = Path(__file__).with_name("scenarios") / "live"
PHYSICS_HZ = 1000.0
CONTROL_HZ = 200.0
MODES = ("waiting", "offboard", "failsafe", "landing", "landed")
#: the simulator may fall this far behind the clock (rendering a frame, scheduling) before the
#: clock waits for it (s)
SELF_LAG_S = 0.05


def load_live_scenario(name_or_path: str):
    """A live scenario by name (``tools/sim/scenarios/live/NAME.toml``, e.g. ``demo``), a built-in
    scenario name, or a TOML file by path (:func:`tools.sim.scenarios.load_scenario`)."""
    from tools.sim.scenarios import load_scenario

    s = str(name_or_path)
    live = LIVE_SCENARIO_DIR / f"{s}.toml"
    if "/" not in s and not s.endswith(".toml") and live.is_file():
        return load_scenario(str(live))
    return load_scenario(s)


@dataclass
class Collision:
    """One collision: from ``t`` (s) at the true position ``p_W`` (m, W NED) until ``t_end``, the
    vehicle's centre ``min_clearance_m`` (< the radius) from ``obstacle`` at the closest."""

    t: float
    p_W: list[float]
    obstacle: str
    min_clearance_m: float
    t_end: float | None = None


@dataclass
class _ImuNoise:
    """IMU errors drawn sample by sample with :func:`tools.sim.sensors.simulate_imu`'s model: white
    noise ``density sqrt(rate)``, biases random-walking ``walk sqrt(dt) N(0, 1)`` per sample from
    their initial values (no step at the first sample)."""

    cfg: object
    rng: np.random.Generator
    b_g: np.ndarray = field(default=None)
    b_a: np.ndarray = field(default=None)
    n: int = 0

    def __post_init__(self) -> None:
        self.b_g = np.asarray(self.cfg.gyro_bias_init, float).copy()
        self.b_a = np.asarray(self.cfg.accel_bias_init, float).copy()

    def draw(self) -> tuple[np.ndarray, np.ndarray]:
        c, r = self.cfg, self.rng
        dt = 1.0 / c.rate_hz
        n_g = r.standard_normal(3) * c.gyro_noise_density * math.sqrt(c.rate_hz)
        n_a = r.standard_normal(3) * c.accel_noise_density * math.sqrt(c.rate_hz)
        step_g = r.standard_normal(3) * c.gyro_bias_walk * math.sqrt(dt)
        step_a = r.standard_normal(3) * c.accel_bias_walk * math.sqrt(dt)
        if self.n:
            self.b_g = self.b_g + step_g
            self.b_a = self.b_a + step_a
        self.n += 1
        return n_g, n_a


class LiveVehicle:
    """The vehicle's physics, sensors, flight controller and collision check, stepped to a time;
    no I/O, deterministic given the command arrival times (the module docstring says what it does).

    ``scenario``: a :class:`tools.sim.scenarios.Scenario` (layout, start, altitude, take-off);
    ``vehicle``: the sensors and airframe; ``seed``: the IMU, sonar and camera noise (spawned from
    ``SeedSequence(seed)`` as ``relnav simulate`` does). ``render=False`` sends no images (tests of
    the flight controller)."""

    def __init__(self, scenario, vehicle: VehicleConfig, seed: int = 0, *, radius_m: float = 0.25,
                 command_timeout_s: float = 1.0, failsafe_hover_s: float = 3.0, land_speed_mps: float = 0.3,
                 rate_hold_s: float = 0.1, takeover_count: int = 10, max_takeover_latency_s: float = 0.1,
                 world=None, render: bool = True):
        from frontend.controller import Controller, ControllerGains
        from tools.sim.render import Renderer
        from tools.sim.scenarios import build_plan
        from tools.sim.simulate import WORLD_SEED
        from tools.sim.vehicle import DynamicsParams
        from tools.sim.world import build_world

        for name, v in (("radius_m", radius_m), ("command_timeout_s", command_timeout_s),
                        ("land_speed_mps", land_speed_mps)):
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be positive, got {v}")
        if not failsafe_hover_s >= 0:
            raise ValueError(f"failsafe_hover_s must be >= 0, got {failsafe_hover_s}")
        self.scenario = scenario
        self.vehicle = vehicle
        self.seed = int(seed)
        self.radius_m = float(radius_m)
        self.command_timeout_s = float(command_timeout_s)
        self.rate_hold_s = float(rate_hold_s)
        self.takeover_count = int(takeover_count)
        self.max_takeover_latency_s = float(max_takeover_latency_s)
        self._fresh_in_a_row = 0
        self.failsafe_hover_s = float(failsafe_hover_s)
        self.land_speed_mps = float(land_speed_mps)
        self.ground_height_m = float(scenario.ground_height_m)
        self.params = DynamicsParams.from_airframe(vehicle.airframe)
        _, x0 = build_plan(scenario, self.seed)
        x0[13] = self.params.gravity
        self.x = x0
        self.k = 0  # physics steps done; the time is k / PHYSICS_HZ
        self.n_sub = int(round(PHYSICS_HZ / CONTROL_HZ))
        self.dt = 1.0 / PHYSICS_HZ
        self.p_start = x0[0:3].copy()
        self.yaw_start = math.radians(scenario.start_yaw_deg)
        self.world = world if world is not None else build_world(scenario.layout, seed=WORLD_SEED)
        self.renderer = Renderer(self.world, vehicle.camera, nthreads=1) if render else None
        # the flight controller's own hold / failsafe (on its own state: the truth)
        self.fc = Controller(ControllerGains(max_speed_xy=0.5, max_speed_z=self.land_speed_mps + 0.2,
                                             max_tilt_deg=15.0),
                             mu_over_m=vehicle.airframe.mu_over_m, gravity=vehicle.airframe.gravity)
        ss_imu, ss_sonar, _ss_mocap, ss_cam = np.random.SeedSequence(self.seed).spawn(4)
        self.imu_noise = _ImuNoise(vehicle.imu, np.random.default_rng(ss_imu))
        self.rng_sonar = np.random.default_rng(ss_sonar)
        self.rng_cam = np.random.default_rng(ss_cam)
        self.next_i = {"imu": 0, "sonar": 0, "camera": 0, "status": 0, "camera_info": 0}
        self.rates = {"imu": vehicle.imu.rate_hz, "sonar": vehicle.sonar.rate_hz, "camera": vehicle.camera.rate_hz,
                      "status": 2.0, "camera_info": 1.0}
        self.mode = "waiting"
        self.modes: list[tuple[float, str]] = [(0.0, "waiting")]
        self._t_mode = 0.0
        self._z_ref = 0.0
        self._pending: collections.deque = collections.deque()  # (t received, command)
        self.cmd: BodyRateCommand | None = None
        self.cmd_t = -math.inf  # when the command in use arrived
        self.newest_cmd_t = -math.inf  # state time of the newest command received
        self.commands = 0
        self.latency: list[float] = []  # s, arrival time - the estimate time it was computed from
        self.collisions: list[Collision] = []
        self._contact: Collision | None = None
        self.min_clearance = (math.inf, "", 0.0)  # (m, obstacle, t)
        self.counts: collections.Counter = collections.Counter()
        self.truth: dict[str, list] = {k: [] for k in ("t", "p_W", "q_WB_xyzw", "v_B", "b_g", "b_a")}

    # ------------------------------------------------------------------ inputs
    @property
    def t(self) -> float:
        """The simulation time (s) the physics has reached."""
        return self.k / PHYSICS_HZ

    def command(self, cmd: BodyRateCommand, t_received: float) -> None:
        """A command that arrived at simulation time ``t_received`` (thread-safe)."""
        self._pending.append((float(t_received), cmd))
        self.newest_cmd_t = max(self.newest_cmd_t, float(cmd.t))

    def _take_commands(self, t: float) -> None:
        while self._pending and self._pending[0][0] <= t + 1e-12:
            t_rx, cmd = self._pending.popleft()
            if cmd.seq and self.cmd is not None and cmd.seq <= self.cmd.seq:
                self.counts["commands_out_of_order"] += 1
                continue
            self.cmd, self.cmd_t = cmd, t_rx
            self.commands += 1
            self.latency.append(t_rx - cmd.t)
            fresh = t_rx - cmd.t <= self.max_takeover_latency_s
            self._fresh_in_a_row = self._fresh_in_a_row + 1 if fresh else 0

    # ------------------------------------------------------------------ flight controller
    def _set_mode(self, mode: str, t: float) -> None:
        if mode != self.mode:
            self.mode, self._t_mode = mode, t
            self.modes.append((round(t, 3), mode))

    def _fc_input(self, t: float, ref) -> np.ndarray:
        x = self.x
        c = self.fc.command(t, x[0:3], x[3:7], x[7:10], ref)
        return np.array([*c.omega_B, c.thrust])

    def _level_input(self) -> np.ndarray:
        """Body rates that level the vehicle (attitude P loop, 8 1/s, yaw kept) and the thrust
        whose vertical part carries the weight: the flight controller's bridge over late commands."""
        from shared.geometry import quat_to_rot, rot_z, so3_log, yaw_of

        R = quat_to_rot(self.x[3:7])
        e = so3_log(R.T @ rot_z(yaw_of(R)))
        w = np.clip(8.0 * e[:2], -3.0, 3.0)
        return np.array([w[0], w[1], 0.0, self.params.gravity / max(R[2, 2], 0.5)])

    def _input(self, t: float) -> np.ndarray | None:
        """The input for the control period from ``t`` (None: landed, motors off)."""
        from frontend.controller import Reference
        from shared.geometry import quat_to_rot, yaw_of

        self._take_commands(t)
        age = t - self.cmd_t
        if self.mode == "waiting" and self._fresh_in_a_row >= self.takeover_count and age <= self.rate_hold_s:
            self._set_mode("offboard", t)
        elif self.mode == "offboard" and age > self.command_timeout_s:
            self._set_mode("failsafe", t)
            self._z_ref = float(self.x[2])
        elif self.mode == "failsafe" and t - self._t_mode >= self.failsafe_hover_s:
            self._set_mode("landing", t)
        if self.mode == "landing":
            self._z_ref = min(self._z_ref + self.land_speed_mps / CONTROL_HZ, -self.ground_height_m)
            if abs(self.x[2] + self.ground_height_m) < 0.01 and np.linalg.norm(self.x[7:10]) < 0.02:
                self._set_mode("landed", t)  # on the landing gear, at rest: motors off
        if self.mode == "landed":
            return None
        if self.mode == "offboard":
            if age <= self.rate_hold_s:
                return np.array([*self.cmd.omega_B, self.cmd.thrust])
            self.counts["late_command_ticks"] += 1  # level until the next command
            return self._level_input()
        p = self.x[0:3]
        yaw = yaw_of(quat_to_rot(self.x[3:7]))
        if self.mode == "waiting":
            return self._fc_input(t, Reference.hold(self.p_start, self.yaw_start))
        v = np.zeros(3)
        if self.mode == "landing" and self._z_ref < -self.ground_height_m:
            v[2] = self.land_speed_mps  # descending (then the reference stops at the landing-gear height)
        # brake: no horizontal position error, only the velocity loop; hold (or lower) the height
        return self._fc_input(t, Reference(np.array([p[0], p[1], self._z_ref]), v, np.zeros(3), yaw, 0.0))

    # ------------------------------------------------------------------ stepping
    def advance(self, t_until: float, frame_deadline_s: float | None = None) -> list[tuple[str, object]]:
        """Integrate whole control periods up to ``t_until`` (s) and return the messages whose
        time has come, ``(topic, message)`` in time order. A camera frame older than
        ``frame_deadline_s`` at ``t_until`` is dropped (counted ``frames_dropped``)."""
        from tools.sim.vehicle import integrate

        out: list = []
        while (self.k + self.n_sub) / PHYSICS_HZ <= t_until + 1e-12:
            t0 = self.t
            u = self._input(t0)
            if u is None:  # landed: at rest on the landing gear
                x = self.x.copy()
                x[7:13] = 0.0
                x[13] = self.params.gravity
                X = np.tile(x, (self.n_sub, 1))
            else:
                X = integrate(self.x, u, self.params, self.dt, self.n_sub)
                if not np.all(np.isfinite(X[-1])):
                    raise FloatingPointError(f"the vehicle's physics diverged at t = {t0:.3f} s")
            rows = np.vstack([self.x[None], X])
            self._sensors(rows, t0, out, t_until, frame_deadline_s)
            self.x = X[-1].copy()
            self.k += self.n_sub
            self._check_collision()
        return out

    def next_time(self) -> float:
        """When the next control period ends (s): call :meth:`advance` then."""
        return (self.k + self.n_sub) / PHYSICS_HZ

    def _due(self, kind: str, t_end: float) -> list[tuple[int, float]]:
        """Samples of ``kind`` with time in ``[.., t_end)`` not yet sent: ``[(index, t)]``."""
        out = []
        r = self.rates[kind]
        while True:
            i = self.next_i[kind]
            ti = i / r
            if ti >= t_end - 1e-12:
                return out
            out.append((i, ti))
            self.next_i[kind] = i + 1

    def _sensors(self, rows: np.ndarray, t0: float, out: list, t_until: float, deadline) -> None:
        """The messages with times in ``[t0, t0 + control period)``, from the physics ``rows``
        (``t0 + m dt``, m = 0..n_sub), in time order."""
        from frontend.sources import camera_info_of
        from shared.geometry import quat_to_rot
        from tools.sim.sensors import draw_sonar_errors, sonar_ranges

        t1 = t0 + self.n_sub / PHYSICS_HZ
        events = [(t, 0, "imu", i) for i, t in self._due("imu", t1)]
        events += [(t, 1, "sonar", i) for i, t in self._due("sonar", t1)]
        events += [(t, 2, "camera", i) for i, t in self._due("camera", t1)]
        events += [(t, 3, "status", i) for i, t in self._due("status", t1)]
        events += [(t, 4, "camera_info", i) for i, t in self._due("camera_info", t1)]
        for t, _, kind, i in sorted(events):
            if kind == "status":
                out.append(("vehicle/status", VehicleStatus(
                    t=t, mode=self.mode, command_age_s=min(t - self.cmd_t, 1e9), collisions=len(self.collisions),
                    commands=self.commands)))
                continue
            if kind == "camera_info":
                out.append(("vehicle/camera_info", camera_info_of(self.vehicle, t)))
                continue
            p, q, v, w, a_B = self._state_at(rows, t0, t)
            if kind == "imu":
                n_g, n_a = self.imu_noise.draw()
                T = self.truth
                T["t"].append(t)
                T["p_W"].append(p)
                T["q_WB_xyzw"].append(q)
                T["v_B"].append(v)
                T["b_g"].append(self.imu_noise.b_g)
                T["b_a"].append(self.imu_noise.b_a)
                out.append(("vehicle/imu", ImuSample(t=t, gyro=(w + self.imu_noise.b_g + n_g).tolist(),
                                                     accel=(a_B + self.imu_noise.b_a + n_a).tolist())))
            elif kind == "sonar":
                draws = draw_sonar_errors(1, self.vehicle.sonar, self.rng_sonar)
                R = quat_to_rot(q)
                hit = self.world.raycast(p[None], R[:, 2][None])[0]
                r = float(sonar_ranges(np.asarray(hit, float).reshape(1), draws, self.vehicle.sonar)[0])
                if math.isfinite(r):  # drivers do not send no-return readings
                    out.append(("vehicle/sonar", SonarSample(t=t, range=r)))
                else:
                    self.counts["sonar_no_return"] += 1
            elif kind == "camera":
                if self.renderer is None:
                    continue
                if deadline is not None and t_until - t > deadline:
                    self.counts["frames_dropped"] += 1  # too late to be useful: a driver drops it
                    continue
                T_WB = np.eye(4)
                T_WB[:3, :3], T_WB[:3, 3] = quat_to_rot(q), p
                rgb, depth = self.renderer.render_sensor(T_WB @ self.vehicle.camera.T_BC, self.rng_cam)
                out.append(("vehicle/rgbd", RgbdFrame.from_arrays(t, rgb, depth, seq=i)))
                self.counts["frames"] += 1

    def _state_at(self, rows: np.ndarray, t0: float, t: float):
        """True ``(p_W, q_WB_xyzw, v_B, omega_B, a_B)`` at ``t`` in this control period (rows at
        ``t0 + m dt``): linear interpolation, slerp."""
        from shared.geometry import quat_slerp
        from tools.sim.vehicle import specific_force_B

        s = (t - t0) * PHYSICS_HZ
        m = min(int(math.floor(s + 1e-9)), len(rows) - 2)
        a = min(max(s - m, 0.0), 1.0)
        r0, r1 = rows[m], rows[m + 1]
        p = (1 - a) * r0[0:3] + a * r1[0:3]
        q = quat_slerp(r0[3:7][None], r1[3:7][None], np.array([a]))[0] if a > 0 else r0[3:7]
        v = (1 - a) * r0[7:10] + a * r1[7:10]
        w = (1 - a) * r0[10:13] + a * r1[10:13]
        f = (1 - a) * r0[13] + a * r1[13]
        return p, q, v, w, specific_force_B(v[None], np.array([f]), self.params.mu_over_m)[0]

    # ------------------------------------------------------------------ collisions
    def _check_collision(self) -> None:
        p = self.x[0:3]
        floor = self.mode not in ("landing", "landed")
        d_arr, names = self.world.clearance(p, floor=floor)
        d, name, t = float(d_arr[0]), names[0], self.t
        if d < self.min_clearance[0]:
            self.min_clearance = (d, name, t)
        if d < self.radius_m:
            if self._contact is None:
                self._contact = Collision(t=round(t, 3), p_W=[round(float(v), 4) for v in p], obstacle=name,
                                          min_clearance_m=d)
                self.collisions.append(self._contact)
            else:
                self._contact.min_clearance_m = min(self._contact.min_clearance_m, d)
        elif self._contact is not None:
            self._contact.t_end = round(t, 3)
            self._contact = None

    # ------------------------------------------------------------------ records
    def truth_arrays(self) -> dict[str, np.ndarray]:
        """The true state at every IMU sample so far (``shared.bag.read_truth``'s layout)."""
        T = self.truth
        return {"t": np.asarray(T["t"], float), "p_W": np.asarray(T["p_W"], float).reshape(-1, 3),
                "q_WB_xyzw": np.asarray(T["q_WB_xyzw"], float).reshape(-1, 4),
                "v_B": np.asarray(T["v_B"], float).reshape(-1, 3), "b_g": np.asarray(T["b_g"], float).reshape(-1, 3),
                "b_a": np.asarray(T["b_a"], float).reshape(-1, 3)}

    def summary(self) -> dict:
        lat = np.asarray(self.latency) if self.latency else np.zeros(1)
        return {"t": round(self.t, 3), "mode": self.mode, "modes": self.modes, "commands": self.commands,
                "command_latency_s": {"median": float(np.median(lat)), "p99": float(np.percentile(lat, 99)),
                                      "max": float(lat.max())},
                "collisions": len(self.collisions), "collision_list": [asdict(c) for c in self.collisions],
                "min_clearance_m": {"m": float(self.min_clearance[0]), "obstacle": self.min_clearance[1],
                                    "t": round(self.min_clearance[2], 3)},
                "radius_m": self.radius_m, "counts": dict(self.counts)}

    def write_config(self, out_dir: Path) -> None:
        """``vehicle.toml`` (what the front end and the autopilot read) and ``scenario.toml``."""
        from shared.config import dump
        from tools.sim.simulate import scenario_toml

        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        dump(self.vehicle, out_dir / "vehicle.toml")
        (out_dir / "scenario.toml").write_bytes(scenario_toml(self.scenario))

    def write(self, out_dir: Path) -> None:
        """``truth.csv`` (renamed into place when complete) and ``collisions.csv``."""
        from shared.bag import write_truth

        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        T = self.truth_arrays()
        tmp = out_dir / "truth.csv.partial"
        write_truth(tmp, T["t"], T["p_W"], T["q_WB_xyzw"], T["v_B"], T["b_g"], T["b_a"])
        tmp.replace(out_dir / "truth.csv")
        with open(out_dir / "collisions.csv", "w") as f:
            f.write("t,t_end,north,east,down,obstacle,min_clearance_m\n")
            for c in self.collisions:
                f.write(f"{c.t:.3f},{'' if c.t_end is None else f'{c.t_end:.3f}'},{c.p_W[0]:.4f},{c.p_W[1]:.4f},"
                        f"{c.p_W[2]:.4f},{c.obstacle},{c.min_clearance_m:.4f}\n")



# --------------------------------------------------------------------------------------------
# The process
# --------------------------------------------------------------------------------------------
class _Clock:
    """Simulation time = monotonic wall time since ``t0`` minus the time spent waiting."""

    def __init__(self):
        self.t0 = time.monotonic()
        self.waited = 0.0

    def __call__(self) -> float:
        return time.monotonic() - self.t0 - self.waited


def run_vehicle(veh: LiveVehicle, transport, out_dir: Path, *, duration_s: float | None = None,
                stop: threading.Event | None = None, echo=print, max_loop_s: float | None = 0.08,
                max_wait_s: float = 0.5) -> dict:
    """Fly ``veh`` in real time on the bus until ``stop`` (or ``duration_s`` of simulated time);
    writes the files of the module docstring into ``out_dir`` and returns the summary (also
    ``vehicle.json``). ``max_loop_s`` / ``max_wait_s``: waiting for a lagging control loop (module
    docstring; ``max_loop_s=None``: never wait)."""
    from shared.transport import Bus

    stop = stop or threading.Event()
    out_dir = Path(out_dir)
    veh.write_config(out_dir)
    frame_deadline = 2.0 / veh.vehicle.camera.rate_hz
    lag = {"max_s": 0.0, "over_50ms_s": 0.0}
    lag_series: list[tuple[float, float]] = []  # (simulation time, s behind the clock), every 0.5 s
    waits = {"count": 0, "gave_up": 0, "self": 0}
    cpu0 = time.process_time()
    with Bus(transport, name="vehicle") as bus:
        clock = _Clock()
        bus.subscribe("vehicle/command", lambda c: veh.command(c, clock()), kind=BodyRateCommand)
        echo(f"relnav vehicle: flying in {veh.scenario.layout!r} from {np.round(veh.p_start, 2).tolist()} "
             f"(listening on {', '.join(transport.listen)}); truth goes to {out_dir}")
        last_mode, told = veh.mode, 0
        stall_since = None  # wall time the current wait for the control loop began
        while not stop.is_set():
            now = clock()
            if duration_s is not None and now >= duration_s:
                break
            target = now
            if max_loop_s is not None and veh.mode == "offboard" and now - veh.newest_cmd_t > max_loop_s:
                wall = time.monotonic()
                if stall_since is None:
                    stall_since = wall
                    waits["count"] += 1
                if wall - stall_since <= max_wait_s:
                    target = max(veh.t, veh.newest_cmd_t + max_loop_s)
                    clock.waited += now - target  # the clock stops while the loop catches up
                elif stall_since > 0:
                    waits["gave_up"] += 1
                    stall_since = -1.0  # (stays given up until a fresh command comes)
            else:
                stall_since = None
            for topic, msg in veh.advance(target, frame_deadline if max_loop_s is None else None):
                bus.publish(topic, msg)
            behind = clock() - veh.t
            if max_loop_s is not None and behind > SELF_LAG_S:
                clock.waited += behind - SELF_LAG_S  # the simulator was late: the world waits for it
                waits["self"] += 1
            lag["max_s"] = max(lag["max_s"], behind)
            if not lag_series or veh.t >= lag_series[-1][0] + 0.5:
                lag_series.append((round(veh.t, 3), round(behind, 4)))
            if behind > 0.05:
                lag["over_50ms_s"] += veh.n_sub / PHYSICS_HZ
            if veh.mode != last_mode:
                echo(f"relnav vehicle: {veh.mode} at t = {veh.t:.2f} s (p_W = {np.round(veh.x[0:3], 2).tolist()})")
                last_mode = veh.mode
            for c in veh.collisions[told:]:
                echo(f"relnav vehicle: COLLISION with {c.obstacle} at t = {c.t:.2f} s, p_W = {c.p_W}")
            told = len(veh.collisions)
            wait = veh.next_time() - clock()
            if wait > 0:
                stop.wait(min(wait, 0.005))
        wall = time.monotonic() - clock.t0
        # the files first, then the bus: closing a zenoh session whose peer was killed can take
        # long enough for a supervisor to kill this process, and the flight's record must survive it
        veh.write(out_dir)
        s = veh.summary()
        s.update(wall_s=round(wall, 2), cpu_s=round(time.process_time() - cpu0, 2), realtime_lag=lag,
                 t0_monotonic=clock.t0, lag_series=lag_series,
                 realtime={"factor": round(veh.t / max(wall, 1e-9), 4), "waited_s": round(clock.waited, 2),
                           "loop_waits": waits["count"], "loop_waits_given_up": waits["gave_up"],
                           "self_waits": waits["self"]})
        (out_dir / "vehicle.json").write_text(json.dumps(s, indent=2))
    return s


def add_arguments(p) -> None:
    p.add_argument("--scenario", default="demo",
                   help="live scenario (tools/sim/scenarios/live: demo), built-in scenario or .toml file "
                        "(layout, start, altitude; default demo)")
    p.add_argument("--out", required=True, type=Path, metavar="DIR",
                   help="where truth.csv, vehicle.toml, collisions.csv, vehicle.json go (new or empty)")
    p.add_argument("--listen", action="append", default=None,
                   help="zenoh endpoint to listen on (default tcp/127.0.0.1:7450); repeatable")
    p.add_argument("--connect", action="append", default=[], help="zenoh endpoint to connect to; repeatable")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="sensor noise seed (default 0)")
    p.add_argument("--width", type=int, default=320, metavar="W", help="image width (default 320)")
    p.add_argument("--height", type=int, default=240, metavar="H", help="image height (default 240)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds (default: never)")
    p.add_argument("--radius", type=float, default=0.25, metavar="M",
                   help="vehicle radius for the collision check (m, default 0.25)")
    p.add_argument("--command-timeout", type=float, default=1.0, metavar="S",
                   help="failsafe when no command came for this long (s, default 1.0)")
    p.add_argument("--strict-realtime", action="store_true",
                   help="never wait for a lagging control loop (the physics runs on the wall clock only)")


def main(args) -> int:
    from shared.config import ConfigError
    from shared.transport import TransportConfig
    from tools.sim.simulate import SimulationError, check_out_dir, prepare

    try:
        check_out_dir(args.out)
        sc = load_live_scenario(args.scenario)
        sc, vehicle = prepare(sc, width=args.width, height=args.height, seed=args.seed)
        if args.duration is not None and not args.duration > 0:
            raise SimulationError(f"--duration must be positive, got {args.duration}")
        transport = TransportConfig(listen=args.listen or ["tcp/127.0.0.1:7450"], connect=args.connect)
        veh = LiveVehicle(sc, vehicle, args.seed, radius_m=args.radius, command_timeout_s=args.command_timeout)
    except (ConfigError, SimulationError, ValueError, OSError) as e:
        print(f"relnav vehicle: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        s = run_vehicle(veh, transport, args.out, duration_s=args.duration, stop=stop,
                        echo=lambda m: print(m, flush=True), max_loop_s=None if args.strict_realtime else 0.08)
    except RuntimeError as e:
        print(f"relnav vehicle: {e}", file=sys.stderr)
        return 2
    print(json.dumps({k: s[k] for k in ("t", "mode", "commands", "collisions", "min_clearance_m", "wall_s", "cpu_s",
                                        "realtime", "realtime_lag", "counts")}), flush=True)
    return 0

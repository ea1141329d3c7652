"""Flight scenarios (TOML, selectable by name) and the closed-loop flight ``fly``.

A scenario says where the vehicle goes; :func:`fly` turns it into a reference plan
(:mod:`tools.sim.controller`), flies it with the controller on truth through the rigid-body
dynamics (:mod:`tools.sim.vehicle`) and returns the true :class:`~tools.sim.vehicle.Trajectory`.

Built-in scenarios live in ``tools/sim/scenarios/NAME.toml``: ``hover``, ``manual``, ``waypoints``,
``loop``, and ``manual-hard`` (the manual flight with the optional ``[realism]`` section on: camera
time offset, a camera mounting 1 deg / 1 cm off the declared one, auto-exposure gain; see
:class:`Realism`, applied by :mod:`tools.sim.simulate`). Kinds:

- ``hover``: take off and hold ``altitude_m`` above the take-off point.
- ``waypoints``: stop-and-go minimum-jerk moves through ``waypoints``, holding ``hold_s`` at each.
- ``loop``: one continuous quintic-spline flight through ``waypoints`` (list it so that it returns
  to and passes the start: loop closure).
- ``wander``: a seeded random walk of legs through the free space of the layout, flown as one
  continuous spline with look-around yaw (a manual flight).

Take-off: with ``takeoff = true`` (default) the vehicle starts at rest, level, at yaw
``start_yaw_deg``, ``ground_height_m`` (0.15 m) above the floor at ``start`` (standing on its
landing gear; the simulator has no ground contact model, thrust equals weight), and climbs to
``altitude_m`` in ``takeoff_duration_s`` with a minimum-jerk profile; ``takeoff = false`` starts it
hovering at ``altitude_m``.

Waypoints are ``[north_m, east_m, altitude_m]`` or ``[north_m, east_m, altitude_m, yaw_deg]`` (W,
altitude above the floor, positive up; yaw from north towards east). Every reference is checked to
stay ``wall_margin_m`` from walls, ``obstacle_margin_m`` from boxes, and between 0.5 and 2.5 m above
the floor after take-off; a plan that does not is an error naming the scenario.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal

import msgspec
import numpy as np

from shared.config import ConfigError, Section, VehicleConfig, merge_overrides
from shared.pose4 import wrap
from tools.sim.controller import Controller, ControllerGains, MinJerkSegment, ReferencePlan, SplineSegment, min_jerk_duration
from tools.sim.layouts import Layout, get_layout
from tools.sim.vehicle import DynamicsParams, Trajectory, fly_plan, state_from, time_grid

__all__ = [
    "Scenario", "Wander", "Handheld", "Realism", "handheld_trajectory", "load_scenario", "builtin_names", "SCENARIO_DIR", "build_plan",
    "effective_vehicle", "fly", "reference_clear", "ALT_MIN_M", "ALT_MAX_M",
]

SCENARIO_DIR = Path(__file__).with_name("scenarios")
ALT_MIN_M, ALT_MAX_M = 0.5, 2.5

Pos = Annotated[float, msgspec.Meta(gt=0.0)]
NonNeg = Annotated[float, msgspec.Meta(ge=0.0)]
Altitude = Annotated[float, msgspec.Meta(ge=ALT_MIN_M, le=ALT_MAX_M)]
Waypoint = Annotated[list[float], msgspec.Meta(min_length=3, max_length=4)]
OverrideValue = float | int | bool | list


class Wander(Section):
    """Random-walk parameters of ``kind = "wander"``."""

    leg_min_m: Pos = 1.0  # length of one leg between random waypoints
    leg_max_m: Pos = 2.5
    speed_min_mps: Pos = 0.3  # nominal speed of a leg, drawn uniformly
    speed_max_mps: Pos = 0.8
    altitude_min_m: Altitude = 0.8
    altitude_max_m: Altitude = 1.8
    turn_max_deg: Annotated[float, msgspec.Meta(ge=0.0, le=180.0)] = 110.0  # heading change per leg
    yaw_offset_max_deg: Annotated[float, msgspec.Meta(ge=0.0, le=90.0)] = 40.0  # look-around

    def __post_init__(self) -> None:
        if self.leg_max_m < self.leg_min_m:
            raise ValueError("wander.leg_max_m must be >= wander.leg_min_m")
        if self.speed_max_mps < self.speed_min_mps:
            raise ValueError("wander.speed_max_mps must be >= wander.speed_min_mps")
        if self.altitude_max_m < self.altitude_min_m:
            raise ValueError("wander.altitude_max_m must be >= wander.altitude_min_m")


Vec3 = Annotated[list[float], msgspec.Meta(min_length=3, max_length=3)]


class Handheld(Section):
    """Motion of ``kind = "handheld"``: a camera held in the hand near one spot and turned about
    its roll, pitch and yaw axes (like TUM RGB-D freiburg1_rpy), not flown. Attitude (ZYX Euler:
    roll, pitch, yaw) = the start attitude (``start_yaw_deg``, ``pitch0_deg``, level) plus, per
    angle, a sum of ``components`` sinusoids of random frequency in ``[freq_min_hz, freq_max_hz]``
    and phase, scaled so that the Euler rates have the standard deviations ``rate_std_dps``
    (roll, pitch, yaw; roll turns about the camera's optical axis, pitch and yaw blur the image);
    the position the start point plus the same kind of sum with velocity std ``speed_std_mps`` per
    axis. The defaults match fr1_rpy's ground truth (RMS rate about the optical axis 57 deg/s,
    about the two others 32 and 33 deg/s; speed median 0.09 m/s)."""

    rate_std_dps: Annotated[list[Annotated[float, msgspec.Meta(gt=0.0, le=300.0)]],
                            msgspec.Meta(min_length=3, max_length=3)] = msgspec.field(
        default_factory=lambda: [57.0, 32.0, 33.0])
    speed_std_mps: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.06
    pitch0_deg: Annotated[float, msgspec.Meta(ge=-60.0, le=60.0)] = -25.0  # look down at the scene
    freq_min_hz: Pos = 0.2
    freq_max_hz: Pos = 1.0
    components: Annotated[int, msgspec.Meta(ge=1, le=32)] = 5

    def __post_init__(self) -> None:
        if self.freq_max_hz < self.freq_min_hz:
            raise ValueError("handheld.freq_max_hz must be >= handheld.freq_min_hz")


class Realism(Section):
    """Optional sensor imperfections (all off by default: an ideal, exactly calibrated camera).

    - ``camera_time_offset_s``: camera-IMU time-sync error. The camera's header stamps are
      ``t_exposure + offset`` where ``t_exposure`` is the true exposure time on the IMU clock
      (the reference). A negative offset drops the frames whose stamp would be negative.
    - ``extrinsic_rot_error_deg`` (rotation vector, deg) and ``extrinsic_pos_error_m`` (m): the
      TRUE camera mounting used for rendering is ``T_BC_true = T_BC_declared @ se3(Exp(rot), pos)``
      (the perturbation is expressed in the declared camera frame C). ``vehicle.toml`` and the
      bag's ``/tf_static`` keep the declared (nominal, now slightly wrong) ``T_BC``; the truth goes
      to ``calibration_truth.toml``.
    - ``gain_std`` / ``gain_tau_s``: auto-exposure. The colour image is multiplied by
      ``exp(x_k)`` (clipped to 0..255), ``x`` a stationary first-order Gauss-Markov process with
      standard deviation ``gain_std`` (log gain) and time constant ``gain_tau_s``.
    """

    camera_time_offset_s: Annotated[float, msgspec.Meta(ge=-1.0, le=1.0)] = 0.0
    extrinsic_rot_error_deg: Vec3 = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.0])
    extrinsic_pos_error_m: Vec3 = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.0])
    gain_std: Annotated[float, msgspec.Meta(ge=0.0, le=2.0)] = 0.0
    gain_tau_s: NonNeg = 0.0

    def __post_init__(self) -> None:
        for name in ("extrinsic_rot_error_deg", "extrinsic_pos_error_m"):
            if not all(math.isfinite(v) for v in getattr(self, name)):
                raise ValueError(f"realism.{name} must be finite")
        if math.sqrt(sum(v * v for v in self.extrinsic_rot_error_deg)) > 30.0:
            raise ValueError("realism.extrinsic_rot_error_deg: a mounting error above 30 deg is not a calibration error")
        if math.sqrt(sum(v * v for v in self.extrinsic_pos_error_m)) > 0.5:
            raise ValueError("realism.extrinsic_pos_error_m: a mounting error above 0.5 m is not a calibration error")
        if self.gain_std > 0 and not self.gain_tau_s > 0:
            raise ValueError("realism.gain_tau_s must be > 0 when realism.gain_std > 0")

    @property
    def enabled(self) -> bool:
        """True when any knob is not at its default (off)."""
        return self != Realism()


class Scenario(Section):
    """One flight. Units: metres, seconds, degrees (``*_deg``); positions in W NED except altitudes."""

    name: str = ""  # defaults to the file's stem
    kind: Literal["hover", "waypoints", "loop", "wander", "handheld"] = "hover"
    description: str = ""
    layout: str = "room"
    duration_s: Pos = 30.0
    seed: int = 0
    altitude_m: Altitude = 1.0  # take-off / hover altitude above the floor
    takeoff: bool = True
    ground_height_m: Annotated[float, msgspec.Meta(ge=0.0, le=0.5)] = 0.15
    takeoff_duration_s: Pos = 3.0
    start: Annotated[list[float], msgspec.Meta(min_length=2, max_length=2)] = msgspec.field(
        default_factory=lambda: [0.0, 0.0])  # north, east (m)
    start_yaw_deg: float = 0.0
    yaw: Literal["fixed", "velocity", "waypoints"] = "velocity"
    speed_mps: Pos = 0.6  # nominal cruise speed (waypoints, loop)
    max_speed_mps: Pos = 1.0
    max_accel_mps2: Pos = 1.5
    max_yaw_rate_dps: Pos = 45.0
    hold_s: NonNeg = 1.0  # pause after take-off and at each stop-and-go waypoint
    waypoints: list[Waypoint] = msgspec.field(default_factory=list)
    wander: Wander = msgspec.field(default_factory=Wander)
    handheld: "Handheld" = msgspec.field(default_factory=lambda: Handheld())
    wall_margin_m: NonNeg = 0.9
    obstacle_margin_m: NonNeg = 0.7
    vehicle_overrides: dict[str, OverrideValue] = msgspec.field(default_factory=dict)
    realism: Realism = msgspec.field(default_factory=Realism)  # optional sensor imperfections, off
    # camera profile (tools.sim.render.CAMERA_PROFILES: "ideal", "kinect"); "" = the caller's
    # default (simulate(): "ideal"; `relnav simulate`: "kinect"). vehicle_overrides apply after it.
    camera_profile: str = ""

    def __post_init__(self) -> None:
        if self.kind in ("waypoints", "loop") and not self.waypoints:
            raise ValueError(f"kind {self.kind!r} needs at least one entry in `waypoints`")
        for i, wp in enumerate(self.waypoints):
            if not (ALT_MIN_M <= wp[2] <= ALT_MAX_M):
                raise ValueError(f"waypoints[{i}] altitude {wp[2]} m outside [{ALT_MIN_M}, {ALT_MAX_M}]")
            if self.yaw == "waypoints" and len(wp) != 4:
                raise ValueError(f"waypoints[{i}] needs a yaw (4th value) when yaw = 'waypoints'")
        if self.speed_mps > self.max_speed_mps:
            raise ValueError("speed_mps must be <= max_speed_mps")
        if self.camera_profile:
            from tools.sim.render import CAMERA_PROFILES

            if self.camera_profile not in CAMERA_PROFILES:
                raise ValueError(f"unknown camera_profile {self.camera_profile!r}; known: {', '.join(CAMERA_PROFILES)}")


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------
def builtin_names() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name (``hover``, ``manual``, ...) or a TOML file by path.
    Raises :class:`shared.config.ConfigError` naming the file and key, or listing the known names."""
    s = str(name_or_path)
    path = Path(s)
    if s.endswith(".toml") or "/" in s or path.is_file():
        if not path.is_file():
            raise ConfigError(f"{path}: scenario file not found")
    else:
        path = SCENARIO_DIR / f"{s}.toml"
        if not path.is_file():
            raise ConfigError(f"unknown scenario {s!r}; known: {', '.join(builtin_names())} "
                              "(or give the path of a .toml file)")
    try:
        sc = msgspec.toml.decode(path.read_bytes(), type=Scenario)
    except msgspec.ValidationError as e:
        raise ConfigError(f"{path}: {e}") from None
    except msgspec.DecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    if not sc.name:
        sc = msgspec.structs.replace(sc, name=path.stem)
    try:
        get_layout(sc.layout)
    except ValueError as e:
        raise ConfigError(f"{path}: layout: {e}") from None
    try:
        merge_overrides(VehicleConfig(), sc.vehicle_overrides)
    except ConfigError as e:
        raise ConfigError(f"{path}: vehicle_overrides: {e}") from None
    return sc


def effective_vehicle(scenario: Scenario, base: VehicleConfig | None = None) -> VehicleConfig:
    """``base`` (default: the defaults) with the scenario's camera profile (if it names one) and
    then its ``vehicle_overrides`` applied."""
    base = base if base is not None else VehicleConfig()
    if scenario.camera_profile:
        from tools.sim.render import camera_profile

        base = msgspec.structs.replace(base, camera=camera_profile(scenario.camera_profile, base.camera))
    return merge_overrides(base, scenario.vehicle_overrides)


# --------------------------------------------------------------------------------------------
# Plans
# --------------------------------------------------------------------------------------------
def _point_clear(layout: Layout, p, wall_margin: float, obstacle_margin: float) -> bool:
    x, y, z = float(p[0]), float(p[1]), float(p[2])
    if not (layout.x_range[0] + wall_margin <= x <= layout.x_range[1] - wall_margin):
        return False
    if not (layout.y_range[0] + wall_margin <= y <= layout.y_range[1] - wall_margin):
        return False
    if not (-ALT_MAX_M - 1e-9 <= z <= -ALT_MIN_M + 1e-9):
        return False
    return layout.is_free(p, obstacle_margin)


def reference_clear(layout: Layout, P_W, wall_margin: float, obstacle_margin: float) -> np.ndarray:
    """Boolean (N,) per point of ``P_W`` (N, 3): inside the walls by ``wall_margin``, clear of every
    box by ``obstacle_margin`` and between 0.5 and 2.5 m above the floor."""
    return np.array([_point_clear(layout, p, wall_margin, obstacle_margin) for p in np.asarray(P_W)])


def _segment_clear(layout: Layout, a, b, wall_margin: float, obstacle_margin: float, step: float = 0.05) -> bool:
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(2, int(np.ceil(np.linalg.norm(b - a) / step)) + 1)
    return all(_point_clear(layout, a + s * (b - a), wall_margin, obstacle_margin) for s in np.linspace(0, 1, n))


def _p_of(wp) -> np.ndarray:
    return np.array([wp[0], wp[1], -wp[2]], float)


def _timed_spline(points, yaws, speeds, sc: Scenario) -> SplineSegment:
    """Quintic spline through ``points`` (n,3) with knot spacing from distance / speed and yaw change /
    yaw rate, stretched until peak speed, acceleration and yaw rate respect the scenario's limits."""
    points = np.asarray(points, float)
    yaws = np.asarray(yaws, float)
    yr_max = math.radians(sc.max_yaw_rate_dps)
    dts = []
    for i in range(len(points) - 1):
        L = float(np.linalg.norm(points[i + 1] - points[i]))
        dts.append(max(L / speeds[i], abs(yaws[i + 1] - yaws[i]) / (0.6 * yr_max), 0.8))
    dts = np.array(dts)
    for _ in range(12):
        knots = np.concatenate([[0.0], np.cumsum(dts)])
        seg = SplineSegment(knots, points, yaws)
        tt = np.linspace(knots[0], knots[-1], max(200, int(20 * (knots[-1] - knots[0]))))
        _, v, a, _, yr = seg.evaluate(tt)
        f = max(np.linalg.norm(v, axis=1).max() / sc.max_speed_mps,
                math.sqrt(np.linalg.norm(a, axis=1).max() / sc.max_accel_mps2),
                np.abs(yr).max() / yr_max)
        if f <= 1.0:
            return seg
        dts = dts * min(f * 1.05, 2.0)
    return seg


def _wander_extend(sc: Scenario, layout: Layout, rng: np.random.Generator, pts: list, yaws: list,
                   speeds: list, dts: list, budget_s: float, yaw0: float) -> None:
    """Append random legs through free space to ``pts``/``yaws``/``speeds``/``dts`` (in place) until
    the nominal flight time ``sum(dts)`` reaches ``budget_s``. Dead ends step back one waypoint."""
    w = sc.wander
    extra = 0.15  # straight legs keep extra clearance so the smooth spline between them stays clear
    yr_nom = 0.6 * math.radians(sc.max_yaw_rate_dps)
    heading = yaws[-1] if len(pts) < 2 else math.atan2(pts[-1][1] - pts[-2][1], pts[-1][0] - pts[-2][0])
    backtracks = 0
    while sum(dts) < budget_s:
        for attempt in range(100):
            spread = min(math.pi, math.radians(w.turn_max_deg) * (1.0 + attempt / 25.0))
            h = heading + rng.uniform(-spread, spread)
            L = rng.uniform(w.leg_min_m, w.leg_max_m)
            alt = rng.uniform(w.altitude_min_m, w.altitude_max_m)
            cand = np.array([pts[-1][0] + L * math.cos(h), pts[-1][1] + L * math.sin(h), -alt])
            if _segment_clear(layout, pts[-1], cand, sc.wall_margin_m + extra, sc.obstacle_margin_m + extra):
                break
        else:
            # dead end: step back one waypoint and try again from there
            backtracks += 1
            if len(pts) < 2 or backtracks > 200:
                raise ValueError(f"scenario {sc.name!r}: cannot find a free leg from {pts[-1].round(2).tolist()}")
            pts.pop(), yaws.pop(), speeds.pop(), dts.pop()
            heading += math.pi
            continue
        heading = h
        target = h + rng.uniform(-1.0, 1.0) * math.radians(w.yaw_offset_max_deg) if sc.yaw == "velocity" else yaw0
        yaw = yaws[-1] + wrap(target - yaws[-1])
        v = rng.uniform(w.speed_min_mps, w.speed_max_mps)
        dist = float(np.linalg.norm(cand - pts[-1]))
        dts.append(max(dist / v, abs(yaw - yaws[-1]) / yr_nom, 0.8))
        pts.append(cand)
        yaws.append(yaw)
        speeds.append(v)


def _wander_plan(sc: Scenario, layout: Layout, rng: np.random.Generator, p_air, yaw0: float, t_start: float,
                 budget_s: float) -> SplineSegment:
    """A clear wander spline: draw legs, fit the spline, and where it comes too close to something,
    drop the legs from just before that point on and draw them again."""
    pts, yaws, speeds, dts = [np.asarray(p_air, float)], [yaw0], [], []
    for _ in range(100):
        _wander_extend(sc, layout, rng, pts, yaws, speeds, dts, budget_s, yaw0)
        seg = _retime(_timed_spline(np.array(pts), np.array(yaws), speeds, sc), t_start)
        tt = np.arange(seg.t0, seg.t1, 0.05)
        ok = reference_clear(layout, seg.evaluate(tt)[0], sc.wall_margin_m, sc.obstacle_margin_m)
        if ok.all():
            return seg
        leg = int(np.searchsorted(seg.knots, tt[~ok][0], side="right")) - 1
        keep = max(1, leg)  # keep waypoints 0..leg-1, redraw from there
        del pts[keep:], yaws[keep:], speeds[keep - 1:], dts[keep - 1:]
    raise ValueError(f"scenario {sc.name!r}: no clear wander path found")


def build_plan(sc: Scenario, seed: int | None = None) -> tuple[ReferencePlan, np.ndarray]:
    """The reference plan of a scenario and the initial state x0 (14,). ``seed`` overrides
    ``sc.seed`` (only ``wander`` draws random numbers)."""
    layout = get_layout(sc.layout)
    rng = np.random.default_rng(sc.seed if seed is None else seed)
    yaw0 = math.radians(sc.start_yaw_deg)
    sx, sy = sc.start
    p_air = np.array([sx, sy, -sc.altitude_m])
    segments = []
    t = 0.0
    if sc.takeoff:
        p_start = np.array([sx, sy, -sc.ground_height_m])
        segments.append(MinJerkSegment(0.0, sc.takeoff_duration_s, p_start, p_air, yaw0, yaw0))
        t = sc.takeoff_duration_s + sc.hold_s
    else:
        p_start = p_air
    x0 = state_from(p_start, _quat_yaw(yaw0))

    if sc.kind == "waypoints":
        p_prev, yaw_prev = p_air, yaw0
        for wp in sc.waypoints:
            p = _p_of(wp)
            d = p - p_prev
            if sc.yaw == "waypoints":
                target = math.radians(wp[3])
            elif sc.yaw == "velocity" and np.hypot(d[0], d[1]) > 0.2:
                target = math.atan2(d[1], d[0])
            else:
                target = yaw_prev if sc.yaw != "fixed" else yaw0
            yaw = yaw_prev + wrap(target - yaw_prev)
            T = min_jerk_duration(float(np.linalg.norm(d)), yaw - yaw_prev, sc.speed_mps,
                                  math.radians(sc.max_yaw_rate_dps), sc.max_accel_mps2)
            segments.append(MinJerkSegment(t, T, p_prev, p, yaw_prev, yaw))
            t += T + sc.hold_s
            p_prev, yaw_prev = p, yaw
    elif sc.kind == "loop":
        pts = [p_air] + [_p_of(wp) for wp in sc.waypoints]
        yaws = [yaw0]
        for i in range(1, len(pts)):
            if sc.yaw == "waypoints":
                target = math.radians(sc.waypoints[i - 1][3])
            elif sc.yaw == "velocity":
                nxt = pts[min(i + 1, len(pts) - 1)]
                d = nxt - pts[i - 1]
                target = math.atan2(d[1], d[0]) if np.hypot(d[0], d[1]) > 0.2 else yaws[-1]
            else:
                target = yaw0
            yaws.append(yaws[-1] + wrap(target - yaws[-1]))
        seg = _timed_spline(pts, yaws, [sc.speed_mps] * (len(pts) - 1), sc)
        segments.append(_retime(seg, t))
    elif sc.kind == "wander":
        budget = sc.duration_s - t - 2.0
        if budget > 1.0:  # otherwise the flight is too short to wander: it just hovers
            segments.append(_wander_plan(sc, layout, rng, p_air, yaw0, t, budget))

    if not segments:  # hover without take-off: hold where it starts
        segments.append(MinJerkSegment(0.0, 1.0, p_air, p_air, yaw0, yaw0))
    plan = ReferencePlan(segments)
    # every reference point after take-off must be clear
    t_air = sc.takeoff_duration_s if sc.takeoff else 0.0
    tt = np.arange(t_air, max(t_air, min(plan.t_end, sc.duration_s)) + 1e-9, 0.05)
    ok = reference_clear(layout, plan.evaluate(tt)[0], sc.wall_margin_m, sc.obstacle_margin_m)
    if not ok.all():
        bad = plan.evaluate(tt[~ok][:1])[0][0]
        raise ValueError(f"scenario {sc.name!r}: the reference at t = {tt[~ok][0]:.2f} s, p_W = "
                         f"{bad.round(2).tolist()} comes closer than wall_margin_m = {sc.wall_margin_m} / "
                         f"obstacle_margin_m = {sc.obstacle_margin_m} to the room, or leaves 0.5-2.5 m altitude")
    return plan, x0


def _retime(seg: SplineSegment, t0: float) -> SplineSegment:
    """A spline segment re-based to start at ``t0`` (same shape)."""
    seg.shift(t0 - seg.t0)
    return seg


def _quat_yaw(yaw: float) -> np.ndarray:
    return np.array([0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)])


# --------------------------------------------------------------------------------------------
# Flight
# --------------------------------------------------------------------------------------------
def _sines(rng: np.random.Generator, t: np.ndarray, std_rate: float, h: Handheld):
    """A zero-mean sum of ``h.components`` sinusoids (value, first and second derivative at ``t``)
    whose derivative has standard deviation ``std_rate`` (over a long time)."""
    f = rng.uniform(h.freq_min_hz, h.freq_max_hz, h.components)
    ph = rng.uniform(0.0, 2 * math.pi, h.components)
    w = 2 * math.pi * f
    a = std_rate / math.sqrt(0.5 * float(np.sum(w ** 2)))  # var of sum a w cos(.) = a^2 sum w^2 / 2
    arg = w[None, :] * t[:, None] + ph[None, :]
    x = (a * np.sin(arg)).sum(1)
    dx = (a * w * np.cos(arg)).sum(1)
    ddx = (-a * w * w * np.sin(arg)).sum(1)
    return x, dx, ddx


def handheld_trajectory(sc: Scenario, vehicle: VehicleConfig, seed: int | None = None,
                        rate_hz: float = 1000.0) -> Trajectory:
    """The prescribed motion of ``kind = "handheld"`` (:class:`Handheld`) on the grid ``k / rate_hz``:
    kinematics only (no dynamics, no controller). ``omega_B`` from the ZYX Euler rates,
    ``omega_B = [dphi - dpsi s_th, dth c_phi + dpsi s_phi c_th, -dth s_phi + dpsi c_phi c_th]``;
    ``a_B = R_WB^T (a_W - [0, 0, g])`` (specific force, NED)."""
    from shared.geometry import quat_from_euler_zyx

    h = sc.handheld
    rng = np.random.default_rng(sc.seed if seed is None else seed)
    t = time_grid(rate_hz, sc.duration_s)
    rr, rp, ry = (math.radians(v) for v in h.rate_std_dps)
    roll, droll, _ = _sines(rng, t, rr, h)
    pitch, dpitch, _ = _sines(rng, t, rp, h)
    yaw, dyaw, _ = _sines(rng, t, ry, h)
    pitch = pitch + math.radians(h.pitch0_deg)
    yaw = yaw + math.radians(sc.start_yaw_deg)
    p0 = np.array([sc.start[0], sc.start[1], -sc.altitude_m])
    P, V, A = [], [], []
    for _ in range(3):
        x, dx, ddx = _sines(rng, t, h.speed_std_mps, h)
        P.append(x), V.append(dx), A.append(ddx)
    p_W = p0[None, :] + np.stack(P, 1)
    v_W = np.stack(V, 1)
    a_W = np.stack(A, 1)
    sp, cp = np.sin(roll), np.cos(roll)
    st, ct = np.sin(pitch), np.cos(pitch)
    omega_B = np.stack([droll - dyaw * st, dpitch * cp + dyaw * sp * ct, -dpitch * sp + dyaw * cp * ct], 1)
    q = np.stack([quat_from_euler_zyx(a, b, c) for a, b, c in zip(roll, pitch, yaw)])
    q = q * np.where(q[:, 3:4] < 0, -1.0, 1.0)
    from tools.sim.vehicle import quat_to_rot_batch

    R = quat_to_rot_batch(q)
    g = np.array([0.0, 0.0, vehicle.airframe.gravity])
    v_B = np.einsum("kji,kj->ki", R, v_W)
    a_B = np.einsum("kji,kj->ki", R, a_W - g[None, :])
    layout = get_layout(sc.layout)
    bad = ~reference_clear(layout, p_W[::50], sc.wall_margin_m, sc.obstacle_margin_m)
    if bad.any():
        raise ValueError(f"scenario {sc.name!r}: the hand-held camera comes closer than wall_margin_m / "
                         f"obstacle_margin_m to the room at p_W = {p_W[::50][bad][0].round(2).tolist()}")
    return Trajectory(t=t, p_W=p_W, q_WB_xyzw=q, v_B=v_B, omega_B=omega_B, a_B=a_B)


def fly(scenario: Scenario, vehicle: VehicleConfig, seed: int | None = None, rate_hz: float = 1000.0,
        *, control_rate_hz: float = 200.0, gains: ControllerGains | None = None,
        dynamics: DynamicsParams | None = None) -> Trajectory:
    """Fly ``scenario`` closed-loop on truth; returns the true trajectory on the grid ``k / rate_hz``
    (s) for ``scenario.duration_s``. ``vehicle`` supplies the airframe (gravity, mu/m); apply the
    scenario's ``vehicle_overrides`` first with :func:`effective_vehicle`. ``seed`` overrides
    ``scenario.seed``. The flight is deterministic: same inputs, identical arrays. A ``handheld``
    scenario is not flown: its prescribed motion (:func:`handheld_trajectory`)."""
    if scenario.kind == "handheld":
        return handheld_trajectory(scenario, vehicle, seed, rate_hz)
    plan, x0 = build_plan(scenario, seed)
    params = dynamics or DynamicsParams.from_airframe(vehicle.airframe)
    controller = Controller(gains, mu_over_m=vehicle.airframe.mu_over_m, gravity=vehicle.airframe.gravity)
    x0[13] = params.gravity
    return fly_plan(plan, controller, params, x0, scenario.duration_s, rate_hz, control_rate_hz)

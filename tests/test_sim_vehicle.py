"""Vehicle dynamics, controller, scenarios and fly(): checked against shared/MODEL.md's dynamics by finite
differences, against closed-form steady states, and against the room geometry."""

from __future__ import annotations

import math
from pathlib import Path

import msgspec
import numpy as np
import pytest

from shared.config import ConfigError, VehicleConfig
from shared.geometry import euler_zyx_from_quat, quat_from_euler_zyx, quat_to_rot, so3_log
from tools.sim.controller import Controller, MinJerkSegment, Reference
from tools.sim.layouts import get_layout
from tools.sim.scenarios import (Scenario, build_plan, builtin_names, effective_vehicle, fly, load_scenario,
                                 reference_clear)
from tools.sim.sensors import sample_times
from tools.sim.vehicle import (DynamicsParams, Trajectory, derivative, fly_plan, integrate,
                               state_from)

G = 9.80665
MU = 0.3
VEH = VehicleConfig()


@pytest.fixture(scope="module")
def flights() -> dict[str, Trajectory]:
    return {name: fly(load_scenario(name), effective_vehicle(load_scenario(name))) for name in builtin_names()}


def _yaw(traj: Trajectory) -> np.ndarray:
    R = traj.R_WB
    return np.unwrap(np.arctan2(R[:, 1, 0], R[:, 0, 0]))


# --------------------------------------------------------------------------------------------
# Dynamics kernel
# --------------------------------------------------------------------------------------------
def test_derivative_matches_model_md():
    """The numba derivative equals shared/MODEL.md's v_B' = v_B x w + R^T g - D v_B + [0,0,a_z], p' = R v,
    q' = 1/2 q (x) [w; 0], written independently with numpy/shared.geometry."""
    rng = np.random.default_rng(0)
    prm = DynamicsParams()
    D = np.diag([MU, MU, 0.0])
    for _ in range(20):
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        v, w = rng.standard_normal(3), 0.5 * rng.standard_normal(3)
        f = 9.0 + rng.standard_normal()
        x = state_from(rng.standard_normal(3), q, v, w, f)
        u = np.concatenate([w + 0.01 * rng.standard_normal(3), [f + 0.1]])
        dx = derivative(x, u, prm)
        R = quat_to_rot(q)
        assert np.allclose(dx[0:3], R @ v)
        wx, wy, wz = w
        Omega = 0.5 * np.array([[0, wz, -wy, wx], [-wz, 0, wx, wy], [wy, -wx, 0, wz], [-wx, -wy, -wz, 0]])
        assert np.allclose(dx[3:7], Omega @ q)  # Hamilton q (x) [w; 0] for xyzw storage
        assert np.allclose(dx[7:10], np.cross(v, w) + R.T @ [0, 0, G] - D @ v + [0, 0, -f])
        assert np.allclose(dx[10:13], (u[:3] - w) / prm.tau_rate)  # small rate errors: below the bound
        assert np.isclose(dx[13], (u[3] - f) / prm.tau_thrust)


def test_rate_response_first_order_and_bounded():
    prm = DynamicsParams()
    x0 = state_from([0, 0, -1])
    # small step: first-order lag, 63 % after tau
    X = integrate(x0, [0.1, 0, 0, G], prm, 1e-3, 50)
    assert abs(X[-1, 10] / 0.1 - (1 - math.exp(-1))) < 2e-3
    # large step: angular acceleration saturates at alpha_max
    X = integrate(x0, [3.0, 0, 3.0, G], prm, 1e-3, 20)
    assert np.isclose(X[-1, 10], 20e-3 * prm.alpha_max_xy, rtol=1e-6)
    assert np.isclose(X[-1, 12], 20e-3 * prm.alpha_max_z, rtol=1e-6)


def test_free_fall_and_hover_closed_form():
    prm = DynamicsParams()
    # zero thrust: free fall (thrust state held at 0), z = z0 + g t^2 / 2
    X = integrate(state_from([0, 0, -2], thrust=0.0), [0, 0, 0, 0.0], prm, 1e-3, 500)
    assert np.isclose(X[-1, 2], -2 + 0.5 * G * 0.5 ** 2, atol=1e-9)
    # hover thrust: stays put
    X = integrate(state_from([0, 0, -1]), [0, 0, 0, G], prm, 1e-3, 1000)
    assert np.allclose(X[-1, :3], [0, 0, -1], atol=1e-12)


# --------------------------------------------------------------------------------------------
# Flights: specific-force identity, hover, steady flight, waypoints
# --------------------------------------------------------------------------------------------
def test_specific_force_identity_finite_differences(flights):
    """a_B (the accelerometer truth) from finite differences of the flown states alone:
    a_B = v_B' - v_B x omega - R^T g_W; it must equal the recorded a_B, whose x, y are -(mu/m) v."""
    tr = flights["manual"]
    dt = tr.t[1] - tr.t[0]
    sl = slice(1, len(tr) - 1)
    dv = (tr.v_B[2:] - tr.v_B[:-2]) / (2 * dt)
    R = tr.R_WB[sl]
    a_fd = dv - np.cross(tr.v_B[sl], tr.omega_B[sl]) - np.einsum("kji,j->ki", R, [0, 0, G])
    assert np.max(np.abs(a_fd - tr.a_B[sl])) < 5e-4  # measured 1.2e-4 (central-difference error)
    assert np.allclose(tr.a_B[:, :2], -MU * tr.v_B[:, :2], atol=1e-12)
    # the accelerometer z channel carries the thrust: about -g on average
    assert abs(tr.a_B[:, 2].mean() + G) < 0.05
    # kinematics: p' = R v_B, and R_k^T R_k+1 = Exp(omega dt) (to second order)
    dp = (tr.p_W[2:] - tr.p_W[:-2]) / (2 * dt)
    assert np.max(np.abs(dp - np.einsum("kij,kj->ki", R, tr.v_B[sl]))) < 1e-5
    Rall = tr.R_WB
    for k in range(1000, len(tr) - 1, 7919):
        w_fd = so3_log(Rall[k - 1].T @ Rall[k + 1]) / (2 * dt)
        assert np.allclose(w_fd, tr.omega_B[k], atol=1e-4)


def test_hover_holds_one_metre(flights):
    tr = flights["hover"]
    sc = load_scenario("hover")
    # starts at rest on its landing gear, 0.15 m above the take-off point
    assert np.allclose(tr.p_W[0], [0, 0, -sc.ground_height_m]) and np.allclose(tr.v_B[0], 0)
    held = tr.slice(sc.takeoff_duration_s + 2.0, sc.duration_s)
    err = np.linalg.norm(held.p_W - [0, 0, -1.0], axis=1)
    assert err.max() < 0.02
    assert np.abs(held.v_B).max() < 0.02
    assert np.allclose(held.a_B, [0, 0, -G], atol=0.02)
    assert abs(tr.duration - 30.0) < 1e-9


class ConstantVelocity:
    """Reference p = p0 + V t (W NED), v = V, a = 0, yaw fixed."""

    def __init__(self, p0, V, yaw=0.0):
        self.p0, self.V, self.yaw = np.asarray(p0, float), np.asarray(V, float), yaw

    def sample(self, times):
        return [Reference(self.p0 + self.V * t, self.V, np.zeros(3), self.yaw, 0.0) for t in times]


@pytest.mark.parametrize("speed,yaw", [(0.8, 0.0), (0.5, math.radians(30))])
def test_steady_forward_flight_drag_balance(speed, yaw):
    """In steady flight at speed V along the body x axis, drag must be balanced by tilting forward:
    tan(pitch) = -(mu/m) V / g (pitch nose-down in FRD), and the lateral accelerometer reads
    -(mu/m) v_x (from finite differences of the states, not from the recorded a_B)."""
    V = speed * np.array([math.cos(yaw), math.sin(yaw), 0.0])
    prm = DynamicsParams()
    ctl = Controller(mu_over_m=MU)
    x0 = state_from([0, 0, -1], quat_from_euler_zyx(0, 0, yaw))
    tr = fly_plan(ConstantVelocity([0, 0, -1], V, yaw), ctl, prm, x0, 12.0)
    st = tr.slice(8.0, 12.0)
    rpy = np.array([euler_zyx_from_quat(q) for q in st.q_WB_xyzw])
    assert np.allclose(rpy[:, 1], math.atan(-MU * speed / G), atol=2e-4)
    assert np.allclose(rpy[:, 0], 0, atol=2e-4)
    assert np.allclose(st.v_W, V, atol=1e-3)
    dt = 1e-3
    dv = (tr.v_B[2:] - tr.v_B[:-2]) / (2 * dt)
    sl = slice(1, -1)
    a_fd = dv - np.cross(tr.v_B[sl], tr.omega_B[sl]) - np.einsum("kji,j->ki", tr.R_WB[sl], [0, 0, G])
    m = (tr.t[sl] >= 8.0)
    assert np.allclose(a_fd[m, 0], -MU * speed * math.cos(math.atan(MU * speed / G)), atol=1e-3)
    assert np.allclose(a_fd[m, 1], 0, atol=1e-3)
    assert np.allclose(np.linalg.norm(a_fd[m], axis=1), G, atol=1e-3)


def test_controller_reaches_waypoints(flights):
    sc = load_scenario("waypoints")
    plan, _ = build_plan(sc)
    tr = flights["waypoints"]
    moves = [s for s in plan.segments if isinstance(s, MinJerkSegment)][1:]  # after take-off
    assert len(moves) == len(sc.waypoints)
    for wp, seg in zip(sc.waypoints, moves):
        k = np.searchsorted(tr.t, seg.t1 + 0.9 * sc.hold_s)
        assert np.linalg.norm(tr.p_W[k] - [wp[0], wp[1], -wp[2]]) < 0.03, wp
        assert np.linalg.norm(tr.v_B[k]) < 0.05
        yaw = math.atan2(quat_to_rot(tr.q_WB_xyzw[k])[1, 0], quat_to_rot(tr.q_WB_xyzw[k])[0, 0])
        assert abs((yaw - seg.yaw1 + math.pi) % (2 * math.pi) - math.pi) < math.radians(1.0)


def test_controller_takes_any_pose_estimate():
    """The controller reacts to the estimate it is given: an estimate 0.1 m too far north makes it
    command a pitch-up (to go south) from a level hover."""
    ctl = Controller(mu_over_m=MU)
    target = Reference.hold([0, 0, -1.0])
    ok = ctl.command(0.0, [0, 0, -1.0], [0, 0, 0, 1], [0, 0, 0], target)
    off = ctl.command(0.0, [0.1, 0, -1.0], [0, 0, 0, 1], [0, 0, 0], target)
    assert np.allclose(ok.omega_B, 0) and np.isclose(ok.thrust, G)
    assert off.omega_B[1] > 0.01 and abs(off.omega_B[0]) < 1e-12


# --------------------------------------------------------------------------------------------
# Scenarios: geometry, realism, coverage
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["hover", "manual", "waypoints", "loop"])
def test_scenario_stays_clear_of_the_room(flights, name):
    sc = load_scenario(name)
    tr = flights[name]
    layout = get_layout(sc.layout)
    assert abs(tr.duration - sc.duration_s) < 1e-9
    air = tr.t >= sc.takeoff_duration_s
    # after take-off: >= 0.8 m from walls, >= 0.6 m from boxes, 0.5-2.5 m above the floor
    assert reference_clear(layout, tr.p_W[air][::10], 0.8, 0.6).all()
    # take-off (straight up from the clear take-off point): clear of boxes by 0.5 m
    assert all(layout.is_free(p, 0.5) for p in tr.p_W[~air][::10])
    speed = np.linalg.norm(tr.v_B, axis=1)
    tilt = np.degrees(np.arccos(np.clip(tr.R_WB[:, 2, 2], -1, 1)))
    assert speed.max() <= 1.0 + 1e-6
    assert tilt.max() < 15.0


def test_manual_covers_path_yaw_and_keyframes(flights):
    tr = flights["manual"]
    path = np.sum(np.linalg.norm(np.diff(tr.p_W, axis=0), axis=1))
    yaw = _yaw(tr)
    assert path >= 20.0
    assert np.sum(np.abs(np.diff(yaw))) >= 6.0  # total yaw travelled, rad
    assert np.ptp(tr.p_W[:, 0]) > 3.0 and np.ptp(tr.p_W[:, 1]) > 2.0  # it goes places
    speed = np.linalg.norm(tr.v_B, axis=1)
    assert 0.3 <= speed[tr.t > 5].mean() <= 1.0
    # keyframes with the paper's thresholds (0.25 m, 0.15 rad) at camera frames (15 Hz)
    cam = tr.sample(sample_times(15.0, tr.duration))
    cy = _yaw(cam)
    kp, ky, n = cam.p_W[0], cy[0], 0
    for p, y in zip(cam.p_W, cy):
        if np.linalg.norm(p - kp) > 0.25 or abs(y - ky) > 0.15:
            kp, ky, n = p, y, n + 1
    assert n >= 60


def test_loop_returns_past_the_start(flights):
    sc = load_scenario("loop")
    tr = flights["loop"]
    horiz = np.linalg.norm(tr.p_W[:, :2] - sc.start, axis=1)
    t_far = tr.t[np.argmax(horiz)]
    assert horiz.max() > 2.5
    back = (tr.t > t_far) & (horiz < 0.1)
    assert back.any()  # passes within 10 cm of the take-off point later
    assert horiz[-1] > 1.0  # ... and goes on past it
    assert np.sum(np.linalg.norm(np.diff(tr.p_W, axis=0), axis=1)) > 15.0


def test_fly_same_seed_identical_different_seed_differs():
    sc = msgspec.structs.replace(load_scenario("manual"), duration_s=15.0)
    a = fly(sc, VEH, seed=5)
    b = fly(sc, VEH, seed=5)
    c = fly(sc, VEH, seed=6)
    for f in ("p_W", "q_WB_xyzw", "v_B", "omega_B", "a_B"):
        assert np.array_equal(getattr(a, f), getattr(b, f))
    assert np.abs(a.p_W - c.p_W).max() > 0.1


def test_fly_uses_airframe_drag():
    sc = msgspec.structs.replace(load_scenario("waypoints"), duration_s=12.0)
    veh = effective_vehicle(msgspec.structs.replace(sc, vehicle_overrides={"airframe.mu_over_m": 0.5}))
    assert veh.airframe.mu_over_m == 0.5
    tr = fly(sc, veh)
    assert np.allclose(tr.a_B[:, :2], -0.5 * tr.v_B[:, :2])
    assert np.abs(tr.v_B[:, :2]).max() > 0.3


# --------------------------------------------------------------------------------------------
# Trajectory container
# --------------------------------------------------------------------------------------------
def test_trajectory_sample_and_pose(flights):
    tr = flights["loop"]
    on_grid = tr.sample(tr.t[100:110])
    assert np.allclose(on_grid.p_W, tr.p_W[100:110], atol=1e-12)
    assert np.allclose(np.abs(np.sum(on_grid.q_WB_xyzw * tr.q_WB_xyzw[100:110], axis=1)), 1.0, atol=1e-12)
    T = tr.pose(5000)
    assert np.allclose(T[:3, :3], quat_to_rot(tr.q_WB_xyzw[5000])) and np.allclose(T[:3, 3], tr.p_W[5000])
    # slerp: halfway between two attitudes 90 deg apart in yaw is 45 deg
    q = np.array([quat_from_euler_zyx(0, 0, 0), quat_from_euler_zyx(0, 0, math.pi / 2)])
    z = np.zeros((2, 3))
    two = Trajectory(t=np.array([0.0, 1.0]), p_W=np.array([[0, 0, 0], [1, 2, 3.0]]), q_WB_xyzw=q, v_B=z,
                     omega_B=z, a_B=z)
    mid = two.sample([0.5])
    assert np.allclose(quat_to_rot(mid.q_WB_xyzw[0]), quat_to_rot(quat_from_euler_zyx(0, 0, math.pi / 4)))
    assert np.allclose(mid.p_W[0], [0.5, 1.0, 1.5])
    with pytest.raises(ValueError, match="outside the trajectory"):
        two.sample([1.5])


def test_camera_sampling_on_flight(flights):
    tr = flights["manual"]
    cam_t = sample_times(15.0, tr.duration)
    cam = tr.sample(cam_t)
    assert len(cam) == 80 * 15 + 1 and np.array_equal(cam.t, np.arange(len(cam_t)) / 15.0)
    assert np.allclose(np.linalg.norm(cam.q_WB_xyzw, axis=1), 1.0)
    # interpolated positions agree with the finer truth to well below a millimetre
    k = np.searchsorted(tr.t, cam_t[1:-1])
    assert np.max(np.linalg.norm(cam.p_W[1:-1] - tr.p_W[k], axis=1)) < 1e-3


# --------------------------------------------------------------------------------------------
# Scenario files
# --------------------------------------------------------------------------------------------
def test_builtin_scenarios_load():
    names = builtin_names()
    assert {"hover", "manual", "waypoints", "loop"} <= set(names)
    for n in names:
        sc = load_scenario(n)
        assert sc.name == n and sc.layout == "room"
    assert load_scenario("manual").kind == "wander" and load_scenario("manual").duration_s == 80.0
    assert load_scenario("hover").altitude_m == 1.0


def test_unknown_scenario_lists_names():
    with pytest.raises(ConfigError, match="unknown scenario 'hovr'.*hover.*loop.*manual.*waypoints"):
        load_scenario("hovr")


@pytest.mark.parametrize("text,pattern", [
    ('kind = "hover"\nduraton_s = 5\n', r"bad\.toml.*duraton_s"),
    ('kind = "hover"\naltitude_m = 3.5\n', r"bad\.toml.*altitude_m"),
    ('kind = "waypoints"\nwaypoints = [[1, 1, 4.0]]\n', r"bad\.toml.*waypoints\[0\] altitude"),
    ('kind = "hover"\nvehicle_overrides = {"imu.rate_hzz" = 200}\n', r"bad\.toml.*vehicle_overrides.*rate_hzz"),
    ('kind = "hover"\nlayout = "garage"\n', r"bad\.toml.*unknown layout 'garage'"),
    ('kind = "hover"\n[wander]\nleg_min_m = -1\n', r"bad\.toml.*wander\.leg_min_m"),
    ('kind = "hover"\nduration_s = \n', r"bad\.toml: not valid TOML"),
])
def test_bad_scenario_file_names_file_and_key(tmp_path: Path, text, pattern):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=pattern):
        load_scenario(str(p))


def test_scenario_file_by_path_and_overrides(tmp_path: Path):
    p = tmp_path / "mine.toml"
    p.write_text('kind = "hover"\nduration_s = 5.0\naltitude_m = 1.5\n'
                 'vehicle_overrides = {"imu.rate_hz" = 1000.0, "camera.width" = 320}\n')
    sc = load_scenario(str(p))
    assert sc.name == "mine"
    veh = effective_vehicle(sc)
    assert veh.imu.rate_hz == 1000.0 and veh.camera.width == 320
    tr = fly(sc, veh)
    assert abs(tr.p_W[-1, 2] + 1.5) < 0.02
    with pytest.raises(ConfigError, match="scenario file not found"):
        load_scenario(str(tmp_path / "missing.toml"))


def test_plan_through_an_obstacle_is_rejected():
    sc = Scenario(name="bad", kind="waypoints", duration_s=20.0, waypoints=[[1.1, 0.6, 1.0]])  # the pillar
    with pytest.raises(ValueError, match="scenario 'bad'.*obstacle_margin_m"):
        build_plan(sc)


def test_takeoff_false_starts_hovering_and_short_flights_work():
    sc = msgspec.structs.replace(load_scenario("manual"), takeoff=False, duration_s=3.0, altitude_m=1.2)
    tr = fly(sc, VEH)
    assert np.allclose(tr.p_W[0], [0, 0, -1.2]) and np.allclose(tr.a_B[0], [0, 0, -G])
    assert len(tr) == 3001
    short = fly(msgspec.structs.replace(load_scenario("loop"), duration_s=1.0), VEH)
    assert len(short) == 1001 and short.p_W[-1, 2] < -0.15  # climbing

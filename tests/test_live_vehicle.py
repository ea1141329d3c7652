"""The live simulated vehicle (tools/sim/live.py), stepped in simulated time in this process: its
flight controller's modes and failsafe, collisions against the true room, the sensor streams; the
front end's sensor sources (frontend/sources.py); bad input on the new command lines."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from frontend.controller import Controller, Reference
from shared.messages import BodyRateCommand, CameraInfo, ImuSample, RgbdFrame, SonarSample, VehicleStatus

G = 9.80665


@pytest.fixture(scope="module")
def hall():
    from tools.sim.world import build_world

    return build_world("hall", seed=0)


def make_vehicle(hall, render=False, width=64, height=48, **kw):
    from tools.sim.live import LiveVehicle, load_live_scenario
    from tools.sim.simulate import prepare

    sc, veh = prepare(load_live_scenario("demo"), width=width, height=height)
    return LiveVehicle(sc, veh, 0, world=hall, render=render, **kw)


def fly_on_truth(v, t_end: float, target, latency: float = 0.03, period: float = 0.02, stale: float = 0.0,
                 stop_at: float | None = None, max_speed: float = 0.5):
    """A stand-in autopilot: the controller on the vehicle's true state towards ``target`` (W) at
    up to ``max_speed`` m/s, a command every ``period`` s stamped ``stale`` s old, arriving
    ``latency`` s after it was computed; no commands after ``stop_at``. Steps the vehicle to ``t_end``."""
    from frontend.controller import ControllerGains

    ctl = Controller(ControllerGains(max_speed_xy=max_speed), mu_over_m=0.3)
    t = v.t
    while t < t_end - 1e-9:
        if stop_at is None or t < stop_at:
            x = v.x
            c = ctl.command(t, x[0:3], x[3:7], x[7:10], Reference.hold(target))
            seq = int(round(t * 1000)) + 1  # grows across calls
            v.command(BodyRateCommand(t=t - stale, omega_B=c.omega_B.tolist(), thrust=c.thrust, seq=seq), t + latency)
        t = round(t + period, 9)
        v.advance(t)


def mode_times(v) -> dict[str, float]:
    return {m: t for t, m in v.modes}


def test_failsafe_brakes_holds_and_lands_when_commands_stop(hall):
    v = make_vehicle(hall)
    fly_on_truth(v, 1.0, v.p_start)  # take over
    assert v.mode == "offboard"
    target = v.p_start + np.array([3.0, 0.0, 0.0])
    fly_on_truth(v, 6.0, target, stop_at=4.0)  # cruising north at 0.5 m/s when the commands stop
    T = v.truth_arrays()
    i_stop = np.searchsorted(T["t"], 4.0)
    speed_at_stop = np.linalg.norm(T["v_B"][i_stop])
    assert speed_at_stop > 0.2
    v.advance(14.0)
    m = mode_times(v)
    last_rx = 4.0 - 0.02 + 0.03  # the last command arrived then
    assert m["failsafe"] == pytest.approx(last_rx + v.command_timeout_s, abs=0.006)
    assert m["landing"] == pytest.approx(m["failsafe"] + v.failsafe_hover_s, abs=0.006)
    assert v.counts["late_command_ticks"] > 0  # levelled between the last command and the failsafe
    T = v.truth_arrays()
    t, p, vel = T["t"], T["p_W"], T["v_B"]
    fs, ld = m["failsafe"], m["landing"]
    hover = (t >= fs + 2.0) & (t < ld)
    assert np.linalg.norm(vel[hover][:, :2], axis=1).max() < 0.05  # stopped
    z_fs = np.interp(fs, t, p[:, 2])
    assert np.abs(p[(t >= fs) & (t < ld), 2] - z_fs).max() < 0.05  # held the height
    assert v.mode == "landed" and p[-1, 2] == pytest.approx(-v.ground_height_m, abs=0.011)
    assert np.linalg.norm(vel[-1]) == 0.0
    # the touchdown is gentle and seen by the IMU: no jump in the true velocity at any sample
    assert np.abs(np.diff(vel, axis=0)).max() < 0.05
    drift = np.linalg.norm(p[-1, :2] - p[i_stop, :2])
    assert drift < 0.4 + speed_at_stop * v.command_timeout_s
    assert not v.collisions and v.min_clearance[0] > v.radius_m


def test_a_short_gap_in_the_commands_levels_without_failsafe(hall):
    from shared.geometry import quat_to_rot

    v = make_vehicle(hall)
    fly_on_truth(v, 1.0, v.p_start)
    fly_on_truth(v, 2.0, v.p_start + np.array([1.0, 0.5, 0.0]))  # accelerating: tilted
    fly_on_truth(v, 2.6, v.p_start, stop_at=2.0)  # 0.6 s without commands (< the 1 s timeout)
    R = quat_to_rot(v.x[3:7])
    assert v.mode == "offboard" and math.degrees(math.acos(min(1.0, R[2, 2]))) < 1.0  # level
    fly_on_truth(v, 5.0, v.p_start)  # the commands are back: it flies on
    assert v.mode == "offboard" and np.linalg.norm(v.x[0:3] - v.p_start) < 0.5


def test_takes_over_only_on_fresh_commands(hall):
    v = make_vehicle(hall)
    fly_on_truth(v, 2.0, v.p_start, stale=0.3)  # a front end still catching up: stale estimates
    assert v.mode == "waiting" and v.commands > 50
    fly_on_truth(v, 2.5, v.p_start)
    m = mode_times(v)
    assert v.mode == "offboard" and 2.0 + 10 * 0.02 - 0.02 <= m["offboard"] <= 2.0 + 10 * 0.02 + 0.04


def test_a_collision_is_counted_once_where_the_truth_says(hall):
    """Commanded through the partition wall: one collision, with the wall, at the moment the true
    centre comes within the radius of it (the simulator's exact distance to the geometry)."""
    v = make_vehicle(hall)
    fly_on_truth(v, 1.0, v.p_start)
    fly_on_truth(v, 14.0, np.array([2.0, -1.0, -1.0]), max_speed=1.0)  # straight north, through the partition
    assert len(v.collisions) == 1
    c = v.collisions[0]
    assert c.obstacle == "box:partition-west"
    T = v.truth_arrays()
    d, _ = hall.clearance(T["p_W"])
    first = T["t"][np.argmax(d < v.radius_m)]
    assert c.t == pytest.approx(first, abs=0.011)  # (checked every 5 ms, truth rows every 10 ms)
    assert hall.clearance(c.p_W)[0][0] < v.radius_m and c.min_clearance_m < v.radius_m
    assert abs(c.p_W[0] - (0.9 - v.radius_m)) < 0.02  # the wall's south face is at north 0.9 m


def test_sensor_streams(hall):
    """One second at hover with noise-free sensors: the rates, the message types in time order, and
    values equal to the truth (gyro 0, specific force -g, sonar = height above the floor)."""
    from tools.sim.live import LiveVehicle, load_live_scenario
    from tools.sim.simulate import prepare

    sc, veh = prepare(load_live_scenario("demo"), width=64, height=48)
    quiet = msgspec.structs.replace(
        veh, imu=msgspec.structs.replace(veh.imu, gyro_noise_density=0.0, accel_noise_density=0.0, gyro_bias_walk=0.0,
                                         accel_bias_walk=0.0),
        sonar=msgspec.structs.replace(veh.sonar, noise_std=0.0, dropout_prob=0.0, outlier_prob=0.0))
    v = LiveVehicle(sc, quiet, 0, world=hall, render=True)
    out = v.advance(1.0)
    kinds = [type(m).__name__ for _, m in out]
    assert kinds.count("ImuSample") == 100 and kinds.count("SonarSample") == 40
    assert kinds.count("RgbdFrame") == 15 and kinds.count("VehicleStatus") == 2 and kinds.count("CameraInfo") == 1
    times = [m.t for _, m in out]
    assert times == sorted(times)
    imu = [m for _, m in out if isinstance(m, ImuSample)]
    assert np.allclose([m.gyro for m in imu], 0.0, atol=1e-9) and np.allclose([m.accel for m in imu], [0, 0, -G], atol=1e-9)
    assert np.allclose([m.t for m in imu], np.arange(100) / 100.0)
    sonar = [m for _, m in out if isinstance(m, SonarSample)]
    assert np.allclose([m.range for m in sonar], sc.altitude_m, atol=1e-6)
    frames = [m for _, m in out if isinstance(m, RgbdFrame)]
    assert (frames[0].width, frames[0].height) == (64, 48) and [f.seq for f in frames] == list(range(15))
    d = frames[0].depth_m()
    assert np.nanmin(d) > 0.4 and np.isfinite(d).mean() > 0.9
    info = next(m for _, m in out if isinstance(m, CameraInfo))
    assert (info.width, info.fx) == (64, quiet.camera.fx) and np.allclose(np.reshape(info.T_BC, (4, 4)), quiet.camera.T_BC)
    st = next(m for _, m in out if isinstance(m, VehicleStatus))
    assert st.mode == "waiting" and st.collisions == 0
    topics = {t for t, _ in out}
    assert topics == {"vehicle/imu", "vehicle/sonar", "vehicle/rgbd", "vehicle/status", "vehicle/camera_info"}


def test_imu_noise_has_the_configured_density(hall):
    """20 s at hover: gyro and accelerometer noise standard deviations are density * sqrt(rate)
    (bias walk off), within 5 % (the estimate's own spread is 1 % for 6000 samples)."""
    v = make_vehicle(hall)
    c = v.vehicle.imu
    v.imu_noise.cfg = msgspec.structs.replace(c, gyro_bias_walk=0.0, accel_bias_walk=0.0)
    out = v.advance(20.0)
    imu = [m for _, m in out if isinstance(m, ImuSample)]
    g = np.array([m.gyro for m in imu])
    a = np.array([m.accel for m in imu]) - [0.0, 0.0, -G]
    assert g.std() == pytest.approx(c.gyro_noise_density * math.sqrt(c.rate_hz), rel=0.05)
    assert a.std() == pytest.approx(c.accel_noise_density * math.sqrt(c.rate_hz), rel=0.05)


def test_truth_and_config_files(hall, tmp_path):
    from shared.bag import read_truth
    from shared.config import VehicleConfig, load

    v = make_vehicle(hall)
    fly_on_truth(v, 2.0, v.p_start)
    v.write_config(tmp_path)
    v.write(tmp_path)
    T = read_truth(tmp_path)
    assert np.allclose(T["t"], np.arange(200) / 100.0) and np.allclose(T["p_W"][0], v.p_start)
    assert np.allclose(np.linalg.norm(T["q_WB_xyzw"], axis=1), 1.0)
    assert load(tmp_path / "vehicle.toml", VehicleConfig) == v.vehicle
    assert (tmp_path / "collisions.csv").read_text().startswith("t,t_end,north,east,down,obstacle")


def test_live_vehicle_rejects_bad_settings(hall):
    with pytest.raises(ValueError, match="radius_m"):
        make_vehicle(hall, radius_m=0.0)
    with pytest.raises(ValueError, match="command_timeout_s"):
        make_vehicle(hall, command_timeout_s=-1.0)


# --------------------------------------------------------------------------------------------
# Sensor sources
# --------------------------------------------------------------------------------------------
class FakeBus:
    def __init__(self):
        self.subs = {}

    def subscribe(self, topic, cb, kind=None):
        self.subs[topic] = cb


def test_zenoh_source_puts_swapped_messages_back_in_time_order():
    from frontend.sources import ZenohSource, camera_info_of
    from shared.config import VehicleConfig

    veh = VehicleConfig()
    bus = FakeBus()
    src = ZenohSource(bus, veh, tick_s=0.01, reorder_s=0.01)
    imu = lambda t: ImuSample(t=t, gyro=[0.0] * 3, accel=[0.0, 0.0, -G])  # noqa: E731
    bus.subs["vehicle/camera_info"](camera_info_of(veh))
    for m in (imu(0.01), imu(0.03), SonarSample(t=0.025, range=1.0), imu(0.02), imu(0.04)):  # zenoh threads swap
        bus.subs["vehicle/imu" if isinstance(m, ImuSample) else "vehicle/sonar"](m)
    got = []
    for m in src:
        if m is None:
            break
        got.append(m.t)
    assert got == [0.01, 0.02, 0.025, 0.03, 0.04]
    s = src.stats()["received"]
    assert s["reordered"] == 2 and s.get("late", 0) == 0 and s["ImuSample"] == 4 and s["camera_info"] == 1
    src.close()
    with pytest.raises(StopIteration):
        next(src)


def test_zenoh_source_stops_on_a_camera_that_contradicts_vehicle_toml():
    from frontend.sources import SourceError, ZenohSource, camera_info_of
    from shared.config import VehicleConfig

    veh = VehicleConfig()
    bus = FakeBus()
    src = ZenohSource(bus, veh, tick_s=0.01)
    other = msgspec.structs.replace(veh, camera=msgspec.structs.replace(veh.camera, width=320, height=240))
    bus.subs["vehicle/camera_info"](camera_info_of(other))
    with pytest.raises(SourceError, match="320 x 240 images, vehicle.toml says 640 x 480"):
        next(src)


def test_bag_source_plays_a_recording_in_order(tmp_path):
    from frontend.sources import BagSource, SensorSource
    from shared.bag import read_bag
    from tools.sim.simulate import simulate

    rec = tmp_path / "rec"
    simulate("hover", rec, duration_s=1.0, width=64, height=48, progress=False)
    src = BagSource(rec, rate=0)
    assert isinstance(src, SensorSource)
    got = list(src)
    ref = list(read_bag(rec))
    assert [type(m) for m in got] == [type(m) for m in ref] and [m.t for m in got] == [m.t for m in ref]
    assert src.stats()["received"]["ImuSample"] == sum(isinstance(m, ImuSample) for m in ref)
    with pytest.raises(ValueError, match="rate"):
        BagSource(rec, rate=-1)


# --------------------------------------------------------------------------------------------
# Bad input on the new command lines: one line, exit code 2
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("argv,pattern", [
    (["frontend"], "give a recording folder INPUT, or --live"),
    (["frontend", "--live"], "--live needs --vehicle"),
    (["autopilot", "--vehicle", "/nonexistent/vehicle.toml"], "cannot read configuration"),
    (["vehicle", "--out", "{tmp}/v", "--scenario", "nosuch"], "unknown scenario 'nosuch'"),
    (["vehicle", "--out", "{tmp}/v", "--radius", "-1"], "radius_m must be positive"),
    (["demo", "--seed", "-1"], "--seed must be >= 0"),
    (["demo", "--goal-timeout", "0"], "--goal-timeout must be positive"),
    (["demo", "--out", "{full}"], "not empty"),
])
def test_bad_command_lines(tmp_path, capsys, argv, pattern):
    from tools.cli import main

    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("keep me")
    argv = [a.format(tmp=tmp_path, full=tmp_path / "full") for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and pattern in err[0], err
    assert (tmp_path / "full" / "x").read_text() == "keep me"

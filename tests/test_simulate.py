"""``relnav simulate`` end to end on short flights (3.5 s at 160 x 120, plus a few 640 x 480 frames).

References independent of the writer: rosbags' AnyReader for the file contents, the simulator's
own truth (truth.csv, the world's ray caster) for what the sensors must show, integer-nanosecond
stamps for the rates, and byte comparison of two runs.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from shared.bag import TRUTH_COLUMNS, read_bag, read_mocap, read_truth, read_vehicle
from shared.config import load, VehicleConfig
from shared.geometry import quat_to_rot
from shared.messages import ImuSample, RgbdFrame, SonarSample
from tools.cli import main as cli_main
from tools.sim.scenarios import load_scenario
from tools.sim.simulate import SimulationError, simulate

DUR, SEED, W, H = 3.5, 7, 160, 120
FILES = {"flight.mcap", "metadata.yaml", "truth.csv", "vehicle.toml", "scenario.toml", "mocap.tum"}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    a = simulate("manual", root / "a" / "flight", duration_s=DUR, seed=SEED, width=W, height=H, progress=False)
    # Re-run from the written scenario.toml (no overrides): must reproduce the flight byte for byte.
    b = simulate(a.out_dir / "scenario.toml", root / "b" / "flight", progress=False)
    c = simulate("manual", root / "c" / "flight", duration_s=DUR, seed=SEED + 1, width=W, height=H, progress=False)
    return a, b, c


def raw(path):
    out: dict[str, list] = {}
    with AnyReader([path]) as r:
        for conn, log_ns, data in r.messages():
            out.setdefault(conn.topic, []).append((log_ns, r.deserialize(data, conn.msgtype)))
    return out


def stamp(m) -> int:
    return m.header.stamp.sec * 10**9 + m.header.stamp.nanosec


def test_files_topics_and_exact_rates(runs):
    a, _, _ = runs
    assert {p.name for p in a.out_dir.iterdir()} == FILES
    msgs = raw(a.out_dir)
    v = read_vehicle(a.out_dir)
    for topic, rate in [("/imu", v.imu.rate_hz), ("/sonar", v.sonar.rate_hz), ("/mocap/pose", v.mocap.rate_hz),
                        ("/camera/color/image_raw", v.camera.rate_hz), ("/camera/depth/image_raw", v.camera.rate_hz),
                        ("/camera/camera_info", v.camera.rate_hz)]:
        st = [stamp(m) for _, m in msgs[topic]]
        n = int(math.floor(DUR * rate + 1e-9)) + 1  # samples at k / rate for t in [0, DUR]
        assert st == [round(k * 1e9 / rate) for k in range(n)], topic
    assert len(msgs["/tf_static"]) == 1
    assert a.counts == {t: len(m) for t, m in msgs.items()}
    assert a.frames == len(msgs["/camera/color/image_raw"]) == 53


def test_written_vehicle_toml_is_complete_and_a_bag_draft_is_too(runs, tmp_path):
    """vehicle.toml has every key (no default taken), and shared.bag.vehicle_from_bag drafts a
    complete file from the bag alone with the written size, intrinsics, mounting and rates."""
    from shared.bag import vehicle_from_bag
    from shared.config import dump, load_vehicle

    a, _, _ = runs
    v, defaults = load_vehicle(a.out_dir / "vehicle.toml")
    assert defaults == [] and (v.camera.width, v.camera.fx) == (W, 525.0 * W / 640)
    draft, notes = vehicle_from_bag(a.out_dir)
    back, defaults = load_vehicle(dump(draft, tmp_path / "vehicle.toml"))
    assert defaults == [] and back == draft
    assert draft.camera.K == pytest.approx(v.camera.K) and np.allclose(draft.camera.T_BC, v.camera.T_BC, atol=1e-12)
    assert (draft.imu.rate_hz, draft.sonar.rate_hz, draft.camera.rate_hz) == pytest.approx(
        (v.imu.rate_hz, v.sonar.rate_hz, v.camera.rate_hz))
    assert any("noise" in n for n in notes)  # what the bag cannot tell is said


def test_truth_csv_rows_match_imu_samples(runs):
    a, _, _ = runs
    assert (a.out_dir / "truth.csv").read_text().splitlines()[0].split(",") == TRUTH_COLUMNS
    tr = read_truth(a.out_dir)
    imu_t = [stamp(m) for _, m in raw(a.out_dir)["/imu"]]
    assert [round(t * 1e9) for t in tr["t"]] == imu_t
    assert tr["p_W"].shape == (len(imu_t), 3) and tr["b_a"].shape == (len(imu_t), 3)
    np.testing.assert_allclose(np.linalg.norm(tr["q_WB_xyzw"], axis=1), 1.0, atol=1e-9)
    # The mocap topic (ENU / FLU in the bag) read back into NED / FRD lands on the truth.
    mc = read_mocap(a.out_dir)
    idx = np.searchsorted(np.round(tr["t"] * 1e9), np.round(mc["t"] * 1e9))
    np.testing.assert_allclose(tr["t"][idx], mc["t"], atol=1e-9)
    assert np.max(np.abs(mc["p_W"] - tr["p_W"][idx])) < 0.005
    dots = np.abs(np.sum(mc["q_WB_xyzw"] * tr["q_WB_xyzw"][idx], axis=1))
    assert np.min(dots) > math.cos(0.01 / 2)  # within 0.01 rad


def test_vehicle_toml_round_trips_and_matches_bag(runs):
    a, _, _ = runs
    v = load(a.out_dir / "vehicle.toml", VehicleConfig)
    assert v == read_vehicle(a.out_dir)
    # 640 x 480 scaled to 160 x 120 keeps the field of view: f / 4, centre at the new image centre.
    assert (v.camera.width, v.camera.height) == (W, H)
    assert v.camera.fx == pytest.approx(VehicleConfig().camera.fx * W / 640)
    assert (v.camera.cx, v.camera.cy) == pytest.approx(((W - 1) / 2, (H - 1) / 2))
    _, info = raw(a.out_dir)["/camera/camera_info"][0]
    np.testing.assert_allclose(info.k.reshape(3, 3), v.camera.K)
    sc = load_scenario(str(a.out_dir / "scenario.toml"))
    assert (sc.duration_s, sc.seed, sc.name) == (DUR, SEED, "manual")


def test_imu_at_rest_reads_minus_g_frd_plus_g_flu(tmp_path):
    """Hovering still (no take-off): the accelerometer reads the thrust's specific force, -g along
    FRD z after read_bag, +g along FLU z in the raw ROS message."""
    (tmp_path / "still.toml").write_text('kind = "hover"\ntakeoff = false\nduration_s = 0.5\nseed = 3\n')
    res = simulate(tmp_path / "still.toml", tmp_path / "still", width=32, height=24, progress=False)
    v = read_vehicle(res.out_dir)
    g = v.airframe.gravity
    tr = read_truth(res.out_dir)
    assert np.max(np.linalg.norm(tr["v_B"], axis=1)) < 1e-3  # really at rest
    ros = [m for _, m in raw(res.out_dir)["/imu"]]
    imu = [m for m in read_bag(res.out_dir) if isinstance(m, ImuSample)]
    n = len(imu)
    assert n == len(ros) == 51
    z_flu = np.mean([m.linear_acceleration.z for m in ros])
    acc = np.mean([m.accel for m in imu], axis=0)
    b_a = tr["b_a"].mean(axis=0)
    tol = 4 * v.imu.accel_noise_density * math.sqrt(v.imu.rate_hz) / math.sqrt(n) + 1e-3
    assert z_flu + b_a[2] == pytest.approx(g, abs=tol)  # FLU z = -(FRD z)
    np.testing.assert_allclose(acc - b_a, [0.0, 0.0, -g], atol=tol)
    gyro = np.mean([m.gyro for m in imu], axis=0) - tr["b_g"].mean(axis=0)
    np.testing.assert_allclose(gyro, 0.0, atol=4 * v.imu.gyro_noise_density * math.sqrt(v.imu.rate_hz / n) + 1e-4)


def test_reader_stats_and_sonar(runs):
    a, _, _ = runs
    r = read_bag(a.out_dir, read_vehicle(a.out_dir))
    msgs = list(r)
    s = r.stats
    assert s.imu == s.messages["/imu"] and s.rgbd == a.frames
    assert s.sonar + s.sonar_skipped == s.messages["/sonar"]
    assert (s.unpaired_color, s.unpaired_depth, s.malformed) == (0, 0, {})
    tr = read_truth(a.out_dir)
    # Sonar is the range along body z to the floor: the altitude -z over the tilt (R_WB)_zz.
    son = [m for m in msgs if isinstance(m, SonarSample)]
    i = np.searchsorted(np.round(tr["t"] * 1e9), np.round(np.array([m.t for m in son]) * 1e9))
    R = np.array([quat_to_rot(q) for q in tr["q_WB_xyzw"][i]])
    expect = -tr["p_W"][i, 2] / R[:, 2, 2]
    err = np.abs(np.array([m.range for m in son]) - expect)
    assert np.median(err) < 0.03


def test_camera_looking_north_sees_what_the_world_says(runs):
    """First frame: level, yaw 0 (from truth), so the optical axis is W north; depths read back
    from the bag agree with the world's ray caster through each pixel, including off-centre
    pixels (image x = east, image y = down when looking north)."""
    from tools.sim.world import build_world
    from tools.sim.simulate import WORLD_SEED

    a, _, _ = runs
    v = read_vehicle(a.out_dir)
    tr = read_truth(a.out_dir)
    frame = next(m for m in read_bag(a.out_dir) if isinstance(m, RgbdFrame))
    assert frame.t == 0.0
    T_WB = np.eye(4)
    T_WB[:3, :3] = quat_to_rot(tr["q_WB_xyzw"][0])
    T_WB[:3, 3] = tr["p_W"][0]
    T_WC = T_WB @ v.camera.T_BC
    np.testing.assert_allclose(T_WC[:3, 2], [1.0, 0.0, 0.0], atol=1e-6)  # optical z = north
    np.testing.assert_allclose(T_WC[:3, 0], [0.0, 1.0, 0.0], atol=1e-6)  # image x = east
    world = build_world(load_scenario(str(a.out_dir / "scenario.toml")).layout, seed=WORLD_SEED)
    depth = frame.depth_m()
    Kinv = np.linalg.inv(v.camera.K)
    us, vs = np.meshgrid(np.linspace(8, W - 9, 7), np.linspace(8, H - 9, 7))
    px = np.stack([us.ravel(), vs.ravel()], axis=1).round().astype(int)
    d_C = (Kinv @ np.c_[px, np.ones(len(px))].T).T  # z = 1: ray length per unit z-depth
    d_W = d_C @ T_WC[:3, :3].T
    origins = np.tile(T_WC[:3, 3], (len(px), 1))
    t_hit, _, _ = world.raycast(origins, d_W / np.linalg.norm(d_W, axis=1, keepdims=True))
    z_true = np.asarray(t_hit, float) / np.linalg.norm(d_C, axis=1)
    z_img = depth[px[:, 1], px[:, 0]]
    ok = np.isfinite(z_img) & (z_true > v.camera.depth_min + 0.1) & (z_true < v.camera.depth_max - 0.1)
    assert ok.sum() >= 20
    sigma = v.camera.depth_noise_a + v.camera.depth_noise_b * (z_true[ok] - 0.4) ** 2
    close = np.abs(z_img[ok] - z_true[ok]) < 4 * sigma + 0.002
    assert close.mean() > 0.9
    # The centre ray straight north, compared with the world along W north.
    c = (int(round(v.camera.cx)), int(round(v.camera.cy)))
    t_north, _, _ = world.raycast(T_WC[:3, 3][None], np.array([[1.0, 0.0, 0.0]]))
    patch = depth[c[1] - 1:c[1] + 2, c[0] - 1:c[0] + 2]
    assert np.nanmedian(patch) == pytest.approx(float(np.asarray(t_north).ravel()[0]), abs=0.05)


def test_same_seed_byte_identical_different_seed_differs(runs):
    a, b, c = runs
    for name in sorted(FILES):
        assert (a.out_dir / name).read_bytes() == (b.out_dir / name).read_bytes(), name
    for name in ("flight.mcap", "truth.csv", "mocap.tum"):
        assert (a.out_dir / name).read_bytes() != (c.out_dir / name).read_bytes(), name
    ia = [m for m in read_bag(a.out_dir) if isinstance(m, ImuSample)]
    ic = [m for m in read_bag(c.out_dir) if isinstance(m, ImuSample)]
    assert len(ia) == len(ic) and ia[0].accel != ic[0].accel


def test_non_empty_out_dir_is_refused_and_untouched(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("precious")
    with pytest.raises(SimulationError, match="not empty"):
        simulate("hover", out, duration_s=0.2, width=32, height=24, progress=False)
    rc = cli_main(["simulate", "--scenario", "hover", "--duration", "0.2", "--out", str(out), "--quiet"])
    assert rc == 2
    assert "not empty" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["notes.txt"] and (out / "notes.txt").read_text() == "precious"
    assert [p.name for p in tmp_path.iterdir()] == ["mine"]  # no staging left behind


def test_cli_writes_into_empty_dir_and_prints_where(tmp_path, capsys):
    out = tmp_path / "empty"
    out.mkdir()
    rc = cli_main(["simulate", "--scenario", "hover", "--duration", "0.3", "--width", "32", "--height", "24",
                   "--imu-rate", "200", "--out", str(out), "--quiet", "--camera-profile", "ideal"])
    assert rc == 0
    text = capsys.readouterr().out
    assert str(out) in text and "truth.csv" in text
    assert {p.name for p in out.iterdir()} == FILES - {"flight.mcap"} | {"empty.mcap"}
    imu = [m for m in read_bag(out) if isinstance(m, ImuSample)]
    assert [round(m.t * 1e9) for m in imu] == [k * 5_000_000 for k in range(61)]
    assert cli_main(["simulate", "--scenario", "nosuch", "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert "unknown scenario" in capsys.readouterr().err
    for bad, msg in [(["--width", "8"], "camera.width"), (["--imu-rate", "5000"], "imu-rate"), (["--seed", "-1"], "seed"),
                     (["--camera-profile", "foo"], "unknown camera profile")]:
        assert cli_main(["simulate", "--scenario", "hover", "--out", str(tmp_path / "new" / "x"), "--quiet", *bad]) == 2
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "new").exists()  # no folder made for a mistake


def test_default_size_frames(tmp_path):
    res = simulate("hover", tmp_path / "full", duration_s=0.2, progress=False)
    frames = [m for m in read_bag(res.out_dir, read_vehicle(res.out_dir)) if isinstance(m, RgbdFrame)]
    assert len(frames) == 4 and (frames[0].width, frames[0].height) == (640, 480)
    v = read_vehicle(res.out_dir)
    assert v.camera == VehicleConfig().camera
    for f in frames:
        col = f.color_array()
        assert col.std() > 10  # textured, not blank
        assert np.isfinite(f.depth_m()).mean() > 0.5


def test_motion_blur_renders_over_the_exposure(tmp_path):
    """With exposure_s > 0 the frame at t is rendered over the poses at t and t + exposure: frame
    15 (t = 1.0 s, climbing) equals a re-render from truth.csv's poses at 1.00 s and 1.03 s, and
    not the unblurred render at 1.00 s."""
    from tools.sim.render import Renderer
    from tools.sim.simulate import WORLD_SEED
    from tools.sim.world import build_world

    (tmp_path / "blur.toml").write_text('kind = "hover"\nduration_s = 1.1\nseed = 5\n'
                                        '[vehicle_overrides]\n"camera.exposure_s" = 0.03\n')
    res = simulate(tmp_path / "blur.toml", tmp_path / "blur", width=W, height=H, progress=False)
    v = read_vehicle(res.out_dir)
    assert v.camera.exposure_s == 0.03
    k = 15
    frame = [m for m in read_bag(res.out_dir) if isinstance(m, RgbdFrame)][k]
    assert round(frame.t * 1e9) == 10**9
    tr = read_truth(res.out_dir)

    def T_WC(t):
        i = int(np.argmin(np.abs(tr["t"] - t)))
        assert abs(tr["t"][i] - t) < 1e-9
        T = np.eye(4)
        T[:3, :3] = quat_to_rot(tr["q_WB_xyzw"][i])
        T[:3, 3] = tr["p_W"][i]
        return T @ v.camera.T_BC

    renderer = Renderer(build_world("room", seed=WORLD_SEED), v.camera)

    def replay(blur: bool) -> np.ndarray:
        # the camera's stream: SeedSequence(seed).spawn(4)[3]; frames draw a pose-independent amount
        rng = np.random.default_rng(np.random.SeedSequence(5).spawn(4)[3])
        for _ in range(k):
            renderer.render_sensor(T_WC(0.0), rng)
        rgb, _ = renderer.render_sensor(T_WC(1.0), rng, T_WC_end=T_WC(1.03) if blur else None)
        return rgb.astype(float)

    got = frame.color_array().astype(float)
    err_blur = np.abs(got - replay(True)).mean()
    err_sharp = np.abs(got - replay(False)).mean()
    assert err_blur < 0.5 and err_sharp > 2 * err_blur + 0.2

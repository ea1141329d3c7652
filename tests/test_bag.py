"""ROS 2 bag writer and reader (shared/bag.py) on synthetic data.

Independent references: rosbags' own AnyReader for what is in the file, ROS conventions written
out by hand (REP-103 axes: ENU x=east y=north z=up, FLU y=left z=up; optical z forward x right
y down; REP-117 +inf = no return), and integer nanosecond stamps k * 10**7 for 100 Hz.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from shared.bag import (
    TRUTH_COLUMNS, BagError, BagReader, BagWriter, TopicMap, read_bag, read_mocap, read_truth, read_vehicle,
    vehicle_from_bag, write_truth,
)
from shared.config import VehicleConfig, dump, merge_overrides
from shared.geometry import quat_from_euler_zyx, quat_to_rot, yaw_of
from shared.messages import ImuSample, RgbdFrame, SonarSample

G = 9.80665
W, H = 40, 30


def small_vehicle(**over) -> VehicleConfig:
    base = {"camera.width": W, "camera.height": H, "camera.cx": (W - 1) / 2, "camera.cy": (H - 1) / 2,
            "camera.fx": 30.0, "camera.fy": 30.0}
    base.update(over)
    return merge_overrides(VehicleConfig(), base)


def frame_arrays(k: int):
    rng = np.random.default_rng(k)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 5.0, (H, W)).astype(np.float32)
    depth[rng.random((H, W)) < 0.1] = np.nan
    return rgb, depth


def write_synthetic(path: Path, vehicle: VehicleConfig, n_imu=250, n_sonar=20, n_frames=6, n_mocap=10):
    """IMU at rest (specific force -g along FRD z) at 100 Hz, sonar, frames at 15 Hz, mocap."""
    with BagWriter(path, vehicle) as w:
        for k in range(n_imu):
            w.write_imu(k / 100, [0.01, 0.02, 0.03], [0.0, 0.0, -G])
        for k in range(n_sonar):
            w.write_sonar(k / 40, 1.0 + 0.01 * k)
        for k in range(n_frames):
            w.write_rgbd(k / 15, *frame_arrays(k))
        for k in range(n_mocap):
            w.write_mocap(k / 100, [1.0, 2.0, -1.5], quat_from_euler_zyx(0.0, 0.0, math.radians(30)))
    return path


def raw_messages(path: Path):
    """{topic: [(log_ns, msg)]} through rosbags' AnyReader (no relnav code)."""
    out: dict[str, list] = {}
    with AnyReader([path]) as r:
        for conn, log_ns, raw in r.messages():
            out.setdefault(conn.topic, []).append((log_ns, r.deserialize(raw, conn.msgtype)))
    return out


def stamp(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    v = small_vehicle(**{"imu.latency_s": 0.002, "camera.latency_s": 0.05, "sonar.latency_s": 0.01})
    return write_synthetic(tmp_path_factory.mktemp("b") / "flight", v), v


# ---------------------------------------------------------------------------------------------
def test_counts_and_stamps_exact_by_anyreader(bag):
    path, v = bag
    raw = raw_messages(path)
    counts = {t: len(m) for t, m in raw.items()}
    assert counts == {"/imu": 250, "/sonar": 20, "/camera/color/image_raw": 6, "/camera/depth/image_raw": 6,
                      "/camera/camera_info": 6, "/mocap/pose": 10, "/tf_static": 1}
    assert [stamp(m) for _, m in raw["/imu"]] == [k * 10**7 for k in range(250)]
    # record time = stamp + latency
    assert [log for log, _ in raw["/imu"]] == [k * 10**7 + 2_000_000 for k in range(250)]
    assert [log - stamp(m) for log, m in raw["/camera/color/image_raw"]] == [50_000_000] * 6
    assert [stamp(m) for _, m in raw["/sonar"]] == [k * 25_000_000 for k in range(20)]


def test_relnav_reader_counts_rates_and_stats(bag):
    path, v = bag
    r = read_bag(path, v)
    msgs = list(r)
    imu = [m for m in msgs if isinstance(m, ImuSample)]
    assert [round(m.t * 1e9) for m in imu] == [k * 10**7 for k in range(250)]
    assert len([m for m in msgs if isinstance(m, SonarSample)]) == 20
    assert len([m for m in msgs if isinstance(m, RgbdFrame)]) == 6
    s = r.stats
    assert (s.imu, s.sonar, s.rgbd, s.unpaired_color, s.unpaired_depth, s.malformed) == (250, 20, 6, 0, 0, {})
    assert s.messages["/imu"] == 250 and s.messages["/tf_static"] == 1


def test_imu_frames_rest_reads_minus_g_frd_and_plus_g_flu(bag):
    path, v = bag
    raw = raw_messages(path)["/imu"]
    m = raw[0][1]
    # REP-103 FLU: an IMU at rest measures the floor's push, up = +z.
    assert (m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z) == pytest.approx((0, 0, G))
    # FRD (0.01, 0.02, 0.03) rad/s is FLU (0.01, -0.02, -0.03): y and z flip.
    assert (m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z) == pytest.approx((0.01, -0.02, -0.03))
    assert m.header.frame_id == "imu_link"
    sigma_g = v.imu.gyro_noise_density * math.sqrt(v.imu.rate_hz)
    sigma_a = v.imu.accel_noise_density * math.sqrt(v.imu.rate_hz)
    np.testing.assert_allclose(m.angular_velocity_covariance.reshape(3, 3), np.eye(3) * sigma_g**2, rtol=1e-12)
    np.testing.assert_allclose(m.linear_acceleration_covariance.reshape(3, 3), np.eye(3) * sigma_a**2, rtol=1e-12)
    assert m.orientation_covariance[0] == -1.0
    s = next(x for x in read_bag(path) if isinstance(x, ImuSample))
    assert s.accel == pytest.approx([0.0, 0.0, -G])
    assert s.gyro == pytest.approx([0.01, 0.02, 0.03])


def test_images_decode_and_depth_round_trips_to_mm(bag):
    path, v = bag
    raw = raw_messages(path)
    frames = [m for m in read_bag(path) if isinstance(m, RgbdFrame)]
    for k, ((_, col), (_, dep), (_, info), fr) in enumerate(zip(raw["/camera/color/image_raw"],
                                                               raw["/camera/depth/image_raw"],
                                                               raw["/camera/camera_info"], frames)):
        rgb, depth = frame_arrays(k)
        assert col.encoding == "rgb8" and dep.encoding == "16UC1" and col.header.frame_id == "camera_color_optical_frame"
        np.testing.assert_array_equal(col.data.reshape(H, W, 3), rgb)
        mm = dep.data.view("<u2").reshape(H, W)
        holes = np.isnan(depth)
        assert np.all(mm[holes] == 0)
        np.testing.assert_array_equal(mm[~holes], np.round(depth[~holes] * 1000).astype(np.uint16))
        np.testing.assert_array_equal(fr.color_array(), rgb)
        np.testing.assert_array_equal(fr.depth_mm(), mm)
        assert np.nanmax(np.abs(fr.depth_m() - depth)) <= 0.0005 + 1e-6
        assert np.array_equal(np.isnan(fr.depth_m()), holes)
        assert round(fr.t * 1e9) == stamp(col) == stamp(dep) == stamp(info) == round(k / 15 * 1e9)
        np.testing.assert_allclose(info.k.reshape(3, 3), v.camera.K)
        assert (info.width, info.height) == (W, H)


def test_tf_static_follows_ros_conventions(bag):
    path, v = bag
    (_, tfm), = raw_messages(path)["/tf_static"]
    tf = {t.child_frame_id: t for t in tfm.transforms}
    assert {t.header.frame_id for t in tfm.transforms} == {"base_link"}
    assert set(tf) == {"imu_link", "camera_color_optical_frame", "sonar_link"}
    q = tf["imu_link"].transform.rotation
    assert (q.x, q.y, q.z, q.w) == pytest.approx((0, 0, 0, 1))
    c = tf["camera_color_optical_frame"].transform
    R = quat_to_rot([c.rotation.x, c.rotation.y, c.rotation.z, c.rotation.w])
    # Forward-looking camera: optical z = base x (forward), optical x = -base y (right), optical y = -base z (down).
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R @ [1, 0, 0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, -1], atol=1e-12)
    # camera at p_BC = (0.1, 0, 0.05) FRD -> (0.1, 0, -0.05) FLU
    assert (c.translation.x, c.translation.y, c.translation.z) == pytest.approx((0.1, 0.0, -0.05))
    s = tf["sonar_link"].transform.rotation
    np.testing.assert_allclose(quat_to_rot([s.x, s.y, s.z, s.w]) @ [1, 0, 0], [0, 0, -1], atol=1e-12)


def test_mocap_enu_flu_in_bag_ned_frd_after_reading(bag):
    path, v = bag
    _, m = raw_messages(path)["/mocap/pose"][0]
    p, q = m.pose.position, m.pose.orientation
    assert m.header.frame_id == "map"
    # NED (north 1, east 2, down -1.5) = ENU (east 2, north 1, up 1.5)
    assert (p.x, p.y, p.z) == pytest.approx((2.0, 1.0, 1.5))
    # Heading 30 deg east of north = 60 deg counter-clockwise from east.
    assert yaw_of(quat_to_rot([q.x, q.y, q.z, q.w])) == pytest.approx(math.radians(60))
    mc = read_mocap(path)
    assert len(mc["t"]) == 10
    np.testing.assert_allclose(mc["p_W"], np.tile([1.0, 2.0, -1.5], (10, 1)), atol=1e-12)
    np.testing.assert_allclose(np.abs(mc["q_WB_xyzw"] @ quat_from_euler_zyx(0, 0, math.radians(30))), 1.0, atol=1e-12)


def test_record_order_shows_latency_and_stamp_order_sorts(bag):
    path, v = bag
    lat = {ImuSample: 0.002, SonarSample: 0.01, RgbdFrame: 0.05}
    rec = list(read_bag(path))
    arrival = [m.t + lat[type(m)] for m in rec]
    assert all(b >= a - 1e-9 for a, b in zip(arrival, arrival[1:]))
    t_rec = [m.t for m in rec]
    assert any(b < a for a, b in zip(t_rec, t_rec[1:]))  # a late frame follows newer IMU samples
    first_frame = next(i for i, m in enumerate(rec) if isinstance(m, RgbdFrame))
    assert sum(isinstance(m, ImuSample) for m in rec[:first_frame]) == 5  # IMU t <= 0.048 arrived before
    st = list(read_bag(path, order="stamp"))
    assert [m.t for m in st] == sorted(m.t for m in st)
    assert sorted(map(repr, st)) == sorted(map(repr, rec))


def test_sonar_no_return_is_inf_and_skipped(tmp_path):
    v = small_vehicle()
    with BagWriter(tmp_path / "s", v) as w:
        for k, r in enumerate([1.0, math.inf, 7.5, 0.05, 2.0, math.nan]):
            w.write_sonar(k / 40, r)
    raw = [m for _, m in raw_messages(tmp_path / "s")["/sonar"]]
    assert [m.range for m in raw] == pytest.approx([1.0, math.inf, math.inf, -math.inf, 2.0, math.inf])
    assert all(m.radiation_type == 0 and m.min_range == pytest.approx(0.15) and m.max_range == pytest.approx(6.0)
               for m in raw)
    assert raw[0].header.frame_id == "sonar_link"
    r = read_bag(tmp_path / "s")
    out = list(r)
    assert [m.range for m in out] == pytest.approx([1.0, 2.0])
    assert r.stats.sonar_skipped == 4


# ---------------------------------------------------------------------------------------------
# Bags as real drivers record them
# ---------------------------------------------------------------------------------------------
def _driver_bag(path: Path):
    """A RealSense-like recording: IMU in an optical frame behind a TF chain, bgr8 colour with row
    padding, 32FC1 and big-endian 16UC1 depth on other topics, one colour without depth, one
    truncated image, one unsupported encoding."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types

    def hdr(ns, fid):
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                        frame_id=fid)

    def tfs(parent, child, q_xyzw, p=(0, 0, 0)):
        return T["geometry_msgs/msg/TransformStamped"](
            header=hdr(0, parent), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=p[0], y=p[1], z=p[2]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=q_xyzw[0], y=q_xyzw[1], z=q_xyzw[2], w=q_xyzw[3])))

    def image(ns, enc, h, w, step, data, big=0):
        return T["sensor_msgs/msg/Image"](header=hdr(ns, "camera_color_optical_frame"), height=h, width=w,
                                          encoding=enc, is_bigendian=big, step=step, data=np.asarray(data, np.uint8))

    rgb = np.arange(H * W * 3, dtype=np.uint8).reshape(H, W, 3)
    padded = np.zeros((H, W * 3 + 8), np.uint8)
    padded[:, : W * 3] = rgb[:, :, ::-1].reshape(H, -1)
    depth_m = np.linspace(0.5, 4.0, H * W, dtype=np.float32).reshape(H, W)
    depth_m[0, :5] = np.nan
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as wr:
        c = {k: wr.add_connection(t, m, typestore=ts) for k, t, m in [
            ("tf", "/tf_static", "tf2_msgs/msg/TFMessage"),
            ("imu", "/camera/imu", "sensor_msgs/msg/Imu"),
            ("col", "/camera/color/image_raw", "sensor_msgs/msg/Image"),
            ("dep", "/camera/aligned_depth_to_color/image_raw", "sensor_msgs/msg/Image"),
            ("info", "/camera/color/camera_info", "sensor_msgs/msg/CameraInfo")]}
        # base_link -> camera_link (0.1 m forward) -> camera_imu_optical_frame (x right, y down, z forward)
        s = 0.5
        tfm = T["tf2_msgs/msg/TFMessage"](transforms=[
            tfs("base_link", "camera_link", (0, 0, 0, 1), (0.1, 0, 0)),
            tfs("camera_link", "camera_imu_optical_frame", (-s, s, -s, s)),
            tfs("camera_link", "camera_color_optical_frame", (-s, s, -s, s), (0.0, -0.03, 0.0))])
        wr.write(c["tf"], 0, ts.serialize_cdr(tfm, "tf2_msgs/msg/TFMessage"))
        for k in range(10):
            ns = 10**9 + k * 5_000_000
            # At rest, upward specific force g is -y in the optical frame; yaw rate +0.2 rad/s (FLU z,
            # counter-clockwise from above) is -y too.
            imu = T["sensor_msgs/msg/Imu"](
                header=hdr(ns, "camera_imu_optical_frame"),
                orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=np.zeros(9),
                angular_velocity=T["geometry_msgs/msg/Vector3"](x=0.0, y=-0.2, z=0.0), angular_velocity_covariance=np.zeros(9),
                linear_acceleration=T["geometry_msgs/msg/Vector3"](x=0.0, y=-G, z=0.0), linear_acceleration_covariance=np.zeros(9))
            wr.write(c["imu"], ns, ts.serialize_cdr(imu, "sensor_msgs/msg/Imu"))
        t0, t1, t2, t3, t4 = (10**9 + k * 33_333_333 for k in range(5))
        info = T["sensor_msgs/msg/CameraInfo"](
            header=hdr(t0, "camera_color_optical_frame"), height=H, width=W, distortion_model="plumb_bob",
            d=np.zeros(5), k=np.array([31.0, 0, 19.0, 0, 32.0, 14.0, 0, 0, 1]), r=np.eye(3).reshape(9),
            p=np.zeros(12), binning_x=0, binning_y=0,
            roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
        wr.write(c["info"], t0, ts.serialize_cdr(info, "sensor_msgs/msg/CameraInfo"))
        wr.write(c["col"], t0, ts.serialize_cdr(image(t0, "bgr8", H, W, W * 3 + 8, padded.reshape(-1)), "sensor_msgs/msg/Image"))
        wr.write(c["dep"], t0 + 2_000_000, ts.serialize_cdr(image(t0, "32FC1", H, W, W * 4, depth_m.view(np.uint8).reshape(-1)), "sensor_msgs/msg/Image"))
        be = np.where(np.isnan(depth_m), 0, np.round(depth_m * 1000)).astype(">u2")
        wr.write(c["dep"], t1, ts.serialize_cdr(image(t1, "16UC1", H, W, W * 2, be.view(np.uint8).reshape(-1), big=1), "sensor_msgs/msg/Image"))
        wr.write(c["col"], t1 + 1_000_000, ts.serialize_cdr(image(t1, "rgb8", H, W, W * 3, rgb.reshape(-1)), "sensor_msgs/msg/Image"))
        wr.write(c["col"], t2, ts.serialize_cdr(image(t2, "rgb8", H, W, W * 3, rgb.reshape(-1)), "sensor_msgs/msg/Image"))  # no depth
        wr.write(c["col"], t3, ts.serialize_cdr(image(t3, "rgb8", H, W, W * 3, rgb.reshape(-1)[:100]), "sensor_msgs/msg/Image"))
        wr.write(c["col"], t4, ts.serialize_cdr(image(t4, "yuv422", H, W, W * 2, np.zeros(H * W * 2)), "sensor_msgs/msg/Image"))
    return rgb, depth_m


def test_reads_driver_bag_with_tf_chain_encodings_and_bad_frames(tmp_path):
    rgb, depth_m = _driver_bag(tmp_path / "rs")
    topics = TopicMap(imu="/camera/imu", depth="/camera/aligned_depth_to_color/image_raw")
    r = read_bag(tmp_path / "rs", topics=topics)
    out = list(r)
    imu = [m for m in out if isinstance(m, ImuSample)]
    frames = [m for m in out if isinstance(m, RgbdFrame)]
    assert len(imu) == 10
    for m in imu:
        assert m.accel == pytest.approx([0.0, 0.0, -G], abs=1e-9)  # FRD: -g along z at rest
        assert m.gyro == pytest.approx([0.0, 0.0, -0.2], abs=1e-12)  # counter-clockwise yaw is -z in FRD
    assert len(frames) == 2
    mm = np.where(np.isnan(depth_m), 0, np.round(depth_m * 1000)).astype(np.uint16)
    for f in frames:
        np.testing.assert_array_equal(f.color_array(), rgb)
        np.testing.assert_array_equal(f.depth_mm(), mm)
    s = r.stats
    assert s.rgbd == 2 and s.unpaired_color == 1 and s.unpaired_depth == 0
    assert sum(s.malformed.values()) == 2 and s.malformed["/camera/color/image_raw"] == 2
    assert any("yuv422" in x for x in s.reasons) and any("bytes" in x for x in s.reasons)
    # A bare .mcap file reads the same.
    mcap = next((tmp_path / "rs").glob("*.mcap"))
    assert len(list(read_bag(mcap, topics=topics))) == len(out)


def test_vehicle_from_driver_bag(tmp_path):
    _driver_bag(tmp_path / "rs")
    topics = TopicMap(imu="/camera/imu", camera_info="/camera/color/camera_info")
    v, notes = vehicle_from_bag(tmp_path / "rs", topics=topics)
    assert (v.camera.width, v.camera.height, v.camera.fx, v.camera.fy, v.camera.cx, v.camera.cy) == (W, H, 31, 32, 19, 14)
    assert v.imu.rate_hz == pytest.approx(200.0)
    # camera_link 0.1 m forward, colour optical 0.03 m right of it: FRD (0.1, 0.03, 0); looking forward.
    np.testing.assert_allclose(v.camera.p_BC, [0.1, 0.03, 0.0], atol=1e-12)
    np.testing.assert_allclose(v.camera.T_BC[:3, :3], [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-12)
    assert any("sonar" in n for n in notes)


def test_vehicle_from_own_bag_recovers_what_was_written(bag):
    path, v = bag
    got, _ = vehicle_from_bag(path)
    assert got.camera.K == pytest.approx(v.camera.K)
    np.testing.assert_allclose(got.camera.T_BC, v.camera.T_BC, atol=1e-12)
    assert (got.imu.rate_hz, got.camera.rate_hz, got.sonar.rate_hz) == pytest.approx((100.0, 15.0, 40.0))
    assert (got.sonar.min_range, got.sonar.max_range) == pytest.approx((v.sonar.min_range, v.sonar.max_range))


def test_vehicle_mismatch_is_a_clear_error(bag):
    path, v = bag
    wrong = merge_overrides(v, {"camera.width": 64, "camera.cx": 31.5})
    with pytest.raises(BagError, match="40x30.*64x30"):
        list(read_bag(path, wrong))


# ---------------------------------------------------------------------------------------------
# Bad files
# ---------------------------------------------------------------------------------------------
def test_truncated_corrupt_and_missing_bags_raise_naming_the_file(bag, tmp_path):
    path, v = bag
    cut = tmp_path / path.name
    shutil.copytree(path, cut)
    mcap = cut / f"{path.name}.mcap"
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    with pytest.raises(BagError, match=f"{mcap}.*(corrupt|truncated)"):
        list(read_bag(cut))
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a bag at all")
    with pytest.raises(BagError, match="junk.mcap"):
        list(read_bag(junk))
    with pytest.raises(BagError, match="nope.*no such bag"):
        list(read_bag(tmp_path / "nope"))
    with pytest.raises(BagError, match="empty_dir"):
        (tmp_path / "empty_dir").mkdir()
        list(read_bag(tmp_path / "empty_dir"))


def test_writer_never_overwrites(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "keep.txt").write_text("user data")
    with pytest.raises(BagError, match="exists"):
        with BagWriter(tmp_path / "x", small_vehicle()):
            pass
    assert (tmp_path / "x" / "keep.txt").read_text() == "user data"


def test_same_input_gives_byte_identical_bag(tmp_path):
    a = write_synthetic(tmp_path / "a" / "flight", small_vehicle(), n_imu=50, n_frames=2)
    b = write_synthetic(tmp_path / "b" / "flight", small_vehicle(), n_imu=50, n_frames=2)
    for name in ("flight.mcap", "metadata.yaml"):
        assert (a / name).read_bytes() == (b / name).read_bytes()


# ---------------------------------------------------------------------------------------------
# Files beside the bag
# ---------------------------------------------------------------------------------------------
def test_truth_csv_round_trip_and_errors(tmp_path):
    rng = np.random.default_rng(3)
    n = 37
    t = np.arange(n) / 100
    cols = dict(p_W=rng.normal(size=(n, 3)), q_WB_xyzw=rng.normal(size=(n, 4)), v_B=rng.normal(size=(n, 3)),
                b_g=rng.normal(size=(n, 3)) * 1e-3, b_a=rng.normal(size=(n, 3)) * 1e-2)
    write_truth(tmp_path / "truth.csv", t, **cols)
    header = (tmp_path / "truth.csv").read_text().splitlines()[0].split(",")
    assert header == TRUTH_COLUMNS and len(header) == 17
    tr = read_truth(tmp_path)
    assert [round(x * 1e9) for x in tr["t"]] == [k * 10**7 for k in range(n)]
    for k, a in cols.items():
        np.testing.assert_allclose(tr[k], a, rtol=1e-11, atol=1e-15)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "truth.csv").write_text("t,p_W_x\n0,1\n")
    with pytest.raises(BagError, match="truth.csv: missing column"):
        read_truth(bad)
    with pytest.raises(BagError, match="cannot read truth"):
        read_truth(tmp_path / "nothing" / "truth.csv")


def test_read_vehicle_round_trip_and_errors(tmp_path):
    v = small_vehicle(**{"imu.rate_hz": 400.0, "camera.latency_s": 0.03})
    dump(v, tmp_path / "vehicle.toml")
    assert read_vehicle(tmp_path) == v
    with pytest.raises(BagError, match="no vehicle.toml"):
        read_vehicle(tmp_path / "elsewhere")
    (tmp_path / "vehicle.toml").write_text("[imu]\nrate_hz = -3\n")
    with pytest.raises(BagError, match=r"vehicle.toml.*imu.rate_hz"):
        read_vehicle(tmp_path)


def test_stamp_order_reorder_window_is_bounded(tmp_path):
    """One message with an absurd stamp (0 s, recorded at 1.5 s) among 100 Hz IMU data: with a
    window long enough it is sorted first; with a short cap it is emitted late and counted."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types

    def imu(ns):
        return ts.serialize_cdr(T["sensor_msgs/msg/Imu"](
            header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                            frame_id="base_link"),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=np.zeros(9),
            angular_velocity=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0), angular_velocity_covariance=np.zeros(9),
            linear_acceleration=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=G), linear_acceleration_covariance=np.zeros(9)),
            "sensor_msgs/msg/Imu")

    with Writer(tmp_path / "odd", version=9, storage_plugin=StoragePlugin.MCAP) as wr:
        c = wr.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=ts)
        for k in range(100):
            ns = 10**9 + k * 10**7
            wr.write(c, ns, imu(ns))
            if k == 50:
                wr.write(c, ns, imu(0))
    full = read_bag(tmp_path / "odd", order="stamp")
    t_full = [m.t for m in full]
    assert t_full[0] == 0.0 and t_full == sorted(t_full) and full.stats.out_of_order == 0
    capped = BagReader(tmp_path / "odd", order="stamp", max_reorder_s=0.1)
    t_cap = [m.t for m in capped]
    assert len(t_cap) == 101 and capped.stats.out_of_order == 1
    # Emitted when the record time (1.5 s) minus the window (0.1 s) had passed stamps 1.00..1.39.
    assert t_cap.index(0.0) == 40
    assert full.stats.notes == []  # frame_id base_link: no tf needed, nothing assumed

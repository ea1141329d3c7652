"""ROS 2 bags (MCAP, through rosbags) <-> relnav's sensor messages, and the truth files beside them.

A recording directory written by ``relnav simulate`` is a rosbag2 bag (``metadata.yaml`` and
``<dir>.mcap``) with, beside it, ``truth.csv``, ``vehicle.toml``, ``scenario.toml`` and
``mocap.tum``. The bag holds standard message types in ROS conventions (REP-103, REP-105, REP-117):

| topic (default, see :class:`TopicMap`) | type | frame |
|---|---|---|
| ``/imu`` | sensor_msgs/msg/Imu | ``imu_link``, FLU |
| ``/sonar`` | sensor_msgs/msg/Range | ``sonar_link``, x along the beam (body down) |
| ``/camera/color/image_raw`` | sensor_msgs/msg/Image, rgb8 | ``camera_color_optical_frame`` |
| ``/camera/depth/image_raw`` | sensor_msgs/msg/Image, 16UC1 mm, 0 = no return | registered to colour |
| ``/camera/camera_info`` | sensor_msgs/msg/CameraInfo | one per colour frame |
| ``/mocap/pose`` | geometry_msgs/msg/PoseStamped | ``base_link`` (FLU) in ``map`` (ENU) |
| ``/tf_static`` | tf2_msgs/msg/TFMessage | base_link -> imu_link, camera, sonar |

relnav itself works in W = NED, B = FRD (``shared/MODEL.md``); conversions happen only here, with
``shared.geometry.R_ENU_NED`` / ``R_FLU_FRD``. Header stamps are the sensor's sample times; the
bag's record (log) time is the stamp plus that sensor's ``latency_s``, so reading in record order
shows late arrivals as a real recording would.

The reader (:func:`read_bag`) turns such a bag, or one recorded by real ROS 2 drivers, back into
:class:`shared.messages.ImuSample`, :class:`SonarSample` and :class:`RgbdFrame` in relnav frames.
IMU axes are taken from ``/tf_static`` (the IMU message's ``frame_id`` chained to ``base_link``)
when present, else the IMU is assumed to be mounted along ``base_link`` (FLU). The IMU's lever arm
is not compensated (B's origin is the IMU by definition). Anything malformed is skipped and counted
in :class:`ReadStats`; a corrupt or truncated bag raises :class:`BagError` naming the file.
"""

from __future__ import annotations

import csv
import heapq
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from shared import datasets
from shared.config import ConfigError, Section, VehicleConfig
from shared.geometry import (
    R_FLU_FRD,
    pose_enu_flu_from_ned_frd,
    pose_from_quat,
    pose_ned_frd_from_enu_flu,
    quat_from_rot,
    rot_y,
    se3,
)
from shared.messages import ImuSample, RgbdFrame, SonarSample

log = logging.getLogger("relnav.bag")

__all__ = [
    "BagError", "TopicMap", "FrameIds", "BagWriter", "ReadStats", "BagReader", "read_bag",
    "read_vehicle", "vehicle_from_bag", "read_truth", "write_truth", "read_mocap", "write_tum",
    "TRUTH_COLUMNS", "R_BASE_SONAR", "stamp_ns", "depth_mm_from_m",
]


class BagError(ValueError):
    """A bag or recording file is missing, corrupt or inconsistent; the message names the file."""


class TopicMap(Section):
    """Topic names. Defaults are what ``relnav simulate`` writes; change them for real drivers
    (e.g. RealSense: ``depth="/camera/aligned_depth_to_color/image_raw"``)."""

    imu: str = "/imu"
    sonar: str = "/sonar"
    color: str = "/camera/color/image_raw"
    depth: str = "/camera/depth/image_raw"
    camera_info: str = "/camera/camera_info"
    mocap: str = "/mocap/pose"
    tf_static: str = "/tf_static"


class FrameIds(Section):
    """TF frame names (REP-105): ``world`` is ENU, ``base`` is the FLU body frame at the IMU."""

    world: str = "map"
    base: str = "base_link"
    imu: str = "imu_link"
    camera: str = "camera_color_optical_frame"
    sonar: str = "sonar_link"


#: ``R_base_sonar``: a Range message's beam is the x axis of its frame; ours points body-down
#: (FLU -z), i.e. ``sonar_link`` is ``base_link`` pitched down 90 degrees (y kept, z forward).
R_BASE_SONAR = rot_y(np.pi / 2)

#: Columns of truth.csv: W NED, q_WB Hamilton xyzw with B FRD, v_B in B, IMU biases in B.
TRUTH_COLUMNS = [
    "t",
    "p_W_x", "p_W_y", "p_W_z",
    "q_WB_x", "q_WB_y", "q_WB_z", "q_WB_w",
    "v_B_x", "v_B_y", "v_B_z",
    "b_g_x", "b_g_y", "b_g_z",
    "b_a_x", "b_a_y", "b_a_z",
]
_TRUTH_GROUPS = {"t": slice(0, 1), "p_W": slice(1, 4), "q_WB_xyzw": slice(4, 8), "v_B": slice(8, 11),
                 "b_g": slice(11, 14), "b_a": slice(14, 17)}

# ROS 2's "infinite" duration as rosbag2 writes it in QoS profiles.
_INF_SEC, _INF_NSEC = 9223372036, 854775807
_SONAR_FOV_RAD = 0.35  # a typical ultrasonic cone (MaxBotix ~20 deg); informational only


def stamp_ns(t: float) -> int:
    """Seconds (float) -> integer nanoseconds, rounded (so ``k / 100`` s gives exactly ``k * 10**7``)."""
    return int(round(float(t) * 1e9))


def depth_mm_from_m(depth_m: np.ndarray) -> np.ndarray:
    """float metres (NaN / <= 0 = no return) -> uint16 millimetres, 0 = no return (as RgbdFrame)."""
    d = np.where(np.isfinite(depth_m) & (depth_m > 0), np.round(depth_m * 1000.0), 0)
    return np.clip(d, 0, 65535).astype("<u2")


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


# ============================================================================================
# Writer
# ============================================================================================
class BagWriter:
    """Writes relnav sensor data (W NED, B FRD) as a ROS 2 MCAP bag in ROS conventions.

    Use as a context manager; ``path`` must not exist (rosbags never overwrites). Each ``write_*``
    takes the sample time ``t`` (s) and relnav-frame values; the header stamp is ``t`` and the
    record time is ``t + latency_s`` of that sensor in ``vehicle``. Callers should write in
    record-time order (the file is then ordered as a live recording; readers sort anyway).
    """

    def __init__(self, path: str | Path, vehicle: VehicleConfig, *, topics: TopicMap | None = None,
                 frames: FrameIds | None = None, t_start: float = 0.0, compress: bool = False):
        self.path = Path(path)
        self.vehicle = vehicle
        self.topics = topics or TopicMap()
        self.frames = frames or FrameIds()
        self.t_start = float(t_start)
        self.compress = compress
        self.counts: dict[str, int] = {}
        self._writer = None
        self._ts = _typestore()
        self._conn: dict[str, object] = {}

    # -- lifecycle ---------------------------------------------------------------------------
    def __enter__(self) -> "BagWriter":
        self.open()
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if self._writer is None:
            return False
        w, self._writer = self._writer, None
        w.__exit__(exc_type, exc, tb)  # closes, or aborts on an exception
        return False

    def open(self) -> None:
        from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
        from rosbags.rosbag2.errors import WriterError

        inf = QosTime(_INF_SEC, _INF_NSEC)

        def qos(durability, depth):
            return [Qos(QosHistory.KEEP_LAST, depth, QosReliability.RELIABLE, durability, inf, inf,
                        QosLiveliness.AUTOMATIC, inf, False)]

        try:
            w = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
            if self.compress:
                w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
            w.open()
        except WriterError as e:
            raise BagError(f"{self.path}: cannot create bag: {e}") from None
        self._writer = w
        tp = self.topics
        sensor = qos(QosDurability.VOLATILE, 10)
        for key, topic, msgtype, q in [
            ("tf_static", tp.tf_static, "tf2_msgs/msg/TFMessage", qos(QosDurability.TRANSIENT_LOCAL, 1)),
            ("imu", tp.imu, "sensor_msgs/msg/Imu", sensor),
            ("sonar", tp.sonar, "sensor_msgs/msg/Range", sensor),
            ("color", tp.color, "sensor_msgs/msg/Image", sensor),
            ("depth", tp.depth, "sensor_msgs/msg/Image", sensor),
            ("camera_info", tp.camera_info, "sensor_msgs/msg/CameraInfo", sensor),
            ("mocap", tp.mocap, "geometry_msgs/msg/PoseStamped", sensor),
        ]:
            self._conn[key] = w.add_connection(topic, msgtype, typestore=self._ts, offered_qos_profiles=q)
            self.counts[topic] = 0
        self._write("tf_static", self.t_start, self._tf_static_msg(self.t_start), "tf2_msgs/msg/TFMessage")

    def _write(self, key: str, log_t: float, msg, msgtype: str) -> None:
        if self._writer is None:
            raise BagError(f"{self.path}: bag is not open")
        data = self._ts.serialize_cdr(msg, msgtype)
        self._writer.write(self._conn[key], stamp_ns(log_t), data)
        self.counts[getattr(self.topics, key)] += 1

    # -- message builders (ROS conventions) --------------------------------------------------
    def _header(self, t: float, frame_id: str):
        T = self._ts.types
        ns = stamp_ns(t)
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                        frame_id=frame_id)

    def _transform(self, t: float, parent: str, child: str, T_PC: np.ndarray):
        T = self._ts.types
        q = quat_from_rot(T_PC[:3, :3])
        return T["geometry_msgs/msg/TransformStamped"](
            header=self._header(t, parent), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=float(T_PC[0, 3]), y=float(T_PC[1, 3]), z=float(T_PC[2, 3])),
                rotation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))))

    def _tf_static_msg(self, t: float):
        """base_link (FLU at the IMU) -> imu_link (identity), camera optical frame, sonar_link."""
        f = self.frames
        T_BC = self.vehicle.camera.T_BC  # B FRD
        T_base_cam = se3(R_FLU_FRD @ T_BC[:3, :3], R_FLU_FRD @ T_BC[:3, 3])
        tfs = [
            self._transform(t, f.base, f.imu, np.eye(4)),
            self._transform(t, f.base, f.camera, T_base_cam),
            self._transform(t, f.base, f.sonar, se3(R_BASE_SONAR, np.zeros(3))),
        ]
        return self._ts.types["tf2_msgs/msg/TFMessage"](transforms=tfs)

    # -- sensors -----------------------------------------------------------------------------
    def write_imu(self, t: float, gyro_B, accel_B) -> None:
        """Gyro (rad/s) and specific force (m/s^2) in B FRD -> sensor_msgs/Imu in FLU ``imu_link``.

        Covariances: per-sample white noise ``sigma = density * sqrt(rate)`` (bias not included);
        ``orientation_covariance[0] = -1`` (no orientation estimate, as the message defines)."""
        T = self._ts.types
        c = self.vehicle.imu
        g = R_FLU_FRD @ np.asarray(gyro_B, dtype=float)
        a = R_FLU_FRD @ np.asarray(accel_B, dtype=float)
        var_g = (c.gyro_noise_density * math.sqrt(c.rate_hz)) ** 2
        var_a = (c.accel_noise_density * math.sqrt(c.rate_hz)) ** 2
        ocov = np.zeros(9)
        ocov[0] = -1.0
        msg = T["sensor_msgs/msg/Imu"](
            header=self._header(t, self.frames.imu),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=ocov,
            angular_velocity=T["geometry_msgs/msg/Vector3"](x=float(g[0]), y=float(g[1]), z=float(g[2])),
            angular_velocity_covariance=np.diag([var_g] * 3).reshape(9),
            linear_acceleration=T["geometry_msgs/msg/Vector3"](x=float(a[0]), y=float(a[1]), z=float(a[2])),
            linear_acceleration_covariance=np.diag([var_a] * 3).reshape(9),
        )
        self._write("imu", t + c.latency_s, msg, "sensor_msgs/msg/Imu")

    def write_sonar(self, t: float, range_m: float) -> None:
        """Range (m) along body +z -> sensor_msgs/Range (ULTRASOUND). REP-117: +inf = no return
        (also for readings beyond max_range), -inf = nearer than min_range."""
        T = self._ts.types
        c = self.vehicle.sonar
        r = float(range_m)
        if not math.isfinite(r) or r > c.max_range:
            r = math.inf
        elif r < c.min_range:
            r = -math.inf
        msg = T["sensor_msgs/msg/Range"](
            header=self._header(t, self.frames.sonar), radiation_type=0, field_of_view=_SONAR_FOV_RAD,
            min_range=float(c.min_range), max_range=float(c.max_range), range=r)
        self._write("sonar", t + c.latency_s, msg, "sensor_msgs/msg/Range")

    def write_rgbd(self, t: float, rgb: np.ndarray, depth_m: np.ndarray) -> None:
        """Colour (H x W x 3 uint8 RGB) and z-depth (H x W float metres, NaN = hole) taken at ``t``
        -> colour rgb8, depth 16UC1 mm (0 = no return) and CameraInfo, all with stamp ``t``."""
        T = self._ts.types
        c = self.vehicle.camera
        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        h, w = depth_m.shape
        if rgb.shape != (h, w, 3):
            raise ValueError(f"rgb shape {rgb.shape} does not match depth {depth_m.shape} x 3")
        if (w, h) != (c.width, c.height):
            raise ValueError(f"image {w}x{h} does not match camera {c.width}x{c.height}")
        lt = t + c.latency_s
        fid = self.frames.camera
        self._write("color", lt, T["sensor_msgs/msg/Image"](
            header=self._header(t, fid), height=h, width=w, encoding="rgb8", is_bigendian=0, step=3 * w,
            data=rgb.reshape(-1)), "sensor_msgs/msg/Image")
        d = depth_mm_from_m(depth_m)
        self._write("depth", lt, T["sensor_msgs/msg/Image"](
            header=self._header(t, fid), height=h, width=w, encoding="16UC1", is_bigendian=0, step=2 * w,
            data=d.reshape(-1).view(np.uint8)), "sensor_msgs/msg/Image")
        self._write("camera_info", lt, self._camera_info(t), "sensor_msgs/msg/CameraInfo")

    def _camera_info(self, t: float):
        T = self._ts.types
        c = self.vehicle.camera
        K = c.K
        P = np.zeros((3, 4))
        P[:, :3] = K
        return T["sensor_msgs/msg/CameraInfo"](
            header=self._header(t, self.frames.camera), height=c.height, width=c.width,
            distortion_model="plumb_bob", d=np.zeros(5), k=K.reshape(9), r=np.eye(3).reshape(9),
            p=P.reshape(12), binning_x=0, binning_y=0,
            roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))

    def write_mocap(self, t: float, p_W, q_WB_xyzw) -> None:
        """Pose of B (FRD) in W (NED) -> PoseStamped of base_link (FLU) in ``map`` (ENU)."""
        T = self._ts.types
        T_enu = pose_enu_flu_from_ned_frd(pose_from_quat(p_W, q_WB_xyzw))
        q = quat_from_rot(T_enu[:3, :3])
        p = T_enu[:3, 3]
        msg = T["geometry_msgs/msg/PoseStamped"](
            header=self._header(t, self.frames.world),
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
                orientation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))))
        self._write("mocap", t + self.vehicle.mocap.latency_s, msg, "geometry_msgs/msg/PoseStamped")


# ============================================================================================
# Reader
# ============================================================================================
@dataclass
class ReadStats:
    """What a :class:`BagReader` saw: messages per topic in the bag, samples emitted, and what was
    skipped (sonar no-return / out of range), left unpaired (colour without depth and vice versa)
    or malformed (undecodable, wrong size, unsupported encoding), with the first few reasons;
    ``notes`` holds assumptions the reader made (e.g. IMU axes without /tf_static)."""

    messages: dict[str, int] = field(default_factory=dict)
    imu: int = 0
    sonar: int = 0
    rgbd: int = 0
    sonar_skipped: int = 0
    unpaired_color: int = 0
    unpaired_depth: int = 0
    malformed: dict[str, int] = field(default_factory=dict)
    out_of_order: int = 0  # order="stamp": samples later than the reorder window, emitted anyway
    reasons: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def bad(self, topic: str, reason: str) -> None:
        self.malformed[topic] = self.malformed.get(topic, 0) + 1
        if len(self.reasons) < 10:
            self.reasons.append(f"{topic}: {reason}")

    def summary(self) -> str:
        parts = [f"imu {self.imu}", f"sonar {self.sonar} (+{self.sonar_skipped} no-return skipped)",
                 f"rgbd {self.rgbd} (unpaired colour {self.unpaired_color}, depth {self.unpaired_depth})"]
        if self.malformed:
            parts.append("malformed " + ", ".join(f"{k} {v}" for k, v in sorted(self.malformed.items())))
        return "; ".join(parts)


_COLOR_ENC = {"rgb8": (3, [0, 1, 2]), "bgr8": (3, [2, 1, 0]), "rgba8": (4, [0, 1, 2]), "bgra8": (4, [2, 1, 0])}


def _image_rows(msg, bytes_per_px: int) -> np.ndarray:
    """The image's pixel bytes as (H, W * bytes_per_px), honouring ``step`` padding."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if h < 1 or w < 1:
        raise ValueError(f"empty image {w}x{h}")
    if step < w * bytes_per_px:
        raise ValueError(f"step {step} < width {w} x {bytes_per_px} bytes")
    if data.size < step * h:
        raise ValueError(f"data has {data.size} bytes, expected {step}x{h}")
    return data[: step * h].reshape(h, step)[:, : w * bytes_per_px]


def color_from_image(msg) -> np.ndarray:
    """sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8) -> H x W x 3 uint8 RGB."""
    enc = str(msg.encoding).lower()
    if enc not in _COLOR_ENC:
        raise ValueError(f"unsupported colour encoding {msg.encoding!r} (rgb8, bgr8, rgba8, bgra8)")
    n, order = _COLOR_ENC[enc]
    px = _image_rows(msg, n).reshape(int(msg.height), int(msg.width), n)
    return np.ascontiguousarray(px[:, :, order])


def depth_mm_from_image(msg) -> np.ndarray:
    """sensor_msgs/Image depth (16UC1 / mono16 millimetres, or 32FC1 metres) -> H x W uint16 mm."""
    enc = str(msg.encoding).upper()
    h, w = int(msg.height), int(msg.width)
    big = bool(msg.is_bigendian)
    if enc in ("16UC1", "MONO16"):
        rows = _image_rows(msg, 2)
        return np.ascontiguousarray(rows).view(">u2" if big else "<u2").reshape(h, w).astype("<u2")
    if enc == "32FC1":
        rows = _image_rows(msg, 4)
        d = np.ascontiguousarray(rows).view(">f4" if big else "<f4").reshape(h, w)
        return depth_mm_from_m(d.astype(np.float64))
    raise ValueError(f"unsupported depth encoding {msg.encoding!r} (16UC1 mm or 32FC1 m)")


def _stamp_of(msg) -> int:
    return int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec)


def _cdr_stamp(raw) -> int | None:
    """Header stamp (ns) read straight from CDR bytes (every Header-first message), or None."""
    if len(raw) < 12 or raw[0] != 0 or raw[1] not in (0, 1):
        return None
    order = "little" if raw[1] == 1 else "big"
    sec = int.from_bytes(bytes(raw[4:8]), order, signed=True)
    nsec = int.from_bytes(bytes(raw[8:12]), order, signed=False)
    return sec * 10**9 + nsec


def _compose_tf(tf: dict[str, tuple[str, np.ndarray]], base: str, frame: str) -> np.ndarray | None:
    """T_base_frame by chaining /tf_static child->parent links; None when not connected."""
    T = np.eye(4)
    cur, seen = frame, set()
    while cur != base:
        if cur in seen or cur not in tf:
            return None
        seen.add(cur)
        parent, T_PC = tf[cur]
        T = T_PC @ T
        cur = parent
    return T


class BagReader:
    """Iterator over a bag's IMU, sonar and RGB-D messages in relnav frames (see :func:`read_bag`)."""

    def __init__(self, path: str | Path, vehicle: VehicleConfig | None = None,
                 order: Literal["record", "stamp"] = "record", *, topics: TopicMap | None = None,
                 frames: FrameIds | None = None, pair_tolerance_s: float = 1e-3, max_pair_wait_s: float = 1.0,
                 max_reorder_s: float = 5.0):
        if order not in ("record", "stamp"):
            raise ValueError(f"order must be 'record' or 'stamp', got {order!r}")
        self.path = Path(path)
        self.vehicle = vehicle
        self.order = order
        self.topics = topics or TopicMap()
        self.frames = frames or FrameIds()
        self.pair_tol_ns = stamp_ns(pair_tolerance_s)
        self.max_wait_ns = stamp_ns(max_pair_wait_s)
        self.max_reorder_ns = stamp_ns(max_reorder_s)
        self.stats = ReadStats()
        self._gen: Iterator | None = None
        self._R_FRD_imu: dict[str, np.ndarray] = {}
        self._tf: dict[str, tuple[str, np.ndarray]] = {}

    def __iter__(self) -> "BagReader":
        return self

    def __next__(self):
        if self._gen is None:
            self._gen = self._run()
        return next(self._gen)

    # -- opening -----------------------------------------------------------------------------
    def _open(self):
        from rosbags.highlevel import AnyReader

        if not self.path.exists():
            raise BagError(f"{self.path}: no such bag (directory with metadata.yaml, or .mcap file)")
        try:
            reader = AnyReader([self.path], default_typestore=_typestore())
            reader.open()
        except BagError:
            raise
        except Exception as e:  # rosbags raises several types for corrupt files
            raise BagError(f"{self._where()}: not a readable ROS 2 bag, corrupt or truncated "
                           f"({type(e).__name__}: {e})") from None
        return reader

    def _where(self) -> str:
        """The bag path, with its storage files named when it is a directory."""
        if self.path.is_dir():
            files = sorted(str(p) for p in self.path.iterdir() if p.suffix in (".mcap", ".db3"))
            if files:
                return f"{self.path} ({', '.join(files)})"
        return str(self.path)

    def _messages(self, reader, connections):
        try:
            yield from reader.messages(connections=connections)
        except Exception as e:
            raise BagError(f"{self._where()}: corrupt or truncated bag while reading "
                           f"({type(e).__name__}: {e})") from None

    def _load_tf_static(self, reader) -> None:
        conns = [c for c in reader.connections if c.topic == self.topics.tf_static]
        if not conns:
            return
        for conn, _, raw in self._messages(reader, conns):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
                for ts in msg.transforms:
                    tr, q = ts.transform.translation, ts.transform.rotation
                    self._tf[str(ts.child_frame_id)] = (
                        str(ts.header.frame_id), pose_from_quat([tr.x, tr.y, tr.z], [q.x, q.y, q.z, q.w]))
            except Exception as e:
                self.stats.bad(self.topics.tf_static, f"{type(e).__name__}: {e}")

    def _imu_rotation(self, frame_id: str) -> np.ndarray:
        """R_B_imu (B FRD) for an IMU message's frame: from /tf_static, else FLU body axes."""
        R = self._R_FRD_imu.get(frame_id)
        if R is None:
            base = self.frames.base
            T = np.eye(4) if frame_id in ("", base) else _compose_tf(self._tf, base, frame_id)
            if T is None:
                T = np.eye(4)
                self.stats.notes.append(f"IMU frame {frame_id!r} not connected to {base!r} in "
                                        f"{self.topics.tf_static}: assuming FLU body axes")
            R = R_FLU_FRD @ T[:3, :3]
            self._R_FRD_imu[frame_id] = R
        return R

    # -- conversion --------------------------------------------------------------------------
    def _convert(self, reader, conn, raw):
        """One bag message -> ('imu'|'sonar'|'color'|'depth', stamp_ns, payload) or None."""
        tp = self.topics
        topic = conn.topic
        try:
            msg = reader.deserialize(raw, conn.msgtype)
            st = _stamp_of(msg)
            if topic == tp.imu:
                R = self._imu_rotation(str(msg.header.frame_id))
                w, a = msg.angular_velocity, msg.linear_acceleration
                gyro = R @ np.array([w.x, w.y, w.z], dtype=float)
                accel = R @ np.array([a.x, a.y, a.z], dtype=float)
                return "imu", st, ImuSample(t=st * 1e-9, gyro=gyro.tolist(), accel=accel.tolist())
            if topic == tp.sonar:
                r = float(msg.range)
                if not math.isfinite(r) or not (float(msg.min_range) <= r <= float(msg.max_range)):
                    self.stats.sonar_skipped += 1
                    return None
                return "sonar", st, SonarSample(t=st * 1e-9, range=r)
            if topic == tp.color:
                return "color", st, color_from_image(msg)
            if topic == tp.depth:
                return "depth", st, depth_mm_from_image(msg)
        except Exception as e:
            self.stats.bad(topic, f"{type(e).__name__}: {e}")
        return None

    def _check_size(self, w: int, h: int) -> None:
        if self.vehicle is not None:
            c = self.vehicle.camera
            if (w, h) != (c.width, c.height):
                raise BagError(f"{self.path}: images are {w}x{h} but the vehicle's camera is "
                               f"{c.width}x{c.height} (wrong vehicle.toml for this bag?)")

    def _pairer(self):
        """Coroutine pairing colour and depth by stamp; yields lists of ready (stamp, RgbdFrame)."""
        pending = {"color": {}, "depth": {}}
        seq = 0

        def push(kind: str, st: int, arr: np.ndarray) -> list:
            nonlocal seq
            other = "depth" if kind == "color" else "color"
            out = []
            cands = pending[other]
            best = min(cands, key=lambda s: abs(s - st), default=None)
            if best is not None and abs(best - st) <= self.pair_tol_ns:
                arr2 = cands.pop(best)
                (c_st, col), (_, dep) = ((st, arr), (best, arr2)) if kind == "color" else ((best, arr2), (st, arr))
                if col.shape[:2] != dep.shape:
                    self.stats.bad(self.topics.depth, f"colour {col.shape[1]}x{col.shape[0]} and depth "
                                   f"{dep.shape[1]}x{dep.shape[0]} differ (use a depth registered to colour)")
                else:
                    self._check_size(dep.shape[1], dep.shape[0])
                    out.append((c_st, RgbdFrame(t=c_st * 1e-9, width=dep.shape[1], height=dep.shape[0],
                                                color=col.tobytes(), depth=dep.tobytes(), seq=seq)))
                    seq += 1
            else:
                pending[kind][st] = arr
            for k in ("color", "depth"):  # give up on frames too old to find a partner
                for s in [s for s in pending[k] if s < st - self.max_wait_ns]:
                    del pending[k][s]
                    self._unpaired(k)
            return out

        def flush() -> None:
            for k in ("color", "depth"):
                for _ in pending[k]:
                    self._unpaired(k)
                pending[k].clear()

        return push, flush

    def _unpaired(self, kind: str) -> None:
        if kind == "color":
            self.stats.unpaired_color += 1
        else:
            self.stats.unpaired_depth += 1

    def _max_lag_ns(self, reader, conns) -> int:
        """max(record time - header stamp) over the sensor topics (first pass for stamp order)."""
        lag = 0
        first = True
        for conn, log_ns, raw in self._messages(reader, conns):
            st = _cdr_stamp(raw)
            if st is None:
                continue
            lag = log_ns - st if first else max(lag, log_ns - st)
            first = False
        return lag

    def _run(self):
        reader = self._open()
        try:
            tp = self.topics
            self.stats.messages = {name: info.msgcount for name, info in reader.topics.items()}
            self._load_tf_static(reader)
            wanted = {tp.imu, tp.sonar, tp.color, tp.depth}
            conns = [c for c in reader.connections if c.topic in wanted]
            push, flush = self._pairer()
            counter = {"imu": "imu", "sonar": "sonar"}

            def outputs(conn, raw):
                item = self._convert(reader, conn, raw)
                if item is None:
                    return []
                kind, st, payload = item
                if kind in counter:
                    return [(st, payload)]
                return push(kind, st, payload)

            def count(msg):
                if isinstance(msg, ImuSample):
                    self.stats.imu += 1
                elif isinstance(msg, SonarSample):
                    self.stats.sonar += 1
                else:
                    self.stats.rgbd += 1
                return msg

            if self.order == "record":
                for conn, _, raw in self._messages(reader, conns):
                    for _, m in outputs(conn, raw):
                        yield count(m)
                flush()
                return
            # Stamp order: a reorder buffer as deep as the largest latency in the bag. Any later
            # message has record time >= L, hence stamp >= L - lag: older items are final.
            # The depth is capped (max_reorder_s) so that one absurd stamp cannot buffer the bag.
            lag = min(self._max_lag_ns(reader, conns), self.max_reorder_ns)
            heap: list = []
            n = 0
            last = -(2**63)

            def pop():
                nonlocal last
                st, _, m = heapq.heappop(heap)
                if st < last:
                    self.stats.out_of_order += 1
                last = max(last, st)
                return count(m)

            for conn, log_ns, raw in self._messages(reader, conns):
                for st, m in outputs(conn, raw):
                    heapq.heappush(heap, (st, n, m))
                    n += 1
                while heap and heap[0][0] < log_ns - lag:
                    yield pop()
            flush()
            while heap:
                yield pop()
        finally:
            reader.close()


def read_bag(path: str | Path, vehicle: VehicleConfig | None = None,
             order: Literal["record", "stamp"] = "record", *, topics: TopicMap | None = None,
             frames: FrameIds | None = None, pair_tolerance_s: float = 1e-3) -> BagReader:
    """Iterate a bag as :class:`ImuSample` (B FRD), :class:`SonarSample` (valid returns only) and
    :class:`RgbdFrame` (colour + depth paired by stamp within ``pair_tolerance_s``; ``t`` = colour
    stamp), time-ordered: by record time (``order="record"``, as a live system would receive
    them) or by header stamp (``order="stamp"``). ``vehicle``, when given, is checked against the
    images' size. The returned reader's ``.stats`` (:class:`ReadStats`) fills in as it is iterated.

    ``path``: a rosbag2 directory (metadata.yaml + storage) or a bare ``.mcap`` file."""
    return BagReader(path, vehicle, order, topics=topics, frames=frames, pair_tolerance_s=pair_tolerance_s)


# ============================================================================================
# Files beside the bag
# ============================================================================================
def read_vehicle(directory: str | Path) -> VehicleConfig:
    """``vehicle.toml`` in a recording directory (or the file itself) -> VehicleConfig, with the keys
    of :data:`shared.config.VEHICLE_REQUIRED` required (:func:`shared.config.load_vehicle`); the
    defaults a file left to relnav are logged (one warning line)."""
    from shared.config import load_vehicle

    p = Path(directory)
    p = p / "vehicle.toml" if p.is_dir() else p
    if not p.exists():
        raise BagError(f"{p}: no vehicle.toml (the sensor configuration this recording needs; for a "
                       "bag from real drivers, start from shared.bag.vehicle_from_bag)")
    try:
        cfg, defaults = load_vehicle(p)
    except ConfigError as e:
        raise BagError(str(e)) from None
    if defaults:
        log.warning("%s: not given, using the documented defaults: %s", p, ", ".join(defaults))
    return cfg


def vehicle_from_bag(path: str | Path, *, topics: TopicMap | None = None, frames: FrameIds | None = None,
                     base: VehicleConfig | None = None) -> tuple[VehicleConfig, list[str]]:
    """A starting ``vehicle.toml`` for a bag recorded by real drivers: ``base`` (default: the
    defaults) with the camera size and intrinsics from the first CameraInfo, ``T_BC`` from
    /tf_static (base_link -> the colour image's frame, FLU converted to FRD), sonar limits from the
    first Range, and the IMU, sonar and camera rates from their median stamp intervals. Noise
    densities and latencies cannot be read from a bag: they stay ``base``'s. Returns the config
    (complete: ``shared.config.dump`` writes every key, the required ones included) and notes on
    what was assumed."""
    from shared.config import merge_overrides

    tp, fr = topics or TopicMap(), frames or FrameIds()
    br = BagReader(path, topics=tp, frames=fr)
    reader = br._open()
    notes: list[str] = []
    over: dict = {}
    try:
        br._load_tf_static(reader)
        stamps: dict[str, list[int]] = {}
        first: dict[str, object] = {}
        want = {tp.imu: "imu", tp.sonar: "sonar", tp.color: "camera", tp.camera_info: "camera_info"}
        conns = [c for c in reader.connections if c.topic in want]
        for conn, _, raw in br._messages(reader, conns):
            key = want[conn.topic]
            st = _cdr_stamp(raw)
            if st is not None:
                stamps.setdefault(key, []).append(st)
            if key not in first:
                try:
                    first[key] = reader.deserialize(raw, conn.msgtype)
                except Exception as e:
                    notes.append(f"{conn.topic}: undecodable first message ({e})")
    finally:
        reader.close()
    for key, cfg_key in (("imu", "imu.rate_hz"), ("sonar", "sonar.rate_hz"), ("camera", "camera.rate_hz")):
        st = np.sort(np.asarray(stamps.get(key, []), dtype=np.int64))
        if st.size >= 2 and np.median(np.diff(st)) > 0:
            over[cfg_key] = float(1e9 / np.median(np.diff(st)))
        else:
            notes.append(f"{key}: fewer than two messages, rate left at the default")
    info = first.get("camera_info")
    if info is not None:
        k = np.asarray(info.k, float).reshape(3, 3)
        over.update({"camera.width": int(info.width), "camera.height": int(info.height), "camera.fx": float(k[0, 0]),
                     "camera.fy": float(k[1, 1]), "camera.cx": float(k[0, 2]), "camera.cy": float(k[1, 2])})
        if np.any(np.asarray(info.d, float) != 0):
            notes.append(f"{tp.camera_info}: distortion {list(np.asarray(info.d, float))} is not modelled; "
                         "use rectified images")
    else:
        notes.append(f"no {tp.camera_info}: camera intrinsics left at the defaults")
    son = first.get("sonar")
    if son is not None and math.isfinite(son.min_range) and math.isfinite(son.max_range) and son.max_range > son.min_range:
        over.update({"sonar.min_range": float(son.min_range), "sonar.max_range": float(son.max_range)})
    col = first.get("camera")
    cam_frame = str(col.header.frame_id) if col is not None else fr.camera
    T = _compose_tf(br._tf, fr.base, cam_frame)
    if T is not None:
        R_BC = R_FLU_FRD @ T[:3, :3]
        over.update({"camera.p_BC": (R_FLU_FRD @ T[:3, 3]).tolist(), "camera.q_BC_xyzw": quat_from_rot(R_BC).tolist()})
    else:
        notes.append(f"camera frame {cam_frame!r} not connected to {fr.base!r} in {tp.tf_static}: "
                     "extrinsics left at the defaults")
    if base is None:
        notes.append("imu noise densities and bias walks, sonar.noise_std and airframe.mu_over_m are relnav's "
                     "simulated vehicle's: replace them with your sensors' values (they cannot be read from a bag)")
    try:
        return merge_overrides(base or VehicleConfig(), over), notes
    except ConfigError as e:
        raise BagError(f"{path}: cannot build a vehicle configuration: {e}") from None


def write_truth(path: str | Path, t, p_W, q_WB_xyzw, v_B, b_g, b_a) -> Path:
    """truth.csv: one row per IMU sample, header = :data:`TRUTH_COLUMNS`; t with 9 decimals (ns),
    the rest with 12 significant digits. Shapes (N,), (N,3), (N,4), (N,3), (N,3), (N,3)."""
    path = Path(path)
    cols = [np.asarray(t, float).reshape(-1, 1)] + [np.asarray(a, float) for a in (p_W, q_WB_xyzw, v_B, b_g, b_a)]
    n = cols[0].shape[0]
    for name, a, k in zip(("p_W", "q_WB_xyzw", "v_B", "b_g", "b_a"), cols[1:], (3, 4, 3, 3, 3)):
        if a.shape != (n, k):
            raise ValueError(f"truth {name} has shape {a.shape}, expected ({n}, {k})")
    M = np.hstack(cols)
    with open(path, "w", newline="") as f:
        f.write(",".join(TRUTH_COLUMNS) + "\n")
        np.savetxt(f, M, delimiter=",", fmt=["%.9f"] + ["%.12g"] * (len(TRUTH_COLUMNS) - 1))
    return path


def read_truth(directory: str | Path) -> dict[str, np.ndarray]:
    """truth.csv -> ``{"t": (N,), "p_W": (N,3), "q_WB_xyzw": (N,4), "v_B": (N,3), "b_g": (N,3),
    "b_a": (N,3)}`` (W NED, B FRD). Columns are found by header name."""
    p = Path(directory)
    p = p / "truth.csv" if p.is_dir() else p
    try:
        with open(p, newline="") as f:
            header = next(csv.reader(f), None)
            if header is None:
                raise BagError(f"{p}: empty file (expected a header {','.join(TRUTH_COLUMNS)})")
            header = [h.strip() for h in header]
            missing = [c for c in TRUTH_COLUMNS if c not in header]
            if missing:
                raise BagError(f"{p}: missing column(s) {', '.join(missing)}")
            try:
                M = np.loadtxt(f, delimiter=",", ndmin=2)
            except ValueError as e:
                raise BagError(f"{p}: bad number: {e}") from None
    except OSError as e:
        raise BagError(f"{p}: cannot read truth: {e.strerror}") from None
    if M.size == 0:
        M = np.zeros((0, len(header)))
    if M.shape[1] != len(header):
        raise BagError(f"{p}: rows have {M.shape[1]} values, header has {len(header)}")
    idx = [header.index(c) for c in TRUTH_COLUMNS]
    M = M[:, idx]
    out = {k: M[:, s] for k, s in _TRUTH_GROUPS.items()}
    out["t"] = out["t"].reshape(-1)
    return out


def write_tum(path: str | Path, t, p, q_xyzw) -> Path:
    """TUM trajectory file ``t x y z qx qy qz qw`` in relnav frames (W NED, B FRD)."""
    return datasets.write_tum(path, t, p, q_xyzw, header="t x y z qx qy qz qw  (W NED, B FRD)")


def read_mocap(path: str | Path, *, topics: TopicMap | None = None) -> dict[str, np.ndarray]:
    """Motion-capture poses -> ``{"t", "p_W" (N,3) NED, "q_WB_xyzw" (N,4) B FRD}``, by header stamp.

    ``path``: a ``.tum`` file (already in relnav frames), or a bag whose PoseStamped topic
    (``topics.mocap``) holds base_link (FLU) in an ENU world, as ROS drivers publish it."""
    path = Path(path)
    if path.suffix == ".tum":
        try:
            t, p, q = datasets.read_tum(path)
        except (OSError, ValueError) as e:
            raise BagError(f"{path}: not a TUM trajectory file: {e}") from None
        return {"t": t, "p_W": p, "q_WB_xyzw": q}
    topic = (topics or TopicMap()).mocap
    br = BagReader(path)
    reader = br._open()
    ts, ps, qs = [], [], []
    try:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            raise BagError(f"{path}: no topic {topic!r} (topics: {', '.join(sorted(reader.topics))})")
        for conn, _, raw in br._messages(reader, conns):
            msg = reader.deserialize(raw, conn.msgtype)
            pp, qq = msg.pose.position, msg.pose.orientation
            T = pose_ned_frd_from_enu_flu(pose_from_quat([pp.x, pp.y, pp.z], [qq.x, qq.y, qq.z, qq.w]))
            ts.append(_stamp_of(msg) * 1e-9)
            ps.append(T[:3, 3])
            qs.append(quat_from_rot(T[:3, :3]))
    finally:
        reader.close()
    order = np.argsort(np.asarray(ts), kind="stable")
    return {"t": np.asarray(ts)[order], "p_W": np.asarray(ps).reshape(-1, 3)[order],
            "q_WB_xyzw": np.asarray(qs).reshape(-1, 4)[order]}


"""Sensor sources for the front-end process: one interface for recordings and live sensors.

A **sensor source** is what a driver looks like to the front end (:class:`SensorSource`):

- an iterator of timestamped sensor messages (:class:`~shared.messages.ImuSample`,
  :class:`~shared.messages.SonarSample`, :class:`~shared.messages.RgbdFrame`; times in seconds
  on the sensors' common clock, B = FRD, depth in metres) **in arrival order**; ``next()`` returns
  ``None`` when nothing arrived within the source's tick (``tick_s``), so that the caller can do
  its other work (re-send edges, take goals), and ends (``StopIteration``) at the end of a
  recording or after :meth:`close`;
- ``vehicle``: the :class:`shared.config.VehicleConfig` the messages come with (rates, noise,
  intrinsics, extrinsics);
- ``close()``: stop (from any thread, e.g. a signal handler); ``stats()``: a dict of counters;
- it raises :class:`SourceError` (one line saying what is wrong) when the stream cannot be used,
  e.g. a camera whose ``camera_info`` contradicts ``vehicle.toml``.

Two implementations: :class:`BagSource` plays a recording (a ROS 2 bag + ``vehicle.toml``) at a
rate (1 = real time, 0 = as fast as possible) and :class:`ZenohSource` takes a live vehicle's
sensor topics (``vehicle/imu``, ``vehicle/sonar``, ``vehicle/rgbd``, ``vehicle/camera_info``)
from a :class:`shared.transport.Bus`. A real driver plugs in as either: publish those messages on
those topics, or implement the three members above.
"""

from __future__ import annotations

import heapq
import math
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Iterator, Protocol, runtime_checkable

import numpy as np

from shared.config import VehicleConfig
from shared.messages import CameraInfo, ImuSample, RgbdFrame, SonarSample

__all__ = ["SensorSource", "SourceError", "BagSource", "ZenohSource", "SENSOR_TOPICS", "camera_info_of",
           "recording_has_imu", "require_imu"]

SensorMessage = ImuSample | SonarSample | RgbdFrame

#: topic -> message type of a live vehicle's sensors (relative to the bus prefix)
SENSOR_TOPICS = {"vehicle/imu": ImuSample, "vehicle/sonar": SonarSample, "vehicle/rgbd": RgbdFrame,
                 "vehicle/camera_info": CameraInfo}


class SourceError(RuntimeError):
    """The sensor stream cannot be used (the message says why)."""


@runtime_checkable
class SensorSource(Protocol):
    """The interface of the module docstring."""

    vehicle: VehicleConfig

    def __iter__(self) -> Iterator[SensorMessage | None]: ...

    def __next__(self) -> SensorMessage | None: ...

    def close(self) -> None: ...

    def stats(self) -> dict: ...


def camera_info_of(vehicle: VehicleConfig, t: float = 0.0) -> CameraInfo:
    """The :class:`~shared.messages.CameraInfo` a driver of ``vehicle``'s camera publishes."""
    c = vehicle.camera
    return CameraInfo(t=float(t), width=c.width, height=c.height, fx=c.fx, fy=c.fy, cx=c.cx, cy=c.cy,
                      T_BC=np.asarray(c.T_BC, float).ravel().tolist(), rate_hz=c.rate_hz)


def _camera_mismatch(info: CameraInfo, vehicle: VehicleConfig) -> str | None:
    c = vehicle.camera
    if (info.width, info.height) != (c.width, c.height):
        return f"{info.width} x {info.height} images, vehicle.toml says {c.width} x {c.height}"
    for name in ("fx", "fy", "cx", "cy"):
        a, b = getattr(info, name), getattr(c, name)
        if abs(a - b) > 1e-6 * max(1.0, abs(b)):
            return f"{name} = {a:g}, vehicle.toml says {b:g}"
    if np.abs(np.asarray(info.T_BC).reshape(4, 4) - c.T_BC).max() > 1e-6:
        return "a camera mounting T_BC that differs from vehicle.toml's"
    return None


def recording_has_imu(input_dir: str | Path, imu_topic: str | None = None) -> bool | None:
    """Whether a recording has IMU samples: False for a TUM RGB-D folder (no gyro) and for a bag
    whose IMU topic (``TopicMap().imu`` by default) has no messages, True if it has some, None
    when the folder is not a readable bag (the reader then says what is wrong)."""
    from shared.tum_rgbd import is_tum_rgbd

    p = Path(input_dir)
    if is_tum_rgbd(p):
        return False
    if not (p.is_dir() and ((p / "metadata.yaml").exists() or any(p.glob("*.mcap")))):
        return None
    try:
        from rosbags.highlevel import AnyReader

        from shared.bag import TopicMap

        topic = imu_topic or TopicMap().imu
        with AnyReader([p]) as reader:
            return any(name == topic and info.msgcount > 0 for name, info in reader.topics.items())
    except Exception:  # corrupt or unreadable: left to the bag reader's own error
        return None


def require_imu(input_dir: str | Path) -> None:
    """Raise :class:`SourceError` (one line) when the recording has no IMU: the front end's filter
    needs a gyro; a VO-only run is ``relnav run`` and the VO alone ``relnav vo``."""
    if recording_has_imu(input_dir) is False:
        what = "a TUM RGB-D folder" if (Path(input_dir) / "rgb.txt").exists() else "a recording"
        raise SourceError(f"{input_dir}: {what} without IMU samples: the front end needs a gyro; for a VO-only run "
                          f"with loop closures use `relnav run {input_dir} --out DIR`, for the VO alone "
                          f"`relnav vo {input_dir} --out DIR`")


class BagSource:
    """A recording folder (ROS 2 bag + ``vehicle.toml``, as ``relnav simulate`` writes) played as a
    live sensor stream: each message is returned when its time has come (``rate`` 1 = real time,
    2 = twice as fast, 0 = as fast as possible). ``vehicle``: read from the folder unless given."""

    def __init__(self, input_dir: str | Path, vehicle: VehicleConfig | None = None, rate: float = 1.0):
        from shared.bag import read_bag, read_vehicle

        if not (rate >= 0 and math.isfinite(rate)):
            raise ValueError(f"rate must be >= 0, got {rate}")
        self.input_dir = Path(input_dir)
        self.vehicle = vehicle if vehicle is not None else read_vehicle(self.input_dir)
        self.rate = float(rate)
        self.tick_s = 0.05
        self._reader = read_bag(self.input_dir, self.vehicle)
        self._it = iter(self._reader)
        self._closed = threading.Event()
        self._t_wall0 = None
        self._t_data0 = None
        self._counts: Counter = Counter()

    def __iter__(self) -> "BagSource":
        return self

    def __next__(self) -> SensorMessage:
        if self._closed.is_set():
            raise StopIteration
        msg = next(self._it)
        if self._t_data0 is None:
            self._t_data0, self._t_wall0 = msg.t, time.monotonic()
        if self.rate > 0:
            wait = (msg.t - self._t_data0) / self.rate - (time.monotonic() - self._t_wall0)
            if wait > 0:  # (at most 1 s: a message stamped far ahead must not stall the playback)
                self._closed.wait(min(wait, 1.0))
        self._counts[type(msg).__name__] += 1
        return msg

    def close(self) -> None:
        self._closed.set()

    def stats(self) -> dict:
        s = {"received": dict(self._counts)}
        if hasattr(self._reader, "stats"):
            s["reader"] = self._reader.stats.summary()
        return s


class ZenohSource:
    """A live vehicle's sensors from ``bus`` (topics :data:`SENSOR_TOPICS`), in time order.

    Zenoh calls the subscribers back on several threads, so two messages published one after the
    other can arrive swapped (a sonar sample after the next IMU sample, which the filter would
    have to drop). Messages are therefore held in a time-ordered buffer and handed out by
    ``next()`` once they are ``reorder_s`` older than the newest message seen, or have waited that
    long (so the stream is in time order up to that jitter, at that much extra latency);
    ``None`` after ``tick_s`` without one. ``vehicle``: the vehicle's ``vehicle.toml``; every
    :class:`~shared.messages.CameraInfo` is checked against its camera, and a contradiction ends the
    stream with a :class:`SourceError`. ``idle_timeout_s``: end the stream when no sensor message
    came for that long (None: never; then only :meth:`close` ends it). ``stats()`` counts the
    messages by type, those that arrived out of order (``reordered``) and those still out of order
    after the buffer (``late``)."""

    def __init__(self, bus, vehicle: VehicleConfig, *, tick_s: float = 0.05, reorder_s: float = 0.01,
                 idle_timeout_s: float | None = None):
        self.vehicle = vehicle
        self.tick_s = float(tick_s)
        self.reorder_s = float(reorder_s)
        self.idle_timeout_s = idle_timeout_s
        self._heap: list = []
        self._n = 0
        self._cv = threading.Condition()
        self._newest = -math.inf  # newest message time that arrived
        self._released = -math.inf  # newest message time handed out
        self._closed = False
        self._error: str | None = None
        self._counts: Counter = Counter()
        self._last = time.monotonic()
        self.camera_info: CameraInfo | None = None
        for topic, kind in SENSOR_TOPICS.items():
            bus.subscribe(topic, self._on_info if kind is CameraInfo else self._put, kind=kind)

    def _put(self, msg) -> None:
        with self._cv:
            if msg.t < self._newest:
                self._counts["reordered"] += 1
            self._newest = max(self._newest, msg.t)
            heapq.heappush(self._heap, (msg.t, self._n, time.monotonic(), msg))
            self._n += 1
            self._counts["max_backlog"] = max(self._counts["max_backlog"], len(self._heap))
            self._cv.notify()

    def _on_info(self, info: CameraInfo) -> None:
        why = _camera_mismatch(info, self.vehicle)
        with self._cv:
            if self.camera_info is None:
                self._counts["camera_info"] += 1
            self.camera_info = info
            if why is not None and self._error is None:
                self._error = f"the vehicle's camera_info contradicts vehicle.toml: {why}"
                self._cv.notify()

    def __iter__(self) -> "ZenohSource":
        return self

    def __next__(self) -> SensorMessage | None:
        deadline = time.monotonic() + self.tick_s
        with self._cv:
            while True:
                if self._error is not None:
                    raise SourceError(self._error)
                if self._closed:
                    raise StopIteration
                now = time.monotonic()
                if self._heap:
                    t, _, arrived, msg = self._heap[0]
                    if self._newest - t >= self.reorder_s or now - arrived >= self.reorder_s:
                        heapq.heappop(self._heap)
                        if t < self._released:
                            self._counts["late"] += 1
                        self._released = max(self._released, t)
                        self._last = now
                        self._counts[type(msg).__name__] += 1
                        return msg
                    wait = min(arrived + self.reorder_s - now, deadline - now)
                else:
                    wait = deadline - now
                if wait <= 0:
                    if self.idle_timeout_s is not None and now - self._last > self.idle_timeout_s:
                        raise StopIteration
                    return None
                self._cv.wait(wait)

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()

    def stats(self) -> dict:
        with self._cv:
            return {"received": dict(self._counts)}

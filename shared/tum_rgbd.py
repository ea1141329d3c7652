"""Reader of TUM RGB-D benchmark folders (Sturm et al., IROS 2012) as relnav RGB-D frames.

A TUM RGB-D folder holds ``rgb.txt`` and ``depth.txt`` (lines ``timestamp filename``, ``#``
comments), the images they name (colour PNG or JPEG; depth 16-bit PNG, ``depth_scale`` units per
metre, 0 = no return), and optionally ``groundtruth.txt`` (``t tx ty tz qx qy qz qw``: the colour
camera's optical centre in the motion-capture world), ``accelerometer.txt`` (``t ax ay az`` m/s^2,
Kinect body axes) and ``camera.toml``.

Usage::

    if is_tum_rgbd(path):
        tum = open_tum_rgbd(path)          # parses the lists, pairs colour with depth
        for frame in tum.frames():         # shared.messages.RgbdFrame, time order
            dt = tum.pairs[frame.seq].dt   # depth time - colour time (s)
        tum.camera, tum.truth, tum.accel, tum.stats

Pairing: as the benchmark's ``associate.py``: every (colour, depth) pair closer than
``max_dt`` (0.02 s) is a candidate; candidates are taken closest first, each image used once.
Images left without a partner are counted (``unpaired_color``, ``unpaired_depth``). A list line
whose time is not after the previous line's is dropped (``out_of_order_color`` /
``out_of_order_depth``): a clock jump or a duplicate, not a frame to be re-sorted.

Camera (``TumRgbd.camera``, ``TumRgbd.camera_source``), first that applies:
1. ``camera.toml`` beside ``rgb.txt``: ``fx``, ``fy``, ``cx``, ``cy`` (required), optional
   ``width``/``height`` (default 640 x 480), ``depth_scale`` (units per metre, default 5000),
   ``distortion = [k1, k2, p1, p2, k3]`` (default zeros);
2. the benchmark's published colour-camera calibration chosen by the folder name (``freiburg1``
   or ``fr1``, 2, 3; :data:`PUBLISHED`);
3. the ROS defaults (fx = fy = 525, cx 319.5, cy 239.5, no distortion), with a printed warning.

Bad input never stops the iteration; each skipped frame is counted by reason in
``TumRgbd.stats`` (:class:`TumStats`): ``missing_file``, ``corrupt_image`` (undecodable or
truncated), ``wrong_size`` (not the camera's width x height), ``wrong_format`` (depth that is not
single-channel 16-bit). A folder that is not a TUM folder, or an unreadable list line, raises
:class:`TumRgbdError` (a ValueError) naming the file and line.

Depth is converted to the uint16 millimetres :class:`~shared.messages.RgbdFrame` carries
(``round(raw * 1000 / depth_scale)``; the fr1 data's 0.2 mm steps become 1 mm, well below the
sensor's noise of ~1.5 mm at 1 m); colour to rgb8.
"""

from __future__ import annotations

import re
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Iterator

import cv2
import msgspec
import numpy as np

from shared.config import CameraConfig, Section
from shared.messages import RgbdFrame

__all__ = [
    "TumRgbdError", "TumPair", "TumStats", "TumRgbd", "TumCameraFile", "PUBLISHED", "ROS_DEFAULT",
    "is_tum_rgbd", "open_tum_rgbd", "associate", "camera_for_folder",
]

MAX_DT = 0.02  # s, colour-depth pairing limit (the benchmark's associate.py default)


class TumRgbdError(ValueError):
    """A folder that is not a readable TUM RGB-D folder; the message names the file (and line)."""


# The benchmark's calibration of each Kinect's colour camera ("File Formats" page of the TUM RGB-D
# benchmark: fx, fy, cx, cy, d0..d4 = OpenCV k1, k2, p1, p2, k3), 640 x 480.
PUBLISHED: dict[str, tuple[tuple[float, float, float, float], tuple[float, ...]]] = {
    "fr1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": ((535.4, 539.2, 320.1, 247.6), (0.0, 0.0, 0.0, 0.0, 0.0)),
}
ROS_DEFAULT = ((525.0, 525.0, 319.5, 239.5), (0.0, 0.0, 0.0, 0.0, 0.0))
_FOLDER_RE = re.compile(r"(?<![a-z0-9])(?:freiburg|fr)([123])(?![0-9])", re.IGNORECASE)

_Pos = Annotated[float, msgspec.Meta(gt=0.0)]
_Size = Annotated[int, msgspec.Meta(ge=16, le=4096)]
_Vec5 = Annotated[list[float], msgspec.Meta(min_length=5, max_length=5)]


class TumCameraFile(Section):
    """``camera.toml`` of a TUM folder (pixels; ``depth_scale`` in depth units per metre)."""

    fx: _Pos
    fy: _Pos
    cx: float
    cy: float
    width: _Size = 640
    height: _Size = 480
    depth_scale: _Pos = 5000.0
    distortion: _Vec5 = msgspec.field(default_factory=lambda: [0.0] * 5)


@dataclass(frozen=True)
class TumPair:
    """One colour image and the depth image paired with it (times in s, paths absolute)."""

    t: float  # colour time: the frame's time
    rgb: Path
    t_depth: float
    depth: Path

    @property
    def dt(self) -> float:
        """Depth time minus colour time (s), within +-MAX_DT."""
        return self.t_depth - self.t


@dataclass
class TumStats:
    """Counts of what the reader saw and skipped.

    ``color_lines`` / ``depth_lines``: list entries kept; ``pairs``: colour-depth pairs;
    ``frames``: frames yielded so far; ``skipped``: reason -> count (``unpaired_color``,
    ``unpaired_depth``, ``out_of_order_color``, ``out_of_order_depth``, ``missing_file``,
    ``corrupt_image``, ``wrong_size``, ``wrong_format``); ``examples``: the first few
    ``"reason: file"`` lines.
    """

    color_lines: int = 0
    depth_lines: int = 0
    pairs: int = 0
    frames: int = 0
    skipped: Counter = field(default_factory=Counter)
    examples: list[str] = field(default_factory=list)

    def skip(self, reason: str, what: str, n: int = 1) -> None:
        self.skipped[reason] += n
        if len(self.examples) < 10:
            self.examples.append(f"{reason}: {what}")

    def summary(self) -> str:
        s = (f"{self.frames} frames of {self.pairs} colour-depth pairs ({self.color_lines} colour, "
             f"{self.depth_lines} depth images listed)")
        if self.skipped:
            s += "; skipped: " + ", ".join(f"{k} {v}" for k, v in sorted(self.skipped.items()))
        return s


# ----------------------------------------------------------------------------------------------
def is_tum_rgbd(path: str | Path) -> bool:
    """True if ``path`` is a directory with ``rgb.txt`` and ``depth.txt``."""
    p = Path(path)
    return p.is_dir() and (p / "rgb.txt").is_file() and (p / "depth.txt").is_file()


def _read_list(path: Path, stats: TumStats, kind: str) -> list[tuple[float, Path]]:
    """``timestamp filename`` lines of rgb.txt / depth.txt, in file order; lines whose time is
    not after the previous kept line's are dropped and counted."""
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise TumRgbdError(f"{path}: cannot read: {getattr(e, 'strerror', None) or e}") from None
    out: list[tuple[float, Path]] = []
    for i, line in enumerate(lines, 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != 2:
            raise TumRgbdError(f"{path}:{i}: expected 'timestamp filename', found {len(parts)} fields in {s!r}")
        try:
            t = float(parts[0])
        except ValueError:
            raise TumRgbdError(f"{path}:{i}: not a timestamp: {parts[0]!r}") from None
        if not np.isfinite(t):
            raise TumRgbdError(f"{path}:{i}: not a finite timestamp: {parts[0]!r}")
        if out and not t > out[-1][0]:
            stats.skip(f"out_of_order_{kind}", f"{path.name}:{i} t={parts[0]} after {out[-1][0]:.6f}")
            continue
        out.append((t, path.parent / parts[1]))
    return out


def associate(t_a: np.ndarray, t_b: np.ndarray, max_dt: float = MAX_DT) -> list[tuple[int, int]]:
    """One-to-one pairs ``(i, j)`` with ``|t_a[i] - t_b[j]| < max_dt``, closest first (the
    benchmark's ``associate.py`` rule), sorted by ``i``."""
    t_a, t_b = np.asarray(t_a, float), np.asarray(t_b, float)
    cand = []
    if t_a.size and t_b.size:
        order = np.argsort(t_b, kind="stable")
        tb = t_b[order]
        lo = np.searchsorted(tb, t_a - max_dt, side="left")
        hi = np.searchsorted(tb, t_a + max_dt, side="right")
        for i in range(t_a.size):
            for k in range(lo[i], hi[i]):
                d = abs(t_a[i] - tb[k])
                if d < max_dt:
                    cand.append((d, i, int(order[k])))
    cand.sort()
    used_a, used_b, pairs = set(), set(), []
    for _, i, j in cand:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def camera_for_folder(path: str | Path, warn: bool = True) -> tuple[CameraConfig, float, str]:
    """The camera of a TUM folder: ``(CameraConfig, depth_scale units/m, source)`` with source
    ``"camera.toml"``, ``"published fr1"`` (2, 3) or ``"ROS defaults"`` (see the module doc)."""
    p = Path(path).resolve()
    toml = p / "camera.toml"
    if toml.exists():
        try:
            c = msgspec.toml.decode(toml.read_bytes(), type=TumCameraFile)
        except OSError as e:
            raise TumRgbdError(f"{toml}: cannot read: {e.strerror}") from None
        except (msgspec.ValidationError, msgspec.DecodeError) as e:
            raise TumRgbdError(f"{toml}: {e}") from None
        cam = CameraConfig(width=c.width, height=c.height, fx=c.fx, fy=c.fy, cx=c.cx, cy=c.cy,
                           distortion=list(c.distortion))
        return cam, float(c.depth_scale), "camera.toml"
    m = _FOLDER_RE.search(p.name)
    if m:
        key = f"fr{m.group(1)}"
        (fx, fy, cx, cy), d = PUBLISHED[key]
        return CameraConfig(fx=fx, fy=fy, cx=cx, cy=cy, distortion=list(d)), 5000.0, f"published {key}"
    if warn:
        print(f"warning: {p}: no camera.toml and no freiburg1/2/3 (fr1/2/3) in the folder name: "
              "using the ROS default intrinsics fx=fy=525, cx=319.5, cy=239.5, no distortion",
              file=sys.stderr)
    (fx, fy, cx, cy), d = ROS_DEFAULT
    return CameraConfig(fx=fx, fy=fy, cx=cx, cy=cy, distortion=list(d)), 5000.0, "ROS defaults"


def _read_accel(path: Path) -> tuple[np.ndarray, np.ndarray]:
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != 4:
            raise TumRgbdError(f"{path}:{i}: expected 'timestamp ax ay az', found {len(parts)} fields")
        try:
            rows.append([float(x) for x in parts])
        except ValueError:
            raise TumRgbdError(f"{path}:{i}: not a number in {s!r}") from None
    a = np.array(rows, float).reshape(-1, 4)
    return a[:, 0], a[:, 1:]


def _decode(path: Path, flags: int) -> tuple[np.ndarray | None, str | None]:
    """(image, None) or (None, reason): missing_file or corrupt_image (including truncated files,
    checked by their end marker before decoding so libpng / libjpeg print nothing)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None, "missing_file"
    except OSError:
        return None, "missing_file" if not path.exists() else "corrupt_image"
    png, jpg = data[:8] == b"\x89PNG\r\n\x1a\n", data[:2] == b"\xff\xd8"
    if (png and b"IEND" not in data[-16:]) or (jpg and b"\xff\xd9" not in data[-64:]) or not (png or jpg):
        return None, "corrupt_image"
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        return None, "corrupt_image"
    return img, None


class TumRgbd:
    """An opened TUM RGB-D folder (see the module docstring).

    Attributes: ``path``; ``camera`` (:class:`~shared.config.CameraConfig`: size, intrinsics,
    distortion); ``camera_source``; ``depth_scale`` (units per metre); ``pairs`` (list of
    :class:`TumPair`, time order; ``frames()`` yields ``seq`` = index into it); ``truth``
    ``(t (N,), p (N, 3) m, q_xyzw (N, 4))`` of the colour camera in the mocap world, or None;
    ``accel`` ``(t (M,), a (M, 3) m/s^2)`` Kinect body axes, or None; ``stats`` (:class:`TumStats`).
    """

    def __init__(self, path: str | Path, max_dt: float = MAX_DT, warn: bool = True):
        p = Path(path)
        if not p.is_dir():
            raise TumRgbdError(f"{p}: not a directory (a TUM RGB-D folder has rgb.txt and depth.txt)")
        for name in ("rgb.txt", "depth.txt"):
            if not (p / name).is_file():
                raise TumRgbdError(f"{p / name}: missing: not a TUM RGB-D folder (needs rgb.txt and depth.txt)")
        self.path = p
        self.stats = TumStats()
        rgb = _read_list(p / "rgb.txt", self.stats, "color")
        depth = _read_list(p / "depth.txt", self.stats, "depth")
        self.stats.color_lines, self.stats.depth_lines = len(rgb), len(depth)
        if not rgb:
            raise TumRgbdError(f"{p / 'rgb.txt'}: no images listed")
        self.camera, self.depth_scale, self.camera_source = camera_for_folder(p, warn)
        pairs = associate([t for t, _ in rgb], [t for t, _ in depth], max_dt)
        self.pairs = [TumPair(rgb[i][0], rgb[i][1], depth[j][0], depth[j][1]) for i, j in pairs]
        self.stats.pairs = len(self.pairs)
        if len(rgb) - len(pairs):
            self.stats.skip("unpaired_color", f"{len(rgb) - len(pairs)} colour images without depth within "
                            f"{max_dt:g} s", len(rgb) - len(pairs))
        if len(depth) - len(pairs):
            self.stats.skip("unpaired_depth", f"{len(depth) - len(pairs)} depth images without colour within "
                            f"{max_dt:g} s", len(depth) - len(pairs))
        self.truth = None
        gt = p / "groundtruth.txt"
        if gt.is_file():
            from shared.datasets import read_tum

            try:
                self.truth = read_tum(gt)
            except (OSError, ValueError) as e:
                raise TumRgbdError(str(e)) from None
        self.accel = _read_accel(p / "accelerometer.txt") if (p / "accelerometer.txt").is_file() else None

    def __len__(self) -> int:
        return len(self.pairs)

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray] | tuple[str, str]:
        """Pair ``i`` as ``(rgb (H, W, 3) uint8, depth (H, W) uint16 mm)``, or ``(reason, file)``
        when it cannot be used (:meth:`frames` counts those)."""
        pr = self.pairs[i]
        w, h = self.camera.width, self.camera.height
        bgr, why = _decode(pr.rgb, cv2.IMREAD_COLOR)
        if why:
            return why, str(pr.rgb)
        raw, why = _decode(pr.depth, cv2.IMREAD_UNCHANGED)
        if why:
            return why, str(pr.depth)
        if raw.ndim != 2 or raw.dtype != np.uint16:
            return "wrong_format", f"{pr.depth}: {raw.dtype} x {1 if raw.ndim == 2 else raw.shape[2]} channels, " \
                "expected 16-bit single channel"
        for f, shape in ((pr.rgb, bgr.shape[:2]), (pr.depth, raw.shape)):
            if shape != (h, w):
                return "wrong_size", f"{f}: {shape[1]}x{shape[0]}, expected {w}x{h}"
        mm = np.round(raw.astype(np.float64) * (1000.0 / self.depth_scale))
        mm = np.clip(mm, 0, 65535).astype("<u2")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), mm

    def frames(self) -> Iterator[RgbdFrame]:
        """Every readable pair as an RgbdFrame (t = colour time, seq = index in ``pairs``);
        unreadable pairs are skipped and counted in ``stats``."""
        for i, pr in enumerate(self.pairs):
            a, b = self.load(i)
            if isinstance(a, str):
                self.stats.skip(a, b)
                continue
            self.stats.frames += 1
            yield RgbdFrame(t=pr.t, width=self.camera.width, height=self.camera.height,
                            color=a.tobytes(), depth=b.tobytes(), seq=i)


def open_tum_rgbd(path: str | Path, max_dt: float = MAX_DT, warn: bool = True) -> TumRgbd:
    """Open a TUM RGB-D folder (lists parsed, pairs made; images are read by ``frames()``)."""
    return TumRgbd(path, max_dt, warn)

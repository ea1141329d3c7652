"""The map store: an append-only journal, and whole maps saved as directories.

Journal file: an 8-byte magic ``RELNAVJ1``, then records ``<u32 length><u32 crc32> payload``
(little-endian; payload = ``shared.messages.encode(msg)``: Edge, Keyframe, LoopClosure, Goal).
:meth:`Journal.append` writes one record, flushes and fsyncs it, and only then returns the
``Ack``: whatever was acknowledged survives a crash. A record cut short at the end of the file
(a crash mid-write: it was never acknowledged) is detected on open, dropped with a warning and
truncated away; a bad record with valid data after it is corruption and raises
:class:`StoreError` naming the file and byte offset.

Map directory (:func:`save_map` / :func:`load_map`)::

    graph.g2o          the graph as standard g2o (VERTEX_SE3:QUAT, EDGE_SE3:QUAT)
    metadata.json      format and software versions, counts, the kind of each edge (and, for an
                       odometry edge correlated with the one before it, its ``cross_covariance``:
                       16 numbers row-major, ``E[e e_prev^T]`` over [x, y, z, yaw]; the g2o file
                       holds each edge's marginal information, as other tools expect)
    keyframes/NNNNNNNN.msgpack   each Keyframe message (images included)
    keyframes/NNNNNNNN.png       its colour image, for people and other tools

It is written to a temporary directory beside the target and renamed into place; a corrupt or
truncated file in it gives a :class:`StoreError` naming the file, and nothing is overwritten.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import shutil
import struct
import tempfile
import zlib
from pathlib import Path

import gtsam
import numpy as np

from backend.g2o import G2oError, G2oGraph, read_g2o, write_g2o
from backend.graph import PoseGraph, edge_cov_from_pose3_cov, pose3_cov_from_edge_cov
from shared.geometry import rot_z, yaw_of
from shared.messages import Ack, Edge, Goal, Keyframe, LoopClosure, MessageError, decode, encode

__all__ = ["StoreError", "Journal", "read_journal", "ack_for", "save_map", "load_map", "MAP_FORMAT_VERSION"]

log = logging.getLogger(__name__)
MAGIC = b"RELNAVJ1"
_HDR = struct.Struct("<II")
MAP_FORMAT_VERSION = 1


class StoreError(ValueError):
    """A journal or map file that cannot be used (the message names the file)."""


def ack_for(msg) -> Ack:
    if isinstance(msg, Edge):
        return Ack(kind="edge", key=msg.to_node)
    if isinstance(msg, Keyframe):
        return Ack(kind="keyframe", key=msg.node)
    if isinstance(msg, LoopClosure):
        return Ack(kind="loop_closure", key=msg.id)
    if isinstance(msg, Goal):
        return Ack(kind="goal", key=msg.goal_id)
    raise StoreError(f"the journal does not store {type(msg).__name__} messages")


def _scan(path: Path, data: bytes) -> tuple[list, int, str | None]:
    """Parse journal bytes: (messages, offset of the end of the last good record, tail warning)."""
    if len(data) < len(MAGIC):
        if MAGIC.startswith(data):
            return [], 0, ("empty journal header (crash while creating it)" if data else None)
        raise StoreError(f"{path}: not a relnav journal (bad magic)")
    if data[: len(MAGIC)] != MAGIC:
        raise StoreError(f"{path}: not a relnav journal (bad magic)")
    msgs = []
    off = len(MAGIC)
    n = len(data)
    while off < n:
        if off + _HDR.size > n:
            return msgs, off, f"truncated record header at byte {off}"
        length, crc = _HDR.unpack_from(data, off)
        end = off + _HDR.size + length
        if end > n:
            return msgs, off, f"truncated record at byte {off} ({n - off - _HDR.size} of {length} payload bytes)"
        payload = data[off + _HDR.size:end]
        if zlib.crc32(payload) != crc:
            if end == n:
                return msgs, off, f"last record at byte {off} fails its checksum"
            raise StoreError(f"{path}: corrupt record at byte {off} (checksum mismatch) followed by more data")
        try:
            msgs.append(decode(payload))
        except MessageError as e:
            raise StoreError(f"{path}: record at byte {off}: {e}") from None
        off = end
    return msgs, off, None


def read_journal(path) -> list:
    """All complete records of a journal (read-only; a torn tail is skipped with a warning)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise StoreError(f"{path}: cannot read: {e}") from None
    msgs, _, warn = _scan(path, data)
    if warn:
        log.warning("%s: %s: dropped (it was never acknowledged)", path, warn)
    return msgs


class Journal:
    """Append-only, fsynced journal. ``Journal(path)`` opens (or creates) it; ``messages`` holds what
    was already in it, so a restarted back end can rebuild its graph from them."""

    def __init__(self, path, fsync: bool = True):
        self.path = Path(path)
        self.fsync = fsync
        self.dropped_tail: str | None = None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        exists = self.path.exists()
        data = self.path.read_bytes() if exists else b""
        self.messages, good_end, warn = _scan(self.path, data) if exists else ([], 0, None)
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        if warn:
            self.dropped_tail = warn
            log.warning("%s: %s: dropped (it was never acknowledged)", self.path, warn)
            os.ftruncate(self._fd, good_end)
        if good_end == 0:
            os.ftruncate(self._fd, 0)
            os.write(self._fd, MAGIC)
            self._sync()
            if not exists:
                self._sync_dir()
        os.lseek(self._fd, 0, os.SEEK_END)

    def _sync(self):
        if self.fsync:
            os.fsync(self._fd)

    def _sync_dir(self):
        if self.fsync:
            dfd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)

    def _write(self, record: bytes) -> None:
        view = memoryview(record)
        while view:
            k = os.write(self._fd, view)
            view = view[k:]

    def append(self, msg) -> Ack:
        """Store ``msg`` durably; the returned Ack may be sent only after this returns."""
        ack = ack_for(msg)
        payload = encode(msg)
        self._write(_HDR.pack(len(payload), zlib.crc32(payload)) + payload)
        self._sync()
        return ack

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------------------------------------
# Map directories
# ---------------------------------------------------------------------------------------------
def _graph_to_g2o(pg: PoseGraph) -> tuple[G2oGraph, list[dict]]:
    g = G2oGraph(dim=3)
    for n in pg.nodes():
        g.poses[n] = pg.estimate.atPose3(n).matrix()
    kinds = []
    for r in pg.records:
        if r is None:
            continue
        T = np.eye(4)
        T[:3, :3] = rot_z(r.yaw)
        T[:3, 3] = r.translation
        info = np.linalg.inv(pose3_cov_from_edge_cov(r.cov4, r.yaw, pg.sigma_rp))
        g.edges.append((r.i, r.j, T, 0.5 * (info + info.T)))
        kinds.append({"kind": r.kind, "source": r.source, "id": r.lc_id,
                      **({} if r.cross4 is None else {"cross_covariance": np.asarray(r.cross4).ravel().tolist()})})
    return g, kinds


def save_map(directory, pg: PoseGraph, keyframes: dict[int, Keyframe] | None = None, extra: dict | None = None) -> Path:
    """Write a whole map directory atomically (temp directory + rename). Returns its path."""
    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", suffix=".tmp", dir=directory.parent))
    try:
        g, kinds = _graph_to_g2o(pg)
        write_g2o(tmp / "graph.g2o", g)
        kdir = tmp / "keyframes"
        kdir.mkdir()
        for node, kf in sorted((keyframes or {}).items()):
            (kdir / f"{node:08d}.msgpack").write_bytes(encode(kf))
            if kf.color:
                import cv2

                img = np.frombuffer(kf.color, np.uint8).reshape(kf.height, kf.width, 3)
                cv2.imwrite(str(kdir / f"{node:08d}.png"), img[:, :, ::-1])
        from importlib.metadata import PackageNotFoundError, version

        try:
            relnav_version = version("relnav")
        except PackageNotFoundError:
            relnav_version = "unknown"
        meta = {
            "format": "relnav-map", "format_version": MAP_FORMAT_VERSION, "relnav_version": relnav_version,
            "gtsam_version": getattr(gtsam, "__version__", "unknown"),
            "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "first_node": pg.first_node, "sigma_roll_pitch": pg.sigma_rp,
            "n_nodes": len(g.poses), "n_edges": len(g.edges), "edges": kinds,
            "keyframes": sorted(int(k) for k in (keyframes or {})), **(extra or {}),
        }
        (tmp / "metadata.json").write_text(json.dumps(meta, indent=1))
        for f in [*tmp.rglob("*")]:
            if f.is_file():
                with open(f, "rb") as fh:
                    os.fsync(fh.fileno())
        backup = None
        if directory.exists():
            backup = directory.with_name(f".{directory.name}.old")
            if backup.exists():
                shutil.rmtree(backup)
            os.rename(directory, backup)
        os.rename(tmp, directory)
        if backup is not None:
            shutil.rmtree(backup)
        return directory
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def load_map(directory) -> tuple[PoseGraph, dict[int, Keyframe], dict]:
    """Read a map directory back: (graph with its optimised estimate, keyframes, metadata)."""
    directory = Path(directory)
    meta_path = directory / "metadata.json"
    try:
        meta = json.loads(meta_path.read_text())
    except FileNotFoundError:
        raise StoreError(f"{directory}: not a relnav map (no metadata.json)") from None
    except (OSError, ValueError) as e:
        raise StoreError(f"{meta_path}: unreadable or corrupt: {e}") from None
    if not isinstance(meta, dict) or meta.get("format") != "relnav-map":
        raise StoreError(f"{meta_path}: not a relnav map metadata file")
    if meta.get("format_version", 0) > MAP_FORMAT_VERSION:
        raise StoreError(f"{meta_path}: map format {meta.get('format_version')} is newer than this relnav "
                         f"({MAP_FORMAT_VERSION})")
    try:
        g = read_g2o(directory / "graph.g2o")
    except G2oError as e:
        raise StoreError(str(e)) from None
    kinds = meta.get("edges", [])
    if len(kinds) != len(g.edges) or meta.get("n_nodes") != len(g.poses):
        raise StoreError(f"{directory / 'graph.g2o'}: {len(g.poses)} vertices / {len(g.edges)} edges, but "
                         f"{meta_path.name} says {meta.get('n_nodes')} / {len(kinds)} (truncated?)")
    pg = PoseGraph(sigma_rp=float(meta.get("sigma_roll_pitch", PoseGraph().sigma_rp)))
    first = meta.get("first_node")
    first = min(g.poses) if first is None else int(first)
    pg.anchor(first, g.poses[first])
    odometry, loops = [], []
    for (i, j, T, info), k in zip(g.edges, kinds):
        yaw = yaw_of(T[:3, :3])
        cov4 = edge_cov_from_pose3_cov(np.linalg.inv(info), yaw)
        cov4 = (0.5 * (cov4 + cov4.T)).ravel().tolist()
        try:
            if k["kind"] == "odometry":
                odometry.append(Edge(from_node=i, to_node=j, t=0.0, translation=T[:3, 3].tolist(), yaw=yaw,
                                     covariance=cov4, cross_covariance=list(k.get("cross_covariance", []))))
            else:
                loops.append(LoopClosure(from_node=i, to_node=j, translation=T[:3, 3].tolist(), yaw=yaw,
                                         covariance=cov4, source=k.get("source", ""), id=int(k.get("id", 0))))
        except (ValueError, TypeError) as e:
            raise StoreError(f"{meta_path}: edge {i}->{j}: {e}") from None
    pg.add_edges(odometry)
    for lc in loops:
        pg.add_loop_closure(lc)
    vals = gtsam.Values()
    for n, T in g.poses.items():
        vals.insert(n, gtsam.Pose3(T))
    pg.estimate = vals
    pg.relinearize()  # correlated factors at the saved estimate
    keyframes = {}
    for node in meta.get("keyframes", []):
        f = directory / "keyframes" / f"{int(node):08d}.msgpack"
        try:
            kf = decode(f.read_bytes())
        except OSError as e:
            raise StoreError(f"{f}: cannot read: {e}") from None
        except MessageError as e:
            raise StoreError(f"{f}: corrupt keyframe: {e}") from None
        if not isinstance(kf, Keyframe):
            raise StoreError(f"{f}: not a Keyframe")
        keyframes[int(node)] = kf
    return pg, keyframes, meta

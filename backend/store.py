"""The map store: an append-only journal, and whole maps saved as directories.

Journal file: an 8-byte magic ``RELNAVJ1``, then records ``<u32 length><u32 crc32> payload``
(little-endian; payload = ``shared.messages.encode(msg)``: Edge, Keyframe, LoopClosure, Goal, and
Reject -- an edge the back end refused, which restarts that flight's chain, see backend/service.py).
:meth:`Journal.append` writes one record, flushes and fsyncs it, and only then returns the
``Ack``: whatever was acknowledged survives a crash. A record cut short at the end of the file
(a crash mid-write: it was never acknowledged) is detected on open, dropped with a warning and
truncated away; a bad record with valid data after it is corruption and raises
:class:`StoreError` naming the file and byte offset. A record whose checksum is right but which
does not decode (written by another relnav version) is skipped with a warning and counted
(:attr:`Journal.skipped`); the back end checks the content of every record again when it replays
the journal, and skips (and counts) what it would refuse today.

Map folder lock (:class:`MapLock`): ``DIR/lock``, held with ``fcntl.flock`` for the life of the back
end and holding its pid. A second back end on the same folder stops at once naming the holder; the
lock of a process that died is released by the kernel and taken over.

Map directory (:func:`save_map` / :func:`load_map`)::

    graph.g2o          the graph as standard g2o (VERTEX_SE3:QUAT, EDGE_SE3:QUAT; with several
                       parts, one ``FIX`` line per part's anchor)
    metadata.json      format and software versions, counts, the kind of each edge (and, for an
                       odometry edge correlated with the one before it, its ``cross_covariance``:
                       16 numbers row-major, ``E[e e_prev^T]`` over [x, y, z, yaw]; the g2o file
                       holds each edge's marginal information, as other tools expect), the parts
                       (``parts``: anchor node, node count, first and last node, file of each)
    parts/part-K.g2o   with more than one part: each part alone (``relnav optimize`` takes one
                       connected graph at a time; marginal edge information only)
    keyframes/NNNNNNNN.msgpack   each Keyframe message (images included; ``node`` is its map key)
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
from backend.maplock import MapLock, StoreError
from backend.graph import PoseGraph, edge_cov_from_pose3_cov, pose3_cov_from_edge_cov
from backend.parts import add_node_guess, components
from shared.geometry import rot_z, yaw_of
from shared.messages import (Ack, Edge, Goal, Keyframe, LoopClosure, MessageError, Reject, decode, digest,
                             encode)

__all__ = ["StoreError", "Journal", "read_journal", "ack_for", "save_map", "load_map", "read_keyframes", "MAP_FORMAT_VERSION",
           "MapLock", "JOURNALED"]

log = logging.getLogger(__name__)
MAGIC = b"RELNAVJ1"
_HDR = struct.Struct("<II")
MAP_FORMAT_VERSION = 1


#: The message types a journal stores.
JOURNALED = (Edge, Keyframe, LoopClosure, Goal, Reject)


def ack_for(msg) -> Ack:
    """The acknowledgement of ``msg`` (kind, key, the flight of an edge or keyframe, its digest)."""
    if isinstance(msg, Edge):
        return Ack(kind="edge", key=msg.to_node, session=msg.session, digest=digest(msg))
    if isinstance(msg, Keyframe):
        return Ack(kind="keyframe", key=msg.node, session=msg.session, digest=digest(msg))
    if isinstance(msg, LoopClosure):
        return Ack(kind="loop_closure", key=msg.id, digest=digest(msg))
    if isinstance(msg, Goal):
        return Ack(kind="goal", key=msg.goal_id, digest=digest(msg))
    raise StoreError(f"the journal does not acknowledge {type(msg).__name__} messages")


def _scan(path: Path, data: bytes, skipped: list | None = None) -> tuple[list, int, str | None]:
    """Parse journal bytes: (messages, offset of the end of the last good record, tail warning).
    Records that are intact but do not decode as a journaled message go to ``skipped`` (text)."""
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
            m = decode(payload)
            if not isinstance(m, JOURNALED):
                raise MessageError(f"a {type(m).__name__} message is not a journal record")
            msgs.append(m)
        except MessageError as e:
            # intact (checksum right) but not readable by this version: skipped, counted, never fatal
            why = f"record at byte {off}: {e}"
            if skipped is None:
                log.warning("%s: %s: skipped", path, why)
            else:
                skipped.append(why)
        off = end
    return msgs, off, None


def read_journal(path) -> list:
    """All complete records of a journal (read-only; a torn tail is skipped with a warning)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise StoreError(f"{path}: cannot read: {e}") from None
    skipped: list[str] = []
    msgs, _, warn = _scan(path, data, skipped)
    if warn:
        log.warning("%s: %s: dropped (it was never acknowledged)", path, warn)
    if skipped:
        log.warning("%s: %d records this version cannot read were skipped (first: %s)", path, len(skipped),
                    skipped[0])
    return msgs


class Journal:
    """Append-only, fsynced journal. ``Journal(path)`` opens (or creates) it; ``messages`` holds what
    was already in it, so a restarted back end can rebuild its graph from them."""

    def __init__(self, path, fsync: bool = True):
        self.path = Path(path)
        self.fsync = fsync
        self.dropped_tail: str | None = None
        self.skipped: list[str] = []  # intact records this version cannot read (skipped, never fatal)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        exists = self.path.exists()
        data = self.path.read_bytes() if exists else b""
        self.messages, good_end, warn = _scan(self.path, data, self.skipped) if exists else ([], 0, None)
        if self.skipped:
            log.warning("%s: %d records this version cannot read were skipped (first: %s)", self.path,
                        len(self.skipped), self.skipped[0])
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

    def append(self, msg) -> Ack | None:
        """Store ``msg`` durably; the returned Ack (None for a Reject record) may be sent only after
        this returns."""
        if not isinstance(msg, JOURNALED):
            raise StoreError(f"the journal does not store {type(msg).__name__} messages")
        ack = None if isinstance(msg, Reject) else ack_for(msg)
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


def graph_parts(pg: PoseGraph) -> list[list[int]]:
    """The connected parts of ``pg`` (odometry and loop closures), each sorted, by smallest node."""
    return components(pg.nodes(), [(r.i, r.j) for r in pg.records if r is not None])


def save_map(directory, pg: PoseGraph, keyframes: dict[int, Keyframe] | None = None, extra: dict | None = None) -> Path:
    """Write a whole map directory atomically (temp directory + rename). Returns its path.

    A graph of several disconnected parts is saved as one ``graph.g2o`` (a ``FIX`` line for the
    anchor, the smallest node, of each part), each part alone in ``parts/part-K.g2o``, and the
    parts listed in the metadata."""
    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", suffix=".tmp", dir=directory.parent))
    try:
        g, kinds = _graph_to_g2o(pg)
        parts = graph_parts(pg)
        part_meta = []
        if len(parts) > 1:
            g.fixed = [p[0] for p in parts]
            (tmp / "parts").mkdir()
            for k, nodes in enumerate(parts, 1):
                inside = set(nodes)
                sub = G2oGraph(dim=3, poses={n: g.poses[n] for n in nodes},
                               edges=[e for e in g.edges if e[0] in inside], fixed=[nodes[0]])
                write_g2o(tmp / "parts" / f"part-{k}.g2o", sub)
                part_meta.append({"anchor": nodes[0], "n_nodes": len(nodes), "first": nodes[0], "last": nodes[-1],
                                  "file": f"parts/part-{k}.g2o"})
        elif parts:
            part_meta.append({"anchor": parts[0][0], "n_nodes": len(parts[0]), "first": parts[0][0],
                              "last": parts[0][-1], "file": "graph.g2o"})
        write_g2o(tmp / "graph.g2o", g)
        write_keyframes(tmp / "keyframes", keyframes)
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
            "n_parts": len(parts), "parts": part_meta,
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
    """Read a map directory back: (graph with its optimised estimate, keyframes, metadata). A map of
    several parts gets the anchor prior of each part at its saved pose."""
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
    if not g.poses:
        raise StoreError(f"{directory / 'graph.g2o'}: no vertices")
    pg = PoseGraph(sigma_rp=float(meta.get("sigma_roll_pitch", PoseGraph().sigma_rp)))
    first = meta.get("first_node")
    first = min(g.poses) if first is None else int(first)
    anchors = [first] + [p[0] for p in components(g.poses, [(i, j) for i, j, _, _ in g.edges]) if first not in p]
    for a in anchors:
        if a not in g.poses:
            raise StoreError(f"{meta_path}: anchor node {a} is not a vertex of graph.g2o")
    pg.anchor(first, g.poses[first])
    for a in anchors[1:]:
        add_node_guess(pg, a, _pose4_of_matrix(g.poses[a]), anchor=True)
    for n, T in g.poses.items():  # every vertex known first: edges may then come in any order
        if not pg.has_node(n):
            pg.estimate.insert(int(n), gtsam.Pose3(T))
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
    return pg, read_keyframes(directory, meta.get("keyframes", [])), meta


def write_keyframes(kdir: Path, keyframes: dict[int, Keyframe] | None) -> None:
    """A saved map's ``keyframes/`` folder (new): ``NNNNNNNN.msgpack`` per node and, for a keyframe
    with a colour image, ``NNNNNNNN.png`` beside it; :func:`read_keyframes` reads it back."""
    kdir.mkdir()
    for node, kf in sorted((keyframes or {}).items()):
        (kdir / f"{node:08d}.msgpack").write_bytes(encode(kf))
        if kf.color:
            import cv2

            img = np.frombuffer(kf.color, np.uint8).reshape(kf.height, kf.width, 3)
            cv2.imwrite(str(kdir / f"{node:08d}.png"), img[:, :, ::-1])


def read_keyframes(directory: Path, nodes, error: type[Exception] = StoreError) -> dict[int, Keyframe]:
    """``{node: Keyframe}`` from a saved map's ``keyframes/NNNNNNNN.msgpack`` files (the 4-DoF maps
    here and the VO-only maps of :mod:`backend.graph6`); raises ``error`` naming the file on anything
    unreadable, corrupt or not a :class:`Keyframe`."""
    keyframes = {}
    for node in nodes:
        f = Path(directory) / "keyframes" / f"{int(node):08d}.msgpack"
        try:
            kf = decode(f.read_bytes())
        except OSError as e:
            raise error(f"{f}: cannot read: {e.strerror or e}") from None
        except MessageError as e:
            raise error(f"{f}: corrupt keyframe: {e}") from None
        if not isinstance(kf, Keyframe):
            raise error(f"{f}: not a Keyframe")
        keyframes[int(node)] = kf
    return keyframes


def _pose4_of_matrix(T) -> list[float]:
    T = np.asarray(T, float)
    return [float(T[0, 3]), float(T[1, 3]), float(T[2, 3]), float(yaw_of(T[:3, :3]))]

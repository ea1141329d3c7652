"""Reading and writing pose graphs in the g2o text format, strictly.

Supported records (one per line, ``#`` starts a comment):

- ``VERTEX_SE3:QUAT id x y z qx qy qz qw`` and ``EDGE_SE3:QUAT i j x y z qx qy qz qw I11 I12 ... I66``
  (21 upper-triangular entries of the 6x6 information matrix, row-major, in g2o's order
  ``[tx, ty, tz, rx, ry, rz]``);
- ``VERTEX_SE2 id x y theta`` and ``EDGE_SE2 i j dx dy dtheta I11 I12 I13 I22 I23 I33``
  (order ``[x, y, theta]``, which is also GTSAM's Pose2 tangent order);
- ``FIX id`` (accepted, recorded).

Values are checked too: finite, coordinates within :data:`MAX_COORDINATE`, information matrices
with positive-definite rotation and translation blocks (see :func:`read_g2o`).

Conversion to GTSAM: the 3D information matrix is permuted to GTSAM's Pose3 tangent order
``[rx, ry, rz, tx, ty, tz]``, as ``gtsam.readG2o`` does (the tests compare the two). Anything else —
an unknown tag, a short or unparsable line, a non-finite number, an edge to an undefined vertex, an
information matrix with a non-positive diagonal, a mix of 2D and 3D records — raises
:class:`G2oError` naming the file and the line. Writing goes to a temporary file that is renamed over
the target only when complete.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import gtsam
import numpy as np


__all__ = ["G2oError", "G2oGraph", "read_g2o", "write_g2o", "to_gtsam", "from_gtsam_values",
           "PERM_G2O_TO_GTSAM", "spanning_tree_guess"]

#: Index permutation from g2o's 3D order [t, r] to GTSAM's [r, t]: ``I_gtsam = I_g2o[P][:, P]``.
PERM_G2O_TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])


class G2oError(ValueError):
    """A g2o file that cannot be read (the message names the file and line)."""


@dataclass
class G2oGraph:
    """A pose graph as read from g2o. 3D poses are 4x4 matrices; 2D poses ``[x, y, theta]``.

    ``edges`` hold ``(i, j, measurement, information)`` with the information matrix in GTSAM's
    tangent order (Pose3: ``[r, t]``; Pose2: ``[x, y, theta]``)."""

    dim: int = 3
    poses: dict[int, np.ndarray] = field(default_factory=dict)
    edges: list[tuple[int, int, np.ndarray, np.ndarray]] = field(default_factory=list)
    fixed: list[int] = field(default_factory=list)
    source: str = ""
    indefinite: list[int] = field(default_factory=list)  # lines whose information is not PD
    guess_from_edges: bool = False  # the file had no vertices; poses were composed from edges
    edge_lines: list[int] = field(default_factory=list)  # file line of each edge (as read)


_N_FIELDS = {"VERTEX_SE3:QUAT": 9, "EDGE_SE3:QUAT": 31, "VERTEX_SE2": 5, "EDGE_SE2": 12, "FIX": 2}


#: Largest coordinate (vertex or edge translation) accepted, in the file's length unit: beyond it
#: squared residuals lose all precision (and 1e300 overflows); such a file is an error, not a graph.
MAX_COORDINATE = 1e9


def _quat_to_rot_batch(q: np.ndarray) -> np.ndarray:
    """(N, 4) xyzw quaternions (normalised here) -> (N, 3, 3) rotation matrices."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def _rot_to_quat_batch(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations -> (N, 4) xyzw unit quaternions with w >= 0 (Shepperd's method, as
    :func:`shared.geometry.quat_from_rot`)."""
    R = np.asarray(R, float).reshape(-1, 3, 3)
    q = np.empty((len(R), 4))
    tr = np.trace(R, axis1=1, axis2=2)
    d0, d1, d2 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    c0 = tr > 0
    c1 = ~c0 & (d0 > d1) & (d0 > d2)
    c2 = ~c0 & ~c1 & (d1 > d2)
    c3 = ~(c0 | c1 | c2)
    with np.errstate(invalid="ignore", divide="ignore"):
        for c, s, f in (
            (c0, 2.0 * np.sqrt(np.maximum(tr + 1.0, 0)), lambda R, s: [(R[:, 2, 1] - R[:, 1, 2]) / s, (R[:, 0, 2] - R[:, 2, 0]) / s, (R[:, 1, 0] - R[:, 0, 1]) / s, 0.25 * s]),
            (c1, 2.0 * np.sqrt(np.maximum(1.0 + d0 - d1 - d2, 0)), lambda R, s: [0.25 * s, (R[:, 0, 1] + R[:, 1, 0]) / s, (R[:, 0, 2] + R[:, 2, 0]) / s, (R[:, 2, 1] - R[:, 1, 2]) / s]),
            (c2, 2.0 * np.sqrt(np.maximum(1.0 + d1 - d0 - d2, 0)), lambda R, s: [(R[:, 0, 1] + R[:, 1, 0]) / s, 0.25 * s, (R[:, 1, 2] + R[:, 2, 1]) / s, (R[:, 0, 2] - R[:, 2, 0]) / s]),
            (c3, 2.0 * np.sqrt(np.maximum(1.0 + d2 - d0 - d1, 0)), lambda R, s: [(R[:, 0, 2] + R[:, 2, 0]) / s, (R[:, 1, 2] + R[:, 2, 1]) / s, 0.25 * s, (R[:, 1, 0] - R[:, 0, 1]) / s]),
        ):
            if np.any(c):
                q[c] = np.stack(f(R[c], s[c]), -1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    return q


def read_g2o(path) -> G2oGraph:
    """Parse a g2o file (2D or 3D). Raises :class:`G2oError` naming the file and line on bad input.

    Besides the format (see the module docstring), the values are checked: finite; coordinates
    within :data:`MAX_COORDINATE`; quaternions non-zero; information matrices with a positive
    diagonal and positive-definite rotation and translation blocks (the blocks SE-Sync's isotropic
    weights and relnav's initialisation use). A full information matrix that is indefinite while its
    blocks are positive definite (cubicle, rim in the public benchmarks) is kept and its line recorded
    in ``indefinite``."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise G2oError(f"{path}: cannot read: {e}") from None
    g = G2oGraph(source=str(path))
    lines = text.splitlines()
    rec: dict[str, tuple[list[int], list[list[str]]]] = {t: ([], []) for t in _N_FIELDS}
    dims: dict[int, int] = {}  # dimension -> first line
    for lineno, raw in enumerate(lines, start=1):
        line = raw.split("#", 1)[0].strip() if "#" in raw else raw.strip()
        if not line:
            continue
        tok = line.split()
        tag = tok[0]
        if tag not in _N_FIELDS:
            raise G2oError(f"{path}:{lineno}: unsupported record {tag!r} (expected VERTEX_SE3:QUAT, EDGE_SE3:QUAT, "
                           "VERTEX_SE2, EDGE_SE2 or FIX)")
        if len(tok) != _N_FIELDS[tag]:
            trunc = " (truncated file?)" if lineno == len(lines) and len(tok) < _N_FIELDS[tag] else ""
            raise G2oError(f"{path}:{lineno}: {tag} needs {_N_FIELDS[tag] - 1} values, got {len(tok) - 1}{trunc}")
        if tag != "FIX":
            dim = 3 if "SE3" in tag else 2
            if dim not in dims:
                dims[dim] = lineno
                if len(dims) > 1:
                    raise G2oError(f"{path}:{lineno}: file mixes 2D (SE2) and 3D (SE3) records")
        rec[tag][0].append(lineno)
        rec[tag][1].append(tok[1:])
    errors: list[tuple[int, str]] = []  # (line, message): the first in the file is raised

    def parse(tag):
        linenos, toks = rec[tag]
        nid = 2 if tag.startswith("EDGE") else 1
        ln = np.array(linenos, dtype=np.int64)
        if not toks:
            return ln, np.zeros((0, nid), np.int64), np.zeros((0, _N_FIELDS[tag] - 1 - nid))
        try:
            ids = np.array([t[:nid] for t in toks], dtype=np.int64)
            nums = np.array([t[nid:] for t in toks], dtype=float)
        except (ValueError, OverflowError):
            for lineno, t in zip(linenos, toks):  # find the line
                try:
                    [int(x) for x in t[:nid]]
                    [float(x) for x in t[nid:]]
                except ValueError as e:
                    raise G2oError(f"{path}:{lineno}: {e}") from None
            raise
        bad = np.flatnonzero((ids < 0).any(axis=1))
        if len(bad):
            errors.append((int(ln[bad[0]]), "negative vertex id"))
        bad = np.flatnonzero(~np.isfinite(nums).all(axis=1))
        if len(bad):
            errors.append((int(ln[bad[0]]), "non-finite number"))
        return ln, ids, nums

    g.fixed = parse("FIX")[1][:, 0].tolist()
    if not dims:
        raise G2oError(f"{path}: no vertices or edges (empty or not a g2o file)")
    g.dim = next(iter(dims))
    vtag, etag = ("VERTEX_SE3:QUAT", "EDGE_SE3:QUAT") if g.dim == 3 else ("VERTEX_SE2", "EDGE_SE2")
    vln, vid, vnum = parse(vtag)
    eln, eid, enum = parse(etag)
    if errors:
        ln, msg = min(errors)
        raise G2oError(f"{path}:{ln}: {msg}")
    # Vertices.
    ids = vid[:, 0]
    if len(ids):
        order = np.argsort(ids, kind="stable")
        dup = np.flatnonzero(ids[order][1:] == ids[order][:-1])
        if len(dup):
            k = order[dup[0] + 1]
            errors.append((int(vln[k]), f"vertex {ids[k]} defined twice"))
    ncoord = 3 if g.dim == 3 else 2
    big = np.flatnonzero(np.abs(vnum[:, :ncoord]).max(axis=1, initial=0) > MAX_COORDINATE)
    if len(big):
        k = big[0]
        x = vnum[k, :ncoord][np.argmax(np.abs(vnum[k, :ncoord]))]
        errors.append((int(vln[k]), f"vertex {ids[k]}: coordinate {x:g} is out of range (|x| > {MAX_COORDINATE:g})"))
    if g.dim == 3:
        qn = np.linalg.norm(vnum[:, 3:7], axis=1)
        bad = np.flatnonzero(qn < 1e-12)
        if len(bad):
            errors.append((int(vln[bad[0]]), "zero quaternion"))
    # Edges.
    m = len(eln)
    if m:
        big = np.flatnonzero(np.abs(enum[:, :ncoord]).max(axis=1) > MAX_COORDINATE)
        if len(big):
            k = big[0]
            errors.append((int(eln[k]), f"edge {eid[k, 0]}->{eid[k, 1]}: translation out of range "
                                        f"(|x| > {MAX_COORDINATE:g})"))
        if g.dim == 3:
            qn = np.linalg.norm(enum[:, 3:7], axis=1)
            bad = np.flatnonzero(qn < 1e-12)
            if len(bad):
                errors.append((int(eln[bad[0]]), "zero quaternion"))
            n = 6
            up = enum[:, 7:]
        else:
            n = 3
            up = enum[:, 3:]
        iu = np.triu_indices(n)
        info = np.zeros((m, n, n))
        info[:, iu[0], iu[1]] = up
        info[:, iu[1], iu[0]] = up
        if g.dim == 3:
            info = info[:, PERM_G2O_TO_GTSAM][:, :, PERM_G2O_TO_GTSAM]
        bad = np.flatnonzero(~(np.diagonal(info, axis1=1, axis2=2) > 0).all(axis=1))
        if len(bad):
            errors.append((int(eln[bad[0]]), "information matrix has a non-positive diagonal entry"))
        else:
            blocks = ([("rotation", slice(0, 3)), ("translation", slice(3, 6))] if g.dim == 3
                      else [("translation", slice(0, 2))])
            for name, sl in blocks:
                B = info[:, sl, sl]
                w = np.linalg.eigvalsh(B)
                bad = np.flatnonzero(~(w[:, 0] > 1e-12 * w[:, -1]))
                if len(bad):
                    k = bad[0]
                    errors.append((int(eln[k]), f"edge {eid[k, 0]}->{eid[k, 1]}: the {name} block of the "
                                                f"information matrix is not positive definite (eigenvalues "
                                                f"{np.array2string(w[k], precision=3)})"))
            w = np.linalg.eigvalsh(info)
            # Some public benchmarks (cubicle, rim) have full matrices that are indefinite while
            # their blocks are not; GTSAM reads them and uses its own Cholesky factor as the
            # square-root information. Keep them, and count them.
            g.indefinite = [int(x) for x in eln[~(w[:, 0] > 0)]]
    if errors:
        ln, msg = min(errors)
        raise G2oError(f"{path}:{ln}: {msg}")
    if g.dim == 3:
        T = np.zeros((len(ids), 4, 4))
        T[:, :3, :3] = _quat_to_rot_batch(vnum[:, 3:7])
        T[:, :3, 3] = vnum[:, :3]
        T[:, 3, 3] = 1.0
        g.poses = dict(zip(ids.tolist(), T))
        M = np.zeros((m, 4, 4))
        M[:, :3, :3] = _quat_to_rot_batch(enum[:, 3:7]) if m else 0
        M[:, :3, 3] = enum[:, :3]
        M[:, 3, 3] = 1.0
    else:
        g.poses = dict(zip(ids.tolist(), vnum.copy()))
        M = enum[:, :3].copy()
    g.edges = list(zip(eid[:, 0].tolist(), eid[:, 1].tolist(), M, info if m else []))
    g.edge_lines = eln.tolist()
    if not g.edges:
        raise G2oError(f"{path}: no edges")
    if not g.poses:
        # Some files (manhattan) give only edges: start from the composition along a spanning tree.
        g.poses = spanning_tree_guess(g.dim, g.edges)
        g.guess_from_edges = True
    known = np.array(sorted(g.poses), dtype=np.int64)
    for col in (0, 1):
        missing = np.flatnonzero(~np.isin(eid[:, col], known))
        if len(missing):
            k = missing[0]
            i, j = eid[k]
            errors.append((int(eln[k]), f"edge {i}->{j} refers to vertex {eid[k, col]}, which is not defined"))
    if errors:
        ln, msg = min(errors)
        raise G2oError(f"{path}:{ln}: {msg}")
    return g


def _compose2(a, b) -> np.ndarray:
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], math.atan2(math.sin(a[2] + b[2]), math.cos(a[2] + b[2]))])


def _inverse2(a) -> np.ndarray:
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2]])


def spanning_tree_guess(dim: int, edges) -> dict[int, np.ndarray]:
    """Initial poses by composing edge measurements breadth-first from the smallest vertex id
    (which is placed at the origin). Vertices not connected to it are placed at the origin too."""
    from collections import defaultdict, deque

    adj = defaultdict(list)
    for i, j, meas, _ in edges:
        adj[i].append((j, meas, False))
        adj[j].append((i, meas, True))
    ident = np.eye(4) if dim == 3 else np.zeros(3)
    poses: dict[int, np.ndarray] = {}
    for root in sorted(adj):
        if root in poses:
            continue
        poses[root] = ident.copy()
        queue = deque([root])
        while queue:
            a = queue.popleft()
            for b, meas, reverse in adj[a]:
                if b in poses:
                    continue
                if dim == 3:
                    M = np.linalg.inv(meas) if reverse else meas
                    poses[b] = poses[a] @ M
                else:
                    poses[b] = _compose2(poses[a], _inverse2(meas) if reverse else meas)
                queue.append(b)
    return poses


def _fmt(x: float) -> str:
    return repr(float(x))


def _lines(tag: str, ids: np.ndarray, nums: np.ndarray) -> list[str]:
    return [" ".join([tag, *map(str, i), *map(repr, x)]) for i, x in zip(ids.tolist(), nums.tolist())]


def write_g2o(path, g: G2oGraph) -> None:
    """Write ``g`` as g2o (temp file in the same directory, fsync, rename: never a half file)."""
    path = Path(path)
    out: list[str] = []
    vid = np.array(sorted(g.poses), dtype=np.int64).reshape(-1, 1)
    eid = np.array([(i, j) for i, j, _, _ in g.edges], dtype=np.int64).reshape(-1, 2)
    n = 6 if g.dim == 3 else 3
    iu = np.triu_indices(n)
    if g.dim == 3:
        T = np.array([g.poses[k] for k in vid[:, 0]]).reshape(-1, 4, 4)
        out += _lines("VERTEX_SE3:QUAT", vid, np.hstack([T[:, :3, 3], _rot_to_quat_batch(T[:, :3, :3])]))
        inv = np.argsort(PERM_G2O_TO_GTSAM)
        M = np.array([e[2] for e in g.edges]).reshape(-1, 4, 4)
        info = np.array([e[3] for e in g.edges]).reshape(-1, 6, 6)[:, inv][:, :, inv]
        out += _lines("EDGE_SE3:QUAT", eid, np.hstack([M[:, :3, 3], _rot_to_quat_batch(M[:, :3, :3]),
                                                         info[:, iu[0], iu[1]]]))
    else:
        P = np.array([g.poses[k] for k in vid[:, 0]]).reshape(-1, 3)
        out += _lines("VERTEX_SE2", vid, P)
        M = np.array([e[2] for e in g.edges]).reshape(-1, 3)
        info = np.array([e[3] for e in g.edges]).reshape(-1, 3, 3)
        out += _lines("EDGE_SE2", eid, np.hstack([M, info[:, iu[0], iu[1]]]))
    for k in g.fixed:
        out.append(f"FIX {k}")
    atomic_write_text(path, "\n".join(out) + "\n")


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file in the same directory and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def to_gtsam(g: G2oGraph, noise_fn=None) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """Between factors (no prior) and the file's initial values. ``noise_fn(info) -> noise model``
    replaces the Gaussian default (e.g. robust kernels)."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    if noise_fn is None:
        def noise_fn(info):
            return gtsam.noiseModel.Gaussian.Information(info)
    if g.dim == 3:
        for n, T in g.poses.items():
            values.insert(n, gtsam.Pose3(T))
        for i, j, meas, info in g.edges:
            graph.add(gtsam.BetweenFactorPose3(i, j, gtsam.Pose3(meas), noise_fn(info)))
    else:
        for n, p in g.poses.items():
            values.insert(n, gtsam.Pose2(*p))
        for i, j, meas, info in g.edges:
            graph.add(gtsam.BetweenFactorPose2(i, j, gtsam.Pose2(*meas), noise_fn(info)))
    return graph, values


def from_gtsam_values(g: G2oGraph, values: gtsam.Values) -> G2oGraph:
    """A copy of ``g`` whose vertices are ``values`` (edges unchanged)."""
    out = G2oGraph(dim=g.dim, edges=list(g.edges), fixed=list(g.fixed), source=g.source)
    for n in g.poses:
        if g.dim == 3:
            out.poses[n] = values.atPose3(n).matrix()
        else:
            p = values.atPose2(n)
            out.poses[n] = np.array([p.x(), p.y(), p.theta()])
    return out


__all__.append("atomic_write_text")

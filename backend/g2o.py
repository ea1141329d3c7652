"""Reading and writing pose graphs in the g2o text format, strictly.

Supported records (one per line, ``#`` starts a comment):

- ``VERTEX_SE3:QUAT id x y z qx qy qz qw`` and ``EDGE_SE3:QUAT i j x y z qx qy qz qw I11 I12 ... I66``
  (21 upper-triangular entries of the 6x6 information matrix, row-major, in g2o's order
  ``[tx, ty, tz, rx, ry, rz]``);
- ``VERTEX_SE2 id x y theta`` and ``EDGE_SE2 i j dx dy dtheta I11 I12 I13 I22 I23 I33``
  (order ``[x, y, theta]``, which is also GTSAM's Pose2 tangent order);
- ``FIX id`` (accepted, recorded).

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

from shared.geometry import quat_from_rot, quat_normalize, quat_to_rot, se3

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


_N_FIELDS = {"VERTEX_SE3:QUAT": 9, "EDGE_SE3:QUAT": 31, "VERTEX_SE2": 5, "EDGE_SE2": 12, "FIX": 2}


def _upper_to_sym(vals, n: int) -> np.ndarray:
    M = np.zeros((n, n))
    k = 0
    for r in range(n):
        for c in range(r, n):
            M[r, c] = M[c, r] = vals[k]
            k += 1
    return M


def _sym_to_upper(M) -> list[float]:
    n = M.shape[0]
    return [float(M[r, c]) for r in range(n) for c in range(r, n)]


def read_g2o(path) -> G2oGraph:
    """Parse a g2o file (2D or 3D). Raises :class:`G2oError` naming the file and line on bad input."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise G2oError(f"{path}: cannot read: {e}") from None
    g = G2oGraph(source=str(path))
    dims: set[int] = set()
    edge_lines: list[int] = []
    lines = text.splitlines()
    for lineno, raw in enumerate(lines, start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tok = line.split()
        tag = tok[0]
        where = f"{path}:{lineno}"
        if tag not in _N_FIELDS:
            raise G2oError(f"{where}: unsupported record {tag!r} (expected VERTEX_SE3:QUAT, EDGE_SE3:QUAT, "
                           "VERTEX_SE2, EDGE_SE2 or FIX)")
        if len(tok) != _N_FIELDS[tag]:
            trunc = " (truncated file?)" if lineno == len(lines) and len(tok) < _N_FIELDS[tag] else ""
            raise G2oError(f"{where}: {tag} needs {_N_FIELDS[tag] - 1} values, got {len(tok) - 1}{trunc}")
        try:
            ids = [int(t) for t in tok[1:3 if tag.startswith("EDGE") else 2]]
            nums = [float(t) for t in tok[1 + len(ids):]]
        except ValueError as e:
            raise G2oError(f"{where}: {e}") from None
        if any(i < 0 for i in ids):
            raise G2oError(f"{where}: negative vertex id")
        if not all(math.isfinite(v) for v in nums):
            raise G2oError(f"{where}: non-finite number")
        if tag == "FIX":
            g.fixed.append(ids[0])
            continue
        dims.add(3 if "SE3" in tag else 2)
        if len(dims) > 1:
            raise G2oError(f"{where}: file mixes 2D (SE2) and 3D (SE3) records")
        if tag.startswith("VERTEX"):
            if ids[0] in g.poses:
                raise G2oError(f"{where}: vertex {ids[0]} defined twice")
            if tag == "VERTEX_SE3:QUAT":
                try:
                    q = quat_normalize(nums[3:7])
                except ValueError:
                    raise G2oError(f"{where}: zero quaternion") from None
                g.poses[ids[0]] = se3(quat_to_rot(q), nums[:3])
            else:
                g.poses[ids[0]] = np.array(nums)
        else:
            i, j = ids
            if tag == "EDGE_SE3:QUAT":
                try:
                    q = quat_normalize(nums[3:7])
                except ValueError:
                    raise G2oError(f"{where}: zero quaternion") from None
                meas = se3(quat_to_rot(q), nums[:3])
                info = _upper_to_sym(nums[7:], 6)[np.ix_(PERM_G2O_TO_GTSAM, PERM_G2O_TO_GTSAM)]
            else:
                meas = np.array(nums[:3])
                info = _upper_to_sym(nums[3:], 3)
            if not np.all(np.diag(info) > 0):
                raise G2oError(f"{where}: information matrix has a non-positive diagonal entry")
            try:
                np.linalg.cholesky(info)
            except np.linalg.LinAlgError:
                # Some public benchmarks (cubicle, rim) have these; GTSAM reads them and uses its own
                # Cholesky factor as the square-root information. Keep them, and count them.
                g.indefinite.append(lineno)
            g.edges.append((i, j, meas, info))
            edge_lines.append(lineno)
    if not dims:
        raise G2oError(f"{path}: no vertices or edges (empty or not a g2o file)")
    g.dim = dims.pop()
    if not g.edges:
        raise G2oError(f"{path}: no edges")
    if not g.poses:
        # Some files (manhattan) give only edges: start from the composition along a spanning tree.
        g.poses = spanning_tree_guess(g.dim, g.edges)
        g.guess_from_edges = True
    for (i, j, _, _), lineno in zip(g.edges, edge_lines):
        for n in (i, j):
            if n not in g.poses:
                raise G2oError(f"{path}:{lineno}: edge {i}->{j} refers to vertex {n}, which is not defined")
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


def write_g2o(path, g: G2oGraph) -> None:
    """Write ``g`` as g2o (temp file in the same directory, fsync, rename: never a half file)."""
    path = Path(path)
    out: list[str] = []
    if g.dim == 3:
        for n in sorted(g.poses):
            T = g.poses[n]
            q = quat_from_rot(T[:3, :3])
            out.append(" ".join(["VERTEX_SE3:QUAT", str(n), *map(_fmt, T[:3, 3]), *map(_fmt, q)]))
        inv = np.argsort(PERM_G2O_TO_GTSAM)
        for i, j, meas, info in g.edges:
            q = quat_from_rot(meas[:3, :3])
            info_g2o = info[np.ix_(inv, inv)]
            out.append(" ".join(["EDGE_SE3:QUAT", str(i), str(j), *map(_fmt, meas[:3, 3]), *map(_fmt, q),
                                 *map(_fmt, _sym_to_upper(info_g2o))]))
    else:
        for n in sorted(g.poses):
            out.append(" ".join(["VERTEX_SE2", str(n), *map(_fmt, g.poses[n])]))
        for i, j, meas, info in g.edges:
            out.append(" ".join(["EDGE_SE2", str(i), str(j), *map(_fmt, meas), *map(_fmt, _sym_to_upper(info))]))
    for n in g.fixed:
        out.append(f"FIX {n}")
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

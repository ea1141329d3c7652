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

Speed (``relnav optimize`` is timed against plain GTSAM, whose reader and writer are C++): a file in
the plain layout (ASCII, no comments, one record per line, every line starting with its tag and a
space) is parsed by numpy's C tokenizer (``np.loadtxt``, one call per record type, which also
enforces the field count and parses the ids as integers); any other file, and any file that parser
refuses, goes through the line-by-line reader, which names the offending line. The value checks are
one vectorised pass shared by both. :func:`gtsam_graph` then lets ``gtsam.readG2o`` build the factor
graph of a file read the fast way (the same numbers, since that file is inside the grammar both
parsers agree on; the counts and the vertices are compared, and anything else falls back to
building the factors here). Writing a graph whose edges are still those read from a file copies
their lines verbatim (lossless, and no re-formatting); vertices are formatted in one ``%`` call.
"""

from __future__ import annotations

import math
import operator
import os
from itertools import compress, repeat
from pathlib import Path

import gtsam
import numpy as np


__all__ = ["G2oError", "G2oGraph", "read_g2o", "write_g2o", "to_gtsam", "from_gtsam_values",
           "PERM_G2O_TO_GTSAM", "spanning_tree_guess", "gtsam_graph", "g2o_text", "atomic_write_text"]

#: Index permutation from g2o's 3D order [t, r] to GTSAM's [r, t]: ``I_gtsam = I_g2o[P][:, P]``.
PERM_G2O_TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])


class G2oError(ValueError):
    """A g2o file that cannot be read (the message names the file and line)."""


class G2oGraph:
    """A pose graph as read from g2o. 3D poses are 4x4 matrices; 2D poses ``[x, y, theta]``.

    ``edges`` hold ``(i, j, measurement, information)`` with the information matrix in GTSAM's
    tangent order (Pose3: ``[r, t]``; Pose2: ``[x, y, theta]``). For a graph read from a file the
    edges are kept as arrays (:meth:`edge_arrays`) and the list of tuples is made on first use of
    ``edges``; their measurement and information arrays are read-only views of those arrays:
    replace an edge (or append one) rather than writing into its arrays."""

    def __init__(self, dim: int = 3, poses: dict | None = None, edges: list | None = None,
                 fixed: list | None = None, source: str = "", indefinite: list | None = None,
                 guess_from_edges: bool = False, edge_lines: list | None = None, _cache: dict | None = None):
        self.dim = dim
        self.poses: dict[int, np.ndarray] = {} if poses is None else poses
        self.fixed: list[int] = [] if fixed is None else fixed
        self.source = source
        self.indefinite: list[int] = [] if indefinite is None else indefinite  # lines whose information is not PD
        self.guess_from_edges = guess_from_edges  # the file had no vertices; poses were composed from edges
        self.edge_lines: list[int] = [] if edge_lines is None else edge_lines  # file line of each edge (as read)
        # What the reader knew about the edges (arrays, their text, the file); shared by the graphs
        # made from this one, and valid for each while its edges are those tuples (edges_as_read).
        self._cache: dict = {} if _cache is None else _cache
        self._edges = edges if edges is not None or "ij" in self._cache else []

    def __repr__(self) -> str:
        return f"G2oGraph(dim={self.dim}, {len(self.poses)} poses, {self.edge_count} edges, source={self.source!r})"

    @property
    def edges(self) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
        if self._edges is None:
            c = self._cache
            if "tuples" not in c:
                ij = c["ij"]
                c["tuples"] = tuple(zip(ij[:, 0].tolist(), ij[:, 1].tolist(), c["meas"], c["info"]))
            self._edges = list(c["tuples"])
        return self._edges

    @edges.setter
    def edges(self, value) -> None:
        self._edges = value

    @property
    def edge_count(self) -> int:
        return len(self._cache["ij"]) if self._edges is None else len(self._edges)

    def edges_as_read(self) -> bool:
        """True while ``edges`` are exactly the tuples :func:`read_g2o` made (none added, removed
        or replaced): the cached arrays, the file's edge lines and its GTSAM graph still apply."""
        if self._edges is None:
            return True
        snap = self._cache.get("tuples")
        return snap is not None and len(snap) == len(self._edges) and all(map(operator.is_, snap, self._edges))

    def with_poses(self, poses: dict) -> "G2oGraph":
        """A graph with these vertices and this graph's edges (shared, not copied), FIX records and
        source."""
        lazy = self._edges is None
        return G2oGraph(dim=self.dim, poses=poses, edges=None if lazy else list(self._edges), fixed=list(self.fixed),
                        source=self.source, _cache=self._cache)

    def edge_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(ij (m, 2) int64 vertex ids, measurements (m, 4, 4) or (m, 3), information (m, q, q))``
        of ``edges``, without a Python loop when they are as read."""
        if self.edges_as_read() and "ij" in self._cache:
            c = self._cache
            return c["ij"], c["meas"], c["info"]
        m = len(self.edges)
        ij = np.array([(e[0], e[1]) for e in self.edges], dtype=np.int64).reshape(m, 2)
        if self.dim == 3:
            meas = np.array([e[2] for e in self.edges], dtype=float).reshape(m, 4, 4)
            info = np.array([e[3] for e in self.edges], dtype=float).reshape(m, 6, 6)
        else:
            meas = np.array([e[2] for e in self.edges], dtype=float).reshape(m, 3)
            info = np.array([e[3] for e in self.edges], dtype=float).reshape(m, 3, 3)
        return ij, meas, info

    def vertex_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """``(ids (n,) sorted, poses (n, 4, 4) or (n, 3))`` of ``poses``."""
        ids = np.array(sorted(self.poses), dtype=np.int64)
        shape = (4, 4) if self.dim == 3 else (3,)
        P = np.array([self.poses[k] for k in ids.tolist()], dtype=float).reshape(len(ids), *shape)
        return ids, P


#: Record tag -> (number of ids, number of values).
_LAYOUT = {"VERTEX_SE3:QUAT": (1, 7), "EDGE_SE3:QUAT": (2, 28), "VERTEX_SE2": (1, 3), "EDGE_SE2": (2, 9), "FIX": (1, 0)}
_N_FIELDS = {t: 1 + a + b for t, (a, b) in _LAYOUT.items()}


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
        st = path.stat()
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise G2oError(f"{path}: cannot read: {e}") from None
    lines = text.splitlines()
    parsed = _parse_fast(text, lines)
    if parsed is None:
        parsed, fast = _parse_lines(path, lines), False
    else:
        fast = True
    g = _graph_from_records(path, *parsed)
    if fast:
        g._cache["file"] = (str(path.resolve()), st.st_mtime_ns, st.st_size)
    return g


def _dtype(tag: str) -> np.dtype:
    nid, nnum = _LAYOUT[tag]
    fields = [("tag", "S1"), ("ids", np.int64, (nid,))]
    if nnum:
        fields.append(("nums", float, (nnum,)))
    return np.dtype(fields)


def _parse_fast(text: str, lines: list[str]):
    """The records of a file in the plain layout (ASCII, no comments, every non-empty line a known
    record starting with its tag and a space), parsed by numpy's C tokenizer; ``None`` for any
    other file or any line it refuses (the line reader then names the problem)."""
    if "#" in text or not text.isascii():
        return None
    has3, has2 = "_SE3:QUAT " in text, "_SE2 " in text
    if has3 == has2:  # neither, or a mix (the line reader reports it)
        return None
    dim = 3 if has3 else 2
    tags = ("VERTEX_SE3:QUAT", "EDGE_SE3:QUAT") if dim == 3 else ("VERTEX_SE2", "EDGE_SE2")
    n = len(lines)
    covered = lines.count("")
    rec = {}
    edge_text = []
    for tag in (*tags, "FIX"):
        nid, nnum = _LAYOUT[tag]
        if tag == "FIX" and "FIX" not in text:
            mask = None
            k = 0
        else:
            mask = np.fromiter(map(str.startswith, lines, repeat(tag + " ")), bool, n)
            k = int(np.count_nonzero(mask))
        covered += k
        if k == 0:
            rec[tag] = (np.zeros(0, np.int64), np.zeros((0, nid), np.int64), np.zeros((0, nnum)))
            continue
        sel = list(compress(lines, mask))
        try:
            a = np.loadtxt(sel, dtype=_dtype(tag), comments=None, ndmin=1)
        except (ValueError, TypeError, OverflowError):
            return None
        nums = a["nums"] if nnum else np.zeros((k, 0))
        rec[tag] = (np.flatnonzero(mask) + 1, np.ascontiguousarray(a["ids"]), np.ascontiguousarray(nums, dtype=float))
        if tag == tags[1]:
            edge_text = sel
    if covered != n:
        return None
    return {dim: 0}, rec, edge_text


def _parse_lines(path: Path, lines: list[str]):
    """The line-by-line reader (any layout the format allows: comments, blank lines, tabs).
    Raises :class:`G2oError` at the first line that is not a valid record."""
    tok_by_tag: dict[str, tuple[list[int], list[list[str]]]] = {t: ([], []) for t in _N_FIELDS}
    dims: dict[int, int] = {}  # dimension -> first line
    edge_text: dict[int, list[str]] = {3: [], 2: []}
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
            if tag.startswith("EDGE"):
                edge_text[dim].append(line)
        tok_by_tag[tag][0].append(lineno)
        tok_by_tag[tag][1].append(tok[1:])
    rec = {}
    for tag, (linenos, toks) in tok_by_tag.items():
        nid, nnum = _LAYOUT[tag]
        ln = np.array(linenos, dtype=np.int64)
        if not toks:
            rec[tag] = (ln, np.zeros((0, nid), np.int64), np.zeros((0, nnum)))
            continue
        try:
            ids = np.array([t[:nid] for t in toks], dtype=np.int64)
            nums = np.array([t[nid:] for t in toks], dtype=float).reshape(len(toks), nnum)
        except (ValueError, OverflowError):
            for lineno, t in zip(linenos, toks):  # find the line
                try:
                    for x in t[:nid]:
                        if not -2**63 <= int(x) < 2**63:
                            raise ValueError(f"vertex id {x} is out of range")
                    [float(x) for x in t[nid:]]
                except ValueError as e:
                    raise G2oError(f"{path}:{lineno}: {e}") from None
            raise
        rec[tag] = (ln, ids, nums)
    dim = next(iter(dims)) if dims else 3
    return dims, rec, edge_text[dim]


def _graph_from_records(path: Path, dims: dict, rec: dict, edge_text: list[str]) -> G2oGraph:
    """The value checks (the first problem in file order is raised) and the graph."""
    g = G2oGraph(source=str(path))
    errors: list[tuple[int, str]] = []  # (line, message): the first in the file is raised

    def checked(tag):
        ln, ids, nums = rec[tag]
        bad = np.flatnonzero((ids < 0).any(axis=1))
        if len(bad):
            errors.append((int(ln[bad[0]]), "negative vertex id"))
        bad = np.flatnonzero(~np.isfinite(nums).all(axis=1))
        if len(bad):
            errors.append((int(ln[bad[0]]), "non-finite number"))
        return ln, ids, nums

    g.fixed = checked("FIX")[1][:, 0].tolist()
    if not dims:
        raise G2oError(f"{path}: no vertices or edges (empty or not a g2o file)")
    g.dim = next(iter(dims))
    vtag, etag = ("VERTEX_SE3:QUAT", "EDGE_SE3:QUAT") if g.dim == 3 else ("VERTEX_SE2", "EDGE_SE2")
    vln, vid, vnum = checked(vtag)
    eln, eid, enum = checked(etag)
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
    n = 6 if g.dim == 3 else 3
    info = np.zeros((m, n, n))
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
            up = enum[:, 7:]
        else:
            up = enum[:, 3:]
        info.reshape(m, n * n)[:, _info_slots(g.dim)] = up[:, _info_sources(g.dim)]
        bad = np.flatnonzero(~(np.diagonal(info, axis1=1, axis2=2) > 0).all(axis=1))
        if len(bad):
            errors.append((int(eln[bad[0]]), "information matrix has a non-positive diagonal entry"))
        else:
            blocks = ([("rotation", slice(0, 3)), ("translation", slice(3, 6))] if g.dim == 3
                      else [("translation", slice(0, 2))])
            for name, sl in blocks:
                B = info[:, sl, sl]
                # Positive definite with w_min > 1e-12 w_max: certain for a diagonally dominant
                # block (Gershgorin); the eigenvalues decide for the others.
                maybe = np.flatnonzero(~_dominant(B, 1e-12))
                if len(maybe):
                    w = np.linalg.eigvalsh(B[maybe])
                    bad = np.flatnonzero(~(w[:, 0] > 1e-12 * w[:, -1]))
                    if len(bad):
                        k = maybe[bad[0]]
                        errors.append((int(eln[k]), f"edge {eid[k, 0]}->{eid[k, 1]}: the {name} block of the "
                                                    f"information matrix is not positive definite (eigenvalues "
                                                    f"{np.array2string(w[bad[0]], precision=3)})"))
            # Some public benchmarks (cubicle, rim) have full matrices that are indefinite while
            # their blocks are not; GTSAM reads them and uses its own Cholesky factor as the
            # square-root information. Keep them, and count them.
            maybe = np.flatnonzero(~_dominant(info, 0.0))
            if len(maybe):
                w = np.linalg.eigvalsh(info[maybe])
                g.indefinite = [int(x) for x in eln[maybe[~(w[:, 0] > 0)]]]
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
        if m:
            M[:, :3, :3] = _quat_to_rot_batch(enum[:, 3:7])
        M[:, :3, 3] = enum[:, :3]
        M[:, 3, 3] = 1.0
    else:
        g.poses = dict(zip(ids.tolist(), vnum.copy()))
        M = enum[:, :3].copy()
    M.setflags(write=False)
    info.setflags(write=False)
    eid = np.ascontiguousarray(eid)
    eid.setflags(write=False)
    g.edge_lines = eln.tolist()
    g._cache.update(ij=eid, meas=M, info=info, text=edge_text if len(edge_text) == m else None, fix=bool(g.fixed))
    g.edges = None  # made from the arrays when first asked for
    if not m:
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



def _info_slots(dim: int) -> np.ndarray:
    """Flat indices into GTSAM's (q, q) information matrix of g2o's upper-triangle entries, each
    twice (its place and the mirror): ``info.reshape(m, q*q)[:, slots] = upper[:, sources]``."""
    q = 6 if dim == 3 else 3
    perm = np.argsort(PERM_G2O_TO_GTSAM) if dim == 3 else np.arange(q)  # g2o index -> GTSAM index
    r, c = np.triu_indices(q)
    a, b = perm[r], perm[c]
    return np.concatenate([a * q + b, b * q + a])


def _info_sources(dim: int) -> np.ndarray:
    q = 6 if dim == 3 else 3
    k = np.arange(q * (q + 1) // 2)
    return np.concatenate([k, k])


def _dominant(B: np.ndarray, rtol: float) -> np.ndarray:
    """Per matrix of the stack ``B`` (k, q, q): Gershgorin's bound proves the symmetric matrix
    positive definite with ``lambda_min > rtol * lambda_max`` (every row's diagonal exceeds the
    absolute sum of its other entries by more than ``rtol`` times the largest row sum)."""
    k, q, _ = B.shape
    A = np.abs(B)
    rows = A[:, :, 0].copy()  # absolute row sums, column by column (faster than a reduction over 3 or 6)
    for c in range(1, q):
        rows += A[:, :, c]
    d = B.reshape(k, q * q)[:, :: q + 1]
    margin = 2.0 * d - rows  # diagonal minus the other entries' absolute sum
    return margin.min(axis=1) > rtol * rows.max(axis=1)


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


def _format(tag: str, ids: np.ndarray, nums: np.ndarray) -> list[str]:
    """Record lines ``tag id... x...`` (ids as integers, numbers as ``repr``: exact round trip), in
    one ``%`` call over the whole block."""
    k = len(ids)
    if k == 0:
        return []
    ids = np.asarray(ids, dtype=np.int64).reshape(k, -1)
    nums = np.asarray(nums, dtype=float).reshape(k, -1)
    if np.abs(ids).max() >= 2**53:  # not exact as floats: one line at a time
        return [" ".join([tag, *map(str, i), *map(repr, x)]) for i, x in zip(ids.tolist(), nums.tolist())]
    row = " ".join([tag] + ["%d"] * ids.shape[1] + ["%r"] * nums.shape[1])
    return ["\n".join([row] * k) % tuple(np.hstack([ids.astype(float), nums]).ravel().tolist())]


def g2o_text(g: G2oGraph) -> str:
    """``g`` in g2o: vertices by id, the edges (their lines as read when ``g.edges_as_read()``),
    then the FIX records."""
    out: list[str] = []
    vid, P = g.vertex_arrays()
    if g.dim == 3:
        out += _format("VERTEX_SE3:QUAT", vid, np.hstack([P[:, :3, 3], _rot_to_quat_batch(P[:, :3, :3])]))
    else:
        out += _format("VERTEX_SE2", vid, P)
    text = g._cache.get("text")
    if text is not None and g.edges_as_read():
        out += text
    else:
        ij, M, info = g.edge_arrays()
        n = 6 if g.dim == 3 else 3
        iu = np.triu_indices(n)
        if g.dim == 3:
            inv = np.argsort(PERM_G2O_TO_GTSAM)
            info = info[:, inv][:, :, inv]
            out += _format("EDGE_SE3:QUAT", ij, np.hstack([M[:, :3, 3], _rot_to_quat_batch(M[:, :3, :3]),
                                                            info[:, iu[0], iu[1]]]))
        else:
            out += _format("EDGE_SE2", ij, np.hstack([M, info[:, iu[0], iu[1]]]))
    out += [f"FIX {k}" for k in g.fixed]
    return "\n".join(out) + "\n"


def write_g2o(path, g: G2oGraph, fsync: bool = True) -> None:
    """Write ``g`` as g2o (:func:`g2o_text`; temp file in the same directory, rename: never a half
    file; ``fsync``: on disk before the rename, see :func:`atomic_write_text`)."""
    atomic_write_text(path, g2o_text(g), fsync=fsync)


def atomic_write_text(path, text: str, fsync: bool = True) -> None:
    """Write ``text`` to ``path`` via a temporary file in the same directory (created exclusively,
    permissions as for any new file) and a rename: a reader (or a crash of this process) sees the
    old file or the complete new one, never a part. ``fsync``: flush the data to the disk before the
    rename, so that the new file also survives a power failure (a few milliseconds to tens of them;
    for outputs that can be made again from their input, ``fsync=False`` leaves it to the file
    system, as GTSAM's own writer does)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(100):
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{os.urandom(4).hex()}.tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            break
        except FileExistsError:
            continue
    else:
        raise FileExistsError(f"{path}: no free temporary name")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            if fsync:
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
        noise_fn = gtsam.noiseModel.Gaussian.Information
    ij, meas, info = g.edge_arrays()
    add, insert = graph.add, values.insert
    if g.dim == 3:
        pose, between = gtsam.Pose3, gtsam.BetweenFactorPose3
        for n, T in g.poses.items():
            insert(n, pose(T))
        for (i, j), M, I in zip(ij.tolist(), meas, info):
            add(between(i, j, pose(M), noise_fn(I)))
    else:
        pose, between = gtsam.Pose2, gtsam.BetweenFactorPose2
        for n, p in g.poses.items():
            insert(n, pose(*p))
        for (i, j), (x, y, th), I in zip(ij.tolist(), meas.tolist(), info):
            add(between(i, j, pose(x, y, th), noise_fn(I)))
    return graph, values


def gtsam_graph(g: G2oGraph) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """:func:`to_gtsam` with the default noise models, built by ``gtsam.readG2o`` (C++) when ``g``
    is a file read by the fast parser, unchanged since (edges as read, file size and time), without
    FIX records (``readG2o`` stops reading edges at one) and with vertices: then both parsers read
    the same numbers. The factor and vertex counts and the vertices themselves are compared with
    ``g``; on any difference the factors are built here instead."""
    f = g._cache.get("file")
    if f is not None and not g._cache.get("fix") and not g.guess_from_edges and g.edges_as_read():
        path, mtime, size = f
        try:
            st = os.stat(path)
            if (st.st_mtime_ns, st.st_size) == (mtime, size):
                graph, values = gtsam.readG2o(path, g.dim == 3)
                if graph.size() == g.edge_count and values.size() == len(g.poses) and _same_vertices(g, values):
                    return graph, values
        except (OSError, RuntimeError, ValueError, IndexError):
            pass
    return to_gtsam(g)


def _same_vertices(g: G2oGraph, values: gtsam.Values) -> bool:
    ids, P = g.vertex_arrays()
    if not np.array_equal(np.asarray(values.keys(), dtype=np.int64), ids):
        return False
    if g.dim == 3:
        A = gtsam.utilities.extractPose3(values)
        ours = np.hstack([P[:, :3, :3].reshape(-1, 9), P[:, :3, 3]])
        scale = max(1.0, float(np.abs(ours).max(initial=0.0)))
        return bool(np.abs(A - ours).max(initial=0.0) <= 1e-9 * scale)
    A = gtsam.utilities.extractPose2(values)
    scale = max(1.0, float(np.abs(P[:, :2]).max(initial=0.0)))
    dth = np.angle(np.exp(1j * (A[:, 2] - P[:, 2])))
    return bool(np.abs(A[:, :2] - P[:, :2]).max(initial=0.0) <= 1e-9 * scale and np.abs(dth).max(initial=0.0) <= 1e-9)


def poses_from_values(dim: int, values: gtsam.Values, keys) -> dict[int, np.ndarray]:
    """The poses ``keys`` of ``values`` (4x4 matrices in 3D, ``[x, y, theta]`` in 2D), extracted in
    bulk. Raises ``KeyError`` for a key without a pose."""
    keys = np.asarray(keys, dtype=np.int64)
    vkeys = np.asarray(values.keys(), dtype=np.int64)
    A = gtsam.utilities.extractPose3(values) if dim == 3 else gtsam.utilities.extractPose2(values)
    if len(A) != len(vkeys):  # other value types mixed in: one at a time
        if dim == 3:
            return {int(k): values.atPose3(int(k)).matrix() for k in keys}
        return {int(k): np.array([p.x(), p.y(), p.theta()]) for k in keys for p in [values.atPose2(int(k))]}
    idx = np.searchsorted(vkeys, keys)
    if len(keys) and (idx.max() >= len(vkeys) or not np.array_equal(vkeys[idx], keys)):
        missing = keys[(idx >= len(vkeys)) | (vkeys[np.minimum(idx, len(vkeys) - 1)] != keys)][0]
        raise KeyError(f"no pose for vertex {missing}")
    A = A[idx]
    if dim == 3:
        T = np.zeros((len(keys), 4, 4))
        T[:, :3, :3] = A[:, :9].reshape(-1, 3, 3)
        T[:, :3, 3] = A[:, 9:]
        T[:, 3, 3] = 1.0
        return dict(zip(keys.tolist(), T))
    return dict(zip(keys.tolist(), A.copy()))


def from_gtsam_values(g: G2oGraph, values: gtsam.Values) -> G2oGraph:
    """A copy of ``g`` whose vertices are ``values`` (edges unchanged)."""
    return g.with_poses(poses_from_values(g.dim, values, list(g.poses)))


__all__.append("poses_from_values")

"""The pose graph of gravity-aligned keyframe nodes, represented in GTSAM.

Nodes are keyframe frames ``N_j`` with pose ``T_WN_j`` in the world W (NED). Node frames are
gravity-aligned (``shared/MODEL.md``, "Global pose, goals"), so an edge between two
nodes is 4-DoF: a translation ``t`` (of node j's origin, in node i's frame) and a yaw ``psi``, with a
4x4 covariance over ``[x, y, z, yaw]``. The front end's noise is additive in those four numbers:
``t_meas = t + n_t`` (in N_i), ``psi_meas = psi + n_psi`` (shared/MODEL.md, new keyframe step 1).

GTSAM representation: a ``BetweenFactorPose3`` with measurement ``T_ij = (Rz(psi), t)`` whose 6x6
covariance lives in GTSAM's Pose3 tangent ``xi = [rx, ry, rz, tx, ty, tz]`` at the measurement,
right-perturbed (``T = T_ij Exp(xi)``). To first order,
``T_ij Exp(xi) = (Rz(psi) Exp(omega), t + Rz(psi) v)``, so an additive ``(dt, dpsi)`` maps to
``omega = [0, 0, dpsi]`` and ``v = Rz(psi)^T dt`` (the translation tangent is in the body frame of
the measured pose, i.e. node j's orientation). Roll and pitch between nodes are held by a tight
sigma (:data:`SIGMA_ROLL_PITCH`), which makes the graph effectively 4-DoF while every standard
Pose3 tool (chordal initialisation, Marginals, g2o files, iSAM2) still applies.

Correlated consecutive edges (``Edge.cross_covariance``, ``E[e_c e_p^T]`` with the previous edge
``p`` into this edge's from-node): the joint density of the edge errors is factorised as
``p(e_1) prod_c p(e_c | e_p)`` (first-order Markov, :mod:`backend.correlated`). The first edge, and
every edge without a cross-covariance (or whose previous edge is not in the graph), is the
``BetweenFactorPose3`` above with its marginal covariance, exactly as without correlations; an edge
with one is a factor over the three nodes ``(h, i, j)`` with the conditional covariance ``Q_c``, a
``gtsam.LinearContainerFactor`` that this graph relinearises (:meth:`PoseGraph.relinearize`;
:meth:`PoseGraph.optimize` iterates LM and relinearisation to a fixed point,
:meth:`PoseGraph.marginals` relinearises at the estimate). A cross-covariance that does not fit the
two covariances (joint not positive definite) leaves the edge independent, with a line in
``PoseGraph.warnings``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from backend.correlated import CorrelatedEdge, CorrelationError, build_containers, moved
from shared import pose4
from shared.geometry import rot_z
from shared.messages import Edge, LoopClosure

__all__ = [
    "SIGMA_ROLL_PITCH", "GraphError", "edge_pose3", "pose3_cov_from_edge_cov", "edge_cov_from_pose3_cov",
    "pose4_of", "pose3_from_pose4", "make_noise", "between_factor", "PoseGraph", "FactorRecord",
    "cov4_world_from_pose3_cov",
]

#: Standard deviation (rad) of roll and pitch between two gravity-aligned nodes: zero by
#: construction, held tight but not so tight that the information matrix is ill-conditioned.
SIGMA_ROLL_PITCH = 1e-5
#: Prior on the first node (it fixes the gauge: position, yaw and the gravity direction).
SIGMA_ANCHOR = 1e-6


class GraphError(ValueError):
    """An edge or loop closure that the graph cannot take (the reason is in the text)."""


def edge_pose3(translation, yaw: float) -> gtsam.Pose3:
    """4-DoF relative pose ``(t [m] in N_i, yaw [rad])`` -> ``gtsam.Pose3`` ``T_{N_i N_j}``."""
    return gtsam.Pose3(gtsam.Rot3(rot_z(float(yaw))), gtsam.Point3(*np.asarray(translation, float)))


def _edge_jacobian(yaw: float) -> np.ndarray:
    """6x4 map from the additive edge error ``[dx, dy, dz, dyaw]`` (dt in N_i) to the Pose3 tangent
    ``[omega, v]`` at the measurement: ``omega = [0, 0, dyaw]``, ``v = Rz(yaw)^T dt``."""
    J = np.zeros((6, 4))
    J[2, 3] = 1.0
    J[3:, :3] = rot_z(yaw).T
    return J


def pose3_cov_from_edge_cov(cov4, yaw: float, sigma_rp: float = SIGMA_ROLL_PITCH) -> np.ndarray:
    """4x4 covariance over ``[x, y, z, yaw]`` (x, y, z in N_i) -> 6x6 GTSAM Pose3 tangent covariance
    ``[rx, ry, rz, tx, ty, tz]`` (right perturbation at ``(Rz(yaw), t)``), roll/pitch held at
    ``sigma_rp``."""
    J = _edge_jacobian(yaw)
    C = J @ np.asarray(cov4, float).reshape(4, 4) @ J.T
    C[0, 0] += sigma_rp**2
    C[1, 1] += sigma_rp**2
    return 0.5 * (C + C.T)


def edge_cov_from_pose3_cov(cov6, yaw: float) -> np.ndarray:
    """Inverse of :func:`pose3_cov_from_edge_cov` on the 4-DoF part (roll/pitch rows dropped)."""
    C = np.asarray(cov6, float).reshape(6, 6)
    idx = [3, 4, 5, 2]
    Cs = C[np.ix_(idx, idx)]
    M = np.eye(4)
    M[:3, :3] = rot_z(yaw)
    return M @ Cs @ M.T


def cov4_world_from_pose3_cov(cov6, R_WN) -> np.ndarray:
    """6x6 marginal of a node pose in GTSAM's tangent (``[omega, v]`` right-perturbed, ``v`` in the
    node's frame) -> 4x4 over ``[x, y, z, yaw]`` in W: ``dp_W = R_WN v``, ``dyaw = omega_z`` (exact
    for a level node; relnav's nodes are level to ``SIGMA_ROLL_PITCH``). Roll and pitch dropped."""
    M = np.zeros((4, 6))
    M[:3, 3:] = np.asarray(R_WN, float)
    M[3, 2] = 1.0
    C = M @ np.asarray(cov6, float).reshape(6, 6) @ M.T
    return 0.5 * (C + C.T)


def pose4_of(pose: gtsam.Pose3) -> np.ndarray:
    """``gtsam.Pose3`` -> ``[x, y, z, yaw]`` (yaw ZYX)."""
    return pose4.from_matrix(pose.matrix())


def pose3_from_pose4(p4) -> gtsam.Pose3:
    p4 = np.asarray(p4, float)
    return edge_pose3(p4[:3], p4[3])


def make_noise(cov6, robust: str | None = None, robust_k: float | None = None):
    """Gaussian noise model from a 6x6 covariance, optionally wrapped in a robust kernel
    (``"huber"``, k = 1.345 by default, or ``"cauchy"``, k = 1.0; k is on the whitened residual)."""
    base = gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov6, float))
    if robust in (None, "none"):
        return base
    if robust == "huber":
        est = gtsam.noiseModel.mEstimator.Huber.Create(1.345 if robust_k is None else robust_k)
    elif robust == "cauchy":
        est = gtsam.noiseModel.mEstimator.Cauchy.Create(1.0 if robust_k is None else robust_k)
    else:
        raise GraphError(f"unknown robust kernel {robust!r} (use huber, cauchy or none)")
    return gtsam.noiseModel.Robust.Create(est, base)


def T_ij_matrix(edge) -> np.ndarray:
    """4x4 ``(Rz(yaw), t)`` of an Edge or LoopClosure."""
    return pose4.to_matrix([*edge.translation, edge.yaw])


def between_factor(i: int, j: int, translation, yaw: float, cov4, robust: str | None = None,
                   sigma_rp: float = SIGMA_ROLL_PITCH) -> gtsam.BetweenFactorPose3:
    """One 4-DoF edge ``i -> j`` as a GTSAM factor (keys are the node ids)."""
    cov6 = pose3_cov_from_edge_cov(cov4, yaw, sigma_rp)
    return gtsam.BetweenFactorPose3(int(i), int(j), edge_pose3(translation, yaw), make_noise(cov6, robust))


class _LinPoints:
    """Where each correlated factor is linearised, in growing arrays (the motion check is
    vectorised: it runs after every iSAM2 relinearisation)."""

    def __init__(self):
        self.slot: dict[int, int] = {}  # factor index -> row
        self.keys = np.zeros((0, 3), np.int64)
        self.R = np.zeros((0, 3, 3, 3))
        self.t = np.zeros((0, 3, 3))
        self.n = 0

    def _row(self, k: int) -> int:
        if k not in self.slot:
            if self.n == len(self.keys):
                m = max(64, 2 * self.n)
                self.keys = np.resize(self.keys, (m, 3))
                self.R = np.resize(self.R, (m, 3, 3, 3))
                self.t = np.resize(self.t, (m, 3, 3))
            self.slot[k] = self.n
            self.n += 1
        return self.slot[k]

    def set(self, k: int, keys, T) -> None:
        r = self._row(k)
        T = np.asarray(T, float)
        self.keys[r], self.R[r], self.t[r] = keys, T[:, :3, :3], T[:, :3, 3]

    @staticmethod
    def _poses(values: gtsam.Values, nodes) -> tuple[np.ndarray, np.ndarray]:
        """``R (k, 3, 3), t (k, 3)`` of ``nodes`` in ``values`` (a few: one by one; many: extracted)."""
        nodes = np.asarray(nodes, np.int64).ravel()
        if len(nodes) < 300:
            T = np.array([values.atPose3(int(n)).matrix() for n in nodes]).reshape(-1, 4, 4)
            return T[:, :3, :3], T[:, :3, 3]
        keys = np.array(list(values.keys()), np.int64)
        order = np.argsort(keys)
        M = gtsam.utilities.extractPose3(values)
        pos = order[np.searchsorted(keys[order], nodes)]
        return M[pos, :9].reshape(-1, 3, 3), M[pos, 9:12]

    def set_many(self, ks, values: gtsam.Values) -> None:
        rows = [self._row(k) for k in ks]
        R, t = self._poses(values, self.keys[rows])
        self.R[rows], self.t[rows] = R.reshape(-1, 3, 3, 3), t.reshape(-1, 3, 3)

    def motion(self, values: gtsam.Values, ks) -> np.ndarray:
        """For factors ``ks``: the largest motion of their three poses from the linearisation point."""
        rows = np.array([self.slot[k] for k in ks], np.int64)
        R, t = self._poses(values, self.keys[rows])
        d = moved(self.R[rows].reshape(-1, 3, 3), self.t[rows].reshape(-1, 3), R, t)
        return d.reshape(-1, 3).max(axis=1)


@dataclass
class FactorRecord:
    """What the graph knows about one factor besides GTSAM: its kind and the 4-DoF measurement."""

    kind: str  # "odometry" or "loop_closure"
    i: int
    j: int
    translation: np.ndarray
    yaw: float
    cov4: np.ndarray
    source: str = ""
    lc_id: int = -1
    cross4: np.ndarray | None = None  # odometry: E[e e_prev^T] in use (a correlated factor), else None


@dataclass
class PoseGraph:
    """Keyframe nodes and 4-DoF edges. Factor 0 is the anchor prior on the first node.

    Odometry edges (from the front end) are known inliers; loop closures may be screened and
    down-weighted (``backend/outliers.py``). Re-sent edges (same ``from_node -> to_node``) and
    loop closures (same id) are ignored, so the front end may resend whatever was not acknowledged.
    Edges with a cross-covariance become correlated factors (module docstring): ``correlated``
    maps their factor index to the :class:`backend.correlated.CorrelatedEdge`.
    """

    sigma_rp: float = SIGMA_ROLL_PITCH
    graph: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    estimate: gtsam.Values = field(default_factory=gtsam.Values)
    records: list[FactorRecord | None] = field(default_factory=list)  # parallel to graph factors
    odometry_keys: set = field(default_factory=set)  # {(i, j)}
    lc_ids: set = field(default_factory=set)
    pending: list[Edge] = field(default_factory=list)  # edges whose from_node is not known yet
    first_node: int | None = None
    correlated: dict = field(default_factory=dict)  # factor index -> CorrelatedEdge
    warnings: list[str] = field(default_factory=list)  # cross-covariances not used, and why
    _into: dict = field(default_factory=dict)  # node -> factor index of the odometry edge into it
    _lin: "_LinPoints" = field(default_factory=lambda: _LinPoints())  # where each correlated factor is linearised
    _on_node: dict = field(default_factory=dict)  # node -> correlated factor indices on it

    # -------------------------------------------------------------------- building
    def nodes(self) -> list[int]:
        return sorted(int(k) for k in self.estimate.keys())

    def has_node(self, node: int) -> bool:
        return self.estimate.exists(int(node))

    def anchor(self, node: int, T_WN: np.ndarray | None = None) -> None:
        """Start the graph at ``node`` with pose ``T_WN`` (identity by default)."""
        if self.first_node is not None:
            raise GraphError(f"graph already anchored at node {self.first_node}")
        pose = gtsam.Pose3() if T_WN is None else gtsam.Pose3(np.asarray(T_WN, float))
        self.first_node = int(node)
        self.estimate.insert(int(node), pose)
        self.graph.add(gtsam.PriorFactorPose3(int(node), pose, gtsam.noiseModel.Isotropic.Sigma(6, SIGMA_ANCHOR)))
        self.records.append(None)

    def add_edge(self, edge: Edge, pose_of=None, parent_of=None) -> list[int]:
        """Add an odometry edge; returns the indices of the factors added (empty if it was a
        duplicate or is pending until its ``from_node`` is known). ``pose_of(node) -> gtsam.Pose3``:
        where a correlated factor is linearised at its known nodes (default: this graph's estimate);
        at the new node: ``parent_of(from_node)`` (default ``pose_of``) composed with the edge, which
        is where an optimiser that places new nodes that way evaluates it (``backend/incremental.py``)."""
        return self._add_edge_impl(edge, pose_of, None, parent_of)

    def _add_edge_impl(self, edge: Edge, pose_of, deferred, parent_of=None) -> list[int]:
        key = (edge.from_node, edge.to_node)
        if key in self.odometry_keys or any((e.from_node, e.to_node) == key for e in self.pending):
            return []
        if self.first_node is None:
            self.anchor(edge.from_node)
        if not self.has_node(edge.from_node):
            if self.has_node(edge.to_node):
                raise GraphError(f"edge {edge.from_node}->{edge.to_node}: only the new node is known")
            self.pending.append(edge)
            return []
        added = [self._add_odometry(edge, pose_of, deferred, parent_of)]
        # Edges that were waiting for this node.
        progress = True
        while progress and self.pending:
            progress = False
            for e in list(self.pending):
                if self.has_node(e.from_node):
                    self.pending.remove(e)
                    added.append(self._add_odometry(e, pose_of, deferred, parent_of))
                    progress = True
        return added

    def add_edges(self, edges, pose_of=None, errors: list | None = None, parent_of=None) -> list[int]:
        """:meth:`add_edge` for many edges, with the correlated factors built in one vectorised pass
        (measured 3-4x faster than one by one). Linearisation points: ``pose_of`` for nodes known
        before, the edges chained from them for the new ones. An edge the graph cannot take is
        skipped with its message appended to ``errors`` (None: the first such :class:`GraphError`
        is raised once the others are in)."""
        deferred: list = []
        lin: dict = {}
        added = []
        first_error = None
        for e in edges:
            try:
                added += self._add_edge(e, pose_of, deferred, lin, parent_of)
            except GraphError as err:
                if errors is not None:
                    errors.append(str(err))
                elif first_error is None:
                    first_error = err
        self._finish_deferred(deferred, pose_of, lin)
        if first_error is not None:
            raise first_error
        return added

    def _add_edge(self, edge, pose_of, deferred, lin, parent_of=None) -> list[int]:
        ks = self._add_edge_impl(edge, pose_of, deferred, parent_of)
        parent = parent_of or pose_of
        for k in ks:
            r = self.records[k]
            base = lin[r.i] if r.i in lin else (parent(r.i) if parent else self.estimate.atPose3(r.i))
            lin[r.j] = base.compose(edge_pose3(r.translation, r.yaw))
        return ks

    def _finish_deferred(self, deferred, pose_of, lin) -> None:
        if not deferred:
            return
        recs = [(k, self.records[prev], self.records[k], cross) for k, prev, cross in deferred]
        built = CorrelatedEdge.build_many(
            [p.i for _, p, _, _ in recs], [p.j for _, p, _, _ in recs], [r.j for _, _, r, _ in recs],
            [edge_pose3(p.translation, p.yaw).matrix() for _, p, _, _ in recs], [p.cov4 for _, p, _, _ in recs],
            [edge_pose3(r.translation, r.yaw).matrix() for _, _, r, _ in recs], [r.cov4 for _, _, r, _ in recs],
            [c for _, _, _, c in recs], self.sigma_rp)
        ok = []
        for (k, p, r, _), ce in zip(recs, built):
            if isinstance(ce, CorrelationError):
                self.warnings.append(f"edge {r.i}->{r.j}: {ce}: taken as independent")
                self.graph.replace(k, between_factor(r.i, r.j, r.translation, r.yaw, r.cov4, sigma_rp=self.sigma_rp))
                r.cross4 = None
            else:
                self.correlated[k] = ce
                ok.append(k)
        if not ok:
            return
        vals = gtsam.Values()
        for n in sorted({n for k in ok for n in self.correlated[k].keys}):
            vals.insert(n, lin[n] if n in lin else (pose_of(n) if pose_of else self.estimate.atPose3(n)))
        for k, f in zip(ok, build_containers([self.correlated[k] for k in ok], vals)):
            self.graph.replace(k, f)
            self._lin.set(k, self.correlated[k].keys, [vals.atPose3(n).matrix() for n in self.correlated[k].keys])
            for n in self.correlated[k].keys:
                self._on_node.setdefault(n, []).append(k)

    def _add_odometry(self, edge: Edge, pose_of=None, deferred=None, parent_of=None) -> int:
        cov4 = edge.matrix()
        T_ij = edge_pose3(edge.translation, edge.yaw)
        if not self.has_node(edge.to_node):
            self.estimate.insert(edge.to_node, self.estimate.atPose3(edge.from_node).compose(T_ij))
        k = self.graph.size()
        if deferred is not None and edge.cross_covariance and edge.from_node in self._into:
            # built by _finish_deferred (vectorised); a null slot until then
            self.graph.resize(k + 1)
            deferred.append((k, self._into[edge.from_node], edge.cross_matrix().copy()))
            self.records.append(FactorRecord("odometry", edge.from_node, edge.to_node,
                                             np.asarray(edge.translation, float), float(edge.yaw), cov4,
                                             cross4=edge.cross_matrix().copy()))
            self.odometry_keys.add((edge.from_node, edge.to_node))
            self._into[edge.to_node] = k
            return k
        ce = self._correlated_edge(edge, cov4)
        if ce is None:
            self.graph.add(between_factor(edge.from_node, edge.to_node, edge.translation, edge.yaw, cov4,
                                          sigma_rp=self.sigma_rp))
        else:
            at = pose_of or self.estimate.atPose3
            lin = gtsam.Values()
            lin.insert(ce.h, at(ce.h))
            lin.insert(ce.i, at(ce.i))
            lin.insert(ce.j, (parent_of or at)(ce.i).compose(T_ij))
            self.graph.add(ce.container(lin))
            self.correlated[k] = ce
            self._lin.set(k, ce.keys, [lin.atPose3(n).matrix() for n in ce.keys])
            for n in ce.keys:
                self._on_node.setdefault(n, []).append(k)
        self.records.append(FactorRecord("odometry", edge.from_node, edge.to_node,
                                         np.asarray(edge.translation, float), float(edge.yaw), cov4,
                                         cross4=None if ce is None else edge.cross_matrix().copy()))
        self.odometry_keys.add((edge.from_node, edge.to_node))
        self._into[edge.to_node] = k
        return k

    def _correlated_edge(self, edge: Edge, cov4) -> CorrelatedEdge | None:
        """The Markov factor of ``edge`` given the odometry edge into its from-node, or None (no
        cross-covariance, no previous edge, or one that does not fit: a warning)."""
        cross = edge.cross_matrix()
        if cross is None:
            return None
        prev = self._into.get(edge.from_node)
        if prev is None:
            if np.any(cross != 0):
                self.warnings.append(f"edge {edge.from_node}->{edge.to_node}: cross-covariance given but no "
                                     f"edge into node {edge.from_node} in the graph: taken as independent")
            return None
        p = self.records[prev]
        try:
            return CorrelatedEdge.build(p.i, p.j, edge.to_node, edge_pose3(p.translation, p.yaw).matrix(), p.cov4,
                                        T_ij_matrix(edge), cov4, cross, self.sigma_rp)
        except CorrelationError as e:
            self.warnings.append(f"edge {edge.from_node}->{edge.to_node}: {e}: taken as independent")
            return None

    def add_loop_closure(self, lc: LoopClosure, robust: str | None = None) -> int | None:
        """Add a loop closure between two known nodes; returns its factor index (None if duplicate)."""
        if lc.id in self.lc_ids:
            return None
        for n in (lc.from_node, lc.to_node):
            if not self.has_node(n):
                raise GraphError(f"loop closure {lc.id}: node {n} is not in the graph")
        cov4 = lc.matrix()
        self.graph.add(between_factor(lc.from_node, lc.to_node, lc.translation, lc.yaw, cov4, robust,
                                      sigma_rp=self.sigma_rp))
        self.records.append(FactorRecord("loop_closure", lc.from_node, lc.to_node,
                                         np.asarray(lc.translation, float), float(lc.yaw), cov4,
                                         lc.source, lc.id))
        self.lc_ids.add(lc.id)
        return self.graph.size() - 1

    # -------------------------------------------------------------------- queries
    def odometry_factor_indices(self) -> list[int]:
        """Anchor prior and odometry factors: GNC's known inliers."""
        return [k for k, r in enumerate(self.records) if r is None or r.kind == "odometry"]

    def loop_closure_factor_indices(self) -> list[int]:
        return [k for k, r in enumerate(self.records) if r is not None and r.kind == "loop_closure"]

    def subgraph(self, factor_indices) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph()
        for k in factor_indices:
            g.add(self.graph.at(k))
        return g

    def error(self, values: gtsam.Values | None = None) -> float:
        """GTSAM's objective ``0.5 sum ||r||^2_Sigma`` at ``values`` (default: the current estimate)."""
        return float(self.graph.error(self.estimate if values is None else values))

    def relinearize(self, values: gtsam.Values | None = None, threshold: float | None = None,
                    nodes=None) -> list[int]:
        """Rebuild the correlated factors at ``values`` (default: the estimate): all of them (or those
        on ``nodes``), with ``threshold`` only those with a pose that moved more than that
        (:func:`backend.correlated.moved`, rad / m) from their linearisation point. Returns the
        factor indices replaced."""
        values = self.estimate if values is None else values
        if nodes is None:
            ks = list(self.correlated)
        else:
            ks = sorted({k for n in nodes for k in self._on_node.get(int(n), ())})
        if threshold is not None and ks:
            ks = [k for k, d in zip(ks, self._lin.motion(values, ks)) if d > threshold]
        if not ks:
            return ks
        for k, f in zip(ks, build_containers([self.correlated[k] for k in ks], values)):
            self.graph.replace(k, f)
        self._lin.set_many(ks, values)
        return ks

    def correlated_motion(self, values: gtsam.Values | None = None) -> np.ndarray:
        """For each correlated factor (in ``correlated``'s order), how far its three poses in
        ``values`` are from where it was linearised (the largest of the three, rad / m)."""
        if not self.correlated:
            return np.zeros(0)
        values = self.estimate if values is None else values
        return self._lin.motion(values, list(self.correlated))

    def optimize(self, max_iterations: int = 100, initial: gtsam.Values | None = None,
                 tol: float = 1e-6, max_relinearizations: int = 10) -> gtsam.Values:
        """Batch Levenberg-Marquardt from ``initial`` (default: the current estimate); the estimate is
        replaced. With correlated factors, LM and :meth:`relinearize` alternate until no factor's
        poses moved more than ``tol`` (rad / m) from its linearisation point: a stationary point of
        the nonlinear cost (the factors are exact in value and Jacobian where they are linearised)."""
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        params.setRelativeErrorTol(1e-8)
        vals = self.estimate if initial is None else initial
        if not self.correlated:
            self.estimate = gtsam.LevenbergMarquardtOptimizer(self.graph, vals, params).optimize()
            return self.estimate
        # 1. the large moves with exact nonlinear factors: each correlated edge as a between factor
        #    with its marginal covariance (the optimum differs from the correlated one by a fraction of
        #    the edges' sigmas); 2. Gauss-Newton steps (full steps: LM's damping crawls along weakly
        #    determined directions, measured) with the correlated factors relinearised at the current
        #    point each time (a container's Jacobian is exact only where it was built).
        plain = gtsam.NonlinearFactorGraph()
        for k in range(self.graph.size()):
            r = self.records[k]
            plain.add(between_factor(r.i, r.j, r.translation, r.yaw, r.cov4, sigma_rp=self.sigma_rp)
                      if k in self.correlated else self.graph.at(k))
        vals = gtsam.LevenbergMarquardtOptimizer(plain, vals, params).optimize()
        step = gtsam.GaussNewtonParams()
        step.setMaxIterations(1)
        for it in range(max_relinearizations):
            motion = self.correlated_motion(vals).max()
            if it and motion <= tol:
                break
            if motion > 0:
                self.relinearize(vals)
            vals = gtsam.GaussNewtonOptimizer(self.graph, vals, step).optimize()
        self.estimate = vals
        return self.estimate

    def T_WN(self, node: int, values: gtsam.Values | None = None) -> np.ndarray:
        """4x4 pose of node ``node`` in W."""
        return (self.estimate if values is None else values).atPose3(int(node)).matrix()

    def positions(self, values: gtsam.Values | None = None) -> dict[int, np.ndarray]:
        v = self.estimate if values is None else values
        return {n: v.atPose3(n).translation() for n in self.nodes()}

    def marginals(self, values: gtsam.Values | None = None) -> gtsam.Marginals:
        """``gtsam.Marginals`` at ``values`` (default: the estimate); correlated factors are
        relinearised there first, so the marginals are those of the nonlinear model."""
        values = self.estimate if values is None else values
        if self.correlated:
            self.relinearize(values, threshold=0.0)
        return gtsam.Marginals(self.graph, values)

    def marginal_covariance(self, node: int) -> np.ndarray:
        """6x6 marginal of node ``node`` in GTSAM's tangent (``[omega, v]``, right-perturbed)."""
        return self.marginals().marginalCovariance(int(node))

    def node_covariances(self, nodes=None, values: gtsam.Values | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(nodes (K,), C (K, 4, 4))``: each node's marginal covariance over ``[x, y, z, yaw]`` in
        the graph's world frame (:func:`cov4_world_from_pose3_cov`), from one ``gtsam.Marginals``
        (measured: 0.1 s to factor 5,000 nodes, then 0.1 ms per node)."""
        values = self.estimate if values is None else values
        nodes = np.asarray(self.nodes() if nodes is None else nodes, dtype=np.int64)
        m = self.marginals(values)
        C = np.array([cov4_world_from_pose3_cov(m.marginalCovariance(int(n)), values.atPose3(int(n)).rotation().matrix())
                      for n in nodes]).reshape(-1, 4, 4)
        return nodes, C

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
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from shared import pose4
from shared.geometry import rot_z
from shared.messages import Edge, LoopClosure

__all__ = [
    "SIGMA_ROLL_PITCH", "GraphError", "edge_pose3", "pose3_cov_from_edge_cov", "edge_cov_from_pose3_cov",
    "pose4_of", "pose3_from_pose4", "make_noise", "between_factor", "PoseGraph", "FactorRecord",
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


def between_factor(i: int, j: int, translation, yaw: float, cov4, robust: str | None = None,
                   sigma_rp: float = SIGMA_ROLL_PITCH) -> gtsam.BetweenFactorPose3:
    """One 4-DoF edge ``i -> j`` as a GTSAM factor (keys are the node ids)."""
    cov6 = pose3_cov_from_edge_cov(cov4, yaw, sigma_rp)
    return gtsam.BetweenFactorPose3(int(i), int(j), edge_pose3(translation, yaw), make_noise(cov6, robust))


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


@dataclass
class PoseGraph:
    """Keyframe nodes and 4-DoF edges. Factor 0 is the anchor prior on the first node.

    Odometry edges (from the front end) are known inliers; loop closures may be screened and
    down-weighted (``backend/outliers.py``). Re-sent edges (same ``from_node -> to_node``) and
    loop closures (same id) are ignored, so the front end may resend whatever was not acknowledged.
    """

    sigma_rp: float = SIGMA_ROLL_PITCH
    graph: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    estimate: gtsam.Values = field(default_factory=gtsam.Values)
    records: list[FactorRecord | None] = field(default_factory=list)  # parallel to graph factors
    odometry_keys: set = field(default_factory=set)  # {(i, j)}
    lc_ids: set = field(default_factory=set)
    pending: list[Edge] = field(default_factory=list)  # edges whose from_node is not known yet
    first_node: int | None = None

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

    def add_edge(self, edge: Edge) -> list[int]:
        """Add an odometry edge; returns the indices of the factors added (empty if it was a
        duplicate or is pending until its ``from_node`` is known)."""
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
        added = [self._add_odometry(edge)]
        # Edges that were waiting for this node.
        progress = True
        while progress and self.pending:
            progress = False
            for e in list(self.pending):
                if self.has_node(e.from_node):
                    self.pending.remove(e)
                    added.append(self._add_odometry(e))
                    progress = True
        return added

    def _add_odometry(self, edge: Edge) -> int:
        cov4 = edge.matrix()
        T_ij = edge_pose3(edge.translation, edge.yaw)
        if not self.has_node(edge.to_node):
            self.estimate.insert(edge.to_node, self.estimate.atPose3(edge.from_node).compose(T_ij))
        self.graph.add(between_factor(edge.from_node, edge.to_node, edge.translation, edge.yaw, cov4,
                                      sigma_rp=self.sigma_rp))
        self.records.append(FactorRecord("odometry", edge.from_node, edge.to_node,
                                         np.asarray(edge.translation, float), float(edge.yaw), cov4))
        self.odometry_keys.add((edge.from_node, edge.to_node))
        return self.graph.size() - 1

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

    def optimize(self, max_iterations: int = 100) -> gtsam.Values:
        """Batch Levenberg-Marquardt from the current estimate; the estimate is replaced."""
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        params.setRelativeErrorTol(1e-8)
        self.estimate = gtsam.LevenbergMarquardtOptimizer(self.graph, self.estimate, params).optimize()
        return self.estimate

    def T_WN(self, node: int, values: gtsam.Values | None = None) -> np.ndarray:
        """4x4 pose of node ``node`` in W."""
        return (self.estimate if values is None else values).atPose3(int(node)).matrix()

    def positions(self, values: gtsam.Values | None = None) -> dict[int, np.ndarray]:
        v = self.estimate if values is None else values
        return {n: v.atPose3(n).translation() for n in self.nodes()}

    def marginal_covariance(self, node: int) -> np.ndarray:
        """6x6 marginal of node ``node`` in GTSAM's tangent (``[omega, v]``, right-perturbed)."""
        return gtsam.Marginals(self.graph, self.estimate).marginalCovariance(int(node))

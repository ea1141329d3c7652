"""The 6-DoF pose graph of camera keyframes, for runs without an IMU (VO only).

Without a gyro and accelerometer there is no gravity direction, so keyframe nodes cannot be
gravity-aligned and the 4-DoF edges of :mod:`backend.graph` do not apply. Here a node is a
keyframe **camera** pose ``T_WC`` (OpenCV optical axes; W = the first keyframe's camera, which is
anchored at the identity) and every edge is a full 6-DoF relative pose ``T_CiCj`` with a 6x6
covariance.

Conventions (shared/MODEL.md, "VO-only runs"):

- tangent order ``[omega (rad), v (m)]``, right perturbation: a measurement
  ``Z = T_CiCj Exp(n)``, ``n ~ N(0, Sigma)``. This is the VO's covariance convention
  (:class:`frontend.vo.odometry.VoResult`) and GTSAM's Pose3 convention: a
  ``BetweenFactorPose3(i, j, Z, Gaussian(Sigma))`` has the error ``Log(Z^-1 T_i^-1 T_j)`` (the
  Expmap chart), which is ``-n`` at the truth, so ``Sigma`` goes in unchanged
  (``tests/test_vo_only.py`` checks it by Monte Carlo against ``gtsam.Marginals``);
- a dead-reckoned chain of edges ``E_m = T_{C(m-1) C(m)}``: node poses ``T_m = T_{m-1} E_m``. A
  right perturbation of edge m moves every later node by the **left** (world-frame) perturbation
  ``w_m = Ad(T_m) n_m`` (``T_{m-1} E_m Exp(n_m) = Exp(Ad(T_m) n_m) T_m``), so to first order
  ``T_b = Exp(W_b) T^_b`` with ``W_b = sum_{m <= b} w_m`` (:class:`Chain6`, prefix sums of
  ``Ad(T_m) Sigma_m Ad(T_m)^T``);
- a cycle ``X_1 X_2 ... X_n`` of loop closures and odometry segments, each with a left perturbation
  ``X_k = Exp(d_k) X^_k``, is ``Exp(xi) X^_1 ... X^_n`` with ``xi = sum_k Ad(X^_1 ... X^_{k-1}) d_k``
  (:func:`cycle_distance2`). Odometry segments of one cycle share edges; their perturbations are
  written in the independent ``w_m``, so the shared edges are counted once with their right sign.
  A loop closure ``Z = Z^ Exp(n)`` is ``Exp(Ad(Z^) n) Z^``; its inverse ``Exp(-n) Z^-1``.

Screening of loop closures (:class:`LoopScreen6`): each against the odometry alone (its cycle
``Z^-1 T_i^-1 T_j`` within the chi-square bound, 6 dof), then PCM (Mangelson et al. 2018) in SE(3):
two loop closures ``a: i -> j`` and ``b: k -> l`` are consistent when ``Z_a^-1 (T_i^-1 T_k) Z_b
(T_l^-1 T_j)`` is the identity within its first-order covariance; the largest mutually consistent
set is kept (:func:`backend.outliers.max_clique`). Optionally GNC (truncated least squares, GTSAM)
over the kept set with the odometry and the anchor as known inliers (:meth:`PoseGraph6.gnc`).

Candidates from the graph's estimate (:func:`pose_candidates`): earlier nodes that the estimate,
within the chained covariance, cannot tell from a pose whose view overlaps the current one.

Per-image errors (``image_cov``, optional, on in VO-only runs on the Kinect): the errors of the VO's
relative poses against the motion capture are mostly each **image's own** pose error ``a_k``
(timing jitter, rolling shutter, depth; the truth's own ~1 mm is a small part), shared by every
edge that touches the image: an edge measures ``X_i^-1 X_j Exp(n_ij)`` of the image poses
``X_k = T_k Exp(a_k)``, ``a_k ~ N(0, image_cov)``, with independent ``n_ij``. Counted once per
edge as independent noise, loop closures "average" them away and the graph is overconfident
(shared/MODEL.md, "VO-only runs"). So each node has two variables: the camera ``T_k`` (key
``k``) and the image ``X_k`` (key :func:`image_key`), joined by ``BetweenFactorPose3(k, X_k,
I, image_cov)``; the edges join the image variables. The optimum has ``T_k = X_k`` (nothing else
touches ``T_k``); the camera's marginal includes ``a_k`` and, relative to the anchored first
camera, ``a_first``. The image errors cancel in every cycle (each image variable appears in
both directions), so the screening's chained covariance is that of the edges alone.

Saved maps (:func:`save_map6`, :func:`load_map6`): a folder with ``graph.g2o`` (``VERTEX_SE3:QUAT``
camera poses T_WC and ``EDGE_SE3:QUAT`` edges with their full information matrices, g2o's order;
``relnav optimize`` reads it), ``keyframes/NNNNNNNN.msgpack`` (+ ``.png``) and ``metadata.json``
with ``"format": "relnav-vo-map"`` (so that the 4-DoF map reader :func:`backend.store.load_map`
refuses it instead of reading 6-DoF edges as 4-DoF ones), the kind of every edge and the camera's
distortion (the keyframes' images are the raw ones).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import gtsam
import numpy as np
from scipy.stats import chi2

from backend.outliers import max_clique
from shared.geometry import se3_adjoint, se3_inv, se3_log

__all__ = ["SIGMA_ANCHOR", "image_key", "Graph6Error", "Factor6", "PoseGraph6", "Chain6", "cycle_distance2",
           "LoopScreen6", "pairwise_d2", "view_overlap", "pose_candidates", "check_cov6", "MAP6_FORMAT", "save_map6", "load_map6", "is_map6"]

#: Prior on the first node (it fixes the gauge: all six degrees of freedom).
SIGMA_ANCHOR = 1e-6


#: Keys of the image variables X_k (module docstring): gtsam.Symbol('i', k); node keys are the
#: plain node numbers, all below this.
_IMAGE_KEY0 = gtsam.symbol("i", 0)


def image_key(node: int) -> int:
    """GTSAM key of node ``node``'s image pose ``X_k`` (graphs with ``image_cov``)."""
    return gtsam.symbol("i", int(node))


class Graph6Error(ValueError):
    """An edge or loop closure the graph cannot take (the reason is in the text)."""


def check_cov6(cov, what: str) -> np.ndarray:
    """A 6x6 covariance as a symmetric float array; raises :class:`Graph6Error` unless it is finite
    and positive definite with eigenvalues in ``[1e-14, 1e4]`` (the back end's bounds)."""
    C = np.asarray(cov, float)
    if C.shape != (6, 6) or not np.all(np.isfinite(C)):
        raise Graph6Error(f"{what}: covariance must be a finite 6x6 matrix")
    C = 0.5 * (C + C.T)
    ev = np.linalg.eigvalsh(C)
    if ev[0] < 1e-14 or ev[-1] > 1e4:
        raise Graph6Error(f"{what}: covariance eigenvalues {ev[0]:.3g} .. {ev[-1]:.3g} outside [1e-14, 1e4]")
    return C


def _check_pose(T, what: str) -> np.ndarray:
    T = np.asarray(T, float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise Graph6Error(f"{what}: pose must be a finite 4x4 transform")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise Graph6Error(f"{what}: rotation is not orthonormal with det +1")
    return T


@dataclass
class Factor6:
    """One factor besides the anchor: ``kind`` ("odometry", "loop_closure", or "image": camera
    ``i`` to its image pose, ``i == j``), nodes ``i -> j``,
    measurement ``T`` = T_CiCj (4x4), covariance ``cov`` (6x6, ``[omega, v]``, right perturbation),
    and for loop closures ``source`` and ``lc_id``."""

    kind: str
    i: int
    j: int
    T: np.ndarray
    cov: np.ndarray
    source: str = ""
    lc_id: int = -1


@dataclass
class PoseGraph6:
    """Keyframe camera poses ``T_WC`` and 6-DoF edges in GTSAM. Factor 0 is the anchor prior.

    The odometry must form one chain ``first, first+1, ...`` (what the VO gives); loop closures
    join any two nodes of it. ``estimate`` starts as the dead-reckoned chain. ``image_cov``: the
    per-image error's 6x6 covariance (module docstring), None for none (edges join the cameras)."""

    graph: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    estimate: gtsam.Values = field(default_factory=gtsam.Values)
    records: list[Factor6 | None] = field(default_factory=list)  # parallel to graph factors
    first_node: int | None = None
    last_node: int | None = None
    lc_ids: set = field(default_factory=set)
    image_cov: np.ndarray | None = None

    def __post_init__(self):
        if self.image_cov is not None:
            self.image_cov = check_cov6(self.image_cov, "image_cov")

    def _key(self, node: int) -> int:
        """The key the edges join: the image variable, or the camera without ``image_cov``."""
        return int(node) if self.image_cov is None else image_key(node)

    def _insert(self, node: int, pose: gtsam.Pose3) -> None:
        self.estimate.insert(int(node), pose)
        if self.image_cov is not None:
            self.estimate.insert(image_key(node), pose)
            self.graph.add(gtsam.BetweenFactorPose3(int(node), image_key(node), gtsam.Pose3(),
                                                    gtsam.noiseModel.Gaussian.Covariance(self.image_cov)))
            self.records.append(Factor6("image", int(node), int(node), np.eye(4), self.image_cov))

    def set_pose(self, node: int, T_WC) -> None:
        """Set node's estimate (its camera and image variables) to ``T_WC``."""
        pose = gtsam.Pose3(np.asarray(T_WC, float))
        self.estimate.update(int(node), pose)
        if self.image_cov is not None:
            self.estimate.update(image_key(node), pose)

    def anchor(self, node: int, T_WC: np.ndarray | None = None) -> None:
        """Start the graph at ``node`` with pose ``T_WC`` (identity by default)."""
        if self.first_node is not None:
            raise Graph6Error(f"graph already anchored at node {self.first_node}")
        pose = gtsam.Pose3() if T_WC is None else gtsam.Pose3(_check_pose(T_WC, "anchor"))
        self.first_node = self.last_node = int(node)
        self.graph.add(gtsam.PriorFactorPose3(int(node), pose, gtsam.noiseModel.Isotropic.Sigma(6, SIGMA_ANCHOR)))
        self.records.append(None)
        self._insert(int(node), pose)

    def nodes(self) -> list[int]:
        return sorted(int(k) for k in self.estimate.keys() if int(k) < _IMAGE_KEY0)

    def has_node(self, node: int) -> bool:
        return self.estimate.exists(int(node))

    def add_odometry(self, i: int, j: int, T_ij, cov) -> int:
        """Edge ``i -> j`` (j = the next node of the chain); returns its factor index."""
        if self.first_node is None:
            self.anchor(i)
        if i != self.last_node or j != i + 1:
            raise Graph6Error(f"odometry edge {i}->{j}: the chain ends at node {self.last_node}")
        T = _check_pose(T_ij, f"edge {i}->{j}")
        C = check_cov6(cov, f"edge {i}->{j}")
        self._insert(int(j), self.estimate.atPose3(int(i)).compose(gtsam.Pose3(T)))
        self.graph.add(gtsam.BetweenFactorPose3(self._key(i), self._key(j), gtsam.Pose3(T),
                                                gtsam.noiseModel.Gaussian.Covariance(C)))
        self.records.append(Factor6("odometry", int(i), int(j), T, C))
        self.last_node = int(j)
        return self.graph.size() - 1

    def add_loop_closure(self, i: int, j: int, T_ij, cov, lc_id: int, source: str = "") -> int | None:
        """Loop closure ``i -> j`` between two known nodes; its factor index (None: id seen before)."""
        if lc_id in self.lc_ids:
            return None
        for n in (i, j):
            if not self.has_node(n):
                raise Graph6Error(f"loop closure {lc_id}: node {n} is not in the graph")
        T = _check_pose(T_ij, f"loop closure {i}->{j}")
        C = check_cov6(cov, f"loop closure {i}->{j}")
        self.graph.add(gtsam.BetweenFactorPose3(self._key(i), self._key(j), gtsam.Pose3(T),
                                                gtsam.noiseModel.Gaussian.Covariance(C)))
        self.records.append(Factor6("loop_closure", int(i), int(j), T, C, source, int(lc_id)))
        self.lc_ids.add(int(lc_id))
        return self.graph.size() - 1

    def without_loop_closures(self, keep_ids=()) -> "PoseGraph6":
        """A copy with the anchor, the odometry and only the loop closures whose id is in ``keep_ids``
        (the current estimate as its starting point)."""
        keep = set(int(k) for k in keep_ids)
        g = PoseGraph6(image_cov=self.image_cov)
        g.anchor(self.first_node, self.T_WC(self.first_node))
        for r in self.records:
            if r is not None and r.kind == "odometry":
                g.add_odometry(r.i, r.j, r.T, r.cov)
        for r in self.records:
            if r is not None and r.kind == "loop_closure" and r.lc_id in keep:
                g.add_loop_closure(r.i, r.j, r.T, r.cov, r.lc_id, r.source)
        g.estimate = gtsam.Values(self.estimate)
        return g

    # ------------------------------------------------------------------ solving
    def optimize(self, max_iterations: int = 100) -> gtsam.Values:
        """Batch Levenberg-Marquardt from the current estimate; the estimate is replaced."""
        self.estimate = gtsam.LevenbergMarquardtOptimizer(self.graph, self.estimate, _lm(max_iterations)).optimize()
        return self.estimate

    def gnc(self, probability: float = 0.99, max_iterations: int = 100) -> np.ndarray:
        """GNC (truncated least squares) over the whole graph, the anchor and the odometry as known
        inliers; the estimate is replaced. Returns one weight per factor (1 inlier, 0 outlier)."""
        if not any(r is not None and r.kind == "loop_closure" for r in self.records):
            self.optimize(max_iterations)
            return np.ones(self.graph.size())
        params = gtsam.GncLMParams(_lm(max_iterations))
        params.setLossType(gtsam.GncLossType.TLS)
        params.setKnownInliers([k for k, r in enumerate(self.records) if r is None or r.kind != "loop_closure"])
        opt = gtsam.GncLMOptimizer(self.graph, self.estimate, params)
        opt.setInlierCostThresholdsAtProbability(probability)
        self.estimate = opt.optimize()
        return np.asarray(opt.getWeights())

    def error(self) -> float:
        """GTSAM's objective ``0.5 sum ||r||^2_Sigma`` at the estimate."""
        return float(self.graph.error(self.estimate))

    def T_WC(self, node: int) -> np.ndarray:
        return self.estimate.atPose3(int(node)).matrix()

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """``(nodes (K,), T_WC (K, 4, 4))`` of the estimate."""
        n = self.nodes()
        return np.array(n, int), np.array([self.T_WC(k) for k in n]).reshape(-1, 4, 4)

    def marginal_covariance(self, node: int) -> np.ndarray:
        """6x6 marginal of ``node``'s camera in GTSAM's tangent (``[omega, v]``, right perturbation;
        with ``image_cov`` it includes the image's own error)."""
        return gtsam.Marginals(self.graph, self.estimate).marginalCovariance(int(node))

    def chain(self) -> "Chain6":
        """The dead-reckoned odometry chain (:class:`Chain6`)."""
        odo = [r for r in self.records if r is not None and r.kind == "odometry"]
        return Chain6([r.T for r in odo], [r.cov for r in odo], first=self.first_node or 0)


def _lm(max_iterations: int) -> gtsam.LevenbergMarquardtParams:
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(max_iterations)
    p.setRelativeErrorTol(1e-8)
    return p


class Chain6:
    """Dead-reckoned chain of 6-DoF edges ``E_m = T_{C(m-1) C(m)}`` (m = 1..n; nodes ``first ..
    first + n``, node ``first`` at the identity): poses ``T[k]`` and the prefix sums
    ``S[k] = sum_{m <= k} Ad(T_m) Sigma_m Ad(T_m)^T`` of the edges' world-frame perturbations
    (module docstring). :meth:`append` grows it by one edge in O(1)."""

    def __init__(self, edges=(), covs=(), first: int = 0):
        self.first = int(first)
        self.T = [np.eye(4)]
        self.S = [np.zeros((6, 6))]
        for E, C in zip(edges, covs):
            self.append(E, C)

    def __len__(self) -> int:
        return len(self.T)

    @property
    def last(self) -> int:
        return self.first + len(self.T) - 1

    def append(self, E, cov) -> None:
        T = self.T[-1] @ np.asarray(E, float)
        Ad = se3_adjoint(T)
        self.T.append(T)
        self.S.append(self.S[-1] + Ad @ np.asarray(cov, float) @ Ad.T)

    def pose(self, node: int) -> np.ndarray:
        return self.T[node - self.first]

    def world_cov(self, a: int, b: int) -> np.ndarray:
        """Covariance of ``W_b - W_a`` (the world-frame perturbation between nodes a and b)."""
        ia, ib = sorted((a - self.first, b - self.first))
        return self.S[ib] - self.S[ia]

    def relative(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        """Pose of node b in node a's camera, ``T_ab = T_a^-1 T_b``, and its 6x6 covariance (right
        perturbation at ``T_ab``): ``T_ab = T^_ab Exp(Ad(T_b^-1) (W_b - W_a))``."""
        Ta, Tb = self.pose(a), self.pose(b)
        A = se3_adjoint(se3_inv(Tb))
        C = A @ self.world_cov(a, b) @ A.T
        return se3_inv(Ta) @ Tb, 0.5 * (C + C.T)


def _cycle(chain: Chain6, terms) -> tuple[np.ndarray, np.ndarray]:
    """``(e, Sigma)``: ``e = Log(X^_1 ... X^_n)`` of a cycle and the covariance of its first-order
    perturbation ``xi`` (module docstring). ``terms``: ``("lc", Z, Sigma, inverse)`` or
    ``("odo", a, b)`` (the segment ``T_a^-1 T_b`` of the chain)."""
    P = np.eye(4)
    cov = np.zeros((6, 6))
    coef: list[tuple[int, int, np.ndarray]] = []  # (a, b, A): xi gets A (W_b - W_a)
    for t in terms:
        AdP = se3_adjoint(P)
        if t[0] == "lc":
            _, Z, C, inv = t
            Z = np.asarray(Z, float)
            if inv:
                M = -AdP  # Z^-1 = Exp(-n) Z^-1
                X = se3_inv(Z)
            else:
                M = AdP @ se3_adjoint(Z)  # Z = Exp(Ad(Z) n) Z
                X = Z
            cov += M @ np.asarray(C, float) @ M.T
        else:
            _, a, b = t
            Ta, Tb = chain.pose(a), chain.pose(b)
            coef.append((a - chain.first, b - chain.first, AdP @ se3_adjoint(se3_inv(Ta))))
            X = se3_inv(Ta) @ Tb
        P = P @ X
    if coef:
        # W_b - W_a = sum over edges m in (min, max] of +-w_m: group the edges by the coefficient
        # matrix they get, between consecutive break points
        cuts = sorted({c for a, b, _ in coef for c in (a, b)})
        for lo, hi in zip(cuts[:-1], cuts[1:]):
            G = np.zeros((6, 6))
            for a, b, A in coef:
                if a < hi <= b:
                    G += A
                elif b < hi <= a:
                    G -= A
            if np.any(G):
                cov += G @ (chain.S[hi] - chain.S[lo]) @ G.T
    return se3_log(P), 0.5 * (cov + cov.T)


def cycle_distance2(chain: Chain6, terms) -> float:
    """Squared Mahalanobis distance of a cycle from the identity (see :func:`_cycle`)."""
    e, C = _cycle(chain, terms)
    try:
        return float(e @ np.linalg.solve(C, e))
    except np.linalg.LinAlgError:
        return math.inf


def _inv_batch(T: np.ndarray) -> np.ndarray:
    """Inverses of (n, 4, 4) rigid transforms."""
    out = np.zeros_like(T)
    Rt = np.transpose(T[:, :3, :3], (0, 2, 1))
    out[:, :3, :3] = Rt
    out[:, :3, 3] = -np.einsum("nij,nj->ni", Rt, T[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def _ad_batch(T: np.ndarray) -> np.ndarray:
    """(n, 6, 6) adjoints (``[omega, v]`` order, as :func:`shared.geometry.se3_adjoint`)."""
    R, p = T[:, :3, :3], T[:, :3, 3]
    K = np.zeros((len(T), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -p[:, 2], p[:, 1], -p[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = p[:, 2], -p[:, 1], p[:, 0]
    Ad = np.zeros((len(T), 6, 6))
    Ad[:, :3, :3] = R
    Ad[:, 3:, 3:] = R
    Ad[:, 3:, :3] = K @ R
    return Ad


def _log_batch(T: np.ndarray) -> np.ndarray:
    """(n, 6) ``se3_log`` of (n, 4, 4) transforms (closed form; rotations beyond 2.5 rad go
    through :func:`shared.geometry.se3_log`, which is robust up to pi)."""
    R = T[:, :3, :3]
    c = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(c)
    w = 0.5 * np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    small = th < 1e-6
    f = np.where(small, 1.0 + th * th / 6.0, th / np.where(small, 1.0, np.sin(th)))
    phi = w * f[:, None]
    K = np.zeros((len(T), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -phi[:, 2], phi[:, 1], -phi[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = phi[:, 2], -phi[:, 1], phi[:, 0]
    ths = np.where(small, 1.0, th)
    b = np.where(small, 1.0 / 12.0, 1.0 / ths ** 2 - (1.0 + np.cos(ths)) / (2.0 * ths * np.sin(ths)))
    Vinv = np.eye(3)[None] - 0.5 * K + b[:, None, None] * (K @ K)
    out = np.concatenate([phi, np.einsum("nij,nj->ni", Vinv, T[:, :3, 3])], axis=1)
    for k in np.flatnonzero(th > 2.5):
        out[k] = se3_log(T[k])
    return out


def _mahalanobis_batch(e: np.ndarray, C: np.ndarray) -> np.ndarray:
    try:
        return np.einsum("ni,ni->n", e, np.linalg.solve(C, e[..., None])[..., 0])
    except np.linalg.LinAlgError:
        return np.array([cycle_d2_one(x, c) for x, c in zip(e, C)])


def cycle_d2_one(e, C) -> float:
    try:
        return float(e @ np.linalg.solve(C, e))
    except np.linalg.LinAlgError:
        return math.inf


def _span(a, b):
    """The edges between nodes a and b as the half-open index range (lo, hi] and the sign of
    ``W_b - W_a`` over them (+1 if a <= b)."""
    return np.minimum(a, b), np.maximum(a, b), np.where(b >= a, 1.0, -1.0)


def pairwise_d2(chain: Chain6, old: dict, k: int, l: int, Z_b: np.ndarray, C_b: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distances of the PCM cycles ``Z_a^-1 (T_i^-1 T_k) Z_b (T_l^-1 T_j)``
    between a new closure ``b: k -> l`` and each of the closures ``a: i -> j`` in ``old`` (arrays
    ``i``, ``j`` (n,), ``Z`` (n, 4, 4), ``C`` (n, 6, 6)): :func:`cycle_distance2` of those cycles,
    vectorised. With ``P`` the product before each factor, ``xi = -n_a + A1 (W_k - W_i) +
    Ad(P3) n_b + A2 (W_j - W_l)``, ``A1 = Ad(Z_a^-1 T_i^-1)``, ``A2 = Ad(P3 T_l^-1)``; the two
    odometry terms share the edges in the intersection of their spans, whose covariance enters
    as ``s1 s2 (A1 X A2^T + A2 X A1^T)``."""
    i, j = np.asarray(old["i"], int), np.asarray(old["j"], int)
    n = len(i)
    if n == 0:
        return np.zeros(0)
    f = chain.first
    T = np.asarray(chain.T)
    S = np.asarray(chain.S)
    Ti, Tj = T[i - f], T[j - f]
    Tk, Tl = T[k - f], T[l - f]
    P1 = _inv_batch(old["Z"]) @ _inv_batch(Ti)  # Z_a^-1 T_i^-1
    A1 = _ad_batch(P1)
    P2 = P1 @ Tk
    P3 = P2 @ Z_b
    M3 = _ad_batch(P2) @ se3_adjoint(Z_b)
    Q = P3 @ se3_inv(Tl)
    A2 = _ad_batch(Q)
    e = _log_batch(Q @ Tj)
    lo1, hi1, s1 = _span(i - f, np.full(n, k - f))
    lo2, hi2, s2 = _span(np.full(n, l - f), j - f)
    S1, S2 = S[hi1] - S[lo1], S[hi2] - S[lo2]
    lo, hi = np.maximum(lo1, lo2), np.minimum(hi1, hi2)
    X = np.where((hi > lo)[:, None, None], S[np.maximum(hi, lo)] - S[lo], 0.0)
    At1, At2 = np.transpose(A1, (0, 2, 1)), np.transpose(A2, (0, 2, 1))
    cross = (s1 * s2)[:, None, None] * (A1 @ X @ At2)
    C = (old["C"] + M3 @ C_b @ np.transpose(M3, (0, 2, 1)) + A1 @ S1 @ At1 + A2 @ S2 @ At2
         + cross + np.transpose(cross, (0, 2, 1)))
    return _mahalanobis_batch(e, 0.5 * (C + np.transpose(C, (0, 2, 1))))


@dataclass
class _Lc:
    i: int
    j: int
    Z: np.ndarray
    C: np.ndarray
    lc_id: int
    d2_odometry: float = math.nan


class LoopScreen6:
    """Screening of 6-DoF loop closures against one odometry chain, incrementally.

    :meth:`submit` checks a loop closure against the odometry (``Z^-1 T_i^-1 T_j``, chi-square 6
    dof at ``unary_probability``; a closure failing it is rejected for good) and computes its row
    of pairwise consistencies with the earlier ones (chi-square 6 dof at ``probability``,
    :func:`pairwise_d2`): the cycle through two closures depends only on the chain up to their
    nodes, which never changes as the chain grows, so each pair is checked once.
    :meth:`accepted` is the maximum clique of the consistent pairs (PCM). When a new closure is
    consistent with every member of the current maximum clique Q, ``Q + {new}`` is a maximum
    clique of the grown graph (any clique without the new closure has at most ``|Q|`` members,
    any with it at most ``|Q| + 1``), so the exact search (:func:`backend.outliers.max_clique`)
    runs only when a new closure conflicts with Q."""

    def __init__(self, probability: float = 0.99, unary_probability: float = 0.999):
        self.thr = float(chi2.ppf(probability, 6))
        self.thr_unary = float(chi2.ppf(unary_probability, 6))
        self.lcs: list[_Lc] = []
        self.rejected: dict[int, str] = {}
        self._A = np.zeros((0, 0), bool)
        self._clique: list[int] = []  # indices into lcs
        self._stale = False
        self.full_searches = 0

    def submit(self, chain: Chain6, i: int, j: int, Z, C, lc_id: int) -> tuple[bool, float]:
        """Take loop closure ``i -> j`` (both nodes in ``chain``). Returns ``(passed the odometry
        check, its squared Mahalanobis distance)``."""
        Z, C = np.asarray(Z, float), np.asarray(C, float)
        d2 = cycle_distance2(chain, [("lc", Z, C, True), ("odo", i, j)])
        if not d2 < self.thr_unary:
            self.rejected[int(lc_id)] = f"inconsistent with the odometry (d2 {d2:.1f} >= {self.thr_unary:.1f})"
            return False, d2
        n = len(self.lcs)
        row = np.zeros(n, bool)
        if n:
            old = {"i": [o.i for o in self.lcs], "j": [o.j for o in self.lcs],
                   "Z": np.array([o.Z for o in self.lcs]), "C": np.array([o.C for o in self.lcs])}
            row = pairwise_d2(chain, old, int(i), int(j), Z, C) < self.thr
        A = np.zeros((n + 1, n + 1), bool)
        A[:n, :n] = self._A
        A[n, :n] = A[:n, n] = row
        self._A = A
        self.lcs.append(_Lc(int(i), int(j), Z, C, int(lc_id), d2))
        if not self._stale and all(row[q] for q in self._clique):
            self._clique.append(n)  # still a maximum clique (class docstring)
        else:
            self._stale = True
        return True, d2

    def accepted(self) -> list[int]:
        """Ids of the largest pairwise-consistent set of the closures that passed the odometry check."""
        if self._stale:
            self._clique = list(max_clique(self._A)) if len(self.lcs) > 1 else list(range(len(self.lcs)))
            self._stale = False
            self.full_searches += 1
        return [self.lcs[k].lc_id for k in self._clique]

    def d2_odometry(self) -> dict[int, float]:
        return {o.lc_id: o.d2_odometry for o in self.lcs}


def view_overlap(T_WC: dict[int, np.ndarray], chain: Chain6, i: int, node: int, max_angle: float,
                 max_distance: float, probability: float = 0.99) -> tuple[bool, float]:
    """Whether node i's view may overlap ``node``'s: with the estimate's relative pose
    ``xi = Log(T_i^-1 T_node)`` (``T_WC``: the graph's current estimate) and the chained covariance
    ``C`` (:meth:`Chain6.relative`, an upper bound on the optimised one), the point of the overlap
    region ``{|omega| <= max_angle rad, |v| <= max_distance m}`` along ``xi`` must lie within
    ``chi2(probability, 6)`` of it (Mahalanobis). Returns ``(may overlap, |omega| / max_angle +
    |v| / max_distance)`` (the second: how near, for ordering)."""
    xi = se3_log(se3_inv(T_WC[i]) @ T_WC[node])
    a, d = np.linalg.norm(xi[:3]), np.linalg.norm(xi[3:])
    score = float(a / max_angle + d / max_distance)
    rest = np.concatenate([xi[:3] * max(0.0, 1.0 - max_angle / max(a, 1e-12)),
                           xi[3:] * max(0.0, 1.0 - max_distance / max(d, 1e-12))])
    if not np.any(rest):
        return True, score
    _, C = chain.relative(i, node)
    return cycle_d2_one(rest, C) < chi2.ppf(probability, 6), score


def pose_candidates(T_WC: dict[int, np.ndarray], chain: Chain6, node: int, min_gap: int, max_angle: float,
                    max_distance: float, probability: float = 0.99, max_candidates: int = 5) -> list[int]:
    """Earlier nodes (``<= node - min_gap``) whose view may overlap ``node``'s
    (:func:`view_overlap`), the nearest first, at most ``max_candidates``."""
    out = []
    for i in range(chain.first, node - min_gap + 1):
        if i in T_WC:
            ok, score = view_overlap(T_WC, chain, i, node, max_angle, max_distance, probability)
            if ok:
                out.append((score, i))
    out.sort()
    return [i for _, i in out[:max_candidates]]


# ---------------------------------------------------------------------------------------------
# Saved maps
# ---------------------------------------------------------------------------------------------
MAP6_FORMAT = "relnav-vo-map"


def is_map6(directory) -> bool:
    """True if ``directory/metadata.json`` says it is a 6-DoF VO-only map."""
    import json
    from pathlib import Path

    try:
        meta = json.loads((Path(directory) / "metadata.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and meta.get("format") == MAP6_FORMAT


def save_map6(directory, pg: PoseGraph6, keyframes: dict | None = None, extra: dict | None = None):
    """Write the map folder (see the module docstring) atomically: a temporary folder beside it,
    renamed into place (an old one is replaced only once the new one is complete)."""
    import json
    import os
    import shutil
    import tempfile
    from pathlib import Path

    from backend.g2o import G2oGraph, write_g2o

    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", suffix=".tmp", dir=directory.parent))
    try:
        g = G2oGraph(dim=3)
        for n in pg.nodes():
            g.poses[n] = pg.T_WC(n)
        kinds = []
        for r in pg.records:
            if r is None or r.kind == "image":  # the image errors: image_cov in metadata.json
                continue
            info = np.linalg.inv(r.cov)
            g.edges.append((r.i, r.j, r.T, 0.5 * (info + info.T)))
            kinds.append({"kind": r.kind, "source": r.source, "id": r.lc_id})
        if pg.first_node is not None:
            g.fixed = [pg.first_node]
        write_g2o(tmp / "graph.g2o", g)
        from backend.store import write_keyframes

        write_keyframes(tmp / "keyframes", keyframes)
        meta = {"format": MAP6_FORMAT, "format_version": 1, "frame": "W = the first keyframe's camera "
                "(OpenCV optical axes); nodes are keyframe camera poses T_WC", "first_node": pg.first_node,
                "n_nodes": len(g.poses), "n_edges": len(g.edges), "edges": kinds,
                "keyframes": sorted(int(k) for k in (keyframes or {})),
                "image_cov": None if pg.image_cov is None else np.asarray(pg.image_cov).tolist(), **(extra or {})}
        (tmp / "metadata.json").write_text(json.dumps(meta, indent=1))
        backup = None
        if directory.exists():
            backup = directory.with_name(f".{directory.name}.old")
            shutil.rmtree(backup, ignore_errors=True)
            os.rename(directory, backup)
        os.rename(tmp, directory)
        if backup is not None:
            shutil.rmtree(backup, ignore_errors=True)
        return directory
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def load_map6(directory) -> tuple[PoseGraph6, dict, dict]:
    """A folder written by :func:`save_map6`: ``(graph with the saved estimate, keyframes {node:
    Keyframe}, metadata)``. Raises :class:`Graph6Error` naming the file on anything unreadable."""
    import json
    from pathlib import Path

    from backend.g2o import G2oError, read_g2o
    from backend.store import read_keyframes

    directory = Path(directory)
    mp = directory / "metadata.json"
    try:
        meta = json.loads(mp.read_text())
    except (OSError, ValueError) as e:
        raise Graph6Error(f"{mp}: unreadable or corrupt: {e}") from None
    if not isinstance(meta, dict) or meta.get("format") != MAP6_FORMAT:
        raise Graph6Error(f"{mp}: not a relnav VO-only map")
    try:
        g = read_g2o(directory / "graph.g2o")
    except G2oError as e:
        raise Graph6Error(str(e)) from None
    kinds = meta.get("edges", [])
    if len(kinds) != len(g.edges) or meta.get("n_nodes") != len(g.poses) or not g.poses:
        raise Graph6Error(f"{directory / 'graph.g2o'}: {len(g.poses)} vertices / {len(g.edges)} edges, but "
                          f"{mp.name} says {meta.get('n_nodes')} / {len(kinds)} (truncated?)")
    try:
        pg = PoseGraph6(image_cov=None if meta.get("image_cov") is None else np.asarray(meta["image_cov"], float))
    except (Graph6Error, ValueError, TypeError) as e:
        raise Graph6Error(f"{mp}: image_cov: {e}") from None
    first = int(meta.get("first_node", min(g.poses)))
    pg.anchor(first, g.poses[first])
    try:
        for (i, j, T, info), k in sorted(zip(g.edges, kinds), key=lambda e: e[1]["kind"] != "odometry"):
            cov = np.linalg.inv(info)
            if k["kind"] == "odometry":
                pg.add_odometry(i, j, T, cov)
            else:
                pg.add_loop_closure(i, j, T, cov, int(k.get("id", -1)), str(k.get("source", "")))
    except (KeyError, TypeError, np.linalg.LinAlgError) as e:
        raise Graph6Error(f"{mp}: corrupt edge list: {e}") from None
    for n, T in g.poses.items():
        if not pg.has_node(n):
            raise Graph6Error(f"{directory / 'graph.g2o'}: vertex {n} has no edge")
        pg.set_pose(n, T)
    return pg, read_keyframes(directory, meta.get("keyframes", []), Graph6Error), meta

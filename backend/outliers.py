"""Outlier screening for loop closures: a PCM consistency check, then GNC.

1. Pairwise consistency (PCM: Mangelson et al., "Pairwise Consistent Measurement Set Maximization
   for Robust Multi-robot Map Merging", ICRA 2018). Two loop closures ``a: i -> j`` and
   ``b: k -> l`` are consistent when the cycle ``z_a^-1 (+) odom(i -> k) (+) z_b (+) odom(l -> j)``
   is the identity within its own uncertainty: squared Mahalanobis distance below the chi-square
   quantile for 4 dof. Odometry segments are taken from the dead-reckoned chain with their
   first-order 4-DoF covariance (:class:`OdometryChain`, O(1) per query from prefix sums).
   The largest set of mutually consistent loop closures (maximum clique) is kept.
2. Robust optimisation with GTSAM's GNC (truncated least squares) over the kept loop closures,
   the odometry edges and the anchor being known inliers.

All 4-DoF poses are ``[x, y, z, yaw]`` in gravity-aligned frames.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
from scipy.stats import chi2

from backend.graph import PoseGraph
from shared.geometry import rot_z
from shared.pose4 import K_Z as _K, compose_cov, inverse_cov, wrap

__all__ = ["OdometryChain", "pairwise_consistency", "max_clique", "pcm",
           "gnc_optimize", "cycle_distance2"]

class OdometryChain:
    """Dead-reckoned chain of odometry edges ``j -> j+1`` (nodes ``0..n``, from ``first``) with O(1)
    relative poses and covariances between any two nodes of the chain.

    Derivation (frame of node 0): perturbing edge m's translation ``dt_m`` (in N_{m-1}) moves node b
    by ``R_{m-1} dt_m``; perturbing its yaw ``dpsi_m`` rotates everything after node m about it:
    ``dp_b = dpsi_m K (p_b - p_m)``. So ``J_m = [[R_{m-1}, K (p_b - p_m)], [0, 1]]`` and the sum
    ``sum_m J_m Sigma_m J_m^T`` expands into prefix sums of per-edge terms."""

    def __init__(self, translations, yaws, covs, first: int = 0):
        t = np.asarray(translations, float).reshape(-1, 3)
        yaws = np.asarray(yaws, float).reshape(-1)
        covs = np.asarray(covs, float).reshape(-1, 4, 4)
        n = len(t)
        self.first = first
        P = np.zeros((n + 1, 4))
        for m in range(n):
            P[m + 1, :3] = P[m, :3] + rot_z(P[m, 3]) @ t[m]
            P[m + 1, 3] = P[m, 3] + yaws[m]
        self.P = P
        c, s = np.cos(P[:n, 3]), np.sin(P[:n, 3])
        R = np.zeros((n, 3, 3))
        R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0  # R_{m-1}
        C, cv, v = covs[:, :3, :3], covs[:, :3, 3], covs[:, 3, 3]
        W = np.einsum("mij,mjk,mlk->mil", R, C, R)
        u = np.einsum("mij,mj->mi", R, cv)
        q = P[1:, :3] @ _K.T  # q_m = K p_m (end node of edge m)
        terms = {
            "W": W, "u": u, "uq": np.einsum("mi,mj->mij", u, q), "v": v,
            "vq": v[:, None] * q, "vqq": np.einsum("m,mi,mj->mij", v, q, q),
        }
        self.S = {k: np.concatenate([np.zeros((1, *x.shape[1:])), np.cumsum(x, axis=0)]) for k, x in terms.items()}

    def __len__(self):
        return len(self.P)

    def relative(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        """Pose of node b in node a's frame and its 4x4 covariance (in a's frame)."""
        ia, ib = a - self.first, b - self.first
        if ia > ib:
            mean, C = self.relative(b, a)
            return inverse_cov(mean, C)
        Pa, Pb = self.P[ia], self.P[ib]
        sl = {k: x[ib] - x[ia] for k, x in self.S.items()}
        qb = _K @ Pb[:3]
        TL = (sl["W"] + np.outer(sl["u"], qb) + np.outer(qb, sl["u"]) - sl["uq"] - sl["uq"].transpose()
              + sl["v"] * np.outer(qb, qb) - np.outer(qb, sl["vq"]) - np.outer(sl["vq"], qb) + sl["vqq"])
        TR = sl["u"] + sl["v"] * qb - sl["vq"]
        C0 = np.zeros((4, 4))
        C0[:3, :3], C0[:3, 3], C0[3, :3], C0[3, 3] = TL, TR, TR, sl["v"]
        M = np.eye(4)
        M[:3, :3] = rot_z(Pa[3]).T
        mean = np.concatenate([M[:3, :3] @ (Pb[:3] - Pa[:3]), [Pb[3] - Pa[3]]])
        return mean, M @ C0 @ M.T

    def relative_position_covs(self, a_nodes, b: int) -> np.ndarray:
        """Position blocks (k, 3, 3) of the covariance of node b relative to each of ``a_nodes``
        (all before b), expressed in the frame of node 0 of the chain (vectorised :meth:`relative`)."""
        ia = np.asarray(a_nodes, int) - self.first
        ib = b - self.first
        if np.any(ia > ib):
            raise ValueError("relative_position_covs needs a_nodes <= b")
        S = self.S
        W = S["W"][ib] - S["W"][ia]
        u = S["u"][ib] - S["u"][ia]
        uq = S["uq"][ib] - S["uq"][ia]
        v = S["v"][ib] - S["v"][ia]
        vq = S["vq"][ib] - S["vq"][ia]
        vqq = S["vqq"][ib] - S["vqq"][ia]
        qb = _K @ self.P[ib, :3]
        return (W + np.einsum("ki,j->kij", u, qb) + np.einsum("i,kj->kij", qb, u) - uq - uq.transpose(0, 2, 1)
                + v[:, None, None] * np.outer(qb, qb) - np.einsum("i,kj->kij", qb, vq) - np.einsum("ki,j->kij", vq, qb)
                + vqq)

    @classmethod
    def from_graph(cls, pg: PoseGraph) -> "OdometryChain":
        recs = sorted((r for r in pg.records if r is not None and r.kind == "odometry"), key=lambda r: r.i)
        first = pg.first_node if pg.first_node is not None else 0
        node = first
        t, y, c = [], [], []
        for r in recs:
            if r.i != node or r.j != node + 1:
                raise ValueError(f"odometry is not a chain {first}, {first + 1}, ...: edge {r.i}->{r.j} after node {node}")
            t.append(r.translation)
            y.append(r.yaw)
            c.append(r.cov4)
            node = r.j
        return cls(np.reshape(t, (-1, 3)), y, np.reshape(c, (-1, 4, 4)), first)


def cycle_distance2(chain: OdometryChain, a, b) -> float:
    """Squared Mahalanobis distance of the cycle through loop closures a and b (4-DoF means ``z``
    and covariances ``C`` as (i, j, z, C) tuples)."""
    i, j, za, Ca = a
    k, l, zb, Cb = b
    m, C = inverse_cov(za, Ca)  # j -> i
    o1, Co1 = chain.relative(i, k)
    m, C = compose_cov(m, C, o1, Co1)  # j -> k
    m, C = compose_cov(m, C, zb, Cb)  # j -> l
    o2, Co2 = chain.relative(l, j)
    m, C = compose_cov(m, C, o2, Co2)  # j -> j
    e = m.copy()
    e[3] = wrap(e[3])
    try:
        return float(e @ np.linalg.solve(C, e))
    except np.linalg.LinAlgError:
        return math.inf


def pairwise_consistency(chain: OdometryChain, lcs, probability: float = 0.99) -> np.ndarray:
    """n x n boolean matrix: loop closures (i, j, z, C) pairwise consistent at ``probability``."""
    thr = chi2.ppf(probability, 4)
    n = len(lcs)
    A = np.zeros((n, n), bool)
    for p in range(n):
        for q in range(p + 1, n):
            A[p, q] = A[q, p] = cycle_distance2(chain, lcs[p], lcs[q]) < thr
    return A


def max_clique(A: np.ndarray, budget: int = 200_000) -> list[int]:
    """Maximum clique of an undirected graph (adjacency matrix), exact branch and bound with a
    greedy-colouring bound; after ``budget`` branch steps, the best clique found so far."""
    n = len(A)
    nbr = [set(np.flatnonzero(A[v])) for v in range(n)]
    best: list[int] = []
    steps = 0

    def colour_bound(P):
        order = sorted(P, key=lambda v: -len(nbr[v] & P))
        colours: list[set] = []
        bound = {}
        for v in order:
            for c, cls in enumerate(colours):
                if not (nbr[v] & cls):
                    cls.add(v)
                    bound[v] = c + 1
                    break
            else:
                colours.append({v})
                bound[v] = len(colours)
        return sorted(order, key=lambda v: bound[v]), bound

    def expand(R, P):
        nonlocal best, steps
        steps += 1
        if steps > budget:
            return
        order, bound = colour_bound(P)
        for v in reversed(order):
            if len(R) + bound[v] <= len(best):
                return
            R2 = R + [v]
            P2 = P & nbr[v]
            if P2:
                expand(R2, P2)
            elif len(R2) > len(best):
                best = R2
            P = P - {v}

    expand([], set(range(n)))
    return sorted(best)


def pcm(chain: OdometryChain, lcs, probability: float = 0.99) -> list[int]:
    """Indices of the largest pairwise-consistent subset of ``lcs`` ((i, j, z, C) tuples)."""
    if len(lcs) <= 1:
        return list(range(len(lcs)))
    return max_clique(pairwise_consistency(chain, lcs, probability))


def gnc_optimize(pg: PoseGraph, probability: float = 0.99, max_iterations: int = 100):
    """GNC (TLS) over the whole graph; the anchor and odometry factors are known inliers.
    Returns ``(values, weights)`` with one weight per factor (1 inlier, 0 outlier)."""
    params = gtsam.GncLMParams(_lm(max_iterations))
    params.setLossType(gtsam.GncLossType.TLS)
    params.setKnownInliers(pg.odometry_factor_indices())
    opt = gtsam.GncLMOptimizer(pg.graph, pg.estimate, params)
    opt.setInlierCostThresholdsAtProbability(probability)
    values = opt.optimize()
    return values, np.asarray(opt.getWeights())


def _lm(max_iterations):
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(max_iterations)
    p.setRelativeErrorTol(1e-8)
    return p

"""Outlier screening for loop closures: a PCM consistency check, then GNC.

1. Pairwise consistency (PCM: Mangelson et al., "Pairwise Consistent Measurement Set Maximization
   for Robust Multi-robot Map Merging", ICRA 2018). Two loop closures ``a: i -> j`` and
   ``b: k -> l`` are consistent when the cycle ``z_a^-1 (+) odom(i -> k) (+) z_b (+) odom(l -> j)``
   is the identity within its own uncertainty: squared Mahalanobis distance below the chi-square
   quantile for 4 dof. Odometry segments are taken from the dead-reckoned chain with their
   first-order 4-DoF covariance, consecutive edges' correlations included (:class:`OdometryChain`,
   O(log n) per query from prefix sums), the two segments of a cycle jointly.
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
from shared.pose4 import K_Z as _K, compose as compose4, compose_jacobians, inverse as inverse4, wrap

__all__ = ["OdometryChain", "pairwise_consistency", "max_clique", "pcm",
           "gnc_optimize", "cycle_distance2", "cycle_covariance"]

class OdometryChain:
    """Dead-reckoned chain of odometry edges ``j -> j+1`` (nodes ``0..n``, from ``first``) with
    relative poses and first-order covariances between any two nodes, consecutive edges' correlations
    included (the back end's Markov model, :mod:`backend.correlated`); O(log n) per query.

    Derivation (frame of node 0, edges m = 1..n from node m-1 to m, errors ``e_m``): perturbing edge
    m's translation ``dt_m`` (in N_{m-1}) moves node b by ``R_{m-1} dt_m``; perturbing its yaw
    rotates everything after node m about it: ``dp_b = dpsi_m K (p_b - p_m)``. So node b's error is
    ``sum_m J_m e_m`` with ``J_m = [[R_{m-1}, K (p_b - p_m)], [0, 1]] = N_b P_m``,
    ``P_m = [[R_{m-1}, -K p_m], [0, 1]]``, ``N_b = I + [K p_b; 0] e_4^T``: with the prefix sums
    ``S_k = sum_{m <= k} P_m e_m``, the error of node b relative to node a (in a's frame) is
    ``M_a N_b (S_b - S_a)``, ``M_a = blkdiag(Rz(psi_a)^T, 1)``, for a < b and a > b alike.

    Under ``e_m = A_m e_{m-1} + w_m`` (``A_m = C_m Sigma_{m-1}^-1``, zero for independent edges) with
    ``Phi(b, a) = A_b ... A_{a+1}``, three recursions give every covariance of the S:
    ``Z_k = E[e_k S_k^T] = Sigma_k P_k^T + A_k Z_{k-1}``,
    ``V_k = Cov(S_k) = V_{k-1} + P_k Sigma_k P_k^T + (P_k A_k Z_{k-1} + transposed)`` and, backwards,
    ``W_k = sum_{m > k} P_m Phi(m, k) = (P_{k+1} + W_{k+1}) A_{k+1}``; for ``x <= y``
    ``E[S_y S_x^T] = V_x + (W_x - W_y Phi(y, x)) Z_x`` (the correlation of later edges with what was
    accumulated up to x). Independent edges: ``E[S_y S_x^T] = V_x``, the plain prefix sums.
    ``Phi`` comes from a table of products over power-of-two spans (binary lifting)."""

    def __init__(self, translations, yaws, covs, first: int = 0, cross=None):
        """``cross`` (n, 4, 4) or None: ``cross[m] = E[e_m e_{m-1}^T]`` (row 0 and rows of edges taken as
        independent are ignored when zero)."""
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
        Pm = np.zeros((n, 4, 4))  # P_m of edge m (row m-1 here: edge into node m)
        Pm[:, 0, 0], Pm[:, 0, 1], Pm[:, 1, 0], Pm[:, 1, 1], Pm[:, 2, 2], Pm[:, 3, 3] = c, -s, s, c, 1.0, 1.0
        Pm[:, :3, 3] = -(P[1:, :3] @ _K.T)  # -K p_m
        # A_m = C_m Sigma_{m-1}^-1 (edge m's row), zero without a cross-covariance
        A = np.zeros((n, 4, 4))
        if cross is not None and n > 1:
            X = np.asarray(cross, float).reshape(-1, 4, 4)
            has = np.flatnonzero(np.any(X[1:] != 0, axis=(1, 2))) + 1
            if has.size:
                A[has] = np.transpose(np.linalg.solve(np.transpose(covs[has - 1], (0, 2, 1)),
                                                      np.transpose(X[has], (0, 2, 1))), (0, 2, 1))
        self.correlated = bool(np.any(A != 0))
        V = np.zeros((n + 1, 4, 4))
        Z = np.zeros((n + 1, 4, 4))
        Wb = np.zeros((n + 1, 4, 4))
        inc = np.einsum("mij,mjk,mlk->mil", Pm, covs, Pm)
        if self.correlated:
            SPt = np.einsum("mij,mkj->mik", covs, Pm)  # Sigma_m P_m^T
            for m in range(n):
                Z[m + 1] = SPt[m] + A[m] @ Z[m]
            X = np.einsum("mij,mjk,mkl->mil", Pm, A, Z[:n])  # P_m A_m Z_{m-1}
            inc = inc + X + np.transpose(X, (0, 2, 1))
            for k in range(n - 1, -1, -1):
                Wb[k] = (Pm[k] + Wb[k + 1]) @ A[k]
        V[1:] = np.cumsum(inc, axis=0)
        self.V, self.Z, self.Wb = V, Z, Wb
        # Phi tables: lift[L][a] = Phi(a + 2^L, a) for a = 0 .. n - 2^L
        self._lift = []
        if self.correlated:
            cur = A.copy()  # Phi(a+1, a) = A_{a+1}: edge into node a+1 is row a
            L = 1
            while len(cur):
                self._lift.append(cur)
                if 2 * L > n:
                    break
                cur = np.einsum("kij,kjl->kil", cur[L:], cur[:len(cur) - L])
                L *= 2

    def __len__(self):
        return len(self.P)

    def _phi(self, y, x) -> np.ndarray:
        """``Phi(y, x)`` for index arrays ``y >= x`` (k, 4, 4) (identity where y == x)."""
        y, x = np.broadcast_arrays(np.asarray(y, int), np.asarray(x, int))
        R = np.tile(np.eye(4), (y.size, 1, 1))
        pos = x.ravel().copy()
        d = (y - x).ravel()
        for L, tab in enumerate(self._lift):
            bit = np.flatnonzero((d >> L) & 1)
            if bit.size:
                R[bit] = np.einsum("kij,kjl->kil", tab[pos[bit]], R[bit])
                pos[bit] += 1 << L
        return R

    def s_cross(self, y, x) -> np.ndarray:
        """``E[S_y S_x^T]`` (4x4, or (k, 4, 4) for arrays) for chain indices ``x <= y``."""
        y, x = np.broadcast_arrays(np.asarray(y, int), np.asarray(x, int))
        out = self.V[x].copy()
        if self.correlated:
            Wxy = self.Wb[x] - np.einsum("kij,kjl->kil", self.Wb[y].reshape(-1, 4, 4), self._phi(y, x)).reshape(out.shape)
            out = out + np.einsum("...ij,...jk->...ik", Wxy, self.Z[x])
        return out

    def _window(self, ia, ib) -> np.ndarray:
        """``Cov(S_b - S_a)`` for chain indices (arrays broadcast)."""
        lo, hi = np.minimum(ia, ib), np.maximum(ia, ib)
        X = self.s_cross(hi, lo)
        return self.V[hi] - self.V[lo] - (X - self.V[lo]) - np.swapaxes(X - self.V[lo], -1, -2)

    def _N(self, ib) -> np.ndarray:
        N = np.eye(4)
        N[:3, 3] = _K @ self.P[ib, :3]
        return N

    def _M(self, ia) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = rot_z(self.P[ia, 3]).T
        return M

    def relative(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        """Pose of node b in node a's frame and its 4x4 covariance (in a's frame)."""
        ia, ib = a - self.first, b - self.first
        Pa, Pb = self.P[ia], self.P[ib]
        F = self._M(ia) @ self._N(ib)
        mean = np.concatenate([rot_z(Pa[3]).T @ (Pb[:3] - Pa[:3]), [Pb[3] - Pa[3]]])
        C = F @ self._window(ia, ib) @ F.T
        return mean, 0.5 * (C + C.T)

    def segment_map(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(mean, F, (ia, ib))``: the relative pose of b in a's frame and its error
        ``F (S_b - S_a)`` (F 4x4), for joint covariances of several segments (:meth:`joint_s`)."""
        ia, ib = a - self.first, b - self.first
        Pa, Pb = self.P[ia], self.P[ib]
        mean = np.concatenate([rot_z(Pa[3]).T @ (Pb[:3] - Pa[:3]), [Pb[3] - Pa[3]]])
        return mean, self._M(ia) @ self._N(ib), (ia, ib)

    def joint_s(self, idx) -> np.ndarray:
        """Joint covariance (4k x 4k) of ``S`` at chain indices ``idx`` (any order, repeats allowed)."""
        idx = np.asarray(idx, int)
        k = len(idx)
        y, x = np.meshgrid(idx, idx, indexing="ij")
        hi, lo = np.maximum(y, x), np.minimum(y, x)
        X = self.s_cross(hi.ravel(), lo.ravel()).reshape(k, k, 4, 4)
        X = np.where((y >= x)[..., None, None], X, np.swapaxes(X, -1, -2))  # E[S_y S_x^T]
        return X.transpose(0, 2, 1, 3).reshape(4 * k, 4 * k)

    def relative_position_covs(self, a_nodes, b: int) -> np.ndarray:
        """Position blocks (k, 3, 3) of the covariance of node b relative to each of ``a_nodes``
        (all before b), expressed in the frame of node 0 of the chain (vectorised :meth:`relative`)."""
        ia = np.asarray(a_nodes, int) - self.first
        ib = b - self.first
        if np.any(ia > ib):
            raise ValueError("relative_position_covs needs a_nodes <= b")
        C = self._window(ia, np.full_like(ia, ib))
        N = self._N(ib)
        C = np.einsum("ij,kjl,ml->kim", N, C, N)
        return C[:, :3, :3]

    @classmethod
    def from_graph(cls, pg: PoseGraph) -> "OdometryChain":
        recs = sorted((r for r in pg.records if r is not None and r.kind == "odometry"), key=lambda r: r.i)
        first = pg.first_node if pg.first_node is not None else 0
        node = first
        t, y, c, x = [], [], [], []
        for r in recs:
            if r.i != node or r.j != node + 1:
                raise ValueError(f"odometry is not a chain {first}, {first + 1}, ...: edge {r.i}->{r.j} after node {node}")
            t.append(r.translation)
            y.append(r.yaw)
            c.append(r.cov4)
            x.append(np.zeros((4, 4)) if r.cross4 is None else r.cross4)
            node = r.j
        cross = np.reshape(x, (-1, 4, 4)) if any(r.cross4 is not None for r in recs) else None
        return cls(np.reshape(t, (-1, 3)), y, np.reshape(c, (-1, 4, 4)), first, cross)


def _inverse_jacobian(a) -> np.ndarray:
    """d(a^-1)/da for a 4-DoF pose ``a`` (shared.pose4.inverse)."""
    R = rot_z(a[3])
    J = np.zeros((4, 4))
    J[:3, :3] = -R.T
    J[:3, 3] = R.T @ _K @ a[:3]
    J[3, 3] = -1.0
    return J


def cycle_covariance(chain: OdometryChain, a, b) -> tuple[np.ndarray, np.ndarray]:
    """The cycle ``z_a^-1 (+) odom(i -> k) (+) z_b (+) odom(l -> j)`` through loop closures
    ``a = (i, j, z_a, C_a)`` and ``b = (k, l, z_b, C_b)`` (4-DoF means and covariances): its pose
    (identity when both are right) and first-order 4x4 covariance. The two odometry segments are
    taken jointly (:meth:`OdometryChain.joint_s`): correlated when their edges overlap or are
    correlated with each other."""
    i, j, za, Ca = a
    k, l, zb, Cb = b
    za, zb = np.asarray(za, float), np.asarray(zb, float)
    x1 = inverse4(za)
    o1, F1, (ii, ik) = chain.segment_map(i, k)
    o2, F2, (il, ij) = chain.segment_map(l, j)
    x2 = compose4(x1, o1)
    x3 = compose4(x2, zb)
    x4 = compose4(x3, o2)
    Ja2, Jb2 = compose_jacobians(x1, o1)
    Ja3, Jb3 = compose_jacobians(x2, zb)
    Ja4, Jb4 = compose_jacobians(x3, o2)
    G_za = Ja4 @ Ja3 @ Ja2 @ _inverse_jacobian(za)
    G_o1 = Ja4 @ Ja3 @ Jb2 @ F1
    G_zb = Ja4 @ Jb3
    G_o2 = Jb4 @ F2
    L = np.hstack([-G_o1, G_o1, -G_o2, G_o2])
    C = G_za @ np.asarray(Ca) @ G_za.T + G_zb @ np.asarray(Cb) @ G_zb.T + L @ chain.joint_s([ii, ik, il, ij]) @ L.T
    return x4, 0.5 * (C + C.T)


def cycle_distance2(chain: OdometryChain, a, b) -> float:
    """Squared Mahalanobis distance of the cycle through loop closures a and b (4-DoF means ``z``
    and covariances ``C`` as (i, j, z, C) tuples; :func:`cycle_covariance`)."""
    m, C = cycle_covariance(chain, a, b)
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
    if pg.correlated:  # correlated odometry factors are linear containers (known inliers, no noise model)
        params.setAllowNonNoiseModelFactors(True)
    opt = gtsam.GncLMOptimizer(pg.graph, pg.estimate, params)
    opt.setInlierCostThresholdsAtProbability(probability)
    values = opt.optimize()
    return values, np.asarray(opt.getWeights())


def _lm(max_iterations):
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(max_iterations)
    p.setRelativeErrorTol(1e-8)
    return p

"""Loop closures: one interface for every source, screening, and candidates from the graph.

Loop closures arrive as ``shared.messages.LoopClosure`` from place recognition, from an operator or
from another robot; they all go through :meth:`LoopClosureManager.submit`. None enters the graph
unscreened: :meth:`LoopClosureManager.screen` keeps the largest pairwise-consistent set (PCM,
``backend/outliers.py``) against the odometry chain, and the back end then optimises with GNC, so a
wrong loop closure that slips through PCM is still down-weighted.

Candidates from the graph's own estimate (:func:`candidates_from_estimate`): earlier nodes whose
position is within the joint uncertainty (chi-square gate on the 3-DoF position difference, with
the dead-reckoned relative covariance along the chain, consecutive edges' correlations included) of
the current node: where the place recogniser should look first.

Both use :class:`backend.outliers.OdometryChain`: with edges that carry their cross-covariance
(``Edge.cross_covariance``) the chain's covariances follow the back end's Markov model of the
correlated edge errors (``backend/correlated.py``); ignoring the correlations made them 3-4x too
small on the filter's edges (the search region missed the true place and PCM rejected true loop
closures: ``tests/test_backend_correlated.py``).
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from backend.graph import PoseGraph, pose4_of
from backend.outliers import OdometryChain, cycle_distance2, max_clique
from shared.messages import LoopClosure

__all__ = ["LoopClosureManager", "candidates_from_estimate"]


class LoopClosureManager:
    """Collects loop closures (any source) and decides which are consistent with the odometry.

    Pairwise consistencies are cached: odometry only grows at the end of the chain, so the cycle
    through two loop closures never changes once both are in; a new loop closure costs one row of
    checks (O(n)), then the maximum clique is recomputed."""

    def __init__(self, probability: float = 0.99):
        self.probability = probability
        self.candidates: dict[int, LoopClosure] = {}
        self.accepted: set[int] = set()
        self._order: list[int] = []  # candidate ids with a row in _A
        self._A = np.zeros((0, 0), bool)

    def submit(self, lc: LoopClosure) -> bool:
        """Take a loop closure (duplicates by id are ignored). Returns True if it is new."""
        if lc.id in self.candidates:
            return False
        self.candidates[lc.id] = lc
        return True

    @staticmethod
    def _tuple(lc: LoopClosure):
        return (lc.from_node, lc.to_node, np.array([*lc.translation, lc.yaw]), lc.matrix())

    def screen(self, pg: PoseGraph) -> tuple[list[LoopClosure], list[LoopClosure]]:
        """PCM over every candidate whose nodes are in the odometry chain: (accepted, rejected)."""
        chain = OdometryChain.from_graph(pg)
        last = chain.first + len(chain) - 1
        have = set(self._order)
        new = [k for k, lc in self.candidates.items() if k not in have
               and chain.first <= lc.from_node <= last and chain.first <= lc.to_node <= last]
        if new:
            thr = chi2.ppf(self.probability, 4)
            n0, n = len(self._order), len(self._order) + len(new)
            A = np.zeros((n, n), bool)
            A[:n0, :n0] = self._A
            order = self._order + new
            tuples = [self._tuple(self.candidates[k]) for k in order]
            for q in range(n0, n):
                for p in range(q):
                    A[p, q] = A[q, p] = cycle_distance2(chain, tuples[p], tuples[q]) < thr
            self._order, self._A = order, A
        keep = set(max_clique(self._A)) if len(self._order) > 1 else set(range(len(self._order)))
        acc = [self.candidates[k] for i, k in enumerate(self._order) if i in keep]
        rej = [self.candidates[k] for i, k in enumerate(self._order) if i not in keep]
        self.accepted = {lc.id for lc in acc}
        return acc, rej


def candidates_from_estimate(pg: PoseGraph, node: int, probability: float = 0.99, min_gap: int = 20,
                             max_candidates: int = 5) -> list[int]:
    """Earlier nodes (at least ``min_gap`` back along the chain) that the current estimate cannot
    tell apart from ``node``'s position: ``d^T (C_rel)^-1 d < chi2(probability, 3)`` with ``d`` the
    position difference in ``pg``'s estimate and ``C_rel`` the dead-reckoned covariance of the
    relative position along the odometry chain (:class:`backend.outliers.OdometryChain`; consecutive
    edges' correlations included when the edges carry them). For the dead-reckoned estimate this is
    the covariance of ``d`` itself (to first order); loop closures can only shrink it, so under the
    back end's edge model it bounds the optimised relative covariance from above. Without the
    correlations it bounded neither: on correlated edges it is 3-4x too small (measured), and the
    true place fell outside the 99% region in about 30% of the runs."""
    chain = OdometryChain.from_graph(pg)
    earlier = np.arange(chain.first, node - min_gap + 1)
    if len(earlier) == 0:
        return []
    p_cur = pose4_of(pg.estimate.atPose3(node))[:3]
    P = np.array([pg.estimate.atPose3(int(i)).translation() for i in earlier])
    # Relative covariances are expressed in chain node 0's dead-reckoned frame; rotate them into W
    # with the estimate's yaw of node 0 (a yaw rotation about the vertical: exact for both frames).
    y0 = pose4_of(pg.estimate.atPose3(chain.first))[3] - chain.P[0, 3]
    R0 = np.array([[np.cos(y0), -np.sin(y0), 0], [np.sin(y0), np.cos(y0), 0], [0, 0, 1]])
    C = np.einsum("ij,kjl,ml->kim", R0, chain.relative_position_covs(earlier, node), R0) + 1e-6 * np.eye(3)
    d = p_cur - P
    m2 = np.einsum("ki,ki->k", d, np.linalg.solve(C, d[:, :, None])[:, :, 0])
    thr = chi2.ppf(probability, 3)
    ok = np.flatnonzero(m2 < thr)
    best = ok[np.argsort(m2[ok])][:max_candidates]
    return [int(earlier[k]) for k in best]

"""Loop closures: one interface for every source, screening, and candidates from the graph.

Loop closures arrive as ``shared.messages.LoopClosure`` from place recognition, from an operator or
from another robot; they all go through :meth:`LoopClosureManager.submit`. None enters the graph
unscreened: :meth:`LoopClosureManager.screen` keeps the largest pairwise-consistent set (PCM,
``backend/outliers.py``) against the odometry chain, and the back end then optimises with GNC, so a
wrong loop closure that slips through PCM is still down-weighted.

Candidates from the graph's own estimate (:func:`candidates_from_estimate`): earlier nodes whose
position is within the joint uncertainty (chi-square gate on the 3-DoF position difference, with
the dead-reckoned relative covariance along the chain) of the current node: where the place
recogniser should look first.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from backend.graph import PoseGraph, pose4_of
from backend.outliers import OdometryChain, pcm
from shared.messages import LoopClosure

__all__ = ["LoopClosureManager", "candidates_from_estimate"]


class LoopClosureManager:
    """Collects loop closures (any source) and decides which are consistent with the odometry."""

    def __init__(self, probability: float = 0.99):
        self.probability = probability
        self.candidates: dict[int, LoopClosure] = {}
        self.accepted: set[int] = set()

    def submit(self, lc: LoopClosure) -> bool:
        """Take a loop closure (duplicates by id are ignored). Returns True if it is new."""
        if lc.id in self.candidates:
            return False
        self.candidates[lc.id] = lc
        return True

    def screen(self, pg: PoseGraph) -> tuple[list[LoopClosure], list[LoopClosure]]:
        """PCM over every candidate whose nodes are in the odometry chain: (accepted, rejected)."""
        chain = OdometryChain.from_graph(pg)
        last = chain.first + len(chain) - 1
        usable = [lc for lc in self.candidates.values()
                  if chain.first <= lc.from_node <= last and chain.first <= lc.to_node <= last]
        tuples = [(lc.from_node, lc.to_node, np.array([*lc.translation, lc.yaw]), lc.matrix()) for lc in usable]
        keep = set(pcm(chain, tuples, self.probability))
        acc = [lc for k, lc in enumerate(usable) if k in keep]
        rej = [lc for k, lc in enumerate(usable) if k not in keep]
        self.accepted = {lc.id for lc in acc}
        return acc, rej


def candidates_from_estimate(pg: PoseGraph, node: int, probability: float = 0.99, min_gap: int = 20,
                             max_candidates: int = 5) -> list[int]:
    """Earlier nodes (at least ``min_gap`` back along the chain) that the current estimate cannot
    tell apart from ``node``'s position: ``d^T (C_rel)^-1 d < chi2(probability, 3)`` with ``C_rel``
    the dead-reckoned covariance of the relative position (an upper bound on the optimised one)."""
    chain = OdometryChain.from_graph(pg)
    p_cur = pose4_of(pg.estimate.atPose3(node))
    thr = chi2.ppf(probability, 3)
    scored = []
    for i in range(chain.first, node - min_gap + 1):
        p_i = pose4_of(pg.estimate.atPose3(i))
        _, C = chain.relative(i, node)
        d = p_cur[:3] - p_i[:3]
        R = np.array([[np.cos(p_i[3]), -np.sin(p_i[3]), 0], [np.sin(p_i[3]), np.cos(p_i[3]), 0], [0, 0, 1]])
        Cw = R @ C[:3, :3] @ R.T
        m2 = float(d @ np.linalg.solve(Cw + 1e-6 * np.eye(3), d))
        if m2 < thr:
            scored.append((m2, i))
    return [i for _, i in sorted(scored)[:max_candidates]]

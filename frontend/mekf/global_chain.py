"""Global estimate by chaining edges (reporting only; the filter never uses it).

Node frames are gravity-aligned, so ``T_WN`` is 4-DoF: ``[x, y, z, yaw]`` in W (NED); the maths is
:mod:`shared.pose4`'s.
"""

from __future__ import annotations

import numpy as np

from shared import pose4
from shared.messages import Edge

__all__ = ["edge_transform", "GlobalChain"]


def edge_transform(edge: Edge) -> np.ndarray:
    """``T_N(j)N(j+1) = (Rz(yaw), translation)`` as 4x4."""
    return pose4.to_matrix([*edge.translation, edge.yaw])


class GlobalChain:
    """``T_WN(j+1) = T_WN(j) T_N(j)N(j+1)`` with first-order 4x4 covariances over [x, y, z, yaw]
    (edges treated as independent)."""

    def __init__(self, T_WN0: np.ndarray | None = None, cov0: np.ndarray | None = None):
        self.T_WN: dict[int, np.ndarray] = {0: np.eye(4) if T_WN0 is None else np.asarray(T_WN0, float)}
        self.cov: dict[int, np.ndarray] = {0: np.zeros((4, 4)) if cov0 is None else np.asarray(cov0, float)}
        self.last = 0

    def yaw(self, node: int) -> float:
        R = self.T_WN[node]
        return float(np.arctan2(R[1, 0], R[0, 0]))

    def add_edge(self, edge: Edge) -> np.ndarray:
        j = edge.from_node
        if j not in self.T_WN:
            raise ValueError(f"edge {edge.from_node}->{edge.to_node}: node {j} is not in the chain")
        a = pose4.from_matrix(self.T_WN[j])
        _, C = pose4.compose_cov(a, self.cov[j], [*edge.translation, edge.yaw], edge.matrix())
        self.T_WN[edge.to_node] = self.T_WN[j] @ edge_transform(edge)
        self.cov[edge.to_node] = C
        self.last = edge.to_node
        return self.T_WN[edge.to_node]

    def vehicle_pose(self, node: int, T_NB: np.ndarray) -> np.ndarray:
        """``T_WB = T_WN(node) T_NB``."""
        return self.T_WN[node] @ T_NB

    def position_cov(self, node: int, p_NB: np.ndarray, P_pp: np.ndarray) -> np.ndarray:
        """3x3 covariance of ``p_WB = p_WN + Rz(psi_N) p_NB`` (node and relative errors independent)."""
        C_b = np.zeros((4, 4))
        C_b[:3, :3] = P_pp
        a = pose4.from_matrix(self.T_WN[node])
        return pose4.compose_cov(a, self.cov[node], [*np.asarray(p_NB, float), 0.0], C_b)[1][:3, :3]

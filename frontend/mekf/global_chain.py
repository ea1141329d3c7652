"""Global estimate by chaining edges (reporting only; the filter never uses it) and goals held in
current-node coordinates (MODEL.md "Global pose, goals").

Node frames are gravity-aligned, so ``T_WN`` is 4-DoF: ``[x, y, z, yaw]`` in W (NED).
"""

from __future__ import annotations

import numpy as np

from shared.geometry import rot_z, se3
from shared.messages import Edge

__all__ = ["edge_transform", "GlobalChain", "reexpress_goal"]


def _drz(psi: float) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[-s, -c, 0.0], [c, -s, 0.0], [0.0, 0.0, 0.0]])


def edge_transform(edge: Edge) -> np.ndarray:
    """``T_N(j)N(j+1) = (Rz(yaw), translation)`` as 4x4."""
    return se3(rot_z(edge.yaw), edge.translation)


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
        psi = self.yaw(j)
        t = np.asarray(edge.translation, float)
        F = np.eye(4)
        F[0:3, 3] = _drz(psi) @ t
        Gm = np.eye(4)
        Gm[0:3, 0:3] = rot_z(psi)
        self.T_WN[edge.to_node] = self.T_WN[j] @ edge_transform(edge)
        C = F @ self.cov[j] @ F.T + Gm @ edge.matrix() @ Gm.T
        self.cov[edge.to_node] = 0.5 * (C + C.T)
        self.last = edge.to_node
        return self.T_WN[edge.to_node]

    def vehicle_pose(self, node: int, T_NB: np.ndarray) -> np.ndarray:
        """``T_WB = T_WN(node) T_NB``."""
        return self.T_WN[node] @ T_NB

    def position_cov(self, node: int, p_NB: np.ndarray, P_pp: np.ndarray) -> np.ndarray:
        """3x3 covariance of ``p_WB = p_WN + Rz(psi_N) p_NB`` (node and relative errors independent)."""
        psi = self.yaw(node)
        F = np.zeros((3, 4))
        F[:, 0:3] = np.eye(3)
        F[:, 3] = _drz(psi) @ np.asarray(p_NB, float)
        Rz = rot_z(psi)
        return F @ self.cov[node] @ F.T + Rz @ P_pp @ Rz.T


def reexpress_goal(g_N: np.ndarray, goal_yaw: float, p_NB_new: np.ndarray, psi_new: float):
    """Goal in the old node -> new node whose origin is ``p`` and yaw ``psi`` in the old one:
    ``g' = Rz(psi)^T (g - p)``, ``yaw' = yaw - psi``."""
    g2 = rot_z(psi_new).T @ (np.asarray(g_N, float) - np.asarray(p_NB_new, float))
    y = goal_yaw - psi_new
    return g2, float(np.arctan2(np.sin(y), np.cos(y)))

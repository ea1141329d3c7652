"""The vehicle's local obstacle map: points from its keyframes' depth images, in current-node
coordinates, re-anchored at every new node.

A keyframe's depth image (``shared.messages.Keyframe``: uint16 mm, 0 = hole) is back-projected into
the frame of its own node j. The keyframe image was taken at the instant node j started, so the
body then sat at the node origin with the keyframe's roll and pitch (shared/MODEL.md, "Frames"):

    P_C = z [(u - cx) / fx, (v - cy) / fy, 1]          (pixel (u, v), z-depth z, OpenCV optical C)
    P_N = R_NBr (R_BC P_C + p_BC),   R_NBr = R(roll, pitch, yaw = 0)   (ZYX Euler)

When the front end starts node j+1 it emits the edge ``j -> j+1`` = ``(p, psi)``: node j+1's
origin and yaw in node j. Every map point is then re-expressed in node j+1 (shared/MODEL.md
"Goals", the same 4-DoF map as the goals):

    P_N' = Rz(psi)^T (P_N - p)

The points are kept one per voxel of ``voxel_m`` (the mean of the points that fell in it, so a
point stays on the surface it was measured on), within ``keep_radius_m`` of the current node's
origin. Keyframes or edges that arrive out of order are held until the chain reaches them.
"""

from __future__ import annotations

import math

import numpy as np

from shared.geometry import rot_from_euler_zyx, rot_z
from shared.messages import Edge, Keyframe

__all__ = ["keyframe_points_N", "reexpress_points", "voxel_mean", "ObstacleMap"]


def keyframe_points_N(kf: Keyframe, stride: int = 4, max_range_m: float = 5.0) -> np.ndarray:
    """(M, 3) points (m) of ``kf``'s depth image in its node's frame N (module docstring), every
    ``stride``-th pixel in each direction, holes and depths beyond ``max_range_m`` left out.
    Empty when the keyframe carries no depth image."""
    if not kf.depth:
        return np.zeros((0, 3))
    d = np.frombuffer(kf.depth, dtype="<u2").reshape(kf.height, kf.width)[::stride, ::stride]
    v, u = np.nonzero((d > 0) & (d <= max_range_m * 1000.0))
    z = d[v, u].astype(float) * 1e-3
    u = u * stride
    v = v * stride
    P_C = np.stack([(u - kf.cx) / kf.fx * z, (v - kf.cy) / kf.fy * z, z], axis=1)
    T_BC = np.asarray(kf.T_BC, float).reshape(4, 4)
    R_NB = rot_from_euler_zyx(kf.roll, kf.pitch, 0.0)
    return (P_C @ T_BC[:3, :3].T + T_BC[:3, 3]) @ R_NB.T


def reexpress_points(P_N, translation, yaw: float) -> np.ndarray:
    """Points (M, 3) of node j re-expressed in node j+1, whose origin is ``translation`` (3,) and
    yaw ``yaw`` (rad) in node j: ``Rz(yaw)^T (P - translation)`` (row-vector form: ``(P - t) Rz``)."""
    return (np.asarray(P_N, float).reshape(-1, 3) - np.asarray(translation, float)) @ rot_z(yaw)


def voxel_mean(P, voxel_m: float) -> np.ndarray:
    """One point per occupied voxel of side ``voxel_m``: the mean of the points inside it."""
    P = np.asarray(P, float).reshape(-1, 3)
    if len(P) == 0 or voxel_m <= 0:
        return P
    k = np.floor(P / voxel_m).astype(np.int64)
    k -= k.min(axis=0)
    span = k.max(axis=0) + 1
    key = (k[:, 0] * span[1] + k[:, 1]) * span[2] + k[:, 2]  # one integer per voxel (1-D unique is fast)
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    out = np.zeros((counts.size, 3))
    np.add.at(out, inv, P)
    return out / counts[:, None]


class ObstacleMap:
    """Obstacle points in the current node's frame (see the module docstring).

    ``add_edge`` / ``add_keyframe`` in any order; :meth:`advance` moves the map to a later node
    through the edges it has (the autopilot calls it when the front end's state is in a new node)."""

    def __init__(self, voxel_m: float = 0.1, stride: int = 4, max_range_m: float = 5.0,
                 keep_radius_m: float = 12.0, node: int = 0):
        self.voxel_m = float(voxel_m)
        self.stride = int(stride)
        self.max_range_m = float(max_range_m)
        self.keep_radius_m = float(keep_radius_m)
        self.node = int(node)
        self.points_N = np.zeros((0, 3))
        self._edges: dict[int, Edge] = {}  # to_node -> edge
        self._pending: dict[int, np.ndarray] = {}  # points of keyframes of nodes not reached yet
        self.keyframes = 0

    def add_edge(self, e: Edge) -> None:
        self._edges[int(e.to_node)] = e

    def has_chain(self, node: int) -> bool:
        """True when the edges from the map's node up to ``node`` are all known."""
        return all(j in self._edges for j in range(self.node + 1, int(node) + 1))

    def add_keyframe(self, kf: Keyframe) -> None:
        """The keyframe's points join the map (at once if its node is the map's or an earlier one
        whose edges are known; else when :meth:`advance` reaches it)."""
        P = keyframe_points_N(kf, self.stride, self.max_range_m)
        self.keyframes += 1
        n = int(kf.node)
        if n > self.node:
            self._pending[n] = np.vstack([self._pending.get(n, np.zeros((0, 3))), P])
            return
        for j in range(n + 1, self.node + 1):  # a late keyframe: carry it forward
            e = self._edges.get(j)
            if e is None:
                return  # its chain is gone (older than the edges kept): drop it
            P = reexpress_points(P, e.translation, e.yaw)
        self._merge(P)

    def advance(self, node: int) -> bool:
        """Re-anchor the map at ``node`` (later than the current one) through the edges; returns
        False (and changes nothing) when an edge on the way is missing."""
        node = int(node)
        if node <= self.node:
            return node == self.node
        if not self.has_chain(node):
            return False
        for j in range(self.node + 1, node + 1):
            e = self._edges[j]
            self.points_N = reexpress_points(self.points_N, e.translation, e.yaw)
            self.node = j
            mine = [self._pending.pop(k) for k in sorted(self._pending) if k <= j]
            if mine:
                self._merge(np.vstack(mine), prune=False)
        self._merge(np.zeros((0, 3)))
        for j in [k for k in self._edges if k < self.node - 50]:
            del self._edges[j]  # late keyframes older than 50 nodes are dropped
        return True

    def _merge(self, P: np.ndarray, prune: bool = True) -> None:
        allp = np.vstack([self.points_N, P]) if len(P) else self.points_N
        if prune and len(allp):
            allp = allp[np.einsum("ij,ij->i", allp, allp) <= self.keep_radius_m ** 2]
        self.points_N = voxel_mean(allp, self.voxel_m) if len(P) else allp

    def __len__(self) -> int:
        return len(self.points_N)

    @property
    def extent_m(self) -> float:
        """Largest distance of a map point from the node origin (m; 0 for an empty map)."""
        return float(math.sqrt(np.max(np.einsum("ij,ij->i", self.points_N, self.points_N)))) if len(self) else 0.0

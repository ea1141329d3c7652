"""Operator goals, sent to the front end only in the current node's coordinates.

An operator sets a goal in global coordinates (W, the map as currently optimised) or in a node's
frame. A global goal is tied to the map at the moment it is set: it is stored in the frame of the
nearest node (its *anchor*), so later corrections of the map carry the goal with the place it was
set on. Each time the map is re-optimised or a new node starts, every goal is re-expressed in the
current node's frame (4-DoF: gravity-aligned frames, shared/MODEL.md "Global pose, goals"):
``g_C = T_WC^-1 T_WA g_A``, i.e. ``p_C = Rz(psi_C)^T (p_WA + Rz(psi_A) p_A - p_WC)``,
``yaw_C = psi_A + yaw_A - psi_C``. The front end never sees W.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared import pose4
from shared.messages import Goal

__all__ = ["AnchoredGoal", "GoalManager", "GoalError"]


class GoalError(ValueError):
    pass


@dataclass
class AnchoredGoal:
    goal_id: int
    anchor: int
    pose4_A: np.ndarray  # goal [x, y, z, yaw] in the anchor node's frame


class GoalManager:
    """Goals anchored to nodes. ``poses`` arguments map node id -> ``[x, y, z, yaw]`` in W."""

    def __init__(self):
        self.goals: dict[int, AnchoredGoal] = {}

    def set_goal(self, goal: Goal, poses: dict[int, np.ndarray]) -> AnchoredGoal:
        if not poses:
            raise GoalError("no map yet: a goal needs at least one node")
        g = np.array([*goal.position, goal.yaw], float)
        if goal.frame == "node":
            if goal.node not in poses:
                raise GoalError(f"goal {goal.goal_id}: node {goal.node} is not in the map")
            a = AnchoredGoal(goal.goal_id, goal.node, g)
        else:
            ids = np.fromiter(poses.keys(), dtype=np.int64)
            P = np.array([poses[int(k)][:3] for k in ids])
            anchor = int(ids[np.argmin(np.linalg.norm(P - g[:3], axis=1))])
            a = AnchoredGoal(goal.goal_id, anchor, pose4.relative(poses[anchor], g))
        self.goals[goal.goal_id] = a
        return a

    def clear(self, goal_id: int) -> None:
        self.goals.pop(goal_id, None)

    def in_node(self, goal_id: int, node: int, poses: dict[int, np.ndarray]) -> Goal:
        """The goal expressed in ``node``'s frame (a ``Goal(frame="node")`` message)."""
        a = self.goals[goal_id]
        g_W = pose4.compose(poses[a.anchor], a.pose4_A)
        g_C = pose4.relative(poses[node], g_W)
        return Goal(goal_id=goal_id, frame="node", node=int(node), position=g_C[:3].tolist(), yaw=float(g_C[3]))

    def global_pose(self, goal_id: int, poses: dict[int, np.ndarray]) -> np.ndarray:
        a = self.goals[goal_id]
        return pose4.compose(poses[a.anchor], a.pose4_A)

    def outgoing(self, node: int, poses: dict[int, np.ndarray]) -> list[Goal]:
        """Every goal in the current node's frame (call after each optimisation and each new node)."""
        return [self.in_node(k, node, poses) for k in sorted(self.goals)]

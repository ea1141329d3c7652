"""Maps of several parts: pose graphs whose edges do not join every node to every other.

A second flight into an existing map, or a flight whose chain of edges was cut by an edge the back
end refused, starts a part of its own: nothing relates its nodes to the rest of the map until a
loop closure (or the missing edge) joins them. Such a part is kept as it is -- never tied to the
rest by an invented edge -- and its gauge (where it sits in W) is fixed by a tight prior on its
first node, as the graph's very first node is (``backend.graph.PoseGraph.anchor``, sigma
``SIGMA_ANCHOR``). Each part's first node sits at the identity of W: the parts of a map overlap
at the origin, each in the frame of its own first node.

:func:`add_node_guess` puts a node into a :class:`backend.graph.PoseGraph` before any edge reaches
it (its initial value, and with ``anchor`` that prior); :func:`apply_items` builds a graph from
the back end's plan (``NodeGuess``, ``Edge``, ``LoopClosure`` in an order where every edge starts
at a known node); :func:`components` finds the parts of a graph.
"""

from __future__ import annotations

import gtsam
import numpy as np

from backend.graph import SIGMA_ANCHOR, PoseGraph, pose3_from_pose4
from shared.messages import Edge, LoopClosure, NodeGuess

__all__ = ["add_node_guess", "apply_items", "components"]


def add_node_guess(pg: PoseGraph, node: int, pose4, anchor: bool = False) -> bool:
    """Insert ``node`` at ``pose4`` (``[x, y, z, yaw]`` in W) into ``pg``; with ``anchor`` also a tight
    prior there (the first anchor of a graph is its ``first_node``). False if ``node`` was known."""
    node = int(node)
    if pg.has_node(node):
        return False
    pose = pose3_from_pose4(pose4)
    if anchor and pg.first_node is None:
        pg.anchor(node, pose.matrix())
        return True
    pg.estimate.insert(node, pose)
    if anchor:
        pg.graph.add(gtsam.PriorFactorPose3(node, pose, gtsam.noiseModel.Isotropic.Sigma(6, SIGMA_ANCHOR)))
        pg.records.append(None)
    return True


def apply_items(pg: PoseGraph, items) -> PoseGraph:
    """Add ``items`` (NodeGuess, Edge, LoopClosure) to ``pg`` in order; returns ``pg``. Runs of
    edges go in one :meth:`backend.graph.PoseGraph.add_edges` call (correlated factors vectorised)."""
    run: list = []
    for it in items:
        if isinstance(it, Edge):
            run.append(it)
            continue
        if run:
            pg.add_edges(run)
            run = []
        if isinstance(it, NodeGuess):
            add_node_guess(pg, it.node, it.pose, it.anchor)
        elif isinstance(it, LoopClosure):
            pg.add_loop_closure(it)
        else:
            raise TypeError(f"cannot add {type(it).__name__} to a pose graph")
    if run:
        pg.add_edges(run)
    return pg


def components(nodes, pairs) -> list[list[int]]:
    """Connected parts of the graph with vertices ``nodes`` and edges ``pairs`` ((i, j) node ids):
    each part sorted, the parts ordered by their smallest node."""
    nodes = sorted(int(n) for n in nodes)
    parent = {n: n for n in nodes}

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for i, j in pairs:
        a, b = find(int(i)), find(int(j))
        if a != b:
            parent[max(a, b)] = min(a, b)
    out: dict[int, list[int]] = {}
    for n in nodes:
        out.setdefault(find(n), []).append(n)
    return [out[r] for r in sorted(out)]


def pose4_array_of(pg: PoseGraph, nodes) -> np.ndarray:
    """``[x, y, z, yaw]`` of ``nodes`` in ``pg``'s estimate (n x 4)."""
    from backend.graph import pose4_of

    return np.array([pose4_of(pg.estimate.atPose3(int(n))) for n in nodes]).reshape(-1, 4)

"""A map of two parts (the chain cut by an edge the back end refused) in relnav run's outputs:
each part is placed in W by the front end's own chain of edges, not stacked on node 0."""

from __future__ import annotations

import numpy as np

from backend.graph import PoseGraph
from backend.parts import apply_items
from backend.service import BackEnd
from shared.geometry import rot_z, se3
from shared.messages import Edge, NodeGuess
from shared.pose4 import compose, wrap
from tools.outputs import write_nodes_csv
from tools.replay import node_poses


def _chain(n: int, seed: int = 4):
    rng = np.random.default_rng(seed)
    cov = np.diag([1e-4, 1e-4, 1e-4, 1e-5]).ravel().tolist()
    return [Edge(from_node=i, to_node=i + 1, t=float(i + 1), translation=rng.uniform(-1, 1, 3).tolist(),
                 yaw=float(rng.uniform(-0.5, 0.5)), covariance=cov) for i in range(n - 1)]


def test_a_later_part_is_placed_by_the_front_end_chain(tmp_path):
    edges = _chain(20)
    cut = 9  # the edge 9 -> 10 was refused: nodes 10.. form a part of their own, 10 at the identity
    pg = apply_items(PoseGraph(), [NodeGuess(node=0, pose=[0, 0, 0, 0], anchor=True), *edges[:cut],
                                   NodeGuess(node=10, pose=[0, 0, 0, 0], anchor=True), *edges[cut + 1:]])
    pg.optimize()
    a0 = np.array([2.0, -1.0, 0.5, 0.7])  # node 0 in W: [x, y, z, yaw]
    T_WN0 = se3(rot_z(a0[3]), a0[:3])
    # the truth: node 0 composed with every edge (shared.pose4, not the matrices node_poses uses)
    truth = [a0]
    for e in edges:
        truth.append(compose(truth[-1], np.r_[e.translation, e.yaw]))
    truth = np.array(truth)

    nodes, T_WN = node_poses(pg, T_WN0, edges)
    assert nodes.tolist() == list(range(20))
    np.testing.assert_allclose(T_WN[:, :3, 3], truth[:, :3], atol=1e-6)
    np.testing.assert_allclose(wrap(np.arctan2(T_WN[:, 1, 0], T_WN[:, 0, 0]) - truth[:, 3]), 0, atol=1e-6)
    # without the chain the later part is stacked on node 0 (what the outputs did before)
    _, T_stacked = node_poses(pg, T_WN0)
    assert np.abs(T_stacked[10:, :3, 3] - truth[10:, :3]).max() > 0.5

    t_of = {n: float(n) for n in range(20)}
    got_nodes, P_W, C_W = write_nodes_csv(tmp_path / "nodes.csv", BackEnd(), pg, T_WN0, t_of, edges)
    np.testing.assert_allclose(P_W[:, :3], truth[:, :3], atol=1e-6)
    rows = np.loadtxt(tmp_path / "nodes.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(rows[:, 2:5], truth[:, :3], atol=1e-6)
    # covariances: each part's first node is its gauge (tight), growing along its own chain
    var = np.trace(C_W[:, :3, :3], axis1=1, axis2=2)
    assert var[10] < 1e-3 * var[9] and var[19] > var[11]
    assert np.all(np.linalg.eigvalsh(C_W) > 0)

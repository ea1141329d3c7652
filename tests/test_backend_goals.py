"""Goal round trip: a global goal comes back in current-node coordinates that, composed with the
current node's truth, land within the map's error of the goal."""

import numpy as np
import pytest

from shared import pose4
from tools.synthetic import graph as S
from backend.goals import GoalError, GoalManager
from backend.graph import PoseGraph, pose4_of
from shared.pose4 import compose as compose4
from shared.messages import Goal


def _poses(pg):
    return {n: pose4_of(pg.estimate.atPose3(n)) for n in pg.nodes()}


def test_goal_round_trip_through_optimisation_and_new_nodes():
    rng = np.random.default_rng(4)
    truth = S.loop_trajectory(360, laps=3)
    truth = np.array([pose4.relative(truth[0], t) for t in truth])
    edges = S.noisy_edges(truth, rng)
    lcs = S.loop_closures(truth, S.revisit_pairs(truth), rng)
    pg = PoseGraph()
    gm = GoalManager()
    goal_W = np.array([1.0, -2.0, -1.0, 0.3])  # a true place in the room (map frame = truth frame at node 0)
    lc_by = {lc.to_node: lc for lc in lcs}
    sent = []
    for e in edges:
        pg.add_edge(e)
        if e.to_node in lc_by:
            pg.add_loop_closure(lc_by[e.to_node])
            pg.optimize()
        if e.to_node == 130:  # operator sets the goal on the map as it is then (after one lap)
            gm.set_goal(Goal(goal_id=1, frame="global", position=goal_W[:3].tolist(), yaw=goal_W[3]), _poses(pg))
        if e.to_node >= 130:
            sent = gm.outgoing(e.to_node, _poses(pg))
    pg.optimize()
    cur = edges[-1].to_node
    poses = _poses(pg)
    (g,) = gm.outgoing(cur, poses)
    assert g.frame == "node" and g.node == cur
    landed = compose4(truth[cur], [*g.position, g.yaw])
    err = np.linalg.norm(landed[:3] - goal_W[:3])
    # The map's error at the current node and at the goal's anchor, carried to the goal.
    a = gm.goals[1].anchor
    d_cur = np.linalg.norm(goal_W[:3] - truth[cur, :3])
    map_err = (np.linalg.norm(poses[cur][:3] - truth[cur, :3]) + abs(pose4.wrap(poses[cur][3] - truth[cur, 3])) * d_cur
               + np.linalg.norm(poses[a][:3] - truth[a, :3]) + abs(pose4.wrap(poses[a][3] - truth[a, 3])) * np.linalg.norm(gm.goals[1].pose4_A[:3]))
    assert err <= map_err + 0.05, (err, map_err)
    assert err < 0.3
    yaw_err_map = abs(pose4.wrap(poses[cur][3] - truth[cur, 3])) + abs(pose4.wrap(poses[a][3] - truth[a, 3]))
    assert abs(pose4.wrap(landed[3] - goal_W[3])) <= yaw_err_map + np.radians(3)
    # The dead-reckoned chain would have put it much further off.
    dr = S.dead_reckon(edges)
    g_dr = pose4.relative(dr[cur], goal_W)
    assert np.linalg.norm(compose4(truth[cur], g_dr)[:3] - goal_W[:3]) > 2 * err
    assert sent and sent[0].node == cur  # re-sent at each new node


def test_goal_at_node_and_errors():
    gm = GoalManager()
    poses = {0: np.zeros(4), 1: np.array([1.0, 0.0, 0.0, np.pi / 2])}
    gm.set_goal(Goal(goal_id=2, frame="node", node=0, position=[2.0, 0.0, 0.0]), poses)
    g = gm.in_node(2, 1, poses)
    # Node 1 is at (1, 0) facing +y: the point (2, 0) is 1 m to its right (-y in its frame... x fwd, y right)
    np.testing.assert_allclose(g.position, [0.0, -1.0, 0.0], atol=1e-12)
    assert g.yaw == pytest.approx(-np.pi / 2)
    with pytest.raises(GoalError, match="node 5"):
        gm.set_goal(Goal(goal_id=3, frame="node", node=5, position=[0, 0, 0]), poses)
    with pytest.raises(GoalError, match="no map"):
        GoalManager().set_goal(Goal(goal_id=3, frame="global", position=[0, 0, 0]), {})

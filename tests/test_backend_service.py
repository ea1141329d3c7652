"""BackEnd: messages in, acks and current-node goals out; restart from the journal."""

import numpy as np

from shared import pose4
from tools.synthetic import graph as S
from shared.pose4 import compose as compose4
from backend.incremental import IncrementalOptimizer
from backend.service import BackEnd
from backend.store import Journal, ack_for
from shared.messages import Goal


def _flight(seed=0, n=240):
    rng = np.random.default_rng(seed)
    truth = S.loop_trajectory(n, laps=2)
    truth = np.array([pose4.relative(truth[0], t) for t in truth])
    edges = S.noisy_edges(truth, rng)
    pairs = S.revisit_pairs(truth, every=8, max_dist=0.5, min_gap=30)
    good = S.loop_closures(truth, pairs, rng)
    bad_pairs = [tuple(sorted(rng.choice(n, 2, replace=False))) for _ in range(max(1, len(good) // 4))]
    bad = S.loop_closures(truth, bad_pairs, rng, wrong=set(range(len(bad_pairs))), start_id=500)
    return truth, edges, good, bad


def _feed(be, edges, good, bad, goal_at=60):
    lc_at = {}
    for lc in good + bad:
        lc_at.setdefault(lc.to_node, []).append(lc)
    out = []
    goal = Goal(goal_id=9, frame="global", position=[0.5, -1.0, -1.0], yaw=0.0)
    for e in edges:
        r = be.handle(e)
        assert r[0] == ack_for(e)
        out.append(r)
        for lc in lc_at.get(e.to_node, []):
            r = be.handle(lc)
            assert r[0] == ack_for(lc)
        if e.to_node == goal_at:
            r = be.handle(goal)
            assert r[0] == ack_for(goal)
            assert r[1].frame == "node" and r[1].node == e.to_node
    return out, goal


def test_back_end_flow_rejects_wrong_loop_closures_and_sends_node_goals(tmp_path):
    truth, edges, good, bad = _flight()
    with Journal(tmp_path / "j.bin") as j:
        be = BackEnd(journal=j)
        out, goal = _feed(be, edges, good, bad)
        # After the goal is set, every new node brings the goal in that node's frame.
        assert all(len(r) == 2 and r[1].node == r[0].key for r in out[60:])
        assert not set(be.in_graph) & {lc.id for lc in bad}
        P = be.poses()
        est = np.array([P[n] for n in range(len(truth))])
        rms = np.sqrt(np.mean(np.sum((est[:, :3] - truth[:, :3]) ** 2, axis=1)))
        dr = S.dead_reckon(edges)
        rms_dr = np.sqrt(np.mean(np.sum((dr[:, :3] - truth[:, :3]) ** 2, axis=1)))
        assert rms < 0.4 * rms_dr
        g = out[-1][1]
        landed = compose4(truth[g.node], [*g.position, g.yaw])
        assert np.linalg.norm(landed[:3] - np.array(goal.position)) < 0.5
        goals_before = be.robust_batch()
        assert goals_before and goals_before[0].node == len(truth) - 1

    # Restart: a new back end rebuilt from the journal has the same map; resends are acked, not added.
    with Journal(tmp_path / "j.bin") as j2:
        be2 = BackEnd(journal=j2)
        be2.restore(j2.messages)
        P2 = be2.poses()
        assert sorted(P2) == sorted(P)
        assert max(np.linalg.norm(P2[n][:3] - P[n][:3]) for n in P) < 0.05
        assert set(be2.in_graph) == set(be.in_graph) or len(set(be2.in_graph) ^ set(be.in_graph)) <= 1
        r = be2.handle(edges[-1])
        assert r[0] == ack_for(edges[-1]) and len(be2.edges) == len(edges)
        assert be2.goals.goals and be2.current_node == len(truth) - 1


def test_back_end_with_worker_process_accepts_fast_and_polls_goals():
    truth, edges, good, bad = _flight(seed=1, n=200)
    opt = IncrementalOptimizer("process")
    try:
        be = BackEnd(optimizer=opt)
        out, goal = _feed(be, edges, good, [])
        opt.wait_for(timeout=60)
        goals = be.poll()
        assert goals and goals[0].node == len(truth) - 1
        assert be.poll() == []  # nothing new
        P = be.poses()
        est = np.array([P[n] for n in range(len(truth))])
        assert np.sqrt(np.mean(np.sum((est[:, :3] - truth[:, :3]) ** 2, axis=1))) < 0.5
    finally:
        opt.close()


def test_out_of_order_edges_all_reach_the_map(tmp_path):
    """Re-sent edges overtaken by newer ones (a back-end restart): every edge is stored and
    acknowledged at once, and each joins the map as soon as the gap before it is filled."""
    truth, edges, _, _ = _flight(seed=3, n=30)
    order = list(range(10)) + [14, 12, 13, 10, 11] + list(range(15, len(edges)))
    be = BackEnd(journal=Journal(tmp_path / "j.bin"))
    be.handle(Goal(goal_id=1, frame="global", position=[0.5, 0.5, -1.0]))
    for i in order:
        out = be.handle(edges[i])
        assert out[0] == ack_for(edges[i])
        goals = [m for m in out if isinstance(m, Goal)]
        # goals only ever in the frame of a node that is in the map
        assert all(g.node in be.poses() for g in goals)
    assert sorted(e.to_node for e in be.edges) == sorted(e.to_node for e in edges)
    # kept in an order where each edge's start node comes before it (the dead-reckoned tail relies on it)
    known = {edges[0].from_node}
    for e in be.edges:
        assert e.from_node in known
        known.add(e.to_node)
    assert be.current_node == edges[-1].to_node
    # the optimised map equals the in-order one (odometry only: the chain of the edges)
    ref = BackEnd()
    for e in edges:
        ref.handle(e)
    p, q = be.poses(), ref.poses()
    assert set(p) == set(q) and all(np.allclose(p[n], q[n], atol=1e-6) for n in q)
    # and a restart from the journal (arrival order) rebuilds the same map
    be.journal.close()
    j = Journal(tmp_path / "j.bin")
    be2 = BackEnd(journal=j)
    be2.restore(j.messages)
    r = be2.poses()
    assert set(r) == set(q) and all(np.allclose(r[n], q[n], atol=1e-6) for n in q)

"""BackEnd: messages in, acks and current-node goals out; restart from the journal."""

import numpy as np

from backend import synthetic as S
from backend.graph import compose4
from backend.incremental import IncrementalOptimizer
from backend.service import BackEnd
from backend.store import Journal
from shared.messages import Ack, Goal


def _flight(seed=0, n=240):
    rng = np.random.default_rng(seed)
    truth = S.loop_trajectory(n, laps=2)
    truth = np.array([S.relative4(truth[0], t) for t in truth])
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
        assert r[0] == Ack(kind="edge", key=e.to_node)
        out.append(r)
        for lc in lc_at.get(e.to_node, []):
            r = be.handle(lc)
            assert r[0] == Ack(kind="loop_closure", key=lc.id)
        if e.to_node == goal_at:
            r = be.handle(goal)
            assert r[0] == Ack(kind="goal", key=9)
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
        assert r[0] == Ack(kind="edge", key=edges[-1].to_node) and len(be2.edges) == len(edges)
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

"""Issue 9, the back end: no message can ruin a map folder.

In-process (``BackEnd`` with a journal): every malicious message is refused with its reason and
never stored; what is accepted never breaks iSAM2, GNC, the batch solve or the map files; two
flights into one map are two sessions with distinct node keys and both flights' keyframes, one
map of two parts until a loop closure joins them; a refused edge restarts its flight's chain and a
right re-send links it back; an old journal with bad records replays without them.

Real processes (``python -m tools.cli backend`` over a real zenoh session): the malicious messages
against the running back end, SIGTERM, restart; two back ends on one map folder; a rogue peer that
acks everything; a refusal reaching the real front end; 20,000 malformed messages.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
from scipy.stats import chi2

from backend.graph import pose4_of
from backend.service import BackEnd
from backend.store import Journal, MapLock, StoreError, ack_for, load_map, read_journal
from backend.validation import NODE_STRIDE, Limits
from conftest import Child
from shared.messages import Ack, Edge, Goal, Keyframe, LoopClosure, Reject, digest
from shared.pose4 import compose, relative, wrap
from shared.transport import Bus, TransportConfig
from tools.synthetic import graph as S

ROOT = Path(__file__).resolve().parents[1]
COV = np.diag([1e-4, 1e-4, 4e-5, 1e-5])
FLIGHT_A, FLIGHT_B = 0x5EED_A, 0x5EED_B


def E(f, t, session=FLIGHT_A, translation=(0.25, 0.0, 0.0), yaw=0.01, cov=COV, **kw) -> Edge:
    return Edge(from_node=int(f), to_node=int(t), t=float(t), translation=[float(x) for x in translation],
                yaw=float(yaw), covariance=np.asarray(cov, float).ravel().tolist(), session=session, **kw)


def KF(node, session=FLIGHT_A, fx=100.0) -> Keyframe:
    return Keyframe(node=int(node), t=float(node), roll=0.01, pitch=-0.02, fx=fx, fy=fx, cx=8.0, cy=6.0, width=16,
                    height=12, T_BC=np.eye(4).ravel().tolist(), session=session)


def LC(i, j, z=(0.0, 0.0, 0.0, 0.0), cov=COV, lc_id=1, source="operator") -> LoopClosure:
    return LoopClosure(from_node=int(i), to_node=int(j), translation=[float(x) for x in z[:3]], yaw=float(z[3]),
                       covariance=np.asarray(cov, float).ravel().tolist(), source=source, id=lc_id)


def err4(a, b) -> float:
    """Largest difference of two ``[x, y, z, yaw]`` poses (m / rad, yaw wrapped)."""
    d = np.asarray(a, float) - np.asarray(b, float)
    return float(max(np.abs(d[:3]).max(), abs(wrap(d[3]))))


def flight_edges(truth: np.ndarray, session: int, rng) -> list[Edge]:
    return [msgspec.structs.replace(e, session=session) for e in S.noisy_edges(truth, rng)]


INDEFINITE = np.array([[1e-4, 2e-4, 0, 0], [2e-4, 1e-4, 0, 0], [0, 0, 1e-4, 0], [0, 0, 0, 1e-5]])

#: Each probe of the issue: (name, message, Reject.code). Sent after edges 0->1 ... 10->11 of
#: FLIGHT_A and keyframes 1 ... 11 are in.
PROBES = [
    ("edge with a zero covariance", E(11, 12, cov=np.zeros((4, 4))), "covariance"),
    ("edge with an indefinite covariance", E(11, 12, cov=INDEFINITE), "covariance"),
    ("edge to node 10^15", E(10**15 - 1, 10**15), "node_id"),
    ("edge with a 10^12 m translation", E(11, 12, translation=(1e12, 0, 0)), "translation"),
    ("edge with a nearly singular covariance", E(11, 12, cov=np.diag([1e-4, 1e-4, 1e-4, 1e-20])), "covariance"),
    ("edge skipping nodes", E(11, 15), "node_id"),
    ("a second flight with the first one's session id", E(3, 4, translation=(0.0, 0.3, 0.0)), "conflict"),
    ("keyframe for a node that has one", KF(3, fx=555.0), "duplicate_keyframe"),
    ("keyframe with a non-rigid T_BC", msgspec.structs.replace(KF(12), T_BC=(2 * np.eye(4)).ravel().tolist()),
     "camera"),
    ("loop closure with a zero covariance", LC(2, 9, cov=np.zeros((4, 4)), lc_id=5), "covariance"),
    ("loop closure to an unknown node", LC(2, NODE_STRIDE + 3, lc_id=6), "unknown_node"),
    ("loop closure with a 10^12 m translation", LC(2, 9, z=(1e12, 0, 0, 0), lc_id=7), "translation"),
    ("goal in the frame of an unknown node", Goal(goal_id=3, frame="node", node=10**9, position=[1.0, 0, 0]),
     "unknown_node"),
]


def _good_flight(n=11):
    edges = [E(k - 1, k, translation=(0.25, 0.02 * k, 0.0), yaw=0.05) for k in range(1, n + 1)]
    return edges, [KF(k) for k in range(1, n + 1)]


@pytest.mark.parametrize("name, bad, code", PROBES, ids=[p[0] for p in PROBES])
def test_each_malicious_message_is_refused_and_never_stored(tmp_path, name, bad, code):
    edges, kfs = _good_flight()
    j = Journal(tmp_path / "journal.bin")
    be = BackEnd(journal=j)
    for m in [*edges, *kfs]:
        assert be.handle(m)[0] == ack_for(m)
    out = be.handle(bad)
    assert isinstance(out[0], Reject) and out[0].code == code, out
    kind = {Edge: "edge", Keyframe: "keyframe", LoopClosure: "loop_closure", Goal: "goal"}[type(bad)]
    assert (out[0].kind, out[0].digest, out[0].session) == (kind, digest(bad), getattr(bad, "session", 0))
    assert be.counts[f"refused:{code}"] == 1 and out[0].reason
    # never stored, the map is the good flight, the saved map and the optimiser are fine
    stored = read_journal(tmp_path / "journal.bin")
    assert bad not in stored and [m for m in stored if not isinstance(m, Reject)] == [*edges, *kfs]
    assert all(r.code == "break" for r in stored if isinstance(r, Reject))
    pg = be.batch_graph()
    dr = S.dead_reckon(edges)
    assert pg.nodes() == list(range(12))
    assert max(err4(pose4_of(pg.estimate.atPose3(k)), dr[k]) for k in range(12)) < 1e-6
    be.save_map(tmp_path / "map")
    pg2, keyframes, meta = load_map(tmp_path / "map")
    assert pg2.nodes() == list(range(12)) and meta["n_parts"] == 1 and not meta["loop_closures"]
    assert keyframes[3].fx == 100.0 and sorted(keyframes) == list(range(1, 12))
    # the flight goes on: the real next edge still joins
    assert be.handle(E(11, 12))[0] == ack_for(E(11, 12)) and be.current_node == 12


def test_accepted_extremes_never_break_the_optimiser_the_gnc_or_the_map(tmp_path):
    """Covariances at the bounds of what is accepted (eigenvalues 1e-14 and 1e4, condition 1e12,
    strong correlations), 99 m steps, loop closures of both kinds: iSAM2, GNC, batch LM, save and
    load all go through, and the odometry-only part equals dead reckoning."""
    lim = Limits()
    rng = np.random.default_rng(4)

    def rotated(ev):
        Q, _ = np.linalg.qr(rng.normal(size=(4, 4)))
        return Q @ np.diag(ev) @ Q.T

    lo, hi = 1.001 * lim.min_eig, 0.999 * lim.max_eig  # just inside the bounds
    covs = [np.diag([lo, lo, lo, 0.999 * lo * lim.max_cond]), np.diag([hi, hi, hi, 1.001 * hi / lim.max_cond]),
            rotated([2 * lo, 1e-8, 1e-4, 1e-2]), rotated([1e-6, 1e-3, 1.0, hi]), COV]
    edges = []
    for k in range(1, 41):
        step = (99.0, 0.0, 0.0) if k % 13 == 0 else (0.3, 0.05 * np.sin(k), 0.01)
        edges.append(E(k - 1, k, translation=step, yaw=0.2 * np.cos(k), cov=covs[k % len(covs)]))
    be = BackEnd(journal=Journal(tmp_path / "journal.bin"))
    for e in edges:
        assert isinstance(be.handle(e)[0], Ack), e
    dr = S.dead_reckon(edges)
    P = be.poses()
    assert max(err4(P[k], dr[k]) for k in range(41)) < 1e-5 * max(1.0, np.abs(dr).max())
    # loop closures at the bounds too (wrong ones included): screening, GNC and the save never raise
    for i, (a, b) in enumerate([(0, 20), (3, 33), (5, 39), (10, 30)]):
        z = relative(dr[a], dr[b]) + (0.0 if i < 2 else 0.5)
        out = be.handle(LC(a, b, z=z, cov=covs[i], lc_id=10 + i))
        assert isinstance(out[0], Ack)
    be.robust_batch()
    pg = be.batch_graph()
    est = np.array([pose4_of(pg.estimate.atPose3(k)) for k in range(41)])
    assert np.all(np.isfinite(est))
    be.save_map(tmp_path / "map")
    pg2, _, meta = load_map(tmp_path / "map")
    assert pg2.nodes() == list(range(41)) and meta["n_parts"] == 1
    assert pg2.error() == pytest.approx(pg.error(), rel=1e-4, abs=1e-6)


def _two_flights(seed=0):
    """Flight A: a 60-node loop; flight B: a later flight over the same room (radius 3.8 m instead
    of 4, starting a quarter turn later). Truth in W; each flight's node 0 is its own origin."""
    rng = np.random.default_rng(seed)
    A = S.loop_trajectory(60, laps=1.0)
    th = np.linspace(np.pi / 2, np.pi / 2 + 2 * np.pi * 1.2, 45, endpoint=False)
    B = np.column_stack([3.8 * np.cos(th), 3.8 * np.sin(th), np.full(45, -1.4), (th + np.pi / 2 + np.pi) % (2 * np.pi) - np.pi])
    return A, B, flight_edges(A, FLIGHT_A, rng), flight_edges(B, FLIGHT_B, rng), rng


def _cross_loop_closures(A, B, rng, pairs, wrong=()):
    """Loop closures from A's node i to B's node j (map keys), drawn from their covariance."""
    C = np.diag([0.05, 0.05, 0.02, np.radians(2.0)]) ** 2
    L = np.linalg.cholesky(C)
    out = []
    for k, (i, j) in enumerate(pairs):
        z = relative(A[i], B[j]) + L @ rng.normal(size=4)
        if k in wrong:
            z[:2] += [1.5, -1.0]
        out.append(LC(i, NODE_STRIDE + j, z=z, cov=C, lc_id=100 + k, source="place-recognition"))
    return out


def test_two_flights_into_one_map_are_two_parts_until_a_loop_closure_joins_them(tmp_path):
    from tools.viewer import load_map_view

    A, B, eA, eB, rng = _two_flights()
    be = BackEnd(journal=Journal(tmp_path / "journal.bin"))
    goal_W = np.array([1.0, 2.0, -1.0])
    for e in eA:
        be.handle(e)
        be.handle(KF(e.to_node, FLIGHT_A, fx=100.0))
        if e.to_node == 30:
            assert be.handle(Goal(goal_id=1, frame="global", position=goal_W.tolist()))[1].session == FLIGHT_A
    assert be.current_node == 59
    out_b = []
    for e in eB:
        out_b.append(be.handle(e))
        be.handle(KF(e.to_node, FLIGHT_B, fx=200.0))
    # the second flight's nodes never collide with the first's: keys 1e6 + j
    keys = sorted(be.poses())
    assert keys == list(range(60)) + list(range(NODE_STRIDE, NODE_STRIDE + 45))
    assert be.current_node == NODE_STRIDE + 44
    assert [be.keyframes[k].fx for k in (1, 59, NODE_STRIDE + 1, NODE_STRIDE + 44)] == [100, 100, 200, 200]
    assert len(be.keyframes) == 59 + 44
    # acks name each flight's own node ids; the goal set on A's part is not sent to B (no relation yet)
    assert all(o[0] == ack_for(e) and len(o) == 1 for o, e in zip(out_b, eB))
    assert be.counts["goals_in_other_part"] > 0
    # two parts: each at its own first node, B's exactly its dead reckoning
    u = be.map_update()
    assert sorted(set(u.parts)) == [0, 1] and u.parts.count(1) == 45
    P = be.poses()
    drB = S.dead_reckon(eB)
    assert max(err4(P[NODE_STRIDE + j], drB[j]) for j in range(45)) < 1e-6
    be.save_map(tmp_path / "map")
    pg, kfs, meta = load_map(tmp_path / "map")
    assert meta["n_parts"] == 2 and [p["anchor"] for p in meta["parts"]] == [0, NODE_STRIDE]
    assert [s["session"] for s in meta["sessions"]] == [FLIGHT_A, FLIGHT_B]
    assert sorted(pg.nodes()) == keys and len(kfs) == 103
    assert (tmp_path / "map" / "parts" / "part-2.g2o").exists()
    view = load_map_view(tmp_path / "map")
    assert len(view.node_p_W) == 105 and len(view.edges) == 59 + 44
    # loop closures between the flights: three right ones and a wrong one; PCM between the two
    # chains keeps the three, and the map becomes one part
    pairs = [(15, 0), (27, 12), (44, 30), (20, 5)]
    lcs = _cross_loop_closures(A, B, rng, pairs, wrong={3})
    for lc in lcs:
        assert be.handle(lc)[0] == ack_for(lc)
    assert set(be.in_graph) == {100, 101, 102}
    u = be.map_update()
    assert set(u.parts) == {0}
    pg = be.batch_graph()
    # B's nodes now sit where the truth puts them in A's frame (node 0 of A at the identity),
    # within their marginal covariance (rotated from the node's tangent into W)
    T0 = A[0]
    worst = 0.0
    for j in range(0, 45, 4):
        key = NODE_STRIDE + j
        est = pose4_of(pg.estimate.atPose3(key))
        d = est[:3] - relative(T0, B[j])[:3]
        R = pg.estimate.atPose3(key).rotation().matrix()
        Pw = R @ pg.marginal_covariance(key)[3:, 3:] @ R.T
        worst = max(worst, float(d @ np.linalg.solve(Pw, d)))
    assert worst < chi2.ppf(0.9999, 3), worst
    # and now the goal set on A's map (in the map's frame) reaches flight B, in B's own node
    # coordinates, and lands where it was set (it moves with its anchor node's correction only)
    goals = be.robust_batch()
    assert goals and goals[0].session == FLIGHT_B and goals[0].node == 44
    landed = compose(be.poses()[NODE_STRIDE + 44], [*goals[0].position, goals[0].yaw])
    assert np.linalg.norm(landed[:3] - goal_W) < 0.1
    be.save_map(tmp_path / "map")
    assert load_map(tmp_path / "map")[2]["n_parts"] == 1
    assert not (tmp_path / "map" / "parts").exists()

    # restart: the journal rebuilds both flights, the join and the same keys
    be.journal.close()
    j2 = Journal(tmp_path / "journal.bin")
    be2 = BackEnd(journal=j2)
    be2.restore(j2.messages)
    assert sorted(be2.poses()) == keys and set(be2.in_graph) == {100, 101, 102}
    assert be2.handle(eB[-1])[0] == ack_for(eB[-1]) and be2.counts["resent"] == 1
    assert be2.current_node == NODE_STRIDE + 44


def test_relnav_optimize_on_a_map_of_two_parts(tmp_path, capsys):
    """Each part alone (parts/part-K.g2o) optimises; the whole graph.g2o either optimises (each part
    anchored at its FIX vertex) or is refused in one line naming the parts."""
    import argparse

    from tools import optimize

    _, _, eA, eB, _ = _two_flights(1)
    be = BackEnd()
    for e in [*eA, *eB]:
        be.handle(e)
    be.save_map(tmp_path / "map")
    g2o = (tmp_path / "map" / "graph.g2o").read_text()
    assert "FIX 0\n" in g2o and f"FIX {NODE_STRIDE}\n" in g2o

    def run(inp, out):
        p = argparse.ArgumentParser()
        optimize.add_arguments(p)
        return optimize.main(p.parse_args([str(inp), "--out", str(out)]))

    for k, n in ((1, 60), (2, 45)):
        assert run(tmp_path / "map" / "parts" / f"part-{k}.g2o", tmp_path / f"p{k}.g2o") == 0
        assert f"{n} poses, {n - 1} edges" in capsys.readouterr().out
    rc = run(tmp_path / "map", tmp_path / "all.g2o")
    err = capsys.readouterr().err
    assert rc == 0 or (rc == 2 and "not connected (2 parts)" in err and len(err.strip().splitlines()) == 1), err


def test_refused_edge_restarts_the_chain_and_a_right_resend_links_it_back(tmp_path):
    edges = [E(k - 1, k, translation=(0.2, 0.01 * k, 0.0), yaw=0.03) for k in range(1, 13)]
    be = BackEnd(journal=Journal(tmp_path / "journal.bin"))
    for e in edges[:5]:
        be.handle(e)
    bad = msgspec.structs.replace(edges[5], covariance=np.zeros(16).tolist())  # 5 -> 6
    assert be.handle(bad)[0].code == "covariance"
    for e in edges[6:]:
        assert be.handle(e)[0] == ack_for(e)
    # nodes 6..12 form their own part (anchored at node 6), nothing is held back
    assert sorted(be.poses()) == list(range(13)) and set(be.map_update().parts) == {0, 1}
    assert not be.sessions[FLIGHT_A].held
    # the right edge 5 -> 6 arrives (a front end that repaired it): the two chains are one again
    assert be.handle(edges[5])[0] == ack_for(edges[5])
    assert set(be.map_update().parts) == {0}
    P, dr = be.poses(), S.dead_reckon(edges)
    assert max(err4(P[k], dr[k]) for k in range(13)) < 1e-6
    # a restart rebuilds the same (the break is journaled)
    be.journal.close()
    j = Journal(tmp_path / "journal.bin")
    be2 = BackEnd(journal=j)
    be2.restore(j.messages)
    P2 = be2.poses()
    assert max(err4(P2[k], dr[k]) for k in range(13)) < 1e-6 and set(be2.map_update().parts) == {0}


def test_edges_ahead_are_held_far_ahead_not_answered_and_resends_acked(tmp_path):
    edges = [E(k - 1, k) for k in range(1, 11)]
    be = BackEnd(journal=Journal(tmp_path / "journal.bin"), limits=Limits(hold_window=3))
    assert be.handle(edges[0])[0] == ack_for(edges[0])
    assert be.handle(edges[3])[0] == ack_for(edges[3])  # 3 -> 4: held (gap 1 -> 3)
    assert be.handle(edges[8]) == [] and be.counts["early"] == 1  # 8 -> 9: too far ahead: no answer
    for e in edges[1:3]:
        be.handle(e)
    assert be.current_node == 4 and not be.sessions[FLIGHT_A].held
    for e in edges[4:]:
        assert be.handle(e)[0] == ack_for(e)  # the re-sent 8 -> 9 is taken now
    assert be.handle(edges[2])[0] == ack_for(edges[2]) and be.counts["resent"] == 1
    assert sorted(be.poses()) == list(range(11))
    be.journal.close()
    stored = [m for m in read_journal(tmp_path / "journal.bin") if isinstance(m, Edge)]
    assert sorted(m.to_node for m in stored) == list(range(1, 11))  # each once


def test_an_old_journal_with_bad_records_replays_without_them(tmp_path):
    """A journal written before validation existed: the bad records were stored and acknowledged
    then. The restart skips each one with a counted warning, and the rest of the flight after a bad
    edge becomes its own part of the map."""
    edges, kfs = _good_flight(20)
    bad = [E(7, 8, cov=np.zeros((4, 4)))]  # took the place of the real 7 -> 8
    records = [*edges[:7], *bad, *edges[8:], KF(3), KF(3, fx=555.0), E(10**15 - 1, 10**15),
               E(20, 21, translation=(1e12, 0, 0)), LC(2, 9, cov=np.zeros((4, 4)), lc_id=5),
               LC(2, 14, z=(0.1, 0, 0, 0), cov=INDEFINITE, lc_id=6), edges[3]]
    with Journal(tmp_path / "journal.bin") as j:
        for m in records:
            j.append(m)
    j = Journal(tmp_path / "journal.bin")
    be = BackEnd(journal=j)
    be.restore(j.messages)
    skipped = {k: v for k, v in be.counts.items() if k.startswith("journal_skipped")}
    assert skipped == {"journal_skipped:covariance": 3, "journal_skipped:duplicate_keyframe": 1,
                       "journal_skipped:node_id": 1, "journal_skipped:translation": 1}, skipped
    assert be.counts["journal_duplicates"] == 1
    assert sorted(be.poses()) == list(range(21)) and len(be.edges) == 19 and not be.in_graph
    assert sorted(set(be.map_update().parts)) == [0, 1] and be.keyframes[3].fx == 100.0
    be.save_map(tmp_path / "map")
    assert load_map(tmp_path / "map")[2]["n_parts"] == 2


def test_closing_never_raises_and_saves_what_it_can(tmp_path, endpoint, monkeypatch):
    """If the optimised map cannot be saved the unoptimised graph is; if that fails too, close()
    says why (the journal has everything) and still releases the bus, the worker and the lock."""
    from backend.process import BackendProcess
    from backend import store

    edges, kfs = _good_flight(6)
    for attempt in ("optimised fails", "both fail"):
        d = tmp_path / attempt.replace(" ", "-")
        proc = BackendProcess(d, TransportConfig(listen=[endpoint]))
        for m in [*edges, *kfs]:
            proc.backend.handle(m)

        def boom(*a, **k):
            raise np.linalg.LinAlgError("Singular matrix")

        monkeypatch.setattr(proc.backend, "save_map", boom)
        if attempt == "both fail":
            monkeypatch.setattr(store, "save_map", boom)
        path = proc.close()
        monkeypatch.undo()
        if attempt == "optimised fails":
            pg, keyframes, meta = load_map(path)
            assert proc.save_problem is None and meta["optimised"] is False and pg.nodes() == list(range(7))
            assert len(keyframes) == 6
        else:
            assert path is None and "LinAlgError: Singular matrix" in proc.save_problem
            assert str(d / "journal.bin") in proc.save_problem and not (d / "map").exists()
        with MapLock(d):  # released
            pass
        assert len(read_journal(d / "journal.bin")) == 12


def test_a_dead_optimiser_worker_is_replaced_with_the_whole_graph(tmp_path, endpoint):
    from backend.process import BackendProcess

    edges, _ = _good_flight(8)
    proc = BackendProcess(tmp_path / "m", TransportConfig(listen=[endpoint]))
    try:
        for e in edges:
            proc.backend.handle(e)
        proc.backend.opt.wait_for(timeout=60)
        proc.backend.opt._proc.kill()  # the worker dies (it should not; a bug, the OOM killer)
        proc.backend.opt._proc.join(10)
        assert not proc.backend.opt.alive
        proc._check_optimizer()
        assert proc.optimizer_restarts == 1 and proc.backend.opt.alive
        snap = proc.backend.opt.wait_for(timeout=60)
        dr = S.dead_reckon(edges)
        P = snap.as_dict()
        assert sorted(P) == list(range(9)) and max(err4(P[k], dr[k]) for k in range(9)) < 1e-5
    finally:
        proc.close(save=False)


def test_the_lock_names_its_holder_and_is_taken_over_after_a_crash(tmp_path):
    d = tmp_path / "m"
    child = subprocess.Popen([sys.executable, "-c", "import sys, time; from backend.store import MapLock; "
                              "l = MapLock(sys.argv[1]); print('locked', flush=True); time.sleep(60)", str(d)],
                             cwd=ROOT, stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        assert child.stdout.readline().strip() == "locked"
        with pytest.raises(StoreError, match=rf"in use by another relnav backend \(pid {child.pid}\)"):
            MapLock(d)
    finally:
        child.kill()
        child.wait()
    with MapLock(d) as lock:  # the dead holder's lock is taken over
        assert lock.took_over == child.pid
        assert (d / "lock").read_text().strip() == str(os.getpid())


# ---------------------------------------------------------------------------------------------
# Real processes
# ---------------------------------------------------------------------------------------------
Proc = Child  # a relnav command as a child process (tests/conftest.py)


def backend_proc(map_dir, endpoint, *extra, env=None) -> Proc:
    b = Proc("backend", "--map", str(map_dir), "--listen", endpoint, *extra, env=env)
    assert b.wait_for("listening", 90), b.output()
    return b


class Client:
    """The test's side of the bus: a front end / operator that records every answer."""

    def __init__(self, endpoint: str):
        self.bus = Bus(TransportConfig(listen=[], connect=[endpoint]), name="test-client")
        self.acks: list[Ack] = []
        self.rejects: list[Reject] = []
        self.backends: list[str] = []
        self.bus.subscribe("backend/ack", self.acks.append, kind=Ack)
        self.bus.subscribe("backend/reject", self.rejects.append, kind=Reject)
        self.bus.watch_peers("backend", lambda inst, alive: alive and self.backends.append(inst))
        end = time.monotonic() + 20
        while not self.backends and time.monotonic() < end:
            time.sleep(0.05)
        assert self.backends, "the back end's token was never seen"
        time.sleep(0.5)  # subscriptions propagate

    def answer(self, msg, topic: str, timeout: float = 20.0):
        """Publish ``msg`` and wait for the Ack or Reject naming its digest."""
        d = digest(msg)
        self.bus.publish(topic, msg)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for a in [*self.acks, *self.rejects]:
                if a.digest == d:
                    return a
            time.sleep(0.02)
        raise AssertionError(f"no answer to {msg!r:.120}")

    def close(self):
        self.bus.close()


TOPIC = {Edge: "frontend/edge", Keyframe: "frontend/keyframe", LoopClosure: "operator/loop_closure",
         Goal: "operator/goal"}


def test_malicious_messages_against_a_real_backend_then_sigterm_and_restart(tmp_path, endpoint):
    map_dir = tmp_path / "lab"
    b = backend_proc(map_dir, endpoint)
    edges, kfs = _good_flight()
    c = Client(endpoint)
    try:
        bid = int(c.backends[0], 16)
        for m in [*edges, *kfs]:
            a = c.answer(m, TOPIC[type(m)])
            assert isinstance(a, Ack) and a.backend == bid, a
        for name, bad, code in PROBES:
            a = c.answer(bad, TOPIC[type(bad)])
            assert isinstance(a, Reject) and a.code == code and a.backend == bid, (name, a)
        nxt = E(11, 12)
        assert isinstance(c.answer(nxt, "frontend/edge"), Ack)  # the flight goes on
    finally:
        c.close()
    assert b.p.poll() is None, b.output()
    rc, took = b.stop()
    assert rc == 0 and took < 30, (rc, took, b.output())
    assert "map saved" in b.output() and f"refused {len(PROBES)}" in b.output(), b.output()
    # one log line per kind of refusal, not one per message
    assert sum("refused" in line and "more of this kind" in line for line in b.lines) <= len(PROBES)

    def check_folder():
        stored = read_journal(map_dir / "journal.bin")
        good = [*edges, *kfs, nxt]  # in the order sent
        assert [m for m in stored if not isinstance(m, Reject)] == good  # the good ones, each once
        assert all(bad not in stored for _, bad, _ in PROBES)
        pg, keyframes, meta = load_map(map_dir / "map")
        assert pg.nodes() == list(range(13)) and meta["n_parts"] == 1 and meta["loop_closures"] == 0
        assert sorted(keyframes) == list(range(1, 12)) and all(k.fx == 100.0 for k in keyframes.values())
        dr = S.dead_reckon([*edges, nxt])
        assert max(err4(pose4_of(pg.estimate.atPose3(k)), dr[k]) for k in range(13)) < 1e-5

    check_folder()
    # restart on the same folder: nothing to skip, re-sends are acknowledged as such, same map again
    b = backend_proc(map_dir, endpoint)
    assert re.search(r"\(\d+ records restored from the journal\)", b.output()), b.output()
    c = Client(endpoint)
    try:
        a = c.answer(edges[4], "frontend/edge")
        assert isinstance(a, Ack) and a.backend == int(c.backends[0], 16) != bid
    finally:
        c.close()
    rc, took = b.stop()
    assert rc == 0 and took < 30, b.output()
    check_folder()


def test_a_backend_restarted_on_an_old_journal_with_bad_records(tmp_path, endpoint):
    """The journal of a version without validation: a zero-covariance edge in the middle of a
    flight, a keyframe replacing another. The back end starts, skips them (counted), saves the rest."""
    edges, kfs = _good_flight(12)
    map_dir = tmp_path / "old"
    with Journal(map_dir / "journal.bin") as j:
        for m in [*edges[:5], E(5, 6, cov=np.zeros((4, 4))), *edges[6:], *kfs, KF(4, fx=555.0)]:
            j.append(m)
    b = backend_proc(map_dir, endpoint)
    assert "2 skipped" in b.output(), b.output()
    rc, took = b.stop()
    assert rc == 0 and took < 30, b.output()
    pg, keyframes, meta = load_map(map_dir / "map")
    assert pg.nodes() == list(range(13)) and meta["n_parts"] == 2 and keyframes[4].fx == 100.0


def test_two_backends_on_one_map_folder(tmp_path, endpoint, free_port):
    map_dir = tmp_path / "lab"
    first = backend_proc(map_dir, endpoint)
    t0 = time.monotonic()
    second = Proc("backend", "--map", str(map_dir), "--listen", f"tcp/127.0.0.1:{free_port()}")
    assert second.p.wait(60) == 2 and time.monotonic() - t0 < 30
    time.sleep(0.2)
    assert f"map folder in use by another relnav backend (pid {first.p.pid})" in second.output(), second.output()
    assert len(second.lines) == 1  # one line, no traceback
    # the first one is unharmed; when it dies hard its lock is taken over
    c = Client(endpoint)
    try:
        assert isinstance(c.answer(E(0, 1), "frontend/edge"), Ack)
    finally:
        c.close()
    first.p.send_signal(signal.SIGKILL)
    first.p.wait(10)
    third = backend_proc(map_dir, endpoint)
    assert f"took over the lock of {map_dir} from pid {first.p.pid}" in third.output(), third.output()
    assert "1 records restored" in third.output()
    assert third.stop()[0] == 0


def test_twenty_thousand_malformed_messages_to_a_real_backend(tmp_path, endpoint):
    b = backend_proc(tmp_path / "lab", endpoint)
    n0 = len(b.lines)
    c = Client(endpoint)
    try:
        kinds = [b"\xc1garbage", b"\x81\xa4type\xa4Edge", msgspec.msgpack.encode({"type": "Teleport"})]
        for i in range(20_000):
            c.bus.publish_raw("frontend/edge", kinds[i % 3], block=True)
        assert isinstance(c.answer(E(0, 1), "frontend/edge", timeout=60), Ack)
    finally:
        c.close()
    flood = b.lines[n0:]
    rc, _ = b.stop()
    assert rc == 0
    dropped = [line for line in flood if "dropped a message on frontend/edge" in line]
    assert len(dropped) == 2 and len(flood) <= 4, flood  # malformed, invalid (one line each)
    m = re.search(r"dropped (\d+) malformed", b.output())
    assert m and int(m.group(1)) == 20_000, b.output()


# ---------------------------------------------------------------------------------------------
# The real front end: a rogue peer that acks everything, and a refusal
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def short_flight(tmp_path_factory):
    from tools.sim.simulate import simulate

    out = tmp_path_factory.mktemp("hard") / "flight"
    simulate("manual", out, duration_s=5.0, seed=5, width=320, height=240, progress=False)
    return out


def summary_of(p: Proc) -> dict:
    return json.loads(next(line for line in p.lines if line.startswith("{")))


@pytest.mark.slow
def test_a_rogue_peer_acking_everything_loses_no_edge(short_flight, tmp_path, endpoint, free_port):
    """Without a back end, the rogue's acks are dropped and the front end says nothing was stored
    (exit 3). With the real back end on the bus as well, every edge is in its journal exactly once."""
    fe_ep = f"tcp/127.0.0.1:{free_port()}"
    rogue = Proc(fe_ep, "--mode", "rogue", "--connect", script=str(ROOT / "tests" / "_peer_ack.py"))
    fe = Proc("frontend", str(short_flight), "--listen", fe_ep, "--connect", endpoint, "--rate", "0", "--linger", "3")
    assert fe.p.wait(240) == 3, fe.output()
    s = summary_of(fe)
    assert s["edges"] >= 3 and s["unacknowledged"] == s["edges"] + s["keyframes"]
    assert s["answers_dropped"]["ack: unknown back end"] >= s["edges"], s
    assert any(line.startswith("ack ") for line in rogue.lines)  # it did ack them
    rogue.p.kill()

    b = backend_proc(tmp_path / "lab", endpoint)
    fe_ep = f"tcp/127.0.0.1:{free_port()}"
    rogue = Proc(fe_ep, "--mode", "rogue", "--connect", script=str(ROOT / "tests" / "_peer_ack.py"))
    fe = Proc("frontend", str(short_flight), "--listen", fe_ep, "--connect", endpoint, "--rate", "1", "--linger", "20")
    assert fe.p.wait(240) == 0, fe.output() + "\n--- back end:\n" + b.output()
    s = summary_of(fe)
    # (whichever answers first: the back end's ack releases an edge, the rogue's never does)
    assert s["unacknowledged"] == 0 and any(line.startswith("ack ") for line in rogue.lines), s
    assert b.stop()[0] == 0
    stored = read_journal(tmp_path / "lab" / "journal.bin")
    assert sorted(m.to_node for m in stored if isinstance(m, Edge)) == list(range(1, s["edges"] + 1))
    assert {m.session for m in stored if isinstance(m, Edge)} == {int(s["session"], 16)}


@pytest.mark.slow
def test_a_refusal_reaches_the_real_frontend(short_flight, endpoint):
    peer = Proc(endpoint, "--mode", "reject", script=str(ROOT / "tests" / "_peer_ack.py"))
    assert peer.wait_for("ready", 30)
    fe = Proc("frontend", str(short_flight), "--connect", endpoint, "--rate", "0", "--linger", "10")
    assert fe.p.wait(240) == 4, fe.output()
    s = summary_of(fe)
    assert s["refused"] == s["edges"] >= 3 and s["unacknowledged"] == 0
    assert s["refusals"][0].startswith("edge 1: edge covariance is singular (test peer)")
    said = [line for line in fe.lines if "the back end refused edge" in line]
    assert len(said) == 1 and "more of this kind are counted" in said[0], fe.output()
    assert f"the back end refused {s['edges']} edges/keyframes" in fe.output()


def test_limits_come_from_the_back_end_config_file(tmp_path):
    """``[limits]`` of ``relnav backend --config`` (``[backend.limits]`` of ``relnav run``) sets what
    the back end accepts: a 5 m step limit refuses a 6 m edge the defaults take; a bad limit is a
    configuration error naming the key."""
    from backend.config import BackendConfig
    from shared.config import ConfigError, loads

    cfg = loads("pcm_probability = 0.95\n[limits]\nmax_step_m = 5.0\nhold_window = 3\n", BackendConfig,
                source="backend.toml")
    assert cfg.limits.max_step_m == 5.0 and cfg.limits.hold_window == 3 and cfg.limits.max_goal_m == Limits().max_goal_m
    long_step = E(0, 1, translation=(6.0, 0.0, 0.0))
    assert isinstance(BackEnd().handle(long_step)[0], Ack)
    answer = BackEnd(cfg=cfg).handle(long_step)[0]
    assert isinstance(answer, Reject) and "5" in answer.reason
    for text, key in [("[limits]\nmax_step_m = -1.0\n", "max_step_m"), ("[limits]\nmax_speed = 3\n", "max_speed"),
                      ("[limits]\nmin_eig = 1.0\nmax_eig = 0.5\n", "max_eig")]:
        with pytest.raises(ConfigError, match=key):
            loads(text, BackendConfig, source="backend.toml")

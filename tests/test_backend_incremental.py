"""iSAM2 worker: same answer as batch LM; accepting an edge never waits for an optimisation."""

import time

import gtsam
import numpy as np
import pytest

from shared import pose4
from tools.synthetic import graph as S
from backend.graph import PoseGraph
from backend.incremental import Isam2Core, IncrementalOptimizer, Snapshot


def _flight(n=240, seed=0):
    rng = np.random.default_rng(seed)
    truth = S.loop_trajectory(n)
    truth = np.array([pose4.relative(truth[0], t) for t in truth])
    edges = S.noisy_edges(truth, rng)
    lcs = S.loop_closures(truth, S.revisit_pairs(truth), rng)
    return truth, edges, lcs


def _batch_reference(edges, lcs):
    pg = PoseGraph()
    for e in edges:
        pg.add_edge(e)
    for lc in lcs:
        pg.add_loop_closure(lc)
    v = pg.optimize()
    return np.array([[*v.atPose3(n).translation()] for n in pg.nodes()])


def _fed_core(edges, lcs) -> Isam2Core:
    """An ``Isam2Core`` given the flight one edge per update, each loop closure with its edge's update."""
    core = Isam2Core()
    lc_at = {lc.to_node: lc for lc in lcs}
    for e in edges:
        core.add(e)
        if e.to_node in lc_at:
            core.add(lc_at[e.to_node])
        core.update()
    return core


def test_core_matches_batch_lm():
    truth, edges, lcs = _flight()
    ref = _batch_reference(edges, lcs)
    core = _fed_core(edges, lcs)
    snap = core.snapshot()
    assert list(snap.nodes) == list(range(len(truth)))
    assert np.abs(snap.pose4[:, :3] - ref).max() < 0.05  # iSAM2 relinearises lazily
    core.batch_lm()
    assert np.abs(core.snapshot().pose4[:, :3] - ref).max() < 1e-4
    # And it is a real improvement over dead reckoning.
    dr = S.dead_reckon(edges)
    err = np.linalg.norm(snap.pose4[:, :3] - truth[:, :3], axis=1)
    err_dr = np.linalg.norm(dr[:, :3] - truth[:, :3], axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.5 * np.sqrt(np.mean(err_dr**2))


def test_snapshot_bytes_round_trip():
    s = Snapshot(7, np.arange(3, dtype=np.int64), np.arange(12, dtype=float).reshape(3, 4), 2)
    t = Snapshot.from_bytes(s.to_bytes())
    assert t.seq == 7 and t.version == 2
    np.testing.assert_array_equal(t.nodes, s.nodes)
    np.testing.assert_array_equal(t.pose4, s.pose4)


@pytest.mark.parametrize("kind", ["thread", "process"])
def test_worker_matches_core_and_batch(kind):
    truth, edges, lcs = _flight()
    ref = _batch_reference(edges, lcs)
    with IncrementalOptimizer(kind) as opt:
        for e in edges:
            opt.add(e)
        for lc in lcs:
            opt.add(lc)
        snap = opt.wait_for(timeout=60)
        assert len(snap.nodes) == len(truth)
        assert np.abs(snap.pose4[:, :3] - ref).max() < 0.1
        opt.request_batch()
        snap = opt.wait_for(timeout=60)
        assert np.abs(snap.pose4[:, :3] - ref).max() < 1e-4
        assert opt.lags and all(l >= 0 for l in opt.lags)


def test_process_worker_accepts_while_optimising():
    """A batch LM over 3,000 nodes is running in the worker; add() stays a queue append."""
    truth, edges, lcs = _flight(n=3000, seed=1)
    with IncrementalOptimizer("process") as opt:
        for e in edges[:2900]:
            opt.add(e)
        for lc in lcs:
            if lc.to_node < 2900:
                opt.add(lc)
        opt.request_batch()  # long optimisation in the worker
        times = []
        for e in edges[2900:]:
            t0 = time.perf_counter()
            opt.add(e)
            times.append(time.perf_counter() - t0)
        snap = opt.wait_for(timeout=120)
        assert len(snap.nodes) == 3000
    times = np.array(times)
    assert np.median(times) < 1e-3 and np.percentile(times, 99) < 1e-3, times.max()


def test_cholesky_failure_on_a_long_chain_falls_back_to_qr():
    """3,800 nodes of odometry only, 80 m laps: iSAM2's Cholesky declares the system indeterminate
    near node 3,600 (yaw uncertainty ~60 degrees against roll/pitch held at 1e-5 rad); the core
    restarts with QR and ends at the batch LM solution."""
    from tools.bench.isam2_latency import flight

    edges, _ = flight(3801, 1000, np.random.default_rng(0))
    core = Isam2Core()
    for k in range(0, 3800, 200):
        for e in edges[k:k + 200]:
            core.add(e)
        core.update()
    assert core.fallbacks == 1 and core.params.getFactorization() == "QR"
    pg = PoseGraph()
    for e in edges[:3800]:
        pg.add_edge(e)
    v = pg.optimize()
    ref = gtsam.utilities.extractPose3(v)[:, 9:]
    assert np.abs(core.snapshot().pose4[:, :3] - ref).max() < 1e-3


def _correlated_flight(n=240, seed=0):
    rng = np.random.default_rng(seed)
    truth = S.loop_trajectory(n)
    truth = np.array([pose4.relative(truth[0], t) for t in truth])
    noise = S.markov_noise(n - 1, rng, sig_xy=0.03, sig_yaw=np.radians(1.0))
    edges = S.correlated_edges(truth, noise, noise.sample(rng))
    lcs = S.loop_closures(truth, S.revisit_pairs(truth), rng)
    return truth, edges, lcs


def test_core_with_correlated_edges_matches_batch_after_idle_relinearisation():
    """Correlated edges (linear-container factors) through iSAM2: after the idle relinearisations
    (moved factors rebuilt and swapped in) within iSAM2's own tolerance of the exact batch solution,
    and exactly it after batch_lm (measured 0.012 m and 1e-7 m on this flight)."""
    truth, edges, lcs = _correlated_flight()
    ref = _batch_reference(edges, lcs)
    core = _fed_core(edges, lcs)
    assert len(core.graph.correlated) == len(edges) - 1
    for _ in range(3):
        core.relinearize()
    assert np.abs(core.snapshot().pose4[:, :3] - ref).max() < 0.05
    core.batch_lm()
    assert np.abs(core.snapshot().pose4[:, :3] - ref).max() < 1e-5


def test_process_worker_takes_correlated_edges_and_rebuilds():
    truth, edges, lcs = _correlated_flight(n=200, seed=1)
    ref = _batch_reference(edges, lcs)
    with IncrementalOptimizer("process") as opt:
        for e in edges:
            opt.add(e)
        for lc in lcs:
            opt.add(lc)
        opt.wait_for(timeout=120)
        opt.rebuild([*edges, *lcs])  # vectorised passes in the worker, then batch LM
        snap = opt.wait_for(timeout=120)
        assert len(snap.nodes) == len(truth) and np.abs(snap.pose4[:, :3] - ref).max() < 0.05
        opt.request_batch()  # (the rebuild's inputs may reach the worker in more than one batch)
        snap = opt.wait_for(timeout=120)
        assert np.abs(snap.pose4[:, :3] - ref).max() < 1e-5

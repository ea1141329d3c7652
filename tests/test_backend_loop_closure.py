"""Loop closures on a simulated `loop` flight: accuracy against truth, and robustness to 20% wrong
loop closures (PCM + GNC), with the PCM cycle covariance checked against direct composition."""

import numpy as np
import pytest

from shared import pose4
from tools.synthetic import graph as S
from backend.graph import PoseGraph, pose4_of
from backend.loop_closure import LoopClosureManager, candidates_from_estimate
from shared.messages import LoopClosure
from backend.outliers import OdometryChain, gnc_optimize, max_clique
from shared.pose4 import compose_cov as compose4_cov, inverse_cov as inverse4_cov


def _aliased(truth, pairs, good, rng, n_bad):
    """Perceptual aliasing: a real revisit whose measurement is 0.4-1.0 m and 5-20 degrees off."""
    out = []
    for k, s in enumerate(rng.choice(len(pairs), n_bad, replace=False)):
        i, j = pairs[s]
        rel = pose4.relative(truth[i], truth[j])
        d = rng.normal(size=2)
        rel[:2] += rng.uniform(0.4, 1.0) * d / np.linalg.norm(d)
        rel[3] += np.radians(rng.uniform(5, 20)) * rng.choice([-1, 1])
        out.append(LoopClosure(from_node=i, to_node=j, translation=rel[:3].tolist(), yaw=float(rel[3]),
                               covariance=good[0].covariance, source="synthetic-aliased", id=2000 + k))
    return out


def _flight(seed=0, n=360, laps=3, kind="gross"):
    rng = np.random.default_rng(seed)
    truth = S.loop_trajectory(n, laps=laps)
    truth = np.array([pose4.relative(truth[0], t) for t in truth])
    edges = S.noisy_edges(truth, rng)
    pairs = S.revisit_pairs(truth, every=6, max_dist=0.5, min_gap=30)
    good = S.loop_closures(truth, pairs, rng)
    # 20% of all injected loop closures wrong: false matches between random nodes.
    n_bad = int(round(0.25 * len(good)))
    if kind == "aliased":
        return truth, edges, good, _aliased(truth, pairs, good, rng, n_bad)
    bad_pairs = [tuple(sorted(rng.choice(n, 2, replace=False))) for _ in range(n_bad)]
    bad = S.loop_closures(truth, bad_pairs, rng, wrong=set(range(n_bad)), start_id=1000)
    return truth, edges, good, bad


def _solve(edges, lcs):
    pg = PoseGraph()
    for e in edges:
        pg.add_edge(e)
    mgr = LoopClosureManager()
    for lc in lcs:
        mgr.submit(lc)
    acc, rej = mgr.screen(pg)
    for lc in acc:
        pg.add_loop_closure(lc)
    values, w = gnc_optimize(pg)
    P = np.array([pose4_of(values.atPose3(n)) for n in pg.nodes()])
    return P, acc, rej, w


def _random_chain(rng, n: int, yaw_std: float):
    """n random 4-DoF steps (translation, yaw) with random positive-definite covariances."""
    t = rng.normal(size=(n, 3))
    y = yaw_std * rng.normal(size=n)
    covs = []
    for _ in range(n):
        A = 0.1 * rng.normal(size=(4, 4))
        covs.append(A @ A.T + 1e-4 * np.eye(4))
    return t, y, covs


def _rms(P, truth):
    return float(np.sqrt(np.mean(np.sum((P[:, :3] - truth[:, :3]) ** 2, axis=1))))


def test_chain_relative_covariance_matches_sequential_composition():
    t, y, covs = _random_chain(np.random.default_rng(0), 40, 0.5)
    ch = OdometryChain(t, y, covs)
    for a, b in [(0, 40), (3, 17), (25, 6)]:
        m, C = np.zeros(4), np.zeros((4, 4))
        for k in range(min(a, b), max(a, b)):
            m, C = compose4_cov(m, C, np.r_[t[k], y[k]], covs[k])
        if a > b:
            m, C = inverse4_cov(m, C)
        m2, C2 = ch.relative(a, b)
        np.testing.assert_allclose(m2, m, atol=1e-12)
        np.testing.assert_allclose(C2, C, atol=1e-10 * np.abs(C).max())


def test_chain_covariance_matches_monte_carlo():
    """Independent check of the first-order covariance: sample the edges and compose."""
    rng = np.random.default_rng(1)
    t = rng.normal(size=(10, 3))
    y = 0.3 * rng.normal(size=10)
    cov = np.diag([0.02, 0.01, 0.005, 0.01]) ** 2
    ch = OdometryChain(t, y, [cov] * 10)
    _, C = ch.relative(0, 10)
    L = np.linalg.cholesky(cov)
    ends = []
    for _ in range(4000):
        p = np.zeros(4)
        for k in range(10):
            n = L @ rng.normal(size=4)
            p = compose4_cov(p, np.zeros((4, 4)), np.r_[t[k] + n[:3], y[k] + n[3]], np.zeros((4, 4)))[0]
        ends.append(p)
    S_mc = np.cov(np.array(ends).T)
    Li = np.linalg.inv(np.linalg.cholesky(C))
    assert np.all(np.abs(np.linalg.eigvalsh(Li @ S_mc @ Li.T) - 1) < 0.12)


def test_max_clique_exact_on_small_graphs():
    rng = np.random.default_rng(2)
    from itertools import combinations
    for _ in range(20):
        n = 9
        A = rng.random((n, n)) < 0.6
        A = np.triu(A, 1)
        A = A | A.T
        best = 0
        for r in range(n, 0, -1):
            if any(all(A[a, b] for a, b in combinations(c, 2)) for c in combinations(range(n), r)):
                best = r
                break
        c = max_clique(A)
        assert len(c) == best and all(A[a, b] for a, b in combinations(c, 2))


@pytest.mark.parametrize("seed,kind", [(0, "gross"), (1, "aliased")])
def test_loop_flight_accuracy_and_outlier_robustness(seed, kind):
    """Wrong loop closures either join random nodes ("gross": 1-3 m, up to 90 degrees off) or real
    revisits with a wrong measurement ("aliased")."""
    truth, edges, good, bad = _flight(seed, kind=kind)
    dr = S.dead_reckon(edges)
    P_clean, acc_c, rej_c, _ = _solve(edges, good)
    P_bad, acc_b, rej_b, w = _solve(edges, good + bad)
    rms_dr, rms_clean, rms_bad = _rms(dr, truth), _rms(P_clean, truth), _rms(P_bad, truth)
    err_clean = np.linalg.norm(P_clean[:, :3] - truth[:, :3], axis=1)
    # Stated bound (measured 0.12 / 0.10 m RMS, 0.24 m max, with 3 cm / 1 degree odometry edges
    # and 5 cm / 2 degree loop closures; dead reckoning: 1.2 m RMS).
    assert rms_clean < 0.2 and err_clean.max() < 0.4, (rms_clean, err_clean.max())
    assert rms_clean < 0.25 * rms_dr, (rms_clean, rms_dr)
    # 20% wrong: no wrong loop closure survives PCM + GNC, and the result stays within 10%.
    bad_ids = {lc.id for lc in bad}
    assert len(bad) / len(good + bad) == pytest.approx(0.2, abs=0.02)
    # Every wrong one is rejected by PCM or down-weighted by GNC (weights follow acc_b's order).
    w_lc = w[-len(acc_b):]
    assert all(w_lc[k] < 0.5 for k, lc in enumerate(acc_b) if lc.id in bad_ids)
    assert rms_bad <= 1.10 * rms_clean, (rms_bad, rms_clean)
    assert len(acc_b) >= 0.9 * len(good)
    # Without screening, the same wrong loop closures bend plain least squares badly.
    pg = PoseGraph()
    for e in edges:
        pg.add_edge(e)
    for lc in good + bad:
        pg.add_loop_closure(lc)
    pg.optimize()
    P_ls = np.array([pose4_of(pg.estimate.atPose3(n)) for n in pg.nodes()])
    assert _rms(P_ls, truth) > 3 * rms_clean


def test_gnc_threshold_tuning_without_pcm():
    """GNC alone (no PCM) on the same kind of flight. At the chosen threshold (99% chi-square) every
    wrong loop closure is rejected and every good one kept (measured: 0/10 wrong, 40/40 good, also at
    0.9 and 0.999); a threshold at 50% starts throwing good ones away (measured 27/40 kept)."""
    truth, edges, good, bad = _flight(seed=3)

    def run(probability):
        pg = PoseGraph()
        for e in edges:
            pg.add_edge(e)
        idx = {lc.id: pg.add_loop_closure(lc) for lc in good + bad}
        _, w = gnc_optimize(pg, probability)
        return sum(w[idx[lc.id]] > 0.5 for lc in bad), sum(w[idx[lc.id]] > 0.5 for lc in good)

    kept_bad, kept_good = run(0.99)
    assert kept_bad == 0 and kept_good >= 0.95 * len(good)
    kept_bad, kept_good = run(0.5)
    assert kept_good < 0.8 * len(good)


def test_candidates_from_estimate_find_the_revisited_place():
    truth, edges, good, _ = _flight(n=240, laps=2)
    pg = PoseGraph()
    for e in edges:
        pg.add_edge(e)
    node = 200  # second lap: the true revisited place is node ~80
    cands = candidates_from_estimate(pg, node, max_candidates=10)
    true_near = np.flatnonzero(np.linalg.norm(truth[:180, :3] - truth[node, :3], axis=1) < 0.5)
    assert cands and set(cands) & set(true_near.tolist())


def test_incremental_screening_equals_one_shot_pcm():
    """Screening after every new loop closure (cached consistencies, growing odometry) gives the
    same set as PCM run once over everything at the end."""
    from backend.outliers import pcm

    truth, edges, good, bad = _flight(seed=2, n=240, laps=2)
    lcs = sorted(good + bad, key=lambda lc: lc.to_node)
    pg = PoseGraph()
    mgr = LoopClosureManager()
    k = 0
    for e in edges:
        pg.add_edge(e)
        while k < len(lcs) and lcs[k].to_node <= e.to_node:
            mgr.submit(lcs[k])
            mgr.screen(pg)
            k += 1
    acc, _ = mgr.screen(pg)
    chain = OdometryChain.from_graph(pg)
    ref = pcm(chain, [(lc.from_node, lc.to_node, np.array([*lc.translation, lc.yaw]), lc.matrix()) for lc in lcs])
    assert {lc.id for lc in acc} == {lcs[i].id for i in ref}


def test_vectorised_relative_covariances_match_the_scalar_ones():
    t, y, covs = _random_chain(np.random.default_rng(4), 30, 0.4)
    ch = OdometryChain(t, y, covs)
    a = np.array([0, 5, 17, 29])
    C = ch.relative_position_covs(a, 30)
    for k, ai in enumerate(a):
        _, Cs = ch.relative(int(ai), 30)  # in ai's frame; rotate to chain frame 0
        R = np.array([[np.cos(ch.P[ai, 3]), -np.sin(ch.P[ai, 3]), 0], [np.sin(ch.P[ai, 3]), np.cos(ch.P[ai, 3]), 0], [0, 0, 1]])
        np.testing.assert_allclose(C[k], R @ Cs[:3, :3] @ R.T, atol=1e-10 * np.abs(C[k]).max())

"""Does the back end's covariance tell the truth on correlated odometry? (issue 11)

    python -m tools.bench.graph_consistency [--runs 100] [--skip-nees]

Synthetic chains with a known joint covariance of all edge errors (tools.synthetic.graph):
``markov`` (first order, lag-one correlations 0.5-0.7 like the filter's) and ``state_space`` (a
hidden AR(1) error state: correlated like the filter's but not first order). Loop flights of 130
nodes (the 80 s ``manual`` flight has 129) and 500 nodes, two laps of a 2 m circle.

1. GTSAM's marginal of the last node against the true chained covariance (first order, the chain's
   Jacobian by finite differences): position trace ratio, yaw variance ratio, and the range of the
   eigenvalues of the marginal whitened by the truth; the independent-edge graph (today's) beside
   the correlated one (each edge with its cross-covariance).
2. NEES of the optimised nodes against the truth over a Monte Carlo (the last node, 4 dof; 8 nodes
   jointly, 32 dof), chain only and with loop closures: mean per dof and its 95% chi-square interval.
3. The odometry chain's relative covariance (PCM, candidate search) and PCM's cycle covariance
   against a Monte Carlo of correlated chains (whitened eigenvalues); the candidate gate's hit rate
   on an exact revisit; PCM's mean cycle distance of true loop closures (chi-square(4): 4).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.stats import chi2

from backend.graph import PoseGraph, cov4_world_from_pose3_cov, pose4_of
from backend.loop_closure import candidates_from_estimate
from backend.outliers import OdometryChain, cycle_covariance, cycle_distance2
from shared import pose4
from tools.synthetic import graph as S


def truth_loop(n, radius=2.0, laps=2.0):
    t = S.loop_trajectory(n + 1, radius=radius, laps=laps)
    return np.array([pose4.relative(t[0], x) for x in t])


def graph(edges, lcs=()):
    pg = PoseGraph()
    pg.add_edges(edges)
    for lc in lcs:
        pg.add_loop_closure(lc)
    pg.optimize()
    return pg


def part1(rng):
    print("1. last node: GTSAM marginal vs the true chained covariance")
    print(f"{'noise':12s} {'nodes':>5s} {'edges':12s} {'pos trace ratio':>15s} {'yaw var ratio':>13s} {'whitened eig':>16s}")
    for kind in ("markov", "state_space"):
        for n in (130, 500):
            noise = S.markov_noise(n, rng) if kind == "markov" else S.state_space_noise(n)
            truth = truth_loop(n)
            e = noise.sample(rng)
            for name, wc in (("independent", False), ("correlated", True)):
                edges = S.correlated_edges(truth, noise, e, wc)
                pg = graph(edges)
                _, C = pg.node_covariances([n])
                z = np.array([[*x.translation, x.yaw] for x in edges])
                Ct = S.chained_covariance(z, noise.joint, n)
                Li = np.linalg.inv(np.linalg.cholesky(Ct))
                w = np.linalg.eigvalsh(Li @ C[0] @ Li.T)
                print(f"{kind:12s} {n:5d} {name:12s} {np.trace(C[0][:3, :3]) / np.trace(Ct[:3, :3]):15.3f} "
                      f"{C[0][3, 3] / Ct[3, 3]:13.3f} {w.min():7.3f} - {w.max():6.3f}", flush=True)


def nees_runs(n, runs, with_lc, rng):
    truth = truth_loop(n)
    noise = S.markov_noise(n, rng, sig_yaw=np.radians(0.2))
    pairs = S.revisit_pairs(truth, every=10, max_dist=0.5, min_gap=30) if with_lc else []
    sel = np.linspace(n // 8, n, 8).astype(int)
    out = {"independent": [], "correlated": []}
    for _ in range(runs):
        e = noise.sample(rng)
        lcs = S.loop_closures(truth, pairs, rng) if with_lc else []
        for name, wc in (("independent", False), ("correlated", True)):
            pg = graph(S.correlated_edges(truth, noise, e, wc), lcs)
            m = pg.marginals()
            J = m.jointMarginalCovariance([int(k) for k in sel])
            C6 = np.block([[J.at(int(a), int(b)) for b in sel] for a in sel])
            M = np.zeros((4 * len(sel), 6 * len(sel)))
            err = []
            for k, node in enumerate(sel):
                T = pg.estimate.atPose3(int(node))
                d = truth[node] - pose4_of(T)
                d[3] = pose4.wrap(d[3])
                err.append(d)
                M[4 * k:4 * k + 3, 6 * k + 3:6 * k + 6] = T.rotation().matrix()
                M[4 * k + 3, 6 * k + 2] = 1.0
            err = np.concatenate(err)
            C_last = cov4_world_from_pose3_cov(m.marginalCovariance(n), pg.estimate.atPose3(n).rotation().matrix())
            out[name].append((err[-4:] @ np.linalg.solve(C_last, err[-4:]), err @ np.linalg.solve(M @ C6 @ M.T, err)))
    return {k: np.array(v) for k, v in out.items()}, len(pairs)


def part2(rng, runs):
    print("\n2. NEES of the optimised nodes against the truth (Monte Carlo; 1 cm / 0.2 degree edges)")
    print(f"{'nodes':>5s} {'runs':>4s} {'graph':14s} {'statistic':18s} {'independent':>11s} {'correlated':>10s} {'95% interval':>16s}")
    for n, r, lc in ((130, runs, False), (130, runs, True), (500, max(10, runs * 3 // 10), True)):
        t0 = time.perf_counter()
        res, n_lc = nees_runs(n, r, lc, rng)
        for col, dof, name in ((0, 4, "last node (4 dof)"), (1, 32, "8 nodes (32 dof)")):
            lo, hi = chi2.ppf(0.025, dof * r) / (r * dof), chi2.ppf(0.975, dof * r) / (r * dof)
            print(f"{n:5d} {r:4d} {f'{n_lc} loop closures' if lc else 'chain':14s} {name:18s} "
                  f"{res['independent'][:, col].mean() / dof:11.3f} {res['correlated'][:, col].mean() / dof:10.3f} "
                  f"   [{lo:.3f}, {hi:.3f}]", flush=True)
        print(f"      ({time.perf_counter() - t0:.0f} s)")


def chains(z, errors):
    P = np.zeros((len(errors), len(z) + 1, 4))
    for m in range(len(z)):
        P[:, m + 1] = S._compose_v(P[:, m], z[m] + errors[:, m])
    return P


def part3(rng):
    print("\n3. Relative covariances of the odometry chain (PCM, candidate search) vs a Monte Carlo (4000 chains)")
    n = 40
    truth = truth_loop(n, radius=1.5, laps=1.5)
    noise = S.markov_noise(n, rng, sig_xy=0.02, sig_yaw=np.radians(1.0))
    z = np.array([pose4.relative(truth[k], truth[k + 1]) for k in range(n)])
    chain = OdometryChain(z[:, :3], z[:, 3], noise.cov, 0, noise.cross)
    indep = OdometryChain(z[:, :3], z[:, 3], noise.cov, 0)
    P = chains(z, noise.sample(rng, 4000))
    print(f"{'nodes a -> b':14s} {'correlated: whitened eig':>26s} {'independent: whitened eig':>27s}")
    for a, b in [(0, 40), (3, 17), (25, 6), (10, 11)]:
        rel = np.array([pose4.relative(pa, pb) for pa, pb in zip(P[:, a], P[:, b])])
        row = []
        for ch in (chain, indep):
            mean, C = ch.relative(a, b)
            d = rel - mean
            d[:, 3] = pose4.wrap(d[:, 3])
            Li = np.linalg.inv(np.linalg.cholesky(C))
            w = np.linalg.eigvalsh(Li @ np.cov(d.T) @ Li.T)
            row.append(f"{w.min():8.3f} - {w.max():6.3f}")
        print(f"{f'{a} -> {b}':14s} {row[0]:>26s} {row[1]:>27s}")
    Clc = np.diag([0.03, 0.03, 0.01, np.radians(1.5)]) ** 2
    La = np.linalg.cholesky(Clc)
    print(f"{'cycle through':22s} {'correlated: whitened eig':>26s} {'independent':>18s}")
    for (i, j), (k, l), what in (((2, 30), (8, 36), "disjoint"), ((5, 25), (30, 38), "adjacent"),
                                  ((2, 20), (15, 38), "overlapping")):
        za, zb = pose4.relative(truth[i], truth[j]), pose4.relative(truth[k], truth[l])
        cyc = []
        for r in range(len(P)):
            x = pose4.compose(pose4.inverse(za + La @ rng.normal(size=4)), pose4.relative(P[r, i], P[r, k]))
            x = pose4.compose(pose4.compose(x, zb + La @ rng.normal(size=4)), pose4.relative(P[r, l], P[r, j]))
            x[3] = pose4.wrap(x[3])
            cyc.append(x)
        row = []
        for ch in (chain, indep):
            _, C = cycle_covariance(ch, (i, j, za, Clc), (k, l, zb, Clc))
            Li = np.linalg.inv(np.linalg.cholesky(C))
            w = np.linalg.eigvalsh(Li @ np.cov(np.array(cyc).T) @ Li.T)
            row.append(f"{w.min():8.3f} - {w.max():6.3f}")
        print(f"{f'{i}->{j}, {k}->{l} ({what})':22s} {row[0]:>26s} {row[1]:>18s}")
    # the candidate gate on an exact revisit (node 110 = node 50)
    n = 119
    truth = truth_loop(n)
    noise = S.markov_noise(n, rng)
    hits = {True: 0, False: 0}
    runs = 100
    for _ in range(runs):
        e = noise.sample(rng)
        for wc in (True, False):
            pg = PoseGraph()
            pg.add_edges(S.correlated_edges(truth, noise, e, wc))
            hits[wc] += 50 in candidates_from_estimate(pg, 110, probability=0.99, max_candidates=200)
    print(f"candidate gate (99%) holds the true place: correlated {hits[True]}/{runs}, independent {hits[False]}/{runs}")
    # PCM distances of true loop closures
    n = 200
    truth = truth_loop(n)
    noise = S.markov_noise(n, rng, rho=(0.75, 0.75, 0.6, 0.7))
    pairs = S.revisit_pairs(truth, every=3, max_dist=0.4, min_gap=40)
    d = {True: [], False: []}
    for _ in range(10):
        edges = S.correlated_edges(truth, noise, noise.sample(rng))
        lcs = S.loop_closures(truth, pairs, rng)
        pg = PoseGraph()
        pg.add_edges(edges)
        z = np.array([[*x.translation, x.yaw] for x in edges])
        chs = {True: OdometryChain.from_graph(pg), False: OdometryChain(z[:, :3], z[:, 3], noise.cov, 0)}
        tup = [(lc.from_node, lc.to_node, np.array([*lc.translation, lc.yaw]), lc.matrix()) for lc in lcs]
        h = len(tup) // 2
        for p in range(h):
            for wc in (True, False):
                d[wc].append(cycle_distance2(chs[wc], tup[p], tup[p + h]))
    thr = chi2.ppf(0.99, 4)
    print(f"PCM cycle distance of true loop-closure pairs (chi-square(4): mean 4, 1% above {thr:.1f}): "
          f"correlated mean {np.mean(d[True]):.2f}, {100 * np.mean(np.array(d[True]) > thr):.0f}% above; "
          f"independent mean {np.mean(d[False]):.2f}, {100 * np.mean(np.array(d[False]) > thr):.0f}% above "
          f"({len(d[True])} pairs)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100, help="Monte Carlo runs of part 2 at 130 nodes (30%% at 500)")
    ap.add_argument("--skip-nees", action="store_true", help="leave out part 2 (the slow one)")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(11)
    part1(rng)
    if not args.skip_nees:
        part2(rng, args.runs)
    part3(rng)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

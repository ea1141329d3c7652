"""iSAM2 latency benchmark: per-update time at 1,000 / 5,000 / 10,000 nodes, and the worker's
accept latency and map lag at 5,000 nodes, for independent edges and for correlated ones (each
edge with its cross-covariance with the previous edge: the back end's three-node factors,
``backend/correlated.py``); then the batch solve and the node marginals.

    python -m tools.bench.isam2_latency [--sizes 1000,5000,10000] [--window 200] [--edges both]

Graphs: a ``loop`` flight (tools.synthetic.graph) with short loops (a lap every 30 nodes) or long loops
(a lap every 1,000 nodes); "with LC" adds a loop closure to the revisited place every 5th node.
The graph is grown in chunks up to ``size - window``, then ``window`` single-edge updates are timed
(odometry edge, plus its loop closure when one is due, in the same update). Loop closures join
a node to the same place on the previous lap; "room" rows join it to the place's *first* visit
(many laps of one small room: every closure reaches back to the start of the graph).
Correlated edges: first-order noise (tools.synthetic.graph.markov_noise, the same sigmas, lag-one
correlations 0.5-0.7), each edge with ``cross_covariance``.
Part 2 runs the process worker (backend.incremental.IncrementalOptimizer): 5,000 nodes with long
loops are loaded, then edges (with their loop closures) arrive at 5 Hz; it reports the time
``add()`` takes and how long after acceptance each edge is in a published map. The worker updates
without relinearising while inputs arrive and relinearises when idle (``settled`` maps).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from shared import pose4
from tools.synthetic import graph as S
from backend.incremental import Isam2Core, IncrementalOptimizer


def flight(n: int, lap: int, rng, window: int | None = -1, correlated: bool = False):
    """``window``: -1 = closures to the previous lap only; None = to the first visit of the place.
    ``correlated``: first-order correlated edge errors, each edge with its cross-covariance."""
    truth = S.loop_trajectory(n, radius=max(2.0, lap * 0.5 / (2 * np.pi)), laps=n / lap)
    truth = np.array([pose4.relative(truth[0], t) for t in truth])
    if correlated:
        noise = S.markov_noise(n - 1, rng, sig_xy=0.03, sig_z=0.01, sig_yaw=np.radians(1.0))
        edges = S.correlated_edges(truth, noise, noise.sample(rng))
    else:
        edges = S.noisy_edges(truth, rng)
    pairs = S.revisit_pairs(truth, every=5, max_dist=0.6, min_gap=lap // 2,
                            window=int(1.5 * lap) if window == -1 else window)
    lcs = S.loop_closures(truth, pairs, rng)
    by_node = {lc.to_node: lc for lc in lcs}
    return edges, by_node


def per_update(sizes, window, lap, with_lc, rng, lc_window=-1, correlated=False):
    nmax = max(sizes)
    edges, lcs = flight(nmax + 1, lap, rng, lc_window, correlated)
    core = Isam2Core()
    out = {}
    k = 0
    for size in sorted(sizes):
        start = size - window
        while k < start:  # grow fast
            stop = min(start, k + 200)
            for e in edges[k:stop]:
                core.add(e)
                if with_lc and e.to_node in lcs:
                    core.add(lcs[e.to_node])
            core.update()
            k = stop
        times = []
        for e in edges[k:size]:
            t0 = time.perf_counter()
            core.add(e)
            if with_lc and e.to_node in lcs:
                core.add(lcs[e.to_node])
            core.update()
            times.append(time.perf_counter() - t0)
        k = size
        out[size] = np.array(times)
    return out


def worker_run(n_load: int, n_live: int, rate_hz: float, lap: int, rng, correlated: bool = False):
    edges, lcs = flight(n_load + n_live + 1, lap, rng, correlated=correlated)
    accept = []
    baseline = []  # the same timing around a no-op: this machine's own scheduling jitter
    with IncrementalOptimizer("process") as opt:
        for e in edges[:n_load]:
            opt.add(e)
            if e.to_node in lcs:
                opt.add(lcs[e.to_node])
        opt.request_batch()
        opt.wait_for(timeout=600)
        n_lags = len(opt.lags)
        period = 1.0 / rate_hz
        t_next = time.perf_counter()
        last = 0
        for e in edges[n_load:n_load + n_live]:
            while time.perf_counter() < t_next:
                time.sleep(0.0005)
            t_next += period
            t0 = time.perf_counter()
            baseline.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            last = opt.add(e)
            accept.append(time.perf_counter() - t0)
            if e.to_node in lcs:
                t0 = time.perf_counter()
                last = opt.add(lcs[e.to_node])
                accept.append(time.perf_counter() - t0)
        t_last = time.perf_counter()
        first = opt.wait_for(last, timeout=600, settled=False)
        t_first = time.perf_counter() - t_last
        settled = opt.wait_for(last, timeout=600, settled=True)
        t_settle = time.perf_counter() - t_last
        lags = np.array(opt.lags[n_lags:])
        moved = float(np.abs(first.pose4[:, :3] - settled.pose4[:, :3]).max()) if first is not settled else 0.0
        # Burst: 1,000 edges as fast as possible (accept latency only; the worker falls behind).
        burst = []
        more, _ = flight(2000, lap, rng, correlated=correlated)
        for e in more[:1000]:
            e2 = type(e)(from_node=e.from_node + n_load + n_live, to_node=e.to_node + n_load + n_live, t=e.t,
                         translation=e.translation, yaw=e.yaw, covariance=e.covariance,
                         cross_covariance=e.cross_covariance)
            t0 = time.perf_counter()
            opt.add(e2)
            burst.append(time.perf_counter() - t0)
    return np.array(accept), lags, np.array(burst), np.array(baseline), (t_first, t_settle, moved)


def ms(x, q):
    return 1e3 * float(np.percentile(x, q)) if len(x) else float("nan")


def batch_run(sizes, lap, rng, correlated: bool, custom: bool = False) -> dict:
    """Per size: seconds to build the batch graph (odometry + loop closures), solve it
    (``PoseGraph.optimize``) and compute every node's marginal (``node_covariances``); with
    ``custom`` the same model with exact ``gtsam.CustomFactor`` factors solved by plain LM (the
    reference the containers replace)."""
    import gtsam

    from backend.graph import PoseGraph

    out = {}
    for n in sizes:
        edges, lcs = flight(n + 1, lap, rng, correlated=correlated)
        t0 = time.perf_counter()
        pg = PoseGraph()
        pg.add_edges(edges)
        for lc in lcs.values():
            pg.add_loop_closure(lc)
        t1 = time.perf_counter()
        if custom:
            g = gtsam.NonlinearFactorGraph()
            for k in range(pg.graph.size()):
                g.add(pg.correlated[k].custom_factor() if k in pg.correlated else pg.graph.at(k))
            p = gtsam.LevenbergMarquardtParams()
            p.setRelativeErrorTol(1e-8)
            gtsam.LevenbergMarquardtOptimizer(g, pg.estimate, p).optimize()
            t2 = t3 = time.perf_counter()
        else:
            pg.optimize()
            t2 = time.perf_counter()
            pg.node_covariances()
            t3 = time.perf_counter()
        out[n] = (t1 - t0, t2 - t1, t3 - t2)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1000,5000,10000")
    ap.add_argument("--window", type=int, default=200)
    ap.add_argument("--live", type=int, default=100, help="edges fed at 5 Hz in part 2")
    ap.add_argument("--edges", default="both", choices=["both", "independent", "correlated"],
                    help="edge noise: independent (no cross-covariances), correlated, or both side by side")
    ap.add_argument("--parts", default="1,2,3", help="which parts to run")
    args = ap.parse_args(argv)
    parts = {int(p) for p in args.parts.split(",")}
    sizes = [int(s) for s in args.sizes.split(",")]
    kinds = {"both": (False, True), "independent": (False,), "correlated": (True,)}[args.edges]
    rng = np.random.default_rng(0)
    name_of = {False: "indep", True: "corr"}
    if 1 in parts:
        print("Part 1: iSAM2 update time per new node (ms), Isam2Core, one core")
        print(f"{'loops':6s} {'LC':4s} {'edges':6s} " + " ".join(f"{f'{s} med':>10s} {f'{s} p99':>10s}" for s in sizes))
    for lap, name, lc_window in ((30, "short", -1), (1000, "long", -1), (30, "room", None)) if 1 in parts else ():
        for with_lc in ((False, True) if name != "room" else (True,)):
            for corr in kinds:
                res = per_update(sizes, args.window, lap, with_lc, rng, lc_window, corr)
                print(f"{name:6s} {'yes' if with_lc else 'no':4s} {name_of[corr]:6s} " +
                      " ".join(f"{ms(res[s], 50):10.2f} {ms(res[s], 99):10.2f}" for s in sizes), flush=True)
    for corr in kinds if 2 in parts else ():
        print(f"\nPart 2: process worker at 5,000 nodes, long loops, loop closures, edges at 5 Hz, {name_of[corr]} edges")
        accept, lags, burst, base, (t_first, t_settle, moved) = worker_run(5000, args.live, 5.0, 1000, rng, corr)
        print(f"accept (add) at 5 Hz : median {ms(accept, 50):.3f} ms, p99 {ms(accept, 99):.3f} ms, max {1e3 * accept.max():.3f} ms")
        print(f"  (no-op timed alike : median {ms(base, 50):.4f} ms, p99 {ms(base, 99):.4f} ms, max {1e3 * base.max():.3f} ms)")
        print(f"accept, 1000-edge burst: median {ms(burst, 50):.3f} ms, p99 {ms(burst, 99):.3f} ms, max {1e3 * burst.max():.3f} ms")
        print(f"map lag (accepted -> in published map): median {ms(lags, 50):.1f} ms, p99 {ms(lags, 99):.1f} ms, "
              f"max {1e3 * lags.max():.1f} ms over {len(lags)} maps")
        print(f"after the last edge: in a map after {1e3 * t_first:.1f} ms, relinearised (settled) after "
              f"{1e3 * t_settle:.1f} ms; settling moved nodes by at most {100 * moved:.1f} cm", flush=True)
    if 3 not in parts:
        return 0
    print("\nPart 3: batch graph (long loops, loop closures): build / PoseGraph.optimize / all node marginals (s)")
    bsizes = [s for s in sizes if s <= 5000]
    for corr in kinds:
        res = batch_run(bsizes, 1000, rng, corr)
        print(f"{name_of[corr]:6s} " + "  ".join(f"{n}: {b:.2f} / {o:.2f} / {m:.2f}" for n, (b, o, m) in res.items()), flush=True)
    if True in kinds:  # its Python callback gets a copy of the whole Values: quadratic, so 1,000 nodes at most
        res = batch_run([s for s in bsizes if s <= 1000] or [min(bsizes)], 1000, rng, True, custom=True)
        print("corr, exact CustomFactor + LM (reference): " + "  ".join(f"{n}: {o:.2f}" for n, (_, o, _) in res.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

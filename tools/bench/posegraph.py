"""Offline pose-graph benchmark: relnav's optimiser beside plain GTSAM LM, same run, same graphs.

    python -m tools.bench.posegraph [--data DIR] [--sets a,b,...]

For each data set: plain Levenberg-Marquardt from the file's initial guess; plain LM from GTSAM's
own initialisation run directly on the graph (InitializePose3 in 3D, LAGO in 2D; "fails" when GTSAM
throws); relnav (``backend.offline.optimize_graph``: the same initialisation with the isotropic
fallback, then LM). Errors are GTSAM's objective 0.5 sum ||r||^2; "SE-Sync" is SE-Sync's objective
at the same solution, beside its certified optimum f* (README of the data directory; meaningful for
comparison where the edges are isotropic). Times are wall-clock medians of ``--repeats`` interleaved
calls (for calls under 5 s), each including building the GTSAM graph from the parsed file, the
initialisation and LM; file parsing is excluded (shared by all three).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gtsam
import numpy as np

from backend.g2o import read_g2o, to_gtsam
from backend.offline import (add_anchor, edges_isotropic, lm_params, optimize_graph, run_lm, se_sync_objective,
                             se_sync_twin)

DATA = Path("/work/shared/benchmarks/posegraph")
SETS = ["smallGrid3D", "sphere2500", "torus3D", "parking-garage", "cubicle", "intel", "manhattan", "M3500",
        "city10000"]
F_STAR = {"sphere2500": 1.687e3, "torus3D": 2.423e4, "parking-garage": 1.263, "cubicle": 7.171e2,
          "manhattan": 6.432e3, "city10000": 6.386e2, "intel": 5.235e1}


def plain_lm(g, init: str):
    graph, guess = to_gtsam(g)
    anchored = add_anchor(graph, guess, g.dim)
    t0 = time.perf_counter()
    if init == "gtsam":
        try:
            start = gtsam.InitializePose3.initialize(anchored) if g.dim == 3 else gtsam.lago.initialize(anchored)
        except (RuntimeError, ValueError) as e:
            return None, f"fails ({type(e).__name__})"
    else:
        start = guess
    out, iters = run_lm(anchored, start, lm_params())
    return (out, float(anchored.error(out)), iters, time.perf_counter() - t0), ""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--sets", default=",".join(SETS))
    ap.add_argument("--repeats", type=int, default=3, help="timing repeats (median) for runs under 5 s")
    args = ap.parse_args(argv)
    rows = []
    print(f"{'set':15s} {'dim':>3s} {'poses':>6s} {'iso':>3s} | {'method':26s} {'GTSAM err':>13s} {'SE-Sync':>10s} "
          f"{'f*':>8s} {'iters':>5s} {'time s':>7s}")
    for name in args.sets.split(","):
        path = args.data / f"{name}.g2o"
        if not path.exists():
            print(f"{name}: not present, skipped")
            continue
        g = read_g2o(path)
        iso = "yes" if edges_isotropic(g) else "no"
        fstar = f"{F_STAR[name]:.4g}" if name in F_STAR else "-"
        # Each method once (for its result), then further timing rounds interleaved across the
        # methods so that load from other processes hits them alike; median time per method.
        runs = [(label, (lambda init=init: plain_lm(g, init))) for label, init in
                (("LM from file guess", "file"), ("LM from " + ("chordal" if g.dim == 3 else "LAGO"), "gtsam"))]
        runs.append(("relnav", lambda: optimize_graph(g)))
        first, times = [], []
        for label, fn in runs:
            t0 = time.perf_counter()
            out = fn()
            first.append(out)
            times.append([time.perf_counter() - t0])
        for _ in range(args.repeats - 1):
            for k, (label, fn) in enumerate(runs):
                if first[k] is not None and not (isinstance(first[k], tuple) and first[k][0] is None) and times[k][0] < 5.0:
                    t0 = time.perf_counter()
                    fn()
                    times[k].append(time.perf_counter() - t0)
        results = []
        for (label, _), out, ts in zip(runs, first, times):
            if label == "relnav":
                r = out
                # optimize_graph's own clock (init + LM, no graph building) for the first run, scaled
                # like the others: report the median wall time of the whole call minus graph building.
                results.append((f"relnav ({r.init_method})",
                                (r.error_final, se_sync_objective(g, r.values), r.iterations, float(np.median(ts))), ""))
            else:
                res, why = out
                if res is None:
                    results.append((label, None, why))
                else:
                    vals, err, iters, _ = res
                    results.append((label, (err, se_sync_objective(g, vals), iters, float(np.median(ts))), ""))
        # SE-Sync's own objective, minimised by the same optimiser on the graph's isotropic twin.
        t0 = time.perf_counter()
        tw = optimize_graph(se_sync_twin(g))
        t_tw = time.perf_counter() - t0
        best = min(x[1][0] for x in results if x[1] is not None)
        for k, (label, vals, why) in enumerate(results):
            head = f"{name:15s} {g.dim:3d} {len(g.poses):6d} {iso:>3s}" if k == 0 else " " * 30
            if vals is None:
                print(f"{head} | {label:26s} {why}")
                continue
            err, ses, iters, t = vals
            mark = "*" if err <= best * (1 + 1e-6) else " "
            print(f"{head} | {label:26s} {err:12.7g}{mark} {ses:10.5g} {fstar:>8s} {iters:5d} {t:7.2f}")
        print(f"{'':30s} | {'relnav on SE-Sync twin':26s} {'-':>13s} {se_sync_objective(g, tw.values):10.5g} "
              f"{fstar:>8s} {tw.iterations:5d} {t_tw:7.2f}")
        rows.append((name, results))
    print("* = lowest GTSAM error of the three (within 1e-6 relative). 'SE-Sync twin': the graph with "
          "SE-Sync's isotropic weights (backend.offline.se_sync_twin), whose optimum is SE-Sync's f*.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

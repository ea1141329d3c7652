"""Offline pose-graph benchmark: relnav's optimiser beside plain GTSAM LM, same run, same graphs.

    python -m tools.bench.posegraph [--data DIR] [--sets a,b,...]

For each data set: plain Levenberg-Marquardt from the file's initial guess; plain LM from GTSAM's
own initialisation run directly on the graph (InitializePose3 in 3D, LAGO in 2D; "fails" when GTSAM
throws); relnav (``backend.offline.optimize_graph``: the same initialisation with the isotropic
fallback, then LM). Errors are GTSAM's objective 0.5 sum ||r||^2; "SE-Sync" is SE-Sync's objective
at the same solution, beside its certified optimum f* (README of the data directory; meaningful for
comparison where the edges are isotropic). Times exclude file parsing (shared by all three).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gtsam

from backend.g2o import read_g2o, to_gtsam
from backend.offline import add_anchor, edges_isotropic, lm_params, optimize_graph, run_lm, se_sync_objective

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
    args = ap.parse_args(argv)
    rows = []
    print(f"{'set':15s} {'dim':>3s} {'poses':>6s} {'iso':>3s} | {'method':22s} {'GTSAM err':>13s} {'SE-Sync':>10s} "
          f"{'f*':>8s} {'iters':>5s} {'time s':>7s}")
    for name in args.sets.split(","):
        path = args.data / f"{name}.g2o"
        if not path.exists():
            print(f"{name}: not present, skipped")
            continue
        g = read_g2o(path)
        iso = "yes" if edges_isotropic(g) else "no"
        fstar = f"{F_STAR[name]:.4g}" if name in F_STAR else "-"
        results = []
        for label, init in (("LM from file guess", "file"), ("LM from " + ("chordal" if g.dim == 3 else "LAGO"), "gtsam")):
            res, why = plain_lm(g, init)
            if res is None:
                results.append((label, None, why))
            else:
                out, err, iters, t = res
                results.append((label, (err, se_sync_objective(g, out), iters, t), ""))
        r = optimize_graph(g)
        results.append((f"relnav ({r.init_method})", (r.error_final, se_sync_objective(g, r.values), r.iterations, r.time_s), ""))
        best = min(x[1][0] for x in results if x[1] is not None)
        for k, (label, vals, why) in enumerate(results):
            head = f"{name:15s} {g.dim:3d} {len(g.poses):6d} {iso:>3s}" if k == 0 else " " * 30
            if vals is None:
                print(f"{head} | {label:22s} {why}")
                continue
            err, ses, iters, t = vals
            mark = "*" if err <= best * (1 + 1e-6) else " "
            print(f"{head} | {label:22s} {err:12.7g}{mark} {ses:10.5g} {fstar:>8s} {iters:5d} {t:7.2f}")
        rows.append((name, results))
    print("* = lowest GTSAM error of the three (within 1e-6 relative).")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""``relnav optimize IN [--out OUT] [--robust huber|cauchy|none] [--gnc]``: offline optimisation of a
saved map directory or any g2o file (2D or 3D). Prints the errors, iterations and time, and writes
the optimised graph as g2o (never over the input; written to a temporary file, then renamed)."""

from __future__ import annotations

import sys
from pathlib import Path


def add_arguments(parser) -> None:
    parser.add_argument("input", metavar="IN", help="a map directory (with graph.g2o) or a .g2o file")
    parser.add_argument("--out", metavar="OUT", help="output .g2o (default: IN_optimized.g2o in the current "
                        "directory; for a map directory, graph_optimized.g2o inside it)")
    parser.add_argument("--robust", choices=["huber", "cauchy", "none"], default="none",
                        help="robust kernel on every edge (default: none)")
    parser.add_argument("--gnc", action="store_true", help="graduated non-convexity (GTSAM GncLMOptimizer, TLS)")
    parser.add_argument("--init", choices=["auto", "file"], default="auto",
                        help="auto: chordal (3D) / LAGO (2D) initialisation; file: the file's own vertices")
    parser.add_argument("--max-iterations", type=int, default=100)
    parser.add_argument("--sesync-weights", action="store_true",
                        help="optimise SE-Sync's objective instead (isotropic edge weights; the edges written keep theirs)")


def default_output(inp: Path) -> Path:
    if inp.is_dir():
        return inp / "graph_optimized.g2o"
    return Path.cwd() / f"{inp.stem}_optimized.g2o"


def main(args) -> int:
    from backend.g2o import G2oError, write_g2o
    from backend.offline import load_input, optimize_graph, optimized_g2o, se_sync_objective

    inp = Path(args.input)
    out = Path(args.out) if args.out else default_output(inp)
    try:
        g = load_input(inp)
    except G2oError as e:
        print(f"relnav optimize: error: {e}", file=sys.stderr)
        return 2
    src = Path(g.source).resolve()
    if out.resolve() == src:
        print(f"relnav optimize: error: refusing to overwrite the input {src}", file=sys.stderr)
        return 2
    print(f"{g.source}: {'3D' if g.dim == 3 else '2D'}, {len(g.poses)} poses, {len(g.edges)} edges")
    if args.sesync_weights:
        from backend.offline import se_sync_twin

        r = optimize_graph(se_sync_twin(g), robust=args.robust, gnc=args.gnc, max_iterations=args.max_iterations,
                           init=args.init)
        print("note: optimising SE-Sync's objective (errors below are of the re-weighted graph)")
    else:
        r = optimize_graph(g, robust=args.robust, gnc=args.gnc, max_iterations=args.max_iterations, init=args.init)
    for n in r.notes:
        print(f"note: {n}")
    print(f"initial error (file's guess)  {r.error_file_guess:.10g}")
    print(f"after {r.init_method:<19s}   {r.error_initialized:.10g}   ({r.time_init_s:.3f} s)")
    its = "GNC" if r.iterations < 0 else f"{r.iterations} iterations"
    print(f"final error                   {r.error_final:.10g}   ({its}, {r.time_lm_s:.3f} s)")
    print(f"SE-Sync objective             {se_sync_objective(g, r.values):.10g}")
    print(f"total time                    {r.time_s:.3f} s")
    try:
        write_g2o(out, optimized_g2o(g, r))
    except OSError as e:
        print(f"relnav optimize: error: cannot write {out}: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0

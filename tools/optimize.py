"""``relnav optimize IN [--out OUT] [--robust huber|cauchy|none] [--gnc] [--certify]``: offline
optimisation of a saved map directory or any g2o file (2D or 3D). Prints the errors, iterations and
time, writes the optimised graph as g2o (never over the input; written to a temporary file, then
renamed) and beside it a JSON summary (``OUT`` with the suffix ``.json``). ``--certify`` adds SE-Sync's
check of global optimality (see ``backend/certify.py``: what is certified is the optimum of SE-Sync's
isotropic objective). Bad input (unreadable file, disconnected graph, information that is not
positive definite, absurd coordinates) is one line on stderr and exit code 2.

Only numpy and gtsam are imported, and scipy with ``--certify`` (``python -X importtime -m tools.cli optimize
...``)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

# One BLAS thread (unless the environment says otherwise), set before numpy loads: GTSAM is
# single-threaded, numpy's work here is small, and OpenBLAS's thread pool only costs (on a loaded
# 2-core machine a 375 x 375 solve took 150 ms of CPU with two threads, 4 ms with one).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

#: ``relnav`` ends this command's process without the interpreter's teardown (see
#: ``tools.cli._exit_now``): its outputs are written and closed when :func:`main` returns, and
#: unloading gtsam and numpy would cost ~60 ms of CPU (a fifth of the process on a small graph).
EXIT_WITHOUT_TEARDOWN = True


def add_arguments(parser) -> None:
    parser.add_argument("input", metavar="IN", help="a map directory (with graph.g2o) or a .g2o file")
    parser.add_argument("--out", metavar="OUT", help="output .g2o (default: IN_optimized.g2o in the current "
                        "directory; for a map directory, graph_optimized.g2o inside it); the JSON summary goes "
                        "to OUT with the suffix .json")
    parser.add_argument("--robust", choices=["huber", "cauchy", "none"], default="none",
                        help="robust kernel on every edge (default: none)")
    parser.add_argument("--gnc", action="store_true", help="graduated non-convexity (GTSAM GncLMOptimizer, TLS)")
    parser.add_argument("--init", choices=["auto", "file"], default="auto",
                        help="auto: SE-Sync's chordal initialisation; file: the file's own vertices")
    parser.add_argument("--max-iterations", type=int, default=100)
    parser.add_argument("--certify", action="store_true",
                        help="check global optimality (SE-Sync certificate of the isotropic objective) and "
                             "escape a local minimum when it is not certified")
    parser.add_argument("--no-escape", action="store_true", help="with --certify: only check, do not escape")
    parser.add_argument("--sesync-weights", action="store_true",
                        help="optimise SE-Sync's objective instead (isotropic edge weights; the edges written keep theirs)")


def default_output(inp: Path) -> Path:
    if inp.is_dir():
        return inp / "graph_optimized.g2o"
    return Path.cwd() / f"{inp.stem}_optimized.g2o"


def _error(msg: str) -> int:
    print(f"relnav optimize: error: {msg}", file=sys.stderr)
    return 2


def main(args) -> int:
    from backend.g2o import G2oError, atomic_write_text, write_g2o
    from backend.offline import load_input, optimize_graph, optimized_g2o, summary_json

    inp = Path(args.input)
    out = Path(args.out) if args.out else default_output(inp)
    try:
        g = load_input(inp)
    except G2oError as e:
        return _error(str(e))
    src = Path(g.source).resolve()
    if out.resolve() == src or out.with_suffix(".json").resolve() == src:
        return _error(f"refusing to overwrite the input {src}")
    print(f"{g.source}: {'3D' if g.dim == 3 else '2D'}, {len(g.poses)} poses, {g.edge_count} edges")
    kw = dict(robust=args.robust, gnc=args.gnc, max_iterations=args.max_iterations, init=args.init,
              certify=args.certify, escape=not args.no_escape)
    try:
        if args.sesync_weights:
            from backend.offline import se_sync_twin

            r = optimize_graph(se_sync_twin(g), **kw)
            print("note: optimising SE-Sync's objective (errors below are of the re-weighted graph)")
        else:
            r = optimize_graph(g, **kw)
    except G2oError as e:
        return _error(str(e))
    for n in r.notes:
        print(f"note: {n}")
    print(f"initial error (file's guess)  {r.error_file_guess:.10g}")
    print(f"after {r.init_method:<19s}   {r.error_initialized:.10g}   ({r.time_init_s:.3f} s)")
    its = "GNC" if r.iterations < 0 else f"{r.iterations} {r.optimizer} iterations"
    print(f"final error                   {r.error_final:.10g}   ({its}, {r.time_lm_s:.3f} s)")
    print(f"SE-Sync objective             {r.sesync_objective:.10g}")
    print(f"total time                    {r.time_s:.3f} s")
    c = r.certificate
    if c is not None:
        if c["certified"]:
            print(f"certified globally optimal    SE-Sync optimum f* = {c['sesync_optimum']:.10g}, duality gap "
                  f"{c['duality_gap']:.3g}, suboptimality bound {c['suboptimality_bound']:.3g} "
                  f"({r.time_certificate_s:.3f} s)")
        else:
            print(f"NOT certified                 SE-Sync critical point {c['sesync_optimum']:.10g} is at most "
                  f"{c['suboptimality_bound']:.6g} above the global optimum (lambda_min {c['lambda_min']:.3g} < "
                  f"-{c['tolerance']:.3g}; {r.time_certificate_s:.3f} s)")
        print(f"  the result is within {c['max_rotation_deviation_deg']:.3g} deg / {c['max_translation_deviation']:.3g} "
              "of that SE-Sync optimum (GTSAM's objective is its anisotropic re-weighting)")
    try:
        # Never a half file (temp file + rename); no fsync: the outputs are made again from the input.
        write_g2o(out, optimized_g2o(g, r), fsync=False)
        atomic_write_text(out.with_suffix(".json"), summary_json(r) + "\n", fsync=False)
    except OSError as e:
        return _error(f"cannot write {out}: {e}")
    print(f"wrote {out} and {out.with_suffix('.json').name}")
    return 0

"""``relnav run INPUT --out DIR``: the front end (and the back end) over a recording, with outputs.

``INPUT``: a directory with a rosbag2 bag (IMU, sonar, colour + depth images) and a
``vehicle.toml``, e.g. one written by ``relnav simulate``; ``truth.csv`` is optional.

``--vo real`` (default): the keyframe VO on the images, inline and deterministic (each result
reaches the filter ``vo_delay_s`` after its image), and the back end (GTSAM pose graph, synchronous
optimiser; ``--place-recognition`` searches keyframes for loop closures) on every edge and
keyframe, in one process. ``--no-backend`` runs the front end only. ``--vo synthetic`` draws the VO
results from the truth instead (images unused; no back end).

Writes into DIR:
- ``states.npz``: ``t`` (T,) filter output times (every IMU sample, s), ``node`` (T,) the node each
  state is in, ``p_NB`` (T, 3) m, ``q_NB_xyzw`` (T, 4), ``v_B`` (T, 3) m/s, ``b_g`` (T, 3) rad/s,
  ``b_a`` (T, 2) m/s^2, ``P`` (T, n, n) error-state covariance (n = 14, or 20 with extrinsics),
  ``node_id`` (K,) and ``node_t`` (K,) each node's keyframe image time (node 0: the filter start);
- ``edges.csv``: ``from,to,t,x,y,z,yaw,c00..c33`` (one row per new node, 4x4 covariance row-major);
- ``global.tum``: ``t x y z qx qy qz qw`` dead-reckoned body pose in W (NED; node 0 at the true start
  pose when there is truth, else at the origin with yaw 0);
- ``config.toml``: the effective configuration;
- with the back end: ``map/`` (``backend.store.save_map``: odometry + accepted loop closures,
  optimised, with the keyframes) and ``optimized.tum`` (node poses after optimisation, at each
  node's image time);
- ``report.md``; with truth also ``metrics.json`` and the figures ``fig5..fig8*.png`` (the paper's
  Figs 5-8) linked from the report. Without truth the report has no accuracy numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", metavar="INPUT",
                        help="a recording directory (bag + vehicle.toml), e.g. from `relnav simulate`")
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory (created)")
    parser.add_argument("--vo", default="real", choices=["real", "synthetic"],
                        help="VO source: 'real' runs the keyframe VO on the images (default); "
                             "'synthetic' draws VO results from the truth")
    parser.add_argument("--config", metavar="FILE",
                        help="TOML with [filter], [vo], [synthetic_vo] sections and vo_delay_s")
    parser.add_argument("--seed", type=int, default=0, metavar="N", help="seed of the synthetic VO noise")
    parser.add_argument("--no-backend", action="store_true", help="front end only (no pose graph, no map/)")
    parser.add_argument("--place-recognition", action="store_true",
                        help="back end searches keyframes for loop closures (~0.2 s per keyframe)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def write_outputs(out_dir: Path, out, cfg, truth, title: str = "relnav run") -> dict | None:
    """Write every output file of a run (see the module docstring); returns the metrics (or None
    without truth)."""
    import numpy as np

    from shared.bag import write_tum
    from shared.config import dump
    from shared.geometry import quat_from_rot
    from frontend.pipeline import node_poses, optimized_graph

    out_dir.mkdir(parents=True, exist_ok=True)
    extrinsics = {}
    if cfg.filter.use_extrinsics:  # the camera-extrinsics states, when the filter estimates them
        extrinsics = dict(q_BC_xyzw=out.x[:, 15:19], p_BC=out.x[:, 19:22])
    np.savez_compressed(out_dir / "states.npz", t=out.t, node=out.node, p_NB=out.x[:, 0:3],
                        q_NB_xyzw=out.x[:, 3:7], v_B=out.x[:, 7:10], b_g=out.x[:, 10:13],
                        b_a=out.x[:, 13:15], P=out.P, node_id=out.node_id, node_t=out.node_t, **extrinsics)
    with open(out_dir / "edges.csv", "w") as f:
        f.write("from,to,t,x,y,z,yaw," + ",".join(f"c{i}{j}" for i in range(4) for j in range(4)) + "\n")
        for e in out.edges:
            f.write(",".join([str(e.from_node), str(e.to_node), f"{e.t:.9f}"]
                             + [f"{v:.12g}" for v in (*e.translation, e.yaw, *e.covariance)]) + "\n")
    T, _, _ = out.global_poses()
    write_tum(out_dir / "global.tum", out.t, T[:, :3, 3], np.array([quat_from_rot(R) for R in T[:, :3, :3]]))
    dump(cfg, out_dir / "config.toml")
    optimized = None
    pg = optimized_graph(out.backend)
    if pg is not None:
        from backend.store import save_map

        be = out.backend
        save_map(out_dir / "map", pg, be.keyframes,
                 extra={"loop_closures": len(be.in_graph), "T_WN0": np.asarray(out.T_WN0).tolist()})
        nodes, T_WN = node_poses(pg, out.T_WN0)
        t_of = dict(zip(out.node_id.tolist(), out.node_t.tolist()))
        keep = [i for i, n in enumerate(nodes) if int(n) in t_of]
        nodes, T_WN = nodes[keep], T_WN[keep]
        write_tum(out_dir / "optimized.tum", [t_of[int(n)] for n in nodes], T_WN[:, :3, 3],
                  np.array([quat_from_rot(R) for R in T_WN[:, :3, :3]]).reshape(-1, 4))
        optimized = (nodes, T_WN)
    from tools.evaluate import metrics, plots, report_md, summary_md

    if truth is None or truth["t"].size == 0:
        (out_dir / "report.md").write_text(summary_md(out, title))
        return None
    m = metrics(out, truth, optimized=optimized)
    if pg is not None:
        m["backend"] = {"loop_closures_accepted": len(out.backend.in_graph),
                        "loop_closure_candidates": len(out.backend.loops.candidates),
                        "errors": list(out.backend.errors)}
    (out_dir / "metrics.json").write_text(json.dumps(m, indent=2))
    figs = plots(out, truth, out_dir, optimized)
    (out_dir / "report.md").write_text(report_md(m, figs, title))
    return m


def main(args: argparse.Namespace) -> int:
    from shared.bag import BagError
    from shared.config import ConfigError, load
    from frontend.pipeline import RunConfig, run_recording
    from tools.evaluate import table_i_md

    backend = not getattr(args, "no_backend", False) and args.vo == "real"
    t_wall = time.perf_counter()
    try:
        cfg = load(args.config, RunConfig) if args.config else RunConfig()
        out, truth, _ = run_recording(args.input, cfg, seed=args.seed, vo=args.vo, progress=not args.quiet,
                                      backend=backend, place_recognition=getattr(args, "place_recognition", False))
        m = write_outputs(Path(args.out), out, out.config or cfg, truth)
    except (ConfigError, BagError, ValueError, OSError) as e:
        print(f"relnav run: error: {e}", file=sys.stderr)
        return 2
    wall = time.perf_counter() - t_wall
    dur = out.t[-1] - out.t[0]
    print(f"{dur:.1f} s of flight in {wall:.1f} s ({dur / max(wall, 1e-9):.1f}x real time), VO {out.vo}, "
          f"{len(out.edges)} new nodes -> {args.out}")
    if out.vo_stats:
        vs = out.vo_stats
        fails = ", ".join(f"{k}={v}" for k, v in vs["failures"].items()) or "none"
        print(f"VO: {vs['frames']} frames, {vs['estimates']} estimates, {vs['accepted']} applied, "
              f"{vs['keyframes']} keyframes; no estimate: {fails}")
    if m is not None:
        print("\n".join(table_i_md(m)))
        for name, tr in m["trajectory"].items():
            print(f"{name}: ATE RMSE {tr['ate_m']['rmse']:.3f} m" + (
                f", RPE RMSE {tr['rpe_m']['rmse']:.3f} m per {tr['rpe_delta_m']:.2f} m" if tr["rpe_m"] else ""))
    else:
        print("no truth.csv: no accuracy numbers")
    print(f"report: {(Path(args.out) / 'report.md').resolve()}")
    return 0

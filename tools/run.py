"""``relnav run INPUT --out DIR --vo synthetic``: the front end over a recording, with outputs.

Writes into DIR: ``states.npz`` (t, node, p_NB, q_NB_xyzw, v_B, b_g, b_a, P; node_id, node_t),
``edges.csv``, ``global.tum``, ``config.toml`` (the effective configuration) and, when the
recording has truth, ``metrics.json`` and ``report.md``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", metavar="INPUT", help="a directory written by `relnav simulate`")
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory (created)")
    parser.add_argument("--vo", default="synthetic", choices=["synthetic"],
                        help="VO source: 'synthetic' draws VO results from the truth (default)")
    parser.add_argument("--config", metavar="FILE", help="front-end TOML ([filter], [synthetic_vo])")
    parser.add_argument("--seed", type=int, default=0, metavar="N", help="seed of the synthetic VO noise")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def write_outputs(out_dir: Path, out, cfg, truth) -> dict | None:
    import numpy as np

    from shared.bag import write_tum
    from shared.config import dump
    from shared.geometry import quat_from_rot

    out_dir.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out_dir / "states.npz", t=out.t, node=out.node, p_NB=out.x[:, 0:3],
                        q_NB_xyzw=out.x[:, 3:7], v_B=out.x[:, 7:10], b_g=out.x[:, 10:13],
                        b_a=out.x[:, 13:15], P=out.P, node_id=out.node_id, node_t=out.node_t)
    with open(out_dir / "edges.csv", "w") as f:
        f.write("from,to,t,x,y,z,yaw," + ",".join(f"c{i}{j}" for i in range(4) for j in range(4)) + "\n")
        for e in out.edges:
            f.write(",".join([str(e.from_node), str(e.to_node), f"{e.t:.9f}"]
                             + [f"{v:.12g}" for v in (*e.translation, e.yaw, *e.covariance)]) + "\n")
    T, _, _ = out.global_poses()
    write_tum(out_dir / "global.tum", out.t, T[:, :3, 3], np.array([quat_from_rot(R) for R in T[:, :3, :3]]))
    dump(cfg, out_dir / "config.toml")
    if truth is None or truth["t"].size == 0:
        return None
    from tools.evaluate import metrics, report_md

    m = metrics(out, truth)
    (out_dir / "metrics.json").write_text(json.dumps(m, indent=2))
    (out_dir / "report.md").write_text(report_md(m))
    return m


def main(args: argparse.Namespace) -> int:
    from shared.bag import BagError
    from shared.config import ConfigError, load
    from frontend.config import FrontendConfig
    from frontend.pipeline import run_recording

    try:
        cfg = load(args.config, FrontendConfig) if args.config else FrontendConfig()
        out, truth, _ = run_recording(args.input, cfg, seed=args.seed, vo=args.vo, progress=not args.quiet)
    except (ConfigError, BagError, ValueError) as e:
        print(f"relnav run: error: {e}", file=sys.stderr)
        return 2
    m = write_outputs(Path(args.out), out, out.config or cfg, truth)
    print(f"{out.t[-1] - out.t[0]:.1f} s, {len(out.edges)} new nodes -> {args.out}")
    if m is not None:
        from tools.evaluate import report_md

        print(report_md(m))
    return 0

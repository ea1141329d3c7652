"""The files of a run (``relnav run``, ``relnav fly``): their formats in one place.

- ``states.npz``: ``t`` (T,) filter output times (every IMU sample, s), ``node`` (T,) the node each
  state is in, ``p_NB`` (T, 3) m, ``q_NB_xyzw`` (T, 4), ``v_B`` (T, 3) m/s, ``b_g`` (T, 3) rad/s,
  ``b_a`` (T, 2) m/s^2, ``P`` (T, n, n) error-state covariance (n = 14, or 20 with extrinsics, which
  add ``q_BC_xyzw`` (T, 4) and ``p_BC`` (T, 3)), ``node_id`` (K,) and ``node_t`` (K,) each node's
  keyframe image time (node 0: the filter start);
- ``edges.csv``: ``from,to,t,x,y,z,yaw,c00..c33`` (one row per new node, 4x4 covariance row-major);
- ``global.tum``: ``t x y z qx qy qz qw`` dead-reckoned body pose in W (NED);
- ``config.toml``: the effective configuration;
- with the back end: ``map/`` (:func:`backend.store.save_map`) and ``optimized.tum`` (node poses after
  optimisation, at each node's image time); ``nodes.csv``: ``node,t,x,y,z,yaw,c00..c33``, each node's
  optimised pose in W (m, rad) and the back end's marginal covariance over ``[x, y, z, yaw]`` in W
  (row-major; from GTSAM's Pose3 marginal, translation tangent rotated out of the node frame, roll and
  pitch dropped: :meth:`backend.service.BackEnd.node_marginals`);
- ``report.md``; with truth also ``metrics.json`` and the figures ``fig5..fig8*.png``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from frontend.mekf.state import XBA, XBG, XP, XPC, XQ, XQC, XV

__all__ = ["write_states", "write_edges_csv", "write_nodes_csv", "write_outputs"]


def write_states(path: Path, out, extrinsics: bool) -> None:
    """``states.npz`` of a :class:`tools.replay.RunOutput` (see the module docstring)."""
    x = out.x
    ext = dict(q_BC_xyzw=x[:, XQC], p_BC=x[:, XPC]) if extrinsics else {}
    np.savez_compressed(path, t=out.t, node=out.node, p_NB=x[:, XP], q_NB_xyzw=x[:, XQ], v_B=x[:, XV],
                        b_g=x[:, XBG], b_a=x[:, XBA], P=out.P, node_id=out.node_id, node_t=out.node_t, **ext)


def write_edges_csv(path: Path, edges) -> None:
    """``edges.csv``: ``from,to,t,x,y,z,yaw,c00..c33``."""
    with open(path, "w") as f:
        f.write("from,to,t,x,y,z,yaw," + ",".join(f"c{i}{j}" for i in range(4) for j in range(4)) + "\n")
        for e in edges:
            f.write(",".join([str(e.from_node), str(e.to_node), f"{e.t:.9f}"]
                             + [f"{v:.12g}" for v in (*e.translation, e.yaw, *e.covariance)]) + "\n")


def write_nodes_csv(path: Path, be, pg, T_WN0, t_of: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``nodes.csv`` (see the module docstring) from the back end's batch map ``pg``, placed in W by
    node 0's pose ``T_WN0`` (gravity-aligned: ``p_W = R_WN0 p + t_WN0``, ``yaw_W = yaw_WN0 + yaw``,
    ``C_W = M C M^T``, ``M = blkdiag(R_WN0, 1)``); nodes without an image time in ``t_of`` are left
    out. Returns ``(nodes (K,), pose4_W (K, 4), C_W (K, 4, 4))``."""
    nodes, P, C = be.node_marginals(pg)
    T0 = np.asarray(T_WN0, float)
    keep = np.array([int(n) in t_of for n in nodes], bool)
    nodes, P, C = nodes[keep], P[keep], C[keep]
    M = np.eye(4)
    M[:3, :3] = T0[:3, :3]
    P_W = np.column_stack([P[:, :3] @ T0[:3, :3].T + T0[:3, 3], P[:, 3] + np.arctan2(T0[1, 0], T0[0, 0])])
    P_W[:, 3] = (P_W[:, 3] + np.pi) % (2 * np.pi) - np.pi
    C_W = np.einsum("ij,kjl,ml->kim", M, C, M)
    with open(path, "w") as f:
        f.write("node,t,x,y,z,yaw," + ",".join(f"c{i}{j}" for i in range(4) for j in range(4)) + "\n")
        for n, p, c in zip(nodes, P_W, C_W):
            f.write(",".join([str(int(n)), f"{t_of[int(n)]:.9f}"] + [f"{v:.12g}" for v in (*p, *c.ravel())]) + "\n")
    return nodes, P_W, C_W


def write_outputs(out_dir: Path, out, cfg, truth, title: str = "relnav run") -> dict | None:
    """Write every output file of a run (see the module docstring); returns the metrics (or None
    without truth)."""
    from shared.bag import write_tum
    from shared.config import dump
    from shared.geometry import quat_from_rot
    from tools.replay import node_poses

    out_dir.mkdir(parents=True, exist_ok=True)
    write_states(out_dir / "states.npz", out, cfg.filter.use_extrinsics)
    write_edges_csv(out_dir / "edges.csv", out.edges)
    T, _, _ = out.global_poses()
    write_tum(out_dir / "global.tum", out.t, T[:, :3, 3], np.array([quat_from_rot(R) for R in T[:, :3, :3]]))
    dump(cfg, out_dir / "config.toml")
    optimized = None
    be = out.backend
    pg = be.batch_graph() if be is not None else None
    if pg is not None:
        from backend.store import save_map

        save_map(out_dir / "map", pg, be.keyframes,
                 extra={"loop_closures": len(be.in_graph), "T_WN0": np.asarray(out.T_WN0).tolist()})
        nodes, T_WN = node_poses(pg, out.T_WN0)
        t_of = dict(zip(out.node_id.tolist(), out.node_t.tolist()))
        keep = [i for i, n in enumerate(nodes) if int(n) in t_of]
        nodes, T_WN = nodes[keep], T_WN[keep]
        write_tum(out_dir / "optimized.tum", [t_of[int(n)] for n in nodes], T_WN[:, :3, 3],
                  np.array([quat_from_rot(R) for R in T_WN[:, :3, :3]]).reshape(-1, 4))
        optimized = (nodes, T_WN)
        node_cov = write_nodes_csv(out_dir / "nodes.csv", be, pg, out.T_WN0, t_of)
    from tools.evaluate import metrics, plots, report_md, summary_md

    if truth is None or truth["t"].size == 0:
        (out_dir / "report.md").write_text(summary_md(out, title))
        return None
    m = metrics(out, truth, optimized=optimized, node_cov=node_cov if pg is not None else None)
    if pg is not None:
        m["backend"] = {"loop_closures_accepted": len(be.in_graph),
                        "loop_closure_candidates": len(be.loops.candidates),
                        "errors": list(be.errors)}
    (out_dir / "metrics.json").write_text(json.dumps(m, indent=2))
    figs = plots(out, truth, out_dir, optimized)
    (out_dir / "report.md").write_text(report_md(m, figs, title))
    return m

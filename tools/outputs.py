"""The files of a run (``relnav run``, ``relnav fly``): their formats in one place.

- ``states.npz``: ``t`` (T,) filter output times (every IMU sample, s), ``node`` (T,) the node each
  state is in, ``p_NB`` (T, 3) m, ``q_NB_xyzw`` (T, 4), ``v_B`` (T, 3) m/s, ``b_g`` (T, 3) rad/s,
  ``b_a`` (T, 2) m/s^2, ``P`` (T, n, n) error-state covariance (n = 14, or 20 with extrinsics, which
  add ``q_BC_xyzw`` (T, 4) and ``p_BC`` (T, 3)), ``b_az`` (T,) m/s^2 the z accelerometer bias and
  ``t_d`` (T,) s the camera-IMU time offset when they are states, ``node_id`` (K,) and ``node_t``
  (K,) each node's keyframe image time (node 0: the filter start);
- ``edges.csv``: ``from,to,t,x,y,z,yaw,c00..c33,x00..x33`` (one row per new node, 4x4 covariance
  row-major, then the 4x4 cross-covariance with the previous edge, ``nan`` where there is none);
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
import os
import shutil
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from frontend.mekf.state import XBA, XBG, XP, XPC, XQ, XQC, XV

__all__ = ["OutputError", "check_out_dir", "staged_out_dir", "write_states", "write_edges_csv",
           "node_marginals_w", "write_nodes_csv", "write_outputs", "write_vo_only_outputs"]


class OutputError(ValueError):
    """An output directory that cannot be used; the message names it and says what to do."""


def check_out_dir(out_dir: Path, force: bool = False) -> None:
    """Before any work: ``out_dir`` must be new, an empty directory, or (``force``) a directory to
    replace; and its parent writable (a probe directory is made and removed there)."""
    out_dir = Path(out_dir)
    try:
        if out_dir.exists() or out_dir.is_symlink():
            if not out_dir.is_dir():
                raise OutputError(f"{out_dir}: exists and is not a directory; give a new directory for --out")
            if any(out_dir.iterdir()) and not force:
                raise OutputError(f"{out_dir}: directory exists and is not empty; nothing was written "
                                  "(give a new directory, or --force to replace it)")
        out_dir.absolute().parent.mkdir(parents=True, exist_ok=True)
        probe = out_dir.absolute().parent / f".{out_dir.name}.probe-{os.getpid()}"
        probe.mkdir()
        probe.rmdir()
    except OSError as e:
        raise OutputError(f"{out_dir}: cannot write there ({e.strerror or e}); give a writable --out") from None


@contextmanager
def staged_out_dir(out_dir: Path, force: bool = False):
    """Yield a fresh staging directory beside ``out_dir``; when the block succeeds the staging
    directory becomes ``out_dir`` (an old one, with ``force``, is moved aside first and removed
    after), so ``out_dir`` never holds a mix of two runs. On an error nothing is left behind."""
    out_dir = Path(out_dir).absolute()
    check_out_dir(out_dir, force)
    staging = out_dir.parent / f".{out_dir.name}.partial-{os.getpid()}"
    old = out_dir.parent / f".{out_dir.name}.old-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    try:
        staging.mkdir()
        yield staging
        if out_dir.exists():
            out_dir.rename(old)
        staging.rename(out_dir)
    except OSError as e:
        if old.exists() and not out_dir.exists():
            old.rename(out_dir)  # put the previous run back
        raise OutputError(f"{out_dir}: writing the outputs failed ({e.strerror or e}); the previous "
                          "contents are unchanged") from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)


def write_states(path: Path, out, extrinsics: bool) -> None:
    """``states.npz`` of a :class:`tools.replay.RunOutput` (see the module docstring)."""
    x = out.x
    ext = dict(q_BC_xyzw=x[:, XQC], p_BC=x[:, XPC]) if extrinsics else {}
    fc = getattr(getattr(out, "config", None), "filter", None)
    if fc is not None:  # relnav's states (shared/MODEL.md Part II): z accelerometer bias, time offset
        from frontend.mekf.state import layout_of

        L = layout_of(fc)
        if x.shape[1] == L.nx:
            if L.baz:
                ext["b_az"] = x[:, L.xbaz]
            if L.td:
                ext["t_d"] = x[:, L.xtd]
    np.savez_compressed(path, t=out.t, node=out.node, p_NB=x[:, XP], q_NB_xyzw=x[:, XQ], v_B=x[:, XV],
                        b_g=x[:, XBG], b_a=x[:, XBA], P=out.P, node_id=out.node_id, node_t=out.node_t, **ext)


def write_edges_csv(path: Path, edges) -> None:
    """``edges.csv``: ``from,to,t,x,y,z,yaw,c00..c33,x00..x33``: the edge, its 4x4 covariance and
    its cross-covariance with the previous edge of the chain, ``E[e e_prev^T]`` (``Edge.cross_covariance``,
    row-major; ``nan`` where there is none: a flight's first edge, the edge after a refused one)."""
    cells = [f"c{i}{j}" for i in range(4) for j in range(4)] + [f"x{i}{j}" for i in range(4) for j in range(4)]
    with open(path, "w") as f:
        f.write("from,to,t,x,y,z,yaw," + ",".join(cells) + "\n")
        for e in edges:
            cross = [f"{v:.12g}" for v in e.cross_covariance] if e.cross_covariance else ["nan"] * 16
            f.write(",".join([str(e.from_node), str(e.to_node), f"{e.t:.9f}"]
                             + [f"{v:.12g}" for v in (*e.translation, e.yaw, *e.covariance)] + cross) + "\n")


def node_marginals_w(be, pg, T_WN0, t_of: dict, edges=()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What ``nodes.csv`` holds: the back end's batch map ``pg``, each part placed in W by its frame
    ``T0`` (:func:`tools.replay.part_frames`: node 0's pose ``T_WN0`` for node 0's part, the front
    end's chain of ``edges`` for a later one; gravity-aligned: ``p_W = R0 p + t0``, ``yaw_W = yaw0 +
    yaw``, ``C_W = M C M^T``, ``M = blkdiag(R0, 1)``; the covariance of a later part is relative to
    its own first node); nodes without an image time in ``t_of`` are left out. Returns
    ``(nodes (K,), pose4_W (K, 4), C_W (K, 4, 4))``."""
    from tools.replay import part_frames

    nodes, P, C = be.node_marginals(pg)
    keep = np.array([int(n) in t_of for n in nodes], bool)
    nodes, P, C = nodes[keep], P[keep], C[keep]
    frames = part_frames(pg, T_WN0, edges)
    T0 = np.array([frames[int(n)] for n in nodes]).reshape(-1, 4, 4)
    M = np.zeros((len(nodes), 4, 4))
    M[:, :3, :3] = T0[:, :3, :3]
    M[:, 3, 3] = 1.0
    P_W = np.column_stack([np.einsum("kij,kj->ki", T0[:, :3, :3], P[:, :3]) + T0[:, :3, 3],
                           P[:, 3] + np.arctan2(T0[:, 1, 0], T0[:, 0, 0])]).reshape(-1, 4)
    P_W[:, 3] = (P_W[:, 3] + np.pi) % (2 * np.pi) - np.pi
    C_W = np.einsum("kij,kjl,kml->kim", M, C, M)
    return nodes, P_W, C_W


def write_nodes_csv(path: Path, be, pg, T_WN0, t_of: dict, edges=()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``nodes.csv`` (see the module docstring) of :func:`node_marginals_w`; returns its arrays."""
    nodes, P_W, C_W = node_marginals_w(be, pg, T_WN0, t_of, edges)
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
        nodes, T_WN = node_poses(pg, out.T_WN0, out.edges)
        t_of = dict(zip(out.node_id.tolist(), out.node_t.tolist()))
        keep = [i for i, n in enumerate(nodes) if int(n) in t_of]
        nodes, T_WN = nodes[keep], T_WN[keep]
        write_tum(out_dir / "optimized.tum", [t_of[int(n)] for n in nodes], T_WN[:, :3, 3],
                  np.array([quat_from_rot(R) for R in T_WN[:, :3, :3]]).reshape(-1, 4))
        optimized = (nodes, T_WN)
        node_cov = write_nodes_csv(out_dir / "nodes.csv", be, pg, out.T_WN0, t_of, out.edges)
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


# ---------------------------------------------------------------------------------------------
# VO-only runs (tools/vo_only.py: a recording without IMU)
# ---------------------------------------------------------------------------------------------
def _write_T_tum(path: Path, t, T, header: str) -> None:
    from shared.datasets import write_tum
    from shared.geometry import quat_from_rot

    T = np.asarray(T, float).reshape(-1, 4, 4)
    write_tum(path, t, T[:, :3, 3], np.array([quat_from_rot(R) for R in T[:, :3, :3]]).reshape(-1, 4), header=header)


def _pose_fields(T) -> list[str]:
    from shared.geometry import quat_from_rot

    return [f"{v:.9g}" for v in (*np.asarray(T)[:3, 3], *quat_from_rot(np.asarray(T)[:3, :3]))]


def write_vo_only_outputs(out_dir: Path, out, metrics: dict | None, report: str) -> None:
    """The files of a VO-only run (:class:`tools.vo_only.VoOnlyOutput`) into ``out_dir``:

    - ``keyframes_vo.tum`` / ``keyframes_optimized.tum``: ``t x y z qx qy qz qw`` keyframe camera
      poses T_WC before (chained VO) and after optimisation; W = the first keyframe's camera (OpenCV
      optical axes), which is the identity;
    - ``trajectory_vo.tum`` / ``trajectory_optimized.tum``: every frame (each frame's VO pose in its
      keyframe, re-anchored at the keyframe's optimised pose);
    - ``vo.csv``: the VO per frame (:func:`tools.vo.write_vo_csv`);
    - ``edges6.csv``: the graph's edges ``kind, from, to, source, x, y, z, qx, qy, qz, qw`` (T_CiCj) and
      ``c00 .. c55`` (6x6 covariance, ``[omega, v]``, right perturbation, row-major): odometry and
      the accepted loop closures;
    - ``loop_closures.csv``: every candidate ``id, from, to, sources, status, d2, bow``, the VO's
      measurement (empty if none) and, with truth, ``err_trans_m, err_rot_deg, nees``;
    - ``map/``: :func:`backend.graph6.save_map6` (``relnav view DIR`` shows it);
    - ``config.toml``, ``report.md`` and with truth ``metrics.json``."""
    import json

    from backend.graph6 import save_map6
    from frontend.frontend import keyframe_message
    from shared.config import VehicleConfig, dump
    from tools.vo import write_vo_csv
    import msgspec

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    hdr = "t x y z qx qy qz qw: camera pose T_WC (OpenCV optical axes), W = the first keyframe's camera"
    for opt, name in ((False, "vo"), (True, "optimized")):
        _write_T_tum(out_dir / f"keyframes_{name}.tum", *out.keyframe_poses(opt), header=f"keyframes, {name}: {hdr}")
        _write_T_tum(out_dir / f"trajectory_{name}.tum", *out.frame_poses(opt), header=f"every frame, {name}: {hdr}")
    write_vo_csv(out_dir / "vo.csv", out.records)
    cov_cols = [f"c{i}{j}" for i in range(6) for j in range(6)]
    with open(out_dir / "edges6.csv", "w") as f:
        f.write(",".join(["kind", "from", "to", "source", "x", "y", "z", "qx", "qy", "qz", "qw"] + cov_cols) + "\n")
        edge_of = {n.node: n.edge for n in out.nodes}
        for r in out.graph.records:
            if r is None or r.kind == "image":
                continue
            src = edge_of.get(r.j, "") if r.kind == "odometry" else r.source
            f.write(",".join([r.kind, str(r.i), str(r.j), src] + _pose_fields(r.T)
                             + [f"{v:.9g}" for v in np.asarray(r.cov).ravel()]) + "\n")
    errs = {d["id"]: d for d in (metrics or {}).get("loop_closure_errors", [])}
    with open(out_dir / "loop_closures.csv", "w") as f:
        f.write("id,from,to,sources,status,d2,bow,x,y,z,qx,qy,qz,qw,err_trans_m,err_rot_deg,nees\n")
        for r in out.loops:
            pose = _pose_fields(r.T) if r.T is not None else [""] * 7
            e = errs.get(r.lc_id, {})
            f.write(",".join([str(r.lc_id), str(r.i), str(r.j), "+".join(r.sources), r.status, f"{r.d2:.6g}",
                              f"{r.bow:.4f}"] + pose + [f"{e[k]:.6g}" if k in e else ""
                                                         for k in ("err_trans_m", "err_rot_deg", "nees")]) + "\n")
    cam = msgspec.structs.replace(out.camera, p_BC=[0.0, 0.0, 0.0], q_BC_xyzw=[0.0, 0.0, 0.0, 1.0])
    vehicle = VehicleConfig(camera=cam)  # body = camera: T_BC = identity, roll = pitch = 0
    kfs = {}
    for n in out.nodes:
        import dataclasses

        kf = dataclasses.replace(n.vo_kf, rgb=n.rgbd.color_array(), depth_m=n.rgbd.depth_m())
        kfs[n.node] = keyframe_message(n.node, kf, 0.0, 0.0, vehicle, images=True)
    acc = sum(r.kind == "loop_closure" for r in out.graph.records if r is not None)
    save_map6(out_dir / "map", out.graph, kfs,
              extra={"camera": {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy, "width": cam.width,
                                "height": cam.height, "distortion": list(cam.distortion)},
                     "loop_closures": acc, "source": str(out.path)})
    dump(out.config, out_dir / "config.toml")
    (out_dir / "report.md").write_text(report)
    if metrics is not None:
        from tools.vo_only import counts

        (out_dir / "metrics.json").write_text(json.dumps({**metrics, "counts": counts(out), "timing": out.timing},
                                                         indent=2, default=float))

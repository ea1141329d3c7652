"""Accuracy and consistency of a filter run against the truth (``relnav run`` with truth).

Errors, all at the filter's real-time outputs (every IMU sample), in the paper's Table I layout:
relative position f/r/d (node frame N: forward, right, down), quaternion x/y/z/w (sign-aligned
component differences of q_NB), roll/pitch/yaw, body velocity u/v/w, chained global position
north/east/down (W NED; node 0 placed at the true start pose). NEES per block (position,
attitude, velocity, gyro bias, accel bias x/y, global position) with the 95% two-sided
chi-square bounds for the number of samples averaged at one time.

The true node frames are those of :func:`tools.synthetic.vo.node_frames`: node 0 at the
filter start (``out.T_WN0``), node j the true body pose at its keyframe's image time with roll
and pitch removed. ATE / RPE of the dead-reckoned global trajectory and of the optimised node
poses are computed with evo (no alignment: the start pose is known). :func:`plots` draws the
paper's Figs 5-8 (matplotlib, Agg).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.stats import chi2

from shared.geometry import euler_zyx_from_rot, quat_from_rot, quat_to_rot, so3_log
from shared.pose4 import wrap
from frontend.mekf.state import EBA, EBG, EP, EPC, ETH, ETHC, EV, XBA, XBG, XP, XPC, XQ, XQC, XV, layout_of
from shared.geometry import quat_to_rot_batch
from tools.replay import RunOutput, interp_poses
from tools.synthetic.vo import node_frames, relative_truth

__all__ = ["PAPER_TABLE_I", "TABLE_I_ROWS", "true_node_frames", "truth_at_outputs", "errors", "nees_series",
           "trajectory_errors", "metrics", "node_nees", "report_md", "plots"]

#: Leishman & McLain, Table I (manual flight, RMS).
PAPER_TABLE_I = {
    "relative position f/r/d (m)": [0.044, 0.048, 0.029],
    "quaternion x/y/z/w": [0.008, 0.010, 0.051, 0.017],
    "body velocity u/v/w (m/s)": [0.086, 0.147, 0.057],
    "global position n/e/d (m)": [0.548, 0.325, 0.061],
}
DOF = {"position": 3, "attitude": 3, "velocity": 3, "gyro bias": 3, "accel bias": 2, "global position": 3}  # nees_series without `out`; dof_of(out) for a run


def dof_of(out: RunOutput) -> dict[str, int]:
    """The NEES blocks of a run and their degrees of freedom: shared/MODEL.md's blocks (accel bias
    3 with the z bias state, else 2), the time offset and the extrinsics when they are states, and
    the chained global position."""
    fc = out.config.filter
    d = {"position": 3, "attitude": 3, "velocity": 3, "gyro bias": 3,
         "accel bias": 3 if fc.accel_bias_z and out.P_relnav is not None else 2}
    if fc.estimate_time_offset and out.P_relnav is not None:
        d["time offset"] = 1
    if fc.use_extrinsics:
        d["extrinsic rotation"] = 3
        d["extrinsic position"] = 3
    d["global position"] = 3
    return d


def true_node_frames(out: RunOutput, truth: dict) -> np.ndarray:
    """True ``T_WN`` (K, 4, 4) of the run's nodes (:func:`tools.synthetic.vo.node_frames` with
    node 0 at ``out.T_WN0``, nodes 1.. at the true body poses of their images' exposure times:
    the image stamp minus the true camera time offset of a simulation with ``[realism]``)."""
    t = out.node_t[1:] - truth.get("time_offset_s", 0.0)
    T = interp_poses(truth["t"], truth["p_W"], truth["q_WB_xyzw"], t)
    return node_frames(out.T_WN0, T)


def truth_at_outputs(out: RunOutput, truth: dict) -> dict[str, np.ndarray]:
    """The truth at the filter's outputs: ``T_WB`` (T, 4, 4), ``T_NB`` (T, 4, 4) in the node each
    output is in, ``q_NB_xyzw`` (T, 4) sign-aligned with the estimate, ``v_B``/``b_g`` (T, 3),
    ``b_a`` (T, 2)."""
    T_WB = interp_poses(truth["t"], truth["p_W"], truth["q_WB_xyzw"], out.t)
    idx = {int(j): i for i, j in enumerate(out.node_id)}
    T_NB = relative_truth([idx[int(j)] for j in out.node], T_WB, true_node_frames(out, truth))
    q = np.array([quat_from_rot(T[:3, :3]) for T in T_NB])
    q *= np.sign(np.sum(out.x[:, XQ] * q, axis=1, keepdims=True))

    def tr(key, cols):
        return np.array([np.interp(out.t, truth["t"], truth[key][:, c]) for c in cols]).T

    return {"T_WB": T_WB, "T_NB": T_NB, "q_NB_xyzw": q, "v_B": tr("v_B", [0, 1, 2]),
            "b_g": tr("b_g", [0, 1, 2]), "b_a": tr("b_a", [0, 1, 2])}


def errors(out: RunOutput, truth: dict) -> dict[str, np.ndarray]:
    """Per-output errors (truth - estimate, attitude as the right-perturbation vector)."""
    tru = truth_at_outputs(out, truth)
    T_NB = tru["T_NB"]
    xs = out.x
    q_true = tru["q_NB_xyzw"]
    q_est = xs[:, XQ]
    R_est = np.array([quat_to_rot(q) for q in q_est])
    dth = np.array([so3_log(Re.T @ T[:3, :3]) for Re, T in zip(R_est, T_NB)])
    eul_t = np.array([euler_zyx_from_rot(T[:3, :3]) for T in T_NB])
    eul_e = np.array([euler_zyx_from_rot(R) for R in R_est])
    de = eul_t - eul_e
    de = wrap(de)
    T_glob, C_glob, _ = out.global_poses()
    res = {
        "position": T_NB[:, :3, 3] - xs[:, XP],
        "quaternion": q_true - q_est,
        "attitude": dth,
        "euler": de,
        "velocity": tru["v_B"] - xs[:, XV],
        "gyro bias": tru["b_g"] - xs[:, XBG],
        "accel bias": tru["b_a"][:, :2] - xs[:, XBA],
        "global position": tru["T_WB"][:, :3, 3] - T_glob[:, :3, 3],
        "_global_cov": C_glob,
    }
    L = layout_of(out.config.filter)
    if L.baz and xs.shape[1] == L.nx:
        res["accel bias"] = np.column_stack([res["accel bias"], tru["b_a"][:, 2] - xs[:, L.xbaz]])
    if L.td and xs.shape[1] == L.nx:
        res["time offset"] = (truth.get("t_d", 0.0) - xs[:, L.xtd])[:, None]
    if L.ext:
        T_BC = truth.get("T_BC")
        if T_BC is not None:
            R_est = quat_to_rot_batch(xs[:, XQC])
            res["extrinsic rotation"] = np.array([so3_log(R.T @ T_BC[:3, :3]) for R in R_est])
            res["extrinsic position"] = T_BC[:3, 3][None, :] - xs[:, XPC]
    return res


_SL = {"position": EP, "attitude": ETH, "velocity": EV, "gyro bias": EBG, "accel bias": EBA,
       "extrinsic rotation": ETHC, "extrinsic position": EPC}


def _nees(e, C):
    return np.einsum("ti,ti->t", e, np.linalg.solve(C, e[..., None])[..., 0])


def nees_series(err: dict, P: np.ndarray, out: RunOutput | None = None) -> dict[str, np.ndarray]:
    """NEES of each block at every output (T,). With ``out`` the accelerometer bias is over its 3
    components and the time offset is added when they are states (``out.P_relnav``)."""
    res = {}
    for k, sl in _SL.items():
        if k not in err or (sl.stop > P.shape[1]):
            continue
        e = err[k]
        if k == "accel bias" and e.shape[1] == 3:
            if out is None or out.P_relnav is None:
                e = e[:, :2]
            else:
                res[k] = _nees(e, out.P_relnav[:, :3, :3])
                continue
        res[k] = _nees(e, P[:, sl, sl])
    if "time offset" in err and out is not None and out.P_relnav is not None:
        j = len(out.P_relnav_idx) - 1
        res["time offset"] = err["time offset"][:, 0] ** 2 / out.P_relnav[:, j, j]
    res["global position"] = _nees(err["global position"], err["_global_cov"])
    return res


def chi2_bounds(dof: int, n_runs: int, p: float = 0.95) -> tuple[float, float]:
    """Two-sided interval of the average of ``n_runs`` NEES values of ``dof`` degrees of freedom."""
    a = (1 - p) / 2
    return chi2.ppf(a, dof * n_runs) / n_runs, chi2.ppf(1 - a, dof * n_runs) / n_runs


#: The rows of the paper's Table I (state, key in ``metrics()["rms"]``, component, unit), plus
#: roll / pitch / yaw (not in the paper's table; its text: "almost always sub-degree in pitch and roll").
TABLE_I_ROWS = [
    ("front relative position (f)", "relative position f/r/d (m)", 0, "m"),
    ("right relative position (r)", "relative position f/r/d (m)", 1, "m"),
    ("down relative position (d)", "relative position f/r/d (m)", 2, "m"),
    ("x quaternion (qx)", "quaternion x/y/z/w", 0, "rad"),
    ("y quaternion (qy)", "quaternion x/y/z/w", 1, "rad"),
    ("z quaternion (qz)", "quaternion x/y/z/w", 2, "rad"),
    ("w quaternion (qw)", "quaternion x/y/z/w", 3, "rad"),
    ("forward body-fixed velocity (u)", "body velocity u/v/w (m/s)", 0, "m/s"),
    ("side body-fixed velocity (v)", "body velocity u/v/w (m/s)", 1, "m/s"),
    ("down body-fixed velocity (w)", "body velocity u/v/w (m/s)", 2, "m/s"),
    ("global north position (n)", "global position n/e/d (m)", 0, "m"),
    ("global east position (e)", "global position n/e/d (m)", 1, "m"),
    ("global down position (d)", "global position n/e/d (m)", 2, "m"),
    ("roll", "roll/pitch/yaw (rad)", 0, "rad"),
    ("pitch", "roll/pitch/yaw (rad)", 1, "rad"),
    ("yaw (relative to the node)", "roll/pitch/yaw (rad)", 2, "rad"),
]
#: Paper values for roll and pitch: the bounds the issue asks for (qx, qy of Table I at small angles).
PAPER_ROLL_PITCH = [0.008, 0.010]


def _evo_traj(t, T):
    from evo.core.trajectory import PoseTrajectory3D

    return PoseTrajectory3D(poses_se3=list(np.asarray(T, float)), timestamps=np.asarray(t, float))


def trajectory_errors(t: np.ndarray, T_est: np.ndarray, T_ref: np.ndarray, rpe_delta_m: float = 1.0) -> dict:
    """ATE and RPE with evo of estimated poses ``T_est`` (N, 4, 4) against reference poses
    ``T_ref`` (N, 4, 4) at times ``t`` (N,), both in W; no alignment (the start is known).
    Of poses with equal stamps (node 0 and node 1 when the first image comes with the first IMU
    sample) only the last is used. ATE: translation error (m); rotation angle (deg). RPE: over
    pose pairs ``rpe_delta_m`` apart along the path (shortened to half the path on short runs),
    translation (m) and rotation (deg)."""
    from evo.core import metrics as em
    from evo.core.sync import associate_trajectories
    from evo.core.units import Unit

    keep = np.r_[np.diff(t) > 0, True]  # evo needs strictly increasing stamps: of equal ones the last
    ref, est = associate_trajectories(_evo_traj(t[keep], T_ref[keep]), _evo_traj(t[keep], T_est[keep]),
                                      max_diff=1e-6)
    out = {"poses": int(est.num_poses), "path_length_m": float(ref.path_length)}
    for name, rel in (("ate_m", em.PoseRelation.translation_part),
                      ("ate_rot_deg", em.PoseRelation.rotation_angle_deg)):
        ape = em.APE(rel)
        ape.process_data((ref, est))
        st = ape.get_all_statistics()
        out[name] = {k: float(st[k]) for k in ("rmse", "mean", "median", "max")}
    delta = min(rpe_delta_m, 0.5 * ref.path_length)
    out["rpe_delta_m"] = float(delta)
    for name, rel in (("rpe_m", em.PoseRelation.translation_part),
                      ("rpe_rot_deg", em.PoseRelation.rotation_angle_deg)):
        try:
            rpe = em.RPE(rel, delta=delta, delta_unit=Unit.meters, all_pairs=False)
            rpe.process_data((ref, est))
            st = rpe.get_all_statistics()
            out[name] = {k: float(st[k]) for k in ("rmse", "mean", "median", "max")}
        except Exception as e:  # evo raises when no pair is delta apart (a run that hardly moved)
            out[name] = None
            out.setdefault("notes", []).append(f"{name}: {e}")
    return out


RMS_ROWS = {  # metrics.json name -> key of :func:`errors`
    "relative position f/r/d (m)": "position",
    "quaternion x/y/z/w": "quaternion",
    "roll/pitch/yaw (rad)": "euler",
    "body velocity u/v/w (m/s)": "velocity",
    "global position n/e/d (m)": "global position",
    "gyro bias (rad/s)": "gyro bias",
    "accel bias x/y (m/s^2)": "accel bias",
}


def rms_table(err: dict[str, np.ndarray], sel: np.ndarray) -> dict[str, list[float]]:
    """Per-axis RMS of every :data:`RMS_ROWS` error over the samples ``sel``."""
    return {name: np.sqrt(np.mean(err[k][sel] ** 2, axis=0)).tolist() for name, k in RMS_ROWS.items()}


def node_nees(out: RunOutput, truth: dict, node_cov: tuple) -> dict:
    """The back end's node NEES against the truth: ``node_cov = (nodes (K,), pose4_W (K, 4),
    C_W (K, 4, 4))`` as in ``nodes.csv``; each node's error ``[x, y, z, yaw]`` (true node frame minus
    estimate, yaw wrapped) against its marginal covariance, 4 dof. Node 0 (the gauge: it is placed at
    the true start) is left out. The mean over nodes is not chi-square with 4K dof (the nodes of one
    chain are correlated); the bounds given are those of a single node. ``per_node`` and ``node_ids``:
    each evaluated node's NEES and id, in ``nodes``' order."""
    nodes, P, C = node_cov
    T_true = true_node_frames(out, truth)
    idx = {int(j): i for i, j in enumerate(out.node_id)}
    sel = [k for k, n in enumerate(nodes) if int(n) in idx and int(n) != int(out.node_id[0])]
    if not sel:
        return {"nodes": 0}
    tr = np.array([[*T_true[idx[int(nodes[k])]][:3, 3], np.arctan2(T_true[idx[int(nodes[k])]][1, 0],
                                                                  T_true[idx[int(nodes[k])]][0, 0])] for k in sel])
    e = tr - P[sel]
    e[:, 3] = wrap(e[:, 3])
    nees = np.einsum("ki,ki->k", e, np.linalg.solve(C[sel], e[..., None])[..., 0])
    lo, hi = chi2.ppf(0.025, 4), chi2.ppf(0.975, 4)
    return {"nodes": len(sel), "dof": 4, "mean": float(nees.mean()), "median": float(np.median(nees)),
            "max": float(nees.max()), "last": float(nees[-1]), "chi2_95_one_node": [float(lo), float(hi)],
            "fraction_inside_95": float(np.mean((nees > lo) & (nees < hi))), "per_node": nees.tolist(),
            "node_ids": [int(nodes[k]) for k in sel]}


def metrics(out: RunOutput, truth: dict, skip_s: float = 0.0, optimized: tuple | None = None,
            node_cov: tuple | None = None) -> dict:
    """Everything ``metrics.json`` holds. ``optimized``: ``(nodes (K,), T_WN (K, 4, 4))`` from the
    back end (``tools.replay.node_poses``), compared with the true node frames; ``node_cov``: the
    back end's node marginals (:func:`node_nees`)."""
    err = errors(out, truth)
    sel = out.t >= out.t[0] + skip_s
    nees = nees_series(err, out.P, out)
    T_glob, _, _ = out.global_poses()
    T_WB = interp_poses(truth["t"], truth["p_W"], truth["q_WB_xyzw"], out.t)
    traj = {"global.tum": trajectory_errors(out.t, T_glob, T_WB)}
    T_WN_true = true_node_frames(out, truth)
    idx = {int(j): i for i, j in enumerate(out.node_id)}
    chained = out.global_poses()[2]
    nodes = [int(j) for j in out.node_id if int(j) in chained.T_WN]
    if len(nodes) >= 2:
        t_n = out.node_t[[idx[j] for j in nodes]]
        traj["nodes (edges chained)"] = trajectory_errors(
            t_n, np.array([chained.T_WN[j] for j in nodes]), T_WN_true[[idx[j] for j in nodes]])
    if optimized is not None:
        nodes_o, T_o = optimized
        k = [i for i, j in enumerate(nodes_o) if int(j) in idx]
        if len(k) >= 2:
            t_n = out.node_t[[idx[int(nodes_o[i])] for i in k]]
            traj["optimized.tum"] = trajectory_errors(t_n, T_o[k], T_WN_true[[idx[int(nodes_o[i])] for i in k]])
    extra = {} if node_cov is None else {"backend_node_nees": node_nees(out, truth, node_cov)}
    return {
        "duration_s": float(out.t[-1] - out.t[0]),
        "nodes": int(out.node_id.size - 1),
        "vo": out.vo,
        "vo_results": int(out.n_vo),
        "rms": rms_table(err, sel),
        "paper_table_I": PAPER_TABLE_I,
        "nees_mean": {k: float(np.mean(v[sel])) for k, v in nees.items()},
        "nees_dof": dof_of(out),
        "trajectory": traj,
        "vo_stats": out.vo_stats,
        "counts": out.counts,
        **extra,
    }


def table_i_md(m: dict) -> list[str]:
    """The RMS table in the layout of the paper's Table I, beside the paper's numbers."""
    lines = ["| state | RMS error, this run | paper (Table I, manual flight) | unit |", "|---|---|---|---|"]
    for name, key, c, unit in TABLE_I_ROWS:
        v = m["rms"][key][c]
        paper = m["paper_table_I"].get(key)
        if key.startswith("roll/pitch") and c < 2:
            pv = f"{PAPER_ROLL_PITCH[c]:.3f} (qx/qy)"
        else:
            pv = f"{paper[c]:.3f}" if paper else "-"
        lines.append(f"| {name} | {v:.4f} | {pv} | {unit} |")
    for key, unit in (("gyro bias (rad/s)", "rad/s"), ("accel bias x/y (m/s^2)", "m/s^2")):
        lines.append(f"| {key.split(' (')[0]} | {' / '.join(f'{a:.4f}' for a in m['rms'][key])} | - | {unit} |")
    return lines


def vo_md(vs: dict | None) -> list[str]:
    if not vs:
        return []
    fails = ", ".join(f"{k}={v}" for k, v in vs["failures"].items()) or "none"
    return ["## Visual odometry", "",
            f"{vs['frames']} frames, {vs['estimates']} estimates, {vs['accepted']} applied by the filter "
            f"({vs['gated']} gated, {vs['too_old']} too old), {vs['keyframes']} keyframes declared, "
            f"{vs['nodes']} nodes created.", "", f"No estimate (reason = count): {fails}.", ""] + (
                [f"VO configuration: {vs['vo_config']}.", ""] if vs.get("vo_config") else [])


def report_md(m: dict, figures: list[tuple[str, str]] | None = None, title: str = "relnav run") -> str:
    """``report.md``: Table I layout, NEES, ATE/RPE, VO statistics, counts and the figures
    (``[(file name, caption)]``, written beside it)."""
    lines = [f"# {title}: accuracy against the truth", "",
             f"{m['duration_s']:.1f} s, VO: {m.get('vo', 'synthetic')}, {m['nodes']} new nodes, "
             f"{m['vo_results']} VO results.", "",
             "## RMS errors (layout of the paper's Table I)", ""]
    lines += table_i_md(m)
    lines += ["", "The paper's numbers are from a real flight with motion capture; this run's truth is the "
              "simulator's. Roll and pitch are compared with the paper's qx / qy (about half the angle "
              "at small angles, so the comparison is conservative by 2x).", "",
              "## NEES (time average; expected value = degrees of freedom)", "",
              "| block | mean NEES | dof |", "|---|---|---|"]
    for k, v in m["nees_mean"].items():
        lines.append(f"| {k} | {v:.2f} | {m['nees_dof'][k]} |")
    bn = m.get("backend_node_nees")
    if bn and bn.get("nodes"):
        lo, hi = bn["chi2_95_one_node"]
        lines += ["", f"Back end's node NEES (x, y, z, yaw in W against the true node frames, 4 dof, "
                      f"`nodes.csv`): mean {bn['mean']:.2f}, median {bn['median']:.2f}, last node {bn['last']:.2f} "
                      f"over {bn['nodes']} nodes; {100 * bn['fraction_inside_95']:.0f}% of the nodes inside one "
                      f"node's 95% interval [{lo:.2f}, {hi:.2f}]."]
    if m.get("trajectory"):
        lines += ["", "## Trajectory errors (evo, no alignment)", "",
                  "| trajectory | poses | ATE RMSE (m) | ATE max (m) | ATE rot RMSE (deg) | RPE delta (m) "
                  "| RPE RMSE (m) | RPE rot RMSE (deg) |", "|---|---|---|---|---|---|---|---|"]
        for name, tr in m["trajectory"].items():
            def f(x, key="rmse"):
                return "-" if x is None else f"{x[key]:.4f}"

            lines.append(f"| {name} | {tr['poses']} | {f(tr['ate_m'])} | {f(tr['ate_m'], 'max')} | "
                         f"{f(tr['ate_rot_deg'])} | {tr['rpe_delta_m']:.2f} | {f(tr['rpe_m'])} | "
                         f"{f(tr['rpe_rot_deg'])} |")
        lines += ["", "Node trajectories compare the node frames with the true ones (gravity-aligned at "
                  "each keyframe's image time).", ""]
    lines += vo_md(m.get("vo_stats"))
    lines += ["Counts: " + ", ".join(f"{k}={v}" for k, v in m["counts"].items()), ""]
    if figures:
        lines += ["## Figures", ""]
        for name, caption in figures:
            lines += [f"![{caption}]({name})", "", f"*{caption}*", ""]
    return "\n".join(lines)


def summary_md(out: RunOutput, title: str = "relnav run") -> str:
    """``report.md`` of a run without truth: what ran, no accuracy numbers."""
    lines = [f"# {title}", "", f"{out.t[-1] - out.t[0]:.1f} s, VO: {out.vo}, {out.node_id.size - 1} new nodes.", "",
             "No truth.csv beside the recording: no accuracy against the truth.", ""]
    lines += vo_md(out.vo_stats)
    lines += ["Counts: " + ", ".join(f"{k}={v}" for k, v in out.counts.items()), ""]
    return "\n".join(lines)


def plots(out: RunOutput, truth: dict, out_dir, optimized: tuple | None = None) -> list[tuple[str, str]]:
    """PNG figures like the paper's Figs 5-8 in ``out_dir``; returns ``[(file name, caption)]``.
    Fig 5: relative position f/r/d with its node jumps; Fig 6: body velocity u/v/w; Fig 7: the x
    component of q_NB; Fig 8: global position n/e/d (dead-reckoned, and optimised node poses)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    tru = truth_at_outputs(out, truth)
    T_glob, _, _ = out.global_poses()
    t = out.t - out.t[0]
    figs = []

    def three(name, caption, est, ref, labels, unit, extra=None):
        fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
        for i, ax in enumerate(axes):
            ax.plot(t, ref[:, i], "k-", lw=1.0, label="truth")
            ax.plot(t, est[:, i], "r--", lw=1.0, label="estimate")
            if extra is not None:
                ax.plot(extra[0], extra[1][:, i], "b.", ms=4, label="optimised nodes")
            ax.set_ylabel(f"{labels[i]} ({unit})")
            ax.grid(alpha=0.3)
        axes[0].legend(loc="best", fontsize=8)
        axes[-1].set_xlabel("time (s)")
        axes[0].set_title(caption, fontsize=10)
        fig.tight_layout()
        fig.savefig(out_dir / name, dpi=90)
        plt.close(fig)
        figs.append((name, caption))

    three("fig5_relative_position.png", "Relative position p_NB: truth vs estimate (jumps at new nodes)",
          out.x[:, XP], tru["T_NB"][:, :3, 3], ["front f", "right r", "down d"], "m")
    three("fig6_body_velocity.png", "Body-fixed velocity v_B: truth vs estimate",
          out.x[:, XV], tru["v_B"], ["u", "v", "w"], "m/s")
    fig, ax = plt.subplots(figsize=(9, 3.2))
    ax.plot(t, tru["q_NB_xyzw"][:, 0], "k-", lw=1.0, label="truth")
    ax.plot(t, out.x[:, 3], "r--", lw=1.0, label="estimate")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("qx")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title("x component of the quaternion q_NB: truth vs estimate", fontsize=10)
    fig.tight_layout()
    fig.savefig(out_dir / "fig7_quaternion_qx.png", dpi=90)
    plt.close(fig)
    figs.append(("fig7_quaternion_qx.png", "x component of the quaternion q_NB: truth vs estimate"))
    extra = None
    if optimized is not None and len(optimized[0]):
        idx = {int(j): i for i, j in enumerate(out.node_id)}
        k = [i for i, j in enumerate(optimized[0]) if int(j) in idx]
        extra = (out.node_t[[idx[int(optimized[0][i])] for i in k]] - out.t[0], optimized[1][k, :3, 3])
    three("fig8_global_position.png", "Global position (W NED): truth vs edges chained with the current state",
          T_glob[:, :3, 3], tru["T_WB"][:, :3, 3], ["north n", "east e", "down d"], "m", extra)
    return figs

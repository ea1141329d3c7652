"""Accuracy and consistency of a filter run against the truth (``relnav run`` with truth).

Errors, all at the filter's real-time outputs (every IMU sample), in the paper's Table I layout:
relative position f/r/d (node frame N: forward, right, down), quaternion x/y/z/w (sign-aligned
component differences of q_NB), roll/pitch/yaw, body velocity u/v/w, chained global position
north/east/down (W NED; node 0 placed at the true start pose). NEES per block (position,
attitude, velocity, gyro bias, accel bias x/y, global position) with the 95% two-sided
chi-square bounds for the number of samples averaged at one time.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from shared.geometry import euler_zyx_from_rot, quat_from_rot, quat_to_rot, rot_z, se3, so3_log
from frontend.pipeline import RunOutput, interp_poses

__all__ = ["PAPER_TABLE_I", "true_node_frames", "errors", "nees_series", "metrics", "report_md"]

#: Leishman & McLain, Table I (manual flight, RMS).
PAPER_TABLE_I = {
    "relative position f/r/d (m)": [0.044, 0.048, 0.029],
    "quaternion x/y/z/w": [0.008, 0.010, 0.051, 0.017],
    "body velocity u/v/w (m/s)": [0.086, 0.147, 0.057],
    "global position n/e/d (m)": [0.548, 0.325, 0.061],
}
DOF = {"position": 3, "attitude": 3, "velocity": 3, "gyro bias": 3, "accel bias": 2, "global position": 3}


def true_node_frames(out: RunOutput, truth: dict) -> np.ndarray:
    """True ``T_WN`` of each node: node 0 = ``out.T_WN0``; node j = the true body pose at its image
    time with roll and pitch removed."""
    T = interp_poses(truth["t"], truth["p_W"], truth["q_WB_xyzw"], out.node_t)
    frames = [out.T_WN0]
    for Tj in T[1:]:
        frames.append(se3(rot_z(np.arctan2(Tj[1, 0], Tj[0, 0])), Tj[:3, 3]))
    return np.asarray(frames)


def errors(out: RunOutput, truth: dict) -> dict[str, np.ndarray]:
    """Per-output errors (truth - estimate, attitude as the right-perturbation vector)."""
    T_WB = interp_poses(truth["t"], truth["p_W"], truth["q_WB_xyzw"], out.t)
    T_WN = true_node_frames(out, truth)
    idx = {int(j): i for i, j in enumerate(out.node_id)}
    T_NB = np.einsum("nij,njk->nik", np.linalg.inv(T_WN[[idx[int(j)] for j in out.node]]), T_WB)
    xs = out.x
    q_true = np.array([quat_from_rot(T[:3, :3]) for T in T_NB])
    q_est = xs[:, 3:7] * np.sign(np.sum(xs[:, 3:7] * q_true, axis=1, keepdims=True))
    R_est = np.array([quat_to_rot(q) for q in xs[:, 3:7]])
    dth = np.array([so3_log(Re.T @ T[:3, :3]) for Re, T in zip(R_est, T_NB)])
    eul_t = np.array([euler_zyx_from_rot(T[:3, :3]) for T in T_NB])
    eul_e = np.array([euler_zyx_from_rot(R) for R in R_est])
    de = eul_t - eul_e
    de = np.arctan2(np.sin(de), np.cos(de))

    def tr(key, cols):
        return np.array([np.interp(out.t, truth["t"], truth[key][:, c]) for c in cols]).T

    T_glob, C_glob, _ = out.global_poses()
    return {
        "position": T_NB[:, :3, 3] - xs[:, 0:3],
        "quaternion": q_true - q_est,
        "attitude": dth,
        "euler": de,
        "velocity": tr("v_B", [0, 1, 2]) - xs[:, 7:10],
        "gyro bias": tr("b_g", [0, 1, 2]) - xs[:, 10:13],
        "accel bias": tr("b_a", [0, 1]) - xs[:, 13:15],
        "global position": T_WB[:, :3, 3] - T_glob[:, :3, 3],
        "_global_cov": C_glob,
    }


_SL = {"position": slice(0, 3), "attitude": slice(3, 6), "velocity": slice(6, 9), "gyro bias": slice(9, 12),
       "accel bias": slice(12, 14)}


def nees_series(err: dict, P: np.ndarray) -> dict[str, np.ndarray]:
    """NEES of each block at every output (T,)."""
    out = {}
    for k, sl in _SL.items():
        e = err[k]
        out[k] = np.einsum("ti,ti->t", e, np.linalg.solve(P[:, sl, sl], e[..., None])[..., 0])
    e, C = err["global position"], err["_global_cov"]
    out["global position"] = np.einsum("ti,ti->t", e, np.linalg.solve(C, e[..., None])[..., 0])
    return out


def chi2_bounds(dof: int, n_runs: int, p: float = 0.95) -> tuple[float, float]:
    """Two-sided interval of the average of ``n_runs`` NEES values of ``dof`` degrees of freedom."""
    a = (1 - p) / 2
    return chi2.ppf(a, dof * n_runs) / n_runs, chi2.ppf(1 - a, dof * n_runs) / n_runs


def metrics(out: RunOutput, truth: dict, skip_s: float = 0.0) -> dict:
    err = errors(out, truth)
    sel = out.t >= out.t[0] + skip_s

    def rms(k):
        return np.sqrt(np.mean(err[k][sel] ** 2, axis=0)).tolist()

    nees = nees_series(err, out.P)
    return {
        "duration_s": float(out.t[-1] - out.t[0]),
        "nodes": int(out.node_id.size - 1),
        "vo_results": int(out.n_vo),
        "rms": {
            "relative position f/r/d (m)": rms("position"),
            "quaternion x/y/z/w": rms("quaternion"),
            "roll/pitch/yaw (rad)": rms("euler"),
            "body velocity u/v/w (m/s)": rms("velocity"),
            "global position n/e/d (m)": rms("global position"),
            "gyro bias (rad/s)": rms("gyro bias"),
            "accel bias x/y (m/s^2)": rms("accel bias"),
        },
        "paper_table_I": PAPER_TABLE_I,
        "nees_mean": {k: float(np.mean(v[sel])) for k, v in nees.items()},
        "nees_dof": DOF,
        "counts": out.counts,
    }


def report_md(m: dict) -> str:
    lines = ["# relnav run: accuracy against the truth", "",
             f"{m['duration_s']:.1f} s, {m['nodes']} new nodes, {m['vo_results']} VO results.", "",
             "## RMS errors (layout of the paper's Table I)", "",
             "| quantity | this run | paper (Table I, real flight) |", "|---|---|---|"]
    for k, v in m["rms"].items():
        paper = m["paper_table_I"].get(k)
        lines.append(f"| {k} | {' / '.join(f'{a:.3f}' for a in v)} | "
                     f"{' / '.join(f'{a:.3f}' for a in paper) if paper else '-'} |")
    lines += ["", "## NEES (time average; expected value = degrees of freedom)", "",
              "| block | mean NEES | dof |", "|---|---|---|"]
    for k, v in m["nees_mean"].items():
        lines.append(f"| {k} | {v:.2f} | {m['nees_dof'][k]} |")
    lines += ["", "Counts: " + ", ".join(f"{k}={v}" for k, v in m["counts"].items()), ""]
    return "\n".join(lines)

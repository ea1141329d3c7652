"""``relnav vo INPUT --out DIR [--compare open3d]``: the keyframe VO alone over a recording.

``INPUT``: a TUM RGB-D folder (``rgb.txt``, ``depth.txt``, images; optional ``groundtruth.txt``,
``camera.toml``; :mod:`shared.tum_rgbd`) or a relnav recording (bag + ``vehicle.toml``, optional
``truth.csv``; only its RGB-D frames are used).

The VO (:class:`frontend.vo.KeyframeVO`) runs without an IMU, with the Kinect profile
(:func:`frontend.vo_config.kinect_profile`) for TUM folders and the defaults otherwise (``--config``
overrides). A constant-velocity model of its own chained estimates (:class:`MotionModel`) gives each
image a first twist for the rolling-shutter and colour-to-depth time corrections (the profile's VO
then re-estimates the twist from the image's own estimate); with ``--prior cv`` it also predicts
the pose in the keyframe (a seed for the correspondence search, never a measurement; measured
worse on fr1_rpy, so off by default). Each frame's camera pose is chained through the keyframes:
``T_WC = T_WK T_KC`` with the first camera at the identity. A frame without an estimate gets the
motion model's prediction in ``trajectory.tum`` (and an empty pose in ``vo.csv``); when tracking is
lost the new keyframe is placed at that prediction.

Status values in ``vo.csv``: ``ok``; ``first`` (the first image: it becomes keyframe 0); a reason of
:data:`frontend.vo.REASONS` (``dark``, ``overexposed``, ``blank``, ``textureless``, ``blurred``,
``missing_depth``, ``few_features``, ``few_matches``, ``few_inliers``, ``degenerate``,
``implausible``, ``out_of_order``). Images the reader could not use (missing, corrupt, wrong size)
have no row; the report lists them by reason.

Writes into DIR:
- ``trajectory.tum``: ``t x y z qx qy qz qw``, every frame's camera pose T_WC (OpenCV optical axes);
- ``vo.csv``: ``t, keyframe_t, x, y, z, qx, qy, qz, qw`` (T_KC: the camera at ``t`` in the camera of
  the keyframe taken at ``keyframe_t``), ``c00 .. c55`` (its 6x6 covariance, tangent ``[omega, v]``,
  right perturbation ``T_KC = T_true Exp(n)``, rad / m, row-major), ``status`` (``ok`` or the
  reason there is no estimate; pose and covariance empty then);
- with ground truth: ``metrics.json`` and ``report.md`` (RPE over 1 s in m/s and deg/s, ATE after
  SE(3) alignment, NEES of the covariance against the true T_KC, failures by reason, gross errors,
  ms per frame), and the same rows for Open3D with ``--compare open3d``.

Exit code 2 with a one-line message on bad arguments or unreadable input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

__all__ = ["Recording", "FrameRecord", "MotionModel", "open_recording", "run_relnav", "run_open3d",
           "truth_at", "evaluate", "write_vo_csv", "write_trajectory", "report_md", "main"]

CHI2_6_95 = (1.2373442457, 14.4493753760)  # chi-square 6 dof, 2.5% and 97.5% quantiles
#: Offset of the TUM freiburg1_rpy ground truth's clock from its colour image stamps: the camera pose
#: at image stamp t is the motion capture's at t - 0.006 s. Fitted by maximum likelihood of the VO's
#: covariance model (profile likelihood, 1 ms grid) on the first half of tum-rgbd-fr1-rpy-15hz, the
#: same maximum on the second half (keyframe-block bootstrap 90% interval [-7, -5] ms on each;
#: ``python -m tools.bench.vo_real DATA --calibrate --cov-only``). The unweighted RMS rotation error
#: it replaces put the minimum at -10 ms on the first half, -8 ms on the second (intervals [-14, -6]
#: and [-9, -7]): it is dominated by the fast turns' large errors.
FR1_RPY_TRUTH_OFFSET_S = -0.006
GROSS_FACTOR = 10.0  # a frame whose error exceeds 10x the median error is a gross failure


# ============================================================================================
# Input
# ============================================================================================
@dataclass
class Recording:
    """What ``relnav vo`` needs of a recording: the camera, an iterator of ``(RgbdFrame,
    depth_dt s)`` and the camera's true poses ``(t, T_WC (N, 4, 4))`` or None."""

    kind: str  # "tum" or "bag"
    path: Path
    camera: object
    truth: tuple[np.ndarray, np.ndarray] | None
    _frames: object
    stats: object = None
    notes: list[str] = field(default_factory=list)

    def frames(self) -> Iterator:
        return self._frames()


def open_recording(path: str | Path, warn: bool = True) -> Recording:
    """A TUM RGB-D folder or a relnav bag folder; raises ValueError (one line) if neither."""
    from shared.tum_rgbd import is_tum_rgbd, open_tum_rgbd

    p = Path(path)
    if not p.exists():
        raise ValueError(f"{p}: no such file or directory")
    if is_tum_rgbd(p) or (p.is_dir() and ((p / "rgb.txt").exists() or (p / "depth.txt").exists())):
        tum = open_tum_rgbd(p, warn=warn)  # names the missing list if only one is there
        truth = None
        if tum.truth is not None and tum.truth[0].size >= 2:
            from shared.geometry import quat_to_rot_batch

            t, pos, q = tum.truth
            T = np.tile(np.eye(4), (t.size, 1, 1))
            T[:, :3, :3] = quat_to_rot_batch(q)
            T[:, :3, 3] = pos
            truth = (t, T)

        def frames():
            for f in tum.frames():
                yield f, tum.pairs[f.seq].dt

        dts = np.array([pr.dt for pr in tum.pairs])
        if dts.size > 1:
            tum.camera.rate_hz = float(1.0 / np.median(np.diff([pr.t for pr in tum.pairs])))
        adt = 1e3 * np.abs(dts) if dts.size else np.zeros(1)
        rec = Recording("tum", p, tum.camera, truth, frames, tum.stats,
                        [f"camera: {tum.camera_source}",
                         f"depth - colour time: median |dt| {np.median(adt):.1f} ms, max {adt.max():.1f} ms"])
        return rec
    if p.is_dir() and ((p / "metadata.yaml").exists() or any(p.glob("*.mcap"))):
        from shared.bag import BagError, read_bag, read_truth, read_vehicle
        from shared.geometry import quat_to_rot_batch
        from shared.messages import RgbdFrame

        try:
            vehicle = read_vehicle(p)
        except BagError as e:
            raise ValueError(str(e)) from None
        truth = None
        if (p / "truth.csv").exists():
            tr = read_truth(p)
            T_WB = np.tile(np.eye(4), (tr["t"].size, 1, 1))
            T_WB[:, :3, :3] = quat_to_rot_batch(tr["q_WB_xyzw"])
            T_WB[:, :3, 3] = tr["p_W"]
            truth = (tr["t"], T_WB @ vehicle.camera.T_BC)
        reader = read_bag(p, vehicle)
        depth_dt = float(vehicle.camera.depth_time_offset_s)  # declared depth exposure - colour stamp

        def frames():
            for m in reader:
                if isinstance(m, RgbdFrame):
                    yield m, depth_dt

        return Recording("bag", p, vehicle.camera, truth, frames, reader.stats)
    raise ValueError(f"{p}: neither a TUM RGB-D folder (rgb.txt + depth.txt) nor a relnav recording "
                     "(bag + vehicle.toml)")


# ============================================================================================
# Running
# ============================================================================================
@dataclass
class FrameRecord:
    """One frame's result. ``T_KC``/``cov``: the estimate in the keyframe taken at ``keyframe_t``
    (None when ``status != "ok"``); ``T_WC``: the chained pose (a prediction without estimate);
    ``ms``: wall time of the method's call for this frame."""

    t: float
    keyframe_t: float | None
    T_KC: np.ndarray | None
    cov: np.ndarray | None
    status: str
    T_WC: np.ndarray
    new_keyframe: bool = False
    ms: float = 0.0
    cpu_ms: float = 0.0
    depth_dt: float = 0.0
    info: dict = field(default_factory=dict)


class MotionModel:
    """Constant-velocity model of the camera from its chained poses: ``predict(t)`` is
    ``T_WC(t_last) Exp(xi (t - t_last))`` with ``xi`` (6,) = ``[omega rad/s, v m/s]`` in the camera
    frame, the twist of the last two poses; identity twist before two poses (or after a gap of
    more than ``max_gap`` s)."""

    def __init__(self, max_gap: float = 0.25):
        self.max_gap = max_gap
        self.t: float | None = None
        self.T: np.ndarray | None = None
        self.xi = np.zeros(6)

    def update(self, t: float, T_WC: np.ndarray, measured: bool = True) -> None:
        from shared.geometry import se3_inv, se3_log

        if self.t is not None and measured and 0 < t - self.t <= self.max_gap:
            self.xi = se3_log(se3_inv(self.T) @ T_WC) / (t - self.t)
        elif self.t is not None and t - self.t > self.max_gap:
            self.xi = np.zeros(6)
        self.t, self.T = t, T_WC

    def predict(self, t: float) -> np.ndarray:
        from shared.geometry import se3_exp

        if self.T is None:
            return np.eye(4)
        return self.T @ se3_exp(self.xi * (t - self.t))


def run_relnav(frames: Iterable, camera, config=None, motion_prior: bool = False,
               compensate_depth_time: bool = True, progress=None, on_frame=None) -> list[FrameRecord]:
    """The keyframe VO over ``(RgbdFrame, depth_dt)`` pairs, chained; see the module docstring.
    ``motion_prior``: seed each frame with the constant-velocity prediction (else no prior);
    ``compensate_depth_time``: pass the predicted colour-to-depth motion to the VO.
    ``on_frame(record, vo)``: called after each frame with its :class:`FrameRecord` and the
    :class:`frontend.vo.KeyframeVO` (whose ``keyframe`` is this image's when
    ``record.new_keyframe``), e.g. to keep the keyframes for a pose graph."""
    import cv2

    from shared.geometry import se3_inv
    from frontend.vo import KeyframeVO

    cv2.setNumThreads(1)
    vo = KeyframeVO(camera, config)
    mm = MotionModel()
    T_WK: np.ndarray | None = None  # current keyframe's pose
    t_K: float | None = None
    out: list[FrameRecord] = []
    for frame, dt in frames:
        T_pred = mm.predict(frame.t)
        prior = None
        if motion_prior and T_WK is not None and mm.t is not None:
            prior = se3_inv(T_WK) @ T_pred
        twist = mm.xi if (compensate_depth_time and mm.t is not None) else None
        t0, c0 = time.perf_counter(), time.process_time()
        res = vo.process(frame, T_CrC_prior=prior, depth_dt=dt if compensate_depth_time else 0.0, twist_C=twist)
        ms, cpu = 1e3 * (time.perf_counter() - t0), 1e3 * (time.process_time() - c0)
        kt = t_K
        if res.ok:
            T_WC = T_WK @ res.T_CrC
            status = "ok"
        else:
            T_WC = T_pred if T_WK is not None else np.eye(4)
            status = res.failure or "first"
        if res.new_keyframe:
            T_WK, t_K = T_WC, frame.t
        out.append(FrameRecord(t=frame.t, keyframe_t=kt if res.ok else None, T_KC=res.T_CrC, cov=res.cov,
                               status=status, T_WC=T_WC, new_keyframe=res.new_keyframe, ms=ms, cpu_ms=cpu,
                               depth_dt=dt, info=res.info))
        if T_WK is not None:
            mm.update(frame.t, T_WC, measured=res.ok)
        if on_frame is not None:
            on_frame(out[-1], vo)
        if progress is not None:
            progress(len(out))
    return out


def run_open3d(frames: Iterable, camera, method: str, depth_max: float = 3.0) -> list[FrameRecord]:
    """Open3D's tensor RGB-D odometry, frame to frame (``rgbd_odometry_multi_scale`` with its
    default pyramid and criteria, from the identity), ``Intensity`` or ``Hybrid``; source = the
    current frame, target = the previous one, so the result is T_{C(k-1) C(k)}. Depth in mm
    (depth_scale 1000); ``depth_max`` is Open3D's default (3 m). Pinhole K, no distortion (Open3D
    has no distortion model). Chained like relnav's keyframes with every frame a keyframe; a
    frame it fails on (an exception or zero fitness) gets the previous frame's pose."""
    import open3d as o3d
    from open3d.t.pipelines import odometry as odo

    K = o3d.core.Tensor(camera.K, o3d.core.Dtype.Float64)
    m = {"Intensity": odo.Method.Intensity, "Hybrid": odo.Method.Hybrid}[method]
    prev = None
    out: list[FrameRecord] = []
    T_WK, t_K = np.eye(4), None
    for frame, dt in frames:
        img = o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(np.ascontiguousarray(frame.color_array())),
                                       o3d.t.geometry.Image(np.ascontiguousarray(frame.depth_mm())))
        if prev is None:
            out.append(FrameRecord(t=frame.t, keyframe_t=None, T_KC=None, cov=None, status="first",
                                   T_WC=np.eye(4), new_keyframe=True, depth_dt=dt))
            prev, t_K = img, frame.t
            continue
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            res = odo.rgbd_odometry_multi_scale(img, prev, K, o3d.core.Tensor(np.eye(4)), 1000.0, depth_max,
                                                method=m)
            T = res.transformation.numpy()
            ok = bool(np.all(np.isfinite(T)) and res.fitness > 0)
            status = "ok" if ok else "no_result"
        except RuntimeError:  # "Singular 6x6 linear system detected, tracking failed."
            ok, status = False, "singular"
        ms, cpu = 1e3 * (time.perf_counter() - t0), 1e3 * (time.process_time() - c0)
        T_WC = T_WK @ T if ok else T_WK
        out.append(FrameRecord(t=frame.t, keyframe_t=t_K if ok else None, T_KC=T if ok else None, cov=None,
                               status=status, T_WC=T_WC, new_keyframe=True, ms=ms, cpu_ms=cpu, depth_dt=dt))
        T_WK, t_K, prev = T_WC, frame.t, img
    return out


# ============================================================================================
# Evaluation
# ============================================================================================
def shift_truth(truth: tuple[np.ndarray, np.ndarray], offset_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The truth ``(t, T_WC)`` re-stamped so that the pose at image stamp t is the recorded pose at
    ``t + offset_s`` (a clock offset between the camera and the ground truth)."""
    return truth[0] - float(offset_s), truth[1]


def truth_at(t: np.ndarray, truth: tuple[np.ndarray, np.ndarray], max_gap: float = 0.025
             ) -> tuple[np.ndarray, np.ndarray]:
    """True camera poses T_WC (N, 4, 4) at times ``t`` (linear position, slerp rotation between
    the two bracketing truth samples) and a validity mask: False outside the truth or where the
    bracketing samples are more than ``max_gap`` s apart (mocap dropouts)."""
    from shared.geometry import quat_from_rot, quat_slerp, quat_to_rot_batch

    tt, T = truth
    t = np.asarray(t, float)
    i = np.clip(np.searchsorted(tt, t, side="right") - 1, 0, tt.size - 2)
    gap = tt[i + 1] - tt[i]
    a = (t - tt[i]) / gap
    valid = (a >= 0) & (a <= 1) & (gap <= max_gap)
    a = np.clip(a, 0, 1)
    q = np.array([quat_from_rot(R) for R in T[:, :3, :3]])
    out = np.tile(np.eye(4), (t.size, 1, 1))
    out[:, :3, :3] = quat_to_rot_batch(quat_slerp(q[i], q[i + 1], a))
    out[:, :3, 3] = (1 - a)[:, None] * T[i, :3, 3] + a[:, None] * T[i + 1, :3, 3]
    return out, valid


def _evo(t, T):
    from evo.core.trajectory import PoseTrajectory3D

    return PoseTrajectory3D(poses_se3=[np.asarray(x, float) for x in T], timestamps=np.asarray(t, float))


def rpe_ate(t: np.ndarray, T_est: np.ndarray, T_ref: np.ndarray, delta_s: float = 1.0) -> dict:
    """evo RPE over ``delta_s`` (pairs ``round(delta_s / median frame interval)`` frames apart, all
    pairs; each pair's error divided by its time span: m/s and deg/s, RMSE, as the TUM benchmark's
    ``evaluate_rpe.py`` reports it) and ATE after SE(3) Umeyama alignment without scale (m, RMSE).
    Every pose is used, predictions on frames without an estimate included."""
    import copy

    from evo.core import metrics as em
    from evo.core.units import Unit

    ref, est = _evo(t, T_ref), _evo(t, T_est)
    n = max(1, int(round(delta_s / float(np.median(np.diff(t)))))) if len(t) > 1 else 1
    out: dict = {"poses": int(len(t)), "rpe_delta_frames": n, "rpe_trans_m_s": None, "rpe_rot_deg_s": None,
                 "ate_m": None}
    if len(t) <= n:
        out.setdefault("notes", []).append(f"RPE: {len(t)} poses, fewer than {n + 1} (1 s)")
    else:
        for key, rel in (("rpe_trans_m_s", em.PoseRelation.translation_part),
                         ("rpe_rot_deg_s", em.PoseRelation.rotation_angle_deg)):
            rpe = em.RPE(rel, delta=n, delta_unit=Unit.frames, all_pairs=True)
            rpe.process_data((ref, est))
            j = np.asarray(rpe.delta_ids)
            err = np.asarray(rpe.error) / (t[j] - t[j - n])
            out[key] = float(np.sqrt(np.mean(err ** 2)))
    try:
        est_al = copy.deepcopy(est)
        est_al.align(ref, correct_scale=False)
        ape = em.APE(em.PoseRelation.translation_part)
        ape.process_data((ref, est_al))
        out["ate_m"] = float(ape.get_statistic(em.StatisticsType.rmse))
    except Exception as e:  # evo: "Degenerate covariance rank" when the truth hardly moves
        out.setdefault("notes", []).append(f"ATE: {e}")
    return out


def frame_errors(records: list[FrameRecord], truth) -> dict:
    """Per-estimate errors against the true T_KC = T_WK_true^-1 T_WC_true: ``e = Log(T_true^-1
    T_est)`` ([omega, v]), translation (m) and rotation (rad) norms, and NEES ``e^T cov^-1 e``
    where there is a covariance. Estimates whose frame or keyframe time has no valid truth are
    left out."""
    from shared.geometry import se3_inv, se3_log

    idx = [i for i, r in enumerate(records) if r.status == "ok"]
    if not idx:
        return {"e": np.zeros((0, 6)), "nees": np.zeros(0), "t": np.zeros(0), "idx": np.zeros(0, int)}
    tc = np.array([records[i].t for i in idx])
    tk = np.array([records[i].keyframe_t for i in idx])
    T_C, v1 = truth_at(tc, truth)
    T_K, v2 = truth_at(tk, truth)
    e, nees, keep = [], [], []
    for n, i in enumerate(idx):
        if not (v1[n] and v2[n]):
            continue
        T_true = se3_inv(T_K[n]) @ T_C[n]
        x = se3_log(se3_inv(T_true) @ records[i].T_KC)
        e.append(x)
        keep.append(i)
        c = records[i].cov
        nees.append(float(x @ np.linalg.solve(c, x)) if c is not None else np.nan)
    return {"e": np.array(e).reshape(-1, 6), "nees": np.array(nees), "idx": np.array(keep, int),
            "t": np.array([records[i].t for i in keep])}


def evaluate(records: list[FrameRecord], truth, with_nees: bool = True) -> dict:
    """Metrics of one method's records against the truth (see the module docstring)."""
    t = np.array([r.t for r in records])
    T_est = np.array([r.T_WC for r in records])
    T_true, valid = truth_at(t, truth)
    m: dict = {"frames": len(records)}
    # trajectory metrics on the frames with truth; the estimate is re-anchored so the first valid
    # frame's pose is compared as a relative trajectory (alignment takes care of the rest)
    v = np.flatnonzero(valid)
    m.update(rpe_ate(t[v], T_est[v], T_true[v]))
    fe = frame_errors(records, truth)
    te = np.linalg.norm(fe["e"][:, 3:], axis=1)
    re = np.linalg.norm(fe["e"][:, :3], axis=1)
    n_est = sum(r.status == "ok" for r in records)
    m["estimates"] = int(n_est)
    m["keyframes"] = int(sum(r.new_keyframe for r in records))
    m["failures"] = dict(Counter(r.status for r in records if r.status not in ("ok", "first")))
    m["frame_error"] = {"n": int(te.size), "trans_median_m": float(np.median(te)) if te.size else math.nan,
                        "rot_median_deg": float(np.degrees(np.median(re))) if re.size else math.nan,
                        "trans_max_m": float(te.max()) if te.size else math.nan,
                        "rot_max_deg": float(np.degrees(re.max())) if re.size else math.nan}
    gross = np.zeros(0, bool)
    if te.size:
        gross = (te > GROSS_FACTOR * np.median(te)) | (re > GROSS_FACTOR * np.median(re))
    m["gross"] = int(np.count_nonzero(gross))
    m["gross_t"] = [float(x) for x in fe["t"][gross]]
    ms = [r.ms for r in records if r.status != "first"]
    m["ms_per_frame"] = float(np.median(ms)) if ms else math.nan
    m["ms_mean"] = float(np.mean(ms)) if ms else math.nan
    m["cpu_ms_mean"] = float(np.mean([r.cpu_ms for r in records if r.status != "first"])) if ms else math.nan
    if with_nees and np.any(np.isfinite(fe["nees"])):
        nees = fe["nees"][np.isfinite(fe["nees"])]
        e = fe["e"][np.isfinite(fe["nees"])]
        covs = [records[i].cov for i in fe["idx"][np.isfinite(fe["nees"])]]
        per_dof = [float(np.mean([x[k] ** 2 / c[k, k] for x, c in zip(e, covs)])) for k in range(6)]
        lo, hi = CHI2_6_95
        m["nees"] = {"n": int(nees.size), "mean": float(nees.mean()), "median": float(np.median(nees)),
                     "per_dof": float(nees.mean() / 6.0),
                     "per_axis": dict(zip(["wx", "wy", "wz", "vx", "vy", "vz"], per_dof)),
                     "in95": float(np.mean((nees >= lo) & (nees <= hi))),
                     "below97.5": float(np.mean(nees <= hi))}
    return m


# ============================================================================================
# Output
# ============================================================================================
def write_trajectory(path: Path, records: list[FrameRecord]) -> None:
    from shared.datasets import write_tum
    from shared.geometry import quat_from_rot

    write_tum(path, [r.t for r in records], np.array([r.T_WC[:3, 3] for r in records]),
              np.array([quat_from_rot(r.T_WC[:3, :3]) for r in records]),
              header="t x y z qx qy qz qw: camera pose T_WC (OpenCV optical axes), first camera = identity")


VO_CSV_COLUMNS = (["t", "keyframe_t", "x", "y", "z", "qx", "qy", "qz", "qw"]
                  + [f"c{i}{j}" for i in range(6) for j in range(6)] + ["status"])


def write_vo_csv(path: Path, records: list[FrameRecord]) -> None:
    from shared.geometry import quat_from_rot

    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w") as f:
        f.write(",".join(VO_CSV_COLUMNS) + "\n")
        for r in records:
            if r.status == "ok" and r.T_KC is not None:
                q = quat_from_rot(r.T_KC[:3, :3])
                vals = [f"{r.keyframe_t:.6f}"] + [f"{x:.9g}" for x in (*r.T_KC[:3, 3], *q)]
                vals += [f"{x:.9g}" for x in (r.cov.reshape(-1) if r.cov is not None else [math.nan] * 36)]
            else:
                vals = [""] * (1 + 7 + 36)
            f.write(",".join([f"{r.t:.6f}"] + vals + [r.status]) + "\n")
    tmp.replace(path)


def table_md(results: dict[str, dict]) -> list[str]:
    """The comparison table (one row per method)."""
    lines = ["| method | RPE trans (m/s) | RPE rot (deg/s) | ATE (m) | NEES mean (per dof) | in 95% | "
             "failures | gross | ms/frame | cpu ms/frame |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, m in results.items():
        ne = m.get("nees")
        nees = f"{ne['mean']:.2f} ({ne['per_dof']:.2f})" if ne else "-"
        in95 = f"{100 * ne['in95']:.1f}%" if ne else "-"
        fails = sum(m["failures"].values())
        f = lambda x, d: "-" if x is None else f"{x:.{d}f}"  # noqa: E731
        lines.append(f"| {name} | {f(m['rpe_trans_m_s'], 4)} | {f(m['rpe_rot_deg_s'], 3)} | {f(m['ate_m'], 4)} | "
                     f"{nees} | "
                     f"{in95} | {fails} | {m['gross']} | {m['ms_per_frame']:.1f} | {m['cpu_ms_mean']:.1f} |")
    return lines


def report_md(title: str, results: dict[str, dict], notes: list[str]) -> str:
    lines = [f"# {title}", ""] + [f"- {n}" for n in notes] + [""] + table_md(results) + [""]
    lines += ["RPE: evo, all frame pairs 1 s apart, error / time span, RMSE. ATE: evo, SE(3) Umeyama alignment "
              "without scale, RMSE. NEES: e^T cov^-1 e of each estimate against the true T_KC (6 dof; mean 6, "
              "per dof 1 when honest), in 95% = share inside the chi-square 6-dof [2.5%, 97.5%] interval "
              f"[{CHI2_6_95[0]:.2f}, {CHI2_6_95[1]:.2f}]. Gross: frames whose error exceeds "
              f"{GROSS_FACTOR:g}x the median. ms/frame: median wall time of the call per frame; cpu ms/frame: mean "
              "CPU time of the process per frame (fairer on a shared machine; above the wall time if a library "
              "uses several threads).", ""]
    for name, m in results.items():
        if m["failures"]:
            lines.append(f"- {name} failures: " + ", ".join(f"{k} {v}" for k, v in sorted(m["failures"].items())))
    return "\n".join(lines) + "\n"


# ============================================================================================
# Command
# ============================================================================================
def add_arguments(parser: argparse.ArgumentParser) -> None:
    def one_line_error(message: str):  # argparse prints the usage too; one line is the contract
        print(f"{parser.prog}: error: {message}", file=sys.stderr)
        sys.exit(2)

    parser.error = one_line_error
    parser.add_argument("input", metavar="INPUT", help="a TUM RGB-D folder or a relnav recording (bag + vehicle.toml)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory (created)")
    parser.add_argument("--compare", choices=["open3d"], help="also run Open3D's RGB-D odometry (Intensity, Hybrid)")
    parser.add_argument("--config", metavar="FILE",
                        help="TOML with VoConfig keys (default: the Kinect profile for TUM folders, else the defaults)")
    parser.add_argument("--prior", choices=["none", "cv"], default="none",
                        help="seed each image with a constant-velocity prediction ('cv'; default none)")
    parser.add_argument("--truth-offset", type=float, default=0.0, metavar="S",
                        help="evaluate against the ground truth at image stamp + S seconds (a clock offset; "
                             f"{FR1_RPY_TRUTH_OFFSET_S:g} for TUM freiburg1_rpy, see tools/bench/vo_real.py)")
    parser.add_argument("--max-frames", type=int, metavar="N", help="only the first N frames")


def vo_config_for(rec: Recording, path: str | None = None):
    """The VO configuration: ``--config`` FILE, else the Kinect profile for TUM folders
    (:func:`frontend.vo_config.kinect_profile`), else the profile of the recording's declared
    camera (:func:`frontend.vo_config.profile_for_camera`: a flight simulated with the Kinect
    camera gets :func:`frontend.vo_config.sim_kinect_profile`, anything else the defaults)."""
    from shared.config import load
    from frontend.vo_config import VoConfig, kinect_profile, profile_for_camera

    if path:
        return load(path, VoConfig)
    return kinect_profile() if rec.kind == "tum" else profile_for_camera(rec.camera)[0]


def _bag_profile(rec: Recording) -> str:
    from frontend.vo_config import profile_for_camera

    return {"kinect-sim": "simulated-Kinect profile"}.get(profile_for_camera(rec.camera)[1], "defaults")


def _limited(it, n):
    for k, x in enumerate(it):
        if n is not None and k >= n:
            return
        yield x


def main(args: argparse.Namespace) -> int:
    from shared.config import ConfigError

    out_dir = Path(args.out)
    if args.max_frames is not None and args.max_frames < 2:
        print("relnav vo: error: --max-frames must be at least 2", file=sys.stderr)
        return 2
    if not math.isfinite(args.truth_offset) or abs(args.truth_offset) > 1.0:
        print("relnav vo: error: --truth-offset must be a number of seconds in [-1, 1]", file=sys.stderr)
        return 2
    try:
        rec = open_recording(args.input)
        cfg = vo_config_for(rec, args.config)
        frames = list(_limited(rec.frames(), args.max_frames))
        if len(frames) < 2:
            raise ValueError(f"{args.input}: fewer than 2 readable RGB-D frames"
                             + (f" ({rec.stats.summary()})" if hasattr(rec.stats, "summary") else ""))
        out_dir.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        recs = run_relnav(frames, rec.camera, cfg, motion_prior=args.prior == "cv")
        wall = time.perf_counter() - t0
    except (ConfigError, ValueError, OSError) as e:
        print(f"relnav vo: error: {e}", file=sys.stderr)
        return 2
    write_trajectory(out_dir / "trajectory.tum", recs)
    write_vo_csv(out_dir / "vo.csv", recs)
    n_ok = sum(r.status == "ok" for r in recs)
    fails = Counter(r.status for r in recs if r.status not in ("ok", "first"))
    notes = list(rec.notes)
    if hasattr(rec.stats, "summary"):
        notes.append("input: " + rec.stats.summary())
    notes.append(f"VO: {'Kinect profile' if rec.kind == 'tum' and not args.config else (args.config or _bag_profile(rec))}, "
                 f"prior {args.prior}")
    print(f"relnav vo: {len(recs)} frames in {wall:.1f} s, {n_ok} estimates, "
          f"{sum(r.new_keyframe for r in recs)} keyframes; no estimate: "
          + (", ".join(f"{k} {v}" for k, v in sorted(fails.items())) or "none"))
    for n in notes:
        print(n)
    title = f"relnav vo {rec.path.name}"
    if rec.truth is None:
        (out_dir / "report.md").write_text(report_md(title, {}, notes + ["no ground truth: no accuracy numbers"]))
        print(f"no ground truth: no accuracy numbers -> {out_dir}")
        return 0
    truth = shift_truth(rec.truth, args.truth_offset)
    notes.append(f"ground truth at image stamp {args.truth_offset:+.3f} s")
    results = {"relnav": evaluate(recs, truth)}
    if args.compare == "open3d":
        for method in ("Intensity", "Hybrid"):
            results[f"open3d {method}"] = evaluate(run_open3d(frames, rec.camera, method), truth, with_nees=False)
    (out_dir / "metrics.json").write_text(json.dumps({"truth_offset_s": args.truth_offset, "methods": results},
                                                     indent=2))
    (out_dir / "report.md").write_text(report_md(title, results, notes))
    print("\n".join(table_md(results)))
    print(f"report: {(out_dir / 'report.md').resolve()}")
    return 0

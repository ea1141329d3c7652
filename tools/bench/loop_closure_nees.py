"""Benchmark: are loop-closure covariances honest? NEES against the simulator's truth, before and after.

    python -m tools.bench.loop_closure_nees [--cases 400] [--seed 0] [--no-legacy] [--csv FILE]

Keyframe pairs are rendered by the simulator (tools/sim: sensor noise, Kinect-like depth noise and
holes) at 320 x 240 (the live flights' resolution) in several worlds (``room`` with two texture
seeds, ``lab``, ``office``) and five revisit geometries (:data:`KINDS`):

- ``revisit``: a second pass near the first: 5-50 cm apart, yaw 12 degrees (1 sigma) apart;
- ``wall``: 0.7-1.6 m in front of one wall, looking at it, the second view shifted 10-40 cm along
  it (point-to-plane ICP constrains only 3 of the 6 dof: the features must do the rest);
- ``far``: from one end of the room looking down its length (depth 4-13 m, beyond the sensor's
  range for the far wall: few close points, noisy depth);
- ``overlap``: a small overlap: yaw 25-35 degrees apart or 50-90 cm sideways;
- ``wide``: the same spot on a wall seen from 0.6-3 m apart, 1.8-3.5 m away, yaw 20-50 degrees
  apart (the loop closures of a flight around a room are like this).

Bodies have roll and pitch of 3 degrees (1 sigma), as a multirotor flying; the keyframes carry
them perturbed by :data:`backend.place_recognition.ROLL_PITCH_SIGMA` (the filter's estimate,
``Keyframe.roll/pitch``). Truth: the 4-DoF pose ``[x, y, z, yaw]`` of node j in node i.

For each method (``legacy``: the covariance relnav used before, the ICP Gauss-Newton information
times a constant 40, with the fixed 15 cm / 5 degree PnP-ICP check; ``joint``: today's
:func:`backend.place_recognition.verify_pair`), over the closures it accepts: the NEES
``e^T C^-1 e`` (4 dof) -- count, mean with the chi-square 95% interval of the mean for that
count, median, 90% and 99% quantiles (chi2(4): 3.36, 7.78, 13.28), the fractions beyond the 95%
and 99% bounds (an honest covariance: 5% and 1%), and the gross errors (> 10 cm or > 3 degrees).
The case generator (:func:`make_cases`) is also used by tests/test_loop_closure_covariance.py.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass

if __name__ == "__main__":  # one core: before numpy / OpenCV / Open3D load their thread pools
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from shared.geometry import pose_from_quat, rot_from_euler_zyx, se3, se3_exp, se3_inv, yaw_of  # noqa: E402
from shared.messages import Keyframe, LoopClosure, RgbdFrame  # noqa: E402
from shared.pose4 import relative as relative4, wrap  # noqa: E402

__all__ = ["KINDS", "WORLDS", "Case", "make_cases", "legacy_closure", "closure_error", "nees_table", "main"]

KINDS = ("revisit", "wall", "far", "overlap", "wide")
#: (layout, texture seed) of the worlds the cases are drawn in.
WORLDS = (("room", 0), ("room", 5), ("lab", 1), ("office", 2))
GROSS_M, GROSS_RAD = 0.10, np.radians(3.0)


@dataclass
class Case:
    """One keyframe pair with its truth: ``truth4 = [x, y, z, yaw]`` of node j in node i (m, rad)."""

    world: str
    kind: str
    kf_i: Keyframe
    kf_j: Keyframe
    truth4: np.ndarray
    T_WBi: np.ndarray
    T_WBj: np.ndarray


def _camera():
    from tools.train_vocabulary import camera_small

    return camera_small()


def _body_pose(rng, p, yaw, tilt_sigma=np.radians(3.0)) -> np.ndarray:
    """T_WB (W NED, B FRD) at position p (m) with heading yaw (rad) and random roll and pitch."""
    return se3(rot_from_euler_zyx(rng.normal(0, tilt_sigma), rng.normal(0, tilt_sigma), yaw), np.asarray(p, float))


def _walls(layout):
    """(point on the wall's centre line at height 0, inward normal, along-wall unit vector, half length) per wall."""
    (x0, x1), (y0, y1) = layout.x_range, layout.y_range
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return [(np.array([x1, cy, 0.0]), np.array([-1.0, 0, 0]), np.array([0, 1.0, 0]), (y1 - y0) / 2),
            (np.array([x0, cy, 0.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), (y1 - y0) / 2),
            (np.array([cx, y1, 0.0]), np.array([0, -1.0, 0]), np.array([1.0, 0, 0]), (x1 - x0) / 2),
            (np.array([cx, y0, 0.0]), np.array([0, 1.0, 0]), np.array([1.0, 0, 0]), (x1 - x0) / 2)]


def _heading(v) -> float:
    return float(np.arctan2(v[1], v[0]))


def _sample_geometry(kind: str, layout, rng) -> tuple[np.ndarray, np.ndarray] | None:
    """Body poses (T_WBi, T_WBj) for one revisit geometry, or None if the draw left the free space."""
    def free(p, m=0.35):
        return layout.is_free(p, margin=m)

    if kind in ("revisit", "overlap"):
        p = np.array([rng.uniform(*layout.x_range), rng.uniform(*layout.y_range), -rng.uniform(0.8, 2.0)])
        yaw = rng.uniform(-np.pi, np.pi)
        if kind == "revisit":
            a, r = rng.uniform(-np.pi, np.pi), rng.uniform(0.05, 0.5)
            q = p + np.array([r * np.cos(a), r * np.sin(a), rng.normal(0, 0.1)])
            yaw_j = yaw + rng.normal(0, np.radians(12.0))
        elif rng.random() < 0.5:
            q = p + np.array([0.0, 0.0, rng.normal(0, 0.1)]) + rng.normal(0, 0.1) * np.r_[np.cos(yaw), np.sin(yaw), 0]
            yaw_j = yaw + rng.choice([-1, 1]) * np.radians(rng.uniform(25.0, 35.0))
        else:
            side = np.array([-np.sin(yaw), np.cos(yaw), 0.0]) * rng.choice([-1, 1]) * rng.uniform(0.5, 0.9)
            q = p + side + np.array([0.0, 0.0, rng.normal(0, 0.1)])
            yaw_j = yaw + rng.normal(0, np.radians(8.0))
    elif kind == "wall":
        o, n, u, half = _walls(layout)[rng.integers(4)]
        d = rng.uniform(0.7, 1.6)
        s = rng.uniform(-half + 0.8, half - 0.8)
        p = o + d * n + s * u + np.array([0.0, 0.0, -rng.uniform(1.0, 2.0)])
        yaw = _heading(-n) + rng.normal(0, np.radians(8.0))
        q = p + rng.choice([-1, 1]) * rng.uniform(0.1, 0.4) * u + rng.normal(0, 0.08) * n + [0, 0, rng.normal(0, 0.05)]
        yaw_j = yaw + rng.normal(0, np.radians(5.0))
    elif kind == "far":
        # near one of the two short walls, looking down the room's length
        (x0, x1), (y0, y1) = layout.x_range, layout.y_range
        along_x = (x1 - x0) >= (y1 - y0)
        end = rng.choice([-1, 1])
        back = rng.uniform(0.6, 1.4)
        if along_x:
            p = np.array([x1 - back if end > 0 else x0 + back, rng.uniform(y0 + 0.8, y1 - 0.8), 0.0])
            yaw = (np.pi if end > 0 else 0.0) + rng.normal(0, np.radians(12.0))
        else:
            p = np.array([rng.uniform(x0 + 0.8, x1 - 0.8), y1 - back if end > 0 else y0 + back, 0.0])
            yaw = (-np.pi / 2 if end > 0 else np.pi / 2) + rng.normal(0, np.radians(12.0))
        p[2] = -rng.uniform(1.0, 2.0)
        a, r = rng.uniform(-np.pi, np.pi), rng.uniform(0.1, 0.5)
        q = p + np.array([r * np.cos(a), r * np.sin(a), rng.normal(0, 0.08)])
        yaw_j = yaw + rng.normal(0, np.radians(8.0))
    elif kind == "wide":
        # two views of the same spot on a wall from 0.6-3 m apart (yaw 20-50 degrees apart)
        o, n, u, half = _walls(layout)[rng.integers(4)]
        target = o + rng.uniform(-half + 1.0, half - 1.0) * u + np.array([0.0, 0.0, -rng.uniform(0.8, 2.0)])
        dist = rng.uniform(1.8, 3.5)
        a = rng.uniform(-np.radians(45), np.radians(45))
        da = rng.choice([-1, 1]) * np.radians(rng.uniform(20.0, 50.0))

        def view(ang, d):
            direction = np.cos(ang) * n + np.sin(ang) * u
            c = target + d * direction
            c[2] = target[2] + rng.normal(0, 0.2)
            return c, _heading(target - c) + rng.normal(0, np.radians(5.0))

        p, yaw = view(a, dist)
        q, yaw_j = view(a + da, dist + rng.uniform(-0.5, 0.5))
    else:
        raise ValueError(f"unknown case kind {kind!r}; known: {', '.join(KINDS)}")
    if not (free(p) and free(q)):
        return None
    return _body_pose(rng, p, yaw), _body_pose(rng, q, yaw_j)


def _keyframe(node: int, rgb, depth, T_WB, cam, T_BC, roll_pitch_err) -> Keyframe:
    from shared.geometry import euler_zyx_from_rot

    roll, pitch, _ = euler_zyx_from_rot(T_WB[:3, :3])
    f = RgbdFrame.from_arrays(0.0, rgb, depth)
    return Keyframe(node=node, t=float(node), roll=float(roll + roll_pitch_err[0]),
                    pitch=float(pitch + roll_pitch_err[1]),
                    fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, width=cam.width, height=cam.height,
                    T_BC=T_BC.ravel().tolist(), color=f.color, depth=f.depth)


def make_cases(n: int, seed: int = 0, worlds=WORLDS, kinds=KINDS, roll_pitch_sigma: float | None = None,
               min_valid_depth: float = 0.3) -> list[Case]:
    """``n`` rendered keyframe pairs, spread evenly over ``worlds`` x ``kinds`` (deterministic in
    ``seed``). The keyframes' roll and pitch are the truth plus N(0, ``roll_pitch_sigma``^2)
    (default: the place recogniser's :data:`ROLL_PITCH_SIGMA`). Views with less than
    ``min_valid_depth`` of their pixels with depth are redrawn."""
    from backend.place_recognition import ROLL_PITCH_SIGMA
    from tools.sim.layouts import get_layout
    from tools.sim.render import Renderer
    from tools.sim.world import build_world

    sig = ROLL_PITCH_SIGMA if roll_pitch_sigma is None else float(roll_pitch_sigma)
    cam = _camera()
    T_BC = pose_from_quat(cam.p_BC, cam.q_BC_xyzw)
    combos = [(w, k) for w in worlds for k in kinds]
    per = [n // len(combos) + (1 if c < n % len(combos) else 0) for c in range(len(combos))]
    out: list[Case] = []
    renderers: dict = {}
    for c, ((name, wseed), kind) in enumerate(combos):
        if per[c] == 0:
            continue
        if (name, wseed) not in renderers:
            renderers[(name, wseed)] = Renderer(build_world(name, seed=wseed), cam)
        r = renderers[(name, wseed)]
        layout = get_layout(name)
        rng = np.random.default_rng([seed, c, 7])
        got = 0
        for _ in range(200 * per[c]):
            if got == per[c]:
                break
            g = _sample_geometry(kind, layout, rng)
            if g is None:
                continue
            T_WBi, T_WBj = g
            rgb_i, d_i = r.render_sensor(T_WBi @ T_BC, rng)
            rgb_j, d_j = r.render_sensor(T_WBj @ T_BC, rng)
            if np.mean(np.isfinite(d_i)) < min_valid_depth or np.mean(np.isfinite(d_j)) < min_valid_depth:
                continue
            kf_i = _keyframe(2 * len(out), rgb_i, d_i, T_WBi, cam, T_BC, rng.normal(0, sig, 2))
            kf_j = _keyframe(2 * len(out) + 1, rgb_j, d_j, T_WBj, cam, T_BC, rng.normal(0, sig, 2))
            a = np.r_[T_WBi[:3, 3], yaw_of(T_WBi[:3, :3])]
            b = np.r_[T_WBj[:3, 3], yaw_of(T_WBj[:3, :3])]
            out.append(Case(f"{name}-{wseed}", kind, kf_i, kf_j, relative4(a, b), T_WBi, T_WBj))
            got += 1
    return out


# ---------------------------------------------------------------------------------------------
# The covariance relnav used before (main until this change), kept here as the reference "before".
# ---------------------------------------------------------------------------------------------
_LEGACY_INFLATION = 40.0


def legacy_closure(kf_i: Keyframe, f_i, kf_j: Keyframe, f_j, min_inliers: int = 25, ratio: float = 0.8,
                   icp_max_dist: float = 0.08) -> LoopClosure | None:
    """The loop closure i -> j as relnav computed it before: PnP-RANSAC, Open3D point-to-plane ICP,
    the fixed 15 cm / 5 degree PnP-ICP agreement check, and the ICP Gauss-Newton information
    times 40 as covariance (6-DoF), mapped to 4-DoF by a numerical Jacobian."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    from backend import place_recognition as PR

    if len(f_i.desc) < min_inliers or len(f_j.desc) < min_inliers:
        return None
    m = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(f_j.desc, f_i.desc, k=2)
    pairs = [(a.queryIdx, a.trainIdx) for a, *b in m if b and a.distance < ratio * b[0].distance]
    pairs = [(qj, ti) for qj, ti in pairs if np.isfinite(f_i.depth[ti])]
    if len(pairs) < min_inliers:
        return None
    qj, ti = np.array(pairs).T
    K_i, K_j = PR._K(kf_i), PR._K(kf_j)
    X_i = PR._backproject(f_i.uv[ti], f_i.depth[ti], K_i)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(X_i, f_j.uv[qj].astype(np.float64), K_j, None, iterationsCount=300,
                                            reprojectionError=3.0, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < min_inliers:
        return None
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(X_i[inl], f_j.uv[qj][inl].astype(np.float64), K_j, None, rvec, tvec)
    T = se3_inv(se3(cv2.Rodrigues(rvec)[0], tvec.ravel()))
    _, d_i = PR.keyframe_images(kf_i)
    _, d_j = PR.keyframe_images(kf_j)

    def cloud(depth, K, step=4, zmax=4.0):
        r, c = np.mgrid[0:depth.shape[0]:step, 0:depth.shape[1]:step]
        z = depth[r, c]
        ok = np.isfinite(z) & (z < zmax)
        return PR._backproject(np.column_stack([c[ok], r[ok]]).astype(float), z[ok], K)

    P_j, P_i = cloud(d_j, K_j), cloud(d_i, K_i)
    if len(P_j) < 100 or len(P_i) < 100:
        return None
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P_j))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P_i))
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.1, max_nn=30))
    reg = o3d.pipelines.registration.registration_icp(
        src, tgt, icp_max_dist, T, o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=30))
    if reg.fitness < 0.3:
        return None
    T_icp = np.asarray(reg.transformation)
    d = se3_inv(T) @ T_icp
    if np.linalg.norm(d[:3, 3]) > 0.15 or np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))) > 5:
        return None
    R, t = T_icp[:3, :3], T_icp[:3, 3]
    N = np.asarray(tgt.normals)
    Pw = P_j @ R.T + t
    dist, idx = cKDTree(P_i).query(Pw, distance_upper_bound=icp_max_dist)
    okc = np.isfinite(dist)
    if okc.sum() < 50:
        return None
    p, q, n = P_j[okc], P_i[idx[okc]], N[idx[okc]]
    res = np.einsum("ij,ij->i", n, Pw[okc] - q)
    nR = n @ R
    J = np.column_stack([np.cross(p, nR), nR])
    info = J.T @ J / max(float(np.mean(res ** 2)), 1e-8)
    try:
        cov6 = np.linalg.inv(info) * _LEGACY_INFLATION
    except np.linalg.LinAlgError:
        return None
    cov6 = 0.5 * (cov6 + cov6.T)
    T_BC = np.asarray(kf_i.T_BC, float).reshape(4, 4)

    def rel4(Tc):
        def T_NB(kf):
            return se3(rot_from_euler_zyx(kf.roll, kf.pitch, 0.0), np.zeros(3))
        Tn = T_NB(kf_i) @ T_BC @ Tc @ se3_inv(T_BC) @ se3_inv(T_NB(kf_j))
        return np.array([*Tn[:3, 3], yaw_of(Tn[:3, :3])]), Tn

    p4, Tn = rel4(T_icp)
    if np.degrees(np.arccos(np.clip(Tn[2, 2], -1, 1))) > 5.0:
        return None
    Jn = np.zeros((4, 6))
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = 1e-6
        dp = rel4(T_icp @ se3_exp(xi))[0] - p4
        dp[3] = wrap(dp[3])
        Jn[:, k] = dp / 1e-6
    C4 = Jn @ cov6 @ Jn.T
    C4 = 0.5 * (C4 + C4.T) + np.eye(4) * 1e-10
    return LoopClosure(from_node=kf_i.node, to_node=kf_j.node, translation=p4[:3].tolist(), yaw=float(p4[3]),
                       covariance=C4.ravel().tolist(), source="place-recognition", id=1)


def closure_error(lc: LoopClosure, truth4: np.ndarray) -> tuple[np.ndarray, float]:
    """(error ``[dx, dy, dz, dyaw]`` of a loop closure against the truth, its NEES)."""
    e = np.r_[lc.translation, lc.yaw] - truth4
    e[3] = wrap(e[3])
    return e, float(e @ np.linalg.solve(lc.matrix(), e))


def nees_table(rows: list[tuple[str, str, float, bool]], dof: int = 4) -> list[str]:
    """Markdown table of NEES statistics; rows are ``(method, group, nees, gross)`` per accepted closure."""
    from scipy.stats import chi2

    lines = ["| method | cases | closures | mean NEES (95% interval) | median | 90% | 99% | > chi2 95% | > chi2 99% "
             "| gross |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    b95, b99 = chi2.ppf(0.95, dof), chi2.ppf(0.99, dof)
    groups: dict = {}
    for meth, grp, v, gross in rows:
        groups.setdefault((meth, grp), []).append((v, gross))
    for (meth, grp), vals in groups.items():
        v = np.array([x for x, _ in vals if np.isfinite(x)])
        g = sum(1 for _, x in vals if x)
        if len(v) == 0:
            lines.append(f"| {meth} | {grp} | 0 | - | - | - | - | - | - | {g} |")
            continue
        lo, hi = chi2.ppf([0.025, 0.975], dof * len(v)) / len(v)
        lines.append(f"| {meth} | {grp} | {len(v)} | {v.mean():.2f} ({lo:.2f}-{hi:.2f}) | {np.median(v):.2f} | "
                     f"{np.quantile(v, 0.9):.2f} | {np.quantile(v, 0.99):.2f} | {np.mean(v > b95):.1%} | "
                     f"{np.mean(v > b99):.1%} | {g} |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=400, help="rendered keyframe pairs (spread over worlds x kinds)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-legacy", action="store_true", help="only today's covariance")
    ap.add_argument("--csv", default=None, help="write one row per case and method here")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    from backend import place_recognition as PR

    t0 = time.perf_counter()
    cases = make_cases(args.cases, args.seed)
    print(f"{len(cases)} cases rendered in {time.perf_counter() - t0:.0f} s", flush=True)
    from collections import Counter

    reasons: Counter = Counter()
    methods = {"joint": lambda c, fi, fj: PR.closure_from_pair(c.kf_i, fi, c.kf_j, fj, lc_id=1, reasons=reasons)}
    if not args.no_legacy:
        methods = {"legacy": lambda c, fi, fj: legacy_closure(c.kf_i, fi, c.kf_j, fj), **methods}
    rows, csv_rows = [], []
    times = {m: [] for m in methods}
    accepted = {m: {} for m in methods}
    for c in cases:
        fi, fj = PR.keyframe_features(c.kf_i), PR.keyframe_features(c.kf_j)
        for name, fn in methods.items():
            t = time.perf_counter()
            lc = fn(c, fi, fj)
            times[name].append(time.perf_counter() - t)
            acc = accepted[name].setdefault(c.kind, [0, 0])
            acc[1] += 1
            if lc is None:
                csv_rows.append((name, c.world, c.kind, 0, *[np.nan] * 5))
                continue
            acc[0] += 1
            e, v = closure_error(lc, c.truth4)
            gross = bool(np.linalg.norm(e[:3]) > GROSS_M or abs(e[3]) > GROSS_RAD)
            rows += [(name, "all", v, gross), (name, c.kind, v, gross)]
            csv_rows.append((name, c.world, c.kind, 1, *e, v))
    print(f"\nNEES of the accepted loop closures (4 dof) against truth, {len(cases)} rendered keyframe pairs, "
          f"seed {args.seed}\n")
    rows.sort(key=lambda r: (r[0] != "legacy", r[1] != "all", KINDS.index(r[1]) if r[1] in KINDS else -1))
    print("\n".join(nees_table(rows)))
    print("\naccepted per kind: " + "; ".join(
        f"{m}: " + ", ".join(f"{k} {a}/{n}" for k, (a, n) in accepted[m].items()) for m in methods))
    print("joint: how the pairs ended: " + ", ".join(f"{k} {v}" for k, v in reasons.most_common()))
    print("median time per pair: " + ", ".join(f"{m} {1e3 * np.median(t):.0f} ms" for m, t in times.items()))
    if args.csv:
        with open(args.csv, "w") as fh:
            fh.write("method,world,kind,accepted,ex,ey,ez,eyaw,nees\n")
            for r in csv_rows:
                fh.write(",".join(str(x) for x in r) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

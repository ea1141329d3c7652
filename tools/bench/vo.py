"""Benchmark: relnav's keyframe RGB-D VO beside Open3D's RGB-D odometry on rendered frame pairs.

    python -m tools.bench.vo [--pairs 40] [--seed 0] [--no-open3d]

Pairs (keyframe image, current image) are rendered in the simulator's room (tools.sim) at
random free poses; the current camera is moved from the keyframe camera by a random rotation
and translation whose sizes are the gap level times (0.3 m, 20 deg), levels 0.05 (inside a
dense method's convergence basin), 1/3, 2/3 and 1, each size drawn in [0.5, 1] x the level.
Images carry the sensor model (grey noise, Kinect-like depth noise, holes) and the current image
has motion blur (exposure 8 ms at 1.5 m/s and 1.5 rad/s in random directions).

Methods: relnav without a prior; relnav with a filter-like prior (truth perturbed by 1 deg and
2 cm per axis: its LK fast path, no ORB); Open3D Intensity and Hybrid from the identity.
Per method and gap level: failures (no estimate), gross errors (> 10 cm or > 5 deg), median and
95th percentile of the translation (cm) and rotation (deg) errors over the returned estimates,
and milliseconds per frame on one core (cv2.setNumThreads(1), OMP_NUM_THREADS=1): wall clock
("ms/frame") and the process's CPU time ("cpu ms", which on a shared machine is the fairer
number; it exceeds the wall time if a library uses more than one thread). relnav's
time is the call for the current image (detection, matching, PnP, refinement, image checks);
making a keyframe costs about the same and happens once per several images.
Then the NEES table of relnav's covariance: mean and median of ``e^T cov^-1 e`` with
``e = Log(T_true^-1 T_est)`` (6-DoF, and its rotation and translation 3-DoF parts), and the share
inside the chi-square 95% bound. An honest covariance gives a mean near 6 (3 for the parts).

Last, a rendered 15 Hz sequence (a circle flown forward at 0.5 m/s, :func:`circle_trajectory`)
through one KeyframeVO, keyframes switching as they would in flight: estimates, failures,
keyframes, median errors, NEES and mean CPU time per frame, without and with the prior.

The pair generator (:func:`sample_pairs`) is also used by the tests.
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

import numpy as np  # noqa: E402

from shared.config import CameraConfig  # noqa: E402
from shared.geometry import R_B_OPTICAL_FORWARD, rot_from_euler_zyx, se3, se3_exp, se3_inv, se3_log

__all__ = ["Pair", "sample_pairs", "pose_error", "nees", "run_relnav", "run_open3d", "main"]

MAX_TRANS = 0.3  # m, largest frame-to-keyframe gap
MAX_ROT = np.radians(20.0)  # rad
GROSS_TRANS = 0.10  # m
GROSS_ROT = np.radians(5.0)  # rad


@dataclass
class Pair:
    """Keyframe and current images with the truth ``T_CrC`` (current camera in keyframe camera)."""

    T_WCr: np.ndarray
    T_CrC: np.ndarray
    rgb_r: np.ndarray
    depth_r: np.ndarray
    rgb_c: np.ndarray
    depth_c: np.ndarray
    level: float


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def random_camera_pose(layout, rng: np.random.Generator, margin: float = 0.8) -> np.ndarray:
    """A free camera pose T_WC in the room: height 0.7-2.0 m, any heading, roll/pitch ~ 5 deg."""
    for _ in range(1000):
        p = np.array([rng.uniform(*layout.x_range), rng.uniform(*layout.y_range), -rng.uniform(0.7, 2.0)])
        if layout.is_free(p, margin):
            R_WB = rot_from_euler_zyx(rng.normal(0, 0.08), rng.normal(0, 0.08), rng.uniform(-np.pi, np.pi))
            return se3(R_WB @ R_B_OPTICAL_FORWARD, p)
    raise RuntimeError("no free pose found in the layout")


def random_motion(level: float, rng: np.random.Generator) -> np.ndarray:
    """T_CrC with rotation angle ``level * U(0.5, 1) * 20 deg`` and translation ``level * U(0.5, 1) * 0.3 m``."""
    ang = level * rng.uniform(0.5, 1.0) * MAX_ROT
    dist = level * rng.uniform(0.5, 1.0) * MAX_TRANS
    xi = np.concatenate([ang * _random_unit(rng), np.zeros(3)])
    T = se3_exp(xi)
    T[:3, 3] = dist * _random_unit(rng)
    return T


def sample_pairs(renderer, n: int, level: float, rng: np.random.Generator, blur: bool = True,
                 noise: bool = True, min_valid_depth: float = 0.6) -> list[Pair]:
    """n rendered pairs at one gap level (fraction of 0.3 m / 20 deg). Keyframe views with less
    than ``min_valid_depth`` valid depth (e.g. facing a wall closer than depth_min) are redrawn."""
    layout = renderer.world.layout
    out: list[Pair] = []
    while len(out) < n:
        T_WCr = random_camera_pose(layout, rng)
        T_CrC = random_motion(level, rng)
        T_WC = T_WCr @ T_CrC
        if not layout.is_free(T_WC[:3, 3], 0.5):
            continue
        if noise:
            rgb_r, depth_r = renderer.render_sensor(T_WCr, rng)
            T_end = None
            if blur:
                dt = renderer.camera.exposure_s
                T_end = T_WC @ se3_exp(np.concatenate([1.5 * dt * _random_unit(rng), 1.5 * dt * _random_unit(rng)]))
            rgb_c, depth_c = renderer.render_sensor(T_WC, rng, T_end)
        else:
            rgb_r, depth_r = renderer.render(T_WCr)
            rgb_c, depth_c = renderer.render(T_WC)
        if np.mean(np.isfinite(depth_r)) < min_valid_depth or np.mean(np.isfinite(depth_c)) < min_valid_depth:
            continue
        if blur and noise:
            # render_sensor blurs from T_WC to T_end: the mid-exposure pose is the one to recover
            T_CrC = se3_inv(T_WCr) @ T_WC @ se3_exp(0.5 * se3_log(se3_inv(T_WC) @ T_end))
        out.append(Pair(T_WCr, T_CrC, rgb_r, depth_r, rgb_c, depth_c, level))
    return out


def pose_error(T_true: np.ndarray, T_est: np.ndarray) -> np.ndarray:
    """``e = Log(T_true^-1 T_est)`` in [omega, v] (the VO's right-perturbation convention)."""
    return se3_log(se3_inv(T_true) @ T_est)


def nees(e: np.ndarray, cov: np.ndarray) -> tuple[float, float, float]:
    """(6-DoF, rotation 3-DoF, translation 3-DoF) normalised estimation error squared."""
    full = float(e @ np.linalg.solve(cov, e))
    rot = float(e[:3] @ np.linalg.solve(cov[:3, :3], e[:3]))
    tra = float(e[3:] @ np.linalg.solve(cov[3:, 3:], e[3:]))
    return full, rot, tra


def noisy_prior(T_CrC: np.ndarray, rng: np.random.Generator, sigma_rot: float = np.radians(1.0),
                sigma_trans: float = 0.02) -> np.ndarray:
    """A filter-like prediction: the truth perturbed by N(0, 1 deg) per axis and N(0, 2 cm) per axis."""
    return T_CrC @ se3_exp(np.concatenate([rng.normal(0, sigma_rot, 3), rng.normal(0, sigma_trans, 3)]))


def run_relnav(pairs: list[Pair], camera: CameraConfig, config=None,
               prior_rng: np.random.Generator | None = None) -> list[dict]:
    """relnav's KeyframeVO on each pair (a fresh instance: keyframe image, then current image).
    With ``prior_rng``, each current image gets a :func:`noisy_prior` of its truth."""
    from frontend.vo import KeyframeVO

    rows = []
    for p in pairs:
        prior = noisy_prior(p.T_CrC, prior_rng) if prior_rng is not None else None
        vo = KeyframeVO(camera, config)
        t0 = time.perf_counter()
        vo.process_arrays(0.0, p.rgb_r, p.depth_r)
        t1, c1 = time.perf_counter(), time.process_time()
        res = vo.process_arrays(0.1, p.rgb_c, p.depth_c, T_CrC_prior=prior)
        t2, c2 = time.perf_counter(), time.process_time()
        row = {"level": p.level, "ms": 1e3 * (t2 - t1), "cpu_ms": 1e3 * (c2 - c1), "ms_kf": 1e3 * (t1 - t0),
               "failure": res.failure}
        if res.ok:
            e = pose_error(p.T_CrC, res.T_CrC)
            row.update(e=e, cov=res.cov, n_inliers=res.n_inliers)
        rows.append(row)
    return rows


def run_open3d(pairs: list[Pair], camera: CameraConfig, method: str) -> list[dict]:
    """Open3D's multi-scale RGB-D odometry (``Intensity`` or ``Hybrid``) from the identity.

    Source = current image, target = keyframe image, so the result maps current-camera points
    into the keyframe camera: it is T_CrC. Depth is passed in millimetres (uint16) as RgbdFrame
    carries it; depth_max is the camera's.
    """
    import open3d as o3d
    from open3d.t.pipelines import odometry as odo

    K = o3d.core.Tensor(camera.K, o3d.core.Dtype.Float64)
    m = {"Intensity": odo.Method.Intensity, "Hybrid": odo.Method.Hybrid}[method]
    crit = [odo.OdometryConvergenceCriteria(20), odo.OdometryConvergenceCriteria(10),
            odo.OdometryConvergenceCriteria(5)]

    def rgbd(rgb, depth):
        d = np.where(np.isfinite(depth), np.round(depth * 1000.0), 0).astype(np.uint16)
        return o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(np.ascontiguousarray(rgb)),
                                        o3d.t.geometry.Image(d))

    rows = []
    for p in pairs:
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            res = odo.rgbd_odometry_multi_scale(rgbd(p.rgb_c, p.depth_c), rgbd(p.rgb_r, p.depth_r), K,
                                                o3d.core.Tensor(np.eye(4)), 1000.0, camera.depth_max, crit, m)
            T = res.transformation.numpy()
            ok = bool(np.all(np.isfinite(T)) and res.fitness > 0)
        except RuntimeError:  # "Singular 6x6 linear system detected, tracking failed."
            ok = False
        t1, c1 = time.perf_counter(), time.process_time()
        row = {"level": p.level, "ms": 1e3 * (t1 - t0), "cpu_ms": 1e3 * (c1 - c0), "failure": None}
        if ok:
            row["e"] = pose_error(p.T_CrC, T)
        else:
            row["failure"] = "no result"
        rows.append(row)
    return rows


def circle_trajectory(n: int, rate_hz: float, speed: float = 0.5, radius: float = 1.0,
                      centre=(-0.5, -0.5), height: float = 1.2) -> list[np.ndarray]:
    """n camera poses T_WC at rate_hz on a horizontal circle (NED) flown forward at ``speed``
    (m/s), camera looking along the motion, with a gentle height, roll and pitch oscillation."""
    out = []
    for k in range(n):
        t = k / rate_hz
        a = speed * t / radius
        p = np.array([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a),
                      -(height + 0.15 * np.sin(0.7 * t))])
        R_WB = rot_from_euler_zyx(0.05 * np.sin(1.3 * t), 0.04 * np.sin(0.9 * t), a + np.pi / 2)
        out.append(se3(R_WB @ R_B_OPTICAL_FORWARD, p))
    return out


def run_sequence(renderer, n: int, rng: np.random.Generator, with_prior: bool) -> dict:
    """KeyframeVO through a rendered 15 Hz sequence (noise, holes, motion blur): every estimate
    against the truth relative to its keyframe, NEES, keyframes, failures and CPU time per frame."""
    from frontend.vo import KeyframeVO

    cam = renderer.camera
    poses = circle_trajectory(n + 1, cam.rate_hz)
    vo = KeyframeVO(cam)
    T_WCr = None
    errs, nees6, cpu = [], [], []
    n_fail = 0
    for k in range(n):
        T_end = poses[k] @ se3_exp(cam.exposure_s * cam.rate_hz * se3_log(se3_inv(poses[k]) @ poses[k + 1]))
        rgb, depth = renderer.render_sensor(poses[k], rng, T_end)
        T_mid = poses[k] @ se3_exp(0.5 * se3_log(se3_inv(poses[k]) @ T_end))
        prior = None
        if with_prior and T_WCr is not None:
            prior = noisy_prior(se3_inv(T_WCr) @ T_mid, rng)
        c0 = time.process_time()
        res = vo.process_arrays(k / cam.rate_hz, rgb, depth, T_CrC_prior=prior)
        cpu.append(1e3 * (time.process_time() - c0))
        if res.ok:
            e = pose_error(se3_inv(T_WCr) @ T_mid, res.T_CrC)
            errs.append(e)
            nees6.append(nees(e, res.cov)[0])
        elif k > 0:
            n_fail += 1
        if res.new_keyframe:
            T_WCr = T_mid
    errs = np.array(errs)
    return {"frames": n, "estimates": len(errs), "failures": n_fail, "keyframes": vo.counts["keyframe"],
            "t_med": float(np.median(np.linalg.norm(errs[:, 3:], axis=1)) * 100),
            "r_med": float(np.degrees(np.median(np.linalg.norm(errs[:, :3], axis=1)))),
            "nees_mean": float(np.mean(nees6)), "nees_median": float(np.median(nees6)),
            "in95": float(np.mean(np.array(nees6) < 12.592)), "cpu_ms": float(np.mean(cpu)),
            "fps": 1e3 / float(np.mean(cpu))}


def summarize(rows: list[dict]) -> dict:
    """Failure and gross-error rates, median / p95 errors (cm, deg) and median ms per frame."""
    n = len(rows)
    got = [r for r in rows if "e" in r]
    te = np.array([np.linalg.norm(r["e"][3:]) for r in got]) * 100.0
    re = np.degrees(np.array([np.linalg.norm(r["e"][:3]) for r in got]))
    gross = int(np.count_nonzero((te > GROSS_TRANS * 100) | (re > np.degrees(GROSS_ROT)))) if got else 0
    q = lambda a, p: float(np.percentile(a, p)) if a.size else float("nan")  # noqa: E731
    return {"n": n, "fail": (n - len(got)) / n, "gross": gross / n, "t_med": q(te, 50), "t_p95": q(te, 95),
            "r_med": q(re, 50), "r_p95": q(re, 95), "ms": float(np.median([r["ms"] for r in rows])),
            "cpu_ms": float(np.median([r["cpu_ms"] for r in rows]))}


def nees_table(rows: list[dict]) -> dict:
    got = [r for r in rows if "e" in r and "cov" in r]
    v = np.array([nees(r["e"], r["cov"]) for r in got]) if got else np.zeros((0, 3))
    chi6, chi3 = 12.592, 7.815  # chi-square 95% quantiles, 6 and 3 dof
    return {"n": len(got), "mean": float(v[:, 0].mean()) if got else float("nan"),
            "median": float(np.median(v[:, 0])) if got else float("nan"),
            "rot_mean": float(v[:, 1].mean()) if got else float("nan"),
            "trans_mean": float(v[:, 2].mean()) if got else float("nan"),
            "in95": float(np.mean(v[:, 0] < chi6)) if got else float("nan"),
            "rot_in95": float(np.mean(v[:, 1] < chi3)) if got else float("nan")}


def make_renderer(seed: int = 0, exposure_s: float = 0.008):
    """The simulator's room (seed) and a default camera with motion-blur exposure."""
    import msgspec

    from tools.sim.render import Renderer
    from tools.sim.world import build_world

    camera = msgspec.structs.replace(CameraConfig(), exposure_s=exposure_s)
    return Renderer(build_world("room", seed=seed), camera, nthreads=1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench.vo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=40, help="pairs per gap level (default 40)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-open3d", action="store_true", help="only relnav's VO")
    args = ap.parse_args(argv)
    if args.pairs < 1:
        print("--pairs must be at least 1", file=sys.stderr)
        return 2

    import cv2

    cv2.setNumThreads(1)
    renderer = make_renderer(args.seed)
    camera = renderer.camera
    rng = np.random.default_rng(args.seed)
    levels = (0.05, 1 / 3, 2 / 3, 1.0)
    print(f"rendering {args.pairs} pairs x {len(levels)} gap levels at {camera.width}x{camera.height} ...",
          file=sys.stderr)
    pairs = {lv: sample_pairs(renderer, args.pairs, lv, rng) for lv in levels}

    prior_rng = np.random.default_rng(args.seed + 1)
    methods = {"relnav": lambda ps: run_relnav(ps, camera),
               "relnav + prior": lambda ps: run_relnav(ps, camera, prior_rng=prior_rng)}
    if not args.no_open3d:
        methods["open3d-Intensity"] = lambda ps: run_open3d(ps, camera, "Intensity")
        methods["open3d-Hybrid"] = lambda ps: run_open3d(ps, camera, "Hybrid")
    results = {name: {lv: fn(pairs[lv]) for lv in levels} for name, fn in methods.items()}

    print(f"\nVO accuracy and speed, {args.pairs} pairs per gap, noise + blur, one core")
    print(f"{'method':18s} {'gap (m / deg)':>14s} {'fail':>6s} {'gross':>6s} {'t med cm':>9s} {'t p95 cm':>9s} "
          f"{'r med deg':>10s} {'r p95 deg':>10s} {'ms/frame':>9s} {'cpu ms':>7s}")
    for name, by_level in results.items():
        for lv in levels + ("all",):
            rows = by_level[lv] if lv != "all" else [r for v in by_level.values() for r in v]
            s = summarize(rows)
            gap = f"{MAX_TRANS * lv:.2f} / {np.degrees(MAX_ROT) * lv:4.1f}" if lv != "all" else "all"
            print(f"{name:18s} {gap:>14s} {s['fail']:6.1%} {s['gross']:6.1%} {s['t_med']:9.3f} {s['t_p95']:9.3f} "
                  f"{s['r_med']:10.3f} {s['r_p95']:10.3f} {s['ms']:9.1f} {s['cpu_ms']:7.1f}")
    kf_ms = float(np.median([r["ms_kf"] for v in results["relnav"].values() for r in v]))
    print(f"(relnav keyframe image: {kf_ms:.1f} ms median; gap = largest translation / rotation of the level,"
          " sizes drawn in [0.5, 1] x that)")

    print("\nrelnav VO covariance NEES (ideal: mean 6 for 6-DoF, 3 for rotation / translation; 95% inside)")
    print(f"{'gap (m / deg)':>14s} {'n':>4s} {'mean':>6s} {'median':>7s} {'rot':>6s} {'trans':>6s} "
          f"{'in95':>6s} {'rot in95':>9s}")
    for lv in levels + ("all",):
        rows = results["relnav"][lv] if lv != "all" else [r for v in results["relnav"].values() for r in v]
        t = nees_table(rows)
        if t["n"] == 0:
            continue
        gap = f"{MAX_TRANS * lv:.2f} / {np.degrees(MAX_ROT) * lv:4.1f}" if lv != "all" else "all"
        print(f"{gap:>14s} {t['n']:4d} {t['mean']:6.2f} {t['median']:7.2f} {t['rot_mean']:6.2f} "
              f"{t['trans_mean']:6.2f} {t['in95']:6.1%} {t['rot_in95']:9.1%}")

    n_seq = max(30, 3 * args.pairs)
    print(f"\nrelnav on a rendered {camera.rate_hz:g} Hz sequence ({n_seq} frames, circle at 0.5 m/s, noise + blur;"
          " errors against the truth relative to each estimate's keyframe; cpu ms = mean over all frames,"
          " keyframes included)")
    print(f"{'method':18s} {'estimates':>9s} {'fail':>5s} {'keyframes':>9s} {'t med cm':>9s} {'r med deg':>10s} "
          f"{'NEES mean':>9s} {'median':>7s} {'in95':>6s} {'cpu ms':>7s} {'fps':>6s}")
    for name, with_prior in (("relnav", False), ("relnav + prior", True)):
        q = run_sequence(renderer, n_seq, np.random.default_rng(args.seed + 2), with_prior)
        print(f"{name:18s} {q['estimates']:9d} {q['failures']:5d} {q['keyframes']:9d} {q['t_med']:9.3f} "
              f"{q['r_med']:10.3f} {q['nees_mean']:9.2f} {q['nees_median']:7.2f} {q['in95']:6.1%} "
              f"{q['cpu_ms']:7.1f} {q['fps']:6.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

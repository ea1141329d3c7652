"""Benchmark: relnav's keyframe VO on a real RGB-D recording beside Open3D's RGB-D odometry.

    python -m tools.bench.vo_real DATA [--truth-offset S] [--no-open3d] [--ablation]
    python -m tools.bench.vo_real DATA --calibrate [--cov-only]

DATA: a TUM RGB-D folder with ground truth (e.g. the benchmark's freiburg1_rpy). All methods run
on the same frames in one process, one core (OMP_NUM_THREADS=1, cv2.setNumThreads(1)), so their
ms per frame compare side by side. Rows: relnav with the Kinect profile
(:func:`frontend.vo_config.kinect_profile`), Open3D Intensity and Hybrid (frame to frame, its
default pyramid and criteria, :func:`tools.vo.run_open3d`); ``--ablation`` adds relnav with the
simulator defaults and with parts of the profile switched off. Metrics: :func:`tools.vo.evaluate`
(RPE over 1 s, ATE after SE(3) alignment, NEES of the covariance against the true T_KC, failures,
gross errors, ms per frame), the NEES also for the first and second half of the frames.

``--calibrate`` fits the profile's data-derived constants on the FIRST half of the frames only
(frame time before the median) and reports them on the second half:
1. the colour camera's rolling-shutter readout time (grid 10-25 ms) and the offset between the
   image stamps and the ground-truth clock (grid -30..+15 ms): the pair with the smallest RMS
   rotation error of the estimates;
2. the ground truth's clock offset again, by maximum likelihood: the profile likelihood over a 1 ms
   grid (-20..0 ms) of the covariance model below (:func:`truth_offset_profile`), on the first
   half; the second half's own maximum is printed as a check;
3. at that offset, the covariance model ``c cov_res + F_C + Ad F_K Ad^T`` (:func:`frontend.vo.odometry.image_error_cov`,
   ``F_j = diag((s_r^2 + (tau |omega_j|)^2) I3, (s_t^2 + (rho z_j)^2) I3)`` per image j, its angular
   rate and median feature depth): the inflation ``c`` of the residual covariance (the cluster-robust
   one with the profile's ``cov_cluster_*``) and ``image_sigma_rot`` (s_r), ``image_sigma_trans``
   (s_t), ``image_rate_sigma_s`` (tau), ``image_sigma_trans_rel`` (rho) by maximum likelihood of the
   errors (Gaussian, each estimate independent), from a run with ``c = 1`` and no image terms.
   Printed for the first half (fit) and the second (check), and, as a second check of the model's
   form, fitted on the second half and checked on the first;
4. a diagnosis of the estimates outside the 6-dof 95% interval (:func:`coverage_diagnosis`).
``--cov-only`` skips step 1 (the profile's readout time; step 2 starts from ``--truth-offset``).
"""

from __future__ import annotations

import argparse
import os
import sys

if __name__ == "__main__":  # one core: before numpy / OpenCV / Open3D load their thread pools
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import msgspec  # noqa: E402
import numpy as np  # noqa: E402

from frontend.vo_config import VoConfig, kinect_profile  # noqa: E402
from tools import vo as V  # noqa: E402
from tools.vo import FR1_RPY_TRUTH_OFFSET_S  # noqa: E402

__all__ = ["fit_covariance", "covariance_model", "model_bases", "nees_stats", "gaussian_nll", "truth_offset_profile",
           "coverage_diagnosis", "previous_covariance", "main"]

PARAM_NAMES = ("cov_inflation", "image_sigma_rot", "image_sigma_trans", "image_rate_sigma_s", "image_sigma_trans_rel")


def model_bases(T_KC: np.ndarray, terms: np.ndarray | None = None) -> np.ndarray:
    """(N, 4, 6, 6): the image-error covariance per unit square of (s_r, s_t, tau, rho), so that
    :func:`frontend.vo.odometry.image_error_cov` = ``sum_k p_k^2 B_k``. terms (N, 4): ``z_C,
    rate_C, z_K, rate_K`` (``VoResult.info["image_terms"]``; None: depth 1 m, rate 0)."""
    from shared.geometry import se3_adjoint, se3_inv

    n = len(T_KC)
    if terms is None:
        terms = np.tile([1.0, 0.0, 1.0, 0.0], (n, 1))
    Ad = np.array([se3_adjoint(se3_inv(T)) for T in T_KC])
    AdT = np.transpose(Ad, (0, 2, 1))
    Ir, It = np.diag([1.0] * 3 + [0.0] * 3), np.diag([0.0] * 3 + [1.0] * 3)

    def both(gc, gk, I):  # F_C + Ad F_K Ad^T with F_j = g_j I
        return gc[:, None, None] * I + Ad @ (gk[:, None, None] * I) @ AdT

    one = np.ones(n)
    zc, wc, zk, wk = terms.T
    return np.stack([both(one, one, Ir), both(one, one, It), both(wc ** 2, wk ** 2, Ir),
                     both(zc ** 2, zk ** 2, It)], axis=1)


def covariance_model(params, C: np.ndarray, T_KC: np.ndarray, terms: np.ndarray | None = None,
                     bases: np.ndarray | None = None) -> np.ndarray:
    """``c C + F_C + Ad(T_KC^-1) F_K Ad^T`` per estimate, params = (c, s_r rad, s_t m, tau s,
    rho m/m) (a 3-tuple: tau = rho = 0), terms as in :func:`model_bases`."""
    p = np.zeros(5)
    p[:len(params)] = params
    B = model_bases(T_KC, terms) if bases is None else bases
    return p[0] * C + np.einsum("k,nkij->nij", p[1:] ** 2, B)


def previous_covariance(cfg: VoConfig) -> VoConfig:
    """``cfg`` with the Kinect profile's covariance before the cluster-robust and rate / depth
    terms (model covariance x 66.9 + constant per-image floors 2.41e-3 rad, 1.07e-3 m, fitted the
    same way), for the ablation row."""
    return msgspec.structs.replace(cfg, cov_cluster_cols=0, cov_cluster_rows=0, cov_inflation=66.9,
                                   image_sigma_rot=2.41e-3, image_sigma_trans=1.07e-3, image_rate_sigma_s=0.0,
                                   image_sigma_trans_rel=0.0)


def nees_stats(E: np.ndarray, S: np.ndarray) -> dict:
    """Mean NEES per dof, share inside the chi-square 6-dof 95% interval, per-axis ratios."""
    q = np.einsum("ni,ni->n", E, np.linalg.solve(S, E[..., None])[..., 0])
    lo, hi = V.CHI2_6_95
    return {"n": int(q.size), "per_dof": float(q.mean() / 6), "in95": float(np.mean((q >= lo) & (q <= hi))),
            "low": float(np.mean(q < lo)), "high": float(np.mean(q > hi)),
            "per_axis": np.mean(E ** 2 / np.diagonal(S, axis1=1, axis2=2), axis=0).round(2).tolist()}


def gaussian_nll(E: np.ndarray, S: np.ndarray) -> float:
    """``1/2 sum_n (log det S_n + e_n^T S_n^-1 e_n)``: the negative log-likelihood of errors E (N, 6)
    under N(0, S_n) each (the constant ``3 N log 2 pi`` left out); inf if an S_n is not positive."""
    sign, ld = np.linalg.slogdet(S)
    if np.any(sign <= 0):
        return float("inf")
    q = np.einsum("ni,ni->n", E, np.linalg.solve(S, E[..., None])[..., 0])
    return 0.5 * float(np.sum(ld + q))


def nelder_mead_restarts(f, x0, maxiter: int, tol: float, restarts: int = 5) -> tuple[np.ndarray, float]:
    """``(x, f(x))``: Nelder-Mead from ``x0``, restarted from its result (a fresh simplex) until a
    restart improves the minimum by less than 1e-6 (at most ``restarts`` runs); ``tol`` is its
    ``xatol`` and ``fatol``."""
    from scipy.optimize import minimize

    x, best = np.asarray(x0, float), np.inf
    for _ in range(restarts):
        r = minimize(f, x, method="Nelder-Mead", options={"maxiter": maxiter, "xatol": tol, "fatol": tol})
        x = r.x
        if best - r.fun < 1e-6:
            break
        best = r.fun
    return x, float(r.fun)


def fit_covariance(E: np.ndarray, C: np.ndarray, T_KC: np.ndarray, terms: np.ndarray | None = None,
                   free: tuple[bool, ...] = (True, True, True, False, False)) -> tuple[float, ...]:
    """Maximum-likelihood (c, s_r, s_t, tau, rho) of :func:`covariance_model` for errors E; the
    parameters not ``free`` are 0 (c is always free). Nelder-Mead in the logarithms, restarted
    from its own result until the likelihood stops improving."""

    B = model_bases(T_KC, terms)
    on = np.flatnonzero(free)

    def nll(lp):
        p = np.zeros(5)
        p[on] = np.exp(lp)
        return min(gaussian_nll(E, covariance_model(p, C, T_KC, bases=B)), 1e300)

    x, _ = nelder_mead_restarts(nll, np.log(np.array([10.0, 0.003, 0.003, 0.001, 0.001])[on]), 20000, 1e-7)
    p = np.zeros(5)
    p[on] = np.exp(x)
    return tuple(float(v) for v in p)


def _halves(fe, t_split: float | None = None):
    """(first, second) masks of the estimates: frame time before / from ``t_split`` (default the
    median frame time of ``fe``)."""
    t = fe["t"]
    first = t < (np.median(t) if t_split is None else t_split)
    return first, ~first


def _run_arrays(recs, truth, offset):
    """(frame errors, C, T_KC, image terms) of a run against the truth shifted by ``offset`` s."""
    fe = V.frame_errors(recs, V.shift_truth(truth, offset))
    C = np.array([recs[i].cov for i in fe["idx"]])
    T = np.array([recs[i].T_KC for i in fe["idx"]])
    terms = np.array([recs[i].info.get("image_terms", (1.0, 0.0, 1.0, 0.0)) for i in fe["idx"]], float)
    return fe, C, T, terms


def truth_offset_profile(recs, truth, offsets, half: int = 0, free=(True,) * 5,
                         t_split: float | None = None) -> np.ndarray:
    """Profile likelihood of the ground truth's clock offset: for each offset (s; truth time = image
    stamp + offset) the errors of the estimates of one half (0: first, 1: second; split at
    ``t_split``, default the median frame time of the estimates), the maximum-likelihood covariance
    model (:func:`fit_covariance`) on them and its negative log-likelihood (:func:`gaussian_nll`).
    Returns the (len(offsets),) NLLs; the offset is the argmin. A common clock offset error ``d``
    makes every estimate err by ``d (xi_C - Ad(T_KC^-1) xi_K)`` (its twist difference), so the
    covariance's likelihood measures it, weighting each estimate by its own covariance (the
    unweighted RMS rotation error of step 1 is dominated by the fast turns' large errors)."""
    if t_split is None:
        t_split = float(np.median(V.frame_errors(recs, V.shift_truth(truth, float(offsets[len(offsets) // 2])))["t"]))
    out = []
    for off in offsets:
        fe, C, T, terms = _run_arrays(recs, truth, float(off))
        sel = _halves(fe, t_split)[half]
        p = fit_covariance(fe["e"][sel], C[sel], T[sel], terms[sel], free)
        out.append(gaussian_nll(fe["e"][sel], covariance_model(p, C[sel], T[sel], terms[sel])))
    return np.array(out)


def coverage_diagnosis(fe, S: np.ndarray, records) -> list[str]:
    """Lines of the diagnosis of the estimates outside the 6-dof 95% interval under covariances S
    (N, 6, 6): how many below / above, whether they cluster by keyframe (permutation test of the
    number of same-keyframe pairs of outside estimates), the NEES by the estimate's position in its
    keyframe's run, the excess kurtosis of the whitened errors and the share of the log NEES's
    variance between keyframes."""
    from scipy import stats

    E = fe["e"]
    q = np.einsum("ni,ni->n", E, np.linalg.solve(S, E[..., None])[..., 0])
    lo, hi = V.CHI2_6_95
    kt = np.array([records[i].keyframe_t for i in fe["idx"]])
    kid = np.unique(kt, return_inverse=True)[1]
    pos = np.zeros(kid.size, int)
    for k in np.unique(kid):
        m = np.flatnonzero(kid == k)
        pos[m] = np.arange(m.size)
    out = [f"outside: {int(np.sum(q < lo))} below {lo:.2f} (covariance too large), {int(np.sum(q > hi))} above "
           f"{hi:.2f} (too small), of {q.size}"]
    rng = np.random.default_rng(0)

    def pairs(ind):
        c = np.bincount(kid, weights=ind.astype(float))
        return float(np.sum(c * (c - 1)))

    for name, ind in (("below", q < lo), ("above", q > hi)):
        s0 = pairs(ind)
        null = np.array([pairs(rng.permutation(ind)) for _ in range(2000)])
        out.append(f"  {name}: same-keyframe pairs {s0:.0f} (shuffled {null.mean():.1f}, p = {np.mean(null >= s0):.3f})")
    row = []
    for a, b in ((0, 0), (1, 1), (2, 2), (3, 99)):
        m = (pos >= a) & (pos <= b)
        if m.any():
            row.append(f"{a if a == b else f'{a}+'}: n {int(m.sum())} NEES/dof {q[m].mean() / 6:.2f} below "
                       f"{100 * np.mean(q[m] < lo):.0f}% above {100 * np.mean(q[m] > hi):.0f}%")
    out.append("  by position in the keyframe's run: " + "; ".join(row))
    ev, U = np.linalg.eigh(S)
    w = np.einsum("nji,nj->ni", U, E) / np.sqrt(ev)
    out.append("  excess kurtosis of the whitened errors (S's eigenbasis, small to large): "
               + " ".join(f"{k:.2f}" for k in stats.kurtosis(w, axis=0)) + f"; E[q^2] {np.mean(q ** 2):.1f} (chi2: 48)")
    lq = np.log(q)
    groups = [lq[kid == k] for k in np.unique(kid) if np.sum(kid == k) >= 2]
    allq = np.concatenate(groups)
    n0 = np.mean([g.size for g in groups])
    msb = sum(g.size * (g.mean() - allq.mean()) ** 2 for g in groups) / (len(groups) - 1)
    msw = sum(((g - g.mean()) ** 2).sum() for g in groups) / (allq.size - len(groups))
    out.append(f"  log NEES: variance {lq.var():.2f} (chi2 6: 0.39), share between keyframes (ICC) "
               f"{(msb - msw) / (msb + (n0 - 1) * msw):.2f}")
    return out


def calibrate(rec, frames, cov_only: bool = False, truth_offset: float = FR1_RPY_TRUTH_OFFSET_S) -> int:
    """See the module docstring (``--calibrate``)."""
    base = kinect_profile()
    zero = dict(cov_inflation=1.0, image_sigma_rot=0.0, image_sigma_trans=0.0, image_rate_sigma_s=0.0,
                image_sigma_trans_rel=0.0)
    if cov_only:
        tau, off = base.rolling_shutter_s, truth_offset
        recs = V.run_relnav(frames, rec.camera, msgspec.structs.replace(base, **zero))
        print(f"1. skipped (--cov-only): rolling_shutter_s = {tau:g}, truth offset = {off:+.3f} s")
    else:
        print("1. rolling-shutter readout and truth clock offset (fit: first half; rms rotation error, deg)")
        best = None
        offsets = np.round(np.arange(-0.030, 0.0151, 0.005), 3)
        runs = {}
        for tau in (0.010, 0.015, 0.020, 0.025):
            cfg = msgspec.structs.replace(base, rolling_shutter_s=tau, **zero)
            recs = V.run_relnav(frames, rec.camera, cfg)
            runs[tau] = recs
            row = []
            for off in offsets:
                fe = V.frame_errors(recs, V.shift_truth(rec.truth, off))
                first, second = _halves(fe)
                r1 = float(np.degrees(np.sqrt(np.mean(np.sum(fe["e"][first, :3] ** 2, axis=1)))))
                r2 = float(np.degrees(np.sqrt(np.mean(np.sum(fe["e"][second, :3] ** 2, axis=1)))))
                row.append(f"{1e3 * off:+.0f}ms {r1:.3f}/{r2:.3f}")
                if best is None or r1 < best[0]:
                    best = (r1, tau, off, r2)
            print(f"  tau {1e3 * tau:4.1f} ms: " + "  ".join(row))
        _, tau, off, r2 = best
        print(f"  -> rolling_shutter_s = {tau:g}, truth offset = {off:+.3f} s (first half {best[0]:.3f} deg, "
              f"second half {r2:.3f} deg)")
        recs = runs[tau]
    t_split = float(np.median(V.frame_errors(recs, V.shift_truth(rec.truth, off))["t"]))
    offsets = np.round(np.arange(-0.020, 0.0005, 0.001), 3)
    print("2. ground-truth clock offset: profile likelihood of the covariance model (the profile's form, "
          "1 ms grid; fit: first half)")
    nll = {h: truth_offset_profile(recs, rec.truth, offsets, h, t_split=t_split) for h in (0, 1)}
    best = {h: float(offsets[int(np.argmin(nll[h]))]) for h in (0, 1)}
    for h, name in ((0, "first half (fit)"), (1, "second half (check)")):
        print(f"   {name:20s}: " + " ".join(f"{1e3 * o:+.0f}:{v - nll[h].min():.0f}" for o, v in zip(offsets, nll[h]))
              + f"  -> {1e3 * best[h]:+.0f} ms")
    print(f"   (step 1's RMS rotation criterion, or --truth-offset with --cov-only: {1e3 * off:+.0f} ms)")
    off = best[0]
    fe, C, T, terms = _run_arrays(recs, rec.truth, off)
    first, second = _halves(fe, t_split)
    kind = "cluster-robust" if base.cov_cluster_cols > 0 else "model"
    print(f"3. covariance at truth offset {1e3 * off:+.0f} ms ({kind} residual covariance; fit: first half, "
          f"{int(first.sum())} estimates)")
    models = (("constant image error (c, s_r, s_t)", (True, True, True, False, False)),
              ("+ rate and depth terms (the profile)", (True, True, True, True, True)))
    for label, free in models:
        p = fit_covariance(fe["e"][first], C[first], T[first], terms[first], free)
        print(f"   {label}: " + ", ".join(f"{n} = {v:.3g}" for n, v, f in zip(PARAM_NAMES, p, free) if f))
        for name, sel in (("first half (fit)", first), ("second half (check)", second)):
            s = nees_stats(fe["e"][sel], covariance_model(p, C[sel], T[sel], terms[sel]))
            print(f"     {name:20s} n {s['n']}: NEES per dof {s['per_dof']:.2f}, in 95% {100 * s['in95']:.1f}% "
                  f"(below {100 * s['low']:.1f}%, above {100 * s['high']:.1f}%), per axis {s['per_axis']}")
        p2 = fit_covariance(fe["e"][second], C[second], T[second], terms[second], free)
        s = nees_stats(fe["e"][first], covariance_model(p2, C[first], T[first], terms[first]))
        print(f"     {'reverse: fit second, check first':20s}: NEES per dof {s['per_dof']:.2f}, in 95% "
              f"{100 * s['in95']:.1f}% (below {100 * s['low']:.1f}%, above {100 * s['high']:.1f}%)")
    print("4. diagnosis of the estimates outside the interval (the profile's form fitted on the first half)")
    S = covariance_model(p, C, T, terms)
    for name, sel in (("first half", first), ("second half", second)):
        sub = {k: (v[sel] if isinstance(v, np.ndarray) and v.shape[:1] == sel.shape else v) for k, v in fe.items()}
        print(f"   {name}:")
        print("\n".join("     " + x for x in coverage_diagnosis(sub, S[sel], recs)))
    return 0


def _half_nees(records, truth, offset) -> str:
    fe = V.frame_errors(records, V.shift_truth(truth, offset))
    out = []
    for name, sel in zip(("first", "second"), _halves(fe)):
        q = fe["nees"][sel]
        lo, hi = V.CHI2_6_95
        out.append(f"{name} half NEES/dof {np.mean(q) / 6:.2f}, in 95% {100 * np.mean((q >= lo) & (q <= hi)):.1f}%")
    return "; ".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench.vo_real", description=__doc__.split("\n\n")[0])
    ap.add_argument("data", help="a TUM RGB-D folder with groundtruth.txt")
    ap.add_argument("--truth-offset", type=float, default=FR1_RPY_TRUTH_OFFSET_S, metavar="S",
                    help=f"ground-truth time = image stamp + S (default {FR1_RPY_TRUTH_OFFSET_S:g}, "
                         "fitted by --calibrate)")
    ap.add_argument("--no-open3d", action="store_true", help="only relnav")
    ap.add_argument("--ablation", action="store_true", help="also relnav with parts of the Kinect profile off")
    ap.add_argument("--calibrate", action="store_true", help="fit the profile's constants on the first half")
    ap.add_argument("--cov-only", action="store_true", help="with --calibrate: only the covariance (step 2)")
    args = ap.parse_args(argv)
    import cv2

    cv2.setNumThreads(1)
    try:
        rec = V.open_recording(args.data)
    except (ValueError, OSError) as e:
        print(f"vo_real: error: {e}", file=sys.stderr)
        return 2
    if rec.truth is None:
        print(f"vo_real: error: {args.data}: no ground truth", file=sys.stderr)
        return 2
    frames = list(rec.frames())
    print(f"{rec.path}: {len(frames)} frames; " + "; ".join(rec.notes), file=sys.stderr)
    if args.calibrate:
        return calibrate(rec, frames, args.cov_only, args.truth_offset)
    truth = V.shift_truth(rec.truth, args.truth_offset)
    prof = kinect_profile()
    methods = {"relnav (Kinect profile)": lambda: V.run_relnav(frames, rec.camera, prof)}
    if args.ablation:
        methods["relnav (simulator defaults)"] = lambda: V.run_relnav(frames, rec.camera, VoConfig())
        methods["relnav, no rolling shutter"] = lambda: V.run_relnav(
            frames, rec.camera, msgspec.structs.replace(prof, rolling_shutter_s=0.0))
        methods["relnav, no own-twist pass"] = lambda: V.run_relnav(
            frames, rec.camera, msgspec.structs.replace(prof, motion_from_estimates=False))
        methods["relnav, no depth-time comp."] = lambda: V.run_relnav(
            frames, rec.camera, prof, compensate_depth_time=False)
        methods["relnav + CV prior"] = lambda: V.run_relnav(frames, rec.camera, prof, motion_prior=True)
        methods["relnav, previous covariance"] = lambda: V.run_relnav(frames, rec.camera, previous_covariance(prof))
    if not args.no_open3d:
        methods["open3d Intensity"] = lambda: V.run_open3d(frames, rec.camera, "Intensity")
        methods["open3d Hybrid"] = lambda: V.run_open3d(frames, rec.camera, "Hybrid")
    results, halves = {}, {}
    for name, fn in methods.items():
        recs = fn()
        results[name] = V.evaluate(recs, truth, with_nees=name.startswith("relnav"))
        if name.startswith("relnav"):
            halves[name] = _half_nees(recs, rec.truth, args.truth_offset)
        print(f"  {name} done", file=sys.stderr)
    print(f"\n{rec.path.name}: {len(frames)} frames, ground truth at image stamp {args.truth_offset:+.3f} s, "
          "one core\n")
    print("\n".join(V.table_md(results)))
    print()
    for name, h in halves.items():
        print(f"{name}: {h}")
    for name, m in results.items():
        if m["failures"]:
            print(f"{name} failures: " + ", ".join(f"{k} {v}" for k, v in sorted(m["failures"].items())))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Fit and check the VO covariance constants for SIMULATED Kinect images.

    python -m tools.bench.vo_sim TRAIN [CHECK ...] [--max-frames N] [--filter]

TRAIN, CHECK: flights simulated with the ``kinect`` camera profile (``relnav simulate``, which
writes ``truth.csv``; ``vehicle.toml`` says ``camera.profile = "kinect"``). TRAIN should not be
the flight the numbers are reported on (the main job's is seed 0: train on seed 1).

The VO runs as ``relnav vo`` runs it (:func:`tools.vo.run_relnav`: no IMU, each image's depth
time offset from ``vehicle.toml``) with :func:`frontend.vo_config.sim_kinect_profile` but the
covariance constants neutral (``cov_inflation = 1``, no per-image floor). On TRAIN the model
``c C + F + Ad F Ad^T`` (:func:`tools.bench.vo_real.covariance_model`, the same procedure as
``python -m tools.bench.vo_real DATA --calibrate`` on real data) is fitted by maximum likelihood of
the errors ``Log(T_true^-1 T_est)`` against the simulator's true ``T_KC``. Printed for TRAIN and
every CHECK: the NEES per dof (6 dof; 1 = consistent) and the share inside the chi-square 95%
interval, with the fitted constants, with the constants in ``frontend/vo_config.py``
(:data:`frontend.vo_config.SIM_KINECT_COVARIANCE`) and with the real-Kinect ones of
:func:`frontend.vo_config.kinect_profile`. The last line is the dict to paste into
``frontend/vo_config.py`` (the one place the constants live).

``--filter``: the per-estimate fit is honest for one estimate, but the filter takes every VO result
as independent while the errors of one keyframe's estimates are strongly correlated, so with it the
filter stays overconfident. Then the filter of ``relnav run`` (real VO, no back end) runs twice on
TRAIN, with the fitted inflation and ``--filter-factor`` times it, and the inflation is solved
for the filter's mean NEES of position, attitude and velocity (geometric mean) to equal their
dof, 3 (:func:`filter_inflation`); the printed ``cov_inflation`` is that one.

Keyframe-shared error (always printed): the random-effects model of the filter's keyframe-image
VO error state (``[filter] vo_keyframe_error``, shared/MODEL.md "Keyframe-image VO error"): the
estimates of one keyframe share ``b_K ~ N(0, rho s C_1)`` (``C_1`` the keyframe's first estimate's
covariance, the one the filter initialises ``db_K`` with), each has its own ``n ~ N(0, (1 - rho) s
C_i)``; ``(s, rho)`` by maximum likelihood over TRAIN's keyframes (:func:`fit_keyframe_share`), and
for every set the NEES of each keyframe's mean error (6 dof) under that model and under the
independent one (:func:`group_nees`). With ``--filter`` the filter also runs with ``s`` and the
block (share ``rho``) of each fit. The last lines give the candidate constants for
``frontend/vo_config.py`` (``SIM_KINECT_COVARIANCE``'s inflation, ``SIM_KINECT_FILTER``); which
one the profile ships is decided on the main job's flight with ``python -m tools.bench.kinect_run``
(shared/MODEL.md "Keyframe-image VO error").

Exit code 2 with a one-line message on a recording that is not a simulated kinect flight with truth.
"""

from __future__ import annotations

import argparse
import os
import sys

if __name__ == "__main__":  # one core: before numpy / OpenCV load their thread pools
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import msgspec  # noqa: E402
import numpy as np  # noqa: E402

from frontend.vo_config import (SIM_KINECT_COVARIANCE, SIM_KINECT_INDEPENDENT_INFLATION, kinect_profile,  # noqa: E402
                                sim_kinect_profile)
from tools import vo as V  # noqa: E402
from tools.bench.vo_real import covariance_model, fit_covariance, nees_stats, nelder_mead_restarts  # noqa: E402

__all__ = ["neutral_profile", "errors_of", "keyframe_groups", "keyframe_nll", "fit_keyframe_share",
           "fit_keyframe_share_moments", "fit_keyframe_share_scaled", "group_nees", "main"]


def neutral_profile(camera):
    """:func:`sim_kinect_profile` with the covariance constants neutral (c = 1, no floor)."""
    return msgspec.structs.replace(sim_kinect_profile(camera), cov_inflation=1.0, image_sigma_rot=0.0,
                                   image_sigma_trans=0.0)


def errors_of(path: str, max_frames: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """The VO over one simulated recording with the neutral constants: ``(E (n, 6) errors
    [omega rad, v m], C (n, 6, 6) the VO's covariances, T_KC (n, 4, 4) the estimates, info)``;
    ``info["keyframe_t"]`` (n,): the keyframe time of each estimate."""
    rec = V.open_recording(path, warn=False)
    if rec.kind != "bag" or rec.truth is None:
        raise ValueError(f"{path}: not a simulated recording with truth.csv")
    if getattr(rec.camera, "profile", "ideal") != "kinect":
        raise ValueError(f"{path}: vehicle.toml says camera.profile = {rec.camera.profile!r}, not 'kinect'")
    frames = rec.frames()
    if max_frames is not None:
        frames = (f for k, f in zip(range(max_frames), frames))
    recs = V.run_relnav(frames, rec.camera, neutral_profile(rec.camera))
    fe = V.frame_errors(recs, rec.truth)
    C = np.array([recs[i].cov for i in fe["idx"]]).reshape(-1, 6, 6)
    T = np.array([recs[i].T_KC for i in fe["idx"]]).reshape(-1, 4, 4)
    K = np.array([recs[i].keyframe_t for i in fe["idx"]], float)
    rot = np.degrees(np.sqrt(np.mean(np.sum(fe["e"][:, :3] ** 2, axis=1))))
    trans = 1e3 * np.sqrt(np.mean(np.sum(fe["e"][:, 3:] ** 2, axis=1)))
    return fe["e"], C, T, {"frames": len(recs), "estimates": int(fe["e"].shape[0]), "rms_rot_deg": float(rot),
                           "rms_trans_mm": float(trans), "keyframe_t": K}


def within_keyframe_correlation(E: np.ndarray, S: np.ndarray, keyframe_t: np.ndarray) -> tuple[float, float]:
    """``(rho, m)``: the correlation between the whitened errors of two estimates of the same
    keyframe (pooled over the 6 axes and all pairs of a keyframe; whitened by the model
    covariances ``S``), and the mean number of estimates per keyframe (size-weighted:
    ``sum m_k^2 / sum m_k``, the group size an estimate sees). The filter takes every VO
    result as independent; with errors correlated like this, ``m`` results of one keyframe
    carry the information of ``m / (1 + (m - 1) rho)`` independent ones (the design effect of
    cluster-correlated samples), so ``1 + (m - 1) rho`` is the factor by which their covariance
    has to grow for the filter."""
    L = np.linalg.cholesky(S)
    w = np.linalg.solve(L, E[..., None])[..., 0]  # (n, 6), unit variance if S is right
    num = 0.0
    npairs = 0
    sizes = []
    for k in np.unique(keyframe_t):
        g = w[keyframe_t == k]
        sizes.append(g.shape[0])
        if g.shape[0] < 2:
            continue
        s = g.sum(axis=0)
        num += float(np.sum(s * s - np.sum(g * g, axis=0)))  # sum over i != j of w_i w_j, all axes
        npairs += g.shape[0] * (g.shape[0] - 1) * 6
    var = float(np.mean(w * w))
    sizes = np.asarray(sizes, float)
    return (num / npairs / var if npairs else 0.0), float(np.sum(sizes ** 2) / np.sum(sizes))


def keyframe_groups(keyframe_t: np.ndarray) -> list[np.ndarray]:
    """Indices of the estimates of each keyframe (in estimate order: the first is the one the
    filter initialises the keyframe's error with)."""
    keyframe_t = np.asarray(keyframe_t, float)
    return [np.flatnonzero(keyframe_t == k) for k in np.unique(keyframe_t)]


def _group_cov(C: np.ndarray, s: float, rho: float) -> np.ndarray:
    """Joint covariance (6m x 6m) of one keyframe's m stacked errors under the filter's model
    (shared/MODEL.md "Keyframe-image VO error"): ``e_i = b_K + n_i``, ``b_K ~ N(0, rho s C_1)``
    (C_1: the first estimate's covariance), ``n_i ~ N(0, (1 - rho) s C_i)``."""
    m = C.shape[0]
    S = np.tile(rho * s * C[0], (m, m))
    for i in range(m):
        S[6 * i:6 * i + 6, 6 * i:6 * i + 6] += (1.0 - rho) * s * C[i]
    return S


def _group_sums(E: np.ndarray, C: np.ndarray, groups: list[np.ndarray]) -> tuple:
    """Per keyframe: ``(m, sum C_i^-1, sum C_i^-1 e_i, sum e_i^T C_i^-1 e_i, sum log det C_i, C_1)``
    (arrays over the keyframes), what :func:`keyframe_nll` needs."""
    Ci = np.linalg.inv(C)
    Ce = np.einsum("nij,nj->ni", Ci, E)
    q = np.einsum("ni,ni->n", E, Ce)
    ld = np.linalg.slogdet(C)[1]
    m = np.array([g.size for g in groups], float)
    M = np.array([Ci[g].sum(axis=0) for g in groups])
    v = np.array([Ce[g].sum(axis=0) for g in groups])
    return m, M, v, np.array([q[g].sum() for g in groups]), np.array([ld[g].sum() for g in groups]), \
        np.array([C[g[0]] for g in groups])


def keyframe_nll(E: np.ndarray, C: np.ndarray, groups: list[np.ndarray], s: float, rho: float,
                 sums: tuple | None = None) -> float:
    """Negative log-likelihood (constants dropped) of the errors ``E`` (n, 6) with the VO's
    covariances ``C`` (n, 6, 6) under the random-effects model of :func:`_group_cov`, by the
    matrix determinant lemma and Woodbury on ``Sigma = D + U A U^T`` (``D = blockdiag(a C_i)``,
    ``a = (1 - rho) s``, ``U = 1 (x) I6``, ``A = rho s C_1``): with ``G = I + A M / a``, ``M = sum
    C_i^-1``, ``v = sum C_i^-1 e_i``: ``e^T Sigma^-1 e = q / a - v^T G^-1 A v / a^2`` and
    ``log det Sigma = 6 m log a + sum log det C_i + log det G`` (6 x 6 per keyframe; equal to the
    dense 6m x 6m computation, which tests/test_vo_keyframe_fit.py checks)."""
    m, M, v, q, ld, C1 = _group_sums(E, C, groups) if sums is None else sums
    a = (1.0 - rho) * s
    A = rho * s * C1
    G = np.eye(6) + np.einsum("kij,kjl->kil", A, M) / a
    sign, ldG = np.linalg.slogdet(G)
    if np.any(sign <= 0) or not a > 0:
        return 1e300
    Av = np.einsum("kij,kj->ki", A, v)
    quad = q / a - np.einsum("ki,ki->k", v, np.linalg.solve(G, Av[..., None])[..., 0]) / (a * a)
    return float(0.5 * np.sum(6.0 * m * np.log(a) + ld + ldG + quad))


def fit_keyframe_share(E: np.ndarray, C: np.ndarray, keyframe_t: np.ndarray) -> tuple[float, float, float]:
    """Maximum-likelihood ``(s, rho, nll)`` of the random-effects model (:func:`_group_cov`): the
    inflation ``s`` of the VO's covariance and the keyframe-shared share ``rho`` in [0, 1), Nelder-Mead
    on ``(log s, logit rho)`` restarted from its own result until the likelihood stops improving."""

    groups = keyframe_groups(keyframe_t)
    sums = _group_sums(E, C, groups)

    def unpack(z):
        return float(np.exp(z[0])), float(1.0 / (1.0 + np.exp(-z[1])))

    def f(z):
        return keyframe_nll(E, C, groups, *unpack(z), sums=sums)

    # start: the per-estimate ML inflation (closed form for c C), half shared
    q = np.einsum("ni,ni->n", E, np.linalg.solve(C, E[..., None])[..., 0])
    z, fun = nelder_mead_restarts(f, np.array([np.log(q.mean() / 6.0), 0.0]), 4000, 1e-6)
    s, rho = unpack(z)
    return s, rho, fun


def _sqrt_spd(C: np.ndarray) -> np.ndarray:
    """Symmetric square roots of SPD matrices (n, 6, 6), as the filter's "scaled" model takes them."""
    w, V = np.linalg.eigh(C)
    return np.einsum("nij,nj,nkj->nik", V, np.sqrt(np.maximum(w, 0.0)), V)


def fit_keyframe_share_scaled(E: np.ndarray, C: np.ndarray, keyframe_t: np.ndarray) -> tuple[float, float]:
    """Maximum-likelihood ``(s, rho)`` of the "scaled" model (``[filter] vo_keyframe_error_model =
    "scaled"``): ``e_i = sqrt(rho s) C_i^(1/2) beta_K + n_i``, ``beta_K ~ N(0, I6)``, ``n_i ~ N(0, (1 -
    rho) s C_i)``. Whitened, ``w_i = C_i^(-1/2) e_i``, the keyframe's errors are equicorrelated
    (correlation rho, variance s per axis): with ``w_bar`` the keyframe's mean, its likelihood
    needs only ``m |w_bar|^2`` (variance ``s (1 - rho + m rho)``) and ``sum |w_i - w_bar|^2``
    (variance ``s (1 - rho)``, ``6 (m - 1)`` dof)."""
    from scipy.optimize import minimize

    W = np.linalg.solve(_sqrt_spd(C), E[..., None])[..., 0]
    st = []
    for g in keyframe_groups(keyframe_t):
        wb = W[g].mean(axis=0)
        st.append((g.size, g.size * float(wb @ wb), float(np.sum((W[g] - wb) ** 2))))
    m, qb, qw = (np.array(v, float) for v in zip(*st))

    def nll(z):
        sc, rho = np.exp(z[0]), 1.0 / (1.0 + np.exp(-z[1]))
        a, b = sc * (1 - rho + m * rho), sc * (1 - rho)
        return 0.5 * float(np.sum(6 * np.log(a) + 6 * (m - 1) * np.log(b) + qb / a + qw / b))

    z = np.array([np.log(np.mean(W * W)), 0.0])
    for _ in range(3):
        z = minimize(nll, z, method="Nelder-Mead", options={"xatol": 1e-8, "fatol": 1e-8}).x
    return float(np.exp(z[0])), float(1.0 / (1.0 + np.exp(-z[1])))


def fit_keyframe_share_moments(E: np.ndarray, C: np.ndarray, keyframe_t: np.ndarray) -> tuple[float, float]:
    """``(s, rho)`` of the random-effects model by moments, matched to what the filter uses:
    the independent part ``s_n = (1 - rho) s`` from the differences of two estimates of one
    keyframe (``e_i - e_j = n_i - n_j``, covariance ``s_n (C_i + C_j)``: its NEES is ``6 s_n`` on
    average, whatever the shared part), then the shared part ``s_b = rho s`` such that the NEES of the keyframes' mean
    errors (:func:`group_nees`) is 1 per dof. The ML fit weighs every estimate's position in its
    keyframe; the shared error of the simulated VO grows with the motion from the keyframe (the
    correlation of two estimates of one keyframe decays with their distance in the sequence),
    which the model's constant ``b_K`` does not have, and the ML compromise then leaves the
    keyframes' mean error (what the filter effectively averages) too small."""
    from scipy.optimize import brentq

    num = den = 0.0
    for g in keyframe_groups(keyframe_t):
        if g.size < 2:
            continue
        i, j = np.triu_indices(g.size, 1)
        d = E[g][i] - E[g][j]  # = n_i - n_j: b_K cancels, covariance s_n (C_i + C_j)
        num += float(np.einsum("ni,ni->", d, np.linalg.solve(C[g][i] + C[g][j], d[..., None])[..., 0])) / g.size
        den += 6 * i.size / g.size  # (each keyframe weighs as its size, not as its number of pairs)
    if den == 0:
        raise ValueError("no keyframe with two estimates: the shared share cannot be fitted")
    s_n = num / den

    def excess(s_b):
        return group_nees(E, C, keyframe_t, s_b + s_n, s_b / (s_b + s_n))["per_dof"] - 1.0

    if excess(1e-9 * s_n) <= 0:  # the means are no worse than independent errors: nothing shared
        return s_n, 0.0
    hi = s_n
    while excess(hi) > 0:
        hi *= 4.0
    s_b = brentq(excess, 1e-9 * s_n, hi, xtol=1e-6 * s_n)
    return s_b + s_n, s_b / (s_b + s_n)


def group_nees(E: np.ndarray, C: np.ndarray, keyframe_t: np.ndarray, s: float, rho: float,
               scaled: bool = False) -> dict:
    """Per keyframe, the NEES (6 dof) of the MEAN of its estimates' errors against that mean's
    covariance under the random-effects model (``sum_ij Sigma_ij / m^2`` of :func:`_group_cov`):
    what a filter that averages a keyframe's estimates relies on. ``{"per_dof": mean NEES / 6,
    "in95": share of keyframes inside the 6-dof 95% interval, "groups": count}``. With ``rho = 0``
    (the filter's old assumption, independent estimates) the mean's covariance shrinks as 1 / m
    and, when the estimates share an error, its NEES grows by about the design effect
    ``1 + (m - 1) rho`` (the per-estimate NEES cannot show that: its mean is the same either way)."""
    from scipy.stats import chi2

    lo, hi = chi2.ppf(0.025, 6), chi2.ppf(0.975, 6)
    qs = []
    R = _sqrt_spd(C) if scaled else None
    for g in keyframe_groups(keyframe_t):
        m = g.size
        if scaled:  # (the "scaled" model: Cov(e_i, e_j) = rho s C_i^(1/2) C_j^(1/2) for i != j)
            Rb = R[g].mean(axis=0)
            S = rho * s * Rb @ Rb.T + (1 - rho) * s * C[g].sum(axis=0) / (m * m)
        else:
            S = _group_cov(C[g], s, rho).reshape(m, 6, m, 6).sum(axis=(0, 2)) / (m * m)
        e = E[g].mean(axis=0)
        qs.append(float(e @ np.linalg.solve(S, e)))
    qs = np.asarray(qs)
    return {"per_dof": float(qs.mean() / 6), "in95": float(np.mean((qs >= lo) & (qs <= hi))), "groups": int(qs.size)}


def _row(name: str, E, C, T, params) -> str:
    s = nees_stats(E, covariance_model(params, C, T))
    return (f"    {name:34s} NEES per dof {s['per_dof']:6.2f}, in 95% {100 * s['in95']:5.1f}% "
            f"(below {100 * s['low']:4.1f}%, above {100 * s['high']:4.1f}%), per axis {s['per_axis']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench.vo_sim", description=__doc__.split("\n\n")[0])
    ap.add_argument("train", help="a flight simulated with the kinect camera (truth.csv) to fit on")
    ap.add_argument("check", nargs="*", help="further simulated kinect flights to check the fit on")
    ap.add_argument("--max-frames", type=int, metavar="N", help="only the first N frames of each recording")
    ap.add_argument("--filter", action="store_true",
                    help="also fit the inflation the FILTER needs on TRAIN (two relnav run filter passes)")
    ap.add_argument("--filter-factor", type=float, default=3.3, metavar="K",
                    help="the second filter pass's inflation over the per-estimate fit (default 3.3)")
    args = ap.parse_args(argv)
    import cv2

    cv2.setNumThreads(1)
    kp = kinect_profile()
    sets, kft = {}, {}
    try:
        for path in [args.train, *args.check]:
            E, C, T, info = errors_of(path, args.max_frames)
            if E.shape[0] < 10:
                raise ValueError(f"{path}: only {E.shape[0]} estimates with truth, too few to fit")
            sets[path] = (E, C, T)
            kft[path] = info["keyframe_t"]
            print(f"{path}: {info['frames']} frames, {info['estimates']} estimates, RMS error "
                  f"{info['rms_rot_deg']:.3f} deg / {info['rms_trans_mm']:.2f} mm", file=sys.stderr)
    except (ValueError, OSError) as e:
        print(f"vo_sim: error: {e}", file=sys.stderr)
        return 2
    p = tuple(x if k == 0 or x > 1e-9 else 0.0 for k, x in enumerate(fit_covariance(*sets[args.train])))
    # (a floor the fit drives to its bound, ~1e-16, is no floor)
    cur = (SIM_KINECT_COVARIANCE["cov_inflation"], SIM_KINECT_COVARIANCE["image_sigma_rot"],
           SIM_KINECT_COVARIANCE["image_sigma_trans"])
    print(f"fit on {args.train} ({sets[args.train][0].shape[0]} estimates): cov_inflation = {p[0]:.2f}, "
          f"image_sigma_rot = {p[1]:.3g} rad ({np.degrees(p[1]):.4f} deg), image_sigma_trans = {p[2]:.3g} m")
    for path, (E, C, T) in sets.items():
        print(f"  {path}{' (fit)' if path == args.train else ' (check)'}: {E.shape[0]} estimates")
        print(_row("fitted constants", E, C, T, p))
        print(_row("frontend/vo_config.py constants", E, C, T, cur))
        print(_row("real-Kinect constants (kinect_profile)", E, C, T,
                   (kp.cov_inflation, kp.image_sigma_rot, kp.image_sigma_trans)))
        print(_row("no inflation, no floor", E, C, T, (1.0, 0.0, 0.0)))
        rho, m = within_keyframe_correlation(E, covariance_model(p, C, T), kft[path])
        print(f"    errors of one keyframe's estimates: correlation {rho:.2f} (whitened, pooled), {m:.1f} estimates "
              f"per keyframe -> design effect 1 + (m - 1) rho = {1 + (m - 1) * rho:.2f}")
    # the keyframe-shared error (random effects): fitted on TRAIN, keyframe NEES on every set
    E0, C0, _ = sets[args.train]
    s_k, rho_k, _ = fit_keyframe_share(E0, C0, kft[args.train])
    print(f"keyframe-shared error, random-effects fit on {args.train} ({len(keyframe_groups(kft[args.train]))} "
          f"keyframes): cov_inflation = {s_k:.2f}, vo_keyframe_share = {rho_k:.3f} (per estimate: "
          f"{p[0]:.2f}, independent)")
    s_m, rho_m = fit_keyframe_share_moments(E0, C0, kft[args.train])
    print(f"  by moments (within-keyframe spread, keyframe-mean NEES = 1): cov_inflation = {s_m:.2f}, "
          f"vo_keyframe_share = {rho_m:.3f}")
    s_s, rho_s = fit_keyframe_share_scaled(E0, C0, kft[args.train])
    print(f"  \"scaled\" model (shared part sqrt(rho) C_i^(1/2) beta_K), ML: cov_inflation = {s_s:.2f}, "
          f"vo_keyframe_share = {rho_s:.3f}")
    for path, (E, C, T) in sets.items():
        print(f"  {path}{' (fit)' if path == args.train else ' (check)'}: NEES per dof of each keyframe's mean "
              "error (6 dof; 1 = consistent), share of keyframes inside the 95% interval")
        g = group_nees(E, C, kft[path], s_s, rho_s, scaled=True)
        print(f"    {'scaled model, ML':34s} {g['per_dof']:6.2f}, in 95% {100 * g['in95']:5.1f}% of {g['groups']}")
        for name, (sc, rh) in (("random effects, ML", (s_k, rho_k)), ("random effects, moments", (s_m, rho_m)),
                               ("independent, per-estimate fit", (p[0], 0.0)),
                               (f"independent, {SIM_KINECT_INDEPENDENT_INFLATION:g} (old profile)",
                                (SIM_KINECT_INDEPENDENT_INFLATION, 0.0))):
            g = group_nees(E, C, kft[path], sc, rh)
            print(f"    {name:34s} {g['per_dof']:6.2f}, in 95% {100 * g['in95']:5.1f}% of {g['groups']}")
    c = p[0]
    if args.filter:
        c = filter_inflation(args.train, p, args.filter_factor)
        for sc, rh, model in ((s_k, rho_k, "constant"), (s_m, rho_m, "constant"), (s_s, rho_s, "scaled")):
            n = filter_nees(args.train, (sc, p[1], p[2]), dict(vo_keyframe_error=True, vo_keyframe_share=rh,
                                                               vo_keyframe_error_model=model))
            print(f"   cov_inflation {sc:7.1f} + keyframe error ({model}, share {rh:.3f}): "
                  + ", ".join(f"{k} {n[k]:.2f}" for k in n))
    print(f'independent-estimate profile: cov_inflation {c:.3g}, image_sigma_rot {p[1]:.3g}, '
          f'image_sigma_trans {p[2]:.3g}')
    for name, (sc, rh, model) in (("ML", (s_k, rho_k, "constant")), ("moments", (s_m, rho_m, "constant")),
                                  ("scaled, ML", (s_s, rho_s, "scaled"))):
        print(f'with the keyframe error ({name}): SIM_KINECT_COVARIANCE["cov_inflation"] = {sc:.3g}; '
              f'SIM_KINECT_FILTER = {{"vo_keyframe_error": True, "vo_keyframe_share": {rh:.3g}, '
              f'"vo_keyframe_error_model": "{model}"}}')
    return 0


def filter_nees(path: str, params, filter_settings: dict | None = None) -> dict:
    """Mean NEES per block of ``relnav run``'s filter (real VO, no back end, started as in
    flight) over ``path`` with the VO constants ``params = (c, sigma_rot, sigma_trans)`` and the
    ``[filter]`` settings ``filter_settings`` (None: the defaults, no keyframe error state)."""
    from frontend.config import FilterConfig
    from tools.bench.kinect_run import consistency_table
    from tools.replay import RunConfig, run_recording

    vo = msgspec.structs.replace(sim_kinect_profile(V.open_recording(path, warn=False).camera), cov_inflation=params[0],
                                 image_sigma_rot=params[1], image_sigma_trans=params[2])
    cfg = RunConfig(vo=vo, filter=FilterConfig(**(filter_settings or {})))
    out, truth, _ = run_recording(path, cfg, vo="real", progress=False, vo_profile="given")
    return {k: r["mean"] for k, r in consistency_table(out, truth).items()}


def filter_inflation(path: str, p, factor: float) -> float:
    """``factor`` times the per-estimate inflation ``p[0]``, after printing the filter's mean NEES
    per block on ``path`` with both. The filter takes every VO result as independent; the errors
    of the estimates of one keyframe are not (see :func:`within_keyframe_correlation`), so it
    needs more than the per-estimate covariance. A single flight's filter NEES is too erratic to
    solve for the factor (a 0.2 % change of the inflation moved the position NEES of the 24 s
    seed-1 flight between 5.8 and 14.5: one gate decision changes the run), so the factor is a
    choice, checked with the printed NEES here and on another seed with
    ``python -m tools.bench.kinect_run``."""
    c1, c2 = p[0], p[0] * factor
    print(f"3. filter on {path} (relnav run's, no back end): mean NEES per block (3 dof each)")
    for c in (c1, c2):
        n = filter_nees(path, (c, p[1], p[2]))
        print(f"   cov_inflation {c:7.1f}: " + ", ".join(f"{k} {n[k]:.2f}" for k in n))
    return c2


if __name__ == "__main__":
    sys.exit(main())

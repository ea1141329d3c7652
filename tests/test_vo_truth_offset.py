"""The ground truth's clock offset by profile likelihood (``tools.bench.vo_real.truth_offset_profile``)
and the coverage diagnosis, on a synthetic hand-held camera whose truth is known exactly.

The camera turns with a varying angular rate (so two images of one keyframe have different
twists and a clock offset shows as ``d (xi_C - Ad xi_K)``); the "VO estimates" are the true
relative poses at the image stamps + ``DELTA`` s of the truth's clock, each off by noise drawn from
its own covariance. The profile likelihood must put its maximum at ``DELTA``, on either half, and
the RMS-free covariance fit at that offset must give the noise's NEES.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from shared.geometry import se3_exp, se3_inv, so3_exp
from tools import vo as V
from tools.bench import vo_real as VR

DELTA = -0.006  # s: truth time = image stamp + DELTA


def _pose(t: float) -> np.ndarray:
    """T_WC at time t (s): a hand-held roll/pitch/yaw wobble (up to ~2 rad/s, ~10 rad/s^2) and a
    small sway."""
    phi = np.array([0.3 * np.sin(6.1 * t), 0.25 * np.sin(5.3 * t + 0.5), 0.3 * np.sin(4.7 * t + 1.0)])
    T = np.eye(4)
    T[:3, :3] = so3_exp(phi)
    T[:3, 3] = [0.05 * np.sin(0.9 * t), 0.03 * np.cos(1.1 * t), 0.02 * np.sin(0.7 * t)]
    return T


def _synthetic(seed: int = 0, n_frames: int = 150, run: int = 4):
    rng = np.random.default_rng(seed)
    tt = np.arange(-1.0, n_frames / 15.0 + 1.0, 0.01)  # 100 Hz truth in its own clock
    truth = (tt, np.array([_pose(t) for t in tt]))
    sig = np.array([5e-4] * 3 + [5e-4] * 3)  # rad, m
    cov = np.diag(sig ** 2)
    recs = []
    t_k = None
    for k in range(n_frames):
        t = k / 15.0
        if k % run == 0:  # keyframe image: no estimate of its own here
            t_k = t
            recs.append(SimpleNamespace(t=t, keyframe_t=None, T_KC=None, cov=None, status="first", info={}))
            continue
        T_true = se3_inv(_pose(t_k + DELTA)) @ _pose(t + DELTA)
        T_est = T_true @ se3_exp(rng.normal(0.0, sig))
        recs.append(SimpleNamespace(t=t, keyframe_t=t_k, T_KC=T_est, cov=cov.copy(), status="ok",
                                    info={"image_terms": (1.0, 0.0, 1.0, 0.0)}))
    return recs, truth


def test_profile_likelihood_finds_the_truth_clock_offset_on_either_half():
    recs, truth = _synthetic()
    offsets = np.round(np.arange(-0.012, 0.0005, 0.001), 3)
    free = (True, False, False, False, False)  # the inflation only: the noise is the records' own covariance
    for half in (0, 1):
        nll = VR.truth_offset_profile(recs, truth, offsets, half, free=free)
        assert offsets[int(np.argmin(nll))] == DELTA, (half, nll - nll.min())
        # 2 ms off costs far more than the chi-square(1) 99.9% quantile / 2 in log-likelihood
        i = int(np.argmin(nll))
        assert nll[i - 2] - nll[i] > 5.4 and nll[i + 2] - nll[i] > 5.4
    # at the offset found, the records' covariance is right: c = 1 within the chi-square interval of
    # the mean NEES of ~100 6-dof errors (99%: 0.85-1.17 per dof)
    fe = V.frame_errors(recs, V.shift_truth(truth, DELTA))
    p = VR.fit_covariance(fe["e"], np.array([recs[i].cov for i in fe["idx"]]),
                          np.array([recs[i].T_KC for i in fe["idx"]]), None, free)
    assert 0.85 < p[0] < 1.17, p
    # the stamp without the offset is wrong by DELTA: the errors are then several times the noise
    q0 = V.frame_errors(recs, truth)["nees"]
    assert np.mean(q0) / 6 > 3.0


def test_coverage_diagnosis_counts_the_tails_it_is_given():
    """With the true covariance, about 2.5% fall below and 2.5% above; with the covariance 10x too
    large, nearly all fall below (chi2_6 / 10 < 1.24 for 95% of draws), none above."""
    recs, truth = _synthetic(seed=1, n_frames=300)
    fe = V.frame_errors(recs, V.shift_truth(truth, DELTA))
    S = np.array([recs[i].cov for i in fe["idx"]])
    n = S.shape[0]

    def counts(lines):
        first = lines[0].split()
        return int(first[1]), int(first[7])

    lo, hi = counts(VR.coverage_diagnosis(fe, S, recs))
    assert lo <= 0.07 * n and hi <= 0.07 * n, (lo, hi, n)
    lo, hi = counts(VR.coverage_diagnosis(fe, 10.0 * S, recs))
    assert lo >= 0.75 * n and hi == 0, (lo, hi, n)

"""Closed-loop hover on the front end's estimates (tools.closed_loop, the paper's Table II), checked
against the simulator's truth."""

import numpy as np
import pytest
from scipy.stats import chi2

from tools.cli import main as cli_main
from tools.closed_loop import fly_closed_loop, metrics, table_md
from tools.evaluate import errors, nees_series, true_node_frames

W, H = 320, 240


def effective_samples(x: np.ndarray) -> float:
    """Effective number of independent samples of a time series (x correlated in time):
    ``n / (1 + 2 sum_k rho_k)``, the autocorrelations summed up to the first non-positive one."""
    x = np.asarray(x, float) - np.mean(x)
    n = x.size
    f = np.fft.rfft(x, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[:n]
    ac = ac / ac[0]
    stop = np.flatnonzero(ac[1:] <= 0)
    return n / (1.0 + 2.0 * float(np.sum(ac[1:1 + (stop[0] if stop.size else n - 1)])))


def nees_interval(dof: int, n_eff: float, p: float = 0.999) -> tuple[float, float]:
    """Two-sided interval of the mean of ``n_eff`` independent chi-square(dof) values."""
    n = max(1, int(n_eff))
    return chi2.ppf((1 - p) / 2, dof * n) / n, chi2.ppf((1 + p) / 2, dof * n) / n


@pytest.fixture(scope="module")
def hover():
    return fly_closed_loop(10.0, seed=0, width=W, height=H, progress=False)


@pytest.fixture(scope="module")
def biased():
    # the controller sees the estimate shifted by +0.3 m north, -0.2 m east: it must hold goal - bias
    return fly_closed_loop(8.0, seed=1, width=W, height=H, progress=False, position_bias_N=(0.3, -0.2, 0.0))


@pytest.fixture(scope="module")
def short_pair():
    a = fly_closed_loop(3.0, seed=2, width=W, height=H, progress=False)
    b = fly_closed_loop(3.0, seed=2, width=W, height=H, progress=False)
    return a, b


def test_holds_the_goal_on_estimates(hover):
    r = hover
    assert r.feed == "estimate"
    assert r.t.size == 1001  # every 100 Hz IMU sample recorded
    np.testing.assert_allclose(r.goal_W, [0.0, 0.0, -1.0])  # 1 m above the take-off point (origin)
    d = r.hold_distance()[r.t >= 2.0]
    assert np.sqrt(np.mean(d ** 2)) < 0.05
    assert d.max() < 0.1
    # the goal the front end holds is the true goal point seen from the true current node
    T_WN = true_node_frames(r.run, r.truth)
    idx = {int(j): i for i, j in enumerate(r.run.node_id)}
    g_true = np.array([(np.linalg.inv(T_WN[idx[int(n)]]) @ np.r_[r.goal_W, 1.0])[:3] for n in r.node])
    assert np.abs(g_true - r.goal_N).max() < 0.01


def test_estimate_errors_agree_with_the_filters_covariance(hover):
    """The errors of the estimate the controller flew on, against the filter's own covariance:
    the time-mean NEES of relative position, attitude and body velocity (from t = 1 s) inside the
    two-sided 99.9% chi-square interval for the series' effective number of independent samples.
    (Errors twice as large, or a covariance four times too large or too small, leave it for at
    least one block.)"""
    r = hover
    sel = r.run.t >= r.run.t[0] + 1.0
    nees = nees_series(errors(r.run, r.truth), r.run.P)
    for block in ("position", "attitude", "velocity"):
        v = nees[block][sel]
        lo, hi = nees_interval(3, effective_samples(v))
        assert lo <= v.mean() <= hi, (block, v.mean(), (lo, hi), effective_samples(v))
    # the estimate the controller used is the one the evaluation scores: its error, computed here
    # from the truth through the true node frames, has the RMS metrics() reports
    T_WN = true_node_frames(r.run, r.truth)
    idx = {int(j): i for i, j in enumerate(r.run.node_id)}
    p_true = np.array([np.interp(r.t, r.truth["t"], r.truth["p_W"][:, i]) for i in range(3)]).T
    p_NB_true = np.array([(np.linalg.inv(T_WN[idx[int(n)]]) @ np.r_[p, 1.0])[:3] for n, p in zip(r.node, p_true)])
    m = metrics(r)
    keep = r.t >= r.t[0] + 1.0
    rms = np.sqrt(np.mean((p_NB_true - r.p_NB_est)[keep] ** 2, axis=0))
    np.testing.assert_allclose(rms, m["rms"]["relative position f/r/d (m)"], rtol=1e-6, atol=1e-9)
    txt = table_md(m)
    assert "paper, Table II" in txt and "0.092" in txt and "hold" in txt


def test_biased_estimate_moves_the_vehicle_by_the_bias(biased):
    r = biased
    sel = r.t >= 5.0
    bias = np.array([0.3, -0.2, 0.0])
    # node 0 has yaw 0 in W and the nodes stay gravity-aligned: the true hold point is goal - bias
    mean_p = r.p_W[sel].mean(axis=0)
    np.testing.assert_allclose(mean_p, r.goal_W - bias, atol=0.03)
    # ... while the estimate itself stays accurate against the truth (it is the loop that is biased)
    m = metrics(r)
    assert max(m["rms"]["relative position f/r/d (m)"]) < 0.02
    # the goal the front end holds still points at the true goal from the true current node
    T_WN = true_node_frames(r.run, r.truth)
    idx = {int(j): i for i, j in enumerate(r.run.node_id)}
    g_true = np.array([(np.linalg.inv(T_WN[idx[int(n)]]) @ np.r_[r.goal_W, 1.0])[:3] for n in r.node])
    assert np.abs(g_true - r.goal_N).max() < 0.02


def test_deterministic_and_differs_from_truth_fed(short_pair):
    a, b = short_pair
    for name in ("p_W", "q_WB_xyzw", "p_NB_est", "v_B_est", "goal_N"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(a.node, b.node)
    # the same flight with the controller on truth: the estimate-fed vehicle deviates from it by
    # about the estimate error (small), but not by nothing (the loop really runs on estimates)
    t = fly_closed_loop(3.0, seed=2, width=W, height=H, progress=False, feed="truth")
    diff = np.abs(t.p_W - a.p_W).max()
    assert 1e-5 < diff < 0.02
    assert t.hold_distance().max() < 0.01


def test_bad_input():
    with pytest.raises(ValueError, match="feed"):
        fly_closed_loop(1.0, feed="mocap", progress=False)
    with pytest.raises(ValueError, match="duration"):
        fly_closed_loop(-1.0, progress=False)
    assert cli_main(["fly", "--duration", "0"]) == 2


def test_takeoff_climbs_to_the_goal_through_new_nodes():
    # from the floor (0.15 m) to 1 m on the estimates: the climb makes new nodes, and the goal given
    # once in node 0 must follow them (re-expressed by the front end) for the vehicle to stop there
    r = fly_closed_loop(8.0, seed=3, width=W, height=H, progress=False, takeoff=True)
    assert r.p_W[0, 2] == pytest.approx(-0.15)
    assert np.unique(r.node).size >= 3
    d = r.hold_distance()[r.t >= 5.0]
    assert np.sqrt(np.mean(d ** 2)) < 0.02 and d.max() < 0.03
    T_WN = true_node_frames(r.run, r.truth)
    idx = {int(j): i for i, j in enumerate(r.run.node_id)}
    g_true = np.array([(np.linalg.inv(T_WN[idx[int(n)]]) @ np.r_[r.goal_W, 1.0])[:3] for n in r.node])
    assert np.abs(g_true - r.goal_N).max() < 0.01
    # the loop runs on the estimate: once the vehicle holds, its true offset from the goal is the
    # estimate's offset from the truth (chained global position error), axis by axis
    sel = r.run.t >= r.run.t[0] + 5.0
    est = np.sqrt(np.mean(errors(r.run, r.truth)["global position"][sel] ** 2, axis=0))
    hold = np.sqrt(np.mean((r.p_W - r.goal_W)[r.t >= 5.0] ** 2, axis=0))
    assert np.all((0.7 * est < hold) & (hold < 1.4 * est)), (hold, est)

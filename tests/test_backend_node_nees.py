"""The back end's node NEES in `relnav consistency` (issue 11): the per-node NEES against a hand-made
case, its aggregation over runs by node index, the W placement of the back end's marginals (node 0's
pose as the gauge, as in nodes.csv) against a hand-propagated chain, and (slow) the mean node NEES of
a Monte Carlo of manual-hard flights inside its chi-square interval."""

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from shared.messages import Edge


def _Rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_node_nees_against_a_hand_made_case():
    """Three nodes at known true poses (roll and pitch in the truth, which the node frames drop; one
    yaw error across +-pi), estimates and covariances chosen by hand: NEES = e^T C^-1 e written out
    with the eigen-decomposition C = Q diag(d) Q^T, node 0 (the gauge) left out."""
    from tools.evaluate import node_nees

    # truth: body poses at t = 0, 1, 2, 3 s (ZYX: yaw, pitch, roll); node k's image at t = k
    ypr = np.array([[0.3, 0.0, 0.0], [1.0, 0.05, -0.04], [3.10, -0.03, 0.02], [-2.0, 0.1, 0.1]])
    p_W = np.array([[0.0, 0.0, -1.0], [1.0, 0.5, -1.2], [2.0, -0.5, -1.1], [0.5, 1.5, -0.9]])
    q = Rotation.from_euler("ZYX", ypr).as_quat()  # x, y, z, w
    truth = {"t": np.array([0.0, 1.0, 2.0, 3.0]), "p_W": p_W, "q_WB_xyzw": q}
    T0 = np.eye(4)
    T0[:3, :3] = _Rz(0.3)
    T0[:3, 3] = p_W[0]
    out = SimpleNamespace(node_id=np.array([0, 1, 2]), node_t=np.array([0.0, 1.0, 2.0]), T_WN0=T0)
    est = np.array([[0.0, 0.0, -1.0, 0.3],                     # node 0: the gauge (ignored)
                    [1.1, 0.4, -1.25, 1.02],                  # node 1
                    [2.05, -0.45, -1.1, -3.12]])              # node 2: true yaw 3.10, estimate -3.12
    e1 = np.array([1.0 - 1.1, 0.5 - 0.4, -1.2 + 1.25, 1.0 - 1.02])
    e2 = np.array([2.0 - 2.05, -0.5 + 0.45, 0.0, 3.10 - (-3.12) - 2 * np.pi])  # wrapped: +0.0632 rad
    Q, _ = np.linalg.qr(np.array([[1.0, 2, 0, 1], [0, 1, 3, 0], [2, 0, 1, 1], [1, 1, 0, 2]]))
    d = np.array([0.01, 0.02, 0.005, 0.001])
    C = np.stack([np.eye(4), np.diag([0.01, 0.01, 0.004, 0.002]), Q @ np.diag(d) @ Q.T])
    r = node_nees(out, truth, (np.array([0, 1, 2]), est, C))
    want1 = np.sum(e1**2 / np.array([0.01, 0.01, 0.004, 0.002]))
    want2 = np.sum((Q.T @ e2) ** 2 / d)
    assert r["nodes"] == 2 and r["node_ids"] == [1, 2] and r["dof"] == 4
    np.testing.assert_allclose(r["per_node"], [want1, want2], rtol=1e-9)
    assert r["last"] == pytest.approx(want2, rel=1e-9) and r["mean"] == pytest.approx((want1 + want2) / 2, rel=1e-9)


def test_node_summary_averages_runs_by_node_index_with_exact_intervals():
    """Runs of different lengths: each index is averaged over the runs that have it, its interval is
    chi-square(4 n_k) / n_k; the overall mean is over the indices every run has; the last node's mean
    over each run's own last node."""
    from tools.consistency import node_summary

    runs = [np.array([1.0, 2.0, 3.0]), np.array([5.0, 6.0]), np.array([4.0, 2.0, 9.0, 7.0])]
    times = [np.array([1.0, 2.0, 3.0]), np.array([1.1, 2.1]), np.array([0.9, 1.9, 2.9, 3.9])]
    s = node_summary(runs, times)
    np.testing.assert_allclose(s["per_index"], [10 / 3, 10 / 3, 6.0, 7.0])
    assert list(s["count"]) == [3, 3, 2, 1] and s["nodes"] == (2, 4)
    np.testing.assert_allclose(s["lo"], [chi2.ppf(0.025, 12) / 3] * 2 + [chi2.ppf(0.025, 8) / 2, chi2.ppf(0.025, 4)])
    np.testing.assert_allclose(s["hi"], [chi2.ppf(0.975, 12) / 3] * 2 + [chi2.ppf(0.975, 8) / 2, chi2.ppf(0.975, 4)])
    assert s["mean"] == pytest.approx(10 / 3) and s["mean_per_dof"] == pytest.approx(10 / 12)
    assert s["last"] == pytest.approx((3.0 + 6.0 + 7.0) / 3)
    assert s["bounds"] == pytest.approx((chi2.ppf(0.025, 12) / 3, chi2.ppf(0.975, 12) / 3))
    assert np.isnan(s["nees"][1, 2]) and s["t"][2, 3] == 3.9


def test_node_marginals_in_w_match_a_hand_propagated_chain_from_node_0s_pose():
    """Two independent 4-DoF edges through the back end, placed in W by a node 0 that is yawed and
    offset (the gauge of nodes.csv): poses ``p_W = R_WN0 p + t_WN0``, ``yaw_W = yaw_WN0 + yaw`` and
    the marginals against first-order propagation through the chain written out here
    (``p_2 = t_1 + Rz(psi_1) t_2``, ``psi_2 = psi_1 + psi_2'``), then rotated by ``blkdiag(R_WN0, 1)``."""
    from backend.service import BackEnd
    from tools.outputs import node_marginals_w

    t1, y1, t2, y2 = np.array([1.0, 0.2, -0.1]), 0.6, np.array([0.5, -0.8, 0.05]), -0.3
    C1 = np.diag([0.02, 0.03, 0.01, 0.004]) ** 2
    C1[0, 1] = C1[1, 0] = 0.5 * 0.02 * 0.03
    C2 = np.diag([0.01, 0.04, 0.02, 0.006]) ** 2
    C2[1, 3] = C2[3, 1] = -0.3 * 0.04 * 0.006
    be = BackEnd()
    for k, (t, y, C) in enumerate(((t1, y1, C1), (t2, y2, C2))):
        be.handle(Edge(from_node=k, to_node=k + 1, t=float(k + 1), translation=t.tolist(), yaw=y,
                       covariance=C.ravel().tolist()))
    yaw0 = 2.5
    T0 = np.eye(4)
    T0[:3, :3] = _Rz(yaw0)
    T0[:3, 3] = [3.0, -2.0, -1.5]
    nodes, P, CW = node_marginals_w(be, be.batch_graph(), T0, {0: 0.0, 1: 1.0, 2: 2.0})
    assert list(nodes) == [0, 1, 2]
    p2 = t1 + _Rz(y1) @ t2
    np.testing.assert_allclose(P[1], [*(_Rz(yaw0) @ t1 + T0[:3, 3]), yaw0 + y1], atol=1e-8)
    np.testing.assert_allclose(P[2], [*(_Rz(yaw0) @ p2 + T0[:3, 3]), yaw0 + y1 + y2], atol=1e-8)  # 2.8 rad: no wrap
    dRz = np.array([[-np.sin(y1), -np.cos(y1), 0.0], [np.cos(y1), -np.sin(y1), 0.0], [0.0, 0.0, 0.0]])
    J1 = np.eye(4)
    J1[:3, 3] = dRz @ t2
    J2 = np.eye(4)
    J2[:3, :3] = _Rz(y1)
    M = np.eye(4)
    M[:3, :3] = _Rz(yaw0)
    want = [M @ C1 @ M.T, M @ (J1 @ C1 @ J1.T + J2 @ C2 @ J2.T) @ M.T]
    for k in (1, 2):
        np.testing.assert_allclose(CW[k], want[k - 1], rtol=1e-4, atol=1e-9)
    assert np.all(np.abs(CW[0]) < 1e-9)  # node 0: the gauge


@pytest.mark.slow
def test_backend_node_nees_on_manual_hard_flights_is_inside_its_chi_square_interval(tmp_path):
    """`relnav consistency --scenario manual-hard --calibration` on 12 flights of 30 s (about 48 nodes
    each; synthetic VO with its reported covariance, the realism's calibration errors): the back end's
    node NEES (x, y, z, yaw in W against the true node frames, node 0 the gauge), averaged over the
    runs by node index and then over the indices, inside the 95% chi-square interval of 12 runs,
    [2.56, 5.75] for 4 dof (a factor-2 error either way, 2 or 8, is outside it; the indices of one
    chain are correlated, so the average has at most the spread of one index). The last node's mean
    over the runs (chi-square(48) / 12 for a consistent back end) must not be above that interval
    (overconfidence); its low side is not asserted: over 50 flights of 80 s its 12-run means ranged
    1.8-4.6, wider than chi-square (a run's nodes share one slowly varying error), with the
    back end somewhat conservative on long chains (0.85 per dof over the 50 flights). Measured here:
    4.47 over the indices, 2.26 the last node (below its interval: conservative)."""
    import msgspec

    from tools.consistency import monte_carlo
    from tools.evaluate import chi2_bounds
    from tools.replay import RunConfig

    cfg = RunConfig()
    cfg = msgspec.structs.replace(cfg, filter=msgspec.structs.replace(cfg.filter, use_extrinsics=True,
                                                                     estimate_time_offset=True))
    N = 12
    res = monte_carlo(range(1, N + 1), 30.0, cfg, workdir=tmp_path / "mc", progress=False, scenario="manual-hard")
    nd = res["nodes"]
    lo, hi = chi2_bounds(4, N)
    print("node NEES over indices", nd["mean"], "last", nd["last"], "interval", (lo, hi))
    assert nd["n_runs"] == N and nd["nodes"][0] >= 30, nd["nodes"]
    assert nd["bounds"] == pytest.approx((lo, hi))
    assert lo <= nd["mean"] <= hi, (nd["mean"], (lo, hi), nd["per_index"])
    assert nd["last"] <= hi, (nd["last"], (lo, hi))
    assert nd["mean_per_dof"] <= 1.5

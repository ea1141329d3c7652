"""Pose graph: the 4-DoF edge covariance reaches GTSAM in the right order and frame.

The Monte Carlo test samples edges from their 4x4 covariances (additive noise on x, y, z in the
from-node frame and on yaw, the front end's model), composes the chain by plain matrix products, and
compares the sample spread of the last node (expressed in GTSAM's right-perturbed tangent at the
estimate) with ``gtsam.Marginals``. A deliberately wrong conversion must fail the same check.
"""

import gtsam
import numpy as np
import pytest

from backend import graph as G
from shared.geometry import rot_z, se3, se3_inv, se3_log
from shared.messages import Edge, LoopClosure


def _random_cov4(rng, sig_t=(0.05, 0.02, 0.01), sig_yaw=0.02):
    A = rng.normal(size=(4, 4))
    Q, _ = np.linalg.qr(A)
    # Anisotropic, correlated translation block and a yaw correlated with x.
    s = np.diag([*sig_t, sig_yaw])
    C = s @ (0.7 * np.eye(4) + 0.3 * (Q @ Q.T)) @ s
    C[0, 3] = C[3, 0] = 0.5 * sig_t[0] * sig_yaw
    return 0.5 * (C + C.T)


def _chain(rng, n):
    edges = []
    for k in range(n):
        t = np.array([1.0, 0.4, -0.1]) + 0.2 * rng.normal(size=3)
        yaw = 0.5 + 0.2 * rng.normal()
        edges.append(Edge(from_node=k, to_node=k + 1, t=float(k), translation=t.tolist(), yaw=yaw,
                          covariance=_random_cov4(rng).ravel().tolist()))
    return edges


def _samples(edges, rng, n_samples):
    """Compose the chain with edges drawn from their covariances: list of 4x4 T_W,last."""
    Ts = np.tile(np.eye(4), (n_samples, 1, 1))
    for e in edges:
        noise = rng.multivariate_normal(np.zeros(4), e.matrix(), size=n_samples)
        t = np.asarray(e.translation) + noise[:, :3]
        yaw = e.yaw + noise[:, 3]
        for s in range(n_samples):
            Ts[s] = Ts[s] @ se3(rot_z(yaw[s]), t[s])
    return Ts


def _whitened_eigs(T_est, Ts, C6):
    xi = np.array([se3_log(se3_inv(T_est) @ T) for T in Ts])
    idx = [2, 3, 4, 5]  # rz, tx, ty, tz (roll/pitch are held)
    S = np.cov(xi[:, idx].T)
    C = C6[np.ix_(idx, idx)]
    L = np.linalg.cholesky(C)
    Li = np.linalg.inv(L)
    return np.linalg.eigvalsh(Li @ S @ Li.T), xi


def _graph(edges, convert):
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    v.insert(0, gtsam.Pose3())
    g.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)))
    for e in edges:
        cov6 = convert(e.matrix(), e.yaw)
        T = G.edge_pose3(e.translation, e.yaw)
        g.add(gtsam.BetweenFactorPose3(e.from_node, e.to_node, T, gtsam.noiseModel.Gaussian.Covariance(cov6)))
        v.insert(e.to_node, v.atPose3(e.from_node).compose(T))
    return g, v


def test_monte_carlo_marginals_match_sample_spread():
    rng = np.random.default_rng(5)
    edges = _chain(rng, 8)
    pg = G.PoseGraph()
    for e in edges:
        pg.add_edge(e)
    last = edges[-1].to_node
    C6 = pg.marginal_covariance(last)
    Ts = _samples(edges, np.random.default_rng(11), 4000)
    eigs, xi = _whitened_eigs(pg.T_WN(last), Ts, C6)
    # 4000 samples: whitened sample covariance eigenvalues within ~ +-0.1 of 1.
    assert np.all(np.abs(eigs - 1.0) < 0.12), eigs
    # Sample mean near zero (estimate = composition of the means, to first order).
    assert np.all(np.abs(xi[:, 2:].mean(0)) < 4 * np.sqrt(np.diag(C6)[2:] / len(Ts)) + 2e-3)
    # Roll and pitch held: marginal sigma tiny.
    assert np.sqrt(C6[0, 0]) < 1e-4 and np.sqrt(C6[1, 1]) < 1e-4


def test_monte_carlo_has_power_against_a_wrong_frame():
    """Same check with the translation covariance left in the from-node frame (a plausible bug)."""
    rng = np.random.default_rng(5)
    edges = _chain(rng, 8)

    def wrong(cov4, yaw):
        C = np.zeros((6, 6))
        idx = [2, 3, 4, 5]
        P = np.asarray(cov4)[np.ix_([3, 0, 1, 2], [3, 0, 1, 2])]
        C[np.ix_(idx, idx)] = P
        C[0, 0] = C[1, 1] = G.SIGMA_ROLL_PITCH**2
        return C

    g, v = _graph(edges, wrong)
    C6 = gtsam.Marginals(g, v).marginalCovariance(8)
    Ts = _samples(edges, np.random.default_rng(11), 4000)
    eigs, _ = _whitened_eigs(v.atPose3(8).matrix(), Ts, C6)
    assert np.max(np.abs(eigs - 1.0)) > 0.2, eigs
    # And the right conversion, built the same way, passes.
    g, v = _graph(edges, lambda c, y: G.pose3_cov_from_edge_cov(c, y))
    C6 = gtsam.Marginals(g, v).marginalCovariance(8)
    eigs, _ = _whitened_eigs(v.atPose3(8).matrix(), Ts, C6)
    assert np.all(np.abs(eigs - 1.0) < 0.12)


def test_single_edge_covariance_matches_first_order_map():
    """One edge: the 6x6 marginal of node 1 restricted to [rz, t] equals J cov4 J^T exactly."""
    rng = np.random.default_rng(1)
    cov4 = _random_cov4(rng)
    yaw = 1.1
    cov6 = G.pose3_cov_from_edge_cov(cov4, yaw)
    back = G.edge_cov_from_pose3_cov(cov6, yaw)
    np.testing.assert_allclose(back, cov4, atol=1e-15)
    # Finite-difference the map dt, dyaw -> xi = Log(T^-1 T(dt, dyaw)).
    t = np.array([0.3, -0.2, 0.1])
    T0 = se3(rot_z(yaw), t)
    J = np.zeros((6, 4))
    h = 1e-6
    for k in range(4):
        d = np.zeros(4)
        d[k] = h
        Tp = se3(rot_z(yaw + d[3]), t + d[:3])
        J[:, k] = se3_log(se3_inv(T0) @ Tp) / h
    np.testing.assert_allclose(J @ cov4 @ J.T, cov6 - np.diag([1, 1, 0, 0, 0, 0]) * G.SIGMA_ROLL_PITCH**2,
                               atol=1e-9)


def test_pose_graph_bookkeeping():
    rng = np.random.default_rng(2)
    edges = _chain(rng, 4)
    pg = G.PoseGraph()
    # Out of order: edge 2->3 waits for node 2.
    assert pg.add_edge(edges[0]) == [1]
    assert pg.add_edge(edges[2]) == []
    assert pg.add_edge(edges[1]) == [2, 3]
    assert pg.add_edge(edges[1]) == []  # duplicate resend ignored
    pg.add_edge(edges[3])
    assert pg.nodes() == [0, 1, 2, 3, 4]
    # Dead-reckoned estimate = composition of the edges.
    T = np.eye(4)
    for e in edges:
        T = T @ se3(rot_z(e.yaw), e.translation)
    np.testing.assert_allclose(pg.T_WN(4), T, atol=1e-12)
    cov = np.diag([0.01, 0.01, 0.01, 0.001]).ravel().tolist()
    lc = LoopClosure(from_node=0, to_node=4, translation=list(T[:3, 3]), yaw=float(np.arctan2(T[1, 0], T[0, 0])),
                     covariance=cov, id=7)
    assert pg.add_loop_closure(lc) == 5
    assert pg.add_loop_closure(lc) is None
    assert pg.odometry_factor_indices() == [0, 1, 2, 3, 4]
    assert pg.loop_closure_factor_indices() == [5]
    with pytest.raises(G.GraphError, match="node 9"):
        pg.add_loop_closure(LoopClosure(from_node=0, to_node=9, translation=[0, 0, 0], yaw=0.0,
                                        covariance=cov, id=8))
    assert pg.error() < 1e-12

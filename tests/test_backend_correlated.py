"""Correlated consecutive edges in the back end (backend/correlated.py, backend/graph.py,
backend/outliers.py).

- the Markov terms against Gaussian conditioning of the joint, the factor's Jacobians against
  finite differences of an independent numpy residual;
- the linear-container graph (relinearised to a fixed point) against the exact nonlinear factor
  (``gtsam.CustomFactor``), and edges without cross-covariances giving today's graph exactly;
- GTSAM's marginal of the last node of synthetic correlated chains (tools.synthetic.graph, known
  joint covariance) against the true chained covariance, for the correlated graph and the
  independent-edge graph, and node NEES against truth over a Monte Carlo (slow);
- the odometry chain's relative covariances and PCM's cycle covariance against a Monte Carlo of
  correlated chains.
"""

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from backend import correlated as K
from backend.graph import PoseGraph, between_factor, edge_pose3, pose4_of
from backend.loop_closure import candidates_from_estimate
from backend.outliers import OdometryChain, cycle_covariance, cycle_distance2
from shared import pose4
from shared.geometry import rot_from_euler_zyx, rot_z, se3, se3_exp
from shared.messages import Edge, LoopClosure
from tools.synthetic import graph as S


def _truth(n, radius=2.0, laps=2.0):
    t = S.loop_trajectory(n + 1, radius=radius, laps=laps)
    return np.array([pose4.relative(t[0], x) for x in t])


def _graph(edges, lcs=()):
    pg = PoseGraph()
    for e in edges:
        pg.add_edge(e)
    for lc in lcs:
        pg.add_loop_closure(lc)
    return pg


def _random_joint(rng, rho=0.7):
    """A random positive-definite 8x8 joint covariance of two consecutive 4-DoF edge errors."""
    s = np.diag([0.02, 0.015, 0.01, 0.01])
    A = rng.normal(size=(4, 4))
    Sp = s @ (np.eye(4) + 0.3 * A @ A.T / 4) @ s
    B = rng.normal(size=(4, 4))
    Sc = s @ (np.eye(4) + 0.3 * B @ B.T / 4) @ s
    R = rho * np.linalg.qr(rng.normal(size=(4, 4)))[0]
    Lp, Lc = np.linalg.cholesky(Sp), np.linalg.cholesky(Sc)
    C = Lc @ R @ Lp.T
    return Sp, Sc, C


# ------------------------------------------------------------------ the factor
def test_markov_terms_are_gaussian_conditioning():
    rng = np.random.default_rng(0)
    Sp, Sc, C = _random_joint(rng)
    A, Q = K.markov_terms(Sp, Sc, C)
    joint = np.block([[Sp, C.T], [C, Sc]])
    info = np.linalg.inv(joint)
    # conditional covariance of e_c given e_p = inverse of the information's e_c block;
    # conditional mean A e_p with A = -info_cc^-1 info_cp
    np.testing.assert_allclose(Q, np.linalg.inv(info[4:, 4:]), rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(A, -np.linalg.solve(info[4:, 4:], info[4:, :4]), rtol=1e-9, atol=1e-12)
    with pytest.raises(K.CorrelationError, match="canonical correlation"):
        K.markov_terms(Sp, Sc, 1.5 * np.linalg.cholesky(Sc) @ np.linalg.cholesky(Sp).T)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_jacobians_match_finite_differences_of_the_numpy_residual(seed):
    rng = np.random.default_rng(seed)
    T = [se3(rot_from_euler_zyx(*(0.2 * rng.normal(size=2)), rng.uniform(-3, 3)), 2 * rng.normal(size=3))
         for _ in range(3)]
    Zp = se3(rot_z(rng.uniform(-3, 3)), rng.normal(size=3))
    Zc = se3(rot_z(rng.uniform(-3, 3)), rng.normal(size=3))
    Sp, Sc, C = _random_joint(rng)
    ce = K.CorrelatedEdge.build(4, 5, 6, Zp, Sp, Zc, Sc, C, 1e-5)
    v = gtsam.Values()
    for k, Tk in zip(ce.keys, T):
        v.insert(k, gtsam.Pose3(Tk))
    A, b = ce.linear_factor(v).jacobian()
    L = np.linalg.cholesky(ce.Q6)
    A, b = L @ A, L @ b  # unwhiten
    np.testing.assert_allclose(b, -K.residual(*T, Zp, Zc, ce.B), atol=1e-12)
    h = 1e-6
    J = np.zeros((6, 18))
    for k in range(3):
        for d in range(6):
            dx = np.zeros(6)
            dx[d] = h
            Tp, Tm = list(T), list(T)
            Tp[k], Tm[k] = T[k] @ se3_exp(dx), T[k] @ se3_exp(-dx)
            J[:, 6 * k + d] = (K.residual(*Tp, Zp, Zc, ce.B) - K.residual(*Tm, Zp, Zc, ce.B)) / (2 * h)
    np.testing.assert_allclose(A, J, atol=1e-8 * max(1.0, np.abs(J).max()))
    # the residual's covariance: J_c Q J_c^T in the tangent, roll/pitch held
    np.testing.assert_allclose(K.tangent_pinv(0.3) @ K.tangent_map(0.3), np.eye(4), atol=1e-15)
    # the whitened error at the linearisation point is the nonlinear cost
    w = np.linalg.solve(L, b)
    assert abs(0.5 * float(w @ w) - ce.error(v)) < 1e-10 * ce.error(v)


def _loop_case(seed, n=60, sig_xy=0.05, sig_yaw=np.radians(2.0)):
    rng = np.random.default_rng(seed)
    truth = _truth(n, laps=2.0)
    noise = S.markov_noise(n, rng, sig_xy=sig_xy, sig_z=0.02, sig_yaw=sig_yaw)
    edges = S.correlated_edges(truth, noise, noise.sample(rng))
    lcs = S.loop_closures(truth, S.revisit_pairs(truth, every=4, max_dist=0.5, min_gap=15), rng)
    return truth, noise, edges, lcs


def test_container_graph_equals_the_exact_nonlinear_factor():
    """Odometry with 5 cm / 2 degree correlated edges, two laps with loop closures: the optimum and
    the marginals of the container graph (LM and relinearisation to a fixed point) equal those of
    the same model with exact nonlinear CustomFactors; one LM on frozen linearisations does not."""
    truth, noise, edges, lcs = _loop_case(0)
    assert len(lcs) >= 5
    pg = _graph(edges, lcs)
    assert len(pg.correlated) == len(edges) - 1 and not pg.warnings
    frozen = gtsam.LevenbergMarquardtOptimizer(pg.graph, pg.estimate, gtsam.LevenbergMarquardtParams()).optimize()
    pg.optimize()
    ref = gtsam.NonlinearFactorGraph()
    for k in range(pg.graph.size()):
        ref.add(pg.correlated[k].custom_factor() if k in pg.correlated else pg.graph.at(k))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-15)
    exact = gtsam.LevenbergMarquardtOptimizer(ref, S_values(truth, edges), params).optimize()
    P = np.array([pose4_of(pg.estimate.atPose3(n)) for n in pg.nodes()])
    Pe = np.array([pose4_of(exact.atPose3(n)) for n in pg.nodes()])
    Pf = np.array([pose4_of(frozen.atPose3(n)) for n in pg.nodes()])
    assert np.abs(P - Pe).max() < 1e-6, np.abs(P - Pe).max()
    assert np.abs(Pf - Pe).max() > 1e3 * np.abs(P - Pe).max()  # relinearising matters
    last = pg.nodes()[-1]
    C = pg.marginal_covariance(last)
    Ce = gtsam.Marginals(ref, exact).marginalCovariance(last)
    np.testing.assert_allclose(C[2:, 2:], Ce[2:, 2:], rtol=1e-5, atol=1e-14)
    # the container graph's error at the optimum is the nonlinear cost
    assert abs(pg.error() - ref.error(pg.estimate)) < 1e-9 * ref.error(pg.estimate)


def S_values(truth, edges):
    """Dead-reckoned initial values for a chain of edges (node 0 at the identity)."""
    v = gtsam.Values()
    for k, p in enumerate(S.dead_reckon(edges)):
        v.insert(k, edge_pose3(p[:3], p[3]))
    return v


def test_edges_without_cross_covariance_give_todays_graph():
    rng = np.random.default_rng(1)
    truth = _truth(30)
    noise = S.markov_noise(30, rng)
    e = noise.sample(rng)
    plain = S.correlated_edges(truth, noise, e, with_cross=False)
    pg = _graph(plain)
    assert not pg.correlated and all(r.cross4 is None for r in pg.records if r is not None)
    g = gtsam.NonlinearFactorGraph()
    g.add(pg.graph.at(0))
    for x in plain:
        g.add(between_factor(x.from_node, x.to_node, x.translation, x.yaw, x.matrix()))
    for k in range(1, g.size()):
        assert isinstance(pg.graph.at(k), gtsam.BetweenFactorPose3)
        assert pg.graph.at(k).equals(g.at(k), 0.0)
    np.testing.assert_array_equal(pg.marginal_covariance(30), gtsam.Marginals(g, pg.estimate).marginalCovariance(30))
    # a cross-covariance on the first edge has nothing to refer to: ignored, with a warning
    first = Edge(**{**{f: getattr(plain[0], f) for f in plain[0].__struct_fields__},
                    "cross_covariance": noise.cov[0].ravel().tolist()})
    pg2 = _graph([first, *plain[1:]])
    assert not pg2.correlated and "no edge into node 0" in pg2.warnings[0]


def test_a_cross_covariance_that_does_not_fit_leaves_the_edge_independent():
    rng = np.random.default_rng(2)
    truth = _truth(5)
    noise = S.markov_noise(5, rng)
    edges = S.correlated_edges(truth, noise, noise.sample(rng))
    bad = edges[2]
    L = np.linalg.cholesky(bad.matrix())
    Lp = np.linalg.cholesky(edges[1].matrix())
    edges[2] = Edge(from_node=bad.from_node, to_node=bad.to_node, t=bad.t, translation=bad.translation, yaw=bad.yaw,
                    covariance=bad.covariance, cross_covariance=(1.2 * L @ Lp.T).ravel().tolist())
    pg = _graph(edges)
    assert sorted(pg.correlated) == [2, 4, 5]  # factor 3 (edge 2->3) is a plain between factor
    assert len(pg.warnings) == 1 and pg.warnings[0].startswith("edge 2->3: cross-covariance") and "independent" in pg.warnings[0]
    assert isinstance(pg.graph.at(3), gtsam.BetweenFactorPose3) and pg.records[3].cross4 is None
    # edge 3->4 still refers to edge 2->3 (its own cross-covariance is fine)
    assert pg.correlated[4].keys == (2, 3, 4)


# ------------------------------------------------------------------ marginals against the truth
def _last_node_ratio(n, noise, rng):
    truth = _truth(n)
    e = noise.sample(rng)
    out = {}
    for name, with_cross in (("independent", False), ("correlated", True)):
        edges = S.correlated_edges(truth, noise, e, with_cross)
        pg = _graph(edges)
        pg.optimize()
        _, C = pg.node_covariances([n])
        z = np.array([[*x.translation, x.yaw] for x in edges])
        Ct = S.chained_covariance(z, noise.joint, n)
        Li = np.linalg.inv(np.linalg.cholesky(Ct))
        out[name] = (np.trace(C[0][:3, :3]) / np.trace(Ct[:3, :3]), np.linalg.eigvalsh(Li @ C[0] @ Li.T))
    return out


@pytest.mark.parametrize("n", [130, 500])
def test_last_node_marginal_matches_the_true_chained_covariance(n):
    """First-order Markov edge errors (lag-one correlations 0.5-0.7, the filter's range): the
    correlated graph's marginal equals the true chained covariance (the model is exact); the
    independent-edge graph's is 3-4x too small (measured position trace ratio 0.28 at 130 nodes)."""
    rng = np.random.default_rng(n)
    r = _last_node_ratio(n, S.markov_noise(n, rng), rng)
    ratio, eig = r["correlated"]
    assert abs(ratio - 1) < 1e-4 and np.all(np.abs(eig - 1) < 1e-3), (ratio, eig)
    ratio_i, eig_i = r["independent"]
    assert 0.15 < ratio_i < 0.4 and eig_i.max() < 0.5, (ratio_i, eig_i)


def test_non_markov_errors_are_only_partly_corrected():
    """Filter-like errors with a hidden AR(1) state (tools.synthetic.graph.state_space_noise: lag-k
    correlation 0.5 * 0.85^(k-1), slower than the Markov completion's 0.5^k): the lag-one
    cross-covariances move the marginal from 0.15 to 0.46 of the truth (measured at 130 nodes),
    still too small. The Markov completion is exact only for first-order errors."""
    rng = np.random.default_rng(7)
    noise = S.state_space_noise(130)
    assert np.all(noise.lag_correlation(2) > 0.8 * noise.lag_correlation(1))
    r = _last_node_ratio(130, noise, rng)
    assert 0.1 < r["independent"][0] < 0.2 and 0.35 < r["correlated"][0] < 0.6, r


@pytest.mark.slow
@pytest.mark.parametrize("n,runs,with_lc", [(130, 100, False), (130, 100, True), (500, 30, True)])
def test_node_nees_over_a_monte_carlo(n, runs, with_lc):
    """NEES of the optimised nodes against the truth: the correlated graph inside the 99% chi-square
    interval of the mean (4 dof for the last node, 32 for 8 nodes jointly); the independent-edge
    graph far outside it (measured 3-4 per dof)."""
    from tools.bench.graph_consistency import nees_runs

    res, _ = nees_runs(n, runs, with_lc, np.random.default_rng(n + runs))
    for col, dof in ((0, 4), (1, 32)):
        lo, hi = chi2.ppf(0.005, dof * runs) / runs, chi2.ppf(0.995, dof * runs) / runs
        corr = res["correlated"][:, col].mean()
        indep = res["independent"][:, col].mean()
        assert lo < corr < hi, (col, corr, lo, hi)
        assert indep / dof > 2.0, (col, indep)


# ------------------------------------------------------------------ odometry chain, PCM, candidates
def _chain_case(seed, n=40):
    rng = np.random.default_rng(seed)
    truth = _truth(n, radius=1.5, laps=1.5)
    noise = S.markov_noise(n, rng, sig_xy=0.02, sig_yaw=np.radians(1.0))
    edges = S.correlated_edges(truth, noise, np.zeros((n, 4)))
    z = np.array([[*e.translation, e.yaw] for e in edges])
    chain = OdometryChain(z[:, :3], z[:, 3], noise.cov, 0, noise.cross)
    return rng, truth, noise, z, chain


def _chains(z, errors):
    """(runs, n+1, 4) node poses of chains with edges ``z + errors``."""
    P = np.zeros((len(errors), len(z) + 1, 4))
    for m in range(len(z)):
        P[:, m + 1] = S._compose_v(P[:, m], z[m] + errors[:, m])
    return P


def test_chain_relative_covariance_matches_first_order_and_monte_carlo():
    rng, truth, noise, z, chain = _chain_case(0)
    errors = noise.sample(rng, 4000)
    P = _chains(z, errors)
    for a, b in [(0, 40), (3, 17), (25, 6), (10, 11), (39, 0)]:
        mean, C = chain.relative(a, b)
        # first order, independently: the chain's Jacobian by finite differences, the true joint
        lo, hi = min(a, b), max(a, b)
        sub = noise.joint[4 * lo:4 * hi, 4 * lo:4 * hi]
        J = S.chain_jacobian(z[lo:hi], hi - lo)
        Cf = J @ sub @ J.T
        if a > b:  # a in b's frame, inverted
            Cf = pose4.inverse_cov(S.dead_reckon(_edges(z[lo:hi]))[-1], Cf)[1]
        np.testing.assert_allclose(C, Cf, rtol=1e-6, atol=1e-9 * np.abs(Cf).max())
        rel = np.array([pose4.relative(pa, pb) for pa, pb in zip(P[:, a], P[:, b])])
        d = rel - mean
        d[:, 3] = pose4.wrap(d[:, 3])
        Li = np.linalg.inv(np.linalg.cholesky(C))
        eig = np.linalg.eigvalsh(Li @ np.cov(d.T) @ Li.T)
        assert np.all(np.abs(eig - 1) < 0.15), (a, b, eig)
    # the vectorised position blocks (candidate search) agree with the scalar ones
    a = np.array([0, 5, 17, 39])
    Cv = chain.relative_position_covs(a, 40)
    for k, ai in enumerate(a):
        R = rot_z(chain.P[ai, 3])
        np.testing.assert_allclose(Cv[k], R @ chain.relative(int(ai), 40)[1][:3, :3] @ R.T,
                                   rtol=1e-9, atol=1e-12 * np.abs(Cv[k]).max())


def _edges(z):
    return [Edge(from_node=k, to_node=k + 1, t=0.0, translation=list(z[k, :3]), yaw=float(z[k, 3]),
                 covariance=np.eye(4).ravel().tolist()) for k in range(len(z))]


def test_chain_ignoring_the_correlations_is_overconfident():
    rng, truth, noise, z, chain = _chain_case(1)
    indep = OdometryChain(z[:, :3], z[:, 3], noise.cov, 0)
    _, C = chain.relative(0, 40)
    _, Ci = indep.relative(0, 40)
    assert np.trace(Ci[:3, :3]) < 0.4 * np.trace(C[:3, :3])


@pytest.mark.parametrize("pairs", [((2, 30), (8, 36)), ((5, 25), (30, 38)), ((2, 20), (15, 38))])
def test_cycle_covariance_matches_monte_carlo(pairs):
    """Cycles through two loop closures (disjoint, adjacent and overlapping odometry segments) on a
    correlated chain, loop closures with their own noise."""
    rng, truth, noise, z, chain = _chain_case(2)
    Clc = np.diag([0.03, 0.03, 0.01, np.radians(1.5)]) ** 2
    (i, j), (k, l) = pairs
    za = pose4.relative(truth[i], truth[j])
    zb = pose4.relative(truth[k], truth[l])
    # the chain's mean is the truth (no odometry error); the cycle through the true loop closures
    m, C = cycle_covariance(chain, (i, j, za, Clc), (k, l, zb, Clc))
    assert np.abs(m[:3]).max() < 1e-9 and abs(pose4.wrap(m[3])) < 1e-9
    runs = 4000
    P = _chains(z, noise.sample(rng, runs))
    La = np.linalg.cholesky(Clc)
    cyc = []
    for r in range(runs):
        za_r = za + La @ rng.normal(size=4)
        zb_r = zb + La @ rng.normal(size=4)
        x = pose4.compose(pose4.inverse(za_r), pose4.relative(P[r, i], P[r, k]))
        x = pose4.compose(pose4.compose(x, zb_r), pose4.relative(P[r, l], P[r, j]))
        x[3] = pose4.wrap(x[3])
        cyc.append(x)
    Li = np.linalg.inv(np.linalg.cholesky(C))
    eig = np.linalg.eigvalsh(Li @ np.cov(np.array(cyc).T) @ Li.T)
    assert np.all(np.abs(eig - 1) < 0.15), eig


def test_pcm_distances_of_true_loop_closures_follow_chi_square_only_with_the_correlations():
    """True loop closures on a correlated chain: the cycle distances are chi-square(4) distributed
    under the correlated chain (mean ~4); the independent-edge chain inflates them."""
    rng = np.random.default_rng(3)
    n = 200
    truth = _truth(n, laps=2.0)
    noise = S.markov_noise(n, rng, rho=(0.75, 0.75, 0.6, 0.7))
    pairs = S.revisit_pairs(truth, every=3, max_dist=0.4, min_gap=40)
    d = {"correlated": [], "independent": []}
    for _ in range(10):
        edges = S.correlated_edges(truth, noise, noise.sample(rng))
        lcs = S.loop_closures(truth, pairs, rng)
        pg = _graph(edges)
        chain = OdometryChain.from_graph(pg)
        z = np.array([[*e.translation, e.yaw] for e in edges])
        indep = OdometryChain(z[:, :3], z[:, 3], noise.cov, 0)
        tup = [(lc.from_node, lc.to_node, np.array([*lc.translation, lc.yaw]), lc.matrix()) for lc in lcs]
        h = len(tup) // 2
        for p in range(h):  # disjoint pairs, half the loop closures apart
            d["correlated"].append(cycle_distance2(chain, tup[p], tup[p + h]))
            d["independent"].append(cycle_distance2(indep, tup[p], tup[p + h]))
    corr, ind = np.mean(d["correlated"]), np.mean(d["independent"])
    assert 3.0 < corr < 5.5 and ind > 1.5 * corr, (corr, ind, len(d["correlated"]))


def test_candidate_search_region_holds_the_true_place_at_its_probability():
    """Node 110 revisits node 50 exactly (two laps of 60 nodes). Over a Monte Carlo of correlated
    odometry, node 50 passes the candidate gate (99% chi-square on the dead-reckoned position
    difference) about 99% of the time with the correlated chain; with the correlations ignored the
    region is too small and misses the true place far more often."""
    rng = np.random.default_rng(4)
    n = 119
    truth = _truth(n, laps=2.0)
    assert np.abs(truth[110, :3] - truth[50, :3]).max() < 1e-9
    noise = S.markov_noise(n, rng)
    hits = {"correlated": 0, "independent": 0}
    runs = 100
    for _ in range(runs):
        e = noise.sample(rng)
        for name, with_cross in (("correlated", True), ("independent", False)):
            pg = _graph(S.correlated_edges(truth, noise, e, with_cross))
            assert OdometryChain.from_graph(pg).correlated == with_cross
            hits[name] += 50 in candidates_from_estimate(pg, 110, probability=0.99, max_candidates=200)
    # measured: 99 / 100 and 71 / 100
    assert hits["correlated"] >= 0.95 * runs and hits["independent"] < 0.85 * runs, hits


# ------------------------------------------------------------------ saved maps, the back end
def test_saved_map_keeps_the_correlations_and_optimize_still_runs(tmp_path):
    """The g2o file keeps one EDGE_SE3:QUAT per edge with its marginal information (for other
    tools, and ``relnav optimize``); metadata.json carries each cross-covariance, and load_map
    rebuilds the correlated factors: the same marginals as before saving."""
    from backend.offline import load_input, optimize_graph
    from backend.store import load_map, save_map

    truth, noise, edges, lcs = _loop_case(3, n=40)
    pg = _graph(edges, lcs[:3])
    pg.optimize()
    save_map(tmp_path / "map", pg)
    text = (tmp_path / "map" / "graph.g2o").read_text()
    assert text.count("EDGE_SE3:QUAT") == len(edges) + 3
    back, _, meta = load_map(tmp_path / "map")
    assert sum("cross_covariance" in k for k in meta["edges"]) == len(edges) - 1
    assert sorted(back.correlated) == sorted(pg.correlated)
    for k in pg.correlated:
        np.testing.assert_allclose(back.records[k].cross4, pg.records[k].cross4, rtol=1e-12, atol=1e-18)
    last = pg.nodes()[-1]
    np.testing.assert_allclose(back.marginal_covariance(last)[2:, 2:], pg.marginal_covariance(last)[2:, 2:],
                               rtol=1e-6, atol=1e-15)
    # relnav optimize reads graph.g2o alone (the edges' marginal information): it still runs
    res = optimize_graph(load_input(tmp_path / "map"))
    assert res.values.size() == len(pg.nodes())


def _flight(n, seed, session=0):
    import msgspec

    rng = np.random.default_rng(seed)
    truth = _truth(n)
    noise = S.markov_noise(n, rng)
    return [msgspec.structs.replace(e, session=session) for e in S.correlated_edges(truth, noise, noise.sample(rng))]


def _check_marginals_against_chain(be, nodes, P, C, seg, edges):
    """Poses of ``seg``'s nodes = its edges chained from the identity at its first node; marginals =
    the chain's covariance relative to that node (OdometryChain, independent of GTSAM's marginals;
    GTSAM's also has the roll/pitch held at 1e-5 rad per edge: 1e-10 m^2 of lever-arm terms)."""
    from backend.validation import NODE_STRIDE

    row = {int(n): k for k, n in enumerate(nodes)}
    keys = list(seg.keys())
    dr = S.dead_reckon(edges)
    dr[:, 3] = pose4.wrap(dr[:, 3])
    np.testing.assert_allclose(P[[row[k] for k in keys]], dr, atol=1e-9)
    chain = OdometryChain.from_graph(seg.graph)
    for k in keys[2::4] + [keys[-1]]:
        np.testing.assert_allclose(C[row[k]], chain.relative(keys[0], k)[1], rtol=1e-4, atol=1e-9)
    assert all(k // NODE_STRIDE == keys[0] // NODE_STRIDE for k in keys)


def test_back_end_keeps_an_edge_whose_joint_covariance_is_not_positive_definite_as_independent():
    from backend.service import BackEnd

    edges = _flight(12, 5)
    bad = edges[5]
    # within Cauchy-Schwarz entry by entry (the back end's check), but canonical correlation > 1
    dc, dp = np.sqrt(np.diag(bad.matrix())), np.sqrt(np.diag(edges[4].matrix()))
    cross = 0.9 * np.outer(dc, dp)
    edges[5] = Edge(from_node=bad.from_node, to_node=bad.to_node, t=bad.t, translation=bad.translation, yaw=bad.yaw,
                    covariance=bad.covariance, cross_covariance=cross.ravel().tolist())
    be = BackEnd()
    for e in edges:
        out = be.handle(e)
        assert out and type(out[0]).__name__ == "Ack" and out[0].key == e.to_node  # kept: nothing lost
    assert len(be.errors) == 1 and be.errors[0].startswith("edge 5->6: cross-covariance")
    assert "canonical correlation" in be.errors[0] and be.counts["cross_covariance_unused"] == 1
    pg = be.batch_graph()
    assert sorted(ce.keys for ce in pg.correlated.values()) == [(h, h + 1, h + 2) for h in range(11) if h != 4]
    nodes, P, C = be.node_marginals()
    assert list(nodes) == list(range(13)) and np.all(np.linalg.eigvalsh(C[1:]) > 0)
    _check_marginals_against_chain(be, nodes, P, C, be.segments[0], edges)


def test_a_refused_cross_covariance_restarts_the_chain_and_its_correlations():
    from backend.service import BackEnd

    edges = _flight(12, 5)
    bad = edges[5]
    edges[5] = Edge(from_node=bad.from_node, to_node=bad.to_node, t=bad.t, translation=bad.translation, yaw=bad.yaw,
                    covariance=bad.covariance, cross_covariance=(5.0 * np.asarray(bad.cross_covariance)).tolist())
    be = BackEnd()
    for e in edges:
        out = be.handle(e)
        if e is edges[5]:
            assert (type(out[0]).__name__, out[0].code, out[0].key) == ("Reject", "cross_covariance", 6)
        else:
            assert type(out[0]).__name__ == "Ack" and out[0].key == e.to_node
    # two chains, 0..5 and 6..12 (its own part, anchored at node 6); the edge 6->7 is the first of its
    # chain: its cross-covariance (with the refused 5->6) is dropped, so it is independent, and
    # correlations start again with 7->8
    assert [(s.start, s.end) for s in be.segments] == [(0, 5), (6, 12)]
    pg = be.batch_graph()
    assert sorted(ce.keys for ce in pg.correlated.values()) == (
        [(h, h + 1, h + 2) for h in range(4)] + [(h, h + 1, h + 2) for h in range(6, 11)])
    r67 = next(r for r in pg.records if r is not None and (r.i, r.j) == (6, 7))
    assert r67.cross4 is None and not any(r is not None and (r.i, r.j) == (5, 6) for r in pg.records)
    nodes, P, C = be.node_marginals()
    assert list(nodes) == list(range(13))
    _check_marginals_against_chain(be, nodes, P, C, be.segments[0], edges[:5])
    _check_marginals_against_chain(be, nodes, P, C, be.segments[1], edges[6:])
    assert np.all(np.abs(C[6]) < 1e-10)  # the second part's anchor


def test_correlated_edges_of_two_flights_stay_in_their_own_chains_and_isam2_matches_the_batch():
    from backend.service import BackEnd
    from backend.validation import NODE_STRIDE

    A, B = _flight(14, 7, session=0xA), _flight(10, 8, session=0xB)
    be = BackEnd()
    for e in A + B:
        assert type(be.handle(e)[0]).__name__ == "Ack"
    pg = be.batch_graph()
    keys = sorted(ce.keys for ce in pg.correlated.values())
    assert keys == ([(h, h + 1, h + 2) for h in range(13)]
                    + [(NODE_STRIDE + h, NODE_STRIDE + h + 1, NODE_STRIDE + h + 2) for h in range(9)])
    nodes, P, C = be.node_marginals()
    _check_marginals_against_chain(be, nodes, P, C, be.segments[0], A)
    _check_marginals_against_chain(be, nodes, P, C, be.segments[1], B)
    # a loop closure joins the flights: one part, the optimiser rebuilt; iSAM2 (its batch LM with the
    # correlated factors relinearised) and the batch map agree
    lc = LoopClosure(from_node=3, to_node=NODE_STRIDE + 2, translation=[0.3, -0.2, 0.0], yaw=0.1,
                     covariance=np.diag([0.05**2, 0.05**2, 0.02**2, np.radians(2.0)**2]).ravel().tolist(),
                     source="test", id=1)
    be.handle(lc)
    assert list(be.in_graph) == [1]
    pg = be.batch_graph()
    assert len(pg.correlated) == 22
    poses = be.poses()
    for n in pg.nodes():
        p = pose4_of(pg.estimate.atPose3(n))
        assert np.max(np.abs(pose4.wrap(np.asarray(poses[n]) - p))) < 1e-6
    p_b = poses[NODE_STRIDE + 2]
    want = pose4.compose(poses[3], [0.3, -0.2, 0.0, 0.1])  # the only relation: the loop closure itself
    assert np.max(np.abs(pose4.wrap(p_b - want))) < 1e-6


def test_a_corrupt_cross_covariance_in_a_saved_map_is_a_clear_error(tmp_path):
    import json

    from backend.store import StoreError, load_map, save_map

    truth, noise, edges, lcs = _loop_case(4, n=10)
    save_map(tmp_path / "map", _graph(edges))
    meta_path = tmp_path / "map" / "metadata.json"
    meta = json.loads(meta_path.read_text())
    meta["edges"][3]["cross_covariance"] = meta["edges"][3]["cross_covariance"][:15]
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(StoreError, match=r"metadata.json: edge 3->4: cross_covariance must have 16 numbers"):
        load_map(tmp_path / "map")

"""VO-only runs (no IMU): the 6-DoF pose graph's conventions, loop-closure screening, the run on
real frames (tests/data/tum_fr1_rpy_mini), its map in the viewer, and the front end's refusal of a
recording without IMU."""

from __future__ import annotations

import time
from pathlib import Path

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from backend.graph6 import Chain6, LoopScreen6, PoseGraph6, _cycle, pose_candidates
from shared.geometry import se3_exp, se3_inv, se3_log

FIXTURE = Path(__file__).parent / "data" / "tum_fr1_rpy_mini"
OFFSET = -0.006  # tools.vo.FR1_RPY_TRUTH_OFFSET_S


def _spd(rng, sr=0.01, st=0.01) -> np.ndarray:
    """A random 6x6 covariance with correlations, rotation ~sr rad and translation ~st m."""
    A = rng.normal(size=(6, 6)) * np.array([sr] * 3 + [st] * 3)[:, None]
    return A @ A.T / 6 + np.diag([sr * sr] * 3 + [st * st] * 3) * 0.2


def _pose(rng, rot=0.6, trans=0.8) -> np.ndarray:
    return se3_exp(np.concatenate([rng.normal(size=3) * rot, rng.normal(size=3) * trans]))


def _nees_bounds(n: int, dof: int = 6, p: float = 0.999) -> tuple[float, float]:
    """Two-sided interval of the mean of n independent chi-square(dof) values."""
    return chi2.ppf((1 - p) / 2, n * dof) / n, chi2.ppf((1 + p) / 2, n * dof) / n


# ---------------------------------------------------------------------------------------------
# Conventions: the VO's covariance ([omega, v], right perturbation) is GTSAM's
# ---------------------------------------------------------------------------------------------
def test_vo_covariance_convention_is_gtsams_monte_carlo_against_marginals():
    """Measurements drawn as the VO reports them (``Z = T_true Exp(n)``, n ~ N(0, Sigma)) on a
    3-node graph with a loop closure: the optimised poses' errors ``Log(T_true^-1 T_est)`` have
    the covariance GTSAM's marginals give (NEES within the chi-square interval), and the other
    convention (left perturbation ``Exp(n) T_true``) fails the same check."""
    rng = np.random.default_rng(3)
    T_true = [np.eye(4), _pose(rng), _pose(rng)]
    T_true[2] = T_true[1] @ _pose(rng)
    edges = [(0, 1), (1, 2), (0, 2)]
    covs = [_spd(rng, 0.02, 0.03) for _ in edges]
    n = 400

    def run(right: bool) -> float:
        nees = []
        for _ in range(n):
            g = PoseGraph6()
            g.anchor(0)
            for k, (i, j) in enumerate(edges):
                Z = se3_inv(T_true[i]) @ T_true[j]
                x = np.linalg.cholesky(covs[k]) @ rng.normal(size=6)
                Z = Z @ se3_exp(x) if right else se3_exp(x) @ Z
                if k < 2:
                    g.add_odometry(i, j, Z, covs[k])
                else:
                    g.add_loop_closure(i, j, Z, covs[k], lc_id=1)
            g.optimize()
            # joint error of nodes 1 and 2 with their joint marginal (right perturbation at the estimate)
            e = np.concatenate([se3_log(se3_inv(T_true[k]) @ g.T_WC(k)) for k in (1, 2)])
            keys = gtsam.KeyVector([1, 2])
            M = gtsam.Marginals(g.graph, g.estimate).jointMarginalCovariance(keys).fullMatrix()
            nees.append(float(e @ np.linalg.solve(M, e)))
        return float(np.mean(nees))

    lo, hi = _nees_bounds(n, 12)
    right = run(True)
    assert lo < right < hi, right
    left = run(False)
    assert not lo < left < hi, left  # the check can tell the conventions apart


def test_chained_covariance_equals_gtsams_marginal():
    """:class:`Chain6`'s relative covariance (prefix sums of world-frame perturbations) against
    GTSAM's marginal of the last node of an odometry-only chain anchored at node 0 (the same
    quantity computed by an independent method), and against a Monte Carlo of the chain."""
    rng = np.random.default_rng(5)
    E = [_pose(rng, 0.4, 0.5) for _ in range(7)]
    C = [_spd(rng, 0.01, 0.02) for _ in E]
    g = PoseGraph6()
    g.anchor(0)
    for k, (e, c) in enumerate(zip(E, C)):
        g.add_odometry(k, k + 1, e, c)
    chain = g.chain()
    for a, b in ((0, 7), (0, 3)):
        T, Cr = chain.relative(a, b)
        assert np.allclose(T, se3_inv(g.T_WC(a)) @ g.T_WC(b), atol=1e-9)
        if a == 0:
            M = g.marginal_covariance(b)
            assert np.allclose(Cr, M, rtol=1e-5, atol=1e-10), np.abs(Cr - M).max()
    # middle of the chain, reversed direction: Monte Carlo of the composed noisy edges
    a, b = 5, 2
    T0, C0 = chain.relative(a, b)
    L = [np.linalg.cholesky(c) for c in C]
    n = 3000
    err = np.empty((n, 6))
    for s in range(n):
        Tn = [np.eye(4)]
        for e, l in zip(E, L):
            Tn.append(Tn[-1] @ e @ se3_exp(l @ rng.normal(size=6)))
        err[s] = se3_log(se3_inv(T0) @ se3_inv(Tn[a]) @ Tn[b])
    q = np.einsum("ni,ni->n", err, np.linalg.solve(C0, err.T).T)
    lo, hi = _nees_bounds(n)
    assert lo < q.mean() < hi, q.mean() / 6


def test_cycle_covariance_with_shared_edges_monte_carlo():
    """The first-order covariance of a PCM cycle through two loop closures whose odometry segments
    share edges (``a: 1 -> 8``, ``b: 5 -> 3``: segments 1 -> 5 and 3 -> 8 share edges 4 and 5)
    against a Monte Carlo of the nonlinear cycle; the same cycle with the two segments drawn from
    independent noise (what composing them as independent assumes) does not fit it."""
    rng = np.random.default_rng(11)
    E = [_pose(rng, 0.3, 0.4) for _ in range(9)]
    C = [_spd(rng, 0.01, 0.01) for _ in E]
    chain = Chain6(E, C)
    Tt = chain.T  # true poses (the chain built from the true edges)
    i, j, k, l = 1, 8, 5, 3
    Ca, Cb = _spd(rng, 0.005, 0.005), _spd(rng, 0.005, 0.005)
    Za, Zb = se3_inv(Tt[i]) @ Tt[j], se3_inv(Tt[k]) @ Tt[l]
    e0, S = _cycle(chain, [("lc", Za, Ca, True), ("odo", i, k), ("lc", Zb, Cb, False), ("odo", l, j)])
    assert np.abs(e0).max() < 1e-9  # the truth closes the cycle
    L = [np.linalg.cholesky(c) for c in C]

    def noisy_chain():
        Tn = [np.eye(4)]
        for e, m in zip(E, L):
            Tn.append(Tn[-1] @ e @ se3_exp(m @ rng.normal(size=6)))
        return Tn

    n = 3000
    err, err_indep = np.empty((n, 6)), np.empty((n, 6))
    for s in range(n):
        za = Za @ se3_exp(np.linalg.cholesky(Ca) @ rng.normal(size=6))
        zb = Zb @ se3_exp(np.linalg.cholesky(Cb) @ rng.normal(size=6))
        T1, T2 = noisy_chain(), noisy_chain()
        err[s] = se3_log(se3_inv(za) @ se3_inv(T1[i]) @ T1[k] @ zb @ se3_inv(T1[l]) @ T1[j])
        err_indep[s] = se3_log(se3_inv(za) @ se3_inv(T1[i]) @ T1[k] @ zb @ se3_inv(T2[l]) @ T2[j])
    lo, hi = _nees_bounds(n)
    q = np.einsum("ni,ni->n", err, np.linalg.solve(S, err.T).T)
    assert lo < q.mean() < hi, q.mean() / 6
    q2 = np.einsum("ni,ni->n", err_indep, np.linalg.solve(S, err_indep.T).T)
    assert not lo < q2.mean() < hi, q2.mean() / 6


def test_pairwise_cycles_vectorised_equal_the_general_cycle():
    """:func:`pairwise_d2` (PCM's rows, vectorised, with the shared-edge term) equals
    :func:`cycle_distance2` of the same cycles (checked above by Monte Carlo) for closures in
    every order of their nodes: forwards, backwards, overlapping, nested, disjoint."""
    from backend.graph6 import cycle_distance2, pairwise_d2

    rng = np.random.default_rng(7)
    E = [_pose(rng, 0.3, 0.4) for _ in range(12)]
    chain = Chain6(E, [_spd(rng, 0.01, 0.02) for _ in E], first=3)
    pairs = [(int(a), int(b)) for a, b in rng.integers(3, 16, (60, 2))]
    Z = np.array([se3_inv(chain.pose(a)) @ chain.pose(b) @ se3_exp(rng.normal(size=6) * 0.03) for a, b in pairs])
    C = np.array([_spd(rng, 0.01, 0.01) for _ in pairs])
    old = {"i": [a for a, _ in pairs], "j": [b for _, b in pairs], "Z": Z, "C": C}
    for k, l in ((5, 14), (14, 5), (9, 9), (3, 15)):
        Zb = se3_inv(chain.pose(k)) @ chain.pose(l) @ se3_exp(rng.normal(size=6) * 0.03)
        Cb = _spd(rng, 0.01, 0.01)
        d = pairwise_d2(chain, old, k, l, Zb, Cb)
        ref = [cycle_distance2(chain, [("lc", Z[q], C[q], True), ("odo", a, k), ("lc", Zb, Cb, False), ("odo", l, b)])
               for q, (a, b) in enumerate(pairs)]
        assert np.allclose(d, ref, rtol=1e-9, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# Screening
# ---------------------------------------------------------------------------------------------
def _synthetic_loops(rng, sigma_odo, sigma_lc, pairs, n_nodes=30):
    """A noisy odometry chain (per-edge sigma ``sigma_odo``) and closures ``pairs`` drawn from the
    truth with sigma ``sigma_lc``: ``(chain, [(i, j, Z, C)], true poses)``."""
    E = [se3_exp(np.concatenate([rng.normal(size=3) * 0.1, rng.normal(size=3) * 0.05])) for _ in range(n_nodes - 1)]
    C = [np.eye(6) * sigma_odo ** 2 for _ in E]
    Tt = Chain6(E, C).T
    chain = Chain6([e @ se3_exp(sigma_odo * rng.normal(size=6)) for e in E], C)
    Cl = np.eye(6) * sigma_lc ** 2
    loops = [(i, j, se3_inv(Tt[i]) @ Tt[j] @ se3_exp(sigma_lc * rng.normal(size=6)), Cl) for i, j in pairs]
    return chain, loops, Tt


def test_screening_rejects_a_wrong_closure():
    """1. Good odometry: correct closures (noise as their covariance says) pass, a wrong one (4 cm
    and 2 degrees off) fails the check against the odometry. 2. Drifting odometry (1 cm, 0.6 deg
    per edge) whose chained covariance lets a wrong closure (5 cm, 3 deg off over 16 keyframes)
    pass that check: PCM leaves it out, since the tight closures between neighbouring nodes
    contradict it."""
    rng = np.random.default_rng(2)
    pairs = [(int(i), int(i) + int(g)) for i, g in zip(rng.integers(0, 20, 12), rng.integers(5, 10, 12))]
    chain, loops, Tt = _synthetic_loops(rng, 3e-3, 4.5e-3, pairs)
    s = LoopScreen6(0.99, 0.999)
    for k, (i, j, Z, C) in enumerate(loops):
        assert s.submit(chain, i, j, Z, C, k)[0]
    bad = se3_inv(Tt[4]) @ Tt[20] @ se3_exp([0.0, 0.035, 0.0, 0.04, 0.0, 0.0])
    ok, d2 = s.submit(chain, 4, 20, bad, loops[0][3], 99)
    assert not ok and d2 > chi2.ppf(0.999, 6) and "odometry" in s.rejected[99]
    assert sorted(s.accepted()) == list(range(len(loops)))

    pairs = [(4, 21), (5, 20), (3, 20), (4, 19), (10, 25), (2, 12)]
    chain, loops, Tt = _synthetic_loops(rng, 1e-2, 1e-3, pairs)
    s = LoopScreen6(0.99, 0.999)
    for k, (i, j, Z, C) in enumerate(loops):
        assert s.submit(chain, i, j, Z, C, k)[0]
    assert sorted(s.accepted()) == list(range(len(loops)))
    bad = se3_inv(Tt[4]) @ Tt[20] @ se3_exp([0.0, 0.05, 0.0, 0.05, 0.0, 0.0])
    ok, d2 = s.submit(chain, 4, 20, bad, loops[0][3], 99)
    assert ok  # within the chained covariance of 16 drifting edges
    assert sorted(s.accepted()) == list(range(len(loops)))  # but not in the largest consistent set


def test_pose_candidates_find_overlapping_views():
    """Nodes whose estimated view is within the overlap region are candidates, ordered by how near;
    a node looking the other way is not (even with the chained covariance)."""
    E = [se3_exp([0.0, 0.2, 0.0, 0.0, 0.0, 0.0]) for _ in range(12)]  # turning 0.2 rad per keyframe
    C = [np.diag([1e-6] * 6) for _ in E]
    chain = Chain6(E, C)
    T = {k: chain.T[k] for k in range(13)}
    T[12] = T[1] @ se3_exp([0.0, 0.05, 0.0, 0.01, 0.0, 0.0])  # the last node came back near node 1
    c = pose_candidates(T, chain, 12, 2, np.radians(30), 0.5, 0.99, 5)
    assert c[0] == 1 and set(c) <= {0, 1, 2, 3}
    assert 6 not in c  # 1 rad away


# ---------------------------------------------------------------------------------------------
# The graph's edge covariance: the VO's covariance without its own per-image terms
# ---------------------------------------------------------------------------------------------
def _keyframe_jacobian(T: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """d Log(T^-1 (T_K Exp(a))^-1 T_C) / d a at a = 0 (T = T_K^-1 T_C; the keyframe camera's right
    perturbation a), by central differences: independent of ``se3_adjoint``."""
    J = np.zeros((6, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        J[:, k] = (se3_log(se3_inv(T) @ se3_inv(se3_exp(d)) @ T) - se3_log(se3_inv(T) @ se3_inv(se3_exp(-d)) @ T)) / (2 * h)
    return J


def test_edge_cov_removes_both_images_terms_as_the_vo_added_them():
    """A synthetic VO result whose covariance is a residual part R plus the two images' own errors,
    written out here from the model (shared/MODEL.md "VO covariance on a real Kinect": per image
    ``(s_r^2 + (tau |w|)^2)`` rad^2 and ``(s_t^2 + (rho z)^2)`` m^2 per axis; the keyframe image's
    mapped by the finite-difference Jacobian of T_CrC's error): ``edge_cov`` returns
    ``residual_scale R``. Without the image terms only the constant part would go (the old
    behaviour), leaving the rate and depth terms in the edge: a large difference here."""
    import msgspec

    from frontend.vo_config import kinect_profile
    from tools.vo_only import GraphConfig, VoOnlyConfig

    rng = np.random.default_rng(7)
    vo = msgspec.structs.replace(kinect_profile(), image_sigma_trans=1.5e-3)  # all four terms nonzero
    cfg = VoOnlyConfig(vo=vo, graph=GraphConfig(residual_scale=0.4, image_sigma_rot=5e-3, image_sigma_trans=6e-3))
    for _ in range(5):
        T = _pose(rng, rot=0.15, trans=0.1)
        R = _spd(rng, 1e-3, 2e-3)
        z_C, z_K = rng.uniform(0.8, 3.0, 2)
        w_C, w_K = rng.uniform(0.2, 1.5, 2)  # rad/s
        F = lambda z, w: np.diag([vo.image_sigma_rot ** 2 + (vo.image_rate_sigma_s * w) ** 2] * 3
                                 + [vo.image_sigma_trans ** 2 + (vo.image_sigma_trans_rel * z) ** 2] * 3)
        J = _keyframe_jacobian(T)
        C = R + F(z_C, w_C) + J @ F(z_K, w_K) @ J.T
        got = cfg.edge_cov(T, C, (z_C, w_C, z_K, w_K))
        assert np.allclose(got, 0.4 * R, rtol=1e-6, atol=1e-6 * np.abs(R).max()), np.abs(got / (0.4 * R) - 1).max()
        old = cfg.edge_cov(T, C)  # constant part only
        assert np.trace(old) > 1.2 * np.trace(0.4 * R)


def test_edge_cov_of_real_vo_results_is_the_vos_residual_covariance(monkeypatch):
    """On the fixture's real frames: the covariance the VO had before it added the image terms
    (captured at ``_add_image_floor``) is what ``edge_cov`` returns (over residual_scale) from the
    result's covariance and ``info["image_terms"]``."""
    from frontend.vo import KeyframeVO
    from tools import vo as V
    from tools.vo_only import load_config

    captured = []
    orig = KeyframeVO._add_image_floor

    def spy(self, T_CrC, cov, kf=None, info=None):
        captured.append(np.array(cov, float))
        return orig(self, T_CrC, cov, kf, info)

    monkeypatch.setattr(KeyframeVO, "_add_image_floor", spy)
    rec = V.open_recording(FIXTURE)
    cfg = load_config(None, True)
    frames = list(rec.frames())[:6]
    recs = V.run_relnav(frames, rec.camera, cfg.vo)
    ok = [r for r in recs if r.status == "ok"]
    assert len(ok) >= 4 and len(captured) == len(ok)
    terms = np.array([r.info["image_terms"] for r in ok])
    assert (terms[:, [0, 2]] > 0.3).all() and (terms[:, 1] > 0).sum() >= 3  # depth and rate terms are in
    for r, R in zip(ok, captured):
        got = cfg.edge_cov(r.T_KC, r.cov, r.info["image_terms"]) / cfg.graph.residual_scale
        assert np.allclose(got, R, rtol=1e-6, atol=1e-9 * np.abs(R).max())


# ---------------------------------------------------------------------------------------------
# The run on real frames
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fixture_run(tmp_path_factory):
    from tools.cli import main

    out = tmp_path_factory.mktemp("vo_only") / "run"
    code = main(["run", str(FIXTURE), "--out", str(out), "--truth-offset", str(OFFSET), "--quiet"])
    assert code == 0
    return out


def test_vo_only_run_end_to_end_on_the_fixture(fixture_run):
    """``relnav run`` on a TUM folder: every file; the keyframe trajectories start at the identity;
    the optimised keyframes agree with the motion capture within the graph's own joint covariance
    (chi-square, 99.9%); loop closures were found and accepted, each within its covariance."""
    import json

    from backend.graph6 import load_map6
    from shared.datasets import read_tum
    from shared.geometry import quat_to_rot_batch
    from tools import vo as V

    out = fixture_run
    for f in ("keyframes_vo.tum", "keyframes_optimized.tum", "trajectory_vo.tum", "trajectory_optimized.tum",
              "vo.csv", "edges6.csv", "loop_closures.csv", "config.toml", "report.md", "metrics.json",
              "map/graph.g2o", "map/metadata.json"):
        assert (out / f).is_file(), f
    t, p, q = read_tum(out / "keyframes_optimized.tum")
    assert np.allclose(p[0], 0, atol=1e-6) and np.allclose(np.abs(q[0]), [0, 0, 0, 1], atol=1e-6)
    m = json.loads((out / "metrics.json").read_text())
    assert m["counts"]["keyframes"] == len(t) >= 4
    s = m["loop_closure_summary"]["accepted"]
    assert s["n"] >= 3 and s["beyond_99.9"] == 0
    # joint NEES of the optimised keyframes (relative to the anchored first one) against the truth
    pg, kfs, meta = load_map6(out / "map")
    assert meta["loop_closures"] == s["n"] and sorted(kfs) == pg.nodes()
    rec = V.open_recording(FIXTURE)
    T_true, valid = V.truth_at(t, V.shift_truth(rec.truth, OFFSET))
    assert valid.all()
    nodes = pg.nodes()[1:]
    T_est = np.tile(np.eye(4), (len(t), 1, 1))
    T_est[:, :3, :3] = quat_to_rot_batch(q)
    T_est[:, :3, 3] = p
    e = np.concatenate([se3_log(se3_inv(se3_inv(T_true[0]) @ T_true[k]) @ T_est[k]) for k in nodes])
    M = gtsam.Marginals(pg.graph, pg.estimate).jointMarginalCovariance(gtsam.KeyVector(nodes)).fullMatrix()
    nees = float(e @ np.linalg.solve(M, e))
    dof = e.size
    assert chi2.ppf(0.001, dof) < nees < chi2.ppf(0.999, dof), (nees, dof)
    # and the ATE of every frame is that of the VO it is made of (nothing lost), a few mm here
    fr = m["frames"]
    assert fr["optimized"]["ate_m"] <= 1.5 * fr["vo"]["ate_m"]


def test_screening_rejects_a_wrong_closure_on_real_frames(fixture_run):
    """The closures the fixture run accepted, screened again with one of them moved by 3 cm: the
    moved one is rejected, the others kept."""
    from backend.graph6 import load_map6

    pg, _, _ = load_map6(fixture_run / "map")
    chain = pg.chain()
    lcs = [r for r in pg.records if r is not None and r.kind == "loop_closure"]
    assert len(lcs) >= 3
    s = LoopScreen6(0.99, 0.999)
    for r in lcs:
        assert s.submit(chain, r.i, r.j, r.T, r.cov, r.lc_id)[0]
    r = lcs[len(lcs) // 2]
    wrong = r.T @ se3_exp([0.0, 0.0, 0.0, 0.03, 0.0, 0.0])
    ok, _ = s.submit(chain, r.i, r.j, wrong, r.cov, 10 ** 6)
    assert not ok or 10 ** 6 not in s.accepted()
    assert sorted(s.accepted()) == sorted(x.lc_id for x in lcs)


def test_vo_only_map_in_the_browser(fixture_run, tmp_path, free_port):
    """``relnav view RUN`` on a VO-only run: the map's nodes, odometry edges, loop closures and the
    keyframes' point cloud are drawn (headless Chromium screenshot, as tests/test_viewer.py)."""
    from conftest import browser_page
    from tools.viewer import R_VIEW_OPTICAL, Viewer, load_map_view

    v = load_map_view(fixture_run)
    n = len(v.node_p_W)
    assert n >= 4 and len(v.edges) == n - 1 and len(v.loops) >= 3 and len(v.points_W) > 10000
    # the first camera looks north: its points are in front (north) of it, at 0.5-4 m
    assert np.allclose(v.node_p_W[0], 0, atol=1e-6) and abs(v.node_yaw[0]) < 1e-6
    assert np.median(v.points_W[:, 0]) > 0.5 and np.abs(R_VIEW_OPTICAL @ R_VIEW_OPTICAL.T - np.eye(3)).max() < 1e-12
    viewer = Viewer(port=free_port())
    viewer.show(v)
    try:
        with browser_page(tmp_path / "profile", f"http://127.0.0.1:{viewer.port}/") as page:
            page.get_by_text(f"{n} nodes, {n - 1} edges, {len(v.loops)} loop closures").wait_for(timeout=45000)
            time.sleep(2.0)
            shot = tmp_path / "vo_map.png"
            page.screenshot(path=str(shot))
    finally:
        viewer.close()
    import cv2

    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (700, 1000)
    assert img.reshape(-1, 3).std(axis=0).max() > 10


# ---------------------------------------------------------------------------------------------
# Keyframe messages, inputs without IMU
# ---------------------------------------------------------------------------------------------
def test_keyframe_message_keypoints_are_ideal_pixels():
    """For a distorted camera the message's keypoints are the undistorted pixels (OpenCV's
    undistortPoints of the raw ones, computed here independently) and back-project with the
    message's pinhole to the keyframe's points."""
    import cv2

    from frontend.frontend import keyframe_message
    from frontend.vo import KeyframeVO
    from frontend.vo_config import kinect_profile
    from shared.config import VehicleConfig
    from tools import vo as V

    rec = V.open_recording(FIXTURE)
    cam = rec.camera
    assert np.any(np.asarray(cam.distortion) != 0)
    frame, _ = next(iter(rec.frames()))
    vo = KeyframeVO(cam, kinect_profile())
    assert vo.process(frame).new_keyframe
    kf = vo.keyframe
    msg = keyframe_message(0, kf, 0.0, 0.0, VehicleConfig(camera=cam), images=False)
    k = np.asarray(msg.keypoints).reshape(-1, 3)
    ref = cv2.undistortPoints(kf.feats.uv.reshape(-1, 1, 2).astype(np.float64), cam.K, cam.D, P=cam.K,
                              ).reshape(-1, 2)
    raw_shift = np.abs(kf.feats.uv - ref).max()
    assert raw_shift > 3.0  # distortion moves the corners by pixels: the test can tell
    assert np.abs(k[:, :2] - ref).max() < 0.05
    P = np.column_stack([(k[:, 0] - msg.cx) / msg.fx * k[:, 2], (k[:, 1] - msg.cy) / msg.fy * k[:, 2], k[:, 2]])
    assert np.abs(P - kf.P_Cr).max() < 1e-9


def _bag_without_imu(tmp_path) -> Path:
    from shared.bag import BagWriter
    from shared.config import VehicleConfig, dump
    from tools import vo as V

    rec = V.open_recording(FIXTURE)
    vehicle = VehicleConfig(camera=rec.camera)
    bag = tmp_path / "no_imu"
    with BagWriter(bag, vehicle) as w:
        for f, _ in list(rec.frames())[:3]:
            w.write_rgbd(f.t, f.color_array(), f.depth_m())
    dump(vehicle, bag / "vehicle.toml")
    return bag


def test_frontend_refuses_a_recording_without_imu(tmp_path, capsys):
    """``relnav frontend`` on a TUM folder or a bag without IMU: one line, exit code 2, pointing to
    ``relnav run`` and ``relnav vo``, at once (no bus, no waiting)."""
    from tools.cli import main

    for inp in (FIXTURE, _bag_without_imu(tmp_path)):
        capsys.readouterr()
        t0 = time.monotonic()
        code = main(["frontend", str(inp), "--connect", "tcp/127.0.0.1:7"])
        err = capsys.readouterr().err.strip()
        assert code == 2 and "\n" not in err, err
        assert "without IMU" in err and "relnav run" in err and "relnav vo" in err and "gyro" in err
        assert time.monotonic() - t0 < 10


def test_relnav_run_on_a_bag_without_imu_is_vo_only(tmp_path):
    """A relnav bag without IMU messages goes the VO-only way too (no truth: no metrics)."""
    from tools.cli import main

    out = tmp_path / "out"
    assert main(["run", str(_bag_without_imu(tmp_path)), "--out", str(out), "--quiet"]) == 0
    assert (out / "keyframes_optimized.tum").is_file() and not (out / "metrics.json").exists()
    assert "No ground truth" in (out / "report.md").read_text()


@pytest.mark.parametrize("case", ["synthetic", "bad_config", "filter_section", "not_empty"])
def test_vo_only_bad_input_is_one_line_exit_2(tmp_path, capsys, case):
    from tools.cli import main

    out = tmp_path / "out"
    extra = []
    if case == "synthetic":
        extra = ["--vo", "synthetic"]
    elif case in ("bad_config", "filter_section"):
        cfg = tmp_path / "c.toml"
        cfg.write_text("[loops]\nmin_gap = 0\n" if case == "bad_config" else "[filter]\nkeyframe_clone = false\n")
        extra = ["--config", str(cfg)]
    else:
        out.mkdir()
        (out / "x").write_text("keep me")
    capsys.readouterr()
    code = main(["run", str(FIXTURE), "--out", str(out), "--quiet", *extra])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("relnav run: error:") and "\n" not in err, err
    words = {"synthetic": "IMU", "bad_config": "min_gap", "filter_section": "[vo], [graph] and [loops]",
             "not_empty": "not empty"}[case]
    assert words in err, err
    if case == "not_empty":
        assert (out / "x").read_text() == "keep me"
    else:
        assert not out.exists()

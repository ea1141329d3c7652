"""SE-Sync certificates (backend/certify.py) and relnav optimize on bad input.

Independent references: the SE-Sync objective written out edge by edge from the benchmark README's
formula; finite differences; a generic optimiser (scipy) with many random starts on a 3-pose graph;
noiseless graphs (f* = 0, the truth); a ring initialised at its twisted local minimum (f* = 0 by
construction); SE-Sync's published optimum for intel (Rosen et al. 2019, Table 2).
"""

import json
import subprocess
import sys
from pathlib import Path

import gtsam
import numpy as np
import pytest
from scipy.optimize import minimize

from backend import certify as C
from backend import offline as O
from backend.g2o import G2oError, G2oGraph, read_g2o, write_g2o

DATA = Path(__file__).parent / "data"
ROOT = Path(__file__).parents[1]


def rot2(th):
    return np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])


def random_graph(dim: int, n: int, rng, noise: float = 0.0, loops: int = 10) -> tuple[G2oGraph, dict]:
    """Poses along a random walk, odometry plus random loop closures, measured with ``noise``; the
    file's vertices are the truth perturbed. Returns the graph and the true poses."""
    truth = {}
    for k in range(n):
        if dim == 3:
            T = np.eye(4)
            T[:3, :3] = gtsam.Rot3.Expmap(rng.normal(scale=1.0, size=3)).matrix()
            T[:3, 3] = rng.normal(scale=3.0, size=3)
        else:
            T = np.array([*rng.normal(scale=3.0, size=2), rng.uniform(-np.pi, np.pi)])
        truth[k] = T
    pairs = [(k, k + 1) for k in range(n - 1)] + [tuple(rng.choice(n, 2, replace=False)) for _ in range(loops)]
    g = G2oGraph(dim=dim, source="random")
    for i, j in pairs:
        i, j = int(i), int(j)
        if dim == 3:
            Ti, Tj = gtsam.Pose3(truth[i]), gtsam.Pose3(truth[j])
            m = Ti.between(Tj).compose(gtsam.Pose3.Expmap(rng.normal(scale=noise, size=6)))
            info = np.diag([400.0] * 3 + [25.0] * 3)
            g.edges.append((i, j, m.matrix(), info))
        else:
            Ti, Tj = gtsam.Pose2(*truth[i]), gtsam.Pose2(*truth[j])
            m = Ti.between(Tj).compose(gtsam.Pose2.Expmap(rng.normal(scale=noise, size=3)))
            g.edges.append((i, j, np.array([m.x(), m.y(), m.theta()]), np.diag([25.0, 25.0, 400.0])))
    for k, T in truth.items():
        if dim == 3:
            g.poses[k] = (gtsam.Pose3(T) * gtsam.Pose3.Expmap(rng.normal(scale=0.3, size=6))).matrix() if k else T
        else:
            g.poses[k] = T + (rng.normal(scale=0.3, size=3) if k else 0)
    return g, truth


def sesync_by_hand(g: G2oGraph, values: gtsam.Values) -> float:
    """The README's objective, edge by edge, from the information blocks."""
    total = 0.0
    for i, j, meas, info in g.edges:
        if g.dim == 3:
            Ti, Tj = values.atPose3(i).matrix(), values.atPose3(j).matrix()
            Rm, tm = meas[:3, :3], meas[:3, 3]
            tau = 3.0 / np.trace(np.linalg.inv(info[3:, 3:]))
            kappa = 3.0 / (2.0 * np.trace(np.linalg.inv(info[:3, :3])))
        else:
            pi, pj = values.atPose2(i), values.atPose2(j)
            Ti, Tj = pi.matrix(), pj.matrix()
            Rm, tm = rot2(meas[2]), meas[:2]
            tau = 2.0 / np.trace(np.linalg.inv(info[:2, :2]))
            kappa = info[2, 2]
        d = g.dim
        Ri, ti, Rj, tj = Ti[:d, :d], Ti[:d, d], Tj[:d, :d], Tj[:d, d]
        total += kappa * np.sum((Rj - Ri @ Rm) ** 2) + tau * np.sum((tj - ti - Ri @ tm) ** 2)
    return total


def problem_of(g):
    return C.problem_from_edges(g.dim, g.edges, sorted(g.poses))


# --------------------------------------------------------------------------------------------
# The objective, its gradient and the data matrix Q
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["smallGrid3D", "intel"])
def test_objective_and_its_gtsam_factors_match_the_readme_formula(name):
    g = read_g2o(DATA / f"{name}.g2o")
    P = problem_of(g)
    _, values = O.to_gtsam(g)
    ref = sesync_by_hand(g, values)
    assert C.objective(P, *C.poses_to_arrays(P, values)) == pytest.approx(ref, rel=1e-12)
    assert C.sesync_graph(P).error(values) == pytest.approx(ref, rel=1e-12)
    assert O.se_sync_objective(g, values) == pytest.approx(ref, rel=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_gradients_match_finite_differences(dim):
    rng = np.random.default_rng(dim)
    g, _ = random_graph(dim, 12, rng, noise=0.1)
    P = problem_of(g)
    R, t = C.poses_to_arrays(P, O.to_gtsam(g)[1])
    # Euclidean gradient of f over unconstrained matrices: central differences on every entry of a few poses.
    gR, gt = C.euclidean_gradient(P, R, t)
    h = 1e-6
    for k in (0, 5, 11):
        for a in range(dim):
            for b in range(dim):
                Rp, Rm = R.copy(), R.copy()
                Rp[k, a, b] += h
                Rm[k, a, b] -= h
                fd = (C.objective(P, Rp, t) - C.objective(P, Rm, t)) / (2 * h)
                assert fd == pytest.approx(gR[k, a, b], rel=1e-6, abs=1e-6)
            tp, tm = t.copy(), t.copy()
            tp[k, a] += h
            tm[k, a] -= h
            assert (C.objective(P, R, tp) - C.objective(P, R, tm)) / (2 * h) == pytest.approx(gt[k, a], rel=1e-6, abs=1e-6)
    # Reduced objective F(R) = min_t f: its derivative along the retraction R_k Exp(w_k) is
    # <grad F, R [w]> with grad F = 2 R S = the Riemannian gradient at t(R) (eq. 119's Lambda).
    Lam, tR, gRed = C.lagrange_multipliers(P, R)
    rgrad = gRed - R @ (2 * Lam)
    W = rng.normal(size=(P.n, dim, dim))
    W = W - W.transpose(0, 2, 1)  # skew
    from scipy.linalg import expm

    def F(eps):
        Re = np.array([R[k] @ expm(eps * W[k]) for k in range(P.n)])
        return C.objective(P, Re, C.recover_translations(P, Re))

    fd = (F(h) - F(-h)) / (2 * h)
    assert fd == pytest.approx(np.sum(rgrad * (R @ W)), rel=1e-5)
    # t(R) is the minimiser over t: a dense least-squares solve written out here.
    n, d = P.n, dim
    A = np.zeros((P.m * d, n * d))
    b = np.zeros(P.m * d)
    for e in range(P.m):
        i, j = P.i[e], P.j[e]
        w = np.sqrt(P.tau[e])
        A[e * d:(e + 1) * d, j * d:(j + 1) * d] = w * np.eye(d)
        A[e * d:(e + 1) * d, i * d:(i + 1) * d] = -w * np.eye(d)
        b[e * d:(e + 1) * d] = w * R[i] @ P.t[e]
    t_ls = np.linalg.lstsq(A[:, d:], b, rcond=None)[0].reshape(n - 1, d)
    assert np.allclose(tR[1:] - tR[0], t_ls, atol=1e-8)
    # tr(Q R^T R) = F(R) (Q applied through the Laplacian factor, report eq. 24).
    RT = R.transpose(0, 2, 1).reshape(n * d, d)
    assert np.trace(RT.T @ P.Q_product(RT)) == pytest.approx(C.objective(P, R, tR), rel=1e-10)


# --------------------------------------------------------------------------------------------
# Certificates where the global optimum is known
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dim", [2, 3])
def test_noiseless_graph_is_certified_at_zero(dim):
    g, truth = random_graph(dim, 30, np.random.default_rng(10 + dim), noise=0.0, loops=15)
    r = O.optimize_graph(g, certify=True)
    c = r.certificate
    assert c["certified"] is True and not c["escaped"]
    assert c["sesync_optimum"] < 1e-12 * c["scale"]
    assert c["suboptimality_bound"] < 1e-9 * c["scale"]
    assert c["lambda_min"] >= -c["tolerance"]
    for k, T in truth.items():  # the truth, in the gauge of pose 0 (at the truth)
        got = r.values.atPose3(k).matrix() if dim == 3 else np.array(r.values.atPose2(k).matrix())
        want = T if dim == 3 else gtsam.Pose2(*T).matrix()
        assert np.abs(got - want).max() < 1e-6


def test_three_pose_optimum_agrees_with_a_generic_optimiser():
    """A noisy 2D triangle: SE-Sync's f* from the certificate equals the best of 60 random starts
    of scipy's BFGS over all (theta, t) (pose 0 fixed)."""
    rng = np.random.default_rng(4)
    g, _ = random_graph(2, 3, rng, noise=0.6, loops=3)
    P = problem_of(g)
    r = O.optimize_graph(g, certify=True)
    assert r.certificate["certified"] is True

    def f(x):
        th = np.concatenate([[0.0], x[:2]])
        t = np.concatenate([[[0.0, 0.0]], x[2:].reshape(2, 2)])
        return C.objective(P, np.array([rot2(a) for a in th]), t)

    best = min(minimize(f, np.concatenate([rng.uniform(-np.pi, np.pi, 2), rng.normal(scale=3, size=4)]),
                        method="BFGS").fun for _ in range(60))
    assert r.certificate["sesync_optimum"] == pytest.approx(best, rel=1e-7, abs=1e-9)
    assert r.certificate["lower_bound"] <= best * (1 + 1e-9) + 1e-12


def test_intel_certified_at_published_optimum():
    r = O.optimize_graph(read_g2o(DATA / "intel.g2o"), certify=True)
    c = r.certificate
    assert c["certified"] is True
    assert c["sesync_optimum"] == pytest.approx(52.35, rel=2e-4)  # Rosen et al. 2019, Table 2
    assert c["suboptimality_bound"] < 1e-6 * c["sesync_optimum"]
    assert c["lower_bound"] <= 52.355


def ring(n: int = 10):
    """A 2D ring of n poses, each edge one step of a regular n-gon (f* = 0), and its twisted
    configuration (rotations advancing by two steps each): a critical point of f, by symmetry."""
    a = 2 * np.pi / n
    edges = [(k, (k + 1) % n, np.array([1.0, 0.0, a]), np.diag([100.0, 100.0, 50.0])) for k in range(n)]
    P = C.problem_from_edges(2, edges, list(range(n)))
    R = np.array([rot2(2 * a * k) for k in range(n)])
    return P, C.arrays_to_values(P, R, C.recover_translations(P, R))


def test_local_minimum_is_not_certified_and_the_escape_finds_the_certified_optimum():
    P, twisted = ring()
    R, t = C.poses_to_arrays(P, twisted)
    f_twisted = C.objective(P, R, t)
    assert f_twisted > 100.0  # far from f* = 0
    # Without escape: the point is a critical point (refinement does not move it) but not certified.
    res = C.certify(P, twisted, escape=False)
    c = res.certificate
    assert c.objective == pytest.approx(f_twisted, rel=1e-9)
    assert c.gradient_norm < 1e-9 * P.scale()
    assert c.certified is False
    assert c.lambda_min < -0.05 * P.scale()  # measured -19.1, scale 200
    assert c.suboptimality_bound >= f_twisted * (1 - 1e-9)  # the bound does not hide the gap
    # With escape: f* = 0, certified.
    res = C.certify(P, twisted, escape=True)
    assert res.escaped is True
    assert res.certificate.certified is True
    assert res.certificate.objective < 1e-9
    assert res.certificate.objective < res.attempts[0].objective


# --------------------------------------------------------------------------------------------
# relnav optimize: saved maps and bad input
# --------------------------------------------------------------------------------------------
def relnav(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "tools.cli", "optimize", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, timeout=300)


def test_saved_relnav_map_default_gnc_and_certify(tmp_path):
    import shutil

    d = tmp_path / "map"
    shutil.copytree(DATA / "relnav_map", d)
    p = relnav(d, "--certify")
    assert p.returncode == 0, p.stderr
    assert "certified globally optimal" in p.stdout
    s = json.loads((d / "graph_optimized.json").read_text())
    for k in ("gtsam_error", "sesync_objective", "certified", "suboptimality_bound", "time_s", "certificate_time_s"):
        assert k in s
    assert s["certified"] is True
    assert s["gtsam_error"] < 1e-12
    p = relnav(d, "--gnc", "--out", tmp_path / "gnc.g2o")
    assert p.returncode == 0, p.stderr
    assert "GNC: 0 of 7 edges rejected" in p.stdout


def _one_line_error(p, *words):
    assert p.returncode == 2, p.stdout + p.stderr
    assert "Traceback" not in p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    for w in words:
        assert w in lines[0], lines[0]


def _grid_lines():
    return (DATA / "smallGrid3D.g2o").read_text().splitlines()


def test_bad_graphs_give_one_line_and_exit_code_2(tmp_path):
    L = _grid_lines()
    nv = sum(x.startswith("VERTEX") for x in L)
    # Disconnected: two vertices joined only to each other.
    f = tmp_path / "disconnected.g2o"
    e0 = L[nv].split()
    extra = ["VERTEX_SE3:QUAT 900 0 0 0 0 0 0 1", "VERTEX_SE3:QUAT 901 1 0 0 0 0 0 1",
             " ".join(["EDGE_SE3:QUAT", "900", "901", *e0[3:]])]
    f.write_text("\n".join(L + extra) + "\n")
    _one_line_error(relnav(f, "--out", tmp_path / "o.g2o"), "not connected", "edge 900->901", f"line {len(L) + 3}")
    # An information matrix whose translation block is indefinite (I_xy > I_xx).
    f = tmp_path / "indefinite.g2o"
    tok = L[nv].split()
    tok[10 + 1] = "1000"  # I12 (x-y) of the g2o upper triangle, with I11 = I22 = 100
    f.write_text("\n".join(L[:nv] + [" ".join(tok)] + L[nv + 1:]) + "\n")
    _one_line_error(relnav(f, "--out", tmp_path / "o.g2o"), f":{nv + 1}:", f"edge {tok[1]}->{tok[2]}",
                    "translation block", "not positive definite")
    # A coordinate of 1e300.
    f = tmp_path / "huge.g2o"
    tok = L[3].split()
    tok[2] = "1e300"
    f.write_text("\n".join(L[:3] + [" ".join(tok)] + L[4:]) + "\n")
    _one_line_error(relnav(f, "--out", tmp_path / "o.g2o"), ":4:", f"vertex {tok[1]}", "out of range")
    assert not (tmp_path / "o.g2o").exists()


def test_isolated_vertex_is_left_where_it_is(tmp_path):
    L = _grid_lines()
    f = tmp_path / "isolated.g2o"
    f.write_text("\n".join(L + ["VERTEX_SE3:QUAT 777 1.5 2.5 3.5 0 0 0 1"]) + "\n")
    out = tmp_path / "o.g2o"
    p = relnav(f, "--out", out)
    assert p.returncode == 0, p.stderr
    assert "1 vertices have no edge (777)" in p.stdout
    h = read_g2o(out)
    assert np.allclose(h.poses[777][:3, 3], [1.5, 2.5, 3.5])
    ref = O.optimize_graph(read_g2o(DATA / "smallGrid3D.g2o"))
    graph, values = O.to_gtsam(h)
    assert O.add_anchor(graph, values, 3).error(values) == pytest.approx(ref.error_final, rel=1e-9)


def test_edges_only_2d_file_is_initialised_from_the_edges(tmp_path):
    """intel without its VERTEX lines reaches the optimum of intel with them (plain GTSAM LM from
    intel's own vertices: measured 22.5021)."""
    L = (DATA / "intel.g2o").read_text().splitlines()
    f = tmp_path / "edges_only.g2o"
    f.write_text("\n".join(x for x in L if x.startswith("EDGE")) + "\n")
    out = tmp_path / "o.g2o"
    p = relnav(f, "--out", out)
    assert p.returncode == 0, p.stderr
    assert "no vertices" in p.stdout
    g = read_g2o(DATA / "intel.g2o")
    graph, guess = O.to_gtsam(g)
    anchored = O.add_anchor(graph, guess, 2)
    ref = anchored.error(gtsam.LevenbergMarquardtOptimizer(anchored, guess, O.lm_params()).optimize())
    s = json.loads(out.with_suffix(".json").read_text())
    assert s["gtsam_error"] == pytest.approx(ref, rel=1e-6)
    assert ref == pytest.approx(22.5021, rel=1e-5)


def test_reader_rejects_non_positive_definite_rotation_block(tmp_path):
    L = _grid_lines()
    nv = sum(x.startswith("VERTEX") for x in L)
    tok = L[nv].split()
    # g2o order [t, r]: the 21 entries start at index 10; the rotation block's (rx, ry) entry is I45.
    upper = [(r, c) for r in range(6) for c in range(r, 6)]
    tok[10 + upper.index((3, 4))] = "1000"
    f = tmp_path / "rot.g2o"
    f.write_text("\n".join(L[:nv] + [" ".join(tok)] + L[nv + 1:]) + "\n")
    with pytest.raises(G2oError, match=r"rotation block .* not positive definite"):
        read_g2o(f)


def test_write_keeps_isolated_vertices_and_fix(tmp_path):
    g = read_g2o(DATA / "smallGrid3D.g2o")
    g.fixed = [0]
    write_g2o(tmp_path / "w.g2o", g)
    assert read_g2o(tmp_path / "w.g2o").fixed == [0]


# --------------------------------------------------------------------------------------------
# The chordal relaxation three ways; the refinement's stopping rules and its starting point
# --------------------------------------------------------------------------------------------
def chordal_by_lstsq(P, R0, t0):
    """SE-Sync's chordal relaxation written out: all d*d entries of every R_k at once (vec, column-
    major, residual sqrt(kappa) (vec R_j - (R~^T kron I) vec R_i)), pose 0 pinned by a heavy row,
    dense least squares, projection to SO(d); then the translations the same way."""
    d, n = P.d, P.n
    q = d * d
    rows, rhs = [], []
    for e in range(P.m):
        A = np.zeros((q, n * q))
        sk = np.sqrt(P.kappa[e])
        A[:, P.j[e] * q:(P.j[e] + 1) * q] = sk * np.eye(q)
        A[:, P.i[e] * q:(P.i[e] + 1) * q] = -sk * np.kron(P.R[e].T, np.eye(d))
        rows.append(A)
        rhs.append(np.zeros(q))
    A = np.zeros((q, n * q))
    A[:, :q] = 1e4 * np.eye(q)
    rows.append(A)
    rhs.append(1e4 * R0.T.ravel())
    x = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    R = C.project_to_SOd(x.reshape(n, d, d).transpose(0, 2, 1))
    R[0] = R0
    rows, rhs = [], []
    for e in range(P.m):
        A = np.zeros((d, n * d))
        st = np.sqrt(P.tau[e])
        A[:, P.j[e] * d:(P.j[e] + 1) * d] = st * np.eye(d)
        A[:, P.i[e] * d:(P.i[e] + 1) * d] = -st * np.eye(d)
        rows.append(A)
        rhs.append(st * R[P.i[e]] @ P.t[e])
    A = np.zeros((d, n * d))
    A[:, :d] = 1e4 * np.eye(d)
    rows.append(A)
    rhs.append(1e4 * t0)
    t = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0].reshape(n, d)
    return R, t + (t0 - t[0])


@pytest.mark.parametrize("dim", [2, 3])
def test_chordal_dense_sparse_and_written_out_agree(dim, monkeypatch):
    """The chordal initialisation by dense normal equations (small graphs), by GTSAM's sparse
    elimination one row at a time (3D; the first row in 2D), and by the written-out joint least
    squares over all matrix entries: the same rotations and translations."""
    g, _ = random_graph(dim, 25, np.random.default_rng(20 + dim), noise=0.2, loops=12)
    P = problem_of(g)
    R0, t0 = O._pose0(g, 0)
    R_ref, t_ref = chordal_by_lstsq(P, R0, t0)
    R_dense, t_dense = C.chordal_initialization(P, R0, t0)
    monkeypatch.setattr(C, "DENSE_CHORDAL_MAX_POSES", 0)
    R_sparse, t_sparse = C.chordal_initialization(P, R0, t0)
    for R, t in ((R_dense, t_dense), (R_sparse, t_sparse)):
        assert np.abs(R - R_ref).max() < 1e-7
        assert np.abs(t - t_ref).max() < 1e-6 * (1 + np.abs(t_ref).max())


def test_refinement_stops_at_rounding_and_starts_from_the_better_candidate(monkeypatch):
    """intel from LM's result: Newton reaches SE-Sync's critical point in a few steps; refining that
    point again, with the gradient test off, takes one Newton solve and stops, f unchanged to 1e-10
    (the step hardly moves f; the refinement before this one went on damping such steps: 2 solves
    here, 13 on torus3D); a worse candidate (the file's guess) given first is not where the
    refinement starts."""
    g = read_g2o(DATA / "intel.g2o")
    r = O.optimize_graph(g)
    P = problem_of(g)
    vals, its = C.refine(P, r.values)
    assert its <= 4
    f1 = C.objective(P, *C.poses_to_arrays(P, vals))
    made = []  # one curvature factor per pose per Newton solve
    real = gtsam.HessianFactor
    monkeypatch.setattr(gtsam, "HessianFactor", lambda *a: made.append(1) or real(*a))
    vals2, its2 = C.refine(P, vals, gtol=0.0)
    monkeypatch.undo()
    assert its2 == 1 and len(made) == P.n
    assert C.objective(P, *C.poses_to_arrays(P, vals2)) == pytest.approx(f1, rel=1e-10)
    guess = O.to_gtsam(g)[1]
    res = C.certify(P, guess, escape=False, starts=[r.values])
    assert res.start_objective == pytest.approx(C.objective(P, *C.poses_to_arrays(P, guess)), rel=1e-12)
    assert res.certificate.certified is True
    assert res.certificate.objective == pytest.approx(f1, rel=1e-9)
    assert res.iterations == its

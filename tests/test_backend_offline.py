"""g2o reading/writing and offline optimisation against independent references.

References: GTSAM's own g2o reader (``gtsam.readG2o``) and plain GTSAM LM on that graph; SE-Sync's
certified optimum f* for intel (Rosen et al. 2019, Table 2); a map saved by relnav, on which GTSAM's
chordal initialisation throws. Data: small copies in ``tests/data`` (nothing outside the repository).
"""

import json
import subprocess
import sys
from pathlib import Path

import gtsam
import numpy as np
import pytest

from backend import offline as O
from backend.g2o import G2oError, read_g2o, to_gtsam, write_g2o

DATA = Path(__file__).parent / "data"


def _gtsam_reference_optimum(path: Path, is3d: bool) -> float:
    graph, values = gtsam.readG2o(str(path), is3d)
    k = min(values.keys())
    if is3d:
        graph.add(gtsam.PriorFactorPose3(k, values.atPose3(k), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    else:
        graph.add(gtsam.PriorFactorPose2(k, values.atPose2(k), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-12)
    p.setAbsoluteErrorTol(0.0)
    p.setMaxIterations(200)
    return graph.error(gtsam.LevenbergMarquardtOptimizer(graph, values, p).optimize())


@pytest.mark.parametrize("name,is3d", [("smallGrid3D", True), ("intel", False)])
def test_reader_matches_gtsam_and_optimum_is_reached(name, is3d):
    path = DATA / f"{name}.g2o"
    g = read_g2o(path)
    assert g.dim == (3 if is3d else 2)
    graph, values = to_gtsam(g)
    ref_graph, ref_values = gtsam.readG2o(str(path), is3d)
    assert graph.error(values) == pytest.approx(ref_graph.error(ref_values), rel=1e-12)
    r = O.optimize_graph(g)
    assert r.error_final == pytest.approx(_gtsam_reference_optimum(path, is3d), rel=1e-6)
    assert r.error_final < r.error_initialized <= r.error_file_guess * 1.0001 or r.error_initialized < r.error_file_guess


@pytest.mark.parametrize("name,fstar", [("intel", 52.35)])
def test_se_sync_objective_reaches_certified_optimum_on_its_twin(name, fstar):
    """Independent check of ``se_sync_objective``: LM on the graph re-weighted to SE-Sync's model
    lands on SE-Sync's certified f* (Rosen et al. 2019, Table 2; 4 significant digits)."""
    g = read_g2o(DATA / f"{name}.g2o")
    r = O.optimize_graph(O.se_sync_twin(g))
    assert O.se_sync_objective(g, r.values) == pytest.approx(fstar, rel=6e-4)


def test_relnav_map_initialises_where_gtsam_chordal_throws():
    """A map saved by relnav (roll/pitch sigma 1e-5 rad): GTSAM's InitializePose3 throws; relnav's
    chordal initialisation works and LM reaches what plain GTSAM LM from the file's guess reaches."""
    g = read_g2o(DATA / "relnav_map" / "graph.g2o")
    graph, guess = to_gtsam(g)
    anchored = O.add_anchor(graph, guess, 3)
    with pytest.raises(RuntimeError):
        gtsam.InitializePose3.initialize(anchored)
    r = O.optimize_graph(g)
    assert r.init_method == "chordal"
    ref = gtsam.LevenbergMarquardtOptimizer(anchored, guess, O.lm_params()).optimize()
    assert r.error_final <= max(anchored.error(ref), 1e-20) * 10
    d = np.abs(gtsam.utilities.extractPose3(r.values) - gtsam.utilities.extractPose3(ref)).max()
    assert d < 1e-6


def test_write_read_round_trip(tmp_path):
    for name in ("smallGrid3D", "intel"):
        g = read_g2o(DATA / f"{name}.g2o")
        out = tmp_path / f"{name}.g2o"
        write_g2o(out, g)
        h = read_g2o(out)
        g1, v1 = to_gtsam(g)
        g2, v2 = to_gtsam(h)
        assert g2.error(v2) == pytest.approx(g1.error(v1), rel=1e-12)
        assert sorted(h.poses) == sorted(g.poses)


def _good_3d() -> list[str]:
    return (DATA / "smallGrid3D.g2o").read_text().splitlines()


@pytest.mark.parametrize("mutate,match", [
    (lambda L: L[:-1] + [L[-1][: len(L[-1]) // 2]], r"smallGrid3D_bad\.g2o:\d+: EDGE_SE3:QUAT needs 30 values.*truncated"),
    (lambda L: L[:5] + ["VERTEX_XYZ 1 2 3"] + L[5:], r":6: unsupported record 'VERTEX_XYZ'"),
    (lambda L: L[:7] + [L[7].replace(L[7].split()[2], "nan", 1)] + L[8:], r":8: non-finite number"),
    (lambda L: L + ["EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1"], r"mixes 2D"),
    (lambda L: L + [L[-1].replace(L[-1].split()[2], "9999", 1).replace("EDGE_SE3:QUAT 9999", "EDGE_SE3:QUAT 0")],
     r"refers to vertex 9999"),
    (lambda L: [], r"no vertices or edges"),
])
def test_bad_files_give_clear_errors(tmp_path, mutate, match):
    f = tmp_path / "smallGrid3D_bad.g2o"
    f.write_text("\n".join(mutate(_good_3d())) + "\n")
    with pytest.raises(G2oError, match=match):
        read_g2o(f)


def test_cli_on_corrupt_input_writes_nothing(tmp_path):
    bad = tmp_path / "bad.g2o"
    L = _good_3d()
    bad.write_text("\n".join(L[:-1] + [L[-1][:40]]) + "\n")
    out = tmp_path / "out.g2o"
    out.write_text("previous result\n")
    p = subprocess.run([sys.executable, "-m", "tools.cli", "optimize", str(bad), "--out", str(out)],
                       capture_output=True, text=True, cwd=Path(__file__).parents[1])
    assert p.returncode == 2
    assert f"{bad}:{len(L)}" in p.stderr and "Traceback" not in p.stderr
    assert out.read_text() == "previous result\n"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["bad.g2o", "out.g2o"]


def test_cli_optimizes_and_writes(tmp_path):
    out = tmp_path / "grid_opt.g2o"
    p = subprocess.run([sys.executable, "-m", "tools.cli", "optimize", str(DATA / "smallGrid3D.g2o"), "--out", str(out)],
                       capture_output=True, text=True, cwd=Path(__file__).parents[1])
    assert p.returncode == 0, p.stderr
    assert "final error" in p.stdout and "iterations" in p.stdout
    # The process ends with os._exit (no teardown): its last line must still reach the pipe, and
    # the JSON summary must be complete.
    assert p.stdout.splitlines()[-1] == f"wrote {out} and grid_opt.json"
    assert json.loads(out.with_suffix(".json").read_text())["error_final"] > 0
    g = read_g2o(out)
    graph, values = to_gtsam(g)
    ref = _gtsam_reference_optimum(DATA / "smallGrid3D.g2o", True)
    assert O.add_anchor(graph, values, 3).error(values) == pytest.approx(ref, rel=1e-6)


def test_gnc_rejects_injected_outliers():
    """smallGrid3D plus 15 gross wrong edges: plain LM is bent, GNC (TLS, 99% threshold) is not."""
    g = read_g2o(DATA / "smallGrid3D.g2o")
    clean = gtsam.utilities.extractPose3(O.optimize_graph(g).values)[:, 9:]
    rng = np.random.default_rng(3)
    info = g.edges[0][3]
    for _ in range(15):
        i, j = rng.choice(sorted(g.poses), size=2, replace=False)
        T = np.eye(4)
        T[:3, 3] = rng.uniform(-4, 4, size=3)
        g.edges.append((int(i), int(j), T, info))
    lm = gtsam.utilities.extractPose3(O.optimize_graph(g).values)[:, 9:]
    gnc_r = O.optimize_graph(g, gnc=True)
    gnc = gtsam.utilities.extractPose3(gnc_r.values)[:, 9:]
    d_lm = np.linalg.norm(lm - clean, axis=1)
    d_gnc = np.linalg.norm(gnc - clean, axis=1)
    n_rej = int(gnc_r.notes[-1].split()[1])
    assert 15 <= n_rej <= 15 + 0.05 * 297  # measured: 27 (12 good edges near the 99% bound dropped too)
    assert np.median(d_gnc) < 0.2 * np.median(d_lm)
    assert np.median(d_gnc) < 0.05  # measured 0.032 m (the dropped good edges move the grid a little)
    hub = gtsam.utilities.extractPose3(O.optimize_graph(g, robust="huber").values)[:, 9:]
    assert np.median(np.linalg.norm(hub - clean, axis=1)) < np.median(d_lm)


def test_cli_on_a_saved_map_directory(tmp_path):
    from tools.synthetic import graph as S
    from backend.graph import PoseGraph
    from backend.store import save_map

    rng = np.random.default_rng(0)
    truth = S.loop_trajectory(120, laps=2)
    pg = PoseGraph()
    for e in S.noisy_edges(truth, rng):
        pg.add_edge(e)
    for lc in S.loop_closures(truth, S.revisit_pairs(truth, min_gap=30), rng):
        pg.add_loop_closure(lc)
    d = save_map(tmp_path / "map", pg)  # dead-reckoned estimate, not optimised
    p = subprocess.run([sys.executable, "-m", "tools.cli", "optimize", str(d)], capture_output=True, text=True,
                       cwd=Path(__file__).parents[1])
    assert p.returncode == 0, p.stderr
    out = read_g2o(d / "graph_optimized.g2o")
    graph, values = to_gtsam(out)
    ref = pg.optimize()
    assert O.add_anchor(graph, values, 3).error(values) == pytest.approx(pg.graph.error(ref), rel=1e-3)
    assert (d / "graph.g2o").exists()  # the map itself is untouched


# --------------------------------------------------------------------------------------------
# The fast reader, GTSAM's C++ reader as factor builder, verbatim writing, the optimiser choices
# --------------------------------------------------------------------------------------------
def _same_graph(a, b, line_shift=0):
    assert a.dim == b.dim and sorted(a.poses) == sorted(b.poses)
    for k in a.poses:
        assert np.array_equal(a.poses[k], b.poses[k])
    ia, ma, Ia = a.edge_arrays()
    ib, mb, Ib = b.edge_arrays()
    assert np.array_equal(ia, ib) and np.array_equal(ma, mb) and np.array_equal(Ia, Ib)
    assert a.fixed == b.fixed
    assert [x + line_shift for x in a.edge_lines] == b.edge_lines
    assert [x + line_shift for x in a.indefinite] == b.indefinite


@pytest.mark.parametrize("name", ["smallGrid3D", "intel"])
def test_fast_reader_agrees_with_the_line_reader(tmp_path, name):
    """The numpy-tokenised reader (plain layout) and the line-by-line reader (taken for a file with a
    comment and tabs) give the same graph, number for number."""
    fast = read_g2o(DATA / f"{name}.g2o")
    assert "file" in fast._cache  # the fast path was taken
    L = (DATA / f"{name}.g2o").read_text().splitlines()
    f = tmp_path / f"{name}_commented.g2o"
    f.write_text("# a comment\n" + "\n".join(x.replace(" ", "\t", 1) + "  # trailing" for x in L) + "\n")
    slow = read_g2o(f)
    assert "file" not in slow._cache
    _same_graph(fast, slow, line_shift=1)


def test_strict_where_the_two_parsers_differ(tmp_path):
    """An id written as a float is an error naming its line in both readers; a number only Python
    reads (``1_0``) sends the file to the line reader, and then its factors are built by relnav,
    not by gtsam.readG2o (which would read it differently)."""
    L = _good_3d()
    nv = sum(x.startswith("VERTEX") for x in L)
    tok = L[nv].split()
    tok[1] = tok[1] + ".0"
    f = tmp_path / "float_id.g2o"
    f.write_text("\n".join(L[:nv] + [" ".join(tok)] + L[nv + 1:]) + "\n")
    with pytest.raises(G2oError, match=rf":{nv + 1}: invalid literal for int"):
        read_g2o(f)
    tok = L[nv].split()
    tok[3] = "1_0"  # x of the measurement: Python's float() says 10.0
    f = tmp_path / "underscore.g2o"
    f.write_text("\n".join(L[:nv] + [" ".join(tok)] + L[nv + 1:]) + "\n")
    g = read_g2o(f)
    assert "file" not in g._cache and g.edge_arrays()[1][0, 0, 3] == 10.0
    from backend.g2o import gtsam_graph

    graph, values = gtsam_graph(g)
    ref_graph, ref_values = to_gtsam(g)
    assert graph.error(values) == pytest.approx(ref_graph.error(ref_values), rel=1e-14)


def test_gtsam_reader_builds_the_same_factors_and_falls_back(tmp_path):
    from backend.g2o import gtsam_graph

    f = tmp_path / "grid.g2o"
    f.write_text((DATA / "smallGrid3D.g2o").read_text().replace("\n", "\r\n"))  # CRLF: still the fast path
    g = read_g2o(f)
    assert "file" in g._cache
    ref = to_gtsam(g)
    graph, values = gtsam_graph(g)
    assert graph.error(values) == pytest.approx(ref[0].error(ref[1]), rel=1e-12)
    # The file changed on disk since it was read: relnav's own factors (of what was read).
    f.write_text(f.read_text().replace("EDGE_SE3:QUAT 0 1 ", "EDGE_SE3:QUAT 0 1 5"))
    graph, values = gtsam_graph(g)
    assert graph.error(values) == pytest.approx(ref[0].error(ref[1]), rel=1e-14)
    # An edge added in memory: counted in, whatever the file says.
    g2 = read_g2o(DATA / "smallGrid3D.g2o")
    e = g2.edges[0]
    g2.edges.append((e[0], e[1], e[2], e[3]))
    graph, values = gtsam_graph(g2)
    assert graph.size() == len(g2.edges)
    assert graph.error(values) == pytest.approx(to_gtsam(g2)[0].error(values), rel=1e-14)


def test_write_copies_edge_lines_as_read_and_formats_changed_ones(tmp_path):
    src = DATA / "intel.g2o"
    g = read_g2o(src)
    out = tmp_path / "w.g2o"
    write_g2o(out, g)
    edges_in = [x for x in src.read_text().splitlines() if x.startswith("EDGE")]
    assert [x for x in out.read_text().splitlines() if x.startswith("EDGE")] == edges_in
    with pytest.raises(ValueError):
        g.edges[0][3][0, 0] = 1.0  # read-only: the lines copied above could not go stale
    i, j, meas, info = g.edges[5]
    g.edges[5] = (i, j, meas + np.array([0.5, 0.0, 0.0]), info)
    write_g2o(out, g)
    lines = [x for x in out.read_text().splitlines() if x.startswith("EDGE")]
    assert lines[5] != edges_in[5] and lines[:5] == edges_in[:5] == [x.strip() for x in lines[:5]]
    h = read_g2o(out)
    ih, mh, Ih = h.edge_arrays()
    ig, mg, Ig = g.edge_arrays()
    assert np.array_equal(ih, ig) and np.array_equal(mh, mg) and np.array_equal(Ih, Ig)  # repr: exact round trip


def _random_2d(seed: int, n: int = 40, loops: int = 12, info=(50.0, 50.0, 800.0)):
    """A 2D chain with loop closures, diagonal information, the truth perturbed as the file's guess."""
    rng = np.random.default_rng(seed)
    from backend.g2o import G2oGraph

    truth = [np.array([*rng.normal(scale=3.0, size=2), rng.uniform(-np.pi, np.pi)]) for _ in range(n)]
    pairs = [(k, k + 1) for k in range(n - 1)] + [tuple(int(x) for x in rng.choice(n, 2, replace=False)) for _ in range(loops)]
    g = G2oGraph(dim=2, source="random")
    for i, j in pairs:
        m = gtsam.Pose2(*truth[i]).between(gtsam.Pose2(*truth[j])).compose(gtsam.Pose2.Expmap(rng.normal(scale=0.05, size=3)))
        g.edges.append((i, j, np.array([m.x(), m.y(), m.theta()]), np.diag(info)))
    for k in range(n):
        g.poses[k] = truth[k] + (rng.normal(scale=0.2, size=3) if k else 0)
    return g


def test_lago_on_an_odometry_chain_reaches_the_chordal_optimum(monkeypatch):
    """2D with an odometry chain: LAGO starts the optimisation (on the graph itself when the
    information is diagonal, on SE-Sync's isotropic weights otherwise); it reaches the optimum the
    chordal start reaches, and plain GTSAM (LAGO, then LM with its defaults) reaches. Ids that are
    not consecutive (no odometric tree for LAGO): the chordal relaxation."""
    def ends(g, chordal=False):
        with monkeypatch.context() as m:
            if chordal:
                m.setattr(O, "_lago_applies", lambda g, P: False)
            return O.optimize_graph(g)

    g = _random_2d(1)
    r, r_chordal = ends(g), ends(g, chordal=True)
    assert (r.init_method, r_chordal.init_method) == ("lago", "chordal")
    graph, guess = to_gtsam(g)
    anchored = O.add_anchor(graph, guess, 2)
    plain = anchored.error(gtsam.LevenbergMarquardtOptimizer(anchored, gtsam.lago.initialize(anchored),
                                                             gtsam.LevenbergMarquardtParams()).optimize())
    assert r.error_final == pytest.approx(r_chordal.error_final, rel=1e-9)
    assert r.error_final <= plain * (1 + 1e-9)
    g.edges[3] = (*g.edges[3][:3], g.edges[3][3] + np.array([[0, 5.0, 0], [5.0, 0, 0], [0, 0, 0]]))
    r, r_chordal = ends(g), ends(g, chordal=True)
    assert r.init_method == "lago-isotropic"
    assert r.error_final == pytest.approx(r_chordal.error_final, rel=1e-9)
    relabel = {39: 100}
    g.edges = [(relabel.get(i, i), relabel.get(j, j), m, info) for i, j, m, info in g.edges]
    g.poses = {relabel.get(k, k): p for k, p in g.poses.items()}
    assert ends(g).init_method == "chordal"


@pytest.mark.parametrize("seed,handover", [(1, False), (0, True)])
def test_gauss_newton_steps_then_lm_reach_lms_optimum(seed, handover):
    """From the file's guess with rotations scrambled by up to 3 rad: Gauss-Newton while it lowers the
    error (seed 1: all the way), LM from the last accepted point when a step raises it (seed 0); both
    end where LM alone ends."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from test_certify import random_graph

    rng = np.random.default_rng(seed)
    g, _ = random_graph(2, 30, rng, noise=0.05, loops=10)
    for k in g.poses:
        if k:
            g.poses[k] = g.poses[k] + np.array([0.0, 0.0, rng.uniform(-3, 3)])
    r = O.optimize_graph(g, init="file")
    assert r.optimizer == ("gauss-newton+lm" if handover else "gauss-newton")
    graph, guess = to_gtsam(g)
    anchored = O.add_anchor(graph, guess, 2)
    lm = anchored.error(gtsam.LevenbergMarquardtOptimizer(anchored, guess, O.lm_params()).optimize())
    assert r.error_final == pytest.approx(lm, rel=1e-8)


def test_optimize_imports_neither_scipy_nor_plotting(tmp_path):
    """``relnav optimize`` loads gtsam and numpy only (scipy for --certify): ``python -X importtime``."""
    def modules(*extra):
        p = subprocess.run([sys.executable, "-X", "importtime", "-m", "tools.cli", "optimize", str(DATA / "intel.g2o"),
                            "--out", str(tmp_path / "o.g2o"), *extra], capture_output=True, text=True,
                           cwd=Path(__file__).parents[1])
        assert p.returncode == 0, p.stderr[-500:]
        return {x.rsplit("|", 1)[-1].strip() for x in p.stderr.splitlines() if x.startswith("import time:")}

    def loaded(mods, names):
        return sorted(m for m in mods if any(m == x or m.startswith(x + ".") for x in names))

    assert loaded(modules(), ["scipy", "matplotlib", "open3d", "numba", "cv2", "numpy.ma"]) == []
    assert "scipy.sparse._csr" in loaded(modules("--certify"), ["scipy"])

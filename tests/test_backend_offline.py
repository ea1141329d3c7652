"""g2o reading/writing and offline optimisation against independent references.

References: GTSAM's own g2o reader (``gtsam.readG2o``) and plain GTSAM LM on that graph; SE-Sync's
certified optimum f* for intel (Rosen et al. 2019, Table 2); a map saved by relnav, on which GTSAM's
chordal initialisation throws. Data: small copies in ``tests/data`` (nothing outside the repository).
"""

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

"""`relnav run` with the real keyframe VO and the back end, end to end on a short simulated flight
(8 s of the `manual` scenario at 320x240), checked against the simulator's truth."""

import argparse
import json
import shutil

import numpy as np
import pytest

from shared.bag import read_bag, read_truth, read_vehicle
from shared.geometry import quat_to_rot, rot_z, se3, yaw_of
from shared.messages import ImuSample, RgbdFrame
from tools import run
from tools.outputs import write_outputs
from tools.sim.simulate import simulate

from scipy.stats import chi2

DUR, W, H = 8.0, 320, 240
P_TWO_SIDED = 0.999  # the chi-square intervals below: 99.9% two-sided


def nees_interval(dof: int, n_eff: int, p: float = P_TWO_SIDED) -> tuple[float, float]:
    """Interval of the time-mean NEES of a consistent filter when its T outputs hold ``n_eff``
    effectively independent samples: ``n_eff`` times the mean is chi-square with ``dof * n_eff``
    degrees of freedom. The outputs are strongly correlated in time; we take one independent
    sample per node (the relative states restart at every node, and VO re-anchors attitude and
    velocity within about a node), ``n_eff = nodes + 1``, the conservative (wide) end."""
    a = (1 - p) / 2
    return chi2.ppf(a, dof * n_eff) / n_eff, chi2.ppf(1 - a, dof * n_eff) / n_eff


def args(inp, out, **kw):
    a = dict(input=str(inp), out=str(out), vo="real", config=None, seed=0, quiet=True, no_backend=False,
             place_recognition=False)
    a.update(kw)
    return argparse.Namespace(**a)


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    d = tmp_path_factory.mktemp("run") / "rec"
    simulate("manual", d, duration_s=DUR, seed=5, width=W, height=H, progress=False)
    return d


@pytest.fixture(scope="module")
def result(rec, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    assert run.main(args(rec, out)) == 0
    return out


def test_outputs_exist_and_parse(rec, result):
    msgs = list(read_bag(rec))
    n_imu = sum(isinstance(m, ImuSample) for m in msgs)
    d = np.load(result / "states.npz")
    T = d["t"].size
    assert T == n_imu  # one state per IMU sample
    assert d["node"].shape == (T,) and d["p_NB"].shape == (T, 3) and d["q_NB_xyzw"].shape == (T, 4)
    assert d["v_B"].shape == (T, 3) and d["b_g"].shape == (T, 3) and d["b_a"].shape == (T, 2)
    assert d["P"].shape == (T, 14, 14) and np.all(np.diagonal(d["P"], axis1=1, axis2=2) > 0)
    assert np.allclose(np.linalg.norm(d["q_NB_xyzw"], axis=1), 1.0)
    K = d["node_id"].size
    assert np.array_equal(d["node_id"], np.arange(K)) and K >= 5
    assert np.all(np.diff(d["node_t"]) >= 0) and np.all(np.diff(d["node"]) >= 0) and d["node"][-1] <= K - 1
    # edges.csv: one row per new node, 7 + 16 + 16 columns, consecutive nodes, times = the node times
    lines = (result / "edges.csv").read_text().strip().splitlines()
    assert lines[0].split(",")[:7] == ["from", "to", "t", "x", "y", "z", "yaw"] and len(lines[0].split(",")) == 39
    assert lines[0].split(",")[23] == "x00" and lines[0].split(",")[-1] == "x33"
    E = np.array([[float(v) for v in r.split(",")] for r in lines[1:]])
    assert E.shape == (K - 1, 39)
    assert np.array_equal(E[:, 0], np.arange(K - 1)) and np.array_equal(E[:, 1], np.arange(1, K))
    assert np.allclose(E[:, 2], d["node_t"][1:])
    C = E[:, 7:23].reshape(-1, 4, 4)
    assert np.allclose(C, C.transpose(0, 2, 1)) and np.all(np.linalg.eigvalsh(C) > 0)
    # the cross-covariance with the previous edge: none for the flight's first edge, then a joint
    # covariance [[C_j, X_j], [X_j^T, C_j-1]] that is positive definite (|correlations| < 1)
    X = E[:, 23:].reshape(-1, 4, 4)
    assert np.all(np.isnan(X[0])) and np.isfinite(X[1:]).all()
    for j in range(1, K - 1):
        joint = np.block([[C[j], X[j]], [X[j].T, C[j - 1]]])
        assert np.linalg.eigvalsh(joint).min() > 0, j
    assert np.abs(X[1:]).max() > 0  # consecutive edges are correlated (velocity, biases carry over)
    # global.tum: the states' times, unit quaternions, and close to the truth at the end
    G = np.loadtxt(result / "global.tum")
    assert G.shape == (T, 8) and np.allclose(G[:, 0], d["t"])
    assert np.allclose(np.linalg.norm(G[:, 4:8], axis=1), 1.0)
    truth = read_truth(rec)
    p_end = np.array([np.interp(G[-1, 0], truth["t"], truth["p_W"][:, i]) for i in range(3)])
    assert np.linalg.norm(G[-1, 1:4] - p_end) < 0.05
    # back end: the map and the optimised node poses, one per node
    from backend.store import load_map

    pg, kfs, meta = load_map(result / "map")
    assert pg.nodes() == list(range(K)) and sorted(kfs) == list(range(1, K))
    O = np.loadtxt(result / "optimized.tum", ndmin=2)
    assert O.shape == (K, 8) and np.allclose(O[:, 0], d["node_t"])


def test_errors_agree_with_the_filters_covariance(result):
    """With the real VO: the time-mean NEES of relative position, attitude and body velocity inside
    the two-sided 99.9% chi-square interval (nees_interval). Errors twice as large, or a covariance
    four times too large, fall outside it (checked by scaling P: see the report of issue 9).
    The chained global position is left out: with the real VO it is overconfident (NEES 14.7 for 3
    degrees of freedom here: consecutive VO results share their keyframe's error, and the filter
    takes them as independent); its RMS is checked against the truth in the next test."""
    m = json.loads((result / "metrics.json").read_text())
    for block in ("position", "attitude", "velocity"):
        lo, hi = nees_interval(m["nees_dof"][block], m["nodes"] + 1)
        assert lo <= m["nees_mean"][block] <= hi, (block, m["nees_mean"][block], (lo, hi))


def test_consistent_with_a_vo_of_known_covariance(rec, tmp_path):
    """--vo synthetic on the same flight (VO drawn from the truth with exactly its reported
    covariance): every block's time-mean NEES, the chained global position included, inside the
    interval -- the filter's covariance is honest when its inputs' are."""
    out = tmp_path / "syn"
    assert run.main(args(rec, out, vo="synthetic", seed=1)) == 0
    m = json.loads((out / "metrics.json").read_text())
    for block in ("position", "attitude", "velocity", "global position"):
        lo, hi = nees_interval(m["nees_dof"][block], m["nodes"] + 1)
        assert lo <= m["nees_mean"][block] <= hi, (block, m["nees_mean"][block], (lo, hi))


def test_metrics_agree_with_a_second_computation(rec, result):
    m = json.loads((result / "metrics.json").read_text())
    r = m["rms"]
    # the global RMS and the evo ATE, recomputed from global.tum and truth.csv directly
    truth = read_truth(rec)
    G = np.loadtxt(result / "global.tum")
    p_true = np.array([np.interp(G[:, 0], truth["t"], truth["p_W"][:, i]) for i in range(3)]).T
    e = p_true - G[:, 1:4]
    assert np.allclose(np.sqrt(np.mean(e ** 2, axis=0)), r["global position n/e/d (m)"], rtol=1e-6, atol=1e-9)
    ate = m["trajectory"]["global.tum"]["ate_m"]
    assert abs(ate["rmse"] - np.sqrt(np.mean(np.sum(e ** 2, axis=1)))) < 1e-9
    assert abs(ate["max"] - np.max(np.linalg.norm(e, axis=1))) < 1e-9
    # optimised node poses against the true node frames: node 0 at the true start, node j at the
    # true body pose of its image time, gravity-aligned
    O = np.loadtxt(result / "optimized.tum", ndmin=2)
    O = O[np.r_[np.diff(O[:, 0]) > 0, True]]  # of equal stamps the last (evo needs distinct ones)
    P_true = np.array([np.interp(O[:, 0], truth["t"], truth["p_W"][:, i]) for i in range(3)]).T
    en = P_true - O[:, 1:4]
    assert abs(m["trajectory"]["optimized.tum"]["ate_m"]["rmse"] - np.sqrt(np.mean(np.sum(en ** 2, axis=1)))) < 1e-6
    assert m["trajectory"]["optimized.tum"]["ate_m"]["rmse"] < 0.05
    for tr in m["trajectory"].values():
        assert tr["rpe_m"] is not None and tr["rpe_m"]["rmse"] < 0.05
    assert set(m["nees_mean"]) >= {"position", "attitude", "velocity", "global position"}
    # VO statistics add up
    vs = m["vo_stats"]
    frames = sum(isinstance(x, RgbdFrame) for x in read_bag(rec))
    assert vs["frames"] == frames and vs["estimates"] + sum(vs["failures"].values()) >= frames - 1
    assert vs["accepted"] >= 0.8 * frames and vs["nodes"] == m["nodes"]


def test_report_has_the_table_and_figures(result):
    import matplotlib.image as mpimg

    text = (result / "report.md").read_text()
    assert "Table I" in text and "| front relative position (f) |" in text and "| 0.044 |" in text
    assert "| global down position (d) |" in text and "ATE RMSE" in text and "Visual odometry" in text
    figs = ["fig5_relative_position.png", "fig6_body_velocity.png", "fig7_quaternion_qx.png",
            "fig8_global_position.png"]
    for f in figs:
        assert f"]({f})" in text
        p = result / f
        assert p.stat().st_size > 10_000
        img = mpimg.imread(p)
        assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 400
        assert img[..., :3].std() > 0.05  # not a blank canvas


def test_cli_prints_the_table_and_is_deterministic(rec, result, tmp_path, capsys):
    assert run.main(args(rec, tmp_path / "again")) == 0
    printed = capsys.readouterr().out
    assert "VO: " in printed and "| front relative position (f) |" in printed
    assert printed.strip().splitlines()[-1] == f"report: {(tmp_path / 'again' / 'report.md').resolve()}"
    assert (tmp_path / "again" / "edges.csv").read_bytes() == (result / "edges.csv").read_bytes()
    a, b = np.load(result / "states.npz"), np.load(tmp_path / "again" / "states.npz")
    for k in a.files:
        assert np.array_equal(a[k], b[k]), k


def test_recording_without_truth(rec, result, tmp_path):
    bare = tmp_path / "bare"
    bare.mkdir()
    for f in rec.iterdir():
        if f.name != "truth.csv":
            shutil.copy(f, bare / f.name)
    out = tmp_path / "out"
    assert run.main(args(bare, out, place_recognition=True)) == 0
    assert not (out / "metrics.json").exists()
    assert "no accuracy" in (out / "report.md").read_text()
    d = np.load(out / "states.npz")
    G = np.loadtxt(out / "global.tum")
    assert G.shape == (d["t"].size, 8) and (out / "optimized.tum").exists() and (out / "map").is_dir()
    # the filter never sees the truth: the same edges as with truth.csv beside the bag
    E0 = np.loadtxt(result / "edges.csv", delimiter=",", skiprows=1)
    E1 = np.loadtxt(out / "edges.csv", delimiter=",", skiprows=1)
    assert np.allclose(E0, E1, rtol=0, atol=1e-9, equal_nan=True)
    # node 0 at the W origin with yaw 0: the global track is the truth's moved to start there
    truth = read_truth(rec)
    T0 = se3(quat_to_rot(truth["q_WB_xyzw"][0]), truth["p_W"][0])
    T_WN0 = se3(rot_z(yaw_of(T0[:3, :3])), [T0[0, 3], T0[1, 3], 0.0])
    p_end = np.array([np.interp(G[-1, 0], truth["t"], truth["p_W"][:, i]) for i in range(3)])
    p_end_local = (np.linalg.inv(T_WN0) @ np.r_[p_end, 1.0])[:3]
    assert np.linalg.norm(G[-1, 1:3] - p_end_local[:2]) < 0.05 and np.allclose(G[0, 1:3], 0.0)


def test_bad_images_are_counted_and_the_run_completes(rec, result, tmp_path):
    from tools.replay import RunConfig, run_recording

    def inject(stream):
        msgs = list(stream)
        frames = [i for i, m in enumerate(msgs) if isinstance(m, RgbdFrame)]
        bad = list(msgs)
        f = bad[frames[20]]
        bad[frames[20]] = RgbdFrame.from_arrays(f.t, np.zeros((H, W, 3), np.uint8), f.depth_m())
        f = bad[frames[40]]
        bad[frames[40]] = RgbdFrame.from_arrays(f.t, np.full((H, W, 3), 255, np.uint8), f.depth_m())
        f = bad[frames[60]]
        bad[frames[60]] = RgbdFrame.from_arrays(f.t, f.color_array(), np.full((H, W), np.nan, np.float32))
        bad.insert(frames[80] + 1, msgs[frames[70]])  # an old image again, later in the stream
        return bad

    out, truth, veh = run_recording(rec, RunConfig(), vo="real", progress=False, backend=True, edit_messages=inject)
    m = write_outputs(tmp_path / "bad", out, out.config, truth)
    saved = json.loads((tmp_path / "bad" / "metrics.json").read_text())
    assert saved["vo_stats"] == m["vo_stats"]
    fails = saved["vo_stats"]["failures"]
    assert fails.get("dark") == 1 and fails.get("overexposed") == 1
    assert fails.get("missing_depth") == 1 and fails.get("out_of_order") == 1, fails
    assert saved["vo_stats"]["frames"] == sum(isinstance(x, RgbdFrame) for x in read_bag(rec)) + 1
    assert "dark=1" in (tmp_path / "bad" / "report.md").read_text()
    # the IMU, sonar and accelerometer carried the filter over the gaps: as accurate as the run
    # without the bad images (within 1.5x per axis), and its covariance as honest (NEES interval)
    clean = json.loads((result / "metrics.json").read_text())
    for key in ("relative position f/r/d (m)", "body velocity u/v/w (m/s)", "global position n/e/d (m)"):
        assert np.all(np.asarray(saved["rms"][key]) <= 1.5 * np.asarray(clean["rms"][key])), key
    for block in ("position", "attitude", "velocity"):
        lo, hi = nees_interval(saved["nees_dof"][block], saved["nodes"] + 1)
        assert lo <= saved["nees_mean"][block] <= hi, (block, saved["nees_mean"][block])


def test_bad_input_is_a_clear_error(rec, tmp_path, capsys):
    assert run.main(args(tmp_path, tmp_path / "x")) == 2
    assert "vehicle.toml" in capsys.readouterr().err
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[vo]\nn_featurez = 10\n")
    assert run.main(args(rec, tmp_path / "y", config=str(cfg))) == 2
    assert "n_featurez" in capsys.readouterr().err
    # --vo synthetic needs the truth
    bare = tmp_path / "bare"
    bare.mkdir()
    for f in rec.iterdir():
        if f.name != "truth.csv":
            shutil.copy(f, bare / f.name)
    assert run.main(args(bare, tmp_path / "z", vo="synthetic")) == 2
    assert "truth.csv" in capsys.readouterr().err
    assert read_vehicle(rec).camera.width == W


def test_camera_extrinsics_states_are_written(rec, tmp_path):
    cfg = tmp_path / "ext.toml"
    cfg.write_text("[filter]\nuse_extrinsics = true\n")
    out = tmp_path / "out"
    assert run.main(args(rec, out, config=str(cfg), no_backend=True)) == 0
    d = np.load(out / "states.npz")
    n = d["t"].size
    assert d["P"].shape == (n, 20, 20)
    assert d["q_BC_xyzw"].shape == (n, 4) and d["p_BC"].shape == (n, 3)
    assert np.allclose(np.linalg.norm(d["q_BC_xyzw"], axis=1), 1.0, atol=1e-9)
    # the simulator's camera is mounted exactly as vehicle.toml says: the estimate stays there
    from shared.bag import read_vehicle
    from shared.geometry import quat_log, quat_mul, quat_conj

    cam = read_vehicle(rec).camera
    assert np.linalg.norm(d["p_BC"][-1] - cam.p_BC) < 0.01
    assert np.linalg.norm(quat_log(quat_mul(quat_conj(cam.q_BC_xyzw), d["q_BC_xyzw"][-1]))) < np.radians(0.5)


def _read_nodes_csv(path):
    lines = path.read_text().strip().splitlines()
    head = lines[0].split(",")
    assert head == ["node", "t", "x", "y", "z", "yaw"] + [f"c{i}{j}" for i in range(4) for j in range(4)], head
    N = np.array([[float(v) for v in r.split(",")] for r in lines[1:]])
    assert N.shape[1] == 22
    return N[:, 0].astype(int), N[:, 1], N[:, 2:6], N[:, 6:].reshape(-1, 4, 4)


def _true_node_pose4(truth, t):
    """True node frames at the node times, independently of tools.evaluate: the truth's body pose at
    each time with roll and pitch removed (node 0: the start, as the run places it)."""
    from shared.geometry import quat_slerp

    p = np.array([np.interp(t, truth["t"], truth["p_W"][:, i]) for i in range(3)]).T
    k = np.clip(np.searchsorted(truth["t"], t) - 1, 0, len(truth["t"]) - 2)
    s = (t - truth["t"][k]) / (truth["t"][k + 1] - truth["t"][k])
    q = quat_slerp(truth["q_WB_xyzw"][k], truth["q_WB_xyzw"][k + 1], s)
    return np.column_stack([p, [yaw_of(quat_to_rot(x)) for x in q]])


def test_nodes_csv_columns_covariances_and_node_nees_against_the_truth(rec, result, tmp_path):
    """``nodes.csv``: one row per node in W with an SPD 4x4 marginal; the same poses as
    optimized.tum. NEES of the back end's nodes against the simulator's truth (x, y, z, yaw, 4 dof):
    with synthetic VO (the filter's VO model exactly) the last node's NEES averaged over 6 seeds lies
    inside the 99% chi-square interval of that mean, and no node of any run exceeds the 99.9%
    point of chi-square(4) shared among all of them (Bonferroni: the nodes of a chain are correlated).
    The real-VO run's file is checked for its form (its VO covariance is optimistic; the NEES goes to
    metrics.json and the report)."""
    from scipy.stats import chi2

    from shared.pose4 import wrap

    truth = read_truth(rec)
    nodes, t, P, C = _read_nodes_csv(result / "nodes.csv")
    d = np.load(result / "states.npz")
    assert np.array_equal(nodes, d["node_id"]) and np.allclose(t, d["node_t"])
    assert np.allclose(C, C.transpose(0, 2, 1)) and np.all(np.linalg.eigvalsh(C) > 0)
    O = np.loadtxt(result / "optimized.tum", ndmin=2)
    assert np.allclose(O[:, 1:4], P[:, :3], atol=1e-9)
    m = json.loads((result / "metrics.json").read_text())
    assert m["backend_node_nees"]["nodes"] == len(nodes) - 1 and "node NEES" in (result / "report.md").read_text()
    last, every = [], []
    for seed in range(6):
        out = tmp_path / f"syn{seed}"
        assert run.main(args(rec, out, vo="synthetic", seed=seed)) == 0
        nodes, t, P, C = _read_nodes_csv(out / "nodes.csv")
        assert np.all(np.linalg.eigvalsh(C[1:]) > 0) and len(nodes) >= 5
        e = _true_node_pose4(truth, t) - P
        e[:, 3] = wrap(e[:, 3])
        nees = np.einsum("ki,ki->k", e[1:], np.linalg.solve(C[1:], e[1:, :, None])[..., 0])  # node 0: the gauge
        last.append(nees[-1])
        every += nees.tolist()
        saved = json.loads((out / "metrics.json").read_text())["backend_node_nees"]
        assert np.allclose(saved["per_node"], nees, rtol=1e-6)
    S = len(last)
    lo, hi = chi2.ppf(0.005, 4 * S) / S, chi2.ppf(0.995, 4 * S) / S
    assert lo < np.mean(last) < hi, (np.mean(last), lo, hi, last)
    assert max(every) < chi2.ppf(1 - 0.001 / len(every), 4), max(every)

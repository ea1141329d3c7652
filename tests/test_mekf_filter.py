"""The RelativeMekf as a whole: compiled kernels against the numpy reference, bad input,
covariance health, goals and the global chain, and consistency on a simulation of its own model."""

import math

import numpy as np
import pytest

from shared.config import VehicleConfig
from shared.geometry import quat_to_rot, se3, se3_inv, so3_log
from shared.messages import Edge, ImuSample, SonarSample
from frontend.config import FilterConfig
from tools.synthetic import modelsim
from frontend.mekf.filter import RelativeMekf, VoMeasurement
from frontend.mekf.global_chain import GlobalChain
from frontend.mekf.recorder import FilterRecorder
from shared.pose4 import reexpress
from tools.synthetic.vo import SyntheticVoConfig, node_frames, relative_truth
from conftest import model_filter as make, model_flight as scenario

VEH = VehicleConfig()


@pytest.fixture(scope="module")
def short():
    return scenario(3, 6.0)


# ------------------------------------------------------------------ fast path == reference
@pytest.mark.parametrize("ext,extra", [(False, {}), (True, {}),
                                       (True, dict(estimate_time_offset=True, global_covariance=True, drag_decimation=3)),
                                       (False, dict(accel_bias_z=False, edge_cross_covariance=False, vo_mode="split"))])
def test_numba_kernels_equal_numpy_reference(short, ext, extra):
    fl, vo, _ = short
    ev = [e for e in modelsim.merge_events(fl, vo) if e[0] <= 3.0]
    outs = []
    for kernels in ("numba", "numpy"):
        rec = FilterRecorder()
        f = make(fl, kernels=kernels, use_extrinsics=ext, recorder=rec, **extra)
        modelsim.run_filter(f, ev)
        r = rec.arrays()
        outs.append((r.x, r.P, r.node, f))
    (xa, Pa, na, fa), (xb, Pb, nb, fb) = outs
    assert fa.node >= 3 and fa.counts["vo_accepted"] > 20
    assert np.array_equal(na, nb)
    assert np.max(np.abs(xa - xb)) < 1e-10
    assert np.max(np.abs(Pa - Pb)) < 1e-10
    assert np.array_equal(fa.sonar_counts, fb.sonar_counts) and np.array_equal(fa.accel_counts, fb.accel_counts)


# ------------------------------------------------------------------ bad input
def test_bad_imu_samples_are_rejected_and_counted(short):
    fl, vo, _ = short
    imu = [s for s in fl.imu if s.t <= 1.0]
    clean, dirty = make(fl), make(fl)
    for s in imu:
        clean.on_imu(s)
    for i, s in enumerate(imu):
        dirty.on_imu(s)
        if i == 10:
            dirty.on_imu(ImuSample(t=s.t + 0.001, gyro=[math.nan, 0, 0], accel=[0, 0, -9.8]))
            dirty.on_imu(ImuSample(t=s.t + 0.002, gyro=[0, 0, 0], accel=[math.inf, 0, -9.8]))
        if i == 20:
            dirty.on_imu(s)  # repeated time stamp
            dirty.on_imu(ImuSample(t=s.t - 0.05, gyro=[0, 0, 0], accel=[0, 0, -9.8]))  # backwards
    assert dirty.counts["imu_nonfinite"] == 2
    assert dirty.counts["imu_time_not_increasing"] == 2
    xa, Pa = clean.state()
    xb, Pb = dirty.state()
    assert np.array_equal(xa, xb) and np.array_equal(Pa, Pb)


def test_imu_gap_is_bridged_with_a_count_and_grows_the_covariance(short):
    fl, _, _ = short
    imu = [s for s in fl.imu if s.t <= 0.605]  # up to the first sample after the gap
    full, gap = make(fl), make(fl)
    for s in imu:
        full.on_imu(s)
        if not 0.3 < s.t < 0.6:
            gap.on_imu(s)
    assert gap.counts["imu_gap_bridged"] == 1 and full.counts["imu_gap_bridged"] == 0
    (xa, Pa), (xb, Pb) = full.state(), gap.state()
    assert np.all(np.isfinite(xb)) and gap.t == full.t
    # the bridged filter missed 0.3 s of accelerometer updates: its velocity is less certain
    assert np.trace(Pb[6:9, 6:9]) > 1.2 * np.trace(Pa[6:9, 6:9])
    # and the bridge (interpolated input) still lands near the full solution
    assert np.linalg.norm(xa[7:10] - xb[7:10]) < 0.1


def test_bad_sonar_and_vo_are_rejected_and_counted(short):
    fl, vo, _ = short
    f = make(fl)
    for s in [s for s in fl.imu if s.t <= 0.5]:
        f.on_imu(s)
    f.on_sonar(SonarSample(t=0.6, range=math.nan))
    f.on_sonar(SonarSample(t=0.6, range=50.0))  # beyond max_range
    f.on_sonar(SonarSample(t=0.1, range=1.2))  # older than the filter time
    assert f.counts["sonar_nonfinite"] == 1 and f.counts["sonar_out_of_range"] == 1
    assert f.counts["sonar_late"] == 1
    bad_cov = np.diag([1e-4] * 5 + [-1e-4])
    f.on_vo(VoMeasurement(t_img=0.45, node=0, T_CrC=np.eye(4), cov=bad_cov))
    f.on_vo(VoMeasurement(t_img=0.46, node=0, T_CrC=np.full((4, 4), np.nan), cov=np.eye(6)))
    assert f.counts["vo_bad_covariance"] == 1 and f.counts["vo_nonfinite"] == 1
    # a finite pose that is no rigid transform (a scaled rotation, a reflection, a projective last
    # row) is refused before it reaches the update, counted, the state untouched
    x_b, P_b = f.state()
    for T_bad in (se3(1.01 * np.eye(3), [0.0, 0, 0]), se3(np.diag([1.0, 1.0, -1.0]), [0.0, 0, 0]),
                  np.vstack([np.eye(4)[:3], [0.0, 0.0, 0.1, 1.0]])):
        f.on_vo(VoMeasurement(t_img=0.455, node=0, T_CrC=T_bad, cov=np.eye(6) * 1e-4))
    assert f.counts["vo_bad_pose"] == 3
    x_a, P_a = f.state()
    assert np.array_equal(x_a, x_b) and np.array_equal(P_a, P_b)
    # a gross VO outlier fails the Mahalanobis gate and leaves the state alone
    x0, P0 = f.state()
    f.on_vo(VoMeasurement(t_img=0.47, node=0, T_CrC=se3(np.eye(3), [5.0, 0, 0]), cov=np.eye(6) * 1e-4))
    assert f.counts["vo_gated"] == 1
    x1, P1 = f.state()  # (the replay after restoring repeats the same steps: round-off only)
    assert np.max(np.abs(x0 - x1)) < 1e-12 and np.max(np.abs(P0 - P1)) < 1e-12


def test_sonar_outliers_are_gated(short):
    fl, vo, _ = short
    f = make(fl)
    rng = np.random.default_rng(0)
    n_out = 0
    for _, _, m in modelsim.merge_events(fl, vo):
        if isinstance(m, SonarSample) and rng.uniform() < 0.1:
            m = SonarSample(t=m.t, range=m.range + 0.5)  # a reflection off something else
            n_out += 1
        {ImuSample: f.on_imu, SonarSample: f.on_sonar}.get(type(m), f.on_vo)(m)
    from frontend.mekf import fast
    assert n_out > 10
    assert f.sonar_counts[fast.GATED] >= n_out
    assert f.sonar_counts[fast.GATED] <= n_out + 3


def test_covariance_repair_restores_positive_definiteness(short):
    fl, _, _ = short
    f = make(fl)
    for s in fl.imu[:50]:
        f.on_imu(s)
    f.flush()
    w, V = np.linalg.eigh(f.P)
    f.P[:] = (V * np.r_[-1e-6, w[1:]]) @ V.T  # round-off gone wrong: one negative eigenvalue
    f._check_spd()
    assert f.counts["cov_repaired"] == 1
    assert np.min(np.linalg.eigvalsh(f.P)) > 0
    assert np.allclose(f.P, f.P.T)


# ------------------------------------------------------------------ goals and the global chain
def test_goal_reexpressed_at_each_new_node_matches_truth(short):
    fl, vo, _ = short
    f = make(fl)
    g_world = np.array([3.0, -2.0, -1.0])
    T_WN = node_frames(fl.T_WB(0)[0], vo.keyframe_T_WB)
    f.set_goal(1, (se3_inv(T_WN[0]) @ np.r_[g_world, 1])[:3], yaw=0.3)
    modelsim.run_filter(f, modelsim.merge_events(fl, vo))
    assert f.node >= 5
    g_true = (se3_inv(T_WN[f.node]) @ np.r_[g_world, 1])[:3]
    # re-expressed through the filter's estimated edges: within the accumulated drift
    assert np.linalg.norm(f.goals[1][0] - g_true) < 0.1
    # one step by hand: g' = Rz(psi)^T (g - p)
    g2, y2 = reexpress(np.array([1.0, 0, 0]), 0.0, np.array([0.0, 1.0, 0]), np.pi / 2)
    assert np.allclose(g2, [-1.0, -1.0, 0]) and abs(y2 + np.pi / 2) < 1e-12


def test_global_chain_against_truth_with_the_filters_own_covariance():
    """GlobalChain's node poses (edges chained) against the TRUE node frames of the flight, with a
    bound from the filter itself: the covariance of each node's global pose from the filter's
    global consider states (not slack). Mean NEES over every node of 4 flights in [0.5, 1.7] x 4
    (a factor-2 over- or under-confidence fails)."""
    from shared import pose4

    vals = []
    for seed in range(4):
        fl, vo, rng = scenario(30 + seed, 15.0, SyntheticVoConfig(std=[0.005, 0.005, 0.005, 0.05, 0.05, 0.05]))
        rec = FilterRecorder()
        T_true = node_frames(fl.T_WB(0)[0], vo.keyframe_T_WB)
        f = RelativeMekf(FilterConfig(global_covariance=True), VEH, d_node0=float(fl.p_W[0, 2]), recorder=rec,
                         yaw_WN0=float(pose4.from_matrix(T_true[0])[3]))
        f.set_initial_state(modelsim.initial_state(fl, f.P, rng, L=f.L))
        edges = modelsim.run_filter(f, modelsim.merge_events(fl, vo))
        assert all(isinstance(e, Edge) and e.to_node == e.from_node + 1 for e in edges)
        chain = GlobalChain(T_WN0=T_true[0])
        for e in edges:
            chain.add_edge(e)
        r = rec.arrays()
        g = f.L.eglob
        for e in edges[2:]:
            j = e.to_node
            k = np.flatnonzero(r.node == j)
            if not k.size:
                continue
            C = r.P[k[0]][g:g + 4, g:g + 4]  # node j's global pose covariance, right after its reset
            d = pose4.from_matrix(T_true[j]) - pose4.from_matrix(chain.T_WN[j])
            d[3] = pose4.wrap(d[3])
            vals.append(d @ np.linalg.solve(C, d))
    m = float(np.mean(vals))
    assert len(vals) > 60
    assert 0.5 * 4 < m < 1.7 * 4, m


# ------------------------------------------------------------------ consistency on the own model
def nees_blocks(fl, vo, ts, nodes, xs, Ps, skip=2.0, L=None):
    T_WN = node_frames(fl.T_WB(0)[0], vo.keyframe_T_WB)
    T_NB = relative_truth(nodes, fl.T_WB(fl.imu_idx), T_WN)
    sel = ts > skip
    e = {
        "position": xs[:, 0:3] - T_NB[:, :3, 3],  # filter's sign is irrelevant for NEES
        "attitude": np.array([so3_log(quat_to_rot(x[3:7]).T @ T[:3, :3]) for x, T in zip(xs, T_NB)]),
        "velocity": fl.v_B[fl.imu_idx] - xs[:, 7:10],
        "gyro bias": fl.b_g[fl.imu_idx] - xs[:, 10:13],
        "accel bias": fl.b_a[fl.imu_idx][:, :2] - xs[:, 13:15],
    }
    sl = {"position": [0, 1, 2], "attitude": [3, 4, 5], "velocity": [6, 7, 8],
          "gyro bias": [9, 10, 11], "accel bias": [12, 13]}
    if L is not None and L.baz:
        e["accel bias"] = np.column_stack([e["accel bias"], fl.b_a[fl.imu_idx][:, 2] - xs[:, L.xbaz]])
        sl["accel bias"] = L.accel_bias()
    out = {}
    for k, ek in e.items():
        P = Ps[sel][:, sl[k]][:, :, sl[k]]
        out[k] = float(np.mean(np.einsum("ti,ti->t", ek[sel], np.linalg.solve(P, ek[sel][..., None])[..., 0])))
    return out


@pytest.fixture(scope="module")
def weak_vo_runs():
    """Translation-poor VO (10 cm) so the IMU, drag and attitude models carry the estimate."""
    cfg = SyntheticVoConfig(std=[0.005, 0.005, 0.005, 0.1, 0.1, 0.1])
    res = {}
    for clone in (True, False):
        vals = []
        for seed in (11, 12, 13):
            fl, vo, rng = scenario(seed, 15.0, cfg)
            rec = FilterRecorder()
            f = make(fl, rng, recorder=rec, keyframe_clone=clone, global_covariance=clone)
            modelsim.run_filter(f, modelsim.merge_events(fl, vo))
            r = rec.arrays()
            vals.append(nees_blocks(fl, vo, r.t, r.node, r.x, r.P, L=f.L))
        res[clone] = {k: float(np.mean([v[k] for v in vals])) for k in vals[0]}
    return res


def test_consistent_on_its_own_model_with_keyframe_clone(weak_vo_runs):
    dof = {"position": 3, "attitude": 3, "velocity": 3, "gyro bias": 3, "accel bias": 3}
    for k, v in weak_vo_runs[True].items():
        assert 0.4 * dof[k] < v < 1.8 * dof[k], (k, v, weak_vo_runs[True])


def test_paper_model_without_clone_is_overconfident(weak_vo_runs):
    """shared/MODEL.md's VO model takes the keyframe roll/pitch as exact: velocity and attitude NEES blow up."""
    assert weak_vo_runs[False]["velocity"] > 3 * 3, weak_vo_runs[False]
    assert weak_vo_runs[False]["velocity"] > 5 * weak_vo_runs[True]["velocity"]


# ------------------------------------------------------------------ on the project's simulator (slow)
@pytest.mark.slow
def test_monte_carlo_consistency_on_simulated_flights(tmp_path):
    """50 seeds of `relnav simulate` (manual, 10 s) with `--vo synthetic`: the 50-run mean NEES of
    every block, averaged over time, lies inside the two-sided 95% chi-square interval, and the
    per-time means stay inside it most of the time."""
    from tools.consistency import BLOCKS, monte_carlo, plot

    res = monte_carlo(range(1, 51), 10.0, workdir=tmp_path / "mc", progress=False)
    plot(res, tmp_path / "nees.png")
    assert (tmp_path / "nees.png").stat().st_size > 10_000
    # the default filter's blocks (the time offset and the extrinsics are states only when configured)
    assert list(res["bounds"]) == [b for b in BLOCKS if b not in ("time offset", "extrinsic rotation",
                                                                  "extrinsic position")], list(res["bounds"])
    for b in res["bounds"]:
        lo, hi = res["bounds"][b]
        assert lo <= res["mean"][b] <= hi, (b, res["mean"][b], (lo, hi))
        assert res["inside"][b] > 0.6, (b, res["inside"][b])


@pytest.mark.slow
def test_accuracy_on_the_manual_scenario_beats_table_I(tmp_path):
    """The 80 s `manual` flight (IMU 100 Hz, sonar 40 Hz, VO 15 Hz with 50-150 ms delay): RMS
    errors of the relative position, roll/pitch and body velocity at or below the paper's Table I
    (the chained global position is reported, not asserted: its down component drifts with the
    unmodelled z-accelerometer bias, at about the paper's 0.061 m)."""
    from frontend.config import FrontendConfig
    from tools.replay import run_recording
    from tools.evaluate import PAPER_TABLE_I, metrics
    from tools.sim.simulate import simulate

    simulate("manual", tmp_path / "rec", width=32, height=24, progress=False)
    out, truth, veh = run_recording(tmp_path / "rec", FrontendConfig(), seed=1, progress=False)
    assert veh.imu.rate_hz == 100 and veh.sonar.rate_hz == 40 and veh.camera.rate_hz == 15
    m = metrics(out, truth)
    assert m["nodes"] > 80
    for k in ("relative position f/r/d (m)", "body velocity u/v/w (m/s)"):
        assert np.all(np.asarray(m["rms"][k]) <= np.asarray(PAPER_TABLE_I[k])), (k, m["rms"][k])
    rp = m["rms"]["roll/pitch/yaw (rad)"][:2]
    assert rp[0] <= 0.008 and rp[1] <= 0.010, rp


def test_relnav_run_writes_documented_outputs(tmp_path):
    """`relnav run REC --out DIR --vo synthetic` on a short simulated flight: every output file,
    arrays of the documented shapes, one edges.csv row per new node, and metrics against the truth."""
    import argparse
    import json

    from tools import run
    from tools.sim.simulate import simulate

    simulate("manual", tmp_path / "rec", duration_s=6.0, width=32, height=24, progress=False)
    rc = run.main(argparse.Namespace(input=str(tmp_path / "rec"), out=str(tmp_path / "out"), vo="synthetic",
                                     config=None, seed=3, quiet=True))
    assert rc == 0
    out = tmp_path / "out"
    d = np.load(out / "states.npz")
    T = d["t"].size
    assert T == 601 and d["P"].shape == (T, 14, 14) and d["q_NB_xyzw"].shape == (T, 4) and d["b_a"].shape == (T, 2)
    assert np.allclose(np.linalg.norm(d["q_NB_xyzw"], axis=1), 1.0)
    assert d["node_id"][0] == 0 and np.all(np.diff(d["node_t"]) >= 0)  # node 1: the first image (t0)
    rows = (out / "edges.csv").read_text().strip().splitlines()
    assert rows[0].startswith("from,to,t,x,y,z,yaw,c00") and len(rows) - 1 == d["node_id"].size - 1
    tum = np.loadtxt(out / "global.tum")
    assert tum.shape == (T, 8)
    m = json.loads((out / "metrics.json").read_text())
    assert max(m["rms"]["relative position f/r/d (m)"]) < 0.05
    assert "global_covariance = true" in (out / "config.toml").read_text()
    assert "Table I" in (out / "report.md").read_text()
    # bad input: a directory that is not a recording -> exit code 2 with a message, no traceback
    assert run.main(argparse.Namespace(input=str(tmp_path), out=str(tmp_path / "x"), vo="synthetic",
                                       config=None, seed=0, quiet=True)) == 2

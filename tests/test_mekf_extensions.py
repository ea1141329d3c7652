"""relnav's extensions of the relative MEKF (shared/MODEL.md Part II) against independent references:
the edge cross-covariance against a Monte Carlo of the filter's own model, node 0's keyframe clone
against finite differences of the roll/pitch extraction, two VO results in one IMU interval against
the replay path, bounded memory, and consistency over long flights (slow)."""

import numpy as np
import pytest

from shared.config import VehicleConfig, merge_overrides
from shared.geometry import euler_zyx_from_rot, quat_from_rot, rot_from_euler_zyx, so3_exp, so3_log
from frontend.config import FilterConfig
from frontend.mekf.filter import KEEP_NODES, RelativeMekf
from frontend.mekf.recorder import FilterRecorder
from frontend.mekf.state import make_state
from tools.synthetic import modelsim
from tools.synthetic.vo import SyntheticVoConfig, node_frames
from conftest import model_filter as make, model_flight as flight

VEH = VehicleConfig()


def true_edges(fl, vo):
    """[x, y, z, yaw] of true node j+1 in true node j (independent of the filter's maths)."""
    T = node_frames(fl.T_WB(0)[0], vo.keyframe_T_WB)
    out = []
    for a, b in zip(T[:-1], T[1:]):
        rel = np.linalg.inv(a) @ b
        out.append([*rel[:3, 3], np.arctan2(rel[1, 0], rel[0, 0])])
    return np.array(out)


def edge_errors(fl, vo, edges):
    te = true_edges(fl, vo)[: len(edges)]
    est = np.array([[*e.translation, e.yaw] for e in edges])
    d = te - est
    d[:, 3] = (d[:, 3] + np.pi) % (2 * np.pi) - np.pi
    return d


# ------------------------------------------------------------------ edge cross-covariance
def test_edge_cross_covariance_matches_monte_carlo_of_the_own_model():
    """Consecutive edge errors are correlated (velocity, biases and roll/pitch carry over a reset).
    The emitted E[e_j e_{j-1}^T] must predict the sample correlation of consecutive edge errors
    over many flights of the filter's own model: per component, |sample - emitted| correlation
    within 3 standard errors (1/sqrt(pairs)), and the correlation is real (not ~0)."""
    vo_cfg = SyntheticVoConfig(std=[0.005, 0.005, 0.005, 0.05, 0.05, 0.05])
    prods, pred = [], []
    for seed in range(8):
        fl, vo, rng = flight(100 + seed, 20.0, vo_cfg)
        f = make(fl, rng)
        edges = modelsim.run_filter(f, modelsim.merge_events(fl, vo))
        assert not edges[0].cross_covariance and all(len(e.cross_covariance) == 16 for e in edges[1:])
        err = edge_errors(fl, vo, edges)
        for j in range(2, len(edges)):  # skip the first two (start-up)
            C, Cp, X = edges[j].matrix(), edges[j - 1].matrix(), edges[j].cross_matrix()
            s = np.sqrt(np.diag(C) * np.diag(Cp))
            prods.append(err[j] * err[j - 1] / s)
            pred.append(np.diag(X) / s)
    prods, pred = np.array(prods), np.array(pred)
    n = len(prods)
    assert n > 200
    sample, emitted = prods.mean(axis=0), pred.mean(axis=0)
    se = np.maximum(prods.std(axis=0) / np.sqrt(n), 1e-3)
    assert np.all(np.abs(sample - emitted) < 3 * se + 0.05), (sample, emitted, se)
    assert np.max(emitted[:3]) > 0.2, emitted  # the correlation the back end needs is there


# ------------------------------------------------------------------ node 0's clone
def rollpitch(R):
    r, p, _ = euler_zyx_from_rot(R)
    return rot_from_euler_zyx(r, p, 0.0)


def test_node0_clone_is_the_reset_attitude_error_of_a_tilted_start():
    """Node 0's R_NBr is the initial estimate's roll/pitch: its error is d(rollpitch(R Exp(dth)))
    (finite differences here), not diag(1, 1, 0) dth, which is wrong to first order at a tilt."""
    cfg = FilterConfig(init_std_att=0.05)
    f = RelativeMekf(cfg, VEH, d_node0=-1.0)
    R0 = rot_from_euler_zyx(0.35, -0.25, 0.0)
    f.set_initial_state(make_state(q_NB_xyzw=quat_from_rot(R0)))
    from shared.messages import ImuSample

    f.on_imu(ImuSample(t=0.0, gyro=[0, 0, 0], accel=[0, 0, -9.8]))
    _, P = f.state()
    eps = 1e-6
    J = np.zeros((3, 3))
    for i in range(3):
        e = np.zeros(3)
        e[i] = eps
        J[:, i] = (so3_log(rollpitch(R0).T @ rollpitch(R0 @ so3_exp(e)))
                   - so3_log(rollpitch(R0).T @ rollpitch(R0 @ so3_exp(-e)))) / (2 * eps)
    c = f.L.eclone
    Patt = P[3:6, 3:6]
    assert np.allclose(P[c:c + 3, c:c + 3], J @ Patt @ J.T, atol=1e-9, rtol=1e-6)
    assert np.allclose(P[3:6, c:c + 3], Patt @ J.T, atol=1e-9, rtol=1e-6)
    Pi = np.diag([1.0, 1.0, 0.0])  # the old form differs at this tilt by far more than round-off
    assert np.max(np.abs(Pi @ Patt @ Pi - J @ Patt @ J.T)) > 1e-4


# ------------------------------------------------------------------ two VO results in one interval
@pytest.mark.parametrize("kernels", ["numba", "numpy"])
def test_two_vo_results_in_one_imu_interval_each_at_its_own_time(kernels):
    """An IMU gap puts two images in one interval. Delivered on time (both queued before the
    interval's end sample) and delivered late (both through the history), the filter must apply
    each at its own time: the two paths agree to round-off and both results are used."""
    fl, vo, _ = flight(4, 4.0)
    gap = (1.5, 1.7)
    imu = [s for s in fl.imu if not gap[0] < s.t < gap[1]]
    inside = [r for r in vo.results if gap[0] < r.t_img < gap[1] and r.T_CrC is not None and not r.new_keyframe]
    assert len(inside) >= 2
    runs = []
    for late in (False, True):
        f = make(fl, kernels=kernels)
        results = [r for r in vo.results if r.t_img < gap[1] and not r.new_keyframe or r.t_img < gap[0]]
        ev = [(s.t, 0, s) for s in imu if s.t < 2.5] + [(s.t, 1, s) for s in fl.sonar if s.t < 2.5]
        for r in results:
            ev.append(((r.t_img + 0.12) if late else (r.t_img - 1e-9), 2, r))
        ev.sort(key=lambda e: (e[0], e[1]))
        modelsim.run_filter(f, ev)
        runs.append((f, *f.state()))
    (fa, xa, Pa), (fb, xb, Pb) = runs
    assert fa.counts["vo_shared_interval"] >= 1 and fb.counts["vo_shared_interval"] >= 1
    assert fa.counts["vo_accepted"] == fb.counts["vo_accepted"] == sum(r.T_CrC is not None for r in results)
    assert np.max(np.abs(xa - xb)) < 1e-9 and np.max(np.abs(Pa - Pb)) < 1e-9


# ------------------------------------------------------------------ bounded memory
def test_nodes_are_bounded_and_the_recorder_keeps_them_all():
    fl, vo, rng = flight(5, 25.0, SyntheticVoConfig(keyframe_dist_m=0.005, keyframe_angle_rad=0.005))
    rec = FilterRecorder()
    f = make(fl, rng, recorder=rec)
    modelsim.run_filter(f, modelsim.merge_events(fl, vo))
    assert f.node > KEEP_NODES + 50
    assert len(f.nodes) == KEEP_NODES and f.nodes[-1].node == f.node
    assert len(rec.arrays().nodes) == f.node + 1


# ------------------------------------------------------------------ long flights (slow)
@pytest.mark.slow
def test_consistent_over_long_flights_of_the_own_model_with_z_bias():
    """Four 150 s flights of the filter's own model with every bias random-walking (z included):
    the mean NEES of every block, the z accelerometer bias among them, stays within [0.5, 1.7] x dof
    (time average over 30-150 s), and the chained global position is honest as well."""
    from tests.test_mekf_filter import nees_blocks

    vals = []
    veh = merge_overrides(VEH, {"imu.accel_bias_walk": 1e-3})  # so that the z bias really moves
    glob = []
    for seed in range(4):
        fl, vo, rng = flight(60 + seed, 150.0, SyntheticVoConfig(std=[0.005, 0.005, 0.005, 0.05, 0.05, 0.05]),
                             veh=veh)
        rec = FilterRecorder()
        f = make(fl, rng, recorder=rec, veh=veh, global_covariance=True)
        f._yaw_WN = float(np.arctan2(fl.R_WB[0, 1, 0], fl.R_WB[0, 0, 0]))
        edges = modelsim.run_filter(f, modelsim.merge_events(fl, vo))
        r = rec.arrays()
        vals.append(nees_blocks(fl, vo, r.t, r.node, r.x, r.P, skip=30.0, L=f.L))
        # chained global position at every output
        from shared import pose4

        T_true = node_frames(fl.T_WB(0)[0], vo.keyframe_T_WB)
        nodes = {0: pose4.from_matrix(T_true[0])}
        for e in edges:
            nodes[e.to_node] = pose4.compose(nodes[e.from_node], [*e.translation, e.yaw])
        p_true = fl.p_W[fl.imu_idx]
        for i in range(0, r.t.size, 50):
            if r.t[i] < 30.0:
                continue
            a = nodes[int(r.node[i])]
            p = pose4.compose(a, [*r.x[i, 0:3], 0.0])[:3]
            C = f.global_position_cov(r.P[i], a[3], r.x[i, 0:3])
            d = p_true[i] - p
            glob.append(d @ np.linalg.solve(C, d))
    dof = {"position": 3, "attitude": 3, "velocity": 3, "gyro bias": 3, "accel bias": 3}
    mean = {k: float(np.mean([v[k] for v in vals])) for k in dof}
    for k, d in dof.items():
        assert 0.5 * d < mean[k] < 1.7 * d, (k, mean)
    g = float(np.mean(glob))
    assert 0.5 * 3 < g < 1.7 * 3, g


# ------------------------------------------------------------------ time offset at the start
def test_first_image_before_the_start_by_the_offset_estimate_still_makes_node_1():
    """With t_d^ < 0 the first image (stamped 35 ms after the first IMU sample) has an estimated
    IMU time before the filter's start: it is applied to the initial state, so node 1 exists and
    every later result is used (it was rejected as too old, and with it all results after it)."""
    fl, vo, _ = flight(6, 3.0)
    assert vo.results[0].t_img - fl.imu[0].t < 0.04  # the first image, 35 ms after the start
    f = RelativeMekf(FilterConfig(estimate_time_offset=True, init_time_offset_s=-0.05, init_std_time_offset=0.05),
                     VEH, d_node0=float(fl.p_W[0, 2]))
    f.set_initial_state(modelsim.initial_state(fl, f.P, None, L=f.L, t_d=-0.05))
    modelsim.run_filter(f, modelsim.merge_events(fl, vo))
    assert f.counts["vo_too_old"] == 0 and f.counts["vo_wrong_node"] == 0
    assert f.node == sum(r.new_keyframe for r in vo.results)
    assert f.counts["vo_accepted"] + f.counts["vo_gated"] == sum(r.T_CrC is not None for r in vo.results)
    assert f.counts["vo_accepted"] > 30

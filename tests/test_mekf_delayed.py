"""Delayed VO through the history: a result applied late (restore at the image time, update,
replay) must give exactly what the same result gives when applied on time, including keyframe
resets that happen inside the replay; results older than the history are rejected and counted."""

import numpy as np
import pytest

from shared.config import VehicleConfig
from frontend.config import FilterConfig
from tools.synthetic import modelsim
from frontend.mekf.filter import RelativeMekf, VoMeasurement
from tools.synthetic.vo import SyntheticVoConfig, draw_vo

VEH = VehicleConfig()


@pytest.fixture(scope="module")
def flight():
    rng = np.random.default_rng(7)
    fl = modelsim.simulate_flight(VEH, 8.0, rng, speed=1.0, yaw_amp=1.2)
    vo = draw_vo(fl.t[fl.img_idx], fl.T_WB(fl.img_idx), VEH.camera.T_BC, SyntheticVoConfig(), rng)
    return fl, vo


def make(fl, **kw):
    f = RelativeMekf(FilterConfig(**kw), VEH, d_node0=float(fl.p_W[0, 2]))
    f.set_initial_state(modelsim.initial_state(fl, f.P, None, L=f.L))
    return f


def with_arrivals(vo, arrivals):
    return type(vo)(np.asarray(arrivals, float), vo.results, vo.keyframe_t, vo.keyframe_T_WB)


@pytest.mark.parametrize("kernels,clone", [("numba", True), ("numba", False), ("numpy", True)])
def test_delayed_replay_equals_on_time_update(flight, kernels, clone):
    fl, vo = flight
    n_kf = sum(r.new_keyframe for r in vo.results)
    assert n_kf >= 8  # keyframes are declared inside replays below
    # on time: each result is there before the first IMU sample at or after its image
    on_time = with_arrivals(vo, [r.t_img - 1e-9 for r in vo.results])
    dur = 4.0 if kernels == "numpy" else 8.0
    # results that would arrive after the end are left out of both runs
    keep = {r.t_img for a, r in zip(vo.arrivals, vo.results) if a <= dur - 0.01}
    ev_a = [e for e in modelsim.merge_events(fl, on_time)
            if e[0] <= dur and (not isinstance(e[2], VoMeasurement) or e[2].t_img in keep)]
    ev_b = [e for e in modelsim.merge_events(fl, vo)
            if e[0] <= dur and (not isinstance(e[2], VoMeasurement) or e[2].t_img in keep)]
    fa, fb = (make(fl, kernels=kernels, keyframe_clone=clone, global_covariance=clone),
              make(fl, kernels=kernels, keyframe_clone=clone, global_covariance=clone))
    ea = modelsim.run_filter(fa, ev_a)
    eb = modelsim.run_filter(fb, ev_b)
    assert fb.counts["vo_accepted"] == fa.counts["vo_accepted"] > 20
    assert fa.counts["vo_replayed"] == 0 and fb.counts["vo_replayed"] == len(keep)
    xa, Pa = fa.state()
    xb, Pb = fb.state()
    assert np.max(np.abs(xa - xb)) < 1e-9
    assert np.max(np.abs(Pa - Pb)) < 1e-9
    assert fa.node == fb.node >= 4
    assert len(ea) == len(eb) == fa.node
    for a, b in zip(ea, eb):
        assert (a.from_node, a.to_node, a.t) == (b.from_node, b.to_node, b.t)
        assert np.allclose(a.translation, b.translation, atol=1e-9, rtol=0)
        assert np.allclose(a.covariance, b.covariance, atol=1e-12, rtol=0)
    assert abs(fa.d_node - fb.d_node) < 1e-9
    # the delayed filter's real-time output lagged, but the replay caught up: the gate and
    # measurement counts are identical as well
    assert np.array_equal(fa.sonar_counts, fb.sonar_counts)
    assert np.array_equal(fa.accel_counts, fb.accel_counts)


def test_result_older_than_history_is_rejected_and_counted(flight):
    fl, vo = flight
    fa, fb = make(fl, history_s=0.3), make(fl, history_s=0.3)
    ev = [e for e in modelsim.merge_events(fl, vo) if not isinstance(e[2], VoMeasurement)]
    ev = [e for e in ev if e[0] <= 3.0]
    modelsim.run_filter(fa, ev)
    modelsim.run_filter(fb, ev)
    first = next(r for r in vo.results)  # the keyframe declaration at the first image, t ~ 0.007 s
    fb.on_vo(first)
    assert fb.counts["vo_too_old"] == 1
    assert fb.node == 0
    xa, Pa = fa.state()
    xb, Pb = fb.state()
    assert np.array_equal(xa, xb) and np.array_equal(Pa, Pb)


def test_out_of_order_and_wrong_node_are_counted(flight):
    fl, vo = flight
    f = make(fl)
    ev = [e for e in modelsim.merge_events(fl, vo) if e[0] <= 2.0]
    modelsim.run_filter(f, ev)
    applied = [e[2] for e in ev if isinstance(e[2], VoMeasurement)]
    last = applied[-1]
    f.on_vo(VoMeasurement(t_img=last.t_img - 0.01, node=f.node, T_CrC=np.eye(4), cov=np.eye(6) * 1e-4))
    assert f.counts["vo_out_of_order"] == 1
    f.on_vo(VoMeasurement(t_img=last.t_img + 0.001, node=f.node + 3, T_CrC=np.eye(4), cov=np.eye(6) * 1e-4))
    assert f.counts["vo_wrong_node"] == 1

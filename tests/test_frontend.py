"""The front end (real VO + relative MEKF) on simulated flights, checked against the simulator's truth."""

import time

import numpy as np
import pytest

from shared.bag import read_bag, read_truth, read_vehicle
from shared.geometry import euler_zyx_from_rot, quat_to_rot, rot_z, se3, se3_inv, yaw_of
from shared.messages import Edge, FilterState, Goal, Keyframe, RgbdFrame, decode, encode
from frontend.frontend import FrontEnd
from tools.sim.simulate import simulate

DUR, W, H = 8.0, 320, 240


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    out = tmp_path_factory.mktemp("fe") / "flight"
    simulate("manual", out, duration_s=DUR, seed=5, width=W, height=H, progress=False)
    return out, read_vehicle(out), read_truth(out), list(read_bag(out))


def run(fe: FrontEnd, messages, pace: bool = False):
    out = []
    t0 = time.monotonic()
    for m in messages:
        if pace:  # real time: the VO thread has as long as it would have in flight
            dt = m.t - (time.monotonic() - t0)
            if dt > 0:
                time.sleep(dt)
        out += fe.handle(m)
    out += fe.finish()
    return ([o for o in out if isinstance(o, FilterState)], [o for o in out if isinstance(o, Edge)],
            [o for o in out if isinstance(o, Keyframe)])


def chain(truth, edges):
    """Node frames from the true start (yaw only) chained with the edges."""
    T0 = se3(quat_to_rot(truth["q_WB_xyzw"][0]), truth["p_W"][0])
    Ts = [se3(rot_z(yaw_of(T0[:3, :3])), T0[:3, 3])]
    for e in edges:
        Ts.append(Ts[-1] @ se3(rot_z(e.yaw), e.translation))
    return Ts


def errors(truth, states, edges):
    Ts = chain(truth, edges)
    pos, vel, rp = [], [], []
    for s in states:
        j = int(np.clip(np.searchsorted(truth["t"], s.t - 1e-9), 0, truth["t"].size - 1))
        T_WB = Ts[s.node] @ se3(quat_to_rot(s.q_NB_xyzw), s.p_NB)
        pos.append(T_WB[:3, 3] - truth["p_W"][j])
        vel.append(np.asarray(s.v_B) - truth["v_B"][j])
        rp.append(euler_zyx_from_rot(quat_to_rot(s.q_NB_xyzw))[:2]
                  - euler_zyx_from_rot(quat_to_rot(truth["q_WB_xyzw"][j]))[:2])
    rms = lambda a: np.sqrt(np.mean(np.square(a), axis=0))  # noqa: E731
    return rms(pos), rms(vel), rms(rp), np.linalg.norm(pos[-1])


def test_inline_front_end_tracks_truth_and_emits_nodes(flight):
    d, veh, truth, msgs = flight
    states, edges, kfs = run(FrontEnd(veh), msgs)
    # one state per IMU sample, and one more from finish() after the last VO results
    assert len(states) == sum(1 for m in msgs if type(m).__name__ == "ImuSample") + 1
    assert states[-1].t == states[-2].t
    # every node has its edge and its keyframe, in order, and both survive the wire
    assert [e.to_node for e in edges] == list(range(1, len(edges) + 1))
    assert [k.node for k in kfs] == [e.to_node for e in edges]
    assert len(edges) >= 5
    for k in kfs[:3]:
        back = decode(encode(k))
        assert back == k and len(back.keypoints) // 3 >= 50 and len(back.color) == W * H * 3
    pos, vel, rp, final = errors(truth, states, edges)
    # far inside the paper's Table I (global 0.548/0.325/0.061 m, velocity 0.086/0.147/0.057 m/s)
    assert final < 0.05 and np.all(pos < 0.05)
    assert np.all(vel < 0.03)
    assert np.all(rp < 0.005)


def test_inline_front_end_is_deterministic(flight):
    d, veh, truth, msgs = flight
    a = run(FrontEnd(veh), msgs[: len(msgs) // 2])
    b = run(FrontEnd(veh), msgs[: len(msgs) // 2])
    assert [encode(e) for e in a[1]] == [encode(e) for e in b[1]]
    assert encode(a[0][-1]) == encode(b[0][-1])


def test_threaded_front_end_in_real_time(flight):
    d, veh, truth, msgs = flight
    fe = FrontEnd(veh, threaded=True)
    states, edges, kfs = run(fe, msgs, pace=True)
    c = fe.all_counts()
    frames = sum(1 for m in msgs if isinstance(m, RgbdFrame))
    assert c.get("filter.vo_accepted", 0) >= 0.7 * frames, c
    assert c.get("vo_keyframe_unknown", 0) == 0 and c.get("filter.vo_wrong_node", 0) == 0, c
    pos, vel, rp, final = errors(truth, states, edges)
    assert final < 0.08


def test_bad_images_are_counted_and_the_run_completes(flight):
    d, veh, truth, msgs = flight
    frames = [i for i, m in enumerate(msgs) if isinstance(m, RgbdFrame)]
    bad = list(msgs)
    f = bad[frames[20]]
    black = RgbdFrame.from_arrays(f.t, np.zeros((H, W, 3), np.uint8), f.depth_m())
    f = bad[frames[40]]
    white = RgbdFrame.from_arrays(f.t, np.full((H, W, 3), 255, np.uint8), f.depth_m())
    f = bad[frames[60]]
    nodepth = RgbdFrame.from_arrays(f.t, f.color_array(), np.full((H, W), np.nan, np.float32))
    bad[frames[20]], bad[frames[40]], bad[frames[60]] = black, white, nodepth
    # a frame out of order: an old image again, later in the stream
    bad.insert(frames[80] + 1, msgs[frames[70]])
    fe = FrontEnd(veh)
    states, edges, kfs = run(fe, bad)
    c = fe.all_counts()
    assert c.get("vo.dark", 0) == 1 and c.get("vo.overexposed", 0) == 1
    assert c.get("vo.missing_depth", 0) == 1 and c.get("vo.out_of_order", 0) == 1
    pos, vel, rp, final = errors(truth, states, edges)
    assert final < 0.06  # the IMU, sonar and accelerometer carried the filter over the gaps


def test_goals_only_in_node_coordinates_and_reexpressed(flight):
    d, veh, truth, msgs = flight
    fe = FrontEnd(veh)
    edges = []
    half = len(msgs) // 2
    for m in msgs[:half]:
        edges += [o for o in fe.handle(m) if isinstance(o, Edge)]
    k = fe.node
    assert k >= 3
    # a goal in global coordinates is refused: the front end never sees the map
    fe.handle(Goal(goal_id=1, frame="global", position=[1.0, 2.0, -1.0]))
    assert 1 not in fe.goals() and fe.counts["goal_not_in_node_frame"] == 1
    # a goal the back end expressed at an older node k-2: re-expressed through the front end's edges
    g_old = np.array([1.0, -0.5, -0.2])
    fe.handle(Goal(goal_id=2, frame="node", node=k - 2, position=g_old.tolist(), yaw=0.3))
    Ts = chain(truth, edges)
    expect = (se3_inv(Ts[k]) @ Ts[k - 2] @ np.r_[g_old, 1.0])[:3]
    p, yaw = fe.goals()[2]
    assert np.allclose(p, expect, atol=1e-9)
    assert abs(yaw - (0.3 - sum(e.yaw for e in edges[k - 2:k]))) < 1e-9
    # and it follows the vehicle's new nodes
    for m in msgs[half:]:
        edges += [o for o in fe.handle(m) if isinstance(o, Edge)]
    Ts = chain(truth, edges)
    m_node = fe.node
    assert m_node > k
    expect = (se3_inv(Ts[m_node]) @ Ts[k - 2] @ np.r_[g_old, 1.0])[:3]
    assert np.allclose(fe.goals()[2][0], expect, atol=1e-9)


def test_vo_prediction_maps_points_as_the_geometry_says_with_estimated_extrinsics():
    """The one VO prediction (frontend.mekf.measurements.vo_predict, also the front end's prior):
    with the extrinsics in the state it must use the state's T_BC, not the vehicle file's. Checked
    on points: a point seen in the current camera must land where the keyframe camera sees it,
    each written out in its own frame with scipy's rotations (independent of shared.geometry)."""
    from scipy.spatial.transform import Rotation

    from frontend.mekf.measurements import vo_predict
    from frontend.mekf.state import make_state

    rng = np.random.default_rng(0)
    R_BC = Rotation.from_euler("ZYX", [1.6, -0.05, 1.5]).as_matrix()  # roughly forward-looking
    p_BC = np.array([0.12, -0.01, 0.04])
    R_NBr = Rotation.from_euler("ZYX", [0.0, -0.04, 0.07]).as_matrix()  # keyframe: roll/pitch only
    R_NB = Rotation.from_euler("ZYX", [0.3, 0.1, -0.05]).as_matrix()
    p_NB = np.array([0.4, -0.2, 0.05])
    x = make_state(p_NB=p_NB, q_NB_xyzw=Rotation.from_matrix(R_NB).as_quat(),
                   q_BC_xyzw=Rotation.from_matrix(R_BC).as_quat(), p_BC=p_BC,
                   q_NBr_xyzw=Rotation.from_matrix(R_NBr).as_quat())
    T_BC_file = se3(np.eye(3), np.zeros(3))  # a wrong mounting, as in a stale vehicle.toml
    T_CrC, T_BC_used = vo_predict(x, T_BC_file)
    assert np.allclose(T_BC_used[:3, :3], R_BC) and np.allclose(T_BC_used[:3, 3], p_BC)
    for X_N in rng.normal(size=(5, 3)) * 2.0:
        X_Cr = R_BC.T @ (R_NBr.T @ X_N - p_BC)  # keyframe body at the node origin
        X_C = R_BC.T @ (R_NB.T @ (X_N - p_NB) - p_BC)
        assert np.allclose(T_CrC[:3, :3] @ X_C + T_CrC[:3, 3], X_Cr, atol=1e-12)

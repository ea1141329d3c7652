"""The front end (real VO + relative MEKF) on simulated flights, checked against the simulator's truth."""

import time

import numpy as np
import pytest

from shared.bag import read_bag, read_truth, read_vehicle
from shared.geometry import euler_zyx_from_rot, quat_to_rot, rot_z, se3, se3_inv, yaw_of
from shared.messages import Edge, FilterState, Goal, Keyframe, RgbdFrame, decode, encode
from frontend.frontend import FrontEnd, predicted_T_CrC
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
    k = fe.mekf.node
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
    m_node = fe.mekf.node
    assert m_node > k
    expect = (se3_inv(Ts[m_node]) @ Ts[k - 2] @ np.r_[g_old, 1.0])[:3]
    assert np.allclose(fe.goals()[2][0], expect, atol=1e-9)


def test_predicted_T_CrC_matches_composition():
    rng = np.random.default_rng(0)
    from shared.geometry import quat_from_rot, so3_exp

    T_BC = se3(so3_exp(rng.normal(size=3)), rng.normal(size=3))
    R_NB = so3_exp(rng.normal(size=3))
    p = rng.normal(size=3)
    R_NBr = so3_exp([0.05, -0.03, 0.0])
    T = predicted_T_CrC(p, quat_from_rot(R_NB), R_NBr, T_BC)
    # camera at keyframe: T_NCr = (R_NBr, 0) T_BC; current: T_NC = T_NB T_BC; T_CrC = T_NCr^-1 T_NC
    T_NCr = se3(R_NBr, np.zeros(3)) @ T_BC
    assert np.allclose(T_NCr @ T, se3(R_NB, p) @ T_BC, atol=1e-12)

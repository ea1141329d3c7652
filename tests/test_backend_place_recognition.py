"""Place recognition on rendered keyframes of a two-lap flight in the simulator's room.

Truth: the simulator's keyframe poses. The vocabulary (backend/data/orb_vocab.npz) was trained on
other worlds (tools/train_vocabulary.py), so this room is unseen. The keyframes carry roll and
pitch with the error the place recogniser assumes of the filter (``ROLL_PITCH_SIGMA``). The
covariance itself is tested over many more pairs in tests/test_loop_closure_covariance.py.
"""

import numpy as np
import pytest
from scipy.stats import chi2

from backend import place_recognition as PR
from backend.service import BackEnd
from tools.synthetic.graph import dead_reckon
from shared.pose4 import relative as relative4, wrap
from shared.geometry import pose_from_quat, rot_from_euler_zyx, se3
from shared.messages import Edge, Keyframe, RgbdFrame
from tools.sim.render import Renderer
from tools.sim.world import build_world
from tools.train_vocabulary import camera_small


@pytest.fixture(scope="module")
def flight():
    cam = camera_small()
    T_BC = pose_from_quat(cam.p_BC, cam.q_BC_xyzw)
    r = Renderer(build_world("room", seed=0), cam)
    rng = np.random.default_rng(0)
    rng_rp = np.random.default_rng(1)  # the filter's roll/pitch error at each keyframe
    n = 60
    kfs, truth = [], []
    for k, a in enumerate(np.linspace(0, 4 * np.pi, n, endpoint=False)):
        p = np.array([1.9 * np.cos(a), -0.5 + 1.9 * np.sin(a), -1.4 + 0.05 * rng.normal()])
        yaw = a + np.pi / 2 + 0.05 * rng.normal()
        roll, pitch = 0.03 * rng.normal(), 0.03 * rng.normal()
        rgb, d = r.render_sensor(se3(rot_from_euler_zyx(roll, pitch, yaw), p) @ T_BC, rng)
        f = RgbdFrame.from_arrays(0.0, rgb, d)
        roll_est, pitch_est = np.array([roll, pitch]) + PR.ROLL_PITCH_SIGMA * rng_rp.normal(size=2)
        kfs.append(Keyframe(node=k, t=float(k), roll=roll_est, pitch=pitch_est, fx=cam.fx, fy=cam.fy, cx=cam.cx,
                            cy=cam.cy,
                            width=cam.width, height=cam.height, T_BC=T_BC.ravel().tolist(), color=f.color, depth=f.depth))
        truth.append([*p, yaw])
    rec = PR.PlaceRecognizer(min_gap=15)
    lcs = []
    for kf in kfs:
        lcs += rec.add(kf)
    return kfs, np.array(truth), lcs, rec


def test_vocabulary_ships_and_loads():
    v = PR.Vocabulary.load()
    assert v.words.shape == (256, 32) and np.all(np.isfinite(v.idf))
    b = v.bow(v.words[:10])
    assert b.shape == (256,) and np.isclose(np.linalg.norm(b), 1.0)


def test_loop_closures_are_true_revisits_with_accurate_poses(flight):
    kfs, truth, lcs, _ = flight
    assert len(lcs) >= 20
    errs = []
    nees = []
    for lc in lcs:
        tr = relative4(truth[lc.from_node], truth[lc.to_node])
        e = np.array([*lc.translation, lc.yaw]) - tr
        e[3] = wrap(e[3])
        errs.append([np.linalg.norm(e[:3]), abs(np.degrees(e[3]))])
        nees.append(e @ np.linalg.solve(lc.matrix(), e))
        assert lc.to_node - lc.from_node >= 15
    errs = np.array(errs)
    assert np.median(errs[:, 0]) < 0.02 and errs[:, 0].max() < 0.15, errs[:, 0]
    assert errs[:, 1].max() < 1.0
    # Covariance honesty: every NEES below the chi-square bound at 1% false alarm for the whole
    # set (Bonferroni), and the mean inside the 99.9% interval of an honest mean of that many
    # (4 dof each): a covariance off by a factor 2 either way fails it.
    n = len(nees)
    assert max(nees) < chi2.ppf(1 - 0.01 / n, 4), sorted(nees)
    lo, hi = chi2.ppf([0.0005, 0.9995], 4 * n) / n
    assert lo < np.mean(nees) < hi, (np.mean(nees), lo, hi)


def test_wrong_pair_fails_geometric_verification(flight):
    kfs, truth, _, rec = flight
    # Node 0 and node 15 look at opposite sides of the room.
    assert np.linalg.norm(truth[0, :2] - truth[15, :2]) > 3.0
    assert PR.verify_pair(kfs[0], rec.feats[0], kfs[15], rec.feats[15]) is None


@pytest.mark.slow
def test_loop_closures_from_images_correct_the_map(flight):
    kfs, truth, lcs, _ = flight
    rel = np.array([relative4(truth[0], t) for t in truth])
    rng = np.random.default_rng(1)
    C = np.diag([0.03**2, 0.03**2, 0.01**2, np.radians(2.0) ** 2])
    L = np.linalg.cholesky(C)
    edges = []
    for j in range(len(rel) - 1):
        z = relative4(rel[j], rel[j + 1]) + L @ rng.normal(size=4)
        edges.append(Edge(from_node=j, to_node=j + 1, t=float(j), translation=z[:3].tolist(), yaw=float(z[3]),
                          covariance=C.ravel().tolist()))
    # The back end runs place recognition itself on the keyframes it receives.
    be = BackEnd(place_recognizer=PR.PlaceRecognizer(min_gap=15))
    be.handle(kfs[0])
    for e, kf in zip(edges, kfs[1:]):
        be.handle(e)
        be.handle(kf)
    assert len(be.loops.candidates) >= 0.8 * len(lcs)
    P = be.poses()
    est = np.array([P[n] for n in range(len(rel))])
    dr = dead_reckon(edges)
    rms = np.sqrt(np.mean(np.sum((est[:, :3] - rel[:, :3]) ** 2, axis=1)))
    rms_dr = np.sqrt(np.mean(np.sum((dr[:, :3] - rel[:, :3]) ** 2, axis=1)))
    assert len(be.in_graph) >= 0.8 * len(be.loops.candidates)
    assert rms < 0.5 * rms_dr and rms < 0.1, (rms, rms_dr)

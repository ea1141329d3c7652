"""Optional simulator realism (``[realism]`` in a scenario): camera time offset, wrong declared
extrinsics, auto-exposure gain. Short flights (3-5 s at 160 x 120).

References independent of the code under test: the bag read back with ``shared.bag.read_bag``
against the exact sensor grid (``sample_times``); the world's ray caster from a camera pose built
here with scipy's rotations; a second flight with the gain off (same seed) for the gain's size;
byte comparison of two runs for the default.
"""

from __future__ import annotations

import math
import tomllib

import msgspec
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from shared.bag import read_bag, read_vehicle
from shared.config import ConfigError
from shared.messages import ImuSample, RgbdFrame
from tools.sim.scenarios import Realism, effective_vehicle, fly, load_scenario
from tools.sim.sensors import sample_times
from tools.sim.simulate import prepare, simulate
from tools.sim.world import build_world

W, H = 160, 120
SEED = 7
OFFSET = 0.01
ROT_DEG, POS_M = [3.0, 0.0, 0.0], [0.0, 0.0, 0.05]  # large enough to see in the depth images
GAIN_STD, GAIN_TAU = 0.15, 0.5
OLD_FILES = {"metadata.yaml", "truth.csv", "vehicle.toml", "scenario.toml", "mocap.tum"}


def _scenario(name: str, **realism):
    sc = load_scenario(name)
    return msgspec.structs.replace(sc, realism=Realism(**realism))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("realism")
    kw = dict(seed=SEED, width=W, height=H, progress=False)
    out = {
        "off_a": simulate("hover", root / "off_a" / "f", duration_s=3.0, **kw),
        "off_b": simulate("hover", root / "off_b" / "f", duration_s=3.0, **kw),
        # all knobs on, and the same flight with the gain off (same seed, same extrinsics)
        "hard": simulate(_scenario("manual", camera_time_offset_s=OFFSET, extrinsic_rot_error_deg=ROT_DEG,
                                   extrinsic_pos_error_m=POS_M, gain_std=GAIN_STD, gain_tau_s=GAIN_TAU),
                         root / "hard" / "f", duration_s=5.0, **kw),
        "nogain": simulate(_scenario("manual", camera_time_offset_s=OFFSET, extrinsic_rot_error_deg=ROT_DEG,
                                     extrinsic_pos_error_m=POS_M),
                           root / "nogain" / "f", duration_s=5.0, **kw),
    }
    return out


def _frames(result) -> list[RgbdFrame]:
    return [m for m in read_bag(result.out_dir, order="stamp") if isinstance(m, RgbdFrame)]


def _rgb(f: RgbdFrame) -> np.ndarray:
    return np.frombuffer(f.color, np.uint8).reshape(f.height, f.width, 3)


def _depth_m(f: RgbdFrame) -> np.ndarray:
    d = np.frombuffer(f.depth, "<u2").reshape(f.height, f.width).astype(float) / 1000.0
    return np.where(d > 0, d, np.nan)


# --------------------------------------------------------------------------------------------
def test_defaults_off_and_byte_identical(runs):
    r = Realism()
    assert r.camera_time_offset_s == 0.0 and r.gain_std == 0.0 and r.gain_tau_s == 0.0
    assert r.extrinsic_rot_error_deg == [0.0] * 3 and r.extrinsic_pos_error_m == [0.0] * 3
    assert not r.enabled and Realism(gain_std=0.1, gain_tau_s=1.0).enabled
    for name in ("hover", "manual", "waypoints", "loop"):
        assert load_scenario(name).realism == r
    a, b = runs["off_a"].out_dir, runs["off_b"].out_dir
    names = {p.name for p in a.iterdir()}
    assert names == OLD_FILES | {"f.mcap"}  # no calibration_truth.toml when realism is off
    for n in names:
        assert (a / n).read_bytes() == (b / n).read_bytes(), n
    assert b"realism" not in (a / "scenario.toml").read_bytes()


def test_scenario_toml_reproduces_realism(runs, tmp_path):
    sc = load_scenario(runs["hard"].out_dir / "scenario.toml")
    assert sc.realism.camera_time_offset_s == OFFSET and sc.realism.gain_tau_s == GAIN_TAU
    assert sc.realism.extrinsic_rot_error_deg == ROT_DEG
    hard = load_scenario("manual-hard")
    assert hard.duration_s == 80.0 and hard.realism.camera_time_offset_s == 0.01
    assert hard.realism.gain_std == 0.15 and hard.realism.gain_tau_s == 2.0
    assert 0.5 < np.linalg.norm(hard.realism.extrinsic_rot_error_deg) < 1.5
    assert 0.005 < np.linalg.norm(hard.realism.extrinsic_pos_error_m) < 0.015
    # the trajectory is the manual flight's
    assert msgspec.structs.replace(hard, name="manual", description="", realism=Realism()) == \
        msgspec.structs.replace(load_scenario("manual"), description="")


def test_bad_realism_is_a_clear_error(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('kind = "hover"\n[realism]\ngain_std = 0.1\n')
    with pytest.raises(ConfigError, match=r"bad\.toml.*gain_tau_s"):
        load_scenario(p)
    p.write_text('kind = "hover"\n[realism]\ncamera_time_ofset_s = 0.1\n')
    with pytest.raises(ConfigError, match=r"bad\.toml.*camera_time_ofset_s"):
        load_scenario(p)


def test_camera_stamps_shifted_by_offset(runs):
    res = runs["hard"]
    v = read_vehicle(res.out_dir)
    t_true = sample_times(v.camera.rate_hz, 5.0)
    msgs = list(read_bag(res.out_dir, order="stamp"))
    frames = [m for m in msgs if isinstance(m, RgbdFrame)]
    assert len(frames) == len(t_true)
    np.testing.assert_allclose([f.t for f in frames], t_true + OFFSET, rtol=0, atol=2e-9)
    # the IMU (the reference clock) is untouched
    imu_t = np.array([m.t for m in msgs if isinstance(m, ImuSample)])
    np.testing.assert_allclose(imu_t, sample_times(v.imu.rate_hz, 5.0), rtol=0, atol=2e-9)


def test_negative_offset_drops_frames_before_zero(tmp_path):
    sc = _scenario("hover", camera_time_offset_s=-0.1)
    res = simulate(sc, tmp_path / "neg", duration_s=1.0, seed=SEED, width=W, height=H, progress=False)
    t_true = sample_times(15.0, 1.0)
    keep = t_true[t_true >= 0.1]
    frames = _frames(res)
    np.testing.assert_allclose([f.t for f in frames], keep - 0.1, rtol=0, atol=2e-9)


def _T_BC_true_scipy(vehicle) -> np.ndarray:
    """T_BC_declared @ se3(Exp(rot), pos), built with scipy (independent of the simulator)."""
    c = vehicle.camera
    R_decl = Rotation.from_quat(c.q_BC_xyzw)
    R_err = Rotation.from_rotvec(ROT_DEG, degrees=True)
    T = np.eye(4)
    T[:3, :3] = (R_decl * R_err).as_matrix()
    T[:3, 3] = np.asarray(c.p_BC) + R_decl.apply(POS_M)
    return T


def test_calibration_truth_written_and_parses(runs):
    d = runs["hard"].out_dir
    cal = tomllib.loads((d / "calibration_truth.toml").read_text())
    v = read_vehicle(d)
    T = _T_BC_true_scipy(v)
    np.testing.assert_allclose(cal["camera"]["p_BC"], T[:3, 3], atol=1e-12)
    q = np.array(cal["camera"]["q_BC_xyzw"])
    q_ref = Rotation.from_matrix(T[:3, :3]).as_quat()
    assert abs(abs(float(q @ q_ref)) - 1.0) < 1e-12
    assert cal["camera"]["time_offset_s"] == OFFSET
    # vehicle.toml keeps declaring the nominal mounting (the "user's calibration")
    nominal = load_scenario("manual")
    _, v_nominal = prepare(nominal, width=W, height=H)
    assert v.camera.p_BC == v_nominal.camera.p_BC == cal["declared"]["p_BC"]
    assert v.camera.q_BC_xyzw == v_nominal.camera.q_BC_xyzw == cal["declared"]["q_BC_xyzw"]
    # true vs declared: 3 deg and 5 cm apart
    ang = Rotation.from_quat(q) * Rotation.from_quat(v.camera.q_BC_xyzw).inv()
    assert math.degrees(ang.magnitude()) == pytest.approx(3.0, abs=1e-9)
    assert np.linalg.norm(np.subtract(cal["camera"]["p_BC"], v.camera.p_BC)) == pytest.approx(0.05, abs=1e-12)


def test_rendering_uses_true_extrinsics(runs):
    res = runs["nogain"]
    d = res.out_dir
    v = read_vehicle(d)
    sc = load_scenario(d / "scenario.toml")
    traj = fly(sc, effective_vehicle(sc), seed=sc.seed)
    world = build_world(sc.layout, seed=0)
    frames = _frames(res)
    t_true = sample_times(v.camera.rate_hz, 5.0)
    poses = traj.sample(t_true)
    c = v.camera
    uu, vv = np.meshgrid(np.arange(4, W, 8), np.arange(4, H, 8))
    uu, vv = uu.ravel(), vv.ravel()
    d_C = np.stack([(uu - c.cx) / c.fx, (vv - c.cy) / c.fy, np.ones(uu.size)], axis=1)  # z = 1: t = z-depth
    T_true, T_decl = _T_BC_true_scipy(v), c.T_BC
    err_true, err_decl = [], []
    for k in range(0, len(frames), 5):
        z = _depth_m(frames[k])[vv, uu]
        T_WB = poses.pose(k)
        pred = {}
        for key, T_BC in (("true", T_true), ("decl", T_decl)):
            T_WC = T_WB @ T_BC
            t, _, _ = world.raycast(np.repeat(T_WC[None, :3, 3], len(d_C), 0), d_C @ T_WC[:3, :3].T)
            pred[key] = t
        ok = np.isfinite(z) & np.isfinite(pred["true"]) & np.isfinite(pred["decl"])
        err_true.append(np.abs(z - pred["true"])[ok])
        err_decl.append(np.abs(z - pred["decl"])[ok])
    err_true, err_decl = np.concatenate(err_true), np.concatenate(err_decl)
    assert err_true.size > 500
    assert np.median(err_true) < 0.01, np.median(err_true)  # depth noise at 1-4 m: 1-2 cm sigma
    assert np.median(err_decl) > 0.04, np.median(err_decl)  # 5 cm along the axis + 3 deg of pitch


def test_gain_varies_like_configured(runs):
    fg, f0 = _frames(runs["hard"]), _frames(runs["nogain"])
    assert len(fg) == len(f0) == 76
    log_ratio = []
    for a, b in zip(fg, f0):
        # depth and the pixel noise come first: the gain's draws do not disturb them
        assert a.depth == b.depth
        ra, rb = _rgb(a).astype(float), _rgb(b).astype(float)
        use = (rb > 20) & (rb < 200) & (ra < 255)  # away from clipping and rounding
        log_ratio.append(math.log(ra[use].mean() / rb[use].mean()))
    x = np.array(log_ratio)
    s = float(np.std(x))
    assert GAIN_STD / 2 < s < GAIN_STD * 2, s
    # first-order Gauss-Markov: lag-one correlation exp(-dt / tau) = 0.875 at 15 Hz, tau = 0.5 s
    xc = x - x.mean()
    rho = float(xc[1:] @ xc[:-1] / (xc @ xc))
    assert rho > 0.6, rho
    # a frame's own image mean (no second run): same size of variation
    means = np.array([_rgb(a).mean() for a in fg])
    means0 = np.array([_rgb(b).mean() for b in f0])
    assert np.std(np.log(means0)) < 0.05
    assert GAIN_STD / 2 < np.std(np.log(means)) < GAIN_STD * 2


def test_kinect_recording_carries_the_fixed_depth_pattern(tmp_path):
    """A ``kinect`` recording writes the fixed depth pattern's parameters into vehicle.toml (what the
    renderer used), and its depth images carry the pattern: on a hovering camera (1 s, 160 x 120) the
    per-pixel mean over frames of the inverse depth, minus a 12 px plane fit (what the pattern is
    measured against), regressed on the renderer's pattern map has a slope between 0.7 and 1.05 (1
    less what the plane fits absorb; the quantisation's own frame-to-frame repeatable error at a
    static camera is uncorrelated with the pattern), and the same flight with the pattern off a slope
    within +-0.15. A vehicle.toml without the keys means no pattern."""
    from tools.kinect_profile import plane_residual_map
    from tools.sim.render import CAMERA_PROFILES, depth_pattern

    corr = {}
    for name, extra in (("on", {}), ("off", {"camera.depth_pattern_inv_m": 0.0})):
        sc = msgspec.structs.replace(load_scenario("hover"), camera_profile="kinect", takeoff=False,
                                     vehicle_overrides=extra)
        res = simulate(sc, tmp_path / name / "f", duration_s=1.0, seed=SEED, width=W, height=H, progress=False)
        cam = read_vehicle(res.out_dir).camera
        if name == "on":
            assert cam.depth_pattern_inv_m == CAMERA_PROFILES["kinect"]["depth_pattern_inv_m"] > 0
            assert cam.depth_pattern_px == CAMERA_PROFILES["kinect"]["depth_pattern_px"]
            pat = depth_pattern(cam)
        frames = _frames(res)[-12:]  # hovering: the camera hardly moves
        K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
        maps = [plane_residual_map(np.nan_to_num(_depth_m(f), nan=0.0), K, P=12, max_rms=1e-2) for f in frames]
        stack = np.array(maps)
        ok = np.isfinite(stack).sum(0) >= 6
        m = np.nanmean(stack[:, ok], 0)
        x = pat[ok] - pat[ok].mean()
        assert ok.mean() > 0.3
        corr[name] = float(np.sum(x * (m - m.mean())) / np.sum(x * x))
    assert 0.7 < corr["on"] < 1.05 and abs(corr["off"]) < 0.15, corr
    from shared.config import CameraConfig

    assert CameraConfig().depth_pattern_inv_m == 0.0 and not depth_pattern(CameraConfig()).any()


def test_sim_vs_real_per_frame_numbers():
    """``tools.bench.sim_vs_real.per_frame`` / ``binned`` on a synthetic truth turning at a constant
    30 deg/s about the optical axis while moving 0.1 m/s: the true rate, the rotation and translation
    from the keyframe (closed form), and each estimate's error (a known perturbation Exp(d) of the
    true T_KC) come back; a frame without an estimate counts as a failure in its bin."""
    from shared.geometry import se3, se3_exp, se3_inv
    from tools.bench.sim_vs_real import binned, per_frame
    from tools.vo import FrameRecord

    w = math.radians(30.0)
    tt = np.arange(0.0, 3.0, 0.01)
    T = np.array([se3(Rotation.from_rotvec([0, 0, w * t]).as_matrix(), [0.1 * t, 0, 0]) for t in tt])
    truth = (tt, T)
    d = np.array([0.01, 0.0, 0.0, 0.0, 0.005, 0.0])  # [omega rad, v m]
    recs, t_k = [], 0.5
    for k, t in enumerate(np.arange(0.5, 2.5, 1 / 15)):
        T_C = se3(Rotation.from_rotvec([0, 0, w * t]).as_matrix(), [0.1 * t, 0, 0])
        T_K = se3(Rotation.from_rotvec([0, 0, w * t_k]).as_matrix(), [0.1 * t_k, 0, 0])
        if k == 0:
            recs.append(FrameRecord(t=t, keyframe_t=None, T_KC=None, cov=None, status="first", T_WC=T_C,
                                    new_keyframe=True))
        elif k == 5:
            recs.append(FrameRecord(t=t, keyframe_t=None, T_KC=None, cov=None, status="few_inliers", T_WC=T_C))
        else:
            recs.append(FrameRecord(t=t, keyframe_t=t_k, T_KC=se3_inv(T_K) @ T_C @ se3_exp(d), cov=None,
                                    status="ok", T_WC=T_C, info={"n_klt": 100}))
    pf = per_frame(recs, truth)
    inner = slice(1, -1)
    assert np.allclose(pf["rate_dps"][inner], 30.0, rtol=1e-6)
    t = pf["t"]
    assert np.allclose(pf["rot_kf_deg"][1:], 30.0 * (t[1:] - t_k), atol=1e-6)
    assert np.allclose(pf["trans_kf_m"][1:], 0.1 * (t[1:] - t_k), atol=1e-9)
    ok = pf["status"] == "ok"
    assert np.allclose(pf["err_r_deg"][ok], math.degrees(0.01)) and np.allclose(pf["err_t_m"][ok], 0.005)
    assert np.all(np.isnan(pf["err_t_m"][~ok]))
    b = binned(pf)["rate_dps"]
    row = [r for r in b if r["lo"] <= 30 < r["hi"]][0]
    assert row["n"] == len(recs) - 1 and row["fail"] == 1 and row["n_est"] == len(recs) - 2
    assert row["err_t_mm"] == pytest.approx(5.0) and row["klt"] == 100

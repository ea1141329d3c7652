"""The keyframe VO on real Kinect frames (tests/data/tum_fr1_rpy_mini) and ``relnav vo``.

The real-data checks compare with the fixture's motion-capture ground truth; the accuracy bound
comes from the VO's own covariance (the mean NEES of the estimates must lie in the chi-square
interval for their number), so an error twice as large (NEES x4) or a covariance twice as wide
fails. The parts the real-data profile switched on (distortion, depth-time compensation,
rolling-shutter correction, two-component noise estimation, per-image floor) each have a check
against an independent construction: OpenCV's projection, a synthetic plane, a synthetic
rolling-shutter camera, data drawn from the noise model, the first-order error formula.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.stats import chi2

from shared.config import CameraConfig
from shared.geometry import se3_adjoint, se3_exp, se3_inv, so3_exp
from shared.tum_rgbd import camera_for_folder
from frontend.vo.camera import CameraModel
from frontend.vo.keyframe import sample_depth_moved
from frontend.vo.odometry import KeyframeVO
from frontend.vo.refine import _fit_two_factors, _Problem
from frontend.vo_config import VoConfig, kinect_profile
from tools import vo as V

cv2.setNumThreads(1)
FIXTURE = Path(__file__).parent / "data" / "tum_fr1_rpy_mini"
FR1 = camera_for_folder("/x/fr1")[0]


# ----------------------------------------------------------------------------------------------
# the pieces, against independent constructions
# ----------------------------------------------------------------------------------------------
def test_distortion_matches_opencv_and_inverts():
    cam = CameraModel(FR1)
    rng = np.random.default_rng(1)
    P = np.column_stack([rng.uniform(-1.2, 1.2, 200), rng.uniform(-0.9, 0.9, 200), rng.uniform(1.0, 4.0, 200)])
    ideal, raw = cam.project(P)
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), FR1.K, FR1.D)
    assert np.abs(raw - ref.reshape(-1, 2)).max() < 1e-9
    inside = (raw[:, 0] > 0) & (raw[:, 0] < 640) & (raw[:, 1] > 0) & (raw[:, 1] < 480)
    assert np.abs(cam.undistort(raw[inside]) - ideal[inside]).max() < 1e-6
    assert np.abs(ideal - raw).max() > 5.0  # the fr1 lens bends the corners by several pixels
    plain = CameraModel(CameraConfig())
    assert not plain.distorted and plain.undistort(raw) is not None and np.array_equal(plain.undistort(raw), raw)


def _plane_depth(cam: CameraModel, T_WX: np.ndarray, n_W, d: float, shape=(480, 640)) -> np.ndarray:
    """z-depth image (m) of the plane n . x = d seen by a camera at T_WX (raw pixel grid)."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w].astype(float)
    uv = cam.undistort(np.column_stack([u.ravel(), v.ravel()]))
    ray_W = cam.ray(uv) @ T_WX[:3, :3].T
    s = (d - n_W @ T_WX[:3, 3]) / (ray_W @ n_W)  # ray = z * (x/z, y/z, 1): s is the z-depth
    return s.reshape(h, w).astype(np.float32)


def test_depth_time_compensation_recovers_the_colour_instant_depth():
    """A slanted plane; the depth image is taken 18 ms after the colour image while the camera
    turns at 100 deg/s and moves: the depth read where the point was at the depth instant equals
    the true depth at the colour instant; the plain lookup is off by centimetres."""
    cam = CameraModel(FR1)
    cfg = VoConfig(depth_edge_rel=0.2)
    n_W = np.array([0.0, -0.5, -1.0]) / np.linalg.norm([0.0, -0.5, -1.0])
    d = -2.0 / np.linalg.norm([0.0, -0.5, -1.0])  # passes through (0, 0, 2)
    twist = np.array([np.radians(60), np.radians(-80), np.radians(20), 0.1, -0.05, 0.08])
    T_CD = se3_exp(twist * 0.018)
    depth = _plane_depth(cam, T_CD, n_W, d)  # taken at the depth instant
    rng = np.random.default_rng(2)
    uv_raw = np.column_stack([rng.uniform(60, 580, 300), rng.uniform(60, 420, 300)])
    uv_i = cam.undistort(uv_raw)
    z_true = d / (cam.ray(uv_i) @ n_W)  # the plane along each colour ray at the colour instant
    z_comp, _ = sample_depth_moved(depth, uv_raw, uv_i, cam, cfg, T_CD)
    z_plain, _ = sample_depth_moved(depth, uv_raw, uv_i, cam, cfg, None)
    ok = np.isfinite(z_comp)
    assert ok.mean() > 0.9
    assert np.abs(z_comp[ok] - z_true[ok]).max() < 2e-3  # bilinear interpolation of a smooth plane
    assert np.nanmedian(np.abs(z_plain - z_true)) > 0.02


def test_rolling_shutter_correction_gives_the_reference_instant_rays():
    """Points seen by a rolling-shutter camera (row v read (v/H - 1/2) tau after the middle row)
    turning at 120 deg/s: the corrected ideal pixels are the middle-row camera's projections."""
    cfg = VoConfig(rolling_shutter_s=0.015)
    vo = KeyframeVO(FR1, cfg)
    cam = vo.cam
    omega = np.radians([70.0, -90.0, 30.0])
    vo._twist = np.r_[omega, 0.0, 0.0, 0.0]
    rng = np.random.default_rng(3)
    P = np.column_stack([rng.uniform(-1, 1, 300), rng.uniform(-0.7, 0.7, 300), rng.uniform(1.5, 3.0, 300)])
    uv_ref, _ = cam.project(P)
    raw = np.zeros_like(uv_ref)
    for i, p in enumerate(P):  # the row depends on the pose and the pose on the row: fixed point
        v = cam.project(p[None])[1][0, 1]
        for _ in range(10):
            s = (v / 480 - 0.5) * 0.015
            R = so3_exp(omega * s)  # camera at the row's instant, in the reference camera
            raw[i] = cam.project((R.T @ p)[None])[1][0]
            v = raw[i, 1]
    corrected = vo._ideal(raw)
    plain = cam.undistort(raw)
    assert np.abs(corrected - uv_ref).max() < 0.02
    assert np.abs(plain - uv_ref).max() > 2.0


def test_two_variance_components_are_recovered():
    """Residuals drawn from k^2 A + d^2 D with k = 2.5, d = 3 (and a fixed part B): the
    estimated factors are within 10 %; with the depth factor fixed at 1 the pixel factor would
    absorb the depth misfit."""
    rng = np.random.default_rng(4)
    n = 400
    K = FR1.K
    P = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-0.7, 0.7, n), rng.uniform(1, 3, n)])
    sz = 0.002 * P[:, 2] ** 2
    Sd = np.zeros((n, 3, 3))
    Sd[:, 2, 2] = sz ** 2
    prob = _Problem(P, Sd, np.zeros((n, 2)), np.full(n, 0.25), K, P[:, 2], sz, Sd)
    _, J, GR = prob.residuals(np.eye(4))
    A, B, D = prob.parts3(GR)
    C = 2.5 ** 2 * A + B + 3.0 ** 2 * D
    r = np.einsum("nij,nj->ni", np.linalg.cholesky(C), rng.normal(size=(n, 3)))
    k2, d2 = _fit_two_factors(prob, r, J, A, B, D, np.ones(n, bool))
    assert np.sqrt(k2) == pytest.approx(2.5, rel=0.1) and np.sqrt(d2) == pytest.approx(3.0, rel=0.1)


def test_image_floor_is_the_first_order_error_of_two_noisy_cameras():
    """T_KC from two camera poses each perturbed by N(0, F): Monte Carlo covariance of
    Log(T_true^-1 T_noisy) matches F + Ad(T^-1) F Ad(T^-1)^T."""
    cfg = VoConfig(image_sigma_rot=0.01, image_sigma_trans=0.02)
    vo = KeyframeVO(FR1, cfg)
    T = se3_exp(np.array([0.1, -0.2, 0.05, 0.3, 0.1, -0.2]))
    got = vo._add_image_floor(T, np.zeros((6, 6)))
    rng = np.random.default_rng(5)
    sig = np.array([0.01] * 3 + [0.02] * 3)
    from shared.geometry import se3_log

    E = np.array([se3_log(se3_inv(T) @ (se3_exp(sig * rng.normal(size=6)) @ T @ se3_exp(sig * rng.normal(size=6))))
                  for _ in range(4000)])
    # K perturbed on the left = its own right perturbation in the world: T_WK Exp(a) -> T_KC' = Exp(-a) T
    mc = np.cov(E.T)
    F = np.diag(sig ** 2)
    Ad = se3_adjoint(se3_inv(T))
    assert np.allclose(got, F + Ad @ F @ Ad.T)
    assert np.abs(mc - got).max() < 0.12 * np.abs(got).max()


# ----------------------------------------------------------------------------------------------
# real frames against the ground truth
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fixture_run():
    rec = V.open_recording(FIXTURE)
    frames = list(rec.frames())
    recs = V.run_relnav(frames, rec.camera, kinect_profile())
    return rec, frames, recs


def test_vo_accuracy_on_real_frames_within_its_own_covariance(fixture_run):
    rec, _, recs = fixture_run
    assert recs[0].status == "first" and all(r.status == "ok" for r in recs[1:])
    fe = V.frame_errors(recs, V.shift_truth(rec.truth, V.FR1_RPY_TRUTH_OFFSET_S))
    n = fe["nees"].size
    assert n == 15
    lo, hi = chi2.ppf([0.005, 0.995], 6 * n) / n  # 99% interval of the mean of n 6-dof NEES
    assert lo < float(np.mean(fe["nees"])) < hi, (np.mean(fe["nees"]), lo, hi)
    # and the errors are those of a working VO: under 1.5 deg and 3 cm per estimate
    assert np.degrees(np.linalg.norm(fe["e"][:, :3], axis=1)).max() < 1.5
    assert np.linalg.norm(fe["e"][:, 3:], axis=1).max() < 0.03


def test_real_frames_need_the_kinect_profile(fixture_run):
    """With the simulator's defaults on the same frames the covariance is far too small for real
    data: the mean NEES is many times the bound the Kinect profile meets."""
    rec, frames, _ = fixture_run
    recs = V.run_relnav(frames, rec.camera, VoConfig())
    fe = V.frame_errors(recs, V.shift_truth(rec.truth, V.FR1_RPY_TRUTH_OFFSET_S))
    hi = chi2.ppf(0.995, 6 * fe["nees"].size) / fe["nees"].size
    assert np.mean(fe["nees"]) > 5 * hi


# ----------------------------------------------------------------------------------------------
# relnav vo end to end
# ----------------------------------------------------------------------------------------------
def _args(inp, out, **kw):
    a = dict(input=str(inp), out=str(out), compare=None, config=None, prior="none", truth_offset=0.0,
             max_frames=None)
    a.update(kw)
    return argparse.Namespace(**a)


def _read_vo_csv(path: Path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def test_relnav_vo_end_to_end_on_the_fixture(tmp_path, capsys):
    out = tmp_path / "out"
    assert V.main(_args(FIXTURE, out, compare="open3d", truth_offset=V.FR1_RPY_TRUTH_OFFSET_S)) == 0
    text = capsys.readouterr().out
    assert "| relnav |" in text and "| open3d Intensity |" in text and "| open3d Hybrid |" in text
    for name in ("trajectory.tum", "vo.csv", "metrics.json", "report.md"):
        assert (out / name).is_file()
    header, rows = _read_vo_csv(out / "vo.csv")
    assert header == (["t", "keyframe_t", "x", "y", "z", "qx", "qy", "qz", "qw"]
                      + [f"c{i}{j}" for i in range(6) for j in range(6)] + ["status"])
    assert len(rows) == 16 and all(len(r) == 46 for r in rows)
    assert rows[0][-1] == "first" and all(v == "" for v in rows[0][1:-1])
    kf_times = {float(rows[0][0])}
    for r in rows[1:]:
        assert r[-1] == "ok"
        assert float(r[1]) in kf_times  # the keyframe is an earlier frame of this run
        q = np.array(r[5:9], float)
        assert abs(np.linalg.norm(q) - 1) < 1e-6
        C = np.array(r[9:45], float).reshape(6, 6)
        assert np.allclose(C, C.T) and np.linalg.eigvalsh(C).min() > 0
        kf_times.add(float(r[0]))
    tum = np.loadtxt(out / "trajectory.tum")
    assert tum.shape == (16, 8) and np.allclose(tum[0, 1:], [0, 0, 0, 0, 0, 0, 1])
    assert np.allclose(tum[:, 0], [float(r[0]) for r in rows])
    # the trajectory is the chain of the vo.csv rows through their keyframes
    from shared.geometry import pose_from_quat, quat_to_rot

    T_W = {float(rows[0][0]): np.eye(4)}
    for r, tr in zip(rows[1:], tum[1:]):
        T = T_W[float(r[1])] @ pose_from_quat(np.array(r[2:5], float), np.array(r[5:9], float))
        T_W[float(r[0])] = T
        assert np.allclose(T[:3, 3], tr[1:4], atol=1e-6) and np.allclose(T[:3, :3], quat_to_rot(tr[4:8]), atol=1e-6)
    m = json.loads((out / "metrics.json").read_text())["methods"]
    assert set(m) == {"relnav", "open3d Intensity", "open3d Hybrid"}
    best_o3d = min(m["open3d Intensity"]["rpe_rot_deg_s"], m["open3d Hybrid"]["rpe_rot_deg_s"])
    assert m["relnav"]["rpe_rot_deg_s"] < best_o3d
    best_o3d_t = min(m["open3d Intensity"]["rpe_trans_m_s"], m["open3d Hybrid"]["rpe_trans_m_s"])
    assert m["relnav"]["rpe_trans_m_s"] < best_o3d_t
    assert 0.5 < m["relnav"]["nees"]["per_dof"] < 2.0


def test_relnav_vo_reads_a_bag_recording(tmp_path):
    """The same real frames written as a relnav bag (+ vehicle.toml, truth.csv of the body)."""
    from shared.bag import BagWriter, write_truth
    from shared.config import VehicleConfig, dump
    from shared.geometry import quat_from_rot

    rec = V.open_recording(FIXTURE)
    frames = list(rec.frames())[:8]
    vehicle = VehicleConfig(camera=FR1)
    bag = tmp_path / "rec"
    with BagWriter(bag, vehicle) as w:
        for f, _ in frames:
            w.write_rgbd(f.t, f.color_array(), f.depth_m())
    dump(vehicle, bag / "vehicle.toml")
    t, T_WC = rec.truth
    T_WB = T_WC @ se3_inv(FR1.T_BC)
    write_truth(bag / "truth.csv", t, T_WB[:, :3, 3], np.array([quat_from_rot(R) for R in T_WB[:, :3, :3]]),
                np.zeros((t.size, 3)), np.zeros((t.size, 3)), np.zeros((t.size, 3)))
    r2 = V.open_recording(bag)
    assert r2.kind == "bag" and r2.camera.distortion == FR1.distortion
    assert np.allclose(r2.truth[1], T_WC, atol=1e-6)  # truth.csv body poses back to the camera
    out = tmp_path / "out"
    assert V.main(_args(bag, out)) == 0
    _, rows = _read_vo_csv(out / "vo.csv")
    assert len(rows) == 8 and all(r[-1] == "ok" for r in rows[1:])
    assert (out / "metrics.json").is_file()


def _relnav(capsys, *args) -> tuple[int, str]:
    """``relnav vo ARGS`` through the command line's entry point, in this process: (exit code,
    stderr). An exception escaping would fail the test (a traceback for the user)."""
    from tools.cli import main

    capsys.readouterr()
    try:
        code = main(["vo", *args])
    except SystemExit as e:  # argparse
        code = e.code
    return code, capsys.readouterr().err


@pytest.mark.parametrize("case", ["missing", "not_tum", "no_depth_txt", "bad_rgb_txt", "bad_config", "bad_offset",
                                  "no_out"])
def test_relnav_vo_bad_input_is_exit_2_and_one_line(tmp_path, capsys, case):
    out = str(tmp_path / "out")
    if case == "missing":
        code, err = _relnav(capsys, str(tmp_path / "nope"), "--out", out)
    elif case == "not_tum":
        (tmp_path / "empty").mkdir()
        code, err = _relnav(capsys, str(tmp_path / "empty"), "--out", out)
    elif case == "no_depth_txt":
        d = tmp_path / "fr1_no_depth"
        shutil.copytree(FIXTURE, d)
        (d / "depth.txt").unlink()
        code, err = _relnav(capsys, str(d), "--out", out)
        assert "depth.txt" in err
    elif case == "bad_rgb_txt":
        d = tmp_path / "fr1_bad"
        shutil.copytree(FIXTURE, d)
        (d / "rgb.txt").write_text("# x\n1305031241.661658\n")
        code, err = _relnav(capsys, str(d), "--out", out)
    elif case == "bad_config":
        (tmp_path / "vo.toml").write_text("no_such_key = 1\n")
        code, err = _relnav(capsys, str(FIXTURE), "--out", out, "--config", str(tmp_path / "vo.toml"),
                            "--max-frames", "3")
    elif case == "bad_offset":
        code, err = _relnav(capsys, str(FIXTURE), "--out", out, "--truth-offset", "nan")
    else:
        code, err = _relnav(capsys, str(FIXTURE))
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("relnav vo: error:"), err
    if case == "bad_rgb_txt":
        assert "rgb.txt:2" in lines[0]
    if case == "bad_config":
        assert "no_such_key" in lines[0]


def test_relnav_vo_command_line_prints_no_traceback(tmp_path):
    """The same through a real process once (the entry point a user runs)."""
    r = subprocess.run([sys.executable, "-m", "tools.cli", "vo", str(tmp_path / "nope"), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120, cwd=Path(__file__).parent.parent)
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_relnav_vo_on_broken_images_completes_and_counts(tmp_path):
    d = tmp_path / "fr1_broken"
    shutil.copytree(FIXTURE, d)
    names = [ln.split()[1] for ln in (d / "rgb.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    (d / names[4]).unlink()
    out = tmp_path / "out"
    assert V.main(_args(d, out, max_frames=8)) == 0
    _, rows = _read_vo_csv(out / "vo.csv")
    assert len(rows) == 8 and all(r[-1] == "ok" for r in rows[1:])
    assert "missing_file 1" in (out / "report.md").read_text()

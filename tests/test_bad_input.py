"""Bad input end to end: time stamps that would hang or lose a flight, and every command's bad
arguments and files (one line on stderr, exit code 2, no traceback, no hang).

The filter-level cases run on the filter's own model (tools.synthetic.modelsim, synthetic VO with
exactly its reported covariance); the recording-level ones on a short rendered flight through the
real front end (`relnav run`'s path, tools.replay.run_recording with an edited message stream).
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys

import msgspec
import numpy as np
import pytest
from scipy.stats import chi2

from shared.config import VehicleConfig
from shared.geometry import quat_to_rot, so3_log
from shared.messages import ImuSample, SonarSample
from frontend.config import FilterConfig
from frontend.mekf.filter import BRIDGE_FACTOR, CONFIRM, RelativeMekf
from frontend.mekf.recorder import FilterRecorder
from tools.synthetic import modelsim
from tools.synthetic.vo import SyntheticVoConfig, draw_vo, node_frames, relative_truth

from conftest import ROOT

VEH = VehicleConfig()
PY = sys.executable


# ============================================================================ the filter's clock
@pytest.fixture(scope="module")
def model_flight():
    rng = np.random.default_rng(21)
    fl = modelsim.simulate_flight(VEH, 10.0, rng)
    vo = draw_vo(fl.t[fl.img_idx], fl.T_WB(fl.img_idx), VEH.camera.T_BC, SyntheticVoConfig(), rng)
    return fl, vo, modelsim.merge_events(fl, vo)


def run_model(fl, events, **kw):
    rec = FilterRecorder()
    f = RelativeMekf(FilterConfig(**kw), VEH, d_node0=float(fl.p_W[0, 2]), recorder=rec)
    f.set_initial_state(modelsim.initial_state(fl, f.P, None))
    modelsim.run_filter(f, events)
    return f, rec.arrays()


def shifted(m, dt: float):
    """The same message ``dt`` seconds later (sensor samples: stamp; VO results: image time)."""
    if isinstance(m, (ImuSample, SonarSample)):
        return msgspec.structs.replace(m, t=m.t + dt)
    return dataclasses.replace(m, t_img=m.t_img + dt)


def kinematic_errors(fl, vo, r, shift_after: float = math.inf, shift: float = 0.0):
    """Errors (truth - estimate) of relative position, attitude (body-side) and body velocity at
    every recorded output, and their 9x9 covariances; outputs later than ``shift_after`` had their
    stamps moved by ``shift`` (undone here to find the truth)."""
    t = np.where(r.t > shift_after, r.t - shift, r.t)
    ii = fl.imu_idx[np.clip(np.searchsorted(fl.t[fl.imu_idx], t - 1e-9), 0, fl.imu_idx.size - 1)]
    T_NB = relative_truth(r.node, fl.T_WB(ii), node_frames(fl.T_WB(0)[0], vo.keyframe_T_WB))
    e = np.concatenate([T_NB[:, :3, 3] - r.x[:, 0:3],
                        np.array([so3_log(quat_to_rot(x[3:7]).T @ T[:3, :3]) for x, T in zip(r.x, T_NB)]),
                        fl.v_B[ii] - r.x[:, 7:10]], axis=1)
    return t, e, r.P[:, 0:9, 0:9]


@pytest.mark.parametrize("jump_s", [100.0, 1e6])
def test_one_future_imu_stamp_is_an_outlier_not_the_new_clock(model_flight, jump_s):
    """A single IMU sample stamped 100 s or 10^6 s ahead (on main: 300+ samples lost and a 148 m
    error, or a hang): dropped and counted, and the run is exactly the run without that sample."""
    fl, vo, ev = model_flight
    i = next(k for k, e in enumerate(ev) if isinstance(e[2], ImuSample) and e[2].t >= 3.0)
    bad = ev[:i] + [(ev[i][0], 0, shifted(ev[i][2], jump_s))] + ev[i + 1:]
    ref = ev[:i] + ev[i + 1:]
    f_bad, r_bad = run_model(fl, bad)
    f_ref, r_ref = run_model(fl, ref)
    assert f_bad.counts["imu_time_outlier"] == 1 and f_bad.counts["imu_time_not_increasing"] == 0
    assert f_bad.counts["imu_gap_restart"] == 0
    assert np.array_equal(r_bad.t, r_ref.t) and np.array_equal(r_bad.x, r_ref.x) and np.array_equal(r_bad.P, r_ref.P)
    assert f_bad.node == f_ref.node >= 10


def test_a_burst_shorter_than_the_confirmation_is_dropped(model_flight):
    """CONFIRM - 1 consecutive samples continuing a jump are not enough: all dropped as outliers."""
    fl, vo, ev = model_flight
    idx = [k for k, e in enumerate(ev) if isinstance(e[2], ImuSample) and e[2].t >= 4.0][:CONFIRM]
    bad = [(e[0], e[1], shifted(e[2], 50.0)) if k in idx else e for k, e in enumerate(ev)]
    f, _ = run_model(fl, bad)
    assert f.counts["imu_time_outlier"] == CONFIRM and f.counts["imu_gap_restart"] == 0


def test_short_gap_is_bridged_and_long_gap_restarts(model_flight):
    """Gaps up to BRIDGE_FACTOR * max_imu_gap_s (1 s) are propagated across; a longer one (the clock
    then confirmed by the next samples) restarts the propagation instead of integrating across it."""
    fl, vo, ev = model_flight
    bridge_s = BRIDGE_FACTOR * FilterConfig().max_imu_gap_s
    for gap, key in ((0.8 * bridge_s, "imu_gap_bridged"), (1.5 * bridge_s, "imu_gap_restart")):
        cut = [e for e in ev if not (isinstance(e[2], ImuSample) and 5.0 < e[2].t < 5.0 + gap)]
        f, r = run_model(fl, cut)
        assert f.counts[key] == 1, (gap, dict(f.counts))
        assert np.all(np.isfinite(r.x)) and np.all(np.isfinite(r.P))


@pytest.mark.parametrize("pause_s", [5.0, 1e6])
def test_driver_pause_restarts_in_bounded_time_with_honest_covariance(model_flight, pause_s):
    """Every message after t = 5 s arrives ``pause_s`` later (a driver pause of 5 s; a clock that
    jumps by 10^6 s): the filter restarts its propagation once (no integration across the gap: on
    main a 10^6 s gap spins in fast.process_intervals), its inflated covariance covers the true
    error just after the gap, and with the VO it is as accurate at the end as without the pause."""
    fl, vo, ev = model_flight
    t_cut = 5.0
    moved = [(a + pause_s, b, shifted(m, pause_s)) if a > t_cut else (a, b, m) for a, b, m in ev]
    f, r = run_model(fl, moved)
    f_ref, r_ref = run_model(fl, ev)
    assert f.counts["imu_gap_restart"] == 1 and f.counts["imu_time_outlier"] == 0
    assert r.t.size == r_ref.t.size and np.all(np.isfinite(r.x)) and np.all(np.isfinite(r.P))
    t, e, P = kinematic_errors(fl, vo, r, t_cut, pause_s)
    nees = np.einsum("ti,ti->t", e, np.linalg.solve(P, e[..., None])[..., 0])
    after = np.flatnonzero(r.t > t_cut + pause_s)
    # just after the restart the (inflated) covariance covers the error: 99.9% chi-square, 9 dof
    assert nees[after[0]] < chi2.ppf(0.999, 9), nees[after[0]]
    # two seconds later the VO has brought it back: the covariance is honest (RMS error per
    # component within 2 reported standard deviations; a 4x overconfident covariance fails this) and
    # the error within 3 standard deviations of what the filter reports without the pause
    late = t > t_cut + 2.0
    _, e_ref, P_ref = kinematic_errors(fl, vo, r_ref)
    rms = np.sqrt(np.mean(e[late] ** 2, axis=0))
    sd = np.sqrt(np.mean(np.diagonal(P[late], axis1=1, axis2=2), axis=0))
    sd_ref = np.sqrt(np.mean(np.diagonal(P_ref[late], axis1=1, axis2=2), axis=0))
    assert np.all(rms < 2.0 * sd), rms / sd
    assert np.all(rms < 3.0 * sd_ref), rms / sd_ref


def test_sonar_and_vo_far_in_the_future_are_dropped_not_waited_for(model_flight):
    """A sonar sample and a VO result stamped 100 s ahead must not block the later ones
    (on main the sonar one made every later sample 'out of order')."""
    fl, vo, ev = model_flight
    js = next(k for k, e in enumerate(ev) if isinstance(e[2], SonarSample) and e[2].t >= 3.0)
    jv = next(k for k, e in enumerate(ev) if e[1] == 2 and e[0] >= 3.0 and not e[2].new_keyframe)
    bad = list(ev)
    bad[js] = (ev[js][0], 1, shifted(ev[js][2], 100.0))
    bad[jv] = (ev[jv][0], 2, shifted(ev[jv][2], 100.0))
    f, r = run_model(fl, bad)
    f_ref, r_ref = run_model(fl, [e for k, e in enumerate(ev) if k not in (js, jv)])
    assert f.counts["sonar_future"] == 1 and f.counts["vo_future"] == 1
    assert f.counts["sonar_out_of_order"] == 0 and f.counts["vo_out_of_order"] == 0
    assert np.array_equal(r.x, r_ref.x) and np.array_equal(r.P, r_ref.P)


def test_propagation_steps_are_bounded_whatever_the_span(monkeypatch):
    """fast.propagate and its numpy twin take at most MAX_STEPS steps, even over 10^9 s
    (10^11 steps of max_step_s without the bound)."""
    from frontend.mekf import dynamics, fast
    from frontend.mekf.filter import build_params
    from frontend.mekf.state import Layout, make_state

    L = Layout()  # the default filter's states (shared/MODEL.md's, b_az, keyframe clone)
    n = L.n
    p, prm = build_params(FilterConfig(), VEH, L)
    x = L.complete_x(make_state())
    u = np.array([0.0, 0.0, 0.0, -VEH.airframe.gravity])
    fast.propagate(x.copy(), np.eye(n) * 1e-4, 0.0, 1e9, 0.0, u, 1e9, u, prm, p.Q_diag, p.G_diag)  # returns
    steps = []
    step = dynamics.propagate_step
    monkeypatch.setattr(dynamics, "propagate_step", lambda *a: steps.append(a[5]) or step(*a))  # a[5]: dt
    with np.errstate(over="ignore", invalid="ignore"):  # 10^5 s steps: the numbers overflow, the loop ends
        dynamics.propagate(x.copy(), np.eye(n) * 1e-4, 0.0, 1e9, 0.0, u, 1e9, u, p, L)
    assert len(steps) == dynamics.MAX_STEPS and abs(sum(steps) - 1e9) < 1e-3


# ============================================================================ through the front end
@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    """8 s of the `manual` flight at 160 x 120 (enough for the real VO)."""
    from tools.sim.simulate import simulate

    d = tmp_path_factory.mktemp("bad") / "rec"
    simulate("manual", d, duration_s=8.0, seed=4, width=160, height=120, progress=False)
    return d


def replay(rec, edit=None):
    from tools.replay import RunConfig, run_recording

    out, _, _ = run_recording(rec, RunConfig(), vo="real", progress=False, edit_messages=edit)
    return out


def test_future_imu_stamp_and_future_frame_through_the_front_end(rec):
    """The probes on a rendered flight through the real VO (`relnav run`'s path): one IMU sample
    10^6 s ahead is dropped (the run equals the run without it), and one image 100 s ahead is
    dropped as well instead of becoming a keyframe the filter never reaches."""
    from shared.messages import RgbdFrame

    def nth(kind, n, change):
        def edit(stream):
            k = 0
            for m in stream:
                if isinstance(m, kind):
                    k += 1
                    if k == n:
                        m = change(m)
                        if m is None:
                            continue
                yield m
        return edit

    ahead = replay(rec, nth(ImuSample, 300, lambda m: shifted(m, 1e6)))
    without = replay(rec, nth(ImuSample, 300, lambda m: None))
    assert ahead.counts["filter.imu_time_outlier"] == 1 and "filter.imu_time_not_increasing" not in ahead.counts
    assert np.array_equal(ahead.t, without.t) and np.array_equal(ahead.x, without.x)
    assert np.array_equal(ahead.P, without.P) and len(ahead.edges) == len(without.edges) >= 5

    late_frame = nth(RgbdFrame, 40, lambda m: msgspec.structs.replace(m, t=m.t + 100.0))
    drop_frame = nth(RgbdFrame, 40, lambda m: None)
    a, b = replay(rec, late_frame), replay(rec, drop_frame)
    assert a.counts["frame_time_bad"] == 1 and a.vo_stats["failures"] == {"frame_time_bad": 1}
    assert a.vo_stats["accepted"] == b.vo_stats["accepted"] >= 0.8 * (a.vo_stats["frames"] - 1)
    assert np.array_equal(a.x, b.x)


# ============================================================================ every command
def relnav(*argv, timeout=120, env=None):
    """`relnav ARGS` in a child process (hangs are caught by the timeout)."""
    import os

    return subprocess.run([PY, "-m", "tools.cli", *map(str, argv)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT), **(env or {})))


def one_line_error(err: str, rc: int, expected_rc: int = 2) -> str:
    lines = [x for x in err.strip().splitlines() if x.strip()]
    assert rc == expected_rc, (rc, err)
    assert "Traceback" not in err, err
    assert lines, "no message"
    return lines[-1]


@pytest.fixture(scope="module")
def files(tmp_path_factory, rec):
    """Bad files of every kind, next to a good recording."""
    d = tmp_path_factory.mktemp("files")
    (d / "file.txt").write_text("not a folder\n")
    (d / "bad.g2o").write_text("VERTEX_SE3:QUAT 0 1 2\n")
    (d / "bad.toml").write_text("[camera]\nwidth = 160\n")
    (d / "nonempty").mkdir()
    (d / "nonempty" / "keep.txt").write_text("precious")
    nofx = d / "nofx"
    nofx.mkdir()
    for f in rec.iterdir():
        (nofx / f.name).symlink_to(f)
    (nofx / "vehicle.toml").unlink()
    (nofx / "vehicle.toml").write_text("".join(line for line in (rec / "vehicle.toml").read_text().splitlines(True)
                                               if not line.startswith(("fx", "fy"))))
    m = d / "map"
    m.mkdir()
    for f in (ROOT / "tests" / "data" / "relnav_map").iterdir():
        (m / f.name).write_bytes(f.read_bytes())
    meta = json.loads((m / "metadata.json").read_text())
    for e in meta["edges"]:
        e.pop("kind")
    (m / "metadata.json").write_text(json.dumps(meta))
    (d / "empty").mkdir()
    return d


# (command line with {rec} / {d} placeholders, expected text in the one line on stderr)
CASES = [
    ("simulate --out /proc/relnav-x --duration 1 --quiet", "cannot write there"),
    ("simulate --out {d}/s1 --duration 1e9 --quiet", "--duration must be in (0, 3600] s"),
    ("simulate --out {d}/s2 --duration nan --quiet", "--duration nan: must be a finite number"),
    ("simulate --out {d}/s3 --threads -3 --quiet", "--threads must be >= 0"),
    ("simulate --out {d}/nonempty --duration 1 --quiet", "not empty"),
    ("simulate --out {d}/s4 --scenario {d}/bad.toml --quiet", "unknown field `camera`"),
    ("run {d}/nope --out {d}/r1 --quiet", "no such recording directory"),
    ("run {rec} --out /proc/relnav-x --quiet", "cannot write there"),
    ("run {rec} --out {d}/nonempty --quiet", "not empty; nothing was written (give a new directory, or --force"),
    ("run {rec} --out {d}/file.txt --quiet", "exists and is not a directory"),
    ("run {rec} --out {d}/r2 --seed -1 --quiet", "--seed must be >= 0"),
    ("run {rec} --out {d}/r3 --config {d}/nope.toml --quiet", "--config {d}/nope.toml: no such file"),
    ("run {d}/nofx --out {d}/r4 --quiet", "missing required keys camera.fx, camera.fy"),
    ("consistency --out {d}/c1 --seeds 0 --quiet", "--seeds must be in [1, 10000]"),
    ("consistency --out {d}/c2 --duration -2 --quiet", "--duration must be in (0, 3600] s"),
    ("consistency --out {d}/nonempty --seeds 1 --quiet", "not empty"),
    ("consistency --out {d}/c3 --seeds 1 --camera-profile foo --quiet", "unknown --camera-profile 'foo'; known: "),
    ("optimize {d}/nope.g2o", "no such file"),
    ("optimize {d}/bad.g2o", "bad.g2o:1: VERTEX_SE3:QUAT needs 8 values"),
    ("optimize {d}/bad.g2o --max-iterations 0", "--max-iterations 0: must be in [1, 100000]"),
    ("frontend {d}/nope", "no such recording directory"),
    ("frontend {rec} --rate -1", "--rate -1.0: must be in [0.0, 1000.0]"),
    ("frontend {rec} --rate inf", "--rate inf: must be a finite number"),
    ("frontend {rec} --state-every 0", "--state-every 0: must be in [1, inf]"),
    ("frontend {rec} --connect garbage", "a zenoh endpoint looks like tcp/127.0.0.1:7447"),
    ("frontend {rec} --connect tcp/nohost.invalid:7447", "not an address or a known host name"),
    ("backend --map {d}/bm --listen tcp/127.0.0.1:99999", "port 99999: a TCP port is a number in [0, 65535]"),
    ("backend --map {d}/bm --listen tcp/999.0.0.1:7447", "not an address or a known host name"),
    ("backend --map {d}/file.txt --listen tcp/127.0.0.1:0", "exists and is not a directory"),
    ("backend --map /proc/relnav-x --listen tcp/127.0.0.1:0", "cannot write in /proc"),
    ("backend --map {d}/bm --config {d}/nope.toml", "no such file"),
    ("euroc-drag {d}/nope", "no such folder"),
    ("euroc-drag {d}/empty", "no imu0.csv or groundtruth-200hz.tum"),
    ("euroc-mekf {d}/empty", "no imu0.csv or groundtruth-200hz.tum"),
    ("euroc-mekf {d}/empty --duration 1", "--duration must be at least 5 s"),
    ("euroc-mekf {d}/empty --seed -1", "--seed must be >= 0"),
    ("view", "give a PATH to show, or --connect ENDPOINT"),
    ("view {d}/nope", "no such file or folder"),
    ("view {d}/map", "corrupt map metadata: an entry has no 'kind'"),
    ("view {d}/bad.g2o", "VERTEX_SE3:QUAT needs 8 values"),
    ("view --connect garbage", "a zenoh endpoint looks like tcp/127.0.0.1:7447"),
    ("view {d}/map --port 99999", "--port 99999: a TCP port is a number in [1, 65535]"),
    ("view {d}/map --port -1", "--port -1: a TCP port is a number in [1, 65535]"),
    ("view {d}/map --host 999.0.0.1", "--host 999.0.0.1: not an address or a known host name"),
    ("view {d}/map --host 192.0.2.1", "--host 192.0.2.1: cannot listen on that address"),
    ("fly --duration 0", "--duration must be in (0, 3600] s"),
    ("fly --duration 1 --width 8", "--width must be in [16, 4096]"),
    ("fly --duration 1 --seed -1", "--seed must be >= 0"),
    ("fly --duration 1 --out {d}/file.txt", "exists and is not a directory"),
]


@pytest.mark.parametrize("cmd, expected", CASES, ids=[c for c, _ in CASES])
def test_every_bad_argument_is_one_line_and_exit_code_2(files, rec, cmd, expected, capsys):
    """In this process (`tools.cli.main`, what the `relnav` script calls); the hang-prone viewer
    cases also run as child processes below."""
    import shlex

    from tools.cli import main

    argv = [a.format(rec=rec, d=files) for a in shlex.split(cmd)]
    rc = main(argv)
    line = one_line_error(capsys.readouterr().err, rc)
    assert line.startswith(f"relnav {argv[0]}: ") and expected.format(d=files) in line, line
    assert (files / "nonempty" / "keep.txt").read_text() == "precious"
    assert sorted(p.name for p in (files / "nonempty").iterdir()) == ["keep.txt"]


def test_unexpected_error_is_one_line_unless_debugging(monkeypatch, capsys):
    """The last resort: an unexpected exception is one line and exit code 1; --debug or
    RELNAV_DEBUG=1 shows the traceback."""
    import tools.optimize
    from tools.cli import main

    def boom(args):
        raise RuntimeError("something nobody expected\nsecond line")

    monkeypatch.setattr(tools.optimize, "main", boom)
    assert main(["optimize", "x.g2o"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["relnav optimize: unexpected error: RuntimeError: something nobody expected "
                   "(run with --debug or RELNAV_DEBUG=1 for the traceback)"]
    with pytest.raises(RuntimeError):
        main(["optimize", "x.g2o", "--debug"])
    monkeypatch.setenv("RELNAV_DEBUG", "1")
    with pytest.raises(RuntimeError):
        main(["optimize", "x.g2o"])


def test_run_out_is_never_a_mix_of_two_runs(rec, tmp_path, capsys):
    """`relnav run --out` over an earlier run: refused (untouched) without --force; with --force the
    folder is the new run's alone (no metrics.json and figures of the old one beside a run without
    truth)."""
    import shutil

    from tools.cli import main

    out = tmp_path / "out"
    assert main(["run", str(rec), "--out", str(out), "--vo", "synthetic", "--quiet"]) == 0
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    assert "metrics.json" in before and any(n.startswith("fig") for n in before)
    bare = tmp_path / "bare"
    shutil.copytree(rec, bare)
    (bare / "truth.csv").unlink()
    capsys.readouterr()
    rc = main(["run", str(bare), "--out", str(out), "--no-backend", "--quiet"])
    assert "not empty" in one_line_error(capsys.readouterr().err, rc)
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before
    assert main(["run", str(bare), "--out", str(out), "--no-backend", "--quiet", "--force"]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["config.toml", "edges.csv", "global.tum", "report.md", "states.npz"], names
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no staging left


@pytest.mark.parametrize("argv", [["--port", "99999"], ["--host", "999.0.0.1"], ["--port", "70000", "--host", "0.0.0.0"]])
def test_viewer_never_hangs_on_a_bad_port_or_host(files, argv):
    """On main: an OverflowError traceback in a thread and no exit (port), silence and no exit (host)."""
    r = relnav("view", files / "map", *argv, timeout=60)
    line = one_line_error(r.stderr, r.returncode)
    assert line.startswith("relnav view: error: --")

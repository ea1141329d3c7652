"""Benchmark: ``relnav run`` with the real keyframe VO (and the back end) on the full ``manual`` flight.

    python -m tools.bench.run_manual [--input DIR] [--out DIR] [--width 640 --height 480] [--seed 0]
                                     [--no-backend] [--place-recognition]

Without ``--input`` the 80 s ``manual`` scenario is simulated at 640 x 480 (a few minutes on one
core) into a temporary directory (or ``--keep DIR``). Then ``relnav run`` (tools.run.main: the same
code path as the command line, real VO, deterministic) writes its outputs into ``--out`` (default:
a temporary directory) and this script prints, from the run's ``metrics.json``:
- the RMS errors beside the paper's Table I (relative position, quaternion, roll / pitch, body
  velocity, global position), with a pass mark where the issue sets the paper's number as the goal;
- the mean NEES per block;
- ATE / RPE (evo, no alignment) of the dead-reckoned global trajectory and the node poses
  (edges chained, and optimised by the back end);
- the VO statistics;
- wall time of the simulation and of the run, and the run's real-time factor (flight seconds per
  wall second; CPU seconds too, the fairer number on a shared machine).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

# The goals: the paper's Table I for these rows (roll/pitch: the qx/qy values).
GOALS = {
    "relative position f/r/d (m)": [0.044, 0.048, 0.029],
    "roll/pitch/yaw (rad)": [0.008, 0.010, None],
    "body velocity u/v/w (m/s)": [0.086, 0.147, 0.057],
    "global position n/e/d (m)": [0.548, 0.325, 0.061],
}


def table(m: dict) -> list[str]:
    from tools.evaluate import PAPER_ROLL_PITCH, TABLE_I_ROWS

    rows = [f"{'state':38s} {'this run':>10s} {'paper':>8s}  goal met", "-" * 70]
    for name, key, c, unit in TABLE_I_ROWS:
        v = m["rms"][key][c]
        paper = m["paper_table_I"].get(key)
        pv = PAPER_ROLL_PITCH[c] if key.startswith("roll/pitch") and c < 2 else (paper[c] if paper else None)
        goal = GOALS.get(key, [None] * 4)[c] if c < len(GOALS.get(key, [])) else None
        mark = "" if goal is None else ("yes" if v <= goal else "NO")
        rows.append(f"{name + ' (' + unit + ')':38s} {v:10.4f} {'-' if pv is None else f'{pv:.3f}':>8s}  {mark}")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--input", type=Path, help="an existing recording (default: simulate `manual`)")
    ap.add_argument("--keep", type=Path, help="simulate into this directory (kept)")
    ap.add_argument("--out", type=Path, help="run outputs here (default: a temporary directory)")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--duration", type=float, default=None, help="override the scenario's 80 s")
    ap.add_argument("--seed", type=int, default=None, help="simulation seed (default: the scenario's)")
    ap.add_argument("--no-backend", action="store_true")
    ap.add_argument("--place-recognition", action="store_true")
    a = ap.parse_args(argv)

    from tools import run

    tmp = tempfile.TemporaryDirectory(prefix="relnav-bench-")
    t_sim = 0.0
    rec = a.input
    if rec is None:
        from tools.sim.simulate import simulate

        rec = a.keep or Path(tmp.name) / "manual"
        t = time.perf_counter()
        simulate("manual", rec, duration_s=a.duration, seed=a.seed, width=a.width, height=a.height, progress=False)
        t_sim = time.perf_counter() - t
    out = a.out or Path(tmp.name) / "out"
    ns = argparse.Namespace(input=str(rec), out=str(out), vo="real", config=None, seed=0, quiet=True,
                            no_backend=a.no_backend, place_recognition=a.place_recognition)
    t, c = time.perf_counter(), time.process_time()
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = run.main(ns)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    if rc != 0:
        print(buf.getvalue())
        return rc
    mpath = Path(out) / "metrics.json"
    if not mpath.exists():
        print(buf.getvalue())
        print("no truth beside the recording: no accuracy table")
        return 0
    m = json.loads(mpath.read_text())
    dur = m["duration_s"]
    print(f"relnav run, real VO{'' if a.no_backend else ' + back end'}: {rec}")
    print(f"{dur:.1f} s flight, {m['nodes']} nodes (paper: 85)\n")
    print("\n".join(table(m)))
    print("\nmean NEES (dof):  " + ", ".join(f"{k} {v:.2f} ({m['nees_dof'][k]})" for k, v in m["nees_mean"].items()))
    print(f"\n{'trajectory':24s} {'poses':>6s} {'ATE rmse m':>11s} {'ATE max m':>10s} {'rot deg':>8s} "
          f"{'RPE/m rmse':>11s} {'rot deg':>8s}")
    for name, tr in m["trajectory"].items():
        rpe = tr["rpe_m"]["rmse"] if tr["rpe_m"] else float("nan")
        rr = tr["rpe_rot_deg"]["rmse"] if tr["rpe_rot_deg"] else float("nan")
        print(f"{name:24s} {tr['poses']:6d} {tr['ate_m']['rmse']:11.4f} {tr['ate_m']['max']:10.4f} "
              f"{tr['ate_rot_deg']['rmse']:8.3f} {rpe:11.4f} {rr:8.3f}")
    vs = m.get("vo_stats") or {}
    if vs:
        fails = ", ".join(f"{k}={v}" for k, v in vs["failures"].items()) or "none"
        print(f"\nVO: {vs['frames']} frames, {vs['estimates']} estimates, {vs['accepted']} applied "
              f"({vs['gated']} gated), {vs['keyframes']} keyframes; no estimate: {fails}")
    if "backend" in m:
        print(f"back end: {m['backend']['loop_closures_accepted']} loop closures accepted "
              f"of {m['backend']['loop_closure_candidates']} candidates")
    if t_sim:
        print(f"\nsimulation: {t_sim:.1f} s wall ({a.width}x{a.height})")
    print(f"relnav run: {wall:.1f} s wall, {cpu:.1f} s CPU -> real-time factor {dur / wall:.2f} (wall), "
          f"{dur / cpu:.2f} (CPU); outputs in {out}" + ("" if a.out else " (temporary, deleted)"))
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())

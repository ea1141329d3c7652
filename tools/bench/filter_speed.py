"""Real-time factor of the relative MEKF (simulated seconds per second of CPU time of the process,
one core: CPU time, not wall time, so that a shared machine's load changes the numbers less).

Flights of the filter's own model (tools.synthetic.modelsim) with sonar 40 Hz and synthetic VO at
15 Hz delayed by exactly 100 ms (so every result is applied through the history: restore, update,
replay), at 100 Hz and 1 kHz IMU; the compiled (numba) path and the numpy reference side by side.
Medians of ``--repeat`` runs; compile time excluded (one warm-up run).

    python tools/bench/filter_speed.py [--seconds 10] [--repeat 3] [--no-numpy] [--no-edge-cross-covariance]
    python tools/bench/filter_speed.py --compare OTHER_CHECKOUT [--compare ANOTHER] [--rounds 5]

``us/sample``: CPU microseconds per IMU sample (everything: propagation, updates, replays).
``--compare``: before/after on one (shared, noisy) machine: this script's numba workload run in
round-robin subprocesses with PYTHONPATH at each OTHER_CHECKOUT and at this checkout, ``--rounds``
times each; per run the best of ``--repeat``, then the median over the rounds, side by side (the
same script also runs an older checkout, before the Layout; each checkout simulates the flights
with its own tools.synthetic).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from shared.config import VehicleConfig, merge_overrides
from frontend.config import FilterConfig
from tools.synthetic import modelsim
from frontend.mekf.filter import RelativeMekf
from tools.synthetic.vo import SyntheticVoConfig, draw_vo


def run_once(fl, events, veh, kernels: str, **kw) -> tuple[float, RelativeMekf]:
    f = RelativeMekf(FilterConfig(kernels=kernels, **kw), veh, d_node0=float(fl.p_W[0, 2]))
    L = getattr(f, "L", None)  # (the same script times an older checkout, before the Layout)
    f.set_initial_state(modelsim.initial_state(fl, f.P, None, L=L) if L is not None else modelsim.initial_state(fl, f.P, None))
    t0 = time.process_time()
    modelsim.run_filter(f, events)
    return time.process_time() - t0, f


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated flight length (s)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--numpy-seconds", type=float, default=2.0, help="flight length for the numpy reference")
    ap.add_argument("--no-edge-cross-covariance", action="store_true",
                    help="[filter] edge_cross_covariance = false (its 4 consider states off)")
    ap.add_argument("--no-numpy", action="store_true", help="only the compiled kernels")
    ap.add_argument("--compare", metavar="CHECKOUT", action="append",
                    help="side by side with another checkout (repeatable; round-robin subprocesses)")
    ap.add_argument("--rounds", type=int, default=5, help="with --compare: subprocess runs per checkout")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # (--compare's subprocess output)
    a = ap.parse_args(argv)
    if a.compare:
        return compare(a)
    kw = {"edge_cross_covariance": False} if a.no_edge_cross_covariance else {}
    rows = []
    for rate in (100.0, 1000.0):
        veh = merge_overrides(VehicleConfig(), {"imu.rate_hz": rate})
        rng = np.random.default_rng(0)
        fl = modelsim.simulate_flight(veh, a.seconds, rng)
        vo = draw_vo(fl.t[fl.img_idx], fl.T_WB(fl.img_idx), veh.camera.T_BC,
                     SyntheticVoConfig(delay_min_s=0.1, delay_max_s=0.1), rng)
        events = modelsim.merge_events(fl, vo)
        variants = (("numba", a.seconds),) if a.no_numpy else (("numba", a.seconds), ("numpy", min(a.numpy_seconds, a.seconds)))
        for kernels, secs in variants:
            ev = [e for e in events if e[0] <= secs]
            run_once(fl, ev[:200], veh, kernels, **kw)  # warm-up (JIT compile / caches)
            walls = []
            for _ in range(a.repeat if kernels == "numba" else 1):
                w, f = run_once(fl, ev, veh, kernels, **kw)
                walls.append(w)
            wall = float(np.median(walls))
            n_imu = sum(1 for e in ev if type(e[2]).__name__ == "ImuSample")
            rows.append((rate, kernels, secs, wall, secs / wall, f.counts["vo_replayed"], f.node, wall / n_imu * 1e6,
                         min(walls), n_imu))
    if a.json:
        print(json.dumps([{"rate": r[0], "kernels": r[1], "cpu_s": r[3], "cpu_s_min": r[8], "n_imu": r[9]} for r in rows]))
        return 0
    print(f"{'IMU Hz':>7} {'kernels':>8} {'sim s':>6} {'cpu s':>8} {'x real time':>12} {'us/sample':>10} {'replays':>8} {'nodes':>6}")
    for rate, be, secs, wall, rtf, rep, nodes, us, _, _ in rows:
        print(f"{rate:7.0f} {be:>8} {secs:6.1f} {wall:8.3f} {rtf:12.1f} {us:10.1f} {rep:8d} {nodes:6d}")
    nb = {r[0]: r[4] for r in rows if r[1] == "numba"}
    npy = {r[0]: r[4] for r in rows if r[1] == "numpy"}
    for rate in nb:
        if rate in npy:
            print(f"speed-up numba / numpy at {rate:.0f} Hz: {nb[rate] / npy[rate]:.1f}x")
    return 0


def compare(a) -> int:
    """Round-robin subprocesses of this script (numba only) at each other checkout and at this one
    (the order rotates every round), so that the machine's load changes hit every checkout alike."""
    here = Path(__file__).resolve().parents[2]
    roots = [Path(c).resolve() for c in a.compare] + [here]
    for r in roots:
        if not (r / "frontend" / "mekf" / "filter.py").is_file():
            print(f"error: {r} is not a relnav checkout (no frontend/mekf/filter.py)", file=sys.stderr)
            return 2
    cmd = [sys.executable, str(Path(__file__).resolve()), "--no-numpy", "--json", "--seconds", str(a.seconds),
           "--repeat", str(a.repeat)] + (["--no-edge-cross-covariance"] if a.no_edge_cross_covariance else [])
    res: list[list] = [[] for _ in roots]
    for i in range(a.rounds):
        for j in range(len(roots)):
            c = (i + j) % len(roots)
            env = dict(os.environ, PYTHONPATH=str(roots[c]))
            p = subprocess.run(cmd, env=env, cwd=roots[c], capture_output=True, text=True)
            if p.returncode != 0:
                last = p.stderr.strip().splitlines()[-1] if p.stderr.strip() else f"exit status {p.returncode}"
                print(f"error: the run at {roots[c]} failed: {last}", file=sys.stderr)
                return 1
            res[c].append(json.loads(p.stdout.strip().splitlines()[-1]))
    print(f"numba, {a.seconds:g} s flights, CPU time: median over {a.rounds} round-robin subprocess runs of the "
          f"best of {a.repeat} repeats (the least disturbed by other load)")
    print(f"{'checkout':>28} {'IMU Hz':>7} {'x real time':>12} {'us/sample':>10} {'this is faster':>15}")
    for k, row in enumerate(res[-1][0]):
        t_here = np.median([r[k]["cpu_s_min"] for r in res[-1]])
        for c, root in enumerate(roots):
            t = np.median([r[k]["cpu_s_min"] for r in res[c]])
            name = "this: " + str(root) if c == len(roots) - 1 else str(root)
            print(f"{name[-28:]:>28} {row['rate']:7.0f} {a.seconds / t:12.1f} {t / row['n_imu'] * 1e6:10.1f} "
                  f"{t / t_here:14.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

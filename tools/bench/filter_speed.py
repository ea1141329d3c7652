"""Real-time factor of the relative MEKF (simulated seconds per second of CPU time of the process,
one core: CPU time, not wall time, so that a shared machine's load changes the numbers less).

Flights of the filter's own model (tools.synthetic.modelsim) with sonar 40 Hz and synthetic VO at
15 Hz delayed by exactly 100 ms (so every result is applied through the history: restore, update,
replay), at 100 Hz and 1 kHz IMU; the compiled (numba) path and the numpy reference side by side.
Medians of ``--repeat`` runs; compile time excluded (one warm-up run).

    python tools/bench/filter_speed.py [--seconds 10] [--repeat 3] [--no-numpy] [--no-edge-cross-covariance]

Before/after on one machine: run this same script with PYTHONPATH at the other checkout.
"""

from __future__ import annotations

import argparse
import time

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
    a = ap.parse_args(argv)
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
            rows.append((rate, kernels, secs, wall, secs / wall, f.counts["vo_replayed"], f.node))
    print(f"{'IMU Hz':>7} {'kernels':>8} {'sim s':>6} {'cpu s':>8} {'x real time':>12} {'replays':>8} {'nodes':>6}")
    for rate, be, secs, wall, rtf, rep, nodes in rows:
        print(f"{rate:7.0f} {be:>8} {secs:6.1f} {wall:8.3f} {rtf:12.1f} {rep:8d} {nodes:6d}")
    nb = {r[0]: r[4] for r in rows if r[1] == "numba"}
    npy = {r[0]: r[4] for r in rows if r[1] == "numpy"}
    for rate in nb:
        if rate in npy:
            print(f"speed-up numba / numpy at {rate:.0f} Hz: {nb[rate] / npy[rate]:.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

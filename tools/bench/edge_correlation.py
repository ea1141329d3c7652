"""How the relative filter's consecutive edge errors are correlated, on its own model.

    python -m tools.bench.edge_correlation [--seeds 1,2,3,4,5,6,7,8,9] [--duration 60]

Flights of ``tools.synthetic.modelsim`` (the filter's own dynamics and sensors) with synthetic VO
(``tools.synthetic.vo``, exactly its reported covariance), the filter with its default
configuration; each edge's error against the true node frames, normalised per axis by the edge's
own sigma, pooled over the flights. Prints the mean of ``z_j z_{j-k}`` per axis (x, y, z, yaw) for
lags k: lag 0 is the normalised variance (1 when the edge covariance is right), lag k >= 1 the
lag-k correlation. The back end's Markov completion assumes ``rho_k = rho_1^k``
(shared/MODEL.md, "Correlated consecutive edges"). Also the per-flight mean normalised error.
"""

from __future__ import annotations

import argparse

import numpy as np


def flight_errors(seed: int, duration: float) -> np.ndarray:
    """Normalised edge errors (edges, 4) of one flight."""
    from frontend.config import FilterConfig
    from frontend.mekf.filter import RelativeMekf
    from shared import pose4
    from shared.config import VehicleConfig
    from tools.synthetic import modelsim
    from tools.synthetic.vo import SyntheticVoConfig, draw_vo, node_frames

    veh = VehicleConfig()
    rng = np.random.default_rng(seed)
    fl = modelsim.simulate_flight(veh, duration, rng)
    vo = draw_vo(fl.t[fl.img_idx], fl.T_WB(fl.img_idx), veh.camera.T_BC, SyntheticVoConfig(), rng)
    f = RelativeMekf(FilterConfig(), veh, d_node0=float(fl.p_W[0, 2]))
    f.set_initial_state(modelsim.initial_state(fl, f.P, rng))
    edges = modelsim.run_filter(f, modelsim.merge_events(fl, vo))
    T_WN = node_frames(fl.T_WB(0)[0], vo.keyframe_T_WB)
    z = []
    for e in edges:
        tr = pose4.relative(pose4.from_matrix(T_WN[e.from_node]), pose4.from_matrix(T_WN[e.to_node]))
        d = np.r_[e.translation, e.yaw] - tr
        d[3] = pose4.wrap(d[3])
        z.append(d / np.sqrt(np.diag(e.matrix())))
    return np.array(z)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,2,3,4,5,6,7,8,9")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--lags", default="0,1,2,3,5,8,12,20,30")
    args = ap.parse_args(argv)
    Z = []
    for s in (int(x) for x in args.seeds.split(",")):
        Z.append(flight_errors(s, args.duration))
        print(f"seed {s}: {len(Z[-1])} edges", flush=True)
    print(f"{sum(len(z) for z in Z)} edges; mean of z_j z_(j-k) per axis, and divided by lag 0 (the correlation)")
    print(f"{'k':>3s} {'x':>7s} {'y':>7s} {'z':>7s} {'yaw':>7s}   {'x':>6s} {'y':>6s} {'z':>6s} {'yaw':>6s}")

    def lag(k):
        num = sum((z[k:] * z[:len(z) - k]).sum(0) for z in Z if len(z) > k)
        return num / sum(len(z) - k for z in Z if len(z) > k)

    v0 = lag(0)
    for k in (int(x) for x in args.lags.split(",")):
        v = lag(k)
        print(f"{k:3d} " + " ".join(f"{x:7.3f}" for x in v) + "   " + " ".join(f"{x:6.2f}" for x in v / v0))
    print("per-flight mean normalised error (x, y, z, yaw):")
    for z in Z:
        print("   " + " ".join(f"{v:6.2f}" for v in z.mean(0)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

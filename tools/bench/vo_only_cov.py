"""Fit the VO-only graph's covariance model (:class:`tools.vo_only.GraphConfig`) on a recording.

    python -m tools.bench.vo_only_cov DATA [--truth-offset S]

DATA: a TUM RGB-D folder with ground truth (tum-rgbd-fr1-rpy-15hz for the Kinect values of
:func:`tools.vo_only.kinect_graph_profile`). One VO-only run with the default configuration; its
edges (odometry measured by the VO, accepted loop closures) against the motion capture,
``e_ij = Log(T_true_ij^-1 Z_ij)``. Two models of the errors, each with 3 parameters, fitted by
maximum likelihood on the edges between keyframes of the FIRST half and checked on the second:

- shared (the graph's): ``e_ij = a_j - Ad(Z_ij^-1) a_i + n_ij``, per-image errors
  ``a_k ~ N(0, diag(s_rot^2 I, s_trans^2 I))`` shared by every edge of image k, independent
  ``n_ij ~ N(0, c R_ij)`` (R_ij: the VO's covariance without its per-edge floor); one joint
  Gaussian over all edges;
- independent: ``c R_ij + F + Ad F Ad^T`` per edge, each edge on its own (what the VO's floor
  assumes).

Prints the fitted values, the log-likelihoods and the joint NEES per dof of each half.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def design(edges, n_nodes: int) -> np.ndarray:
    """B with ``e = B a`` for the stacked per-image errors a (6 per node)."""
    from shared.geometry import se3_adjoint, se3_inv

    B = np.zeros((6 * len(edges), 6 * n_nodes))
    for q, (i, j, Z, _, _) in enumerate(edges):
        B[6 * q:6 * q + 6, 6 * j:6 * j + 6] += np.eye(6)
        B[6 * q:6 * q + 6, 6 * i:6 * i + 6] -= se3_adjoint(se3_inv(Z))
    return B


def _F(sr, st):
    return np.diag([sr * sr] * 3 + [st * st] * 3)


def shared_nll(edges, B, c, sr, st) -> tuple[float, float]:
    """(negative log-likelihood without the constant, joint NEES) of the shared model."""
    n = B.shape[1] // 6
    S = B @ np.kron(np.eye(n), _F(sr, st)) @ B.T
    for q, (_, _, _, R, _) in enumerate(edges):
        S[6 * q:6 * q + 6, 6 * q:6 * q + 6] += c * R
    e = np.concatenate([x[4] for x in edges])
    L = np.linalg.cholesky(S)
    y = np.linalg.solve(L, e)
    return float(np.sum(np.log(np.diag(L))) + 0.5 * y @ y), float(y @ y)


def independent_nll(edges, c, sr, st) -> tuple[float, float]:
    from shared.geometry import se3_adjoint, se3_inv

    F = _F(sr, st)
    nll = q = 0.0
    for (_, _, Z, R, e) in edges:
        Ad = se3_adjoint(se3_inv(Z))
        S = c * R + F + Ad @ F @ Ad.T
        d = float(e @ np.linalg.solve(S, e))
        nll += 0.5 * (np.linalg.slogdet(S)[1] + d)
        q += d
    return nll, q


def fit(fn) -> np.ndarray:
    from scipy.optimize import minimize

    r = minimize(lambda p: fn(*np.exp(p))[0], np.log([0.5, 3e-3, 3e-3]), method="Powell",
                 options={"xtol": 1e-3, "ftol": 1e-5})
    return np.exp(r.x)


def main(argv: list[str] | None = None) -> int:
    from shared.geometry import se3_inv, se3_log
    from tools import vo as V
    from tools.vo_only import load_config, run_vo_only

    ap = argparse.ArgumentParser(prog="python -m tools.bench.vo_only_cov", description=__doc__.split("\n")[0])
    ap.add_argument("data")
    ap.add_argument("--truth-offset", type=float, default=V.FR1_RPY_TRUTH_OFFSET_S)
    a = ap.parse_args(argv)
    try:
        cfg = load_config(None, True)
        out = run_vo_only(a.data, cfg)
    except (ValueError, OSError) as e:
        print(f"vo_only_cov: error: {e}", file=sys.stderr)
        return 2
    if out.truth is None:
        print(f"vo_only_cov: error: {a.data}: no ground truth", file=sys.stderr)
        return 2
    c0 = cfg.graph.residual_scale  # the graph's edge covariance is c0 R
    tk = np.array([n.t for n in out.nodes])
    Tt, valid = V.truth_at(tk, V.shift_truth(out.truth, a.truth_offset))
    kind = {n.node: n.edge for n in out.nodes}
    edges = []
    for r in out.graph.records:
        if r is None or r.kind == "image" or not (valid[r.i] and valid[r.j]):
            continue
        if r.kind == "odometry" and kind.get(r.j) == "prediction":
            continue  # not measured by the VO
        e = se3_log(se3_inv(se3_inv(Tt[r.i]) @ Tt[r.j]) @ r.T)
        edges.append((r.i, r.j, r.T, r.cov / c0, e))
    n = len(out.nodes)
    half = n // 2
    first = [x for x in edges if x[0] < half and x[1] < half]
    second = [x for x in edges if x[0] >= half and x[1] >= half]
    print(f"{n} keyframes, {len(edges)} edges ({len(first)} within the first half, {len(second)} within the second)")
    B1, B2 = design(first, n), design(second, n)
    ps = fit(lambda c, sr, st: shared_nll(first, B1, c, sr, st))
    pi = fit(lambda c, sr, st: independent_nll(first, c, sr, st))
    for name, p, f1, f2 in (("shared", ps, shared_nll(first, B1, *ps), shared_nll(second, B2, *ps)),
                            ("independent", pi, independent_nll(first, *pi), independent_nll(second, *pi))):
        print(f"{name:12s}: residual_scale {p[0]:.3f}, image_sigma_rot {p[1]:.3e} rad ({np.degrees(p[1]):.3f} deg), "
              f"image_sigma_trans {p[2]:.3e} m; first half (fit) -log L {f1[0]:.1f}, NEES/dof "
              f"{f1[1] / (6 * len(first)):.2f}; second half (check) -log L {f2[0]:.1f}, NEES/dof "
              f"{f2[1] / (6 * len(second)):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

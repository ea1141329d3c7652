"""Offline optimisation of a saved map or any g2o file: initialise, then Levenberg-Marquardt.

Recipe (:func:`optimize_graph`):
1. Gauge: a tight prior on the smallest vertex id at its initial pose.
2. Initialisation. 3D: GTSAM's chordal relaxation (``gtsam.InitializePose3``: rotations from the
   chordal problem, then one Gauss-Newton step on full poses). When that linear system is
   ill-conditioned — known ahead when some information matrices are indefinite (cubicle: GTSAM
   throws IndeterminantLinearSystem there), or when GTSAM throws — it is run on an *isotropic copy*
   of the graph (each edge's rotation and translation information
   replaced by ``3 / tr(Sigma)`` times identity, SE-Sync's approximation), which only affects the
   starting point. 2D: GTSAM's LAGO (``gtsam.lago.initialize``), the planar analogue, which needs
   diagonal noise models: run on the isotropic copy when the file's are not.
3. Levenberg-Marquardt on the real graph (optionally with a robust kernel, or GNC).

The result reports GTSAM's objective (``0.5 sum ||r||^2``) at the file's guess, after the
initialisation and at the end, plus SE-Sync's objective (Rosen et al. 2019, eq. 10) for comparison
with the certified optima in ``../shared/benchmarks/posegraph/README.md``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import gtsam
import numpy as np

from backend.g2o import G2oError, G2oGraph, from_gtsam_values, read_g2o, to_gtsam

__all__ = [
    "OptimizeResult", "load_input", "anchor_key", "add_anchor", "isotropic_copy", "initialize",
    "lm_params", "run_lm", "optimize_graph", "se_sync_objective", "edges_isotropic",
]

SIGMA_ANCHOR = 1e-6


@dataclass
class OptimizeResult:
    values: gtsam.Values
    error_file_guess: float
    error_initialized: float
    error_final: float
    iterations: int
    time_init_s: float
    time_lm_s: float
    init_method: str
    notes: list[str] = field(default_factory=list)

    @property
    def time_s(self) -> float:
        return self.time_init_s + self.time_lm_s


def load_input(path) -> G2oGraph:
    """A g2o file, or a saved map directory (its ``graph.g2o``)."""
    path = Path(path)
    if path.is_dir():
        f = path / "graph.g2o"
        if not f.exists():
            raise G2oError(f"{path}: not a map directory (no graph.g2o)")
        return read_g2o(f)
    if not path.exists():
        raise G2oError(f"{path}: no such file or directory")
    return read_g2o(path)


def anchor_key(values: gtsam.Values) -> int:
    return int(min(values.keys()))


def add_anchor(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, dim: int) -> gtsam.NonlinearFactorGraph:
    """A copy of ``graph`` with a tight prior on the smallest key at its value in ``values``."""
    g = gtsam.NonlinearFactorGraph(graph)
    k = anchor_key(values)
    if dim == 3:
        g.add(gtsam.PriorFactorPose3(k, values.atPose3(k), gtsam.noiseModel.Isotropic.Sigma(6, SIGMA_ANCHOR)))
    else:
        g.add(gtsam.PriorFactorPose2(k, values.atPose2(k), gtsam.noiseModel.Isotropic.Sigma(3, SIGMA_ANCHOR)))
    return g


def isotropic_copy(g: G2oGraph) -> gtsam.NonlinearFactorGraph:
    """Between factors with each edge's information replaced by SE-Sync's isotropic approximation:
    rotation and translation blocks ``d / tr(Sigma_block)`` times identity (3D; in 2D the translation
    block, theta keeps its information)."""
    def block_var(I):
        # SE-Sync's tr(Sigma)/d; for an indefinite block (cubicle) the inverse of the mean information.
        d = len(I)
        v = np.trace(np.linalg.inv(I)) / d
        return v if np.isfinite(v) and v > 0 else d / np.trace(I)

    def noise(info):
        if g.dim == 3:
            sig = [np.sqrt(block_var(info[:3, :3]))] * 3 + [np.sqrt(block_var(info[3:, 3:]))] * 3
        else:
            st = np.sqrt(block_var(info[:2, :2]))
            sig = [st, st, np.sqrt(1.0 / info[2, 2])]
        return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sig, float))

    graph, _ = to_gtsam(g, noise)
    return graph


def edges_isotropic(g: G2oGraph, rtol: float = 1e-6) -> bool:
    """True when every edge's information is block-isotropic (SE-Sync's model is then exact)."""
    for _, _, _, info in g.edges:
        if g.dim == 3:
            blocks = [info[:3, :3], info[3:, 3:]]
            off = info[:3, 3:]
        else:
            blocks = [info[:2, :2]]
            off = info[:2, 2:]
        if np.abs(off).max() > rtol * np.abs(info).max():
            return False
        for B in blocks:
            if np.abs(B - np.eye(len(B)) * B[0, 0]).max() > rtol * abs(B[0, 0]):
                return False
    return True


def initialize(g: G2oGraph, graph: gtsam.NonlinearFactorGraph, guess: gtsam.Values) -> tuple[gtsam.Values, str]:
    """Chordal (3D) or LAGO (2D) initial values; falls back to an isotropic copy of the graph when the
    initialisation's linear system is ill-conditioned. Returns ``(values, method)``."""
    anchored = add_anchor(graph, guess, g.dim)
    if g.dim == 2:
        # LAGO assumes diagonal noise models: use the isotropic copy at once when they are not.
        infos = np.array([info for _, _, _, info in g.edges])
        diagonal = not np.any(infos * (1.0 - np.eye(3)))
        if diagonal:
            try:
                return gtsam.lago.initialize(anchored), "lago"
            except (RuntimeError, ValueError):
                pass
        return gtsam.lago.initialize(add_anchor(isotropic_copy(g), guess, 2)), "lago-isotropic"
    if not g.indefinite:  # indefinite information (cubicle) makes the chordal system indeterminate
        try:
            vals = gtsam.InitializePose3.initialize(anchored)
            if _finite_values(vals, 3):
                return vals, "chordal"
        except RuntimeError:
            pass
    vals = gtsam.InitializePose3.initialize(add_anchor(isotropic_copy(g), guess, 3))
    return vals, "chordal-isotropic"


def _finite_values(values: gtsam.Values, dim: int) -> bool:
    arr = gtsam.utilities.extractPose3(values) if dim == 3 else gtsam.utilities.extractPose2(values)
    return bool(np.all(np.isfinite(arr)))


def lm_params(max_iterations: int = 100, relative_tol: float = 1e-6, lambda_initial: float | None = None) -> gtsam.LevenbergMarquardtParams:
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(max_iterations)
    p.setRelativeErrorTol(relative_tol)
    p.setAbsoluteErrorTol(0.0)
    if lambda_initial is not None:
        p.setlambdaInitial(lambda_initial)
    return p


def run_lm(graph, values, params) -> tuple[gtsam.Values, int]:
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    out = opt.optimize()
    return out, int(opt.iterations())


def _robust_noise(kind: str):
    if kind == "huber":
        est = gtsam.noiseModel.mEstimator.Huber.Create(1.345)
    elif kind == "cauchy":
        est = gtsam.noiseModel.mEstimator.Cauchy.Create(1.0)
    else:
        raise ValueError(f"unknown robust kernel {kind!r} (use huber, cauchy or none)")

    def noise(info):
        return gtsam.noiseModel.Robust.Create(est, gtsam.noiseModel.Gaussian.Information(info))

    return noise


def optimize_graph(g: G2oGraph, robust: str = "none", gnc: bool = False, max_iterations: int = 100,
                   init: str = "auto", gnc_probability: float = 0.99) -> OptimizeResult:
    """Optimise a g2o graph (see the module docstring). ``init``: ``"auto"`` (chordal / LAGO with the
    isotropic fallback) or ``"file"`` (start LM from the file's vertices)."""
    notes = []
    if g.indefinite:
        notes.append(f"{len(g.indefinite)} edges have information matrices that are not positive definite "
                     f"(first at line {g.indefinite[0]}); GTSAM uses their Cholesky factor as given")
    if g.guess_from_edges:
        notes.append("the file has no vertices: the initial guess composes the edges along a spanning tree")
    noise = None if robust in (None, "none") else _robust_noise(robust)
    graph_plain, guess = to_gtsam(g)
    graph, _ = to_gtsam(g, noise) if noise else (graph_plain, guess)
    anchored = add_anchor(graph, guess, g.dim)
    err_file = float(anchored.error(guess))
    t0 = time.perf_counter()
    if init == "file":
        start, method = guess, "file"
    else:
        start, method = initialize(g, graph_plain, guess)
    t1 = time.perf_counter()
    err_init = float(anchored.error(start))
    if gnc:
        params = gtsam.GncLMParams(lm_params(max_iterations))
        # The anchor prior (last factor) is a known inlier.
        params.setKnownInliers([anchored.size() - 1])
        opt = gtsam.GncLMOptimizer(anchored, start, params)
        # TLS threshold: an edge is an inlier while its residual is within the 99% chi-square
        # bound of its dimension (GTSAM's default, 1.0, would reject good edges of 6-dof factors).
        opt.setInlierCostThresholdsAtProbability(gnc_probability)
        out = opt.optimize()
        iters = -1
        weights = np.asarray(opt.getWeights())
        notes.append(f"GNC: {int(np.sum(weights < 0.5))} of {len(weights) - 1} edges rejected as outliers")
    else:
        out, iters = run_lm(anchored, start, lm_params(max_iterations))
    t2 = time.perf_counter()
    return OptimizeResult(out, err_file, err_init, float(anchored.error(out)), iters, t1 - t0, t2 - t1, method, notes)


def se_sync_objective(g: G2oGraph, values: gtsam.Values) -> float:
    """SE-Sync's objective (Rosen et al. 2019, eq. 10) at ``values``:
    ``sum_ij kappa ||R_j - R_i R~_ij||_F^2 + tau ||t_j - t_i - R_i t~_ij||^2``, with SE-Sync's own
    isotropic weights from each edge's information blocks: ``tau = d / tr(inv(I_tt))`` and, in 3D,
    ``kappa = 3 / (2 tr(inv(I_RR)))``; in 2D ``kappa = I_thth`` (as SE-Sync's g2o reader does)."""
    total = 0.0
    for i, j, meas, info in g.edges:
        if g.dim == 3:
            Ri, ti = values.atPose3(i).rotation().matrix(), values.atPose3(i).translation()
            Rj, tj = values.atPose3(j).rotation().matrix(), values.atPose3(j).translation()
            Rm, tm = meas[:3, :3], meas[:3, 3]
            tau = 3.0 / np.trace(np.linalg.inv(info[3:, 3:]))
            kappa = 3.0 / (2.0 * np.trace(np.linalg.inv(info[:3, :3])))
        else:
            pi, pj = values.atPose2(i), values.atPose2(j)
            Ri, ti = pi.rotation().matrix(), np.array([pi.x(), pi.y()])
            Rj, tj = pj.rotation().matrix(), np.array([pj.x(), pj.y()])
            c, s = np.cos(meas[2]), np.sin(meas[2])
            Rm, tm = np.array([[c, -s], [s, c]]), meas[:2]
            tau = 2.0 / np.trace(np.linalg.inv(info[:2, :2]))
            kappa = info[2, 2]
        total += kappa * np.sum((Rj - Ri @ Rm) ** 2) + tau * np.sum((tj - ti - Ri @ tm) ** 2)
    return float(total)


def se_sync_twin(g: G2oGraph) -> G2oGraph:
    """The same graph with SE-Sync's isotropic weights written as GTSAM information: translation
    ``tau I``, rotation ``2 kappa I`` (``||R_j - R_i R~||_F^2 ~ 2 theta^2``), so that GTSAM's objective
    is half of SE-Sync's near the optimum; its LM optimum is where SE-Sync's f* is measured."""
    out = G2oGraph(dim=g.dim, poses=dict(g.poses), fixed=list(g.fixed), source=g.source,
                   guess_from_edges=g.guess_from_edges)
    for i, j, meas, info in g.edges:
        if g.dim == 3:
            tau = 3.0 / np.trace(np.linalg.inv(info[3:, 3:]))
            kappa = 3.0 / (2.0 * np.trace(np.linalg.inv(info[:3, :3])))
            w = [2 * kappa] * 3 + [tau] * 3
        else:
            tau = 2.0 / np.trace(np.linalg.inv(info[:2, :2]))
            w = [tau, tau, 2 * info[2, 2]]
        out.edges.append((i, j, meas, np.diag(np.abs(w))))
    return out


def optimized_g2o(g: G2oGraph, result: OptimizeResult) -> G2oGraph:
    return from_gtsam_values(g, result.values)


def summary_json(result: OptimizeResult) -> str:
    return json.dumps({k: getattr(result, k) for k in (
        "error_file_guess", "error_initialized", "error_final", "iterations", "time_init_s", "time_lm_s",
        "init_method", "notes")}, indent=2)


__all__ += ["optimized_g2o", "summary_json", "se_sync_twin"]

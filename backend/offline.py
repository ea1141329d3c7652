"""Offline optimisation of a saved map or any g2o file: check, initialise, Levenberg-Marquardt, and
optionally certify global optimality.

Recipe (:func:`optimize_graph`):
1. Structure: vertices without any edge are left out of the optimisation and written back where the
   file puts them (a note says so); a graph whose edges form more than one connected part is an
   error naming an edge of the part cut off (:class:`GraphError`: the gauge of each part would be
   arbitrary).
2. Gauge: a tight prior on the smallest vertex id at its pose in the file.
3. Initialisation: SE-Sync's chordal relaxation (:func:`backend.certify.chordal_initialization`) on
   the isotropic weights of SE-Sync's model (``kappa``, ``tau``; positive for every graph the reader
   accepts): rotations from a sparse linear solve in the connection Laplacian, projected to SO(d),
   then the optimal translations from one solve in the translation Laplacian; 2D and 3D alike. It
   needs no vertices (files with only edges), and does not depend on how anisotropic the file's
   information is (cubicle's indefinite matrices, relnav's 1e-5 rad roll/pitch sigmas, on which
   GTSAM's own ``InitializePose3`` throws ``IndeterminantLinearSystem`` and ``lago.initialize``
   ``map::at`` on ais2klinik). One exception, in 2D: when the vertex ids form an odometry chain (an
   edge between every two consecutive ids), GTSAM's LAGO (Carlone et al., ICRA 2014: orientations
   from the odometric spanning tree with the loops' 2 pi regularised, then one linear solve for the
   poses; C++) starts instead: on the very factor graph that is optimised when every edge's
   information is diagonal (city10000: 256.03 against 303.5 from the chordal relaxation, one
   iteration fewer), else on the edges with SE-Sync's isotropic weights (intel, manhattan: half the
   time of the chordal relaxation, the same iterations after it); if it throws, the chordal
   relaxation runs.
   ``init="file"`` starts from the file's vertices instead.
4. Levenberg-Marquardt on the real graph (optionally with a robust kernel, or GNC), with GTSAM's
   default parameters (relative and absolute decrease 1e-5, lambda 1e-5, multifrontal Cholesky,
   COLAMD): the same optimiser as plain GTSAM's, so that their final errors differ only by where
   each starts (by 1e-9 relative or less on the public benchmarks).
5. Optionally (``certify=True``) the SE-Sync certificate (:mod:`backend.certify`): SE-Sync's
   objective is minimised from the result (or from the initialisation, when SE-Sync's objective is
   lower there) and its critical point checked for global optimality;
   if it is not certified, the escape (Shonan-averaged rotations) is tried, and when it finds a lower
   certified SE-Sync optimum, LM on the real graph restarts from there.

The result reports GTSAM's objective (``0.5 sum ||r||^2``) at the file's guess, after the
initialisation and at the end, plus SE-Sync's objective (Rosen et al. 2019, eq. 10) for comparison
with the certified optima in ``../shared/benchmarks/posegraph/README.md``. What is certified is that
objective's optimum (the isotropic twin of the graph, of which GTSAM's anisotropic problem is a
re-weighting), see :mod:`backend.certify`.
"""

from __future__ import annotations

import time
from pathlib import Path

import gtsam
import numpy as np

from backend import certify as C
from backend.g2o import G2oError, G2oGraph, gtsam_graph, poses_from_values, read_g2o, to_gtsam

__all__ = [
    "OptimizeResult", "GraphError", "load_input", "anchor_key", "add_anchor", "isotropic_copy", "initialize",
    "lm_params", "run_lm", "optimize_graph", "se_sync_objective", "edges_isotropic", "check_structure",
]


class GraphError(G2oError):
    """A graph that cannot be optimised as one problem (not connected); the message names an edge."""

SIGMA_ANCHOR = 1e-6


class OptimizeResult:
    """What :func:`optimize_graph` found: the optimised ``values``, GTSAM's error at the file's guess,
    after the initialisation and at the end, LM's iterations (-1 for GNC), the times, the
    initialisation used, notes, SE-Sync's objective at the result, and with ``certify`` the
    certificate (:meth:`backend.certify.Certificate.summary` plus the escape's story) and its time."""

    def __init__(self, values: gtsam.Values, error_file_guess: float, error_initialized: float,
                 error_final: float, iterations: int, time_init_s: float, time_lm_s: float, init_method: str,
                 notes: list[str] | None = None, sesync_objective: float = float("nan"),
                 certificate: dict | None = None, time_certificate_s: float = 0.0, isolated: list[int] | None = None,
                 optimizer: str = "lm"):
        self.values = values
        self.error_file_guess = error_file_guess
        self.error_initialized = error_initialized
        self.error_final = error_final
        self.iterations = iterations
        self.time_init_s = time_init_s
        self.time_lm_s = time_lm_s
        self.init_method = init_method
        self.notes = [] if notes is None else notes
        self.sesync_objective = sesync_objective
        self.certificate = certificate
        self.time_certificate_s = time_certificate_s
        self.isolated = [] if isolated is None else isolated
        self.optimizer = optimizer  # "gauss-newton", "gauss-newton+lm", "lm" or "gnc"

    @property
    def certified(self) -> bool | None:
        return None if self.certificate is None else bool(self.certificate["certified"])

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


def add_anchor(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, dim: int,
               key: int | None = None, copy: bool = True) -> gtsam.NonlinearFactorGraph:
    """``graph`` (a copy, unless ``copy=False``) with a tight prior on ``key`` (default: the smallest
    key of ``values``) at its value in ``values``."""
    g = gtsam.NonlinearFactorGraph(graph) if copy else graph
    k = anchor_key(values) if key is None else int(key)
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


def _pose0(g: G2oGraph, k: int) -> tuple[np.ndarray, np.ndarray]:
    p = g.poses[k]
    if g.dim == 3:
        return p[:3, :3], p[:3, 3]
    c, s = np.cos(p[2]), np.sin(p[2])
    return np.array([[c, -s], [s, c]]), np.asarray(p[:2], float)


def initialize(g: G2oGraph, P: C.SESyncProblem | None = None,
               anchored: gtsam.NonlinearFactorGraph | None = None) -> tuple[gtsam.Values, str]:
    """The starting point of the optimisation (see the module docstring, step 3). 2D with an
    odometry chain and ``anchored`` (the factor graph to be optimised, with its anchor) given: GTSAM's
    LAGO, on ``anchored`` itself when every edge's information is diagonal (``"lago"``), else on the
    edges with SE-Sync's isotropic weights as diagonal noise (``"lago-isotropic"``). Otherwise, or if
    LAGO throws: SE-Sync's chordal initialisation of ``g`` with the smallest vertex at its pose in
    the file (``"chordal"``). Returns ``(values, method)``."""
    if P is None:
        ij, meas, info = g.edge_arrays()
        P = C.problem_from_arrays(g.dim, ij, meas, info, _structure(g)[0])
    if anchored is not None and g.dim == 2 and _lago_applies(g, P):
        try:
            if _diagonal(g):
                return gtsam.lago.initialize(anchored), "lago"
            return gtsam.lago.initialize(_isotropic_pose2_graph(P, anchored)), "lago-isotropic"
        except (RuntimeError, ValueError, IndexError):
            pass
    R, t = C.chordal_initialization(P, *_pose0(g, int(P.ids[0])))
    return C.arrays_to_values(P, R, t), "chordal"


def _lago_applies(g: G2oGraph, P: C.SESyncProblem) -> bool:
    """LAGO's precondition with its default odometric spanning tree (GTSAM's lago.cpp): an edge
    between every two consecutive vertex ids."""
    ids = P.ids
    if ids[-1] - ids[0] != len(ids) - 1:
        return False
    return _chain(P.n, np.stack([P.i, P.j], axis=1))


def _diagonal(g: G2oGraph) -> bool:
    """Every edge's information diagonal: GTSAM's noise models are then ``noiseModel::Diagonal``,
    the only kind LAGO reads (the angle's sigma)."""
    return not np.any(g.edge_arrays()[2] * (1.0 - np.eye(3)) != 0.0)


def _isotropic_pose2_graph(P: C.SESyncProblem, anchored: gtsam.NonlinearFactorGraph) -> gtsam.NonlinearFactorGraph:
    """The 2D edges with SE-Sync's isotropic weights as diagonal noise (precisions ``tau, tau,
    kappa``), plus ``anchored``'s anchor (its last factor): the graph LAGO initialises when the
    file's information is not diagonal (intel, manhattan; half the time of the chordal relaxation,
    and LM needs no more iterations from it)."""
    graph = gtsam.NonlinearFactorGraph()
    add, between, pose, precisions = graph.add, gtsam.BetweenFactorPose2, gtsam.Pose2, gtsam.noiseModel.Diagonal.Precisions
    theta = np.arctan2(P.R[:, 1, 0], P.R[:, 0, 0])
    ki, kj = P.ids[P.i].tolist(), P.ids[P.j].tolist()
    for i, j, (x, y), th, tau, kappa in zip(ki, kj, P.t.tolist(), theta.tolist(), P.tau.tolist(), P.kappa.tolist()):
        add(between(i, j, pose(x, y, th), precisions(np.array([tau, tau, kappa]))))
    add(anchored.at(anchored.size() - 1))
    return graph


def _chain(n: int, idx: np.ndarray) -> bool:
    """True when the edges ``idx`` (index pairs) join every two consecutive indices of ``n``."""
    a, b = idx[:, 0], idx[:, 1]
    step = np.abs(a - b) == 1
    link = np.zeros(max(n - 1, 0), dtype=bool)
    link[np.minimum(a, b)[step]] = True
    return bool(link.all())


def check_structure(g: G2oGraph) -> list[int]:
    """The vertices without any edge (returned; they are left out of the optimisation). Raises
    :class:`GraphError` when the edges form more than one connected part."""
    return _structure(g)[1]


def _structure(g: G2oGraph) -> tuple[np.ndarray, list[int]]:
    """``(ids of the vertices with edges (sorted), ids without)``; :class:`GraphError` when not
    connected. An odometry chain through consecutive ids proves connectivity at once; otherwise a
    vectorised union-find decides."""
    ids = np.array(sorted(g.poses), dtype=np.int64)
    ij = g.edge_arrays()[0]
    used = np.zeros(len(ids), dtype=bool)
    used[np.searchsorted(ids, ij.ravel())] = True
    isolated = ids[~used].tolist()
    used_ids = ids[used]
    idx = np.searchsorted(used_ids, ij)
    if _chain(len(used_ids), idx):
        return used_ids, isolated
    label = _components(len(used_ids), idx)
    ncomp = int(np.count_nonzero(label == np.arange(len(label))))
    if ncomp > 1:
        main = label[0]  # the part of the smallest vertex (the gauge)
        e = int(np.flatnonzero(label[idx[:, 0]] != main)[0])
        part = used_ids[label == label[idx[e, 0]]]
        line = f" (line {g.edge_lines[e]})" if len(g.edge_lines) == len(g.edges) else ""
        raise GraphError(f"{g.source}: the graph is not connected ({ncomp} parts): edge {ij[e, 0]}->{ij[e, 1]}"
                         f"{line} belongs to a part of {len(part)} vertices ({_id_list(part)}) that no edge "
                         f"joins to vertex {used_ids[0]}; optimise the parts separately or add an edge between them")
    return used_ids, isolated


def _components(n: int, ij: np.ndarray) -> np.ndarray:
    """Connected-component label of each of ``n`` vertices joined by the edges ``ij`` (index pairs):
    union-find with path halving, vectorised over the edges until no label changes."""
    label = np.arange(n)
    while True:
        a, b = label[ij[:, 0]], label[ij[:, 1]]
        lo = np.minimum(a, b)
        new = label.copy()
        np.minimum.at(new, a, lo)
        np.minimum.at(new, b, lo)
        new = new[new]  # path halving
        if np.array_equal(new, label):
            return label
        label = new


def _id_list(ids, k: int = 5) -> str:
    ids = list(ids)
    return ", ".join(map(str, ids[:k])) + (f", ... {ids[-1]}" if len(ids) > k else "")


def lm_params(max_iterations: int = 100, relative_tol: float | None = None,
              lambda_initial: float | None = None) -> gtsam.LevenbergMarquardtParams:
    """GTSAM's default Levenberg-Marquardt parameters (what plain GTSAM uses), with
    ``max_iterations`` and optionally another relative decrease tolerance (then no absolute one)."""
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(max_iterations)
    if relative_tol is not None:
        p.setRelativeErrorTol(relative_tol)
        p.setAbsoluteErrorTol(0.0)
    if lambda_initial is not None:
        p.setlambdaInitial(lambda_initial)
    return p


def run_lm(graph, values, params) -> tuple[gtsam.Values, int]:
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    out = opt.optimize()
    return out, int(opt.iterations())


def _converged(before: float, after: float, relative_tol: float, absolute_tol: float) -> bool:
    """GTSAM's test (``checkConvergence``): the error fell by at most the absolute or relative
    tolerance."""
    decrease = before - after
    return decrease <= absolute_tol or decrease <= relative_tol * before


def run_gauss_newton(graph, values, max_iterations: int = 100, relative_tol: float = 1e-5,
                     absolute_tol: float = 1e-5) -> tuple[gtsam.Values, int, float, float, str]:
    """Gauss-Newton steps (GTSAM's ``GaussNewtonOptimizer``, one ``iterate`` at a time) while each
    lowers the error, stopping by GTSAM's own test with LM's default tolerances; the moment a step
    raises the error or its linear system is indefinite, Levenberg-Marquardt (GTSAM's defaults)
    continues from the last accepted point. Returns ``(values, iterations, error at start, error at
    the end, "gauss-newton" or "gauss-newton+lm: <what happened>")``.

    Why: from a good start (the chordal or LAGO initialisation) LM's damping only slows it down.
    LM adds ``lambda I`` (1e-5, absolute) to systems whose curvature can be far smaller
    (parking-garage, chi-square 0.63: 6 LM iterations, 3 Gauss-Newton ones) and costs two extra
    evaluations of the linear system per iteration (M3500: 15% of the time); both reach the same
    optimum (within 1e-11 relative on the public benchmarks, lower on some)."""
    p = gtsam.GaussNewtonParams()
    p.setMaxIterations(max_iterations)
    p.setOrdering(gtsam.Ordering.ColamdNonlinearFactorGraph(graph))  # once, as LM does
    opt = gtsam.GaussNewtonOptimizer(graph, values, p)
    e_start = current = float(opt.error())
    accepted = values
    why = ""
    for it in range(1, max_iterations + 1):
        try:
            opt.iterate()
        except RuntimeError:  # indeterminate (or indefinite) linear system: LM's damping handles it
            why = "its linear system was indeterminate"
            break
        new = float(opt.error())
        if not new <= current:  # the step raised the error (or gave nan): LM from the last point
            why = "a step raised the error"
            break
        accepted = gtsam.Values(opt.values())  # a copy: values() refers into the optimizer's state
        done = _converged(current, new, relative_tol, absolute_tol)
        current = new
        if done:
            return accepted, it, e_start, current, "gauss-newton"
    else:
        return accepted, max_iterations, e_start, current, "gauss-newton"
    done_its = it - 1
    lm = gtsam.LevenbergMarquardtOptimizer(graph, accepted, lm_params(max(max_iterations - done_its, 1)))
    out = lm.optimize()
    return (out, done_its + int(lm.iterations()), e_start, float(lm.error()),
            f"gauss-newton+lm: Gauss-Newton stopped after {done_its} iterations ({why}); Levenberg-Marquardt "
            "finished")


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
                   init: str = "auto", gnc_probability: float = 0.99, certify: bool = False,
                   escape: bool = True) -> OptimizeResult:
    """Optimise a g2o graph (see the module docstring). ``init``: ``"auto"`` (LAGO or SE-Sync's
    chordal initialisation, step 3) or ``"file"`` (start LM from the file's vertices). ``certify``:
    run the SE-Sync certificate on the result (``escape``: try to escape when it is not certified)."""
    notes = []
    ids, isolated = _structure(g)
    if isolated:
        notes.append(f"{len(isolated)} vertices have no edge ({_id_list(isolated)}): left where the file puts "
                     "them, outside the optimisation")
    if g.indefinite:
        notes.append(f"{len(g.indefinite)} edges have information matrices that are not positive definite "
                     f"(first at line {g.indefinite[0]}); GTSAM uses their Cholesky factor as given")
    if g.guess_from_edges:
        notes.append("the file has no vertices: the initial guess composes the edges along a spanning tree")
    ij, meas, info = g.edge_arrays()
    P = C.problem_from_arrays(g.dim, ij, meas, info, ids)
    if robust in (None, "none"):
        graph, guess = gtsam_graph(g)
    else:
        graph, guess = to_gtsam(g, _robust_noise(robust))
    anchored = add_anchor(graph, guess, g.dim, key=int(ids[0]), copy=False)
    err_file = float(anchored.error(guess))
    t0 = time.perf_counter()
    if init == "file":
        start, method = gtsam.Values(guess), "file"
        for k in isolated:
            start.erase(k)
    else:
        start, method = initialize(g, P, anchored if robust in (None, "none") else None)
    t1 = time.perf_counter()

    def solve(start):
        """LM (or GNC) from ``start``: ``(values, iterations, note, error at start, error at the end)``;
        LM's own errors (it evaluates both anyway)."""
        if not gnc and robust in (None, "none"):
            out, its, e0, e1, how = run_gauss_newton(anchored, start, max_iterations)
            how, _, why = how.partition(": ")
            note = why or None
            return out, its, note, e0, e1, how
        if not gnc:
            opt = gtsam.LevenbergMarquardtOptimizer(anchored, start, lm_params(max_iterations))
            e0 = float(opt.error())
            out = opt.optimize()
            return out, int(opt.iterations()), None, e0, float(opt.error()), "lm"
        params = gtsam.GncLMParams(lm_params(max_iterations))
        # The anchor prior (last factor) is a known inlier.
        params.setKnownInliers([anchored.size() - 1])
        opt = gtsam.GncLMOptimizer(anchored, start, params)
        # TLS threshold: an edge is an inlier while its residual is within the 99% chi-square
        # bound of its dimension (GTSAM's default, 1.0, would reject good edges of 6-dof factors).
        opt.setInlierCostThresholdsAtProbability(gnc_probability)
        out = opt.optimize()
        weights = np.asarray(opt.getWeights())
        note = f"GNC: {int(np.sum(weights < 0.5))} of {len(weights) - 1} edges rejected as outliers"
        return out, -1, note, float(anchored.error(start)), float(anchored.error(out)), "gnc"

    out, iters, gnc_note, err_init, err, optimizer = solve(start)
    if gnc_note:
        notes.append(gnc_note)
    t2 = time.perf_counter()
    cert, t_cert = None, 0.0
    if certify:
        cert, out, err, extra = _certify(P, anchored, out, err, solve, escape,
                                         starts=[start] if method != "file" else [])
        notes += extra
        t_cert = time.perf_counter() - t2
    R, t = C.poses_to_arrays(P, out)
    result = OptimizeResult(out, err_file, err_init, err, iters, t1 - t0, t2 - t1, method, notes, optimizer=optimizer,
                            sesync_objective=C.objective(P, R, t), certificate=cert, time_certificate_s=t_cert,
                            isolated=isolated)
    return result


def _certify(P, anchored, out, err, solve, escape, starts=()):
    """The certificate of an LM result ``out`` (GTSAM error ``err``); on a successful escape, LM again
    from the certified SE-Sync optimum. Returns ``(certificate dict, values, error, notes)``."""
    notes = []
    res = C.certify(P, out, escape=escape, starts=starts)
    cert = res.certificate
    story = {"escaped": res.escaped, "attempts": [a.summary() for a in res.attempts],
             "sesync_iterations": res.iterations}
    if res.escaped:
        # The escape found a lower SE-Sync optimum, certified or not: LM on the real graph from it.
        out2, _, _, _, err2, _ = solve(res.values)
        notes.append(f"certificate: the first SE-Sync optimum ({res.attempts[0].objective:.10g}) was not certified; "
                     f"the escape found {cert.objective:.10g}; LM from there: GTSAM error {err2:.10g} "
                     f"(was {err:.10g})")
        if err2 <= err:
            res2 = C.certify(P, out2, escape=False)
            story["attempts"].append(res2.certificate.summary())
            out, err, cert = out2, err2, res2.certificate
    d = cert.summary()
    d.update(story)
    d["sesync_optimum"] = cert.objective
    d["max_rotation_deviation_deg"], d["max_translation_deviation"] = _deviation(P, out, res.values)
    return d, out, err, notes


def _deviation(P, a: gtsam.Values, b: gtsam.Values) -> tuple[float, float]:
    """Largest rotation angle (degrees) and translation distance between the poses of ``a`` and ``b``."""
    Ra, ta = C.poses_to_arrays(P, a)
    Rb, tb = C.poses_to_arrays(P, b)
    c = (np.trace(Ra.transpose(0, 2, 1) @ Rb, axis1=1, axis2=2) - (P.d - 2)) / 2.0
    ang = np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
    return float(ang.max()), float(np.linalg.norm(ta - tb, axis=1).max())


def se_sync_objective(g: G2oGraph, values: gtsam.Values) -> float:
    """SE-Sync's objective (Rosen et al. 2019, eq. 10) at ``values``:
    ``sum_ij kappa ||R_j - R_i R~_ij||_F^2 + tau ||t_j - t_i - R_i t~_ij||^2``, with SE-Sync's own
    isotropic weights from each edge's information blocks: ``tau = d / tr(inv(I_tt))`` and, in 3D,
    ``kappa = 3 / (2 tr(inv(I_RR)))``; in 2D ``kappa = I_thth`` (as SE-Sync's g2o reader does).
    (:func:`backend.certify.objective` on :func:`backend.certify.problem_from_edges`.)"""
    ij, meas, info = g.edge_arrays()
    P = C.problem_from_arrays(g.dim, ij, meas, info, np.array(sorted(set(ij.ravel().tolist())), dtype=np.int64))
    return C.objective(P, *C.poses_to_arrays(P, values))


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
    """``g`` with the optimised vertices (those without edges keep their pose from the file); its
    edges are ``g``'s own (written as the file had them)."""
    poses = dict(g.poses)
    iso = set(result.isolated)
    poses.update(poses_from_values(g.dim, result.values, [k for k in poses if k not in iso]))
    return g.with_poses(dict(sorted(poses.items())))


def summary(result: OptimizeResult) -> dict:
    """What ``relnav optimize`` writes as JSON beside the optimised graph."""
    cert = result.certificate
    out = {"gtsam_error": result.error_final, "sesync_objective": result.sesync_objective,
           "certified": None if cert is None else cert["certified"],
           "suboptimality_bound": None if cert is None else cert["suboptimality_bound"],
           "time_s": result.time_s, "certificate_time_s": result.time_certificate_s}
    out.update({k: getattr(result, k) for k in (
        "error_file_guess", "error_initialized", "error_final", "iterations", "time_init_s", "time_lm_s",
        "init_method", "optimizer", "notes", "isolated")})
    out["certificate"] = cert
    return out


def summary_json(result: OptimizeResult) -> str:
    import json  # here: the only use

    return json.dumps(summary(result), indent=2)


__all__ += ["optimized_g2o", "summary", "summary_json", "se_sync_twin"]

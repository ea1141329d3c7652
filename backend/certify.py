"""Certificates of global optimality for pose graphs, after SE-Sync (Rosen, Carlone, Bandeira and
Leonard, "SE-Sync: a certifiably correct algorithm for synchronization over the special Euclidean
group", IJRR 2019; equation numbers below are those of its technical report, arXiv:1612.07386, which
the SE-Sync reference code cites).

What is certified
-----------------
SE-Sync's maximum-likelihood problem (report, Problem 1 / eq. 10), the *isotropic twin* of the graph::

    f(t, R) = sum_e kappa_e ||R_j - R_i R~_e||_F^2 + tau_e ||t_j - t_i - R_i t~_e||_2^2,
              over R_i in SO(d), t_i in R^d, one term per edge e = (i, j).

Frames: ``(R_i, t_i)`` is pose ``i`` in the world frame (``T_wi``); ``(R~_e, t~_e)`` the measured pose of
``j`` in ``i``'s frame (``T_i^-1 T_j``), as in g2o. Weights (SE-Sync's g2o reader, the benchmark README):
``tau = d / tr(inv(I_tt))`` [1/length^2] and, in 3D, ``kappa = 3 / (2 tr(inv(I_RR)))`` [1/rad^2], with
``I_tt``, ``I_RR`` the translation and rotation blocks of the edge's information matrix; in 2D
``kappa = I_thth`` (``= d / (2 tr(Sigma_R))`` with ``Sigma_R = 1 / I_thth``). GTSAM's objective
``0.5 sum ||Log(T~^-1 T_i^-1 T_j)||^2_I`` with the file's full information is a re-weighting of ``f``
(geodesic instead of chordal rotation error, anisotropic weights): its optimum is close to ``f``'s but
is not what the certificate is about. The certificate says: *the SE-Sync optimum reached from the
given poses is the global minimum of f* (within the reported bound).

Translations eliminated (report, Sec. 4.1): with ``X = [t R]``, ``f = tr(M X^T X)`` (eq. 18),
``M = [[L(W^tau), V], [V^T, L(G^rho) + Sigma]]``: ``L(W^tau)`` the translation-weighted graph Laplacian,
``L(G^rho)`` the rotational connection Laplacian (eq. 14; blocks ``kappa I`` on the diagonal,
``-kappa R~_e`` at ``(i, j)``), ``V`` the translational data matrix (``+tau t~^T`` at ``(i, i)``,
``-tau t~^T`` at ``(j, i)``), ``Sigma = BlockDiag(sum_{e out of i} tau t~ t~^T)``. Minimising over ``t``
(``t = -R V^T L(W^tau)^+``) leaves ``F(R) = tr(Q R^T R)`` with (eq. 24)::

    Q = L(G^rho) + Sigma - V^T L(W^tau)^+ V         (dn x dn, d x d blocks).

Certificate (report, Sec. 4.2-4.3, Theorem 7 and eq. 119): at a first-order critical point ``R`` of
``F`` over ``SO(d)^n`` the Lagrange multipliers of the constraints ``R_i^T R_i = I`` are::

    Lambda = SymBlockDiag(Q R^T R),   Lambda_i = Sym((Q R^T)_i R_i),

and ``S = Q - Lambda`` satisfies ``S R^T = 0`` (the Riemannian gradient is ``2 R S``). If ``S`` is
positive semidefinite, ``R`` is a global minimiser of the semidefinite relaxation and hence of ``F``
(and ``(t(R), R)`` of ``f``). For *any* ``R``, ``tr(Lambda) + dn min(lambda_min(S), 0)`` is a lower bound on
the optimum (Lagrangian duality: ``f(R') = tr(S R'^T R') + tr(Lambda)`` for every feasible ``R'``), and
``tr(Lambda) = F(R)``, so ``dn max(-lambda_min(S), 0)`` bounds the suboptimality of ``R``.
``lambda_min(S)`` is computed by a sparse eigensolver (scipy ``eigsh`` in shift-invert mode, the
inverse applied through the sparse matrix ``[[L_red, V_red], [V_red^T, C - Lambda - sigma I]]`` whose
Schur complement is ``S - sigma I``) and is accepted as nonnegative when above ``-eta * scale``, with
``scale = max_i ||C_ii||_2`` (``C = L(G^rho) + Sigma``, the largest per-pose weight of the problem).

Optimisation of ``f`` itself is GTSAM's: ``FrobeniusBetweenFactorPose3`` / ``Pose2`` has the error
``vec(T_j - T_i T~_e)``, whose rotation and translation entries are exactly SE-Sync's residuals, so
Levenberg-Marquardt on those factors (precisions ``2 kappa`` and ``2 tau``: GTSAM's error equals ``f``)
minimises ``f`` on ``SE(d)^n``. Escape from a point that is not certified: re-initialise the
rotations from GTSAM's Shonan averaging (Dellaert et al. 2020, itself a certifiable Riemannian
staircase for the rotation part), recover the optimal translations, minimise ``f`` again, certify.
"""

from __future__ import annotations

import importlib
import time

import gtsam
import numpy as np


class _Lazy:
    """A module imported on first use: scipy is needed by the certificate only, and its import
    (a quarter of a second) is not paid by a plain ``relnav optimize``."""

    def __init__(self, name: str):
        self._name = name

    def __getattr__(self, attr):
        return getattr(importlib.import_module(self._name), attr)


sp = _Lazy("scipy.sparse")
sla = _Lazy("scipy.sparse.linalg")

__all__ = ["SESyncProblem", "problem_from_edges", "problem_from_arrays", "sesync_graph", "objective", "poses_to_arrays",
           "arrays_to_values", "chordal_initialization", "recover_translations", "refine", "Certificate",
           "certificate", "shonan_rotations", "certify", "CertifyResult", "ETA"]

#: Relative tolerance: ``lambda_min(S) >= -ETA * scale`` is accepted as positive semidefinite.
ETA = 1e-7


def _spd_factor(A: sp.spmatrix):
    """Sparse LU of a symmetric positive-definite matrix without pivoting (SuperLU's symmetric mode
    with a minimum-degree ordering of A^T + A: an LDL^T in effect, and much less fill than pivoting)."""
    return sla.splu(sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                    options=dict(SymmetricMode=True))


class ProblemError(ValueError):
    """A graph that has no SE-Sync problem (non-positive weights); the message names the edge."""


class SESyncProblem:
    """SE-Sync's data for a pose graph: ``n`` poses (index ``k`` is vertex ``ids[k]``) and ``m`` edges
    ``i[e] -> j[e]`` with measurements ``R[e]`` (d x d), ``t[e]`` (d) and weights ``kappa[e]``, ``tau[e]``.
    (A plain class, like the others here: ``dataclasses`` costs every ``relnav optimize`` start.)"""

    def __init__(self, d: int, ids: np.ndarray, i: np.ndarray, j: np.ndarray, R: np.ndarray, t: np.ndarray,
                 kappa: np.ndarray, tau: np.ndarray):
        self.d, self.ids, self.i, self.j, self.R, self.t, self.kappa, self.tau = d, ids, i, j, R, t, kappa, tau
        self._cache: dict = {}

    def __repr__(self) -> str:
        return f"SESyncProblem(d={self.d}, n={self.n}, m={self.m})"

    @property
    def n(self) -> int:
        return len(self.ids)

    @property
    def m(self) -> int:
        return len(self.i)

    # ------------------------------------------------------------------ data matrices
    def laplacian_factor(self):
        """Sparse LU of the reduced translational Laplacian ``L(W^tau)`` (pose 0 removed)."""
        if "L" not in self._cache:
            n, w = self.n, self.tau
            L = sp.coo_matrix((np.concatenate([w, w, -w, -w]),
                               (np.concatenate([self.i, self.j, self.i, self.j]),
                                np.concatenate([self.i, self.j, self.j, self.i]))), shape=(n, n)).tocsc()
            self._cache["Lfull"] = L
            self._cache["L"] = _spd_factor(L[1:, 1:])
        return self._cache["L"]

    def V(self) -> sp.csr_matrix:
        """Translational data matrix ``V`` (n x dn), report eq. 16."""
        if "V" not in self._cache:
            d, m = self.d, self.m
            vals = (self.tau[:, None] * self.t)  # (m, d)
            cols = (self.i[:, None] * d + np.arange(d)[None, :]).ravel()
            rows_i = np.repeat(self.i, d)
            rows_j = np.repeat(self.j, d)
            self._cache["V"] = sp.csr_matrix(
                (np.concatenate([vals.ravel(), -vals.ravel()]),
                 (np.concatenate([rows_i, rows_j]), np.concatenate([cols, cols]))), shape=(self.n, d * self.n))
            del m
        return self._cache["V"]

    def C(self) -> sp.csr_matrix:
        """``L(G^rho) + Sigma`` (dn x dn): the rotation-rotation block of ``M`` (report eq. 18)."""
        if "C" not in self._cache:
            d, n = self.d, self.n
            I = np.eye(d)
            k = self.kappa[:, None, None]
            tt = self.tau[:, None, None] * self.t[:, :, None] * self.t[:, None, :]
            blocks = np.concatenate([k * I + tt, k * I, -k * self.R, -k * self.R.transpose(0, 2, 1)])
            bi = np.concatenate([self.i, self.j, self.i, self.j])
            bj = np.concatenate([self.i, self.j, self.j, self.i])
            r = (bi[:, None, None] * d + np.arange(d)[None, :, None]).repeat(d, axis=2)
            c = (bj[:, None, None] * d + np.arange(d)[None, None, :]).repeat(d, axis=1)
            self._cache["C"] = sp.csr_matrix((blocks.ravel(), (r.ravel(), c.ravel())), shape=(d * n, d * n))
        return self._cache["C"]

    def scale(self) -> float:
        """``max_i ||C_ii||_2``: the largest per-pose weight (the unit of the eigenvalue tolerance)."""
        if "scale" not in self._cache:
            d = self.d
            diag = np.zeros((self.n, d, d))
            tt = self.tau[:, None, None] * self.t[:, :, None] * self.t[:, None, :]
            np.add.at(diag, self.i, self.kappa[:, None, None] * np.eye(d) + tt)
            np.add.at(diag, self.j, self.kappa[:, None, None] * np.eye(d))
            self._cache["scale"] = float(np.max(np.linalg.eigvalsh(diag)[:, -1]))
        return self._cache["scale"]

    def Q_product(self, X: np.ndarray) -> np.ndarray:
        """``Q X`` for ``X`` of shape (dn,) or (dn, k) (report eq. 24, via the Laplacian factor)."""
        V = self.V()
        y = V @ X
        z = np.zeros_like(y)
        z[1:] = self.laplacian_factor().solve(np.asarray(y[1:]))
        return self.C() @ X - V.T @ z


def problem_from_edges(dim: int, edges, ids=None) -> SESyncProblem:
    """SE-Sync's problem from g2o edges ``(i, j, measurement, information)`` (information in GTSAM's
    tangent order: Pose3 ``[r, t]``, Pose2 ``[x, y, theta]``). ``ids``: the vertices (default: those of
    the edges), sorted; pose index 0 (the smallest id) is the gauge."""
    m = len(edges)
    ij = np.array([(e[0], e[1]) for e in edges], dtype=np.int64).reshape(m, 2)
    meas = np.array([e[2] for e in edges], dtype=float)
    info = np.array([e[3] for e in edges], dtype=float)
    return problem_from_arrays(dim, ij, meas, info, ids)


def _trace_inv(B: np.ndarray) -> np.ndarray:
    """``tr(inv(B))`` of a stack of symmetric 2x2 or 3x3 matrices, in closed form (the sum of the
    principal minors of order d-1 over the determinant); inf or nan where B is singular."""
    if B.shape[-1] == 2:
        num = B[:, 0, 0] + B[:, 1, 1]
        det = B[:, 0, 0] * B[:, 1, 1] - B[:, 0, 1] * B[:, 1, 0]
    else:
        a, b, c = B[:, 0, 0], B[:, 1, 1], B[:, 2, 2]
        num = (b * c - B[:, 1, 2] * B[:, 2, 1]) + (a * c - B[:, 0, 2] * B[:, 2, 0]) + (a * b - B[:, 0, 1] * B[:, 1, 0])
        det = np.linalg.det(B)
    with np.errstate(all="ignore"):
        return num / det


def problem_from_arrays(dim: int, ij: np.ndarray, meas: np.ndarray, info: np.ndarray, ids=None) -> SESyncProblem:
    """:func:`problem_from_edges` from arrays: ``ij`` (m, 2) vertex ids, ``meas`` (m, 4, 4) or (m, 3),
    ``info`` (m, q, q) in GTSAM's order. Weights (the benchmark README, SE-Sync's g2o reader):
    ``tau = d / tr(inv(I_tt))``; ``kappa = 3 / (2 tr(inv(I_RR)))`` in 3D, ``I_thth`` in 2D."""
    ij = np.asarray(ij, dtype=np.int64).reshape(-1, 2)
    ids = np.unique(ij) if ids is None else np.asarray(ids, dtype=np.int64)
    I = np.searchsorted(ids, ij[:, 0])
    J = np.searchsorted(ids, ij[:, 1])
    if dim == 3:
        R, t = meas[:, :3, :3], meas[:, :3, 3]
        with np.errstate(all="ignore"):
            tau = 3.0 / _trace_inv(info[:, 3:, 3:])
            kappa = 3.0 / (2.0 * _trace_inv(info[:, :3, :3]))
    else:
        c, s = np.cos(meas[:, 2]), np.sin(meas[:, 2])
        R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
        t = meas[:, :2]
        with np.errstate(all="ignore"):
            tau = 2.0 / _trace_inv(info[:, :2, :2])
        kappa = info[:, 2, 2].copy()
    bad = ~(np.isfinite(tau) & np.isfinite(kappa) & (tau > 0) & (kappa > 0))
    if np.any(bad):
        e = int(np.argmax(bad))
        raise ProblemError(f"edge {ij[e, 0]}->{ij[e, 1]}: its information gives no positive SE-Sync "
                           f"weights (kappa={kappa[e]:.3g}, tau={tau[e]:.3g})")
    return SESyncProblem(dim, ids, I, J, np.ascontiguousarray(R), np.ascontiguousarray(t), kappa, tau)


# ---------------------------------------------------------------------------------------------
# Objective, in numpy and as a GTSAM factor graph
# ---------------------------------------------------------------------------------------------
def objective(P: SESyncProblem, R: np.ndarray, t: np.ndarray) -> float:
    """``f(t, R)`` (report eq. 10); ``R`` (n, r, d) with blocks in St(d, r) (``SO(d)`` when r = d),
    ``t`` (n, r)."""
    Ri = R[P.i]
    Er = R[P.j] - Ri @ P.R
    Et = t[P.j] - t[P.i] - np.einsum("ers,es->er", Ri, P.t)
    return float(np.sum(P.kappa * np.sum(Er**2, axis=(1, 2))) + np.sum(P.tau * np.sum(Et**2, axis=1)))


def euclidean_gradient(P: SESyncProblem, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(df/dR, df/dt)`` at ``(R, t)``: arrays shaped like ``R`` and ``t``."""
    Ri = R[P.i]
    Er = R[P.j] - Ri @ P.R
    Et = t[P.j] - t[P.i] - np.einsum("ers,es->er", Ri, P.t)
    k = 2.0 * P.kappa[:, None, None]
    w = 2.0 * P.tau[:, None]
    gR = np.zeros_like(R)
    np.add.at(gR, P.j, k * Er)
    np.add.at(gR, P.i, -k * Er @ P.R.transpose(0, 2, 1) - (w * Et)[:, :, None] * P.t[:, None, :])
    gt = np.zeros_like(t)
    np.add.at(gt, P.j, w * Et)
    np.add.at(gt, P.i, -w * Et)
    return gR, gt


def _rot_mask(d: int) -> np.ndarray:
    """Entries of GTSAM's column-major ``vec`` of a (d+1)x(d+1) pose matrix: 1 rotation, 2 translation,
    0 the constant last row."""
    M = np.zeros((d + 1, d + 1), dtype=int)
    M[:d, :d] = 1
    M[:d, d] = 2
    return M.T.ravel()


def sesync_graph(P: SESyncProblem) -> gtsam.NonlinearFactorGraph:
    """SE-Sync's objective as GTSAM factors on the keys ``P.ids``: ``FrobeniusBetweenFactorPose{2,3}``,
    error ``vec(T_j - T_i T~)``, precision ``2 kappa`` on its rotation entries and ``2 tau`` on its
    translation entries, so that ``graph.error(values) = f`` (GTSAM's error is ``0.5 sum p r^2``).
    Edges with the same weights share one noise model."""
    mask = _rot_mask(P.d)
    factor = gtsam.FrobeniusBetweenFactorPose3 if P.d == 3 else gtsam.FrobeniusBetweenFactorPose2
    graph = gtsam.NonlinearFactorGraph()
    models: dict[tuple[float, float], object] = {}
    add = graph.add
    ki, kj = P.ids[P.i].tolist(), P.ids[P.j].tolist()
    if P.d == 3:
        poses = [gtsam.Pose3(gtsam.Rot3(R), t) for R, t in zip(P.R, P.t)]
    else:
        poses = [gtsam.Pose2(x, y, th) for (x, y), th in zip(P.t.tolist(), np.arctan2(P.R[:, 1, 0], P.R[:, 0, 0]).tolist())]
    for i, j, T, kappa, tau in zip(ki, kj, poses, P.kappa.tolist(), P.tau.tolist()):
        model = models.get((kappa, tau))
        if model is None:
            prec = np.where(mask == 1, 2.0 * kappa, np.where(mask == 2, 2.0 * tau, 1.0))
            model = models[(kappa, tau)] = gtsam.noiseModel.Diagonal.Precisions(prec)
        add(factor(i, j, T, model))
    return graph


def _pose(d: int, R: np.ndarray, t: np.ndarray):
    if d == 3:
        return gtsam.Pose3(gtsam.Rot3(R), np.asarray(t, float))
    return gtsam.Pose2(float(t[0]), float(t[1]), float(np.arctan2(R[1, 0], R[0, 0])))


def poses_to_arrays(P: SESyncProblem, values: gtsam.Values) -> tuple[np.ndarray, np.ndarray]:
    """``(R (n, d, d), t (n, d))`` of the poses ``P.ids`` in ``values``."""
    if values.size() == P.n and np.array_equal(np.asarray(values.keys(), dtype=np.int64), P.ids):
        if P.d == 3:  # rows [R (row-major), t], in key order
            A = gtsam.utilities.extractPose3(values)
            return A[:, :9].reshape(-1, 3, 3), A[:, 9:].copy()
        xyt = gtsam.utilities.extractPose2(values)
    elif P.d == 3:
        T = np.array([values.atPose3(int(k)).matrix() for k in P.ids])
        return T[:, :3, :3].copy(), T[:, :3, 3].copy()
    else:
        xyt = np.array([[p.x(), p.y(), p.theta()] for p in (values.atPose2(int(k)) for k in P.ids)])
    c, s = np.cos(xyt[:, 2]), np.sin(xyt[:, 2])
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2), xyt[:, :2].copy()


def arrays_to_values(P: SESyncProblem, R: np.ndarray, t: np.ndarray) -> gtsam.Values:
    values = gtsam.Values()
    insert = values.insert
    if P.d == 3:
        pose, rot = gtsam.Pose3, gtsam.Rot3
        for key, Rk, tk in zip(P.ids.tolist(), R, t):
            insert(key, pose(rot(Rk), tk))
    else:
        theta = np.arctan2(R[:, 1, 0], R[:, 0, 0])
        for key, (x, y), th in zip(P.ids.tolist(), t.tolist(), theta.tolist()):
            insert(key, gtsam.Pose2(x, y, th))
    return values


# ---------------------------------------------------------------------------------------------
# Chordal initialisation and translation recovery
# ---------------------------------------------------------------------------------------------
def project_to_SOd(M: np.ndarray) -> np.ndarray:
    """Nearest rotations (Frobenius norm) to a stack of d x d matrices."""
    U, _, Vt = np.linalg.svd(M)
    D = np.ones(M.shape[:-1])
    D[..., -1] = np.sign(np.linalg.det(U @ Vt))
    D[D == 0] = 1.0
    return (U * D[..., None, :]) @ Vt


def recover_translations(P: SESyncProblem, R: np.ndarray, t0=None) -> np.ndarray:
    """Optimal translations for rotations ``R`` (report eq. 21: ``t = -R V^T L(W^tau)^+``), shifted so
    that pose 0 is at ``t0`` (default: the origin)."""
    d, n = P.d, P.n
    r = R.shape[1]
    RT = R.transpose(0, 2, 1).reshape(n * d, r)  # R^T, (dn, r)
    y = P.V() @ RT
    t = np.zeros((n, r))
    t[1:] = -P.laplacian_factor().solve(np.asarray(y[1:]))
    if t0 is not None:
        t += np.asarray(t0, float) - t[0]
    return t


def chordal_initialization(P: SESyncProblem, R0=None, t0=None) -> tuple[np.ndarray, np.ndarray]:
    """SE-Sync's chordal initialisation (report Sec. 4.1, as in its code): the rotation-only problem
    ``min sum kappa ||R_j - R_i R~||_F^2`` over unconstrained d x d matrices with pose 0 held at ``R0``
    (linear least squares), each block projected to SO(d), then the optimal translations
    ``min sum tau ||t_j - t_i - R_i t~||^2`` with pose 0 at ``t0``. Both linear problems are solved by
    GTSAM (a Gaussian factor graph, one factor per edge, multifrontal elimination).

    The rows of the unknown matrices do not interact (``R_j - R_i R~`` acts on each row alone): row
    ``r`` of every ``R_k`` solves the same sparse system with d x d blocks (``R~^T`` and ``I``), whose
    only right-hand side is pose 0's row ``r``. So in 3D one graph of 3 x 3 blocks is built and solved
    three times, one anchor row at a time (a third of the cost of one solve with the 9 x 9 blocks of
    ``vec(R_k)``, as measured on torus3D); in 2D the second row of the solution is the first times
    ``[[0, 1], [-1, 0]]`` (2D rotations commute, and pose 0's second row is its first times that
    matrix), so one solve gives both. The solution is the same as the joint solve's."""
    d, n, m = P.d, P.n, P.m
    R0 = np.eye(d) if R0 is None else np.asarray(R0, float)
    t0 = np.zeros(d) if t0 is None else np.asarray(t0, float)
    if n <= DENSE_CHORDAL_MAX_POSES:
        return _chordal_dense(P, R0, t0)
    keys = P.ids.tolist()
    ki, kj = P.ids[P.i].tolist(), P.ids[P.j].tolist()
    sk = np.sqrt(P.kappa)
    # Row r of every R_k (as a column y_k): residual sqrt(kappa) (y_j - R~^T y_i), y_0 = row r of R0.
    Ai = -sk[:, None, None] * P.R.transpose(0, 2, 1)
    Aj = sk[:, None, None] * np.eye(d)
    w = np.sqrt(1e6 * float(P.kappa.max()))
    base, order = _pair_graph(ki, kj, Ai, Aj, np.zeros((m, d)))
    rows = range(d) if d == 3 else range(1)
    Y = np.stack([_solve_anchored(base, order, keys[0], w, R0[r]).reshape(n, d) for r in rows], axis=1)
    if d == 2:
        Y = np.concatenate([Y, (Y[:, 0, ::-1] * [-1.0, 1.0])[:, None, :]], axis=1)
    R = project_to_SOd(Y)
    R[0] = R0
    # Translations: residual sqrt(tau) (t_j - t_i - R_i t~).
    st = np.sqrt(P.tau)
    b = st[:, None] * np.einsum("eab,eb->ea", R[P.i], P.t)
    I = np.eye(d)
    w = np.sqrt(1e6 * float(P.tau.max()))
    base, order = _pair_graph(ki, kj, -st[:, None, None] * I, st[:, None, None] * I, b)
    t = _solve_anchored(base, order, keys[0], w, t0).reshape(n, d)
    t += t0 - t[0]
    return R, t


#: Up to this many poses :func:`chordal_initialization` solves its normal equations densely with
#: numpy (3n x 3n at most: a millisecond) instead of building GTSAM factor graphs (relnav's maps and
#: smallGrid3D are this small; the GTSAM set-up costs more than the solve there).
DENSE_CHORDAL_MAX_POSES = 200


def _chordal_dense(P: SESyncProblem, R0: np.ndarray, t0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`chordal_initialization` by dense normal equations (same least-squares problems).

    Rotations: with ``B = R~^T``, edge ``e`` adds ``kappa I`` to blocks (i, i) and (j, j), ``-kappa R~``
    to (i, j) and ``-kappa R~^T`` to (j, i) (the Hessian of ``kappa ||y_j - B y_i||^2`` over the
    stacked rows ``y``); the anchor adds ``w I`` at (0, 0) with right-hand side ``w R0^T``, whose
    column r is pose 0's row r: one solve gives every row, ``R_k = Y_k^T``. Translations: the
    weighted Laplacian ``sum tau`` with right-hand side ``+tau R_i t~`` at j and ``-tau R_i t~`` at i."""
    d, n = P.d, P.n
    k = P.kappa[:, None, None]
    Hb = np.zeros((n, n, d, d))
    I = np.eye(d)
    np.add.at(Hb, (P.i, P.i), k * I)
    np.add.at(Hb, (P.j, P.j), k * I)
    np.add.at(Hb, (P.i, P.j), -k * P.R)
    np.add.at(Hb, (P.j, P.i), -k * P.R.transpose(0, 2, 1))
    w = 1e6 * float(P.kappa.max())
    Hb[0, 0] += w * I
    H = Hb.transpose(0, 2, 1, 3).reshape(n * d, n * d)
    rhs = np.zeros((n * d, d))
    rhs[:d] = w * R0.T
    Y = np.linalg.solve(H, rhs).reshape(n, d, d)
    R = project_to_SOd(Y.transpose(0, 2, 1))
    R[0] = R0
    L = np.zeros((n, n))
    np.add.at(L, (P.i, P.i), P.tau)
    np.add.at(L, (P.j, P.j), P.tau)
    np.add.at(L, (P.i, P.j), -P.tau)
    np.add.at(L, (P.j, P.i), -P.tau)
    b = P.tau[:, None] * np.einsum("eab,eb->ea", R[P.i], P.t)
    rhs = np.zeros((n, d))
    np.add.at(rhs, P.j, b)
    np.add.at(rhs, P.i, -b)
    wt = 1e6 * float(P.tau.max())
    L[0, 0] += wt
    rhs[0] += wt * t0
    t = np.linalg.solve(L, rhs)
    t += t0 - t[0]
    return R, t


def _pair_graph(ki, kj, Ai, Aj, b) -> tuple[gtsam.GaussianFactorGraph, gtsam.Ordering]:
    """The Gaussian factor graph ``sum_e ||Ai[e] x_ki[e] + Aj[e] x_kj[e] - b[e]||^2`` (one
    JacobianFactor per pair) and its COLAMD ordering."""
    unit = gtsam.noiseModel.Unit.Create(b.shape[1])
    gfg = gtsam.GaussianFactorGraph()
    add, factor = gfg.add, gtsam.JacobianFactor
    for i, j, A, B, r in zip(ki, kj, Ai, Aj, b):
        add(factor(i, A, j, B, r, unit))
    return gfg, gtsam.Ordering.ColamdGaussianFactorGraph(gfg)


def _solve_anchored(base, order, k0, w0, x0) -> np.ndarray:
    """Least squares of ``base`` plus ``w0^2 ||x_k0 - x0||^2`` (multifrontal Cholesky in ``order``):
    the solution stacked in key order."""
    q = len(x0)
    gfg = gtsam.GaussianFactorGraph()
    gfg.push_back(base)
    gfg.add(gtsam.JacobianFactor(k0, w0 * np.eye(q), w0 * np.asarray(x0, float), gtsam.noiseModel.Unit.Create(q)))
    return gfg.optimize(order).vector()


# ---------------------------------------------------------------------------------------------
# Local optimisation of f with GTSAM
# ---------------------------------------------------------------------------------------------
def anchored_sesync_graph(P: SESyncProblem, values: gtsam.Values) -> gtsam.NonlinearFactorGraph:
    """:func:`sesync_graph` plus a prior on pose 0 at its value in ``values`` (the gauge; its residual
    is zero at every optimum, so it does not change f*). Its precision is ``P.scale()``, the largest
    per-pose weight of the problem: enough to fix the gauge, and no more (a prior 1e6 times stiffer
    made the Newton systems of long chains, ais2klinik, too ill-conditioned for Cholesky)."""
    g = sesync_graph(P)
    k0 = int(P.ids[0])
    w = P.scale()
    if P.d == 3:
        g.add(gtsam.PriorFactorPose3(k0, values.atPose3(k0), gtsam.noiseModel.Isotropic.Precision(6, w)))
    else:
        g.add(gtsam.PriorFactorPose2(k0, values.atPose2(k0), gtsam.noiseModel.Isotropic.Precision(3, w)))
    return g


def riemannian_gradient(P: SESyncProblem, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gradient of f on SE(d)^n at ``(R, t)``: ``(gR - R Sym(R^T gR), gt)``."""
    gR, gt = euclidean_gradient(P, R, t)
    A = R.transpose(0, 2, 1) @ gR
    return gR - R @ (0.5 * (A + A.transpose(0, 2, 1))), gt


def refine(P: SESyncProblem, values: gtsam.Values, max_iterations: int = 30,
           graph: gtsam.NonlinearFactorGraph | None = None, gtol: float = 1e-7, ftol: float = 1e-7,
           verbose: bool = False) -> tuple[gtsam.Values, int]:
    """Minimise SE-Sync's objective from ``values`` towards a first-order critical point (the
    certificate is valid at any point, and tight at a critical one): damped Riemannian Newton with
    GTSAM's linear algebra. Each step solves GTSAM's Gauss-Newton system of
    :func:`anchored_sesync_graph` plus, per pose, the curvature of the rotation retraction that
    Gauss-Newton leaves out (f is quadratic in the matrix entries; along ``R Exp(w)`` its second-order
    term is ``0.5 <df/dR, R [w]^2>``, i.e. the Hessian block ``A - tr(A) I`` with
    ``A = Sym(R^T df/dR)`` in 3D, ``-tr(A)`` in 2D), plus ``mu I`` (Levenberg) when the Newton system is
    not positive definite or its step does not lower f. Pure Newton converges quadratically (2-4 steps
    on most benchmarks) where GTSAM's Gauss-Newton on these factors converges only linearly.

    Damping: none while pure Newton works; else from ``1e-16 * scale``, eight times more per failed
    attempt, a quarter on success (not back to none: the next pure attempt would fail again, one
    solve wasted per iteration). Stops when ``||grad f|| <= gtol * scale``; when f has converged to
    rounding (a step lowering it by less than 1e-13 of it, or none changing it by more); when a step
    that was hardly damped (``mu <= 1e-10 scale``) lowered f by less than ``ftol`` of it (Newton's
    progress has become linear: ais2klinik's nearly flat directions, where each further digit of f
    costs several solves); or after ``max_iterations``. The elimination ordering (COLAMD) is computed
    once."""
    g = anchored_sesync_graph(P, values) if graph is None else graph
    d = P.d
    q = 6 if d == 3 else 3
    scale = P.scale()
    floor = 1e-16 * scale
    f = g.error(values)
    mu = 0.0
    it = 0
    eye = np.eye(q)
    keys = P.ids.tolist()
    zero = np.zeros(q)
    order = None
    for it in range(1, max_iterations + 1):
        R, t = poses_to_arrays(P, values)
        rg, gt = riemannian_gradient(P, R, t)
        if verbose:
            print(f"refine {it}: f {f!r} |grad R| {np.linalg.norm(rg):.3g} |grad t| {np.linalg.norm(gt):.3g} mu {mu:.3g}")
        if np.sqrt(np.sum(rg**2) + np.sum(gt**2)) <= gtol * scale:
            break
        gR, _ = euclidean_gradient(P, R, t)
        A = R.transpose(0, 2, 1) @ gR
        A = 0.5 * (A + A.transpose(0, 2, 1))
        tr = np.trace(A, axis1=1, axis2=2)
        lin = g.linearize(values)
        if order is None:
            order = gtsam.Ordering.ColamdGaussianFactorGraph(lin)
        H = np.zeros((P.n, q, q))
        if d == 3:
            H[:, :3, :3] = A - tr[:, None, None] * np.eye(3)
        else:
            H[:, 2, 2] = -tr
        rounding = 1e-13 * abs(f)
        while True:
            gfg = lin.clone()
            add, hessian = gfg.add, gtsam.HessianFactor
            for k, Hk in zip(keys, H + mu * eye):
                add(hessian(k, Hk, zero, 0.0))
            try:
                new = values.retract(gfg.optimize(order))
                f_new = g.error(new)
            except RuntimeError:  # indefinite Newton system: damp more
                f_new = np.inf
            if f_new <= f:
                decrease = f - f_new
                values, f = new, f_new
                if decrease <= rounding or (decrease <= ftol * abs(f) and mu <= 1e-10 * scale):
                    return values, it
                if mu > 4.0 * floor:
                    mu /= 4.0
                break
            if f_new <= f + rounding:  # f at its minimum to rounding
                return values, it
            mu = max(8.0 * mu, floor)
            if mu > 1e-2 * scale:  # no step lowers f: at a critical point up to rounding
                return values, it
    return values, it


# ---------------------------------------------------------------------------------------------
# The certificate
# ---------------------------------------------------------------------------------------------
class Certificate:
    """Result of the optimality check at rotations ``R`` (translations eliminated).

    ``objective`` = F(R) = f(t(R), R); ``lower_bound`` = tr(Lambda) + dn min(lambda_min, 0), a lower
    bound on the global optimum f*; ``suboptimality_bound`` = objective - lower_bound (>= f - f*);
    ``duality_gap`` = objective - tr(Lambda) (SE-Sync's; zero up to rounding since tr(Lambda) = F(R));
    ``gradient_norm`` = ||grad F(R)||_F = ||2 R S||_F (zero at a critical point)."""

    def __init__(self, certified: bool, objective: float, lambda_min: float, tolerance: float, scale: float,
                 trace_lambda: float, lower_bound: float, suboptimality_bound: float, duality_gap: float,
                 gradient_norm: float, eigenvector: np.ndarray | None, time_s: float):
        self.certified = certified
        self.objective = objective
        self.lambda_min = lambda_min
        self.tolerance = tolerance
        self.scale = scale
        self.trace_lambda = trace_lambda
        self.lower_bound = lower_bound
        self.suboptimality_bound = suboptimality_bound
        self.duality_gap = duality_gap
        self.gradient_norm = gradient_norm
        self.eigenvector = eigenvector
        self.time_s = time_s

    @property
    def relative_suboptimality(self) -> float:
        return self.suboptimality_bound / max(abs(self.objective), np.finfo(float).tiny)

    def summary(self) -> dict:
        return {k: (bool(v) if k == "certified" else float(v)) for k, v in (
            ("certified", self.certified), ("objective", self.objective), ("lambda_min", self.lambda_min),
            ("tolerance", self.tolerance), ("scale", self.scale), ("lower_bound", self.lower_bound),
            ("suboptimality_bound", self.suboptimality_bound), ("duality_gap", self.duality_gap),
            ("gradient_norm", self.gradient_norm), ("time_s", self.time_s))}


def lagrange_multipliers(P: SESyncProblem, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(Lambda blocks (n, d, d), optimal t, Euclidean gradient dF/dR)`` at rotations ``R``
    (report eq. 119): ``Lambda_i = Sym((Q R^T)_i R_i)`` with ``(R Q)_i = 0.5 df/dR_i`` at ``t = t(R)``."""
    t = recover_translations(P, R)
    gR, _ = euclidean_gradient(P, R, t)
    A = 0.5 * gR.transpose(0, 2, 1) @ R  # (Q R^T)_i R_i, (n, d, d)
    return 0.5 * (A + A.transpose(0, 2, 1)), t, gR


def _block_diag(blocks: np.ndarray) -> sp.csr_matrix:
    n, d, _ = blocks.shape
    r = (np.arange(n)[:, None, None] * d + np.arange(d)[None, :, None]).repeat(d, axis=2)
    c = (np.arange(n)[:, None, None] * d + np.arange(d)[None, None, :]).repeat(d, axis=1)
    return sp.csr_matrix((blocks.ravel(), (r.ravel(), c.ravel())), shape=(n * d, n * d))


class _ShiftedInverse:
    """The sparse symmetric matrix ``K_sigma = [[L_red, V_red], [V_red^T, C - Lambda - sigma I]]`` (its
    Schur complement in ``L_red`` is ``S - sigma I``), factored without pivoting (SuperLU, symmetric
    mode): ``solve(b) = (S - sigma I)^{-1} b``, and ``negative`` = the number of negative pivots = the
    number of eigenvalues of ``S`` below ``sigma`` (Sylvester's law of inertia and Haynsworth's
    inertia additivity, ``L_red`` being positive definite)."""

    def __init__(self, P: SESyncProblem, Lam: sp.csr_matrix, sigma: float):
        P.laplacian_factor()
        Lred = P._cache["Lfull"][1:, 1:]
        Vred = P.V()[1:]
        self.dn = P.d * P.n
        self.n1 = P.n - 1
        K = sp.bmat([[Lred, Vred], [Vred.T, P.C() - Lam - sigma * sp.identity(self.dn)]], format="csc")
        self.lu = sla.splu(K, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                           options=dict(SymmetricMode=True))
        self.symmetric = bool(np.array_equal(self.lu.perm_r, self.lu.perm_c))
        self.negative = int(np.sum(self.lu.U.diagonal() < 0)) if self.symmetric else -1

    def solve(self, b):
        b = np.asarray(b, float)
        rhs = np.zeros((self.n1 + self.dn,) + b.shape[1:])
        rhs[self.n1:] = b
        return self.lu.solve(rhs)[self.n1:]

    def operator(self) -> sla.LinearOperator:
        return sla.LinearOperator((self.dn, self.dn), matvec=self.solve, dtype=float)


def certificate(P: SESyncProblem, R: np.ndarray, eta: float = ETA) -> Certificate:
    """The SE-Sync optimality check at rotations ``R`` (n, d, d) (see the module docstring).

    ``S = Q - Lambda`` is positive semidefinite within ``tol = eta * scale`` exactly when ``K_{-tol}``
    has no negative pivot (:class:`_ShiftedInverse`); ``lambda_min(S)`` and its eigenvector then come
    from ``eigsh`` in shift-invert mode at ``-tol`` (no eigenvalue lies below it, so the nearest ones
    are the smallest). Otherwise ``lambda_min`` is bracketed by bisection on the inertia (it lies
    above ``-max_i ||Lambda_i||``, as ``S >= -Lambda``) and then found by shift-invert at the bracket's
    lower end."""
    t0 = time.perf_counter()
    d, n = P.d, P.n
    dn = d * n
    Lam_blocks, t, gR = lagrange_multipliers(P, R)
    Lam = _block_diag(Lam_blocks)
    F = objective(P, R, t)
    tr_lam = float(np.trace(Lam_blocks, axis1=1, axis2=2).sum())
    rgrad = gR - R @ (2.0 * Lam_blocks)  # = 2 (R S)_i
    scale = P.scale()
    tol = eta * scale

    def S_product(x):
        return P.Q_product(x) - Lam @ x

    S_op = sla.LinearOperator((dn, dn), matvec=S_product, matmat=S_product, dtype=float)
    rng = np.random.default_rng(0)
    k = min(d + 1, dn - 1)
    K = _ShiftedInverse(P, Lam, -tol)
    if K.negative < 0:  # SuperLU pivoted after all: inertia unknown, use the eigenvalues alone
        w, vecs = sla.eigsh(S_op, k=k, sigma=-tol, which="LM", OPinv=K.operator(), v0=rng.standard_normal(dn))
        w2, v2 = sla.eigsh(S_op, k=1, which="SA", tol=1e-8, maxiter=20 * dn, v0=rng.standard_normal(dn))
        w, vecs = np.concatenate([w, w2]), np.column_stack([vecs, v2])
        kmin = int(np.argmin(w))
        lam_min, v = float(w[kmin]), vecs[:, kmin]
    elif K.negative == 0:
        w, vecs = sla.eigsh(S_op, k=k, sigma=-tol, which="LM", OPinv=K.operator(), v0=rng.standard_normal(dn))
        kmin = int(np.argmin(w))
        lam_min, v = float(w[kmin]), vecs[:, kmin]
    else:
        hi = -tol
        lo = -(float(np.max(np.abs(np.linalg.eigvalsh(Lam_blocks)))) + 2.0 * tol)
        Klo = _ShiftedInverse(P, Lam, lo)
        while Klo.negative > 0:  # rounding: move further down
            lo = 2.0 * lo
            Klo = _ShiftedInverse(P, Lam, lo)
        for _ in range(60):
            if hi - lo <= 0.05 * abs(hi):
                break
            mid = -np.sqrt(lo * hi) if hi < 0 else 0.5 * (lo + hi)
            Kmid = _ShiftedInverse(P, Lam, mid)
            if Kmid.negative > 0:
                hi = mid
            else:
                lo, Klo = mid, Kmid
        w, vecs = sla.eigsh(S_op, k=1, sigma=lo, which="LM", OPinv=Klo.operator(), v0=rng.standard_normal(dn))
        lam_min, v = float(w[0]), vecs[:, 0]
    lower = tr_lam + dn * min(lam_min, 0.0)
    return Certificate(
        certified=bool(lam_min >= -tol), objective=F, lambda_min=lam_min, tolerance=tol, scale=scale,
        trace_lambda=tr_lam, lower_bound=lower, suboptimality_bound=max(F - lower, 0.0),
        duality_gap=F - tr_lam, gradient_norm=float(np.linalg.norm(rgrad)),
        eigenvector=v, time_s=time.perf_counter() - t0)


# ---------------------------------------------------------------------------------------------
# Escape and the whole check
# ---------------------------------------------------------------------------------------------
def shonan_rotations(P: SESyncProblem, p_max: int = 10) -> np.ndarray:
    """Rotations from GTSAM's Shonan averaging of the rotation measurements alone (weights ``kappa``:
    isotropic sigma ``1 / sqrt(2 kappa)``, so that its cost is ``sum kappa ||R_j - R_i R~||_F^2``), which
    certifies its own global optimum by a Riemannian staircase. Returned with pose 0 at the identity."""
    d = P.d
    params = gtsam.LevenbergMarquardtParams.CeresDefaults()
    if d == 3:
        ms = [gtsam.BinaryMeasurementRot3(int(P.i[e]), int(P.j[e]), gtsam.Rot3(P.R[e]),
                                          gtsam.noiseModel.Isotropic.Sigma(3, 1.0 / np.sqrt(2 * P.kappa[e])))
              for e in range(P.m)]
        sa = gtsam.ShonanAveraging3(ms, gtsam.ShonanAveragingParameters3(params))
        vals, _ = sa.run(sa.initializeRandomly(), d, max(p_max, d + 1))
        R = np.array([vals.atRot3(k).matrix() for k in range(P.n)])
    else:  # ShonanAveraging2 takes Pose2 factors and keeps their rotation part and its sigma
        fs = [gtsam.BetweenFactorPose2(int(P.i[e]), int(P.j[e]), _pose(2, P.R[e], P.t[e]),
                                       gtsam.noiseModel.Diagonal.Sigmas(np.array([1.0, 1.0, 1.0 / np.sqrt(2 * P.kappa[e])])))
              for e in range(P.m)]
        sa = gtsam.ShonanAveraging2(fs, gtsam.ShonanAveragingParameters2(params))
        vals, _ = sa.run(sa.initializeRandomly(), d, max(p_max, d + 1))
        R = np.array([vals.atRot2(k).matrix() for k in range(P.n)])
    return R[0].T[None] @ R


class CertifyResult:
    """``values``: the SE-Sync critical point that was checked (poses ``P.ids``); ``certificate``: its
    check; ``start_objective``: f at the given poses; ``escaped``: whether the Shonan escape was needed
    and gave the certified point; ``attempts``: every check made, in order."""

    def __init__(self, values: gtsam.Values, certificate: Certificate, start_objective: float, iterations: int,
                 escaped: bool, attempts: list[Certificate], time_s: float):
        self.values = values
        self.certificate = certificate
        self.start_objective = start_objective
        self.iterations = iterations
        self.escaped = escaped
        self.attempts = attempts
        self.time_s = time_s


def certify(P: SESyncProblem, values: gtsam.Values, escape: bool = True, eta: float = ETA,
            starts=()) -> CertifyResult:
    """Minimise SE-Sync's objective from ``values`` (:func:`refine`) and check the critical point
    (:func:`certificate`); when it is not certified and ``escape``, restart from Shonan-averaged
    rotations (:func:`shonan_rotations`) with their optimal translations, pose 0 where it was, and
    check again. The lower of the two is returned. ``starts``: other candidate poses (e.g. the
    chordal initialisation, which is SE-Sync's own); the refinement starts from the candidate with
    the lowest SE-Sync objective (cubicle: the chordal initialisation, 835 against 2568 at the
    result of LM on the file's anisotropic weights, f* = 717: 4 Newton steps instead of 11)."""
    t0 = time.perf_counter()
    R0, tr0 = poses_to_arrays(P, values)
    f0 = objective(P, R0, tr0)
    start, f_start = values, f0
    for v in starts:
        fv = objective(P, *poses_to_arrays(P, v))
        if fv < f_start:
            start, f_start = v, fv
    vals, iters = refine(P, start)
    R, _ = poses_to_arrays(P, vals)
    cert = certificate(P, R, eta)
    attempts = [cert]
    escaped = False
    if not cert.certified and escape:
        Rs = R[0][None] @ shonan_rotations(P)
        ts = recover_translations(P, Rs, poses_to_arrays(P, vals)[1][0])
        vals2, it2 = refine(P, arrays_to_values(P, Rs, ts))
        R2, _ = poses_to_arrays(P, vals2)
        cert2 = certificate(P, R2, eta)
        attempts.append(cert2)
        iters += it2
        if cert2.objective < cert.objective:
            vals, cert, escaped = vals2, cert2, True
    return CertifyResult(vals, cert, f0, iters, escaped, attempts, time.perf_counter() - t0)

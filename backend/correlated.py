"""Consecutive odometry edges with correlated errors: the Markov factorisation and its GTSAM factor.

The front end's edge ``c`` from node ``i`` to node ``j`` has an additive 4-DoF error
``e_c = z_c - x_c`` over ``[x, y, z, yaw]`` (x, y, z in N_i; m, rad) with covariance ``Sigma_c``
(``backend/graph.py``), and optionally ``C_c = E[e_c e_p^T]``, the cross-covariance with the
previous edge ``p`` (node ``h`` -> ``i``; ``Edge.cross_covariance``). Only consecutive edges are
specified, so the back end completes the joint density with the first-order (Markov) model
(shared/MODEL.md Part II, "Correlated consecutive edges"):

    e_c = A_c e_p + w_c,   A_c = C_c Sigma_p^-1,   w_c ~ N(0, Q_c),   Q_c = Sigma_c - C_c Sigma_p^-1 C_c^T,

the ``w`` independent, so ``p(e_1 .. e_n) = p(e_1) prod_c p(e_c | e_p)``: exact for every
``Sigma_c`` and ``C_c``, and the maximum-entropy Gaussian with those blocks (its precision is
block-tridiagonal, Dempster's covariance selection); edges two or more apart are correlated only
through the chain (``E[e_c e_{p'}^T] = A_c C_p``).

Through the poses, in GTSAM's Pose3 tangent ``[omega, v]`` (as ``backend/graph.py``): the
between error ``xi_c(X_i, X_j) = Log(z_c^-1 X_i^-1 X_j)`` is ``-J_c e_c`` to first order
(``J_c = J(yaw_c)``: ``omega = [0, 0, dyaw]``, ``v = Rz(yaw_c)^T dt``), and
``e_p = -J_p^+ xi_p`` with the left inverse ``J_p^+`` (``dt = Rz(yaw_p) v``, ``dyaw = omega_z``). So
the factor of edge c is over the three poses ``(h, i, j)``:

    rho_c = xi_c(X_i, X_j) - B_c xi_p(X_h, X_i),   B_c = J_c A_c J_p^+,
    rho_c ~ N(0, Q6_c),   Q6_c = J_c Q_c J_c^T + diag(s_rp^2, s_rp^2, 0, 0, 0, 0)

(roll and pitch of edge c held by ``s_rp`` as in every edge). Jacobians: ``d rho / dX_h = -B H^p_h``,
``d rho / dX_i = H^c_i - B H^p_i``, ``d rho / dX_j = H^c_j`` with ``H`` GTSAM's own
``BetweenFactorPose3`` Jacobians (``tests/test_backend_correlated.py`` checks them against finite
differences of :func:`residual`, an independent numpy implementation).

GTSAM representation (:meth:`CorrelatedEdge.container`): a ``gtsam.LinearContainerFactor`` holding the
whitened linearisation of ``rho_c`` at a point; it is exact at that point (value and Jacobian) and
invariant to any rigid motion of the three poses together (``Log(X^-1 G X) = Ad(X^-1) Log(G)``), so
it only needs relinearising when the poses move relative to where it was built. The owners
relinearise it: :meth:`backend.graph.PoseGraph.optimize` iterates LM and relinearisation to a fixed
point (a stationary point of the nonlinear cost), :meth:`~backend.graph.PoseGraph.marginals`
relinearises at the estimate first, iSAM2 (:mod:`backend.incremental`) replaces the factors that
moved when it is idle. A ``gtsam.CustomFactor`` with the same residual (:meth:`custom_factor`) is
the reference in the tests and the benchmark; it costs a Python call per linearisation (measured
42 us, against 3 us for a ``BetweenFactorPose3`` and 5 us for the container).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from shared.geometry import rot_z, se3_inv, se3_log

__all__ = ["CorrelationError", "markov_terms", "markov_terms_batch", "tangent_map", "tangent_pinv", "tangent_terms", "between_error",
           "residual", "CorrelatedEdge", "build_containers", "pose_arrays", "moved"]

#: Smallest eigenvalue allowed for ``Sigma_c^-1/2 Q_c Sigma_c^-1/2`` (1 - the largest squared
#: canonical correlation of the two edges): below it the pair is treated as independent.
MIN_CONDITIONAL = 1e-6


class CorrelationError(ValueError):
    """A cross-covariance that does not fit the two edges' covariances (the reason is in the text)."""


def markov_terms_batch(cov_prev, cov, cross, min_conditional: float = MIN_CONDITIONAL):
    """Vectorised :func:`markov_terms` over (k, 4, 4) stacks: ``(A, Q, lam)`` with ``lam`` (k,) the
    smallest eigenvalue of ``Sigma^-1/2 Q Sigma^-1/2`` (``-inf`` where a covariance is not positive
    definite); the pair is usable where ``lam >= min_conditional``."""
    Sp = np.asarray(cov_prev, float).reshape(-1, 4, 4)
    S = np.asarray(cov, float).reshape(-1, 4, 4)
    C = np.asarray(cross, float).reshape(-1, 4, 4)
    Sp = 0.5 * (Sp + np.swapaxes(Sp, 1, 2))
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    k = len(S)
    lam = np.full(k, -np.inf)
    A = np.zeros((k, 4, 4))
    Q = S.copy()
    try:  # the common case: every covariance positive definite
        np.linalg.cholesky(Sp)
        np.linalg.cholesky(S)
        pd = np.ones(k, bool)
    except np.linalg.LinAlgError:
        pd = (np.linalg.eigvalsh(Sp)[:, 0] > 0) & (np.linalg.eigvalsh(S)[:, 0] > 0)
    if pd.any():
        Lp = np.linalg.cholesky(Sp[pd])
        L = np.linalg.cholesky(S[pd])
        Ct = np.swapaxes(C[pd], 1, 2)
        A[pd] = np.swapaxes(np.linalg.solve(Sp[pd], Ct), 1, 2)  # C Sigma_p^-1 (Sigma_p symmetric)
        Qp = S[pd] - A[pd] @ Ct
        Q[pd] = 0.5 * (Qp + np.swapaxes(Qp, 1, 2))
        # R = L^-1 C Lp^-T: its singular values are the canonical correlations; I - R R^T = L^-1 Q L^-T
        R = np.linalg.solve(L, np.swapaxes(np.linalg.solve(Lp, Ct), 1, 2))
        lam[pd] = np.linalg.eigvalsh(np.eye(4) - R @ np.swapaxes(R, 1, 2))[:, 0]
    return A, Q, lam


def _check(lam: float, min_conditional: float = MIN_CONDITIONAL) -> None:
    if lam == -np.inf:
        raise CorrelationError("an edge covariance is not positive definite")
    if not lam >= min_conditional:
        rho = float(np.sqrt(max(0.0, 1.0 - lam)))
        raise CorrelationError(f"cross-covariance with the previous edge has canonical correlation {rho:.6g} "
                               f"(joint covariance not positive definite at 1 - rho^2 >= {min_conditional:g})")


def markov_terms(cov_prev, cov, cross, min_conditional: float = MIN_CONDITIONAL) -> tuple[np.ndarray, np.ndarray]:
    """``(A, Q)`` of ``e = A e_prev + w``, ``w ~ N(0, Q)`` from ``Sigma_prev``, ``Sigma`` and
    ``C = E[e e_prev^T]`` (4x4 each): ``A = C Sigma_prev^-1``, ``Q = Sigma - C Sigma_prev^-1 C^T``.
    Raises :class:`CorrelationError` when the joint covariance ``[[Sigma_prev, C^T], [C, Sigma]]``
    is not positive definite (to ``min_conditional``)."""
    A, Q, lam = markov_terms_batch(cov_prev, cov, cross, min_conditional)
    _check(float(lam[0]), min_conditional)
    return A[0], Q[0]


def tangent_map(yaw: float) -> np.ndarray:
    """``J`` (6x4): additive ``[dt (in N_i), dyaw]`` -> Pose3 tangent ``[omega, v]`` at ``(Rz(yaw), t)``."""
    J = np.zeros((6, 4))
    J[2, 3] = 1.0
    J[3:, :3] = rot_z(yaw).T
    return J


def tangent_pinv(yaw: float) -> np.ndarray:
    """``J^+`` (4x6), the left inverse of :func:`tangent_map` that ignores roll and pitch:
    ``dt = Rz(yaw) v``, ``dyaw = omega_z``."""
    P = np.zeros((4, 6))
    P[3, 2] = 1.0
    P[:3, 3:] = rot_z(yaw)
    return P


def tangent_terms(A, Q, yaw_prev: float, yaw: float, sigma_rp: float) -> tuple[np.ndarray, np.ndarray]:
    """``(B, Q6)``: the factor's mixing matrix ``J_c A J_p^+`` and residual covariance
    ``J_c Q J_c^T`` (+ roll/pitch at ``sigma_rp``), 6x6 each, in GTSAM's Pose3 tangent."""
    Jc = tangent_map(yaw)
    B = Jc @ np.asarray(A, float) @ tangent_pinv(yaw_prev)
    Q6 = Jc @ np.asarray(Q, float) @ Jc.T
    Q6[0, 0] += sigma_rp**2
    Q6[1, 1] += sigma_rp**2
    return B, 0.5 * (Q6 + Q6.T)


def _tangent_maps(yaw) -> np.ndarray:
    """:func:`tangent_map` for an array of yaws: (k, 6, 4)."""
    yaw = np.asarray(yaw, float).reshape(-1)
    J = np.zeros((len(yaw), 6, 4))
    c, s = np.cos(yaw), np.sin(yaw)
    J[:, 2, 3] = 1.0
    J[:, 3, 0], J[:, 3, 1], J[:, 4, 0], J[:, 4, 1], J[:, 5, 2] = c, s, -s, c, 1.0  # Rz(yaw)^T
    return J


def between_error(T_a, T_b, Z) -> np.ndarray:
    """``Log(Z^-1 T_a^-1 T_b)`` (6, ``[omega, v]``) of 4x4 poses: GTSAM's BetweenFactorPose3 error."""
    return se3_log(se3_inv(np.asarray(Z, float)) @ se3_inv(np.asarray(T_a, float)) @ np.asarray(T_b, float))


def residual(T_h, T_i, T_j, Z_p, Z_c, B) -> np.ndarray:
    """The factor's residual ``rho_c = xi_c - B xi_p`` (6,) from 4x4 poses (plain numpy, independent
    of GTSAM: the reference for the Jacobian tests)."""
    return between_error(T_i, T_j, Z_c) - np.asarray(B, float) @ between_error(T_h, T_i, Z_p)


_UNIT6 = gtsam.noiseModel.Unit.Create(6)


@dataclass
class CorrelatedEdge:
    """Edge ``c: i -> j`` with its Markov conditional given ``p: h -> i``.

    ``B`` and ``W`` (the whitening ``L^-1`` of ``Q6 = L L^T``) are 6x6; ``between_p`` / ``between_c``
    are the two edges' ``BetweenFactorPose3`` with unit noise (their errors are ``xi_p``, ``xi_c``)."""

    h: int
    i: int
    j: int
    Z_p: np.ndarray  # 4x4 measurement of p
    Z_c: np.ndarray  # 4x4 measurement of c
    A: np.ndarray
    Q: np.ndarray
    B: np.ndarray
    Q6: np.ndarray
    W: np.ndarray
    between_p: gtsam.BetweenFactorPose3
    between_c: gtsam.BetweenFactorPose3

    @classmethod
    def build(cls, h: int, i: int, j: int, Z_p, cov_p, Z_c, cov_c, cross, sigma_rp: float) -> "CorrelatedEdge":
        """Raises :class:`CorrelationError` when ``cross`` does not fit ``cov_p`` and ``cov_c``."""
        out = cls.build_many([h], [i], [j], [Z_p], [cov_p], [Z_c], [cov_c], [cross], sigma_rp)[0]
        if isinstance(out, CorrelationError):
            raise out
        return out

    @classmethod
    def build_many(cls, h, i, j, Z_p, cov_p, Z_c, cov_c, cross, sigma_rp: float) -> list:
        """:meth:`build` for many edges at once (vectorised); a :class:`CorrelationError` in place
        of each edge whose cross-covariance does not fit."""
        Z_p = np.asarray(Z_p, float).reshape(-1, 4, 4)
        Z_c = np.asarray(Z_c, float).reshape(-1, 4, 4)
        A, Q, lam = markov_terms_batch(cov_p, cov_c, cross)
        yaw_p = np.arctan2(Z_p[:, 1, 0], Z_p[:, 0, 0])
        yaw_c = np.arctan2(Z_c[:, 1, 0], Z_c[:, 0, 0])
        Jc = _tangent_maps(yaw_c)
        B = Jc @ A @ np.swapaxes(_tangent_maps(yaw_p), 1, 2)  # J_p^+ = J_p^T (J_p has orthonormal columns)
        Q6 = Jc @ Q @ np.swapaxes(Jc, 1, 2)
        Q6[:, 0, 0] += sigma_rp**2
        Q6[:, 1, 1] += sigma_rp**2
        Q6 = 0.5 * (Q6 + np.swapaxes(Q6, 1, 2))
        out = []
        ok = lam >= MIN_CONDITIONAL
        W = np.zeros_like(Q6)
        if ok.any():
            W[ok] = np.linalg.inv(np.linalg.cholesky(Q6[ok]))
        for k in range(len(Z_p)):
            if not ok[k]:
                try:
                    _check(float(lam[k]))
                except CorrelationError as e:
                    out.append(e)
                continue
            hk, ik, jk = int(h[k]), int(i[k]), int(j[k])
            out.append(cls(hk, ik, jk, Z_p[k], Z_c[k], A[k], Q[k], B[k], Q6[k], W[k],
                           gtsam.BetweenFactorPose3(hk, ik, gtsam.Pose3(Z_p[k]), _UNIT6),
                           gtsam.BetweenFactorPose3(ik, jk, gtsam.Pose3(Z_c[k]), _UNIT6)))
        return out

    @property
    def keys(self) -> tuple[int, int, int]:
        return self.h, self.i, self.j

    def _combine(self, jac_p, jac_c) -> gtsam.JacobianFactor:
        """Whitened Jacobian factor of ``rho`` from the two between factors' ``(A, b)`` (b = -xi)."""
        Ap, bp = jac_p
        Ac, bc = jac_c
        B, W = self.B, self.W
        A_h = -B @ Ap[:, :6]
        A_i = Ac[:, :6] - B @ Ap[:, 6:]
        A_j = Ac[:, 6:]
        b = bc - B @ bp
        return gtsam.JacobianFactor(self.h, W @ A_h, self.i, W @ A_i, self.j, W @ A_j, W @ b, _UNIT6)

    def linear_factor(self, values: gtsam.Values) -> gtsam.JacobianFactor:
        """The whitened linearisation of ``rho`` at ``values`` (GTSAM's Pose3 retraction)."""
        return self._combine(self.between_p.linearize(values).jacobian(),
                             self.between_c.linearize(values).jacobian())

    def error(self, values: gtsam.Values) -> float:
        """``0.5 ||rho||^2_{Q6}`` at ``values`` (the nonlinear cost)."""
        r = self.between_c.unwhitenedError(values) - self.B @ self.between_p.unwhitenedError(values)
        w = self.W @ r
        return 0.5 * float(w @ w)

    def container(self, values: gtsam.Values) -> gtsam.LinearContainerFactor:
        """``gtsam.LinearContainerFactor`` of :meth:`linear_factor` at ``values``."""
        lin = gtsam.Values()
        for k in self.keys:
            lin.insert(k, values.atPose3(k))
        return gtsam.LinearContainerFactor(self.linear_factor(values), lin)

    def custom_factor(self) -> gtsam.CustomFactor:
        """The same residual as a ``gtsam.CustomFactor`` (exact nonlinear; one Python call per
        linearisation: the reference in tests and benchmarks)."""
        noise = gtsam.noiseModel.Gaussian.Covariance(self.Q6)

        def err(this, values, H):
            (Ap, bp), (Ac, bc) = self.between_p.linearize(values).jacobian(), self.between_c.linearize(values).jacobian()
            if H is not None:
                H[0] = -self.B @ Ap[:, :6]
                H[1] = Ac[:, :6] - self.B @ Ap[:, 6:]
                H[2] = Ac[:, 6:]
            return -(bc - self.B @ bp)

        return gtsam.CustomFactor(noise, [self.h, self.i, self.j], err)


def _stacked_jacobians(factors, values: gtsam.Values) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians (k, 6, 12) (columns: the factor's two keys in order) and ``b = -error`` (k, 6) of
    k two-key unit-noise factors at ``values``, from one GTSAM linearisation (``sparseJacobian_``,
    columns in sorted key order)."""
    g = gtsam.NonlinearFactorGraph()
    for f in factors:
        g.add(f)
    lin = g.linearize(values)
    keys = np.array([[f.keys()[0], f.keys()[1]] for f in factors], dtype=np.int64)
    ordered = np.unique(keys)
    S = lin.sparseJacobian_()
    r = S[0].astype(np.int64) - 1
    c = S[1].astype(np.int64) - 1
    v = S[2]
    f, row = r // 6, r % 6
    is_b = c == 6 * len(ordered)
    J = np.zeros((len(factors), 6, 12))
    b = np.zeros((len(factors), 6))
    b[f[is_b], row[is_b]] = v[is_b]
    f, row, c, v = f[~is_b], row[~is_b], c[~is_b], v[~is_b]
    key = ordered[c // 6]
    slot = (key == keys[f, 1]).astype(np.int64)
    J[f, row, 6 * slot + c % 6] = v
    return J, b


def build_containers(edges: list[CorrelatedEdge], values: gtsam.Values) -> list[gtsam.LinearContainerFactor]:
    """:meth:`CorrelatedEdge.container` for many edges at once: the between factors are linearised in
    one GTSAM call, combined and whitened vectorised, and the containers made by
    ``LinearContainerFactor.ConvertLinearGraph``."""
    if not edges:
        return []
    J, b = _stacked_jacobians([f for ce in edges for f in (ce.between_p, ce.between_c)], values)
    Jp, Jc, bp, bc = J[0::2], J[1::2], b[0::2], b[1::2]
    B = np.array([ce.B for ce in edges])
    W = np.array([ce.W for ce in edges])
    A_h = W @ (-B @ Jp[:, :, :6])
    A_i = W @ (Jc[:, :, :6] - B @ Jp[:, :, 6:])
    A_j = W @ Jc[:, :, 6:]
    bw = np.einsum("kij,kj->ki", W, bc - np.einsum("kij,kj->ki", B, bp))
    gfg = gtsam.GaussianFactorGraph()
    for k, ce in enumerate(edges):
        gfg.push_back(gtsam.JacobianFactor(ce.h, A_h[k], ce.i, A_i[k], ce.j, A_j[k], bw[k], _UNIT6))
    conv = gtsam.LinearContainerFactor.ConvertLinearGraph(gfg, values)
    return [conv.at(k) for k in range(conv.size())]


def pose_arrays(values: gtsam.Values) -> tuple[dict[int, int], np.ndarray, np.ndarray]:
    """``({key: row}, R (n, 3, 3), t (n, 3))`` of every Pose3 in ``values``."""
    keys = list(values.keys())
    M = gtsam.utilities.extractPose3(values)  # rows in keys() order: R row-major (9), t (3)
    return {int(k): r for r, k in enumerate(keys)}, M[:, :9].reshape(-1, 3, 3), M[:, 9:12]


def moved(R0, t0, R, t) -> np.ndarray:
    """``max(rotation angle, |R0^T (t - t0)|)`` between poses (k, 3, 3) / (k, 3) (rad / m): the size of
    the Pose3 local coordinates from ``(R0, t0)`` to ``(R, t)``, to first order."""
    D = np.einsum("kji,kjl->kil", R0, R)
    s = 0.5 * np.linalg.norm(np.stack([D[:, 2, 1] - D[:, 1, 2], D[:, 0, 2] - D[:, 2, 0], D[:, 1, 0] - D[:, 0, 1]], 1), axis=1)
    ang = np.arctan2(s, 0.5 * (np.trace(D, axis1=1, axis2=2) - 1.0))  # accurate near 0 (arccos is not)
    dt = np.linalg.norm(np.einsum("kji,kj->ki", R0, t - t0), axis=1)
    return np.maximum(ang, dt)

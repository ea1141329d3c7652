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

__all__ = ["CorrelationError", "markov_terms", "tangent_map", "tangent_pinv", "tangent_terms", "between_error",
           "residual", "CorrelatedEdge", "build_containers", "pose_arrays", "moved"]

#: Smallest eigenvalue allowed for ``Sigma_c^-1/2 Q_c Sigma_c^-1/2`` (1 - the largest squared
#: canonical correlation of the two edges): below it the pair is treated as independent.
MIN_CONDITIONAL = 1e-6


class CorrelationError(ValueError):
    """A cross-covariance that does not fit the two edges' covariances (the reason is in the text)."""


def markov_terms(cov_prev, cov, cross, min_conditional: float = MIN_CONDITIONAL) -> tuple[np.ndarray, np.ndarray]:
    """``(A, Q)`` of ``e = A e_prev + w``, ``w ~ N(0, Q)`` from ``Sigma_prev``, ``Sigma`` and
    ``C = E[e e_prev^T]`` (4x4 each). Raises :class:`CorrelationError` when the joint covariance
    ``[[Sigma_prev, C^T], [C, Sigma]]`` is not positive definite (to ``min_conditional``)."""
    Sp = np.asarray(cov_prev, float).reshape(4, 4)
    S = np.asarray(cov, float).reshape(4, 4)
    C = np.asarray(cross, float).reshape(4, 4)
    try:
        Lp = np.linalg.cholesky(0.5 * (Sp + Sp.T))
        L = np.linalg.cholesky(0.5 * (S + S.T))
    except np.linalg.LinAlgError:
        raise CorrelationError("an edge covariance is not positive definite") from None
    A = np.linalg.solve(Sp.T, C.T).T  # C Sigma_p^-1 (Sigma_p symmetric)
    Q = S - A @ C.T
    Q = 0.5 * (Q + Q.T)
    # Normalised: I - R R^T with R = L^-1 C Lp^-T, the canonical correlations' complement.
    R = np.linalg.solve(L, np.linalg.solve(Lp, C.T).T)
    lam = float(np.linalg.eigvalsh(np.eye(4) - R @ R.T).min())
    if not lam >= min_conditional:
        rho = float(np.sqrt(max(0.0, 1.0 - lam)))
        raise CorrelationError(f"cross-covariance with the previous edge has canonical correlation {rho:.6g} "
                               f"(joint covariance not positive definite at 1 - rho^2 >= {min_conditional:g})")
    return A, Q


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
        Z_p = np.asarray(Z_p, float)
        Z_c = np.asarray(Z_c, float)
        A, Q = markov_terms(cov_p, cov_c, cross)
        yaw_p = float(np.arctan2(Z_p[1, 0], Z_p[0, 0]))
        yaw_c = float(np.arctan2(Z_c[1, 0], Z_c[0, 0]))
        B, Q6 = tangent_terms(A, Q, yaw_p, yaw_c, sigma_rp)
        W = np.linalg.inv(np.linalg.cholesky(Q6))
        return cls(int(h), int(i), int(j), Z_p, Z_c, A, Q, B, Q6, W,
                   gtsam.BetweenFactorPose3(int(h), int(i), gtsam.Pose3(Z_p), _UNIT6),
                   gtsam.BetweenFactorPose3(int(i), int(j), gtsam.Pose3(Z_c), _UNIT6))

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


def build_containers(edges: list[CorrelatedEdge], values: gtsam.Values) -> list[gtsam.LinearContainerFactor]:
    """:meth:`CorrelatedEdge.container` for many edges at once: the between factors are linearised in
    one GTSAM call and the containers made by ``LinearContainerFactor.ConvertLinearGraph``."""
    if not edges:
        return []
    g = gtsam.NonlinearFactorGraph()
    for ce in edges:
        g.add(ce.between_p)
        g.add(ce.between_c)
    lin = g.linearize(values)
    gfg = gtsam.GaussianFactorGraph()
    for k, ce in enumerate(edges):
        gfg.push_back(ce._combine(lin.at(2 * k).jacobian(), lin.at(2 * k + 1).jacobian()))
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

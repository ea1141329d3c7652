"""Synthetic keyframe pose graphs for the back end's tests and benchmarks.

A truth trajectory of gravity-aligned keyframe poses ``[x, y, z, yaw]`` in W, odometry edges drawn
from their own 4x4 covariances (the front end's noise model: additive on x, y, z in the from-node
frame and on yaw), and loop closures between nodes that revisit a place, true or deliberately wrong.

Correlated odometry (:class:`EdgeNoise`): the relative filter's consecutive edge errors are
correlated (velocity, bias and roll/pitch errors carry over a reset). Two generators with a known
joint covariance of all edge errors:

- :func:`markov_noise`: ``e_j = A_j e_{j-1} + w_j`` (first order, time-varying covariances):
  exactly the back end's model (:mod:`backend.correlated`);
- :func:`state_space_noise`: a hidden filter-like error state (velocity and yaw-rate errors, AR(1)
  between keyframes) seen through the keyframe interval plus white VO noise: consecutive edges
  correlated like the filter's, but not first order (lags beyond one decay more slowly than the
  Markov completion of the lag-one blocks), so it measures the Markov approximation.

Edges carry each error's marginal covariance and ``cross_covariance = E[e_j e_{j-1}^T]``
(:func:`correlated_edges`); the true covariance of any chained node is
:func:`chained_covariance` (first order, with the chain's Jacobian by finite differences of the
composition, independent of the back end's analytic Jacobians).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.pose4 import compose as compose4, relative as relative4, wrap
from shared.messages import Edge, LoopClosure

__all__ = ["loop_trajectory", "noisy_edges", "loop_closures", "dead_reckon"]


def loop_trajectory(n: int, radius: float = 4.0, laps: float = 3.0, height: float = -1.5) -> np.ndarray:
    """n keyframe poses on a circle flown ``laps`` times (the ``loop`` flight), facing along the path.
    Returns n x 4 ``[x, y, z, yaw]`` (W NED, z = -height above the floor)."""
    th = np.linspace(0.0, 2 * np.pi * laps, n, endpoint=False)
    x, y = radius * np.cos(th), radius * np.sin(th)
    z = np.full(n, height) + 0.1 * np.sin(3 * th)
    return np.column_stack([x, y, z, wrap(th + np.pi / 2)])


def _cov(sig_xy: float, sig_z: float, sig_yaw: float) -> np.ndarray:
    return np.diag([sig_xy**2, sig_xy**2, sig_z**2, sig_yaw**2])


def noisy_edges(truth: np.ndarray, rng, sig_xy=0.03, sig_z=0.01, sig_yaw=np.radians(1.0)) -> list[Edge]:
    """Odometry edges j -> j+1 with noise drawn from their stated covariance."""
    C = _cov(sig_xy, sig_z, sig_yaw)
    L = np.linalg.cholesky(C)
    edges = []
    for j in range(len(truth) - 1):
        rel = relative4(truth[j], truth[j + 1]) + L @ rng.normal(size=4)
        edges.append(Edge(from_node=j, to_node=j + 1, t=float(j), translation=rel[:3].tolist(),
                          yaw=float(rel[3]), covariance=C.ravel().tolist()))
    return edges


def loop_closures(truth: np.ndarray, pairs, rng, sig_xy=0.05, sig_z=0.02, sig_yaw=np.radians(2.0),
                  wrong: set | None = None, start_id: int = 1) -> list[LoopClosure]:
    """Loop closures for ``pairs`` (i, j) with noise from their covariance; the indices in ``wrong``
    get a gross error instead (a random pose 1-3 m and up to 90 degrees away: a false match)."""
    C = _cov(sig_xy, sig_z, sig_yaw)
    L = np.linalg.cholesky(C)
    out = []
    for k, (i, j) in enumerate(pairs):
        rel = relative4(truth[i], truth[j]) + L @ rng.normal(size=4)
        if wrong and k in wrong:
            d = rng.normal(size=2)
            rel[:2] += rng.uniform(1.0, 3.0) * d / np.linalg.norm(d)
            rel[3] = wrap(rel[3] + rng.uniform(-np.pi / 2, np.pi / 2))
        out.append(LoopClosure(from_node=int(i), to_node=int(j), translation=rel[:3].tolist(), yaw=float(rel[3]),
                               covariance=C.ravel().tolist(), source="synthetic", id=start_id + k))
    return out


def revisit_pairs(truth: np.ndarray, every: int = 5, max_dist: float = 0.5, min_gap: int = 20,
                  window: int | None = None) -> list[tuple[int, int]]:
    """Pairs (i, j) with ``j - window <= i < j - min_gap`` whose true positions are within
    ``max_dist``: one per ``every`` nodes j (the nearest such earlier node). ``window=None``
    searches the whole history (closures back to the first visit of a place)."""
    pairs = []
    for j in range(min_gap, len(truth), every):
        lo = 0 if window is None else max(0, j - window)
        if j - min_gap <= lo:
            continue
        d = np.linalg.norm(truth[lo: j - min_gap, :3] - truth[j, :3], axis=1)
        if d.min() < max_dist:
            pairs.append((lo + int(np.argmin(d)), j))
    return pairs


def dead_reckon(edges: list[Edge], start=(0.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    out = [np.asarray(start, float)]
    for e in edges:
        out.append(compose4(out[-1], [*e.translation, e.yaw]))
    return np.array(out)


__all__.append("revisit_pairs")


# ---------------------------------------------------------------------------------------------
# Correlated odometry
# ---------------------------------------------------------------------------------------------
@dataclass
class EdgeNoise:
    """Errors of n consecutive edges: ``cov`` (n, 4, 4) marginal covariances, ``cross`` (n, 4, 4)
    ``E[e_j e_{j-1}^T]`` (``cross[0]`` = 0: the first edge has no predecessor) and :attr:`joint`
    (4n, 4n), the true joint covariance of all of them (edge-major, ``[x, y, z, yaw]``). First-order
    noise also has ``A``, ``Q`` (n, 4, 4; ``e_j = A_j e_{j-1} + w_j``, ``w_j ~ N(0, Q_j)``): it is
    sampled by that recursion and its joint is built only when asked for (n <= a few thousand)."""

    cov: np.ndarray
    cross: np.ndarray
    joint_: np.ndarray | None = None
    kind: str = ""
    A: np.ndarray | None = None
    Q: np.ndarray | None = None

    def __len__(self):
        return len(self.cov)

    @property
    def joint(self) -> np.ndarray:
        if self.joint_ is None:
            n = len(self.cov)
            J = np.zeros((4 * n, 4 * n))
            row = np.zeros((0, 4, 4))  # blocks E[e_m e_k^T], k < m
            for m in range(n):
                if m:
                    row = np.einsum("ij,kjl->kil", self.A[m], np.concatenate([row, self.cov[m - 1][None]]))
                    blk = np.transpose(row, (1, 0, 2)).reshape(4, 4 * m)
                    J[4 * m:4 * m + 4, :4 * m] = blk
                    J[:4 * m, 4 * m:4 * m + 4] = blk.T
                J[4 * m:4 * m + 4, 4 * m:4 * m + 4] = self.cov[m]
            self.joint_ = J
        return self.joint_

    def sample(self, rng, size: int | None = None) -> np.ndarray:
        """Errors (n, 4), or (size, n, 4): by the recursion (first order) or from ``joint``."""
        m = 1 if size is None else int(size)
        n = len(self.cov)
        if self.A is not None:
            e = np.zeros((m, n, 4))
            e[:, 0] = rng.normal(size=(m, 4)) @ np.linalg.cholesky(self.cov[0]).T
            for j in range(1, n):
                e[:, j] = e[:, j - 1] @ self.A[j].T + rng.normal(size=(m, 4)) @ self._Lq[j].T
        else:
            if not hasattr(self, "_L"):
                self._L = np.linalg.cholesky(self.joint)
            e = (self._L @ rng.normal(size=(self._L.shape[0], m))).T.reshape(m, -1, 4)
        return e[0] if size is None else e

    def __post_init__(self):
        if self.A is not None:
            self._Lq = np.zeros_like(self.Q)
            self._Lq[1:] = np.linalg.cholesky(self.Q[1:])

    def lag_correlation(self, lag: int) -> np.ndarray:
        """Mean over the chain of the per-axis correlation of ``e_j`` and ``e_{j-lag}`` (4,)."""
        n = len(self.cov)
        d = np.sqrt(np.diagonal(self.joint))
        c = [self.joint[4 * j:4 * j + 4, 4 * (j - lag):4 * (j - lag) + 4].diagonal() / (d[4 * j:4 * j + 4] * d[4 * (j - lag):4 * (j - lag) + 4])
             for j in range(lag, n)]
        return np.mean(c, axis=0)


def _sqrtm(S):
    w, V = np.linalg.eigh(S)
    return (V * np.sqrt(w)) @ V.T


def _base_cov(sig_xy, sig_z, sig_yaw, k_xyaw: float = 0.3):
    C = np.diag([sig_xy**2, sig_xy**2, sig_z**2, sig_yaw**2])
    C[1, 3] = C[3, 1] = k_xyaw * sig_xy * sig_yaw  # lateral position and yaw errors go together
    return C


def markov_noise(n: int, rng=None, sig_xy=0.01, sig_z=0.005, sig_yaw=np.radians(0.5),
                 rho=(0.7, 0.65, 0.5, 0.6), vary: float = 0.3, coupling: float = 0.1) -> EdgeNoise:
    """First-order correlated edge errors: ``e_j = A_j e_{j-1} + w_j``.

    ``Sigma_j`` = the base covariance (sigmas, lateral-yaw correlation 0.3) scaled by a factor drawn in
    ``[1 - vary, 1 + vary]`` (``rng``; constant without one); the normalised lag-one correlation
    ``R = Sigma_j^-1/2 C_j Sigma_{j-1}^-1/2`` has ``rho`` (x, y, z, yaw; the filter's measured lag-one
    correlations are 0.51-0.76) on its diagonal and ``coupling`` from yaw into x and y (a yaw error
    carried over a reset turns the next edge's translation). ``A_j = C_j Sigma_{j-1}^-1``,
    ``Q_j = Sigma_j - A_j Sigma_{j-1} A_j^T``; ``joint`` blocks ``E[e_m e_k^T] = A_m ... A_{k+1} Sigma_k``."""
    base = _base_cov(sig_xy, sig_z, sig_yaw)
    s = np.ones(n) if rng is None or vary == 0 else rng.uniform(1 - vary, 1 + vary, n)
    cov = s[:, None, None] * base
    R = np.diag(np.asarray(rho, float))
    R[0, 3] = coupling
    R[1, 3] = -coupling
    if np.linalg.norm(R, 2) >= 1:
        raise ValueError(f"lag-one correlation matrix has norm {np.linalg.norm(R, 2):.3f} >= 1")
    sq = np.array([_sqrtm(c) for c in cov])
    cross = np.zeros((n, 4, 4))
    cross[1:] = sq[1:] @ R @ sq[:-1]
    A = np.zeros((n, 4, 4))
    A[1:] = cross[1:] @ np.linalg.inv(cov[:-1])
    Q = cov.copy()
    Q[1:] = cov[1:] - A[1:] @ np.swapaxes(cross[1:], 1, 2)
    Q = 0.5 * (Q + np.swapaxes(Q, 1, 2))
    return EdgeNoise(cov, cross, None, "markov", A, Q)


def state_space_noise(n: int, dt: float = 0.6, phi: float = 0.85, sig_v=0.012, sig_r=np.radians(0.6),
                      white=(0.006, 0.006, 0.004, np.radians(0.3))) -> EdgeNoise:
    """Filter-like edge errors: a hidden error state ``s = [dv (3, m/s), db (1, rad/s)]`` (velocity and
    yaw-rate errors that survive a reset) with ``s_j = phi s_{j-1} + u_j`` (stationary sigmas
    ``sig_v``, ``sig_r``), seen over the keyframe interval ``dt`` plus white noise of sigmas ``white``
    (the VO's own part): ``e_j = dt s_j + n_j``. Lag-k blocks ``dt^2 phi^k P_s``: not first order."""
    Ps = np.diag([sig_v**2, sig_v**2, sig_v**2, sig_r**2])
    Rw = np.diag(np.square(white))
    cov = np.repeat((dt**2 * Ps + Rw)[None], n, axis=0)
    cross = np.repeat((dt**2 * phi * Ps)[None], n, axis=0)
    cross[0] = 0.0
    joint = np.zeros((4 * n, 4 * n))
    for m in range(n):
        for k in range(m + 1):
            B = cov[m] if k == m else dt**2 * phi ** (m - k) * Ps
            joint[4 * m:4 * m + 4, 4 * k:4 * k + 4] = B
            joint[4 * k:4 * k + 4, 4 * m:4 * m + 4] = B.T
    return EdgeNoise(cov, cross, joint, "state_space")


def correlated_edges(truth: np.ndarray, noise: EdgeNoise, errors: np.ndarray, with_cross: bool = True) -> list[Edge]:
    """Edges j -> j+1 of ``truth`` (n+1 poses) with the errors ``errors`` (n, 4) added, each with its
    covariance and (``with_cross``) ``cross_covariance`` (the first edge has none)."""
    edges = []
    for j in range(len(truth) - 1):
        rel = relative4(truth[j], truth[j + 1]) + errors[j]
        edges.append(Edge(from_node=j, to_node=j + 1, t=float(j), translation=rel[:3].tolist(), yaw=float(rel[3]),
                          covariance=noise.cov[j].ravel().tolist(),
                          cross_covariance=noise.cross[j].ravel().tolist() if with_cross and j > 0 else []))
    return edges


def _compose_v(a, b):
    c, s = np.cos(a[:, 3]), np.sin(a[:, 3])
    x = a[:, 0] + c * b[:, 0] - s * b[:, 1]
    y = a[:, 1] + s * b[:, 0] + c * b[:, 1]
    return np.column_stack([x, y, a[:, 2] + b[:, 2], a[:, 3] + b[:, 3]])


def _relative_v(a, b):
    c, s = np.cos(a[:, 3]), np.sin(a[:, 3])
    d = b[:, :3] - a[:, :3]
    return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2], b[:, 3] - a[:, 3]])


def chain_jacobian(z: np.ndarray, b: int, start=(0.0, 0.0, 0.0, 0.0), h: float = 1e-6) -> np.ndarray:
    """d(node b's pose in W) / d(edge values) (4, 4n) for edges ``z`` (n, 4: ``[x, y, z, yaw]``) chained
    from ``start``: central finite differences of the composition (edge m perturbed, the rest of the
    chain carried along rigidly)."""
    z = np.asarray(z, float)
    n = len(z)
    P = np.zeros((n + 1, 4))
    P[0] = start
    for m in range(n):
        P[m + 1] = compose4(P[m], z[m])
    J = np.zeros((4, 4 * n))
    m = np.arange(b)
    rest = _relative_v(P[m + 1], np.repeat(P[b][None], b, axis=0))  # node b in node m+1
    for k in range(4):
        d = np.zeros(4)
        d[k] = h
        hi = _compose_v(_compose_v(P[m], z[m] + d), rest)
        lo = _compose_v(_compose_v(P[m], z[m] - d), rest)
        J[:, 4 * m + k] = ((hi - lo) / (2 * h)).T
    return J


def chained_covariance(z: np.ndarray, joint: np.ndarray, b: int, start=(0.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    """True first-order covariance (4x4, W) of node b chained from ``start`` through edges ``z`` whose
    errors have the joint covariance ``joint``."""
    J = chain_jacobian(z, b, start)
    return J @ joint @ J.T


__all__ += ["EdgeNoise", "markov_noise", "state_space_noise", "correlated_edges", "chain_jacobian",
            "chained_covariance"]

"""Synthetic keyframe pose graphs for the back end's tests and benchmarks.

A truth trajectory of gravity-aligned keyframe poses ``[x, y, z, yaw]`` in W, odometry edges drawn
from their own 4x4 covariances (the front end's noise model: additive on x, y, z in the from-node
frame and on yaw), and loop closures between nodes that revisit a place, true or deliberately wrong.
"""

from __future__ import annotations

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

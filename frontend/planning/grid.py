"""2.5D grid path planning in the current node frame N: inflated occupancy, A*, shortcutting.

A path from ``start_N`` to ``goal_N`` (m, N is gravity-aligned, z down) is planned on a horizontal
grid of ``res`` metres over the obstacle points ``points_N`` (the local map,
:mod:`frontend.planning.obstacle_map`) that lie in the vertical band the flight sweeps:
``[min(z_s, z_g) - c, max(z_s, z_g) + c]`` with ``c`` the required clearance (vehicle radius plus
margin). Points outside the band are at least ``c`` away vertically from every altitude the path
flies at, so they cannot be hit.

1. Occupancy: a cell is occupied when a band point lies in it.
2. Inflation (:func:`inflate`): a cell is blocked when its centre is closer than
   ``c + res * sqrt(2)`` to the centre of an occupied cell (exact Euclidean distance transform).
   Both a point and the vehicle's centre lie within ``res / sqrt(2)`` of their cells' centres, so
   every point of a free cell is at least ``c`` from every obstacle point.
3. A* (:func:`astar`, a numba kernel): 8-connected grid, step costs ``res`` and ``res sqrt(2)``, a
   diagonal step only between two free orthogonal neighbours (no corner cutting), octile-distance
   heuristic (admissible and consistent, so the path is a shortest grid path; Hart, Nilsson &
   Raphael 1968). ``tests/test_planning.py`` checks it against Dijkstra (scipy.sparse.csgraph).
4. Shortcutting (:func:`shortcut`): greedy any-angle smoothing, each straight piece checked free by
   sampling at ``res / 4`` (so the smoothed path is no longer than the grid path and stays in free
   cells).
5. Altitude: linear in the arc length from the start's to the goal's.

Unknown space is free (a local map plans optimistically): the autopilot faces where it flies, so
the camera sees obstacles before the vehicle gets there, and it re-plans as keyframes come.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = ["Grid", "Plan", "NoPath", "occupancy", "inflate", "astar", "segment_free", "shortcut", "plan_path"]

SQRT2 = math.sqrt(2.0)


class NoPath(ValueError):
    """No collision-free path (the message says why)."""


@dataclass(frozen=True)
class Grid:
    """Horizontal grid in N: cell ``(i, j)`` covers ``x in [x0 + i res, x0 + (i + 1) res)`` and
    ``y in [y0 + j res, y0 + (j + 1) res)`` (m); ``nx`` x ``ny`` cells."""

    x0: float
    y0: float
    res: float
    nx: int
    ny: int

    @classmethod
    def around(cls, points_xy, res: float, margin_m: float) -> "Grid":
        """The grid covering the bounding box of ``points_xy`` (M, 2) grown by ``margin_m``."""
        P = np.asarray(points_xy, float).reshape(-1, 2)
        lo = np.floor((P.min(axis=0) - margin_m) / res) * res
        hi = P.max(axis=0) + margin_m
        n = np.maximum(np.ceil((hi - lo) / res).astype(int), 1)
        return cls(float(lo[0]), float(lo[1]), float(res), int(n[0]), int(n[1]))

    def cell(self, p) -> tuple[int, int]:
        """The cell holding point ``p`` (x, y in N, m); may lie outside the grid."""
        return int(math.floor((p[0] - self.x0) / self.res)), int(math.floor((p[1] - self.y0) / self.res))

    def inside(self, i: int, j: int) -> bool:
        return 0 <= i < self.nx and 0 <= j < self.ny

    def centre(self, i, j) -> np.ndarray:
        """Centre(s) of cell(s) ``(i, j)`` in N (x, y), m."""
        return np.stack([self.x0 + (np.asarray(i) + 0.5) * self.res, self.y0 + (np.asarray(j) + 0.5) * self.res], -1)


@dataclass(frozen=True)
class Plan:
    """A planned path in node ``node``'s frame: ``points_N`` (K, 3) m, start first, goal (or the
    nearest free point to it, ``goal_adjusted``) last; ``length_m`` its horizontal length;
    ``grid_cost_m`` the A* path's length before shortcutting; ``expanded`` A*'s expanded cells."""

    points_N: np.ndarray
    length_m: float
    grid_cost_m: float
    expanded: int
    goal_adjusted: bool = False
    start_adjusted: bool = False
    node: int = 0


def occupancy(points_N, grid: Grid, z_lo: float, z_hi: float) -> np.ndarray:
    """(nx, ny) bool: cells holding at least one of ``points_N`` (M, 3) with ``z_lo <= z <= z_hi``."""
    P = np.asarray(points_N, float).reshape(-1, 3)
    P = P[(P[:, 2] >= z_lo) & (P[:, 2] <= z_hi)]
    occ = np.zeros((grid.nx, grid.ny), bool)
    if len(P):
        i = np.floor((P[:, 0] - grid.x0) / grid.res).astype(np.int64)
        j = np.floor((P[:, 1] - grid.y0) / grid.res).astype(np.int64)
        ok = (i >= 0) & (i < grid.nx) & (j >= 0) & (j < grid.ny)
        occ[i[ok], j[ok]] = True
    return occ


def inflate(occ: np.ndarray, res: float, clearance_m: float) -> np.ndarray:
    """(nx, ny) bool: cells whose centre is closer than ``clearance_m + res sqrt(2)`` to an
    occupied cell's centre (then every point of a free cell is ``clearance_m`` from every obstacle
    point inside the occupied cells)."""
    from scipy.ndimage import distance_transform_edt

    if not occ.any():
        return np.zeros_like(occ)
    d = distance_transform_edt(~occ) * res  # m from each cell centre to the nearest occupied centre
    return d < clearance_m + res * SQRT2


@njit(cache=True, nogil=True)
def _astar(blocked, si, sj, gi, gj, path_i, path_j):
    """A* on the 8-connected grid in cell units (step 1 or sqrt 2); returns (number of path cells
    written to path_i/path_j from the goal back to the start, cost, expanded); n = 0: no path."""
    nx, ny = blocked.shape
    N = nx * ny
    g = np.full(N, np.inf)
    parent = np.full(N, -1, np.int64)
    closed = np.zeros(N, np.bool_)
    cap = 8 * N + 8
    hk = np.empty(cap)  # binary heap of (f, index), lazy deletion
    hv = np.empty(cap, np.int64)
    size = 0
    s = si * ny + sj
    goal = gi * ny + gj
    g[s] = 0.0
    dx0 = abs(si - gi)
    dy0 = abs(sj - gj)
    hk[0] = max(dx0, dy0) + (math.sqrt(2.0) - 1.0) * min(dx0, dy0)
    hv[0] = s
    size = 1
    di = np.array([1, -1, 0, 0, 1, 1, -1, -1])
    dj = np.array([0, 0, 1, -1, 1, -1, 1, -1])
    dc = np.array([1.0, 1.0, 1.0, 1.0, math.sqrt(2.0), math.sqrt(2.0), math.sqrt(2.0), math.sqrt(2.0)])
    expanded = 0
    found = False
    while size > 0:
        # pop the smallest f
        u = hv[0]
        size -= 1
        if size > 0:
            k_last, v_last = hk[size], hv[size]
            pos = 0
            while True:
                c = 2 * pos + 1
                if c >= size:
                    break
                if c + 1 < size and hk[c + 1] < hk[c]:
                    c += 1
                if hk[c] < k_last:
                    hk[pos], hv[pos] = hk[c], hv[c]
                    pos = c
                else:
                    break
            hk[pos], hv[pos] = k_last, v_last
        if closed[u]:
            continue
        closed[u] = True
        expanded += 1
        if u == goal:
            found = True
            break
        ui = u // ny
        uj = u - ui * ny
        for m in range(8):
            vi = ui + di[m]
            vj = uj + dj[m]
            if vi < 0 or vi >= nx or vj < 0 or vj >= ny or blocked[vi, vj]:
                continue
            if m >= 4 and (blocked[ui + di[m], uj] or blocked[ui, uj + dj[m]]):
                continue  # no corner cutting
            v = vi * ny + vj
            if closed[v]:
                continue
            ng = g[u] + dc[m]
            if ng < g[v]:
                g[v] = ng
                parent[v] = u
                ax = abs(vi - gi)
                ay = abs(vj - gj)
                f = ng + max(ax, ay) + (math.sqrt(2.0) - 1.0) * min(ax, ay)
                # push
                pos = size
                size += 1
                while pos > 0:
                    par = (pos - 1) // 2
                    if hk[par] > f:
                        hk[pos], hv[pos] = hk[par], hv[par]
                        pos = par
                    else:
                        break
                hk[pos], hv[pos] = f, v
    if not found:
        return 0, np.inf, expanded
    n = 0
    u = goal
    while u != -1:
        path_i[n] = u // ny
        path_j[n] = u % ny
        n += 1
        u = parent[u]
    return n, g[goal], expanded


def astar(blocked: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> tuple[np.ndarray, float, int]:
    """Shortest 8-connected grid path from cell ``start`` to cell ``goal`` over the free cells of
    ``blocked`` (nx, ny): ``(cells (K, 2) start first, cost in cells, expanded)``. Raises
    :class:`NoPath` when the goal cannot be reached (or either end is blocked / outside)."""
    blocked = np.ascontiguousarray(blocked, dtype=np.bool_)
    nx, ny = blocked.shape
    for name, (i, j) in (("start", start), ("goal", goal)):
        if not (0 <= i < nx and 0 <= j < ny):
            raise NoPath(f"{name} cell {(i, j)} is outside the {nx} x {ny} grid")
        if blocked[i, j]:
            raise NoPath(f"{name} cell {(i, j)} is blocked")
    pi = np.empty(nx * ny, np.int64)
    pj = np.empty(nx * ny, np.int64)
    n, cost, expanded = _astar(blocked, int(start[0]), int(start[1]), int(goal[0]), int(goal[1]), pi, pj)
    if n == 0:
        raise NoPath(f"no free path from cell {tuple(start)} to cell {tuple(goal)} ({expanded} cells searched)")
    return np.stack([pi[:n][::-1], pj[:n][::-1]], axis=1), float(cost), int(expanded)


def segment_free(blocked: np.ndarray, grid: Grid, a, b) -> bool:
    """True when the straight segment from ``a`` to ``b`` (x, y in N, m) stays in free cells inside
    the grid (sampled every ``res / 4``)."""
    a, b = np.asarray(a, float)[:2], np.asarray(b, float)[:2]
    n = max(2, int(math.ceil(np.linalg.norm(b - a) / (grid.res / 4))) + 1)
    s = np.linspace(0.0, 1.0, n)[:, None]
    P = a + s * (b - a)
    i = np.floor((P[:, 0] - grid.x0) / grid.res).astype(np.int64)
    j = np.floor((P[:, 1] - grid.y0) / grid.res).astype(np.int64)
    if (i < 0).any() or (i >= grid.nx).any() or (j < 0).any() or (j >= grid.ny).any():
        return False
    return not blocked[i, j].any()


def shortcut(blocked: np.ndarray, grid: Grid, xy: np.ndarray) -> np.ndarray:
    """Greedy any-angle smoothing of a polyline ``xy`` (K, 2) whose vertices are in free cells:
    from each kept vertex jump to the farthest later vertex in free line of sight."""
    xy = np.asarray(xy, float)
    out = [xy[0]]
    i = 0
    K = len(xy)
    while i < K - 1:
        j = K - 1
        while j > i + 1 and not segment_free(blocked, grid, xy[i], xy[j]):
            j -= 1
        out.append(xy[j])
        i = j
    return np.array(out)


def _nearest_free(blocked: np.ndarray, cell: tuple[int, int], max_cells: float) -> tuple[int, int] | None:
    """The free cell nearest (Euclidean, cell units) to ``cell`` within ``max_cells``, or None."""
    nx, ny = blocked.shape
    r = int(math.ceil(max_cells))
    i0, j0 = cell
    ci, cj = np.meshgrid(np.arange(max(0, i0 - r), min(nx, i0 + r + 1)), np.arange(max(0, j0 - r), min(ny, j0 + r + 1)),
                         indexing="ij")
    if ci.size == 0:
        return None
    d = np.hypot(ci - i0, cj - j0)
    ok = ~blocked[ci, cj] & (d <= max_cells)
    if not ok.any():
        return None
    k = np.argmin(np.where(ok, d, np.inf))
    return int(ci.ravel()[k]), int(cj.ravel()[k])


def plan_path(points_N, start_N, goal_N, clearance_m: float, *, res: float = 0.1, margins_m=(3.0, 6.0),
              goal_tolerance_m: float = 0.6, start_escape_m: float = 1.0, node: int = 0) -> Plan:
    """A collision-free path (module docstring) from ``start_N`` to ``goal_N`` (3,) over the obstacle
    points ``points_N`` (M, 3), all in node ``node``'s frame (m). The grid covers start and goal with
    each margin of ``margins_m`` in turn until a path is found. A goal inside the inflated obstacles
    is moved to the nearest free point within ``goal_tolerance_m`` (``goal_adjusted``); a start
    inside them (after the map grew) to the nearest free point within ``start_escape_m``, which the
    path then begins with. Raises :class:`NoPath` (why, in the message)."""
    start = np.asarray(start_N, float).reshape(3)
    goal = np.asarray(goal_N, float).reshape(3)
    if not (np.all(np.isfinite(start)) and np.all(np.isfinite(goal))):
        raise NoPath("start or goal is not finite")
    P = np.asarray(points_N, float).reshape(-1, 3)
    z_lo = min(start[2], goal[2]) - clearance_m
    z_hi = max(start[2], goal[2]) + clearance_m
    why = ""
    for margin in margins_m:
        grid = Grid.around(np.stack([start[:2], goal[:2]]), res, margin)
        blocked = inflate(occupancy(P, grid, z_lo, z_hi), res, clearance_m)
        sc, gc = grid.cell(start), grid.cell(goal)
        s_adj = g_adj = False
        if blocked[sc]:
            nf = _nearest_free(blocked, sc, start_escape_m / res)
            if nf is None:
                raise NoPath(f"the vehicle at {start.round(2).tolist()} is inside the inflated obstacles "
                             f"with no free cell within {start_escape_m} m")
            sc, s_adj = nf, True
        if blocked[gc]:
            nf = _nearest_free(blocked, gc, goal_tolerance_m / res)
            if nf is None:
                raise NoPath(f"the goal {goal.round(2).tolist()} is inside the inflated obstacles "
                             f"(no free point within {goal_tolerance_m} m)")
            gc, g_adj = nf, True
        try:
            cells, cost, expanded = astar(blocked, sc, gc)
        except NoPath as e:
            why = str(e)
            continue
        xy = grid.centre(cells[:, 0], cells[:, 1])
        xy[0] = grid.centre(*sc) if s_adj else start[:2]
        xy[-1] = grid.centre(*gc) if g_adj else goal[:2]
        xy = shortcut(blocked, grid, xy)
        if s_adj:
            xy = np.vstack([start[:2], xy])
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        L = float(seg.sum())
        s = np.concatenate([[0.0], np.cumsum(seg)]) / L if L > 0 else np.zeros(len(xy))
        z = start[2] + s * (goal[2] - start[2])
        return Plan(points_N=np.column_stack([xy, z]), length_m=L, grid_cost_m=cost * res, expanded=expanded,
                    goal_adjusted=g_adj, start_adjusted=s_adj, node=int(node))
    raise NoPath(why or "no path")

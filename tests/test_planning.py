"""Onboard planning (frontend/planning): A* against Dijkstra, paths against the true room geometry,
the obstacle map's re-anchoring against the simulator's ray casts, the autopilot's control step."""

from __future__ import annotations

import math

import numpy as np
import pytest

from frontend.planning.grid import Grid, NoPath, astar, inflate, occupancy, plan_path, segment_free, shortcut
from frontend.planning.obstacle_map import ObstacleMap, keyframe_points_N, reexpress_points, voxel_mean
from shared.geometry import euler_zyx_from_rot, rot_from_euler_zyx, rot_z, se3, se3_inv, yaw_of
from shared.messages import Edge, FilterState, Goal, Keyframe


# --------------------------------------------------------------------------------------------
# A*: optimal on a grid (checked against an independent shortest-path solver)
# --------------------------------------------------------------------------------------------
def dijkstra_cost(blocked: np.ndarray, s, g) -> float:
    """Shortest 8-connected path cost (cells) with scipy's Dijkstra on the same graph A* searches
    (no diagonal step past a blocked orthogonal neighbour)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    nx, ny = blocked.shape
    rows, cols, w = [], [], []
    for i in range(nx):
        for j in range(ny):
            if blocked[i, j]:
                continue
            for di, dj, c in ((1, 0, 1.0), (-1, 0, 1.0), (0, 1, 1.0), (0, -1, 1.0), (1, 1, math.sqrt(2)),
                              (1, -1, math.sqrt(2)), (-1, 1, math.sqrt(2)), (-1, -1, math.sqrt(2))):
                a, b = i + di, j + dj
                if not (0 <= a < nx and 0 <= b < ny) or blocked[a, b]:
                    continue
                if di and dj and (blocked[i + di, j] or blocked[i, j + dj]):
                    continue
                rows.append(i * ny + j)
                cols.append(a * ny + b)
                w.append(c)
    G = coo_matrix((w, (rows, cols)), shape=(nx * ny, nx * ny)).tocsr()
    return float(dijkstra(G, indices=s[0] * ny + s[1])[g[0] * ny + g[1]])


def path_cost(cells: np.ndarray) -> float:
    d = np.abs(np.diff(cells, axis=0))
    assert np.all(d.max(axis=1) == 1), "every step goes to a neighbouring cell"
    return float(np.sum(np.where(d.sum(axis=1) == 2, math.sqrt(2), 1.0)))


def test_astar_on_an_empty_grid_is_the_octile_distance():
    free = np.zeros((30, 20), bool)
    for s, g in (((0, 0), (29, 19)), ((3, 17), (25, 2)), ((5, 5), (5, 18))):
        cells, cost, _ = astar(free, s, g)
        dx, dy = abs(s[0] - g[0]), abs(s[1] - g[1])
        assert cost == pytest.approx(max(dx, dy) + (math.sqrt(2) - 1) * min(dx, dy), abs=1e-12)
        assert path_cost(cells) == pytest.approx(cost, abs=1e-9)
        assert tuple(cells[0]) == s and tuple(cells[-1]) == g


@pytest.mark.parametrize("seed", range(6))
def test_astar_is_optimal_against_dijkstra(seed):
    rng = np.random.default_rng(seed)
    blocked = rng.random((25, 18)) < 0.3
    s, g = (0, 0), (24, 17)
    blocked[s] = blocked[g] = False
    ref = dijkstra_cost(blocked, s, g)
    if not np.isfinite(ref):
        with pytest.raises(NoPath):
            astar(blocked, s, g)
        return
    cells, cost, _ = astar(blocked, s, g)
    assert cost == pytest.approx(ref, abs=1e-9)
    assert path_cost(cells) == pytest.approx(ref, abs=1e-9)
    assert not blocked[cells[:, 0], cells[:, 1]].any()


def test_astar_through_a_door_in_a_wall():
    """A wall across the grid with a one-cell door: the shortest path goes through the door, and
    its cost is the sum of the two octile distances (start -> door -> goal)."""
    blocked = np.zeros((21, 21), bool)
    blocked[10, :] = True
    blocked[10, 15] = False
    cells, cost, _ = astar(blocked, (0, 0), (20, 0))
    assert [10, 15] in cells.tolist()
    octile = lambda a, b: max(abs(a[0] - b[0]), abs(a[1] - b[1])) + (math.sqrt(2) - 1) * min(  # noqa: E731
        abs(a[0] - b[0]), abs(a[1] - b[1]))
    # the door cell must be entered and left orthogonally (no corner cutting past the wall)
    expect = octile((0, 0), (9, 15)) + 2 + octile((11, 15), (20, 0))
    assert cost == pytest.approx(expect, abs=1e-9)
    assert cost == pytest.approx(dijkstra_cost(blocked, (0, 0), (20, 0)), abs=1e-9)
    blocked[10, 15] = True
    with pytest.raises(NoPath, match="no free path"):
        astar(blocked, (0, 0), (20, 0))
    with pytest.raises(NoPath, match="blocked"):
        astar(blocked, (10, 3), (20, 0))
    with pytest.raises(NoPath, match="outside"):
        astar(blocked, (0, 0), (30, 0))


def test_inflation_keeps_every_free_point_the_clearance_away():
    """Every point of every free cell is at least the clearance from every obstacle point."""
    rng = np.random.default_rng(3)
    P = np.column_stack([rng.uniform(0, 5, 40), rng.uniform(0, 4, 40), np.zeros(40)])
    grid = Grid(0.0, 0.0, 0.1, 50, 40)
    blocked = inflate(occupancy(P, grid, -1, 1), grid.res, 0.3)
    i, j = np.nonzero(~blocked)
    corners = np.concatenate([grid.centre(i, j) + np.array(o) * grid.res / 2
                              for o in ((-1, -1), (-1, 1), (1, -1), (1, 1))])
    d = np.linalg.norm(corners[:, None, :] - P[None, :, :2], axis=2).min(axis=1)
    assert d.min() >= 0.3 - 1e-9
    assert blocked.sum() < 0.9 * blocked.size  # (and it does not block everything)


def test_shortcut_is_free_and_not_longer():
    blocked = np.zeros((40, 40), bool)
    blocked[15:25, 5:35] = True
    grid = Grid(0.0, 0.0, 0.1, 40, 40)
    cells, cost, _ = astar(blocked, (2, 20), (38, 20))
    xy = grid.centre(cells[:, 0], cells[:, 1])
    sc = shortcut(blocked, grid, xy)
    assert len(sc) < len(xy)
    L = np.linalg.norm(np.diff(sc, axis=0), axis=1).sum()
    assert L <= cost * grid.res + 1e-9
    assert all(segment_free(blocked, grid, a, b) for a, b in zip(sc, sc[1:]))
    assert np.allclose(sc[0], xy[0]) and np.allclose(sc[-1], xy[-1])


# --------------------------------------------------------------------------------------------
# Paths against the true geometry of the hall (partition with a door, columns, tables, boxes)
# --------------------------------------------------------------------------------------------
def surface_points(world, spacing: float = 0.02) -> np.ndarray:
    """Points every ``spacing`` m on every surface of the simulated room (a perfect map)."""
    out = []
    for s in world.surfaces:
        u = np.arange(0.0, s.su + 1e-9, spacing)
        v = np.arange(0.0, s.sv + 1e-9, spacing)
        U, V = np.meshgrid(u, v)
        out.append(s.o + U.reshape(-1, 1) * s.eu + V.reshape(-1, 1) * s.ev)
    return np.concatenate(out)


@pytest.fixture(scope="module")
def hall():
    from tools.sim.world import build_world

    return build_world("hall", seed=0)


@pytest.mark.parametrize("start,goal", [
    ((-3.0, -1.0, -1.0), (3.6, 0.4, -1.0)),  # through the door, around the column behind it
    ((3.6, 0.4, -1.0), (2.4, -2.7, -1.2)),  # past the crate and the table
    ((2.4, -2.7, -1.2), (-3.5, 0.5, -1.1)),  # back through the door, past the southern table
    ((-4.0, -2.5, -1.5), (4.0, 0.0, -1.5)),
])
def test_paths_are_collision_free_against_the_true_room(hall, start, goal):
    """Planned on a perfect map of the room (points on every surface, the frames' origin at W), the
    path keeps the vehicle's radius plus margin from everything, checked along the path every
    centimetre with the simulator's exact distance to the room's geometry."""
    radius, margin = 0.25, 0.1
    P = surface_points(hall)
    plan = plan_path(P, start, goal, radius + margin)
    path = plan.points_N
    assert np.allclose(path[0], start) and np.allclose(path[-1], goal)
    dense = np.concatenate([a + np.linspace(0, 1, max(2, int(np.linalg.norm(b - a) / 0.01)))[:, None] * (b - a)
                            for a, b in zip(path, path[1:])])
    d, names = hall.clearance(dense, floor=True)
    k = int(np.argmin(d))
    # the map's points are 2 cm apart: the guarantee holds to within half of that
    assert d[k] >= radius + margin - 0.011, (dense[k], names[k], d[k])
    straight = np.linalg.norm(np.asarray(goal)[:2] - np.asarray(start)[:2])
    assert straight <= plan.length_m <= plan.grid_cost_m + 1e-9
    # and the straight line would have hit something (the test is about avoiding obstacles)
    line = np.asarray(start) + np.linspace(0, 1, 500)[:, None] * (np.asarray(goal) - np.asarray(start))
    assert hall.clearance(line)[0].min() < radius + margin


def test_plan_path_bad_ends(hall):
    P = surface_points(hall)
    with pytest.raises(NoPath, match="goal .* inside the inflated obstacles"):
        plan_path(P, (-3.0, -1.0, -1.0), (-1.4, -0.4, -1.0), 0.35)  # inside the southern column
    plan = plan_path(P, (-3.0, -1.0, -1.0), (-1.4, 0.0, -1.0), 0.35)  # 0.2 m from it: moved off
    assert plan.goal_adjusted and hall.clearance(plan.points_N[-1])[0][0] >= 0.35 - 0.011
    plan = plan_path(P, (-1.4, 0.0, -1.0), (-3.0, -1.0, -1.0), 0.35)  # the vehicle got close: it escapes
    assert plan.start_adjusted and np.allclose(plan.points_N[0], (-1.4, 0.0, -1.0))
    with pytest.raises(NoPath, match="not finite"):
        plan_path(P, (np.nan, 0, 0), (0, 0, 0), 0.35)


# --------------------------------------------------------------------------------------------
# The obstacle map: keyframe depth in node coordinates, re-anchored at each reset
# --------------------------------------------------------------------------------------------
def node_frame(T_WB: np.ndarray) -> np.ndarray:
    """Gravity-aligned frame of a body pose: its position and yaw (shared/MODEL.md "Frames")."""
    return se3(rot_z(yaw_of(T_WB[:3, :3])), T_WB[:3, 3])


def keyframe_at(world, camera, T_WB: np.ndarray, node: int) -> Keyframe:
    """The keyframe message the front end would send for an ideal image at body pose ``T_WB``."""
    from tools.sim.render import Renderer

    _, depth = Renderer(world, camera).render(T_WB @ camera.T_BC)
    d = np.where(np.isfinite(depth), np.round(depth * 1000.0), 0).astype("<u2")
    roll, pitch, _ = euler_zyx_from_rot(T_WB[:3, :3])
    return Keyframe(node=node, t=0.0, roll=float(roll), pitch=float(pitch), fx=camera.fx, fy=camera.fy, cx=camera.cx,
                    cy=camera.cy, width=camera.width, height=camera.height, T_BC=camera.T_BC.ravel().tolist(),
                    depth=d.tobytes())


def edge_between(T_WNa: np.ndarray, T_WNb: np.ndarray, a: int) -> Edge:
    rel = se3_inv(T_WNa) @ T_WNb
    return Edge(from_node=a, to_node=a + 1, t=0.0, translation=rel[:3, 3].tolist(), yaw=float(yaw_of(rel[:3, :3])),
                covariance=np.diag([1e-6, 1e-6, 1e-6, 1e-7]).ravel().tolist())


@pytest.fixture(scope="module")
def camera():
    from tools.sim.simulate import prepare

    return prepare("hover", width=160, height=120)[1].camera


def test_keyframe_points_are_where_the_ray_casts_hit(hall, camera):
    """Depth back-projected into the keyframe's node frame, mapped to W with the true node pose,
    equals the simulator's ray-cast hits of the same pixels (to the millimetre quantisation)."""
    T_WB = se3(rot_from_euler_zyx(0.05, -0.08, 0.7), [-2.5, -1.2, -1.1])
    kf = keyframe_at(hall, camera, T_WB, node=3)
    P_N = keyframe_points_N(kf, stride=4, max_range_m=10.0)
    T_WN = node_frame(T_WB)
    P_W = P_N @ T_WN[:3, :3].T + T_WN[:3, 3]
    # independent: ray cast through the same pixels from the true camera pose
    d = np.frombuffer(kf.depth, "<u2").reshape(kf.height, kf.width)[::4, ::4]
    v, u = np.nonzero(d > 0)
    u, v = u * 4, v * 4
    T_WC = T_WB @ camera.T_BC
    rays_C = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones(u.size)], 1)
    t, _, _ = hall.raycast(np.tile(T_WC[:3, 3], (u.size, 1)), rays_C @ T_WC[:3, :3].T)
    hits = T_WC[:3, 3] + t[:, None] * (rays_C @ T_WC[:3, :3].T)
    err = np.linalg.norm(P_W - hits, axis=1) / np.linalg.norm(rays_C, axis=1)  # per mm of depth
    assert len(P_N) > 500 and err.max() < 0.6e-3


def test_map_reanchored_at_a_reset_lands_where_the_truth_says(hall, camera):
    """Keyframe j mapped in node j, then re-expressed in node j+1 through the edge j -> j+1 (from
    the true node frames): mapped to W with node j+1's true pose, every point lies on the true
    room surface (distance 0 to the geometry, up to the voxel mean and the depth's millimetres)."""
    T_WB_j = se3(rot_from_euler_zyx(0.03, -0.05, 0.4), [-3.0, -1.0, -1.0])
    T_WB_k = se3(rot_from_euler_zyx(-0.02, 0.04, 1.3), [-2.2, -0.4, -1.2])  # 0.9 rad of yaw later
    N_j, N_k = node_frame(T_WB_j), node_frame(T_WB_k)
    m = ObstacleMap(voxel_m=0.05, stride=2, max_range_m=8.0, node=2)
    m.add_keyframe(keyframe_at(hall, camera, T_WB_j, node=2))
    before = m.points_N.copy()
    assert not m.advance(3)  # no edge yet: nothing moves
    m.add_edge(edge_between(N_j, N_k, 2))
    assert m.advance(3) and m.node == 3
    # the points moved by exactly the edge's inverse
    assert np.allclose(m.points_N, reexpress_points(before, *_edge_xyz_yaw(N_j, N_k)), atol=1e-12)
    P_W = m.points_N @ N_k[:3, :3].T + N_k[:3, 3]
    d = np.abs(hall.clearance(P_W, floor=True)[0])
    # on the surfaces: to the depth's millimetres, except voxels across a concave corner, whose mean
    # point sits between the two faces (at most half a voxel off)
    assert len(P_W) > 300 and np.quantile(d, 0.95) < 0.003 and d.max() < 0.5 * m.voxel_m
    # a wrong re-anchoring (the edge's yaw ignored) would put them off the surfaces
    bad = reexpress_points(before, N_k[:3, 3] - N_j[:3, 3], 0.0) @ N_k[:3, :3].T + N_k[:3, 3]
    assert np.median(np.abs(hall.clearance(bad, floor=True)[0])) > 0.05


def _edge_xyz_yaw(N_a, N_b):
    rel = se3_inv(N_a) @ N_b
    return rel[:3, 3], yaw_of(rel[:3, :3])


def test_map_takes_keyframes_and_edges_in_any_order(hall, camera):
    poses = [se3(rot_from_euler_zyx(0.0, 0.0, y), [x, -1.0, -1.0]) for x, y in ((-3.0, 0.0), (-2.8, 0.3), (-2.6, 0.6))]
    N = [node_frame(T) for T in poses]
    kfs = [keyframe_at(hall, camera, T, node=j + 1) for j, T in enumerate(poses)]
    edges = [edge_between(N[j], N[j + 1], j + 1) for j in range(2)]
    ref = ObstacleMap(voxel_m=0.0, node=1)  # in order
    ref.add_keyframe(kfs[0])
    for j in range(2):
        ref.add_edge(edges[j])
        ref.advance(j + 2)
        ref.add_keyframe(kfs[j + 1])
    shuffled = ObstacleMap(voxel_m=0.0, node=1)  # a keyframe before its edge, a late keyframe
    shuffled.add_keyframe(kfs[2])
    shuffled.add_edge(edges[1])
    shuffled.add_edge(edges[0])
    shuffled.add_keyframe(kfs[1])
    assert shuffled.advance(3)
    shuffled.add_keyframe(kfs[0])
    key = lambda P: P[np.lexsort(np.round(P, 9).T)]  # noqa: E731
    assert len(ref) == len(shuffled) and np.allclose(key(ref.points_N), key(shuffled.points_N), atol=1e-9)
    P_W = ref.points_N @ N[2][:3, :3].T + N[2][:3, 3]
    assert np.abs(hall.clearance(P_W, floor=True)[0]).max() < 0.01


def test_voxel_mean_keeps_one_point_per_voxel():
    rng = np.random.default_rng(0)
    centres = rng.integers(-50, 50, (200, 3)) * 0.1 + 0.05
    centres = np.unique(np.round(centres, 6), axis=0)
    P = np.repeat(centres, 4, axis=0) + rng.uniform(-0.02, 0.02, (len(centres) * 4, 3))
    V = voxel_mean(P, 0.1)
    assert len(V) == len(centres)
    order = lambda A: A[np.lexsort(A.T)]  # noqa: E731
    assert np.allclose(order(V), order(P.reshape(-1, 4, 3).mean(axis=1)), atol=1e-12)


# --------------------------------------------------------------------------------------------
# The autopilot's control step
# --------------------------------------------------------------------------------------------
def state(t, node, p, yaw=0.0, v=(0.0, 0.0, 0.0)) -> FilterState:
    from shared.geometry import quat_from_euler_zyx

    return FilterState(t=t, node=node, p_NB=list(map(float, p)), q_NB_xyzw=quat_from_euler_zyx(0.0, 0.0, yaw).tolist(),
                       v_B=list(map(float, v)), b_g=[0.0] * 3, b_a=[0.0] * 2, P=np.eye(14).ravel().tolist())


def test_autopilot_reanchors_its_path_and_goal_at_a_new_node():
    """The same control step before and after a reset: the estimate, the goal and the path are all
    re-expressed with the edge, so the command is the same."""
    from frontend.planning.autopilot import Autopilot

    ap = Autopilot()
    ap.on_goal(Goal(goal_id=5, frame="node", node=0, position=[3.0, 1.0, 0.0]))
    assert ap.on_state(state(0.0, 0, [0.5, 0.2, 0.0], yaw=0.3))[0] is not None
    ap.plan_step()  # empty map: a straight path
    assert ap.path is not None and np.allclose(ap.path[-1], [3.0, 1.0, 0.0])
    p, yaw = np.array([0.6, 0.25, 0.0]), 0.32
    c0, _ = ap.on_state(state(0.02, 0, p, yaw=yaw, v=(0.1, 0, 0)))
    # node 1 starts at (0.55, 0.2, 0) with yaw 0.31 in node 0
    e = Edge(from_node=0, to_node=1, t=0.02, translation=[0.55, 0.2, 0.0], yaw=0.31,
             covariance=np.diag([1e-6] * 4).ravel().tolist())
    ap2 = Autopilot()
    ap2.on_goal(Goal(goal_id=5, frame="node", node=0, position=[3.0, 1.0, 0.0]))
    ap2.on_state(state(0.0, 0, [0.5, 0.2, 0.0], yaw=0.3))
    ap2.plan_step()
    assert ap2.on_state(state(0.02, 1, p, yaw=yaw))[0] is None  # its edge has not come yet: no command
    ap2.on_edge(e)
    p1 = reexpress_points(p, e.translation, e.yaw)[0]
    c1, _ = ap2.on_state(state(0.02, 1, p1, yaw=yaw - e.yaw, v=(0.1, 0, 0)))
    assert np.allclose(c0.omega_B, c1.omega_B, atol=1e-9) and c0.thrust == pytest.approx(c1.thrust, abs=1e-9)
    assert np.allclose(ap2._goal_now(5), reexpress_points([3.0, 1.0, 0.0], e.translation, e.yaw)[0])


def test_autopilot_reports_a_reached_goal_once_and_holds_it():
    from frontend.planning.autopilot import Autopilot

    ap = Autopilot()
    ap.on_goal(Goal(goal_id=1, frame="node", node=0, position=[0.05, 0.0, 0.0]))
    _, r = ap.on_state(state(0.0, 0, [0.0, 0.0, 0.0]))
    assert r is not None and r.goal_id == 1 and r.distance == pytest.approx(0.05)
    _, r2 = ap.on_state(state(0.02, 0, [0.0, 0.0, 0.0]))
    assert r2 is None and np.allclose(ap.hold, [0.05, 0.0, 0.0])
    # moving fast through the goal does not count as reaching it
    ap.on_goal(Goal(goal_id=2, frame="node", node=0, position=[1.0, 0.0, 0.0]))
    assert ap.on_state(state(0.04, 0, [1.0, 0.0, 0.0], v=(0.5, 0, 0)))[1] is None
    # live start-up: no command until the states have flowed for ready_s and the VO made a node
    ap3 = Autopilot()
    assert ap3.on_state(state(0.0, 0, [0, 0, 0]), t_wall=100.0)[0] is None
    assert ap3.on_state(state(5.0, 0, [0, 0, 0]), t_wall=100.2)[0] is None  # node 0 only
    for k in range(1, 200):
        cmd, _ = ap3.on_state(state(5.0 + 0.02 * k, 1, [0, 0, 0]), t_wall=100.2 + 0.02 * k)
        if cmd is not None:
            break
    assert 100.2 + 0.02 * k - 100.0 == pytest.approx(3.0, abs=0.021)  # 3 s after the first state arrived
    ap4 = Autopilot()  # a stall in the stream restarts the count
    for k in range(0, 400):
        t_wall = 10.0 + 0.02 * k + (0.5 if k >= 100 else 0.0)
        if ap4.on_state(state(0.02 * k, 1, [0, 0, 0]), t_wall=t_wall)[0] is not None:
            break
    assert t_wall == pytest.approx(10.0 + 0.5 + 2.0 + 3.0, abs=0.021)

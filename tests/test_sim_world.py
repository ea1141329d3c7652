"""Simulator world: geometry of the ray-casting scene against analytic planes and a brute-force
ray/rectangle intersection, texture contrast, viewer meshes, determinism and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from tools.sim.layouts import LAB, OFFICE, ROOM, Box, Layout
from tools.sim.textures import grey
from tools.sim.world import build_world


@pytest.fixture(scope="module")
def room():
    return build_world("room", seed=0)


@pytest.fixture(scope="module")
def lab():
    return build_world("lab", seed=3)


@pytest.fixture(scope="module")
def bare_room():
    return build_world("room", seed=0, decorations=False)


def _free_points(layout, n, rng, margin=0.3):
    pts = []
    while len(pts) < n:
        p = np.array([rng.uniform(*layout.x_range), rng.uniform(*layout.y_range),
                      -rng.uniform(0.05, layout.height - 0.05)])
        if layout.is_free(p, margin):
            pts.append(p)
    return np.array(pts)


def _brute_force(world, o, d):
    """Nearest hit of each ray over all surfaces as rectangles (independent of Embree): (t, surface)."""
    S = world.surfaces
    N = np.array([s.n for s in S])
    O = np.array([s.o for s in S])
    EU = np.array([s.eu for s in S])
    EV = np.array([s.ev for s in S])
    su = np.array([s.su for s in S])
    sv = np.array([s.sv for s in S])
    den = d @ N.T  # (R, S)
    num = np.einsum("sk,sk->s", N, O)[None, :] - o @ N.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = num / den
    P = o[:, None, :] + t[..., None] * d[:, None, :]
    rel = P - O[None]
    u = np.einsum("rsk,sk->rs", rel, EU)
    v = np.einsum("rsk,sk->rs", rel, EV)
    ok = (t > 1e-9) & (u >= -1e-9) & (u <= su + 1e-9) & (v >= -1e-9) & (v <= sv + 1e-9) & np.isfinite(t)
    t = np.where(ok, t, np.inf)
    return t.min(axis=1), t.argmin(axis=1), np.sort(t, axis=1)


def test_ray_down_hits_floor_at_one_metre(room):
    t, n, sid = room.raycast([[0.0, 0.0, -1.0]], [[0.0, 0.0, 1.0]])
    assert t[0] == pytest.approx(1.0, abs=1e-12)
    assert room.surfaces[sid[0]].name == "floor"
    np.testing.assert_allclose(n[0], [0.0, 0.0, -1.0])


def test_ray_north_hits_north_wall(room, bare_room):
    # At 0.2 m height nothing stands between the origin and the north wall (x = 4) along y = 0.
    t, _, sid = room.raycast([[0.0, 0.0, -0.2]], [[1.0, 0.0, 0.0]])
    assert t[0] == pytest.approx(4.0, abs=1e-12)
    assert room.surfaces[sid[0]].name == "wall-north"
    # At 1 m height: the wall itself, or a decoration hung on it (its front plane, a few cm off).
    t, _, sid = room.raycast([[0.0, 0.0, -1.0]], [[1.0, 0.0, 0.0]])
    s = room.surfaces[sid[0]]
    assert s.name == "wall-north" or s.group.startswith("decor:north")
    assert 3.95 <= t[0] <= 4.0
    assert t[0] == pytest.approx(s.o[0], abs=1e-12)  # the hit surface's plane is x = t
    bare = bare_room
    t, _, sid = bare.raycast([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]], [[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    np.testing.assert_allclose(t, [4.0, 4.0], atol=1e-12)
    assert [bare.surfaces[i].name for i in sid] == ["wall-north", "wall-south"]


@pytest.mark.parametrize("layout", [ROOM, LAB, OFFICE], ids=lambda x: x.name)
def test_box_tops_at_their_heights(layout, bare_room, lab):
    world = {"room": bare_room, "lab": lab}.get(layout.name) or build_world(layout, seed=0, decorations=False)
    assert layout.is_free((0.0, 0.0, -1.0))
    for b in layout.boxes:
        if b.min_xyz[2] <= -layout.height + 1e-9:
            continue  # reaches the ceiling: no visible top
        c = [(b.min_xyz[0] + b.max_xyz[0]) / 2, (b.min_xyz[1] + b.max_xyz[1]) / 2]
        start = -layout.height + 0.01
        t, n, sid = world.raycast([[c[0], c[1], start]], [[0.0, 0.0, 1.0]])
        assert start + t[0] == pytest.approx(b.min_xyz[2], abs=1e-12), b.name
        assert world.surfaces[sid[0]].name == f"box:{b.name}:top"
        np.testing.assert_allclose(n[0], [0, 0, -1])


@pytest.mark.parametrize("which", ["room", "lab", "office"])
def test_raycast_matches_brute_force(which, room, lab):
    world = {"room": room, "lab": lab}.get(which) or build_world(which, seed=1)
    rng = np.random.default_rng(5)
    o = _free_points(world.layout, 1500, rng)
    d = rng.normal(size=(1500, 3)) * rng.uniform(0.2, 3.0, (1500, 1))  # non-unit lengths on purpose
    t, n, sid = world.raycast(o, d)
    t_ref, s_ref, t_sorted = _brute_force(world, o, d)
    assert np.all(np.isfinite(t)), "the room is closed: rays from inside always hit"
    np.testing.assert_allclose(t, t_ref, rtol=0, atol=1e-9)
    unique = (t_sorted[:, 1] - t_sorted[:, 0]) > 1e-6  # not at an edge shared by two faces
    assert np.mean(sid[unique] == s_ref[unique]) == 1.0
    # every surface is seen from its front: normals face the ray origins
    assert np.all(np.einsum("ij,ij->i", n, d) < 0)


def test_surface_axes_and_uv(room):
    for s in room.surfaces:
        np.testing.assert_allclose(np.cross(s.eu, s.ev), -s.n, atol=1e-12)
        if abs(s.n[2]) < 0.5:
            np.testing.assert_allclose(s.ev, [0, 0, 1])  # walls read upright: image down = W down
    # the corner o + su eu + sv ev has texture coordinates (su, sv)
    ids = np.arange(len(room.surfaces))
    far = np.array([s.o + s.su * s.eu + s.sv * s.ev for s in room.surfaces])
    uv = room.surface_uv(ids, far)
    np.testing.assert_allclose(uv, [[s.su, s.sv] for s in room.surfaces], atol=1e-12)


def test_north_wall_reads_west_to_east(room):
    s = next(s for s in room.surfaces if s.name == "wall-north")
    np.testing.assert_allclose(s.eu, [0, 1, 0])  # looking north, image right is east
    np.testing.assert_allclose(s.o, [4.0, -3.0, -3.0])  # top-left: west end, ceiling


def test_textures_have_contrast(room, lab):
    for world in (room, lab):
        for s, img in zip(world.surfaces, world.atlas.images):
            if s.kind == "frame":
                continue  # the 1-3 cm edges of decorations
            assert grey(img.astype(float)).std() >= 30.0, s.name
            # and at mid scale (what is seen from ~4 m): level 2 of the mip pyramid
            i = world.surfaces.index(s)
            img2, texel2 = world.atlas.level_image(i, level=2)
            assert texel2 == pytest.approx(4 * world.atlas.texel_m[i])
            assert img2.shape[0] == pytest.approx(img.shape[0] / 4, abs=1)
            assert abs(float(img2.astype(float).mean()) - float(img.astype(float).mean())) < 2.0  # area averages
            assert grey(img2.astype(float)).std() >= 25.0, s.name


def test_walls_are_decorated_and_decorations_sit_on_walls(room):
    lay = room.layout
    decor = [s for s in room.surfaces if s.group.startswith("decor:")]
    fronts = [s for s in decor if s.name.endswith(":front")]
    assert len(fronts) >= 8
    assert sum(s.kind == "door" for s in fronts) == 1
    for wall in ("north", "south", "east", "west"):
        assert any(s.group.startswith(f"decor:{wall}") for s in fronts), wall
    for s in decor:
        c = s.corners()
        assert np.all(c[:, 0] >= lay.x_range[0] - 1e-9) and np.all(c[:, 0] <= lay.x_range[1] + 1e-9)
        assert np.all(c[:, 1] >= lay.y_range[0] - 1e-9) and np.all(c[:, 1] <= lay.y_range[1] + 1e-9)
        assert np.all(c[:, 2] >= -lay.height) and np.all(c[:, 2] <= 0.0)
        # within 3 cm of the wall it hangs on
        d_wall = np.min([c[:, 0].min() - lay.x_range[0], lay.x_range[1] - c[:, 0].max(),
                         c[:, 1].min() - lay.y_range[0], lay.y_range[1] - c[:, 1].max()])
        assert d_wall <= 0.03 + 1e-9, s.name
        # never inside a piece of furniture
        mid = c.mean(axis=0)
        for b in lay.boxes:
            inside = all(b.min_xyz[k] + 1e-6 < mid[k] < b.max_xyz[k] - 1e-6 for k in range(3))
            assert not inside, (s.name, b.name)


def test_meshes_cover_the_layout(room):
    names = [n for n, _ in room.meshes]
    for req in ["floor", "ceiling", "wall-north", "wall-south", "wall-east", "wall-west"]:
        assert req in names
    meshes = dict(room.meshes)
    for b in ROOM.boxes:
        m = meshes[f"box:{b.name}"]
        V = m.vertex.positions.numpy()
        np.testing.assert_allclose(V.min(axis=0), b.min_xyz, atol=1e-6)
        np.testing.assert_allclose(V.max(axis=0), b.max_xyz, atol=1e-6)
    V = meshes["floor"].vertex.positions.numpy()
    np.testing.assert_allclose(V.min(axis=0), [-4, -3, 0], atol=1e-6)
    np.testing.assert_allclose(V.max(axis=0), [4, 3, 0], atol=1e-6)
    for _, m in room.meshes:
        C = m.vertex.colors.numpy()
        F = m.triangle.indices.numpy()
        assert C.shape == m.vertex.positions.numpy().shape and C.min() >= 0.0 and C.max() <= 1.0
        assert F.min() >= 0 and F.max() < len(C)
    # floor triangles are wound counter-clockwise seen from above (normal -z in NED)
    m = meshes["floor"]
    V, F = m.vertex.positions.numpy().astype(float), m.triangle.indices.numpy()
    nrm = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    assert np.all(nrm[:, 2] < 0)


SMALL = Layout("small", (-1.5, 1.5), (-1.2, 1.2), 2.4, (Box("cube", "metal", (0.3, -0.3, -0.6), (0.9, 0.3, 0.0)),))


def test_deterministic_given_seed():
    a = build_world(SMALL, seed=11)
    b = build_world(SMALL, seed=11)
    c = build_world(SMALL, seed=12)
    assert np.array_equal(a.atlas.texels, b.atlas.texels)
    assert [(s.name, s.kind) for s in a.surfaces] == [(s.name, s.kind) for s in b.surfaces]
    assert all(np.array_equal(s.o, t.o) and s.su == t.su for s, t in zip(a.surfaces, b.surfaces))
    floor_a = a.atlas.images[0]
    floor_c = c.atlas.images[0]
    assert floor_a.shape == floor_c.shape and not np.array_equal(floor_a, floor_c)


def test_small_room_decorations_fit():
    for seed in range(4):
        w = build_world(SMALL, seed=seed)
        for s in w.surfaces:
            c = s.corners()
            assert np.all(c[:, 0] >= -1.5 - 1e-9) and np.all(c[:, 0] <= 1.5 + 1e-9), s.name
            assert np.all(c[:, 1] >= -1.2 - 1e-9) and np.all(c[:, 1] <= 1.2 + 1e-9), s.name
            assert np.all(c[:, 2] >= -2.4 - 1e-9) and np.all(c[:, 2] <= 1e-9), s.name


def test_custom_layout_and_bad_input():
    lay = Layout("tiny", (-1.0, 1.0), (-1.0, 1.0), 2.0, (Box("cube", "wood", (0.2, -0.2, -0.4), (0.6, 0.2, 0.0)),))
    w = build_world(lay, seed=0, decorations=False)
    t, _, sid = w.raycast([[0.0, 0.0, -0.2]], [[1.0, 0.0, 0.0]])
    assert t[0] == pytest.approx(0.2, abs=1e-12) and w.surfaces[sid[0]].name == "box:cube:south"
    with pytest.raises(ValueError, match="unknown layout 'nowhere'.*known: hall, lab, office, room"):
        build_world("nowhere")
    with pytest.raises(ValueError, match="box 'out' is not inside the room"):
        out = Box("out", "wood", (0.5, 0.5, -1.0), (1.5, 0.8, 0.0))
        build_world(Layout("bad", (-1.0, 1.0), (-1.0, 1.0), 2.0, (out,)))
    with pytest.raises(ValueError, match=r"must both be \(N, 3\)"):
        w.raycast(np.zeros((2, 3)), np.zeros((3, 3)))

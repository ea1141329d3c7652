"""The simulated world: a layout (``tools.sim.layouts``) turned into textured planar surfaces,
an Open3D ray-casting scene and Open3D meshes for viewers.

Frames and units: W is NED with its origin on the floor at the take-off point (x north, y east,
z down; floor ``z = 0``, ceiling ``z = -height``); metres throughout.

Every visible face is a :class:`Surface`: an axis-aligned rectangle with a normal ``n`` pointing
to the side it is seen from, a right axis ``eu`` and a down axis ``ev`` (``eu x ev = -n``, like an
image's x and y axes seen from the front) and an albedo texture in those coordinates
(``tools.sim.textures``). Faces of the room shell (floor, ceiling, four walls), of every layout
``Box`` (hidden faces against the floor, the walls or the ceiling are left out) and of wall
decorations (posters, pictures, whiteboards, cork boards and a door: thin boxes 1-3 cm deep on
the walls; they are not part of ``Layout.boxes``, so ``Layout.is_free`` ignores them) are
ray-cast as one triangle mesh, two triangles per surface, so ``surface_id = primitive_id // 2``.
Hit distances are refined in float64 on the hit surface's plane, so they are exact to rounding.

Textures are stored as a mip-mapped atlas (:class:`TextureAtlas`) for the renderer.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from tools.sim import layouts as _layouts
from tools.sim.layouts import Box, Layout
from tools.sim.textures import make_texture

__all__ = ["Surface", "TextureAtlas", "World", "build_world", "WALL_KINDS", "MIP_LEVELS"]

#: Wall finishes the builder chooses from (one per wall, seeded).
WALL_KINDS = ("brick", "wallpaper", "blockwork")
#: Number of mip levels (texel sizes s0, 2 s0, 4 s0, ...).
MIP_LEVELS = 5
_DOWN = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class Surface:
    """One textured rectangle in W: points ``o + u eu + v ev`` for ``u in [0, su]``, ``v in [0, sv]``."""

    name: str  # e.g. "wall-north", "box:table:top", "decor:poster-2:front"
    group: str  # object it belongs to (one viewer mesh per group): "wall-north", "box:table", ...
    kind: str  # texture family (tools.sim.textures.TEXTURES)
    n: np.ndarray  # (3,) unit normal in W, towards the viewing side
    eu: np.ndarray  # (3,) unit right axis in W
    ev: np.ndarray  # (3,) unit down axis in W (eu x ev = -n)
    o: np.ndarray  # (3,) top-left corner in W (m)
    su: float  # extent along eu (m)
    sv: float  # extent along ev (m)

    def corners(self) -> np.ndarray:
        """(4, 3) corners in W: o, o + su eu, o + su eu + sv ev, o + sv ev."""
        a, b = self.su * self.eu, self.sv * self.ev
        return np.array([self.o, self.o + a, self.o + a + b, self.o + b])


def _axes_for_normal(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(eu, ev) for a face with normal ``n``: upright for walls, north-up for horizontal faces."""
    if abs(n[2]) < 0.5:  # vertical face: down is W +z, right = down x forward (forward = -n)
        ev = _DOWN.copy()
        eu = np.cross(ev, -n)
    elif n[2] < 0:  # faces up (floor, box tops), seen from above: right = east, down = south
        eu, ev = np.array([0.0, 1.0, 0.0]), np.array([-1.0, 0.0, 0.0])
    else:  # faces down (ceiling), seen from below: right = east, down = north
        eu, ev = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])
    return eu, ev


def _face(name: str, group: str, kind: str, n, lo, hi) -> Surface:
    """Surface of the axis-aligned rectangle ``[lo, hi]`` (degenerate along the normal's axis)."""
    n = np.asarray(n, float)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    eu, ev = _axes_for_normal(n)
    s = eu + ev
    o = np.where(s > 0, lo, np.where(s < 0, hi, lo))
    o = np.where(np.abs(n) > 0.5, lo, o)
    su = float(abs(eu @ (hi - lo)))
    sv = float(abs(ev @ (hi - lo)))
    return Surface(name, group, kind, n, eu, ev, o, su, sv)


def _box_faces(group: str, kind: str, lo, hi, skip_planes=(), skip_bottom=True) -> list[Surface]:
    """The faces of an axis-aligned box, leaving out those lying on one of ``skip_planes``.

    ``skip_planes`` are ``(axis, value)`` pairs (a face of the box on such a plane is hidden).
    """
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    out = []
    for axis, label in ((0, ("south", "north")), (1, ("west", "east")), (2, ("top", "bottom"))):
        for side, value in ((0, lo[axis]), (1, hi[axis])):
            if any(a == axis and abs(v - value) < 1e-9 for a, v in skip_planes):
                continue
            n = np.zeros(3)
            n[axis] = -1.0 if side == 0 else 1.0
            fname = label[side]
            if axis == 2 and side == 1 and skip_bottom:
                continue  # bottom face on the floor
            flo, fhi = lo.copy(), hi.copy()
            flo[axis] = fhi[axis] = value
            out.append(_face(f"{group}:{fname}", group, kind, n, flo, fhi))
    return out


def _shell(layout: Layout, rng: np.random.Generator) -> list[Surface]:
    (x0, x1), (y0, y1), h = layout.x_range, layout.y_range, layout.height
    kinds = [WALL_KINDS[i % 3] for i in rng.permutation(4)]
    return [
        _face("floor", "floor", "floor", (0, 0, -1), (x0, y0, 0.0), (x1, y1, 0.0)),
        _face("ceiling", "ceiling", "ceiling", (0, 0, 1), (x0, y0, -h), (x1, y1, -h)),
        _face("wall-north", "wall-north", kinds[0], (-1, 0, 0), (x1, y0, -h), (x1, y1, 0.0)),
        _face("wall-south", "wall-south", kinds[1], (1, 0, 0), (x0, y0, -h), (x0, y1, 0.0)),
        _face("wall-east", "wall-east", kinds[2], (0, -1, 0), (x0, y1, -h), (x1, y1, 0.0)),
        _face("wall-west", "wall-west", kinds[3], (0, 1, 0), (x0, y0, -h), (x1, y0, 0.0)),
    ]


def _room_planes(layout: Layout) -> list[tuple[int, float]]:
    (x0, x1), (y0, y1) = layout.x_range, layout.y_range
    return [(0, x0), (0, x1), (1, y0), (1, y1), (2, -layout.height), (2, 0.0)]


# Decorations: (kind, width range, height range, centre-height range, depth)
_DECOR = (
    ("poster", (0.5, 0.8), (0.7, 1.0), (1.3, 1.7), 0.004),
    ("picture", (0.5, 1.2), (0.4, 0.8), (1.3, 1.7), 0.03),
    ("whiteboard", (1.2, 1.8), (0.9, 1.1), (1.4, 1.6), 0.02),
    ("corkboard", (0.6, 1.0), (0.5, 0.8), (1.3, 1.6), 0.02),
)


def _decorations(layout: Layout, rng: np.random.Generator) -> list[Surface]:
    """Thin boxes on the walls, not overlapping each other, the corners or furniture near a wall."""
    (x0, x1), (y0, y1), H = layout.x_range, layout.y_range, layout.height
    # wall: (name, normal, along-axis, along range, fixed axis, fixed value)
    walls = [
        ("north", np.array([-1.0, 0, 0]), 1, (y0, y1), 0, x1),
        ("south", np.array([1.0, 0, 0]), 1, (y0, y1), 0, x0),
        ("east", np.array([0, -1.0, 0]), 0, (x0, x1), 1, y1),
        ("west", np.array([0, 1.0, 0]), 0, (x0, x1), 1, y0),
    ]
    out: list[Surface] = []
    door_wall = int(rng.integers(4))
    for wi, (wname, n, ax, (a0, a1), fax, fval) in enumerate(walls):
        # occupied intervals along the wall: (a_lo, a_hi, h_lo, h_hi) with h = height above floor
        occupied = []
        for b in layout.boxes:
            gap = (fval - b.max_xyz[fax]) if n[fax] < 0 else (b.min_xyz[fax] - fval)
            if gap < 0.4:
                occupied.append((b.min_xyz[ax] - 0.05, b.max_xyz[ax] + 0.05, -b.max_xyz[2], -b.min_xyz[2] + 0.05))
        items = []
        if wi == door_wall:
            items.append(("door", (0.9, 0.9), (2.05, 2.05), None, 0.015))
        length = a1 - a0
        for _ in range(int(np.ceil(length / 1.6))):
            items.append(_DECOR[int(rng.integers(len(_DECOR)))])
        k = 0
        for kind, wr, hr, cr, depth in items:
            for _attempt in range(30):
                w = float(rng.uniform(*wr))
                h = float(rng.uniform(*hr))
                hc = h / 2 if cr is None else float(rng.uniform(*cr))
                hlo, hhi = hc - h / 2, hc + h / 2
                if hhi > H - 0.15 or hlo < (0.0 if cr is None else 0.3) or w > length - 0.4:
                    continue
                lo_a = float(rng.uniform(a0 + 0.2, a1 - 0.2 - w))
                hi_a = lo_a + w
                clash = any(lo_a < o[1] + 0.1 and hi_a > o[0] - 0.1 and hlo < o[3] + 0.1 and hhi > o[2] - 0.1
                            for o in occupied)
                if clash:
                    continue
                occupied.append((lo_a, hi_a, hlo, hhi))
                lo, hi = np.zeros(3), np.zeros(3)
                lo[ax], hi[ax] = lo_a, hi_a
                lo[2], hi[2] = -hhi, -hlo
                if n[fax] < 0:
                    lo[fax], hi[fax] = fval - depth, fval
                else:
                    lo[fax], hi[fax] = fval, fval + depth
                group = f"decor:{wname}-{kind}-{k}"
                k += 1
                faces = _box_faces(group, "frame", lo, hi, skip_planes=[(fax, fval)], skip_bottom=False)
                for f in faces:
                    if np.allclose(f.n, n):
                        out.append(Surface(f"{group}:front", group, kind, f.n, f.eu, f.ev, f.o, f.su, f.sv))
                    else:
                        out.append(f)
                break
    return out


class TextureAtlas:
    """All surface textures, mip-mapped, packed into one flat ``uint32`` array (RGBA little-endian).

    Texel ``(row i, col j)`` of surface ``s`` at level ``l`` is ``texels[offset[l, s] + i * width[l, s] + j]``
    and covers ``u in [j, j+1) * texel_m[s] * 2**l`` (likewise ``v`` with ``i``).
    """

    def __init__(self, images: list[np.ndarray], texel_m: list[float], levels: int = MIP_LEVELS):
        import cv2

        S = len(images)
        self.levels = levels
        self.texel_m = np.asarray(texel_m, np.float64)
        self.offset = np.zeros((levels, S), np.int64)
        self.width = np.zeros((levels, S), np.int32)
        self.height = np.zeros((levels, S), np.int32)
        chunks = []
        pos = 0
        for s, img in enumerate(images):
            cur = img
            for lev in range(levels):
                h, w = cur.shape[:2]
                rgba = np.empty((h, w, 4), np.uint8)
                rgba[..., :3] = cur
                rgba[..., 3] = 255
                chunks.append(rgba.reshape(-1).view(np.uint32))
                self.offset[lev, s], self.width[lev, s], self.height[lev, s] = pos, w, h
                pos += h * w
                if lev + 1 < levels:
                    nh, nw = max(1, (h + 1) // 2), max(1, (w + 1) // 2)
                    cur = cv2.resize(cur, (nw, nh), interpolation=cv2.INTER_AREA)
        self.texels = np.concatenate(chunks)
        self.images = images  # level-0 RGB uint8 (h, w, 3), one per surface

    def level_image(self, surface: int, cell: float | None = None, level: int | None = None):
        """RGB (h, w, 3) uint8 image of ``surface`` at mip ``level`` (or the coarsest level whose
        texel is at most ``cell`` metres), and that level's texel size (m)."""
        if level is None:
            ratio = 1.0 if cell is None else max(cell / self.texel_m[surface], 1.0)
            level = min(self.levels - 1, int(np.floor(np.log2(ratio))))
        off, w, h = self.offset[level, surface], self.width[level, surface], self.height[level, surface]
        img = self.texels[off:off + w * h].view(np.uint8).reshape(h, w, 4)[..., :3]
        return img, float(self.texel_m[surface] * 2 ** level)

    @property
    def nbytes(self) -> int:
        return int(self.texels.nbytes)


@dataclass
class World:
    """A built world. ``raycast`` is the geometric query; ``Renderer`` (tools.sim.render) draws it."""

    layout: Layout
    seed: int
    surfaces: list[Surface]
    atlas: TextureAtlas
    scene: o3d.t.geometry.RaycastingScene
    # Per-surface tables (S = number of surfaces), float64: plane n . x = plane_d, u = eu . x - u0.
    normals: np.ndarray  # (S, 3)
    plane_d: np.ndarray  # (S,)
    eu: np.ndarray  # (S, 3)
    ev: np.ndarray  # (S, 3)
    u0: np.ndarray  # (S,)
    v0: np.ndarray  # (S,)

    @functools.cached_property
    def shell_ids(self) -> np.ndarray:
        """(3, 2) surface ids of the room shell: ``[axis, 0]`` the face at the low bound of W axis
        ``axis`` (south wall, west wall, ceiling), ``[axis, 1]`` the high bound (north, east, floor)."""
        by_name = {s.name: i for i, s in enumerate(self.surfaces)}
        return np.array([[by_name["wall-south"], by_name["wall-north"]],
                         [by_name["wall-west"], by_name["wall-east"]],
                         [by_name["ceiling"], by_name["floor"]]], np.int64)

    @functools.cached_property
    def shell_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Room interior ``(lo (3,), hi (3,))`` in W: ``[x0, y0, -height]``, ``[x1, y1, 0]``."""
        lay = self.layout
        return (np.array([lay.x_range[0], lay.y_range[0], -lay.height]),
                np.array([lay.x_range[1], lay.y_range[1], 0.0]))

    @functools.cached_property
    def object_boxes(self) -> np.ndarray:
        """(G, 2, 3) axis-aligned bounds ``[min, max]`` in W of every object inside the shell
        (furniture and decorations), one per surface group."""
        groups: dict[str, list[np.ndarray]] = {}
        shell = set(self.shell_ids.ravel().tolist())
        for i, s in enumerate(self.surfaces):
            if i not in shell:
                groups.setdefault(s.group, []).append(s.corners())
        out = [np.stack([np.min(np.concatenate(c), 0), np.max(np.concatenate(c), 0)]) for c in groups.values()]
        return np.array(out).reshape(-1, 2, 3)

    @functools.cached_property
    def object_names(self) -> list[str]:
        """The surface group of each of :attr:`object_boxes` (``"box:table"``, ``"decor:..."``)."""
        shell = set(self.shell_ids.ravel().tolist())
        names: dict[str, None] = {}
        for i, s in enumerate(self.surfaces):
            if i not in shell:
                names.setdefault(s.group, None)
        return list(names)

    def clearance(self, p_W, floor: bool = False) -> tuple[np.ndarray, list[str]]:
        """Distance (m) from each point of ``p_W`` ((N, 3) or (3,), W NED) to the nearest solid
        thing of the room, and its name: the walls (``"wall-north"`` ...), the ceiling, every object
        (:attr:`object_boxes`: furniture and wall decorations, ``"box:NAME"`` / ``"decor:..."``) and,
        with ``floor=True``, the floor. Exact for the axis-aligned geometry: the Euclidean distance
        to a box, 0 inside it; to the shell, the distance to the nearest wall plane (negative
        outside the room). Returns ``(d (N,), names (N,))``."""
        P = np.asarray(p_W, np.float64).reshape(-1, 3)
        lo, hi = self.shell_bounds
        shell = np.stack([P[:, 0] - lo[0], hi[0] - P[:, 0], P[:, 1] - lo[1], hi[1] - P[:, 1], P[:, 2] - lo[2],
                          hi[2] - P[:, 2]], axis=1)  # south, north, west, east, ceiling, floor
        shell_names = ["wall-south", "wall-north", "wall-west", "wall-east", "ceiling", "floor"]
        if not floor:
            shell = shell[:, :5]
        B = self.object_boxes  # (G, 2, 3)
        if len(B):
            gap = np.maximum(np.maximum(B[None, :, 0, :] - P[:, None, :], 0.0), P[:, None, :] - B[None, :, 1, :])
            d_obj = np.linalg.norm(gap, axis=2)  # (N, G)
            D = np.concatenate([shell, d_obj], axis=1)
        else:
            D = shell
        names = shell_names[:shell.shape[1]] + self.object_names
        k = np.argmin(D, axis=1)
        return D[np.arange(len(P)), k], [names[i] for i in k]

    def raycast(self, origins, directions, nthreads: int = 0):
        """First hits of rays ``origins + t * directions`` (both (N, 3) in W).

        Returns ``(t_hit (N,) float64`` in units of the direction's length, ``inf`` on a miss;
        ``normals (N, 3)`` unit surface normals in W (NaN on a miss); ``surface_id (N,) int64``,
        an index into ``surfaces``, -1 on a miss). ``t`` is refined on the hit surface's plane in
        float64.
        """
        o = np.asarray(origins, np.float64).reshape(-1, 3)
        d = np.asarray(directions, np.float64).reshape(-1, 3)
        if o.shape != d.shape:
            raise ValueError(f"origins {o.shape} and directions {d.shape} must both be (N, 3)")
        rays = np.concatenate([o, d], axis=1).astype(np.float32)
        res = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=nthreads)
        t32 = res["t_hit"].numpy()
        prim = res["primitive_ids"].numpy()
        hit = np.isfinite(t32)
        sid = np.where(hit, prim.astype(np.int64) // 2, -1)
        s = np.where(hit, sid, 0)
        n = self.normals[s]
        denom = np.einsum("ij,ij->i", n, d)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.plane_d[s] - np.einsum("ij,ij->i", n, o)) / denom
        t = np.where(hit, t, np.inf)
        n = np.where(hit[:, None], n, np.nan)
        return t, n, sid

    def surface_uv(self, surface_id, p_W) -> np.ndarray:
        """(N, 2) texture coordinates (m) of points ``p_W`` (N, 3) on surfaces ``surface_id`` (N,)."""
        s = np.asarray(surface_id, np.int64)
        p = np.asarray(p_W, np.float64).reshape(-1, 3)
        u = np.einsum("ij,ij->i", self.eu[s], p) - self.u0[s]
        v = np.einsum("ij,ij->i", self.ev[s], p) - self.v0[s]
        return np.stack([u, v], axis=1)

    @functools.cached_property
    def meshes(self) -> list[tuple[str, o3d.t.geometry.TriangleMesh]]:
        """One Open3D mesh per object (floor, ceiling, each wall, box, decoration) for viewers:
        each face a grid of ~0.1 m cells with per-vertex colours (float32 RGB in [0, 1]) sampled
        from its texture."""
        groups: dict[str, list[int]] = {}
        for i, s in enumerate(self.surfaces):
            groups.setdefault(s.group, []).append(i)
        out = []
        for g, ids in groups.items():
            V, F, C = [], [], []
            base = 0
            for i in ids:
                img, texel = self.atlas.level_image(i, cell=0.1)
                v, f, c = _face_grid(self.surfaces[i], img, texel, 0.1)
                V.append(v)
                F.append(f + base)
                C.append(c)
                base += len(v)
            m = o3d.t.geometry.TriangleMesh()
            m.vertex.positions = o3d.core.Tensor(np.concatenate(V).astype(np.float32))
            m.triangle.indices = o3d.core.Tensor(np.concatenate(F).astype(np.int32))
            m.vertex.colors = o3d.core.Tensor(np.concatenate(C).astype(np.float32))
            out.append((g, m))
        return out


def _face_grid(s: Surface, img: np.ndarray, texel: float, cell: float):
    """Vertices (M, 3), triangles (K, 3) wound counter-clockwise seen from ``s.n``, colours (M, 3)."""
    nu = max(1, int(np.ceil(s.su / cell)))
    nv = max(1, int(np.ceil(s.sv / cell)))
    us = np.linspace(0, s.su, nu + 1)
    vs = np.linspace(0, s.sv, nv + 1)
    U, Vv = np.meshgrid(us, vs)  # (nv+1, nu+1)
    P = s.o + U[..., None] * s.eu + Vv[..., None] * s.ev
    h, w = img.shape[:2]
    cols = np.clip((U / texel).astype(int), 0, w - 1)
    rows = np.clip((Vv / texel).astype(int), 0, h - 1)
    C = img[rows, cols].reshape(-1, 3) / 255.0
    idx = np.arange((nv + 1) * (nu + 1)).reshape(nv + 1, nu + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    # (a, d, c) and (a, c, b): (ev x eu) = n, so these are counter-clockwise seen from the front.
    F = np.concatenate([np.stack([a, d, c], -1).reshape(-1, 3), np.stack([a, c, b], -1).reshape(-1, 3)])
    return P.reshape(-1, 3), F, C


def _scene_mesh(surfaces: list[Surface]) -> tuple[np.ndarray, np.ndarray]:
    """All surfaces as one mesh: vertices (4S, 3) float32, triangles (2S, 3) uint32 (2s, 2s+1 = surface s)."""
    V = np.concatenate([s.corners() for s in surfaces]).astype(np.float32)
    base = 4 * np.arange(len(surfaces), dtype=np.uint32)[:, None]
    F = np.empty((2 * len(surfaces), 3), np.uint32)
    F[0::2] = base + np.array([0, 3, 2], np.uint32)
    F[1::2] = base + np.array([0, 2, 1], np.uint32)
    return V, F


def build_world(layout: str | Layout = "room", seed: int = 0, decorations: bool = True) -> World:
    """Build the world of ``layout`` (a name from ``tools.sim.layouts.LAYOUTS`` or a ``Layout``).

    Deterministic given ``(layout, seed)``: the seed picks wall finishes, decoration placement and
    all texture details. ``decorations=False`` leaves the walls bare of posters, pictures and the
    door (plain geometry for tests). Takes about 1-3 s (texture synthesis).
    """
    lay = _layouts.get_layout(layout) if isinstance(layout, str) else layout
    if not isinstance(lay, Layout):
        raise TypeError(f"layout must be a layout name or a Layout, not {type(layout).__name__}")
    _check_layout(lay)
    rng = np.random.default_rng([int(seed), 7001])
    surfaces = _shell(lay, rng)
    planes = _room_planes(lay)
    for b in lay.boxes:
        surfaces += _box_faces(f"box:{b.name}", b.kind, b.min_xyz, b.max_xyz, skip_planes=planes)
    if decorations:
        surfaces += _decorations(lay, rng)

    images, texels = [], []
    for i, s in enumerate(surfaces):
        img, texel = make_texture(s.kind, (s.su, s.sv), np.random.default_rng([int(seed), 7002, i]))
        images.append(img)
        texels.append(texel)
    atlas = TextureAtlas(images, texels)

    V, F = _scene_mesh(surfaces)
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(V)
    mesh.triangle.indices = o3d.core.Tensor(F)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)

    N = np.array([s.n for s in surfaces])
    O = np.array([s.o for s in surfaces])
    EU = np.array([s.eu for s in surfaces])
    EV = np.array([s.ev for s in surfaces])
    return World(
        layout=lay, seed=int(seed), surfaces=surfaces, atlas=atlas, scene=scene,
        normals=N, plane_d=np.einsum("ij,ij->i", N, O), eu=EU, ev=EV,
        u0=np.einsum("ij,ij->i", EU, O), v0=np.einsum("ij,ij->i", EV, O),
    )


def _check_layout(lay: Layout) -> None:
    (x0, x1), (y0, y1) = lay.x_range, lay.y_range
    if not (x1 > x0 and y1 > y0 and lay.height > 0):
        raise ValueError(f"layout {lay.name!r}: empty room (x_range {lay.x_range}, "
                         f"y_range {lay.y_range}, height {lay.height})")
    for b in lay.boxes:
        if not isinstance(b, Box) or not all(b.max_xyz[i] > b.min_xyz[i] for i in range(3)):
            raise ValueError(f"layout {lay.name!r}: box {getattr(b, 'name', b)!r} has max <= min")
        inside = (x0 - 1e-9 <= b.min_xyz[0] and b.max_xyz[0] <= x1 + 1e-9 and y0 - 1e-9 <= b.min_xyz[1]
                  and b.max_xyz[1] <= y1 + 1e-9 and -lay.height - 1e-9 <= b.min_xyz[2] and b.max_xyz[2] <= 1e-9)
        if not inside:
            raise ValueError(f"layout {lay.name!r}: box {b.name!r} is not inside the room")

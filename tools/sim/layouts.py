"""Room layouts for the simulator, as plain data (no Open3D here).

World frame W is NED with its origin on the floor at the take-off point: x north, y east, z down,
so the floor is ``z = 0`` and heights above it are negative z. Boxes are axis-aligned, given by
their min and max corners in W (metres). ``kind`` picks the material/texture family used by the
renderer; it has no effect on geometry.

Each layout keeps a clear take-off point at the origin and leaves at least 0.9 m of free space
around the flight paths the scenarios use.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Box:
    name: str
    kind: str  # "wood", "fabric", "metal", "paper", "plastic", "concrete"
    min_xyz: tuple[float, float, float]
    max_xyz: tuple[float, float, float]


@dataclass(frozen=True)
class Layout:
    name: str
    # Room interior extents in W: x (north) and y (east) ranges, and the ceiling height (m).
    x_range: tuple[float, float]
    y_range: tuple[float, float]
    height: float
    boxes: tuple[Box, ...] = field(default_factory=tuple)

    def is_free(self, p, margin: float = 0.5) -> bool:
        """True when point ``p`` (W NED) is inside the room and at least ``margin`` from every box."""
        x, y, z = (float(v) for v in p)
        if not (self.x_range[0] + margin <= x <= self.x_range[1] - margin):
            return False
        if not (self.y_range[0] + margin <= y <= self.y_range[1] - margin):
            return False
        if not (-self.height + margin <= z <= 0.0):
            return False
        for b in self.boxes:
            if all(b.min_xyz[i] - margin <= (x, y, z)[i] <= b.max_xyz[i] + margin for i in range(3)):
                return False
        return True


ROOM = Layout(
    name="room",
    x_range=(-4.0, 4.0),
    y_range=(-3.0, 3.0),
    height=3.0,
    boxes=(
        Box("table", "wood", (1.5, -2.4, -0.75), (2.7, -1.4, 0.0)),
        Box("shelf", "wood", (-4.0, 0.5, -2.0), (-3.6, 2.5, 0.0)),
        Box("cabinet", "metal", (3.3, 1.0, -1.2), (4.0, 2.2, 0.0)),
        Box("sofa", "fabric", (-1.5, 2.2, -0.8), (0.5, 3.0, 0.0)),
        Box("pillar", "concrete", (0.9, 0.4, -3.0), (1.3, 0.8, 0.0)),
        Box("boxes", "paper", (-2.8, -2.8, -0.6), (-2.0, -2.0, 0.0)),
        Box("crate", "plastic", (-1.2, -3.0, -1.0), (-0.4, -2.5, 0.0)),
    ),
)

#: A longer, narrower space (a lab or a wide corridor), for scenarios that want long straight legs.
LAB = Layout(
    name="lab",
    x_range=(-7.0, 7.0),
    y_range=(-2.5, 2.5),
    height=3.2,
    boxes=(
        Box("bench-a", "wood", (-5.0, -2.5, -0.9), (-2.0, -1.7, 0.0)),
        Box("bench-b", "wood", (2.0, 1.7, -0.9), (5.0, 2.5, 0.0)),
        Box("rack", "metal", (6.4, -1.5, -2.2), (7.0, 1.5, 0.0)),
        Box("column", "concrete", (1.0, -0.2, -3.2), (1.4, 0.2, 0.0)),
        Box("cart", "plastic", (-6.5, 1.2, -1.0), (-5.7, 2.0, 0.0)),
    ),
)

#: A smaller, cluttered office (desks, shelves, a filing cabinet and a column), for short-range VO.
OFFICE = Layout(
    name="office",
    x_range=(-3.0, 3.5),
    y_range=(-2.5, 2.5),
    height=2.7,
    boxes=(
        Box("desk-a", "wood", (1.6, -2.5, -0.75), (3.1, -1.7, 0.0)),
        Box("desk-b", "wood", (-2.2, 1.7, -0.75), (-0.7, 2.5, 0.0)),
        Box("bookshelf", "wood", (3.1, 0.3, -1.9), (3.5, 1.8, 0.0)),
        Box("filing", "metal", (-3.0, -2.5, -1.3), (-2.5, -1.9, 0.0)),
        Box("column", "concrete", (-1.1, -0.9, -2.7), (-0.7, -0.5, 0.0)),
        Box("printer", "plastic", (1.0, 1.9, -0.9), (1.6, 2.5, 0.0)),
        Box("bin", "paper", (0.2, -2.5, -0.45), (0.6, -2.1, 0.0)),
    ),
)

#: Two rooms joined by a doorway, with columns, tables, boxes, a crate and a cabinet: the obstacle
#: course of the live waypoint flight (``relnav demo``, the paper's section IV.C). A 0.2 m partition
#: wall at north 0.9-1.1 m spans the hall from wall to wall except for a door 1.3 m wide (east
#: 1.0-2.3 m) and 2.1 m high (a lintel above it). The vehicle starts in the southern room; a straight
#: line from the start to most places in the northern room runs into the partition, a column, the
#: crate or a table, and every way around is at least 1.3 m wide.
HALL = Layout(
    name="hall",
    x_range=(-5.0, 5.0),
    y_range=(-3.5, 3.5),
    height=3.0,
    boxes=(
        Box("partition-west", "concrete", (0.9, -3.5, -3.0), (1.1, 1.0, 0.0)),
        Box("partition-east", "concrete", (0.9, 2.3, -3.0), (1.1, 3.5, 0.0)),
        Box("lintel", "concrete", (0.9, 1.0, -3.0), (1.1, 2.3, -2.1)),
        Box("column-south", "concrete", (-1.6, -0.6, -3.0), (-1.2, -0.2, 0.0)),
        Box("table-south", "wood", (-2.0, 1.3, -0.75), (-0.8, 2.3, 0.0)),
        Box("boxes-south", "paper", (-4.0, 2.0, -0.9), (-3.2, 2.8, 0.0)),
        Box("column-north", "concrete", (2.6, 1.0, -3.0), (3.0, 1.4, 0.0)),
        Box("crate-north", "plastic", (2.7, -1.4, -1.0), (3.3, -0.8, 0.0)),
        Box("table-north", "wood", (4.0, -3.5, -0.75), (5.0, -2.3, 0.0)),
        Box("cabinet-north", "metal", (4.4, 2.2, -1.8), (5.0, 3.5, 0.0)),
    ),
)

LAYOUTS: dict[str, Layout] = {ROOM.name: ROOM, LAB.name: LAB, OFFICE.name: OFFICE, HALL.name: HALL}


def get_layout(name: str) -> Layout:
    try:
        return LAYOUTS[name]
    except KeyError:
        raise ValueError(f"unknown layout {name!r}; known: {', '.join(sorted(LAYOUTS))}") from None

"""Generated box rooms for tests and benchmarks: labelled, face-coloured, optionally a poster,
doors (label "door", 1 cm in front of a wall) and furniture boxes (label "object").

>>> scene, regions = box_rooms([BoxRoom("a", (0, 0), (4, 3)), BoxRoom("b", (10.25, 0), (4, 3), poster=True)])
>>> bare, _ = box_rooms([room], furniture=False)   # the layout mesh a layout-only map has

Walls are tiled into ``tile_m`` panels with seeded random colours (or one ``wall_rgb``); the floor is a two-tone
checker, the ceiling plain. Two rooms with the same ``seed`` are identical up to their
position (an ambiguous pair); a ``poster`` is a saturated rectangle 1 cm in front of the
middle of the room's north wall (label "object") - the one detail that tells them apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from meshloc.meshes.floorplan import Room, WallObject
from meshloc.geometry.scene import MeshPart, MeshScene

FLOOR, CEILING, WALL, DOOR, OBJECT = 0, 1, 2, 3, 6


@dataclass(frozen=True)
class Door:
    """A door on wall ``wall`` (0 south, 1 east, 2 north, 3 west, counter-clockwise), its left
    edge ``offset`` m along the wall from the wall's first corner."""

    wall: int
    offset: float
    width: float = 0.9
    height: float = 2.05
    rgb: tuple[int, int, int] = (120, 80, 50)


@dataclass(frozen=True)
class Furniture:
    """An axis-aligned box standing on the floor (clutter a layout mesh does not have)."""

    center: tuple[float, float]  # (x, y), world metres
    size: tuple[float, float, float]  # (x, y, z) extents
    rgb: tuple[int, int, int] = (90, 110, 140)


@dataclass(frozen=True)
class BoxRoom:
    room_id: str
    origin: tuple[float, float]  # south-west corner (x, y), metres
    size: tuple[float, float]  # (x extent, y extent)
    height: float = 2.5
    seed: int = 0  # wall colours; same seed = same appearance
    wall_rgb: tuple[int, int, int] | None = None  # one plain wall colour instead of random tiles
    poster: bool = False
    poster_rgb: tuple[int, int, int] = (220, 30, 40)
    poster_size: tuple[float, float] = (1.0, 0.8)  # width, height (m)
    # re-colour the north-wall tiles under the poster's rectangle to this Lab chroma (a, b),
    # keeping each tile's lightness: a detail that lightness edges and labels cannot see
    tint: tuple[float, float] | None = None
    doors: tuple[Door, ...] = ()
    furniture: tuple[Furniture, ...] = ()


class _Soup:
    def __init__(self) -> None:
        self.tris: list[np.ndarray] = []
        self.labels: list[int] = []
        self.colours: list[tuple[int, int, int]] = []

    def quad(self, a, b, c, d, label: int, rgb) -> None:
        """Quad a-b-c-d, counter-clockwise seen from the side it faces."""
        a, b, c, d = (np.asarray(p, np.float64) for p in (a, b, c, d))
        self.tris += [np.stack([a, b, c]), np.stack([a, c, d])]
        self.labels += [label, label]
        self.colours += [tuple(rgb), tuple(rgb)]

    def part(self, name: str) -> MeshPart:
        """The soup as a face-coloured, labelled part (unshared vertices, 3 per face)."""
        v = np.concatenate(self.tris).astype(np.float32)
        return MeshPart(name, v, np.arange(len(v), dtype=np.int32).reshape(-1, 3),
                        face_colors=np.asarray(self.colours, np.uint8), face_labels=np.asarray(self.labels, np.int32))


def iso_luminant(rgb: tuple[int, int, int], a: float, b: float) -> tuple[int, int, int]:
    """The colour with the CIE lightness of ``rgb`` and the chroma (a, b) (clipped to sRGB)."""
    import cv2

    L = float(cv2.cvtColor(np.float32([[rgb]]) / 255.0, cv2.COLOR_RGB2LAB)[0, 0, 0])
    out = cv2.cvtColor(np.float32([[[L, a, b]]]), cv2.COLOR_LAB2RGB)[0, 0]
    return tuple(int(v) for v in np.clip(np.round(out * 255), 0, 255))


def _under_poster(room: BoxRoom, xy: np.ndarray, z: float) -> bool:
    w, h = room.poster_size
    return abs(xy[0] - (room.origin[0] + room.size[0] / 2)) < w / 2 and abs(z - 1.5) < h / 2


def _box(s: _Soup, f: Furniture) -> None:
    """The five visible faces of a furniture box, each shaded a little differently (as light does)."""
    (cx, cy), (sx, sy, sz) = f.center, f.size
    x0, x1, y0, y1 = cx - sx / 2, cx + sx / 2, cy - sy / 2, cy + sy / 2

    def shade(k: float) -> tuple[int, int, int]:
        return tuple(int(np.clip(c * k, 0, 255)) for c in f.rgb)

    s.quad((x0, y0, sz), (x1, y0, sz), (x1, y1, sz), (x0, y1, sz), OBJECT, shade(1.15))  # top, +z
    s.quad((x0, y0, 0), (x1, y0, 0), (x1, y0, sz), (x0, y0, sz), OBJECT, shade(0.9))  # south, -y
    s.quad((x1, y1, 0), (x0, y1, 0), (x0, y1, sz), (x1, y1, sz), OBJECT, shade(0.8))  # north, +y
    s.quad((x1, y0, 0), (x1, y1, 0), (x1, y1, sz), (x1, y0, sz), OBJECT, shade(1.0))  # east, +x
    s.quad((x0, y1, 0), (x0, y0, 0), (x0, y0, sz), (x0, y1, sz), OBJECT, shade(0.7))  # west, -x


def _corners(room: BoxRoom) -> np.ndarray:
    """(4, 2) floor corners, counter-clockwise from the south-west one."""
    (x0, y0), (X, Y) = room.origin, room.size
    return np.array([(x0, y0), (x0 + X, y0), (x0 + X, y0 + Y), (x0, y0 + Y)], np.float64)


def _door_ends(room: BoxRoom, d: Door) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(left end, right end, inward unit normal) of a door on its wall line."""
    corners = _corners(room)
    p, q = corners[d.wall], corners[(d.wall + 1) % 4]
    u = (q - p) / np.linalg.norm(q - p)
    return p + u * d.offset, p + u * (d.offset + d.width), np.array([-u[1], u[0]])  # the room lies left of a ccw edge


def _room_part(room: BoxRoom, tile_m: float, furniture: bool = True) -> MeshPart:
    rng = np.random.default_rng(room.seed)
    s = _Soup()
    x0, y0 = room.origin
    X, Y = room.size
    H = room.height
    corners = _corners(room)
    for e in range(4):
        p, q = np.array(corners[e]), np.array(corners[(e + 1) % 4])
        L = float(np.linalg.norm(q - p))
        u = (q - p) / L
        n_s = max(1, int(round(L / tile_m)))
        n_z = max(1, int(round(H / tile_m)))
        for i in range(n_s):
            for j in range(n_z):
                a = p + u * L * i / n_s
                b = p + u * L * (i + 1) / n_s
                z0, z1 = H * j / n_z, H * (j + 1) / n_z
                rgb = rng.integers(60, 230, 3) if room.wall_rgb is None else room.wall_rgb
                if room.tint is not None and e == 2 and _under_poster(room, (a + b) / 2, (z0 + z1) / 2):
                    rgb = iso_luminant(tuple(int(v) for v in rgb), *room.tint)
                # normal (b - a) x z points out of a ccw room: wind the other way to face inside
                s.quad((*a, z0), (*a, z1), (*b, z1), (*b, z0), WALL, rgb)
    nx, ny = max(1, int(round(X / tile_m))), max(1, int(round(Y / tile_m)))
    for i in range(nx):
        for j in range(ny):
            xa, xb = x0 + X * i / nx, x0 + X * (i + 1) / nx
            ya, yb = y0 + Y * j / ny, y0 + Y * (j + 1) / ny
            rgb = (150, 118, 84) if (i + j) % 2 else (110, 84, 60)
            s.quad((xa, ya, 0), (xb, ya, 0), (xb, yb, 0), (xa, yb, 0), FLOOR, rgb)  # normal +z
            s.quad((xa, ya, H), (xa, yb, H), (xb, yb, H), (xb, ya, H), CEILING, (236, 234, 228))  # normal -z
    for d in room.doors:
        a, b, inward = _door_ends(room, d)
        a, b = a + inward * 0.01, b + inward * 0.01  # the panel stands 1 cm in front of the wall
        s.quad((*a, 0.0), (*a, d.height), (*b, d.height), (*b, 0.0), DOOR, d.rgb)
    if room.poster:
        w, h = room.poster_size
        cx = x0 + X / 2
        yw = y0 + Y - 0.01  # north wall, facing south (-y)
        za, zb = 1.5 - h / 2, 1.5 + h / 2
        s.quad((cx - w / 2, yw, za), (cx + w / 2, yw, za), (cx + w / 2, yw, zb), (cx - w / 2, yw, zb), OBJECT,
               room.poster_rgb)
    for f in room.furniture if furniture else ():
        _box(s, f)
    return s.part(room.room_id)


def box_rooms(rooms: list[BoxRoom], tile_m: float = 0.5, furniture: bool = True) -> tuple[MeshScene, list[Room]]:
    """A scene with one closed box per room, and the rooms' regions for the database grid
    (``furniture=False``: without the furniture boxes, as a floor plan's layout mesh)."""
    parts = [_room_part(r, tile_m, furniture) for r in rooms]
    regions = []
    for r in rooms:
        # doors on the wall line, as a floor plan draws them (the mesh's panel stands 1 cm off it)
        doors = tuple(WallObject(DOOR, *_door_ends(r, d)[:2], 0.0, d.height) for d in r.doors)
        regions.append(Room(r.room_id, _corners(r), r.height, objects=doors))
    return MeshScene(parts), regions


def furnished(rooms: list[Room], furniture: tuple[Furniture, ...] = ()) -> tuple[MeshScene, MeshScene]:
    """(the photographed room, its layout mesh): :func:`~meshloc.meshes.floorplan.floorplan_scene` of
    floor-plan rooms with and without furniture boxes (one more part, label "object")."""
    from meshloc.meshes.floorplan import floorplan_scene

    bare = floorplan_scene(rooms)
    if not furniture:
        return bare, bare
    s = _Soup()
    for f in furniture:
        _box(s, f)
    return MeshScene(list(bare.parts) + [s.part("furniture")], origin=bare.origin, crs=bare.crs), bare


def l_room() -> tuple[Room, tuple[Furniture, ...]]:
    """An L-shaped living room (6 x 4.5 m, 2.6 m high) with two doors, two windows and three pieces of
    furniture: the generated room of the layout path's tests and benchmark."""
    from meshloc.meshes.floorplan import WINDOW

    poly = np.array([(0, 0), (6, 0), (6, 2.5), (3.5, 2.5), (3.5, 4.5), (0, 4.5)], np.float64)
    objects = (WallObject(DOOR, np.array([1.0, 0.0]), np.array([1.9, 0.0]), 0.0, 2.05),  # south wall
               WallObject(WINDOW, np.array([6.0, 0.6]), np.array([6.0, 1.9]), 0.9, 2.0),  # east wall
               WallObject(WINDOW, np.array([2.6, 4.5]), np.array([1.2, 4.5]), 0.85, 1.95),  # north wall
               WallObject(DOOR, np.array([0.0, 3.3]), np.array([0.0, 2.4]), 0.0, 2.05))  # west wall
    furniture = (Furniture((4.6, 2.05), (2.0, 0.8, 0.8), (90, 110, 140)),  # sofa along the inner wall
                 Furniture((1.6, 2.2), (1.2, 0.8, 0.75), (150, 100, 60)),  # table
                 Furniture((0.35, 0.45), (0.6, 0.5, 1.8), (200, 200, 205)))  # cabinet in a corner
    return Room("living", poly, 2.6, objects=objects), furniture


def photo_noise(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A render made to look photographed: exposure gain, gamma, lens blur and sensor noise."""
    import cv2

    x = rgb.astype(np.float32) / 255.0
    x = np.clip(x * rng.uniform(0.7, 1.2), 0, 1) ** rng.uniform(0.8, 1.25)
    x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.5, 1.0))
    x = x + rng.normal(0, 0.02, x.shape)
    return (np.clip(x, 0, 1) * 255).astype(np.uint8)


def room_poses(room: Room, furniture: tuple[Furniture, ...], n: int, rng: np.random.Generator,
               clearance_m: float = 0.5, tilt_deg: float = 0.0) -> list:
    """``n`` camera poses standing in ``room``: at least ``clearance_m`` from its walls and 0.2 m from
    the furniture, 1.3-1.7 m high, any yaw, pitch and roll within ``tilt_deg`` (and a third of it)."""
    from shapely.geometry import Point, Polygon, box

    from meshloc.geometry.pose import Pose

    free = Polygon(room.polygon).buffer(-clearance_m)
    for f in furniture:
        (cx, cy), (sx, sy, _) = f.center, f.size
        free = free.difference(box(cx - sx / 2 - 0.2, cy - sy / 2 - 0.2, cx + sx / 2 + 0.2, cy + sy / 2 + 0.2))
    (x0, y0, x1, y1), out = free.bounds, []
    while len(out) < n:
        c = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(1.3, 1.7)])
        if free.contains(Point(c[:2])):
            out.append(Pose.from_yaw_pitch(c, rng.uniform(0, 360), rng.uniform(-tilt_deg, tilt_deg),
                                           rng.uniform(-tilt_deg / 3, tilt_deg / 3)))
    return out

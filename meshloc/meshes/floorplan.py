"""Floor plans -> labelled room meshes: floor, ceiling and walls with doors, windows and openings.

>>> scene = floorplan_scene(rooms)      # one labelled, face-coloured MeshPart per Room

A :class:`Room` is a floor polygon (metres, z up, floor at 0) with a ceiling height, the
:class:`WallObject` rectangles on its walls and free-standing wall pieces. Walls are split
so that every door / window / opening is its own labelled rectangle. Interior doors and
openings (a partner object in the next room just behind the wall,
:func:`passage_depths`) are cut out and lined with reveals, so views through them and
panoramas taken in doorways see the next room; the rest stay closed. Every face carries a
``SEMANTIC_LABELS`` id and a per-label colour. ZInD tours (:mod:`meshloc.datasets.zind`)
and generated rooms (:mod:`meshloc.synth.rooms`) both come out as Rooms.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from meshloc.geometry.scene import SEMANTIC_LABELS, MeshPart, MeshScene
from renderers.mesh import face_normals

LABEL_IDS: dict[str, int] = {name: i for i, name in SEMANTIC_LABELS.items()}
FLOOR, CEILING, WALL = LABEL_IDS["floor"], LABEL_IDS["ceiling"], LABEL_IDS["wall"]
DOOR, WINDOW, OPENING = LABEL_IDS["door"], LABEL_IDS["window"], LABEL_IDS["opening"]

# ZInD layout key -> semantic label; the order is the priority where two objects overlap.
WALL_OBJECT_KINDS: dict[str, int] = {"doors": DOOR, "windows": WINDOW, "openings": OPENING}

# Albedo per label, so that untextured renders read like an empty home (light walls and
# ceiling, wooden floor, dark doors, bluish glass, green openings to tell them apart).
LABEL_COLORS: dict[int, tuple[int, int, int]] = {
    FLOOR: (150, 118, 84),
    CEILING: (238, 236, 230),
    WALL: (214, 210, 198),
    DOOR: (128, 78, 44),
    WINDOW: (120, 176, 226),
    OPENING: (84, 190, 110),
    LABEL_IDS["object"]: (170, 90, 170),
}

# Wall objects whose end points lie further than this from every room edge are dropped
# (with a warning); ZInD stores them exactly on the edges (0.0 in the sample tour).
EDGE_TOL_M = 0.05
# Breakpoints along a wall closer than this are merged (no sliver quads).
MIN_SPAN_M = 1e-3
# Two rooms' doors/openings further apart than this are not the two sides of one passage.
MAX_WALL_GAP_M = 0.6



# ---------------------------------------------------------------------------- records
@dataclass(frozen=True, eq=False)
class WallObject:
    """A door, window or opening: a rectangle on the wall between two floor-plan points."""

    label: int  # DOOR, WINDOW or OPENING
    p0: np.ndarray  # (2,) world metres
    p1: np.ndarray
    bottom: float  # metres above the floor
    top: float


@dataclass(frozen=True, eq=False)
class Room:
    """One room of a floor plan, in metres: its floor polygon, ceiling height, wall objects and
    free-standing wall pieces (ZInD's complete rooms; generated box rooms)."""

    room_id: str  # e.g. "complete_room_06" ("complete_room_06.partial_room_09" for ZInD's layout_raw)
    polygon: np.ndarray  # (N, 2) float64, counter-clockwise seen from above
    ceiling_height: float = 2.5  # metres above the floor (the floor is z = 0)
    label: str = ""  # room type(s), e.g. "kitchen/hallway"
    objects: tuple[WallObject, ...] = ()
    internal: tuple[np.ndarray, ...] = ()  # free-standing wall pieces (polygons), full height

    @property
    def area(self) -> float:
        return float(polygon_area(self.polygon))



def polygon_area(poly: np.ndarray) -> float:
    """Signed area (positive when counter-clockwise)."""
    x, y = np.asarray(poly, dtype=np.float64).T
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def ccw_polygon(poly: np.ndarray, ccw: bool = True) -> np.ndarray:
    """The polygon turned counter-clockwise (or clockwise) seen from above."""
    poly = np.asarray(poly, dtype=np.float64)
    return poly if (polygon_area(poly) > 0) == ccw else poly[::-1].copy()


# ---------------------------------------------------------------------------- loading

# ---------------------------------------------------------------------------- meshing
@dataclass(frozen=True, eq=False)
class RoomMesh:
    """Triangle soup of one room: unshared vertices (3 per face) so colours stay per face."""

    vertices: np.ndarray  # (3F, 3) float64
    faces: np.ndarray  # (F, 3) int32
    labels: np.ndarray  # (F,) int32
    dropped: tuple[str, ...] = ()  # wall objects that fit no edge


def triangulate_polygon(shell: np.ndarray, holes: tuple[np.ndarray, ...] = ()) -> np.ndarray:
    """(T, 3, 2) counter-clockwise triangles covering a polygon minus its holes.

    Shapely's constrained Delaunay triangulation keeps the polygon's own edges (so floor and
    ceiling meet the walls exactly) and needs no extra triangulation package.
    """
    import shapely
    from shapely.geometry import Polygon

    region = Polygon(shell).buffer(0)
    for h in holes:
        region = region.difference(Polygon(h).buffer(0))
    tris = [ccw_polygon(np.asarray(g.exterior.coords, dtype=np.float64)[:3])
            for g in shapely.get_parts(shapely.constrained_delaunay_triangles(region))]
    return np.asarray(tris, dtype=np.float64).reshape(-1, 3, 2)


def passage_depths(rooms: list[Room], max_gap_m: float = MAX_WALL_GAP_M) -> dict[tuple[int, int], float]:
    """Interior doors and openings: (room index, object index) -> reveal depth in metres.

    A door or opening is a passage when another room has a door or opening on a parallel
    wall just behind it (within ``max_gap_m``, overlapping by half its width): both rooms
    then cut a hole and line it with reveals half the wall gap deep, so the two meet in
    the middle of the wall. Passages without a partner (entry doors, garage doors) stay
    closed labelled rectangles, because nothing is modelled behind them.
    """
    items = [(ri, oi, o) for ri, r in enumerate(rooms) for oi, o in enumerate(r.objects)
             if o.label in (DOOR, OPENING)]
    out: dict[tuple[int, int], float] = {}
    for ri, oi, o in items:
        d = o.p1 - o.p0
        w = float(np.linalg.norm(d))
        if w < MIN_SPAN_M:
            continue
        u = d / w
        best = None
        for rj, oj, q in items:
            if rj == ri:
                continue
            e = q.p1 - q.p0
            if abs(float(u @ e)) < 0.98 * float(np.linalg.norm(e)):
                continue  # not parallel
            rel = np.stack([q.p0 - o.p0, q.p1 - o.p0])
            gap = float(np.mean(np.abs(rel[:, 0] * u[1] - rel[:, 1] * u[0])))
            s = rel @ u
            overlap = min(w, s.max()) - max(0.0, s.min())
            if gap <= max_gap_m and overlap >= 0.5 * min(w, float(np.ptp(s))):
                if best is None or gap < best:
                    best = gap
        if best is not None:
            out[(ri, oi)] = max(best / 2, MIN_SPAN_M)
    return out


class _Soup:
    """Collects triangles with labels; every quad is oriented to a given normal."""

    def __init__(self) -> None:
        self.tris: list[np.ndarray] = []
        self.labels: list[int] = []

    def quad(self, label: int, A, B, C, D, normal) -> None:
        A, B, C, D = (np.asarray(p, dtype=np.float64) for p in (A, B, C, D))
        if np.dot(np.cross(B - A, C - A), normal) < 0:  # corners given the other way round
            A, B, C, D = A, D, C, B
        self.tris.extend([np.stack([A, B, C]), np.stack([A, C, D])])
        self.labels.extend([label, label])

    def triangle(self, label: int, t: np.ndarray) -> None:
        self.tris.append(np.asarray(t, dtype=np.float64))
        self.labels.append(label)


def _merge_breaks(v) -> list[float]:
    out: list[float] = []
    for x in sorted(float(t) for t in v):
        if not out or x - out[-1] > MIN_SPAN_M:
            out.append(x)
        elif len(out) > 1:  # keep 0 as the first break and the larger value otherwise
            out[-1] = x
    return out


@dataclass(frozen=True)
class _OnWall:
    """A wall object in wall coordinates: s along the edge, z above the floor."""

    label: int
    s0: float
    s1: float
    z0: float
    z1: float
    depth: float | None  # None: closed rectangle; else a hole with reveals this deep


def _assign_objects(poly: np.ndarray, objects: tuple[WallObject, ...], height: float,
                    depths: dict[int, float]) -> tuple[list[list[_OnWall]], list[str]]:
    """Per edge, the objects on it (in label priority order); plus messages for unplaced ones."""
    n = len(poly)
    per_edge: list[list[_OnWall]] = [[] for _ in range(n)]
    dropped = []
    order = {lab: i for i, lab in enumerate(WALL_OBJECT_KINDS.values())}
    for oi in sorted(range(len(objects)), key=lambda i: order.get(objects[i].label, 99)):
        obj = objects[oi]
        best = None
        for e in range(n):
            a, b = poly[e], poly[(e + 1) % n]
            length = float(np.linalg.norm(b - a))
            if length < MIN_SPAN_M:
                continue
            u = (b - a) / length
            rel = np.stack([obj.p0 - a, obj.p1 - a])
            s = rel @ u
            perp = float(np.max(np.abs(rel[:, 0] * u[1] - rel[:, 1] * u[0])))
            err = max(perp, -float(s.min()), float(s.max()) - length)
            if best is None or err < best[0]:
                best = (err, e, max(0.0, float(s.min())), min(length, float(s.max())))
        if best is None or best[0] > EDGE_TOL_M:
            off = f"{best[0]:.3f} m" if best else "no edge"
            dropped.append(f"{SEMANTIC_LABELS[obj.label]} at {np.round(obj.p0, 2).tolist()}-"
                           f"{np.round(obj.p1, 2).tolist()} fits no wall (off by {off})")
            continue
        _, e, s0, s1 = best
        z0, z1 = max(0.0, obj.bottom), min(height, obj.top)
        if s1 - s0 > MIN_SPAN_M and z1 - z0 > MIN_SPAN_M:
            per_edge[e].append(_OnWall(obj.label, s0, s1, z0, z1, depths.get(oi)))
    return per_edge, dropped


def _add_wall(soup: _Soup, a: np.ndarray, b: np.ndarray, height: float, objects: list[_OnWall]) -> None:
    """The wall a->b (room on its left) as a grid of cells split at the objects' edges.

    A shared grid (instead of per-object patches) avoids T-junctions inside a wall. Cells of a
    closed object get its label; cells of a passage are left out and the hole is lined with
    reveals (labelled as the object) reaching ``depth`` behind the wall.
    """
    length = float(np.linalg.norm(b - a))
    if length < MIN_SPAN_M:
        return
    u = (b - a) / length
    n = np.array([-u[1], u[0], 0.0])  # into the room (counter-clockwise polygon)
    u3 = np.array([u[0], u[1], 0.0])
    a3 = np.array([a[0], a[1], 0.0])
    P = lambda s, z: a3 + u3 * s + np.array([0.0, 0.0, z])  # noqa: E731
    s_br = _merge_breaks([0.0, length] + [v for o in objects for v in (o.s0, o.s1)])
    z_br = _merge_breaks([0.0, height] + [v for o in objects for v in (o.z0, o.z1)])
    for s0, s1 in zip(s_br[:-1], s_br[1:]):
        for z0, z1 in zip(z_br[:-1], z_br[1:]):
            sm, zm = (s0 + s1) / 2, (z0 + z1) / 2
            hit = next((o for o in objects if o.s0 <= sm <= o.s1 and o.z0 <= zm <= o.z1), None)
            if hit is not None and hit.depth is not None:
                continue  # hole
            soup.quad(WALL if hit is None else hit.label, P(s0, z0), P(s1, z0), P(s1, z1), P(s0, z1), n)
    for o in objects:
        if o.depth is None:
            continue
        back = -n * o.depth
        for s, facing in ((o.s0, u3), (o.s1, -u3)):  # jambs face the opening's centre
            soup.quad(o.label, P(s, o.z0), P(s, o.z1), P(s, o.z1) + back, P(s, o.z0) + back, facing)
        if o.z1 < height - MIN_SPAN_M:  # lintel, facing down
            soup.quad(o.label, P(o.s0, o.z1), P(o.s1, o.z1), P(o.s1, o.z1) + back, P(o.s0, o.z1) + back,
                      np.array([0.0, 0.0, -1.0]))
        if o.z0 > MIN_SPAN_M:  # sill, facing up
            soup.quad(o.label, P(o.s0, o.z0), P(o.s1, o.z0), P(o.s1, o.z0) + back, P(o.s0, o.z0) + back,
                      np.array([0.0, 0.0, 1.0]))
        else:  # threshold: floor across the wall gap, facing up
            soup.quad(FLOOR, P(o.s0, 0.0), P(o.s1, 0.0), P(o.s1, 0.0) + back, P(o.s0, 0.0) + back,
                      np.array([0.0, 0.0, 1.0]))


def room_mesh(room: Room, depths: dict[int, float] | None = None) -> RoomMesh:
    """Floor, ceiling and walls of a room, every normal facing into the room.

    Each door / window / opening is its own labelled rectangle of the wall. Objects listed in
    ``depths`` (object index -> reveal depth, see :func:`passage_depths`) become holes lined
    with labelled reveals instead, so that a view through them reaches the next room.
    Internal polygons become full-height wall prisms facing outwards, and holes in the
    floor and ceiling.
    """
    soup = _Soup()
    H = room.ceiling_height
    poly = ccw_polygon(room.polygon)
    per_edge, dropped = _assign_objects(poly, room.objects, H, depths or {})
    for e in range(len(poly)):
        _add_wall(soup, poly[e], poly[(e + 1) % len(poly)], H, per_edge[e])
    for inner in room.internal:  # clockwise: "into the room" is then away from the prism
        inner_cw = ccw_polygon(inner, ccw=False)
        for e in range(len(inner_cw)):
            _add_wall(soup, inner_cw[e], inner_cw[(e + 1) % len(inner_cw)], H, [])
    flat = triangulate_polygon(poly, room.internal)
    for t in flat:
        soup.triangle(FLOOR, np.column_stack([t, np.zeros(3)]))  # ccw seen from above: normal +z
    for t in flat:
        soup.triangle(CEILING, np.column_stack([t[::-1], np.full(3, H)]))  # reversed: normal -z
    verts = np.concatenate(soup.tris).reshape(-1, 3) if soup.tris else np.zeros((0, 3))
    faces = np.arange(len(verts), dtype=np.int32).reshape(-1, 3)
    return RoomMesh(verts, faces, np.asarray(soup.labels, dtype=np.int32), tuple(dropped))


def label_face_colors(labels: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
    """(F, 3) uint8 albedo per face; walls shaded by their orientation so corners stay visible."""
    base = np.array([LABEL_COLORS.get(int(l), (128, 128, 128)) for l in labels], dtype=np.float64).reshape(-1, 3)
    if normals is not None:
        light = np.array([math.cos(math.radians(30)), math.sin(math.radians(30)), 0.0])
        vertical = np.abs(normals[:, 2]) < 0.5
        shade = np.where(vertical, 0.82 + 0.18 * np.abs(normals @ light), 1.0)
        base = base * shade[:, None]
    return np.clip(np.round(base), 0, 255).astype(np.uint8)


def floorplan_scene(rooms: list[Room], source: list[str] | None = None, passages: bool = True,
                warnings: list[str] | None = None) -> MeshScene:
    """One labelled, coloured MeshPart per room; local frame = world (crs None, origin 0).

    ``passages``: interior doors and openings become holes with reveals (see
    :func:`passage_depths`); False keeps every object a closed rectangle (watertight rooms).
    Objects that fit no wall are reported in ``warnings``.
    """
    depths = passage_depths(rooms) if passages else {}
    parts = []
    for ri, room in enumerate(rooms):
        m = room_mesh(room, {oi: d for (rj, oi), d in depths.items() if rj == ri})
        if warnings is not None:
            warnings.extend(f"{room.room_id}: {msg}" for msg in m.dropped)
        v = m.vertices
        fc = label_face_colors(m.labels, face_normals(v, m.faces)[0])
        name = re.sub(r"[^A-Za-z0-9_]+", "_", f"{room.room_id}_{room.label}").strip("_")
        parts.append(MeshPart(name=name, vertices=v, faces=m.faces, colors=np.repeat(fc, 3, axis=0),
                              face_colors=fc, face_labels=m.labels))
    return MeshScene(parts=parts, origin=np.zeros(3), crs=None, source=list(source or []))

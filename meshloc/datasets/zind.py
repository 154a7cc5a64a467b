"""Zillow Indoor Dataset (ZInD) tours -> labelled room meshes and panorama poses.

>>> floors = load_zind_tour("zind/sample_tour/000")     # one ZindFloor per floor with a scale
>>> f = floors[0]; f.scene                              # MeshScene, metres, z up, crs None
>>> f.panos[0].pose, f.panos[0].camera                  # world->camera Pose, EQUIRECTANGULAR

Conventions, as ZInD's own code (``transformations.py``) defines them and as the sample
tour's panoramas confirm (tests/test_zind.py aligns rendered walls with the real images):

- Per-pano *local* 2D layouts are in units of the camera height (``camera_height`` = 1), the
  camera at (0, 0). ``global = (local @ R) * scale + translation`` with ``R = [[c, s], [-s, c]]``
  for ``rotation`` θ in degrees; metres = global * ``scale_meters_per_coordinate``.
- Heights: the floor is at local z = -camera_height, the ceiling at
  ``ceiling_height - camera_height``; door/window/opening triplets are
  ``(left xy), (right xy), (bottom z, top z)`` with z relative to the camera. All local
  lengths scale to global units by ``scale`` (so the camera height in metres is
  ``camera_height * scale * scale_meters_per_coordinate``).
- Panorama columns: ZInD's azimuth is ``atan2(-x, y)`` in the local frame, zero at the centre
  column and growing with the column: the centre column looks along local +y and columns
  to its right turn towards local -x. Seen from above with z up that is counter-clockwise,
  i.e. the (x, y) floor-plan frame is *left-handed* (it is drawn with y down, like the
  floor-plan image). We therefore mirror y: ``world = (gx, -gy) * metres_per_coordinate``,
  which makes the world right-handed with z up, keeps the top-down view identical to
  ``floor_plans/*.png``, and makes every pano's heading a plain rotation:
  ``yaw = (rotation + 180) mod 360`` (grid azimuth of the centre column, clockwise from +y).

Mesh (:func:`build_scene`): one part per room, floor at z = 0, one flat ceiling per room
(the median of its partial rooms' heights, which differ by a few cm), walls split so that
every door / window / opening is its own labelled rectangle. Interior doors and openings
(a partner object in the next room just behind the wall) are cut out and lined with
reveals, so views through them and panoramas taken in doorways see the next room; the rest
stay closed. Every face carries a SEMANTIC_LABELS id and a per-label colour.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.errors import InputError
from meshloc.geometry.pose import Pose
from meshloc.geometry.scene import MeshPart, MeshScene, SEMANTIC_LABELS
from renderers.mesh import face_normals

ZIND_JSON = "zind_data.json"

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
class ZindRoom:
    """One ZInD complete room (its partial rooms merged; one partial room with layout_raw), in metres."""

    room_id: str  # e.g. "complete_room_06" ("complete_room_06.partial_room_09" for layout_raw)
    label: str  # room types of its partial rooms, e.g. "kitchen/hallway"
    polygon: np.ndarray  # (N, 2) float64, counter-clockwise seen from above
    ceiling_height: float  # metres above the floor (the floor is z = 0)
    objects: tuple[WallObject, ...] = ()
    internal: tuple[np.ndarray, ...] = ()  # free-standing wall pieces (polygons), full height

    @property
    def area(self) -> float:
        return float(polygon_area(self.polygon))


@dataclass(frozen=True, eq=False)
class ZindPano:
    """One panorama with its ground-truth pose in the floor's world frame."""

    name: str  # image file name, the query name in a dataset folder
    image_path: Path
    room_id: str  # its complete room
    partial_room_id: str
    pano_id: str
    label: str  # room type
    is_primary: bool
    is_inside: bool  # False: taken outside its partial room's layout (e.g. from a closet doorway)
    center: np.ndarray  # (3,) world metres, z = camera height above the floor
    yaw_deg: float  # grid azimuth of the image centre column
    camera: Camera

    @property
    def pose(self) -> Pose:
        # Level panorama: ZInD assumes upright (gravity-aligned) captures.
        return Pose.from_yaw_pitch(self.center, self.yaw_deg)


@dataclass(eq=False)
class ZindFloor:
    """One floor of a tour: rooms and panoramas in one world frame (metres, z up, crs None)."""

    tour_dir: Path
    floor_id: str  # e.g. "floor_01"
    meters_per_coordinate: float
    rooms: list[ZindRoom]
    panos: list[ZindPano]
    warnings: list[str] = field(default_factory=list)
    layout: str = "layout_complete"  # the ZInD layout the rooms come from

    @cached_property
    def scene(self) -> MeshScene:
        return build_scene(self.rooms, source=[str(self.tour_dir / ZIND_JSON)], warnings=self.warnings)

    @property
    def name(self) -> str:
        return f"zind-{self.tour_dir.name}-{self.floor_id}"


# ---------------------------------------------------------------------------- coordinates
def local_to_global(points: np.ndarray, transformation: dict[str, Any]) -> np.ndarray:
    """ZInD ``Transformation2D.to_global``: (N, 2) local -> global floor-plan coordinates."""
    th = math.radians(float(transformation["rotation"]))
    R = np.array([[math.cos(th), math.sin(th)], [-math.sin(th), math.cos(th)]])
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return pts @ R * float(transformation["scale"]) + np.asarray(transformation["translation"], dtype=np.float64)


def global_to_world(points: np.ndarray, meters_per_coordinate: float) -> np.ndarray:
    """Global floor-plan coordinates -> right-handed world metres (y mirrored, see module doc)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return np.stack([pts[:, 0], -pts[:, 1]], axis=1) * meters_per_coordinate


def pano_yaw_deg(transformation: dict[str, Any]) -> float:
    """Grid azimuth of the centre column (local +y), computed from the mapped direction."""
    d = global_to_world(local_to_global([[0.0, 1.0]], transformation)
                        - local_to_global([[0.0, 0.0]], transformation), 1.0)[0]
    return float(math.degrees(math.atan2(d[0], d[1])) % 360.0)


def polygon_area(poly: np.ndarray) -> float:
    """Signed area (positive when counter-clockwise)."""
    x, y = np.asarray(poly, dtype=np.float64).T
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _ccw(poly: np.ndarray, ccw: bool = True) -> np.ndarray:
    poly = np.asarray(poly, dtype=np.float64)
    return poly if (polygon_area(poly) > 0) == ccw else poly[::-1].copy()


# ---------------------------------------------------------------------------- loading
def load_zind_tour(tour_dir: str | Path, floors: list[str] | None = None,
                   layout: str = "layout_complete",
                   assume_camera_height_m: float | None = None) -> list[ZindFloor]:
    """Parse ``zind_data.json`` of a tour folder into one :class:`ZindFloor` per floor.

    ``layout`` picks the room geometry (``layout_complete``: partial rooms merged, the same
    polygon for every pano of a room; ``layout_raw``: as annotated per partial room). A floor
    whose ``scale_meters_per_coordinate`` is null is refused unless
    ``assume_camera_height_m`` gives the metric scale (camera height in metres).
    """
    tour_dir = Path(tour_dir)
    path = tour_dir / ZIND_JSON
    if not path.is_file():
        raise InputError(path, "not found (a ZInD tour folder holds zind_data.json)")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise InputError(path, f"invalid JSON: {e.msg} (column {e.colno})", e.lineno) from None
    if layout not in ("layout_complete", "layout_raw"):
        raise ValueError(f"layout must be layout_complete or layout_raw, got {layout!r}")
    merger = _get(data, "merger", path, "")
    scales = data.get("scale_meters_per_coordinate", {}) or {}
    want = list(merger) if floors is None else floors
    out = []
    for floor_id in want:
        if floor_id not in merger:
            raise InputError(path, f"no floor {floor_id!r} in merger (floors: {', '.join(merger)})")
        out.append(_load_floor(tour_dir, path, floor_id, merger[floor_id], scales.get(floor_id),
                               layout, assume_camera_height_m))
    return out


def _get(obj: Any, key: str, path: Path, where: str) -> Any:
    if not isinstance(obj, dict) or key not in obj:
        raise InputError(path, f"{where + '.' if where else ''}{key}: missing")
    return obj[key]


def _panos(floor_data: dict) -> list[tuple[str, str, str, dict]]:
    return [(cr, pr, pn, p) for cr, crd in floor_data.items() for pr, prd in crd.items()
            for pn, p in prd.items()]


def _load_floor(tour_dir: Path, path: Path, floor_id: str, floor_data: dict, mpc: float | None,
                layout: str, assume_camera_height_m: float | None) -> ZindFloor:
    panos = _panos(floor_data)
    if not panos:
        raise InputError(path, f"merger.{floor_id}: no panoramas")
    for cr, pr, pn, p in panos:
        where = f"merger.{floor_id}.{cr}.{pr}.{pn}"
        for key in ("floor_plan_transformation", "camera_height", "ceiling_height", "image_path"):
            _get(p, key, path, where)
        for key in ("translation", "rotation", "scale"):
            _get(p["floor_plan_transformation"], key, path, where + ".floor_plan_transformation")
    if mpc is None:
        if assume_camera_height_m is None:
            raise InputError(path, f"scale_meters_per_coordinate.{floor_id} is null (no metric scale); "
                                   "give an assumed camera height in metres")
        _, _, _, p0 = panos[0]
        mpc = assume_camera_height_m / (p0["camera_height"] * p0["floor_plan_transformation"]["scale"])
    mpc = float(mpc)
    warnings: list[str] = []

    rooms: list[ZindRoom] = []
    if layout == "layout_complete":
        for cr, crd in floor_data.items():
            members = [(pr, pn, p) for pr, prd in crd.items() for pn, p in prd.items()]
            room = _checked_room(cr, members, mpc, path, floor_id, warnings, "layout_complete")
            if room is not None:
                rooms.append(room)
    else:
        for cr, crd in floor_data.items():
            for pr, prd in crd.items():
                members = [(pr, pn, p) for pn, p in prd.items()]
                room = _checked_room(f"{cr}.{pr}", members, mpc, path, floor_id, warnings, "layout_raw")
                if room is not None:
                    rooms.append(room)

    out_panos = []
    for cr, pr, pn, p in panos:
        tr = p["floor_plan_transformation"]
        xy = global_to_world(local_to_global([[0.0, 0.0]], tr), mpc)[0]
        h = float(p["camera_height"]) * float(tr["scale"]) * mpc
        img = tour_dir / p["image_path"]
        out_panos.append(ZindPano(
            name=Path(p["image_path"]).name, image_path=img, room_id=cr, partial_room_id=pr,
            pano_id=pn, label=str(p.get("label", "")), is_primary=bool(p.get("is_primary", False)),
            is_inside=bool(p.get("is_inside", True)), center=np.array([xy[0], xy[1], h]),
            yaw_deg=pano_yaw_deg(tr), camera=_pano_camera(img)))
    out_panos.sort(key=lambda q: _natural_key(q.name))
    return ZindFloor(tour_dir, floor_id, mpc, rooms, out_panos, warnings, layout)


def _natural_key(s: str) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]


def _pano_camera(image: Path) -> Camera:
    """Equirectangular camera of the image's real size (header only).

    A missing image gets ZInD's 2048x1024 so that the geometry can be used without the
    panoramas; writing a dataset checks that they exist.
    """
    if not image.is_file():
        return Camera.equirectangular(2048, 1024)
    from meshloc.util.images import image_size

    w, h = image_size(image, what="panorama")  # stored layout (EXIF orientation ignored), as read_rgb reads it
    if w != 2 * h:
        raise InputError(image, f"panorama is {w}x{h}, expected a 2:1 equirectangular image")
    return Camera.equirectangular(w, h)


def _checked_room(room_id: str, members: list[tuple[str, str, dict]], mpc: float, path: Path,
                  floor_id: str, warnings: list[str], key: str) -> ZindRoom | None:
    """:func:`_room_from_layout`, with malformed numbers reported as one InputError line."""
    try:
        return _room_from_layout(room_id, members, mpc, path, floor_id, warnings, key)
    except (TypeError, ValueError, KeyError, IndexError) as e:
        if isinstance(e, InputError):
            raise
        raise InputError(path, f"merger.{floor_id}.{room_id}.{key}: malformed layout "
                               f"({type(e).__name__}: {e})") from None


def _room_from_layout(room_id: str, members: list[tuple[str, str, dict]], mpc: float, path: Path,
                        floor_id: str, warnings: list[str], key: str = "layout_complete") -> ZindRoom | None:
    """One room from the panos that share its layout (the primary one defines the geometry)."""
    with_layout = [m for m in members if key in m[2]]
    if not with_layout:
        warnings.append(f"{floor_id}.{room_id}: no {key}, room skipped")
        return None
    pr, pn, p = sorted(with_layout, key=lambda m: not m[2].get("is_primary", False))[0]
    where = f"merger.{floor_id}.{room_id}.{pn}.{key}"
    tr = p["floor_plan_transformation"]
    lay = p[key]
    verts = np.asarray(_get(lay, "vertices", path, where), dtype=np.float64)
    if verts.ndim != 2 or verts.shape[1] != 2 or len(verts) < 3:
        raise InputError(path, f"{where}.vertices: expected at least 3 (x, y) points")
    to_world = lambda pts: global_to_world(local_to_global(pts, tr), mpc)  # noqa: E731
    unit = float(tr["scale"]) * mpc  # metres per local unit (= camera height in metres)
    cam_h = float(p["camera_height"])
    polygon = _ccw(to_world(verts))
    # One ceiling per complete room: the median over its partial rooms (they differ by a few cm).
    ceilings = {m[0]: float(m[2]["ceiling_height"]) for m in members}
    ceiling = float(np.median(list(ceilings.values()))) * unit

    objects = []
    for kind, label in WALL_OBJECT_KINDS.items():
        vals = lay.get(kind, []) or []
        if len(vals) % 3:
            raise InputError(path, f"{where}.{kind}: {len(vals)} entries, expected triplets "
                                   "(left xy, right xy, (bottom z, top z))")
        for i in range(0, len(vals), 3):
            ends = to_world(np.asarray(vals[i:i + 2], dtype=np.float64))
            zb, zt = (float(v) for v in vals[i + 2])
            objects.append(WallObject(label, ends[0], ends[1], (zb + cam_h) * unit, (zt + cam_h) * unit))
    internal = tuple(_ccw(to_world(np.asarray(poly, dtype=np.float64)))
                     for poly in (lay.get("internal", []) or []) if len(poly) >= 3)
    labels = list(dict.fromkeys(str(m[2].get("label", "")) for m in members if m[2].get("is_primary")))
    return ZindRoom(room_id, "/".join(labels) or str(p.get("label", "")), polygon, ceiling,
                    tuple(objects), internal)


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
    tris = [_ccw(np.asarray(g.exterior.coords, dtype=np.float64)[:3])
            for g in shapely.get_parts(shapely.constrained_delaunay_triangles(region))]
    return np.asarray(tris, dtype=np.float64).reshape(-1, 3, 2)


def passage_depths(rooms: list[ZindRoom], max_gap_m: float = MAX_WALL_GAP_M) -> dict[tuple[int, int], float]:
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


def room_mesh(room: ZindRoom, depths: dict[int, float] | None = None) -> RoomMesh:
    """Floor, ceiling and walls of a room, every normal facing into the room.

    Each door / window / opening is its own labelled rectangle of the wall. Objects listed in
    ``depths`` (object index -> reveal depth, see :func:`passage_depths`) become holes lined
    with labelled reveals instead, so that a view through them reaches the next room.
    Internal polygons become full-height wall prisms facing outwards, and holes in the
    floor and ceiling.
    """
    soup = _Soup()
    H = room.ceiling_height
    poly = _ccw(room.polygon)
    per_edge, dropped = _assign_objects(poly, room.objects, H, depths or {})
    for e in range(len(poly)):
        _add_wall(soup, poly[e], poly[(e + 1) % len(poly)], H, per_edge[e])
    for inner in room.internal:  # clockwise: "into the room" is then away from the prism
        inner_cw = _ccw(inner, ccw=False)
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


def build_scene(rooms: list[ZindRoom], source: list[str] | None = None, passages: bool = True,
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


# ---------------------------------------------------------------------------- top-down plot
def plot_floor(floor: ZindFloor, path: str | Path, arrow_m: float = 0.6) -> Path:
    """Top-down PNG: rooms, doors/windows/openings, pano centres and centre-column headings.

    World +y is up, so the picture has the orientation of ZInD's ``floor_plans/*.png``.
    """
    # An explicit Agg canvas: pyplot (and matplotlib.use) would switch the process-wide backend.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    from meshloc.util.files import atomic_path

    colors = {k: np.array(v) / 255 for k, v in LABEL_COLORS.items()}
    fig = Figure(figsize=(10, 10 * _aspect(floor)), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for room in floor.rooms:
        p = np.vstack([room.polygon, room.polygon[:1]])
        ax.fill(p[:, 0], p[:, 1], color=(0.93, 0.93, 0.9), zorder=0)
        ax.plot(p[:, 0], p[:, 1], color="k", lw=1.2, zorder=1)
        for inner in room.internal:
            q = np.vstack([inner, inner[:1]])
            ax.fill(q[:, 0], q[:, 1], color="0.5", zorder=1)
        c = room.polygon.mean(axis=0)
        ax.text(c[0], c[1], f"{room.room_id.replace('complete_room_', 'r')}\n{room.label}",
                ha="center", va="center", fontsize=6, color="0.35", zorder=2)
        for o in room.objects:
            ax.plot([o.p0[0], o.p1[0]], [o.p0[1], o.p1[1]], color=colors[o.label], lw=4,
                    solid_capstyle="butt", zorder=3)
    for pano in floor.panos:
        x, y = pano.center[:2]
        d = np.array([math.sin(math.radians(pano.yaw_deg)), math.cos(math.radians(pano.yaw_deg))])
        col = "tab:red" if pano.is_primary else "tab:blue"
        ax.plot(x, y, "o", color=col, ms=4, zorder=4, mfc=col if pano.is_inside else "none")
        ax.annotate("", xy=(x + arrow_m * d[0], y + arrow_m * d[1]), xytext=(x, y),
                    arrowprops=dict(arrowstyle="->", color=col, lw=1.2), zorder=4)
        ax.text(x, y - 0.15, pano.pano_id.replace("pano_", ""), fontsize=6, color=col, ha="center",
                va="top", zorder=5)
    handles = [Line2D([], [], color=colors[l], lw=4, label=SEMANTIC_LABELS[l]) for l in (DOOR, WINDOW, OPENING)]
    handles += [Line2D([], [], color="tab:red", marker="o", ls="", label="primary pano"),
                Line2D([], [], color="tab:blue", marker="o", ls="", label="secondary pano"),
                Line2D([], [], color="k", marker="o", mfc="none", ls="", label="taken outside its room")]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{floor.name}: {len(floor.rooms)} rooms, {len(floor.panos)} panoramas "
                 "(arrows: image centre column)", fontsize=9)
    ax.grid(True, lw=0.3, alpha=0.5)
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    return path


def _aspect(floor: ZindFloor) -> float:
    """Height / width of the floor's extent (clipped), for the figure size."""
    if not floor.rooms:
        return 1.0
    w, h = np.ptp(np.concatenate([r.polygon for r in floor.rooms]), axis=0)
    return float(np.clip(h / max(w, 1e-6), 0.3, 3.0))

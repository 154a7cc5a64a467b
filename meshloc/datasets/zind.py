"""Zillow Indoor Dataset (ZInD) tours -> floor-plan rooms, their mesh and panorama poses.

>>> floors = load_zind_tour("zind/sample_tour/000")     # one ZindFloor per floor with a scale
>>> f = main_floor(floors); f.scene                     # MeshScene, metres, z up, crs None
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

Rooms are :class:`~meshloc.meshes.floorplan.Room` s (floor at z = 0, one flat ceiling per
room: the median of its partial rooms' heights, which differ by a few cm); the floor's mesh
is :func:`~meshloc.meshes.floorplan.floorplan_scene` of them.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.errors import InputError
from meshloc.geometry.pose import Pose
from meshloc.geometry.scene import SEMANTIC_LABELS, MeshScene
from meshloc.util.paths import resolve_inside
from meshloc.meshes.floorplan import (
    DOOR, LABEL_COLORS, OPENING, WALL_OBJECT_KINDS, WINDOW, Room, WallObject, ccw_polygon, floorplan_scene,
)

ZIND_JSON = "zind_data.json"
ZIND_LICENSE = ("ZInD Terms of Use (https://bridgedataoutput.com/zillowterms): academic / non-commercial "
                "research use only")
# what write_zind_dataset writes into a dataset folder
MESH_PLY = "mesh/{floor}.ply"
MESH_GLB = "mesh/{floor}.glb"
TOPDOWN_PNG = "topdown.png"

# ---------------------------------------------------------------------------- records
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
    rooms: list[Room]
    panos: list[ZindPano]
    warnings: list[str] = field(default_factory=list)
    layout: str = "layout_complete"  # the ZInD layout the rooms come from

    @cached_property
    def scene(self) -> MeshScene:
        return floorplan_scene(self.rooms, source=[str(self.tour_dir / ZIND_JSON)], warnings=self.warnings)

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


def main_floor(floors: list[ZindFloor], floor_id: str | None = None) -> ZindFloor:
    """The floor ``floor_id``, or (None) the floor with the most panoramas."""
    if floor_id is not None:
        for f in floors:
            if f.floor_id == floor_id:
                return f
        raise InputError(None, f"no floor {floor_id!r} (floors: {', '.join(f.floor_id for f in floors)})")
    return max(floors, key=lambda f: len(f.panos))


def load_zind_tour(tour_dir: str | Path, floors: list[str] | None = None,
                   layout: str = "layout_complete",
                   assume_camera_height_m: float | None = None,
                   allow_outside_paths: bool = False) -> list[ZindFloor]:
    """Parse ``zind_data.json`` of a tour folder into one :class:`ZindFloor` per floor.

    ``layout`` picks the room geometry (``layout_complete``: partial rooms merged, the same
    polygon for every pano of a room; ``layout_raw``: as annotated per partial room). A floor
    whose ``scale_meters_per_coordinate`` is null is refused unless
    ``assume_camera_height_m`` gives the metric scale (camera height in metres). Every
    ``image_path`` must resolve inside ``tour_dir`` unless ``allow_outside_paths``.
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
                               layout, assume_camera_height_m, allow_outside_paths))
    return out


def _get(obj: Any, key: str, path: Path, where: str) -> Any:
    if not isinstance(obj, dict) or key not in obj:
        raise InputError(path, f"{where + '.' if where else ''}{key}: missing")
    return obj[key]


def _panos(floor_data: dict) -> list[tuple[str, str, str, dict]]:
    return [(cr, pr, pn, p) for cr, crd in floor_data.items() for pr, prd in crd.items()
            for pn, p in prd.items()]


def _load_floor(tour_dir: Path, path: Path, floor_id: str, floor_data: dict, mpc: float | None,
                layout: str, assume_camera_height_m: float | None, allow_outside_paths: bool = False) -> ZindFloor:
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

    rooms: list[Room] = []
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
        if not isinstance(p["image_path"], str) or not p["image_path"].strip():
            raise InputError(path, f"merger.{floor_id}.{cr}.{pr}.{pn}.image_path: expected a file path, "
                                   f"got {p['image_path']!r}")
        img = resolve_inside(tour_dir, p["image_path"], f"merger.{floor_id}.{cr}.{pr}.{pn}.image_path",
                             allow_outside_paths, source=path)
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
                  floor_id: str, warnings: list[str], key: str) -> Room | None:
    """:func:`_room_from_layout`, with malformed numbers reported as one InputError line."""
    try:
        return _room_from_layout(room_id, members, mpc, path, floor_id, warnings, key)
    except (TypeError, ValueError, KeyError, IndexError) as e:
        if isinstance(e, InputError):
            raise
        raise InputError(path, f"merger.{floor_id}.{room_id}.{key}: malformed layout "
                               f"({type(e).__name__}: {e})") from None


def _room_from_layout(room_id: str, members: list[tuple[str, str, dict]], mpc: float, path: Path,
                        floor_id: str, warnings: list[str], key: str = "layout_complete") -> Room | None:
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
    polygon = ccw_polygon(to_world(verts))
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
    internal = tuple(ccw_polygon(to_world(np.asarray(poly, dtype=np.float64)))
                     for poly in (lay.get("internal", []) or []) if len(poly) >= 3)
    labels = list(dict.fromkeys(str(m[2].get("label", "")) for m in members if m[2].get("is_primary")))
    return Room(room_id, polygon, ceiling, "/".join(labels) or str(p.get("label", "")), tuple(objects), internal)


# ---------------------------------------------------------------------------- dataset folder
def write_zind_dataset(floor: ZindFloor, out: Path, symlink: bool = False, passages: bool = True):
    """One DATASET.md folder for a :class:`~meshloc.datasets.zind.ZindFloor`; returns the MeshScene written.

    Writes mesh/<floor>.ply (per-face ``label`` and colours; the one listed in dataset.json),
    mesh/<floor>.glb (one node per label), queries/ (the panoramas, copied or symlinked),
    queries.txt (EQUIRECTANGULAR), gt_poses.txt and topdown.png. Symlinked panoramas point
    outside the dataset folder, so that dataset loads only with ``--allow-outside-paths``
    (:mod:`meshloc.util.paths`: a link is followed before the check).
    """
    from meshloc.datasets.dataset import DatasetInfo, Query, write_dataset
    from meshloc.meshes.io import save_scene

    missing = [p.image_path for p in floor.panos if not p.image_path.is_file()]
    if missing:
        raise InputError(missing[0], f"panorama not found ({len(missing)} of {len(floor.panos)} missing)")
    out.mkdir(parents=True, exist_ok=True)
    scene = floor.scene if passages else floorplan_scene(floor.rooms, passages=False, warnings=floor.warnings)
    ply, glb = MESH_PLY.format(floor=floor.floor_id), MESH_GLB.format(floor=floor.floor_id)
    (out / "mesh").mkdir(exist_ok=True)
    save_scene(scene, out / ply)
    save_scene(scene, out / glb)
    if symlink:
        (out / "queries").mkdir(exist_ok=True)
        for p in floor.panos:
            dst = out / "queries" / p.name
            if dst.is_symlink() or dst.exists():
                dst.unlink()
            os.symlink(p.image_path.resolve(), dst)
    queries = [Query(p.name, p.camera, p.image_path) for p in floor.panos]
    cam_h = sorted({round(float(p.center[2]), 3) for p in floor.panos})
    info = DatasetInfo(
        name=floor.name, kind="indoor", crs=None, origin=(0.0, 0.0, 0.0), mesh=(ply,),
        source=f"ZInD tour {floor.tour_dir.name} ({floor.tour_dir}), {floor.floor_id}: rooms extruded from "
               f"{floor.layout}, doors/windows/openings from their wall triplets"
               + ("" if passages else ", interior passages closed"),
        license=ZIND_LICENSE,
        notes=("Local frame: ZInD global floor-plan coordinates x metres_per_coordinate with y mirrored "
               "(right-handed, z up, floor at z = 0; top-down view as floor_plans/*.png). Poses are "
               "ZInD's 2D annotations (x, y, heading) at the annotated camera height, level; secondary "
               "panoramas were localized semi-automatically, not surveyed. Panoramas with "
               "is_inside=false were taken from outside their room (e.g. a closet doorway). "
               f"{ply.replace('.ply', '.glb')} holds the same mesh with one node per label."),
        extra={"zind": {"tour": str(floor.tour_dir), "floor": floor.floor_id,
                        "meters_per_coordinate": floor.meters_per_coordinate,
                        "camera_height_m": cam_h,
                        "rooms": len(floor.rooms),
                        "outside_room": [p.name for p in floor.panos if not p.is_inside]}},
    )
    write_dataset(out, info, queries, gt={p.name: p.pose for p in floor.panos})
    plot_floor(floor, out / TOPDOWN_PNG)
    return scene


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

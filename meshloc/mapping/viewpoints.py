"""Viewpoints for map building: positions along roads (or on a grid), camera heights from the
mesh by ray casting, and a fan of yaws at each position.

Road sampling rule (:func:`sample_road_points`). Each segment of a :class:`RoadNetwork` of
length ``L`` is cut into ``n = max(1, floor(L / spacing + 0.5))`` equal parts, giving the
points at arc lengths ``k L / n`` for ``k = 0..n``. Its two end points are shared with the
segments that meet there, so an end point is emitted once, by the first segment that reaches
it (ends are the same point when their coordinates agree to 1 mm); interior points belong to
one segment only, and segments are already undirected and deduplicated, so there are no
other duplicates. The count is therefore ``#distinct ends + sum_i (n_i - 1)``. Equal parts,
rather than ``0, s, 2s, ...``, make the points independent of the direction a segment is
stored in, and keep consecutive points on a segment ``L / n`` apart: within
``[0.75, 1.25] * spacing`` when ``L >= 1.5 spacing`` (shorter segments give just their ends).

Ground and drop rule (:func:`make_viewpoints`, with a ray caster):

1. A vertical ray from ``z_top`` (mesh top + 10 m) goes down and is re-cast below every hit
   (up to ``max_layers``), giving the stack of surfaces at (x, y). No hit: ``no_ground``.
2. The ground is the *lowest* surface of the stack that faces up (face normal z > 0; every
   hit counts when the normals are unknown): the street or floor one stands on, under any
   roof, bridge, canopy or ceiling above it, and not the underside of a closed terrain
   block. No up-facing surface: ``no_ground``. (A road on a bridge thus gets the ground
   under the bridge: OSM bridges are not modelled.)
3. The camera is at ``ground + height``. A ray cast up from the ground point finds the first
   surface above it; the view is dropped as ``inside_geometry`` when that surface is lower
   than ``height + clearance`` (no head room: a low roof, a table, a stair), or when the
   camera sees it from behind (its normal points up, away from the camera: the camera is
   inside a closed object such as a building or a box). The second test needs consistent
   outward normals; turn it off with ``backface_check=False`` for meshes without them.

Surfaces less than 1 cm apart are one layer, and the caster reports one of them: a closed
object whose floor is exactly coplanar with the ground may hide that ground (the camera then
stands on its roof); mesh buildings are usually sunk into the terrain or have no floor.
With a plain height function instead of a ray caster only ``no_ground`` (NaN) can be told.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from meshloc.geometry.pose import Pose
from meshloc.mapping.roads import RoadNetwork

if TYPE_CHECKING:
    from meshloc.geometry.geo import GeoFrame
    from meshloc.geometry.scene import MeshScene

DROP_REASONS = ("no_ground", "inside_geometry")
_KEY_DECIMALS = 3  # ends closer than 1 mm are one point (same rule as meshloc.mapping.roads)
_LAYER_STEP = 0.01  # m: re-cast below a hit from this far under it; surfaces closer merge
_Z_ABOVE_TOP = 10.0  # m above the mesh top where the downward rays start


@runtime_checkable
class RayCasterLike(Protocol):
    """What :class:`renderers.raycast.RayCaster` provides."""

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3), (N, 3) -> distance (N,) with inf for a miss, face id (N,) (-1 for a miss)."""
        ...


GroundFn = Callable[[np.ndarray], np.ndarray]  # (N, 2) local xy -> (N,) ground z, NaN = none


@dataclass(frozen=True)
class Viewpoint:
    """One synthetic camera: centre (local frame) and viewing direction."""

    id: int
    x: float
    y: float
    z: float  # camera centre height (ground + camera height)
    yaw_deg: float  # grid azimuth, clockwise from +y (meshloc.geometry.pose)
    pitch_deg: float  # elevation, positive up
    source: str  # "road" or "grid"
    road_id: int = -1  # index of the RoadNetwork segment, -1 when not from a road

    @property
    def center(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z], dtype=np.float64)

    def pose(self) -> Pose:
        return Pose.from_yaw_pitch(self.center, self.yaw_deg, self.pitch_deg)


@dataclass
class DropStats:
    """What happened to each input point: ``reasons[i]`` is "" when it was kept."""

    reasons: np.ndarray  # (N,) str
    ground_z: np.ndarray  # (N,) float64, NaN where no ground

    @property
    def n_points(self) -> int:
        return len(self.reasons)

    @property
    def n_kept(self) -> int:
        return int(np.sum(self.reasons == ""))

    @property
    def kept(self) -> np.ndarray:
        return self.reasons == ""

    @property
    def counts(self) -> dict[str, int]:
        """Dropped points by reason (every reason present, zeros included)."""
        return {r: int(np.sum(self.reasons == r)) for r in DROP_REASONS}

    def summary(self) -> str:
        c = self.counts
        dropped = ", ".join(f"{k} {v}" for k, v in c.items())
        return f"{self.n_kept}/{self.n_points} points kept; dropped: {dropped}"


# ---------------------------------------------------------------------------- sampling
def sample_road_points(network: RoadNetwork, spacing: float = 5.0) -> np.ndarray:
    """(N, 2) local xy points along the roads, about ``spacing`` m apart (rule: module doc)."""
    return sample_road_points_indexed(network, spacing)[0]


def sample_road_points_indexed(network: RoadNetwork, spacing: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """As :func:`sample_road_points`, plus the segment index of each point (N,) int64."""
    if not (spacing > 0 and np.isfinite(spacing)):
        raise ValueError(f"spacing must be a positive number of metres, got {spacing}")
    pts: list[np.ndarray] = []
    ids: list[np.ndarray] = []
    seen_ends: set[tuple[float, float]] = set()
    for i, seg in enumerate(network.segments):
        step = np.linalg.norm(np.diff(seg, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(step)])
        length = cum[-1]
        n = max(1, int(np.floor(length / spacing + 0.5)))
        if n > 1:
            s = np.arange(1, n) * (length / n)
            inner = np.stack([np.interp(s, cum, seg[:, 0]), np.interp(s, cum, seg[:, 1])], 1)
        else:
            inner = np.zeros((0, 2))
        first, last = (_new_end(seg[0], seen_ends), _new_end(seg[-1], seen_ends))
        chunk = np.concatenate([first, inner, last])
        pts.append(chunk)
        ids.append(np.full(len(chunk), i, dtype=np.int64))
    if not pts:
        return np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    return np.concatenate(pts), np.concatenate(ids)


def _new_end(p: np.ndarray, seen: set[tuple[float, float]]) -> np.ndarray:
    """``p`` as a (1, 2) array the first time this end point is met, else (0, 2)."""
    key = tuple(np.round(p, _KEY_DECIMALS).tolist())
    if key in seen:
        return np.zeros((0, 2))
    seen.add(key)
    return p.reshape(1, 2)


def sample_grid_points(bounds_xy, spacing: float) -> np.ndarray:
    """(N, 2) points of a square grid with ``spacing`` m, centred in ``[[xmin, ymin], [xmax, ymax]]``.

    Along each axis ``floor(extent / spacing) + 1`` points, the leftover split equally on
    both sides, so the grid is symmetric in the box; row-major with x varying fastest.
    """
    b = np.asarray(bounds_xy, dtype=np.float64)
    if b.shape != (2, 2) or not np.all(np.isfinite(b)) or np.any(b[1] < b[0]):
        raise ValueError(f"bounds must be [[xmin, ymin], [xmax, ymax]], got {b.tolist()}")
    if not (spacing > 0 and np.isfinite(spacing)):
        raise ValueError(f"spacing must be a positive number of metres, got {spacing}")
    axes = []
    for lo, hi in zip(b[0], b[1]):
        n = int(np.floor((hi - lo) / spacing + 1e-9)) + 1
        axes.append(lo + ((hi - lo) - (n - 1) * spacing) / 2 + np.arange(n) * spacing)
    gx, gy = np.meshgrid(axes[0], axes[1])
    return np.stack([gx.ravel(), gy.ravel()], 1)


# ---------------------------------------------------------------------------- viewpoints
def make_viewpoints(
    points_xy: np.ndarray,
    ground: RayCasterLike | GroundFn,
    *,
    height: float = 1.6,
    yaws: int = 8,
    pitch: float = 0.0,
    yaw_offset: float = 0.0,
    source: str = "road",
    road_ids: np.ndarray | None = None,
    scene: MeshScene | None = None,
    z_top: float | None = None,
    clearance: float = 0.3,
    backface_check: bool = True,
    max_layers: int = 16,
    start_id: int = 0,
) -> tuple[list[Viewpoint], DropStats]:
    """Cameras at ``height`` m over the ground at each point, ``yaws`` equally spaced yaws each.

    ``ground`` is a ray caster (``cast(origins, directions) -> (distance, face_id)``), a
    function from (N, 2) xy to ground z (NaN where there is none), or the :class:`DropStats`
    of the points, already found (a streamed mesh: :func:`meshloc.mapping.tiling.streamed_ground`). With a ray caster,
    ``scene`` (or ``ground.scene``) gives the mesh top and the face normals; without a scene
    pass ``z_top`` (normals unknown: the back-face test is skipped). Yaw ``k`` is
    ``yaw_offset + k * 360 / yaws`` (mod 360). Ids run from ``start_id``, point-major.
    """
    xy = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    if yaws < 1:
        raise ValueError(f"yaws must be >= 1, got {yaws}")
    if source not in ("road", "grid"):
        raise ValueError(f"source must be 'road' or 'grid', got {source!r}")
    rid = np.full(len(xy), -1, np.int64) if road_ids is None else np.asarray(road_ids, np.int64).reshape(-1)
    if len(rid) != len(xy):
        raise ValueError(f"road_ids has {len(rid)} entries for {len(xy)} points")

    if isinstance(ground, DropStats):
        if ground.n_points != len(xy):
            raise ValueError(f"ground has drop stats of {ground.n_points} points for {len(xy)} points")
        stats = ground
    elif isinstance(ground, RayCasterLike):
        scene = scene if scene is not None else getattr(ground, "scene", None)
        stats = _ground_by_rays(xy, ground, scene, z_top, height, clearance, backface_check, max_layers)
    elif callable(ground):
        z = np.asarray(ground(xy), dtype=np.float64).reshape(-1)
        if len(z) != len(xy):
            raise ValueError(f"ground function returned {len(z)} heights for {len(xy)} points")
        reasons = np.where(np.isfinite(z), "", "no_ground").astype(object)
        stats = DropStats(reasons, np.where(np.isfinite(z), z, np.nan))
    else:
        raise TypeError("ground must be a ray caster with .cast(origins, directions) or a function xy -> z")

    yaw_list = np.mod(yaw_offset + np.arange(yaws) * (360.0 / yaws), 360.0)
    views: list[Viewpoint] = []
    vid = start_id
    for i in np.flatnonzero(stats.kept):
        x, y, zc = float(xy[i, 0]), float(xy[i, 1]), float(stats.ground_z[i] + height)
        for yaw in yaw_list:
            views.append(Viewpoint(vid, x, y, zc, float(yaw), float(pitch), source, int(rid[i])))
            vid += 1
    return views, stats


def _ground_by_rays(xy, caster, scene, z_top, height, clearance, backface_check, max_layers,
                    normals: np.ndarray | None = None) -> DropStats:
    """``normals``: the faces' normals when there is no ``scene`` to take them from."""
    n = len(xy)
    if z_top is None:
        if scene is None:
            raise ValueError("make_viewpoints: pass scene (or z_top) to know where the downward rays start")
        z_top = float(scene.bounds[1, 2]) + _Z_ABOVE_TOP
    normals = scene.normals if normals is None and scene is not None else normals
    nz = normals[:, 2] if normals is not None else None
    down = np.tile([0.0, 0.0, -1.0], (n, 1))

    ground = np.full(n, np.nan)
    any_hit = np.zeros(n, dtype=bool)
    z_from = np.full(n, float(z_top))
    active = np.arange(n)
    for _ in range(max_layers):
        if len(active) == 0:
            break
        org = np.column_stack([xy[active], z_from[active]])
        d, f = caster.cast(org, down[active])
        d, f = np.asarray(d, np.float64), np.asarray(f, np.int64)
        hit = np.isfinite(d)
        a, zh, fh = active[hit], z_from[active[hit]] - d[hit], f[hit]
        any_hit[a] = True
        up_facing = np.ones(len(a), bool) if nz is None else nz[fh] > 0
        ground[a[up_facing]] = zh[up_facing]  # later layers are lower: the last one wins
        z_from[a] = zh - _LAYER_STEP
        active = a

    reasons = np.full(n, "", dtype=object)
    reasons[~np.isfinite(ground)] = "no_ground"
    ok = np.flatnonzero(np.isfinite(ground))
    if len(ok):
        org = np.column_stack([xy[ok], ground[ok] + _LAYER_STEP])
        d, f = caster.cast(org, np.tile([0.0, 0.0, 1.0], (len(ok), 1)))
        d, f = np.asarray(d, np.float64), np.asarray(f, np.int64)
        above = d + _LAYER_STEP  # height of the first surface over the ground
        blocked = above < height + clearance
        if backface_check and nz is not None:
            hit = np.isfinite(d)
            blocked |= hit & (nz[np.where(hit, f, 0)] > 0)
        reasons[ok[blocked]] = "inside_geometry"
    return DropStats(reasons, ground)


# ---------------------------------------------------------------------------- tables & plots
def viewpoints_to_table(viewpoints: Sequence[Viewpoint], geoframe: GeoFrame | None = None):
    """pandas DataFrame: id, x, y, z, yaw, pitch, lat, lon, alt, heading, source, road_id.

    lat/lon/alt (WGS84, alt = CRS z = origin z + local z) and heading (clockwise from true
    north) need a georeferenced ``geoframe``; they are NaN otherwise.
    """
    import pandas as pd

    n = len(viewpoints)
    xyz = np.array([[v.x, v.y, v.z] for v in viewpoints], dtype=np.float64).reshape(n, 3)
    yaw = np.array([v.yaw_deg for v in viewpoints], dtype=np.float64)
    lat = lon = alt = heading = np.full(n, np.nan)
    if geoframe is not None and geoframe.is_georeferenced and n:
        lat, lon, alt = (np.asarray(a, np.float64) for a in geoframe.local_to_wgs84(xyz))
        heading = np.asarray(geoframe.yaw_to_heading(yaw, xyz), np.float64)
    return pd.DataFrame({
        "id": np.array([v.id for v in viewpoints], dtype=np.int64),
        "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2],
        "yaw": yaw, "pitch": np.array([v.pitch_deg for v in viewpoints], dtype=np.float64),
        "lat": lat, "lon": lon, "alt": alt, "heading": heading,
        "source": pd.Series([v.source for v in viewpoints], dtype="string"),
        "road_id": np.array([v.road_id for v in viewpoints], dtype=np.int64),
    })


def plot_plan(
    network: RoadNetwork | None,
    points: np.ndarray | None,
    viewpoints: Sequence[Viewpoint] | None,
    path: str | Path,
    *,
    drops: DropStats | None = None,
    title: str | None = None,
    max_arrows: int = 4000,
) -> Path:
    """Plan view PNG: roads by class, sampled points (dropped ones marked by reason), yaw arrows."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from meshloc.util.files import atomic_path

    fig = Figure(figsize=(9, 9), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    if network is not None and len(network):
        from matplotlib.collections import LineCollection

        import matplotlib

        classes = sorted(set(network.highway))
        cmap = matplotlib.colormaps["tab20"]
        for j, cls in enumerate(classes):
            segs = [s for s, c in zip(network.segments, network.highway) if c == cls]
            ax.add_collection(LineCollection(segs, colors=[cmap(j % 20)], linewidths=1.2, label=cls))
    if points is not None and len(points):
        p = np.asarray(points, np.float64).reshape(-1, 2)
        keep = np.ones(len(p), bool) if drops is None or drops.n_points != len(p) else drops.kept
        ax.scatter(p[keep, 0], p[keep, 1], s=2, c="k", zorder=3, label=f"points ({keep.sum()})")
        if drops is not None and drops.n_points == len(p):
            for reason, mk in zip(DROP_REASONS, ("x", "s")):
                m = drops.reasons == reason
                if m.any():
                    ax.scatter(p[m, 0], p[m, 1], s=14, marker=mk, c="r" if mk == "x" else "orange",
                               zorder=4, label=f"{reason} ({m.sum()})")
    if viewpoints:
        sel = list(viewpoints)
        if len(sel) > max_arrows:  # an even subset keeps the plot readable and fast
            sel = [sel[i] for i in np.linspace(0, len(sel) - 1, max_arrows).astype(int)]
        vx = np.array([v.x for v in sel])
        vy = np.array([v.y for v in sel])
        yaw = np.radians([v.yaw_deg for v in sel])
        ax.quiver(vx, vy, np.sin(yaw), np.cos(yaw), angles="xy", scale_units="dots", scale=1 / 6,
                  width=0.0015, color="tab:blue", alpha=0.6, zorder=2)
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("local x (m, east)")
    ax.set_ylabel("local y (m, north)")
    ax.set_title(title or "roads and viewpoints (plan view)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=7, markerscale=2)
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


__all__ = [
    "DROP_REASONS", "DropStats", "RayCasterLike", "Viewpoint", "make_viewpoints", "plot_plan",
    "sample_grid_points", "sample_road_points", "sample_road_points_indexed", "viewpoints_to_table",
]

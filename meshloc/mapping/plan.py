"""Stage 1 of a map build: where the synthetic cameras go (no rendering).

``plan_map`` loads the dataset's mesh, samples points along its OSM roads (clipped to the
mesh footprint, i.e. the xy bounds of the scene) or on a regular grid, casts rays down for
the ground height, drops points without ground or inside geometry, and fans out ``yaws``
views per point (:mod:`meshloc.mapping.viewpoints` has the rules). ``sampler="auto"`` means roads
when a roads file is available (``config.roads`` or the dataset's ``roads``), else the grid.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from meshloc.datasets import DATASET_JSON, DatasetInfo, read_info
from meshloc.errors import InputError
from meshloc.geometry.geo import GeoFrame
from meshloc.mapping.config import MapConfig, config_hash, sha256_file
from meshloc.geometry.scene import MeshScene
from meshloc.util.paths import resolve_inside

VIEW_COLUMNS = ("id", "x", "y", "z", "yaw", "pitch", "lat", "lon", "alt", "heading")


@dataclass
class MapInputs:
    """The dataset's files a map is built from, with their fingerprints."""

    dataset: Path  # resolved dataset folder
    info: DatasetInfo
    mesh: list[dict[str, Any]]  # [{"path": abs, "sha256": hex}] in load order
    roads: dict[str, Any] | None  # {"path": abs, "sha256": hex} when a roads file is available

    @property
    def frame(self) -> GeoFrame:
        return GeoFrame(self.info.crs, self.info.origin_array)

    def fingerprint(self) -> dict[str, Any]:
        return {"mesh": [[m["path"], m["sha256"]] for m in self.mesh],
                "roads": None if self.roads is None else [self.roads["path"], self.roads["sha256"]]}

    def config_hash(self, config: MapConfig) -> str:
        return config_hash(config, self.dataset, self.fingerprint())


def map_inputs(dataset_dir: str | Path, config: MapConfig, allow_outside_paths: bool = False) -> MapInputs:
    """Read dataset.json and hash the mesh (and roads) files; no mesh is loaded. The dataset's
    mesh and roads paths must resolve inside its folder unless ``allow_outside_paths``
    (``--roads`` is the user's own and may be anywhere)."""
    from meshloc.meshes.io import mesh_files

    root = Path(dataset_dir).resolve()
    if not root.is_dir():
        raise InputError(root, "dataset folder not found")
    info = read_info(root / DATASET_JSON)  # only dataset.json: a map needs no queries
    files = mesh_files([resolve_inside(root, m, "mesh file", allow_outside_paths, root / DATASET_JSON)
                        for m in info.mesh])
    for f in files:
        if not f.is_file():
            raise InputError(root / DATASET_JSON, f"mesh file {f} not found")
    mesh = [{"path": str(f.resolve()), "sha256": sha256_file(f)} for f in files]
    roads_path = Path(config.roads).resolve() if config.roads is not None else (
        resolve_inside(root, info.roads, "roads file", allow_outside_paths, root / DATASET_JSON)
        if info.roads is not None else None)
    if roads_path is not None and not roads_path.is_file():
        where = "--roads" if config.roads is not None else str(root / DATASET_JSON)
        raise InputError(roads_path, f"roads file not found (named by {where})")
    roads = None if roads_path is None else {"path": str(roads_path), "sha256": sha256_file(roads_path)}
    return MapInputs(root, info, mesh, roads)


def load_map_scene(paths: list[str | Path], frame: GeoFrame, root: str | Path | None = None,
                   allow_outside_paths: bool = False) -> tuple[MeshScene, list[int]]:
    """The map's scene (same as :func:`meshloc.meshes.io.load_dataset_scene`) and the faces per file.

    Files are loaded one by one onto the same explicit origin, which gives the same geometry
    as loading them together, and lets the manifest record each file's face count. The files
    each mesh names stay inside ``root`` (default: the mesh file's folder) unless
    ``allow_outside_paths``.
    """
    from meshloc.meshes.io import load_scene

    parts, faces, sources, label_names = [], [], [], {}
    crs = frame.crs
    for p in paths:
        s = load_scene([p], origin=frame.origin, crs=crs, root=root, allow_outside_paths=allow_outside_paths)
        crs = s.crs if crs is None else crs  # a file-declared CRS must then agree for the others
        parts += s.parts
        faces.append(s.n_faces)
        sources += s.source
        label_names.update(s.label_names)  # each file's own table (as load_scene merges them): "tree" stays 3
    return MeshScene(parts=parts, origin=frame.origin, crs=crs, source=sources, label_names=label_names), faces


@dataclass(eq=False)
class MapPlan:
    """The views a build renders (``views``: one row per view, ``id`` == row) and why points went.

    ``points``, ``drops``, ``viewpoints``, ``network`` and ``scene`` are only held by a plan made in
    this process (:func:`plan_map`), not by one read back from ``work/plan.json``.
    """

    sampler: str  # "road" or "grid"
    views: Any  # pandas DataFrame with VIEW_COLUMNS (+ source, road_id)
    n_points: int
    dropped: dict[str, int]
    n_views_planned: int  # before max_views
    mesh: list[dict[str, Any]]  # path, sha256, faces
    roads: dict[str, Any] | None
    scene_bounds: np.ndarray  # (2, 3) local
    config_hash: str
    seconds: float = 0.0
    points: np.ndarray | None = None
    drops: Any = None  # meshloc.mapping.viewpoints.DropStats
    viewpoints: list | None = None
    network: Any = None  # meshloc.mapping.roads.RoadNetwork
    scene: MeshScene | None = None  # the loaded mesh (reused by a single-process build)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def n_views(self) -> int:
        return len(self.views)

    def summary(self) -> str:
        drop = ", ".join(f"{k} {v}" for k, v in self.dropped.items())
        sub = f" (of {self.n_views_planned} planned)" if self.n_views_planned != self.n_views else ""
        return (f"sampler {self.sampler}: {self.n_points} points, {self.n_views} views{sub}; "
                f"dropped points: {drop}")

    def to_json(self) -> dict[str, Any]:
        return {"sampler": self.sampler, "n_points": self.n_points, "dropped": dict(self.dropped),
                "n_views": self.n_views, "n_views_planned": self.n_views_planned, "mesh": self.mesh,
                "roads": self.roads, "scene_bounds": np.asarray(self.scene_bounds).tolist(),
                "config_hash": self.config_hash, "seconds": self.seconds}

    @classmethod
    def from_json(cls, d: dict[str, Any], views) -> "MapPlan":
        return cls(sampler=d["sampler"], views=views, n_points=int(d["n_points"]), dropped=dict(d["dropped"]),
                   n_views_planned=int(d["n_views_planned"]), mesh=list(d["mesh"]), roads=d["roads"],
                   scene_bounds=np.asarray(d["scene_bounds"], np.float64), config_hash=d["config_hash"],
                   seconds=float(d.get("seconds", 0.0)))

    def plot(self, path: str | Path, title: str | None = None) -> Path:
        from meshloc.mapping.viewpoints import plot_plan

        if self.points is None:
            raise ValueError("this plan was read back from disk and holds no sampled points to plot")
        return plot_plan(self.network, self.points, self.viewpoints, path, drops=self.drops,
                         title=title or self.summary())


def resolve_sampler(config: MapConfig, inputs: MapInputs) -> str:
    if config.sampler == "auto":
        return "road" if inputs.roads is not None else "grid"
    if config.sampler == "road" and inputs.roads is None:
        raise InputError(inputs.dataset / DATASET_JSON,
                         "sampler 'road' needs a roads file: the dataset names none and --roads was not given")
    return config.sampler


def plan_map(dataset_dir: str | Path, config: MapConfig | None = None, *,
             inputs: MapInputs | None = None, scene: MeshScene | None = None,
             allow_outside_paths: bool = False) -> MapPlan:
    """Sample the viewpoints of a map over ``dataset_dir`` (no rendering).

    ``inputs`` / ``scene`` may be passed when the caller already has them (they must come
    from the same dataset).
    """
    from meshloc.mapping.viewpoints import make_viewpoints, sample_grid_points, sample_road_points_indexed, \
        viewpoints_to_table
    from renderers.raycast import RayCaster

    config = config or MapConfig()
    t0 = time.perf_counter()
    inputs = inputs or map_inputs(dataset_dir, config, allow_outside_paths)
    sampler = resolve_sampler(config, inputs)
    frame = inputs.frame
    tiled = None
    if config.mesh_memory is not None and scene is None:  # streamed: the tiles under each point, never all
        from meshloc.mapping.tiling import open_tiled, stream_spec

        tiled = open_tiled([m["path"] for m in inputs.mesh], frame, stream_spec(config), config.backend,
                           allow_outside_paths)
        faces, bounds = [None] * len(inputs.mesh), tiled.bounds
    else:
        if scene is None:
            scene, faces = load_map_scene([m["path"] for m in inputs.mesh], frame, inputs.dataset, allow_outside_paths)
        else:
            faces = [scene.n_faces] if len(inputs.mesh) == 1 else [None] * len(inputs.mesh)
        if scene.n_faces == 0:
            raise InputError(inputs.dataset / DATASET_JSON, "the mesh has no faces")
        bounds = scene.bounds
    mesh = [dict(m, faces=f) for m, f in zip(inputs.mesh, faces)]

    network = None
    if sampler == "road":
        from meshloc.mapping.roads import load_roads

        if not frame.is_georeferenced:
            raise InputError(inputs.dataset / DATASET_JSON,
                             "the road sampler needs a georeferenced map (crs is null); use --sampler grid")
        network = load_roads(inputs.roads["path"], frame.crs, frame.origin, preset=config.road_preset,
                             clip_bounds=bounds[:, :2])
        points, road_ids = sample_road_points_indexed(network, config.spacing)
    else:
        points = sample_grid_points(bounds[:, :2], config.effective_grid_spacing)
        road_ids = None

    if tiled is not None:
        from meshloc.mapping.tiling import streamed_ground

        ground = streamed_ground(points, tiled, config.height)
        tiled.clear()
    else:
        ground = RayCaster(scene)
    viewpoints, drops = make_viewpoints(points, ground, height=config.height, yaws=config.yaws,
                                        pitch=config.pitch, source=sampler, road_ids=road_ids, scene=scene)
    n_planned = len(viewpoints)
    if config.max_views is not None and n_planned > config.max_views:
        keep = _spread_subset(n_planned, config.max_views)
        viewpoints = [viewpoints[i] for i in keep]
    viewpoints = [_renumbered(v, i) for i, v in enumerate(viewpoints)]  # id == row of descriptors
    views = viewpoints_to_table(viewpoints, frame if frame.is_georeferenced else None)
    return MapPlan(sampler=sampler, views=views, n_points=drops.n_points, dropped=drops.counts,
                   n_views_planned=n_planned, mesh=mesh, roads=inputs.roads, scene_bounds=bounds,
                   config_hash=inputs.config_hash(config), seconds=time.perf_counter() - t0,
                   points=points, drops=drops, viewpoints=viewpoints, network=network, scene=scene)


def _spread_subset(n: int, k: int) -> np.ndarray:
    """``k`` indices of ``range(n)`` spread evenly (first and last included), sorted, distinct."""
    # floor(x + 0.5), not np.round: round-half-even could map two steps of 1.0 to one index
    return np.unique(np.floor(np.linspace(0, n - 1, k) + 0.5).astype(np.int64))


def _renumbered(v, i: int):
    from dataclasses import replace

    return v if v.id == i else replace(v, id=i)

"""Map building over a streamed mesh (``MapConfig.mesh_memory``): tiles near the views, not the whole mesh.

With a memory cap, neither the plan nor the workers load the map's mesh. A worker holds a
:class:`~meshloc.meshes.tiled.TiledScene` and renders each view from the tiles within
``stream_radius`` of it. Views are grouped by *cell* (a cube of :attr:`StreamSpec.cell_m`):
one selection serves every camera in a cell (the box query of ``TiledScene.select``), so
the views of a cell share one scene and one renderer, and renders equal the fully loaded
scene's wherever the surface seen lies within the radius. The ray-casting backends
(``embree``, ``open3d``) trace the tiles' own BVHs (:meth:`TiledScene.caster_for`), so the
next cell's renderer builds only the BVHs of the tiles it adds; the GL backends upload the
cell's selection again (seconds at 10^6 faces). Consecutive views along a road fall in the
same cell; pending chunks are ordered by the cell of their first view (:func:`order_batches`:
chunk numbers, and so the map, do not change) and, on Dask, handed out in contiguous runs per
worker (:func:`worker_runs`), so that each tile is loaded about once per worker.

The plan casts its vertical rays per cell of the xy plane, against the tiles whose boxes
reach into that column (:func:`streamed_ground`): the same drop rule as
:func:`~meshloc.mapping.viewpoints.make_viewpoints` on the full mesh.

Budget: the cap covers the loaded tile arrays plus the renderer built on the current
selection (or the casters of the resident tiles), estimated at :data:`RENDERER_BYTES_PER_FACE`
(measured: an Embree renderer on a 10^6-face mesh grew the process by 155 bytes per face once
built; the rest of a render's working set, ~100 MB at 640x480, does not grow with the mesh).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from meshloc.geometry.geo import GeoFrame
from meshloc.mapping.viewpoints import DropStats, _Z_ABOVE_TOP, _ground_by_rays
from meshloc.meshes.tiled import Selection, TiledScene

RENDERER_BYTES_PER_FACE = 200.0
RAY_BACKENDS = {"embree": "embree", "open3d": "open3d"}  # renderer -> the engine of its tiles' casters
CELLS_PER_RADIUS = 6  # cell edge = radius / 6: selections hold ~1.3x the tiles one camera needs
PLAN_CELL_M = 32.0  # xy cells of the plan's vertical rays


@dataclass(frozen=True)
class StreamSpec:
    """How a worker streams the mesh (picklable: it travels in the WorkerSpec)."""

    memory_bytes: int
    radius_m: float = 200.0
    max_sse_px: float = 4.0

    @property
    def cell_m(self) -> float:
        return self.radius_m / CELLS_PER_RADIUS


def stream_spec(config) -> StreamSpec | None:
    """The StreamSpec of a MapConfig (None when the mesh is loaded whole)."""
    if config.mesh_memory is None:
        return None
    return StreamSpec(int(config.mesh_memory), float(config.stream_radius), float(config.stream_max_sse))


def open_tiled(paths: list[str | Path], frame: GeoFrame, spec: StreamSpec, backend: str = "embree",
               allow_outside_paths: bool = False) -> TiledScene:
    return TiledScene.open(list(paths), frame, allow_outside_paths=allow_outside_paths,
                           memory_cap_bytes=spec.memory_bytes, radius_m=spec.radius_m,
                           max_screen_error_px=spec.max_sse_px, overhead_per_face=RENDERER_BYTES_PER_FACE)


# ---------------------------------------------------------------------------- cells and order
def cell_keys(xyz: np.ndarray, cell_m: float) -> np.ndarray:
    """(N, 3) int64 cell of each point."""
    return np.floor(np.asarray(xyz, np.float64).reshape(-1, 3) / cell_m).astype(np.int64)


def _morton(keys: np.ndarray) -> np.ndarray:
    """Z-order of 2-D cells (x, y; 21 bits each after an offset), for a locality-keeping sort."""
    k = (np.asarray(keys, np.int64)[:, :2] + (1 << 20)) & ((1 << 21) - 1)
    out = np.zeros(len(k), np.int64)
    for b in range(21):
        out |= ((k[:, 0] >> b) & 1) << (2 * b) | ((k[:, 1] >> b) & 1) << (2 * b + 1)
    return out


def order_batches(batches: list, spec: StreamSpec | None) -> list:
    """Batches sorted by the Z-order of their first view's cell (the batches themselves unchanged)."""
    if spec is None or len(batches) < 2:
        return list(batches)
    first = np.array([np.asarray(b.poses, np.float64)[0, :3] for b in batches])
    z = _morton(cell_keys(first, spec.cell_m))
    return [batches[i] for i in np.lexsort((np.arange(len(batches)), z))]


def worker_runs(n_batches: int, workers: list[str]) -> list[str]:
    """The worker for each of ``n_batches`` ordered batches: contiguous runs, one per worker."""
    if not workers:
        return []
    return [workers[min(len(workers) - 1, i * len(workers) // max(1, n_batches))] for i in range(n_batches)]


# ---------------------------------------------------------------------------- rendering
class StreamedRenderer:
    """Renders views from the tiles of their cell; one renderer at a time, rebuilt when the cell's
    selection changes (the old one is closed first, so its arrays can go)."""

    def __init__(self, spec: StreamSpec, paths, frame: GeoFrame, backend: str, allow_outside_paths: bool = False,
                 tiled: TiledScene | None = None) -> None:
        self.spec = spec
        self.backend = backend
        self.tiled = tiled if tiled is not None else open_tiled(paths, frame, spec, backend, allow_outside_paths)
        self._sel: Selection | None = None
        self._renderer = None
        self.builds = 0  # renderers built
        self.build_s = 0.0

    def renderer_for_cell(self, key: np.ndarray, camera):
        lo = np.asarray(key, np.float64) * self.spec.cell_m
        sel = self.tiled.select(lo, lo + self.spec.cell_m, camera)
        if sel != self._sel:
            import renderers

            self.close()
            t0 = time.perf_counter()
            if self.backend in RAY_BACKENDS:  # the tiles' own BVHs: a new selection builds only its new tiles'
                scene = self.tiled.scene_for(sel, tile_casters=True)
                caster = self.tiled.caster_for(sel, RAY_BACKENDS[self.backend])
                self._renderer = renderers.create(self.backend, scene, caster=caster)
            else:
                self._renderer = renderers.create(self.backend, self.tiled.scene_for(sel))
            self._sel = sel
            self.builds += 1
            self.build_s += time.perf_counter() - t0
        return self._renderer

    def render(self, camera, poses: np.ndarray) -> list:
        """RenderResults of ``poses`` rows ``(x, y, z, yaw, pitch)``, in their order, rendered cell by cell
        (depth too: the feature store lifts keypoints through it)."""
        from meshloc.geometry.pose import Pose

        poses = np.asarray(poses, np.float64).reshape(-1, 5)
        keys = cell_keys(poses[:, :3], self.spec.cell_m)
        _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        images: list[Any] = [None] * len(poses)
        for g in np.argsort(first):  # cells in the order the batch reaches them
            r = self.renderer_for_cell(keys[first[g]], camera)
            for i in np.flatnonzero(inverse.reshape(-1) == g):
                x, y, z, yaw, pitch = poses[i]
                images[i] = r.render(camera, Pose.from_yaw_pitch(np.array([x, y, z]), float(yaw), float(pitch)))
        return images

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
        self._renderer, self._sel = None, None


# ---------------------------------------------------------------------------- the plan
def streamed_ground(points_xy: np.ndarray, tiled: TiledScene, height: float, clearance: float = 0.3,
                    backface_check: bool = True, max_layers: int = 16) -> DropStats:
    """The drop rule of ``make_viewpoints`` (module doc of :mod:`~meshloc.mapping.viewpoints`), cast per
    xy cell against the tiles reaching into its column."""
    xy = np.asarray(points_xy, np.float64).reshape(-1, 2)
    reasons = np.full(len(xy), "", dtype=object)
    ground = np.full(len(xy), np.nan)
    if len(xy) == 0:
        return DropStats(reasons, ground)
    z_top = float(tiled.bounds[1, 2]) + _Z_ABOVE_TOP
    keys = np.floor(xy / PLAN_CELL_M).astype(np.int64)
    cells, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    last: tuple[Selection, object] | None = None  # Z-ordered neighbours often share their tiles
    for c in _morton(np.column_stack([cells, np.zeros(len(cells), np.int64)])).argsort():
        idx = np.flatnonzero(inverse == c)
        lo = np.array([*(cells[c] * PLAN_CELL_M), -np.inf])
        hi = np.array([*((cells[c] + 1) * PLAN_CELL_M), np.inf])
        sel = tiled.select(lo, hi, radius_m=0.0)
        if not sel.tiles:
            reasons[idx] = "no_ground"
            continue
        if last is None or last[0] != sel:
            last = (sel, tiled.caster_for(sel))  # each tile's BVH is built once, whatever cells share it
        caster = last[1]
        st = _ground_by_rays(xy[idx], caster, None, z_top, height, clearance, backface_check, max_layers,
                             normals=caster.normals)
        reasons[idx], ground[idx] = st.reasons, st.ground_z
    return DropStats(reasons, ground)

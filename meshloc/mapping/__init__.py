"""Outdoor map building: viewpoints -> renders -> global descriptors -> index, in a map folder.

>>> plan = plan_map("data/odm-toufeng", MapConfig(sampler="grid", grid_spacing=20, height=80, pitch=-60))
>>> m = build_map("data/city", "maps/city", MapConfig(workers=4))   # resumable, Dask-parallel
>>> m = MapFolder.load("maps/city"); m.index().search(q, 10); m.view_pose(i)

Stages (each a plain function, each resumable from ``MAP/work/``): :mod:`.plan` (where the
cameras go), :mod:`.build` (fit, render + describe in chunks, finalize), :mod:`.workers`
(the per-process renderer and descriptor), :mod:`.map_folder` (the map folder and its reader), :mod:`.executors` (local or Dask).

Holds: Outdoor map building: OSM roads, viewpoints, plan, build (chunks, executors, workers), the
  map folder.
May import: geometry, meshes, datasets, features, retrieval, util, errors, renderers.
"""

from meshloc.mapping.build import build_map, fit_subset
from meshloc.mapping.config import DEFAULT_CAMERA, INDEX_KINDS, SAMPLERS, MapConfig
from meshloc.mapping.map_folder import (FORMAT, FORMAT_VERSION, MapFolder, check_map_files, manifest_summary,
                                       read_manifest)
from meshloc.mapping.plan import MapInputs, MapPlan, map_inputs, plan_map

__all__ = [
    "DEFAULT_CAMERA", "FORMAT", "FORMAT_VERSION", "INDEX_KINDS", "SAMPLERS", "MapConfig", "MapFolder",
    "MapInputs", "MapPlan", "build_map", "check_map_files", "fit_subset", "manifest_summary", "map_inputs", "plan_map",
    "read_manifest",
]

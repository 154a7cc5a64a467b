"""A georeferenced scene out as 3D Tiles 1.1: ``tileset.json`` over a grid of GLB tiles.

The root tile's ``transform`` is the east-north-up frame at the scene origin (ECEF) and
its volume a ``region``; each grid cell is a child tile whose ``transform`` moves to the
cell's centre, with a ``box`` volume, so the readers' transform chain is exercised.
Vertices are mapped one by one, local -> CRS -> WGS84 -> ECEF -> tile frame, in float64
(an ENU rotation of the local frame would be centimetres off: grid convergence and the
projection's scale), and only the small tile-frame offsets are stored as float32, in glTF's
y-up axes. Parts go to the cell of their bounding-box centre; trimesh writes the GLBs
(:func:`meshloc.meshes.gltf.glb_bytes`, Draco on request).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from meshloc.errors import InputError
from meshloc.geometry.geo import GeoFrame, enu_to_ecef
from meshloc.geometry.scene import MeshPart, MeshScene
from meshloc.meshes import gltf
from meshloc.util.files import write_bytes_atomic, write_json_atomic

Z_UP_TO_Y_UP = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], np.float64)  # the inverse of 3D Tiles' Y_UP_TO_Z_UP


def save_tileset(scene: MeshScene, folder: str | Path, tile_size_m: float = 100.0, draco: bool = False) -> Path:
    """Write ``folder/tileset.json`` and ``folder/tiles/*.glb``; returns the tileset path."""
    folder = Path(folder)
    if scene.crs is None:
        raise InputError(folder, "3D Tiles are earth-centred: the scene needs a CRS")
    frame = GeoFrame(scene.crs, scene.origin)
    lat0, lon0, h0 = frame.local_to_wgs84(np.zeros(3))
    root_T = enu_to_ecef(lat0, lon0, h0)
    R, e0 = root_T[:3, :3], root_T[:3, 3]

    enu, geo, cells = [], [], {}
    lo = np.min([p.vertices.min(0) for p in scene.parts], axis=0)
    for k, part in enumerate(scene.parts):
        v = part.vertices.astype(np.float64)
        enu.append((frame.local_to_ecef(v) - e0) @ R)  # R's columns are east, north, up
        lat, lon, h = frame.local_to_wgs84(v)
        geo.append(np.column_stack([np.radians(lon), np.radians(lat), h]))
        c = (v.min(0) + v.max(0)) / 2
        cell = tuple(int(x) for x in np.floor((c[:2] - lo[:2]) / tile_size_m))
        cells.setdefault(cell, []).append(k)

    children = []
    for (ix, iy), ks in sorted(cells.items()):
        pts = np.concatenate([enu[k] for k in ks])
        bmin, bmax = pts.min(0), pts.max(0)
        centre = np.round((bmin + bmax) / 2, 3)
        parts = [MeshPart(scene.parts[k].name, (enu[k] - centre) @ Z_UP_TO_Y_UP.T, scene.parts[k].faces,
                          uv=scene.parts[k].uv, texture=scene.parts[k].texture, colors=scene.parts[k].colors,
                          face_colors=scene.parts[k].face_colors, face_labels=scene.parts[k].face_labels)
                 for k in ks]
        uri = f"tiles/{ix}_{iy}.glb"
        write_bytes_atomic(folder / uri, gltf.glb_bytes(parts, scene.label_names, draco=draco))
        T = np.eye(4)
        T[:3, 3] = centre
        half = np.maximum((bmax - bmin) / 2, 0.01)
        box = [*((bmin + bmax) / 2 - centre), half[0], 0, 0, 0, half[1], 0, 0, 0, half[2]]
        children.append({"boundingVolume": {"box": [float(x) for x in box]}, "geometricError": 0.0,
                         "transform": [float(x) for x in T.T.ravel()], "content": {"uri": uri}})

    g = np.concatenate(geo)
    (w, s, hmin), (e, n, hmax) = g.min(0), g.max(0)
    pad = 1e-7  # radians (~0.6 m): float rounding must not put a vertex outside
    region = [w - pad, s - pad, e + pad, n + pad, hmin - 1.0, hmax + 1.0]
    extent = float(np.linalg.norm(np.ptp(np.concatenate(enu), axis=0)))
    tileset = {
        "asset": {"version": "1.1", "generator": "meshloc"},
        "geometricError": extent,
        "root": {"boundingVolume": {"region": [float(x) for x in region]}, "geometricError": extent,
                 "refine": "REPLACE", "transform": [float(x) for x in root_T.T.ravel()], "children": children},
    }
    path = folder / "tileset.json"
    write_json_atomic(path, tileset)
    return path

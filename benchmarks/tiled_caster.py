"""What a streamed view's ray casting costs: one BVH over a selection against the tiles' own BVHs.

    python benchmarks/tiled_caster.py                 # the 1e7-triangle district of city_scale.py (size 14)
    python benchmarks/tiled_caster.py --size 4

On the district that ``benchmarks/city_scale.py`` generates (made here if its work folder lacks
it), the selection of the cell at the city's centre (stream radius 150 m, as there) is cast
two ways: one :class:`renderers.raycast.RayCaster` over the union of its tiles, and a
:class:`renderers.raycast.TiledCaster` over one caster per tile. For each: the build (the
RayCaster constructor: Embree buffers and face normals; Embree builds the BVH lazily, so the
first trace is timed apart), and the median trace of 640x480 views at 8 yaws x 2 pitches from
the centre, with the number of rays whose face differs. The colour lookup of the
embree renderer on those hits is timed against the lookup it replaced (one mask over every
pixel per part; written here as the baseline).

Writes benchmarks/results/tiled_caster.json (load average at start and end) and prints a table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from meshloc.util.files import write_json_atomic  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "tiled_caster.json"
CAMERA = "PINHOLE 640 480 554.26 554.26 320 240"


def mask_per_part_colours(renderer, fid: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """The colour lookup before the sort by part: one mask over every pixel per part."""
    b1, b2 = bary[:, 0], bary[:, 1]
    w0 = 1 - b1 - b2
    rgb = np.zeros((len(fid), 3), np.uint8)
    part_of = np.searchsorted(renderer._offsets, fid, side="right") - 1
    for k, part in enumerate(renderer.scene.parts):
        sel = np.nonzero(part_of == k)[0]
        if len(sel):
            rgb[sel] = part.colour_at_weights(fid[sel] - part.face_offset, w0[sel], b1[sel], b2[sel])
    return rgb


def timed(f, *a):
    t0 = time.perf_counter()
    out = f(*a)
    return out, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=14)
    ap.add_argument("--work", default="/tmp/meshloc-city-scale")
    ap.add_argument("--radius", type=float, default=150.0)
    ap.add_argument("--out", default=str(OUT))
    a = ap.parse_args()
    root = Path(a.work) / f"size{a.size}"
    if not (root / "dataset.json").is_file():
        subprocess.run([sys.executable, str(ROOT / "benchmarks" / "city_scale.py"), "--phase", "gen", "--size",
                        str(a.size), "--work", a.work], check=True, stdout=subprocess.DEVNULL)
    import renderers
    from meshloc.geometry.camera import Camera
    from meshloc.geometry.geo import GeoFrame
    from meshloc.geometry.pose import Pose
    from meshloc.mapping.tiling import StreamSpec, open_tiled
    from renderers.camera import CameraModel
    from renderers.mesh import Mesh
    from renderers.raycast import RayCaster, TiledCaster

    start, t_all = list(os.getloadavg()), time.perf_counter()
    ds = json.loads((root / "dataset.json").read_text())
    frame = GeoFrame(ds["crs"], np.asarray(ds["origin"], np.float64))
    spec = StreamSpec(64 << 30, a.radius)
    ts = open_tiled([str(root / "mesh" / "tiles" / "tileset.json")], frame, spec)
    cam = Camera.from_colmap(CAMERA)
    b = ts.bounds
    c = (b[0] + b[1]) / 2
    c[2] = b[0, 2] + 2.0
    lo = np.floor(c / spec.cell_m) * spec.cell_m
    sel = ts.select(lo, lo + spec.cell_m, cam)
    scene = ts.scene_for(sel)
    one, one_build = timed(RayCaster, scene)
    tiles, tiles_build = timed(lambda: [RayCaster(Mesh([dataclasses.replace(p) for p in ts._tiles[i][0]]))
                                        for i in sel.tiles])
    tiled = TiledCaster(tiles)
    rays = CameraModel.of(cam).rays().reshape(-1, 3)
    poses = [Pose.from_yaw_pitch(c, float(y), float(p)) for y in range(0, 360, 45) for p in (0.0, -10.0)]
    _, one_first = timed(one.intersect, poses[0].center[None], rays @ poses[0].R)  # Embree commits here
    _, tiled_first = timed(tiled.intersect, poses[0].center, rays @ poses[0].R)
    t_one, t_tiled, t_mask, t_sort, differ, hit = [], [], [], [], 0, 0
    r = renderers.create("embree", scene, caster=tiled)
    for pose in poses:
        d = rays @ pose.R
        h1, s1 = timed(one.intersect, pose.center[None], d)
        h2, s2 = timed(tiled.intersect, pose.center, d)
        t_one.append(s1)
        t_tiled.append(s2)
        differ += int(np.sum(h1.face_id != h2.face_id))
        hit += int(h1.hit.sum())
        f = np.where(h2.hit, h2.face_id, 0)
        c_mask, s3 = timed(mask_per_part_colours, r, f, h2.bary)
        c_sort, s4 = timed(r._colours, f, h2.bary)
        assert np.array_equal(c_mask, c_sort)
        t_mask.append(s3)
        t_sort.append(s4)
    doc = {"command": "python benchmarks/tiled_caster.py " + " ".join(sys.argv[1:]), "size": a.size,
           "radius_m": a.radius, "camera": CAMERA, "tiles": len(sel), "faces": int(scene.n_faces),
           "parts": len(scene.parts), "views": len(poses),
           "one_bvh": {"build_s": round(one_build, 2), "first_trace_s": round(one_first, 2),
                       "trace_s_median": round(float(np.median(t_one)), 4)},
           "tile_bvhs": {"build_s": round(tiles_build, 2), "first_trace_s": round(tiled_first, 2),
                         "trace_s_median": round(float(np.median(t_tiled)), 4)},
           "rays_with_another_face": differ, "rays_hit": hit,
           "colours": {"mask_per_part_s_median": round(float(np.median(t_mask)), 4),
                       "sorted_by_part_s_median": round(float(np.median(t_sort)), 4)},
           "load_avg_start": start, "load_avg_end": list(os.getloadavg()),
           "wall_s": round(time.perf_counter() - t_all, 1)}
    write_json_atomic(Path(a.out), doc)
    print(f"\nselection at the centre of size {a.size}: {doc['tiles']} tiles, {doc['faces']} faces, {doc['parts']} parts; "
          f"{len(poses)} views 640x480; load {start[0]:.2f} -> {doc['load_avg_end'][0]:.2f}\n")
    print("| caster | build s | first trace s (Embree commit) | trace s median |")
    print("|---|--:|--:|--:|")
    for k, name in (("one_bvh", "one BVH over the selection"), ("tile_bvhs", "the tiles' own BVHs (TiledCaster)")):
        x = doc[k]
        print(f"| {name} | {x['build_s']} | {x['first_trace_s']} | {x['trace_s_median']} |")
    print(f"\nrays with another face: {differ} of {hit} hits; colours: mask per part "
          f"{doc['colours']['mask_per_part_s_median']} s, sorted by part {doc['colours']['sorted_by_part_s_median']} s")


if __name__ == "__main__":
    main()

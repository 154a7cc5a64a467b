"""City scale: load, render and map-build costs from 1e5 to 1e7 triangles, full vs streamed.

    python benchmarks/city_scale.py                      # sizes 1, 4, 14 at 0.5 m detail (~1e5, 1e6, 1e7)
    python benchmarks/city_scale.py --sizes 1 4 --quick  # smaller runs
    python benchmarks/city_scale.py --sizes 4 --update   # rerun size 4 only (e.g. after a noisy run), keep the others

For each size, ``meshloc synth city`` parameters with ``detail_m`` and ``artefacts`` give a
district whose map mesh is written as 3D Tiles (64 m tiles). Every phase runs in its own
process so that its peak RSS (VmHWM) is its own:

- ``gen``: build the city, write the tileset, dataset.json and two road files (the city's,
  and a short street for the map build);
- ``streamed``: plan the views with ``mesh_memory`` (rays per column, no full load), then
  render ``--runs`` runs of ``--run-views`` consecutive planned views (a map build renders
  views in road order) through :class:`meshloc.mapping.tiling.StreamedRenderer`: time to the
  first view, time per view (renderer rebuilds included), tiles loaded, resident tile bytes;
  the depth of the first views is kept for the next phase;
- ``full``: load the whole tileset, build one renderer, render the first views of each run:
  load time, time per view, RSS, and the largest depth difference to the streamed renders
  on pixels whose surface lies within the radius;
- ``build``: ``build_map`` over the short street (``--yaws`` views every 5 m) with
  ``mesh_memory`` on a local Dask cluster of ``--workers``: views/s and the workers' peak RSS.

Time per view should stay flat as the city grows: a streamed view draws the tiles within
``--radius`` m, however large the city. Writes benchmarks/results/city_scale.json atomically
and prints a Markdown table (load averages with every figure).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

OUT = ROOT / "benchmarks" / "results" / "city_scale.json"
CAMERA = "PINHOLE 640 480 554.26 554.26 320 240"


def peak_rss() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM"):
            return int(line.split()[1]) * 1024
    return 0


def rss() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS"):
            return int(line.split()[1]) * 1024
    return 0


def load() -> float:
    return round(os.getloadavg()[0], 2)


# ---------------------------------------------------------------------------- phases (subprocesses)
def phase_gen(a) -> dict:
    from meshloc.datasets import DatasetInfo, write_dataset
    from meshloc.synth import CityParams, build_city
    from meshloc.synth.export import export_city_mesh
    from meshloc.synth.osm import OsmNode, OsmWay, osm_xml
    from meshloc.util.files import write_text_atomic

    p = CityParams(seed=0, size=a.size, texture_ppm=4.0, ground_ppm=2.3333, detail_m=a.detail, artefacts=True)
    root = Path(a.work) / f"size{a.size}"
    t0 = time.perf_counter()
    city = build_city(p)
    t_city = time.perf_counter() - t0
    t0 = time.perf_counter()
    rel = export_city_mesh(city, root, "3dtiles")
    t_export = time.perf_counter() - t0
    write_text_atomic(root / "roads.osm", city.osm())
    # a short street for the map build: 60 m of the street nearest the centre, from its start
    net = city.layout.network
    st = min(net.streets, key=lambda s: float(np.min(np.linalg.norm(net.polyline(s), axis=1))))
    pl = net.polyline(st)
    u = (pl[1] - pl[0]) / np.linalg.norm(pl[1] - pl[0])
    ends = np.array([pl[0] + u * 5.0, pl[0] + u * 65.0])
    lat, lon, _ = city.frame.local_to_wgs84(np.column_stack([ends, np.zeros(2)]))
    write_text_atomic(root / "street.osm", osm_xml([OsmNode(1, float(lat[0]), float(lon[0])),
                                                    OsmNode(2, float(lat[1]), float(lon[1]))],
                                                   [OsmWay(1, (1, 2), {"highway": "residential", "name": "Bench"})]))
    write_dataset(root, DatasetInfo(name=f"city-scale-{a.size}", kind="outdoor", crs=p.crs, origin=p.origin,
                                    mesh=(rel,), roads="roads.osm"), [])
    tiles = list((root / "mesh" / "tiles" / "tiles").glob("*.glb"))
    return {"query_triangles": city.stats["query_scene"]["triangles"], "map_triangles": city.stats["map_scene"]["triangles"],
            "map_texture_mpx": city.stats["map_scene"]["texture_megapixels"], "buildings": city.stats["buildings"],
            "city_side_m": float(np.ptp(city.layout.city_bounds, axis=0).max()), "tiles": len(tiles),
            "tileset_mb": round(sum(f.stat().st_size for f in tiles) / 1e6, 1), "gen_s": round(t_city, 1),
            "export_s": round(t_export, 1), "gen_peak_rss_mb": round(peak_rss() / 1e6), "load_avg": load()}


def _runs(n_views: int, runs: int, run_views: int) -> list[np.ndarray]:
    starts = np.linspace(0, max(0, n_views - run_views), runs).astype(int)
    return [np.arange(s, min(n_views, s + run_views)) for s in starts]


def phase_streamed(a) -> dict:
    from meshloc.geometry.camera import Camera
    from meshloc.geometry.geo import GeoFrame
    from meshloc.geometry.pose import Pose
    from meshloc.mapping import MapConfig, plan_map
    from meshloc.mapping.tiling import StreamedRenderer, stream_spec

    root = Path(a.work) / f"size{a.size}"
    cfg = MapConfig(mesh_memory=a.cap, stream_radius=a.radius, camera=CAMERA)
    t0 = time.perf_counter()
    plan = plan_map(root, cfg)
    t_plan = time.perf_counter() - t0
    poses = plan.views[["x", "y", "z", "yaw", "pitch"]].to_numpy(np.float64)
    runs = _runs(len(poses), a.runs, a.run_views)
    np.save(root / "bench_views.npy", np.concatenate(runs))
    cam = Camera.from_colmap(CAMERA)
    t0 = time.perf_counter()
    sr = StreamedRenderer(stream_spec(cfg), [m["path"] for m in plan.mesh], GeoFrame(_crs(root), _origin(root)),
                          "embree")
    t_open = time.perf_counter() - t0
    first, times, depths, peak_tiles = None, [], {}, 0
    for run in runs:
        for k, i in enumerate(run):
            t1 = time.perf_counter()
            x, y, z, yaw, pitch = poses[i]
            r = sr.renderer_for_cell(np.floor(poses[i, :3] / sr.spec.cell_m), cam)
            res = r.render(cam, Pose.from_yaw_pitch(np.array([x, y, z]), float(yaw), float(pitch)))
            times.append(time.perf_counter() - t1)
            first = first if first is not None else t_open + times[0]
            if k < a.check_views:
                depths[f"depth_{i}"], depths[f"pose_{i}"] = res.depth, poses[i]
            peak_tiles = max(peak_tiles, sr.tiled.resident_bytes)
    np.savez(root / "bench_depths.npz", **depths)
    st = sr.tiled.stats
    return {"n_planned_views": int(len(poses)), "plan_s": round(t_plan, 1), "views_rendered": len(times),
            "first_view_s": round(first, 2), "render_s_per_view": round(float(np.mean(times)), 3),
            "render_s_per_view_median": round(float(np.median(times)), 3), "renderer_builds": sr.builds,
            "renderer_build_s": round(sr.build_s, 1), "tile_loads": st.loads, "tile_hits": st.hits,
            "evictions": st.evictions, "tile_load_s": round(st.load_s, 1),
            "peak_tile_mb": round(st.peak_bytes / 1e6), "faces_last_selection": int(sr._renderer.scene.n_faces),
            "peak_rss_mb": round(peak_rss() / 1e6), "cap_mb": round(a.cap / 1e6), "load_avg": load()}


def _crs(root: Path) -> str:
    return json.loads((root / "dataset.json").read_text())["crs"]


def _origin(root: Path) -> np.ndarray:
    return np.asarray(json.loads((root / "dataset.json").read_text())["origin"], np.float64)


def phase_full(a) -> dict:
    import renderers
    from meshloc.geometry.camera import Camera
    from meshloc.geometry.pose import Pose
    from meshloc.meshes.io import load_dataset_scene

    root = Path(a.work) / f"size{a.size}"
    r0 = rss()
    t0 = time.perf_counter()
    scene = load_dataset_scene(root)
    t_load = time.perf_counter() - t0
    t0 = time.perf_counter()
    r = renderers.create("embree", scene)
    t_bvh = time.perf_counter() - t0
    cam = Camera.from_colmap(CAMERA)
    depths = np.load(root / "bench_depths.npz")
    times, worst = [], 0.0
    for key in [k for k in depths.files if k.startswith("depth_")]:
        x, y, z, yaw, pitch = depths["pose_" + key[6:]]
        pose = Pose.from_yaw_pitch(np.array([x, y, z]), float(yaw), float(pitch))
        t1 = time.perf_counter()
        res = r.render(cam, pose)
        times.append(time.perf_counter() - t1)
        d = np.linalg.norm(res.points_world(cam, pose) - [x, y, z], axis=-1)
        near = res.mask & (d < a.radius)
        if near.any():
            worst = max(worst, float(np.abs(res.depth - depths[key])[near].max()))
        if (depths[key] > 0).any() and not (res.mask | ~(depths[key] > 0)).all():
            worst = float("inf")  # the streamed scene drew something the full one does not hold
    return {"load_s": round(t_load, 1), "renderer_build_s": round(t_bvh, 1), "triangles": int(scene.n_faces),
            "render_s_per_view": round(float(np.mean(times)), 3), "views": len(times),
            "rss_mb": round((rss() - r0) / 1e6), "peak_rss_mb": round(peak_rss() / 1e6),
            "max_depth_diff_vs_streamed_m": worst, "load_avg": load()}


def phase_build(a) -> dict:
    import resource
    import shutil

    from meshloc.mapping import MapConfig, build_map

    root = Path(a.work) / f"size{a.size}"
    out = Path(a.work) / f"map{a.size}"
    shutil.rmtree(out, ignore_errors=True)
    cfg = MapConfig(mesh_memory=a.cap, stream_radius=a.radius, camera=CAMERA, yaws=a.yaws, roads=str(root / "street.osm"),
                    fit_views=a.fit_views, chunk_size=16, workers=a.workers,
                    descriptor_options={"n_clusters": 32, "pca_dim": 64})
    t0 = time.perf_counter()
    m = build_map(root, out, cfg, progress=False)
    total = time.perf_counter() - t0
    bt, sv = m.manifest["build_time_s"], m.manifest["stage_views_per_s"]
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024
    return {"views": m.n_views, "workers": a.workers, "views_per_s": round(m.manifest["views_per_s"], 3),
            "render_views_per_s": round(sv["render"], 3), "describe_views_per_s": round(sv["describe"], 3),
            "fit_s": round(bt["fit"], 1), "total_s": round(total, 1), "main_peak_rss_mb": round(peak_rss() / 1e6),
            "worker_peak_rss_mb": round(children / 1e6), "load_avg": load()}


PHASES = {"gen": phase_gen, "streamed": phase_streamed, "full": phase_full, "build": phase_build}


# ---------------------------------------------------------------------------- driver
def run_phase(name: str, a, size: int) -> dict:
    cmd = [sys.executable, __file__, "--phase", name, "--size", str(size)] + [
        f"--{k.replace('_', '-')}={v}" for k, v in vars(a).items()
        if k not in ("phase", "size", "sizes", "quick", "skip_full", "skip_build", "update") and v is not None]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        print(res.stdout[-3000:], res.stderr[-3000:], file=sys.stderr)
        return {"error": (res.stderr.strip().splitlines() or ["failed"])[-1]}
    out = json.loads(res.stdout.strip().splitlines()[-1])
    out["phase_wall_s"] = round(time.perf_counter() - t0, 1)
    print(f"  size {size} {name}: {out}", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 4, 14])
    ap.add_argument("--detail", type=float, default=0.5)
    ap.add_argument("--radius", type=float, default=150.0)
    ap.add_argument("--cap", type=int, default=2 << 30, help="mesh memory cap, bytes")
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--run-views", type=int, default=40)
    ap.add_argument("--check-views", type=int, default=2, help="views per run compared with the full scene")
    ap.add_argument("--yaws", type=int, default=8)
    ap.add_argument("--fit-views", type=int, default=32)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--work", default="/tmp/meshloc-city-scale")
    ap.add_argument("--quick", action="store_true", help="2 runs of 16 views")
    ap.add_argument("--skip-full", action="store_true")
    ap.add_argument("--skip-build", action="store_true")
    ap.add_argument("--update", action="store_true",
                    help="replace only these sizes' rows in the existing JSON (each row keeps its own load averages)")
    ap.add_argument("--phase", choices=list(PHASES))
    ap.add_argument("--size", type=int)
    a = ap.parse_args()
    if a.phase:
        print(json.dumps(PHASES[a.phase](a)))
        return
    if a.quick:
        a.runs, a.run_views = 2, 16
    settings = {"camera": CAMERA, "radius_m": a.radius, "cap_bytes": a.cap, "runs": a.runs, "run_views": a.run_views}
    old = json.loads(OUT.read_text()) if a.update and OUT.is_file() else None
    if old is not None:  # refuse before measuring: rows of other settings must not mix
        differ = [k for k, v in settings.items() if old["machine"].get(k) != v]
        if differ:
            raise SystemExit(f"--update: {OUT} was measured with other {', '.join(differ)}; rerun every size")
    rows = []
    start = list(os.getloadavg())
    for size in a.sizes:
        print(f"size {size} ...", flush=True)
        row = {"size": size, "detail_m": a.detail, "gen": run_phase("gen", a, size)}
        row["streamed"] = run_phase("streamed", a, size)
        if not a.skip_full:
            row["full"] = run_phase("full", a, size)
        if not a.skip_build:
            row["build"] = run_phase("build", a, size)
        rows.append(row)

    from meshloc.util.files import write_json_atomic

    info = {"cpus": os.cpu_count(), "load_avg_start": start, "load_avg_end": list(os.getloadavg()), **settings}
    if old is not None:  # the other sizes' rows as they were, this run's rows in size order
        for r in rows:
            r["rerun"] = {"load_avg_start": start, "load_avg_end": info["load_avg_end"]}
        rows = sorted([r for r in old["sizes"] if r["size"] not in a.sizes] + rows, key=lambda r: r["size"])
        info = {**old["machine"], "updated_sizes": sorted(set(old["machine"].get("updated_sizes", [])) | set(a.sizes))}
    write_json_atomic(OUT, {"machine": info, "sizes": rows})
    g = lambda r, ph, k: r.get(ph, {}).get(k, "-")  # noqa: E731
    print(f"\ncity scale ({a.runs} runs x {a.run_views} views at 640x480, radius {a.radius:g} m, cap "
          f"{a.cap / 2**30:.1f} GiB, embree; {info['cpus']} CPUs)\n")
    print("| size | map triangles | query triangles | tiles | full load s | full s/view | full RSS MB | streamed "
          "first view s | streamed s/view | renderer builds | peak tile MB | streamed peak RSS MB | depth diff mm "
          "| build views/s | worker peak RSS MB | load avg |")
    print("|" + "---|" * 16)
    for r in rows:
        dd = g(r, "full", "max_depth_diff_vs_streamed_m")
        print(f"| {r['size']} | {g(r, 'gen', 'map_triangles')} | {g(r, 'gen', 'query_triangles')} | "
              f"{g(r, 'gen', 'tiles')} | {g(r, 'full', 'load_s')} | {g(r, 'full', 'render_s_per_view')} | "
              f"{g(r, 'full', 'peak_rss_mb')} | {g(r, 'streamed', 'first_view_s')} | "
              f"{g(r, 'streamed', 'render_s_per_view')} | {g(r, 'streamed', 'renderer_builds')} | "
              f"{g(r, 'streamed', 'peak_tile_mb')} | {g(r, 'streamed', 'peak_rss_mb')} | "
              f"{dd * 1e3 if isinstance(dd, float) else dd} | {g(r, 'build', 'views_per_s')} | "
              f"{g(r, 'build', 'worker_peak_rss_mb')} | {g(r, 'streamed', 'load_avg')} |")
    print(f"\nwrote {OUT}")


if __name__ == "__main__":
    main()

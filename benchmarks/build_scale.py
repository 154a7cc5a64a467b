"""Map build cost against the number of views: does views/s hold from 1e3 to 1e4 views?

    python benchmarks/build_scale.py                          # 1e3 and 1e4 views of the 1e7-triangle district, 2 workers
    python benchmarks/build_scale.py --views 1000 --size 4    # a quick look

The district is ``benchmarks/city_scale.py``'s (``meshloc synth city`` at 0.5 m detail with
map artefacts, map mesh as 3D Tiles; generated there, or here when its folder is missing).
Each row builds a map over the district's whole road network with ``max_views`` N (an even
subset of the plan), streamed tiles under ``--cap`` per worker, vlad-xfeat + the xfeat feature
store at the defaults, on a local Dask cluster of ``--workers``, in its own process so that the
peak memory it reports is its own (this process, and the largest worker). A linear build keeps
the same render + describe views/s at every N, and its memory does not grow with N.

Writes benchmarks/results/build_scale.json atomically (load average at the start and end of each
row) and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from throughput import folder_bytes  # noqa: E402  (the map's bytes without its work folder)

OUT = ROOT / "benchmarks" / "results" / "build_scale.json"
CAMERA = "PINHOLE 640 480 554.26 554.26 320 240"

CHILD = """
import json, resource, sys, time
from pathlib import Path
from meshloc.mapping import MapConfig, build_map

def vmhwm():
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM"):
            return int(line.split()[1]) * 1024

if __name__ == "__main__":
    root, out, n, workers, cap, radius, camera = sys.argv[1:8]
    cfg = MapConfig(mesh_memory=int(cap), stream_radius=float(radius), camera=camera, roads=str(Path(root) / "roads.osm"),
                    max_views=int(n), workers=int(workers))
    t0 = time.perf_counter()
    m = build_map(root, out, cfg, progress=False)
    total = time.perf_counter() - t0
    bt, mf = m.manifest["build_time_s"], m.manifest
    print(json.dumps({"views": m.n_views, "planned": mf["counts"]["n_views_planned"], "total_s": total,
                      "plan_s": bt["plan"], "fit_s": bt["fit"], "render_describe_wall_s": bt["render_describe_wall"],
                      "finalize_s": bt.get("index", 0.0) + bt.get("finalize", 0.0),
                      "views_per_s": mf["views_per_s"], "stage_views_per_s": mf["stage_views_per_s"],
                      "main_peak_rss_mb": vmhwm() / 1e6,
                      "worker_peak_rss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024 / 1e6}))
"""


def load() -> float:
    return round(os.getloadavg()[0], 2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--size", type=int, default=14, help="city_scale.py's district size (14: ~1e7 triangles)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cap", type=int, default=2 << 30, help="mesh memory cap per worker, bytes")
    ap.add_argument("--radius", type=float, default=150.0)
    ap.add_argument("--work", default="/tmp/meshloc-city-scale")
    ap.add_argument("--out", type=Path, default=OUT)
    a = ap.parse_args()

    from meshloc.util.files import write_json_atomic

    root = Path(a.work) / f"size{a.size}"
    if not (root / "dataset.json").is_file():
        print(f"generating the size-{a.size} district in {root} ...", flush=True)
        subprocess.run([sys.executable, str(ROOT / "benchmarks" / "city_scale.py"), "--phase", "gen",
                        "--size", str(a.size), f"--work={a.work}"], check=True, stdout=subprocess.DEVNULL)
    doc = {"command": "python benchmarks/build_scale.py " + " ".join(sys.argv[1:]), "cpus": os.cpu_count(),
           "size": a.size, "workers": a.workers, "cap_bytes": a.cap, "radius_m": a.radius, "camera": CAMERA,
           "load_avg_start": list(os.getloadavg()), "rows": []}
    for n in a.views:
        out = Path(a.work) / f"scale_map{a.size}_{n}"
        l0 = load()
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", CHILD, str(root), str(out), str(n), str(a.workers), str(a.cap),
                               str(a.radius), CAMERA], cwd=ROOT, capture_output=True, text=True,
                              env={**os.environ, "PYOPENGL_PLATFORM": "egl"})
        if proc.returncode:
            raise SystemExit(f"build of {n} views failed:\n{proc.stderr[-3000:]}")
        row = json.loads(proc.stdout.strip().splitlines()[-1])
        row.update(requested=n, wall_s=time.perf_counter() - t0, map_bytes_per_view=folder_bytes(out) / row["views"],
                   load_start=l0, load_end=load())
        doc["rows"].append(row)
        write_json_atomic(a.out, doc)  # kept if a later row fails
        print(f"{row['views']} views: {row['views_per_s']:.2f} views/s, main {row['main_peak_rss_mb']:.0f} MB, "
              f"worker {row['worker_peak_rss_mb']:.0f} MB, load {l0} -> {row['load_end']}", flush=True)
    doc["load_avg_end"] = list(os.getloadavg())
    write_json_atomic(a.out, doc)
    base = doc["rows"][0]["views_per_s"]
    print("\n| views (planned) | views/s | vs first row | render / describe views/s per worker | plan s | fit s | "
          "finalize s | main / worker peak RSS MB | map bytes/view | load |\n|---:|---:|---:|---|---:|---:|---:|---|---:|---|")
    for r in doc["rows"]:
        sv = r["stage_views_per_s"]
        print(f"| {r['views']} ({r['planned']}) | {r['views_per_s']:.2f} | {r['views_per_s'] / base:.2f} | "
              f"{sv['render']:.2f} / {sv['describe']:.2f} | {r['plan_s']:.1f} | {r['fit_s']:.1f} | {r['finalize_s']:.1f} | "
              f"{r['main_peak_rss_mb']:.0f} / {r['worker_peak_rss_mb']:.0f} | {r['map_bytes_per_view']:,.0f} | "
              f"{r['load_start']} → {r['load_end']} |")
    print(f"\nwrote {a.out}")


if __name__ == "__main__":
    main()

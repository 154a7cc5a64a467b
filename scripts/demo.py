"""`make demo`: a synthetic city -> its map -> localize every query -> the table and report.html.

    python scripts/demo.py --out out/demo        # what `make demo` runs

1. ``meshloc synth city``: a generated, georeferenced city (DATASET.md folder) whose queries
   are rendered from a richer scene than the map mesh, with another lighting and camera
   effects; reused when OUT/city already holds the same parameters.
2. ``meshloc map build``: road viewpoints every 6 m, 8 yaws, VLAD over XFeat; reused when
   OUT/map holds a finished map of the same settings.
3. ``meshloc ablate``: gfr-snnr-lfr + xfeat-lighterglue (the method) and gfr +
   xfeat-lighterglue (retrieval top-1 only, to show what the prior and LFr add), evaluated
   against the ground truth: OUT/table.md|csv|json, OUT/runs/*/, OUT/report.html.

The sizes here (city, queries, map spacing, map camera, keypoints) are chosen so that the
whole demo runs in a few minutes on 2 CPU cores; the library defaults are not changed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# Demo sizes (see the module notes).
CITY = dict(seed=0, size=2, n_queries=20)
MAP_CAMERA = "PINHOLE 256 192 221.70 221.70 128 96"  # 60 deg horizontal field of view
MAP = dict(spacing=6.0, yaws=8, camera=MAP_CAMERA, descriptor="vlad-xfeat",
           descriptor_options={"n_clusters": 32, "pca_dim": 128, "input_size": [256, 192]}, fit_views=96,
           chunk_size=64)
# Two render-match rounds, and a median inlier reprojection gate of 2.5 px instead of 1.5 px: the
# map's low-resolution, blurred textures leave correct poses (0.01-0.3 m off) at 1.5-1.8 px.
LOCALIZER = dict(max_keypoints=1024, max_size=640, refine=dict(iterations=2, max_reproj_px=2.5))  # over the "city" preset
STRATEGIES = ("gfr", "gfr-snnr-lfr")
MATCHER = "xfeat-lighterglue"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("out/demo"))
    ap.add_argument("--seed", type=int, default=CITY["seed"], help="city seed")
    ap.add_argument("--size", type=int, default=CITY["size"], help="blocks per side of the city")
    ap.add_argument("--queries", type=int, default=CITY["n_queries"], help="query images")
    ap.add_argument("--no-screenshot", action="store_true", help="skip the headless-Chromium screenshot")
    args = ap.parse_args(argv)

    from meshloc.evaluation.ablation import AblationSpec, run_ablation
    from meshloc.evaluation.funnel import funnel_sentence
    from meshloc.errors import MeshlocError
    from meshloc.localization.config import config_from_preset
    from meshloc.mapping import MapConfig, build_map
    from meshloc.synth import CityParams, generate_city_dataset

    import torch

    # One intra-op thread: on 2 shared cores, OpenMP threads that spin while waiting for each
    # other made LighterGlue ~20x slower (3.3 s instead of 0.13 s CPU per match) under load.
    torch.set_num_threads(1)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}
    t_all = time.perf_counter()

    def step(title: str) -> None:
        print(f"\n== {title}", flush=True)

    try:
        step(f"1/3 synthetic city (seed {args.seed}, {args.size}x{args.size} blocks, {args.queries} queries)")
        t0 = time.perf_counter()
        params = CityParams(seed=args.seed, size=args.size, n_queries=args.queries)
        try:  # reused when it holds the same parameters
            city = generate_city_dataset(out / "city", params, log=print).root
        except MeshlocError as e:
            print(f"regenerating the city ({e})")
            city = generate_city_dataset(out / "city", params, overwrite=True, log=print).root
        times["city_s"] = time.perf_counter() - t0

        step(f"2/3 map (road views every {MAP['spacing']:g} m, {MAP['yaws']} yaws, {MAP['descriptor']})")
        t0 = time.perf_counter()
        cfg = MapConfig(**MAP)
        try:  # a finished map of the same settings (and the same city files) is reused
            m = build_map(city, out / "map", cfg, resume=True, progress=True, log=print)
        except MeshlocError as e:
            print(f"rebuilding the map ({e})")
            m = build_map(city, out / "map", cfg, overwrite=True, progress=True, log=print)
        times["map_s"] = time.perf_counter() - t0

        step(f"3/3 localize + evaluate: {', '.join(STRATEGIES)} with {MATCHER}")
        t0 = time.perf_counter()
        spec = AblationSpec(strategies=STRATEGIES, matchers=(MATCHER,), base=config_from_preset("city", **LOCALIZER))
        res = run_ablation(m, city, out, spec, progress=True, report=True, log=print,
                           command=f"python scripts/demo.py --out {out}  (make demo)")
        times["localize_report_s"] = time.perf_counter() - t0
    except MeshlocError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    shot = None
    if not args.no_screenshot:
        sys.path.insert(0, str(ROOT / "scripts"))
        from screenshot import ScreenshotError, chromium_path, screenshot

        if chromium_path() is not None:
            try:
                shot = screenshot(out / "report.html", out / "report.png", (1280, 2000))
            except ScreenshotError as e:
                print(f"note: no screenshot ({e})")
    times["total_s"] = time.perf_counter() - t_all

    print("\n" + res.table.to_markdown())
    for row, o in zip(res.table.rows, res.runs):
        print(f"{o.spec.init} + {o.spec.matcher}: "
              + funnel_sentence(row.funnel, o.spec.funnel_run(row.metrics["recall"][-1], res.table.thresholds[-1])))
    (out / "demo_times.json").write_text(json.dumps({k: round(v, 1) for k, v in times.items()}, indent=2) + "\n")
    print("\ntimes: " + ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in times.items()))
    print(f"report: {(out / 'report.html').resolve()}" + (f"  (screenshot {shot})" if shot else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())

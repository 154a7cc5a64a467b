"""The layout path on generated rooms with known answers: a plain-walled 5 x 3.6 m room with two doors
and two furniture boxes (clutter the bare layout mesh lacks), photos with photometric noise, gravity and
camera height known (the camera stands 1.3-1.7 m high; the grid is rendered at 1.5 m).

    .venv/bin/python benchmarks/indoor_layout.py   # -> benchmarks/results/indoor_layout.json

For each search setting: the queries whose best pose is within 30 cm and 5° (the issue's bar), ok answers
and wrong ones (ok beyond 1 m or 20°), how many misses score better than the truth itself (the chamfer
score's failure, not the search's), and seconds per query. The last two settings take the same queries
without the noise, and as renders of the bare mesh itself: what the score can do at best.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

import renderers
from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.indoor.database import grid_points
from meshloc.indoor.layout import LayoutConfig, LayoutLocalizer, pose_score, query_edges
from meshloc.synth.rooms import BoxRoom, Door, Furniture, box_rooms, photo_noise as photo
from meshloc.util.files import write_json_atomic

ROOT = Path(__file__).resolve().parents[1]
ROOM = BoxRoom("r", (0.0, 0.0), (5.0, 3.6), wall_rgb=(200, 196, 188),
               doors=(Door(0, 0.6), Door(1, 2.2)),
               furniture=(Furniture((4.0, 2.9), (1.0, 0.5, 0.8)), Furniture((1.0, 2.8), (0.6, 0.6, 1.1), (150, 90, 60))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=12)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "indoor_layout.json")
    args = ap.parse_args()
    load0, t_start = os.getloadavg()[0], time.perf_counter()
    scene, regions = box_rooms([ROOM])
    bare, _ = box_rooms([ROOM], furniture=False)
    rq, rb = renderers.create("embree", scene), renderers.create("embree", bare)
    cam = Camera.from_fov(320, 240, 90)
    rng = np.random.default_rng(0)
    queries = []
    for _ in range(args.queries):
        c = np.array([rng.uniform(0.8, 4.2), rng.uniform(0.8, 2.8), rng.uniform(1.3, 1.7)])
        pose = Pose.from_yaw_pitch(c, rng.uniform(0, 360))
        clutter = rq.render(cam, pose).rgb
        queries.append((pose, {"photo": photo(clutter, rng), "clean": clutter, "bare": rb.render(cam, pose).rgb}))
    settings = {"grid 0.75 m, 2 candidates (the test's)": (0.75, LayoutConfig(candidates=2)),
                "grid 0.5 m, 4 candidates": (0.5, LayoutConfig(candidates=4)),
                "grid 0.25 m, 8 candidates": (0.25, LayoutConfig(candidates=8)),
                # the chamfer's query -> database term carries the furniture's lines: weigh it less
                "grid 0.5 m, 4 candidates, query term 0.25": (0.5, LayoutConfig(candidates=4, query_weight=0.25)),
                "grid 0.5 m, 4 candidates, database term only": (0.5, LayoutConfig(candidates=4, query_weight=0.0)),
                # the same queries without the photo's noise, then without the furniture too (a render of the
                # very mesh searched): what the score can do at best
                "grid 0.5 m, 4 candidates, query without noise": (0.5, LayoutConfig(candidates=4), "clean"),
                "grid 0.5 m, 4 candidates, query = bare-mesh render": (0.5, LayoutConfig(candidates=4), "bare")}
    rows = []
    for name, (spacing, cfg, *kind) in settings.items():
        kind = kind[0] if kind else "photo"
        xy, _ = grid_points(regions, spacing, 0.4)
        t0 = time.perf_counter()
        loc = LayoutLocalizer.build(bare, np.column_stack([xy, np.full(len(xy), 1.5)]), rb, cfg)
        t_build = time.perf_counter() - t0
        per = []
        for gt, images in queries:
            img = images[kind]
            t0 = time.perf_counter()
            res = loc.localize(img, cam, height=float(gt.center[2]))  # camera height known, as gravity
            dt = time.perf_counter() - t0
            best = res.best
            t_err, r_err = (gt.error(best) if best is not None else (np.inf, np.inf))
            # the score at the truth (its yaw +- the search window): is a miss the search's or the score's?
            qe, seen = query_edges(img, cam, 0.0, 0.0, cfg)
            deg = 360.0 / cfg.width
            truth, _ = pose_score(qe, seen, loc._edges_at(gt.center), cfg, int(round(gt.yaw_pitch_roll[0] / deg)),
                                  max(1, int(round(cfg.yaw_window_deg / deg))))
            per.append({"ok": res.pose is not None, "t_m": float(t_err), "r_deg": float(r_err), "score": res.score,
                        "score_at_truth": truth, "margin": res.margin, "reason": res.reason, "s": dt})
        good = [p for p in per if p["t_m"] <= 0.3 and p["r_deg"] <= 5]
        row = {"setting": name, "query": kind, "grid_m": spacing, "candidates": cfg.candidates, "places": len(xy),
               "build_s": round(t_build, 2), "n": len(per),
               "best_within_30cm_5deg": len(good), "ok_within_30cm_5deg": sum(p["ok"] for p in good),
               "ok": sum(p["ok"] for p in per),
               "wrong": sum(p["ok"] and (p["t_m"] > 1.0 or p["r_deg"] > 20) for p in per),
               # misses where the answer scores better than the truth: the score, not the search, is wrong
               "misses_scored_below_truth": sum(p["score"] < p["score_at_truth"] - 1e-6 for p in per
                                                if not (p["t_m"] <= 0.3 and p["r_deg"] <= 5)),
               "s_per_query": round(float(np.mean([p["s"] for p in per])), 3), "queries": per}
        rows.append(row)
        print(f"{name}: best within 30 cm/5° {row['best_within_30cm_5deg']}/{row['n']}, ok {row['ok']} "
              f"(right {row['ok_within_30cm_5deg']}, wrong {row['wrong']}), misses scored below the truth "
              f"{row['misses_scored_below_truth']}, {row['s_per_query']} s/query")
    doc = {"command": "python benchmarks/indoor_layout.py", "load_avg_start": round(load0, 2),
           "load_avg_end": round(os.getloadavg()[0], 2), "wall_s": round(time.perf_counter() - t_start, 1), "rows": rows}
    write_json_atomic(args.out, doc)  # a crash leaves the previous figures whole


if __name__ == "__main__":
    main()

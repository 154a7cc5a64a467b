"""The wall-scan layout path (meshloc.indoor.scan) on generated rooms with known answers.

    .venv/bin/python benchmarks/indoor_scan.py   # -> benchmarks/results/indoor_scan.json

Two rooms, searched with their floor plans alone (walls, doors, windows; gravity and camera height known):
the L-shaped living room of ``meshloc.synth.rooms.l_room`` (two doors, two windows, a sofa, a table and a
cabinet the floor plan lacks) and the plain 5 x 3.6 m box room with two doors of indoor_layout.py. Photos
are renders of the furnished room with photometric noise (``photo_noise``), pitch within +-10 degrees and
roll within +-3.3 (given to the localizer, as gravity is).

The gate's margin is chosen on a development split (query seeds 1-3, 60 photos per room and seed) and
applied unchanged to the reported one (seed 0): the search does not depend on the gate, so every query is localized once with the gate
open and the thresholds are applied to its recorded score and margin. Each query also records its score
at the truth: a miss that scores below the truth is the search's, one above it the score's. The chamfer
path (meshloc.indoor.layout, grid 0.5 m, 4 candidates) runs on the same reported queries for comparison.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

import renderers
from meshloc.geometry.camera import Camera
from meshloc.indoor.database import grid_points
from meshloc.indoor.layout import LayoutConfig, LayoutLocalizer
from meshloc.indoor.scan import ScanConfig, ScanLocalizer, wall_scan
from meshloc.synth.rooms import box_rooms, furnished, l_room, photo_noise, room_poses
from meshloc.util.files import write_json_atomic

ROOT = Path(__file__).resolve().parents[1]
MARGINS = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4)
# three development seeds: seed 1 alone (24, then 60 queries per room) chose 0.1, which let 2 wrong fixes
# through on 60 photos of seed 3
DEV_SEEDS, REPORT_SEED = (1, 2, 3), 0
RIGHT_M, RIGHT_DEG = 0.3, 5.0  # the bar
WRONG_M, WRONG_DEG = 1.0, 20.0  # an ok beyond either is a wrong fix


def rooms():
    """name -> (Room, furnished scene, layout mesh, furniture)."""
    from indoor_layout import ROOM

    lr, furn = l_room()
    scene, bare = furnished([lr], furn)
    box_scene, regions = box_rooms([ROOM])
    box_bare, _ = box_rooms([ROOM], furniture=False)
    return {"L": (lr, scene, bare, furn), "box": (regions[0], box_scene, box_bare, ROOM.furniture)}


def gated(q: dict, margin: float, min_score: float) -> bool:
    return q["score"] >= min_score and (q["margin"] is None or q["margin"] >= margin) and q["n_ok"]


def counts(per: list[dict], margin: float, min_score: float) -> dict:
    ok = [q for q in per if gated(q, margin, min_score)]
    return {"n": len(per), "best_right": sum(q["right"] for q in per), "ok": len(ok),
            "ok_right": sum(q["right"] for q in ok), "wrong": sum(q["wrong_if_ok"] for q in ok)}


def run_scan(name: str, room_set: dict, n: int, seed: int, kinds: tuple[str, ...]) -> dict[str, list[dict]]:
    room, scene, bare, furn = room_set[name]
    rq, rb = renderers.create("embree", scene), renderers.create("embree", bare)
    cam = Camera.from_fov(320, 240, 90)
    cfg = ScanConfig(min_margin=0.0, min_score=0.0)  # gate open: thresholds are applied afterwards
    loc = ScanLocalizer([room], cfg)
    rng = np.random.default_rng(seed)
    out: dict[str, list[dict]] = {k: [] for k in kinds}
    for gt in room_poses(room, furn, n, rng, tilt_deg=10.0):
        yaw, pitch, roll = gt.yaw_pitch_roll
        rgb = rq.render(cam, gt).rgb
        images = {"photo": photo_noise(rgb, rng), "bare": rb.render(cam, gt).rgb}
        for kind in kinds:
            img, h = images[kind], float(gt.center[2])
            t0 = time.perf_counter()
            res = loc.localize(img, cam, height=h, pitch_deg=pitch, roll_deg=roll)
            dt = time.perf_counter() - t0
            te, re = gt.error(res.best) if res.best is not None else (np.inf, np.inf)
            truth = loc.score(wall_scan(img, cam, pitch, roll, cfg), h, gt)
            out[kind].append({"t_m": float(te), "r_deg": float(re), "score": float(res.score), "margin": res.margin,
                              "score_at_truth": truth, "n_points": res.n_points,
                              "n_ok": res.best is not None, "reason": res.reason,
                              "right": bool(te <= RIGHT_M and re <= RIGHT_DEG),
                              "wrong_if_ok": bool(te > WRONG_M or re > WRONG_DEG), "s": round(dt, 3),
                              "times": {k: round(v, 3) for k, v in res.times.items()}})
    return out


def run_chamfer(name: str, room_set: dict, n: int, seed: int) -> list[dict]:
    room, scene, bare, furn = room_set[name]
    rq, rb = renderers.create("embree", scene), renderers.create("embree", bare)
    cam = Camera.from_fov(320, 240, 90)
    xy, _ = grid_points([room], 0.5, 0.4)
    loc = LayoutLocalizer.build(bare, np.column_stack([xy, np.full(len(xy), 1.5)]), rb, LayoutConfig(candidates=4))
    rng = np.random.default_rng(seed)
    per = []
    for gt in room_poses(room, furn, n, rng, tilt_deg=10.0):
        yaw, pitch, roll = gt.yaw_pitch_roll
        img = photo_noise(rq.render(cam, gt).rgb, rng)
        t0 = time.perf_counter()
        res = loc.localize(img, cam, pitch, roll, height=float(gt.center[2]))
        dt = time.perf_counter() - t0
        te, re = gt.error(res.best) if res.best is not None else (np.inf, np.inf)
        per.append({"t_m": float(te), "r_deg": float(re), "ok": res.pose is not None,
                    "right": bool(te <= RIGHT_M and re <= RIGHT_DEG), "wrong_if_ok": bool(te > WRONG_M or re > WRONG_DEG),
                    "s": round(dt, 3)})
    return per


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dev-queries", type=int, default=60, help="per room and development seed")
    ap.add_argument("--queries", type=int, default=24, help="per room, reported split (seed 0)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "indoor_scan.json")
    args = ap.parse_args()
    load0, t_start = os.getloadavg()[0], time.perf_counter()
    room_set = rooms()
    min_score = ScanConfig().min_score
    dev = {name: [q for seed in DEV_SEEDS for q in run_scan(name, room_set, args.dev_queries, seed, ("photo",))["photo"]]
           for name in room_set}
    sweep = [{"min_margin": m, **{name: counts(per, m, min_score) for name, per in dev.items()}} for m in MARGINS]
    # the smallest margin with no wrong fix on the development split, in either room
    chosen = next((r["min_margin"] for r in sweep if all(r[name]["wrong"] == 0 for name in dev)), MARGINS[-1])
    print(f"development split (seeds {DEV_SEEDS}): margin chosen {chosen}")
    for r in sweep:
        print(f"  margin {r['min_margin']:.2f}: " + ", ".join(f"{name} ok {r[name]['ok']} (right {r[name]['ok_right']}, "
                                                               f"wrong {r[name]['wrong']})" for name in dev))
    report, rows = {}, []
    for name in room_set:
        report[name] = run_scan(name, room_set, args.queries, REPORT_SEED, ("photo", "bare"))
        for kind, per in report[name].items():
            row = {"path": "scan", "room": name, "query": kind, **counts(per, chosen, min_score),
                   "misses_scored_below_truth": sum(q["score"] < q["score_at_truth"] - 1e-3 for q in per if not q["right"]),
                   "s_per_query": round(float(np.mean([q["s"] for q in per])), 3)}
            rows.append(row)
            print(f"scan, {name} room, {kind}: best right {row['best_right']}/{row['n']}, ok {row['ok']} "
                  f"(right {row['ok_right']}, wrong {row['wrong']}), {row['s_per_query']} s/query")
    chamfer = {name: run_chamfer(name, room_set, args.queries, REPORT_SEED) for name in room_set}
    for name, per in chamfer.items():
        ok = [q for q in per if q["ok"]]
        row = {"path": "chamfer", "room": name, "query": "photo", "n": len(per), "best_right": sum(q["right"] for q in per),
               "ok": len(ok), "ok_right": sum(q["right"] for q in ok), "wrong": sum(q["wrong_if_ok"] for q in ok),
               "s_per_query": round(float(np.mean([q["s"] for q in per])), 3)}
        rows.append(row)
        print(f"chamfer, {name} room, photo: best right {row['best_right']}/{row['n']}, ok {row['ok']} "
              f"(right {row['ok_right']}, wrong {row['wrong']}), {row['s_per_query']} s/query")
    doc = {"command": "python benchmarks/indoor_scan.py", "load_avg_start": round(load0, 2),
           "load_avg_end": round(os.getloadavg()[0], 2), "wall_s": round(time.perf_counter() - t_start, 1),
           "dev_seeds": DEV_SEEDS, "report_seed": REPORT_SEED, "min_score": min_score, "min_margin_chosen": chosen,
           "dev_sweep": sweep, "rows": rows,
           "dev_queries": dev, "queries": report, "chamfer_queries": chamfer}
    write_json_atomic(args.out, doc)


if __name__ == "__main__":
    main()

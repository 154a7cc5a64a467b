"""The wall-scan layout path (meshloc.indoor.scan) on ZInD's real photos: the untextured rooms' crops.

    .venv/bin/python benchmarks/indoor_scan_zind.py   # -> benchmarks/results/indoor_scan_zind.json

The crops are those of ``meshloc indoor eval --zind ../shared/data/zind/sample_tour/000 --folds 4 --crops 4
--fov 90 --seed S`` (the same folds, the same draws in the same order), and so is each crop's subset: a room
is textured for a fold when a panorama of another fold lies in it. The crops of untextured rooms are
localized with the floor plan alone (ZInD's rooms: walls, doors, windows, openings, ceiling heights),
gravity and the camera height known, searching the rooms without texture in their fold (the rooms this path
is for; the textured path serves the others), with the gate open (``--clearance -0.2``: candidates up to
20 cm outside a room too, where some of these panoramas stand, in a closet's doorway); the gate's thresholds (margin, score)
are then chosen on the development seeds (1 and 4, as for the indoor gate) and applied unchanged to the
reported seeds (0, 2, 3). Reported per seed: best pose within 50 cm / 10 degrees and 1 m, ok answers, and
wrong fixes (ok beyond 1 m).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from meshloc.evaluation.folds import WRONG_FIX_M, fold_split, load_floor, textured_rooms
from meshloc.evaluation.indoor import CropProtocol, cut_crop, indoor_config_from_preset
from meshloc.indoor.scan import ScanConfig, ScanLocalizer, wall_scan
from meshloc.util.files import write_json_atomic

ROOT = Path(__file__).resolve().parents[1]
TOUR = ROOT.parent / "shared" / "data" / "zind" / "sample_tour" / "000"


DEV_SEEDS, REPORT_SEEDS = (1, 4), (0, 2, 3)
MARGINS = (0.1, 0.15, 0.2, 0.3, 0.4, 0.5)
SCORES = (0.3, 0.4, 0.5, 0.6, 0.7)


def seed_queries(tour: Path, seed: int, loc: ScanLocalizer, floor, images) -> list[dict]:
    # the 320 x 240 crops this benchmark was measured with (the scan reads the floor plan, not the texture)
    config = indoor_config_from_preset("indoor-320", folds=4, crops=4, fov_deg=90.0, seed=seed)
    protocol = CropProtocol(floor, images, config)  # draws the crops exactly as the eval does
    folds = fold_split([p.name for p in floor.panos], config.folds, config.seed)
    by_name = {p.name: p for p in floor.panos}
    per = []
    for k, fold_names in enumerate(folds):
        textured = textured_rooms(floor.panos, fold_names)
        untextured = [r.room_id for r in floor.rooms if r.room_id not in textured]
        for spec in protocol.queries(k, list(fold_names)):  # every fold's draws, in order
            p = by_name[spec.pano]
            if p.room_id in textured:
                continue
            crop = cut_crop(images[spec.pano], p, spec, config)
            t0 = time.perf_counter()
            res = loc.localize(crop.image, crop.camera, float(p.center[2]), crop.pitch_deg, crop.roll_deg,
                               rooms=untextured)
            te, re = crop.pose.error(res.best) if res.best is not None else (np.inf, np.inf)
            per.append({"name": crop.name, "room": crop.room_id, "fold": k, "t_m": float(te), "r_deg": float(re),
                        "found": res.best is not None, "score": res.score, "margin": res.margin,
                        "n_points": res.n_points, "reason": res.reason, "s": round(time.perf_counter() - t0, 3)})
            per[-1]["score_at_truth"] = loc.score(wall_scan(crop.image, crop.camera, crop.pitch_deg, crop.roll_deg,
                                                            loc.config), float(p.center[2]), crop.pose)
            print(f"seed {seed} {crop.name}: {te:.2f} m {re:.1f} deg score {res.score:.3f} "
                  f"(truth {per[-1]['score_at_truth']:.3f}) margin {res.margin}", flush=True)
    return per


def load_tour(tour: Path):
    """(floor, images) of a ZInD tour; exits with one line when it is not there (no shared data folder)."""
    if not tour.is_dir():
        sys.exit(f"{tour}: no ZInD tour here (the shared data folder is absent)")
    return load_floor(tour)


def counts(per: list[dict], margin: float, score: float) -> dict:
    ok = [q for q in per if q["found"] and q["score"] >= score and (q["margin"] is None or q["margin"] >= margin)]
    near = lambda q, m: q["t_m"] <= m and q["r_deg"] <= 10  # noqa: E731
    return {"n": len(per), "best_within_50cm_10deg": sum(near(q, 0.5) for q in per),
            "best_within_1m_10deg": sum(near(q, 1.0) for q in per), "ok": len(ok),
            "ok_within_50cm_10deg": sum(near(q, 0.5) for q in ok), "wrong": sum(q["t_m"] > WRONG_FIX_M for q in ok)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tour", type=Path, default=TOUR)
    ap.add_argument("--clearance", type=float, default=ScanConfig().wall_clearance_m,
                    help="ScanConfig.wall_clearance_m (negative: candidates outside the rooms too)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "indoor_scan_zind.json")
    args = ap.parse_args()
    load0, t_start = os.getloadavg()[0], time.perf_counter()
    floor, images = load_tour(args.tour)
    # gate open; --clearance -0.2: candidates up to 20 cm outside a room (four of the nine single-panorama
    # rooms' panoramas stand in the doorway, 0-13 cm outside the room's polygon)
    loc = ScanLocalizer(floor.rooms, replace(ScanConfig(), min_margin=0.0, min_score=0.0,
                                             wall_clearance_m=args.clearance))
    runs = {seed: seed_queries(args.tour, seed, loc, floor, images) for seed in DEV_SEEDS + REPORT_SEEDS}
    dev = [q for s in DEV_SEEDS for q in runs[s]]
    grid = [{"min_margin": m, "min_score": sc, **counts(dev, m, sc)} for m in MARGINS for sc in SCORES]
    safe = [g for g in grid if g["wrong"] == 0]
    # no wrong fix on the development seeds, then the most right answers, then the loosest thresholds
    chosen = max(safe, key=lambda g: (g["ok_within_50cm_10deg"], -g["min_margin"], -g["min_score"])) if safe else None
    report = {s: counts(runs[s], chosen["min_margin"], chosen["min_score"]) if chosen else None for s in REPORT_SEEDS}
    print("development seeds", DEV_SEEDS, "chosen", chosen)
    for s, r in report.items():
        print(f"seed {s}: {r}")
    doc = {"command": "python benchmarks/indoor_scan_zind.py" + ("" if args.clearance == ScanConfig().wall_clearance_m
                                                                 else f" --clearance {args.clearance:g} --out {args.out}"), "load_avg_start": round(load0, 2),
           "load_avg_end": round(os.getloadavg()[0], 2), "wall_s": round(time.perf_counter() - t_start, 1),
           "config": loc.config.__dict__, "dev_seeds": DEV_SEEDS, "report_seeds": REPORT_SEEDS,
           "dev_grid": grid, "chosen": chosen, "report": report,
           "s_per_query": round(float(np.mean([q["s"] for r in runs.values() for q in r])), 2),
           "queries": {str(s): r for s, r in runs.items()}}
    write_json_atomic(args.out, doc)


if __name__ == "__main__":
    main()

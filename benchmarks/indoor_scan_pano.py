"""The wall-scan layout path (meshloc.indoor.scan) on ZInD's real panoramas: a 360-degree scan.

    .venv/bin/python benchmarks/indoor_scan_pano.py   # -> benchmarks/results/indoor_scan_pano.json

Could the layout path serve the panoramas that ``meshloc indoor eval --queries panoramas`` cannot
localize from texture (the 9 of 32 in rooms without texture in their fold)? A panorama sees every wall,
so its scan should be less ambiguous than a 90-degree crop's. Each panorama is cut into the 6 faces of a
cube (480 px, 90 degrees; pitch +-89 for the top and bottom faces), each face's scan
(:func:`~meshloc.indoor.scan.wall_scan`) turned into the panorama's frame, and the union localized with the
floor plan alone, gravity and the camera height known, the gate open, in two ways:

- ``all_rooms``: every room of the floor searched;
- ``untextured_rooms``: only the rooms without texture in the panorama's fold (the eval's folds, seed 0), as a
  fallback for the textured path would search.

Reported: best pose within 50 cm / 10 degrees, for the panoramas in untextured rooms and for all; and, per
margin threshold, the ok answers and wrong fixes (ok beyond 1 m) if every panorama went through it (a
fallback sees the textured path's failures too, and must not fix them wrongly either).
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from meshloc.evaluation.folds import WRONG_FIX_M, fold_split, textured_rooms
from meshloc.evaluation.indoor import perspective_crop
from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.indoor.scan import ScanConfig, ScanLocalizer, WallScan, wall_scan
from meshloc.indoor.walls import rotate_yaw
from meshloc.util.files import write_json_atomic

from indoor_scan_zind import TOUR, load_tour  # benchmarks/ is on the path when run

ROOT = Path(__file__).resolve().parents[1]
FACES = [(float(y), 0.0) for y in range(0, 360, 90)] + [(0.0, 89.0), (0.0, -89.0)]  # (yaw, pitch) degrees
MARGINS = (0.1, 0.15, 0.2, 0.3, 0.4, 0.5)


def pano_scan(image: np.ndarray, width: int, config: ScanConfig) -> WallScan:
    """The union of the cube faces' scans, in the frame of the panorama turned to yaw 0."""
    pcam = Camera.equirectangular(image.shape[1], image.shape[0])
    cam = Camera.from_fov(width, width, 90.0)
    at0 = Pose.from_yaw_pitch(np.zeros(3), 0.0)
    parts = []
    for yaw, pitch in FACES:
        face = perspective_crop(image, pcam, at0, cam, Pose.from_yaw_pitch(np.zeros(3), yaw, pitch, 0.0))
        s = wall_scan(face, cam, pitch, 0.0, config)
        # the face's yaw-0 frame -> the panorama's: turned by the face's yaw, as the localizer turns a scan
        turn = lambda d: np.column_stack([rotate_yaw(d[:, :2], yaw), d[:, 2]])  # noqa: E731
        parts.append((turn(s.down), turn(s.up), (s.down_dir - np.radians(yaw)) % np.pi, (s.up_dir - np.radians(yaw)) % np.pi))
    return WallScan(*(np.concatenate([p[i] for p in parts]) for i in range(4)))


def counts(per: list[dict], key: str) -> dict:
    near = lambda q: q[key]["t_m"] <= 0.5 and q[key]["r_deg"] <= 10  # noqa: E731
    untex = [q for q in per if not q["textured"]]
    gate = {}
    for m in MARGINS:
        ok = [q for q in per if q[key]["found"] and q[key]["margin"] is not None and q[key]["margin"] >= m]
        gate[str(m)] = {"ok": len(ok), "ok_within_50cm_10deg": sum(near(q) for q in ok),
                        "wrong": sum(q[key]["t_m"] > WRONG_FIX_M for q in ok)}
    return {"n": len(per), "best_within_50cm_10deg": sum(near(q) for q in per), "n_untextured": len(untex),
            "untextured_best_within_50cm_10deg": sum(near(q) for q in untex), "gate_by_margin": gate}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tour", type=Path, default=TOUR)
    ap.add_argument("--width", type=int, default=480, help="cube face size (pixels)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "indoor_scan_pano.json")
    args = ap.parse_args()
    load0, t_start = os.getloadavg()[0], time.perf_counter()
    floor, images = load_tour(args.tour)
    # gate open, candidates up to 20 cm outside a room (panoramas in doorways), as benchmarks/indoor_scan_zind.py
    loc = ScanLocalizer(floor.rooms, replace(ScanConfig(), min_margin=0.0, min_score=0.0, wall_clearance_m=-0.2))
    folds = fold_split([p.name for p in floor.panos], 4, 0)  # the eval's folds (seed 0)
    per = []
    for i, p in enumerate(floor.panos):
        fold = next(f for f in folds if p.name in f)
        textured = textured_rooms(floor.panos, fold)
        untextured = [r.room_id for r in floor.rooms if r.room_id not in textured]
        t0 = time.perf_counter()
        scan = pano_scan(images[p.name], args.width, loc.config)
        rec = {"name": p.name, "room": p.room_id, "textured": p.room_id in textured, "n_points": len(scan.down) + len(scan.up),
               "score_at_truth": loc.score(scan, float(p.center[2]), p.pose)}
        for key, rooms in (("all_rooms", None), ("untextured_rooms", untextured)):
            res = loc.localize_scan(scan, float(p.center[2]), 0.0, 0.0, rooms=rooms)
            te, re = p.pose.error(res.best) if res.best is not None else (np.inf, np.inf)
            rec[key] = {"t_m": float(te), "r_deg": float(re), "found": res.best is not None, "score": res.score,
                        "margin": res.margin}
        rec["s"] = round(time.perf_counter() - t0, 2)
        per.append(rec)
        a, u = rec["all_rooms"], rec["untextured_rooms"]
        print(f"[{i + 1}/{len(floor.panos)}] {p.name} ({'textured' if rec['textured'] else 'untextured'}): all rooms "
              f"{a['t_m']:.2f} m {a['r_deg']:.1f} deg, untextured rooms {u['t_m']:.2f} m {u['r_deg']:.1f} deg "
              f"(score {u['score']:.2f}, truth {rec['score_at_truth']:.2f}, margin {u['margin']}), {rec['s']} s", flush=True)
    summary = {key: counts(per, key) for key in ("all_rooms", "untextured_rooms")}
    for key, s in summary.items():
        print(key, s, flush=True)
    doc = {"command": "python benchmarks/indoor_scan_pano.py", "load_avg_start": round(load0, 2),
           "load_avg_end": round(os.getloadavg()[0], 2), "wall_s": round(time.perf_counter() - t_start, 1),
           "faces": FACES, "width": args.width, "config": loc.config.__dict__, "summary": summary, "queries": per}
    write_json_atomic(args.out, doc)


if __name__ == "__main__":
    main()

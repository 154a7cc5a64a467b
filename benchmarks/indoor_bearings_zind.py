"""A diagnostic for the layout path: do long vertical lines' bearings single out a ZInD panorama's pose?

    .venv/bin/python benchmarks/indoor_bearings_zind.py   # -> benchmarks/results/indoor_bearings_zind.json

The wall scan (meshloc.indoor.scan) drops vertical segments. They are room corners, door and window jambs,
and furniture, and each gives a bearing from the camera. For every panorama in a room without texture
in its fold (the eval's folds, seed 0), this finds the long verticals (LSD on 4 level 90-degree faces,
the segment's plane through the camera within 2 degrees of vertical, spanning at least ``--min-span``
degrees of elevation). It then scores every pose on a 10 cm x 0.5 degree grid in the true room by the
fraction of the plan's verticals (room corners, door / window / opening ends) with an image vertical
within ``--tol`` degrees of their bearing, and compares the truth's score with the best pose more than
1 m or 20 degrees from it. Each panorama also records, at the truth, the offset of the nearest image
vertical from each plan vertical.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import cv2
import numpy as np

from meshloc.evaluation.folds import fold_split, textured_rooms
from meshloc.evaluation.indoor import perspective_crop
from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.util.files import write_json_atomic

from indoor_scan_zind import TOUR, load_tour  # benchmarks/ is on the path when run

ROOT = Path(__file__).resolve().parents[1]
BINS_PER_DEG = 2


def verticals(image: np.ndarray, width: int, min_span_deg: float) -> np.ndarray:
    """(K,) bearings (degrees clockwise from the panorama's yaw-0 column) of its long vertical segments."""
    pcam = Camera.equirectangular(image.shape[1], image.shape[0])
    cam = Camera.from_fov(width, width, 90.0)
    at0 = Pose.from_yaw_pitch(np.zeros(3), 0.0)
    lsd = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD)
    out = []
    for yaw in range(0, 360, 90):
        pose = Pose.from_yaw_pitch(np.zeros(3), float(yaw))
        face = perspective_crop(image, pcam, at0, cam, pose)
        segs = lsd.detect(cv2.cvtColor(face, cv2.COLOR_RGB2GRAY))[0]
        for x0, y0, x1, y1 in (segs.reshape(-1, 4) if segs is not None else []):
            e = cam.unproject(np.array([[x0, y0], [x1, y1]], np.float64) + 0.5) @ pose.R  # world rays
            e /= np.linalg.norm(e, axis=1, keepdims=True)
            n = np.cross(e[0], e[1])
            if abs(n[2]) > np.sin(np.radians(2.0)) * np.linalg.norm(n):
                continue  # not on a vertical plane through the camera
            if abs(np.degrees(np.arcsin(e[0, 2]) - np.arcsin(e[1, 2]))) < min_span_deg:
                continue
            m = e.mean(axis=0)
            out.append(np.degrees(np.arctan2(m[0], m[1])))  # x east, y north: clockwise from north
    return np.asarray(out, np.float64)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tour", type=Path, default=TOUR)
    ap.add_argument("--width", type=int, default=480, help="face size (pixels)")
    ap.add_argument("--min-span", type=float, default=20.0, help="degrees of elevation a vertical must span")
    ap.add_argument("--tol", type=float, default=1.0, help="bearing tolerance (degrees)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "indoor_bearings_zind.json")
    args = ap.parse_args()
    load0, t_start = os.getloadavg()[0], time.perf_counter()
    floor, images = load_tour(args.tour)
    folds = fold_split([p.name for p in floor.panos], 4, 0)
    B = 360 * BINS_PER_DEG
    yaws = np.arange(B) / BINS_PER_DEG
    per = []
    for p in floor.panos:
        fold = next(f for f in folds if p.name in f)
        if p.room_id in textured_rooms(floor.panos, fold):
            continue  # textured in its fold
        room = next(r for r in floor.rooms if r.room_id == p.room_id)
        v = verticals(images[p.name], args.width, args.min_span)
        # which bearing bins hold an image vertical within the tolerance
        hit = np.zeros(B, bool)
        k = int(round(args.tol * BINS_PER_DEG))
        for az in v:
            hit[(int(round(az * BINS_PER_DEG)) + np.arange(-k, k + 1)) % B] = True
        plan = np.concatenate([np.asarray(room.polygon, np.float64)] + [np.stack([o.p0, o.p1]) for o in room.objects])
        poly = np.asarray(room.polygon, np.float32).reshape(-1, 1, 2)
        lo, hi = plan.min(axis=0), plan.max(axis=0)
        grid = np.stack(np.meshgrid(np.arange(lo[0], hi[0], 0.1), np.arange(lo[1], hi[1], 0.1)), -1).reshape(-1, 2)
        grid = grid[[cv2.pointPolygonTest(poly, (float(x), float(y)), True) > 0.2 for x, y in grid]]
        d = plan[None] - grid[:, None]
        az = np.degrees(np.arctan2(d[..., 0], d[..., 1]))  # (P, K) world bearings
        # camera bearing = world bearing - yaw; score = share of the plan's verticals with an image vertical there
        idx = np.round((az[:, None, :] - yaws[None, :, None]) * BINS_PER_DEG).astype(np.int64) % B
        S = hit[idx].mean(axis=2)  # (P, Y)
        dt = p.center[:2] - plan
        truth_az = np.degrees(np.arctan2(-dt[:, 0], -dt[:, 1])) - p.yaw_deg
        truth = float(hit[np.round(truth_az * BINS_PER_DEG).astype(np.int64) % B].mean())
        far = (np.linalg.norm(grid - p.center[:2], axis=1)[:, None] > 1.0) | \
              (np.abs((yaws - p.yaw_deg + 180) % 360 - 180)[None, :] > 20)
        rival = float(S[far].max()) if far.any() else 0.0
        off = [float(((v - a + 180) % 360 - 180)[np.argmin(np.abs((v - a + 180) % 360 - 180))]) if len(v) else None
               for a in truth_az]
        per.append({"name": p.name, "room": p.room_id, "n_verticals": int(len(v)), "n_plan_verticals": int(len(plan)),
                    "coverage": float(hit.mean()), "truth": truth, "best_distinct_rival": rival,
                    "nearest_offset_deg": off})
        print(f"{p.name}: {len(v)} verticals (cover {hit.mean():.2f} of the bearings), {len(plan)} plan verticals; "
              f"truth {truth:.2f}, best distinct rival {rival:.2f}", flush=True)
    offs = np.abs([o for q in per for o in q["nearest_offset_deg"] if o is not None])
    summary = {"n": len(per), "truth_beats_rivals": sum(q["truth"] > q["best_distinct_rival"] for q in per),
               "truth_range": [min(q["truth"] for q in per), max(q["truth"] for q in per)],
               "rival_range": [min(q["best_distinct_rival"] for q in per), max(q["best_distinct_rival"] for q in per)],
               "nearest_offset_deg_quartiles": [float(x) for x in np.quantile(offs, [0.25, 0.5, 0.75])],
               "plan_verticals_with_none_within_10deg": int(np.sum(offs > 10)), "plan_verticals": int(len(offs))}
    print(summary, flush=True)
    write_json_atomic(args.out, {"command": "python benchmarks/indoor_bearings_zind.py", "load_avg_start": round(load0, 2),
                                 "load_avg_end": round(os.getloadavg()[0], 2), "wall_s": round(time.perf_counter() - t_start, 1),
                                 "min_span_deg": args.min_span, "tol_deg": args.tol, "width": args.width,
                                 "summary": summary, "panoramas": per})


if __name__ == "__main__":
    main()

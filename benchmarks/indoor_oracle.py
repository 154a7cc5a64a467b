"""The indoor verification's ceiling: PnP from the true pose, per textured crop, atlas against photos.

    .venv/bin/python benchmarks/indoor_oracle.py            # development seed 1, 2 crops
    .venv/bin/python benchmarks/indoor_oracle.py --seed 0 --crops 4 --out benchmarks/results/indoor_oracle_seed0.json

For every crop of the indoor preset's protocol whose room is textured in its fold, the verification's
PnP (XFeat + LighterGlue at 480 px, render -> match -> lift -> PnP, 2 rounds, the preset's settings) is
started where no retrieval could do better:

- ``true``: at the crop's true pose;
- ``near``: 35 cm from it (a random horizontal direction) and 15 degrees off in yaw, about the worst a
  database place on the 0.5 m grid with a good yaw gives,

each with the renders coloured by the fold's texture atlas and by the view-dependent photos
(``renderers.projective``, the 4 source panoramas nearest the render). A crop is *good* when the
PnP ends within 50 cm of the truth with at least the gate's minimum of inliers: what the rest of the
pipeline (retrieval, the gate's uniqueness tests) can at best turn into right answers. Writes JSON
(per crop and totals, load average at start and end) and prints a table.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from meshloc import features
from meshloc.evaluation import indoor as ev
from meshloc.evaluation.folds import load_floor, run_folds
from meshloc.evaluation.indoor import indoor_config_from_preset, projective_renderer
from meshloc.geometry.pose import Pose
from meshloc.indoor.verify import verify_image
from meshloc.localization.refine import RefineConfig, refine_pose
from meshloc.util.files import write_json_atomic

ROOT = Path(__file__).resolve().parents[1]
TOUR = ROOT.parent / "shared" / "data" / "zind" / "sample_tour" / "000"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--crops", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "indoor_oracle.json")
    args = ap.parse_args()
    cfg = indoor_config_from_preset(seed=args.seed, crops=args.crops, projective_sources=4)
    vcfg = cfg.localize.refine.verify
    floor_min = vcfg.gate.min_inliers
    floor, images = load_floor(TOUR)
    matcher = features.create(vcfg.matcher, max_size=640)
    pcfg = RefineConfig(iterations=vcfg.iterations, min_inliers=vcfg.pnp_min_inliers, solver=vcfg.solver)
    rows: list[dict] = []
    load0 = os.getloadavg()[0]
    t_start = time.perf_counter()

    class Worker:  # the fold's two renderers, no database (nothing here retrieves)
        def __init__(self, proto, fold):
            import renderers

            self.proto, self.fold, self.info = proto, fold, {}
            self.atlas = renderers.create(cfg.database.backend, fold.scene)
            self.photos = projective_renderer(self.atlas, fold, cfg)

        def localize(self, spec):
            p = self.proto.by_name[spec.pano]
            c = ev.cut_crop(self.proto.images[spec.pano], p, spec, cfg)
            if c.room_id not in self.fold.textured_rooms:
                return self.proto.failed(spec, self.fold, "untextured: not measured")
            img, cam = verify_image(c.image, c.camera, vcfg)
            feats = matcher.extract(img)
            rng = np.random.default_rng([args.seed, len(rows)])
            a = rng.uniform(0, 2 * np.pi)
            near = c.pose.center + 0.35 * np.array([np.cos(a), np.sin(a), 0.0])
            starts = {"true": c.pose, "near": Pose.from_yaw_pitch(near, c.pose.yaw_pitch_roll[0] + rng.choice([-15, 15]),
                                                                  c.pitch_deg, c.roll_deg)}
            g = c.pose.R @ np.array([0.0, 0.0, -1.0])
            row = {"name": c.name}
            for rname, ren in (("atlas", self.atlas), ("photos", self.photos)):
                for sname, start in starts.items():
                    t0 = time.perf_counter()
                    r = refine_pose(img, cam, start, ren, matcher, pcfg, query_features=feats, gravity=g)
                    err = None if r.pose is None else float(np.linalg.norm(r.pose.center - c.pose.center))
                    row[f"{rname}/{sname}"] = {"inliers": r.n_inliers if r.pose is not None else 0, "err_m": err,
                                               "reason": r.reason, "s": round(time.perf_counter() - t0, 3)}
            rows.append(row)
            return self.proto.failed(spec, self.fold, "oracle: measured")

        def close(self):
            self.atlas.close()

    proto = ev.CropProtocol(floor, images, cfg)
    proto.prepare = lambda fold: Worker(proto, fold)
    run_folds(floor, images, cfg, proto)
    keys = [k for k in rows[0] if k != "name"]
    totals = {}
    for k in keys:
        v = [r[k] for r in rows]
        ok = [x for x in v if x["err_m"] is not None and x["inliers"] >= floor_min]
        totals[k] = {"good": sum(x["err_m"] < 0.5 for x in ok), "good_10cm": sum(x["err_m"] < 0.1 for x in ok),
                     "wrong_above_gate": sum(x["err_m"] > 1.0 for x in ok),
                     "median_inliers": float(np.median([x["inliers"] for x in v])),
                     "mean_s": round(float(np.mean([x["s"] for x in v])), 3)}
    doc = {"seed": args.seed, "crops": args.crops, "textured_crops": len(rows), "min_inliers": floor_min,
           "totals": totals, "rows": rows, "wall_s": round(time.perf_counter() - t_start, 1),
           "load_avg_start": load0, "load_avg_end": os.getloadavg()[0]}
    write_json_atomic(args.out, doc)
    print(f"seed {args.seed}, {len(rows)} textured crops; good = within 50 cm with >= {floor_min} inliers")
    print("| renders / start | good | within 10 cm | median inliers | s per PnP |")
    print("|---|---:|---:|---:|---:|")
    for k, t in totals.items():
        print(f"| {k} | {t['good']} | {t['good_10cm']} | {t['median_inliers']:.0f} | {t['mean_s']:.2f} |")


if __name__ == "__main__":
    main()

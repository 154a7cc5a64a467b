"""Retrieval variants on the ZInD sample tour: which ring channels cross the real-to-rendered gap.

    python benchmarks/indoor_variants.py --folds 0 --seed 1     # one fold, crops of seed 1

Per fold it textures the mesh from the other folds, renders the grid database once with
*every* channel group (colour, edges, labels, XFeat with 32 principal components) and
caches it under ``--cache``; a variant is a choice of groups, weights and XFeat dimensions,
applied by slicing those raw rings, so it costs one correlation per query. For each variant
it prints the share of crops whose top-1 / top-16 hypotheses hold one within 50 cm / 10 deg
and the median seconds of describe + correlate, and writes benchmarks/results/indoor_variants.json.
"""

from __future__ import annotations

import argparse
import os
import pickle
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from meshloc.evaluation.folds import fold_split, load_floor, texture_scene, textured_rooms  # noqa: E402
from meshloc.evaluation.indoor import indoor_config_from_preset, make_crops  # noqa: E402
from meshloc.indoor.database import DatabaseConfig, PanoDatabase, build_database, camera_height_from_poses  # noqa: E402
from meshloc.indoor.rerank import hypotheses_from_peaks  # noqa: E402
from meshloc.indoor.rings import RingIndex, RingSpec, RingStats, find_peaks, query_ring, smooth_circular  # noqa: E402
from meshloc.util.files import write_json_atomic  # noqa: E402

ZIND = ROOT.parent / "shared" / "data" / "zind" / "sample_tour" / "000"
OUT = ROOT / "benchmarks" / "results" / "indoor_variants.json"
FULL = RingSpec(xfeat_weight=1.0, xfeat_dim=32)  # xfeat_width from --xfeat-width

# name -> (group weights, xfeat dims kept, correlation)
VARIANTS = {
    "stats (colour 1, edges 0.3)": ({"colour": 1.0, "edges": 0.3}, 0, "ncc"),
    "stats, query-ncc": ({"colour": 1.0, "edges": 0.3}, 0, "query-ncc"),
    "stats, cosine": ({"colour": 1.0, "edges": 0.3}, 0, "cosine"),
    "colour only": ({"colour": 1.0}, 0, "ncc"),
    "edges only": ({"edges": 1.0}, 0, "ncc"),
    "xfeat16": ({"xfeat": 1.0}, 16, "ncc"),
    "xfeat32": ({"xfeat": 1.0}, 32, "ncc"),
    "xfeat32, query-ncc": ({"xfeat": 1.0}, 32, "query-ncc"),
    "xfeat8": ({"xfeat": 1.0}, 8, "ncc"),
    "xfeat16 + colour 0.5": ({"xfeat": 1.0, "colour": 0.5}, 16, "ncc"),
    "xfeat16 + stats 0.3": ({"xfeat": 1.0, "colour": 0.3, "edges": 0.1}, 16, "ncc"),
    "xfeat32 + colour 0.3": ({"xfeat": 1.0, "colour": 0.3}, 32, "ncc"),
    "xfeat32 + colour 0.3, query-ncc": ({"xfeat": 1.0, "colour": 0.3}, 32, "query-ncc"),
}


def channel_selection(spec: RingSpec, weights: dict[str, float], xdim: int) -> tuple[np.ndarray, np.ndarray]:
    """(columns of the raw ring to keep, per kept column weight)."""
    groups = spec.channel_groups
    C = len(groups)
    keep, w = [], []
    xi = 0
    for c, g in enumerate(groups):
        if g == "xfeat":
            ok = xi < xdim
            xi += 1
        else:
            ok = True
        if ok and weights.get(g, 0.0) > 0:
            keep.append(c)
            w.append(weights[g])
    cols = np.array([b * C + c for b in range(spec.bands) for c in keep])
    return cols, np.tile(np.array(w), spec.bands)


def fit_stats(rings: np.ndarray, bands: int, w: np.ndarray) -> RingStats:
    P, W, D = rings.shape
    C = D // bands
    mean = rings.reshape(-1, D).mean(axis=0)
    per_ch = rings.reshape(-1, bands, C)
    std = np.sqrt(((per_ch - mean.reshape(bands, C)) ** 2).mean(axis=(0, 1)))
    scale = np.tile(1.0 / np.maximum(std, 0.02), bands) * w
    return RingStats(mean.astype(np.float32), scale.astype(np.float32))


def fold_data(k: int, seed: int, cache: Path, floor, images, spec: RingSpec | None):
    """(textured scene, database with every channel or None when ``spec`` is None, fold names, textured rooms)."""
    cache.mkdir(parents=True, exist_ok=True)
    names = [p.name for p in floor.panos]
    folds = fold_split(names, 4, seed)
    f_db = cache / f"db_s{seed}_f{k}_x{spec.xfeat_width if spec else 0}"
    f_scene = cache / f"scene_s{seed}_f{k}.pkl"
    if f_scene.is_file():
        scene = pickle.loads(f_scene.read_bytes())
    else:
        config = indoor_config_from_preset("indoor-320")  # the texture these variants were measured on
        scene, _, _ = texture_scene(floor.scene, floor.panos, images, set(folds[k]), config)
        f_scene.write_bytes(pickle.dumps(scene))
    if spec is None:
        db = None
    elif (f_db / "manifest.json").is_file():
        db = PanoDatabase.load(f_db)
    else:
        height = camera_height_from_poses([p.pose for p in floor.panos])
        t0 = time.perf_counter()
        db = build_database(scene, floor.rooms, DatabaseConfig(height=height, ring=spec))
        print(f"fold {k}: database {len(db)} in {time.perf_counter() - t0:.0f} s {db.manifest['timings_s']}")
        db.save(f_db)
    textured = textured_rooms(floor.panos, folds[k])
    return scene, db, folds[k], textured


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folds", default="0")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--crops", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/indoor_dev"))
    ap.add_argument("--variants", default=None, help="names separated by semicolons (default: all)")
    ap.add_argument("--xfeat-width", type=int, default=1024)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    full = replace(FULL, xfeat_width=args.xfeat_width)
    load0 = os.getloadavg()
    floor, images = load_floor(ZIND)
    by_name = {p.name: p for p in floor.panos}
    names = list(VARIANTS) if args.variants is None else args.variants.split(";")
    stats = {n: {"top1": [], "top16": [], "t": [], "textured": []} for n in names}
    for k in (int(x) for x in args.folds.split(",")):
        scene, db, fold, textured = fold_data(k, args.seed, args.cache, floor, images, full)
        rng = np.random.default_rng(1000 * args.seed + k)
        crop_cfg = indoor_config_from_preset("indoor-320", crops=args.crops)  # their 320 x 240 crops
        crops = [c for n in fold for c in make_crops(images[n], by_name[n], crop_cfg, rng)]
        for name in names:
            weights, xdim, mode = VARIANTS[name]
            cols, w = channel_selection(full, weights, xdim)
            raw = db.rings[:, :, cols]
            st = fit_stats(raw, FULL.bands, w)
            index = RingIndex(smooth_circular(st.apply(raw), FULL.smooth_columns, axis=1), centered=mode)
            for c in crops:
                t0 = time.perf_counter()
                ring = query_ring(full, c.image, c.camera, c.pitch_deg, c.roll_deg,
                                  dense=db.dense if xdim else None)
                v, m = ring.values[:, cols], ring.mask[:, cols]
                sc = index.correlate(st.apply(v, m), m)
                peaks = find_peaks(sc, 2, int(round(30 / FULL.degrees_per_column)))
                hyps = hypotheses_from_peaks(peaks, db.positions, db.room_ids, FULL.columns, 16)
                stats[name]["t"].append(time.perf_counter() - t0)
                ok = [c.pose.error(h.pose(c.pitch_deg, c.roll_deg)) for h in hyps]
                hit = [dt <= 0.5 and dr <= 10 for dt, dr in ok]
                stats[name]["top1"].append(bool(hit[0]))
                stats[name]["top16"].append(any(hit))
                stats[name]["textured"].append(c.room_id in textured)
            s = stats[name]
            print(f"fold {k} {name}: top1 {np.mean(s['top1']):.3f} top16 {np.mean(s['top16']):.3f}", flush=True)
    load1 = os.getloadavg()
    rows = []
    print(f"\nload {load0[0]:.2f} -> {load1[0]:.2f}; seed {args.seed}, folds {args.folds}, {args.crops} crops/pano")
    print("| variant | n | top-1 all | top-16 all | top-1 textured | top-16 textured | top-1 untextured | ms |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for name in names:
        s = stats[name]
        tx = np.array(s["textured"])
        t1, t16 = np.array(s["top1"]), np.array(s["top16"])
        row = {"variant": name, "n": int(len(t1)), "top1": float(t1.mean()), "top16": float(t16.mean()),
               "top1_textured": float(t1[tx].mean()) if tx.any() else None,
               "top16_textured": float(t16[tx].mean()) if tx.any() else None,
               "top1_untextured": float(t1[~tx].mean()) if (~tx).any() else None,
               "ms": round(1000 * float(np.median(s["t"])), 1)}
        rows.append(row)
        f = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
        print(f"| {name} | {row['n']} | {f(row['top1'])} | {f(row['top16'])} | {f(row['top1_textured'])} | "
              f"{f(row['top16_textured'])} | {f(row['top1_untextured'])} | {row['ms']} |")
    write_json_atomic(args.out, {"xfeat_width": args.xfeat_width, "seed": args.seed, "folds": args.folds, "crops": args.crops,
                                 "load": [round(load0[0], 2), round(load1[0], 2)], "rows": rows})


if __name__ == "__main__":
    main()

"""How many bits a stored descriptor component needs: query <-> map-view matching and the PnP it
feeds, with the map view's XFeat descriptors as extracted (float) and as the feature store keeps
them (int8 with a float16 scale per row, then packed to 7, 6, 5 or 4 bits).

    python benchmarks/store_bits.py                    # seeds 0 and 1, 12 queries each
    python benchmarks/store_bits.py --seeds 0 --queries 4

For every query of a generated city (``meshloc synth city``: the query scene rendered through
the camera pipeline, so the real-vs-rendered gap is there), the *map* mesh is rendered 2 m and
10 degrees away from the true pose, as a retrieved map view would be. XFeat (1000 px, 1024
keypoints, one torch thread) is extracted from both; the view's keypoints are lifted through
its depth with the refinement's rules; then, for each descriptor form, the query is matched to
the view with LighterGlue (what LFr confirms and refinement solves from) and with mutual
nearest neighbours (the cheap ranking match), and PnP + MAGSAC++ solves the query pose from the
LighterGlue matches. Per form: matches and inliers relative to float (median over queries), the
share of float's LighterGlue pairs it reproduces, the median pose error, and bytes per stored
keypoint (keypoints 4 + descriptors + scale 2 + depth 2).

Writes benchmarks/results/store_bits.json (load average at start and end) and prints a table.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from meshloc.util.files import write_json_atomic  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "store_bits.json"
FORMS = ("float", 8, 7, 6, 5, 4)


def load() -> float:
    return round(os.getloadavg()[0], 2)


def stored_form(desc: np.ndarray, form) -> np.ndarray:
    """The descriptors as a store of ``form`` bits gives them back (float: as they are)."""
    from meshloc.mapping.feature_store import dequantize_descriptors, dequantize_packed, pack_codes, \
        quantize_descriptors

    if form == "float":
        return desc
    codes, scales = quantize_descriptors(desc)
    if form == 8:
        return dequantize_descriptors(codes, scales)
    return dequantize_packed(pack_codes(codes, form), scales, form, desc.shape[1])


def bytes_per_keypoint(form, dim: int = 64) -> float:
    return 4 + 2 + 2 + (4 * dim if form == "float" else -(-dim * form // 8))


def one_query(plan, qr, map_renderer, matcher, rng) -> dict:
    from meshloc.geometry.lifting import lift_keypoints
    from meshloc.geometry.pnp import solve_pnp
    from meshloc.geometry.pose import Pose

    img = qr.render(plan, rng)
    c = plan.pose.center
    a = np.radians(10.0)  # the view turned 10 degrees about the vertical and moved 2 m
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    view_pose = Pose.from_center(plan.pose.R @ Rz.T, c + [1.4, 1.4, 0.0])
    res = map_renderer.render(plan.camera, view_pose)
    fq, fv = matcher.extract(img), matcher.extract(res.rgb)
    lifted = lift_keypoints(fv.keypoints, res.depth, plan.camera, view_pose)
    desc = fv.descriptors_numpy()
    out, ref_pairs = {}, None
    for form in FORMS:
        d = stored_form(desc.astype(np.float32), form)
        fs = matcher.stored_features(fv.keypoints, d, fv.image_size, fv.extra["net_size"], fv.extra["scale"])
        m = matcher.match_features(fq, fs)
        cheap = matcher.match_cheap(fq, fs)
        pairs = set(zip(m.idx0.tolist(), m.idx1.tolist()))
        ref_pairs = pairs if form == "float" else ref_pairs
        X = lifted.points3d[m.idx1]
        ok = np.isfinite(X).all(1)
        row = {"matches": len(m), "cheap": len(cheap), "same_pairs": len(pairs & ref_pairs) / max(1, len(ref_pairs))}
        if ok.sum() >= 6:
            p = solve_pnp(m.kpts0[ok], X[ok], plan.camera, threshold_px=4.0 * plan.camera.width / 1000)
            if p.pose is not None:
                row["inliers"] = int(p.n_inliers)
                row["err_m"] = float(np.linalg.norm(p.pose.center - c))
        out[str(form)] = row
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--queries", type=int, default=12)
    ap.add_argument("--out", default=str(OUT))
    a = ap.parse_args()
    import torch

    import renderers
    from meshloc import features
    from meshloc.synth import CityParams, build_city
    from meshloc.synth.queries import QueryRenderer, plan_queries

    torch.set_num_threads(1)
    start, t0 = list(os.getloadavg()), time.perf_counter()
    matcher = features.create("xfeat-lighterglue", max_size=1000, max_keypoints=1024)
    rows = []
    for seed in a.seeds:
        city = build_city(CityParams(seed=seed, size=1, n_queries=a.queries))
        qr = QueryRenderer(city)
        map_renderer = renderers.create("embree", city.map_scene)
        rng = np.random.default_rng(seed)
        plans = plan_queries(city, qr, rng)[: a.queries]
        for k, plan in enumerate(plans):
            r = one_query(plan, qr, map_renderer, matcher, rng)
            rows.append({"seed": seed, "query": plan.name, **r})
            print(f"seed {seed} query {k + 1}/{len(plans)}: float {r['float']['matches']} matches, "
                  f"6-bit {r['6']['matches']}", flush=True)
    summary = {}
    for form in FORMS:
        f = str(form)
        rel = [r[f]["matches"] / r["float"]["matches"] for r in rows if r["float"]["matches"]]
        relc = [r[f]["cheap"] / r["float"]["cheap"] for r in rows if r["float"]["cheap"]]
        reli = [r[f]["inliers"] / r["float"]["inliers"] for r in rows if r["float"].get("inliers") and r[f].get("inliers")]
        err = [r[f]["err_m"] for r in rows if "err_m" in r[f]]
        summary[f] = {"bytes_per_keypoint": bytes_per_keypoint(form), "matches_rel_median": float(np.median(rel)),
                      "matches_rel_min": float(np.min(rel)), "cheap_rel_median": float(np.median(relc)),
                      "inliers_rel_median": float(np.median(reli)) if reli else None,
                      "same_pairs_median": float(np.median([r[f]["same_pairs"] for r in rows])),
                      "pose_err_median_m": float(np.median(err)) if err else None,
                      "solved": len(err), "queries": len(rows)}
    doc = {"command": "python benchmarks/store_bits.py " + " ".join(sys.argv[1:]), "seeds": a.seeds,
           "load_avg_start": start, "load_avg_end": list(os.getloadavg()),
           "wall_s": round(time.perf_counter() - t0, 1), "summary": summary, "rows": rows}
    write_json_atomic(Path(a.out), doc)
    print(f"\nstore bits ({len(rows)} queries, seeds {a.seeds}; load {start[0]:.2f} -> {doc['load_avg_end'][0]:.2f})\n")
    print("| descriptors | bytes/kp | LighterGlue matches vs float (median, min) | same pairs | MNN vs float "
          "| inliers vs float | pose err median m | solved |")
    print("|---|--:|---|--:|--:|--:|--:|--:|")
    for f, s in summary.items():
        name = "float32" if f == "float" else f"{f} bit"
        inl = "-" if s["inliers_rel_median"] is None else f"{s['inliers_rel_median']:.3f}"
        err = "-" if s["pose_err_median_m"] is None else f"{s['pose_err_median_m']:.3f}"
        print(f"| {name} | {s['bytes_per_keypoint']:.0f} | {s['matches_rel_median']:.3f}, {s['matches_rel_min']:.3f} | "
              f"{s['same_pairs_median']:.3f} | {s['cheap_rel_median']:.3f} | {inl} | {err} | {s['solved']}/{s['queries']} |")


if __name__ == "__main__":
    main()

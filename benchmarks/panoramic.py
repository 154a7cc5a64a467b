"""Time the panoramic pipeline per stage and matcher on the generated forward/backward street.

    .venv/bin/python benchmarks/panoramic.py [--quick] [--widths 512,1024] [--queries 18]
        [--matchers orb,sift,xfeat] [--budget 128] [--threads 1]

The database is driven north on one lane (a panorama every 3 m), the queries south on the
other lane (180 degrees off, 2 m aside, appearance change; :mod:`meshloc.synth.street`).
Per query: ``describe`` (whole-panorama strip -> gem-xfeat vector), ``coarse`` (top-20
search), then per matcher variant ``fine_query`` (face split + features of the query),
``fine_per_candidate`` (features of one candidate's faces + face matching + F-matrix
MAGSAC++ for all face shifts), ``fine`` (the top-10 re-rank in all) and ``pose`` (lifting +
generalized PnP + gate). Variants: every matcher with ``yaw_mode="shifts"``; SIFT also with
``yaw_mode="correlate"`` and with a keypoint budget (the cheap variant). Reports Recall@N
(tolerance 2.5 m: only the nearest database panorama counts) for coarse and coarse+fine,
and the pose outcome. Candidate features are not cached across queries here (each query
pays for its candidates' features, as a fresh query would).

Writes benchmarks/results/panoramic.json atomically, and the Markdown table to
benchmarks/results/panoramic.md, and prints the table. Times are medians over queries.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from meshloc.util.files import write_json_atomic, write_text_atomic  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "panoramic.json"
TOLERANCE_M = 2.5
TOP_K, RETRIEVE = 10, 20


def _median(xs) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(statistics.median(xs)) if xs else None


def run(args, width: int) -> dict:
    import renderers
    from meshloc.geometry.camera import Camera
    from meshloc.localization.refine import RefineConfig
    from meshloc.panoramic import (FaceReranker, FineConfig, PanoramaDatabase, compare, estimate_pose, merge_rankings,
                                   positives_by_distance)
    from meshloc.retrieval.strip import StripSpec, create_panorama_descriptor
    from meshloc.panoramic.recall import recall_json
    from meshloc.synth.street import StreetParams, build_street, render_query

    street = build_street(StreetParams(seed=args.seed, n_queries=args.queries))
    cam = Camera.equirectangular(width)
    describer = create_panorama_descriptor("gem-xfeat", StripSpec(width=512, seam="wrap"))
    t0 = time.perf_counter()
    with renderers.create("embree", street.map_scene) as r:
        db = PanoramaDatabase.render(r, cam, street.db_poses, describer)
    t_db = time.perf_counter() - t0
    with renderers.create("embree", street.query_scene, lighting="lit") as rq:
        queries = [render_query(rq, cam, p, seed=i) for i, p in enumerate(street.query_poses)]
    pos = positives_by_distance([p.center for p in street.query_poses], db.positions, TOLERANCE_M)

    # coarse stage once per query (shared by all fine variants)
    coarse, t_desc, t_coarse = [], [], []
    for im in queries:
        t0 = time.perf_counter()
        q = describer.describe([im], cam)[0]
        t1 = time.perf_counter()
        coarse.append(db.index.search(q, RETRIEVE))
        t_desc.append(t1 - t0)
        t_coarse.append(time.perf_counter() - t1)

    # the seam handling of the coarse descriptor alone (describe time, Recall@N)
    seams = []
    for seam in ("none", "wrap", "roll"):
        d = describer if seam == "wrap" else create_panorama_descriptor("gem-xfeat", StripSpec(width=512, seam=seam))
        dbv = db.descriptors if seam == "wrap" else d.describe([db.image(i) for i in range(len(db))], cam)
        ranks, ts = [], []
        for im in queries:
            t0 = time.perf_counter()
            q = d.describe([im], cam)[0]
            ts.append(time.perf_counter() - t0)
            ranks.append(np.argsort(-(dbv @ q), kind="stable")[:RETRIEVE])
        from meshloc.panoramic import recall_at_n
        seams.append({"seam": seam, "describe_s": _median(ts),
                      "recall_at_n": recall_at_n(ranks, pos, tolerance=TOLERANCE_M).to_json()["recall_at_n"]})

    variants = [(m, FineConfig()) for m in args.matchers]
    if "sift" in args.matchers:
        variants += [("sift", FineConfig(yaw_mode="correlate")), ("sift", FineConfig(keypoint_budget=args.budget))]
    gate = RefineConfig()
    rows = []
    for name, cfg in variants:
        rr = FaceReranker(name, replace(cfg, feature_cache=0))
        rr.prepare_panorama(queries[0], cam)  # load the model before timing
        if cfg.yaw_mode == "correlate":
            rr.precompute_rings(db)  # database side, once (as the map would store them)
        t_q, t_cand, t_fine, t_pose, fine_rank, errs, n_ok, inl = [], [], [], [], [], [], 0, []
        for im, c, gt in zip(queries, coarse, street.query_poses):
            t0 = time.perf_counter()
            views = rr.prepare_panorama(im, cam)
            t1 = time.perf_counter()
            ranked = rr.rerank(views, c, db, TOP_K)
            t2 = time.perf_counter()
            best = ranked.best
            pose = estimate_pose(views, best, db.poses[best.db_id], db.depth(best.db_id), cam, gate)
            t3 = time.perf_counter()
            t_q.append(t1 - t0)
            t_cand.append(statistics.mean(x.time_s for x in ranked.candidates))
            t_fine.append(t2 - t0)
            t_pose.append(t3 - t2)
            fine_rank.append(merge_rankings(c.ids, ranked.ids))
            inl.append(best.n_inliers)
            if pose.pose is not None:
                n_ok += 1
                errs.append(pose.pose.error(gt))
        rep = compare([c.ids for c in coarse], fine_rank, pos, tolerance=TOLERANCE_M)
        label = name + ("" if cfg.yaw_mode == "shifts" else f" ({cfg.yaw_mode})") + (
            f" (budget {cfg.keypoint_budget})" if cfg.keypoint_budget else "")
        rows.append({
            "variant": label, "matcher": name, "yaw_mode": cfg.yaw_mode, "keypoint_budget": cfg.keypoint_budget,
            "time_s": {"describe": _median(t_desc), "coarse": _median(t_coarse), "fine_query": _median(t_q),
                       "fine_per_candidate": _median(t_cand), "fine": _median(t_fine), "pose": _median(t_pose)},
            "recall": recall_json(rep),
            "pose": {"ok": n_ok, "of": len(queries), "median_t_m": _median([e[0] for e in errs]),
                     "median_r_deg": _median([e[1] for e in errs]),
                     "within_0.5m_2deg": sum(1 for t, r in errs if t <= 0.5 and r <= 2.0)},
            "median_top1_inliers": _median(inl),
        })
        print(f"  {label}: done", file=sys.stderr)
    return {
        "setup": {"width": width, "n_db": len(db), "n_queries": len(queries), "top_k": TOP_K,
                  "retrieve": RETRIEVE, "tolerance_m": TOLERANCE_M, "descriptor": describer.inner.name,
                  "strip": describer.spec.to_json(), "faces": "4 x 90 deg", "db_render_and_describe_s": round(t_db, 2),
                  "seed": args.seed},
        "results": rows,
        "coarse_seams": seams,
    }


def markdown(report: dict) -> str:
    return "\n".join(markdown_run(r) for r in report["runs"])


def markdown_run(report: dict) -> str:
    s = report["setup"]
    lines = [f"Panoramic pipeline, {s['n_queries']} queries against {s['n_db']} panoramas ({s['width']} px wide), "
             f"top-{s['top_k']} re-ranked; times are per query medians in ms (fine per candidate: one candidate).",
             "",
             "| variant | describe | coarse | fine query | fine / cand. | fine total | pose | R@1 coarse | R@1 +fine "
             "| R@5 coarse | R@5 +fine | pose ok | within 0.5 m/2° |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in report["results"]:
        t = {k: (f"{v * 1000:.1f}" if v is not None else "-") for k, v in r["time_s"].items()}
        rc, rf = r["recall"]["coarse"], r["recall"]["coarse+fine"]
        p = r["pose"]
        lines.append(f"| {r['variant']} | {t['describe']} | {t['coarse']} | {t['fine_query']} | "
                     f"{t['fine_per_candidate']} | {t['fine']} | {t['pose']} | {rc['1']:.3f} | {rf['1']:.3f} | "
                     f"{rc['5']:.3f} | {rf['5']:.3f} | {p['ok']}/{p['of']} | {p['within_0.5m_2deg']} |")
    lines += ["", "Coarse stage alone, by seam handling (gem-xfeat on a 512 px strip, -30..45 deg):", "",
              "| seam | describe ms | R@1 | R@5 | R@10 | R@20 |", "|---|---:|---:|---:|---:|---:|"]
    for r in report.get("coarse_seams", []):
        rc = r["recall_at_n"]
        lines.append(f"| {r['seam']} | {r['describe_s'] * 1000:.1f} | {rc['1']:.3f} | {rc['5']:.3f} | {rc['10']:.3f} "
                     f"| {rc['20']:.3f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="6 queries, orb and sift only")
    ap.add_argument("--widths", default="512,1024", help="panorama widths to run (database and queries)")
    ap.add_argument("--queries", type=int, default=18)
    ap.add_argument("--matchers", default="orb,sift,xfeat")
    ap.add_argument("--budget", type=int, default=128)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: no contention on a shared machine)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    args.matchers = args.matchers.split(",")
    widths = [int(w) for w in args.widths.split(",")]
    if args.quick:
        args.queries, args.matchers, widths = 6, [m for m in args.matchers if m in ("orb", "sift")], widths[:1]
    import torch

    torch.set_num_threads(args.threads)
    report = {"benchmark": "panoramic", "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
              "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch_threads": args.threads,
                          "load_avg_1min_at_start": os.getloadavg()[0]},
              "runs": [run(args, w) for w in widths]}
    report["machine"]["load_avg_1min_at_end"] = os.getloadavg()[0]
    md = markdown(report)
    write_json_atomic(args.out, report)
    write_text_atomic(args.out.with_suffix(".md"), md)
    print(md)


if __name__ == "__main__":
    main()

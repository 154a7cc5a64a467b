"""Which check, independent of the PnP inliers, separates right from wrong panoramic poses (ZInD).

    python benchmarks/panoramic_verify.py --seed 1     # development: the thresholds are chosen here

The indoor fold protocol with panorama queries (meshloc.evaluation.panoramas, its default
settings: 4 folds, mesh textured from the other folds, 1024 px database panoramas on a 1 m
grid, XFeat face re-rank), but with another fold split (``--seed``; the reported
``meshloc indoor eval`` run uses seed 0: the same 32 panoramas, there is one tour, but other
folds, so other textures and databases' holes), and for every query the PnP pose is solved
from each of the first ``--candidates`` fine candidates at distinct places (> 1 m apart), not
only the top one, with a permissive gate (``--min-inliers``), so that there are wrong poses
to refuse. Every solved pose is compared with a render at it (meshloc.panoramic.verify:
masked ring NCC over every yaw shift). A pose is *right* within 0.5 m and 5 deg of the
truth, *wrong* beyond 1 m.

The choice: over a grid of (max_yaw_deg, min_score, min_margin), the rule that keeps no wrong
pose (of any candidate rank) with at least the inlier gate's ``min_inliers`` minus ``--near``
inliers (more wrong poses than the gate lets through: a margin for folds not seen here) and,
of those, keeps the most right top-1 poses that pass the pipeline's inlier gate (the recall it
costs); ties go to the stricter thresholds. The picks refusing only the gated wrong poses and
every wrong pose are recorded too, and how many poses the pick keeps at lower inlier gates.
``--rescore`` chooses again from the recorded rows without measuring.

Writes benchmarks/results/panoramic_verify_seed<S>.json (settings, load average at start and
end, one row per solved pose, the grid and the pick) and prints the rows and the summary.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from meshloc.evaluation.folds import Fold, fold_split, load_floor, texture_scene  # noqa: E402
from meshloc.evaluation.indoor import indoor_config_from_preset  # noqa: E402
from meshloc.evaluation.panoramas import PanoramaEvalConfig, PanoramaFold, PanoramaProtocol  # noqa: E402
from meshloc.localization.refine import RefineConfig  # noqa: E402
from meshloc.panoramic.pose import estimate_pose  # noqa: E402
from meshloc.panoramic.verify import RenderChecker  # noqa: E402
from meshloc.util.files import write_json_atomic  # noqa: E402
from meshloc.util.torch_helpers import torch_threads  # noqa: E402

ZIND = ROOT.parent / "shared" / "data" / "zind" / "sample_tour" / "000"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=1, help="fold split seed (the reported eval uses 0)")
    ap.add_argument("--folds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--candidates", type=int, default=3, help="distinct fine candidates solved per query")
    ap.add_argument("--min-inliers", type=int, default=8, help="the permissive gate's PnP inliers")
    ap.add_argument("--near", type=int, default=10,
                    help="the pick refuses every wrong pose with at least the gate's min_inliers minus this many")
    ap.add_argument("--rescore", action="store_true", help="no measuring: choose again from the rows in --out")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    out = args.out or ROOT / "benchmarks" / "results" / f"panoramic_verify_seed{args.seed}.json"
    if args.rescore:
        return analyse(json.loads(out.read_text()), out, args.near)

    # the texture this benchmark was measured with (4 cm texels from 1024 px panoramas)
    config, pcfg = indoor_config_from_preset("indoor-320", folds=4, seed=args.seed), PanoramaEvalConfig()
    loose = RefineConfig(min_inliers=args.min_inliers, max_reproj_px=4.0)
    floor, images = load_floor(ZIND)
    names = [p.name for p in floor.panos]
    folds = fold_split(names, config.folds, config.seed)
    rows = []
    load0 = os.getloadavg()
    t_start = time.perf_counter()
    with torch_threads(pcfg.torch_threads):
        proto = PanoramaProtocol(floor, images, config, pcfg)
        for k in args.folds:
            fold_names = folds[k]
            others = [p for p in floor.panos if p.name not in fold_names]
            scene, _, _ = texture_scene(floor.scene, floor.panos, images, set(fold_names), config)
            pf = PanoramaFold(proto, Fold(k, list(fold_names), scene, {p.room_id for p in others}))
            checker = RenderChecker(pf.renderer, scene.normals, pcfg.check)  # the default thresholds: all recorded
            loc, db, cam = pf.loc, pf.loc.database, proto.camera
            for pano in proto.queries(k, list(fold_names)):
                img = cv2.resize(images[pano.name], (cam.width, cam.height), interpolation=cv2.INTER_AREA)
                q = loc.describer.describe([img], cam)[0]
                coarse = db.index.search(q, pcfg.retrieve)
                views = loc.reranker.prepare_panorama(img, cam)
                fine = loc.reranker.rerank(views, coarse, db, pcfg.top_k)
                picked = []
                for rank, c in enumerate(fine.candidates):
                    centre = db.poses[c.db_id].center
                    if any(np.linalg.norm(centre[:2] - o[:2]) <= 1.0 for o in picked):
                        continue
                    picked.append(centre)
                    args_pose = (views, c, db.poses[c.db_id], db.depth(c.db_id), db.camera)
                    strict = estimate_pose(*args_pose, pcfg.gate)
                    res = estimate_pose(*args_pose, loose)
                    pose = res.pnp.pose if res.pnp is not None else None
                    row = {"query": pano.name, "fold": k, "textured": pano.room_id in pf.fold.textured_rooms,
                           "fine_rank": rank, "db_id": int(c.db_id), "fine_inliers": int(c.n_inliers),
                           "pnp_inliers": res.n_inliers if pose is not None else 0,
                           "reproj_px": None if pose is None else round(float(res.pnp.reproj_median_px), 3),
                           "gate_reason": strict.reason, "candidate_gt_m": round(float(
                               np.linalg.norm(centre[:2] - pano.pose.center[:2])), 3)}
                    if pose is not None:
                        dt, dr = pose.error(pano.pose)
                        chk = checker.check(img, cam, pose)
                        row.update(t_m=round(dt, 3), r_deg=round(dr, 2),
                                   pose_candidate_m=round(float(np.linalg.norm(pose.center - centre)), 3),
                                   **chk.to_json(), check_s=round(chk.seconds, 3))
                    rows.append(row)
                    print(_fmt(row), flush=True)
                    if len(picked) == args.candidates:
                        break
            pf.close()
    report = {"settings": {"seed": args.seed, "folds": args.folds, "candidates": args.candidates,
                           "min_inliers": args.min_inliers, "panorama": pcfg.to_json()},
              "load_average": [round(load0[0], 2), round(os.getloadavg()[0], 2)],
              "wall_s": round(time.perf_counter() - t_start, 1), "rows": rows}
    analyse(report, out, args.near)


def analyse(report: dict, out: Path, near: int) -> None:
    """Grid, pick and lower gates from the rows; written with them to ``out``."""
    gate = PanoramaEvalConfig().gate
    rows = report["rows"]
    picks = {}
    for name, n in (("gated", gate.min_inliers), ("near_gate", gate.min_inliers - near), ("all", 0)):
        grid, pick = choose(rows, n, gate.max_reproj_px)
        picks[name] = {"wrong_min_inliers": n, "pick": pick}
        if name == "near_gate":
            report["grid"] = grid
    pick = picks["near_gate"]["pick"]
    report |= {"note": "each row's reason is the check at settings.panorama.check (the thresholds it was measured "
                       "with); pick / picks / grid are computed from the rows' scores",
               "near": near, "picks": picks, "pick": pick,
               "gates_with_pick": lower_gates(rows, pick, gate.max_reproj_px)}
    write_json_atomic(out, {k: report[k] for k in report if k != "rows"} | {"rows": rows})
    summarize(rows, pick)
    for name, p in picks.items():
        print(f"pick refusing every wrong pose with >= {p['wrong_min_inliers']} inliers ({name}): {p['pick']}")
    for g in report["gates_with_pick"]:
        print(f"  with the pick, min_inliers {g['min_inliers']:3d}: {g['right_top1_kept']} right top-1 kept, "
              f"{g['wrong_kept']} wrong kept (of {g['wrong']} wrong passing that gate)")
    print(f"-> {out}")


def _fmt(r: dict) -> str:
    if "t_m" not in r:
        return f"{r['query'][:34]:34s} rank {r['fine_rank']} no pose ({r['gate_reason']})"
    return (f"{r['query'][:34]:34s} rank {r['fine_rank']} inl {r['pnp_inliers']:4d} gate "
            f"{'ok ' if r['gate_reason'] is None else 'no '} t {r['t_m']:6.2f} m r {r['r_deg']:6.1f} | score "
            f"{r['score']:5.2f} shift {r['best_shift_deg']:6.1f} far {r['far_score']:5.2f} -> "
            f"{'pass' if r['reason'] is None else 'FAIL'}")


def passes(r: dict, max_yaw: float, min_score: float, min_margin: float) -> bool:
    """RenderChecker.check's rule on a recorded row (far_deg as recorded)."""
    return abs(r["best_shift_deg"]) <= max_yaw and r["score"] >= min_score and r["score"] - r["far_score"] >= min_margin


def choose(rows: list[dict], min_inliers: int, max_reproj_px: float) -> tuple[list[dict], dict | None]:
    """The grid and the pick: no wrong pose kept among those with >= ``min_inliers`` PnP inliers
    (and the gate's reprojection error), the most right top-1 gated poses kept, ties the strictest."""
    solved = [r for r in rows if "t_m" in r]
    wrong = [r for r in solved if r["t_m"] > 1.0 and r["pnp_inliers"] >= min_inliers and r["reproj_px"] <= max_reproj_px]
    gated = [r for r in solved if r["fine_rank"] == 0 and r["gate_reason"] is None]  # what the pipeline returns
    right = [r for r in gated if r["t_m"] <= 0.5 and r["r_deg"] <= 5.0]
    grid = []
    for max_yaw in (4.0, 8.0, 15.0):
        for min_score in (0.0, 0.1, 0.2, 0.3, 0.4, 0.5):
            for min_margin in (0.0, 0.05, 0.1, 0.15, 0.2, 0.3):
                def keep(r):
                    return passes(r, max_yaw, min_score, min_margin)
                grid.append({"max_yaw_deg": max_yaw, "min_score": min_score, "min_margin": min_margin,
                             "right_top1_gated_kept": sum(map(keep, right)), "right_top1_gated": len(right),
                             "wrong_kept": sum(map(keep, wrong)), "wrong": len(wrong),
                             "wrong_gated_kept": sum(keep(r) for r in solved if r["t_m"] > 1.0
                                                     and r["gate_reason"] is None)})
    safe = [g for g in grid if g["wrong_kept"] == 0]
    # ties: the strictest (zero wrong fixes comes first; a margin against the folds not seen here)
    pick = max(safe, key=lambda g: (g["right_top1_gated_kept"], -g["max_yaw_deg"], g["min_score"], g["min_margin"]),
               default=None)
    return grid, pick


def lower_gates(rows: list[dict], pick: dict | None, max_reproj_px: float) -> list[dict]:
    """Would the picked check let the inlier gate go lower? Right top-1 / wrong poses kept per min_inliers."""
    if pick is None:
        return []
    th = (pick["max_yaw_deg"], pick["min_score"], pick["min_margin"])
    out = []
    for n in (12, 15, 20, 25, 30):
        gate = [r for r in rows if "t_m" in r and r["pnp_inliers"] >= n and r["reproj_px"] <= max_reproj_px]
        wrong = [r for r in gate if r["t_m"] > 1.0]
        out.append({"min_inliers": n, "right_top1_kept": sum(1 for r in gate if r["fine_rank"] == 0 and r["t_m"] <= 0.5
                                                            and r["r_deg"] <= 5.0 and passes(r, *th)),
                    "wrong": len(wrong), "wrong_kept": sum(1 for r in wrong if passes(r, *th))})
    return out


def summarize(rows: list[dict], pick: dict | None) -> None:
    """Right / wrong poses kept by the gate, the picked check (the rows' own reasons are the
    thresholds they were measured with) and both."""
    solved = [r for r in rows if "t_m" in r]
    right = [r for r in solved if r["t_m"] <= 0.5 and r["r_deg"] <= 5.0]
    wrong = [r for r in solved if r["t_m"] > 1.0]
    th = (pick["max_yaw_deg"], pick["min_score"], pick["min_margin"]) if pick else (180.0, -1.0, -2.0)
    rules = {"inlier gate": lambda r: r["gate_reason"] is None,
             "picked check": lambda r: passes(r, *th),
             "gate + check": lambda r: r["gate_reason"] is None and passes(r, *th)}
    print(f"{len(solved)} solved poses: {len(right)} right (0.5 m, 5 deg), {len(wrong)} wrong (> 1 m)")
    for name, keep in rules.items():
        print(f"  {name:14s}: keeps {sum(map(keep, right))}/{len(right)} right, {sum(map(keep, wrong))}/{len(wrong)} wrong")


if __name__ == "__main__":
    main()

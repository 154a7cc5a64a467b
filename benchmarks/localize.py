"""Outdoor localization: time per stage, accuracy, and the inlier gate, on CPU.

    python benchmarks/localize.py synth   [--matchers ...] [--strategies ...] [--queries 16] [--threads 1]
    python benchmarks/localize.py toufeng [--matchers ...] [--strategies ...]   (skips without the data)

``synth``: a generated city (:mod:`meshloc.synth`, seed 0, one block, query images 1000 px
wide) mapped with the default map settings (road points every 5 m, 8 yaws, 640x480 views,
vlad-xfeat). For every strategy x matcher at ``max_size`` 1000: median and p90 seconds per
stage (describe, retrieve, prior_filter, extract, lfr, render, match, lift, pnp) and of
t_init / t_refine, recall at (0.5 m, 2 deg), (2 m, 5 deg), (5 m, 10 deg). Then the *inlier
gate*: per matcher, the PnP inliers of refinements started at the ground truth (correct
poses) and at map views that cannot overlap with the query (> 30 m away or facing away), so
that ``min_inliers`` can be set above what wrong poses reach. Writes
benchmarks/results/localize.json.

``toufeng``: the real drone image of ../shared/data/odm-toufeng with its EXIF GNSS prior. A
small map at 80 m above the ground, pitch -60 deg, on a 10 m grid covering +-30 m around the
prior (laid out as a hand-made roads file, so the normal road sampler places the views),
then each strategy x matcher; reports the errors against the SfM ground truth. Writes
benchmarks/results/localize_toufeng.json.

Work folders (city, maps, results) go to out/bench_localize/ and are reused when present.
Timings depend on the load of the machine: the command prints the load average with them.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from meshloc.util.files import write_json_atomic  # noqa: E402

WORK = ROOT / "out" / "bench_localize"
RESULTS = ROOT / "benchmarks" / "results"
STAGES = ("describe", "retrieve", "prior_filter", "extract", "lfr", "render", "match", "lift", "pnp")
THRESHOLDS = ((0.5, 2.0), (2.0, 5.0), (5.0, 10.0))
TOUFENG = ROOT.parent / "shared" / "data" / "odm-toufeng"


def stats(xs) -> dict:
    xs = [x for x in xs if x is not None]
    if not xs:
        return {"median": None, "p90": None, "n": 0}
    return {"median": float(np.median(xs)), "p90": float(np.percentile(xs, 90)), "n": len(xs)}


def run_grid(map_dir: Path, ds_dir: Path, strategies, matchers, base: dict, out_root: Path,
             iterations=(1,)) -> list[dict]:
    from meshloc.datasets import Dataset
    from meshloc.evaluation.metrics import evaluate
    from meshloc.localization.config import LocalizerConfig
    from meshloc.localization.localizer import Localizer
    from meshloc.localization.run import localize_dataset

    gt = Dataset.load(ds_dir).gt
    rows = []
    grid = [(m, s, it) for it in iterations for m in matchers for s in strategies]
    for matcher, strategy, it in grid:
        cfg = LocalizerConfig(strategy=strategy, matcher=matcher, **base).with_refine(iterations=it)
        t0 = time.perf_counter()
        with Localizer.from_map(map_dir, cfg) as loc:
            t_load = time.perf_counter() - t0
            res = localize_dataset(loc, ds_dir, out_root / f"{strategy}__{matcher}__it{it}", progress=False)
        metrics = evaluate(res, gt, THRESHOLDS) if gt else None
        row = {
            "strategy": strategy, "matcher": matcher, "iterations": it, "n_queries": len(res),
            "n_ok": sum(r.status == "ok" for r in res), "load_s": t_load,
            "stages": {s: stats([r.times.get(s) for r in res if s in r.times]) for s in STAGES},
            "t_init_s": stats([r.t_init_s for r in res]), "t_refine_s": stats([r.t_refine_s for r in res]),
            "recall": None if metrics is None else metrics.to_json()["recall"],
            "median_t_m": None if metrics is None else metrics.to_json()["median_t_m"],
            "median_r_deg": None if metrics is None else metrics.to_json()["median_r_deg"],
            "reasons": _reasons(res),
            "per_query": [_query_row(r, gt.get(r.name)) for r in res],
        }
        rows.append(row)
        print(_row_line(row), flush=True)
    return rows


def _reasons(res) -> dict:
    out: dict[str, int] = {}
    for r in res:
        if r.reason:
            k = r.reason.split(":")[0]
            out[k] = out.get(k, 0) + 1
    return out


def _query_row(r, gt) -> dict:
    err = None if r.pose is None or gt is None else r.pose.error(gt)
    return {"name": r.name, "status": r.status, "reason": r.reason, "n_inliers": r.n_inliers,
            "n_matches": r.n_matches, "init_view_id": r.init_view_id, "init_prior_dist_m": r.init_prior_dist_m,
            "t_m": None if err is None else err[0], "r_deg": None if err is None else err[1],
            "init_t_m": None if r.init_pose is None or gt is None else r.init_pose.error(gt)[0],
            "init_r_deg": None if r.init_pose is None or gt is None else r.init_pose.error(gt)[1],
            "lat": r.lat, "lon": r.lon, "alt": r.alt, "heading_deg": r.heading_deg,
            "t_init_s": r.t_init_s, "t_refine_s": r.t_refine_s}


def _fmt(v, nd=2) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def _row_line(row: dict) -> str:
    rec = row["recall"] or [None] * len(THRESHOLDS)
    return (f"{row['strategy']:>13} {row['matcher']:>18} it{row['iterations']}  ok {row['n_ok']:>2}/{row['n_queries']:<2} "
            f"recall {' '.join(_fmt(x) for x in rec)}  t_init {_fmt(row['t_init_s']['median'])} "
            f"t_refine {_fmt(row['t_refine_s']['median'])}")


def table(rows: list[dict]) -> str:
    head = ["strategy", "matcher", "it", "ok", *(f"({m:g} m, {d:g}°)" for m, d in THRESHOLDS),
            *(f"{s} med/p90" for s in STAGES), "t_init med/p90", "t_refine med/p90"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        rec = r["recall"] or [None] * len(THRESHOLDS)
        cells = [r["strategy"], r["matcher"], str(r["iterations"]), f"{r['n_ok']}/{r['n_queries']}",
                 *(_fmt(x) for x in rec)]
        for s in STAGES:
            st = r["stages"][s]
            cells.append("" if st["n"] == 0 else f"{_fmt(st['median'], 3)}/{_fmt(st['p90'], 3)}")
        for k in ("t_init_s", "t_refine_s"):
            cells.append(f"{_fmt(r[k]['median'])}/{_fmt(r[k]['p90'])}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def merged(path: Path, rows: list[dict], merge: bool) -> list[dict]:
    """With ``merge``, keep the rows of an earlier run that this run did not redo."""
    if not merge or not path.is_file():
        return rows
    import json

    key = lambda r: (r["strategy"], r["matcher"], r.get("iterations", 1))  # noqa: E731
    new = {key(r) for r in rows}
    return [r for r in json.loads(path.read_text()).get("rows", []) if key(r) not in new] + rows


def environment(threads: int | None) -> dict:
    return {"machine": platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version(),
            "load_avg_1m": os.getloadavg()[0], "torch_threads": threads, "max_size": 1000}


# ---------------------------------------------------------------------------------- gate
def inlier_gate(map_dir: Path, ds_dir: Path, matchers, threads: int | None, n_wrong: int = 3,
                seed: int = 0) -> dict:
    """PnP inliers of refinements from the GT pose vs from views that cannot overlap the query."""
    from meshloc import features
    from meshloc.datasets import Dataset
    from meshloc.localization.refine import RefineConfig, refine_pose
    from meshloc.localization.strategies import yaw_difference_deg
    from meshloc.localization.query import read_query_image
    from meshloc.util.torch_helpers import torch_threads
    from meshloc.mapping import MapFolder

    import renderers

    ds = Dataset.load(ds_dir)
    m = MapFolder.load(map_dir)
    xyz, yaw = m.xyz, m.views["yaw"].to_numpy()
    rng = np.random.default_rng(seed)
    out = {}
    with renderers.create(m.manifest.get("renderer", "embree"), m.load_scene()) as r, torch_threads(threads):
        for name in matchers:
            mt = features.create(name, max_size=1000)
            correct, wrong, wrong_pose = [], [], []
            for q in ds.queries:
                gt = ds.gt.get(q.name)
                if gt is None:
                    continue
                img = read_query_image(q.image_path)
                f = mt.extract(img)
                # record everything, gate nothing
                rc = RefineConfig(render_scale=min(1.0, 1000 / max(q.camera.size)), min_inliers=4, max_reproj_px=1e9)
                c = refine_pose(img, q.camera, gt, r, mt, rc, query_features=f)
                correct.append(c.n_inliers)
                far = np.flatnonzero((np.linalg.norm(xyz - gt.center, axis=1) > 30)
                                     | (yaw_difference_deg(yaw, gt.yaw_pitch_roll[0]) > 120))
                for i in rng.choice(far, min(n_wrong, len(far)), replace=False):
                    w = refine_pose(img, q.camera, m.view_pose(int(i)), r, mt, rc, query_features=f)
                    wrong.append(w.n_inliers)
                    if w.pose is not None:
                        wrong_pose.append(float(w.pose.error(gt)[0]))
            out[name] = {
                "correct_inliers": correct, "wrong_inliers": wrong,
                "correct_p10": float(np.percentile(correct, 10)) if correct else None,
                "wrong_max": int(max(wrong)) if wrong else None,
                "wrong_p99": float(np.percentile(wrong, 99)) if wrong else None,
                "wrong_pose_err_m_median": float(np.median(wrong_pose)) if wrong_pose else None,
            }
            o = out[name]
            print(f"gate {name:>18}: correct p10 {_fmt(o['correct_p10'], 0)} (n={len(correct)}), "
                  f"wrong max {o['wrong_max']} p99 {_fmt(o['wrong_p99'], 1)} (n={len(wrong)})", flush=True)
    return out


# ---------------------------------------------------------------------------------- scenes
def synth(args) -> None:
    from meshloc.mapping import MapConfig, build_map
    from meshloc.synth import CityParams, generate_city_dataset

    city = WORK / "city"
    generate_city_dataset(city, CityParams(seed=0, size=1, n_queries=args.queries, image_width=1000), log=print)
    t0 = time.perf_counter()
    build_map(city, WORK / "map", MapConfig(), resume=True, progress=False, log=print)
    print(f"map ready in {time.perf_counter() - t0:.1f} s")
    base = {"threads": args.threads}
    rows = run_grid(WORK / "map", city, args.strategies, args.matchers, base, WORK / "results", args.iterations)
    gate = None
    if not args.no_gate:
        gate = inlier_gate(WORK / "map", city, args.gate_matchers or args.matchers, args.threads)
    path = RESULTS / "localize.json"
    if gate is None and args.merge and path.is_file():
        import json

        gate = json.loads(path.read_text()).get("gate")
    rows = merged(path, rows, args.merge)
    doc = {"scene": "synth city seed 0, size 1, 1000 px queries", "environment": environment(args.threads),
           "rows": rows, "gate": gate}
    write_json_atomic(path, doc)
    print(table(rows))
    print(f"wrote {path}")


def toufeng_roads(path: Path, frame, center_xy, half: float = 30.0, step: float = 10.0) -> Path:
    """North-south 'roads' every ``step`` m over +-``half`` m: the road sampler then places a grid."""
    lines = ["<?xml version='1.0' encoding='UTF-8'?>", '<osm version="0.6" generator="meshloc-benchmark">']
    nid, ways = 1, []
    for k, dx in enumerate(np.arange(-half, half + 1e-9, step)):
        ids = []
        for dy in (-half, half):
            lat, lon, _ = frame.local_to_wgs84(np.array([center_xy[0] + dx, center_xy[1] + dy, 0.0]))
            lines.append(f'  <node id="{nid}" version="1" lat="{lat:.10f}" lon="{lon:.10f}"/>')
            ids.append(nid)
            nid += 1
        ways.append((100 + k, ids))
    for wid, ids in ways:
        lines += [f'  <way id="{wid}" version="1">'] + [f'    <nd ref="{i}"/>' for i in ids]
        lines += ['    <tag k="highway" v="service"/>', "  </way>"]
    path.write_text("\n".join(lines + ["</osm>"]) + "\n")
    return path


def toufeng(args) -> None:
    from meshloc.datasets import Dataset
    from meshloc.mapping import MapConfig, build_map

    if not (TOUFENG / "dataset.json").is_file():
        print(f"skipped: {TOUFENG} not found")
        return
    ds = Dataset.load(TOUFENG)
    q = ds.queries[0]
    prior = ds.priors[q.name]
    WORK.mkdir(parents=True, exist_ok=True)
    roads = toufeng_roads(WORK / "toufeng_grid.osm", ds.frame, prior.local_xyz[:2])
    cfg = MapConfig(sampler="road", roads=str(roads), spacing=10.0, yaws=8, height=80.0, pitch=-60.0)
    t0 = time.perf_counter()
    m = build_map(TOUFENG, WORK / "toufeng_map", cfg, resume=True, progress=False, log=print)
    print(f"map ready in {time.perf_counter() - t0:.1f} s: {m.n_views} views")
    base = {"threads": args.threads}
    rows = run_grid(WORK / "toufeng_map", TOUFENG, args.strategies, args.matchers, base, WORK / "toufeng_results",
                    args.iterations)
    gt = ds.gt[q.name]
    path = RESULTS / "localize_toufeng.json"
    rows = merged(path, rows, args.merge)
    doc = {"scene": "odm-toufeng 100_0005_0140, EXIF GNSS prior", "environment": environment(args.threads),
           "map": {"views": m.n_views, "config": cfg.to_json(), "build_time_s": m.manifest.get("build_time_s")},
           "prior_error_m": float(np.linalg.norm(prior.local_xyz - gt.center)), "rows": rows}
    write_json_atomic(path, doc)
    print(f"prior error {doc['prior_error_m']:.2f} m")
    for r in rows:
        p = r["per_query"][0]
        print(f"{r['strategy']:>13} {r['matcher']:>18} it{r['iterations']}: {p['status']} {p['reason'] or ''} inliers {p['n_inliers']} "
              f"t {_fmt(p['t_m'], 3)} m r {_fmt(p['r_deg'], 3)} deg (init {_fmt(p['init_t_m'])} m, "
              f"{_fmt(p['init_r_deg'])} deg) t_init {_fmt(p['t_init_s'])} s t_refine {_fmt(p['t_refine_s'])} s")
    print(f"wrote {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", choices=("synth", "toufeng"))
    ap.add_argument("--matchers", default="xfeat-lighterglue,xfeat,sift")
    ap.add_argument("--gate-matchers", default="")
    ap.add_argument("--strategies", default="gfr,gfr-lfr,snn-lfr,gfr-snnr-lfr")
    ap.add_argument("--queries", type=int, default=16)
    ap.add_argument("--iterations", default="1", help="comma-separated, e.g. 1,2")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: fastest on shared cores)")
    ap.add_argument("--no-gate", action="store_true")
    ap.add_argument("--merge", action="store_true", help="keep the other rows of the existing JSON")
    args = ap.parse_args()
    args.matchers = [s for s in args.matchers.split(",") if s]
    args.gate_matchers = [s for s in args.gate_matchers.split(",") if s]
    args.strategies = [s for s in args.strategies.split(",") if s]
    args.iterations = [int(s) for s in args.iterations.split(",") if s]
    {"synth": synth, "toufeng": toufeng}[args.scene](args)


if __name__ == "__main__":
    main()

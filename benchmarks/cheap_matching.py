"""Where a cheap match can stand in for LighterGlue: LFr ranking variants, early-stopped
confirmations, and the parts of verification's re-render.

    python benchmarks/cheap_matching.py            # needs the cities of lfr_curve.py and the city of throughput.py

Two studies, both with xfeat-lighterglue and one torch thread:

- ``lfr``: on the cities of ``benchmarks/lfr_curve.py`` (seeds 0, 1, 2; their maps are reused or
  built), the default gfr-snnr-lfr candidates of every query are counted by LighterGlue
  (verified matches, as LFr counts them) and by cheap rankings: mutual NN above a cosine
  threshold, mutual NN with Lowe's ratio test, each with the epipolar (MAGSAC++) count or the raw
  count. Each ranking is scored by how often the view it leads to equals LighterGlue's best of all
  candidates when LighterGlue confirms its top 1, 2 or 3; early-stopped confirmations (stop once a
  confirmed view has >= T verified LighterGlue matches) by how often they choose the view that
  the default (confirm the top 3) chooses, and how many LighterGlue matches they save.
- ``rerender``: on the city of ``benchmarks/throughput.py`` (its map is reused), for every
  query the default localizer accepts: the time of the render at the estimate, of its XFeat
  extraction, of LighterGlue against the query, and of mutual NN against the query.

Writes benchmarks/results/cheap_matching.json (load average at start and end) and prints tables.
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
sys.path.insert(0, str(ROOT / "benchmarks"))

from meshloc.util.files import write_json_atomic  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "cheap_matching.json"
MATCHER = "xfeat-lighterglue"
RANKINGS = {  # name -> (cosine threshold or None, Lowe ratio or None)
    "mnn cos>0.82 (current)": (0.82, None), "mnn cos>0.90": (0.90, None),
    "mnn ratio<0.80": (None, 0.80), "mnn ratio<0.90": (None, 0.90), "mnn ratio<0.95": (None, 0.95),
}
STOPS = (100, 200, 300)


def load() -> float:
    return round(os.getloadavg()[0], 2)


def _cheap_counts(fq, fv, threshold_px: float) -> dict[str, int]:
    """Every ranking's count of one query-view pair (epipolar and raw)."""
    import torch

    from meshloc.localization.strategies import verified_count

    a, b = torch.as_tensor(fq.descriptors).float(), torch.as_tensor(fv.descriptors).float()
    s01 = (a @ b.T).numpy()
    nn01, nn10 = s01.argmax(1), s01.argmax(0)
    i0 = np.arange(len(s01))
    best = s01[i0, nn01]
    second = np.partition(s01, -2, axis=1)[:, -2] if s01.shape[1] > 1 else np.full(len(s01), -1.0)
    mutual = nn10[nn01] == i0
    d1, d2 = np.sqrt(np.maximum(2 - 2 * best, 0)), np.sqrt(np.maximum(2 - 2 * second, 1e-12))
    scale = max(max(fq.extra.get("scale", (1, 1))), max(fv.extra.get("scale", (1, 1))))
    out = {}
    for name, (cos, ratio) in RANKINGS.items():
        keep = mutual & (best > cos if cos is not None else d1 < ratio * d2)
        out[name] = verified_count(fq.keypoints[i0[keep]], fv.keypoints[nn01[keep]], threshold_px * scale)
        out[name + ", raw"] = int(keep.sum())
    return out


def collect_lfr(seeds: list[int]) -> list[dict]:
    """Per query: the candidates' LighterGlue counts and every ranking's counts."""
    from lfr_curve import city

    from meshloc.datasets import Dataset
    from meshloc.localization.config import config_from_preset
    from meshloc.localization.localizer import Localizer
    from meshloc.localization.query import QueryPackage, read_query_image
    from meshloc.util.torch_helpers import torch_threads

    rows = []
    for seed in seeds:
        ds_dir, map_dir = city(seed)
        ds = Dataset.load(ds_dir)
        # confirm every candidate: LighterGlue's count of each (LFr's own code path)
        cfg = config_from_preset("city", matcher=MATCHER, threads=1, lfr_confirm=10 ** 6)
        with Localizer.from_map(map_dir, cfg) as loc:
            for q in ds.queries:
                img = read_query_image(q.image_path)
                pkg = QueryPackage(q.name, img, q.camera, ds.priors.get(q.name), None, ds.gt.get(q.name))
                with torch_threads(1):
                    init = loc._initialize(pkg, img, {})
                    if init.lfr is None:
                        continue
                    cheap = [_cheap_counts(init.query_features, loc.view_features(int(c)), cfg.refine.threshold_px)
                             for c in init.candidates]
                assert all(s.full for s in init.lfr)  # every candidate confirmed: LighterGlue's counts
                full = {s.view_id: s.n_verified for s in init.lfr}
                gt = ds.gt[q.name]
                d = np.linalg.norm(loc.views_xyz[init.candidates][:, :2] - gt.center[None, :2], axis=1)
                rows.append({"seed": seed, "query": q.name, "candidates": [int(c) for c in init.candidates],
                             "full": [int(full[int(c)]) for c in init.candidates], "cheap": cheap,
                             "dist_gt_m": [round(float(x), 2) for x in d]})
                print(f"seed {seed} {q.name}: {len(init.candidates)} candidates", flush=True)
    return rows


def _order(scores: list[int]) -> list[int]:
    return sorted(range(len(scores)), key=lambda j: (scores[j], -j), reverse=True)


def _choice(full: list[int], among: list[int]) -> int:
    return max(among, key=lambda j: (full[j], -j))


def analyse_lfr(rows: list[dict]) -> dict:
    out: dict = {}
    for label, seeds in (("seeds 0+1", (0, 1)), ("seed 2", (2,))):
        sel = [r for r in rows if r["seed"] in seeds]
        if not sel:
            continue
        res: dict = {"n": len(sel), "rankings": {}, "early_stop": {}}
        for name in sel[0]["cheap"][0]:
            agree = {k: 0 for k in (1, 2, 3)}
            for r in sel:
                order = _order([c[name] for c in r["cheap"]])
                best = _choice(r["full"], list(range(len(r["full"]))))
                for k in agree:
                    ch = _choice(r["full"], order[:k])
                    agree[k] += r["full"][ch] == r["full"][best]
            res["rankings"][name] = {f"top{k}_agrees_with_lighterglue_best": v for k, v in agree.items()}
        cur = "mnn cos>0.82 (current)"
        for stop in STOPS:
            same, n_lg, moved = 0, [], []
            for r in sel:
                order = _order([c[cur] for c in r["cheap"]])
                default = _choice(r["full"], order[:3])
                done = []
                for j in order[:3]:
                    done.append(j)
                    if r["full"][j] >= stop:
                        break
                ch = _choice(r["full"], done)
                same += ch == default
                n_lg.append(len(done))
                if ch != default:
                    moved.append({"query": f"seed {r['seed']} {r['query']}", "chosen_dist_gt_m": r["dist_gt_m"][ch],
                                  "default_dist_gt_m": r["dist_gt_m"][default]})
            res["early_stop"][str(stop)] = {"same_view_as_default": same, "lighterglue_per_query": float(np.mean(n_lg)),
                                            "changed": moved}
        out[label] = res
    return out


def rerender_parts(max_queries: int) -> list[dict]:
    """Per accepted query of the throughput city: the re-render's parts, timed one by one."""
    from throughput import WORK

    from meshloc.datasets import Dataset
    from meshloc.localization.config import LocalizerConfig
    from meshloc.localization.localizer import Localizer
    from meshloc.localization.query import QueryPackage, read_query_image
    from meshloc.util.torch_helpers import torch_threads

    ds_dir, map_dir = WORK / "city", WORK / "city_map"
    if not (map_dir / "manifest.json").is_file():
        raise SystemExit(f"{map_dir} not found: run benchmarks/throughput.py first")
    ds = Dataset.load(ds_dir)
    out = []
    with Localizer.from_map(map_dir, LocalizerConfig(threads=1)) as loc:
        m, r = loc.matcher, loc.renderer
        for q in ds.queries[:max_queries]:
            img = read_query_image(q.image_path)
            lz = loc.run(QueryPackage(q.name, img, q.camera, ds.priors.get(q.name), None, ds.gt.get(q.name)))
            ref = lz.refinement
            if lz.result.status != "ok" or ref is None:
                continue
            with torch_threads(1):
                t0 = time.perf_counter()
                ren = r.render(ref.render_camera, lz.result.pose)
                t1 = time.perf_counter()
                fr = m.extract(ren.rgb)
                t2 = time.perf_counter()
                m.match_features(ref.query_features, fr)
                t3 = time.perf_counter()
                m.match_cheap(ref.query_features, fr)
                t4 = time.perf_counter()
            out.append({"query": q.name, "size": [ref.render_camera.width, ref.render_camera.height],
                        "render_s": t1 - t0, "extract_s": t2 - t1, "lighterglue_s": t3 - t2, "mutual_nn_s": t4 - t3})
            print(f"{q.name}: " + ", ".join(f"{k} {v:.3f}" for k, v in out[-1].items() if k.endswith("_s")), flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--rerender-queries", type=int, default=8)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    doc: dict = {"command": "python benchmarks/cheap_matching.py " + " ".join(sys.argv[1:]),
                 "cpus": os.cpu_count(), "load_avg_start": list(os.getloadavg())}
    t0 = time.perf_counter()
    rows = collect_lfr([int(s) for s in args.seeds.split(",") if s])
    doc["lfr"] = analyse_lfr(rows)
    doc["lfr_rows"] = rows
    doc["rerender"] = rerender_parts(args.rerender_queries)
    doc["load_avg_end"] = list(os.getloadavg())
    doc["wall_s"] = round(time.perf_counter() - t0, 1)
    write_json_atomic(args.out, doc)
    for label, res in doc["lfr"].items():
        print(f"\n{label} ({res['n']} queries): the view chosen when LighterGlue confirms a ranking's top k "
              f"equals LighterGlue's best of all candidates")
        print("| ranking | top 1 | top 2 | top 3 |\n|---|--:|--:|--:|")
        for name, v in res["rankings"].items():
            print(f"| {name} | " + " | ".join(str(v[f'top{k}_agrees_with_lighterglue_best']) for k in (1, 2, 3)) + " |")
        print("| early stop at | same view as the default | LighterGlue matches per query | changed |\n|--:|--:|--:|---|")
        for stop, v in res["early_stop"].items():
            print(f"| {stop} | {v['same_view_as_default']} | {v['lighterglue_per_query']:.2f} | {v['changed']} |")
    if doc["rerender"]:
        print("\n| re-render part | median s | range s |\n|---|--:|---|")
        for k in ("render_s", "extract_s", "lighterglue_s", "mutual_nn_s"):
            v = [r[k] for r in doc["rerender"]]
            print(f"| {k[:-2]} | {np.median(v):.3f} | {min(v):.3f}–{max(v):.3f} |")
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()

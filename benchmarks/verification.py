"""Verification of accepted poses: record the evidence, choose thresholds, report before / after.

    python benchmarks/verification.py run --seeds 3,4         # generated cities: city, map, the grid
    python benchmarks/verification.py toufeng                 # the real drone photo (skips without the data)
    python benchmarks/verification.py choose --dev 3,4 [--rerender cheap]   # thresholds from the development seeds
    python benchmarks/verification.py report --seeds 0,1,2 [--toufeng] [--dev 3,4]   # before / after on other seeds

``--store-bits B`` (run, toufeng, report) builds the maps with B-bit feature stores instead of the
default, in out/bench_verify/bits<B>/ (seed 0 gets its own city and map there), and reports into
benchmarks/results/verification_bits<B>.json: the same grid on another store form, for comparison.

``run`` builds, per seed, the demo's city (``scripts/demo.py`` sizes: 2x2 blocks, 20 queries, map
every 6 m, 256x192 views) and runs the grid (gfr, gfr-lfr, snn-lfr, gfr-snnr-lfr x xfeat-lighterglue,
xfeat, sift; the demo's localizer settings, 2 rounds) with every verification check *off* but
the evidence recorded (``funnel_verify_*`` columns of each results.csv): what the inlier gate
alone answers ("before"). A verification decision is a function of that recorded evidence, so
``choose`` and ``report`` apply any thresholds offline, exactly as the localizer would
(:func:`meshloc.localization.verify.verdict` on :func:`~meshloc.localization.verify.evidence_from_funnel`).

``choose`` searches the thresholds on the development seeds only: zero wrong fixes (ok beyond
(5 m, 10°)) at the highest recall. ``report`` writes benchmarks/results/verification.json:
per seed, strategy x matcher, recall at (5 m, 10°) and wrong fixes before and after the
preset's verification (``meshloc.localization.config.PRESETS["city"]``).

Work folders: out/bench_verify/seed<S>/ and out/bench_verify/toufeng/ (reused when present); seed 0
is the demo's city and map (out/bench_demo/, as benchmarks/demo.py builds them).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from meshloc.util.files import write_json_atomic  # noqa: E402

WORK = ROOT / "out" / "bench_verify"
RESULTS = ROOT / "benchmarks" / "results"
STRATEGIES = ("gfr", "gfr-lfr", "snn-lfr", "gfr-snnr-lfr")
MATCHERS = ("xfeat-lighterglue", "xfeat", "sift")
TOUFENG = ROOT.parent / "shared" / "data" / "odm-toufeng"
LAST = (5.0, 10.0)
# every check off, the evidence (re-render included) recorded
# (both re-render matches: the full one and the cheap one, from one render and one extraction)
RECORD = {"prior_sigmas": None, "heading_sigmas": None, "rerender": True, "rerender_match": "both", "rerender_min_ratio": None,
          "rerender_cheap_min_ratio": None, "min_coverage": None, "min_inlier_ratio": None,
          "lfr_max_second_ratio": None, "max_round_shift_m": None}


def seed_dirs(seed: str, bits: int | None = None) -> tuple[Path, Path, Path]:
    """(city, map, ablation) folders; seed 0's city and map are the demo's (benchmarks/demo.py reuses them),
    except with another store form (``bits``: out/bench_verify/bits<B>/)."""
    w = (WORK if bits is None else WORK / f"bits{bits}") / ("toufeng" if seed == "toufeng" else f"seed{seed}")
    if seed == "0" and bits is None:
        return ROOT / "out" / "bench_demo" / "city", ROOT / "out" / "bench_demo" / "map", w / "ablation"
    return w / "city", w / "map", w / "ablation"


def record_base(preset: str, **over):
    from meshloc.localization.config import config_from_preset

    return config_from_preset(preset, **over, verify=RECORD, min_confidence=None)


def run_seeds(args) -> None:
    import torch

    import demo
    from meshloc.evaluation.ablation import AblationSpec, run_ablation
    from meshloc.mapping import MapConfig, build_map
    from meshloc.synth import CityParams, generate_city_dataset

    torch.set_num_threads(1)  # see scripts/demo.py
    for seed in args.seeds:
        city, map_dir, abl = seed_dirs(seed, args.store_bits)
        t0 = time.perf_counter()
        load0 = os.getloadavg()[0]
        params = CityParams(seed=int(seed), size=demo.CITY["size"], n_queries=demo.CITY["n_queries"])
        generate_city_dataset(city, params, log=print)
        m = build_map(city, map_dir, MapConfig(**demo.MAP, **store_bits(args)), resume=True, progress=False, log=print)
        base = record_base("city", **demo.LOCALIZER)
        spec = AblationSpec(strategies=args.strategies, matchers=args.matchers, base=base, match_images=False)
        res = run_ablation(m, city, abl, spec, progress=True, report=False, log=print)
        print(res.table.to_markdown())
        print(f"seed {seed}: {time.perf_counter() - t0:.0f} s, load {load0:.1f} -> {os.getloadavg()[0]:.1f}")
        write_run_info(abl.parent, t0, load0, args)


def write_run_info(folder: Path, t0: float, load0: float, args) -> None:
    """What ran and under which load (``report`` copies it into verification.json)."""
    write_json_atomic(folder / "run_info.json", {
        "command": " ".join(["python", "benchmarks/verification.py"] + sys.argv[1:]),
        "wall_s": time.perf_counter() - t0,
        "load_avg_start": load0, "load_avg_end": os.getloadavg()[0],
        "strategies": list(args.strategies), "matchers": list(args.matchers)})


def toufeng_run(args) -> None:
    import torch

    from meshloc.datasets import Dataset
    from meshloc.evaluation.ablation import AblationSpec, run_ablation
    from meshloc.mapping import MapConfig, build_map
    from localize import toufeng_roads

    if not (TOUFENG / "dataset.json").is_file():
        print(f"skipped: {TOUFENG} not found")
        return
    torch.set_num_threads(1)
    t0, load0 = time.perf_counter(), os.getloadavg()[0]
    _, map_dir, abl = seed_dirs("toufeng", args.store_bits)
    ds = Dataset.load(TOUFENG)
    prior = ds.priors[ds.queries[0].name]
    map_dir.parent.mkdir(parents=True, exist_ok=True)
    roads = toufeng_roads(map_dir.parent / "grid.osm", ds.frame, prior.local_xyz[:2])
    # benchmarks/localize.py's map (10 m grid around the prior, 80 m up, pitch -60 deg) at the
    # quarter-resolution camera of scripts/odm_toufeng.sh, to keep the build short
    cfg = MapConfig(sampler="road", roads=str(roads), spacing=10.0, yaws=8, height=80.0, pitch=-60.0,
                    camera="PINHOLE 342 228 216.2514065 216.2514065 171.0 114.0", descriptor="vlad-xfeat",
                    descriptor_options={"n_clusters": 32, "pca_dim": 128, "input_size": [336, 224]}, fit_views=96, **store_bits(args))
    m = build_map(TOUFENG, map_dir, cfg, resume=True, progress=False, log=print)
    for it in (1, 2):
        spec = AblationSpec(strategies=args.strategies, matchers=args.matchers, base=record_base("city", threads=1,
                            refine={"iterations": it}), match_images=False)
        res = run_ablation(m, TOUFENG, abl.parent / f"ablation_it{it}", spec, progress=True, report=False, log=print)
        print(res.table.to_markdown())
    write_run_info(abl.parent, t0, load0, args)


# ---------------------------------------------------------------------------------- offline
def load_rows(seed: str, bits: int | None = None) -> list[dict]:
    """Every run's results of one seed (or toufeng) with their errors against the ground truth."""
    from meshloc.datasets import Dataset
    from meshloc.datasets.results import read_results

    city, _, abl = seed_dirs(seed, bits)
    ds = Dataset.load(TOUFENG if seed == "toufeng" else city, require_images=False)
    folders = sorted((abl.parent).glob("ablation*/runs/*")) if seed == "toufeng" else sorted((abl / "runs").glob("*"))
    rows = []
    for f in folders:
        strategy, matcher = f.name.split("__")
        it = 2 if "-it2" in strategy else 1
        strategy = strategy.replace("-it2", "")
        for r in read_results(f):
            gt = ds.gt.get(r.name)
            if gt is None:
                continue
            err = r.pose.error(gt) if r.pose is not None else (float("inf"), float("inf"))
            rows.append({"seed": seed, "strategy": strategy, "matcher": matcher, "it": it, "result": r,
                         "t_m": err[0], "r_deg": err[1], "prior": ds.priors.get(r.name)})
    return rows


def decide(row: dict, verify_cfg, min_confidence=None, models=None) -> tuple[bool, str | None, float | None]:
    """(ok after verification, reason, confidence) of one recorded row."""
    from meshloc.localization.confidence import confidence
    from meshloc.localization.verify import confidence_features, heading_difference, verdict

    r = row["result"]
    if r.status != "ok":
        return False, r.reason, None
    ev = measured_evidence(row, verify_cfg.rerender_match if verify_cfg.rerender else None)
    if ev is None:
        return True, None, None
    prior = row.get("prior")
    if ev.heading_diff_deg is None and prior is not None and prior.local_yaw_deg is not None \
            and prior.heading_acc_deg:  # recorded before the heading evidence: what the localizer computes
        ev.heading_diff_deg = heading_difference(r.pose, prior.local_yaw_deg, verify_cfg.heading_max_pitch_deg)
        ev.heading_acc_deg = None if ev.heading_diff_deg is None else float(prior.heading_acc_deg)
    why = verdict(ev, verify_cfg)
    conf = confidence(confidence_features(ev), models)
    if why is None and min_confidence is not None and conf is not None and conf < min_confidence:
        why = f"low confidence: {conf:.2f} < {min_confidence:g}"
    return why is None, why, conf


def measured_evidence(row: dict, rerender: str | None):
    """The recorded evidence of an ok row as a localizer whose re-render counts the ``rerender``
    match (None: no re-render) would have measured it. A row may hold both matches; a matcher
    without a cheaper match has only its own, counted as the full one in every mode."""
    from meshloc.localization.verify import evidence_from_funnel

    r = row["result"]
    ev = evidence_from_funnel(r.n_inliers, r.funnel)
    if ev is None:
        return None
    cheap = has_cheap_match(row["matcher"])
    if cheap and rerender in ("cheap", "both") and ev.rr_cheap_agree is None and ev.rr_agree is not None:
        raise SystemExit(f"seed {row['seed']} {row['strategy']}/{row['matcher']}/{r.name}: recorded without the "
                         "cheap re-render match; rerun `benchmarks/verification.py run`")
    if rerender is None or (rerender == "cheap" and cheap):
        ev.rr_agree = ev.rr_matches = None
    if rerender in (None, "full") or not cheap:
        ev.rr_cheap_agree = ev.rr_cheap_matches = None
    return ev


def has_cheap_match(matcher: str) -> bool:
    from meshloc.features import matcher_class

    return bool(matcher_class(matcher).has_cheap_match)


def rr_key(rerender: str) -> str:
    """The VerifyConfig threshold of the re-render check that counts the ``rerender`` match."""
    return "rerender_min_ratio" if rerender == "full" else "rerender_cheap_min_ratio"


def within(row: dict, th=LAST) -> bool:
    return row["t_m"] <= th[0] and row["r_deg"] <= th[1]


def summarize(rows: list[dict], verify_cfg, min_confidence=None) -> dict:
    """Per (strategy, matcher, it): n, recall and wrong fixes before / after, rejected reasons."""
    out: dict = {}
    for row in rows:
        key = f"{row['strategy']} | {row['matcher']} | it{row['it']}"
        s = out.setdefault(key, {"n": 0, "ok_before": 0, "within_before": 0, "wrong_before": 0, "ok_after": 0,
                                 "within_after": 0, "wrong_after": 0, "rejected": {}})
        s["n"] += 1
        before = row["result"].status == "ok"
        after, why, _ = decide(row, verify_cfg, min_confidence)
        w = within(row)
        s["ok_before"] += before
        s["within_before"] += before and w
        s["wrong_before"] += before and not w
        s["ok_after"] += after
        s["within_after"] += after and w
        s["wrong_after"] += after and not w
        if before and not after:
            k = why.split(":")[1].strip() if why.startswith("verification failed") else why.split(":")[0]
            tag = "right" if w else "wrong"
            s["rejected"][f"{k} ({tag})"] = s["rejected"].get(f"{k} ({tag})", 0) + 1
    return out


def grid_candidates(rerender: str = "full"):
    """The thresholds searched (each check alone and in the combinations that can pay); the
    re-render check counts the ``rerender`` ("full" or "cheap") match. With "cheap", matchers
    without a cheaper match keep the shipped full threshold (they have no other match)."""
    from meshloc.localization.config import CITY_VERIFY
    from meshloc.localization.verify import VerifyConfig

    fixed = {} if rerender == "full" else {"rerender_min_ratio": CITY_VERIFY.rerender_min_ratio}
    priors = [(None, 0.0)] + [(k, m) for k in (3.0, 4.0, 5.0) for m in (10.0, 15.0, 20.0, 30.0)]
    for (ps, pm), rr, cov, ir, lfr in itertools.product(priors, (None, 0.3, 0.5, 0.7, 0.8, 0.9),
                                                        (None, 0.1, 0.15, 0.2, 0.25, 0.3),
                                                        (None, 0.5, 0.6, 0.7),
                                                        (None, 0.8, 1.0)):
        yield VerifyConfig(prior_sigmas=ps, prior_min_m=pm, rerender=True, rerender_match=rerender, **fixed, **{rr_key(rerender): rr},
                           min_coverage=cov, min_inlier_ratio=ir, lfr_max_second_ratio=lfr)


FEATURES = {  # name -> (evidence -> value), for the distributions of right and wrong fixes
    "n_inliers": lambda e: e.n_inliers, "inlier_ratio": lambda e: e.inlier_ratio, "coverage": lambda e: e.coverage,
    "reproj_px": lambda e: e.reproj_px, "prior_dist_m": lambda e: e.prior_dist_m, "prior_z": lambda e: e.prior_z,
    "rr_ratio": lambda e: e.rr_ratio, "rr_agree_share": lambda e: None if not e.rr_matches else e.rr_agree / e.rr_matches,
    "rr_cheap_ratio": lambda e: e.rr_cheap_ratio,
    "rr_cheap_agree_share": lambda e: None if not e.rr_cheap_matches else e.rr_cheap_agree / e.rr_cheap_matches,
    "lfr_second_ratio": lambda e: e.lfr_second_ratio, "round_shift_m": lambda e: e.round_shift_m,
}


def feature_table(oks: list[dict], evs: list) -> dict:
    """Per feature: every wrong fix's value (with its run) and the right fixes' percentiles."""
    import numpy as np

    out = {}
    for name, fn in FEATURES.items():
        right = [fn(ev) for (ev, w) in evs if w and ev is not None and fn(ev) is not None]
        wrong = [(round(float(fn(ev)), 3), f"{r['strategy']}/{r['matcher']}/{r['result'].name}")
                 for r, (ev, w) in zip(oks, evs) if not w and ev is not None and fn(ev) is not None]
        pct = {f"p{q}": float(np.percentile(right, q)) for q in (1, 5, 10, 50, 90, 95, 99)} if right else {}
        out[name] = {"right": pct, "n_right": len(right), "wrong": sorted(wrong)}
        print(f"{name:>16}: right " + " ".join(f"{k} {v:.3g}" for k, v in pct.items())
              + f" | wrong {[v for v, _ in sorted(wrong)]}")
    return out


def check_values(ev, cfg) -> dict[str, float]:
    """Per check that is on and measurable: its value over its threshold, oriented so that the
    check passes at >= 1 (what :func:`~meshloc.localization.verify.verdict` decides, as a ratio)."""
    u = {}
    if cfg.prior_sigmas is not None and ev.prior_z is not None:
        u["prior"] = max(cfg.prior_sigmas * ev.prior_acc_m, cfg.prior_min_m) / max(ev.prior_dist_m, 1e-9)
    if cfg.min_inlier_ratio is not None:
        u["inlier ratio"] = ev.inlier_ratio / cfg.min_inlier_ratio
    if cfg.min_coverage is not None:
        u["coverage"] = ev.coverage / cfg.min_coverage
    if cfg.rerender_min_ratio is not None and ev.rr_ratio is not None:
        u["re-render"] = ev.rr_ratio / cfg.rerender_min_ratio
    if cfg.rerender_cheap_min_ratio is not None and ev.rr_cheap_ratio is not None:
        u["re-render (cheap)"] = ev.rr_cheap_ratio / cfg.rerender_cheap_min_ratio
    if cfg.lfr_max_second_ratio is not None and ev.lfr_second_ratio is not None:
        u["lfr margin"] = cfg.lfr_max_second_ratio / max(ev.lfr_second_ratio, 1e-9)
    return u


def robustness(evs, cfg) -> tuple[int, float]:
    """(redundancy, margin) of a configuration on the development fixes.

    redundancy: over the wrong fixes, how many checks refuse each, counted up to 2 (with 2, one
    check missing a wrong fix on another seed does not yet let it through). margin: the
    smallest factor by which a kept right fix clears, or a refused wrong fix misses, a threshold."""
    red, margin = 0, float("inf")
    for ev, w in evs:
        if ev is None:
            continue
        u = check_values(ev, cfg)
        if w and all(v >= 1 for v in u.values()):
            margin = min([margin] + list(u.values()))
        elif not w:
            refused = [v for v in u.values() if v < 1]
            red += min(len(refused), 2)
            margin = min([margin] + [1 / max(v, 1e-9) for v in refused])
    return red, margin


MIN_MARGIN = 1.25  # a threshold closer than this factor to a development fix is fitted to it


def choose(args) -> None:
    """Zero wrong fixes on the development seeds at the highest recall; ties: thresholds at least
    :data:`MIN_MARGIN` from every development fix, then the most wrong fixes refused twice, then
    the widest margin, then fewer checks."""
    if args.rerender is None:
        from meshloc.localization.config import CITY_VERIFY

        args.rerender = "full" if CITY_VERIFY.rerender_match == "full" else "cheap"
    rows = [r for s in args.dev for r in load_rows(s)]
    oks = [r for r in rows if r["result"].status == "ok"]
    n_wrong0 = sum(not within(r) for r in oks)
    print(f"development seeds {args.dev}: {len(rows)} run-queries, {len(oks)} ok, {n_wrong0} wrong before; "
          f"re-render match: {args.rerender}")
    from meshloc.localization.verify import verdict

    evs = [(measured_evidence(r, args.rerender), within(r)) for r in oks]
    doc_features = feature_table(oks, evs)
    scored = []
    for cfg in grid_candidates(args.rerender):
        kept = [w for ev, w in evs if ev is None or verdict(ev, cfg) is None]
        wrong = sum(not w for w in kept)
        right = len(kept) - wrong
        n_checks = sum(v is not None for v in (cfg.prior_sigmas, cfg.rerender_min_ratio, cfg.rerender_cheap_min_ratio,
                                               cfg.min_coverage, cfg.min_inlier_ratio, cfg.lfr_max_second_ratio))
        red, margin = robustness(evs, cfg) if wrong == 0 else (0, 0.0)
        scored.append((wrong, -right, margin < MIN_MARGIN, -red, -round(margin, 3), n_checks, cfg))
    scored.sort(key=lambda t: t[:6])
    right0 = len(oks) - n_wrong0
    doc = {"dev": args.dev, "rerender_match": args.rerender, "n_run_queries": len(rows), "ok_before": len(oks), "wrong_before": n_wrong0,
           "right_before": right0, "features": doc_features, "best": []}
    for wrong, neg_right, _, neg_red, neg_margin, n_checks, cfg in scored[:15]:
        d = {k: v for k, v in dataclasses.asdict(cfg).items() if k in RECORD or k == "prior_min_m"}
        print(f"wrong {wrong} right {-neg_right}/{right0} redundancy {-neg_red} margin {-neg_margin:.2f} "
              f"checks {n_checks}: { {k: v for k, v in d.items() if v is not None and k != 'rerender'} }")
        doc["best"].append({"wrong": wrong, "right": -neg_right, "redundancy": -neg_red, "margin": -neg_margin,
                            "checks": n_checks, "verify": d})
    # each check alone, at the strictest value that still keeps 95 % of the right fixes
    singles = {}
    for name, values in ((rr_key(args.rerender), (0.3, 0.5, 0.7, 0.8, 0.9)), ("min_coverage", (0.1, 0.15, 0.2, 0.25, 0.3)),
                         ("min_inlier_ratio", (0.5, 0.6, 0.7)), ("lfr_max_second_ratio", (0.8, 1.0)),
                         ("prior_sigmas", (3.0, 5.0)), ("max_round_shift_m", (0.5, 1.0, 2.0))):
        from meshloc.localization.verify import VerifyConfig

        for v in values:
            cfg = VerifyConfig(**{name: v}, prior_min_m=10.0 if name == "prior_sigmas" else 0.0,
                               rerender_match=args.rerender)
            kept = [r for r in oks if decide(r, cfg)[0]]
            wrong = sum(not within(r) for r in kept)
            singles[f"{name}={v:g}"] = {"wrong": wrong, "right": len(kept) - wrong}
            print(f"  alone {name}={v:g}: wrong {wrong} right {len(kept) - wrong}/{right0}")
    doc["singles"] = singles
    path = WORK / f"choose_{args.rerender}.json"
    write_json_atomic(path, doc)
    print(f"wrote {path}")


def report(args) -> None:
    from meshloc.localization.config import PRESETS, LocalizerConfig

    cfg = LocalizerConfig.from_dict(PRESETS["city"])
    seeds = list(args.dev) + list(args.seeds) + (["toufeng"] if args.toufeng else [])
    doc = {"command": "python benchmarks/verification.py report --seeds " + ",".join(args.seeds)
                      + (" --toufeng" if args.toufeng else "") + (" --dev " + ",".join(args.dev) if args.dev else "")
                      + (f" --store-bits {args.store_bits}" if args.store_bits is not None else ""),
           "store_bits": args.store_bits,
           # development seeds chose the thresholds: shown for completeness, not as evidence
           "roles": {**{s: "development" for s in args.dev}, **{s: "reported" for s in seeds if s not in args.dev}},
           "verify": dataclasses.asdict(cfg.verify), "min_confidence": cfg.min_confidence,
           "load_avg": list(os.getloadavg()), "threshold": list(LAST), "seeds": {}}
    chosen = WORK / f"choose_{'full' if cfg.verify.rerender_match == 'both' else cfg.verify.rerender_match}.json"
    if chosen.is_file():  # how the thresholds were chosen (development seeds, not reported below)
        c = json.loads(chosen.read_text())
        doc["choose"] = {k: c.get(k) for k in ("dev", "rerender_match", "n_run_queries", "ok_before", "wrong_before",
                                               "features", "singles")}
        doc["choose"]["best"] = c["best"][:5]
    for s in seeds:
        rows = load_rows(s, args.store_bits)
        summ = summarize(rows, cfg.verify, cfg.min_confidence)
        doc["seeds"][s] = summ
        doc.setdefault("totals", {})[s] = {k: sum(v[k] for v in summ.values()) for k in
                                            ("n", "within_before", "within_after", "wrong_before", "wrong_after")}
        info = seed_dirs(s, args.store_bits)[2].parent / "run_info.json"
        doc.setdefault("runs", {})[s] = json.loads(info.read_text()) if info.is_file() else None
        print(f"\n{s}: strategy | matcher | rounds -> recall (5 m, 10°) before / after, wrong before / after")
        for k, v in summ.items():
            print(f"  {k:45s} {v['within_before']:2d}/{v['n']} -> {v['within_after']:2d}/{v['n']}   "
                  f"wrong {v['wrong_before']} -> {v['wrong_after']}   {v['rejected'] or ''}")
    path = RESULTS / ("verification.json" if args.store_bits is None else f"verification_bits{args.store_bits}.json")
    write_json_atomic(path, doc)
    print(f"wrote {path}")


def grid_args(p) -> None:
    # a smaller grid keeps one benchmark command short on a small machine (the README says which ran)
    p.add_argument("--strategies", default=",".join(STRATEGIES))
    p.add_argument("--matchers", default=",".join(MATCHERS))
    bits_arg(p)


def bits_arg(p) -> None:
    p.add_argument("--store-bits", type=int, default=None, choices=range(2, 9), metavar="B",
                   help="feature-store bits of the maps (default: MapConfig's), in out/bench_verify/bits<B>/")


def store_bits(args) -> dict:
    """MapConfig overrides for ``--store-bits``."""
    return {} if args.store_bits is None else {"local_descriptor_bits": args.store_bits}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("run")
    p.add_argument("--seeds", default="3,4")
    grid_args(p)
    grid_args(sub.add_parser("toufeng"))
    p = sub.add_parser("choose")
    p.add_argument("--dev", default="3,4")
    p.add_argument("--rerender", choices=("full", "cheap"), default=None,
                   help="which recorded re-render match the re-render check counts (default: the city preset's)")
    p = sub.add_parser("report")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--toufeng", action="store_true")
    p.add_argument("--dev", default="", help="development seeds to list too (marked as such)")
    bits_arg(p)
    args = ap.parse_args()
    for k in ("seeds", "dev", "strategies", "matchers"):
        if hasattr(args, k):
            setattr(args, k, [s for s in getattr(args, k).split(",") if s])
    {"run": run_seeds, "toufeng": toufeng_run, "choose": choose, "report": report}[args.cmd](args)


if __name__ == "__main__":
    main()

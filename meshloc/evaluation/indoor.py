"""The indoor evaluation protocol on a ZInD tour: folds, texturing, perspective crops, metrics.

For each of ``folds`` random folds of the panoramas:

1. texture the floor's mesh from the panoramas of the *other* folds
   (:func:`meshloc.meshes.colorize.colorize` with ``exclude`` = this fold; surfaces no other
   panorama sees keep their label colour), or keep the label colours (``texture="labels"``);
2. build the panorama database of the textured mesh (:func:`~.database.build_database`);
3. cut ``crops`` perspective crops out of every panorama of the fold: random yaw, pitch and
   roll uniform in +-``max_tilt_deg``, horizontal FoV ``fov_deg``; the ground truth is the
   panorama's pose turned by the crop's rotation;
4. localize every crop (:class:`~.localize.IndoorLocalizer`) with gravity (the crop's pitch
   and roll) known or not, and keep the pose of every stage.

A query's room is *textured* when some panorama of another fold lies in the same room; else
its room is textured only by what other panoramas see through doors and openings, and the
method works mostly from the layout.

The report has, per stage ("retrieval", "rerank", "refine") and per subset ("all",
"textured", "untextured"), :meth:`meshloc.evaluation.metrics.Metrics.to_json` (the outdoor
``evaluate`` keys) for :data:`THRESHOLDS`, plus ``errors`` (min / max / mean / median
translation in cm and rotation in degrees, over the queries with a pose), ``by_ambiguity``
and ``by_margin`` (the same per tertile of A(v) and of cos(v) - A(v)) and ``qps`` (queries per second of the cumulative pipeline).
"""

from __future__ import annotations

import csv
import io
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.evaluation.metrics import evaluate
from meshloc.util.images import read_rgb  # also imported from here by meshloc.panoramic and benchmarks
from meshloc.indoor.database import DatabaseConfig, build_database, camera_height_from_poses, regions_from_zind
from meshloc.indoor.localize import STAGES, IndoorLocalizer, IndoorResult, LocalizeConfig
from meshloc.geometry.pose import Pose

# (metres, degrees): 10 cm / 50 cm / 1 m, each with 5 deg, 10 deg and no rotation bound (180).
THRESHOLDS: tuple[tuple[float, float], ...] = tuple((m, d) for m in (0.1, 0.5, 1.0) for d in (5.0, 10.0, 180.0))
SUBSETS = ("all", "textured", "untextured")
TEXTURES = ("colorize", "labels")
QUERY_KINDS = ("crops", "panoramas")  # panoramas: meshloc.evaluation.panoramas.run_panorama_eval
REPORT_JSON = "report.json"
REPORT_MD = "report.md"
PER_QUERY_CSV = "per_query.csv"


@dataclass(frozen=True)
class EvalConfig:
    folds: int = 4
    crops: int = 4  # perspective crops per panorama
    fov_deg: float = 90.0
    crop_width: int = 320
    crop_height: int = 240
    max_tilt_deg: float = 10.0  # pitch and roll uniform in +- this
    seed: int = 0
    queries: str = "crops"
    gravity: bool = True  # give the localizer the crop's pitch and roll (an IMU's gravity)
    texture: str = "colorize"
    texel_size_m: float = 0.04
    source_width: int = 1024  # panoramas are downsampled to this width for texturing
    database: DatabaseConfig = field(default_factory=DatabaseConfig)
    localize: LocalizeConfig = field(default_factory=LocalizeConfig)
    max_queries_per_fold: int | None = None  # smoke runs

    def __post_init__(self) -> None:
        problems = []
        if self.folds < 2:
            problems.append(f"folds must be >= 2, got {self.folds}")
        if self.crops < 1:
            problems.append(f"crops must be >= 1, got {self.crops}")
        if not 1 <= self.fov_deg < 179:
            problems.append(f"fov must be in [1, 179) degrees, got {self.fov_deg}")
        if self.queries not in QUERY_KINDS:
            problems.append(f"queries must be one of {', '.join(QUERY_KINDS)}, got {self.queries!r}")
        if self.texture not in TEXTURES:
            problems.append(f"texture must be one of {', '.join(TEXTURES)}, got {self.texture!r}")
        if not 0 <= self.max_tilt_deg <= 45:
            problems.append(f"max_tilt_deg must be in [0, 45], got {self.max_tilt_deg}")
        if problems:
            raise ValueError("EvalConfig: " + "; ".join(problems))

    def to_json(self) -> dict:
        d = asdict(self)
        d["database"] = self.database.to_json()
        return d


@dataclass(frozen=True, eq=False)
class Crop:
    """One perspective query cut out of a panorama, with its ground truth."""

    name: str
    pano: str
    room_id: str
    image: np.ndarray
    camera: Camera
    pose: Pose
    pitch_deg: float
    roll_deg: float


# ---------------------------------------------------------------------------- queries
def perspective_crop(pano: np.ndarray, pano_camera: Camera, pano_pose: Pose, camera: Camera, pose: Pose,
                     supersample: int = 2) -> np.ndarray:
    """Resample an equirectangular image into a pinhole view at ``pose`` (same centre).

    Sampled at ``supersample`` times the resolution and area-averaged (no aliasing from a
    sharp 2048-pixel panorama).
    """
    big = camera.scaled(camera.width * supersample, camera.height * supersample) if supersample > 1 else camera
    rays = big.rays().reshape(-1, 3)
    d_pano = (rays @ pose.R) @ pano_pose.R.T  # camera -> world -> panorama camera
    uv, _ = pano_camera.project(d_pano)
    mx = (uv[:, 0] - 0.5).astype(np.float32).reshape(big.height, big.width)
    my = np.clip(uv[:, 1] - 0.5, 0, pano_camera.height - 1).astype(np.float32).reshape(big.height, big.width)
    out = cv2.remap(pano, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    if supersample > 1:
        out = cv2.resize(out, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    return out


def make_crops(pano_image: np.ndarray, pano, config: EvalConfig, rng: np.random.Generator) -> list[Crop]:
    """``config.crops`` random crops of one :class:`~meshloc.datasets.zind.ZindPano`."""
    cam = Camera.from_fov(config.crop_width, config.crop_height, config.fov_deg)
    pcam = Camera.equirectangular(pano_image.shape[1], pano_image.shape[0])
    out = []
    stem = Path(pano.name).stem
    for k in range(config.crops):
        yaw = float((pano.yaw_deg + rng.uniform(0, 360)) % 360)
        pitch, roll = (float(v) for v in rng.uniform(-config.max_tilt_deg, config.max_tilt_deg, 2))
        pose = Pose.from_yaw_pitch(pano.center, yaw, pitch, roll)
        img = perspective_crop(pano_image, pcam, pano.pose, cam, pose)
        out.append(Crop(f"{stem}_crop{k}", pano.name, pano.room_id, img, cam, pose, pitch, roll))
    return out


def fold_split(names: Sequence[str], folds: int, seed: int) -> list[list[str]]:
    """Random, balanced folds: a seeded permutation dealt round-robin."""
    perm = np.random.default_rng(seed).permutation(len(names))
    return [[names[i] for i in sorted(perm[k::folds])] for k in range(folds)]


# ---------------------------------------------------------------------------- texturing
def texture_scene(scene, panos, images: dict[str, np.ndarray], exclude: set[str], config: EvalConfig):
    """(scene, note, stats) textured from the non-excluded panoramas, or the label colours."""
    if config.texture == "labels":
        return scene, "label colours (texture=labels)", {}
    try:
        from meshloc.meshes.colorize import colorize
    except ImportError as e:  # the colorize module is optional here
        return scene, f"label colours (meshloc.meshes.colorize unavailable: {e})", {}
    srcs = []
    for p in panos:
        img = images[p.name]
        w = config.source_width
        small = cv2.resize(img, (w, w // 2), interpolation=cv2.INTER_AREA) if img.shape[1] > w else img
        srcs.append((small, Camera.equirectangular(small.shape[1], small.shape[0]), p.pose, p.name))
    tex, stats = colorize(scene, srcs, mode="texture", texel_size_m=config.texel_size_m, exclude=exclude)
    return tex, f"colorize(texture, {config.texel_size_m} m texels, other folds' panoramas)", stats.summary()


# ---------------------------------------------------------------------------- metrics
def error_summary(t_m: Sequence[float], r_deg: Sequence[float]) -> dict:
    """min / max / mean / median of finite translation (cm) and rotation (deg) errors."""
    t = np.asarray([x for x in t_m if math.isfinite(x)]) * 100
    r = np.asarray([x for x in r_deg if math.isfinite(x)])

    def s(a: np.ndarray, nd: int) -> dict:
        if len(a) == 0:
            return {"min": None, "max": None, "mean": None, "median": None}
        return {"min": round(float(a.min()), nd), "max": round(float(a.max()), nd),
                "mean": round(float(a.mean()), nd), "median": round(float(np.median(a)), nd)}

    return {"n": int(len(t)), "t_cm": s(t, 1), "r_deg": s(r, 2)}


def _stage_block(results, gt: dict[str, Pose], times: float) -> dict:
    m = evaluate(results, gt, THRESHOLDS)
    errs = [e for e in m.errors]
    block = m.to_json()
    block["errors"] = error_summary([e.t_m for e in errs], [e.r_deg for e in errs])
    block["qps"] = round(len(results) / times, 3) if times > 0 else None
    return block


def ambiguity_bins(values: Sequence[float | None]) -> tuple[float, float] | None:
    """Tertile edges of the known ambiguity values (None when fewer than 3)."""
    v = np.asarray([x for x in values if x is not None], np.float64)
    if len(v) < 3:
        return None
    return float(np.quantile(v, 1 / 3)), float(np.quantile(v, 2 / 3))


@dataclass(eq=False)
class QueryRecord:
    crop: Crop
    fold: int
    textured: bool
    result: IndoorResult
    gt_rank: int | None  # retrieval rank of the first hypothesis within 0.5 m / 10 deg of the truth


def gt_rank(result: IndoorResult, gt: Pose, t_m: float = 0.5, r_deg: float = 10.0) -> int | None:
    for i, h in enumerate(result.hypotheses):
        dt, dr = gt.error(h.pose(result.pitch_deg, result.roll_deg))
        if dt <= t_m and dr <= r_deg:
            return i
    return None


def _strata(records: Sequence[QueryRecord], stage: str, value: Callable[[QueryRecord], float | None]) -> dict:
    """Recall and errors of ``stage`` per tertile of ``value`` (queries where it is known)."""
    vals = {r.crop.name: value(r) for r in records}
    edges = ambiguity_bins(list(vals.values()))
    if edges is None:
        return {}
    strata = {}
    for i, nm in enumerate(("low", "mid", "high")):
        lo = -np.inf if i == 0 else edges[i - 1]
        hi = np.inf if i == 2 else edges[i]
        sel = [r for r in records if vals[r.crop.name] is not None and lo < vals[r.crop.name] <= hi]
        if not sel:
            continue
        m = evaluate([r.result.query_result(stage) for r in sel], {r.crop.name: r.crop.pose for r in sel}, THRESHOLDS)
        strata[nm] = {"range": [None if not math.isfinite(lo) else round(lo, 4),
                                None if not math.isfinite(hi) else round(hi, 4)],
                      "n": len(sel), "recall": m.to_json()["recall"],
                      "errors": error_summary([e.t_m for e in m.errors], [e.r_deg for e in m.errors])}
    return strata


def summarize(records: Sequence[QueryRecord]) -> dict:
    """The stage x subset blocks, ambiguity strata and QPS (see the module notes)."""
    out: dict = {"stages": {}, "by_ambiguity": {}, "by_margin": {}, "funnel": {}}
    stage_keys = {"retrieval": ("describe", "retrieve"), "rerank": ("describe", "retrieve", "rerender", "rerank"),
                  "refine": ("describe", "retrieve", "rerender", "rerank", "pose_refine")}
    for stage in STAGES:
        out["stages"][stage] = {}
        for subset in SUBSETS:
            sel = [r for r in records if subset == "all" or (r.textured == (subset == "textured"))]
            if not sel:
                out["stages"][stage][subset] = None
                continue
            res = [r.result.query_result(stage) for r in sel]
            gt = {r.crop.name: r.crop.pose for r in sel}
            t = sum(sum(r.result.times.get(k, 0.0) for k in stage_keys[stage]) for r in sel)
            out["stages"][stage][subset] = _stage_block(res, gt, t)
        for key, value in (("by_ambiguity", lambda r: r.result.ambiguity),
                           ("by_margin", lambda r: r.result.ambiguity_margin)):
            strata = _strata(records, stage, value)
            if strata:
                out[key][stage] = strata
    ranks = [r.gt_rank for r in records]
    k = max((len(r.result.hypotheses) for r in records), default=0)
    out["funnel"] = {"gt_in_topk": round(float(np.mean([x is not None for x in ranks])), 4) if ranks else None,
                     "gt_top1_retrieval": round(float(np.mean([x == 0 for x in ranks])), 4) if ranks else None,
                     "top_k": k}
    return out


# ---------------------------------------------------------------------------- report
def markdown_report(report: dict) -> str:
    """The side-by-side table of the stages, per subset, plus the ambiguity strata."""
    lines = []
    cfg = report["config"]
    lines.append(f"# Indoor evaluation: {report['tour']}")
    lines.append("")
    lines.append(f"{report['n_queries']} perspective crops ({cfg['crops']} per panorama, FoV {cfg['fov_deg']:g}°, "
                 f"{cfg['crop_width']}x{cfg['crop_height']}, pitch/roll within ±{cfg['max_tilt_deg']:g}°, gravity "
                 f"{'known' if cfg['gravity'] else 'unknown'}), {cfg['folds']} folds, seed {cfg['seed']}; database "
                 f"spacing {cfg['database']['spacing']} m, {report['db_views_mean']:.0f} panoramas per fold; "
                 f"texture: {report['texture']}.")
    lines.append("")
    ths = [tuple(t) for t in THRESHOLDS]

    def th_name(m: float, d: float) -> str:
        return f"{m * 100:g} cm" + ("" if d >= 180 else f", {d:g}°")

    header = ["stage", "subset", "n"] + [th_name(*t) for t in ths] + ["median t (cm)", "median R (°)",
                                                                     "mean t (cm)", "max t (cm)", "QPS"]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "|".join(["---"] * 3 + ["---:"] * (len(header) - 3)) + "|")
    for subset in SUBSETS:
        for stage in STAGES:
            b = report["stages"][stage].get(subset)
            if b is None:
                continue
            rec = [f"{100 * r:.1f}" if r is not None else "n/a" for r in b["recall"]]
            e = b["errors"]

            def f(v, nd=1):
                return "n/a" if v is None else f"{v:.{nd}f}"

            lines.append("| " + " | ".join([stage, subset, str(b["n_queries"])] + rec +
                                           [f(e["t_cm"]["median"]), f(e["r_deg"]["median"], 2), f(e["t_cm"]["mean"]),
                                            f(e["t_cm"]["max"]), f(b["qps"], 2)]) + " |")
    lines.append("")
    lines.append("Recall in % of the queries (no_fix counts as a failure); errors over the queries with a pose.")
    lines.append("")
    i50, i1 = ths.index((0.5, 10.0)), ths.index((1.0, 10.0))
    for key, title in (("by_ambiguity", "ambiguity A(v) (highest circular-descriptor similarity at a distinct "
                                        "place, > 1 m away)"),
                       ("by_margin", "margin cos(v) - A(v) (how much better the chosen place explains the query)")):
        if not report.get(key, {}).get("refine"):
            continue
        lines.append(f"Errors by tertile of the {title}:")
        lines.append("")
        lines.append("| stage | tertile | range | n | 50 cm, 10° | 1 m, 10° | median t (cm) | median R (°) |")
        lines.append("|---|---|---|---:|---:|---:|---:|---:|")
        for stage in STAGES:
            for nm, s in report[key].get(stage, {}).items():
                e = s["errors"]
                rng = f"({s['range'][0]}, {s['range'][1]}]"
                med_t = "n/a" if e["t_cm"]["median"] is None else f"{e['t_cm']['median']:.1f}"
                med_r = "n/a" if e["r_deg"]["median"] is None else f"{e['r_deg']['median']:.2f}"
                lines.append(f"| {stage} | {nm} | {rng} | {s['n']} | {100 * s['recall'][i50]:.1f} | "
                             f"{100 * s['recall'][i1]:.1f} | {med_t} | {med_r} |")
        lines.append("")
    fn = report.get("funnel", {})
    if fn:
        lines.append(f"Retrieval funnel: a hypothesis within 50 cm / 10° of the truth is in the top-{fn['top_k']} for "
                     f"{100 * fn['gt_in_topk']:.1f} % of the queries and ranked first for "
                     f"{100 * fn['gt_top1_retrieval']:.1f} %.")
        lines.append("")
    st = report.get("stage_seconds_per_query", {})
    if st:
        lines.append("Mean seconds per query and stage: " + ", ".join(f"{k} {v:.3f}" for k, v in st.items()) + ".")
        lines.append("")
    return "\n".join(lines)


def per_query_csv(records: Sequence[QueryRecord]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    head = ["name", "pano", "room_id", "fold", "textured", "ambiguity", "margin", "gt_rank"]
    for s in STAGES:
        head += [f"{s}_t_m", f"{s}_r_deg", f"{s}_status"]
    head.append("refine_reason")
    w.writerow(head)
    for r in records:
        row = [r.crop.name, r.crop.pano, r.crop.room_id, r.fold, int(r.textured),
               "" if r.result.ambiguity is None else f"{r.result.ambiguity:.4f}",
               "" if r.result.ambiguity_margin is None else f"{r.result.ambiguity_margin:.4f}",
               "" if r.gt_rank is None else r.gt_rank]
        for s in STAGES:
            p = r.result.stage_pose(s)
            if p is None:
                row += ["", "", "no_fix"]
            else:
                dt, dr = r.crop.pose.error(p)
                row += [f"{dt:.4f}", f"{dr:.3f}", "ok"]
        row.append((r.result.refined.reason or "") if r.result.refined is not None else "")
        w.writerow(row)
    return buf.getvalue()


def run_indoor_eval(tour_dir: str | Path, out: str | Path, config: EvalConfig = EvalConfig(), *,
                    floor_id: str | None = None, log: Callable[[str], None] = print) -> dict:
    """The whole protocol on one floor of a ZInD tour; writes report.json, report.md, per_query.csv."""
    if config.queries == "panoramas":  # the tour's real panoramas as queries: the panoramic pipeline
        from meshloc.evaluation.panoramas import run_panorama_eval

        return run_panorama_eval(tour_dir, out, config, floor_id=floor_id, log=log)
    import renderers
    from meshloc.datasets.zind import load_zind_tour
    from meshloc.util.files import write_json_atomic, write_text_atomic

    t_start = time.perf_counter()
    floors = load_zind_tour(tour_dir, floors=[floor_id] if floor_id else None)
    floor = max(floors, key=lambda f: len(f.panos)) if floor_id is None else floors[0]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = [p.name for p in floor.panos]
    by_name = {p.name: p for p in floor.panos}
    folds = fold_split(names, config.folds, config.seed)
    images = {p.name: read_rgb(p.image_path) for p in floor.panos}
    height = config.database.height or camera_height_from_poses([p.pose for p in floor.panos])
    db_cfg = replace(config.database, height=height)
    regions = regions_from_zind(floor)
    rng = np.random.default_rng(config.seed)
    records: list[QueryRecord] = []
    fold_info = []
    texture_notes = set()
    for k, fold in enumerate(folds):
        t0 = time.perf_counter()
        others = [p for p in floor.panos if p.name not in fold]
        scene, note, tstats = texture_scene(floor.scene, floor.panos, images, set(fold), config)
        texture_notes.add(note)
        t1 = time.perf_counter()
        renderer = renderers.create(db_cfg.backend, scene)
        db = build_database(scene, regions, db_cfg, renderer=renderer)
        t2 = time.perf_counter()
        loc = IndoorLocalizer(db, scene, config.localize, renderer=renderer)
        crops = [c for n in fold for c in make_crops(images[n], by_name[n], config, rng)]
        if config.max_queries_per_fold is not None:
            crops = crops[:config.max_queries_per_fold]
        textured_rooms = {p.room_id for p in others}
        for c in crops:
            g = (c.pitch_deg, c.roll_deg) if config.gravity else None
            res = loc.localize(c.image, c.camera, gravity=g, name=c.name)
            records.append(QueryRecord(c, k, c.room_id in textured_rooms, res, gt_rank(res, c.pose)))
        t3 = time.perf_counter()
        fold_info.append({"fold": k, "panoramas": fold, "n_queries": len(crops), "db_views": len(db),
                          "texture_s": round(t1 - t0, 2), "db_build_s": round(t2 - t1, 2),
                          "localize_s": round(t3 - t2, 2), "colorize": tstats})
        done = records[-len(crops):] if crops else []
        ok = sum(1 for r in done if (p := r.result.stage_pose("refine")) is not None and r.crop.pose.error(p)[0] <= 0.5)
        log(f"fold {k + 1}/{config.folds}: {len(fold)} panoramas, {len(crops)} queries, database {len(db)} views "
            f"(texture {t1 - t0:.0f} s, build {t2 - t1:.0f} s, localize {t3 - t2:.0f} s); refined within 50 cm: "
            f"{ok}/{len(crops)}")
    summary = summarize(records)
    stage_totals: dict[str, float] = {}
    for r in records:
        for kk, v in r.result.times.items():
            stage_totals[kk] = stage_totals.get(kk, 0.0) + v
    report = {
        "tour": str(tour_dir), "floor": floor.floor_id, "config": config.to_json(),
        "texture": "; ".join(sorted(texture_notes)), "n_queries": len(records),
        "n_textured": sum(r.textured for r in records), "n_untextured": sum(not r.textured for r in records),
        "thresholds": [list(t) for t in THRESHOLDS], "db_views_mean": float(np.mean([f["db_views"] for f in fold_info])),
        **summary,
        "stage_seconds_per_query": {kk: round(v / max(len(records), 1), 4) for kk, v in stage_totals.items()},
        "folds": fold_info, "wall_s": round(time.perf_counter() - t_start, 1),
    }
    write_json_atomic(out / REPORT_JSON, report)
    write_text_atomic(out / REPORT_MD, markdown_report(report))
    write_text_atomic(out / PER_QUERY_CSV, per_query_csv(records))
    return report

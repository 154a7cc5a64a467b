"""The indoor evaluation protocol with perspective crops as queries, on a ZInD tour.

:func:`run_indoor_eval` runs the fold protocol (:func:`meshloc.evaluation.folds.run_folds`: seeded folds of the
panoramas, the mesh textured from the other folds, or its label colours with ``texture="labels"``) and, per fold:

1. builds the panorama database of the textured mesh (:func:`~meshloc.indoor.database.build_database`);
2. cuts ``crops`` perspective crops out of every panorama of the fold: random yaw, pitch and roll uniform in
   +-``max_tilt_deg``, horizontal FoV ``fov_deg``; the ground truth is the panorama's pose turned by the crop's rotation;
3. localizes every crop (:class:`~meshloc.indoor.localize.IndoorLocalizer`) with gravity (the crop's pitch and
   roll) known or not, and keeps the pose of every stage.

A query's room is *textured* when some panorama of another fold lies in the same room; else its room is textured
only by what other panoramas see through doors and openings, and the method works mostly from the layout.

The report has, per stage ("retrieval", "rerank", "refine") and per subset ("all", "textured", "untextured"),
:meth:`meshloc.evaluation.metrics.Metrics.to_json` (the outdoor ``evaluate`` keys) for
:data:`~meshloc.evaluation.folds.THRESHOLDS`, plus ``errors`` (min / max / mean / median translation in cm and
rotation in degrees, over the queries with a pose), ``by_ambiguity`` and ``by_margin`` (the same per tertile of
A(v) and of cos(v) - A(v)) and ``qps`` (queries per second of the cumulative pipeline).

Each query's record is journaled as soon as it is known and ``resume=True`` continues an interrupted run
(:func:`meshloc.evaluation.folds.fold_journal`): the crops are drawn for every fold in order, also for the folds a
resumed run skips, so they are the same crops.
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

from meshloc.datasets.results import QueryResult, result_from_json, result_to_json
from meshloc.evaluation.folds import (
    STAGES, SUBSETS, TEXTURES, THRESHOLDS, Fold, error_summary, fold_journal, fold_report, load_floor, pose_from_json,
    pose_to_json, run_folds, run_key, stage_table, write_fold_report,
)
from meshloc.evaluation.metrics import evaluate
from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.indoor.database import DatabaseConfig, build_database, camera_height_from_poses
from meshloc.indoor.localize import IndoorLocalizer, IndoorLocalizerConfig, IndoorResult
from meshloc.indoor.refine import IndoorRefineConfig
from meshloc.indoor.local import LocalViews
from meshloc.indoor.verify import VerifyConfig
from meshloc.util.presets import build, merge, to_dict

QUERY_KINDS = ("crops", "panoramas")  # panoramas: meshloc.evaluation.panoramas.run_panorama_eval
STAGE_KEYS = {"retrieval": ("describe", "retrieve"), "rerank": ("describe", "retrieve", "rerender", "rerank"),
              "refine": ("describe", "retrieve", "rerender", "rerank", "extract", "local", "pose_refine")}


@dataclass(frozen=True)
class IndoorEvalConfig:
    folds: int = 4
    crops: int = 4  # perspective crops per panorama
    fov_deg: float = 90.0
    # 480 px over 90 deg is near the 2048 px panoramas' own 512 px per 90 deg. On the development seed
    # (1, 2 crops), within 50 cm at the gate: 320 x 240 crops on 4 cm texels from 1024 px panoramas 23 of
    # 64, on 2 cm texels from the full panoramas 30, 480 x 360 crops matched at 480 px 36 (README)
    crop_width: int = 480
    crop_height: int = 360
    max_tilt_deg: float = 10.0  # pitch and roll uniform in +- this
    seed: int = 0
    queries: str = "crops"  # "panoramas": meshloc.evaluation.panoramas.run_panorama_eval
    gravity: bool = True  # give the localizer the crop's pitch and roll (an IMU's gravity)
    texture: str = "colorize"
    texel_size_m: float = 0.02
    source_width: int = 2048  # panoramas are downsampled to this width for texturing (ZInD's are 2048)
    # local views (meshloc.indoor.local): development seed 1 x 2 crops, 31 of 64 within 50 cm, 23 with rings alone, 0 wrong
    database: DatabaseConfig = field(default_factory=lambda: DatabaseConfig(local=LocalViews()))
    # refinement = PnP verified at up to 5 distinct places, gated (thresholds: meshloc.indoor.verify.GateConfig)
    localize: IndoorLocalizerConfig = field(default_factory=lambda: IndoorLocalizerConfig(
        refine=IndoorRefineConfig(mode="verify", verify=VerifyConfig(places=5))))
    # the verification renders coloured per pixel from the nearest of this many of the other folds' panoramas
    # (renderers.projective: off-mesh furniture as a nearby photo saw it) instead of the atlas; 0: the atlas
    projective_sources: int = 0
    # photo colours in "all" PnP rounds and the re-render check, in "pnp" (the check renders the atlas) or "first" round
    projective_rounds: str = "all"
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
        if self.projective_sources < 0 or self.projective_rounds not in ("all", "pnp", "first"):
            problems.append(f"projective_sources must be >= 0 and projective_rounds 'all', 'pnp' or 'first', got "
                            f"{self.projective_sources}, {self.projective_rounds!r}")
        if not 0 <= self.max_tilt_deg <= 45:
            problems.append(f"max_tilt_deg must be in [0, 45], got {self.max_tilt_deg}")
        if problems:
            raise ValueError("IndoorEvalConfig: " + "; ".join(problems))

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


# The named presets of the indoor protocol (plain dicts, see meshloc.util.presets): the README's ZInD figures' settings
PRESETS: dict[str, dict] = {"indoor": to_dict(IndoorEvalConfig())}
# before the 480 px queries (4 cm texels from 1024 px panoramas, 320 x 240 crops matched at 320 px): the earlier figures
PRESETS["indoor-320"] = merge(PRESETS["indoor"], {
    "texel_size_m": 0.04, "source_width": 1024, "crop_width": 320, "crop_height": 240,
    "localize": {"refine": {"verify": {"render_width": 320, "gate": {"min_inliers": 60}}}}})
# experimental: renders coloured from the 4 nearest photos, gate chosen for them on development seeds 1 and 4
# (>= 80 inliers, 0.5x test, no re-render check); 3 wrong fixes on reported seed 0 (README)
PRESETS["indoor-photos"] = merge(PRESETS["indoor"], {"projective_sources": 4, "localize": {"refine": {"verify": {
    "gate": {"min_inliers": 80, "checks": {"rerender": False, "rerender_min_ratio": None}}}}}})
# + the atlas's re-render check, >= 10 agreeing matches (the fewest refusing seed 1's wrong places of >= 40 inliers);
# "-strict": the photos' inliers with margin (>= 100), every place tried (an early stop skipped the 0.5x test; README)
PRESETS["indoor-photos-check"] = merge(PRESETS["indoor"], {"projective_sources": 4, "projective_rounds": "pnp", "localize": {
    "refine": {"verify": {"gate": {"min_inliers": 80, "checks": {"rerender_min_ratio": None, "rerender_min_agree": 10}}}}}})
PRESETS["indoor-photos-strict"] = merge(PRESETS["indoor-photos"], {"localize": {"refine": {"verify": {
    "stop_inliers": 10 ** 6, "gate": {"min_inliers": 100}}}}})


def indoor_config_from_preset(name: str = "indoor", **overrides) -> IndoorEvalConfig:
    """The preset ``name`` with ``overrides`` (nested dicts for ``database`` / ``localize``)."""
    if name not in PRESETS:
        raise ValueError(f"unknown indoor preset {name!r}; expected one of {', '.join(PRESETS)}")
    return build(IndoorEvalConfig, merge(PRESETS[name], overrides))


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


@dataclass(frozen=True)
class CropSpec:
    """Where a crop looks: drawn for every fold up front (cheap), cut only when it is localized."""

    name: str
    pano: str
    yaw_deg: float
    pitch_deg: float
    roll_deg: float


def draw_crops(pano, config: IndoorEvalConfig, rng: np.random.Generator) -> list[CropSpec]:
    """``config.crops`` random views of one :class:`~meshloc.datasets.zind.ZindPano`: yaw uniform,
    pitch and roll uniform in +-``max_tilt_deg`` (three draws per crop, in this order)."""
    out = []
    stem = Path(pano.name).stem
    for k in range(config.crops):
        yaw = float((pano.yaw_deg + rng.uniform(0, 360)) % 360)
        pitch, roll = (float(v) for v in rng.uniform(-config.max_tilt_deg, config.max_tilt_deg, 2))
        out.append(CropSpec(f"{stem}_crop{k}", pano.name, yaw, pitch, roll))
    return out


def cut_crop(pano_image: np.ndarray, pano, spec: CropSpec, config: IndoorEvalConfig) -> Crop:
    cam = Camera.from_fov(config.crop_width, config.crop_height, config.fov_deg)
    pcam = Camera.equirectangular(pano_image.shape[1], pano_image.shape[0])
    pose = Pose.from_yaw_pitch(pano.center, spec.yaw_deg, spec.pitch_deg, spec.roll_deg)
    img = perspective_crop(pano_image, pcam, pano.pose, cam, pose)
    return Crop(spec.name, pano.name, pano.room_id, img, cam, pose, spec.pitch_deg, spec.roll_deg)


def make_crops(pano_image: np.ndarray, pano, config: IndoorEvalConfig, rng: np.random.Generator) -> list[Crop]:
    """``config.crops`` random crops of one :class:`~meshloc.datasets.zind.ZindPano`."""
    return [cut_crop(pano_image, pano, s, config) for s in draw_crops(pano, config, rng)]


# ---------------------------------------------------------------------------- records
def ambiguity_bins(values: Sequence[float | None]) -> tuple[float, float] | None:
    """Tertile edges of the known ambiguity values (None when fewer than 3)."""
    v = np.asarray([x for x in values if x is not None], np.float64)
    if len(v) < 3:
        return None
    return float(np.quantile(v, 1 / 3)), float(np.quantile(v, 2 / 3))


@dataclass(eq=False)
class QueryRecord:
    """One crop's outcome as the report needs it, and as the journal stores it (:meth:`to_json`)."""

    name: str
    pano: str
    room_id: str
    fold: int
    textured: bool
    gt: Pose
    stages: dict[str, QueryResult]  # retrieval / rerank / refine
    gt_rank: int | None  # retrieval rank of the first hypothesis within 0.5 m / 10 deg of the truth
    n_hypotheses: int = 0
    ambiguity: float | None = None  # A(v), see IndoorResult.ambiguity
    margin: float | None = None  # cos(v) - A(v)
    refine_reason: str | None = None
    refine_inliers: int | None = None  # None: no refinement ran
    second_inliers: int | None = None
    refine_places: int | None = None
    times: dict[str, float] = field(default_factory=dict)

    @classmethod
    def from_result(cls, crop: Crop, fold: int, textured: bool, result: IndoorResult) -> "QueryRecord":
        ref = result.refined

        def num(v, kind):  # numpy scalars -> Python (the journal is JSON)
            return None if v is None else kind(v)

        return cls(crop.name, crop.pano, crop.room_id, fold, textured, crop.pose,
                   {s: result.query_result(s) for s in STAGES}, gt_rank(result, crop.pose), len(result.hypotheses),
                   num(result.ambiguity, float), num(result.ambiguity_margin, float),
                   None if ref is None else ref.reason, None if ref is None else int(ref.n_inliers),
                   None if ref is None else int(ref.second_inliers), None if ref is None else int(ref.n_evals),
                   {k: float(v) for k, v in result.times.items()})

    def query_result(self, stage: str) -> QueryResult:
        return self.stages[stage]

    def to_json(self) -> dict:
        d = {k: getattr(self, k) for k in ("name", "pano", "room_id", "fold", "textured", "gt_rank", "n_hypotheses",
                                           "ambiguity", "margin", "refine_reason", "refine_inliers", "second_inliers",
                                           "refine_places", "times")}
        return d | {"gt": pose_to_json(self.gt), "stages": {s: result_to_json(r) for s, r in self.stages.items()}}

    @classmethod
    def from_json(cls, d: dict) -> "QueryRecord":
        return cls(**(d | {"gt": pose_from_json(d["gt"]),
                           "stages": {s: result_from_json(r) for s, r in d["stages"].items()}}))


def gt_rank(result: IndoorResult, gt: Pose, t_m: float = 0.5, r_deg: float = 10.0) -> int | None:
    for i, h in enumerate(result.hypotheses):
        dt, dr = gt.error(h.pose(result.pitch_deg, result.roll_deg))
        if dt <= t_m and dr <= r_deg:
            return i
    return None


def _strata(records: Sequence[QueryRecord], stage: str, value: Callable[[QueryRecord], float | None]) -> dict:
    """Recall and errors of ``stage`` per tertile of ``value`` (queries where it is known)."""
    vals = {r.name: value(r) for r in records}
    edges = ambiguity_bins(list(vals.values()))
    if edges is None:
        return {}
    strata = {}
    for i, nm in enumerate(("low", "mid", "high")):
        lo = -np.inf if i == 0 else edges[i - 1]
        hi = np.inf if i == 2 else edges[i]
        sel = [r for r in records if vals[r.name] is not None and lo < vals[r.name] <= hi]
        if not sel:
            continue
        m = evaluate([r.query_result(stage) for r in sel], {r.name: r.gt for r in sel}, THRESHOLDS)
        strata[nm] = {"range": [None if not math.isfinite(lo) else round(lo, 4),
                                None if not math.isfinite(hi) else round(hi, 4)],
                      "n": len(sel), "recall": m.to_json()["recall"],
                      "errors": error_summary([e.t_m for e in m.errors], [e.r_deg for e in m.errors])}
    return strata


def summarize(records: Sequence[QueryRecord]) -> dict:
    """The stage x subset blocks, ambiguity strata and the retrieval funnel (see the module notes)."""
    out: dict = {"stages": stage_table(records, STAGE_KEYS), "by_ambiguity": {}, "by_margin": {}, "funnel": {}}
    for stage in STAGES:
        for key, value in (("by_ambiguity", lambda r: r.ambiguity), ("by_margin", lambda r: r.margin)):
            strata = _strata(records, stage, value)
            if strata:
                out[key][stage] = strata
    ranks = [r.gt_rank for r in records]
    k = max((r.n_hypotheses for r in records), default=0)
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

    header = ["stage", "subset", "n"] + [th_name(*t) for t in ths] + ["ok", "wrong fixes", "median t (cm)",
                                                                     "median R (°)", "mean t (cm)", "max t (cm)",
                                                                     "QPS"]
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
                                           [str(b.get("n_ok", "")), f"**{b.get('wrong_fixes', 'n/a')}**",
                                            f(e["t_cm"]["median"]), f(e["r_deg"]["median"], 2), f(e["t_cm"]["mean"]),
                                            f(e["t_cm"]["max"]), f(b["qps"], 2)]) + " |")
    lines.append("")
    lines.append("Recall in % of the queries (no_fix counts as a failure); errors over the queries with a pose; "
                 "wrong fixes: ok answers more than 1 m from the truth (only the refine stage is gated: the "
                 "retrieval and re-rank stages answer every query).")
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
    head += ["refine_reason", "refine_inliers", "second_inliers", "refine_places", "status", "reason"]
    w.writerow(head)
    for r in records:
        row = [r.name, r.pano, r.room_id, r.fold, int(r.textured),
               "" if r.ambiguity is None else f"{r.ambiguity:.4f}", "" if r.margin is None else f"{r.margin:.4f}",
               "" if r.gt_rank is None else r.gt_rank]
        for s in STAGES:
            p = r.query_result(s).pose
            if p is None:
                row += ["", "", "no_fix"]
            else:
                dt, dr = r.gt.error(p)
                row += [f"{dt:.4f}", f"{dr:.3f}", "ok"]
        row += [r.refine_reason or "", *("" if v is None else v for v in (r.refine_inliers, r.second_inliers,
                                                                             r.refine_places))]
        q = r.query_result("refine")
        row += [q.status, q.reason or ""]
        w.writerow(row)
    return buf.getvalue()


class CropProtocol:
    """The perspective-crop protocol's parts for :func:`~meshloc.evaluation.folds.run_folds`."""

    def __init__(self, floor, images: dict[str, np.ndarray], config: IndoorEvalConfig) -> None:
        self.images, self.config = images, config
        self.by_name = {p.name: p for p in floor.panos}
        height = config.database.height or camera_height_from_poses([p.pose for p in floor.panos])
        # local views serve only the verification's hypotheses: not built when nothing reads them
        loc = config.localize
        uses_local = loc.refine.mode == "verify" and loc.local_top_k > 0
        self.db_cfg = replace(config.database, height=height, local=config.database.local if uses_local else None)
        self.rooms = floor.rooms
        self.rng = np.random.default_rng(config.seed)  # crops are drawn fold after fold from one generator

    def queries(self, fold: int, names: list[str]) -> list[CropSpec]:
        specs = [c for n in names for c in draw_crops(self.by_name[n], self.config, self.rng)]
        return specs if self.config.max_queries_per_fold is None else specs[:self.config.max_queries_per_fold]

    def prepare(self, fold: Fold) -> "CropFold":
        return CropFold(self, fold)

    def failed(self, spec: CropSpec, fold: Fold, reason: str) -> QueryRecord:
        p = self.by_name[spec.pano]
        gt = Pose.from_yaw_pitch(p.center, spec.yaw_deg, spec.pitch_deg, spec.roll_deg)
        return QueryRecord(spec.name, p.name, p.room_id, fold.index, p.room_id in fold.textured_rooms, gt,
                           {s: QueryResult(spec.name, "no_fix", reason=reason) for s in STAGES}, None)

    @staticmethod
    def record_from_json(d: dict) -> QueryRecord:
        return QueryRecord.from_json(d)


def projective_renderer(renderer, fold: Fold, config: IndoorEvalConfig):
    """``renderer`` coloured from the fold's source panoramas (``config.projective_sources``; None when 0)."""
    if config.projective_sources == 0 or not fold.sources:
        return None
    from renderers.projective import ProjectiveRenderer, ProjectiveSource

    return ProjectiveRenderer(renderer, [ProjectiveSource(name, cam, pose, rgb) for rgb, cam, pose, name in fold.sources],
                              nearest=config.projective_sources)


class CropFold:
    """One fold's database (built on the fold's textured scene) and its localizer."""

    def __init__(self, protocol: CropProtocol, fold: Fold) -> None:
        import renderers

        t0 = time.perf_counter()
        self.protocol, self.fold = protocol, fold
        self.renderer = renderers.create(protocol.db_cfg.backend, fold.scene)
        db = build_database(fold.scene, protocol.rooms, protocol.db_cfg, renderer=self.renderer)
        photo = projective_renderer(self.renderer, fold, protocol.config)
        use = protocol.config.projective_rounds
        self.loc = IndoorLocalizer(db, fold.scene, protocol.config.localize, renderer=self.renderer,
                                   verify_renderer=None if use == "first" else photo, check_renderer=self.renderer
                                   if use == "pnp" else None, first_renderer=photo if use == "first" else None)
        self.info = {"db_views": len(db), "db_build_s": round(time.perf_counter() - t0, 2)}

    def localize(self, spec: CropSpec) -> QueryRecord:
        p, cfg = self.protocol.by_name[spec.pano], self.protocol.config
        c = cut_crop(self.protocol.images[spec.pano], p, spec, cfg)
        res = self.loc.localize(c.image, c.camera, gravity=(c.pitch_deg, c.roll_deg) if cfg.gravity else None,
                                name=c.name)
        return QueryRecord.from_result(c, self.fold.index, c.room_id in self.fold.textured_rooms, res)

    def close(self) -> None:
        self.renderer.close()


def run_indoor_eval(tour_dir: str | Path, out: str | Path, config: IndoorEvalConfig = IndoorEvalConfig(), *,
                    floor_id: str | None = None, log: Callable[[str], None] = print,
                    allow_outside_paths: bool = False, resume: bool = False) -> dict:
    """The crop protocol on one floor of a ZInD tour; writes report.json, report.md, per_query.csv
    (``resume``: continue an interrupted run of the same settings into ``out``)."""
    t_start = time.perf_counter()
    floor, images = load_floor(tour_dir, floor_id, allow_outside_paths)
    key = run_key(tour_dir, floor.floor_id, [p.name for p in floor.panos], {"queries": "crops",
                                                                           "config": config.to_json()})
    with fold_journal(out, key, resume) as journal:
        records, fold_info, notes = run_folds(floor, images, config, CropProtocol(floor, images, config), log, journal)
        report = fold_report(tour_dir, floor, config.to_json(), records, fold_info, notes, t_start,
                             **summarize(records))
        write_fold_report(out, report, markdown_report(report), per_query_csv(records))
        journal.close(remove=True)
    return report

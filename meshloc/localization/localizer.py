"""The outdoor localizer: one query image (+ camera, optional GNSS prior and gravity) -> pose.

>>> loc = Localizer("out/map", LocalizerConfig(strategy="gfr-snnr-lfr"))
>>> res = loc.localize(image, camera, prior=prior)          # QueryResult, in memory
>>> loc.localize_dataset("data/city", "out/results")         # a whole DATASET.md folder

Pipeline per query (stage names are the keys of ``QueryResult.times``)::

    read -> [describe -> retrieve] -> [prior_filter] -> [extract -> lfr]   (t_init_s)
         -> render -> match -> lift -> pnp  (x iterations)                (t_refine_s)

The initialization picks one map view (:mod:`meshloc.localization.strategies`); the
refinement (:mod:`meshloc.localization.refine`) renders at that view's pose with the query's
intrinsics and solves the query pose from real<->rendered matches. The retrieved view's pose
is reported as ``init_pose`` only, never as the estimate: a query that cannot be refined is
a ``no_fix`` with its reason.

Single queries raise :class:`~meshloc.errors.MeshlocError` on bad input (missing image,
intrinsics that do not fit the image, a prior-based strategy without a prior);
:meth:`Localizer.localize_dataset` records those as ``no_fix`` (reason ``bad input: ...`` or
``no prior: ...``) and goes on with the other queries.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.datasets import Dataset, Prior
from meshloc.errors import InputError, MeshlocError
from meshloc.features import Features
from meshloc.localization.refine import (
    BAD_INPUT, NO_CANDIDATES, NO_PRIOR, TOO_FEW_MATCHES, RefineConfig, Refinement, refine_pose,
)
from meshloc.localization.strategies import (
    NEEDS_GT, NEEDS_LFR, NEEDS_PRIOR, NEEDS_RETRIEVAL, STRATEGIES, LfrScore, best_lfr, lfr_scores,
    snn_candidates, snn_rerank, views_near,
)
from meshloc.geometry.pose import Pose
from meshloc.datasets.results import QueryResult, write_results

FUNNEL_DISTANCES_M = (10, 25)
FUNNEL_YAW_TOL_DEG = 45.0
RUN_FILE = "run.json"
VIZ_DIR = "viz"


class LocalizationError(MeshlocError):
    """A query the localizer cannot even attempt; ``reason`` is the canonical no_fix reason."""

    def __init__(self, reason: str, detail: str) -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}")


@dataclass(frozen=True)
class LocalizerConfig:
    """Settings of :class:`Localizer`; pixel thresholds are at matching resolution.

    Defaults and why (figures from ``benchmarks/localize.py``):

    - ``min_inliers=30``: refinements started from map views that cannot overlap the query
      (48 per matcher on the generated city) reach at most 17 PnP inliers with XFeat and
      XFeat-LighterGlue and 6 with SIFT; from the true pose the 10th percentile is 132
      (XFeat) and 200 (LighterGlue), and the real drone query has 140-780. 30 leaves a
      margin of 1.75x over the worst wrong case.
    - ``max_reproj_px=2.0`` (median over the inliers): inliers are all within
      ``threshold_px=3``; correct XFeat poses have medians of 1.1-1.7 px, SIFT 0.2-1.1 px.
    - ``render_scale=None``: render at the resolution the matcher sees (``max_size``);
      more pixels would be rendered only to be downscaled again.
    - ``iterations=1`` as the issue asks; 2 re-renders at the first estimate and fixed both
      first-round poses that were off by 1.7-2.9 m on the generated city (at ~0.8 s more).
    """

    strategy: str = "gfr-snnr-lfr"
    matcher: str = "xfeat-lighterglue"
    top_k: int = 10  # gfr-lfr: retrieval candidates re-ranked by LFr (gfr: recall@k of the funnel)
    snn_radii: tuple[float, ...] = (5.0, 10.0, 20.0)  # snn-lfr: widened while no view is found
    snn_max_candidates: int = 64  # snn-lfr: the nearest views kept for LFr (bounds its cost)
    snnr_retrieve: int = 50  # gfr-snnr-lfr: retrieval list ...
    snnr_keep: int = 5  # ... of which the nearest to the prior are kept
    prior_max_dist_m: float = 50.0  # gfr-snnr-lfr: a view farther than this from the prior is no candidate
    lfr_verify: bool = True  # LFr counts fundamental-matrix (MAGSAC++) inliers, not raw matches
    lfr_min_matches: int = 15  # below this for the best LFr candidate: no_fix "too few matches"
    max_size: int = 1000  # images are downscaled to this longest side for matching
    max_keypoints: int = 2048
    render_scale: float | None = None  # None: render at matching resolution (min(1, max_size / side))
    iterations: int = 1  # render-match-solve rounds; the round with most inliers wins
    solver: str = "opencv"  # "opencv" (USAC MAGSAC++ + LM), "opencv-epnp", "poselib"
    min_inliers: int = 30
    threshold_px: float = 3.0  # RANSAC inlier threshold
    max_reproj_px: float = 2.0  # largest accepted median inlier error
    gravity_tol_deg: float = 5.0  # with gravity: largest accepted angle between measured and estimated down
    backend: str | None = None  # None: the renderer the map was built with
    descriptor: str | None = None  # expected global descriptor; None: the map's
    weights: str | None = None  # matcher weights for matchers that need them
    feature_cache: int = 256  # map views whose local features are kept in memory
    threads: int | None = None  # torch threads while localizing (restored after); None: leave as is
    seed: int = 0

    def __post_init__(self) -> None:
        if self.strategy not in STRATEGIES:
            raise MeshlocError(f"unknown strategy {self.strategy!r}; expected one of {', '.join(STRATEGIES)}")
        for name in ("top_k", "snn_max_candidates", "snnr_retrieve", "snnr_keep", "max_keypoints"):
            if getattr(self, name) < 1:
                raise MeshlocError(f"{name} must be >= 1, got {getattr(self, name)}")
        radii = list(self.snn_radii)
        if not radii or any(not r > 0 for r in radii) or radii != sorted(radii):
            raise MeshlocError(f"snn_radii must be positive and ascending, got {self.snn_radii}")
        if self.threads is not None and self.threads < 1:
            raise MeshlocError(f"threads must be >= 1, got {self.threads}")
        if self.lfr_min_matches < 0:
            raise MeshlocError(f"lfr_min_matches must be >= 0, got {self.lfr_min_matches}")
        object.__setattr__(self, "snn_radii", tuple(float(r) for r in self.snn_radii))
        self.refine_config(1.0)  # validates the refinement settings now

    def refine_config(self, render_scale: float) -> RefineConfig:
        return RefineConfig(render_scale=render_scale, iterations=self.iterations, solver=self.solver,
                            threshold_px=self.threshold_px, min_inliers=self.min_inliers,
                            max_reproj_px=self.max_reproj_px, gravity_tol_deg=self.gravity_tol_deg, seed=self.seed)


# ---------------------------------------------------------------------------- query package
@dataclass(frozen=True, eq=False)
class QueryPackage:
    """Everything known about one query. ``gravity``: world down (-z) in the camera frame."""

    name: str
    image: np.ndarray  # RGB uint8, the size of ``camera``
    camera: Camera
    prior: Prior | None = None
    gravity: np.ndarray | None = None
    gt_pose: Pose | None = None  # only for the funnel instrumentation and the oracle strategy

    def __post_init__(self) -> None:
        check_query_image(self.image, self.camera, self.name)
        if self.gravity is not None:
            g = np.asarray(self.gravity, np.float64).reshape(-1)
            if g.shape != (3,) or not np.all(np.isfinite(g)) or np.linalg.norm(g) == 0:
                raise InputError(None, f"query {self.name!r}: gravity must be 3 finite numbers, not all 0")
            object.__setattr__(self, "gravity", g / np.linalg.norm(g))


def read_query_image(path: str | Path) -> np.ndarray:
    """RGB uint8 image in its stored layout (EXIF rotation ignored, as dataset validation reads
    sizes); InputError naming the file when it is missing or unreadable."""
    from meshloc.util.images import read_rgb

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "query image not found")
    return read_rgb(path)


def check_query_image(image: np.ndarray, camera: Camera, where: str | Path | None = None) -> None:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise InputError(where, "query image must be an RGB uint8 array (H, W, 3)")
    h, w = image.shape[:2]
    if (w, h) != camera.size:
        raise InputError(where, f"image is {w}x{h} but its camera says {camera.width}x{camera.height} "
                                f"({camera.to_colmap()})")
    if camera.is_panorama:
        raise InputError(where, "the outdoor localizer needs a perspective camera, got EQUIRECTANGULAR")


# ---------------------------------------------------------------------------- outcome
@dataclass(eq=False)
class Initialization:
    """What the initialization found; ``reason`` is set when it found nothing to refine."""

    view_id: int | None
    pose: Pose | None
    reason: str | None = None
    retrieved: np.ndarray | None = None  # retrieval list (view ids, best first)
    prior_ids: np.ndarray | None = None  # after the prior filter (SNN / SNNr)
    candidates: np.ndarray | None = None  # what LFr (or top-1) chose from
    lfr: list[LfrScore] = field(default_factory=list)
    query_features: Features | None = None


@dataclass(eq=False)
class Localization:
    """A query's :class:`QueryResult` with the intermediate data (for visualisation)."""

    result: QueryResult
    image: np.ndarray  # the query image as localized (undistorted when the camera had distortion)
    camera: Camera
    init: Initialization | None = None
    refinement: Refinement | None = None


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run with ``n`` torch intra-op threads, then restore the previous setting.

    On a machine whose cores are shared, a single thread is many times faster than OpenMP
    threads spinning against each other (measured: LighterGlue 0.3 s vs 5 s per pair).
    """
    if n is None:
        yield
        return
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class _Timer:
    """Accumulates wall time per stage into ``times`` (insertion order = pipeline order)."""

    def __init__(self, times: dict[str, float], stage: str) -> None:
        self.times, self.stage = times, stage

    def __enter__(self) -> None:
        self.t0 = time.perf_counter()

    def __exit__(self, *exc) -> None:
        self.times[self.stage] = self.times.get(self.stage, 0.0) + time.perf_counter() - self.t0


# ---------------------------------------------------------------------------- localizer
class Localizer:
    """Loads a map folder once (views, descriptor model, indices, mesh, renderer, matcher)."""

    def __init__(self, map_folder: Any, config: LocalizerConfig = LocalizerConfig()) -> None:
        import renderers
        from meshloc import features

        self.config = config
        self.map = _load_map(map_folder)
        manifest_desc = (self.map.manifest.get("descriptor") or {}).get("name")
        if config.descriptor is not None and config.descriptor != manifest_desc:
            raise InputError(Path(self.map.root) / "manifest.json",
                             f"the map was built with descriptor {manifest_desc!r}, but {config.descriptor!r} "
                             f"was requested; rebuild the map with that descriptor or leave the option out")
        views = self.map.views
        self.views_xyz = views[["x", "y", "z"]].to_numpy(np.float64)
        self.views_yaw = views["yaw"].to_numpy(np.float64)
        self.frame = self.map.frame
        s = config.strategy
        self.descriptor = self.map.descriptor() if s in NEEDS_RETRIEVAL else None
        self.index = self.map.index() if s in NEEDS_RETRIEVAL else None
        self.spatial = self.map.spatial() if s in NEEDS_PRIOR else None
        self.scene = self.map.load_scene()
        self.backend = config.backend or self.map.manifest.get("renderer", "embree")
        self.renderer = renderers.create(self.backend, self.scene)
        self.matcher = features.create(config.matcher, max_size=config.max_size,
                                       max_keypoints=config.max_keypoints, weights=config.weights)
        self._view_features: OrderedDict[int, Features] = OrderedDict()

    def close(self) -> None:
        self.renderer.close()

    def __enter__(self) -> "Localizer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ single query
    def localize(self, query_image: np.ndarray | str | Path, camera: Camera,
                 prior: Prior | Sequence[float] | None = None, gravity: Sequence[float] | None = None,
                 name: str = "query", gt_pose: Pose | None = None) -> QueryResult:
        """Localize one query; ``query_image`` is RGB uint8 or a path. Raises MeshlocError on bad input."""
        times: dict[str, float] = {}
        with _Timer(times, "read"):
            image = read_query_image(query_image) if isinstance(query_image, (str, Path)) else query_image
            where = query_image if isinstance(query_image, (str, Path)) else f"query {name!r}"
            check_query_image(image, camera, where)
            q = QueryPackage(name, image, camera, self._as_prior(prior, name), gravity, gt_pose)
        return self.run(q, times).result

    def run(self, q: QueryPackage, times: dict[str, float] | None = None) -> Localization:
        """Localize a :class:`QueryPackage`; the :class:`Localization` keeps the intermediate data."""
        with torch_threads(self.config.threads):
            return self._localize(q, {} if times is None else times)

    def _localize(self, q: QueryPackage, times: dict[str, float]) -> Localization:
        cfg = self.config
        if cfg.strategy in NEEDS_PRIOR and (q.prior is None or not _has_xy(q.prior)):
            raise LocalizationError(NO_PRIOR, f"strategy {cfg.strategy} needs a prior position; "
                                              f"query {q.name!r} has none")
        if cfg.strategy in NEEDS_GT and q.gt_pose is None:
            raise LocalizationError(BAD_INPUT, f"strategy {cfg.strategy} starts at the ground-truth pose; "
                                               f"query {q.name!r} has none")
        with _Timer(times, "read"):
            image, camera = q.image, q.camera
            if camera.has_distortion:  # matching and rendering want the pinhole image
                image, camera = camera.undistort_image(image)

        t0 = time.perf_counter()
        init = self._initialize(q, image, times)
        t_init = time.perf_counter() - t0

        ref: Refinement | None = None
        t_refine = None
        if init.reason is None:
            scale = cfg.render_scale or min(1.0, cfg.max_size / max(camera.width, camera.height))
            t0 = time.perf_counter()
            ref = refine_pose(image, camera, init.pose, self.renderer, self.matcher, cfg.refine_config(scale),
                              query_features=init.query_features, gravity=q.gravity)
            t_refine = time.perf_counter() - t0
            for k, v in ref.times.items():
                times[k] = times.get(k, 0.0) + v
        result = self._result(q, init, ref, times, t_init, t_refine)
        return Localization(result, image, camera, init, ref)

    # ------------------------------------------------------------------ dataset
    def localize_dataset(self, dataset_dir: str | Path, out_dir: str | Path, viz: bool = False, progress: bool = True,
                         names: Sequence[str] | None = None) -> list[QueryResult]:
        """Localize every query of a DATASET.md folder (or ``names``) and write the results folder.

        Bad input of one query (unreadable image, wrong image size, missing prior) gives that
        query a ``no_fix`` with the reason; the others go on. ``viz`` writes
        ``out_dir/viz/<name>.png`` per query (query | render with inlier lines).
        """
        from tqdm import tqdm

        ds = Dataset.load(dataset_dir, require_images=False)
        self._check_frame(ds)
        queries = ds.queries
        if names is not None:
            known = set(ds.names)
            unknown = [n for n in names if n not in known]
            if unknown:
                raise InputError(Path(dataset_dir) / "queries.txt", f"no query named {unknown[0]!r}")
            wanted = set(names)
            queries = [q for q in queries if q.name in wanted]
        out_dir = Path(out_dir)
        results: list[QueryResult] = []
        n_ok = 0
        bar = tqdm(queries, desc="localize", unit="query", disable=not progress, dynamic_ncols=True)
        for query in bar:
            loc = None
            times: dict[str, float] = {}
            try:
                with _Timer(times, "read"):
                    image = read_query_image(query.image_path)
                    check_query_image(image, query.camera, query.image_path)
                    pkg = QueryPackage(query.name, image, query.camera, ds.priors.get(query.name),
                                       None, ds.gt.get(query.name))
                loc = self.run(pkg, times)
                res = loc.result
            except LocalizationError as e:
                res = QueryResult(query.name, "no_fix", reason=str(e), times=times)
            except MeshlocError as e:  # InputError and the like: this query only
                res = QueryResult(query.name, "no_fix", reason=f"{BAD_INPUT}: {e}", times=times)
            results.append(res)
            n_ok += res.status == "ok"
            bar.set_postfix(ok=f"{n_ok}/{len(results)}")
            if viz and loc is not None:
                from meshloc.evaluation.viz import save_localization_image

                save_localization_image(out_dir / VIZ_DIR / viz_file_name(query.name), loc)
        write_results(out_dir, results)
        self._write_run(out_dir, ds.root, results)
        return results

    # ------------------------------------------------------------------ internals
    def _as_prior(self, prior: Prior | Sequence[float] | None, name: str) -> Prior | None:
        if prior is None or isinstance(prior, Prior):
            if prior is not None and prior.local_xyz is None:
                prior = prior.with_frame(self.frame)
            return prior
        xyz = np.asarray(prior, np.float64).reshape(-1)
        if xyz.shape not in ((2,), (3,)) or not np.all(np.isfinite(xyz[:2])):
            raise InputError(None, f"query {name!r}: a prior is a Prior or local (x, y[, z]), got {prior!r}")
        return Prior.from_local(name, np.append(xyz, np.nan) if len(xyz) == 2 else xyz)

    def _check_frame(self, ds: Dataset) -> None:
        mf, df = self.frame, ds.frame
        if mf.crs != df.crs or not np.allclose(mf.origin, df.origin, atol=1e-6):
            raise InputError(ds.root / "dataset.json",
                             f"the dataset's frame (crs {df.crs}, origin {df.origin.tolist()}) differs from the "
                             f"map's (crs {mf.crs}, origin {mf.origin.tolist()}); priors would be misplaced")

    def view_features(self, view_id: int) -> Features:
        """Local features of a map view (its cached render, or a re-render), kept in a bounded cache."""
        f = self._view_features.get(view_id)
        if f is not None:
            self._view_features.move_to_end(view_id)
            return f
        img = self.map.cached_render(view_id)
        if img is None:
            img = self.renderer.render(self.map.camera, self.map.view_pose(view_id)).rgb
        f = self.matcher.extract(img)
        self._view_features[view_id] = f
        if len(self._view_features) > self.config.feature_cache:
            self._view_features.popitem(last=False)
        return f

    def _initialize(self, q: QueryPackage, image: np.ndarray, times: dict[str, float]) -> Initialization:
        cfg, s = self.config, self.config.strategy
        if s == "oracle":
            return Initialization(None, q.gt_pose)
        init = Initialization(None, None)
        prior_xy = None if q.prior is None else np.asarray(q.prior.local_xyz[:2], np.float64)
        if s in NEEDS_RETRIEVAL:
            with _Timer(times, "describe"):
                desc = self.descriptor.describe([image])
            with _Timer(times, "retrieve"):
                k = cfg.snnr_retrieve if s == "gfr-snnr-lfr" else cfg.top_k
                _, ids = self.index.search(np.asarray(desc, np.float32).reshape(1, -1), min(k, self.map.n_views))
                init.retrieved = ids[0][ids[0] >= 0].astype(np.int64)
        if s == "gfr":
            init.candidates = init.retrieved[:1]
        elif s == "gfr-lfr":
            init.candidates = init.retrieved[:cfg.top_k]
        elif s == "snn-lfr":
            with _Timer(times, "prior_filter"):
                init.prior_ids, _ = snn_candidates(self.spatial.radius, prior_xy, cfg.snn_radii,
                                                   cfg.snn_max_candidates)
            init.candidates = init.prior_ids
        else:  # gfr-snnr-lfr
            with _Timer(times, "prior_filter"):
                init.prior_ids = snn_rerank(init.retrieved, self.views_xyz[:, :2], prior_xy, cfg.snnr_keep,
                                            cfg.prior_max_dist_m)
            init.candidates = init.prior_ids
        if not len(init.candidates):
            where = {"snn-lfr": f"no map view within {cfg.snn_radii[-1]:g} m of the prior",
                     "gfr-snnr-lfr": f"no retrieved view within {cfg.prior_max_dist_m:g} m of the prior"}
            init.reason = f"{NO_CANDIDATES}: {where.get(s, 'retrieval returned no view')}"
            return init
        view = int(init.candidates[0])
        if s in NEEDS_LFR:
            with _Timer(times, "extract"):
                init.query_features = self.matcher.extract(image)
            with _Timer(times, "lfr"):
                init.lfr = lfr_scores(init.query_features, init.candidates, self.view_features, self.matcher,
                                      verify=cfg.lfr_verify, threshold_px=cfg.threshold_px)
            best = best_lfr(init.lfr)
            view = best.view_id
            if best.n_verified < cfg.lfr_min_matches:
                what = "verified matches" if cfg.lfr_verify else "matches"
                init.reason = (f"{TOO_FEW_MATCHES}: the best of {len(init.lfr)} LFr candidates has "
                               f"{best.n_verified} < {cfg.lfr_min_matches} {what}")
        init.view_id = view
        init.pose = self.map.view_pose(view)
        return init

    def _funnel(self, q: QueryPackage, init: Initialization, ref: Refinement | None) -> dict[str, Any]:
        f: dict[str, Any] = {}
        if init.candidates is not None:
            f["n_candidates"] = int(len(init.candidates))
        if init.lfr:
            f["lfr_best_verified"] = max(s.n_verified for s in init.lfr)
        if ref is not None:
            f["n_lifted"] = ref.n_lifted
            if ref.reproj_median_px is not None:
                f["reproj_median_px"] = ref.reproj_median_px
        gt = q.gt_pose
        if gt is None or self.config.strategy == "oracle":
            return f
        c, yaw = gt.center, gt.yaw_pitch_roll[0]
        for d in FUNNEL_DISTANCES_M:
            if init.retrieved is not None:
                f[f"gt_in_topk_{d}m"] = views_near(self.views_xyz, self.views_yaw, init.retrieved, c, yaw, d,
                                                   FUNNEL_YAW_TOL_DEG)
            if init.prior_ids is not None:
                f[f"gt_in_prior_{d}m"] = views_near(self.views_xyz, self.views_yaw, init.prior_ids, c, yaw, d,
                                                    FUNNEL_YAW_TOL_DEG)
        if init.view_id is not None:
            for d in FUNNEL_DISTANCES_M:
                f[f"gt_chosen_{d}m"] = views_near(self.views_xyz, self.views_yaw, [init.view_id], c, yaw, d,
                                                  FUNNEL_YAW_TOL_DEG)
            f["gt_chosen_dist_m"] = float(np.linalg.norm(self.views_xyz[init.view_id] - c))
        return f

    def _result(self, q: QueryPackage, init: Initialization, ref: Refinement | None, times: dict[str, float],
                t_init: float, t_refine: float | None) -> QueryResult:
        prior_dist = None
        if init.view_id is not None and q.prior is not None and _has_xy(q.prior):
            prior_dist = float(np.linalg.norm(self.views_xyz[init.view_id, :2] - q.prior.local_xyz[:2]))
        kw: dict[str, Any] = dict(init_view_id=init.view_id, init_pose=init.pose, init_prior_dist_m=prior_dist,
                                  t_init_s=t_init, t_refine_s=t_refine, times=dict(times),
                                  funnel=self._funnel(q, init, ref))
        if ref is not None:
            kw.update(n_matches=ref.n_matches, n_inliers=ref.n_inliers)
        if ref is None or ref.pose is None:
            reason = init.reason if ref is None else ref.reason
            return QueryResult(q.name, "no_fix", reason=reason, **kw)
        pose = ref.pose
        if self.frame.is_georeferenced:
            lat, lon, alt = self.frame.local_to_wgs84(pose.center)
            kw.update(lat=lat, lon=lon, alt=alt, heading_deg=self.frame.yaw_to_heading(pose.yaw_pitch_roll[0],
                                                                                        pose.center))
        return QueryResult(q.name, "ok", pose=pose, **kw)

    def _write_run(self, out_dir: Path, dataset: Path, results: Sequence[QueryResult]) -> None:
        from meshloc.util.files import write_json_atomic

        reasons: dict[str, int] = {}
        for r in results:
            if r.reason:
                key = r.reason.split(":")[0]
                reasons[key] = reasons.get(key, 0) + 1
        write_json_atomic(out_dir / RUN_FILE, {
            "map": str(Path(self.map.root).resolve()), "dataset": str(Path(dataset).resolve()),
            "config": dataclasses.asdict(self.config), "backend": self.backend,
            "n_queries": len(results), "n_ok": sum(r.status == "ok" for r in results), "no_fix_reasons": reasons,
        })


def viz_file_name(query_name: str) -> str:
    """``a/b.jpg`` -> ``a__b.png`` (query names may hold folders)."""
    return query_name.replace("/", "__").rsplit(".", 1)[0] + ".png"


def _has_xy(prior: Prior) -> bool:
    return prior.local_xyz is not None and bool(np.all(np.isfinite(prior.local_xyz[:2])))


def _load_map(map_folder: Any):
    from meshloc.mapping import MapFolder

    if isinstance(map_folder, (str, Path)):
        return MapFolder.load(map_folder)
    return map_folder  # an already loaded MapFolder (or an object with its interface)

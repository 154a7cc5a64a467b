"""Ablation grids: initialization x matcher (+ oracle and iterative re-render rows) -> the
paper's Table 2: recall at (0.5 m, 2 deg), (2 m, 5 deg), (5 m, 10 deg), outliers, median and
RMS errors and median times per run, best per initialization underlined, overall best bold.

>>> spec = AblationSpec(strategies=("gfr", "gfr-snnr-lfr"), matchers=("sift", "xfeat-lighterglue"), oracle=True)
>>> res = run_ablation("out/map", "data/city", "out/ablation", spec)
>>> print(res.table.to_markdown())

The grid runs query-major (every run on query 1, then every run on query 2, ...) so that the
work two runs share is done once and held only as long as it is needed:

- the map, descriptor model, indices, mesh and renderer are loaded once; each matcher once;
- per query: the image is read once, its global descriptor and retrieval list are computed
  once, its local features once per matcher, and identical refinement renders (same
  camera, same pose: e.g. two strategies that chose the same view) and identical matches
  are shared;
- per map view: the LFr candidate render is made once (shared by all matchers) and its
  features once per matcher.

Timings stay those of a standalone run: a cache hit charges the run the seconds its first
computation took, to the stage that would have spent them (a run never pays for what its
own standalone localizer would have cached itself, e.g. a view it re-ranked for an earlier
query). ``AblationSpec(cache=False)`` turns all sharing off; the poses are the same.

Each run writes ``OUT/runs/<init>__<matcher>/`` (results.csv + poses.txt, which
``meshloc evaluate`` scores, plus run.json and metrics.json); the table is computed from
those folders, exactly as ``meshloc evaluate`` computes it.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import hashlib
import io
import math
import time
from collections import Counter, OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from meshloc.datasets import Dataset
from meshloc.errors import InputError, MeshlocError
from meshloc.evaluation.metrics import Metrics, evaluate, funnel_summary, normalize_thresholds
from meshloc.util.files import write_json_atomic, write_text_atomic
from meshloc.localization.localizer import LocalizationError, Localization, Localizer, LocalizerConfig, QueryPackage, read_query_image
from meshloc.localization.refine import BAD_INPUT
from meshloc.localization.strategies import NEEDS_LFR, NEEDS_PRIOR, NEEDS_RETRIEVAL, STRATEGIES
from meshloc.geometry.pose import Pose
from meshloc.datasets.results import QueryResult, read_results, write_results

# The paper's thresholds (metres, degrees).
PAPER_THRESHOLDS: tuple[tuple[float, float], ...] = ((0.5, 2.0), (2.0, 5.0), (5.0, 10.0))
DEFAULT_STRATEGIES = ("gfr", "gfr-lfr", "snn-lfr", "gfr-snnr-lfr")
ORACLE = "oracle"
RUNS_DIR = "runs"
TABLE_FILES = ("table.md", "table.csv", "table.json")
MATCH_IMAGE_WIDTH = 960  # match images kept for the report are downscaled to this width (JPEG)


# ================================================================================ the grid
@dataclass(frozen=True)
class RunSpec:
    """One row of the table: an initialization label, a matcher and the localizer settings."""

    init: str  # row label, e.g. "gfr-snnr-lfr", "gfr-snnr-lfr (3 it.)", "oracle"
    matcher: str
    config: LocalizerConfig

    @property
    def key(self) -> str:
        """Folder name under OUT/runs/: ``gfr-snnr-lfr-it3__xfeat-lighterglue``."""
        init = self.config.strategy + (f"-it{self.config.iterations}" if self.config.iterations > 1 else "")
        return f"{init}__{self.matcher}"

    @property
    def is_oracle(self) -> bool:
        return self.config.strategy == ORACLE

    @property
    def retrieval_k(self) -> int | None:
        """Length of the retrieval list the funnel's recall@k refers to (None: no retrieval)."""
        s = self.config.strategy
        if s not in NEEDS_RETRIEVAL:
            return None
        return self.config.snnr_retrieve if s == "gfr-snnr-lfr" else self.config.top_k


@dataclass(frozen=True)
class AblationSpec:
    """What to run. ``base`` holds every localizer setting the rows share (top_k, min_inliers,
    max_size, ...); its ``strategy``, ``matcher`` and ``iterations`` are set per row."""

    strategies: tuple[str, ...] = DEFAULT_STRATEGIES
    matchers: tuple[str, ...] = ("xfeat-lighterglue",)
    oracle: bool = False  # add an oracle row per matcher (refinement from the GT pose: the upper bound)
    iterations_row: int | None = None  # add a row per matcher with this many render-match rounds (base: the plain rows') ...
    iterations_strategy: str | None = None  # ... of this strategy (default: gfr-snnr-lfr if listed, else the last)
    n_queries: int | None = None  # an evenly spread subset of the queries (None: all with ground truth)
    thresholds: tuple[tuple[float, float], ...] = PAPER_THRESHOLDS
    base: LocalizerConfig = field(default_factory=LocalizerConfig)
    cache: bool = True  # share work across runs (results are the same either way)
    view_image_cache: int = 64  # LFr candidate renders kept for the other matchers
    match_images: bool = True  # keep a match image per run and query for the report

    def __post_init__(self) -> None:
        object.__setattr__(self, "strategies", tuple(self.strategies))
        object.__setattr__(self, "matchers", tuple(self.matchers))
        if not self.strategies and not self.oracle:
            raise MeshlocError("ablation: give at least one strategy (or the oracle)")
        if not self.matchers:
            raise MeshlocError("ablation: give at least one matcher")
        for s in self.strategies:
            if s not in STRATEGIES:
                raise MeshlocError(f"unknown strategy {s!r}; expected one of {', '.join(STRATEGIES)}")
        for what, items in (("strategy", self.strategies), ("matcher", self.matchers)):
            dup = [x for x, n in Counter(items).items() if n > 1]
            if dup:
                raise MeshlocError(f"ablation: {what} {dup[0]!r} is listed twice")
        if self.iterations_row is not None:
            if self.iterations_row < 1:
                raise MeshlocError(f"iterations row must have >= 1 round, got {self.iterations_row}")
            if self.iterations_strategy is not None and self.iterations_strategy not in STRATEGIES:
                raise MeshlocError(f"unknown iterations strategy {self.iterations_strategy!r}")
            if not [s for s in self.strategies if s != ORACLE] and self.iterations_strategy is None:
                raise MeshlocError("the iterations row needs a strategy (--iterations-strategy)")
        if self.n_queries is not None and self.n_queries < 1:
            raise MeshlocError(f"n_queries must be >= 1, got {self.n_queries}")
        if self.view_image_cache < 1:
            raise MeshlocError(f"view_image_cache must be >= 1, got {self.view_image_cache}")
        object.__setattr__(self, "thresholds", normalize_thresholds(self.thresholds))

    def runs(self) -> list[RunSpec]:
        """Rows in table order: strategies, then the iterations row, then the oracle; matchers inside."""
        n = self.base.iterations  # the plain rows keep the base's rounds; a label says when they are > 1
        plain = (lambda s: s if n == 1 else f"{s} ({n} it.)")
        inits: list[tuple[str, str, int]] = [(plain(s), s, n) for s in self.strategies if s != ORACLE]
        listed = [s for s in self.strategies if s != ORACLE]
        if self.iterations_row is not None:
            s = self.iterations_strategy or ("gfr-snnr-lfr" if "gfr-snnr-lfr" in listed else listed[-1])
            inits.append((f"{s} ({self.iterations_row} it.)", s, self.iterations_row))
        if self.oracle or ORACLE in self.strategies:
            inits.append((plain(ORACLE), ORACLE, n))
        out = []
        for label, strategy, iters in inits:
            for m in self.matchers:
                cfg = dataclasses.replace(self.base, strategy=strategy, matcher=m, iterations=iters)
                out.append(RunSpec(label, m, cfg))
        dups = [k for k, c in Counter(r.key for r in out).items() if c > 1]
        if dups:
            dup = dups[0]
            raise MeshlocError(f"ablation: two rows would share the folder {dup} (is the iterations row the "
                               f"same as the plain rows' {n} round(s)?)")
        return out


def select_queries(names: Sequence[str], n: int | None) -> list[str]:
    """``n`` names evenly spread over ``names`` (first and last included), in order; all if n is None."""
    names = list(names)
    if n is None or n >= len(names):
        return names
    idx = np.unique(np.round(np.linspace(0, len(names) - 1, n)).astype(int))
    return [names[i] for i in idx]


# ================================================================================ shared work
def content_key(a: np.ndarray) -> bytes:
    """A digest of an array's shape, dtype and bytes (1 MB hashes in about a millisecond)."""
    a = np.ascontiguousarray(a)
    h = hashlib.blake2b(digest_size=16)
    h.update(repr((a.shape, a.dtype.str)).encode())
    h.update(memoryview(a).cast("B"))
    return h.digest()


@dataclass
class _Account:
    """The seconds cache hits saved one run on one query, to charge back (see the module notes)."""

    strategy: str
    phase: str = "init"  # becomes "refine" at the first refinement render
    stages: dict[str, float] = field(default_factory=dict)
    init_s: float = 0.0
    refine_s: float = 0.0

    def charge(self, stage: str, seconds: float, phase: str | None = None) -> None:
        self.stages[stage] = self.stages.get(stage, 0.0) + seconds
        if (phase or self.phase) == "init":
            self.init_s += seconds
        else:
            self.refine_s += seconds

    def apply(self, r: QueryResult) -> QueryResult:
        if not self.stages:
            return r
        times = dict(r.times)
        for k, v in self.stages.items():
            times[k] = times.get(k, 0.0) + v
        return dataclasses.replace(
            r, times=times,
            t_init_s=None if r.t_init_s is None else r.t_init_s + self.init_s,
            t_refine_s=None if r.t_refine_s is None else r.t_refine_s + self.refine_s)


class SharedWork:
    """Caches shared by the runs of a grid, and counters of the work actually done.

    Per-query entries (descriptor, retrieval, query features, refinement renders, matches)
    live until :meth:`start_query` is called for the next query; view renders and view
    features live in bounded LRU caches across queries.
    """

    def __init__(self, map_folder: Any, renderer: Any, enabled: bool = True, view_image_cache: int = 64) -> None:
        self.map = map_folder
        self.renderer = renderer  # the real one (views are rendered with the map's camera)
        self.enabled = enabled
        self.view_image_cache = view_image_cache
        self.counts: Counter[str] = Counter()  # "describe", "search", "view_render", "extract", ... (computed)
        self.hits: Counter[str] = Counter()  # the same keys: served from a cache
        self.account: _Account | None = None
        self.search_k = 1  # the longest retrieval list of the grid (set by run_ablation)
        self._query: dict[Any, Any] = {}
        self._render_rgbs: list[np.ndarray] = []  # images of this query's refinement renders
        self._view_images: OrderedDict[int, np.ndarray] = OrderedDict()
        self._view_render_s: dict[int, float] = {}
        self._view_feats: dict[str, OrderedDict[int, tuple[Any, float]]] = {}

    # ------------------------------------------------------------------ bookkeeping
    def start_query(self) -> None:
        self._query.clear()
        self._render_rgbs.clear()

    def charge(self, stage: str, seconds: float, phase: str | None = None) -> None:
        if self.account is not None:
            self.account.charge(stage, seconds, phase)

    def is_render_image(self, image: np.ndarray) -> bool:
        return any(image is rgb for rgb in self._render_rgbs)

    def cached(self, kind: str, key: Any, compute: Callable[[], Any], stage: str | None,
               phase: str | None = None) -> Any:
        """``compute()`` once per query for ``key``; a hit charges its seconds to ``stage``."""
        if not self.enabled:
            self.counts[kind] += 1
            return compute()
        k = (kind, key)
        hit = self._query.get(k)
        if hit is not None:
            self.hits[kind] += 1
            if stage is not None:
                self.charge(stage, hit[1], phase)
            return hit[0]
        t0 = time.perf_counter()
        value = compute()
        self._query[k] = (value, time.perf_counter() - t0)
        self.counts[kind] += 1
        return value

    # ------------------------------------------------------------------ views (LFr candidates)
    def view_image(self, view_id: int) -> tuple[np.ndarray, bool]:
        """(RGB of map view ``view_id``, whether it came from this cache)."""
        img = self._view_images.get(view_id)
        if img is not None:
            self._view_images.move_to_end(view_id)
            self.hits["view_render"] += 1
            return img, True
        t0 = time.perf_counter()
        img = self.map.cached_render(view_id)
        if img is None:
            img = self.renderer.render(self.map.camera, self.map.view_pose(view_id)).rgb
        self._view_render_s[view_id] = time.perf_counter() - t0
        self.counts["view_render"] += 1
        if self.enabled:
            self._view_images[view_id] = img
            if len(self._view_images) > self.view_image_cache:
                self._view_images.popitem(last=False)
        return img, False

    def view_features(self, run: "_RunState", view_id: int) -> Any:
        """Features of a map view for ``run``'s matcher, shared by the runs with that matcher."""
        if not self.enabled:  # each run keeps its own bounded cache, as a standalone localizer does
            f = run.own.get(view_id)
            if f is None:
                img, _ = self.view_image(view_id)
                f = run.matcher.extract(img)
                self.counts["view_extract"] += 1
                _lru_put(run.own, view_id, f, run.cache_size)
            else:
                run.own.move_to_end(view_id)
            return f
        own_hit = view_id in run.seen  # a standalone run would have had these features cached itself
        _lru_put(run.seen, view_id, None, run.cache_size)
        store = self._view_feats.setdefault(run.matcher_name, OrderedDict())
        entry = store.get(view_id)
        if entry is not None:
            store.move_to_end(view_id)
            self.hits["view_extract"] += 1
            if not own_hit:
                self.charge("lfr", self._view_render_s.get(view_id, 0.0) + entry[1], "init")
            return entry[0]
        img, img_hit = self.view_image(view_id)
        t0 = time.perf_counter()
        f = run.matcher.extract(img)
        _lru_put(store, view_id, (f, time.perf_counter() - t0), run.cache_size)
        self.counts["view_extract"] += 1
        if img_hit and not own_hit:
            self.charge("lfr", self._view_render_s.get(view_id, 0.0), "init")
        return f

    def note_render(self, rgb: np.ndarray) -> None:
        self._render_rgbs.append(rgb)


def _lru_put(d: OrderedDict, key: Any, value: Any, size: int) -> None:
    d[key] = value
    d.move_to_end(key)
    while len(d) > size:
        d.popitem(last=False)


class _Proxy:
    """Delegates every attribute it does not define to the wrapped object."""

    def __init__(self, inner: Any, work: SharedWork) -> None:
        self._inner = inner
        self._work = work

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


class _CachedDescriptor(_Proxy):
    def describe(self, images: Sequence[np.ndarray]) -> np.ndarray:
        key = tuple(content_key(im) for im in images)
        return self._work.cached("describe", key, lambda: self._inner.describe(images), "describe", "init")


class _CachedIndex(_Proxy):
    """One search per query, at the longest list any run asks for; shorter lists are its prefix
    (FAISS returns the top-k sorted by score)."""

    def __init__(self, inner: Any, work: SharedWork, k_max: int) -> None:
        super().__init__(inner, work)
        self._k_max = int(k_max)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        q = np.ascontiguousarray(queries, np.float32)
        k_search = max(int(k), self._k_max)
        scores, ids = self._work.cached("search", (content_key(q), k_search),
                                        lambda: self._inner.search(q, k_search), "retrieve", "init")
        return scores[:, :k], ids[:, :k]


class _CachedRenderer(_Proxy):
    """Refinement renders: the same (camera, pose) gives the same render, shared by runs."""

    def render(self, camera: Any, pose: Pose) -> Any:
        if self._work.account is not None:
            self._work.account.phase = "refine"
        key = (camera.to_colmap(), np.asarray(pose.R, np.float64).tobytes(), np.asarray(pose.t, np.float64).tobytes())

        def compute():
            res = self._inner.render(camera, pose)
            self._work.note_render(res.rgb)
            return res

        return self._work.cached("render", key, compute, "render")


class _CachedMatcher(_Proxy):
    """Query and render features, and matches, shared by the runs that use this matcher."""

    def __init__(self, inner: Any, work: SharedWork, strategy: str) -> None:
        super().__init__(inner, work)
        # the query image is extracted in the initialization by LFr strategies, else by the refinement
        self._query_phase = "init" if strategy in NEEDS_LFR else "refine"

    def extract(self, image: np.ndarray, mask: np.ndarray | None = None) -> Any:
        work = self._work
        if work.is_render_image(image):
            stage, phase = "match", "refine"  # refine_pose times the render's extraction as "match"
        else:
            stage, phase = "extract", self._query_phase
        key = (id(self._inner), content_key(image), None if mask is None else content_key(mask))
        return work.cached("extract", key, lambda: self._inner.extract(image, mask), stage, phase)

    def match_features(self, f0: Any, f1: Any) -> Any:
        work = self._work
        stage = "lfr" if work.account is None or work.account.phase == "init" else "match"
        # the cached value keeps f0 and f1 alive, so their ids cannot be reused meanwhile
        value = work.cached("match", (id(self._inner), id(f0), id(f1)),
                            lambda: (self._inner.match_features(f0, f1), f0, f1), stage)
        return value[0]


@dataclass(eq=False)
class _RunState:
    spec: RunSpec
    matcher_name: str
    matcher: Any  # the real matcher
    cache_size: int
    seen: OrderedDict = field(default_factory=OrderedDict)  # views this run asked for (its own LRU)
    own: OrderedDict = field(default_factory=OrderedDict)  # cache=False: this run's view features


class _RunLocalizer(Localizer):
    """A :class:`Localizer` whose rows share one loaded map, renderer and set of matchers.

    The base is built normally (it loads and owns everything); :meth:`derive` makes a row from
    it: a shallow copy with the row's config, the caching proxies, and map-view features
    served by :class:`SharedWork`. Only the base closes the renderer.
    """

    _work: SharedWork | None = None
    _run: _RunState | None = None
    _owner: bool = True

    def derive(self, spec: RunSpec, matcher: Any, work: SharedWork) -> "_RunLocalizer":
        loc = copy.copy(self)
        loc._owner = False
        loc.config = spec.config
        loc._work = work
        loc._run = _RunState(spec, spec.matcher, matcher, spec.config.feature_cache)
        if "_view_features" in vars(loc):  # the base's own cache must not leak across matchers
            loc._view_features = OrderedDict()
        if work.enabled:
            loc.matcher = _CachedMatcher(matcher, work, spec.config.strategy)
            loc.renderer = _CachedRenderer(self.renderer, work)
            loc.descriptor = None if self.descriptor is None else _CachedDescriptor(self.descriptor, work)
            loc.index = None if self.index is None else _CachedIndex(self.index, work, work.search_k)
        else:
            loc.matcher = matcher
        return loc

    def view_features(self, view_id: int):
        if self._work is None:
            return super().view_features(view_id)
        return self._work.view_features(self._run, int(view_id))

    def close(self) -> None:
        if self._owner:
            super().close()


# ================================================================================ the table
@dataclass(frozen=True)
class Column:
    """A table column: ``key`` in CSV/JSON, ``label`` in Markdown/HTML; ``scale`` x value is
    displayed with ``decimals`` (marks compare displayed values, so equal-looking cells tie)."""

    key: str
    label: str
    higher_better: bool
    decimals: int
    scale: float = 1.0
    none: str = "n/a"  # display of an undefined value

    def display_value(self, v: float | None) -> float | None:
        """The value as displayed (rounded), or None when it cannot be best (undefined, infinite)."""
        if v is None or not math.isfinite(v):
            return None
        return round(v * self.scale, self.decimals)

    def format(self, v: float | None) -> str:
        if v is None:
            return self.none
        if math.isinf(v):
            return "inf"
        return f"{v * self.scale:.{self.decimals}f}"


def table_columns(thresholds: Sequence[Sequence[float]]) -> list[Column]:
    cols = [Column(f"recall_{m:g}m_{d:g}deg", f"({m:g} m, {d:g}°)", True, 1, 100.0) for m, d in thresholds]
    return cols + [
        Column("outliers", "Outliers", False, 1, 100.0),
        Column("median_t_m", "ME t (m)", False, 2, none="inf"),
        Column("median_r_deg", "ME R (°)", False, 2, none="inf"),
        Column("rmse_t_m", "RMSE t (m)", False, 2),
        Column("rmse_r_deg", "RMSE R (°)", False, 2),
        Column("t_init_s_median", "t_in (s)", False, 2),
        Column("t_refine_s_median", "t_ref (s)", False, 2),
    ]


def row_values(metrics_json: Mapping[str, Any], columns: Sequence[Column]) -> dict[str, float | None]:
    """Column key -> number from :meth:`Metrics.to_json` (a null median is an infinite one)."""
    out: dict[str, float | None] = {}
    rec = list(metrics_json["recall"])
    n_rec = sum(c.key.startswith("recall_") for c in columns)
    if len(rec) != n_rec:
        raise ValueError(f"metrics have {len(rec)} recalls, the table {n_rec} threshold columns")
    for i, c in enumerate(columns[:n_rec]):
        out[c.key] = rec[i]
    for c in columns[n_rec:]:
        v = metrics_json[c.key]
        out[c.key] = math.inf if v is None and c.key.startswith("median_") else v
    return out


def mark_best(values: Sequence[Mapping[str, float | None]], columns: Sequence[Column], groups: Sequence[str],
              exclude_overall: Sequence[bool] | None = None) -> tuple[list[set[str]], list[set[str]]]:
    """(best within its group, best overall) column keys per row.

    A mark needs at least two rows to compare and is only given when they do not all tie;
    every row holding the best displayed value gets it. Undefined and infinite values are
    never best. Rows with ``exclude_overall`` (the oracle: it knows the ground truth) take
    no part in the overall comparison.
    """
    n = len(values)
    exclude = list(exclude_overall) if exclude_overall is not None else [False] * n
    if not (len(groups) == len(exclude) == n):
        raise ValueError("values, groups and exclude_overall differ in length")
    in_group: list[set[str]] = [set() for _ in range(n)]
    overall: list[set[str]] = [set() for _ in range(n)]

    def best_of(rows: list[int], col: Column) -> list[int]:
        if len(rows) < 2:
            return []
        shown = {i: col.display_value(values[i][col.key]) for i in rows}
        valid = [v for v in shown.values() if v is not None]
        if not valid:
            return []
        best = max(valid) if col.higher_better else min(valid)
        winners = [i for i, v in shown.items() if v == best]
        return [] if len(winners) == len(rows) else winners

    order = list(dict.fromkeys(groups))
    for col in columns:
        for i in best_of([i for i in range(n) if not exclude[i]], col):
            overall[i].add(col.key)
        for g in order:
            for i in best_of([i for i in range(n) if groups[i] == g], col):
                in_group[i].add(col.key)
    return in_group, overall


@dataclass(frozen=True)
class TableRow:
    init: str
    matcher: str
    run: str  # folder relative to the ablation folder
    oracle: bool
    metrics: dict[str, Any]  # Metrics.to_json() of the run's results folder
    funnel: dict[str, dict]  # funnel_summary of the run
    retrieval_k: int | None


@dataclass(frozen=True)
class AblationTable:
    thresholds: tuple[tuple[float, float], ...]
    rows: tuple[TableRow, ...]

    @property
    def columns(self) -> list[Column]:
        return table_columns(self.thresholds)

    def values(self) -> list[dict[str, float | None]]:
        return [row_values(r.metrics, self.columns) for r in self.rows]

    def marks(self) -> tuple[list[set[str]], list[set[str]]]:
        return mark_best(self.values(), self.columns, [r.init for r in self.rows], [r.oracle for r in self.rows])

    # ------------------------------------------------------------------ formats
    def cells(self) -> list[list[tuple[str, bool, bool]]]:
        """Per row, per column: (text, best within init, best overall)."""
        in_g, over = self.marks()
        out = []
        for i, vals in enumerate(self.values()):
            out.append([(c.format(vals[c.key]), c.key in in_g[i], c.key in over[i]) for c in self.columns])
        return out

    def caption(self) -> str:
        m, d = self.thresholds[-1]
        return (f"Recall (%) at (m, °) thresholds; outliers (%): beyond ({m:g} m, {d:g}°), no_fix included; "
                "ME: median error over all queries (a no_fix counts as infinite); RMSE: over the queries within "
                f"({m:g} m, {d:g}°); t_in / t_ref: median seconds of initialization / refinement. "
                "Underlined: best of its initialization; bold: best overall (oracle rows excluded: "
                "they start at the ground truth).")

    def to_markdown(self) -> str:
        cols = self.columns
        head = ["Initialization", "Matcher"] + [c.label for c in cols]
        lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---", "---"] + ["--:"] * len(cols)) + "|"]
        for row, cells in zip(self.rows, self.cells()):
            texts = []
            for text, g, o in cells:
                if g:
                    text = f"<u>{text}</u>"
                if o:
                    text = f"**{text}**"
                texts.append(text)
            lines.append("| " + " | ".join([row.init, row.matcher] + texts) + " |")
        return "\n".join(lines) + "\n\n" + self.caption() + "\n"

    def to_csv(self) -> str:
        cols = self.columns
        in_g, over = self.marks()
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["init", "matcher", "run", "n_queries", "n_no_fix", *(c.key for c in cols),
                    "best_in_init", "best_overall"])
        for i, (row, vals) in enumerate(zip(self.rows, self.values())):
            cells = []
            for c in cols:
                v = vals[c.key]
                cells.append("" if v is None else ("inf" if math.isinf(v) else repr(float(v))))
            w.writerow([row.init, row.matcher, row.run, row.metrics["n_queries"], row.metrics["n_no_fix"], *cells,
                        ";".join(c.key for c in cols if c.key in in_g[i]),
                        ";".join(c.key for c in cols if c.key in over[i])])
        return buf.getvalue()

    def to_json(self) -> dict[str, Any]:
        cols = self.columns
        in_g, over = self.marks()
        rows = []
        for i, row in enumerate(self.rows):
            rows.append({
                "init": row.init, "matcher": row.matcher, "run": row.run, "oracle": row.oracle,
                "metrics": row.metrics, "funnel": row.funnel, "retrieval_k": row.retrieval_k,
                "best_in_init": [c.key for c in cols if c.key in in_g[i]],
                "best_overall": [c.key for c in cols if c.key in over[i]],
            })
        return {"thresholds": [list(t) for t in self.thresholds],
                "columns": [{"key": c.key, "label": c.label, "higher_better": c.higher_better} for c in cols],
                "rows": rows, "caption": self.caption()}

    def headline(self) -> int:
        """Index of the row a report shows in detail: the best non-oracle row by recall at the
        last threshold, then the first, then the lower median translation error."""
        vals = self.values()
        cols = self.columns
        n_rec = len(self.thresholds)
        cand = [i for i, r in enumerate(self.rows) if not r.oracle] or list(range(len(self.rows)))

        def key(i: int):
            v = vals[i]
            me = v["median_t_m"]
            return (v[cols[n_rec - 1].key] or 0.0, v[cols[0].key] or 0.0, -(me if me is not None else math.inf))

        return max(cand, key=key)


# ================================================================================ funnel text
def funnel_text(summary: Mapping[str, Mapping], spec: RunSpec, recall_last: float | None,
                last: tuple[float, float], d: int = 25) -> str:
    """One sentence: which stage loses the queries ("retrieval recall@50 within 25 m is 0.62; ...")."""
    parts = []
    if spec.is_oracle:
        parts.append("refinement starts at the ground-truth pose")
    else:
        s = spec.config.strategy
        if (t := summary.get(f"gt_in_topk_{d}m")) is not None:
            parts.append(f"retrieval recall@{spec.retrieval_k} within {d} m is {t['fraction']:.2f}")
        if (t := summary.get(f"gt_in_prior_{d}m")) is not None:
            parts.append(f"the prior filter keeps {t['fraction']:.2f}")
        if (t := summary.get(f"gt_chosen_{d}m")) is not None:
            if s in NEEDS_LFR:
                parts.append(f"LFr keeps {t['fraction']:.2f}")
            else:
                parts.append(f"the top-1 view is within {d} m for {t['fraction']:.2f}")
    if recall_last is not None:
        parts.append(f"refinement localizes {recall_last:.2f} within ({last[0]:g} m, {last[1]:g}°)")
    return "; ".join(parts)


# ================================================================================ running
@dataclass(eq=False)
class RunOutcome:
    spec: RunSpec
    folder: Path
    results: list[QueryResult]  # as read back from the folder
    metrics: Metrics


@dataclass(eq=False)
class AblationResult:
    out_dir: Path
    spec: AblationSpec
    runs: list[RunOutcome]
    table: AblationTable
    dataset: Dataset
    map: Any  # MapFolder
    names: list[str]  # the queries of the grid
    seconds: float
    work_counts: dict[str, int]
    work_hits: dict[str, int]
    match_images: dict[tuple[str, str], bytes] = field(default_factory=dict)  # (run key, query) -> JPEG
    command: str | None = None

    @property
    def gt(self) -> dict[str, Pose]:
        return {n: self.dataset.gt[n] for n in self.names}


def _load_map(map_dir: Any) -> Any:
    from meshloc.mapping import MapFolder

    return MapFolder.load(map_dir) if isinstance(map_dir, (str, Path)) else map_dir


def _check_same_frame(m: Any, ds: Dataset) -> None:
    mf, df = m.frame, ds.frame
    if mf.crs != df.crs or not np.allclose(mf.origin, df.origin, atol=1e-6):
        raise InputError(ds.root / "dataset.json",
                         f"the dataset's frame (crs {df.crs}, origin {df.origin.tolist()}) differs from the map's "
                         f"(crs {mf.crs}, origin {mf.origin.tolist()})")


def _match_jpeg(loc: Localization) -> bytes | None:
    import cv2

    from meshloc.evaluation.viz import localization_image

    img = localization_image(loc)
    if img.shape[1] > MATCH_IMAGE_WIDTH:
        s = MATCH_IMAGE_WIDTH / img.shape[1]
        img = cv2.resize(img, (MATCH_IMAGE_WIDTH, max(1, round(img.shape[0] * s))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
    return buf.tobytes() if ok else None


def run_ablation(map_dir: Any, dataset_dir: str | Path, out_dir: str | Path, spec: AblationSpec = AblationSpec(),
                 progress: bool = True, report: bool = True, log: Callable[[str], None] = print,
                 command: str | None = None) -> AblationResult:
    """Run the grid of ``spec`` and write OUT/runs/*, OUT/table.{md,csv,json} (+ OUT/report.html).

    ``map_dir``: a map folder or a loaded :class:`~meshloc.mapping.MapFolder`. Only queries
    with ground truth take part (the table needs it); a query the localizer cannot attempt
    (bad image, no prior for a prior-based strategy) is a ``no_fix`` of that run.
    """
    from tqdm import tqdm

    from meshloc import features

    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    ds = Dataset.load(dataset_dir, require_images=False)
    if not ds.gt:
        raise InputError(ds.root / "gt_poses.txt", "missing or empty: an ablation table needs ground-truth poses")
    names = select_queries([n for n in ds.names if n in ds.gt], spec.n_queries)
    runs = spec.runs()
    m = _load_map(map_dir)
    _check_same_frame(m, ds)
    needs_prior = any(r.config.strategy in NEEDS_PRIOR for r in runs)
    if needs_prior and not ds.priors:
        raise InputError(ds.root / "priors.csv", "missing: the strategies "
                         + ", ".join(sorted({r.config.strategy for r in runs} & NEEDS_PRIOR)) + " need priors")

    # One base localizer loads everything (a strategy that needs retrieval and the prior), the
    # rows derive from it; every matcher is built (and its weights checked) before any work.
    base_cfg = dataclasses.replace(spec.base, strategy="gfr-snnr-lfr", matcher=spec.matchers[0], iterations=1)
    base = _RunLocalizer(m, base_cfg)
    try:
        matchers = {spec.matchers[0]: base.matcher}
        for name in spec.matchers[1:]:
            matchers[name] = features.create(name, max_size=base_cfg.max_size, max_keypoints=base_cfg.max_keypoints,
                                             weights=base_cfg.weights)
        work = SharedWork(m, base.renderer, enabled=spec.cache, view_image_cache=spec.view_image_cache)
        work.search_k = min(m.n_views, max([r.retrieval_k or 1 for r in runs]))
        locs = [base.derive(r, matchers[r.matcher], work) for r in runs]
        log(f"ablation: {len(runs)} runs x {len(names)} queries ({', '.join(r.key for r in runs)})")
        results: dict[str, list[QueryResult]] = {r.key: [] for r in runs}
        images: dict[tuple[str, str], bytes] = {}
        by_name = {q.name: q for q in ds.queries}
        bar = tqdm(total=len(runs) * len(names), desc="ablate", unit="run-query", disable=not progress,
                   dynamic_ncols=True)
        n_ok: Counter[str] = Counter()
        for name in names:
            q = by_name[name]
            work.start_query()
            read_times: dict[str, float] = {}
            pkg, read_error = None, None
            t0 = time.perf_counter()
            try:
                image = read_query_image(q.image_path)
                pkg = QueryPackage(name, image, q.camera, ds.priors.get(name), None, ds.gt.get(name))
            except MeshlocError as e:
                read_error = f"{BAD_INPUT}: {e}"
            read_times["read"] = time.perf_counter() - t0  # read once, charged to every run
            for r, loc in zip(runs, locs):
                bar.set_postfix_str(f"{r.key} {name}", refresh=False)
                times = dict(read_times)
                res, lz = None, None
                if read_error is not None:
                    res = QueryResult(name, "no_fix", reason=read_error, times=times)
                else:
                    work.account = _Account(r.config.strategy)
                    try:
                        lz = loc.run(pkg, times)
                        res = work.account.apply(lz.result)
                    except LocalizationError as e:
                        res = QueryResult(name, "no_fix", reason=str(e), times=times)
                    except MeshlocError as e:
                        res = QueryResult(name, "no_fix", reason=f"{BAD_INPUT}: {e}", times=times)
                    finally:
                        work.account = None
                results[r.key].append(res)
                n_ok[r.key] += res.status == "ok"
                if spec.match_images and lz is not None and report:
                    jpg = _match_jpeg(lz)
                    if jpg is not None:
                        images[(r.key, name)] = jpg
                bar.update(1)
        bar.close()
    finally:
        base.close()

    # Write every run's folder, then score it by reading it back: the table is exactly what
    # `meshloc evaluate` gives on that folder.
    gt = {n: ds.gt[n] for n in names}
    outcomes = []
    rows = []
    for r in runs:
        folder = out_dir / RUNS_DIR / r.key
        write_results(folder, results[r.key])
        back = read_results(folder)
        metrics = evaluate(back, gt, spec.thresholds)
        write_json_atomic(folder / "metrics.json", metrics.to_json())
        reasons = Counter(x.reason.split(":")[0] for x in back if x.reason)
        write_json_atomic(folder / "run.json", {
            "map": str(Path(m.root).resolve()), "dataset": str(ds.root.resolve()), "init": r.init,
            "matcher": r.matcher, "config": dataclasses.asdict(r.config), "n_queries": len(back),
            "n_ok": sum(x.status == "ok" for x in back), "no_fix_reasons": dict(reasons),
            "shared_cache": spec.cache,
        })
        outcomes.append(RunOutcome(r, folder, back, metrics))
        rows.append(TableRow(r.init, r.matcher, f"{RUNS_DIR}/{r.key}", r.is_oracle, metrics.to_json(),
                             funnel_summary(back), r.retrieval_k))
    table = AblationTable(spec.thresholds, tuple(rows))
    res = AblationResult(out_dir, spec, outcomes, table, ds, m, names, time.perf_counter() - t_start,
                         dict(work.counts), dict(work.hits), images, command)
    write_tables(res)
    if report:
        from meshloc.evaluation.report import write_report

        write_report(res, out_dir / "report.html")
    return res


def write_tables(res: AblationResult) -> None:
    t = res.table
    write_text_atomic(res.out_dir / "table.md", t.to_markdown())
    write_text_atomic(res.out_dir / "table.csv", t.to_csv())
    j = t.to_json()
    j.update({
        "map": str(Path(res.map.root).resolve()), "dataset": str(res.dataset.root.resolve()),
        "queries": res.names, "seconds": round(res.seconds, 2), "shared_cache": res.spec.cache,
        "work_counts": res.work_counts, "work_hits": res.work_hits,
        "funnel_text": [funnel_text(row.funnel, o.spec, row.metrics["recall"][-1], t.thresholds[-1])
                        for row, o in zip(t.rows, res.runs)],
    })
    if res.command:
        j["command"] = res.command
    write_json_atomic(res.out_dir / "table.json", j)

"""Running an ablation grid: one localizer per row over shared parts, query-major.

The grid runs query-major (every run on query 1, then every run on query 2, ...) so that the
work two runs share is done once and held only as long as it is needed
(:mod:`~meshloc.evaluation.ablation.caches`). Each run writes ``OUT/runs/<init>__<matcher>/``
(results.csv + poses.txt, which ``meshloc evaluate`` scores, plus run.json and
metrics.json); the table is computed from those folders, exactly as ``meshloc evaluate``
computes it.

Each finished query (all rows) is journaled at once (``OUT/.journal.jsonl``, its match images
under ``OUT/.journal-images/``), so SIGINT/SIGTERM lose nothing finished and ``resume=True``
continues with the same table; an unexpected exception costs that run that query (``internal
error: ...``, traceback in ``OUT/errors.log``).
"""

from __future__ import annotations

import dataclasses
import functools
import shutil
import time
import traceback
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

from meshloc.datasets import Dataset
from meshloc.datasets.results import (
    QueryResult, ResultJournal, read_results, result_from_json, result_to_json, write_results,
)
from meshloc.errors import InputError, Interrupted, MeshlocError
from meshloc.evaluation.ablation.caches import (
    Account, CachedDescriptor, CachedIndex, CachedMatcher, CachedRenderer, SharedViewFeatures, SharedWork,
)
from meshloc.evaluation.ablation.results import AblationResult, RunOutcome
from meshloc.evaluation.ablation.spec import AblationSpec, RunSpec, select_queries
from meshloc.evaluation.ablation.table import AblationTable, TableRow
from meshloc.evaluation.funnel import funnel_sentence, funnel_summary
from meshloc.evaluation.metrics import evaluate
from meshloc.localization.localizer import Localization, Localizer, label_policy
from meshloc.localization.query import LocalizationError, QueryPackage, read_query_image
from meshloc.localization.refine import BAD_INPUT
from meshloc.localization.run import ERRORS_FILE, check_same_frame, internal_error_result, run_key
from meshloc.localization.strategies import NEEDS_PRIOR, NEEDS_RETRIEVAL
from meshloc.localization.view_features import StoredViewFeatures, ViewFeatures
from meshloc.util.dask_pool import Pool
from meshloc.util.files import write_bytes_atomic, write_json_atomic, write_text_atomic
from meshloc.util.interrupt import terminate_as_interrupt

RUNS_DIR = "runs"
JOURNAL_IMAGES = ".journal-images"
TABLE_FILES = ("table.md", "table.csv", "table.json")
MATCH_IMAGE_WIDTH = 960  # match images kept for the report are downscaled to this width (JPEG)


def match_jpeg(loc: Localization) -> bytes | None:
    """The run's match image of one query, downscaled, as JPEG bytes for the report."""
    import cv2

    from meshloc.evaluation.viz import localization_image

    img = localization_image(loc)
    if img.shape[1] > MATCH_IMAGE_WIDTH:
        s = MATCH_IMAGE_WIDTH / img.shape[1]
        img = cv2.resize(img, (MATCH_IMAGE_WIDTH, max(1, round(img.shape[0] * s))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
    return buf.tobytes() if ok else None


def _run_localizers(m: Any, runs: list[RunSpec], spec: AblationSpec) -> tuple[list[Localizer], Any, SharedWork | None]:
    """One Localizer per row over one loaded descriptor, index, renderer and set of matchers
    (each matcher built, and its weights checked, before any work); with ``spec.cache`` their
    parts are the caching wrappers of one :class:`SharedWork`. A run whose matcher's family the map
    stores (and ``stored_features`` on, the default) reads map views from the store, as ``meshloc
    localize`` does: the grid measures the pipeline that localize runs."""
    import renderers
    from meshloc import features

    base = spec.base
    retrieval = any(r.config.strategy in NEEDS_RETRIEVAL for r in runs)
    descriptor = m.descriptor() if retrieval else None
    index = m.index() if retrieval else None
    renderer = renderers.create(base.backend or m.manifest.get("renderer", "embree"), m.load_scene())
    matchers = {name: features.create(name, max_size=base.max_size, max_keypoints=base.max_keypoints,
                                      weights=base.weights) for name in spec.matchers}
    work = None
    if spec.cache:
        work = SharedWork(m, renderer, spec.view_image_cache,
                          search_k=min(m.n_views, max([r.retrieval_k or 1 for r in runs])))
    # one store reader per (matcher, policy): the runs share its Features objects, so CachedMatcher
    # (keyed by their ids) shares the matches too
    stored: dict[tuple, StoredViewFeatures] = {}
    cache = max(r.config.feature_cache for r in runs)

    def store_source(r: RunSpec, matcher: Any, policy: Any) -> StoredViewFeatures | None:
        if not (r.config.stored_features and matcher.family in m.feature_families):
            return None
        key = (r.matcher, policy.drop_ids)
        if key not in stored:
            stored[key] = StoredViewFeatures(m, m.feature_store(matcher.family), matcher, cache, policy)
        return stored[key]

    locs = []
    for r in runs:
        matcher = matchers[r.matcher]
        policy = label_policy(m, r.config)
        from_store = store_source(r, matcher, policy)
        if work is None:
            locs.append(Localizer(m, descriptor, index, renderer, matcher, r.config, policy=policy,
                                  view_features=from_store or ViewFeatures(m, renderer, matcher, r.config.feature_cache,
                                                                           policy)))
            continue
        locs.append(Localizer(
            m, None if descriptor is None else CachedDescriptor(descriptor, work),
            None if index is None else CachedIndex(index, work), CachedRenderer(renderer, work),
            CachedMatcher(matcher, work, r.config.strategy), r.config, policy=policy,
            view_features=from_store or SharedViewFeatures(work, r.matcher, matcher, r.config.feature_cache, policy)))
    return locs, renderer, work


class GridWorker:
    """What one process holds to run the grid: the map's parts, one Localizer per row, the shared work.

    :meth:`run_query` runs every row on one query; the processes of a
    :class:`~meshloc.util.dask_pool.Pool` split the queries between them, and a query's results
    do not depend on which process ran it (the caches change only the time).
    """

    def __init__(self, map_dir: Any, dataset_dir: str, spec: AblationSpec, match_images: bool,
                 allow_outside_paths: bool = False) -> None:
        from meshloc.mapping import MapFolder

        self.map = MapFolder.load(map_dir) if isinstance(map_dir, (str, Path)) else map_dir
        self.map.import_plugins()
        self.ds = Dataset.load(dataset_dir, require_images=False, allow_outside_paths=allow_outside_paths)
        self.by_name = {q.name: q for q in self.ds.queries}
        self.spec, self.runs, self.match_images = spec, spec.runs(), match_images
        self.locs, self.renderer, self.work = _run_localizers(self.map, self.runs, spec)

    def run_query(self, name: str) -> tuple[list[QueryResult], dict[str, bytes], Counter, Counter, dict[str, str]]:
        """(one result per row, match JPEGs by row key, work done, cache hits, tracebacks of
        internal errors by row key) for query ``name``."""
        work = self.work
        before = (Counter(work.counts), Counter(work.hits)) if work is not None else (Counter(), Counter())
        if work is not None:
            work.start_query()
        q = self.by_name[name]
        pkg, read_error = None, None
        t0 = time.perf_counter()
        try:
            image = read_query_image(q.image_path)
            pkg = QueryPackage(name, image, q.camera, self.ds.priors.get(name), None, self.ds.gt.get(name))
        except MeshlocError as e:
            read_error = f"{BAD_INPUT}: {e}"
        read_times = {"read": time.perf_counter() - t0}  # read once, charged to every run
        row, jpegs, tracebacks = [], {}, {}
        for r, loc in zip(self.runs, self.locs):
            res, lz, tb = _run_one(loc, r, name, pkg, read_error, dict(read_times), work)
            row.append(res)
            if tb is not None:
                tracebacks[r.key] = tb
            if self.match_images and lz is not None:
                jpg = match_jpeg(lz)
                if jpg is not None:
                    jpegs[r.key] = jpg
        if work is None:
            return row, jpegs, Counter(), Counter(), tracebacks
        return row, jpegs, Counter(work.counts) - before[0], Counter(work.hits) - before[1], tracebacks

    def close(self) -> None:
        self.renderer.close()


def run_ablation(map_dir: Any, dataset_dir: str | Path, out_dir: str | Path, spec: AblationSpec = AblationSpec(),
                 progress: bool = True, report: bool = True, log: Callable[[str], None] = print,
                 command: str | None = None, workers: int = 0, scheduler: str | None = None,
                 allow_outside_paths: bool = False, resume: bool = False) -> AblationResult:
    """Run the grid of ``spec`` and write OUT/runs/*, OUT/table.{md,csv,json} (+ OUT/report.html).

    ``map_dir``: a map folder or a loaded :class:`~meshloc.mapping.MapFolder`. Only queries
    with ground truth take part (the table needs it); a query the localizer cannot attempt
    (bad image, no prior for a prior-based strategy) is a ``no_fix`` of that run.
    ``workers`` / ``scheduler``: split the queries over processes (:class:`GridWorker`); the
    table is the same, only the times differ. ``resume``: continue an interrupted run of the
    same grid, map and dataset (see the module notes).
    """
    from tqdm import tqdm

    from meshloc.mapping import MapFolder

    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    ds = Dataset.load(dataset_dir, require_images=False, allow_outside_paths=allow_outside_paths)
    if not ds.gt:
        raise InputError(ds.root / "gt_poses.txt", "missing or empty: an ablation table needs ground-truth poses")
    names = select_queries([n for n in ds.names if n in ds.gt], spec.n_queries)
    runs = spec.runs()
    m = MapFolder.load(map_dir) if isinstance(map_dir, (str, Path)) else map_dir
    check_same_frame(m, ds)
    needs_prior = any(r.config.strategy in NEEDS_PRIOR for r in runs)
    if needs_prior and not ds.priors:
        raise InputError(ds.root / "priors.csv", "missing: the strategies "
                         + ", ".join(sorted({r.config.strategy for r in runs} & NEEDS_PRIOR)) + " need priors")

    log(f"ablation: {len(runs)} runs x {len(names)} queries ({', '.join(r.key for r in runs)})")
    results: dict[str, list[QueryResult | None]] = {r.key: [None] * len(names) for r in runs}
    images: dict[tuple[str, str], bytes] = {}
    counts: Counter[str] = Counter()
    hits: Counter[str] = Counter()
    journal = ResultJournal(out_dir, run_key(m.root, dataclasses.asdict(spec), ds, names))
    image_dir = out_dir / JOURNAL_IMAGES
    done = journal.read() if resume else {}
    journal.start(fresh=not resume)
    if not resume:
        shutil.rmtree(image_dir, ignore_errors=True)
        (out_dir / ERRORS_FILE).unlink(missing_ok=True)
    index = {n: i for i, n in enumerate(names)}
    for name, rec in done.items():
        for r in runs:
            results[r.key][index[name]] = result_from_json(rec["rows"][r.key])
        for key in rec["images"]:
            images[(key, name)] = (image_dir / f"{index[name]}" / f"{key}.jpg").read_bytes()
        counts.update(rec["counts"])
        hits.update(rec["hits"])
    todo = [n for n in names if n not in done]
    grid = m if workers == 0 and scheduler is None else str(Path(m.root).resolve())  # workers load it by path
    factory = functools.partial(GridWorker, grid, str(ds.root), spec, spec.match_images and report,
                                allow_outside_paths)
    try:
        with terminate_as_interrupt(), \
                Pool(factory, workers=workers, scheduler=scheduler, threads=spec.base.threads or 1,
                     name="meshloc-ablate") as pool, \
                tqdm(total=len(runs) * len(names), initial=len(runs) * len(done), desc="ablate",
                     unit="run-query", disable=not progress, dynamic_ncols=True) as bar:
            for j, (row, jpegs, c, h, tracebacks) in pool.map("run_query", [(n,) for n in todo]):
                name = todo[j]
                i = index[name]
                for r, res in zip(runs, row):
                    results[r.key][i] = res
                for key, tb in tracebacks.items():
                    with open(out_dir / ERRORS_FILE, "a", encoding="utf-8") as f:
                        f.write(f"--- query {name} run {key}\n{tb.rstrip()}\n")
                for key, jpg in jpegs.items():  # the images first: a journal line promises them
                    write_bytes_atomic(image_dir / f"{i}" / f"{key}.jpg", jpg)
                    images[(key, name)] = jpg
                journal.append(name, {"rows": {r.key: result_to_json(res) for r, res in zip(runs, row)},
                                      "images": sorted(jpegs), "counts": dict(c), "hits": dict(h)})
                counts.update(c)
                hits.update(h)
                bar.update(len(runs))
                bar.set_postfix_str(name, refresh=False)
    except KeyboardInterrupt:
        journal.close()
        n_done = sum(results[runs[0].key][i] is not None for i in range(len(names))) if runs else 0
        raise Interrupted(f"{n_done} of {len(names)} queries finished (all runs), kept in {journal.path}; "
                          f"continue with --resume") from None
    finally:
        journal.close()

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
            "matcher": r.matcher, "config": r.config.to_dict(), "n_queries": len(back),
            "n_ok": sum(x.status == "ok" for x in back), "no_fix_reasons": dict(reasons),
            "shared_cache": spec.cache,
        })
        outcomes.append(RunOutcome(r, folder, back, metrics))
        rows.append(TableRow(r.init, r.matcher, f"{RUNS_DIR}/{r.key}", r.is_oracle, metrics.to_json(),
                             funnel_summary(back), r.retrieval_k))
    table = AblationTable(spec.thresholds, tuple(rows))
    res = AblationResult(out_dir, spec, outcomes, table, ds, m, names, time.perf_counter() - t_start,
                         dict(counts), dict(hits), images, command)
    write_tables(res)
    if report:
        from meshloc.evaluation.report import write_report

        write_report(res, out_dir / "report.html")
    journal.close(remove=True)
    shutil.rmtree(image_dir, ignore_errors=True)
    return res


def _run_one(loc: Localizer, r: RunSpec, name: str, pkg: QueryPackage | None, read_error: str | None,
             times: dict[str, float], work: SharedWork | None
             ) -> tuple[QueryResult, Localization | None, str | None]:
    """One run on one query; a query it cannot attempt is a no_fix with the reason, and so is an
    unexpected exception (its traceback is the third value)."""
    if read_error is not None:
        return QueryResult(name, "no_fix", reason=read_error, times=times), None, None
    if work is not None:
        work.account = Account(r.config.strategy)
    try:
        lz = loc.run(pkg, times)
        return (lz.result if work is None else work.account.apply(lz.result)), lz, None
    except LocalizationError as e:
        return QueryResult(name, "no_fix", reason=str(e), times=times), None, None
    except MeshlocError as e:
        return QueryResult(name, "no_fix", reason=f"{BAD_INPUT}: {e}", times=times), None, None
    except Exception as e:  # noqa: BLE001 - a bug must cost one cell of the grid, not the grid
        return internal_error_result(name, e, times), None, traceback.format_exc()
    finally:
        if work is not None:
            work.account = None


def write_tables(res: AblationResult) -> None:
    t = res.table
    write_text_atomic(res.out_dir / "table.md", t.to_markdown())
    write_text_atomic(res.out_dir / "table.csv", t.to_csv())
    j = t.to_json()
    j.update({
        "map": str(Path(res.map.root).resolve()), "dataset": str(res.dataset.root.resolve()),
        "queries": res.names, "seconds": round(res.seconds, 2), "shared_cache": res.spec.cache,
        "work_counts": res.work_counts, "work_hits": res.work_hits,
        "funnel_text": [funnel_sentence(row.funnel, o.spec.funnel_run(row.metrics["recall"][-1], t.thresholds[-1]))
                        for row, o in zip(t.rows, res.runs)],
    })
    if res.command:
        j["command"] = res.command
    write_json_atomic(res.out_dir / "table.json", j)

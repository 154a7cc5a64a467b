"""Localize a whole DATASET.md folder and write the results folder (poses.txt, results.csv, run.json).

>>> results = localize_queries("out/map", config, "data/city", "out/results", workers=2)
>>> with Localizer.from_map("out/map", config) as loc:            # or with a Localizer at hand
...     results = localize_dataset(loc, "data/city", "out/results")

:func:`localize_queries` spreads the queries over processes (:class:`meshloc.util.dask_pool.Pool`:
``workers=0`` this process, ``workers=N`` a local Dask cluster, ``scheduler=ADDR`` an existing
one); each process loads the map once (:class:`DatasetLocalizer`) and results stream back. A
query's result does not depend on where it ran, so the folder is the same either way.

Bad input of one query (unreadable image, wrong image size, missing prior) gives that query
a ``no_fix`` with the reason; the others go on. So does an unexpected exception: reason
``internal error: <type>: <message>``, its traceback appended to ``OUT/errors.log``.
``on_query(name, localization)`` is called after each query that was attempted (the CLI writes
match images with it); with workers it runs in the worker, so it must be picklable.

Nothing finished is lost: each result is appended to ``OUT/.journal.jsonl`` (synced) as it
arrives. SIGINT/SIGTERM stop the run, write the finished rows (run.json says
``"complete": false``) and raise :class:`~meshloc.errors.Interrupted`; ``resume=True`` skips the
journal's queries and gives the same files as a run that was never stopped. The journal is
keyed by the map's manifest, the dataset's index files, the settings and the query names, so a
resume with anything changed is refused; it is removed once the run completes.
"""

from __future__ import annotations

import functools
import hashlib
import json
import traceback
from collections import Counter
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from meshloc.datasets import Dataset
from meshloc.datasets.results import QueryResult, ResultJournal, result_from_json, result_to_json, write_results
from meshloc.errors import InputError, Interrupted, MeshlocError
from meshloc.localization.localizer import Localization, Localizer, StageTimer
from meshloc.localization.query import LocalizationError, QueryPackage, check_query_image, read_query_image
from meshloc.localization.refine import BAD_INPUT
from meshloc.util.files import write_json_atomic
from meshloc.util.interrupt import terminate_as_interrupt

RUN_FILE = "run.json"
ERRORS_FILE = "errors.log"
INTERNAL_ERROR = "internal error"


def check_same_frame(map_folder: Any, ds: Dataset) -> None:
    """Refuse a dataset whose CRS / origin differ from the map's: priors would be misplaced."""
    mf, df = map_folder.frame, ds.frame
    if mf.crs != df.crs or not np.allclose(mf.origin, df.origin, atol=1e-6):
        raise InputError(ds.root / "dataset.json",
                         f"the dataset's frame (crs {df.crs}, origin {df.origin.tolist()}) differs from the "
                         f"map's (crs {mf.crs}, origin {mf.origin.tolist()}); priors would be misplaced")


def select_names(ds: Dataset, names: Sequence[str] | None) -> list:
    """The dataset's queries, or only ``names`` (in dataset order); an unknown name is refused."""
    if names is None:
        return list(ds.queries)
    known = set(ds.names)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise InputError(ds.root / "queries.txt", f"no query named {unknown[0]!r}")
    wanted = set(names)
    return [q for q in ds.queries if q.name in wanted]


def localize_one(loc: Localizer, ds: Dataset, query) -> tuple[QueryResult, Localization | None, str | None]:
    """One dataset query: its result (a no_fix with the reason when it cannot be attempted), the
    Localization, and the traceback of an unexpected exception (which becomes a no_fix too)."""
    times: dict[str, float] = {}
    try:
        with StageTimer(times, "read"):
            image = read_query_image(query.image_path)
            check_query_image(image, query.camera, query.image_path)
            pkg = QueryPackage(query.name, image, query.camera, ds.priors.get(query.name), None, ds.gt.get(query.name))
        lz = loc.run(pkg, times)
        return lz.result, lz, None
    except LocalizationError as e:
        return QueryResult(query.name, "no_fix", reason=str(e), times=times), None, None
    except MeshlocError as e:  # InputError and the like: this query only
        return QueryResult(query.name, "no_fix", reason=f"{BAD_INPUT}: {e}", times=times), None, None
    except Exception as e:  # noqa: BLE001 - a bug must cost one query, not the run
        return internal_error_result(query.name, e, times), None, traceback.format_exc()


def internal_error_reason(e: BaseException) -> str:
    """``internal error: <type>: <message>`` on one line (the message's whitespace folded, cut at 300)."""
    message = " ".join(str(e).split())[:300]
    return f"{INTERNAL_ERROR}: {type(e).__name__}: {message}"


def internal_error_result(name: str, e: BaseException, times: dict[str, float]) -> QueryResult:
    """The no_fix of a query that hit an unexpected exception (one line: the type and message)."""
    return QueryResult(name, "no_fix", reason=internal_error_reason(e), times=times)


def append_error_log(out_dir: Path, name: str, tb: str) -> None:
    """One query's traceback into OUT/errors.log (appended: the log of the whole run)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / ERRORS_FILE, "a", encoding="utf-8") as f:
        f.write(f"--- query {name}\n{tb.rstrip()}\n")


def localize_dataset(loc: Localizer, dataset_dir: str | Path, out_dir: str | Path, *, progress: bool = True,
                     names: Sequence[str] | None = None,
                     on_query: Callable[[str, Localization], None] | None = None,
                     allow_outside_paths: bool = False) -> list[QueryResult]:
    """Localize every query of a DATASET.md folder (or ``names``) and write the results folder."""
    from tqdm import tqdm

    ds = Dataset.load(dataset_dir, require_images=False, allow_outside_paths=allow_outside_paths)
    check_same_frame(loc.map, ds)
    queries = select_names(ds, names)
    out_dir = Path(out_dir)
    results: list[QueryResult] = []
    n_ok = 0
    bar = tqdm(queries, desc="localize", unit="query", disable=not progress, dynamic_ncols=True)
    for query in bar:
        res, lz, tb = localize_one(loc, ds, query)
        if tb is not None:
            append_error_log(out_dir, query.name, tb)
        results.append(res)
        n_ok += res.status == "ok"
        bar.set_postfix(ok=f"{n_ok}/{len(results)}")
        if on_query is not None and lz is not None:
            on_query(query.name, lz)
    write_results(out_dir, results)
    write_run(out_dir, loc, ds.root, results)
    return results


def write_run(out_dir: Path, loc: Localizer, dataset: Path, results: Sequence[QueryResult], **extra: Any) -> None:
    """run.json: map, dataset, settings, counts and no_fix reasons of a results folder."""
    write_run_json(out_dir, loc.map.root, loc.config, loc.backend, dataset, results, **extra)


def write_run_json(out_dir: Path, map_root, config, backend: str, dataset: Path, results: Sequence[QueryResult],
                   **extra: Any) -> None:
    reasons = Counter(r.reason.split(":")[0] for r in results if r.reason)
    write_json_atomic(Path(out_dir) / RUN_FILE, {
        "map": str(Path(map_root).resolve()), "dataset": str(Path(dataset).resolve()),
        "config": config.to_dict(), "backend": backend,
        "n_queries": len(results), "n_ok": sum(r.status == "ok" for r in results), "no_fix_reasons": dict(reasons),
        "complete": True, **extra,
    })


class DatasetLocalizer:
    """What one process holds to localize a dataset's queries by name: the Localizer, the dataset."""

    def __init__(self, map_dir: str, config, dataset_dir: str, on_query: Callable | None = None,
                 allow_outside_paths: bool = False, allow_network: str | None = None) -> None:
        self.loc = Localizer.from_map(map_dir, config, allow_network=allow_network,
                                      allow_outside_paths=allow_outside_paths)
        self.ds = Dataset.load(dataset_dir, require_images=False, allow_outside_paths=allow_outside_paths)
        self.queries = {q.name: q for q in self.ds.queries}
        self.on_query = on_query

    def run(self, name: str) -> tuple[QueryResult, str | None]:
        """The query's result and the traceback of an internal error (None when there was none)."""
        res, lz, tb = localize_one(self.loc, self.ds, self.queries[name])
        if self.on_query is not None and lz is not None:
            self.on_query(name, lz)
        return res, tb

    def close(self) -> None:
        self.loc.close()


def run_key(map_root: Path, settings: Any, ds: Dataset, names: Sequence[str]) -> str:
    """What makes two runs the same: the map's manifest, the dataset's index files (not its
    images: hashing them would cost a read of every image), the settings (JSON-able) and the
    query names."""
    h = hashlib.sha256()
    for path in [Path(map_root) / "manifest.json",
                 *sorted(p for p in ds.root.iterdir() if p.is_file() and p.suffix in (".txt", ".csv", ".json"))]:
        h.update(path.name.encode() + b"\0" + hashlib.sha256(path.read_bytes()).digest())
    h.update(json.dumps({"settings": settings, "names": list(names)}, sort_keys=True, default=str).encode())
    return h.hexdigest()


def localize_queries(map_dir: str | Path, config, dataset_dir: str | Path, out_dir: str | Path, *,
                     workers: int = 0, scheduler: str | None = None, progress: bool = True,
                     names: Sequence[str] | None = None, on_query: Callable | None = None,
                     allow_outside_paths: bool = False, allow_network: str | None = None,
                     resume: bool = False) -> list[QueryResult]:
    """Localize the dataset's queries (or ``names``) in ``workers`` processes; write the results
    folder. ``resume`` continues an interrupted run of the same settings (see the module notes)."""
    from tqdm import tqdm

    from meshloc.mapping import MapFolder
    from meshloc.util.dask_pool import Pool

    ds = Dataset.load(dataset_dir, require_images=False, allow_outside_paths=allow_outside_paths)
    m = MapFolder.load(map_dir)
    check_same_frame(m, ds)  # here, before any worker starts: one clear error
    queries = select_names(ds, names)
    out_dir = Path(out_dir)
    journal = ResultJournal(out_dir, run_key(m.root, config.to_dict(), ds, [q.name for q in queries]))
    done = journal.read() if resume else {}
    journal.start(fresh=not resume)
    if not resume and out_dir.is_dir():
        (out_dir / ERRORS_FILE).unlink(missing_ok=True)
    finished = {name: result_from_json(rec) for name, rec in done.items()}
    todo = [q for q in queries if q.name not in finished]
    factory = functools.partial(DatasetLocalizer, str(Path(map_dir).resolve()), config,
                                str(Path(dataset_dir).resolve()), on_query, allow_outside_paths, allow_network)
    n_ok = sum(r.status == "ok" for r in finished.values())
    backend = config.backend or m.manifest.get("renderer", "embree")
    description = "single process"
    try:
        with terminate_as_interrupt(), \
                Pool(factory, workers=workers, scheduler=scheduler, threads=config.threads or 1,
                     name="meshloc-localize") as pool, \
                tqdm(total=len(queries), initial=len(finished), desc="localize", unit="query",
                     disable=not progress, dynamic_ncols=True) as bar:
            description = pool.description
            for i, (res, tb) in pool.map("run", [(q.name,) for q in todo]):
                if tb is not None:
                    append_error_log(out_dir, res.name, tb)
                journal.append(res.name, result_to_json(res))
                finished[res.name] = res
                n_ok += res.status == "ok"
                bar.update(1)
                bar.set_postfix(ok=f"{n_ok}/{bar.n}")
    except KeyboardInterrupt:
        journal.close()
        kept = [finished[q.name] for q in queries if q.name in finished]
        if not kept:
            raise Interrupted("no query had finished; nothing was written") from None
        write_results(out_dir, kept)
        write_run_json(out_dir, m.root, config, backend, ds.root, kept, workers=description, complete=False,
                       n_planned=len(queries))
        raise Interrupted(f"{len(kept)} of {len(queries)} queries finished and written to {out_dir}; "
                          f"continue with --resume") from None
    except BaseException:
        journal.close()  # kept for --resume
        raise
    results = [finished[q.name] for q in queries]
    write_results(out_dir, results)
    write_run_json(out_dir, m.root, config, backend, ds.root, results, workers=description)
    journal.close(remove=True)
    return results

"""Localize a whole DATASET.md folder and write the results folder (poses.txt, results.csv, run.json).

>>> results = localize_queries("out/map", config, "data/city", "out/results", workers=2)
>>> with Localizer.from_map("out/map", config) as loc:            # or with a Localizer at hand
...     results = localize_dataset(loc, "data/city", "out/results")

:func:`localize_queries` spreads the queries over processes (:class:`meshloc.util.dask_pool.Pool`:
``workers=0`` this process, ``workers=N`` a local Dask cluster, ``scheduler=ADDR`` an existing
one); each process loads the map once (:class:`DatasetLocalizer`) and results stream back. A
query's result does not depend on where it ran, so the folder is the same either way.

Bad input of one query (unreadable image, wrong image size, missing prior) gives that query
a ``no_fix`` with the reason; the others go on. ``on_query(name, localization)`` is called
after each query that was attempted (the CLI writes match images with it); with workers it
runs in the worker, so it must be picklable.
"""

from __future__ import annotations

import functools
from collections import Counter
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from meshloc.datasets import Dataset
from meshloc.datasets.results import QueryResult, write_results
from meshloc.errors import InputError, MeshlocError
from meshloc.localization.localizer import Localization, Localizer, StageTimer
from meshloc.localization.query import LocalizationError, QueryPackage, check_query_image, read_query_image
from meshloc.localization.refine import BAD_INPUT
from meshloc.util.files import write_json_atomic

RUN_FILE = "run.json"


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


def localize_one(loc: Localizer, ds: Dataset, query) -> tuple[QueryResult, Localization | None]:
    """One dataset query: its result (a no_fix with the reason when it cannot be attempted)."""
    times: dict[str, float] = {}
    try:
        with StageTimer(times, "read"):
            image = read_query_image(query.image_path)
            check_query_image(image, query.camera, query.image_path)
            pkg = QueryPackage(query.name, image, query.camera, ds.priors.get(query.name), None, ds.gt.get(query.name))
        lz = loc.run(pkg, times)
        return lz.result, lz
    except LocalizationError as e:
        return QueryResult(query.name, "no_fix", reason=str(e), times=times), None
    except MeshlocError as e:  # InputError and the like: this query only
        return QueryResult(query.name, "no_fix", reason=f"{BAD_INPUT}: {e}", times=times), None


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
        res, lz = localize_one(loc, ds, query)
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
        **extra,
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

    def run(self, name: str) -> QueryResult:
        res, lz = localize_one(self.loc, self.ds, self.queries[name])
        if self.on_query is not None and lz is not None:
            self.on_query(name, lz)
        return res

    def close(self) -> None:
        self.loc.close()


def localize_queries(map_dir: str | Path, config, dataset_dir: str | Path, out_dir: str | Path, *,
                     workers: int = 0, scheduler: str | None = None, progress: bool = True,
                     names: Sequence[str] | None = None, on_query: Callable | None = None,
                     allow_outside_paths: bool = False, allow_network: str | None = None) -> list[QueryResult]:
    """Localize the dataset's queries (or ``names``) in ``workers`` processes; write the results folder."""
    from tqdm import tqdm

    from meshloc.mapping import MapFolder
    from meshloc.util.dask_pool import Pool

    ds = Dataset.load(dataset_dir, require_images=False, allow_outside_paths=allow_outside_paths)
    m = MapFolder.load(map_dir)
    check_same_frame(m, ds)  # here, before any worker starts: one clear error
    queries = select_names(ds, names)
    factory = functools.partial(DatasetLocalizer, str(Path(map_dir).resolve()), config,
                                str(Path(dataset_dir).resolve()), on_query, allow_outside_paths, allow_network)
    results: list[QueryResult | None] = [None] * len(queries)
    n_ok = 0
    with Pool(factory, workers=workers, scheduler=scheduler, threads=config.threads or 1,
              name="meshloc-localize") as pool, \
            tqdm(total=len(queries), desc="localize", unit="query", disable=not progress, dynamic_ncols=True) as bar:
        for i, res in pool.map("run", [(q.name,) for q in queries]):
            results[i] = res
            n_ok += res.status == "ok"
            bar.update(1)
            bar.set_postfix(ok=f"{n_ok}/{bar.n}")
        description = pool.description
    write_results(out_dir, results)
    backend = config.backend or m.manifest.get("renderer", "embree")
    write_run_json(out_dir, m.root, config, backend, ds.root, results, workers=description)
    return results

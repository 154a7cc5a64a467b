"""Localize a whole DATASET.md folder with a :class:`~meshloc.localization.localizer.Localizer`
and write the results folder (poses.txt, results.csv, run.json).

>>> with Localizer.from_map("out/map", config) as loc:
...     results = localize_dataset(loc, "data/city", "out/results")

Bad input of one query (unreadable image, wrong image size, missing prior) gives that query
a ``no_fix`` with the reason; the others go on. ``on_query(name, localization)`` is called
after each query that was attempted (the CLI writes match images with it).
"""

from __future__ import annotations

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
    reasons = Counter(r.reason.split(":")[0] for r in results if r.reason)
    write_json_atomic(Path(out_dir) / RUN_FILE, {
        "map": str(Path(loc.map.root).resolve()), "dataset": str(Path(dataset).resolve()),
        "config": loc.config.to_dict(), "backend": loc.backend,
        "n_queries": len(results), "n_ok": sum(r.status == "ok" for r in results), "no_fix_reasons": dict(reasons),
        **extra,
    })

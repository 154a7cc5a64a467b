"""The indoor fold protocol, whatever the queries: split, texture from the other folds, localize.

:func:`run_folds` runs it on one ZInD floor. For each of ``config.folds`` seeded folds of
the panoramas (:func:`fold_split`) it textures the floor's mesh from the panoramas of the
*other* folds (:func:`texture_scene`), then hands a :class:`Fold` to the protocol's own
``localize_fold``, which builds its database on that scene, localizes its queries and
returns one record per query. Two protocols use it: perspective crops
(:mod:`meshloc.evaluation.indoor`) and the panoramas themselves
(:mod:`meshloc.evaluation.panoramas`).

A protocol (:class:`FoldProtocol`) lists each fold's queries (cheap, in fold order),
builds one fold's database and localizer (:class:`FoldLocalizer`, the expensive part) and
turns a query into a record. A record has ``name``, ``fold``, ``textured`` (some panorama
of another fold lies in its room), ``gt`` (Pose), ``times`` (seconds per stage),
``query_result(stage)`` and ``to_json()``; the report blocks (:func:`stage_table`) are the
same for both protocols.

Nothing finished is lost (:func:`fold_journal`): every query's record is appended to
``OUT/.journal.jsonl`` (flushed and synced) as soon as it is known, and so is every fold's
build (its texture note and database facts), keyed by the tour, the floor and the settings.
SIGINT/SIGTERM stop the run with :class:`~meshloc.errors.Interrupted`; ``resume=True`` skips
the finished queries, and a fold whose queries are all finished is neither textured nor
rebuilt, so the final files equal those of an uninterrupted run (apart from timings). An
unexpected exception in one query makes its record a no_fix at every stage with reason
``internal error: <type>: <message>`` (traceback in ``OUT/errors.log``); the run goes on.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import time
import traceback
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol, Sequence

import numpy as np

from meshloc.datasets.results import QueryResult, ResultJournal
from meshloc.errors import Interrupted
from meshloc.evaluation.metrics import evaluate
from meshloc.geometry.pose import Pose
from meshloc.geometry.scene import MeshScene
from meshloc.localization.run import ERRORS_FILE, append_error_log, internal_error_reason
from meshloc.util.interrupt import terminate_as_interrupt

# An ok answer further than this from the truth is a wrong fix (the gate's failure, worse than no_fix).
WRONG_FIX_M = 1.0
# (metres, degrees): 10 cm / 50 cm / 1 m, each with 5 deg, 10 deg and no rotation bound (180).
THRESHOLDS: tuple[tuple[float, float], ...] = tuple((m, d) for m in (0.1, 0.5, 1.0) for d in (5.0, 10.0, 180.0))
STAGES = ("retrieval", "rerank", "refine")
SUBSETS = ("all", "textured", "untextured")
TEXTURES = ("colorize", "labels")
REPORT_JSON = "report.json"
REPORT_MD = "report.md"
PER_QUERY_CSV = "per_query.csv"


class FoldRecord(Protocol):
    name: str
    fold: int
    textured: bool

    @property
    def gt(self) -> Pose: ...

    @property
    def times(self) -> Mapping[str, float]: ...

    def query_result(self, stage: str) -> QueryResult: ...

    def to_json(self) -> dict: ...


@dataclass(eq=False)
class Fold:
    """What a protocol's ``localize_fold`` gets: this fold's panoramas and the mesh textured without them."""

    index: int
    names: list[str]  # the fold's panoramas (the queries come from them)
    scene: MeshScene  # textured from the other folds' panoramas
    textured_rooms: set[str]  # rooms where some panorama of another fold lies
    # the other folds' panoramas as texture sources: (rgb, camera, pose, name), at config.source_width
    sources: list = field(default_factory=list)


def textured_rooms(panos, fold_names: Sequence[str]) -> set[str]:
    """The rooms textured for a fold: those where a panorama of another fold lies (the fold's own
    panoramas are the queries, so they texture nothing)."""
    names = set(fold_names)
    return {p.room_id for p in panos if p.name not in names}


def fold_split(names: Sequence[str], folds: int, seed: int | None) -> list[list[str]]:
    """Balanced folds, each in the given order: a seeded permutation dealt round-robin, or
    (``seed=None``) ``names[k::folds]``."""
    if folds < 1:
        raise ValueError(f"folds must be >= 1, got {folds}")
    perm = np.arange(len(names)) if seed is None else np.random.default_rng(seed).permutation(len(names))
    return [[names[i] for i in sorted(perm[k::folds])] for k in range(folds)]


def texture_scene(scene, panos, images: dict[str, np.ndarray], exclude: set[str], config,
                  sources: list | None = None) -> tuple[Any, str, dict]:
    """(scene, note, stats): textured from the panoramas not in ``exclude`` (``config.texture ==
    "colorize"``, ``config.texel_size_m``, panoramas downsampled to ``config.source_width``), or
    left with its label colours (``"labels"``). ``sources``: :func:`source_panoramas` of all ``panos``,
    when already made."""
    from meshloc.meshes.colorize import colorize

    if config.texture == "labels":
        return scene, "label colours (texture=labels)", {}
    srcs = source_panoramas(panos, images, config.source_width) if sources is None else sources
    tex, stats = colorize(scene, srcs, mode="texture", texel_size_m=config.texel_size_m, exclude=exclude)
    return tex, f"colorize(texture, {config.texel_size_m} m texels, other folds' panoramas)", stats.summary()


def source_panoramas(panos, images: dict[str, np.ndarray], width: int) -> list:
    """(rgb, camera, pose, name) of ``panos``, downsampled to ``width`` when wider."""
    import cv2

    from meshloc.geometry.camera import Camera

    srcs = []
    for p in panos:
        img = images[p.name]
        small = cv2.resize(img, (width, width // 2), interpolation=cv2.INTER_AREA) if img.shape[1] > width else img
        srcs.append((small, Camera.equirectangular(small.shape[1], small.shape[0]), p.pose, p.name))
    return srcs


def load_floor(tour_dir: str | Path, floor_id: str | None = None, allow_outside_paths: bool = False):
    """(floor, images by panorama name) of a ZInD tour: ``floor_id`` or the floor with most panoramas;
    image paths confined to the tour folder unless ``allow_outside_paths``."""
    from meshloc.datasets.zind import load_zind_tour, main_floor
    from meshloc.util.images import read_rgb

    floor = main_floor(load_zind_tour(tour_dir, floors=[floor_id] if floor_id else None,
                                      allow_outside_paths=allow_outside_paths), floor_id)
    return floor, {p.name: read_rgb(p.image_path) for p in floor.panos}


class FoldQuery(Protocol):
    name: str  # unique in the run, no whitespace


class FoldLocalizer(Protocol):
    """One fold's database and localizer, built once per fold (the expensive part)."""

    info: dict  # facts of the build for the report (db_views, db_build_s)

    def localize(self, query: Any) -> FoldRecord: ...

    def close(self) -> None: ...


class FoldProtocol(Protocol):
    """What :func:`run_folds` needs of a protocol (perspective crops, panoramas)."""

    def queries(self, fold: int, names: list[str]) -> Sequence[FoldQuery]:
        """The queries of fold ``fold`` (its panoramas ``names``); called for every fold in order,
        also for folds a resumed run skips (a protocol that draws queries at random stays in step)."""
        ...

    def prepare(self, fold: Fold) -> FoldLocalizer: ...

    def failed(self, query: Any, fold: Fold, reason: str) -> FoldRecord:
        """The record of a query whose localization raised: a no_fix at every stage with ``reason``."""
        ...

    def record_from_json(self, d: dict) -> FoldRecord: ...


def fold_entry(k: int) -> str:
    """The journal name of fold ``k``'s build (a space: never a query name)."""
    return f"fold {k}"


class FoldJournal:
    """The finished queries and fold builds of one run in ``OUT/.journal.jsonl`` (see the module notes)."""

    def __init__(self, out: str | Path, key: str, resume: bool) -> None:
        self.out = Path(out)
        self._journal = ResultJournal(self.out, key)
        self.done: dict[str, dict] = self._journal.read() if resume else {}  # refuses other settings
        self._journal.start(fresh=not resume)
        if not resume:
            (self.out / ERRORS_FILE).unlink(missing_ok=True)
        self.n_planned = 0

    @property
    def path(self) -> Path:
        return self._journal.path

    def fold(self, k: int, facts: dict) -> None:
        self._journal.append(fold_entry(k), facts)

    def query(self, name: str, record: dict, seconds: float, tb: str | None) -> None:
        if tb is not None:  # the log first: the journal line is the promise that the query is done
            append_error_log(self.out, name, tb)
        self._journal.append(name, {"record": record, "seconds": seconds})

    def n_finished(self) -> int:
        """Queries in the journal file: what a resume will skip (read back, so that a signal between
        a row's write and any counter cannot make the count wrong)."""
        return sum(1 for n in self._journal.read() if not n.startswith("fold "))

    def close(self, remove: bool = False) -> None:
        self._journal.close(remove=remove)


def run_key(tour_dir: str | Path, floor_id: str, names: Sequence[str], settings: Any) -> str:
    """What makes two runs the same: the tour's zind_data.json (not its images: hashing them would
    read every panorama), the floor, its panoramas and the settings (JSON-able)."""
    from meshloc.datasets.zind import ZIND_JSON

    h = hashlib.sha256(hashlib.sha256((Path(tour_dir) / ZIND_JSON).read_bytes()).digest())
    h.update(json.dumps({"floor": floor_id, "names": list(names), "settings": settings}, sort_keys=True,
                        default=str).encode())
    return h.hexdigest()


@contextlib.contextmanager
def fold_journal(out: str | Path, key: str, resume: bool) -> Iterator[FoldJournal]:
    """The journal of a run, open for the block, with SIGTERM raised as KeyboardInterrupt in it;
    an interrupt leaves the journal and becomes :class:`~meshloc.errors.Interrupted`. Call
    :meth:`FoldJournal.close` with ``remove=True`` once the final files are written."""
    journal = FoldJournal(out, key, resume)
    try:
        with terminate_as_interrupt():
            yield journal
    except KeyboardInterrupt:
        journal.close()
        raise Interrupted(f"{journal.n_finished()} of {journal.n_planned or '?'} queries finished, kept in "
                          f"{journal.path}; continue with --resume") from None
    finally:
        journal.close()


def run_folds(floor, images: dict[str, np.ndarray], config, protocol: FoldProtocol,
              log: Callable[[str], None] = lambda s: None,
              journal: FoldJournal | None = None) -> tuple[list[FoldRecord], list[dict], set[str]]:
    """Every fold of ``floor``: (records, per-fold info, texture notes).

    ``floor`` has ``panos`` (name, pose, room_id) and ``scene``; ``config`` has ``folds``,
    ``seed``, ``texture``, ``texel_size_m`` and ``source_width``. With ``journal`` every record
    is journaled as it is known and the journal's finished queries and folds are skipped.
    """
    names = [p.name for p in floor.panos]
    folds = fold_split(names, config.folds, config.seed)
    plan = [list(protocol.queries(k, list(fold))) for k, fold in enumerate(folds)]
    done = journal.done if journal is not None else {}
    if journal is not None:
        journal.n_planned = sum(len(q) for q in plan)
    finished: dict[str, tuple[FoldRecord, float]] = {
        n: (protocol.record_from_json(rec["record"]), rec["seconds"]) for n, rec in done.items()
        if not n.startswith("fold ")}
    records: list[FoldRecord] = []
    fold_info: list[dict] = []
    notes: set[str] = set()
    sources = source_panoramas(floor.panos, images, config.source_width)  # downsampled once, for every fold
    for k, (fold_names, queries) in enumerate(zip(folds, plan)):
        todo = [q for q in queries if q.name not in finished]
        facts = done.get(fold_entry(k))
        if todo or facts is None:  # a fold with nothing left to do is neither textured nor rebuilt
            t0 = time.perf_counter()
            scene, note, tstats = texture_scene(floor.scene, floor.panos, images, set(fold_names), config, sources)
            texture_s = round(time.perf_counter() - t0, 2)
            fold = Fold(k, list(fold_names), scene, textured_rooms(floor.panos, fold_names),
                        [s for s in sources if s[3] not in fold_names])
            worker = protocol.prepare(fold)
            try:
                facts = {"note": note, "colorize": tstats, "texture_s": texture_s, **worker.info}
                if journal is not None:
                    journal.fold(k, facts)
                for q in todo:
                    t = time.perf_counter()
                    tb = None
                    try:
                        rec = worker.localize(q)
                    except Exception as e:  # noqa: BLE001 - a bug must cost one query, not the run
                        rec, tb = protocol.failed(q, fold, internal_error_reason(e)), traceback.format_exc()
                    seconds = time.perf_counter() - t
                    if journal is not None:
                        journal.query(q.name, rec.to_json(), seconds, tb)
                    elif tb is not None:
                        log(f"--- query {q.name}\n{tb.rstrip()}")
                    finished[q.name] = (rec, seconds)
            finally:
                worker.close()
            how = ", ".join(f"{key} {v}" for key, v in worker.info.items())
        else:
            how = "from the journal"
        notes.add(facts["note"])
        recs = [finished[q.name][0] for q in queries]
        localize_s = round(sum(finished[q.name][1] for q in queries), 2)
        build = {key: v for key, v in facts.items() if key not in ("name", "note", "colorize", "texture_s")}
        records.extend(recs)
        fold_info.append({"fold": k, "panoramas": list(fold_names), "n_queries": len(recs),
                          "texture_s": facts["texture_s"], **build, "localize_s": localize_s,
                          "fold_s": round(facts["texture_s"] + build.get("db_build_s", 0.0) + localize_s, 2),
                          "colorize": facts["colorize"]})
        ok = sum(1 for r in recs if (p := r.query_result("refine").pose) is not None and r.gt.error(p)[0] <= 0.5)
        log(f"fold {k + 1}/{len(folds)}: {len(fold_names)} panoramas, {len(recs)} queries, {how}, "
            f"localize_s {localize_s}; refined within 50 cm: {ok}/{len(recs)}")
    return records, fold_info, notes


# ---------------------------------------------------------------------------- report blocks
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


def gate_counts(results: Sequence[QueryResult], gt: dict[str, Pose]) -> dict:
    """ok / no_fix counts and the wrong fixes: ok answers further than :data:`WRONG_FIX_M` from the truth."""
    ok = [r for r in results if r.status == "ok" and r.pose is not None]
    wrong = sum(1 for r in ok if r.pose.error(gt[r.name])[0] > WRONG_FIX_M)
    return {"n_ok": len(ok), "n_no_fix": len(results) - len(ok), "wrong_fixes": wrong,
            "wrong_fix_rate": round(wrong / len(results), 4) if results else None}


def stage_block(results: Sequence[QueryResult], gt: dict[str, Pose], seconds: float) -> dict:
    """:meth:`Metrics.to_json` at :data:`THRESHOLDS`, plus error statistics and queries per second."""
    m = evaluate(results, gt, THRESHOLDS)
    block = m.to_json()
    block["errors"] = error_summary([e.t_m for e in m.errors], [e.r_deg for e in m.errors])
    block.update(gate_counts(results, gt))
    block["qps"] = round(len(results) / seconds, 3) if seconds > 0 else None
    return block


def stage_table(records: Sequence[FoldRecord], stage_keys: Mapping[str, Sequence[str]]) -> dict:
    """stage -> subset -> :func:`stage_block` (None for an empty subset); a stage's QPS counts the
    seconds of its ``stage_keys`` (the cumulative pipeline up to it)."""
    out: dict = {}
    for stage, keys in stage_keys.items():
        out[stage] = {}
        for subset in SUBSETS:
            sel = [r for r in records if subset == "all" or (r.textured == (subset == "textured"))]
            if not sel:
                out[stage][subset] = None
                continue
            t = sum(sum(r.times.get(k, 0.0) for k in keys) for r in sel)
            out[stage][subset] = stage_block([r.query_result(stage) for r in sel], {r.name: r.gt for r in sel}, t)
    return out


def fold_report(tour_dir, floor, config_json: dict, records: Sequence[FoldRecord], fold_info: list[dict],
                notes: set[str], t_start: float, **fields: Any) -> dict:
    """The report keys both protocols share, around their own ``fields``."""
    totals: dict[str, float] = {}
    for r in records:
        for k, v in r.times.items():
            totals[k] = totals.get(k, 0.0) + v
    return {
        "tour": str(tour_dir), "floor": floor.floor_id, "config": config_json,
        "texture": "; ".join(sorted(notes)), "n_queries": len(records),
        "n_textured": sum(r.textured for r in records), "n_untextured": sum(not r.textured for r in records),
        "thresholds": [list(t) for t in THRESHOLDS],
        "db_views_mean": float(np.mean([f["db_views"] for f in fold_info])) if fold_info else 0.0,
        **fields,
        "stage_seconds_per_query": {k: round(v / max(len(records), 1), 4) for k, v in totals.items()},
        "folds": fold_info, "wall_s": round(time.perf_counter() - t_start, 1),
    }


def write_fold_report(out: str | Path, report: dict, markdown: str, per_query_csv: str) -> None:
    """report.json, report.md and per_query.csv: all three texts built, then all written to
    temporary files, then renamed (a failure leaves the previous files)."""
    from meshloc.util.files import atomic_path, json_text

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    texts = {REPORT_JSON: json_text(report), REPORT_MD: markdown,
             PER_QUERY_CSV: per_query_csv}
    with contextlib.ExitStack() as stack:
        for name, text in texts.items():
            stack.enter_context(atomic_path(out / name, fsync=True)).write_text(text, encoding="utf-8")


def pose_to_json(p: Pose | None) -> list[float] | None:
    """R (row-major) + t: exact, so a resumed run writes the same digits."""
    return None if p is None else [*p.R.ravel().tolist(), *p.t.tolist()]


def pose_from_json(v: Sequence[float] | None) -> Pose | None:
    return None if v is None else Pose(np.reshape(v[:9], (3, 3)), v[9:])

"""The localizer's results folder: ``poses.txt`` + ``results.csv``.

``poses.txt`` holds the estimates of the ``ok`` queries in the visuallocalization.net format
(``name qw qx qy qz tx ty tz``, world -> camera, local frame; see DATASET.md), so that other
tools can score it. ``results.csv`` has one row per query, ``ok`` or ``no_fix``::

    name,status,reason,n_inliers,n_matches,init_view_id,init_prior_dist_m,
    lat,lon,alt,heading_deg,t_init_s,t_refine_s,
    init_qw,init_qx,init_qy,init_qz,init_tx,init_ty,init_tz,
    confidence,std_x_m,std_y_m,std_z_m,std_rot_deg
    t_<stage>_s...      one per stage that any query timed (describe, retrieve, lfr, ...)
    funnel_<key>...     one per instrumentation key (gt_in_topk_10m, ...)
    <extra>...          optional caller columns, ignored by read_results

An empty cell means "absent" (None, or the key is not in ``times``/``funnel`` for that row).
Floats are written with ``repr`` (shortest exact round trip); funnel booleans as
``true``/``false``. The init pose is the retrieved view's pose, reported separately from the
estimate so that a no_fix can never be mistaken for a pose.

The estimate itself lives only in ``poses.txt`` (one source of truth); :func:`read_results`
joins the two files and refuses them when they disagree. ``confidence`` is the estimated
probability that an ``ok`` pose is within the middle threshold; ``std_*`` are the pose's
standard deviations from the PnP covariance (world axes, metres; the largest rotation one, degrees).

While a run is going, :class:`ResultJournal` appends each finished query to
``.journal.jsonl`` in the folder (flushed and synced per row), so that an interrupted run
loses nothing and ``--resume`` continues it; the final files are assembled from it.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import numbers
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from meshloc.errors import InputError
from meshloc.util.files import atomic_path
from meshloc.geometry.pose import Pose
from meshloc.datasets.poses import data_lines, format_pose, parse_number, parse_pose, read_poses

POSES_FILE = "poses.txt"
RESULTS_FILE = "results.csv"

STATUSES = ("ok", "no_fix")

CORE_COLUMNS = (
    "name", "status", "reason", "n_inliers", "n_matches", "init_view_id", "init_prior_dist_m",
    "lat", "lon", "alt", "heading_deg", "t_init_s", "t_refine_s",
)
INIT_POSE_COLUMNS = ("init_qw", "init_qx", "init_qy", "init_qz", "init_tx", "init_ty", "init_tz")
QUALITY_COLUMNS = ("confidence", "std_x_m", "std_y_m", "std_z_m", "std_rot_deg")  # optional when reading
_OPTIONAL_FLOATS = ("init_prior_dist_m", "lat", "lon", "alt", "heading_deg", "t_init_s", "t_refine_s",
                    *QUALITY_COLUMNS)
JOURNAL_FILE = ".journal.jsonl"

# Stage and funnel keys become column names: keep them to plain identifiers.
_KEY_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_]*\Z")
_STAGE_COL_RE = re.compile(r"t_([A-Za-z0-9][A-Za-z0-9_]*)_s\Z")
_FUNNEL_PREFIX = "funnel_"
# Stages whose column would collide with the core t_init_s / t_refine_s.
_RESERVED_STAGES = frozenset({"init", "refine"})

FunnelValue = bool | int | float


@dataclass
class QueryResult:
    """The outcome of localizing one query. ``pose`` is world -> camera in the local frame."""

    name: str
    status: str  # "ok" | "no_fix"
    reason: str | None = None  # why no_fix; None for ok
    pose: Pose | None = None  # the estimate; None for no_fix (never a guessed pose)
    n_inliers: int = 0
    n_matches: int = 0
    init_view_id: int | None = None
    init_pose: Pose | None = None  # the retrieved view's pose, NOT the estimate
    init_prior_dist_m: float | None = None
    lat: float | None = None
    lon: float | None = None
    alt: float | None = None
    heading_deg: float | None = None
    t_init_s: float | None = None  # None when not measured (e.g. results read from a pose file)
    t_refine_s: float | None = None
    confidence: float | None = None  # P(within the middle threshold), for ok rows
    std_x_m: float | None = None  # pose standard deviations (PnP covariance), world axes
    std_y_m: float | None = None
    std_z_m: float | None = None
    std_rot_deg: float | None = None  # the largest rotation standard deviation
    times: dict[str, float] = field(default_factory=dict)  # per-stage seconds
    funnel: dict[str, FunnelValue] = field(default_factory=dict)  # instrumentation

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Check the invariants and normalise numpy scalars to Python types (ValueError)."""
        if not isinstance(self.name, str) or not self.name or any(c.isspace() for c in self.name):
            raise ValueError(f"query name must be non-empty without whitespace: {self.name!r}")
        where = f"query {self.name!r}"
        if self.status not in STATUSES:
            raise ValueError(f"{where}: status must be one of {STATUSES}, got {self.status!r}")
        if self.reason == "":
            self.reason = None
        if self.reason is not None and ("\n" in self.reason or "\r" in self.reason):
            raise ValueError(f"{where}: reason must be one line")
        if self.status == "ok":
            if not isinstance(self.pose, Pose):
                raise ValueError(f"{where}: status 'ok' requires a pose")
            if self.reason is not None:
                raise ValueError(f"{where}: status 'ok' must not carry a no_fix reason ({self.reason!r})")
        else:
            if self.pose is not None:
                raise ValueError(f"{where}: status 'no_fix' must not carry a pose")
            if self.reason is None:
                raise ValueError(f"{where}: status 'no_fix' requires a reason")
        if self.init_pose is not None and not isinstance(self.init_pose, Pose):
            raise ValueError(f"{where}: init_pose must be a Pose or None")
        for attr in ("n_inliers", "n_matches"):
            v = getattr(self, attr)
            if not isinstance(v, numbers.Integral) or isinstance(v, bool) or v < 0:
                raise ValueError(f"{where}: {attr} must be a non-negative integer, got {v!r}")
            setattr(self, attr, int(v))
        if self.init_view_id is not None:
            if not isinstance(self.init_view_id, numbers.Integral) or isinstance(self.init_view_id, bool):
                raise ValueError(f"{where}: init_view_id must be an integer or None")
            self.init_view_id = int(self.init_view_id)
        for attr in _OPTIONAL_FLOATS:
            v = getattr(self, attr)
            if v is not None:
                setattr(self, attr, _finite_float(v, f"{where}: {attr}"))
        if self.confidence is not None and not 0.0 <= self.confidence <= 1.0:
            raise ValueError(f"{where}: confidence must be in [0, 1], got {self.confidence!r}")
        times: dict[str, float] = {}
        for k, v in self.times.items():
            if not isinstance(k, str) or not _KEY_RE.match(k) or k in _RESERVED_STAGES:
                raise ValueError(f"{where}: bad stage name {k!r} (identifier, not init/refine)")
            times[k] = _finite_float(v, f"{where}: times[{k!r}]")
        self.times = times
        funnel: dict[str, FunnelValue] = {}
        for k, v in self.funnel.items():
            if not isinstance(k, str) or not _KEY_RE.match(k):
                raise ValueError(f"{where}: bad funnel key {k!r} (must be an identifier)")
            funnel[k] = _funnel_value(v, f"{where}: funnel[{k!r}]")
        self.funnel = funnel


def _finite_float(v: object, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(float(v)):
        raise ValueError(f"{what} must be a finite number, got {v!r}")
    return float(v)


def _funnel_value(v: object, what: str) -> FunnelValue:
    # bool before int: bool is an int subclass, and numpy bools are neither.
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, numbers.Integral):
        return int(v)
    if isinstance(v, numbers.Real):
        return float(v)
    raise ValueError(f"{what} must be bool, int or float, got {type(v).__name__}")


# ---------------------------------------------------------------------------------- writing
def _fmt(v: object) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _ordered_keys(dicts: Sequence[Mapping[str, object]]) -> list[str]:
    """Union of keys in first-seen order (the localizer inserts stages in pipeline order)."""
    seen: dict[str, None] = {}
    for d in dicts:
        for k in d:
            seen.setdefault(k)
    return list(seen)


def _results_header(results: Sequence[QueryResult], extra: Sequence[str]) -> list[str]:
    stages = _ordered_keys([r.times for r in results])
    funnel = _ordered_keys([r.funnel for r in results])
    return [*CORE_COLUMNS, *QUALITY_COLUMNS, *INIT_POSE_COLUMNS, *(f"t_{s}_s" for s in stages),
            *(_FUNNEL_PREFIX + k for k in funnel), *extra]


def format_results_csv(
    results: Sequence[QueryResult],
    extra_columns: Mapping[str, Mapping[str, object]] | None = None,
) -> str:
    """The text of results.csv (validates everything before anything is written)."""
    extra_columns = extra_columns or {}
    for col in extra_columns:
        if (col in CORE_COLUMNS or col in QUALITY_COLUMNS or col in INIT_POSE_COLUMNS or _STAGE_COL_RE.match(col)
                or col.startswith(_FUNNEL_PREFIX) or not _KEY_RE.match(col)):
            raise ValueError(f"extra column {col!r} is not an identifier or clashes with a results column")
    names: set[str] = set()
    for r in results:
        r.validate()
        if r.name in names:
            raise ValueError(f"duplicate query name {r.name!r} in results")
        names.add(r.name)
    header = _results_header(results, list(extra_columns))
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in results:
        row: dict[str, object] = {c: getattr(r, c) for c in (*CORE_COLUMNS, *QUALITY_COLUMNS)}
        if r.init_pose is not None:
            row.update(zip(INIT_POSE_COLUMNS, (*r.init_pose.qvec.tolist(), *r.init_pose.t.tolist())))
        row.update({f"t_{k}_s": v for k, v in r.times.items()})
        row.update({_FUNNEL_PREFIX + k: v for k, v in r.funnel.items()})
        for col, values in extra_columns.items():
            row[col] = values.get(r.name)
        w.writerow([_fmt(row.get(c)) for c in header])
    return buf.getvalue()


def format_poses_txt(results: Sequence[QueryResult]) -> str:
    lines = [format_pose(r.name, r.pose) for r in results if r.status == "ok" and r.pose is not None]
    return "".join(line + "\n" for line in lines)


def write_results(
    out_dir: str | Path,
    results: Sequence[QueryResult],
    extra_columns: Mapping[str, Mapping[str, object]] | None = None,
) -> None:
    """Write ``poses.txt`` and ``results.csv`` into ``out_dir``.

    ``extra_columns`` maps a column name to ``{query name: value}`` (missing -> empty cell).
    Both texts are built (and validated) first, then both temporary files are written, and
    only then renamed: a failure while formatting or writing leaves the previous files intact.
    """
    out_dir = Path(out_dir)
    csv_text = format_results_csv(results, extra_columns)
    poses_text = format_poses_txt(results)
    with contextlib.ExitStack() as stack:
        tmp_poses = stack.enter_context(atomic_path(out_dir / POSES_FILE))
        tmp_csv = stack.enter_context(atomic_path(out_dir / RESULTS_FILE))
        tmp_poses.write_text(poses_text, encoding="utf-8")
        tmp_csv.write_text(csv_text, encoding="utf-8")
        # leaving the stack renames results.csv, then poses.txt


# ---------------------------------------------------------------------------------- reading
def _parse_int(text: str, col: str, path: Path, line: int) -> int:
    try:
        return int(text)
    except ValueError:
        raise InputError(path, f"column {col}: expected an integer, got {text!r}", line) from None


def _parse_float(text: str, col: str, path: Path, line: int) -> float:
    """:func:`~meshloc.datasets.poses.parse_number`, its message led by the column ("column x: ...")."""
    try:
        return parse_number(text, None, path, line)
    except InputError as e:
        raise InputError(path, f"column {col}: {e.problem}", line) from None


def _parse_funnel(text: str) -> FunnelValue:
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"expected true/false or a number, got {text!r}") from None


def _read_csv_rows(path: Path) -> tuple[list[str], list[tuple[int, list[str]]]]:
    try:
        text = path.read_text(encoding="utf-8-sig")  # a BOM from spreadsheet exports is not part of the header
    except FileNotFoundError:
        raise InputError(path, "missing (a results folder holds results.csv and poses.txt)") from None
    except UnicodeDecodeError as e:
        raise InputError(path, f"not UTF-8 text ({e.reason})") from None
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from None
    reader = csv.reader(io.StringIO(text))
    rows: list[tuple[int, list[str]]] = []
    header: list[str] | None = None
    try:
        for row in reader:
            if not row or all(not c.strip() for c in row):
                continue
            if header is None:
                header = [c.strip() for c in row]
            else:
                rows.append((reader.line_num, row))
    except csv.Error as e:
        raise InputError(path, f"bad CSV: {e}", reader.line_num) from None
    if header is None:
        raise InputError(path, "empty file: expected a header line")
    return header, rows


def read_results(results_dir: str | Path) -> list[QueryResult]:
    """Read a folder written by :func:`write_results` (rows in file order)."""
    results_dir = Path(results_dir)
    if not results_dir.is_dir():
        raise InputError(results_dir, "not a folder (expected a results folder with results.csv and poses.txt)")
    csv_path = results_dir / RESULTS_FILE
    poses_path = results_dir / POSES_FILE
    header, rows = _read_csv_rows(csv_path)

    dup = [c for c in set(header) if header.count(c) > 1]
    if dup:
        raise InputError(csv_path, f"duplicate header column(s) {sorted(dup)}", 1)
    missing = [c for c in CORE_COLUMNS if c not in header]
    if missing:
        raise InputError(csv_path, f"header lacks column(s) {missing}", 1)
    init_cols = [c for c in INIT_POSE_COLUMNS if c in header]
    if init_cols and len(init_cols) != len(INIT_POSE_COLUMNS):
        raise InputError(csv_path, f"header has only some init pose columns {init_cols}", 1)
    stage_cols = {c: m.group(1) for c in header if (m := _STAGE_COL_RE.match(c)) and c not in CORE_COLUMNS}
    funnel_cols = {c: c[len(_FUNNEL_PREFIX):] for c in header if c.startswith(_FUNNEL_PREFIX)}

    poses = read_poses(poses_path) if poses_path.exists() else {}
    out: list[QueryResult] = []
    first_line: dict[str, int] = {}
    for line, row in rows:
        if len(row) != len(header):
            raise InputError(csv_path, f"expected {len(header)} columns, got {len(row)}", line)
        cell = dict(zip(header, (c.strip() for c in row)))
        name, status = cell["name"], cell["status"]
        if name in first_line:
            raise InputError(csv_path, f"duplicate query {name!r} (first on line {first_line[name]})", line)
        first_line[name] = line
        if status not in STATUSES:
            raise InputError(csv_path, f"status must be one of {STATUSES}, got {status!r}", line)
        pose = poses.get(name)
        if status == "ok" and pose is None:
            raise InputError(csv_path, f"query {name!r} is 'ok' but {poses_path.name} has no pose for it", line)
        if status == "no_fix" and pose is not None:
            raise InputError(csv_path, f"query {name!r} is 'no_fix' but {poses_path.name} has a pose for it", line)
        init_pose = None
        if init_cols:
            vals = [cell[c] for c in INIT_POSE_COLUMNS]
            if any(vals):
                if not all(vals):
                    raise InputError(csv_path, "init pose columns are partly empty", line)
                try:
                    init_pose = parse_pose(vals, csv_path, line)
                except InputError as e:
                    raise InputError(csv_path, f"init pose: {e.problem}", line) from None
        kw: dict[str, object] = {}
        for col in _OPTIONAL_FLOATS:
            kw[col] = _parse_float(cell[col], col, csv_path, line) if cell.get(col) else None
        times = {stage: _parse_float(cell[c], c, csv_path, line) for c, stage in stage_cols.items() if cell[c]}
        funnel: dict[str, FunnelValue] = {}
        for c, key in funnel_cols.items():
            if cell[c]:
                try:
                    funnel[key] = _parse_funnel(cell[c])
                except ValueError as e:
                    raise InputError(csv_path, f"column {c}: {e}", line) from None
        try:
            out.append(QueryResult(
                name=name, status=status, reason=cell["reason"] or None, pose=pose,
                n_inliers=_parse_int(cell["n_inliers"], "n_inliers", csv_path, line),
                n_matches=_parse_int(cell["n_matches"], "n_matches", csv_path, line),
                init_view_id=(_parse_int(cell["init_view_id"], "init_view_id", csv_path, line)
                              if cell["init_view_id"] else None),
                init_pose=init_pose, times=times, funnel=funnel, **kw,  # type: ignore[arg-type]
            ))
        except ValueError as e:
            raise InputError(csv_path, str(e), line) from None

    # A pose without a row would be silently dropped: refuse it, naming its line.
    stray = set(poses) - set(first_line)
    if stray:
        for lineno, tok in data_lines(poses_path):
            if tok[0] in stray:
                raise InputError(poses_path, f"pose for {tok[0]!r} has no row in {RESULTS_FILE}", lineno)
    return out


def results_from_poses(path: str | Path) -> list[QueryResult]:
    """Results of another tool given as a bare visuallocalization.net pose file: every listed
    query is ``ok``; unlisted queries count as missing at evaluation; no timings."""
    return [QueryResult(name=n, status="ok", pose=p) for n, p in read_poses(path).items()]


def load_results(path: str | Path) -> list[QueryResult]:
    """A results folder (:func:`read_results`) or a bare pose file (:func:`results_from_poses`)."""
    path = Path(path)
    if path.is_dir():
        return read_results(path)
    if path.is_file():
        return results_from_poses(path)
    raise InputError(path, "does not exist (expected a results folder or a pose file)")


# ---------------------------------------------------------------------------------- journal
def result_to_json(r: QueryResult) -> dict:
    """A plain dict of one result, for the journal. Poses go as R (9, row-major) + t: exact, where
    a quaternion round trip would change the last bits of what a resumed run writes."""
    d = {k: getattr(r, k) for k in ("name", "status", "reason", "n_inliers", "n_matches", "init_view_id",
                                    *_OPTIONAL_FLOATS)}
    for k in ("pose", "init_pose"):
        p = getattr(r, k)
        d[k] = None if p is None else [*p.R.ravel().tolist(), *p.t.tolist()]
    d["times"], d["funnel"] = dict(r.times), dict(r.funnel)
    return d


def result_from_json(d: Mapping) -> QueryResult:
    d = dict(d)
    for k in ("pose", "init_pose"):
        if d.get(k) is not None:
            d[k] = Pose(np.reshape(d[k][:9], (3, 3)), d[k][9:])
    return QueryResult(**d)


class ResultJournal:
    """Finished queries of a run, appended one JSON line each (flushed and synced), keyed by the
    run's settings so that ``--resume`` never mixes two runs."""

    def __init__(self, folder: str | Path, key: str, name: str = JOURNAL_FILE) -> None:
        self.path = Path(folder) / name
        self.key = key
        self._f = None
        self._fresh = True

    def read(self) -> dict[str, dict]:
        """Finished queries of an earlier run with the same key ({} when none); a journal of other
        settings is refused. A last line cut short by a kill is dropped (that query is redone)."""
        import json

        if not self.path.is_file():
            return {}
        out: dict[str, dict] = {}
        lines = self.path.read_text(encoding="utf-8").splitlines()
        for i, line in enumerate(lines):
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                if i == len(lines) - 1:
                    break  # the row being written when the run was killed
                raise InputError(self.path, "damaged journal (not JSON)", i + 1) from None
            if i == 0:
                if rec.get("key") != self.key:
                    raise InputError(self.path, "an interrupted run with other settings is here; rerun it with "
                                                "the same settings, or without --resume to start over")
                continue
            out[rec["name"]] = rec
        return out

    def start(self, fresh: bool) -> None:
        """Get ready to append; ``fresh`` starts a new journal (the previous one is discarded).
        Nothing is written before the first :meth:`append`: a run that fails before its first
        result (a map that does not load) leaves no folder behind."""
        self._fresh = fresh or not self.path.is_file()

    def append(self, name: str, record: dict) -> None:
        import json
        import os

        if self._f is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if self._fresh:
                with open(self.path, "w", encoding="utf-8") as f:
                    f.write(json.dumps({"key": self.key}) + "\n")
            elif (data := self.path.read_bytes()) and not data.endswith(b"\n"):
                # a row cut short by a kill (read() dropped it): cut it off, or the next row would join it
                with open(self.path, "r+b") as f:
                    f.truncate(data.rfind(b"\n") + 1)
            self._f = open(self.path, "a", encoding="utf-8")
        self._f.write(json.dumps({"name": name, **record}) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self, remove: bool = False) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
        if remove:
            self.path.unlink(missing_ok=True)

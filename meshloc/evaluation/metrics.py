"""Localization accuracy against ground truth: recall at (metres, degrees), outliers, medians.

Conventions (documented in the README):

- The population is every query that has ground truth. A query whose result is ``no_fix``,
  or that is absent from the results, has infinite error: it fails every threshold, counts
  as an outlier, and pushes the medians up. Results for names without ground truth are
  ignored (counted in :meth:`Metrics.details`).
- Translation error: distance between camera centres (m). Rotation error: angle of
  ``R_est R_gt^T`` (degrees, in [0, 180]), computed from matrices, so a quaternion and its
  negation are the same pose and 181 degrees reads as 179.
- A query is within ``(m, deg)`` when ``t_err <= m`` and ``r_err <= deg``.
- Thresholds are sorted ascending; ``outliers`` = share beyond the *last* one; RMSEs are over
  the queries within the last one. ``wrong_fixes`` = how many ``ok`` answers lie beyond the
  last one (a pose given with confidence, and wrong: what verification must keep at 0).
- JSON cannot hold infinity: a median that is infinite (at least half the queries have no
  fix) is ``null``; an RMSE with no query within the last threshold, or a time median with no
  timed query, is ``null`` too. Every number is rounded once (:data:`DECIMALS`) and the
  Markdown table prints those same rounded values.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from meshloc.geometry.pose import Pose
from meshloc.datasets.results import QueryResult

# (metres, degrees); (0.5, 2), (2, 5), (5, 10) as in the paper, plus a finer (0.25, 2).
DEFAULT_THRESHOLDS: tuple[tuple[float, float], ...] = ((0.25, 2.0), (0.5, 2.0), (2.0, 5.0), (5.0, 10.0))

# The exact keys of Metrics.to_json(), in order.
JSON_KEYS = (
    "n_queries", "n_no_fix", "thresholds", "recall", "wrong_fixes", "outliers", "median_t_m", "median_r_deg",
    "rmse_t_m", "rmse_r_deg", "t_init_s_median", "t_refine_s_median",
)

# Rounding applied once; JSON and Markdown both print these values.
DECIMALS = {"fraction": 4, "m": 3, "deg": 3, "s": 4}


@dataclass(frozen=True)
class QueryError:
    """Error of one ground-truth query; ``inf`` when it has no pose."""

    name: str
    status: str  # "ok" | "no_fix" | "missing"
    t_m: float
    r_deg: float


def _rnd(x: float | None, kind: str) -> float | None:
    if x is None or not math.isfinite(x):
        return None
    return round(float(x), DECIMALS[kind])


def _median(xs: Sequence[float]) -> float | None:
    return float(np.median(np.asarray(xs, dtype=np.float64))) if len(xs) else None


def _percentile(xs: Sequence[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(xs, dtype=np.float64), q)) if len(xs) else None


def normalize_thresholds(thresholds: Sequence[Sequence[float]]) -> tuple[tuple[float, float], ...]:
    """Validate (positive, finite, distinct) and sort ascending by (metres, degrees)."""
    out = []
    for th in thresholds:
        if len(th) != 2:
            raise ValueError(f"a threshold is (metres, degrees), got {tuple(th)}")
        m, d = float(th[0]), float(th[1])
        if not (math.isfinite(m) and math.isfinite(d) and m > 0 and d > 0):
            raise ValueError(f"threshold ({th[0]}, {th[1]}) must be positive and finite")
        out.append((m, d))
    if not out:
        raise ValueError("at least one threshold is needed")
    if len(set(out)) != len(out):
        raise ValueError(f"duplicate thresholds in {out}")
    return tuple(sorted(out))


@dataclass(frozen=True)
class Metrics:
    """Per-query errors plus the timings they came with; summaries are computed from them."""

    thresholds: tuple[tuple[float, float], ...]
    errors: tuple[QueryError, ...]  # one per ground-truth query, in ground-truth order
    t_init_s: tuple[float, ...]  # of the timed results that have ground truth
    t_refine_s: tuple[float, ...]
    stage_times: Mapping[str, tuple[float, ...]]
    extra_results: tuple[str, ...]  # result names without ground truth (ignored)

    # -------------------------------------------------------------------- raw values
    @property
    def n_queries(self) -> int:
        return len(self.errors)

    @property
    def n_no_fix(self) -> int:
        """no_fix and missing together."""
        return sum(e.status != "ok" for e in self.errors)

    def _within(self, m: float, deg: float) -> np.ndarray:
        t = np.array([e.t_m for e in self.errors])
        r = np.array([e.r_deg for e in self.errors])
        return (t <= m) & (r <= deg)

    @property
    def recall(self) -> list[float]:
        return [float(self._within(m, d).mean()) for m, d in self.thresholds]

    @property
    def wrong_fixes(self) -> int:
        """``ok`` answers beyond the last threshold."""
        within = self._within(*self.thresholds[-1])
        return int(sum(e.status == "ok" and not w for e, w in zip(self.errors, within)))

    @property
    def outliers(self) -> float:
        return 1.0 - float(self._within(*self.thresholds[-1]).mean())

    @property
    def median_t_m(self) -> float:
        return float(np.median([e.t_m for e in self.errors]))

    @property
    def median_r_deg(self) -> float:
        return float(np.median([e.r_deg for e in self.errors]))

    def _inlier_errors(self) -> list[QueryError]:
        keep = self._within(*self.thresholds[-1])
        return [e for e, k in zip(self.errors, keep) if k]

    @property
    def rmse_t_m(self) -> float | None:
        inl = self._inlier_errors()
        return math.sqrt(sum(e.t_m ** 2 for e in inl) / len(inl)) if inl else None

    @property
    def rmse_r_deg(self) -> float | None:
        inl = self._inlier_errors()
        return math.sqrt(sum(e.r_deg ** 2 for e in inl) / len(inl)) if inl else None

    # -------------------------------------------------------------------- reports
    def to_json(self) -> dict:
        """Exactly :data:`JSON_KEYS`; rounded numbers, ``null`` for infinite/undefined."""
        return {
            "n_queries": self.n_queries,
            "n_no_fix": self.n_no_fix,
            "thresholds": [[m, d] for m, d in self.thresholds],
            "recall": [_rnd(r, "fraction") for r in self.recall],
            "wrong_fixes": self.wrong_fixes,
            "outliers": _rnd(self.outliers, "fraction"),
            "median_t_m": _rnd(self.median_t_m, "m"),
            "median_r_deg": _rnd(self.median_r_deg, "deg"),
            "rmse_t_m": _rnd(self.rmse_t_m, "m"),
            "rmse_r_deg": _rnd(self.rmse_r_deg, "deg"),
            "t_init_s_median": _rnd(_median(self.t_init_s), "s"),
            "t_refine_s_median": _rnd(_median(self.t_refine_s), "s"),
        }

    def details(self) -> dict:
        """Everything else: breakdown of failures, time percentiles, per-stage and per-query."""
        status = [e.status for e in self.errors]
        return {
            "n_ok": status.count("ok"),
            "n_no_fix_reported": status.count("no_fix"),
            "n_missing": status.count("missing"),
            "n_wrong": self.wrong_fixes,
            "n_within": [int(self._within(m, d).sum()) for m, d in self.thresholds],
            "extra_results": list(self.extra_results),
            "t_init_s": _time_stats(self.t_init_s),
            "t_refine_s": _time_stats(self.t_refine_s),
            "stages": {k: _time_stats(v) for k, v in self.stage_times.items()},
            "per_query": [
                {"name": e.name, "status": e.status,
                 "t_m": e.t_m if math.isfinite(e.t_m) else None,
                 "r_deg": e.r_deg if math.isfinite(e.r_deg) else None}
                for e in self.errors
            ],
        }

    def to_markdown(self) -> str:
        """A two-column table printing the rounded values of :meth:`to_json`."""
        j = self.to_json()

        def num(v: float | None, nd: int, none: str = "n/a") -> str:
            return none if v is None else f"{v:.{nd}f}"

        def pct(v: float | None) -> str:
            # fraction rounded to 4 decimals -> percent with 2: the same number, scaled
            return "n/a" if v is None else f"{100 * v:.{DECIMALS['fraction'] - 2}f} %"

        rows = [("queries", str(j["n_queries"])), ("no fix (incl. missing)", str(j["n_no_fix"]))]
        for (m, d), r in zip(j["thresholds"], j["recall"]):
            rows.append((f"recall ({_g(m)} m, {_g(d)}°)", pct(r)))
        m_last, d_last = j["thresholds"][-1]
        rows += [
            (f"wrong fixes (ok beyond {_g(m_last)} m, {_g(d_last)}°)", str(j["wrong_fixes"])),
            (f"outliers (beyond {_g(m_last)} m, {_g(d_last)}°)", pct(j["outliers"])),
            ("median t error (m)", num(j["median_t_m"], DECIMALS["m"], "inf")),
            ("median R error (°)", num(j["median_r_deg"], DECIMALS["deg"], "inf")),
            ("RMSE t, within last (m)", num(j["rmse_t_m"], DECIMALS["m"])),
            ("RMSE R, within last (°)", num(j["rmse_r_deg"], DECIMALS["deg"])),
            ("median t_init (s)", num(j["t_init_s_median"], DECIMALS["s"])),
            ("median t_refine (s)", num(j["t_refine_s_median"], DECIMALS["s"])),
        ]
        w = max(len(k) for k, _ in rows)
        lines = [f"| {'metric'.ljust(w)} | value |", f"|{'-' * (w + 2)}|------:|"]
        lines += [f"| {k.ljust(w)} | {v} |" for k, v in rows]
        return "\n".join(lines)


def _g(x: float) -> str:
    return f"{x:g}"


def _time_stats(xs: Sequence[float]) -> dict:
    return {"n": len(xs), "median": _median(xs), "mean": float(np.mean(xs)) if xs else None,
            "p90": _percentile(xs, 90), "max": max(xs) if xs else None}


def evaluate(
    results: Sequence[QueryResult],
    gt: Mapping[str, Pose],
    thresholds: Sequence[Sequence[float]] = DEFAULT_THRESHOLDS,
) -> Metrics:
    """Score ``results`` against ``gt`` (name -> world->camera pose). See the module notes."""
    if not gt:
        raise ValueError("no ground-truth poses to evaluate against")
    ths = normalize_thresholds(thresholds)
    by_name: dict[str, QueryResult] = {}
    for r in results:
        if r.name in by_name:
            raise ValueError(f"duplicate result for query {r.name!r}")
        by_name[r.name] = r
    errors = []
    for name, gt_pose in gt.items():
        r = by_name.get(name)
        if r is None:
            errors.append(QueryError(name, "missing", math.inf, math.inf))
        elif r.status != "ok" or r.pose is None:
            errors.append(QueryError(name, "no_fix", math.inf, math.inf))
        else:
            dt, dr = r.pose.error(gt_pose)  # centre distance, angle of R_est R_gt^T
            errors.append(QueryError(name, "ok", dt, dr))
    scored = [r for r in results if r.name in gt]
    stages: dict[str, list[float]] = {}
    for r in scored:
        for k, v in r.times.items():
            stages.setdefault(k, []).append(v)
    return Metrics(
        thresholds=ths,
        errors=tuple(errors),
        t_init_s=tuple(r.t_init_s for r in scored if r.t_init_s is not None),
        t_refine_s=tuple(r.t_refine_s for r in scored if r.t_refine_s is not None),
        stage_times={k: tuple(v) for k, v in stages.items()},
        extra_results=tuple(r.name for r in results if r.name not in gt),
    )

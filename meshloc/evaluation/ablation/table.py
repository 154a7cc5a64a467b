"""The ablation table (the paper's Table 2): columns, best-value marks, Markdown / CSV / JSON."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any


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
        Column("wrong_fixes", "Wrong", False, 0, none="–"),  # next to recall: ok answers beyond the last threshold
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
        v = metrics_json.get(c.key)  # metrics written before a column existed leave it undefined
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
        return (f"Recall (%) at (m, °) thresholds; wrong: ok answers beyond ({m:g} m, {d:g}°) (count); "
                f"outliers (%): beyond ({m:g} m, {d:g}°), no_fix included; "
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

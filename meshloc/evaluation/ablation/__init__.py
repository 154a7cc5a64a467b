"""Ablation grids: initialization x matcher (+ oracle and iterative re-render rows) -> the
paper's Table 2: recall at (0.5 m, 2 deg), (2 m, 5 deg), (5 m, 10 deg), outliers, median and
RMS errors and median times per run, best per initialization underlined, overall best bold.

>>> spec = AblationSpec(strategies=("gfr", "gfr-snnr-lfr"), matchers=("sift", "xfeat-lighterglue"), oracle=True)
>>> res = run_ablation("out/map", "data/city", "out/ablation", spec)
>>> print(res.table.to_markdown())

Modules: :mod:`.spec` (the grid), :mod:`.caches` (work shared across runs, as caching
wrappers of the localizer's parts), :mod:`.table` (columns, marks, formats),
:mod:`.results` (outcomes), :mod:`.runner` (the query-major loop, run folders, tables).
``AblationSpec(cache=False)`` turns all sharing off; the poses are the same.
"""

from meshloc.evaluation.ablation.caches import content_key
from meshloc.evaluation.ablation.results import AblationResult, RunOutcome
from meshloc.evaluation.ablation.runner import RUNS_DIR, TABLE_FILES, run_ablation, write_tables
from meshloc.evaluation.ablation.spec import (
    DEFAULT_STRATEGIES, ORACLE, PAPER_THRESHOLDS, AblationSpec, RunSpec, select_queries,
)
from meshloc.evaluation.ablation.table import AblationTable, Column, TableRow, mark_best, row_values, table_columns

__all__ = ["DEFAULT_STRATEGIES", "ORACLE", "PAPER_THRESHOLDS", "RUNS_DIR", "TABLE_FILES", "AblationResult",
           "AblationSpec", "AblationTable", "Column", "RunOutcome", "RunSpec", "TableRow", "content_key",
           "mark_best", "row_values", "run_ablation", "select_queries", "table_columns", "write_tables"]

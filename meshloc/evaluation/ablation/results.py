"""What an ablation produced: one :class:`RunOutcome` per row and the :class:`AblationResult`."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from meshloc.datasets import Dataset
from meshloc.datasets.results import QueryResult
from meshloc.evaluation.ablation.spec import AblationSpec, RunSpec
from meshloc.evaluation.ablation.table import AblationTable
from meshloc.evaluation.metrics import Metrics
from meshloc.geometry.pose import Pose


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

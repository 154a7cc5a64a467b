"""What an ablation runs: the rows of the table (:class:`RunSpec`) from an :class:`AblationSpec`."""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from meshloc.errors import MeshlocError
from meshloc.evaluation.funnel import FunnelRun
from meshloc.evaluation.metrics import normalize_thresholds
from meshloc.localization.config import LocalizerConfig
from meshloc.localization.strategies import NEEDS_LFR, NEEDS_RETRIEVAL, STRATEGIES

# The paper's thresholds (metres, degrees).
PAPER_THRESHOLDS: tuple[tuple[float, float], ...] = ((0.5, 2.0), (2.0, 5.0), (5.0, 10.0))
DEFAULT_STRATEGIES = ("gfr", "gfr-lfr", "snn-lfr", "gfr-snnr-lfr")
ORACLE = "oracle"


@dataclass(frozen=True)
class RunSpec:
    """One row of the table: an initialization label, a matcher and the localizer settings."""

    init: str  # row label, e.g. "gfr-snnr-lfr", "gfr-snnr-lfr (3 it.)", "oracle"
    matcher: str
    config: LocalizerConfig

    @property
    def key(self) -> str:
        """Folder name under OUT/runs/: ``gfr-snnr-lfr-it3__xfeat-lighterglue``."""
        it = self.config.refine.iterations
        init = self.config.strategy + (f"-it{it}" if it > 1 else "")
        return f"{init}__{self.matcher}"

    def funnel_run(self, recall_last: float | None, last: tuple[float, float]) -> FunnelRun:
        """How the funnel sentence of this row names its stages."""
        return FunnelRun(retrieval_k=self.retrieval_k, lfr=self.config.strategy in NEEDS_LFR, oracle=self.is_oracle,
                         recall=recall_last, threshold=last)

    @property
    def is_oracle(self) -> bool:
        return self.config.strategy == ORACLE

    @property
    def retrieval_k(self) -> int | None:
        """Length of the retrieval list the funnel's recall@k refers to (None: no retrieval)."""
        if self.config.strategy not in NEEDS_RETRIEVAL:
            return None
        return self.config.retrieval_k


@dataclass(frozen=True)
class AblationSpec:
    """What to run. ``base`` holds every localizer setting the rows share (top_k, max_size,
    refine.min_inliers, ...); its ``strategy``, ``matcher`` and ``refine.iterations`` are set per row."""

    strategies: tuple[str, ...] = DEFAULT_STRATEGIES
    matchers: tuple[str, ...] = ("xfeat-lighterglue",)
    oracle: bool = False  # add an oracle row per matcher (refinement from the GT pose: the upper bound)
    iterations_row: int | None = None  # add a row per matcher with this many render-match rounds (base: the plain rows') ...
    iterations_strategy: str | None = None  # ... of this strategy (default: gfr-snnr-lfr if listed, else the last)
    n_queries: int | None = None  # an evenly spread subset of the queries (None: all with ground truth)
    thresholds: tuple[tuple[float, float], ...] = PAPER_THRESHOLDS
    base: LocalizerConfig = field(default_factory=LocalizerConfig)
    cache: bool = True  # share work across runs (results are the same either way)
    view_image_cache: int = 64  # LFr candidate renders kept for the other matchers
    match_images: bool = True  # keep a match image per run and query for the report

    def __post_init__(self) -> None:
        object.__setattr__(self, "strategies", tuple(self.strategies))
        object.__setattr__(self, "matchers", tuple(self.matchers))
        if not self.strategies and not self.oracle:
            raise MeshlocError("ablation: give at least one strategy (or the oracle)")
        if not self.matchers:
            raise MeshlocError("ablation: give at least one matcher")
        for s in self.strategies:
            if s not in STRATEGIES:
                raise MeshlocError(f"unknown strategy {s!r}; expected one of {', '.join(STRATEGIES)}")
        for what, items in (("strategy", self.strategies), ("matcher", self.matchers)):
            dup = [x for x, n in Counter(items).items() if n > 1]
            if dup:
                raise MeshlocError(f"ablation: {what} {dup[0]!r} is listed twice")
        if self.iterations_row is not None:
            if self.iterations_row < 1:
                raise MeshlocError(f"iterations row must have >= 1 round, got {self.iterations_row}")
            if self.iterations_strategy is not None and self.iterations_strategy not in STRATEGIES:
                raise MeshlocError(f"unknown iterations strategy {self.iterations_strategy!r}")
            if not [s for s in self.strategies if s != ORACLE] and self.iterations_strategy is None:
                raise MeshlocError("the iterations row needs a strategy (--iterations-strategy)")
        if self.n_queries is not None and self.n_queries < 1:
            raise MeshlocError(f"n_queries must be >= 1, got {self.n_queries}")
        if self.view_image_cache < 1:
            raise MeshlocError(f"view_image_cache must be >= 1, got {self.view_image_cache}")
        object.__setattr__(self, "thresholds", normalize_thresholds(self.thresholds))

    def runs(self) -> list[RunSpec]:
        """Rows in table order: strategies, then the iterations row, then the oracle; matchers inside."""
        n = self.base.refine.iterations  # the plain rows keep the base's rounds; a label says when they are > 1
        plain = (lambda s: s if n == 1 else f"{s} ({n} it.)")
        inits: list[tuple[str, str, int]] = [(plain(s), s, n) for s in self.strategies if s != ORACLE]
        listed = [s for s in self.strategies if s != ORACLE]
        if self.iterations_row is not None:
            s = self.iterations_strategy or ("gfr-snnr-lfr" if "gfr-snnr-lfr" in listed else listed[-1])
            inits.append((f"{s} ({self.iterations_row} it.)", s, self.iterations_row))
        if self.oracle or ORACLE in self.strategies:
            inits.append((plain(ORACLE), ORACLE, n))
        out = []
        for label, strategy, iters in inits:
            for m in self.matchers:
                cfg = dataclasses.replace(self.base, strategy=strategy, matcher=m).with_refine(iterations=iters)
                out.append(RunSpec(label, m, cfg))
        dups = [k for k, c in Counter(r.key for r in out).items() if c > 1]
        if dups:
            dup = dups[0]
            raise MeshlocError(f"ablation: two rows would share the folder {dup} (is the iterations row the "
                               f"same as the plain rows' {n} round(s)?)")
        return out


def select_queries(names: Sequence[str], n: int | None) -> list[str]:
    """``n`` names evenly spread over ``names`` (first and last included), in order; all if n is None."""
    names = list(names)
    if n is None or n >= len(names):
        return names
    idx = np.unique(np.round(np.linspace(0, len(names) - 1, n)).astype(int))
    return [names[i] for i in idx]

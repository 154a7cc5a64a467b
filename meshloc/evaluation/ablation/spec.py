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
from meshloc.geometry.semantics import check_classes
from meshloc.localization.config import LocalizerConfig
from meshloc.localization.strategies import NEEDS_LFR, NEEDS_RETRIEVAL, STRATEGIES

# The paper's thresholds (metres, degrees).
PAPER_THRESHOLDS: tuple[tuple[float, float], ...] = ((0.5, 2.0), (2.0, 5.0), (5.0, 10.0))
DEFAULT_STRATEGIES = ("gfr", "gfr-lfr", "snn-lfr", "gfr-snnr-lfr")
ORACLE = "oracle"


@dataclass(frozen=True)
class RunSpec:
    """One row of the table: an initialization label, a matcher and the localizer settings."""

    init: str  # row label, e.g. "gfr-snnr-lfr", "gfr-snnr-lfr (3 it.)", "gfr-snnr-lfr (drop vegetation)", "oracle"
    matcher: str
    config: LocalizerConfig

    @property
    def key(self) -> str:
        """Folder name under OUT/runs/: ``gfr-snnr-lfr-it3__xfeat-lighterglue``,
        ``gfr-snnr-lfr-drop-vegetation__xfeat``."""
        it = self.config.refine.iterations
        drop = self.config.drop_classes
        init = self.config.strategy + (f"-it{it}" if it > 1 else "") + (f"-drop-{'+'.join(drop)}" if drop else "")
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
    refine.min_inliers, ...); its ``strategy``, ``matcher`` and ``refine.iterations`` are set per row,
    and ``drop_classes`` too when ``drop_policies`` lists semantic policies (each row then once per
    policy; ``()`` keeps every keypoint)."""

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
    drop_policies: tuple[tuple[str, ...], ...] | None = None  # None: base.drop_classes for every row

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
        if self.drop_policies is not None:
            if isinstance(self.drop_policies, str) or not self.drop_policies:
                raise MeshlocError("ablation: drop_policies is a non-empty list of class lists (() keeps all)")
            pols = tuple(check_classes(p, "drop policies") for p in self.drop_policies)
            dup = [p for p, n in Counter(pols).items() if n > 1]
            if dup:
                raise MeshlocError(f"ablation: drop policy {policy_label(dup[0])!r} is listed twice")
            object.__setattr__(self, "drop_policies", pols)

    def runs(self) -> list[RunSpec]:
        """Rows in table order: strategies, then the iterations row, then the oracle; each once per
        drop policy; matchers inside."""
        n = self.base.refine.iterations  # the plain rows keep the base's rounds; a label says when they are > 1
        # (strategy, rounds, whether the label names the rounds)
        inits: list[tuple[str, int, bool]] = [(s, n, n > 1) for s in self.strategies if s != ORACLE]
        listed = [s for s in self.strategies if s != ORACLE]
        if self.iterations_row is not None:
            s = self.iterations_strategy or ("gfr-snnr-lfr" if "gfr-snnr-lfr" in listed else listed[-1])
            inits.append((s, self.iterations_row, True))
        if self.oracle or ORACLE in self.strategies:
            inits.append((ORACLE, n, n > 1))
        policies = self.drop_policies if self.drop_policies is not None else (self.base.drop_classes,)
        out = []
        for strategy, iters, show_it in inits:
            for drop in policies:
                notes = ([f"{iters} it."] if show_it else []) + ([policy_label(drop)] if drop else [])
                label = strategy + (f" ({', '.join(notes)})" if notes else "")
                for m in self.matchers:
                    cfg = dataclasses.replace(self.base, strategy=strategy, matcher=m, drop_classes=drop)
                    out.append(RunSpec(label, m, cfg.with_refine(iterations=iters)))
        dups = [k for k, c in Counter(r.key for r in out).items() if c > 1]
        if dups:
            dup = dups[0]
            raise MeshlocError(f"ablation: two rows would share the folder {dup} (is the iterations row the "
                               f"same as the plain rows' {n} round(s)?)")
        return out


def policy_label(drop: Sequence[str]) -> str:
    """How a row label names a drop policy: "drop vegetation", "drop vegetation+water", "keep all"."""
    return "drop " + "+".join(drop) if drop else "keep all"


def parse_drop_policies(text: str) -> tuple[tuple[str, ...], ...]:
    """``"none,vegetation,vegetation+water"`` -> ((), ("vegetation",), ("vegetation", "water"))."""
    out = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            raise MeshlocError(f"drop policies {text!r}: an empty item (write 'none' to keep every keypoint)")
        out.append(() if item == "none" else check_classes(item.split("+"), "drop policies"))
    return tuple(out)


def select_queries(names: Sequence[str], n: int | None) -> list[str]:
    """``n`` names evenly spread over ``names`` (first and last included), in order; all if n is None."""
    names = list(names)
    if n is None or n >= len(names):
        return names
    idx = np.unique(np.round(np.linspace(0, len(names) - 1, n)).astype(int))
    return [names[i] for i in idx]

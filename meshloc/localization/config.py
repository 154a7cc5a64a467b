"""Settings of the outdoor localizer, and the named presets they start from.

A :class:`LocalizerConfig` holds the initialization settings and nests the refinement's
:class:`~meshloc.localization.refine.RefineConfig`. Presets are plain dicts (as hloc's
``confs``): print them, copy one, override what you need::

    >>> from meshloc.localization.config import PRESETS, config_from_preset
    >>> PRESETS["city"]["refine"]["min_inliers"]
    30
    >>> cfg = config_from_preset("city", matcher="sift", refine={"iterations": 2})

``meshloc localize --preset NAME`` and ``meshloc ablate --preset NAME`` take their defaults
from here; every command-line option overrides one key.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

from meshloc.errors import MeshlocError
from meshloc.geometry.semantics import check_classes
from meshloc.localization.refine import RefineConfig
from meshloc.localization.strategies import STRATEGIES
from meshloc.localization.verify import VerifyConfig
from meshloc.util.presets import build, merge, to_dict


# The verification of the presets, chosen by ``benchmarks/verification.py choose --dev 3,4`` on
# generated cities that no reported figure uses: zero wrong fixes (ok beyond (5 m, 10°)) at the
# highest recall, thresholds at least 1.25x from every development fix. There, two of the three
# wrong fixes had re-render ratios 0 and 0.2 (right fixes >= 0.86), the third (re-render 1.05:
# the render at the wrong pose looked alike) lay 59 m from its prior (right fixes <= 13.6 m, <= 2.8 prior sigmas).
# The heading check was added afterwards with the position check's rule fixed in advance (3 sigmas of
# the compass's claimed accuracy, at least 45°), not searched: on every seed it refuses no right fix
# (right fixes <= 58.9° off at 20° claimed) and it refuses seed 0's one surviving wrong fix (85° off).
# The re-render counts the cheap match (XFeat-LighterGlue: mutual NN, 0.03 s against LighterGlue's
# 0.86-1.07 s at 1000 px, benchmarks/cheap_matching.py); matchers without a cheaper match (SIFT, XFeat) count their own under the full
# threshold 0.5, as before. Rerun under the current LFr default, the development seeds have no wrong fix
# left, so the cheap threshold follows the rule that reproduces the full match's 0.5 there: the largest
# of the searched values (0.3, 0.5, 0.7, ...) that every development right fix clears by 1.25x (cheap:
# lowest right fix 0.50 -> 0.3; full: 0.80 -> 0.5). It was applied after the reported seeds had been
# recorded (README, *Verification of accepted poses*).
CITY_VERIFY = VerifyConfig(prior_sigmas=3.0, prior_min_m=30.0, heading_sigmas=3.0, heading_min_deg=45.0,
                           rerender_match="cheap", rerender_min_ratio=0.5, rerender_cheap_min_ratio=0.3)


@dataclass(frozen=True)
class LocalizerConfig:
    """Settings of :class:`~meshloc.localization.localizer.Localizer`; pixel thresholds are at
    matching resolution.

    Defaults and why (figures from ``benchmarks/localize.py``):

    - ``refine.min_inliers=30``: refinements started from map views that cannot overlap the
      query (48 per matcher on the generated city) reach at most 17 PnP inliers with XFeat and
      XFeat-LighterGlue and 6 with SIFT; from the true pose the 10th percentile is 132
      (XFeat) and 200 (LighterGlue), and the real drone query has 140-780. 30 leaves a
      margin of 1.75x over the worst wrong case.
    - ``refine.max_reproj_px=2.0`` (median over the inliers): inliers are all within
      ``threshold_px=3``; correct XFeat poses have medians of 1.1-1.7 px, SIFT 0.2-1.1 px.
    - ``refine.render_scale=None``: render at the resolution the matcher sees
      (``max_size``); more pixels would be rendered only to be downscaled again.
    - ``refine.iterations=1``; 2 re-renders at the first estimate and fixed both first-round
      poses that were off by 1.7-2.9 m on the generated city (at ~0.8 s more).
    - ``verify``: :data:`CITY_VERIFY` (``benchmarks/verification.py``).
    - ``snnr_keep=10``, ``lfr_cheap=True``, ``lfr_confirm=3`` (``benchmarks/lfr_curve.py``, generated
      cities seeds 0 + 1, 40 queries): LighterGlue on the 5 nearest (the old default) gave 0.80 within
      (5 m, 10°) and 1 wrong fix; on 10 or 20, 0.85 and none, at 1.7x / 3.4x the query time. Mutual-NN
      ranking of 10 with LighterGlue counting its 3 best gives the same 0.85 and 0 wrong at 0.8x the
      old time (the ranking alone, ``lfr_confirm=1``: 0.775); 20 or 50 candidates add nothing there.
      Counting only its 2 best answers the same on those cities' 60 queries (seeds 0-2,
      ``lfr_curve_confirm2.json``) in 0.77x the time, but keeps 57 of the verification grid's 62
      gfr-snnr-lfr + xfeat-lighterglue fixes (``verification_confirm2.json``; seed 2: 10 against 13).
    """

    strategy: str = "gfr-snnr-lfr"
    matcher: str = "xfeat-lighterglue"
    top_k: int = 10  # gfr-lfr: retrieval candidates re-ranked by LFr (gfr: recall@k of the funnel)
    snn_radii: tuple[float, ...] = (5.0, 10.0, 20.0)  # snn-lfr: widened while no view is found
    snn_max_candidates: int = 64  # snn-lfr: the nearest views kept for LFr (bounds its cost)
    snnr_retrieve: int = 50  # gfr-snnr-lfr: retrieval list ...
    snnr_keep: int = 10  # ... of which the nearest to the prior are kept
    prior_max_dist_m: float = 50.0  # gfr-snnr-lfr: a view farther than this from the prior is no candidate
    lfr_verify: bool = True  # LFr counts fundamental-matrix (MAGSAC++) inliers, not raw matches
    lfr_min_matches: int = 15  # below this for the best LFr candidate: no_fix "too few matches"
    lfr_cheap: bool = True  # rank LFr candidates with the matcher's cheap match (XFeat-LighterGlue: mutual NN) ...
    lfr_confirm: int = 3  # ... and count this many of that ranking's best again with the full matcher
    max_size: int = 1000  # images are downscaled to this longest side for matching
    max_keypoints: int = 2048
    refine: RefineConfig = field(default_factory=RefineConfig)
    verify: VerifyConfig = field(default_factory=lambda: CITY_VERIFY)  # checks on the accepted pose (verify.py)
    min_confidence: float | None = None  # an ok fix below this calibrated confidence becomes a no_fix
    backend: str | None = None  # None: the renderer the map was built with
    descriptor: str | None = None  # expected global descriptor; None: the map's
    weights: str | None = None  # matcher weights for matchers that need them
    feature_cache: int = 256  # map views whose local features are kept in memory
    # use the map's stored local features (when their family is the matcher's) for LFr and for
    # the first refinement round: no map-view render or extraction at query time
    stored_features: bool = True
    # ... the first round only when the map views' long side is at least this share of the query's
    # matching size (long side, at most max_size); below, that round renders at the view's pose with the
    # query's intrinsics as without a store: the demo's 256x192 views against 640 px queries localized
    # 55 % with the stored round and 60 % with the rendered one (benchmarks/results/demo*.json)
    stored_round_min_scale: float = 0.5
    # map-view keypoints on these semantic classes (meshloc.geometry.semantics: vegetation, water,
    # dynamic) are not matched, in LFr and in every refinement round; needs a labelled mesh
    drop_classes: tuple[str, ...] = ()
    threads: int | None = None  # torch threads while localizing (restored after); None: leave as is

    def __post_init__(self) -> None:
        if self.strategy not in STRATEGIES:
            raise MeshlocError(f"unknown strategy {self.strategy!r}; expected one of {', '.join(STRATEGIES)}")
        for name in ("top_k", "snn_max_candidates", "snnr_retrieve", "snnr_keep", "max_keypoints", "feature_cache",
                     "lfr_confirm"):
            if getattr(self, name) < 1:
                raise MeshlocError(f"{name} must be >= 1, got {getattr(self, name)}")
        radii = list(self.snn_radii)
        if not radii or any(not r > 0 for r in radii) or radii != sorted(radii):
            raise MeshlocError(f"snn_radii must be positive and ascending, got {self.snn_radii}")
        if self.threads is not None and self.threads < 1:
            raise MeshlocError(f"threads must be >= 1, got {self.threads}")
        if not self.stored_round_min_scale >= 0:
            raise MeshlocError(f"stored_round_min_scale must be >= 0, got {self.stored_round_min_scale}")
        if self.lfr_min_matches < 0:
            raise MeshlocError(f"lfr_min_matches must be >= 0, got {self.lfr_min_matches}")
        if not isinstance(self.refine, RefineConfig):
            raise MeshlocError(f"refine must be a RefineConfig, got {type(self.refine).__name__}")
        if not isinstance(self.verify, VerifyConfig):
            raise MeshlocError(f"verify must be a VerifyConfig, got {type(self.verify).__name__}")
        if self.min_confidence is not None and not 0 <= self.min_confidence <= 1:
            raise MeshlocError(f"min_confidence must be in [0, 1], got {self.min_confidence}")
        object.__setattr__(self, "snn_radii", tuple(float(r) for r in self.snn_radii))
        if isinstance(self.drop_classes, str):
            raise MeshlocError(f"drop_classes is a list of class names, got the string {self.drop_classes!r}")
        object.__setattr__(self, "drop_classes", check_classes(self.drop_classes))

    @property
    def retrieval_k(self) -> int:
        """Length of the retrieval list the strategy asks for."""
        return self.snnr_retrieve if self.strategy == "gfr-snnr-lfr" else self.top_k

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (the shape of :data:`PRESETS`), e.g. for run.json."""
        return to_dict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "LocalizerConfig":
        """From a nested dict (``refine`` a dict of :class:`RefineConfig` fields); unknown keys are refused."""
        return build(cls, d)

    def with_refine(self, **changes: Any) -> "LocalizerConfig":
        """A copy with some refinement settings changed."""
        return dataclasses.replace(self, refine=dataclasses.replace(self.refine, **changes))


# Named presets: plain, printable dicts; config_from_preset() builds a LocalizerConfig from one.
PRESETS: dict[str, dict[str, Any]] = {
    # Street level against a city mesh (the generated city, photogrammetry meshes): the defaults.
    "city": LocalizerConfig().to_dict(),
    # A drone photo against an aerial mesh (odm-toufeng): the prior is a good GNSS fix, so the
    # views near it are re-ranked directly; SIFT was the most accurate matcher on the real photo.
    "drone": {**LocalizerConfig().to_dict(), "strategy": "snn-lfr", "matcher": "sift",
              "refine": {**LocalizerConfig().to_dict()["refine"], "iterations": 2}},
}


def config_from_preset(name: str = "city", **overrides: Any) -> LocalizerConfig:
    """The preset ``name`` with ``overrides`` (``refine`` may be a dict of refinement settings)."""
    if name not in PRESETS:
        raise MeshlocError(f"unknown preset {name!r}; expected one of {', '.join(PRESETS)}")
    return LocalizerConfig.from_dict(merge(PRESETS[name], overrides))

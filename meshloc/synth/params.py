"""Parameters of the synthetic city generator, and their digest (for reusing an output folder).

Every random draw of the generator comes from ``numpy.random.default_rng([seed, stage, ...])``
with a fixed stage number per part of the generator (:data:`STAGES`), so that e.g. asking for
more queries does not change the city, and nothing depends on time or on Python's hash seed.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, fields

import numpy as np

# Bump when the generator's output changes for the same parameters (invalidates reuse).
GENERATOR_VERSION = 1

# Independent random streams, one per stage.
STAGES = {"layout": 1, "textures": 2, "objects": 3, "queries": 4, "appearance": 5, "priors": 6, "map": 7}


def stage_rng(seed: int, stage: str, *sub: int) -> np.random.Generator:
    """The generator of one stage (and optional sub-index, e.g. the building number)."""
    return np.random.default_rng([int(seed), STAGES[stage], *(int(s) for s in sub)])


@dataclass(frozen=True)
class PriorModel:
    """GNSS-like prior errors: a Gaussian core with a heavy tail, and what the receiver claims.

    Horizontal error: with probability ``1 - tail_prob`` a 2-D Gaussian with ``sigma_h_m`` per
    axis (median radius 1.18 sigma); otherwise a uniform direction and a radius of
    ``tail_min_m + Exponential(tail_scale_m)``, capped at ``tail_max_m`` (multipath in street
    canyons). Vertical: Gaussian ``sigma_v_m``. The claimed accuracies are the receiver's own
    estimate: log-normal around ``claimed_h_m`` and not larger in the tail (receivers tend
    to be over-confident exactly there). A compass heading is given for ``heading_prob`` of
    the queries, with a Gaussian error of ``heading_sigma_deg``.
    """

    sigma_h_m: float = 2.5
    tail_prob: float = 0.15
    tail_min_m: float = 8.0
    tail_scale_m: float = 4.0
    tail_max_m: float = 25.0
    sigma_v_m: float = 4.0
    claimed_h_m: float = 3.5
    claimed_v_ratio: float = 1.6
    heading_prob: float = 0.5
    heading_sigma_deg: float = 20.0
    heading_claimed_deg: float = 20.0


@dataclass(frozen=True)
class CityParams:
    """Everything that determines a generated city dataset."""

    seed: int = 0
    size: int = 3  # blocks per side
    n_queries: int = 24
    block_m: tuple[float, float] = (28.0, 38.0)  # buildable block size between sidewalks
    height_m: tuple[float, float] = (6.0, 30.0)
    texture_ppm: float = 24.0  # facade texels per metre in the query scene
    ground_ppm: float = 14.0  # ground texels per metre in the query scene
    map_texture_scale: float = 0.4  # map textures are this fraction of the query resolution ...
    map_blur_px: float = 0.8  # ... and blurred by this Gaussian sigma (map texels)
    image_width: int = 640  # the widest query image
    hfov_deg: tuple[float, float] = (50.0, 75.0)
    hard_fraction: float = 0.125  # queries in courtyards / outside the city (likely no_fix)
    min_building_fraction: float = 0.3  # a query must see at least this share of building pixels
    crs: str = "EPSG:32633"
    origin: tuple[float, float, float] = (391000.0, 5820000.0, 34.0)  # near Berlin, west of 15 E
    prior: PriorModel = field(default_factory=PriorModel)
    # A district (meshloc.synth.district): walls and ground as grids of this step (m), parts cut to the
    # export's tiles; None keeps one quad per wall. Left out of to_json (and the digest) while unset.
    detail_m: float | None = None
    artefacts: bool = False  # photogrammetry-like map mesh: melted facades, blobby labelled trees, holes

    def __post_init__(self) -> None:
        if self.size < 1:
            raise ValueError(f"size must be >= 1 block, got {self.size}")
        if self.n_queries < 1:
            raise ValueError(f"n_queries must be >= 1, got {self.n_queries}")
        if not (0 < self.map_texture_scale <= 1):
            raise ValueError(f"map_texture_scale must be in (0, 1], got {self.map_texture_scale}")
        if self.texture_ppm <= 0 or self.ground_ppm <= 0:
            raise ValueError("texture resolutions must be positive")
        if self.image_width < 64:
            raise ValueError(f"image_width must be >= 64, got {self.image_width}")
        lo, hi = self.height_m
        if not (0 < lo <= hi):
            raise ValueError(f"height_m must be 0 < min <= max, got {self.height_m}")
        if self.detail_m is not None and not self.detail_m >= 0.05:
            raise ValueError(f"detail_m must be >= 0.05 m (or None), got {self.detail_m}")

    def to_json(self) -> dict:
        d = asdict(self)
        d["block_m"], d["height_m"], d["hfov_deg"], d["origin"] = (
            list(self.block_m), list(self.height_m), list(self.hfov_deg), list(self.origin))
        for k, default in (("detail_m", None), ("artefacts", False)):  # the classic city's digest stays
            if d[k] == default:
                del d[k]
        return d

    @classmethod
    def from_json(cls, d: dict) -> "CityParams":
        known = {f.name for f in fields(cls)}
        kw = {k: v for k, v in d.items() if k in known}
        for k in ("block_m", "height_m", "hfov_deg", "origin"):
            if k in kw:
                kw[k] = tuple(kw[k])
        if "prior" in kw:
            kw["prior"] = PriorModel(**kw["prior"])
        return cls(**kw)

    def digest(self) -> str:
        """sha256 of the canonical JSON of the parameters and the generator version."""
        text = json.dumps({"generator_version": GENERATOR_VERSION, "params": self.to_json()}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()

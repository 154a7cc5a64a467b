"""Map build settings (:class:`MapConfig`) and the fingerprints that make ``--resume`` safe.

The *config hash* covers everything that changes the content of a map: the sampling and
rendering settings, the descriptor and its options, the index, the chunk layout, the
dataset folder and the SHA-256 of its mesh (and roads) files. It leaves out how the work is
run (``workers``, ``scheduler``, ``plugins``): a map must not depend on them. A resumed build
refuses to continue when the hash of its settings differs from the interrupted one's.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from meshloc.mapping.feature_store import DESCRIPTOR_BITS
from meshloc.util.files import canonical_hash, sha256_file  # noqa: F401  (re-exported for mapping)

if TYPE_CHECKING:
    from meshloc.retrieval.strip import StripSpec

SAMPLERS = ("auto", "road", "grid")
INDEX_KINDS = ("auto", "flat", "ivfpq")
DEFAULT_CAMERA = "PINHOLE 640 480 554.26 554.26 320 240"  # 4:3, ~60 deg horizontal field of view

# Settings that say how a build runs, not what it produces (left out of the config hash).
RUN_FIELDS = ("workers", "scheduler", "plugins")


@dataclass(frozen=True)
class MapConfig:
    """Everything :func:`~meshloc.mapping.build_map` needs besides the dataset and the output folder."""

    spacing: float = 5.0  # m between road points
    yaws: int = 8  # views per point, equally spaced in yaw
    height: float = 1.6  # m above the ground
    pitch: float = 0.0  # deg, positive up
    sampler: str = "auto"  # "road" when roads are available, else "grid"
    grid_spacing: float | None = None  # m; None = spacing
    camera: str = DEFAULT_CAMERA  # COLMAP camera string
    backend: str = "embree"
    descriptor: str = "vlad-xfeat"
    descriptor_options: dict[str, Any] = field(default_factory=dict)
    index: str = "auto"
    index_options: dict[str, Any] = field(default_factory=dict)
    keep_renders: bool = False
    chunk_size: int = 64
    workers: int = 0  # 0: one process; N: a local Dask cluster of N processes
    scheduler: str | None = None  # address of an existing Dask scheduler (overrides workers)
    road_preset: str = "all"
    roads: str | None = None  # OSM file; None = the dataset's roads.osm
    fit_views: int = 256  # renders the descriptor is fitted on (when it needs fitting)
    seed: int = 0
    max_views: int | None = None  # keep an evenly spread subset of the planned views (quick tests)
    plugins: tuple[str, ...] = ()  # modules imported first everywhere (custom descriptors/renderers)
    # local features of every view, stored with the map (meshloc.mapping.feature_store): a
    # matcher family ("xfeat", "sift", "orb", "disk", "aliked") or "none"
    local_features: str = "xfeat"
    local_max_keypoints: int = 1024
    # bits per float descriptor component in the store (2..8): 6 packs a keypoint into 56 bytes, 57 KB a view at
    # 1024 keypoints (8: 72 bytes, the format of maps built before 6 became the default)
    local_descriptor_bits: int = DESCRIPTOR_BITS
    # Streaming (meshloc.mapping.tiling): None loads the whole mesh; bytes stream its tiles under that cap,
    # each view drawing the tiles within stream_radius m at the LOD of stream_max_sse px of screen error.
    mesh_memory: int | None = None
    stream_radius: float = 200.0
    stream_max_sse: float = 4.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "descriptor_options", dict(self.descriptor_options))
        object.__setattr__(self, "index_options", dict(self.index_options))
        object.__setattr__(self, "plugins", tuple(self.plugins))
        if self.roads is not None:
            object.__setattr__(self, "roads", str(self.roads))
        problems = []
        for name in ("spacing", "height"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0):
                problems.append(f"{name} must be a positive number of metres, got {v!r}")
        if self.grid_spacing is not None and not self.grid_spacing > 0:
            problems.append(f"grid_spacing must be positive, got {self.grid_spacing!r}")
        if not (isinstance(self.yaws, int) and self.yaws >= 1):
            problems.append(f"yaws must be an integer >= 1, got {self.yaws!r}")
        if not -90.0 <= float(self.pitch) <= 90.0:
            problems.append(f"pitch must be within [-90, 90] degrees, got {self.pitch!r}")
        if self.sampler not in SAMPLERS:
            problems.append(f"sampler must be one of {', '.join(SAMPLERS)}, got {self.sampler!r}")
        if self.index not in INDEX_KINDS:
            problems.append(f"index must be one of {', '.join(INDEX_KINDS)}, got {self.index!r}")
        if not (isinstance(self.chunk_size, int) and self.chunk_size >= 1):
            problems.append(f"chunk_size must be an integer >= 1, got {self.chunk_size!r}")
        if not (isinstance(self.workers, int) and self.workers >= 0):
            problems.append(f"workers must be an integer >= 0, got {self.workers!r}")
        if not (isinstance(self.fit_views, int) and self.fit_views >= 1):
            problems.append(f"fit_views must be an integer >= 1, got {self.fit_views!r}")
        from meshloc.mapping.feature_store import FAMILY_MATCHER

        if self.local_features != "none" and self.local_features not in FAMILY_MATCHER:
            problems.append(f"local_features must be none or one of {', '.join(FAMILY_MATCHER)}, "
                            f"got {self.local_features!r}")
        if not (isinstance(self.local_max_keypoints, int) and self.local_max_keypoints >= 1):
            problems.append(f"local_max_keypoints must be an integer >= 1, got {self.local_max_keypoints!r}")
        if not (isinstance(self.local_descriptor_bits, int) and 2 <= self.local_descriptor_bits <= 8):
            problems.append(f"local_descriptor_bits must be an integer 2..8, got {self.local_descriptor_bits!r}")
        if self.max_views is not None and not (isinstance(self.max_views, int) and self.max_views >= 1):
            problems.append(f"max_views must be an integer >= 1, got {self.max_views!r}")
        if self.mesh_memory is not None and not (isinstance(self.mesh_memory, int) and self.mesh_memory > 0):
            problems.append(f"mesh_memory must be a positive number of bytes or None, got {self.mesh_memory!r}")
        if not (self.stream_radius > 0 and self.stream_max_sse > 0):
            problems.append(f"stream_radius and stream_max_sse must be positive, got {self.stream_radius!r}, "
                            f"{self.stream_max_sse!r}")
        if problems:
            raise ValueError("MapConfig: " + "; ".join(problems))

    @property
    def local_family(self) -> str | None:
        return None if self.local_features == "none" else self.local_features

    @property
    def effective_grid_spacing(self) -> float:
        return float(self.spacing if self.grid_spacing is None else self.grid_spacing)

    def panoramic(self, width: int = 1024, spec: StripSpec | None = None) -> "MapConfig":
        """This configuration as a panoramic map: one EQUIRECTANGULAR panorama of ``width`` x
        ``width / 2`` per sampled point (yaw 0, level) instead of the ``yaws`` perspective
        views, described by ``pano-strip`` (strips of ``spec``, default ``StripSpec()``) around
        the configured descriptor, its options kept. The map builder itself needs no change.
        An already panoramic configuration is returned as it is."""
        # imported here: building a config needs neither cv2 nor the descriptor registry
        from meshloc.retrieval.strip import CoarseError, PanoramaDescriber, StripSpec

        if int(width) < 64 or int(width) % 2:
            raise CoarseError(f"panorama width must be even and >= 64, got {width}")
        if self.descriptor == PanoramaDescriber.name:
            return self
        spec = StripSpec() if spec is None else spec
        return dataclasses.replace(
            self, camera=f"EQUIRECTANGULAR {int(width)} {int(width) // 2}", yaws=1, pitch=0.0,
            descriptor=PanoramaDescriber.name,
            descriptor_options={"descriptor": self.descriptor, "descriptor_options": dict(self.descriptor_options),
                                **spec.to_json()})

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["plugins"] = list(self.plugins)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "MapConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: (tuple(v) if k == "plugins" else v) for k, v in d.items() if k in known})

    def content_json(self) -> dict[str, Any]:
        """The settings that determine the map's content (what the config hash covers)."""
        d = self.to_json()
        for k in RUN_FIELDS:
            d.pop(k)
        if d.get("local_descriptor_bits") == 8:  # the store's original format: older maps keep their hash
            d.pop("local_descriptor_bits")
        # the cap only says how the tiles stream; streaming itself (radius, LOD) changes renders
        if d.pop("mesh_memory") is None:
            d.pop("stream_radius")
            d.pop("stream_max_sse")
        return d


# Named presets: plain dicts of MapConfig fields over the defaults (see meshloc.localization.config).
PRESETS: dict[str, dict[str, Any]] = {
    # street level along the OSM roads: every 5 m, 8 yaws, 1.6 m above the ground, 640x480 views
    "city": {},
    # a drone survey (odm-toufeng): a grid 20 m apart, 80 m above the ground, looking 60 deg down
    "drone": {"sampler": "grid", "grid_spacing": 20.0, "height": 80.0, "pitch": -60.0},
}


def map_config_from_preset(name: str = "city", **overrides: Any) -> MapConfig:
    """The preset ``name`` over the defaults, with ``overrides`` (MapConfig fields)."""
    if name not in PRESETS:
        raise ValueError(f"MapConfig: unknown preset {name!r}; expected one of {', '.join(PRESETS)}")
    return MapConfig(**{**PRESETS[name], **overrides})


def config_hash(config: MapConfig, dataset_dir: str | Path, inputs: dict[str, Any]) -> str:
    """Hash of the content settings, the dataset folder and the input files' fingerprints."""
    return canonical_hash({"config": config.content_json(), "dataset": str(Path(dataset_dir).resolve()),
                           "inputs": inputs})


def config_diff(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Human-readable differences between two ``content_json`` dicts ("spacing 5.0 -> 4.0")."""
    keys = sorted(set(old) | set(new))
    return [f"{k} {old.get(k)!r} -> {new.get(k)!r}" for k in keys if old.get(k) != new.get(k)]

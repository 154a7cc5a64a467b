"""The panorama strip descriptor: one global vector per equirectangular panorama.

A panorama is described through a *strip*: the band of elevations that shows the place
(facades, not sky and road), resampled from the equirectangular image either

- ``"equirect"``: rows uniform in elevation (the panorama's own rows, cropped), or
- ``"cylindrical"``: rows uniform in tan(elevation), i.e. a cylinder around the camera
  (vertical lines stay straight and vertical scale matches horizontal scale at every
  height, which is what a CNN trained on perspective photos expects),

at ``width`` pixels for 360 degrees; any registered descriptor then describes the strip
(:func:`create_panorama_descriptor` sets its ``input_size`` to the strip's, so that nothing
is stretched).

The 0/360 seam (``seam``):

- ``"wrap"`` (default): circular padding. The strip is extended by ``wrap_deg`` on each side
  with the content from across the seam, so the network sees every column with its true
  neighbours and no image border cuts the place in two. The padded columns are described
  twice (a 2 * wrap_deg / 360 extra weight on the content near the seam).
- ``"roll"``: describe ``rolls`` copies rolled by 360 / rolls and average the vectors
  (then L2-normalise). Every column is far from the seam in most copies; the result is
  nearly independent of the panorama's heading, at ``rolls`` times the cost.
- ``"none"``: describe the strip as it is (the seam is an image border).

Pooling descriptors (GeM, VLAD) are orderless, so the vector hardly depends on the heading
of the panorama: a query driving the other way round matches the same place.

:class:`PanoramaDescriber` is registered as ``"pano-strip"`` like every other descriptor, so
a panoramic map stores and reloads it by name. Searching the database panoramas is
:mod:`meshloc.panoramic.coarse`'s.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Sequence

import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.retrieval.base import GlobalDescriptor, l2_normalize

PROJECTIONS = ("equirect", "cylindrical")
SEAMS = ("wrap", "roll", "none")


class CoarseError(ValueError):
    """Invalid strip settings or a descriptor that does not fit them; also raised by the
    panorama search built on the strip (:mod:`meshloc.panoramic.coarse`)."""


def _mult8(x: float) -> int:
    return max(8, int(round(x / 8.0)) * 8)


@dataclass(frozen=True)
class StripSpec:
    """How a panorama becomes the image its global descriptor sees (stored with the map)."""

    projection: str = "equirect"
    width: int = 512  # pixels for 360 degrees (a multiple of 8)
    elev_min_deg: float = -30.0
    elev_max_deg: float = 45.0
    seam: str = "wrap"
    wrap_deg: float = 30.0  # seam="wrap": circular padding on each side
    rolls: int = 4  # seam="roll": copies averaged

    def __post_init__(self) -> None:
        problems = []
        if self.projection not in PROJECTIONS:
            problems.append(f"projection must be one of {', '.join(PROJECTIONS)}, got {self.projection!r}")
        if self.seam not in SEAMS:
            problems.append(f"seam must be one of {', '.join(SEAMS)}, got {self.seam!r}")
        if int(self.width) < 64 or int(self.width) % 8:
            problems.append(f"width must be a multiple of 8 and >= 64, got {self.width}")
        if not -89.0 <= self.elev_min_deg < self.elev_max_deg <= 89.0:
            problems.append(f"elevations must satisfy -89 <= min < max <= 89, got "
                            f"[{self.elev_min_deg}, {self.elev_max_deg}]")
        if not 0.0 < self.wrap_deg <= 180.0:
            problems.append(f"wrap_deg must be in (0, 180], got {self.wrap_deg}")
        if int(self.rolls) < 1:
            problems.append(f"rolls must be >= 1, got {self.rolls}")
        if problems:
            raise CoarseError("StripSpec: " + "; ".join(problems))

    @property
    def focal(self) -> float:
        """Pixels per radian at the horizon."""
        return self.width / (2 * np.pi)

    @property
    def height(self) -> int:
        e0, e1 = np.radians([self.elev_min_deg, self.elev_max_deg])
        span = (np.tan(e1) - np.tan(e0)) if self.projection == "cylindrical" else (e1 - e0)
        return _mult8(self.focal * span)

    @property
    def pad(self) -> int:
        """Columns of circular padding on each side (seam="wrap"), a multiple of 8."""
        return _mult8(self.width * self.wrap_deg / 360.0) if self.seam == "wrap" else 0

    @property
    def input_size(self) -> tuple[int, int]:
        """(w, h) of the image the descriptor sees."""
        return self.width + 2 * self.pad, self.height

    def elevations_deg(self) -> np.ndarray:
        """Elevation of every strip row (top row first), at pixel centres."""
        t = (np.arange(self.height) + 0.5) / self.height
        e0, e1 = np.radians([self.elev_min_deg, self.elev_max_deg])
        if self.projection == "cylindrical":
            return np.degrees(np.arctan(np.tan(e1) + t * (np.tan(e0) - np.tan(e1))))
        return np.degrees(e1 + t * (e0 - e1))

    def to_json(self) -> dict:
        return asdict(self)


def panorama_strip(image: np.ndarray, camera: Camera, spec: StripSpec, roll_deg: float = 0.0) -> np.ndarray:
    """The strip of ``spec`` (``input_size``, with circular padding for seam="wrap").

    Column c looks at longitude ``(c - pad + 0.5) / width * 360 - 180 + roll_deg``: the
    strip is centred on the panorama's centre column, turned right by ``roll_deg``.
    """
    if not camera.is_panorama:
        raise CoarseError(f"a panorama strip needs an EQUIRECTANGULAR camera, got {camera.model}")
    if image.shape[:2] != (camera.height, camera.width):
        raise CoarseError(f"panorama image is {image.shape[1]}x{image.shape[0]}, camera is "
                          f"{camera.width}x{camera.height}")
    import cv2

    # area-average down to about the strip's resolution first: the remap below is then ~1:1
    if camera.width > spec.width:
        image = cv2.resize(image, (spec.width, spec.width // 2), interpolation=cv2.INTER_AREA)
    H, W = image.shape[:2]
    w_in, h_in = spec.input_size
    lon = ((np.arange(w_in) - spec.pad + 0.5) / spec.width - 0.5) * 360.0 + roll_deg
    lat = spec.elevations_deg()
    u = np.mod((lon / 360.0 + 0.5) * W, W)  # panorama pixels (COLMAP)
    v = (0.5 - lat / 180.0) * H
    mx = np.broadcast_to((u - 0.5).astype(np.float32)[None, :], (h_in, w_in))
    my = np.broadcast_to((v - 0.5).astype(np.float32)[:, None], (h_in, w_in))
    # BORDER_WRAP: the bilinear neighbours of the first/last column are across the seam
    return cv2.remap(image, np.ascontiguousarray(mx), np.ascontiguousarray(my), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_WRAP)


class PanoramaDescriber(GlobalDescriptor):
    """Any registered global descriptor applied to panorama strips: one vector per panorama.

    Itself a :class:`GlobalDescriptor` (registered as ``"pano-strip"``), so a map builder can
    store and reload it like any other: ``descriptor`` / ``descriptor_options`` name the
    inner descriptor, the other options are the :class:`StripSpec`. Images are EQUIRECTANGULAR
    panoramas (width = 2 x height); ``camera`` may be given, else it is read off the shape.
    """

    name = "pano-strip"
    version = "1"

    def __init__(self, descriptor: str = "gem-xfeat", descriptor_options: dict | None = None,
                 projection: str = "equirect", width: int = 512, elev_min_deg: float = -30.0,
                 elev_max_deg: float = 45.0, seam: str = "wrap", wrap_deg: float = 30.0, rolls: int = 4,
                 inner_version: str | None = None, batch_size: int = 16, device: str = "cpu") -> None:
        spec = StripSpec(projection, int(width), float(elev_min_deg), float(elev_max_deg), seam, float(wrap_deg),
                         int(rolls))
        opts = dict(descriptor_options or {})
        if "input_size" in opts:
            raise CoarseError("input_size is set by the strip; change width / elevations instead")
        from meshloc.retrieval import create_descriptor  # the registry's package imports this module

        inner = create_descriptor(descriptor, input_size=spec.input_size, **{"batch_size": batch_size, "device": device,
                                                                             **opts})
        if inner_version is not None and str(inner_version) != inner.version:
            raise CoarseError(f"pano-strip: inner descriptor {descriptor!r} was saved by version {inner_version}, this "
                              f"meshloc computes version {inner.version}; rebuild the map")
        super().__init__(spec.input_size, batch_size, device)
        self.inner, self.spec, self.inner_options = inner, spec, opts
        self.requires_fit = inner.requires_fit  # type: ignore[misc]  (per instance: depends on the inner one)
        self.dim = inner.dim

    def __repr__(self) -> str:
        return f"PanoramaDescriber({self.inner!r}, {self.spec})"

    @property
    def descriptor(self) -> GlobalDescriptor:
        """The inner (per-strip) descriptor."""
        return self.inner

    @property
    def fitted(self) -> bool:
        return self.inner.fitted

    def options(self) -> dict[str, Any]:
        return {"descriptor": self.inner.name, "descriptor_options": {k: v for k, v in self.inner_options.items()},
                **{k: v for k, v in self.spec.to_json().items()}, "inner_version": self.inner.version,
                "batch_size": self.batch_size, "device": self.device}

    def weights_fingerprint(self) -> str | None:
        return self.inner.weights_fingerprint()

    def strips(self, image: np.ndarray, camera: Camera | None = None) -> list[np.ndarray]:
        camera = _camera_of(image) if camera is None else camera
        rolls = self.spec.rolls if self.spec.seam == "roll" else 1
        return [panorama_strip(image, camera, self.spec, k * 360.0 / rolls) for k in range(rolls)]

    def fit(self, images: Sequence[np.ndarray], camera: Camera | None = None) -> None:
        """Fit the inner descriptor (VLAD vocabulary, PCA) on database panoramas' strips."""
        self.inner.fit([s for im in images for s in self.strips(im, camera)])
        self.dim = self.inner.dim

    def describe(self, images: Sequence[np.ndarray], camera: Camera | None = None) -> np.ndarray:
        """(N, dim) float32 unit rows, one per panorama."""
        images = list(images)
        rolls = self.spec.rolls if self.spec.seam == "roll" else 1
        if not images:
            return np.zeros((0, self.dim), np.float32)
        v = self.inner.describe([s for im in images for s in self.strips(im, camera)])
        return l2_normalize(v.reshape(len(images), rolls, -1).mean(axis=1))

    def _describe_batch(self, images: np.ndarray) -> np.ndarray:  # pragma: no cover - describe() is overridden
        raise NotImplementedError

    def _state(self) -> dict[str, np.ndarray]:
        return self.inner._state()

    def _set_state(self, arrays: dict[str, np.ndarray]) -> None:
        self.inner._set_state(arrays)
        self.dim = self.inner.dim


def _camera_of(image: np.ndarray) -> Camera:
    h, w = image.shape[:2]
    if w != 2 * h:
        raise CoarseError(f"a {w}x{h} image is no equirectangular panorama (width must be twice the height)")
    return Camera.equirectangular(w, h)


def create_panorama_descriptor(name: str, spec: StripSpec = StripSpec(), **options: Any) -> PanoramaDescriber:
    """The inner descriptor ``name`` (with ``options``) on strips of ``spec``."""
    runtime = {k: options.pop(k) for k in ("batch_size", "device") if k in options}
    return PanoramaDescriber(name, options, **spec.to_json(), **runtime)

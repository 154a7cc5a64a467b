"""XFeat's dense descriptors as ring channels: learned features that cross the real-to-rendered gap.

XFeat (Potje et al., CVPR 2024) gives a 64-d unit descriptor per 8x8 pixel cell in one
forward pass. A database panorama is described as an equirectangular image
``width`` pixels wide, cut to the latitudes ``+-lat_deg`` a tilted perspective query can
see and padded circularly across the seam; a query is described in its own (perspective)
image, resized so that its focal length in pixels per radian equals the equirectangular
image's (``width / 2 pi``): both then see a cell of the same angular size, which matters
because XFeat is not scale invariant. At the default 1024 px a 90-degree 320 px query needs
no resize at all.

The 64 channels are projected on ``dim`` principal components fitted on the database's
own cells (:class:`DensePCA`, stored with the database), then resampled onto the ring's
working equirectangular grid (the query through the same map as its pixels,
:func:`~meshloc.indoor.rings.upright_map`) and pooled per ring cell like the colour channels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from meshloc.geometry.camera import Camera

CELL = 8  # XFeat's descriptor stride (pixels)


@dataclass(frozen=True, eq=False)
class DensePCA:
    """Mean and principal axes (dim, 64) of XFeat cells, fitted on database panoramas."""

    mean: np.ndarray  # (64,)
    components: np.ndarray  # (dim, 64)

    @classmethod
    def fit(cls, cells: np.ndarray, dim: int) -> "DensePCA":
        x = np.asarray(cells, np.float64).reshape(-1, cells.shape[-1])
        mean = x.mean(axis=0)
        _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
        return cls(mean.astype(np.float32), vt[:dim].astype(np.float32))

    def apply(self, cells: np.ndarray) -> np.ndarray:
        return ((cells - self.mean) @ self.components.T).astype(np.float32)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"pca_mean": self.mean, "pca_components": self.components}

    @classmethod
    def from_arrays(cls, arrays) -> "DensePCA":
        return cls(np.asarray(arrays["pca_mean"], np.float32), np.asarray(arrays["pca_components"], np.float32))


class DenseDescriber:
    """XFeat's dense map of panoramas and perspective queries (the network is loaded once, lazily)."""

    def __init__(self, width: int = 1024, lat_deg: float = 60.0, device: str = "cpu", weights=None) -> None:
        if width % (2 * CELL):
            raise ValueError(f"DenseDescriber: width must be a multiple of {2 * CELL}, got {width}")
        self.width = int(width)
        self.lat_deg = float(lat_deg)
        self.device = device
        self.weights = weights
        self._net = None

    @property
    def net(self):
        if self._net is None:
            from meshloc.retrieval.vlad import XFeatDense

            self._net = XFeatDense(self.weights, self.device)
        return self._net

    def _cells(self, rgb: np.ndarray) -> np.ndarray:
        """(h, w, 64) unit descriptors of an RGB image whose sides are multiples of 8."""
        desc, _ = self.net(rgb[None])
        H, W = rgb.shape[:2]
        return desc[0].reshape(H // CELL, W // CELL, -1)

    @property
    def rows(self) -> tuple[int, int]:
        """First and last+1 pixel row of the described latitude band, multiples of 8."""
        H = self.width // 2
        half = int(math.ceil(self.lat_deg / 180.0 * H / CELL)) * CELL
        return max(0, H // 2 - half), min(H, H // 2 + half)

    def panorama(self, rgb: np.ndarray) -> np.ndarray:
        """(H/8, W/8, 64) cells of an equirectangular image ``width`` wide; NaN outside the band."""
        H, W = rgb.shape[:2]
        if (W, H) != (self.width, self.width // 2):
            rgb = cv2.resize(rgb, (self.width, self.width // 2), interpolation=cv2.INTER_AREA)
            H, W = rgb.shape[:2]
        r0, r1 = self.rows
        pad = 4 * CELL  # wrap the seam so that no cell sees an artificial border
        band = np.concatenate([rgb[r0:r1, -pad:], rgb[r0:r1], rgb[r0:r1, :pad]], axis=1)
        cells = self._cells(np.ascontiguousarray(band))[:, pad // CELL: -pad // CELL]
        out = np.full((H // CELL, W // CELL, cells.shape[-1]), np.nan, np.float32)
        out[r0 // CELL: r1 // CELL] = cells
        return out

    def query_scale(self, camera: Camera) -> float:
        """Resize factor that gives the query the panoramas' pixels per radian."""
        return (self.width / (2 * math.pi)) / float(camera.fx)

    def query(self, image: np.ndarray, camera: Camera) -> tuple[np.ndarray, float]:
        """(h, w, 64) cells of a perspective query at the panoramas' angular scale, and the
        factor from the query's pixels to the described image's pixels."""
        s = self.query_scale(camera)
        W2 = max(CELL, int(round(camera.width * s / CELL)) * CELL)
        H2 = max(CELL, int(round(camera.height * s / CELL)) * CELL)
        if (W2, H2) != (image.shape[1], image.shape[0]):
            interp = cv2.INTER_AREA if W2 < image.shape[1] else cv2.INTER_LINEAR
            image = cv2.resize(image, (W2, H2), interpolation=interp)
        return self._cells(np.ascontiguousarray(image)), W2 / camera.width


def panorama_channels(cells: np.ndarray, pca: DensePCA, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Database cells -> ((width/2, width, dim) projected features, (width/2, width) validity)."""
    ok = np.isfinite(cells[..., 0])
    f = pca.apply(np.nan_to_num(cells))
    f[~ok] = 0.0
    size = (width, width // 2)
    feats = cv2.resize(f, size, interpolation=cv2.INTER_LINEAR)
    if feats.ndim == 2:
        feats = feats[..., None]
    valid = cv2.resize(ok.astype(np.float32), size, interpolation=cv2.INTER_LINEAR) > 0.999
    return feats, valid


def query_channels(cells: np.ndarray, factor: float, pca: DensePCA, mx: np.ndarray, my: np.ndarray,
                   border_cells: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Query cells resampled through the upright map (``mx``, ``my``: query pixel coordinates,
    OpenCV convention, per working pixel; negative where unseen) -> (features, validity).

    Cells within ``border_cells`` of the image border are unreliable (XFeat's zero padding)."""
    f = pca.apply(cells)
    h, w = cells.shape[:2]
    # cell j covers described pixels [8j, 8j + 8): its centre is at 8j + 3.5
    cx = (mx * factor + 0.5 * factor - 0.5 - (CELL / 2 - 0.5)) / CELL
    cy = (my * factor + 0.5 * factor - 0.5 - (CELL / 2 - 0.5)) / CELL
    feats = cv2.remap(f, cx.astype(np.float32), cy.astype(np.float32), cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REPLICATE)
    if feats.ndim == 2:
        feats = feats[..., None]
    b = border_cells - 0.5
    valid = (mx >= 0) & (cx >= b) & (cx <= w - 1 - b) & (cy >= b) & (cy <= h - 1 - b)
    return feats, valid

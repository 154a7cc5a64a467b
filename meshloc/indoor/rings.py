"""Per-column feature rings of panoramas and their masked circular correlation (the prior).

A *ring* summarises an upright (gravity-aligned) equirectangular image column by column:
the image, ``RingSpec.width`` x ``width / 2`` pixels, is cut into ``columns`` longitude
columns x ``bands`` latitude bands; each cell holds the mean of C per-pixel feature channels
over its valid pixels. ``Ring.values`` is (columns, bands * C) (index ``band * C + channel``)
with a validity ``mask`` of the same shape: a perspective query covers only part of the
sphere, a query without a label image has no label channels.

Channel groups (weight 0 switches a group off):

- ``colour``: CIE Lab (L/100, a/100, b/100).
- ``edges``: soft-saturated magnitudes of four directional derivatives of the blurred
  lightness (0, 90, 45, 135 degrees). Database panoramas take, per pixel, the maximum of the
  edges of the rendered RGB and of the rendered *structure* (label, surface-normal and depth
  boundaries of the mesh): an untextured room still shows its wall/floor/ceiling/door
  boundaries, which is what a real photo of an empty room shows most strongly. This is the
  layout-only path for rooms that have no texture.
- ``labels``: one-hot floor / ceiling / wall / door / window / opening, when a label image
  is given (always for the database; for a query only if it has one).
- ``xfeat``: XFeat's dense descriptors projected on ``xfeat_dim`` principal components
  (:mod:`.dense`): learned features that survive the real-to-rendered gap better than
  colour and gradient statistics. They have their own validity (described latitudes, the
  query's image border), so pooling keeps a validity per channel.

Retrieval compares a query ring q (mask m) with every database ring g by the masked,
zero-mean normalised cross-correlation over all cyclic column shifts s (Padfield, "Masked
object registration in the Fourier domain", 2012), with D the cells of a column::

    ncc(s) = sum_d sum_w m (q - qbar_d)(g(w+s) - gbar_d(s)) / sqrt(varq * varg(s))

computed for all s at once with real FFTs along the column axis. Database panoramas are
rendered at yaw 0, and the query's upright image has its centre column at the query's yaw,
so the best shift *is* the query yaw: ``yaw = s * 360 / columns`` (sub-column by a parabola).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import yaw_pitch_roll_to_R

GROUPS = ("colour", "edges", "labels", "xfeat")
GROUP_CHANNELS = {"colour": 3, "edges": 4, "labels": 6}  # xfeat: RingSpec.xfeat_dim
# Semantic ids of meshloc.geometry.scene.SEMANTIC_LABELS used as label channels (floor..opening).
LABEL_CHANNEL_IDS = (0, 1, 2, 3, 4, 5)
FEATURE_KINDS = ("stats", "edges", "xfeat")


@dataclass(frozen=True)
class RingSpec:
    """How panoramas become rings; the database stores it and queries must use the same."""

    width: int = 256  # working equirectangular width (height = width / 2)
    columns: int = 128  # ring length: 360 / columns degrees per column
    bands: int = 32  # latitude bands of 180 / bands degrees
    # "stats": colour + edges (+ labels, + xfeat when xfeat_weight > 0); "edges": edges (+ labels)
    # only; "xfeat": XFeat's dense descriptors (+ labels) only
    features: str = "stats"
    colour_weight: float = 1.0
    edge_weight: float = 0.3  # real photos vs renders: edges are noisier than colour (tuned on ZInD fold 0)
    label_weight: float = 1.0
    xfeat_weight: float = 0.0
    xfeat_dim: int = 16  # principal components of the 64-d descriptors kept per cell
    xfeat_width: int = 1024  # equirectangular width the panoramas are described at (a 90 deg 320 px query's scale)
    min_coverage: float = 0.6  # a query cell is valid when this share of its pixels is seen
    blur_px: float = 1.5  # Gaussian blur of the lightness before derivatives (working pixels)
    edge_scale: float = 0.03  # lightness derivative per pixel that counts as a strong edge
    smooth_columns: float = 1.0  # circular Gaussian sigma applied to database rings (parallax)
    centered: bool = True  # zero-mean NCC per cell row (False: masked cosine similarity, whatever correlation says)
    correlation: str = "ncc"  # "ncc" (exact), "query-ncc" (query centred only: ~20x faster), "cosine"

    def __post_init__(self) -> None:
        problems = []
        if self.features not in FEATURE_KINDS:
            problems.append(f"features must be one of {', '.join(FEATURE_KINDS)}, got {self.features!r}")
        if self.width < 16 or self.width % 2:
            problems.append(f"width must be an even number >= 16, got {self.width}")
        if self.columns < 4 or self.width % self.columns:
            problems.append(f"columns ({self.columns}) must divide width ({self.width})")
        if self.bands < 1 or (self.width // 2) % self.bands:
            problems.append(f"bands ({self.bands}) must divide the height ({self.width // 2})")
        if self.correlation not in ("ncc", "query-ncc", "cosine"):
            problems.append(f"correlation must be ncc, query-ncc or cosine, got {self.correlation!r}")
        if not 0 < self.min_coverage <= 1:
            problems.append(f"min_coverage must be in (0, 1], got {self.min_coverage}")
        if min(self.colour_weight, self.edge_weight, self.label_weight, self.xfeat_weight) < 0:
            problems.append("group weights must be >= 0")
        if not 1 <= self.xfeat_dim <= 64:
            problems.append(f"xfeat_dim must be in [1, 64], got {self.xfeat_dim}")
        if self.features == "xfeat" and self.xfeat_weight <= 0:
            problems.append("features='xfeat' needs xfeat_weight > 0")
        if problems:
            raise ValueError("RingSpec: " + "; ".join(problems))

    @property
    def height(self) -> int:
        return self.width // 2

    @property
    def groups(self) -> tuple[str, ...]:
        """Active channel groups, in channel order."""
        w = {"colour": 0.0 if self.features != "stats" else self.colour_weight,
             "edges": 0.0 if self.features == "xfeat" else self.edge_weight, "labels": self.label_weight,
             "xfeat": 0.0 if self.features == "edges" else self.xfeat_weight}
        return tuple(g for g in GROUPS if w[g] > 0)

    def group_weight(self, group: str) -> float:
        return {"colour": self.colour_weight, "edges": self.edge_weight, "labels": self.label_weight,
                "xfeat": self.xfeat_weight}[group]

    def group_channels(self, group: str) -> int:
        return self.xfeat_dim if group == "xfeat" else GROUP_CHANNELS[group]

    @property
    def uses_xfeat(self) -> bool:
        return "xfeat" in self.groups

    @property
    def channel_groups(self) -> list[str]:
        """Group name of every channel."""
        return [g for g in self.groups for _ in range(self.group_channels(g))]

    @property
    def n_channels(self) -> int:
        return len(self.channel_groups)

    @property
    def dim(self) -> int:
        """Cells per column (bands x channels)."""
        return self.bands * self.n_channels

    @property
    def degrees_per_column(self) -> float:
        return 360.0 / self.columns

    def to_json(self) -> dict:
        from dataclasses import asdict

        return asdict(self)


@dataclass(frozen=True, eq=False)
class Ring:
    """One panorama's (or query's) ring: values (columns, D) and validity mask (columns, D)."""

    values: np.ndarray  # float32
    mask: np.ndarray  # bool

    @property
    def coverage(self) -> float:
        return float(self.mask.any(axis=1).mean())


# ---------------------------------------------------------------------------- pixel features
def _lab(rgb: np.ndarray) -> np.ndarray:
    lab = cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB)
    return lab / 100.0


def edge_channels(gray: np.ndarray, blur_px: float, scale: float) -> np.ndarray:
    """(H, W, 4) soft-saturated |d/dx|, |d/dy|, |diagonal| derivatives of a [0, 1] image.

    Columns wrap (equirectangular seam) when the image is a full panorama; callers of
    partial images mask the border cells instead.
    """
    g = gray.astype(np.float32)
    if blur_px > 0:
        g = cv2.GaussianBlur(g, (0, 0), blur_px, borderType=cv2.BORDER_REFLECT)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REFLECT) / 8.0
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REFLECT) / 8.0
    d = np.stack([np.abs(gx), np.abs(gy), np.abs(gx + gy) * 0.7071, np.abs(gx - gy) * 0.7071], axis=-1)
    return 1.0 - np.exp(-d / scale)


def structure_image(label: np.ndarray | None, depth: np.ndarray, normals: np.ndarray | None,
                    mask: np.ndarray, max_rel_jump: float = 0.05, min_normal_deg: float = 20.0) -> np.ndarray:
    """(H, W) float32 in {0, 1}: 1 on the mesh's structural boundaries in a render.

    A pixel is a boundary when its right or lower neighbour has another label, a surface
    normal turned by more than ``min_normal_deg``, a relative depth jump beyond
    ``max_rel_jump``, or hit/miss differs. These are the lines a photo of an empty room shows.
    """
    H, W = depth.shape
    edge = np.zeros((H, W), bool)

    def mark(diff_x: np.ndarray, diff_y: np.ndarray) -> None:
        edge[:, :-1] |= diff_x
        edge[:-1, :] |= diff_y

    mark(mask[:, 1:] != mask[:, :-1], mask[1:, :] != mask[:-1, :])
    if label is not None:
        mark(label[:, 1:] != label[:, :-1], label[1:, :] != label[:-1, :])
    d = np.where(mask, depth, np.nan).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        jx = np.abs(d[:, 1:] / d[:, :-1] - 1) > max_rel_jump
        jy = np.abs(d[1:, :] / d[:-1, :] - 1) > max_rel_jump
    mark(np.nan_to_num(jx, nan=0).astype(bool), np.nan_to_num(jy, nan=0).astype(bool))
    if normals is not None:
        c = np.cos(np.radians(min_normal_deg))
        nx = np.einsum("ijk,ijk->ij", normals[:, 1:], normals[:, :-1]) < c
        ny = np.einsum("ijk,ijk->ij", normals[1:, :], normals[:-1, :]) < c
        mark(nx & mask[:, 1:] & mask[:, :-1], ny & mask[1:, :] & mask[:-1, :])
    return edge.astype(np.float32)


def pixel_features(spec: RingSpec, rgb: np.ndarray, label: np.ndarray | None = None,
                   structure: np.ndarray | None = None,
                   xfeat: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, C) float32 features and a (C,) bool "channel available" vector for ``spec``.

    ``structure``: optional structure-boundary image (:func:`structure_image`), whose edges
    are max-combined with the RGB edges. Label channels are unavailable without ``label``,
    XFeat channels without ``xfeat`` ((H, W, xfeat_dim) features, (H, W) validity: see
    :func:`channel_validity`).
    """
    H, W = rgb.shape[:2]
    out, avail = [], []
    for g in spec.groups:
        if g == "colour":
            out.append(_lab(rgb))
            avail += [True] * 3
        elif g == "edges":
            lab = out[0] if spec.groups[0] == "colour" else _lab(rgb)
            e = edge_channels(lab[..., 0], spec.blur_px, spec.edge_scale)
            if structure is not None:
                # a binary step blurred like the image has a derivative of ~0.2 per pixel
                e = np.maximum(e, edge_channels(structure, spec.blur_px, 0.1))
            out.append(e)
            avail += [True] * 4
        elif g == "labels":
            if label is None:
                out.append(np.zeros((H, W, 6), np.float32))
                avail += [False] * 6
            else:
                out.append(np.stack([(label == i) for i in LABEL_CHANNEL_IDS], axis=-1).astype(np.float32))
                avail += [True] * 6
        elif g == "xfeat":
            if xfeat is None:
                out.append(np.zeros((H, W, spec.xfeat_dim), np.float32))
                avail += [False] * spec.xfeat_dim
            else:
                out.append(np.asarray(xfeat[0], np.float32).reshape(H, W, spec.xfeat_dim))
                avail += [True] * spec.xfeat_dim
    return np.concatenate(out, axis=-1).astype(np.float32), np.asarray(avail, bool)


def channel_validity(spec: RingSpec, valid: np.ndarray | None, xfeat_valid: np.ndarray | None) -> np.ndarray | None:
    """(H, W) or (H, W, C) pixel validity: the XFeat channels keep their own (``xfeat_valid``)."""
    if xfeat_valid is None or not spec.uses_xfeat:
        return valid
    H, W = xfeat_valid.shape
    base = np.ones((H, W), bool) if valid is None else np.asarray(valid, bool)
    is_x = np.array([g == "xfeat" for g in spec.channel_groups])
    return np.where(is_x[None, None, :], xfeat_valid[..., None], base[..., None])


def pool_ring(spec: RingSpec, features: np.ndarray, valid: np.ndarray | None = None,
              available: np.ndarray | None = None) -> Ring:
    """Average (H, W, C) per-pixel features over ``valid`` pixels ((H, W), or (H, W, C) for a
    validity per channel) into a :class:`Ring`."""
    H, W, C = features.shape
    if (H, W) != (spec.height, spec.width):
        raise ValueError(f"features are {W}x{H}, the ring spec works at {spec.width}x{spec.height}")
    hb, wb = H // spec.bands, W // spec.columns
    v = np.ones((H, W, 1), np.float32) if valid is None else valid.astype(np.float32)
    if v.ndim == 2:
        v = v[..., None]
    f = features * v
    s = f.reshape(spec.bands, hb, spec.columns, wb, C).sum(axis=(1, 3))  # (bands, columns, C)
    n = v.reshape(spec.bands, hb, spec.columns, wb, v.shape[-1]).sum(axis=(1, 3))  # (bands, columns, 1 | C)
    mean = s / np.maximum(n, 1)
    ok = (n / (hb * wb)) >= spec.min_coverage
    mask = np.broadcast_to(ok, mean.shape).copy()
    if available is not None:
        mask &= np.asarray(available, bool)[None, None, :]
    # (bands, columns, C) -> (columns, bands * C)
    values = np.transpose(mean, (1, 0, 2)).reshape(spec.columns, -1).astype(np.float32)
    mask = np.transpose(mask, (1, 0, 2)).reshape(spec.columns, -1)
    values[~mask] = 0.0
    return Ring(values, mask)


# ---------------------------------------------------------------------------- query warping
def relative_rotation(pitch_deg: float, roll_deg: float) -> np.ndarray:
    """Upright camera -> query camera rotation for a query with this pitch and roll (any yaw)."""
    return yaw_pitch_roll_to_R(0.0, pitch_deg, roll_deg) @ yaw_pitch_roll_to_R(0.0, 0.0, 0.0).T


def upright_map(camera: Camera, width: int, pitch_deg: float = 0.0,
                roll_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every pixel of the upright equirectangular image ``width`` wide centred on the
    query's yaw: its position in the query image (mx, my: OpenCV pixel coordinates, -10 where
    unseen) and whether the query sees it (ok), each (width/2, width)."""
    H = width // 2
    rays_up = Camera.equirectangular(width, H).rays().reshape(-1, 3)
    # a contiguous right operand: matmul uses BLAS (same values; with R.T it loops, ~6x slower)
    rays_q = rays_up @ np.ascontiguousarray(relative_rotation(pitch_deg, roll_deg).T)
    # a perspective query sees only rays in front of it: project those alone
    seen = np.ones(len(rays_q), bool) if camera.is_panorama else rays_q[:, 2] > 0
    uv, ok_seen = camera.project(rays_q[seen])
    ok = np.zeros(len(rays_q), bool)
    ok[seen] = ok_seen
    mx, my = np.full(len(rays_q), -10, np.float32), np.full(len(rays_q), -10, np.float32)
    mx[ok], my[ok] = uv[ok_seen, 0] - 0.5, uv[ok_seen, 1] - 0.5
    shape = (H, width)
    return mx.reshape(shape), my.reshape(shape), ok.reshape(shape)


def upright_equirect(image: np.ndarray, camera: Camera, width: int, pitch_deg: float = 0.0,
                     roll_deg: float = 0.0, supersample: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Resample a query into the upright equirectangular image centred on its own yaw.

    Returns (rgb (width/2, width, 3) uint8, coverage (width/2, width) float32 in [0, 1]).
    ``pitch_deg`` / ``roll_deg`` are the query's (from gravity; 0 when unknown). The image
    is resampled at ``supersample`` times the resolution, then area-averaged, so that a
    sharp query does not alias.
    """
    if image.shape[:2] != (camera.height, camera.width):
        raise ValueError(f"image is {image.shape[1]}x{image.shape[0]}, camera is {camera.width}x{camera.height}")
    Wf = width * supersample
    mx, my, ok = upright_map(camera, Wf, pitch_deg, roll_deg)
    border = cv2.BORDER_WRAP if camera.is_panorama else cv2.BORDER_CONSTANT
    rgb = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=border)
    cov = ok.astype(np.float32)
    if not camera.is_panorama:
        # pixels whose bilinear footprint leaves the image are not seen
        inside = (mx >= 0) & (mx <= camera.width - 1) & (my >= 0) & (my <= camera.height - 1)
        cov *= inside
    if supersample > 1:
        rgb = cv2.resize(rgb, (width, width // 2), interpolation=cv2.INTER_AREA)
        cov = cv2.resize(cov, (width, width // 2), interpolation=cv2.INTER_AREA)
    return rgb, cov


def query_ring(spec: RingSpec, image: np.ndarray, camera: Camera, pitch_deg: float = 0.0,
               roll_deg: float = 0.0, label: np.ndarray | None = None, dense=None) -> Ring:
    """The ring of a perspective (or panoramic) query, masked where it sees nothing.

    ``label``: optional (H, W) semantic label image of the query (same size as ``image``).
    ``dense``: (DenseDescriber, DensePCA) of the database (:mod:`.dense`), needed when the
    spec uses XFeat channels.
    """
    rgb, cov = upright_equirect(image, camera, spec.width, pitch_deg, roll_deg)
    lab_eq = None
    if label is not None and "labels" in spec.groups:
        lab_img = np.asarray(label, np.float32)
        # nearest-neighbour resample of the labels through the same map
        lab_rgb, _ = upright_equirect(np.repeat(lab_img[..., None] + 1, 3, axis=2).astype(np.uint8),
                                      camera, spec.width, pitch_deg, roll_deg, supersample=1)
        lab_eq = lab_rgb[..., 0].astype(np.int32) - 1
    valid = cov > 0.99
    if not camera.is_panorama:
        # derivatives across the border of the seen region are artefacts of the warp
        k = int(np.ceil(2 * spec.blur_px)) + 2
        valid = cv2.erode(valid.astype(np.uint8), np.ones((2 * k + 1, 2 * k + 1), np.uint8),
                          borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
    xfeat = None
    if spec.uses_xfeat and dense is not None and not camera.is_panorama:
        from meshloc.indoor.dense import query_channels

        describer, pca = dense
        cells, factor = describer.query(image, camera)
        mx, my, _ = upright_map(camera, spec.width, pitch_deg, roll_deg)
        xfeat = query_channels(cells, factor, pca, mx, my)
    elif spec.uses_xfeat and dense is not None:
        from meshloc.indoor.dense import panorama_channels

        describer, pca = dense
        xfeat = panorama_channels(describer.panorama(rgb_full_panorama(image, camera, pitch_deg, roll_deg,
                                                                       describer.width)), pca, spec.width)
    feats, avail = pixel_features(spec, rgb, lab_eq, xfeat=xfeat)
    return pool_ring(spec, feats, channel_validity(spec, valid, None if xfeat is None else xfeat[1]), avail)


def rgb_full_panorama(image: np.ndarray, camera: Camera, pitch_deg: float, roll_deg: float, width: int) -> np.ndarray:
    """An equirectangular query levelled by gravity at ``width`` (XFeat's description width)."""
    rgb, _ = upright_equirect(image, camera, width, pitch_deg, roll_deg, supersample=1)
    return rgb


# ---------------------------------------------------------------------------- normalisation
@dataclass(frozen=True, eq=False)
class RingStats:
    """Per-cell mean and per-channel scale (x group weight) fitted on the database rings."""

    mean: np.ndarray  # (D,)
    scale: np.ndarray  # (D,) multiplier: weight / std of the channel

    @classmethod
    def fit(cls, spec: RingSpec, rings: np.ndarray) -> "RingStats":
        """``rings``: (P, columns, D) database values."""
        P, W, D = rings.shape
        C = spec.n_channels
        mean = rings.reshape(-1, D).mean(axis=0)
        per_ch = rings.reshape(-1, spec.bands, C)
        std = np.sqrt(((per_ch - mean.reshape(spec.bands, C)) ** 2).mean(axis=(0, 1)))
        w = np.array([spec.group_weight(g) for g in spec.channel_groups])
        scale = np.tile(w / np.maximum(std, 0.02), spec.bands)  # rare channels: no blow-up
        return cls(mean.astype(np.float32), scale.astype(np.float32))

    def apply(self, values: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        out = (values - self.mean) * self.scale
        if mask is not None:
            out = np.where(mask, out, 0.0)
        return out.astype(np.float32)


def smooth_circular(rings: np.ndarray, sigma: float, axis: int = -2) -> np.ndarray:
    """Circular Gaussian smoothing along the column axis (by FFT)."""
    if sigma <= 0:
        return rings
    n = rings.shape[axis]
    k = np.fft.rfftfreq(n)
    kernel = np.exp(-2 * (np.pi * k * sigma) ** 2)
    shape = [1] * rings.ndim
    shape[axis] = len(k)
    F = np.fft.rfft(rings, axis=axis) * kernel.reshape(shape)
    return np.fft.irfft(F, n=n, axis=axis).astype(rings.dtype)


# the correlation lives in .correlate; re-exported here, where callers have always found it
from meshloc.indoor.correlate import Peak, RingIndex, find_peaks, masked_ncc_direct  # noqa: E402,F401

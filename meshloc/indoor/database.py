"""The indoor panorama database: equirectangular RGB + depth + label renders on a grid.

Grid points lie on a regular grid (``spacing``, default 0.5 m) inside the room polygons, at
least ``margin`` from every wall (and outside free-standing wall pieces); a room too small
for the grid gets its single most interior point, so closets are not left out. Every point
is rendered once, at yaw 0 and the camera height, as an equirectangular panorama
(``RingSpec.width`` x ``width / 2``), and summarised as a feature ring (:mod:`.rings`).

On disk, like the outdoor map folder (:mod:`meshloc.mapping.map_folder`)::

    DB/
      manifest.json     written LAST ("status": "complete"): format, config, counts, timings
      views.parquet     one row per panorama: id (== row of rings.npy), x, y, z, yaw, pitch, room_id
      rings.npy         (P, columns, bands * channels) float32 raw rings (before normalisation)
      dense_pca.npz     with XFeat ring channels: the principal axes the database's cells were projected on
      view_descriptors.npy  with ``DatabaseConfig.views``: (P, yaws, dim) float32 circular descriptors of
                        perspective views at every place (the re-rank reads them instead of rendering)
      local_descriptors.npy with ``DatabaseConfig.local``: (P * yaws, K, D) float16 XFeat descriptors of
                        perspective views at every place (local-feature retrieval, :mod:`.local`)
      panoramas/        only with keep_panoramas: {id:07d}.jpg RGB, {id:07d}_label.png (label + 1)
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.errors import InputError
from meshloc.indoor.circular import CircularSpec, circular_descriptor
from meshloc.indoor.dense import DenseDescriber, DensePCA, panorama_channels
from meshloc.indoor.local import LocalViews, build_local_views
from meshloc.indoor.rings import Ring, RingIndex, RingSpec, RingStats, channel_validity, pixel_features, pool_ring, \
    smooth_circular, structure_image
from meshloc.geometry.pose import Pose
from meshloc.geometry.scene import MeshScene
from meshloc.meshes.floorplan import Room
from meshloc.util.manifest import MANIFEST, read_manifest, write_manifest

FORMAT = "meshloc-indoor-db"
FORMAT_VERSION = 1
VIEWS = "views.parquet"
RINGS = "rings.npy"
DENSE_PCA = "dense_pca.npz"
VIEW_DESCRIPTORS = "view_descriptors.npy"
LOCAL_DESCRIPTORS = "local_descriptors.npy"
PCA_PANORAMAS = 24  # database panoramas (evenly spaced) the XFeat principal axes are fitted on
PANORAMAS = "panoramas"


@dataclass(frozen=True)
class PlaceViews:
    """Perspective views rendered at every place at build time, ``yaws`` evenly spaced yaws,
    pitch and roll 0, for the re-rank's circular descriptors.

    The re-rank compares the query with a view at a hypothesis (a place and a yaw): with
    these stored, a query whose re-rank camera (``RerankConfig.render_width``) is this one
    reads the descriptors of the two stored yaws around the hypothesis' yaw instead of
    rendering. Roll does not matter (the descriptor is roll invariant); the query's pitch is
    not rendered (within the +-10 deg of a hand-held camera it changes the descriptor little).
    """

    width: int = 160
    height: int = 120
    fov_deg: float = 90.0
    # 16 yaws (22.5 deg apart) put the re-rank median at 2.7 m on ZInD fold 0, 64 at 0.83 m (every
    # hypothesis rendered at its own yaw: 0.73 m; at pitch 0: 0.70 m, so pitch does not matter)
    yaws: int = 64
    circular: CircularSpec = field(default_factory=CircularSpec)

    def __post_init__(self) -> None:
        if self.width < 16 or self.height < 16 or not 1 <= self.fov_deg < 179 or self.yaws < 1:
            raise ValueError(f"PlaceViews: need width, height >= 16, fov in [1, 179), yaws >= 1; got {self}")

    @property
    def camera(self) -> Camera:
        return Camera.from_fov(self.width, self.height, self.fov_deg)

    def matches(self, camera: Camera, circular: CircularSpec) -> bool:
        """Whether descriptors of views with ``camera`` and ``circular`` are the stored ones."""
        c = self.camera
        return (camera.model == c.model and (camera.width, camera.height) == (c.width, c.height)
                and np.allclose(camera.params, c.params, rtol=1e-9, atol=1e-9) and circular == self.circular)


@dataclass(frozen=True)
class DatabaseConfig:
    spacing: float = 0.5  # m between grid points
    margin: float = 0.3  # m: grid points keep at least this distance from walls
    height: float | None = None  # camera height above the floor (m); None: from the data
    ring: RingSpec = field(default_factory=RingSpec)
    backend: str = "embree"
    keep_panoramas: bool = False
    views: PlaceViews | None = None  # None: the re-rank renders every hypothesis per query
    local: LocalViews | None = None  # None: no local-feature retrieval

    def __post_init__(self) -> None:
        if not self.spacing > 0:
            raise ValueError(f"DatabaseConfig: spacing must be positive, got {self.spacing}")
        if not self.margin >= 0:
            raise ValueError(f"DatabaseConfig: margin must be >= 0, got {self.margin}")
        if self.height is not None and not self.height > 0:
            raise ValueError(f"DatabaseConfig: height must be positive, got {self.height}")
        if self.views is not None and not isinstance(self.views, PlaceViews):
            raise ValueError(f"DatabaseConfig: views must be a PlaceViews or None, got {type(self.views).__name__}")
        if self.local is not None and not isinstance(self.local, LocalViews):
            raise ValueError(f"DatabaseConfig: local must be a LocalViews or None, got {type(self.local).__name__}")

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> "DatabaseConfig":
        d = dict(d)
        d["ring"] = RingSpec(**d.get("ring", {}))
        v = d.get("views")  # absent in databases built before views were stored
        if isinstance(v, dict):
            d["views"] = PlaceViews(**{**v, "circular": CircularSpec(**v.get("circular", {}))})
        if isinstance(d.get("local"), dict):  # absent before local views
            d["local"] = LocalViews(**d["local"])
        return cls(**d)


# ---------------------------------------------------------------------------- grid
def _inside(poly: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon test, (M,) bool."""
    x, y = pts[:, 0][:, None], pts[:, 1][:, None]
    x0, y0 = poly[:, 0][None, :], poly[:, 1][None, :]
    x1, y1 = np.roll(poly[:, 0], -1)[None, :], np.roll(poly[:, 1], -1)[None, :]
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return (np.sum(crosses & (x < xc), axis=1) % 2) == 1


def _edge_distance(poly: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Distance of every point to the polygon's boundary, (M,)."""
    a = poly[None, :, :]
    b = np.roll(poly, -1, axis=0)[None, :, :]
    p = pts[:, None, :]
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-12), 0, 1)
    return np.min(np.linalg.norm(p - (a + t[..., None] * ab), axis=-1), axis=1)


def _free(region: Room, pts: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """(inside and clear of walls by ``margin``, clearance) for points of one region."""
    poly = np.asarray(region.polygon, np.float64)
    ok = _inside(poly, pts)
    clear = _edge_distance(poly, pts)
    for inner in region.internal:
        inner = np.asarray(inner, np.float64)
        ok &= ~_inside(inner, pts)
        clear = np.minimum(clear, _edge_distance(inner, pts))
    return ok & (clear >= margin), np.where(ok, clear, -1.0)


def grid_points(regions: Sequence[Room], spacing: float, margin: float) -> tuple[np.ndarray, list[str]]:
    """(P, 2) grid points and their room ids; see the module notes.

    The grid is anchored at multiples of ``spacing`` in world coordinates, so that a point
    belongs to the same grid whatever rooms are listed.
    """
    pts_out: list[np.ndarray] = []
    ids: list[str] = []
    for reg in regions:
        poly = np.asarray(reg.polygon, np.float64)
        lo, hi = poly.min(axis=0), poly.max(axis=0)
        xs = np.arange(math.floor(lo[0] / spacing), math.ceil(hi[0] / spacing) + 1) * spacing
        ys = np.arange(math.floor(lo[1] / spacing), math.ceil(hi[1] / spacing) + 1) * spacing
        g = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
        ok, _ = _free(reg, g, margin)
        sel = g[ok]
        if len(sel) == 0:
            # the most interior point of a fine grid (a closet narrower than 2 * margin)
            step = max(min(spacing, float(np.min(hi - lo))) / 10, 0.02)
            fx = np.arange(lo[0], hi[0] + step, step)
            fy = np.arange(lo[1], hi[1] + step, step)
            fine = np.stack(np.meshgrid(fx, fy), axis=-1).reshape(-1, 2)
            _, clear = _free(reg, fine, 0.0)
            if clear.max() > 0:
                sel = fine[[int(np.argmax(clear))]]
        pts_out.append(sel)
        ids += [reg.room_id] * len(sel)
    pts = np.concatenate(pts_out) if pts_out else np.zeros((0, 2))
    return pts, ids


def render_structure(render, normals: np.ndarray) -> np.ndarray:
    """Structure-boundary image (:func:`~meshloc.indoor.rings.structure_image`) of a render."""
    fid = render.face_id
    nrm = np.where((fid >= 0)[..., None], normals[np.maximum(fid, 0)], 0.0)
    return structure_image(render.label, render.depth, nrm, render.mask)


def downsample_render(render, factor: int):
    """A render ``factor`` times smaller: RGB area-averaged, depth / labels / ids sampled (one
    render at XFeat's width gives the ring's working render too)."""
    import cv2
    from renderers.base import RenderResult

    if factor == 1:
        return render
    H, W = render.depth.shape
    o = factor // 2
    rgb = cv2.resize(render.rgb, (W // factor, H // factor), interpolation=cv2.INTER_AREA)
    pick = (slice(o, None, factor), slice(o, None, factor))
    return RenderResult(rgb, render.depth[pick], render.mask[pick], render.face_id[pick],
                        None if render.label is None else render.label[pick])


def panorama_ring(spec: RingSpec, render, normals: np.ndarray,
                  xfeat: tuple[np.ndarray, np.ndarray] | None = None) -> Ring:
    """The (full) ring of a database render; ``xfeat``: its XFeat channels (:func:`~.dense.panorama_channels`)."""
    feats, avail = pixel_features(spec, render.rgb, render.label, render_structure(render, normals), xfeat=xfeat)
    return pool_ring(spec, feats, channel_validity(spec, None, None if xfeat is None else xfeat[1]), avail)


# ---------------------------------------------------------------------------- database
@dataclass(eq=False)
class PanoDatabase:
    """Grid panoramas and their rings; :attr:`index` is built lazily from the normalised rings."""

    config: DatabaseConfig
    positions: np.ndarray  # (P, 3) camera centres, world metres
    room_ids: list[str]
    rings: np.ndarray  # (P, columns, D) raw ring values
    manifest: dict = field(default_factory=dict)
    panoramas: list | None = None  # RenderResults when kept (build only)
    pca: DensePCA | None = None  # XFeat principal axes (when the ring spec uses XFeat channels)
    view_descriptors: np.ndarray | None = None  # (P, yaws, dim) with config.views
    local_descriptors: np.ndarray | None = None  # (P * yaws, K, D) float16 with config.local

    def __post_init__(self) -> None:
        if (self.config.views is None) != (self.view_descriptors is None):
            raise ValueError("PanoDatabase: view_descriptors must be given exactly when config.views is set")
        if (self.config.local is None) != (self.local_descriptors is None):
            raise ValueError("PanoDatabase: local_descriptors must be given exactly when config.local is set")

    @cached_property
    def local_bank(self):
        """The local descriptors as one float32 torch tensor (what :func:`.local.mutual_counts` reads)."""
        import torch

        return None if self.local_descriptors is None else torch.from_numpy(self.local_descriptors.astype(np.float32))

    def __len__(self) -> int:
        return len(self.positions)

    @property
    def spec(self) -> RingSpec:
        return self.config.ring

    @cached_property
    def stats(self) -> RingStats:
        return RingStats.fit(self.spec, self.rings)

    @cached_property
    def index(self) -> RingIndex:
        normed = self.stats.apply(self.rings)
        return RingIndex(smooth_circular(normed, self.spec.smooth_columns, axis=1), centered=self.spec.correlation if self.spec.centered else "cosine")

    def pose(self, i: int, yaw_deg: float = 0.0, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> Pose:
        return Pose.from_yaw_pitch(self.positions[i], yaw_deg, pitch_deg, roll_deg)

    @cached_property
    def describer(self) -> DenseDescriber:
        return DenseDescriber(self.spec.xfeat_width)

    @property
    def dense(self) -> tuple[DenseDescriber, DensePCA] | None:
        """What :func:`~.rings.query_ring` needs for the XFeat channels (None without them)."""
        return (self.describer, self.pca) if self.spec.uses_xfeat and self.pca is not None else None

    @cached_property
    def camera(self) -> Camera:
        return Camera.equirectangular(self.spec.width, self.spec.height)

    # ------------------------------------------------------------------ disk
    def save(self, out: str | Path) -> Path:
        """Write the folder; the manifest goes last so that a partial folder is never loaded."""
        import pandas as pd

        from meshloc.util.files import atomic_path, save_npy_atomic

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / MANIFEST).unlink(missing_ok=True)
        views = pd.DataFrame({
            "id": np.arange(len(self)), "x": self.positions[:, 0], "y": self.positions[:, 1],
            "z": self.positions[:, 2], "yaw": 0.0, "pitch": 0.0, "room_id": self.room_ids})
        with atomic_path(out / VIEWS) as tmp:
            views.to_parquet(tmp, index=False)
        save_npy_atomic(out / RINGS, self.rings.astype(np.float32))
        if self.pca is not None:
            with atomic_path(out / DENSE_PCA) as tmp:
                with open(tmp, "wb") as fh:
                    np.savez(fh, **self.pca.to_arrays())
        if self.view_descriptors is not None:
            save_npy_atomic(out / VIEW_DESCRIPTORS, self.view_descriptors.astype(np.float32))
        if self.local_descriptors is not None:
            save_npy_atomic(out / LOCAL_DESCRIPTORS, self.local_descriptors.astype(np.float16))
        if self.panoramas is not None:
            import cv2

            (out / PANORAMAS).mkdir(exist_ok=True)
            for i, r in enumerate(self.panoramas):
                cv2.imwrite(str(out / PANORAMAS / f"{i:07d}.jpg"), cv2.cvtColor(r.rgb, cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, 95])
                if r.label is not None:
                    cv2.imwrite(str(out / PANORAMAS / f"{i:07d}_label.png"), (r.label + 1).astype(np.uint8))
        write_manifest(out, FORMAT, FORMAT_VERSION, {"n_views": len(self), "ring_shape": list(self.rings.shape),
                                                     "config": self.config.to_json(), **self.manifest})
        return out

    @classmethod
    def load(cls, root: str | Path) -> "PanoDatabase":
        import pandas as pd

        root = Path(root)
        path = root / MANIFEST
        man = read_manifest(root, FORMAT, FORMAT_VERSION, "indoor database",
                            "not a complete indoor database (build it with `meshloc indoor build`)")
        try:
            config = DatabaseConfig.from_json(man["config"])
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(path, f"bad config ({type(e).__name__}: {e})") from None
        views = pd.read_parquet(root / VIEWS)
        rings = np.load(root / RINGS)
        if rings.shape[0] != len(views) or list(rings.shape) != man.get("ring_shape"):
            raise InputError(root / RINGS, f"shape {rings.shape} disagrees with {VIEWS} ({len(views)} rows) "
                                           f"and the manifest ({man.get('ring_shape')})")
        pos = views[["x", "y", "z"]].to_numpy(np.float64)
        pca = None
        if config.ring.uses_xfeat:
            if not (root / DENSE_PCA).is_file():
                raise InputError(root / DENSE_PCA, "missing: the ring spec uses XFeat channels")
            with np.load(root / DENSE_PCA) as z:
                pca = DensePCA.from_arrays(z)
        vd = ld = None
        if config.views is not None:
            vd = _stored_array(root / VIEW_DESCRIPTORS, "place views", (len(views), config.views.yaws),
                               f"{len(views)} views x {config.views.yaws} yaws")
        if config.local is not None:
            ld = _stored_array(root / LOCAL_DESCRIPTORS, "local views",
                               (len(views) * config.local.yaws, config.local.max_keypoints),
                               f"{len(views)} views x {config.local.yaws} yaws x {config.local.max_keypoints} keypoints")
        extra = {k: v for k, v in man.items() if k not in ("format", "format_version", "status", "n_views",
                                                             "ring_shape", "config")}
        return cls(config, pos, [str(r) for r in views["room_id"]], rings, extra, pca=pca, view_descriptors=vd,
                   local_descriptors=ld)


def _stored_array(path: Path, what: str, leading: tuple[int, int], expected: str) -> np.ndarray:
    """A (a, b, dim) array the database config says is there, or a one-line error naming the file."""
    if not path.is_file():
        raise InputError(path, f"missing: the database config has {what}")
    a = np.load(path)
    if a.ndim != 3 or a.shape[:2] != leading:
        raise InputError(path, f"shape {a.shape} disagrees with {expected}")
    return a


def camera_height_from_poses(poses: Sequence[Pose]) -> float:
    """Median camera-centre height of posed panoramas (the floor is z = 0)."""
    if not poses:
        raise ValueError("no poses to take the camera height from")
    return float(np.median([p.center[2] for p in poses]))


def build_database(scene: MeshScene, regions: Sequence[Room], config: DatabaseConfig,
                   renderer=None, progress: Callable[[int, int], None] | None = None) -> PanoDatabase:
    """Render the grid panoramas of ``scene`` and compute their rings.

    ``renderer``: a renderer of ``scene`` to reuse (one is made from ``config.backend``
    otherwise). ``config.height`` must be set (see :func:`camera_height_from_poses`).
    """
    if config.height is None:
        raise ValueError("DatabaseConfig.height is needed to build a database (camera height above the floor)")
    if renderer is None:
        import renderers

        renderer = renderers.create(config.backend, scene)
    t0 = time.perf_counter()
    xy, ids = grid_points(regions, config.spacing, config.margin)
    if len(xy) == 0:
        raise ValueError("no grid point fits inside the rooms (check the polygons, spacing and margin)")
    pos = np.column_stack([xy, np.full(len(xy), config.height)])
    normals = scene.normals
    spec = config.ring
    t_render = t_dense = 0.0
    pca, describer, cells_of = None, None, {}
    factor = spec.xfeat_width // spec.width if spec.uses_xfeat else 1
    if factor * spec.width != (spec.xfeat_width if spec.uses_xfeat else spec.width):
        raise ValueError(f"xfeat_width ({spec.xfeat_width}) must be a multiple of the ring width ({spec.width})")
    render_cam = Camera.equirectangular(spec.width * factor, spec.height * factor)

    def render_at(i: int):
        nonlocal t_render
        t1 = time.perf_counter()
        r = renderer.render(render_cam, Pose.from_yaw_pitch(pos[i], 0.0))
        t_render += time.perf_counter() - t1
        return r

    def describe(r) -> np.ndarray:
        nonlocal t_dense
        t1 = time.perf_counter()
        out = describer.panorama(r.rgb)
        t_dense += time.perf_counter() - t1
        return out

    if spec.uses_xfeat:
        describer = DenseDescriber(spec.xfeat_width)
        # the principal axes come from a spaced subset, so the build stays one pass over the rest
        fit_ids = np.unique(np.linspace(0, len(pos) - 1, min(PCA_PANORAMAS, len(pos))).round().astype(int))
        cells_of = {int(i): describe(render_at(int(i))) for i in fit_ids}
        sample = np.concatenate([c[np.isfinite(c[..., 0])] for c in cells_of.values()])
        pca = DensePCA.fit(sample, spec.xfeat_dim)
    rings, kept, view_desc = [], [], []
    t_views = 0.0
    for i in range(len(pos)):
        big = render_at(i)
        r = downsample_render(big, factor)
        xfeat = None
        if pca is not None:
            cells = cells_of.pop(i) if i in cells_of else describe(big)
            xfeat = panorama_channels(cells, pca, spec.width)
        rings.append(panorama_ring(spec, r, normals, xfeat).values)
        if config.keep_panoramas:
            kept.append(r)
        if config.views is not None:
            t1 = time.perf_counter()
            view_desc.append(place_view_descriptors(renderer, pos[i], config.views))
            t_views += time.perf_counter() - t1
        if progress is not None:
            progress(i + 1, len(pos))
    local, t_local = None, {}
    if config.local is not None:
        local, t_local = build_local_views(renderer, pos, config.local)
    man = {"timings_s": {"total": time.perf_counter() - t0, "render": t_render, "dense": t_dense,
                         "views": t_views, **{f"local_{k}": v for k, v in t_local.items()}},
           "rooms": sorted(set(ids)), "n_rooms_with_views": len(set(ids))}
    return PanoDatabase(config, pos, ids, np.stack(rings).astype(np.float32), man,
                        kept if config.keep_panoramas else None, pca,
                        np.stack(view_desc).astype(np.float32) if config.views is not None else None, local)


def place_view_descriptors(renderer, position: np.ndarray, views: PlaceViews) -> np.ndarray:
    """(yaws, dim) circular descriptors of the views at one place (yaw k * 360 / yaws, level)."""
    cam = views.camera
    return np.stack([circular_descriptor(renderer.render(cam, Pose.from_yaw_pitch(position, k * 360.0 / views.yaws)).rgb,
                                         cam, views.circular) for k in range(views.yaws)])

"""Helpers shared by the rendering backends.

- OpenGL matrices that reproduce COLMAP pixel centres exactly (:func:`gl_projection`,
  :func:`gl_view`) and near/far planes fitted to the scene bounds (:func:`clip_planes`).
- :class:`FaceTable`: float64 per-face planes (and labels), built once per scene, used to
  turn a face id + ray into an exact depth and to shade.
- :class:`RasterRenderer`: the part of a rasterising backend that is not GL: distorted
  cameras (render the covering pinhole, then resample) and EQUIRECTANGULAR (render six
  cube faces, then resample). Resampled pixels get their face and depth from their own
  exact ray, tested against the faces seen around the sample (:func:`resolve_resampled`).
  Subclasses only rasterise undistorted pinhole views.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from functools import cached_property
from typing import Callable, TypeVar

import numpy as np

from renderers.camera import CameraModel, Rigid
from renderers.mesh import Mesh
from renderers.base import Renderer, RenderResult
from renderers.cache import LRUCache

# Geometry closer to the camera than this is clipped by the GL backends.
DEFAULT_NEAR_MIN_M = 0.02
# "lit" mode: shade = AMBIENT + (1 - AMBIENT) * |cos(normal, ray)| (two-sided headlight).
AMBIENT = 0.25
MAX_FACES_RGB_ID = 2**24 - 1  # ids colour-encoded as id + 1 in 24 bits
V = TypeVar("V")

# OpenCV camera axes (x right, y down, z forward) -> OpenGL eye axes (x right, y up, z back).
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])

# Equirect camera -> cube-face camera rotations (rows: face axes in the equirect camera frame):
# front (+z), right (+x), back (-z), left (-x), up (-y), down (+y). Each is right-handed.
CUBE_ROTATIONS = np.array([
    [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
    [[0, 0, -1], [0, 1, 0], [1, 0, 0]],
    [[-1, 0, 0], [0, 1, 0], [0, 0, -1]],
    [[0, 0, 1], [0, 1, 0], [-1, 0, 0]],
    [[1, 0, 0], [0, 0, 1], [0, -1, 0]],
    [[1, 0, 0], [0, 0, -1], [0, 1, 0]],
], dtype=np.float64)


# ---------------------------------------------------------------------------- matrices
def gl_projection(camera: CameraModel, near: float, far: float) -> np.ndarray:
    """4x4 OpenGL projection for an undistorted pinhole camera, COLMAP pixel convention.

    Window x = u and window y = H - v, so pixel (row i, col j) is rasterised at
    (u, v) = (j + 0.5, i + 0.5) once the read-back rows are flipped top-first.
    """
    W, H = camera.width, camera.height
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    P = np.zeros((4, 4))
    P[0, 0] = 2 * fx / W
    P[0, 2] = 1 - 2 * cx / W
    P[1, 1] = 2 * fy / H
    P[1, 2] = 2 * cy / H - 1
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2 * far * near / (far - near)
    P[3, 2] = -1
    return P


def gl_view(pose: Rigid) -> np.ndarray:
    """4x4 world -> OpenGL eye transform for a world->camera (OpenCV axes) pose."""
    return CV_TO_GL @ pose.matrix


def clip_planes(camera: CameraModel, pose: Rigid, bounds: np.ndarray,
                near_min: float = DEFAULT_NEAR_MIN_M) -> tuple[float, float] | None:
    """Tight (near, far) z-planes enclosing the scene box in front of a pinhole camera.

    Tight planes keep a 24-bit depth buffer precise. ``None`` when the whole box is behind
    the camera. The near bound is the larger of two lower bounds on the z-depth of any
    *visible* box point: the smallest corner z (z is linear over the box) and the distance
    to the box times the cosine of the widest ray of the image.
    """
    lo, hi = np.asarray(bounds, dtype=np.float64)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    zc = pose.transform(corners)[:, 2]
    zmax = float(zc.max())
    if zmax <= 0:
        return None
    far = zmax * 1.01 + 0.01
    C = pose.center
    dist = float(np.linalg.norm(np.maximum(lo - C, 0) + np.maximum(C - hi, 0)))
    xs = (np.array([0.0, camera.width]) - camera.cx) / camera.fx
    ys = (np.array([0.0, camera.height]) - camera.cy) / camera.fy
    r2 = float(np.max(xs**2)) + float(np.max(ys**2))
    near_lb = max(float(zc.min()), dist / math.sqrt(1 + r2))
    near = max(0.99 * near_lb, near_min)
    if near >= far:  # box thinner than near_min in front of the camera
        near = far * 0.5
    return near, far


# ---------------------------------------------------------------------------- scene tables
class FaceTable:
    """Per-face float64 tables of a scene, built lazily once per renderer."""

    def __init__(self, scene: Mesh) -> None:
        self.scene = scene

    @cached_property
    def vertices(self) -> np.ndarray:
        return self.scene.merged[0].astype(np.float64)

    @cached_property
    def faces(self) -> np.ndarray:
        return self.scene.merged[1]

    @cached_property
    def _planes(self) -> tuple[np.ndarray, np.ndarray]:
        n = self.scene.normals
        return n, np.einsum("ij,ij->i", n, self.vertices[self.faces[:, 0]])

    @property
    def normals(self) -> np.ndarray:
        """(F, 3) unit face normals (zero for degenerate faces)."""
        return self._planes[0]

    @property
    def offsets(self) -> np.ndarray:
        """(F,) plane offsets: n . X = offset for X on face f."""
        return self._planes[1]

    @cached_property
    def labels(self) -> np.ndarray | None:
        return self.scene.face_labels if self.scene.has_labels else None

    def ray_distance(self, face_id: np.ndarray, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Ray parameter t of ``origin + t * dirs`` on the plane of each face (NaN if parallel)."""
        n = self.normals[face_id]
        denom = np.einsum("ij,ij->i", n, dirs)
        ok = denom * denom > 1e-18 * np.einsum("ij,ij->i", dirs, dirs)
        t = (self.offsets[face_id] - n @ origin) / np.where(ok, denom, 1.0)
        return np.where(ok, t, np.nan)


def refine_depth(table: FaceTable, face_id: np.ndarray, approx: np.ndarray, origin: np.ndarray,
                 dirs_world: np.ndarray, rel_tol: float = 0.05, abs_tol: float = 0.05) -> np.ndarray:
    """Replace an approximate depth by the exact ray/face-plane intersection.

    A rasterised pixel is covered by its face exactly when the pixel-centre ray meets that
    face, so intersecting the ray with the face's plane in float64 gives the exact hit. It is
    used only where it agrees with ``approx`` (depth buffer, nearest-sampled face) within a
    tolerance, which guards against a neighbouring face picked by nearest sampling.
    ``dirs_world`` must be scaled so that t is the wanted depth (z = 1 rays: z-depth; unit
    rays: ray distance). Arrays are (H, W[, 3]); returns float64 (0 where missed).
    """
    out = np.where(face_id >= 0, approx, 0).astype(np.float64)
    m = face_id >= 0
    if not m.any():
        return out
    t = table.ray_distance(face_id[m], np.asarray(origin, dtype=np.float64), dirs_world[m])
    a = out[m]
    good = np.isfinite(t) & (t > 0) & (np.abs(t - a) <= abs_tol + rel_tol * a)
    out[m] = np.where(good, t, a)
    return out


def ray_triangle_t(table: FaceTable, face_id: np.ndarray, origin: np.ndarray, dirs: np.ndarray,
                   eps: float = 1e-9) -> np.ndarray:
    """Ray parameter where ``origin + t dirs`` crosses face ``face_id`` (Moller-Trumbore, float64), inf if not."""
    f = table.faces[face_id]
    v0 = table.vertices[f[:, 0]]
    e1 = table.vertices[f[:, 1]] - v0
    e2 = table.vertices[f[:, 2]] - v0
    p = np.cross(dirs, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-15
    inv = 1.0 / np.where(ok, det, 1.0)
    s = origin - v0
    b1 = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    b2 = np.einsum("ij,ij->i", dirs, q) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    hit = ok & (b1 >= -eps) & (b2 >= -eps) & (b1 + b2 <= 1 + eps) & (t > 0)
    return np.where(hit, t, np.inf)


def neighbour_ids(ids: np.ndarray, layer: np.ndarray | int, u: np.ndarray, v: np.ndarray,
                  radius: int = 1) -> np.ndarray:
    """Face ids (N, (2 radius)^2) of the source pixels around COLMAP positions (u, v) in ``ids[layer]``.

    ``ids`` is an (L, H, W) stack of id images (cube faces) or one (H, W) image; samples
    outside it are clamped to the border.
    """
    stack = ids if ids.ndim == 3 else ids[None]
    L, H, W = stack.shape
    j0 = np.floor(u - 0.5).astype(np.int64)
    i0 = np.floor(v - 0.5).astype(np.int64)
    base = np.asarray(layer, dtype=np.int64) * H * W
    flat = stack.reshape(-1)
    out = []
    for di in range(1 - radius, radius + 1):
        for dj in range(1 - radius, radius + 1):
            i = np.clip(i0 + di, 0, H - 1)
            j = np.clip(j0 + dj, 0, W - 1)
            out.append(flat[base + i * W + j])
    return np.stack(out, axis=-1)


def _closest_candidate(table: FaceTable, candidates: np.ndarray, origin: np.ndarray,
                       dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    N = len(candidates)
    t = np.full(candidates.shape, np.inf)
    rows = np.nonzero(candidates >= 0)
    if len(rows[0]):
        t[rows] = ray_triangle_t(table, candidates[rows], origin, dirs[rows[0]])
    best = np.argmin(t, axis=1)
    return candidates[np.arange(N), best], t[np.arange(N), best]


def resolve_resampled(table: FaceTable, ids: np.ndarray, layer: np.ndarray | int, u: np.ndarray, v: np.ndarray,
                      nearest: np.ndarray, approx: np.ndarray, origin: np.ndarray,
                      dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact face and depth for pixels resampled at (u, v) from the id image(s) ``ids``.

    Nearest sampling alone gets the face wrong within half a source pixel of every edge.
    Instead the exact ray of each pixel is intersected (float64) with the faces seen by the
    2x2 source pixels around its sample position, then 4x4 for the rays that crossed none,
    and the closest face it really crosses wins. Where it crosses none (sub-pixel triangles,
    silhouettes) the ``nearest`` face and its ``approx`` depth, refined on that face's plane,
    are kept. Returns (face_id (N,) int32, depth (N,) float64: t along ``dirs``, 0 = miss).
    """
    origin = np.asarray(origin, dtype=np.float64)
    fid, t = _closest_candidate(table, neighbour_ids(ids, layer, u, v, 1), origin, dirs)
    miss = ~np.isfinite(t) & (nearest >= 0)
    if miss.any():
        lay = layer[miss] if np.ndim(layer) else layer
        fid[miss], t[miss] = _closest_candidate(table, neighbour_ids(ids, lay, u[miss], v[miss], 2), origin, dirs[miss])
    found = np.isfinite(t)
    fid = np.where(found, fid, nearest).astype(np.int32)
    depth = np.where(found, t, refine_depth(table, nearest, approx, origin, dirs))
    return fid, np.where(fid >= 0, depth, 0.0)


def headlight(rgb: np.ndarray, face_id: np.ndarray, dirs_world: np.ndarray, table: FaceTable) -> np.ndarray:
    """Two-sided headlight Lambert shading on per-face normals (same for every backend)."""
    out = rgb.copy()
    m = face_id >= 0
    d = dirs_world[m]
    cos = np.abs(np.einsum("ij,ij->i", table.normals[face_id[m]], d)) / np.maximum(np.linalg.norm(d, axis=1), 1e-12)
    shade = AMBIENT + (1 - AMBIENT) * cos
    out[m] = np.clip(np.rint(rgb[m].astype(np.float32) * shade[:, None].astype(np.float32)), 0, 255).astype(np.uint8)
    return out


def finish(table: FaceTable, lighting: str, rgb: np.ndarray, depth: np.ndarray, face_id: np.ndarray,
           dirs_world: Callable[[], np.ndarray]) -> RenderResult:
    """Assemble a RenderResult: zero the misses, add labels and optional lighting.

    ``dirs_world`` is called only when lighting needs the rays.
    """
    face_id = np.ascontiguousarray(face_id, dtype=np.int32)
    mask = face_id >= 0
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    rgb[~mask] = 0
    if lighting == "lit":
        rgb = headlight(rgb, face_id, dirs_world(), table)
    depth = np.where(mask, depth, 0).astype(np.float32)
    label = None
    if table.labels is not None:
        label = np.where(mask, table.labels[np.where(mask, face_id, 0)], -1).astype(np.int32)
    return RenderResult(rgb=rgb, depth=depth, mask=mask, face_id=face_id, label=label)


def empty_result(camera: CameraModel, has_labels: bool) -> RenderResult:
    H, W = camera.height, camera.width
    return RenderResult(
        rgb=np.zeros((H, W, 3), np.uint8), depth=np.zeros((H, W), np.float32),
        mask=np.zeros((H, W), bool), face_id=np.full((H, W), -1, np.int32),
        label=np.full((H, W), -1, np.int32) if has_labels else None,
    )


def world_dirs(rays_cam: np.ndarray, pose: Rigid) -> np.ndarray:
    """Camera-frame rays (..., 3) -> world directions R^T d (same length)."""
    return rays_cam @ pose.R


# ---------------------------------------------------------------------------- lookups
@dataclass(frozen=True)
class EquirectLookup:
    """Where every equirectangular pixel lies on the six cube faces."""

    face_size: int
    face: np.ndarray  # (H, W) int64 cube face 0..5
    u: np.ndarray  # (H, W) float64 COLMAP pixel coordinates on that face
    v: np.ndarray
    index: np.ndarray  # (H, W) int64 nearest pixel, flat index into a (6, S, S) stack
    rays: np.ndarray  # (H, W, 3) unit rays, equirect camera frame
    cos: np.ndarray  # (H, W) z of the ray in its face's frame (z-depth -> ray distance)


def equirect_lookup(camera: CameraModel, face_size: int) -> EquirectLookup:
    rays = camera.rays()
    rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    in_faces = np.einsum("kij,hwj->hwki", CUBE_ROTATIONS, rays)  # (H, W, 6, 3)
    face = np.argmax(in_faces[..., 2], axis=-1)
    d = np.take_along_axis(in_faces, face[..., None, None], axis=2)[:, :, 0]
    S = face_size
    u = S / 2 * d[..., 0] / d[..., 2] + S / 2
    v = S / 2 * d[..., 1] / d[..., 2] + S / 2
    j = np.clip(np.floor(u), 0, S - 1).astype(np.int64)
    i = np.clip(np.floor(v), 0, S - 1).astype(np.int64)
    return EquirectLookup(S, face, u, v, (face * S + i) * S + j, rays, d[..., 2])


@dataclass(frozen=True)
class DistortionLookup:
    """Where each pixel of a distorted camera lies in a covering undistorted pinhole view."""

    pinhole: CameraModel  # undistorted camera that covers the distorted image
    u: np.ndarray  # (H, W) float64 COLMAP pixel coordinates in ``pinhole``
    v: np.ndarray
    valid: np.ndarray  # (H, W) bool: inside ``pinhole`` and the undistortion converged
    rays: np.ndarray  # (H, W, 3) exact camera rays of the distorted pixels, z = 1


def distortion_lookup(camera: CameraModel, max_scale: float = 3.0) -> DistortionLookup:
    """Undistort every pixel centre and fit the pinhole (same focal) that contains them all.

    The covering view is capped at ``max_scale`` times the image size (strong barrel
    distortion sends corner pixels far out); pixels beyond it are left empty.
    """
    W, H = camera.width, camera.height
    uv = camera.pixel_grid().reshape(-1, 2)
    rays = camera.unproject(uv)
    xyd = np.stack([(uv[:, 0] - camera.cx) / camera.fx, (uv[:, 1] - camera.cy) / camera.fy], axis=1)
    converged = np.all(np.abs(camera.distort(rays[:, :2]) - xyd) < 1e-7, axis=1)
    if not converged.any():
        raise ValueError(f"cannot undistort any pixel of camera {camera.to_colmap()}")
    up = camera.fx * rays[:, 0] + camera.cx
    vp = camera.fy * rays[:, 1] + camera.cy
    pad = (max_scale - 1) / 2
    lo_u = max(math.floor(up[converged].min()) - 1, math.floor(-pad * W))
    hi_u = min(math.ceil(up[converged].max()) + 1, math.ceil(W + pad * W))
    lo_v = max(math.floor(vp[converged].min()) - 1, math.floor(-pad * H))
    hi_v = min(math.ceil(vp[converged].max()) + 1, math.ceil(H + pad * H))
    pin = CameraModel("PINHOLE", hi_u - lo_u, hi_v - lo_v, (camera.fx, camera.fy, camera.cx - lo_u, camera.cy - lo_v))
    u, v = up - lo_u, vp - lo_v
    valid = converged & (u >= 0) & (u < pin.width) & (v >= 0) & (v < pin.height)
    return DistortionLookup(pin, u.reshape(H, W), v.reshape(H, W), valid.reshape(H, W), rays.reshape(H, W, 3))


# ---------------------------------------------------------------------------- raster base
@dataclass(eq=False)
class Raster:
    """What a GL backend hands back for one undistorted pinhole view."""

    rgb: np.ndarray  # (H, W, 3) uint8 albedo
    depth: np.ndarray  # (H, W) float32 z-depth, 0 where missed
    face_id: np.ndarray  # (H, W) int32 global face id, -1 where missed


class RasterRenderer(Renderer):
    """Distortion and equirectangular handling on top of a pinhole rasteriser.

    ``exact_depth``: replace the depth read from the GPU by the float64 ray/face-plane
    intersection (see :func:`refine_depth`); equirectangular and distorted views always do
    this because their pixels are resampled from another view.
    ``cube_scale``: cube-face size as a multiple of W/4 (1 = one face pixel per panorama
    pixel at the equator).
    """

    exact_depth: bool = False

    def __init__(self, scene: Mesh, lighting: str = "albedo", near_min: float = DEFAULT_NEAR_MIN_M,
                 cube_scale: float = 1.0) -> None:
        super().__init__(scene, lighting)
        self.table = FaceTable(scene)
        self.near_min = float(near_min)
        self.cube_scale = float(cube_scale)
        self._lookups = LRUCache(8)

    @abc.abstractmethod
    def _raster(self, camera: CameraModel, pose: Rigid, near: float, far: float) -> Raster:
        """Rasterise an undistorted PINHOLE view."""

    def _cached(self, key: tuple, make: Callable[[], V]) -> V:
        return self._lookups.get_or_make(key, make)

    def _render(self, camera: CameraModel, pose: Rigid) -> RenderResult:
        if camera.is_panorama:
            return self._render_equirect(camera, pose)
        if camera.has_distortion:
            return self._render_distorted(camera, pose)
        return self._render_pinhole(camera.pinhole_equivalent(), pose)

    def _raster_or_empty(self, camera: CameraModel, pose: Rigid) -> Raster:
        planes = clip_planes(camera, pose, self.scene.bounds, self.near_min)
        if planes is None:
            H, W = camera.height, camera.width
            return Raster(np.zeros((H, W, 3), np.uint8), np.zeros((H, W), np.float32), np.full((H, W), -1, np.int32))
        return self._raster(camera, pose, *planes)

    def _render_pinhole(self, camera: CameraModel, pose: Rigid) -> RenderResult:
        r = self._raster_or_empty(camera, pose)
        rays = lambda: world_dirs(self._cached(("rays", camera), camera.rays), pose)  # noqa: E731
        depth = r.depth
        if self.exact_depth:
            depth = refine_depth(self.table, r.face_id, r.depth, pose.center, rays())
        return finish(self.table, self.lighting, r.rgb, depth, r.face_id, rays)

    def _render_distorted(self, camera: CameraModel, pose: Rigid) -> RenderResult:
        import cv2

        lk = self._cached(("dist", camera), lambda: distortion_lookup(camera))
        pin = lk.pinhole
        r = self._raster_or_empty(pin, pose)
        j = np.clip(np.floor(lk.u), 0, pin.width - 1).astype(np.int64)
        i = np.clip(np.floor(lk.v), 0, pin.height - 1).astype(np.int64)
        m = lk.valid.reshape(-1)
        dirs = world_dirs(lk.rays, pose)
        fid = np.full(m.size, -1, np.int32)
        depth = np.zeros(m.size)
        fid[m], depth[m] = resolve_resampled(self.table, r.face_id, 0, lk.u.reshape(-1)[m], lk.v.reshape(-1)[m],
                                             r.face_id[i, j].reshape(-1)[m], r.depth[i, j].reshape(-1)[m],
                                             pose.center, dirs.reshape(-1, 3)[m])
        rgb = cv2.remap(r.rgb, (lk.u - 0.5).astype(np.float32), (lk.v - 0.5).astype(np.float32),
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        H, W = camera.height, camera.width
        return finish(self.table, self.lighting, rgb, depth.reshape(H, W), fid.reshape(H, W), lambda: dirs)

    def _render_equirect(self, camera: CameraModel, pose: Rigid) -> RenderResult:
        S = max(8, math.ceil(camera.width / 4 * self.cube_scale))
        lk = self._cached(("equi", camera, S), lambda: equirect_lookup(camera, S))
        face_cam = CameraModel("PINHOLE", S, S, (S / 2, S / 2, S / 2, S / 2))
        rgb6 = np.zeros((6, S, S, 3), np.uint8)
        z6 = np.zeros((6, S, S), np.float32)
        id6 = np.full((6, S, S), -1, np.int32)
        for k, Rk in enumerate(CUBE_ROTATIONS):
            r = self._raster_or_empty(face_cam, Rigid(Rk @ pose.R, Rk @ pose.t))
            rgb6[k], z6[k], id6[k] = r.rgb, r.depth, r.face_id
        H, W = camera.height, camera.width
        dirs = world_dirs(lk.rays, pose)
        nearest = id6.reshape(-1)[lk.index.reshape(-1)]
        dist = (z6.reshape(-1)[lk.index] / lk.cos).reshape(-1)  # face z-depth -> distance along this ray
        fid, depth = resolve_resampled(self.table, id6, lk.face.reshape(-1), lk.u.reshape(-1), lk.v.reshape(-1),
                                       nearest, dist, pose.center, dirs.reshape(-1, 3))
        rgb = rgb6.reshape(-1, 3)[lk.index]
        return finish(self.table, self.lighting, rgb, depth.reshape(H, W), fid.reshape(H, W), lambda: dirs)

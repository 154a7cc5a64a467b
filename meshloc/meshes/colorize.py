"""Colour a mesh from posed images: a texture atlas or vertex colours, with a visibility test.

>>> scene2, stats = colorize(scene, [SourceImage(name, camera, pose, rgb_or_path), ...],
...                          mode="texture", texel_size_m=0.02, exclude={"pano_3.jpg"})
>>> stats.coverage                          # fraction of the surface area seen by some image

Surface samples are texel centres (``mode="texture"``: a new per-part UV atlas, see
:func:`build_atlas`) or vertices (``mode="vertex"``, optionally after subdividing to
``max_edge_m``). For every source image each sample is

1. projected with the image's camera (in the image, in front, facing it with
   ``|cos(normal, view ray)| >= min_view_cos``);
2. tested for occlusion by casting the ray from the camera centre towards it (Embree, BVH
   built once): it is seen when nothing is hit more than ``occlusion_tol_m`` before it;
3. for panoramas, skipped within ``pano_nadir_deg`` of straight down (the tripod);
4. weighted by its projected resolution ``w = |cos| * f / distance`` (image pixels per metre
   of surface), and its colour read bilinearly from the mip level whose pixel matches the
   sample spacing (so coarse texels average the image instead of aliasing it).

``blend="best"`` keeps the colour of the highest-weight image, ``"weighted"`` the
``w``-weighted mean. Samples no image sees keep the mesh's own colour (texture, vertex or
face colour; ``uncovered="grey"`` paints them grey) and count as uncovered in the stats.
Images named in ``exclude`` are never read (leave-one-out and folds: a query must not see
its own pixels).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.errors import InputError
from meshloc.geometry.pose import Pose
from meshloc.geometry.scene import MeshPart, MeshScene
from meshloc.util.images import read_rgb
from renderers.mesh import FALLBACK_GREY, face_normals
from renderers.sampling import bilinear

MODES = ("texture", "vertex")
BLENDS = ("best", "weighted")
UNCOVERED = ("original", "grey")

GREY = (128, 128, 128)
ATLAS_PADDING = 2  # texels of gutter around every chart: bilinear lookups never reach a neighbour
MAX_ATLAS_SIZE = 16384  # texels per side; GL implementations refuse larger textures
PLANAR_COS = math.cos(math.radians(1.0))  # faces this close in normal (and touching) share a chart
CHART_DRIFT_COS = math.cos(math.radians(3.0))  # a chart bending more than this is split into faces
_CHUNK = 1 << 20  # samples per projection / ray-casting batch (bounds temporary arrays)


# ---------------------------------------------------------------------------- records
@dataclass(frozen=True, eq=False)
class SourceImage:
    """One posed image. ``image`` is an (H, W, 3) RGB uint8 array, or a file read when it is used."""

    name: str
    camera: Camera
    pose: Pose
    image: np.ndarray | Path

    def load(self) -> np.ndarray:
        img = self.image
        if not isinstance(img, np.ndarray):
            img = read_rgb(img)
        if img.ndim != 3 or img.shape[2] < 3 or img.dtype != np.uint8:
            raise InputError(None if isinstance(self.image, np.ndarray) else self.image,
                             f"image {self.name!r} must be (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
        h, w = img.shape[:2]
        if (w, h) != self.camera.size:
            raise InputError(None if isinstance(self.image, np.ndarray) else self.image,
                             f"image {self.name!r} is {w}x{h} but its camera is {self.camera.width}x{self.camera.height}")
        return np.ascontiguousarray(img[..., :3])


@dataclass(eq=False)
class ColorizeStats:
    """What :func:`colorize` did. Coverage is by surface area (texels are equal-area)."""

    mode: str
    blend: str
    used: list[str]  # source images read, in order; ``sources`` indexes this list
    excluded: list[str]
    n_samples: int
    n_covered: int
    total_area_m2: float
    covered_area_m2: float
    face_coverage: np.ndarray  # (F,) fraction of each output face's samples seen; NaN: face holds no sample
    samples_per_image: dict[str, int]  # samples whose best source is that image
    sources: list[np.ndarray]  # per output part: best source per texel (H, W) or vertex (V,), -1 = unseen
    texture_sizes: list[tuple[int, int]] = field(default_factory=list)  # (W, H) per part, texture mode
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def coverage(self) -> float:
        return self.covered_area_m2 / self.total_area_m2 if self.total_area_m2 > 0 else 0.0

    @property
    def n_faces_unseen(self) -> int:
        """Faces that hold samples of which none was seen."""
        return int(np.sum(self.face_coverage == 0))

    def summary(self) -> dict:
        return {"mode": self.mode, "blend": self.blend, "images_used": len(self.used),
                "images_excluded": len(self.excluded), "samples": self.n_samples, "samples_covered": self.n_covered,
                "coverage": self.coverage, "total_area_m2": self.total_area_m2,
                "covered_area_m2": self.covered_area_m2, "faces_unseen": self.n_faces_unseen,
                "texture_sizes": [list(s) for s in self.texture_sizes], "seconds": dict(self.seconds)}


@dataclass(eq=False)
class Atlas:
    """A part's texture layout: new per-chart vertices, OpenGL uv, and which face each texel shows."""

    vertex_index: np.ndarray  # (V',) original vertex of each new vertex
    faces: np.ndarray  # (F, 3) faces over the new vertices, same order as the part's
    uv: np.ndarray  # (V', 2) float32, OpenGL convention (v up)
    size: tuple[int, int]  # (W, H) texels
    texel_face: np.ndarray  # (H, W) int32 local face id whose surface the texel centre lies on, -1 = gutter
    texel_bary: np.ndarray  # (M, 3) float64 its barycentric weights, for the M texels with a face (row-major)
    n_charts: int


@dataclass(eq=False)
class _Samples:
    """Surface points to colour, in the scene's local frame."""

    points: np.ndarray  # (N, 3) float64
    normals: np.ndarray  # (N, 3) float64 unit (zero: orientation unknown)
    spacing: np.ndarray  # (N,) metres between neighbouring samples (picks the mip level)
    fallback: np.ndarray  # (N, 3) uint8 the mesh's own colour there


# ---------------------------------------------------------------------------- images
def _pyramid(img: np.ndarray, min_size: int = 8) -> list[np.ndarray]:
    """2x2 box-averaged levels; an exact halving never mixes the left and right borders (panoramas)."""
    import cv2

    levels = [img]
    while min(levels[-1].shape[:2]) >= 2 * min_size and len(levels) < 12:
        h, w = levels[-1].shape[:2]
        levels.append(cv2.resize(levels[-1][: h - h % 2, : w - w % 2], (w // 2, h // 2), interpolation=cv2.INTER_AREA))
    return levels


def focal_px(camera: Camera) -> float:
    """Pixels per radian near the image centre (panoramas: along the equator)."""
    if camera.is_panorama:
        return camera.width / (2 * math.pi)
    return 0.5 * (camera.fx + camera.fy)


# ---------------------------------------------------------------------------- atlas
def _weld(v: np.ndarray) -> np.ndarray:
    """(V,) id per vertex, equal for vertices at the same position (to 1e-7 of the extent)."""
    if len(v) == 0:
        return np.zeros(0, np.int64)
    scale = max(float(np.ptp(v, axis=0).max()), 1e-9)
    _, weld = np.unique(np.round(v / (scale * 1e-7)).astype(np.int64), axis=0, return_inverse=True)
    return weld.reshape(-1)


def pair_faces(vertices: np.ndarray, faces: np.ndarray, candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Greedy matching of ``candidates`` (face ids) into pairs that share an edge, longest edges first.

    Returns (first face, second face, index k of the shared edge in the first face: its
    corners k and k+1). A pair unfolds flat about the shared edge with both triangles
    undistorted, so it fills one rectangle (a grid cell's two halves fill a square).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    cand = np.asarray(candidates, np.int64)
    if len(cand) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    weld = _weld(v)
    wf = weld[f[cand]]  # (C, 3)
    a, b = wf, np.roll(wf, -1, axis=1)  # edge k: corners k -> k+1
    key_lo, key_hi = np.minimum(a, b).reshape(-1), np.maximum(a, b).reshape(-1)
    face = np.repeat(cand, 3)
    k = np.tile(np.arange(3), len(cand))
    order = np.lexsort((key_hi, key_lo))
    key_lo, key_hi, face, k = key_lo[order], key_hi[order], face[order], k[order]
    same = (key_lo[:-1] == key_lo[1:]) & (key_hi[:-1] == key_hi[1:]) & (face[:-1] != face[1:])
    i = np.flatnonzero(same)
    f1, f2, k1 = face[i], face[i + 1], k[i]
    shared = (weld[f[f1]][:, :, None] == weld[f[f2]][:, None, :]).any(axis=2).sum(axis=1)
    ok = shared == 2  # not a duplicated face (its unfolding would fold back onto the first)
    f1, f2, k1 = f1[ok], f2[ok], k1[ok]
    p = v[f]
    length = np.linalg.norm(p[f1, (k1 + 1) % 3] - p[f1, k1], axis=1)
    taken = np.zeros(len(f), bool)
    keep = []
    for j in np.argsort(-length, kind="stable").tolist():  # greedy: a face joins one pair at most
        x, y = f1[j], f2[j]
        if not taken[x] and not taken[y]:
            taken[x] = taken[y] = True
            keep.append(j)
    keep = np.array(keep, np.int64)
    return f1[keep], f2[keep], k1[keep]


def planar_charts(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) chart id per face: touching (shared vertex position) coplanar faces share a chart.

    Vertices are welded by position first, so triangle soups (e.g. ZInD rooms) chart like
    indexed meshes. A chart whose normals drift more than 3 degrees (a finely tessellated
    curved surface) is split back into one chart per face.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    F = len(f)
    if F == 0:
        return np.zeros(0, np.int64)
    n, area = face_normals(v, f)
    weld = _weld(v)
    # (welded vertex, face) incidences sorted by vertex, then by a coarse normal key, so that
    # coplanar faces around a vertex sit next to each other and consecutive pairs suffice
    key = np.round(n * 20).astype(np.int64) @ np.array([41 * 41, 41, 1])  # digits in [-20, 20]: unique
    vert = weld[f].reshape(-1)
    fid = np.repeat(np.arange(F), 3)
    order = np.lexsort((key[fid], vert))
    vert, fid = vert[order], fid[order]
    a, b = fid[:-1], fid[1:]
    same = ((vert[:-1] == vert[1:]) & (a != b) & (np.einsum("ij,ij->i", n[a], n[b]) > PLANAR_COS)
            & (area[a] > 0) & (area[b] > 0))
    a, b = a[same], b[same]
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(F, F))
    _, chart = connected_components(graph, directed=False)
    # drift check against the area-weighted mean normal of each chart
    mean = np.zeros((chart.max() + 1, 3))
    np.add.at(mean, chart, n * area[:, None])
    mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-300)
    bent = np.einsum("ij,ij->i", n, mean[chart]) < CHART_DRIFT_COS
    bent_charts = np.unique(chart[bent & (area > 0)])
    if len(bent_charts):
        split = np.isin(chart, bent_charts)
        chart = chart.copy()
        chart[split] = chart.max() + 1 + np.arange(int(split.sum()))
    _, chart = np.unique(chart, return_inverse=True)
    return chart.reshape(-1).astype(np.int64)


def _chart_frames(v: np.ndarray, f: np.ndarray, chart: np.ndarray, n_charts: int) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal in-plane axes (C, 2, 3) per chart: walls get a horizontal first axis (textures
    read upright), floors and ceilings world x, single faces their longest edge."""
    n, area = face_normals(v, f)
    mean = np.zeros((n_charts, 3))
    np.add.at(mean, chart, n * area[:, None])
    ln = np.linalg.norm(mean, axis=1)
    counts = np.bincount(chart, minlength=n_charts)
    first = np.zeros(n_charts, np.int64)
    first[chart] = np.arange(len(chart))  # a face of each chart (the only one where counts == 1)
    mean = np.where(ln[:, None] > 0, mean / np.where(ln > 0, ln, 1)[:, None], np.array([0.0, 0.0, 1.0]))
    e1 = np.cross(mean, [0.0, 0.0, 1.0])  # horizontal, in the plane
    flat = np.linalg.norm(e1, axis=1) < 0.3  # within ~17 degrees of horizontal: use world x
    e1[flat] = np.array([1.0, 0.0, 0.0]) - mean[flat] * mean[flat, :1]
    single = counts == 1
    if single.any():  # one-face charts: along the longest edge (tightest rectangle)
        tri = v[f[first[single]]]
        edges = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]], axis=1)
        k = np.argmax(np.linalg.norm(edges, axis=2), axis=1)
        e1[single] = edges[np.arange(len(k)), k]
    e1 -= mean * np.einsum("ij,ij->i", e1, mean)[:, None]
    l1 = np.linalg.norm(e1, axis=1)
    bad = l1 < 1e-12  # degenerate: any axis orthogonal to the normal
    if bad.any():
        alt = np.where(np.abs(mean[bad, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
        e1[bad] = alt - mean[bad] * np.einsum("ij,ij->i", alt, mean[bad])[:, None]
        l1 = np.linalg.norm(e1, axis=1)
    e1 /= l1[:, None]
    e2 = np.cross(mean, e1)
    return np.stack([e1, e2], axis=1), mean


def shelf_pack(sizes: np.ndarray, max_side: int = MAX_ATLAS_SIZE) -> tuple[np.ndarray, tuple[int, int]]:
    """Place (w, h) rectangles without overlap in shelves; returns (N, 2) top-left (x, y) and (W, H).

    Tallest first, rows of width about sqrt(total area), so the result is roughly square.
    """
    sizes = np.asarray(sizes, np.int64).reshape(-1, 2)
    if len(sizes) == 0:
        return np.zeros((0, 2), np.int64), (1, 1)
    width = int(max(sizes[:, 0].max(), math.ceil(math.sqrt(float((sizes[:, 0] * sizes[:, 1]).sum()) * 1.1))))
    order = np.lexsort((-sizes[:, 0], -sizes[:, 1]))
    pos = np.zeros_like(sizes)
    x = y = shelf_h = 0
    for i in order.tolist():
        w, h = int(sizes[i, 0]), int(sizes[i, 1])
        if x + w > width:
            x, y, shelf_h = 0, y + shelf_h, 0
        pos[i] = (x, y)
        x += w
        shelf_h = max(shelf_h, h)
    W, H = width, y + shelf_h
    W, H = W + (-W) % 4, H + (-H) % 4
    if max(W, H) > max_side:
        raise ValueError(f"atlas would be {W}x{H} texels (limit {max_side}); use a larger texel size")
    return pos, (W, H)


def build_atlas(part: MeshPart, texel_size_m: float, padding: int = ATLAS_PADDING) -> Atlas:
    """Charts laid out at ``texel_size_m`` metres per texel, shelf-packed into one texture.

    Charts are planar face groups (see :func:`planar_charts`), projected onto their plane, and
    the faces no group took, paired across an edge (:func:`pair_faces`) and unfolded: every
    triangle keeps its shape and size. Each chart has ``padding`` texels of gutter. Vertices are
    split where charts meet; faces keep their order. Texel centres are
    assigned to faces by casting one ray per texel at the flattened layout (Embree), which
    also gives the barycentric weights that place the texel on the 3D surface.
    """
    from renderers.raycast import RayCaster

    if texel_size_m <= 0:
        raise ValueError(f"texel size must be positive, got {texel_size_m}")
    v = part.vertices.astype(np.float64)
    f = part.faces.astype(np.int64)
    chart = planar_charts(v, f)
    # faces left alone (curved or rough surfaces) are paired across an edge: half the charts
    counts = np.bincount(chart, minlength=int(chart.max()) + 1 if len(chart) else 0)
    _, area = face_normals(v, f)
    f1, f2, k1 = pair_faces(v, f, np.flatnonzero((counts[chart] == 1) & (area > 0)))
    chart[f2] = chart[f1]
    _, chart = np.unique(chart, return_inverse=True)
    chart = chart.reshape(-1)
    C = int(chart.max()) + 1 if len(chart) else 0
    axes, _ = _chart_frames(v, f, chart, C)
    # 2D position of every face corner, in texels: planar charts project onto their plane,
    # pairs unfold about the shared edge (first face above it, second below)
    corners = np.einsum("fcj,fkj->fck", v[f], axes[chart]) / texel_size_m
    if len(f1):
        a = v[f[f1, k1]]
        e = v[f[f1, (k1 + 1) % 3]] - a
        e /= np.linalg.norm(e, axis=1, keepdims=True)
        for faces_, sign in ((f1, 1.0), (f2, -1.0)):
            d = v[f[faces_]] - a[:, None]
            x = np.einsum("pcj,pj->pc", d, e)
            y = sign * np.linalg.norm(np.cross(d, e[:, None]), axis=2)
            corners[faces_] = np.stack([x, y], axis=-1) / texel_size_m
    # new vertex per (chart, original vertex)
    corner_chart = np.repeat(chart, 3)
    key = corner_chart * len(v) + f.reshape(-1)
    ukey, inv = np.unique(key, return_inverse=True)
    vert_index = ukey % len(v) if len(v) else ukey
    vert_chart = ukey // max(len(v), 1)
    new_faces = inv.reshape(-1, 3)
    p2 = np.zeros((len(ukey), 2))
    p2[inv] = corners.reshape(-1, 2)
    lo = np.full((C, 2), np.inf)
    hi = np.full((C, 2), -np.inf)
    np.minimum.at(lo, vert_chart, p2)
    np.maximum.at(hi, vert_chart, p2)
    inner = np.maximum(np.ceil(hi - lo - 1e-9), 1).astype(np.int64)
    pos, (W, H) = shelf_pack(inner + 2 * padding)
    # atlas pixel coordinates (x right, y down); the chart's low corner sits at its gutter's end
    xy = p2 - lo[vert_chart] + (pos[vert_chart] + padding)
    uv = np.stack([xy[:, 0] / W, 1.0 - xy[:, 1] / H], axis=1).astype(np.float32)

    caster = RayCaster(MeshScene([MeshPart("atlas", np.column_stack([xy, np.zeros(len(xy))]), new_faces)]))
    texel_face = np.full((H, W), -1, np.int32)
    bary: list[np.ndarray] = []
    rows = max(1, _CHUNK // W)  # a band of rows at a time bounds the ray buffers
    gx = np.arange(W) + 0.5
    for r0 in range(0, H, rows):
        r1 = min(H, r0 + rows)
        gy = np.repeat(np.arange(r0, r1) + 0.5, W)
        origins = np.column_stack([np.tile(gx, r1 - r0), gy, np.ones(len(gy))])
        hits = caster.intersect(origins, np.broadcast_to([0.0, 0.0, -1.0], origins.shape))
        texel_face[r0:r1] = hits.face_id.reshape(r1 - r0, W)
        b = hits.bary[hits.face_id >= 0]
        bary.append(np.column_stack([1 - b[:, 0] - b[:, 1], b[:, 0], b[:, 1]]))
    return Atlas(vertex_index=vert_index.astype(np.int64), faces=new_faces.astype(np.int32), uv=uv, size=(W, H),
                 texel_face=texel_face, texel_bary=np.concatenate(bary) if bary else np.zeros((0, 3)), n_charts=C)


def dilate_into_gutter(texture: np.ndarray, filled: np.ndarray) -> np.ndarray:
    """Give every unfilled texel (gutters, empty atlas space) the colour of the nearest filled
    one, so that bilinear and mipmapped lookups at chart borders see the chart's own colours."""
    import cv2

    if filled.all() or not filled.any():
        return texture
    # distance transform to the nearest zero pixel, with that pixel's label (scan order, from 1)
    _, label = cv2.distanceTransformWithLabels(np.where(filled, 0, 1).astype(np.uint8), cv2.DIST_L2, 3,
                                               labelType=cv2.DIST_LABEL_PIXEL)
    src = np.flatnonzero(filled.reshape(-1))
    out = texture.reshape(-1, texture.shape[-1]).copy()
    hole = np.flatnonzero(~filled.reshape(-1))
    out[hole] = out[src[label.reshape(-1)[hole] - 1]]
    return out.reshape(texture.shape)


# ---------------------------------------------------------------------------- vertex mode
def subdivide_part(part: MeshPart, max_edge_m: float) -> tuple[MeshPart, np.ndarray]:
    """Split faces until no edge is longer than ``max_edge_m``; returns the part (appearance
    re-sampled onto the new vertices, labels carried) and each new face's original face."""
    import trimesh.remesh

    v = part.vertices.astype(np.float64)
    f = part.faces.astype(np.int64)
    if len(f) == 0:
        return part, np.zeros(0, np.int64)
    longest = float(np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=2).max())
    iters = max(1, int(math.ceil(math.log2(max(longest / max_edge_m, 1.0)))) + 2)
    nv, nf, src = trimesh.remesh.subdivide_to_size(v, f, max_edge_m, max_iter=iters, return_index=True)
    nv, nf, src = np.asarray(nv, np.float64), np.asarray(nf, np.int64), np.asarray(src, np.int64)
    # the original appearance at each new vertex: its barycentric weights in the source face
    corner_face = np.repeat(src, 3)
    corner_vert = nf.reshape(-1)
    bary = _barycentric(v[f[corner_face]], nv[corner_vert])
    col = part.colour_at(corner_face, bary)
    colors = np.zeros((len(nv), 3), np.uint8)
    colors[corner_vert] = col
    labels = None if part.face_labels is None else part.face_labels[src]
    return MeshPart(part.name, nv.astype(np.float32), nf, colors=colors, face_labels=labels), src


def _barycentric(tri: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(N, 3) weights of points ``p`` (N, 3) in triangles ``tri`` (N, 3, 3), projected onto the plane."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    ok = np.abs(den) > 1e-300
    den = np.where(ok, den, 1)
    w1 = np.where(ok, (d11 * d20 - d01 * d21) / den, 0)
    w2 = np.where(ok, (d00 * d21 - d01 * d20) / den, 0)
    return np.clip(np.column_stack([1 - w1 - w2, w1, w2]), -0.01, 1.01)


def _vertex_spacing(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Mean length of the edges at each vertex (the vertex's share of the surface)."""
    e = np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=2).reshape(-1)  # edge (f[:, k-1], f[:, k])
    ends = np.concatenate([f.reshape(-1), np.roll(f, 1, axis=1).reshape(-1)])
    s = np.bincount(ends, weights=np.concatenate([e, e]), minlength=len(v))
    c = np.bincount(ends, minlength=len(v))
    return np.where(c > 0, s / np.maximum(c, 1), 0.0)


# ---------------------------------------------------------------------------- projection core
class _Accumulator:
    """Per-sample best source / weighted sum over the source images."""

    def __init__(self, n: int, blend: str) -> None:
        self.blend = blend
        self.best_w = np.zeros(n, np.float32)
        self.best_src = np.full(n, -1, np.int32)
        self.rgb = np.zeros((n, 3), np.float32)  # best colour, or the weighted sum
        self.wsum = np.zeros(n, np.float32) if blend == "weighted" else None

    def add(self, idx: np.ndarray, w: np.ndarray, rgb: np.ndarray, src: int) -> None:
        better = w > self.best_w[idx]
        bi = idx[better]
        self.best_w[bi] = w[better]
        self.best_src[bi] = src
        if self.blend == "best":
            self.rgb[bi] = rgb[better]
        else:
            self.rgb[idx] += w[:, None] * rgb
            self.wsum[idx] += w

    def colours(self) -> np.ndarray:
        if self.blend == "best":
            return self.rgb
        return self.rgb / np.maximum(self.wsum, 1e-30)[:, None]


def _gather(caster, samples: _Samples, src: SourceImage, image: np.ndarray, index: int, acc: _Accumulator,
            occlusion_tol_m: float, min_view_cos: float, nadir_cos: float) -> float:
    """Add one image's colours for every sample it sees; returns the ray-casting seconds."""
    cam, pose = src.camera, src.pose
    pyr = _pyramid(image)
    f_px = focal_px(cam)
    C = pose.center
    t_cast = 0.0
    for s in range(0, len(samples.points), _CHUNK):
        sl = slice(s, min(s + _CHUNK, len(samples.points)))
        d = samples.points[sl] - C
        uv, valid = cam.project(np.einsum("ij,kj->ik", d, pose.R))  # R (X - C) = R X + t; einsum skips BLAS
        dist = np.sqrt(np.einsum("ij,ij->i", d, d))
        nn = samples.normals[sl]
        has_n = np.einsum("ij,ij->i", nn, nn) > 0
        cos = np.where(has_n, np.abs(np.einsum("ij,ij->i", nn, d)) / np.maximum(dist, 1e-12), 1.0)
        ok = valid & (dist > 1e-6) & (cos >= min_view_cos)
        if cam.is_panorama and nadir_cos < 1:  # the tripod / stitching hole below a panorama
            ok &= -d[:, 2] < nadir_cos * dist
        cand = np.flatnonzero(ok)
        if len(cand) == 0:
            continue
        t0 = time.perf_counter()
        hit_t, _ = caster.cast(C[None], d[cand])
        t_cast += time.perf_counter() - t0
        # seen when nothing lies in front of it (a miss, inf, happens at silhouettes)
        seen = hit_t >= dist[cand] - (occlusion_tol_m + 1e-3 * dist[cand])
        idx = cand[seen]
        if len(idx) == 0:
            continue
        res = f_px / dist[idx]  # image pixels per metre at that distance
        w = (cos[idx] * res).astype(np.float32)
        foot = samples.spacing[sl][idx] * res  # sample spacing in pixels
        level = np.clip(np.floor(np.log2(np.maximum(foot, 1.0))), 0, len(pyr) - 1).astype(np.int64)
        rgb = np.zeros((len(idx), 3), np.float32)
        for L in np.unique(level):
            m = level == L
            img = pyr[L]
            sx, sy = img.shape[1] / cam.width, img.shape[0] / cam.height
            rgb[m] = bilinear(img, uv[idx[m], 0] * sx - 0.5, uv[idx[m], 1] * sy - 0.5, wrap_x=cam.is_panorama)
        acc.add(idx + s, w, rgb, index)
    return t_cast


# ---------------------------------------------------------------------------- public entry
def colorize(scene: MeshScene, images: Sequence[SourceImage | tuple], *, mode: str = "texture",
             texel_size_m: float = 0.02, blend: str = "best", exclude: Iterable[str] = (),
             occlusion_tol_m: float = 0.03, min_view_cos: float = 0.1, max_edge_m: float | None = None,
             pano_nadir_deg: float = 20.0, uncovered: str = "original",
             progress: bool = False) -> tuple[MeshScene, ColorizeStats]:
    """Colour ``scene`` from posed ``images`` (see the module doc); returns a new scene and stats.

    ``images``: :class:`SourceImage` s or ``(rgb, camera, pose, name)`` tuples, poses in the
    scene's local frame. ``mode="texture"``: every part gets a UV atlas at ``texel_size_m``
    (faces, face order and labels kept; vertices split at chart borders). ``mode="vertex"``:
    vertex colours, after subdividing to ``max_edge_m`` when given (faces then change; labels
    follow). ``exclude``: image names never read; each must be one of the images' names.
    ``pano_nadir_deg``: equirectangular sources ignore rays within this angle of straight
    down (world -z), where 360 captures show the tripod or a stitching hole (0 keeps all).
    """
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; expected one of {', '.join(MODES)}")
    if blend not in BLENDS:
        raise ValueError(f"unknown blend {blend!r}; expected one of {', '.join(BLENDS)}")
    if uncovered not in UNCOVERED:
        raise ValueError(f"unknown uncovered {uncovered!r}; expected one of {', '.join(UNCOVERED)}")
    if not 0 <= min_view_cos < 1:
        raise ValueError(f"min_view_cos must be in [0, 1), got {min_view_cos}")
    if max_edge_m is not None and max_edge_m <= 0:
        raise ValueError(f"max_edge_m must be positive, got {max_edge_m}")
    if not 0 <= pano_nadir_deg < 90:
        raise ValueError(f"pano_nadir_deg must be in [0, 90), got {pano_nadir_deg}")
    nadir_cos = math.cos(math.radians(pano_nadir_deg)) if pano_nadir_deg > 0 else 1.0
    sources = [im if isinstance(im, SourceImage) else SourceImage(im[3], im[1], im[2], im[0]) for im in images]
    names = [s.name for s in sources]
    if len(set(names)) != len(names):
        raise ValueError("image names must be unique")
    exclude = set(exclude)
    unknown = sorted(exclude - set(names))
    if unknown:
        raise ValueError(f"excluded names not among the images: {', '.join(unknown[:5])}"
                         + (f" (+{len(unknown) - 5} more)" if len(unknown) > 5 else ""))
    used = [s for s in sources if s.name not in exclude]

    from renderers.raycast import RayCaster

    t_start = time.perf_counter()
    seconds: dict[str, float] = {}
    # ---- samples per part
    t0 = time.perf_counter()
    per_part = []  # (part to paint, atlas, texel mask, texel faces); the last three in texture mode
    chunks: list[_Samples] = []
    n = 0
    for part in scene.parts:
        if mode == "texture":
            atlas = build_atlas(part, texel_size_m)
            sel = atlas.texel_face >= 0
            face = atlas.texel_face[sel]
            bary = atlas.texel_bary
            v = part.vertices.astype(np.float64)
            pts = np.einsum("nk,nkc->nc", bary, v[part.faces[face]])
            fn, _ = face_normals(v, part.faces.astype(np.int64))
            smp = _Samples(pts, fn[face], np.full(len(face), texel_size_m), part.colour_at(face, bary))
            per_part.append((part, atlas, sel, face))
        else:
            vp = part if max_edge_m is None else subdivide_part(part, max_edge_m)[0]
            v = vp.vertices.astype(np.float64)
            fb = vertex_appearance(vp)
            smp = _Samples(v, vp.vertex_normals.astype(np.float64), _vertex_spacing(v, vp.faces.astype(np.int64)), fb)
            per_part.append((vp, None, None, None))
        chunks.append(smp)
        n += len(smp.points)
    empty = _Samples(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3), np.uint8))
    samples = _Samples(*(np.concatenate([getattr(c, k) for c in [empty, *chunks]])
                         for k in ("points", "normals", "spacing", "fallback")))
    seconds["samples"] = time.perf_counter() - t0

    # ---- visibility and colours, one image at a time (images are read lazily)
    t0 = time.perf_counter()
    caster = RayCaster(scene)
    seconds["bvh"] = time.perf_counter() - t0
    acc = _Accumulator(n, blend)
    t_read = t_cast = 0.0
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(used), desc="colorize", unit="image", dynamic_ncols=True)
    for k, src in enumerate(used):
        tr = time.perf_counter()
        img = src.load()
        t_read += time.perf_counter() - tr
        t_cast += _gather(caster, samples, src, img, k, acc, occlusion_tol_m, min_view_cos, nadir_cos)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    seconds["read"] = t_read
    seconds["raycast"] = t_cast
    seconds["project"] = time.perf_counter() - t0 - t_read - t_cast

    # ---- assemble
    t0 = time.perf_counter()
    covered = acc.best_src >= 0
    rgb = np.where(covered[:, None], np.clip(np.rint(acc.colours()), 0, 255),
                   samples.fallback if uncovered == "original" else np.array(GREY)).astype(np.uint8)
    out_parts: list[MeshPart] = []
    src_maps: list[np.ndarray] = []
    face_cov: list[np.ndarray] = []
    sizes: list[tuple[int, int]] = []
    total_area = covered_area = 0.0
    start = 0
    for (part, atlas, sel, face), smp in zip(per_part, chunks):
        m = len(smp.points)
        c, cov, bsrc = rgb[start:start + m], covered[start:start + m], acc.best_src[start:start + m]
        start += m
        v = part.vertices.astype(np.float64)
        _, area = face_normals(v, part.faces.astype(np.int64))
        if mode == "texture":
            W, H = atlas.size
            tex = np.zeros((H, W, 3), np.uint8)
            tex[sel] = c
            tex = dilate_into_gutter(tex, sel)
            smap = np.full((H, W), -1, np.int32)
            smap[sel] = bsrc
            cnt = np.bincount(face, minlength=part.n_faces)
            seen = np.bincount(face, weights=cov, minlength=part.n_faces)
            fc = np.where(cnt > 0, seen / np.maximum(cnt, 1), np.nan)
            out_parts.append(MeshPart(part.name, part.vertices[atlas.vertex_index], atlas.faces, uv=atlas.uv,
                                      texture=tex, face_labels=part.face_labels))
            sizes.append((W, H))
            src_maps.append(smap)
            # equal-area texels: the covered share of a part's texels is its covered share of area
            total_area += float(area.sum())
            if cnt.sum():
                covered_area += float(area.sum()) * float(cov.sum()) / float(cnt.sum())
        else:
            fc = cov[part.faces].mean(axis=1) if part.n_faces else np.zeros(0)
            out_parts.append(MeshPart(part.name, part.vertices, part.faces, colors=c, face_labels=part.face_labels))
            src_maps.append(bsrc.copy())
            total_area += float(area.sum())
            covered_area += float((area * fc).sum())
        face_cov.append(fc)
    out = MeshScene(parts=out_parts, origin=scene.origin.copy(), crs=scene.crs, label_names=dict(scene.label_names),
                    source=list(scene.source))
    per_image = np.bincount(acc.best_src[covered], minlength=len(used))
    seconds["assemble"] = time.perf_counter() - t0
    seconds["total"] = time.perf_counter() - t_start
    stats = ColorizeStats(
        mode=mode, blend=blend, used=[s.name for s in used], excluded=sorted(exclude), n_samples=n,
        n_covered=int(covered.sum()), total_area_m2=total_area, covered_area_m2=covered_area,
        face_coverage=np.concatenate(face_cov) if face_cov else np.zeros(0),
        samples_per_image={s.name: int(c) for s, c in zip(used, per_image)}, sources=src_maps,
        texture_sizes=sizes, seconds=seconds)
    return out, stats


def vertex_appearance(part: MeshPart) -> np.ndarray:
    """(V, 3) uint8 the part's own colour at each vertex (a vertex shared by faces of different
    colours takes one of them; unreferenced vertices get the renderers' grey)."""
    out = np.full((len(part.vertices), 3), FALLBACK_GREY, np.uint8)
    if part.n_faces == 0:
        return out
    face = np.repeat(np.arange(part.n_faces), 3)
    bary = np.tile(np.eye(3), (part.n_faces, 1))
    out[part.faces.reshape(-1)] = part.colour_at(face, bary)
    return out


# ---------------------------------------------------------------------------- helpers for callers
def single_atlas(scene: MeshScene) -> MeshScene:
    """Merge the textured parts of a scene into one part with one texture (PLY holds one).

    The part textures are packed side by side (their gutters keep them apart); face order
    and labels are kept, so global face ids do not change.
    """
    if len(scene.parts) <= 1:
        return scene
    if not all(p.texture is not None and p.uv is not None for p in scene.parts):
        raise ValueError("single_atlas needs every part textured")
    sizes = np.array([[p.texture.shape[1], p.texture.shape[0]] for p in scene.parts], np.int64)
    pos, (W, H) = shelf_pack(sizes)
    tex = np.zeros((H, W, 3), np.uint8)
    verts, faces, uvs, labels, base = [], [], [], [], 0
    for p, (x0, y0), (w, h) in zip(scene.parts, pos, sizes):
        tex[y0:y0 + h, x0:x0 + w] = p.texture[..., :3]
        u = (x0 + p.uv[:, 0].astype(np.float64) * w) / W
        v = 1.0 - (y0 + (1.0 - p.uv[:, 1].astype(np.float64)) * h) / H
        uvs.append(np.column_stack([u, v]))
        verts.append(p.vertices)
        faces.append(p.faces + base)
        base += len(p.vertices)
        labels.append(p.face_labels if p.face_labels is not None else np.full(p.n_faces, -1, np.int32))
    has_labels = scene.has_labels
    part = MeshPart("colorized", np.concatenate(verts), np.concatenate(faces), uv=np.concatenate(uvs),
                    texture=tex, face_labels=np.concatenate(labels) if has_labels else None)
    return MeshScene([part], origin=scene.origin.copy(), crs=scene.crs, label_names=dict(scene.label_names),
                     source=list(scene.source))


def fold_names(names: Sequence[str], folds: int, fold: int) -> list[str]:
    """Round-robin fold ``fold`` of ``folds`` (in the given order): names[fold::folds]."""
    if folds < 1 or not 0 <= fold < folds:
        raise ValueError(f"fold must be in [0, {folds}), got {fold}")
    return list(names[fold::folds])

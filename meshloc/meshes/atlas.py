"""Where colorize's samples lie: texture atlases (texture mode) and subdivided parts (vertex mode).

:func:`build_atlas` lays a part out in one texture: planar charts (:func:`planar_charts`,
touching faces within 1 degree of each other, welded by position so that triangle soups
chart like indexed meshes), then the faces left alone paired across an edge
(:func:`pair_faces`) and unfolded, all at one texel size and shelf-packed
(:func:`shelf_pack`) with a gutter that :func:`dilate_into_gutter` fills. Texels are
assigned to faces by casting rays at the flattened layout (Embree), which gives the
barycentric weights that place each texel on the 3D surface. :func:`subdivide_part`
splits faces for vertex colours finer than the mesh.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from meshloc.geometry.scene import MeshPart, MeshScene
from renderers.mesh import face_normals

ATLAS_PADDING = 2  # texels of gutter around every chart: bilinear lookups never reach a neighbour
MAX_ATLAS_SIZE = 16384  # texels per side; GL implementations refuse larger textures
PLANAR_COS = math.cos(math.radians(1.0))  # faces this close in normal (and touching) share a chart
CHART_DRIFT_COS = math.cos(math.radians(3.0))  # a chart bending more than this is split into faces
_RAYS_PER_BATCH = 1 << 20  # texel rays cast at once (bounds the ray buffers)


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
    rows = max(1, _RAYS_PER_BATCH // W)  # a band of rows at a time bounds the ray buffers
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

"""Colour a mesh from posed images: a texture atlas or vertex colours, with a visibility test.

>>> scene2, stats = colorize(scene, [SourceImage(name, camera, pose, rgb_or_path), ...],
...                          mode="texture", texel_size_m=0.02, exclude={"pano_3.jpg"})
>>> stats.coverage                          # fraction of the surface area seen by some image

Surface samples are texel centres (``mode="texture"``: a new per-part UV atlas, see
:func:`~meshloc.meshes.atlas.build_atlas`) or vertices (``mode="vertex"``, optionally after subdividing to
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
from meshloc.meshes.atlas import build_atlas, dilate_into_gutter, shelf_pack, subdivide_part
from meshloc.util.images import read_rgb
from renderers.mesh import FALLBACK_GREY, face_normals
from renderers.sampling import bilinear

MODES = ("texture", "vertex")
BLENDS = ("best", "weighted")
UNCOVERED = ("original", "grey")

GREY = (128, 128, 128)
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


# ---------------------------------------------------------------------------- samples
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

"""A district-sized synthetic city (``CityParams.detail_m``): dense meshes, tile-sized parts, and a
map mesh with the artefacts of photogrammetry (``CityParams.artefacts``).

Dense: walls and the ground are grids of cells about ``detail_m`` on a side
(:meth:`~meshloc.synth.meshes.PartBuilder.grid`), the outer field ring about
:data:`FIELD_STEP_M`; a 1 km district at 0.5 m has ~10^7 triangles. Parts that span more
than one export tile (the ground, the field ring, trees, street lights, street furniture)
are cut along the tile grid (:func:`split_by_cells`, textures cropped to what each piece
uses), so that a streamed scene loads only the tiles near a camera.

Artefacts (map mesh only; the query scene stays clean), each a function of position, so
shared corners move together and no crack opens where the clean mesh had none:

- melted facades: near vertical building corners and along the roof line, vertices are
  pulled in towards the footprint's centre and the roof edge sags (Gaussian falloff over
  :data:`MELT_M`), plus a smooth 3-D displacement noise of a few centimetres everywhere;
- blobby trees: every tree is one coarse lumpy ellipsoid around trunk and crown, labelled
  vegetation (3, "tree" in ``CITY_LABELS``), as a mesh of a tree from photos is;
- holes: faces dropped in discs on walls and roofs (a few per hundred square metres),
  where the reconstruction found no surface.

The map keeps the query scene's face labels in this mode (buildings, ground, vegetation),
so a semantic-masking ablation can drop keypoints on vegetation.
"""

from __future__ import annotations

import numpy as np

from meshloc.geometry.scene import MeshPart
from meshloc.synth.meshes import PartBuilder

CELL_M = 64.0  # the 3D Tiles export's tile size (meshloc.synth.export.TILE_SIZE_M)
FIELD_STEP_M = 2.0  # the coarse field ring around the district
MELT_M = (0.8, 0.7)  # falloff (m) of the melt from vertical corners and from the roof line
MELT_PULL_M = (0.35, 0.3, 0.25)  # inward pull at corners, inward pull and sag at the roof line
NOISE_M = 0.03  # amplitude of the smooth surface noise
HOLES_PER_M2 = 1 / 150.0
HOLE_RADIUS_M = (0.4, 1.5)
TREE_LABEL = 3


def grid_steps(length: float, step: float) -> int:
    return max(1, int(np.ceil(length / step)))


# ---------------------------------------------------------------------------- tile-sized parts
def split_by_cells(part: MeshPart, cell_m: float = CELL_M) -> list[MeshPart]:
    """A part cut into the ``cell_m`` grid cells of its face centroids (itself when it fits one cell)."""
    v, f = part.vertices, part.faces
    if len(f) == 0 or np.max(np.ptp(v[:, :2], axis=0)) <= cell_m:
        return [part]
    cells = np.floor(v[f].mean(1)[:, :2] / cell_m).astype(np.int64)
    keys, inverse = np.unique(cells, axis=0, return_inverse=True)
    out = []
    for k, (i, j) in enumerate(keys):
        sel = np.flatnonzero(inverse.reshape(-1) == k)
        out.append(subset(part, sel, f"{part.name}@{i}_{j}"))
    return out


def subset(part: MeshPart, faces: np.ndarray, name: str | None = None) -> MeshPart:
    """The part's faces ``faces`` (indices) with only the vertices they use; a texture is cropped to them."""
    used, inv = np.unique(part.faces[faces].ravel(), return_inverse=True)
    uv, tex = part.uv, part.texture
    if uv is not None and tex is not None:
        uv, tex = crop_texture(uv[used], tex)
    pick = (lambda a: None if a is None else a[used])  # noqa: E731
    return MeshPart(name or part.name, part.vertices[used], inv.reshape(-1, 3), uv=uv, texture=tex,
                    colors=pick(part.colors),
                    face_colors=None if part.face_colors is None else part.face_colors[faces],
                    face_labels=None if part.face_labels is None else part.face_labels[faces])


def crop_texture(uv: np.ndarray, tex: np.ndarray, margin: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The texels ``uv`` can reach (plus ``margin`` for bilinear sampling), uvs moved to match: sampling
    gives the same colours (uv OpenGL convention: v up, row 0 at the top)."""
    H, W = tex.shape[:2]
    if len(uv) == 0 or uv.min() < 0 or uv.max() > 1:
        return uv, tex  # wrapping uvs: keep the whole texture
    c0 = max(0, int(np.floor(uv[:, 0].min() * W)) - margin)
    c1 = min(W, int(np.ceil(uv[:, 0].max() * W)) + margin)
    r0 = max(0, int(np.floor((1 - uv[:, 1].max()) * H)) - margin)
    r1 = min(H, int(np.ceil((1 - uv[:, 1].min()) * H)) + margin)
    w, h = c1 - c0, r1 - r0
    new = np.column_stack([(uv[:, 0] * W - c0) / w, 1 - ((1 - uv[:, 1]) * H - r0) / h])
    return new.astype(np.float32), np.ascontiguousarray(tex[r0:r1, c0:c1])


# ---------------------------------------------------------------------------- artefacts
class SmoothNoise:
    """A smooth 3-D vector field: a few random plane waves of 2-8 m wavelength, amplitude ``amp``."""

    def __init__(self, rng: np.random.Generator, amp: float = NOISE_M, waves: int = 6) -> None:
        d = rng.normal(size=(waves, 3))
        self.k = d / np.linalg.norm(d, axis=1, keepdims=True) * (2 * np.pi / rng.uniform(2.0, 8.0, (waves, 1)))
        self.phase = rng.uniform(0, 2 * np.pi, waves)
        self.dirs = rng.normal(size=(waves, 3)) * (amp / np.sqrt(waves))

    def __call__(self, p: np.ndarray) -> np.ndarray:
        return np.sin(p @ self.k.T + self.phase) @ self.dirs


def melt(vertices: np.ndarray, footprint: np.ndarray, height: float, noise: SmoothNoise) -> np.ndarray:
    """Vertices of a building pulled in near its vertical corners and roof line, the roof edge sagging."""
    v = np.asarray(vertices, np.float64).copy()
    fp = np.asarray(footprint, np.float64)
    xy, z = v[:, :2], v[:, 2]
    dc = np.min(np.linalg.norm(xy[:, None, :] - fp[None], axis=-1), axis=1)
    w_corner = np.exp(-(dc / MELT_M[0]) ** 2)
    w_roof = np.exp(-(np.maximum(height - z, 0.0) / MELT_M[1]) ** 2)
    inward = fp.mean(0) - xy
    inward /= np.maximum(np.linalg.norm(inward, axis=1, keepdims=True), 1e-9)
    v[:, :2] += inward * (MELT_PULL_M[0] * w_corner + MELT_PULL_M[1] * w_roof)[:, None]
    v[:, 2] -= MELT_PULL_M[2] * w_roof * (z > 0.5)  # the ground line stays where it is
    return v + noise(v)


def punch_holes(part: MeshPart, rng: np.random.Generator) -> MeshPart:
    """The part with discs of faces removed, about HOLES_PER_M2 of them per square metre."""
    v, f = part.vertices.astype(np.float64), part.faces
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    n = int(rng.poisson(area.sum() * HOLES_PER_M2))
    if n == 0 or area.sum() <= 0:
        return part
    centroids = tri.mean(1)
    centres = centroids[rng.choice(len(f), size=n, p=area / area.sum())]
    radii = rng.uniform(*HOLE_RADIUS_M, n)
    keep = np.ones(len(f), bool)
    for c, r in zip(centres, radii):
        keep &= np.linalg.norm(centroids - c, axis=1) > r
    return subset(part, np.flatnonzero(keep))


def blob_trees(trees, atlas: np.ndarray, rng: np.random.Generator) -> PartBuilder:
    """Every tree as one coarse lumpy ellipsoid from the ground to the crown top (vegetation label)."""
    h, w = atlas.shape[:2]
    leaf = (0.5 / w, 1 - (h / 2 - 0.5) / h, (w / 3 - 0.5) / w, 1 - 0.5 / h)  # the atlas's first foliage tile
    pb = PartBuilder(TREE_LABEL)
    for t in trees:
        top = t.trunk_h + t.crown_h * (1.4 if t.conifer else 1.0)
        r = t.crown_r * (0.8 if t.conifer else 1.05)
        pb.ellipsoid((t.xy[0], t.xy[1], top * 0.55), (r, r, top * 0.55), rng, 6, 4, leaf, bumpiness=0.3)
    return pb


def photogrammetry(parts: list[MeshPart], buildings, rng: np.random.Generator) -> list[MeshPart]:
    """The map's building parts melted and holed (the other parts as they are)."""
    noise = SmoothNoise(rng)
    out = []
    for part in parts:
        if part.name.startswith("building_"):
            b = buildings[int(part.name.split("_")[1])]
            melted = MeshPart(part.name, melt(part.vertices, b.footprint, b.height, noise), part.faces, uv=part.uv,
                              texture=part.texture, face_labels=part.face_labels)
            part = punch_holes(melted, rng)
        out.append(part)
    return out

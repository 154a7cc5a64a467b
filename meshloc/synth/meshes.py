"""Small mesh primitives with texture coordinates, collected into one :class:`MeshPart`.

Every primitive is closed or sits on the ground, with outward-facing, counter-clockwise
triangles (the viewpoint sampler tells "inside an object" from back faces). Texture
coordinates are OpenGL's (v up) and each primitive maps into a rectangle ``(u0, v0, u1, v1)``
of the part's texture, so many objects can share one texture atlas.
"""

from __future__ import annotations

import numpy as np

from meshloc.geometry.scene import MeshPart

UVRect = tuple[float, float, float, float]
FULL: UVRect = (0.0, 0.0, 1.0, 1.0)


class PartBuilder:
    """Accumulates triangles (float64 vertices, uvs, labels) for one textured part."""

    def __init__(self, label: int) -> None:
        self.label = label
        self._v: list[np.ndarray] = []
        self._uv: list[np.ndarray] = []
        self._f: list[np.ndarray] = []
        self._lab: list[np.ndarray] = []
        self._n = 0

    @property
    def n_faces(self) -> int:
        return sum(len(f) for f in self._f)

    def add(self, verts, faces, uv, label: int | None = None) -> None:
        verts = np.asarray(verts, np.float64).reshape(-1, 3)
        faces = np.asarray(faces, np.int64).reshape(-1, 3)
        self._v.append(verts)
        self._uv.append(np.asarray(uv, np.float64).reshape(-1, 2))
        self._f.append(faces + self._n)
        self._lab.append(np.full(len(faces), self.label if label is None else label, np.int32))
        self._n += len(verts)

    def quad(self, corners, rect: UVRect = FULL, label: int | None = None) -> None:
        """Corners counter-clockwise seen from the front: bottom-left, bottom-right, top-right, top-left."""
        u0, v0, u1, v1 = rect
        self.add(corners, [[0, 1, 2], [0, 2, 3]], [[u0, v0], [u1, v0], [u1, v1], [u0, v1]], label)

    def grid(self, corners, rect: UVRect, nu: int, nv: int, label: int | None = None) -> None:
        """:meth:`quad` as ``nu`` x ``nv`` cells (corners and uvs interpolated bilinearly): a dense mesh."""
        c = np.asarray(corners, np.float64)
        S, T = (a.ravel() for a in np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1)))
        w = np.column_stack([(1 - S) * (1 - T), S * (1 - T), S * T, (1 - S) * T])
        u0, v0, u1, v1 = rect
        idx = np.arange((nu + 1) * (nv + 1)).reshape(nv + 1, nu + 1)
        a, b, cc, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
        faces = np.concatenate([np.column_stack([a, b, cc]), np.column_stack([a, cc, d])])
        self.add(w @ c, faces, np.column_stack([u0 + S * (u1 - u0), v0 + T * (v1 - v0)]), label)

    def extrude(self, footprint, z0: float, z1: float, wall_rects: list[UVRect] | UVRect = FULL,
                top_rect: UVRect | None = FULL, top_label: int | None = None, step: float | None = None) -> None:
        """A vertical prism over a counter-clockwise convex footprint: walls and a flat top.

        ``wall_rects`` is one rect per wall (footprint[k] -> footprint[k+1]) or one for all.
        The top maps the footprint's bounding box onto ``top_rect``. ``step`` (m): walls as
        grids of cells about that size (:meth:`grid`) instead of one quad each.
        """
        fp = np.asarray(footprint, np.float64)
        n = len(fp)
        rects = wall_rects if isinstance(wall_rects, list) else [wall_rects] * n
        for k in range(n):
            a, b = fp[k], fp[(k + 1) % n]
            corners = [[a[0], a[1], z0], [b[0], b[1], z0], [b[0], b[1], z1], [a[0], a[1], z1]]
            if step is None:
                self.quad(corners, rects[k])
            else:
                nu, nv = (max(1, int(np.ceil(L / step))) for L in (np.linalg.norm(b - a), z1 - z0))
                self.grid(corners, rects[k], nu, nv)
        if top_rect is not None:
            lo, hi = fp.min(0), fp.max(0)
            rel = (fp - lo) / np.maximum(hi - lo, 1e-9)
            u0, v0, u1, v1 = top_rect
            uv = np.column_stack([u0 + rel[:, 0] * (u1 - u0), v0 + rel[:, 1] * (v1 - v0)])
            faces = [[0, k, k + 1] for k in range(1, n - 1)]
            self.add(np.column_stack([fp, np.full(n, z1)]), faces, uv, top_label)

    def box(self, center_xy, z0: float, length: float, width: float, height: float, heading: float,
            rect: UVRect = FULL, top_rect: UVRect | None = None) -> None:
        """An oriented box standing on z0 (no bottom face); long axis along ``heading`` (radians)."""
        from meshloc.synth.layout import box_corners

        fp = box_corners(center_xy, length, width, heading)
        self.extrude(fp, z0, z0 + height, rect, rect if top_rect is None else top_rect)

    def cylinder(self, center_xy, z0: float, z1: float, radius: float, sides: int = 8,
                 rect: UVRect = FULL, top: bool = True) -> None:
        a = np.arange(sides) * 2 * np.pi / sides
        fp = np.column_stack([center_xy[0] + radius * np.cos(a), center_xy[1] + radius * np.sin(a)])
        u0, v0, u1, v1 = rect
        walls = [(u0 + (u1 - u0) * k / sides, v0, u0 + (u1 - u0) * (k + 1) / sides, v1) for k in range(sides)]
        self.extrude(fp, z0, z1, walls, rect if top else None)

    def ellipsoid(self, center, radii, rng: np.random.Generator | None = None, n_lon: int = 8, n_lat: int = 5,
                  rect: UVRect = FULL, bumpiness: float = 0.12) -> None:
        """A low-poly closed ellipsoid; ``rng`` jitters the radius per vertex (a lumpy crown)."""
        cx, cy, cz = center
        rx, ry, rz = radii
        verts, uv = [[cx, cy, cz - rz]], [[0.5, 0.0]]
        for i in range(1, n_lat):
            th = np.pi * i / n_lat - np.pi / 2
            for j in range(n_lon):
                ph = 2 * np.pi * j / n_lon
                s = 1.0 if rng is None else 1.0 + rng.uniform(-bumpiness, bumpiness)
                verts.append([cx + s * rx * np.cos(th) * np.cos(ph), cy + s * ry * np.cos(th) * np.sin(ph),
                              cz + s * rz * np.sin(th)])
                uv.append([j / n_lon, i / n_lat])
        verts.append([cx, cy, cz + rz])
        uv.append([0.5, 1.0])
        top = len(verts) - 1

        def ring(i: int, j: int) -> int:
            return 1 + (i - 1) * n_lon + (j % n_lon)

        faces = []
        for j in range(n_lon):
            faces.append([0, ring(1, j + 1), ring(1, j)])
            faces.append([top, ring(n_lat - 1, j), ring(n_lat - 1, j + 1)])
        for i in range(1, n_lat - 1):
            for j in range(n_lon):
                a, b, c, d = ring(i, j), ring(i, j + 1), ring(i + 1, j + 1), ring(i + 1, j)
                faces += [[a, b, c], [a, c, d]]
        u0, v0, u1, v1 = rect
        uv = np.asarray(uv)
        self.add(verts, faces, np.column_stack([u0 + uv[:, 0] * (u1 - u0), v0 + uv[:, 1] * (v1 - v0)]))

    def cone(self, center_xy, z0: float, z1: float, radius: float, sides: int = 8, rect: UVRect = FULL) -> None:
        a = np.arange(sides) * 2 * np.pi / sides
        ring = np.column_stack([center_xy[0] + radius * np.cos(a), center_xy[1] + radius * np.sin(a), np.full(sides, z0)])
        verts = np.vstack([ring, [[center_xy[0], center_xy[1], z1]], [[center_xy[0], center_xy[1], z0]]])
        apex, base = sides, sides + 1
        faces = [[k, (k + 1) % sides, apex] for k in range(sides)] + [[base, (k + 1) % sides, k] for k in range(sides)]
        u0, v0, u1, v1 = rect
        uv = np.vstack([np.column_stack([u0 + (u1 - u0) * np.arange(sides) / sides, np.full(sides, v0)]),
                        [[(u0 + u1) / 2, v1]], [[(u0 + u1) / 2, v0]]])
        self.add(verts, faces, uv)

    def build(self, name: str, texture: np.ndarray, with_labels: bool = True) -> MeshPart | None:
        if not self._f:
            return None
        faces = np.concatenate(self._f)
        labels = np.concatenate(self._lab) if with_labels else None
        return MeshPart(name, np.concatenate(self._v), faces, uv=np.concatenate(self._uv).astype(np.float32),
                        texture=np.ascontiguousarray(texture), face_labels=labels)


def hstack_atlas(images: list[np.ndarray], gutter: int = 2, height: int | None = None) -> tuple[np.ndarray, list[UVRect]]:
    """Images side by side (top-aligned, each padded by edge replication) and the uv rect of each.

    A rect spans exactly the image's texels, so bilinear sampling never reads a neighbour
    except at the outermost half texel (where the replicated gutter is).
    """
    H = max(im.shape[0] for im in images) if height is None else height
    W = sum(im.shape[1] + 2 * gutter for im in images)
    atlas = np.zeros((H, W, 3), np.uint8)
    rects: list[UVRect] = []
    x = 0
    for im in images:
        h, w = im.shape[:2]
        padded = np.pad(im, ((0, H - h), (gutter, gutter), (0, 0)), mode="edge")
        atlas[:, x:x + w + 2 * gutter] = padded
        x0 = x + gutter
        # uv v = 1 is the atlas top; this image occupies rows [0, h)
        rects.append((x0 / W, 1.0 - h / H, (x0 + w) / W, 1.0))
        x += w + 2 * gutter
    return atlas, rects


def grid_atlas(images: list[np.ndarray], cols: int) -> tuple[np.ndarray, list[UVRect]]:
    """Equal-sized images in a grid, with the uv rect of each (half a texel inset)."""
    h, w = images[0].shape[:2]
    rows = (len(images) + cols - 1) // cols
    atlas = np.zeros((rows * h, cols * w, 3), np.uint8)
    H, W = atlas.shape[:2]
    rects = []
    for k, im in enumerate(images):
        r, c = divmod(k, cols)
        atlas[r * h:(r + 1) * h, c * w:(c + 1) * w] = im
        rects.append(((c * w + 0.5) / W, 1 - ((r + 1) * h - 0.5) / H, ((c + 1) * w - 0.5) / W, 1 - (r * h + 0.5) / H))
    return atlas, rects

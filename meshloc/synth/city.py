"""The synthetic city: two meshes of one plan, a georeference, and the OSM file of its streets.

>>> city = build_city(CityParams(seed=3))
>>> city.query_scene   # full detail: 24 px/m facades, balconies, cars, pedestrians, bollards
>>> city.map_scene     # what a map is built from: 0.4x texture resolution, blurred, no occluders

The two scenes share the layout and the *content* of every texture (the map's textures are
the query's, downsampled and blurred, with a slight per-texture colour shift as
photogrammetric textures have), so a query rendered from the query scene and a view of the
map scene differ the way a photo differs from a textured city mesh: resolution, small
geometry, occluders, and (added when rendering queries) lighting and camera effects.

Labels of the query scene (``CITY_LABELS``) let the query sampler count building pixels;
the map scene is unlabelled.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from meshloc.geometry.geo import GeoFrame
from meshloc.geometry.scene import MeshPart, MeshScene
from meshloc.synth import district, furniture
from meshloc.synth import textures as tx
from meshloc.synth.layout import Building, CityLayout, make_layout
from meshloc.synth.meshes import PartBuilder, grid_atlas, hstack_atlas
from meshloc.synth.osm import OsmNode, OsmWay, osm_xml
from meshloc.synth.params import CityParams, stage_rng

CITY_LABELS: dict[int, str] = {0: "ground", 1: "roof", 2: "facade", 3: "tree", 4: "pole", 5: "car", 6: "person",
                               7: "detail"}
BUILDING_LABELS = (1, 2, 7)
GROUND_TILE_PX = 512
INNER_MARGIN_M = 12.0  # full-resolution ground beyond the outermost sidewalks
OUTER_MARGIN_M = 45.0  # coarse field beyond that, for views from outside the city
FIELD_PPM = 4.0


@dataclass(eq=False)
class City:
    params: CityParams
    layout: CityLayout
    query_scene: MeshScene
    map_scene: MeshScene
    stats: dict = field(default_factory=dict)

    @property
    def frame(self) -> GeoFrame:
        return GeoFrame(self.params.crs, np.asarray(self.params.origin, np.float64))

    def osm(self) -> str:
        """roads.osm: street centrelines as OSM ways (shared nodes at intersections)."""
        return network_osm(self.layout, self.frame)


def network_osm(layout: CityLayout, frame: GeoFrame) -> str:
    net = layout.network
    ids = list(net.node_xy)
    xyz = np.array([[*net.node_xy[i], 0.0] for i in ids])
    lat, lon, _ = frame.local_to_wgs84(xyz)
    nodes = [OsmNode(i, float(la), float(lo)) for i, la, lo in zip(ids, np.atleast_1d(lat), np.atleast_1d(lon))]
    ways = []
    for k, st in enumerate(net.streets):
        tags = {"highway": st.highway, "name": st.name}
        if st.highway == "footway":
            tags["surface"] = "gravel"
        else:
            tags["width"] = f"{st.width_m:.1f}"
            tags["sidewalk"] = "both"
        ways.append(OsmWay(k + 1, st.nodes, tags))
    return osm_xml(nodes, ways, generator="meshloc synth city")


# ---------------------------------------------------------------------------- texture degradation
def degrade_texture(tex: np.ndarray, scale: float, blur_px: float, rng: np.random.Generator,
                    gain: np.ndarray | None = None) -> np.ndarray:
    """The map's version of a texture: downsampled, blurred and colour-shifted by ``gain``
    (per channel; drawn near 1 when not given)."""
    h, w = tex.shape[:2]
    nw, nh = max(4, int(round(w * scale))), max(4, int(round(h * scale)))
    out = cv2.resize(tex, (nw, nh), interpolation=cv2.INTER_AREA) if (nw, nh) != (w, h) else tex.copy()
    if blur_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), blur_px)
    if gain is None:
        gain = rng.normal(1.0, 0.03, 3) * rng.uniform(0.95, 1.05)
    return np.clip(out.astype(np.float32) * gain[None, None, :].astype(np.float32), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------- buildings
def _building_parts(b: Building, idx: int, p: CityParams, details: PartBuilder, detail_rect) -> tuple[PartBuilder, np.ndarray]:
    rng = stage_rng(p.seed, "textures", idx)
    fp = b.footprint
    n = len(fp)
    walls = []
    for k in range(n):
        L = float(np.linalg.norm(fp[(k + 1) % n] - fp[k]))
        walls.append(tx.facade_texture(rng, b.style, L, b.height, p.texture_ppm, b.wall_kinds[k]))
    H = walls[0].shape[0]
    roof = tx.roof_texture(rng, min(H, 128))
    atlas, rects = hstack_atlas(walls + [roof], height=H)
    pb = PartBuilder(2)
    pb.extrude(fp, 0.0, b.height, rects[:n], rects[n], top_label=1, step=p.detail_m)
    # balconies (query scene only): boxes under some upper-floor windows of street/courtyard walls
    if b.style.balconies:
        for k in range(n):
            if b.wall_kinds[k] == "side":
                continue
            a, c = fp[k], fp[(k + 1) % n]
            L = float(np.linalg.norm(c - a))
            u = (c - a) / L
            out_n = np.array([u[1], -u[0]])
            xs, zs = tx.window_grid(b.style, L, b.height)
            for z0 in zs:
                for x0 in xs:
                    if rng.random() > 0.45:
                        continue
                    depth = float(rng.uniform(0.8, 1.2))
                    wid = b.style.win_w + 0.8
                    centre = a + u * (x0 + b.style.win_w / 2) + out_n * depth / 2
                    zb = z0 - (b.style.floor_h - b.style.win_h) * 0.55 - 0.1
                    details.box(centre, zb, wid, depth, 1.05, float(np.arctan2(u[1], u[0])), detail_rect)
    return pb, atlas


def _detail_texture(rng: np.random.Generator, accent) -> np.ndarray:
    """Balcony parapets: a slab edge and vertical rails over a darker background."""
    img = np.zeros((32, 64, 3), np.float32)
    img[:] = tx.jitter_color(rng, np.asarray(accent) * 0.6, 10)
    col = tx.jitter_color(rng, accent, 8)
    img[:, ::5] = col
    img[:4] = col
    img[-5:] = tx.jitter_color(rng, (180, 178, 172), 8)
    return np.clip(img, 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------- ground
class _GroundCanvas:
    """The ground image of the city (row 0 = north edge) and world <-> pixel mapping."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, ppm: float) -> None:
        self.ppm = ppm
        self.W = int(np.ceil((hi[0] - lo[0]) * ppm))
        self.H = int(np.ceil((hi[1] - lo[1]) * ppm))
        self.x0, self.y1 = float(lo[0]), float(lo[1] + self.H / ppm)
        self.x1, self.y0 = float(lo[0] + self.W / ppm), float(lo[1])

    def to_px(self, xy: np.ndarray) -> np.ndarray:
        """World xy -> OpenCV pixel coordinates (texel centres at integers), float."""
        xy = np.asarray(xy, np.float64)
        return np.stack([(xy[..., 0] - self.x0) * self.ppm - 0.5, (self.y1 - xy[..., 1]) * self.ppm - 0.5], -1)

    def raster(self, geom) -> np.ndarray:
        """uint8 mask of a shapely (multi)polygon, holes included."""
        mask = np.zeros((self.H, self.W), np.uint8)
        polys = getattr(geom, "geoms", [geom])
        for g in polys:
            if g.is_empty or g.geom_type != "Polygon":
                continue
            ext = np.round(self.to_px(np.asarray(g.exterior.coords)) * 16).astype(np.int32)
            cv2.fillPoly(mask, [ext], 255, cv2.LINE_8, 4)
            for hole in g.interiors:
                h = np.round(self.to_px(np.asarray(hole.coords)) * 16).astype(np.int32)
                cv2.fillPoly(mask, [h], 0, cv2.LINE_8, 4)
        return mask

    def line(self, img, a, b, width_m: float, color) -> None:
        pa, pb = self.to_px(np.asarray(a)), self.to_px(np.asarray(b))
        th = max(1, int(round(width_m * self.ppm)))
        cv2.line(img, tuple(int(v) for v in np.round(pa * 16)), tuple(int(v) for v in np.round(pb * 16)),
                 color, th, cv2.LINE_AA, 4)


def _ground_image(layout: CityLayout, p: CityParams, rng: np.random.Generator) -> tuple[np.ndarray, _GroundCanvas]:
    from shapely.geometry import Point, Polygon
    from shapely.ops import unary_union

    net = layout.network
    cb = layout.city_bounds
    gc = _GroundCanvas(cb[0] - INNER_MARGIN_M, cb[1] + INNER_MARGIN_M, p.ground_ppm)
    H, W, ppm = gc.H, gc.W, gc.ppm

    mat = np.full((H, W), tx.GRASS, np.uint8)
    for blk in layout.blocks:
        if blk.kind == "buildings" and blk.courtyard == "paving":
            mat[gc.raster(Polygon(blk.polygon)) > 127] = tx.PAVING
    roads = [(st, ln) for st, ln in zip(net.streets, net.lines) if st.highway != "footway"]
    paths = [(st, ln) for st, ln in zip(net.streets, net.lines) if st.highway == "footway"]
    mat[gc.raster(unary_union([ln.buffer(st.half_extent_m) for st, ln in roads])) > 127] = tx.SIDEWALK
    if paths:
        mat[gc.raster(unary_union([ln.buffer(st.width_m / 2) for st, ln in paths])) > 127] = tx.GRAVEL
    road_geom = unary_union([ln.buffer(st.width_m / 2) for st, ln in roads])
    road_mask = gc.raster(road_geom)
    kerb = cv2.dilate(road_mask, np.ones((3, 3), np.uint8), iterations=max(1, int(round(0.15 * ppm)))) & ~road_mask
    mat[kerb > 127] = tx.KERB
    mat[road_mask > 127] = tx.ASPHALT
    img = tx.ground_materials(rng, mat, ppm)
    # repairs: patches of fresher, darker asphalt
    for _ in range(int(net.total_length_m / 25)):
        x, y = int(rng.integers(0, W)), int(rng.integers(0, H))
        w_, h_ = int(rng.uniform(1, 5) * ppm), int(rng.uniform(1, 4) * ppm)
        sub = img[y:y + h_, x:x + w_]
        sub[road_mask[y:y + h_, x:x + w_] > 127] *= np.float32(rng.uniform(0.65, 0.85))

    # markings: white, worn (drawn on a separate layer, then blended by a wear noise)
    mark = np.zeros((H, W), np.float32)
    for si, (st, ln) in enumerate(roads):
        others = unary_union([l2.buffer(s2.width_m / 2 + 1.0) for sj, (s2, l2) in enumerate(roads) if sj != si])
        pl = np.asarray(ln.coords)
        seg_len = np.linalg.norm(np.diff(pl, axis=0), axis=1)
        offsets = [0.0] if st.highway != "primary" else [-st.width_m / 4, st.width_m / 4]
        dash, gap = (3.0, 6.0) if st.highway != "primary" else (6.0, 6.0)
        for k, L in enumerate(seg_len):
            u = (pl[k + 1] - pl[k]) / L
            nrm = np.array([-u[1], u[0]])
            for off in offsets:
                s = float(rng.uniform(0, gap))
                while s < L:
                    a = pl[k] + u * s + nrm * off
                    b = pl[k] + u * min(s + dash, L) + nrm * off
                    if not (others.contains(Point(*a)) or others.contains(Point(*b))):
                        gc.line(mark, a, b, 0.12, 1.0)
                    s += dash + gap
            if st.highway == "primary":  # solid double centre line
                for off in (-0.1, 0.1):
                    a, b = pl[k] + nrm * off, pl[k + 1] + nrm * off
                    # clipped to where no other street crosses
                    seg = [pl[k] + u * t + nrm * off for t in np.arange(0, L, 0.5)]
                    run = []
                    for q in seg + [b]:
                        if others.contains(Point(*q)):
                            if len(run) > 1:
                                gc.line(mark, run[0], run[-1], 0.1, 1.0)
                            run = []
                        else:
                            run.append(q)
                    if len(run) > 1:
                        gc.line(mark, run[0], run[-1], 0.1, 1.0)
        # zebra crossings at some street ends
        for end in (0, -1):
            if rng.random() > 0.5:
                continue
            P = pl[end]
            Q = pl[1] if end == 0 else pl[-2]
            u = (Q - P) / np.linalg.norm(Q - P)
            nrm = np.array([-u[1], u[0]])
            # first point along the street clear of the crossing street
            d = next((t for t in np.arange(2.0, 20.0, 0.5) if not others.contains(Point(*(P + u * t)))), None)
            if d is None:
                continue
            c0 = P + u * (d + 0.5)
            for t in np.arange(-st.width_m / 2 + 0.5, st.width_m / 2 - 0.4, 1.0):
                gc.line(mark, c0 + nrm * (t + 0.25), c0 + nrm * (t + 0.25) + u * 3.0, 0.5, 1.0)
    wear = 0.55 + 0.45 * tx.value_noise(rng, H, W, 0.5 * ppm)
    a = (mark * wear)[..., None]
    img = img * (1 - a) + np.float32([235, 235, 228]) * a
    # manhole covers on the carriageways
    for _ in range(int(net.total_length_m / 30)):
        for _try in range(10):
            x, y = int(rng.integers(0, W)), int(rng.integers(0, H))
            if road_mask[y, x] > 127:
                r = max(2, int(0.32 * ppm))
                cv2.circle(img, (x, y), r, (58.0, 56.0, 54.0), -1, cv2.LINE_AA)
                cv2.circle(img, (x, y), r, (100.0, 98.0, 95.0), max(1, int(0.05 * ppm)), cv2.LINE_AA)
                for k in range(-r + 2, r - 1, max(2, int(0.1 * ppm))):
                    cv2.line(img, (x - r + 2, y + k), (x + r - 2, y + k), (80.0, 78.0, 75.0), 1)
                break
    # leaves, gum and stains everywhere
    for _ in range(int(W * H / (ppm * ppm) / 8)):
        x, y = int(rng.integers(0, W)), int(rng.integers(0, H))
        r = max(1, int(rng.uniform(0.05, 0.3) * ppm))
        f = float(rng.uniform(0.7, 0.9))
        cv2.circle(img, (x, y), r, tuple(float(v) for v in img[y, x] * f), -1)
    img += rng.normal(0, 3, (H, W, 1)).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8), gc


def _ground_tiles(img: np.ndarray, gc: _GroundCanvas, name: str, tile_px: int = GROUND_TILE_PX,
                  grid_m: float | None = None) -> list[MeshPart]:
    """Split the ground image into quads (grids of ``grid_m`` cells) sharing one texel row/column at every seam."""
    H, W = img.shape[:2]
    parts = []
    step = tile_px - 1
    for r0 in range(0, H - 1, step):
        for c0 in range(0, W - 1, step):
            r1, c1 = min(r0 + step, H - 1), min(c0 + step, W - 1)
            tex = np.ascontiguousarray(img[r0:r1 + 1, c0:c1 + 1])
            th, tw = tex.shape[:2]
            # geometry from the centre of texel (r0, c0) to the centre of texel (r1, c1)
            xa, xb = gc.x0 + (c0 + 0.5) / gc.ppm, gc.x0 + (c1 + 0.5) / gc.ppm
            yb, ya = gc.y1 - (r0 + 0.5) / gc.ppm, gc.y1 - (r1 + 0.5) / gc.ppm
            u0, u1 = 0.5 / tw, 1 - 0.5 / tw
            v0, v1 = 0.5 / th, 1 - 0.5 / th
            pb = PartBuilder(0)
            corners = [[xa, ya, 0], [xb, ya, 0], [xb, yb, 0], [xa, yb, 0]]
            if grid_m is None:
                pb.quad(corners, (u0, v0, u1, v1))
            else:
                pb.grid(corners, (u0, v0, u1, v1), district.grid_steps(xb - xa, grid_m),
                        district.grid_steps(yb - ya, grid_m))
            parts.append(pb.build(f"{name}_r{r0 // step}c{c0 // step}", tex))
    return parts


def ground_extent(gc: _GroundCanvas) -> tuple[np.ndarray, np.ndarray]:
    """(inner lo, inner hi) of the full-resolution ground (texel centres of the outer texels)."""
    lo = np.array([gc.x0 + 0.5 / gc.ppm, gc.y1 - (gc.H - 0.5) / gc.ppm])
    hi = np.array([gc.x0 + (gc.W - 0.5) / gc.ppm, gc.y1 - 0.5 / gc.ppm])
    return lo, hi


def _field_ring(lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Four coarse quads around the inner ground: (name, corners (4, 3), texture)."""
    m = OUTER_MARGIN_M
    strips = {
        "field_s": (lo[0] - m, lo[1] - m, hi[0] + m, lo[1]),
        "field_n": (lo[0] - m, hi[1], hi[0] + m, hi[1] + m),
        "field_w": (lo[0] - m, lo[1], lo[0], hi[1]),
        "field_e": (hi[0], lo[1], hi[0] + m, hi[1]),
    }
    out = []
    for name, (x0, y0, x1, y1) in strips.items():
        w, h = int(np.ceil((x1 - x0) * FIELD_PPM)), int(np.ceil((y1 - y0) * FIELD_PPM))
        tex = np.clip(tx.grass(rng, h, w, FIELD_PPM) * 0.95, 0, 255).astype(np.uint8)
        out.append((name, np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], float), tex))
    return out


# ---------------------------------------------------------------------------- the city
def build_city(p: CityParams) -> City:
    """Layout, query scene and map scene for ``p`` (deterministic for ``p.seed``)."""
    t0 = time.perf_counter()
    layout = make_layout(p)
    t_layout = time.perf_counter() - t0
    map_rng = stage_rng(p.seed, "map")
    q_parts: list[MeshPart] = []
    m_parts: list[MeshPart] = []

    def add(pb: PartBuilder | None, name: str, tex: np.ndarray, in_map: bool = True, map_scale: float | None = None):
        if pb is None:
            return
        part = pb.build(name, tex)
        if part is None:
            return
        q_parts.append(part)
        if in_map:
            scale = p.map_texture_scale if map_scale is None else map_scale
            m_parts.append(MeshPart(name, part.vertices, part.faces, uv=part.uv,
                                    texture=degrade_texture(tex, scale, p.map_blur_px, map_rng),
                                    face_labels=part.face_labels if p.artefacts else None))

    t0 = time.perf_counter()
    details = PartBuilder(7)
    det_imgs = [_detail_texture(stage_rng(p.seed, "textures", 10_000 + i), b.style.accent)
                for i, b in enumerate(layout.buildings)]
    det_atlas, det_rects = grid_atlas(det_imgs, 16) if det_imgs else (np.zeros((4, 4, 3), np.uint8), [])
    tex_px = 0
    for i, b in enumerate(layout.buildings):
        pb, atlas = _building_parts(b, i, p, details, det_rects[i])
        tex_px += atlas.shape[0] * atlas.shape[1]
        add(pb, f"building_{i:03d}", atlas)
    add(details, "details", det_atlas, in_map=False)
    t_buildings = time.perf_counter() - t0

    t0 = time.perf_counter()
    grng = stage_rng(p.seed, "textures", 20_000)
    gimg, gc = _ground_image(layout, p, grng)
    tex_px += gimg.shape[0] * gimg.shape[1]
    ground_gain = map_rng.normal(1.0, 0.03, 3)  # one for all tiles: a seam would be a false edge
    dense = p.detail_m is not None  # a district: ground tiles of one export tile each, as grids
    tile_px = int(round(district.CELL_M * p.ground_ppm)) + 1 if dense else GROUND_TILE_PX
    for part in _ground_tiles(gimg, gc, "ground", tile_px, p.detail_m):
        q_parts.append(part)
        m_parts.append(MeshPart(part.name, part.vertices, part.faces, uv=part.uv,
                                texture=degrade_texture(part.texture, min(1.0, p.map_texture_scale * 1.5),
                                                        p.map_blur_px, map_rng, ground_gain),
                                face_labels=part.face_labels if p.artefacts else None))
    lo, hi = ground_extent(gc)
    for name, corners, tex in _field_ring(lo, hi, grng):
        pb = PartBuilder(0)
        rect = (0.5 / tex.shape[1], 0.5 / tex.shape[0], 1 - 0.5 / tex.shape[1], 1 - 0.5 / tex.shape[0])
        if dense:
            size = np.ptp(corners, axis=0)
            pb.grid(corners, rect, *(district.grid_steps(s, district.FIELD_STEP_M) for s in size[:2]))
        else:
            pb.quad(corners, rect)
        add(pb, name, tex, map_scale=1.0)
    t_ground = time.perf_counter() - t0

    t0 = time.perf_counter()
    orng = stage_rng(p.seed, "textures", 30_000)
    if layout.trees:
        pb, atlas = furniture.tree_parts(layout, orng)
        add(pb, "trees", atlas, in_map=not p.artefacts)
        if p.artefacts:  # reconstructed from photos, a tree is a blob (labelled vegetation)
            blobs = district.blob_trees(layout.trees, atlas, stage_rng(p.seed, "map", 1)).build("trees", atlas)
            m_parts.append(MeshPart("trees", blobs.vertices, blobs.faces, uv=blobs.uv, face_labels=blobs.face_labels,
                                    texture=degrade_texture(atlas, p.map_texture_scale, p.map_blur_px, map_rng)))
    if layout.lights:
        pb, atlas = furniture.pole_parts(layout.lights, orng)
        add(pb, "street_lights", atlas, map_scale=1.0)
    cars = furniture.car_parts(layout, orng)
    if cars:
        add(cars[0], "cars", cars[1], in_map=False)
    peds = furniture.pedestrian_parts(layout, orng)
    if peds:
        add(peds[0], "pedestrians", peds[1], in_map=False)
    if layout.small_poles:
        pb, atlas = furniture.pole_parts(layout.small_poles, orng, label=7)
        add(pb, "street_furniture", atlas, in_map=False)
    t_objects = time.perf_counter() - t0

    if p.artefacts:
        m_parts = district.photogrammetry(m_parts, layout.buildings, stage_rng(p.seed, "map", 2))
    if dense:  # parts no larger than an export tile, so that a streamed scene loads only what is near
        q_parts = [s for part in q_parts for s in district.split_by_cells(part)]
        m_parts = [s for part in m_parts for s in district.split_by_cells(part)]
    origin = np.asarray(p.origin, np.float64)
    query_scene = MeshScene(q_parts, origin=origin, crs=p.crs, label_names=dict(CITY_LABELS))
    map_scene = MeshScene(m_parts, origin=origin, crs=p.crs, label_names=dict(CITY_LABELS))
    stats = {
        "buildings": len(layout.buildings), "trees": len(layout.trees), "street_lights": len(layout.lights),
        "cars": len(layout.cars), "pedestrians": len(layout.pedestrians), "street_furniture": len(layout.small_poles),
        "streets": len(layout.network.streets), "street_length_m": round(layout.network.total_length_m, 1),
        "query_scene": _scene_stats(query_scene), "map_scene": _scene_stats(map_scene),
        "seconds": {"layout": round(t_layout, 2), "buildings": round(t_buildings, 2), "ground": round(t_ground, 2),
                    "objects": round(t_objects, 2)},
    }
    stats["query_scene"]["texture_megapixels_buildings_ground"] = round(tex_px / 1e6, 2)
    return City(p, layout, query_scene, map_scene, stats)


def _scene_stats(scene: MeshScene) -> dict:
    tex = [pt.texture for pt in scene.parts if pt.texture is not None]
    return {"parts": len(scene.parts), "triangles": int(scene.n_faces),
            "texture_megapixels": round(sum(t.shape[0] * t.shape[1] for t in tex) / 1e6, 2),
            "largest_texture": list(max((t.shape[:2] for t in tex), key=lambda s: s[0] * s[1])) if tex else None}

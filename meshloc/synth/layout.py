"""The plan of the synthetic city: streets, blocks, building footprints and street furniture.

Local frame: metres, x east, y north, the city centred on (0, 0), ground at z = 0.

- Streets run on a ``size x size`` block grid whose block sizes are drawn independently and
  whose intersections are jittered by about a metre, so no street is perfectly straight and
  no two blocks are equal. With ``size >= 2`` one corner block is cut by a diagonal
  residential street (corner to corner, so it meets the grid at existing intersections) and
  another block is a park crossed by a curved footway, whose ends split the bordering
  streets at their midpoints. One interior north-south street is a primary road.
- Blocks are lined with buildings: lots walk along each block edge behind the sidewalk
  (terraced: no gaps; detached: gaps and set-backs), so the block interior is a courtyard.
- Street furniture: trees and street lights (in both scenes); parked and moving cars,
  pedestrians, bollards and sign posts are *occluders* (query scene only).

Why this module is long: it is one generator whose steps feed each other in a fixed seeded
order (grid -> streets -> blocks -> lots -> furniture); splitting it would only pass the
half-built layout and its random generator from file to file.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import unary_union

from meshloc.synth.params import CityParams, stage_rng
from meshloc.synth.textures import FacadeStyle, random_style

STREET_NAMES_NS = ("Linden", "Garten", "Mühlen", "Kastanien", "Birken", "Ahorn", "Eichen", "Buchen")
STREET_NAMES_EW = ("Schul", "Kirch", "Berg", "Wiesen", "Feld", "Bahnhof", "Brunnen", "Markt")


@dataclass(frozen=True)
class Street:
    """One OSM way: its node ids in order, carriageway width and sidewalk width per side."""

    name: str
    highway: str
    nodes: tuple[int, ...]
    width_m: float
    sidewalk_m: float

    @property
    def half_extent_m(self) -> float:
        """Centreline to the back of the sidewalk."""
        return self.width_m / 2 + self.sidewalk_m


@dataclass(eq=False)
class StreetNetwork:
    node_xy: dict[int, np.ndarray]  # id -> (2,) float64 local xy
    streets: list[Street]

    def polyline(self, street: Street) -> np.ndarray:
        return np.array([self.node_xy[n] for n in street.nodes], dtype=np.float64)

    @cached_property
    def lines(self) -> list[LineString]:
        return [LineString(self.polyline(s)) for s in self.streets]

    @cached_property
    def centrelines(self):
        return unary_union(self.lines)

    @cached_property
    def carriageways(self):
        return unary_union([ln.buffer(s.width_m / 2) for ln, s in zip(self.lines, self.streets)])

    @cached_property
    def street_area(self):
        """Carriageways and sidewalks: the public space between the buildings' fronts."""
        return unary_union([ln.buffer(s.half_extent_m) for ln, s in zip(self.lines, self.streets)])

    def distance_to_centreline(self, xy: np.ndarray) -> np.ndarray:
        pts = shapely.points(np.asarray(xy, np.float64).reshape(-1, 2))
        return shapely.distance(pts, self.centrelines)

    @property
    def total_length_m(self) -> float:
        return float(sum(ln.length for ln in self.lines))


@dataclass(eq=False)
class Building:
    footprint: np.ndarray  # (N, 2) float64, counter-clockwise seen from above
    height: float
    wall_kinds: tuple[str, ...]  # per wall k (footprint[k] -> footprint[k+1]): front/back/side
    style: FacadeStyle
    block: int

    @cached_property
    def polygon(self) -> Polygon:
        return Polygon(self.footprint)


@dataclass(frozen=True)
class Block:
    polygon: np.ndarray  # (N, 2) counter-clockwise corners (intersection nodes)
    edge_streets: tuple[int, ...]  # street index along edge k (corner k -> k+1)
    kind: str  # "buildings" or "park"
    courtyard: str  # "paving" or "grass"
    detached: bool


@dataclass(frozen=True)
class Tree:
    xy: tuple[float, float]
    trunk_h: float
    trunk_r: float
    crown_r: float
    crown_h: float
    conifer: bool


@dataclass(frozen=True)
class Pole:
    xy: tuple[float, float]
    height: float
    kind: str  # "light", "sign", "bollard", "bin"
    heading: float  # radians, the direction the arm / sign faces (math angle from +x)


@dataclass(frozen=True)
class Car:
    xy: tuple[float, float]
    heading: float  # radians, math angle of the car's forward axis from +x
    length: float
    width: float
    height: float
    color: tuple[float, float, float]


@dataclass(frozen=True)
class Pedestrian:
    xy: tuple[float, float]
    height: float
    radius: float
    top: tuple[float, float, float]
    legs: tuple[float, float, float]


@dataclass(eq=False)
class CityLayout:
    network: StreetNetwork
    blocks: list[Block]
    buildings: list[Building]
    trees: list[Tree]
    lights: list[Pole]
    cars: list[Car] = field(default_factory=list)  # occluders, query scene only
    pedestrians: list[Pedestrian] = field(default_factory=list)
    small_poles: list[Pole] = field(default_factory=list)

    @cached_property
    def city_bounds(self) -> np.ndarray:
        """(2, 2) [[xmin, ymin], [xmax, ymax]] of the streets and sidewalks."""
        b = self.network.street_area.bounds
        return np.array([[b[0], b[1]], [b[2], b[3]]])

    @cached_property
    def building_area(self):
        return unary_union([b.polygon for b in self.buildings]) if self.buildings else Polygon()

    @cached_property
    def static_obstacles(self):
        """Where a standing person cannot be in the *map* scene: buildings, trunks, poles."""
        geoms = [b.polygon.buffer(0.4) for b in self.buildings]
        geoms += [Point(t.xy).buffer(t.trunk_r + 0.4) for t in self.trees]
        geoms += [Point(p.xy).buffer(0.4) for p in self.lights]
        return unary_union(geoms)

    @cached_property
    def obstacles(self):
        """Where a standing person cannot be in the *query* scene (adds the occluders)."""
        geoms = [self.static_obstacles]
        geoms += [_car_polygon(c).buffer(0.4) for c in self.cars]
        geoms += [Point(p.xy).buffer(p.radius + 0.35) for p in self.pedestrians]
        geoms += [Point(p.xy).buffer(0.4) for p in self.small_poles]
        return unary_union(geoms)

    def park_blocks(self) -> list[Block]:
        return [b for b in self.blocks if b.kind == "park"]


# ---------------------------------------------------------------------------- helpers
def _ccw(poly: np.ndarray) -> np.ndarray:
    x, y = poly[:, 0], poly[:, 1]
    area2 = float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    return poly if area2 > 0 else poly[::-1].copy()


def _car_polygon(c: Car) -> Polygon:
    return Polygon(box_corners(c.xy, c.length, c.width, c.heading))


def box_corners(xy, length: float, width: float, heading: float) -> np.ndarray:
    """(4, 2) counter-clockwise corners of a rectangle centred at xy, long axis along heading."""
    u = np.array([np.cos(heading), np.sin(heading)])
    n = np.array([-u[1], u[0]])
    c = np.asarray(xy, np.float64)
    hl, hw = length / 2, width / 2
    return np.array([c - u * hl - n * hw, c + u * hl - n * hw, c + u * hl + n * hw, c - u * hl + n * hw])


def _walk(polyline: np.ndarray, step: float, start: float, rng: np.random.Generator | None = None,
          jitter: float = 0.0):
    """(point, unit tangent) every ``step`` metres along a polyline, starting ``start`` in."""
    seg = np.diff(polyline, axis=0)
    lens = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(lens)])
    s = start
    while s < cum[-1]:
        k = min(int(np.searchsorted(cum, s, side="right") - 1), len(seg) - 1)
        u = seg[k] / max(lens[k], 1e-9)
        yield polyline[k] + u * (s - cum[k]), u
        s += step + (0.0 if rng is None else rng.uniform(-jitter, jitter))


# ---------------------------------------------------------------------------- streets
def _make_network(p: CityParams, rng: np.random.Generator):
    M = p.size
    n_lines = M + 1

    def street_kind(i: int, axis: str) -> tuple[str, float, float]:
        if axis == "ns" and M >= 2 and i == M // 2:
            return "primary", float(rng.uniform(11.0, 13.0)), float(rng.uniform(3.2, 4.0))
        return "residential", float(rng.uniform(7.0, 9.0)), float(rng.uniform(2.2, 3.2))

    ns = [street_kind(i, "ns") for i in range(n_lines)]
    ew = [street_kind(j, "ew") for j in range(n_lines)]
    bx = rng.uniform(*p.block_m, M)
    by = rng.uniform(*p.block_m, M)
    xs, ys = [0.0], [0.0]
    for i in range(M):
        xs.append(xs[-1] + bx[i] + ns[i][1] / 2 + ns[i][2] + ns[i + 1][1] / 2 + ns[i + 1][2])
        ys.append(ys[-1] + by[i] + ew[i][1] / 2 + ew[i][2] + ew[i + 1][1] / 2 + ew[i + 1][2])
    xs, ys = np.array(xs) - (xs[0] + xs[-1]) / 2, np.array(ys) - (ys[0] + ys[-1]) / 2
    jit = np.clip(rng.normal(0, 1.0, (n_lines, n_lines, 2)), -2.0, 2.0)

    def nid(i: int, j: int) -> int:
        return 1 + j * n_lines + i

    node_xy = {nid(i, j): np.array([xs[i] + jit[i, j, 0], ys[j] + jit[i, j, 1]])
               for j in range(n_lines) for i in range(n_lines)}
    next_id = n_lines * n_lines + 1
    streets_nodes = []  # mutable node lists, to insert midpoint nodes
    meta = []
    for i in range(n_lines):
        streets_nodes.append([nid(i, j) for j in range(n_lines)])
        meta.append((f"{STREET_NAMES_NS[i % len(STREET_NAMES_NS)]}straße", *ns[i]))
    for j in range(n_lines):
        streets_nodes.append([nid(i, j) for i in range(n_lines)])
        meta.append((f"{STREET_NAMES_EW[j % len(STREET_NAMES_EW)]}weg", *ew[j]))

    def ns_street(i: int) -> int:
        return i

    def ew_street(j: int) -> int:
        return n_lines + j

    blocks_ij = [(bi, bj) for bj in range(M) for bi in range(M)]
    diag_block = park_block = None
    if M >= 2:
        corners = [(0, 0), (M - 1, 0), (0, M - 1), (M - 1, M - 1)]
        diag_block = corners[int(rng.integers(4))]
        others = [b for b in blocks_ij if b != diag_block]
        park_block = others[int(rng.integers(len(others)))]
    diag_street = None
    diag_dir = 0
    if diag_block is not None:
        bi, bj = diag_block
        diag_dir = int(rng.integers(2))
        a, b = ((nid(bi, bj), nid(bi + 1, bj + 1)) if diag_dir == 0 else (nid(bi + 1, bj), nid(bi, bj + 1)))
        streets_nodes.append([a, b])
        meta.append(("Querallee", "residential", float(rng.uniform(6.5, 7.5)), float(rng.uniform(1.8, 2.4))))
        diag_street = len(streets_nodes) - 1
    if park_block is not None:
        bi, bj = park_block
        across_x = bool(rng.random() < 0.5)
        # the footway's ends split the two bordering streets at their midpoints
        if across_x:  # west edge (street ns bi) to east edge (street ns bi+1)
            ends = [(ns_street(bi), nid(bi, bj), nid(bi, bj + 1)), (ns_street(bi + 1), nid(bi + 1, bj), nid(bi + 1, bj + 1))]
        else:  # south edge (street ew bj) to north edge (street ew bj+1)
            ends = [(ew_street(bj), nid(bi, bj), nid(bi + 1, bj)), (ew_street(bj + 1), nid(bi, bj + 1), nid(bi + 1, bj + 1))]
        end_ids = []
        for s_idx, na, nb in ends:
            mid = (node_xy[na] + node_xy[nb]) / 2
            node_xy[next_id] = mid
            lst = streets_nodes[s_idx]
            lst.insert(lst.index(nb), next_id)
            end_ids.append(next_id)
            next_id += 1
        p0, p3 = node_xy[end_ids[0]], node_xy[end_ids[1]]
        d = p3 - p0
        perp = np.array([-d[1], d[0]]) / np.linalg.norm(d)
        bend = float(rng.uniform(5.0, 9.0)) * (1 if rng.random() < 0.5 else -1)
        p1, p2 = p0 + d / 3 + perp * bend, p0 + 2 * d / 3 - perp * bend
        ids = [end_ids[0]]
        n_seg = 10
        for k in range(1, n_seg):
            t = k / n_seg
            q = (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t ** 2 * p2 + t ** 3 * p3
            node_xy[next_id] = q
            ids.append(next_id)
            next_id += 1
        ids.append(end_ids[1])
        streets_nodes.append(ids)
        meta.append(("Parkweg", "footway", 2.8, 0.0))
    streets = [Street(name, hw, tuple(nodes), w, s) for nodes, (name, hw, w, s) in zip(streets_nodes, meta)]
    net = StreetNetwork(dict(sorted(node_xy.items())), streets)

    blocks: list[tuple[np.ndarray, tuple[int, ...], str]] = []
    for bi, bj in blocks_ij:
        c = [nid(bi, bj), nid(bi + 1, bj), nid(bi + 1, bj + 1), nid(bi, bj + 1)]
        edges = [ew_street(bj), ns_street(bi + 1), ew_street(bj + 1), ns_street(bi)]
        kind = "park" if (bi, bj) == park_block else "buildings"
        if (bi, bj) == diag_block:  # two triangles on either side of the diagonal street
            if diag_dir == 0:  # c0 -> c2
                tris = [([c[0], c[1], c[2]], (edges[0], edges[1], diag_street)),
                        ([c[0], c[2], c[3]], (diag_street, edges[2], edges[3]))]
            else:  # c1 -> c3
                tris = [([c[0], c[1], c[3]], (edges[0], diag_street, edges[3])),
                        ([c[1], c[2], c[3]], (edges[1], edges[2], diag_street))]
            for ids, e in tris:
                blocks.append((np.array([net.node_xy[n] for n in ids]), e, kind))
        else:
            blocks.append((np.array([net.node_xy[n] for n in c]), tuple(edges), kind))
    return net, blocks


# ---------------------------------------------------------------------------- buildings
def _building_height(rng: np.random.Generator, style: FacadeStyle, target: float, p: CityParams) -> float:
    lo, hi = p.height_m
    parapet = 0.6
    n = max(1, int(round((target - style.ground_h - parapet) / style.floor_h)))
    h = style.ground_h + n * style.floor_h + parapet
    while h > hi and n > 1:
        n -= 1
        h = style.ground_h + n * style.floor_h + parapet
    return float(np.clip(h, lo, hi))


def _place_buildings(net: StreetNetwork, blocks: list[Block], p: CityParams, rng: np.random.Generator) -> list[Building]:
    out: list[Building] = []
    street_area = net.street_area
    for bidx, blk in enumerate(blocks):
        if blk.kind != "buildings":
            continue
        buildable = Polygon(blk.polygon).difference(street_area)
        if buildable.is_empty:
            continue
        inner = buildable.buffer(-0.05)
        base_h = float(rng.uniform(9.0, 21.0))
        placed: list[Polygon] = []
        poly = blk.polygon
        for k in range(len(poly)):
            a, b = poly[k], poly[(k + 1) % len(poly)]
            L = float(np.linalg.norm(b - a))
            if L < 8:
                continue
            u = (b - a) / L
            n = np.array([-u[1], u[0]])  # inward: the polygon is counter-clockwise
            st = net.streets[blk.edge_streets[k]]

            def lot(s0: float, w: float, d0: float, depth: float) -> Polygon:
                q0, q1 = a + u * s0 + n * d0, a + u * (s0 + w) + n * d0
                return Polygon([q0, q1, q1 + n * depth, q0 + n * depth])

            def draw() -> tuple[float, float, float, float]:
                if blk.detached:
                    return (float(rng.uniform(10.0, 18.0)), float(rng.uniform(9.0, 14.0)),
                            float(rng.uniform(1.0, 4.0)), float(rng.uniform(2.5, 6.0)))
                return (float(rng.uniform(7.0, 16.0)), float(rng.uniform(7.0, 11.0)),
                        0.0 if rng.random() < 0.8 else float(rng.uniform(0.5, 2.0)),
                        0.0 if rng.random() < 0.85 else float(rng.uniform(1.0, 3.0)))

            # the usable stretch of the building line: where it runs inside the buildable area
            d_line = st.half_extent_m + 0.1  # 10 cm: clear of the sidewalk's edge
            front = LineString([a + n * d_line, b + n * d_line]).intersection(inner)
            if front.is_empty or front.length < 5.0:
                continue
            proj = [float(np.dot(np.asarray(c) - a, u)) for g in getattr(front, "geoms", [front]) for c in g.coords]
            s, s_end = min(proj) + 0.05, max(proj) - 0.05
            width, depth, setback, gap = draw()
            while s_end - s >= 5.0:
                w = min(width, s_end - s)
                if s_end - s - w < 5.0 and s_end - s <= 20.0:
                    w = s_end - s  # take the remainder: no sliver that no building could fill
                pg = lot(s, w, d_line + setback, depth)
                if pg.within(inner) and not any(pg.intersection(o).area > 0.05 for o in placed):
                    placed.append(pg)
                    style = random_style(rng, base_h)
                    target = float(rng.uniform(22.0, 30.0)) if rng.random() < 0.1 else base_h + float(rng.normal(0, 4.0))
                    h = _building_height(rng, style, target, p)
                    out.append(Building(_ccw(np.asarray(pg.exterior.coords)[:4]), h, ("front", "side", "back", "side"),
                                        style, bidx))
                    s += w + gap
                    width, depth, setback, gap = draw()
                else:
                    s += 0.5  # blocked (a corner building of the previous edge): slide along
    # a wall whose outside is public space shows shops/doors, whatever its role in its lot
    for b in out:
        kinds = list(b.wall_kinds)
        fp = b.footprint
        for k in range(len(fp)):
            a, c = fp[k], fp[(k + 1) % len(fp)]
            e = c - a
            out_n = np.array([e[1], -e[0]]) / max(np.linalg.norm(e), 1e-9)
            probe = Point(*((a + c) / 2 + out_n * 2.5))
            if kinds[k] == "side" and street_area.contains(probe):
                kinds[k] = "front"
        b.wall_kinds = tuple(kinds)
    return out


# ---------------------------------------------------------------------------- furniture
def _place_furniture(net: StreetNetwork, blocks: list[Block], buildings: list[Building], rng: np.random.Generator):
    trees: list[Tree] = []
    lights: list[Pole] = []
    bld = unary_union([b.polygon for b in buildings]) if buildings else Polygon()
    carriage = net.carriageways

    def free(xy, clear_bld: float, clear_road: float, others, clear_other: float) -> bool:
        pt = Point(*xy)
        if bld.distance(pt) < clear_bld or carriage.distance(pt) < clear_road:
            return False
        return all(np.hypot(xy[0] - o[0], xy[1] - o[1]) >= clear_other for o in others)

    def new_tree(xy) -> Tree:
        conifer = bool(rng.random() < 0.2)
        return Tree((float(xy[0]), float(xy[1])), float(rng.uniform(2.4, 3.4)), float(rng.uniform(0.12, 0.22)),
                    float(rng.uniform(1.6, 3.0)), float(rng.uniform(2.5, 5.0)), conifer)

    for st, line in zip(net.streets, net.lines):
        if st.highway == "footway" or st.sidewalk_m < 2.0:
            continue
        pl = np.asarray(line.coords)
        if rng.random() < 0.5:  # a tree-lined street
            sides = [1, -1] if rng.random() < 0.4 else [1 if rng.random() < 0.5 else -1]
            for side in sides:
                for pt, u in _walk(pl, float(rng.uniform(10.0, 15.0)), float(rng.uniform(3, 8)), rng, 1.5):
                    xy = pt + side * np.array([-u[1], u[0]]) * (st.width_m / 2 + 0.9)
                    if free(xy, 1.8, 0.5, [t.xy for t in trees], 4.0):
                        trees.append(new_tree(xy))
        side = 1 if rng.random() < 0.5 else -1
        for pt, u in _walk(pl, float(rng.uniform(20.0, 26.0)), float(rng.uniform(4, 10)), rng, 2.0):
            xy = pt + side * np.array([-u[1], u[0]]) * (st.width_m / 2 + 0.45)
            if free(xy, 1.0, 0.3, [t.xy for t in trees] + [q.xy for q in lights], 2.5):
                lights.append(Pole((float(xy[0]), float(xy[1])), float(rng.uniform(6.0, 8.0)), "light",
                                   float(np.arctan2(-side * u[0], side * u[1]))))  # arm over the road
            side = -side if rng.random() < 0.5 else side

    footways = [ln for ln, s in zip(net.lines, net.streets) if s.highway == "footway"]
    for blk in blocks:
        area = Polygon(blk.polygon).difference(net.street_area)
        if area.is_empty:
            continue
        minx, miny, maxx, maxy = area.bounds
        n_want = int(rng.integers(4, 8)) if blk.kind == "park" else int(rng.integers(0, 3))
        for _ in range(n_want * 15):
            if n_want == 0:
                break
            xy = (float(rng.uniform(minx, maxx)), float(rng.uniform(miny, maxy)))
            pt = Point(*xy)
            if not area.buffer(-1.5).contains(pt):
                continue
            if any(f.distance(pt) < 2.8 for f in footways):
                continue
            if free(xy, 3.0, 2.0, [t.xy for t in trees], 4.5):
                trees.append(new_tree(xy))
                n_want -= 1
    return trees, lights


def _place_occluders(net: StreetNetwork, buildings: list[Building], trees: list[Tree], lights: list[Pole],
                     rng: np.random.Generator):
    """Cars, pedestrians, bollards and sign posts: only the query scene has them."""
    cars: list[Car] = []
    peds: list[Pedestrian] = []
    smalls: list[Pole] = []
    bld = unary_union([b.polygon for b in buildings]) if buildings else Polygon()
    fixed = [t.xy for t in trees] + [q.xy for q in lights]
    car_colors = [(200, 200, 205), (30, 30, 32), (150, 20, 25), (20, 50, 120), (120, 125, 130), (240, 240, 240),
                  (60, 90, 60), (180, 150, 60)]
    for si, (st, line) in enumerate(zip(net.streets, net.lines)):
        if st.highway == "footway":
            continue
        others = unary_union([ln.buffer(s.width_m / 2 + 3.0) for k, (ln, s) in enumerate(zip(net.lines, net.streets))
                              if k != si and s.highway != "footway"])
        pl = np.asarray(line.coords)
        occupied: list[Polygon] = []
        for side in (1, -1):
            lateral = st.width_m / 2 - 1.1
            for pt, u in _walk(pl, float(rng.uniform(5.5, 7.0)), float(rng.uniform(2, 6)), rng, 0.5):
                if rng.random() > 0.35:
                    continue
                nrm = np.array([-u[1], u[0]])
                xy = pt + side * nrm * lateral
                heading = float(np.arctan2(u[1], u[0]) + (0 if side > 0 else np.pi) + rng.normal(0, 0.03))
                car = Car((float(xy[0]), float(xy[1])), heading, float(rng.uniform(3.9, 4.8)),
                          float(rng.uniform(1.7, 1.9)), float(rng.uniform(1.4, 1.7)),
                          tuple(float(c) for c in car_colors[int(rng.integers(len(car_colors)))]))
                pg = _car_polygon(car)
                if pg.intersects(others) or any(pg.distance(o) < 0.5 for o in occupied):
                    continue
                occupied.append(pg)
                cars.append(car)
        for _ in range(int(rng.integers(0, 3))):  # moving traffic in the lanes
            pts = list(_walk(pl, float(rng.uniform(15, 30)), float(rng.uniform(5, 20))))
            if not pts:
                break
            pt, u = pts[int(rng.integers(len(pts)))]
            side = 1 if rng.random() < 0.5 else -1
            xy = pt + side * np.array([-u[1], u[0]]) * st.width_m / 4
            car = Car((float(xy[0]), float(xy[1])), float(np.arctan2(u[1], u[0]) + (0 if side < 0 else np.pi)),
                      float(rng.uniform(4.0, 4.8)), 1.8, float(rng.uniform(1.4, 1.6)),
                      tuple(float(c) for c in car_colors[int(rng.integers(len(car_colors)))]))
            pg = _car_polygon(car)
            if not any(pg.distance(o) < 1.0 for o in occupied):
                occupied.append(pg)
                cars.append(car)
        # pedestrians and small poles on the sidewalks
        for pt, u in _walk(pl, float(rng.uniform(6.0, 10.0)), float(rng.uniform(1, 5)), rng, 3.0):
            nrm = np.array([-u[1], u[0]])
            side = 1 if rng.random() < 0.5 else -1
            r = rng.random()
            if r < 0.45:
                xy = pt + side * nrm * (st.width_m / 2 + float(rng.uniform(0.5, max(0.6, st.sidewalk_m - 0.4))))
                if bld.distance(Point(*xy)) < 0.5 or any(np.hypot(*(np.subtract(xy, o))) < 0.8 for o in fixed):
                    continue
                shirt = [(40, 60, 120), (180, 40, 40), (230, 230, 230), (30, 30, 30), (200, 160, 60), (60, 120, 80)]
                peds.append(Pedestrian((float(xy[0]), float(xy[1])), float(rng.uniform(1.55, 1.95)),
                                       float(rng.uniform(0.18, 0.26)),
                                       tuple(float(c) for c in shirt[int(rng.integers(len(shirt)))]),
                                       tuple(float(c) for c in [(40, 40, 60), (60, 50, 40), (20, 20, 20), (90, 90, 100)][
                                           int(rng.integers(4))])))
                fixed.append(tuple(xy))
            elif r < 0.7:
                xy = pt + side * nrm * (st.width_m / 2 + 0.3)
                if any(np.hypot(*(np.subtract(xy, o))) < 1.0 for o in fixed):
                    continue
                kind = ["bollard", "sign", "bin"][int(rng.integers(3))]
                h = {"bollard": 0.9, "sign": float(rng.uniform(2.2, 2.8)), "bin": 1.0}[kind]
                smalls.append(Pole((float(xy[0]), float(xy[1])), h, kind, float(np.arctan2(u[1], u[0]))))
                fixed.append(tuple(xy))
    return cars, peds, smalls


# ---------------------------------------------------------------------------- entry
def make_layout(p: CityParams) -> CityLayout:
    """The whole plan, deterministic for ``p.seed`` (and independent of ``n_queries``)."""
    rng = stage_rng(p.seed, "layout")
    net, raw_blocks = _make_network(p, rng)
    blocks = [Block(_ccw(poly), edges if _ccw(poly) is poly else tuple(_reverse_edges(edges)), kind,
                    "grass" if rng.random() < 0.35 else "paving", bool(rng.random() < 0.3))
              for poly, edges, kind in raw_blocks]
    buildings = _place_buildings(net, blocks, p, rng)
    trees, lights = _place_furniture(net, blocks, buildings, rng)
    cars, peds, smalls = _place_occluders(net, buildings, trees, lights, stage_rng(p.seed, "objects"))
    return CityLayout(net, blocks, buildings, trees, lights, cars, peds, smalls)


def _reverse_edges(edges: tuple[int, ...]) -> list[int]:
    # reversing corners c0..c{n-1} gives edges (c_{n-1} -> c_{n-2}), ...: edge k becomes n-2-k (mod n)
    n = len(edges)
    return [edges[(n - 2 - k) % n] for k in range(n)]

"""OpenStreetMap roads in the map's local frame, for sampling street-level viewpoints.

``load_roads`` turns an OSM XML file into a :class:`RoadNetwork`: one polyline per physical
road stretch, in local xy metres (``local = crs - origin``), float64.

How the network is built, and why:

1. ``osmnx.graph_from_xml(simplify=False, retain_all=True)``. *Unsimplified*, because the
   class filter must run on single OSM ways: osmnx's simplification merges consecutive ways
   through degree-2 nodes and then stores list-valued attributes (``highway=['primary',
   'footway']``), so a filter applied afterwards can neither keep nor drop the merged edge
   correctly; and a node that is a junction only with a filtered-out footway must *stop*
   being a junction. ``retain_all`` keeps disconnected pieces (an extract cut at its border
   has many).
2. Keep edges whose ``highway`` class is in the preset (``area=yes`` outlines and tunnels
   are left out unless asked for: neither is a line a camera can stand on in open air).
3. ``osmnx.projection.project_graph`` to the map CRS.
4. Deduplicate undirected edges. A two-way street is stored by osmnx as u->v and v->u: the
   same physical road. The key is ``(min(u, v), max(u, v), geometry oriented from the
   smaller node id, rounded to 1 mm)``; a parallel edge between the same nodes with a
   *different* geometry is a different road and is kept. The way id is deliberately not in
   the key: two ways with identical geometry are one physical line (overlapping duplicates
   in OSM) and would otherwise give duplicate viewpoints.
5. Merge chains of edges through nodes of degree 2 whose two edges have the same class
   (what osmnx's simplification does, but after filtering, undirected, class-aware, and
   including rings with no junction at all). Chains are walked from their smaller end node
   id, so the result does not depend on the edge order in the file.
6. Subtract ``origin`` and clip to ``clip_bounds`` (shapely intersection).
"""

from __future__ import annotations

import contextlib
import xml.etree.ElementTree as ET
import xml.sax
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from meshloc.errors import InputError, MeshlocError

_DRIVE = frozenset({
    "motorway", "motorway_link", "trunk", "trunk_link", "primary", "primary_link",
    "secondary", "secondary_link", "tertiary", "tertiary_link", "unclassified",
    "residential", "living_street", "service", "road",
})
# Walkable: everything but motor-only roads (a pavement along a primary road is usually its
# own footway in OSM, but many primaries have none, so they stay).
_NOT_WALK = frozenset({"motorway", "motorway_link", "trunk", "trunk_link", "raceway", "bus_guideway", "busway"})
# Not a physical line today, whatever the preset.
# (an elevator is a vertical link drawn as a short line between floors)
_NOT_ROAD = frozenset({"proposed", "construction", "abandoned", "razed", "disused", "planned", "no", "elevator"})

PRESETS: dict[str, frozenset[str] | None] = {"all": None, "drive": _DRIVE, "walk": None}

_KEY_DECIMALS = 3  # 1 mm: coordinates equal to 1 mm are the same point


class RoadsError(MeshlocError):
    """No road network could be obtained (online download failed or came back empty)."""


@dataclass(eq=False)
class RoadNetwork:
    """Road polylines in the local frame; ``segments[i]`` is one undirected road stretch."""

    segments: list[np.ndarray]  # each (K_i >= 2, 2) float64 local xy
    highway: list[str]  # OSM highway class per segment
    way_ids: list[tuple[int, ...]]  # OSM way ids along each segment, in order
    end_nodes: np.ndarray  # (S, 2) int64 OSM node id at each end, -1 where clipping cut it
    node_ids: np.ndarray  # (M,) int64 junction/end nodes (segment ends that are OSM nodes)
    node_xy: np.ndarray  # (M, 2) float64 local xy of those nodes
    crs: str | None = None
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    source: str | None = None

    def __post_init__(self) -> None:
        self.segments = [np.ascontiguousarray(s, dtype=np.float64).reshape(-1, 2) for s in self.segments]
        self.end_nodes = np.asarray(self.end_nodes, dtype=np.int64).reshape(-1, 2)
        self.node_ids = np.asarray(self.node_ids, dtype=np.int64).reshape(-1)
        self.node_xy = np.asarray(self.node_xy, dtype=np.float64).reshape(-1, 2)
        self.origin = np.asarray(self.origin, dtype=np.float64).reshape(3)
        n = len(self.segments)
        if not (len(self.highway) == len(self.way_ids) == len(self.end_nodes) == n):
            raise ValueError("RoadNetwork: segments, highway, way_ids and end_nodes differ in length")

    def __len__(self) -> int:
        return len(self.segments)

    @property
    def lengths(self) -> np.ndarray:
        """(S,) length of each segment in metres (of the CRS grid)."""
        return np.array([_polyline_length(s) for s in self.segments], dtype=np.float64)

    @property
    def total_length_m(self) -> float:
        return float(self.lengths.sum())

    @property
    def bounds(self) -> np.ndarray:
        """(2, 2) local xy bounding box of all segments."""
        if not self.segments:
            return np.full((2, 2), np.nan)
        pts = np.concatenate(self.segments)
        return np.stack([pts.min(0), pts.max(0)])

    def length_by_class(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for cls, length in zip(self.highway, self.lengths):
            out[cls] = out.get(cls, 0.0) + float(length)
        return dict(sorted(out.items(), key=lambda kv: -kv[1]))


# ---------------------------------------------------------------------------- loading
def load_roads(
    osm_path: str | Path | None,
    crs: str,
    origin=(0.0, 0.0, 0.0),
    preset: str | Iterable[str] = "all",
    clip_bounds: Any = None,
    *,
    online: bool = False,
    include_areas: bool = False,
    include_tunnels: bool = False,
) -> RoadNetwork:
    """Load the OSM roads of ``osm_path`` into the local frame of a map (``crs``, ``origin``).

    ``preset``: ``"all"`` (every highway), ``"drive"``, ``"walk"``, or a set of OSM highway
    classes. ``clip_bounds``: ``[[xmin, ymin], [xmax, ymax]]`` in local xy, or a shapely
    (multi)polygon in local xy, or None. ``online=True`` downloads the roads inside
    ``clip_bounds`` from the Overpass API instead (``osm_path`` must then be None); it is
    never done unless asked for.
    """
    classes = _resolve_preset(preset)
    origin = np.asarray(origin, dtype=np.float64).reshape(-1)
    if origin.shape not in ((2,), (3,)) or not np.all(np.isfinite(origin)):
        raise ValueError(f"origin must be 2 or 3 finite numbers, got {origin.tolist()}")
    origin = np.concatenate([origin, np.zeros(3 - len(origin))])
    if not crs:
        raise ValueError("load_roads needs the map's projected CRS (the map is not georeferenced)")
    clip = _clip_polygon(clip_bounds)

    if online:
        if osm_path is not None:
            raise ValueError("load_roads: give either an OSM file or online=True, not both")
        G = _download(crs, origin, clip, classes)
        source = "overpass"
    else:
        if osm_path is None:
            raise ValueError("load_roads: no OSM file given (pass online=True to download)")
        G = _read_xml(Path(osm_path))
        source = str(osm_path)

    where = source if not online else None
    edges = _filtered_edges(G, classes, include_areas, include_tunnels)
    if not edges:
        raise InputError(where, f"no roads of preset {_preset_name(preset)} in the OSM data")
    H = G.edge_subgraph(edges).copy()
    with _quiet_osmnx() as ox:
        H = ox.projection.project_graph(H, to_crs=crs)

    units = _dedup_undirected(H, edges)
    chains = _merge_chains(units)
    segments, highway, way_ids, end_nodes = [], [], [], []
    for ch in chains:
        segments.append(ch.coords - origin[:2])
        highway.append(ch.highway)
        way_ids.append(ch.way_ids)
        end_nodes.append((ch.u, ch.v))
    if clip is not None:
        segments, highway, way_ids, end_nodes = _clip(segments, highway, way_ids, end_nodes, clip)
        if not segments:
            raise InputError(where, f"no roads of preset {_preset_name(preset)} inside clip_bounds")

    end_arr = np.asarray(end_nodes, dtype=np.int64).reshape(-1, 2)
    node_pos: dict[int, np.ndarray] = {}
    for seg, (u, v) in zip(segments, end_arr):
        if u >= 0:
            node_pos.setdefault(int(u), seg[0])
        if v >= 0:
            node_pos.setdefault(int(v), seg[-1])
    ids = np.array(sorted(node_pos), dtype=np.int64)
    xy = np.array([node_pos[i] for i in ids], dtype=np.float64).reshape(-1, 2)
    return RoadNetwork(segments, highway, way_ids, end_arr, ids, xy, crs=crs, origin=origin, source=source)


def _resolve_preset(preset: str | Iterable[str]) -> frozenset[str] | str:
    """A class set, or the name "all"/"walk" (rules that are not a finite list)."""
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ValueError(f"unknown road preset {preset!r}; expected one of {', '.join(PRESETS)} "
                             "or a set of highway classes")
        return PRESETS[preset] or preset
    classes = frozenset(str(c) for c in preset)
    if not classes:
        raise ValueError("road preset: the set of highway classes is empty")
    return classes


def _preset_name(preset) -> str:
    return repr(preset) if isinstance(preset, str) else "{" + ", ".join(sorted(preset)) + "}"


def _class_ok(cls: str, classes: frozenset[str] | str) -> bool:
    if cls in _NOT_ROAD:
        return False
    if classes == "all":
        return True
    if classes == "walk":
        return cls not in _NOT_WALK
    return cls in classes


def _edge_class(data: dict, classes) -> str | None:
    """The highway class an edge is kept as, or None. osmnx may store a list (merged ways)."""
    hw = data.get("highway")
    if hw is None:
        return None
    for cls in (hw if isinstance(hw, list) else [hw]):
        if _class_ok(str(cls), classes):
            return str(cls)
    return None


def _is_yes(value) -> bool:
    vals = value if isinstance(value, list) else [value]
    return any(v not in (None, "no", False) for v in vals)


def _filtered_edges(G, classes, include_areas: bool, include_tunnels: bool) -> list[tuple]:
    out = []
    for u, v, k, d in G.edges(keys=True, data=True):
        if _edge_class(d, classes) is None:
            continue
        if not include_areas and _is_yes(d.get("area")):
            continue
        if not include_tunnels and _is_yes(d.get("tunnel")):
            continue
        out.append((u, v, k))
    return out


@contextlib.contextmanager
def _quiet_osmnx() -> Iterator[Any]:
    """osmnx with its cache and logging off, restored afterwards (its settings are module state;
    this is not thread-safe, like osmnx itself)."""
    import osmnx as ox

    names = ("use_cache", "log_console", "log_file")
    saved = {n: getattr(ox.settings, n) for n in names}
    try:
        for n in names:
            setattr(ox.settings, n, False)
        yield ox
    finally:
        for n, v in saved.items():
            setattr(ox.settings, n, v)


def read_osm(path: str | Path):
    """Parse an OSM XML file (the networkx graph osmnx gives); InputError naming it when it is not one.

    :func:`load_roads` also needs the map's CRS; this is the check for files alone."""
    return _read_xml(Path(path))


def _read_xml(path: Path):
    if not path.is_file():
        raise InputError(path, "OSM file not found" if not path.exists() else "OSM path is not a file")
    try:
        with _quiet_osmnx() as ox:
            return ox.graph_from_xml(path, simplify=False, retain_all=True)
    except (xml.sax.SAXException, ET.ParseError, UnicodeDecodeError, OSError, EOFError) as e:
        raise InputError(path, f"not a readable OSM XML file ({type(e).__name__}: {_first_line(e)})") from None
    except (ValueError, KeyError, TypeError) as e:
        # osmnx raises these for an XML file without usable nodes/ways (or not OSM at all)
        raise InputError(path, f"no OSM road data in the file ({type(e).__name__}: {_first_line(e)})") from None


def _download(crs: str, origin: np.ndarray, clip, classes):
    """Overpass download of the clip area (explicit opt-in only)."""
    import pyproj

    if clip is None:
        raise ValueError("load_roads(online=True) needs clip_bounds: the area to download")
    xmin, ymin, xmax, ymax = clip.bounds
    tr = pyproj.Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    # points along the edges too: a grid's straight edge is curved in lon/lat, and the box of
    # the corners alone can cut off its bulge
    bbox = tuple(float(v) for v in tr.transform_bounds(xmin + origin[0], ymin + origin[1], xmax + origin[0],
                                                       ymax + origin[1], densify_pts=21))
    flt = '["highway"]' if isinstance(classes, str) else f'["highway"~"^({"|".join(sorted(classes))})$"]'
    try:
        with _quiet_osmnx() as ox:
            return ox.graph_from_bbox(bbox, simplify=False, retain_all=True, truncate_by_edge=True,
                                      custom_filter=flt)
    except Exception as e:  # network errors, empty responses: one clear line, whatever the cause
        raise RoadsError(f"no road network downloaded for lon/lat bbox {np.round(bbox, 6).tolist()}: "
                         f"{type(e).__name__}: {_first_line(e)}") from None


def _first_line(e: BaseException) -> str:
    s = str(e).strip()
    return s.splitlines()[0] if s else "no details"


def _clip_polygon(clip_bounds):
    if clip_bounds is None:
        return None
    import shapely
    from shapely.geometry.base import BaseGeometry

    if isinstance(clip_bounds, BaseGeometry):
        if clip_bounds.geom_type not in ("Polygon", "MultiPolygon") or clip_bounds.is_empty:
            raise ValueError(f"clip_bounds must be a non-empty polygon, got {clip_bounds.geom_type}")
        return clip_bounds
    b = np.asarray(clip_bounds, dtype=np.float64)
    if b.shape != (2, 2) or not np.all(np.isfinite(b)) or np.any(b[1] <= b[0]):
        raise ValueError(f"clip_bounds must be [[xmin, ymin], [xmax, ymax]] with min < max, got {b.tolist()}")
    return shapely.box(b[0, 0], b[0, 1], b[1, 0], b[1, 1])


# ---------------------------------------------------------------------------- topology
@dataclass
class _Edge:
    u: int
    v: int
    coords: np.ndarray  # (K, 2) from u to v, CRS xy
    highway: str
    way_id: int


def _edge_coords(G, u, v, d) -> np.ndarray:
    geom = d.get("geometry")
    if geom is not None:
        c = np.asarray(geom.coords, dtype=np.float64)[:, :2]
    else:
        c = np.array([[G.nodes[u]["x"], G.nodes[u]["y"]], [G.nodes[v]["x"], G.nodes[v]["y"]]], dtype=np.float64)
    return c


def _way_id(d: dict) -> int:
    osmid = d.get("osmid", -1)
    return int(osmid[0] if isinstance(osmid, list) else osmid)


def _dedup_undirected(G, edges: list[tuple]) -> list[_Edge]:
    """One :class:`_Edge` per physical road: u->v and v->u with the same geometry are one."""
    seen: set[tuple] = set()
    out: list[_Edge] = []
    # sorted so that the kept copy (and its class, when duplicates disagree) is deterministic
    for u, v, k in sorted(edges, key=lambda e: (min(e[0], e[1]), max(e[0], e[1]), _way_id(G.edges[e]), e[2])):
        d = G.edges[u, v, k]
        c = _edge_coords(G, u, v, d)
        if u > v or (u == v and _rounded(c[::-1]) < _rounded(c)):
            u, v, c = v, u, c[::-1]
        key = (u, v, _rounded(c))
        if key in seen:
            continue
        seen.add(key)
        out.append(_Edge(int(u), int(v), c, _edge_class(d, "all") or str(d.get("highway")), _way_id(d)))
    return out


def _rounded(c: np.ndarray) -> tuple:
    return tuple(np.round(c, _KEY_DECIMALS).ravel().tolist())


@dataclass
class _Chain:
    u: int
    v: int
    coords: np.ndarray
    highway: str
    way_ids: tuple[int, ...]


def _merge_chains(edges: list[_Edge]) -> list[_Chain]:
    """Join edges through degree-2 nodes where both edges have the same class."""
    incident: dict[int, list[int]] = {}
    for i, e in enumerate(edges):
        incident.setdefault(e.u, []).append(i)
        incident.setdefault(e.v, []).append(i)  # a self-loop counts twice: degree 2 at u

    def is_end(n: int) -> bool:
        inc = incident[n]
        if len(inc) != 2 or inc[0] == inc[1]:
            return True
        return edges[inc[0]].highway != edges[inc[1]].highway

    used = np.zeros(len(edges), dtype=bool)
    chains: list[_Chain] = []

    def walk(start: int, first: int) -> _Chain:
        parts, ways, node, i = [], [], start, first
        while True:
            used[i] = True
            e = edges[i]
            c = e.coords if e.u == node else e.coords[::-1]
            parts.append(c if not parts else c[1:])
            if not ways or ways[-1] != e.way_id:
                ways.append(e.way_id)
            node = e.v if e.u == node else e.u
            if node == start or is_end(node):
                break
            nxt = [j for j in incident[node] if not used[j]]
            if not nxt:
                break
            i = nxt[0]
        return _Chain(start, node, np.concatenate(parts), e.highway, tuple(ways))

    for n in sorted(incident):
        if is_end(n):
            for i in sorted(incident[n]):
                if not used[i]:
                    chains.append(walk(n, i))
    # what is left are rings in which no node is an end: start each at its smallest node id
    for n in sorted(incident):
        for i in sorted(incident[n]):
            if not used[i]:
                chains.append(walk(n, i))
    return chains


def _clip(segments, highway, way_ids, end_nodes, polygon):
    import shapely

    lines = [shapely.linestrings(s) for s in segments]
    inter = shapely.intersection(np.array(lines, dtype=object), polygon) if lines else []
    out = ([], [], [], [])
    for seg, cls, ways, (u, v), line, g in zip(segments, highway, way_ids, end_nodes, lines, inter):
        if g.is_empty:
            continue
        if shapely.equals_exact(g, line, 0.0):  # fully inside: keep as is
            pieces = [seg]
        else:
            pieces = [np.asarray(p.coords, dtype=np.float64)[:, :2] for p in _line_parts(g)]
        for p in pieces:
            if len(p) < 2 or _polyline_length(p) <= 0:
                continue
            pu, pv = _end_id(p[0], seg, u, v), _end_id(p[-1], seg, u, v)
            for lst, val in zip(out, (p, cls, ways, (pu, pv))):
                lst.append(val)
    return out


def _end_id(p: np.ndarray, seg: np.ndarray, u: int, v: int) -> int:
    """The OSM node at a clipped piece's end, -1 where the clip boundary cut the road."""
    if np.allclose(p, seg[0], atol=1e-6):
        return u
    if np.allclose(p, seg[-1], atol=1e-6):
        return v
    return -1


def _line_parts(g) -> list:
    import shapely

    if g.geom_type == "LineString":
        return [g]
    # MultiLineString, or a GeometryCollection that also holds points where the line touches
    lines = [p for p in getattr(g, "geoms", []) if p.geom_type == "LineString"]
    if not lines:
        return []
    # pieces of one line that meet end to end are one piece
    merged = shapely.line_merge(shapely.multilinestrings(lines)) if len(lines) > 1 else lines[0]
    return list(getattr(merged, "geoms", [merged]))


def _polyline_length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


__all__ = ["PRESETS", "RoadNetwork", "RoadsError", "load_roads", "read_osm"]

"""A minimal OpenStreetMap XML (API 0.6) writer for generated street networks.

The output is what an OSM extract of the streets looks like: one ``<node>`` per point with
WGS84 ``lat``/``lon``, one ``<way>`` per street referencing its nodes in order, intersections
as nodes shared by several ways. osmnx's ``graph_from_xml`` and JOSM read it.

Coordinates are written with 9 decimals (1e-9 degrees is about 0.1 mm) and attributes in a
fixed order, so the same network always gives the same bytes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

from meshloc.util.files import write_text_atomic

COORD_DECIMALS = 9


@dataclass(frozen=True)
class OsmNode:
    id: int
    lat: float
    lon: float
    tags: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class OsmWay:
    id: int
    nodes: tuple[int, ...]
    tags: Mapping[str, str] = field(default_factory=dict)


def _check(nodes: Sequence[OsmNode], ways: Sequence[OsmWay]) -> None:
    ids = [n.id for n in nodes]
    if len(set(ids)) != len(ids):
        raise ValueError("OSM node ids must be unique")
    if len({w.id for w in ways}) != len(ways):
        raise ValueError("OSM way ids must be unique")
    known = set(ids)
    for n in nodes:
        if n.id <= 0:
            raise ValueError(f"OSM node id must be positive, got {n.id}")
        if not (-90 <= n.lat <= 90 and -180 <= n.lon <= 180):
            raise ValueError(f"OSM node {n.id}: lat/lon out of range ({n.lat}, {n.lon})")
    for w in ways:
        if w.id <= 0:
            raise ValueError(f"OSM way id must be positive, got {w.id}")
        if len(w.nodes) < 2:
            raise ValueError(f"OSM way {w.id} needs at least 2 nodes, got {len(w.nodes)}")
        missing = [r for r in w.nodes if r not in known]
        if missing:
            raise ValueError(f"OSM way {w.id} refers to unknown node {missing[0]}")


def _tags(tags: Mapping[str, str], indent: str) -> list[str]:
    return [f"{indent}<tag k={quoteattr(str(k))} v={quoteattr(str(v))}/>" for k, v in sorted(tags.items())]


def osm_xml(nodes: Sequence[OsmNode], ways: Sequence[OsmWay], generator: str = "meshloc") -> str:
    """The OSM XML document (a string) for these nodes and ways, nodes sorted by id."""
    _check(nodes, ways)
    d = COORD_DECIMALS
    lines = ["<?xml version='1.0' encoding='UTF-8'?>",
             f"<osm version=\"0.6\" generator={quoteattr(generator)}>"]
    if nodes:
        lat = [n.lat for n in nodes]
        lon = [n.lon for n in nodes]
        lines.append(f'  <bounds minlat="{min(lat):.{d}f}" minlon="{min(lon):.{d}f}" '
                     f'maxlat="{max(lat):.{d}f}" maxlon="{max(lon):.{d}f}"/>')
    for n in sorted(nodes, key=lambda n: n.id):
        head = f'  <node id="{n.id}" visible="true" version="1" lat="{n.lat:.{d}f}" lon="{n.lon:.{d}f}"'
        if n.tags:
            lines += [head + ">", *_tags(n.tags, "    "), "  </node>"]
        else:
            lines.append(head + "/>")
    for w in sorted(ways, key=lambda w: w.id):
        lines.append(f'  <way id="{w.id}" visible="true" version="1">')
        lines += [f'    <nd ref="{r}"/>' for r in w.nodes]
        lines += _tags(w.tags, "    ")
        lines.append("  </way>")
    lines.append("</osm>")
    return "\n".join(lines) + "\n"


def write_osm(path: str | Path, nodes: Sequence[OsmNode], ways: Sequence[OsmWay], generator: str = "meshloc") -> None:
    """Write :func:`osm_xml` atomically."""
    write_text_atomic(path, osm_xml(nodes, ways, generator))

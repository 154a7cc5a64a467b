"""OSM road loading and road-point sampling, against a hand-made OSM file whose lengths the
test computes itself (pyproj on the node coordinates), and against the Helsinki extract."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pyproj
import pytest
import shapely

from meshloc.errors import InputError
from meshloc.mapping.roads import PRESETS, RoadsError, load_roads
from meshloc.mapping.viewpoints import sample_road_points, sample_road_points_indexed

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
HELSINKI = DATA / "osm" / "helsinki.osm"
CRS = "EPSG:32635"  # UTM 35N
LAT0, LON0 = 60.17, 24.94

# node id -> (east, north) offsets in metres from (LAT0, LON0), turned into lat/lon below;
# the test never uses these offsets as lengths, only the re-projected node coordinates.
NODES = {
    1: (0, 0), 2: (61, 1), 3: (133, -2), 4: (63, 41), 5: (57, 87), 6: (171, 31), 7: (203, 12),
    8: (131, -53), 10: (35, 116), 11: (81, 121), 9: (60, 152), 12: (61, 199),
    20: (-40, -40), 21: (-10, -40), 22: (-10, -20), 23: (-40, -20),
}
# way id -> (nodes, tags)
WAYS = {
    100: ([1, 2, 3], {"highway": "residential", "name": "two-way street"}),
    101: ([2, 4, 5], {"highway": "residential", "oneway": "yes"}),  # T-junction at node 2
    102: ([3, 6, 7], {"highway": "footway"}),
    105: ([3, 8], {"highway": "residential"}),  # continues 100 through node 3 (drive: degree 2)
    110: ([8, 3], {"highway": "residential"}),  # the same line again, drawn backwards
    106: ([5, 10, 9], {"highway": "service"}),  # two different roads between 5 and 9
    107: ([5, 11, 9], {"highway": "service"}),
    108: ([9, 12], {"highway": "service"}),
    111: ([20, 21, 22, 23, 20], {"highway": "pedestrian", "area": "yes"}),  # a square's outline
    112: ([20, 2], {"building": "yes"}),  # not a road at all
}
# The chains (node sequences) each preset must give, written by hand from the map above.
CHAINS = {
    "drive": [[1, 2], [2, 3, 8], [2, 4, 5], [5, 10, 9], [5, 11, 9], [9, 12]],
    "all": [[1, 2], [2, 3], [3, 8], [2, 4, 5], [3, 6, 7], [5, 10, 9], [5, 11, 9], [9, 12]],
}


def _latlon(east: float, north: float) -> tuple[float, float]:
    return LAT0 + north / 111_320.0, LON0 + east / (111_320.0 * math.cos(math.radians(LAT0)))


def write_osm(path: Path, nodes=NODES, ways=WAYS) -> Path:
    lines = ["<?xml version='1.0' encoding='UTF-8'?>", '<osm version="0.6" generator="test">']
    for nid, (e, n) in nodes.items():
        lat, lon = _latlon(e, n)
        lines.append(f'  <node id="{nid}" version="1" lat="{lat:.8f}" lon="{lon:.8f}"/>')
    for wid, (nds, tags) in ways.items():
        lines.append(f'  <way id="{wid}" version="1">')
        lines += [f'    <nd ref="{n}"/>' for n in nds]
        lines += [f'    <tag k="{k}" v="{v}"/>' for k, v in tags.items()]
        lines.append("  </way>")
    lines.append("</osm>")
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture()
def osm_file(tmp_path) -> Path:
    return write_osm(tmp_path / "roads.osm")


def _projected_nodes() -> tuple[dict[int, np.ndarray], np.ndarray]:
    """Independent reference: node ids -> UTM xy from the written lat/lon, and an origin."""
    tr = pyproj.Transformer.from_crs("EPSG:4326", CRS, always_xy=True)
    xy = {}
    for nid, (e, n) in NODES.items():
        lat, lon = _latlon(e, n)
        lat, lon = float(f"{lat:.8f}"), float(f"{lon:.8f}")  # exactly what the file says
        xy[nid] = np.array(tr.transform(lon, lat))
    origin = np.array([np.floor(xy[1][0]) - 100.0, np.floor(xy[1][1]) - 100.0, 12.0])
    return xy, origin


def _chain_length(chain, xy) -> float:
    return sum(float(np.linalg.norm(xy[b] - xy[a])) for a, b in zip(chain, chain[1:]))


@pytest.mark.parametrize("preset", ["drive", "all"])
def test_segments_match_hand_made_chains(osm_file, preset):
    xy, origin = _projected_nodes()
    net = load_roads(osm_file, CRS, origin, preset)
    expected = {frozenset((c[0], c[-1])): [] for c in CHAINS[preset]}
    for c in CHAINS[preset]:
        expected[frozenset((c[0], c[-1]))].append(_chain_length(c, xy))
    got: dict[frozenset, list[float]] = {}
    for (u, v), length in zip(net.end_nodes, net.lengths):
        got.setdefault(frozenset((int(u), int(v))), []).append(float(length))
    assert set(got) == set(expected)
    for k in expected:
        # two parallel service roads 5-9 with different geometry are both kept
        np.testing.assert_allclose(sorted(got[k]), sorted(expected[k]), atol=1e-6)
    assert len(net) == len(CHAINS[preset])
    np.testing.assert_allclose(net.total_length_m, sum(_chain_length(c, xy) for c in CHAINS[preset]), atol=1e-6)
    # local frame: every vertex is a projected node minus the origin
    all_nodes = np.array(list(xy.values())) - origin[:2]
    for seg in net.segments:
        d = np.linalg.norm(seg[:, None, :] - all_nodes[None], axis=2).min(1)
        assert d.max() < 1e-6
    assert set(net.highway) == ({"residential", "service"} if preset == "drive" else
                                {"residential", "service", "footway"})


def test_two_way_and_oneway_edges_once_each(osm_file):
    """Way 100 (two-way) and 101 (oneway) each appear exactly once, duplicate way 110 not at all."""
    _, origin = _projected_nodes()
    net = load_roads(osm_file, CRS, origin, "all")
    ways = [w for ws in net.way_ids for w in ws]
    assert ways.count(100) == 2  # split at the T-junction (node 2) and at node 3: two chains
    assert ways.count(101) == 1
    assert ways.count(105) + ways.count(110) == 1
    assert 112 not in ways and 111 not in ways  # building, area outline


def test_area_outlines_only_on_request(osm_file):
    xy, origin = _projected_nodes()
    base = load_roads(osm_file, CRS, origin, "all")
    with_areas = load_roads(osm_file, CRS, origin, "all", include_areas=True)
    ring = _chain_length([20, 21, 22, 23, 20], xy)
    np.testing.assert_allclose(with_areas.total_length_m - base.total_length_m, ring, atol=1e-6)
    # the closed ring has no junction: it is one segment that starts and ends at node 20
    k = [i for i, c in enumerate(with_areas.highway) if c == "pedestrian"]
    assert len(k) == 1 and tuple(with_areas.end_nodes[k[0]]) == (20, 20)


def test_custom_class_set_and_walk_preset(osm_file):
    xy, origin = _projected_nodes()
    svc = load_roads(osm_file, CRS, origin, {"service"})
    assert set(svc.highway) == {"service"}
    np.testing.assert_allclose(svc.total_length_m, sum(_chain_length(c, xy) for c in
                                                       ([5, 10, 9], [5, 11, 9], [9, 12])), atol=1e-6)
    walk = load_roads(osm_file, CRS, origin, "walk")
    assert "footway" in walk.highway
    with pytest.raises(ValueError, match="unknown road preset"):
        load_roads(osm_file, CRS, origin, "bike")


def _count(chains, xy, spacing) -> int:
    """Expected number of road points by the documented rule, from the reference lengths."""
    ends = {n for c in chains for n in (c[0], c[-1])}
    inner = 0
    for c in chains:
        r = _chain_length(c, xy) / spacing
        assert abs(r - math.floor(r) - 0.5) > 0.02, "test map too close to a rounding tie"
        inner += max(1, math.floor(r + 0.5)) - 1
    return len(ends) + inner


@pytest.mark.parametrize("preset", ["drive", "all"])
@pytest.mark.parametrize("spacing", [5.0, 10.0])
def test_road_point_counts_exact(osm_file, preset, spacing):
    xy, origin = _projected_nodes()
    net = load_roads(osm_file, CRS, origin, preset)
    pts, seg = sample_road_points_indexed(net, spacing)
    assert len(pts) == _count(CHAINS[preset], xy, spacing)
    np.testing.assert_array_equal(pts, sample_road_points(net, spacing))
    # every network node (junction, dead end) is exactly one of the points
    nodes = np.array([xy[n] for n in {n for c in CHAINS[preset] for n in (c[0], c[-1])}]) - origin[:2]
    d = np.linalg.norm(pts[:, None] - nodes[None], axis=2)
    assert np.all((d < 1e-9).sum(0) == 1)
    # no duplicates anywhere, and nothing closer than half the spacing (all segments here are
    # longer than 1.5 * spacing, where the rule keeps points >= 0.75 * spacing apart)
    dd = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(len(pts)) * 1e9
    assert dd.min() >= spacing / 2
    # the interior points of a segment sit at arc lengths k L / n, n = round(L / spacing)
    for i, s in enumerate(net.segments):
        line = shapely.linestrings(s)
        own = pts[seg == i]
        inner = own[(np.linalg.norm(own - s[0], axis=1) > 1e-9) & (np.linalg.norm(own - s[-1], axis=1) > 1e-9)]
        n = max(1, math.floor(line.length / spacing + 0.5))
        assert len(inner) == n - 1
        arc = np.sort(shapely.line_locate_point(line, shapely.points(inner)))
        np.testing.assert_allclose(arc, np.arange(1, n) * line.length / n, atol=1e-6)
        assert abs(line.length / n / spacing - 1) <= 0.25


def test_points_lie_on_roads(osm_file):
    _, origin = _projected_nodes()
    net = load_roads(osm_file, CRS, origin, "drive")
    pts = sample_road_points(net, 5.0)
    lines = shapely.MultiLineString([shapely.linestrings(s) for s in net.segments])
    dist = shapely.distance(shapely.points(pts), lines)
    assert dist.max() < 1e-6


def test_clip_to_bounds(osm_file):
    xy, origin = _projected_nodes()
    full = load_roads(osm_file, CRS, origin, "drive")
    mid = (xy[2] + xy[3]) / 2 - origin[:2]
    box = np.array([[-1e3, -1e3], [mid[0], mid[1] + 60.0]])
    clipped = load_roads(osm_file, CRS, origin, "drive", clip_bounds=box)
    pts = np.concatenate(clipped.segments)
    assert np.all(pts >= box[0] - 1e-9) and np.all(pts <= box[1] + 1e-9)
    # independent reference: integrate the inside length of finely resampled polylines
    ref = 0.0
    for s in full.segments:
        for a, b in zip(s[:-1], s[1:]):
            t = (np.arange(20000) + 0.5) / 20000
            p = a + t[:, None] * (b - a)
            inside = np.all((p >= box[0]) & (p <= box[1]), axis=1)
            ref += inside.mean() * np.linalg.norm(b - a)
    assert abs(clipped.total_length_m - ref) < 0.02
    assert (clipped.end_nodes == -1).sum() >= 2  # the cut ends are not OSM nodes
    assert 1 in clipped.node_ids and 8 not in clipped.node_ids
    poly = shapely.box(*box.ravel())
    np.testing.assert_allclose(load_roads(osm_file, CRS, origin, "drive", clip_bounds=poly).total_length_m,
                               clipped.total_length_m, atol=1e-9)
    with pytest.raises(InputError, match="inside clip_bounds"):
        load_roads(osm_file, CRS, origin, "drive", clip_bounds=[[5e3, 5e3], [6e3, 6e3]])


def test_bad_inputs_name_the_file(tmp_path):
    missing = tmp_path / "nope.osm"
    with pytest.raises(InputError) as e:
        load_roads(missing, CRS, (0, 0, 0))
    assert str(e.value).startswith(str(missing)) and "not found" in str(e.value)
    garbage = tmp_path / "garbage.osm"
    garbage.write_text("this is <not xml")
    with pytest.raises(InputError) as e:
        load_roads(garbage, CRS, (0, 0, 0))
    assert str(e.value).startswith(str(garbage)) and "\n" not in str(e.value)
    footway_only = write_osm(tmp_path / "foot.osm", ways={102: WAYS[102]})
    with pytest.raises(InputError, match="no roads of preset 'drive'") as e:
        load_roads(footway_only, CRS, (0, 0, 0), "drive")
    assert str(e.value).startswith(str(footway_only))


def test_osmnx_quiet_and_settings_restored(osm_file, tmp_path, monkeypatch):
    """Even with the user's osmnx cache and file log on, loading writes nothing to the cwd."""
    import osmnx as ox

    work = tmp_path / "cwd"
    work.mkdir()
    monkeypatch.chdir(work)
    for name in ("use_cache", "log_file", "log_console"):
        monkeypatch.setattr(ox.settings, name, True)
    load_roads(osm_file, CRS, (0, 0, 0), "drive")
    assert (ox.settings.use_cache, ox.settings.log_file, ox.settings.log_console) == (True, True, True)
    assert list(work.iterdir()) == []


def test_download_box_holds_the_whole_clip_area(monkeypatch):
    """The lon/lat box sent to Overpass covers the clip rectangle's edges, not only its corners."""
    import osmnx as ox

    seen = {}

    def offline(bbox, **kwargs):
        seen["bbox"] = bbox
        raise RuntimeError("offline test")

    monkeypatch.setattr(ox, "graph_from_bbox", offline)
    origin = (500_000.0, 6_672_000.0)  # on UTM 35N's central meridian (27 E), 60.2 N
    with pytest.raises(RoadsError, match="offline test"):
        load_roads(None, CRS, origin, clip_bounds=[[-1e4, -1e4], [1e4, 1e4]], online=True)
    west, south, east, north = seen["bbox"]
    to_ll = pyproj.Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)
    lon, lat = to_ll.transform(origin[0] + np.array([-1e4, 1e4, 1e4, -1e4]), origin[1] + np.array([-1e4, -1e4, 1e4, 1e4]))
    assert west <= lon.min() and south <= lat.min() and east >= lon.max() and north >= lat.max()
    # the north edge reaches its highest latitude where it crosses the central meridian,
    # ~14 m north of its corners here (the box of the 4 corners cut that off)
    _, lat_mid = to_ll.transform(origin[0], origin[1] + 1e4)
    assert north == pytest.approx(lat_mid, abs=1e-9)
    assert 10 < (north - lat.max()) * 111_320 < 20
    np.testing.assert_allclose([west, south, east], [lon.min(), lat.min(), lon.max()], rtol=0, atol=1e-9)


def _haversine_drive_length(path: Path) -> float:
    """Sum of great-circle lengths of the 'drive' ways, straight from the XML."""
    nodes, total = {}, 0.0
    root = ET.parse(path).getroot()
    for n in root.iter("node"):
        nodes[n.get("id")] = (math.radians(float(n.get("lat"))), math.radians(float(n.get("lon"))))
    for w in root.iter("way"):
        tags = {t.get("k"): t.get("v") for t in w.iter("tag")}
        if tags.get("highway") not in PRESETS["drive"] or tags.get("area") == "yes":
            continue
        if tags.get("tunnel", "no") != "no":
            continue
        refs = [nd.get("ref") for nd in w.iter("nd")]
        for a, b in zip(refs, refs[1:]):
            if a in nodes and b in nodes:
                (p1, l1), (p2, l2) = nodes[a], nodes[b]
                h = math.sin((p2 - p1) / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin((l2 - l1) / 2) ** 2
                total += 2 * 6_371_008.8 * math.asin(math.sqrt(h))
    return total


@pytest.mark.shared
@pytest.mark.skipif(not HELSINKI.exists(), reason="shared/data/osm/helsinki.osm not present")
def test_helsinki_drive_network():
    origin = np.array([385_000.0, 6_671_000.0, 0.0])
    net = load_roads(HELSINKI, "EPSG:3067", origin, "drive")
    ref = _haversine_drive_length(HELSINKI)
    assert ref > 10_000  # a city centre has tens of km of streets
    # the sphere is ~0.25 % short of the ellipsoid at 60 N and UTM scale is 0.9998: 1 % is ample
    assert abs(net.total_length_m / ref - 1) < 0.01, (net.total_length_m, ref)
    assert set(net.highway) <= PRESETS["drive"]
    pts = sample_road_points(net, 5.0)
    # about one point per 5 m of road, a little more for the shared ends of short segments
    assert 0.9 * net.total_length_m / 5 < len(pts) < 1.3 * net.total_length_m / 5 + len(net.node_ids)
    assert len(np.unique(np.round(pts, 3), axis=0)) == len(pts)
    # inside the extract's bounds (projected): local coordinates are small offsets
    assert np.all(np.abs(pts) < 5_000)

"""Viewpoints: ground heights by ray casting on analytic meshes, drop reasons, yaws, tables."""

from __future__ import annotations

import numpy as np
import pyproj
import pytest
import trimesh
from trimesh.ray.ray_triangle import RayMeshIntersector

from meshloc.geometry.geo import GeoFrame
from meshloc.mapping.roads import RoadNetwork
from meshloc.geometry.scene import MeshPart, MeshScene
from meshloc.mapping.viewpoints import (
    DROP_REASONS,
    make_viewpoints,
    plot_plan,
    sample_grid_points,
    sample_road_points,
    sample_road_points_indexed,
    viewpoints_to_table,
    Viewpoint,
)


class TrimeshCaster:
    """Stand-in with the RayCaster.cast() signature, on trimesh's pure-numpy intersector (an
    implementation independent of Embree; it needs rtree)."""

    def __init__(self, scene: MeshScene) -> None:
        v, f = scene.merged
        self.mesh = trimesh.Trimesh(v.astype(np.float64), f, process=False)
        self.rmi = RayMeshIntersector(self.mesh)

    def cast(self, origins, directions):
        o = np.asarray(origins, np.float64).reshape(-1, 3)
        d = np.asarray(directions, np.float64).reshape(-1, 3)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        dist = np.full(len(o), np.inf)
        face = np.full(len(o), -1, np.int64)
        if len(o) == 0:
            return dist, face
        tri, ray, loc = self.rmi.intersects_id(o, d, multiple_hits=True, return_locations=True)
        if len(ray) == 0:
            return dist, face
        t = np.einsum("ij,ij->i", loc - o[ray], d[ray])
        for r, ti, fi in zip(ray, t, tri):  # first hit in front of the origin
            if 1e-9 < ti < dist[r]:
                dist[r], face[r] = ti, fi
        return dist, face


def _embree_caster(scene):
    from renderers.raycast import RayCaster

    return RayCaster(scene)


CASTERS = [pytest.param(TrimeshCaster, id="trimesh"),  # rtree: a dev dependency `make setup` installs
           pytest.param(_embree_caster, id="embree")]


def _scene(*meshes: trimesh.Trimesh) -> MeshScene:
    return MeshScene([MeshPart(f"m{i}", m.vertices, m.faces) for i, m in enumerate(meshes)])


def _grid_mesh(n: int, size: float, z_fn, skip=lambda cx, cy: False, flip=False) -> trimesh.Trimesh:
    """n x n cells over [-size/2, size/2]^2, heights z_fn(x, y), cells where skip() left out;
    counter-clockwise seen from above (normals up) unless flip."""
    xs = np.linspace(-size / 2, size / 2, n + 1)
    gx, gy = np.meshgrid(xs, xs)
    v = np.column_stack([gx.ravel(), gy.ravel(), z_fn(gx.ravel(), gy.ravel())])
    faces = []
    for j in range(n):
        for i in range(n):
            if skip((xs[i] + xs[i + 1]) / 2, (xs[j] + xs[j + 1]) / 2):
                continue
            a, b, c, d = j * (n + 1) + i, j * (n + 1) + i + 1, (j + 1) * (n + 1) + i + 1, (j + 1) * (n + 1) + i
            faces += [[a, b, c], [a, c, d]]
    f = np.array(faces)
    return trimesh.Trimesh(v, f[:, ::-1] if flip else f, process=False)


def _quad(x0, x1, y0, y1, z, up=True) -> trimesh.Trimesh:
    v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    return trimesh.Trimesh(v, f if up else f[:, ::-1], process=False)


RNG_PTS = np.random.default_rng(0).uniform(-40, 40, (60, 2))


@pytest.mark.parametrize("caster", CASTERS)
def test_flat_plane_height(caster):
    scene = _scene(_grid_mesh(4, 200, lambda x, y: np.full_like(x, 2.0)))
    views, stats = make_viewpoints(RNG_PTS, caster(scene), scene=scene, yaws=4)
    assert stats.counts == {r: 0 for r in DROP_REASONS} and stats.n_kept == len(RNG_PTS)
    z = np.array([v.z for v in views])
    np.testing.assert_allclose(z, 2.0 + 1.6, atol=1e-5)
    assert len(views) == 4 * len(RNG_PTS)
    np.testing.assert_allclose(np.array([[v.x, v.y] for v in views[::4]]), RNG_PTS)


@pytest.mark.parametrize("caster", CASTERS)
def test_sloped_plane_follows_slope(caster):
    scene = _scene(_grid_mesh(8, 200, lambda x, y: 0.1 * x))
    views, stats = make_viewpoints(RNG_PTS, caster(scene), scene=scene, yaws=1, height=1.5)
    assert stats.n_kept == len(RNG_PTS)
    xyz = np.array([[v.x, v.y, v.z] for v in views])
    np.testing.assert_allclose(xyz[:, 2], 0.1 * xyz[:, 0] + 1.5, atol=1e-4)
    np.testing.assert_allclose(stats.ground_z, 0.1 * RNG_PTS[:, 0], atol=1e-4)


@pytest.mark.parametrize("caster", CASTERS)
def test_points_over_a_hole_dropped(caster):
    hole = lambda cx, cy: abs(cx) < 10 and abs(cy) < 10  # noqa: E731
    scene = _scene(_grid_mesh(20, 100, lambda x, y: np.zeros_like(x), skip=hole))
    pts = np.array([[0.0, 0.0], [7.0, -3.0], [25.0, 25.0], [-30.0, 12.0], [12.0, 0.0]])
    views, stats = make_viewpoints(pts, caster(scene), scene=scene, yaws=2)
    assert list(stats.reasons) == ["no_ground", "no_ground", "", "", ""]
    assert stats.counts == {"no_ground": 2, "inside_geometry": 0}
    assert len(views) == 3 * 2
    assert np.isnan(stats.ground_z[:2]).all()


@pytest.mark.parametrize("caster", CASTERS)
def test_under_low_roof_and_inside_box_dropped(caster):
    ground = _grid_mesh(4, 200, lambda x, y: np.zeros_like(x))
    low_roof = _quad(10, 20, -5, 5, 1.2)  # 1.2 m: no head room for a 1.6 m camera
    high_roof = _quad(-20, -10, -5, 5, 5.0, up=False)  # an arcade ceiling at 5 m, facing down
    box = trimesh.creation.box(extents=(6, 6, 3.2))  # a closed building, outward normals,
    box.apply_translation((0, 30, 1.4))  # sunk 0.2 m into the ground as mesh buildings are
    shell = trimesh.creation.box(extents=(6, 6, 3))  # a building shell without a floor
    shell.apply_translation((30, 30, 1.5))
    shell.update_faces(shell.face_normals[:, 2] > -0.5)
    scene = _scene(ground, low_roof, high_roof, box, shell)
    pts = np.array([[15.0, 0.0], [-15.0, 0.0], [0.0, 30.0], [1.5, 31.0], [40.0, 0.0], [0.0, 38.0],
                    [31.0, 29.0]])
    views, stats = make_viewpoints(pts, caster(scene), scene=scene, yaws=8)
    assert list(stats.reasons) == ["inside_geometry", "", "inside_geometry", "inside_geometry", "", "",
                                   "inside_geometry"]
    assert stats.counts == {"no_ground": 0, "inside_geometry": 4}
    # under the 5 m arcade and in the buildings the camera stands on the street, not on a roof
    np.testing.assert_allclose(stats.ground_z, 0.0, atol=1e-5)
    assert {(v.x, v.y) for v in views} == {(-15.0, 0.0), (40.0, 0.0), (0.0, 38.0)}
    # without the back-face test the building interiors (3 m of head room) are accepted
    _, s2 = make_viewpoints(pts, caster(scene), scene=scene, backface_check=False)
    assert list(s2.reasons) == ["inside_geometry", "", "", "", "", "", ""]


@pytest.mark.parametrize("caster", CASTERS)
def test_ground_is_lowest_up_facing_surface(caster):
    # a closed terrain block (top at z=4, bottom at z=-6): its bottom faces down, so the
    # ground is the top; a single-sided canopy facing up at 8 m over it hides nothing
    block = trimesh.creation.box(extents=(100, 100, 10))
    block.apply_translation((0, 0, -1))
    scene = _scene(block)
    _, stats = make_viewpoints(RNG_PTS[:10], caster(scene), scene=scene)
    np.testing.assert_allclose(stats.ground_z, 4.0, atol=1e-5)
    assert stats.n_kept == 10
    # a face seen only from below (all faces down) gives no ground
    scene2 = _scene(_quad(-50, 50, -50, 50, 0.0, up=False))
    _, s2 = make_viewpoints(RNG_PTS[:5], caster(scene2), scene=scene2)
    assert s2.counts["no_ground"] == 5


@pytest.mark.parametrize("caster_of", CASTERS)
def test_ground_function_and_z_top_without_scene(caster_of):
    fn = lambda xy: np.where(xy[:, 0] > 0, 0.5 * xy[:, 1], np.nan)  # noqa: E731
    pts = np.array([[1.0, 2.0], [-1.0, 2.0], [3.0, -4.0]])
    views, stats = make_viewpoints(pts, fn, yaws=1, height=2.0)
    assert list(stats.reasons) == ["", "no_ground", ""]
    np.testing.assert_allclose([v.z for v in views], [3.0, 0.0])
    scene = _scene(_grid_mesh(2, 50, lambda x, y: np.full_like(x, -3.0)))
    caster = caster_of(scene)
    with pytest.raises(ValueError, match="z_top"):
        make_viewpoints(pts, caster)
    _, s = make_viewpoints(pts, caster, z_top=10.0)  # no scene, no normals: every hit counts
    np.testing.assert_allclose(s.ground_z, -3.0, atol=1e-6)


@pytest.mark.parametrize("yaws,offset", [(8, 0.0), (6, 22.5), (5, 350.0)])
def test_yaws_cover_the_circle(yaws, offset):
    fn = lambda xy: np.zeros(len(xy))  # noqa: E731
    views, _ = make_viewpoints(np.zeros((2, 2)) + [[0, 0], [5, 5]], fn, yaws=yaws, yaw_offset=offset, pitch=-10)
    per_point = np.array([v.yaw_deg for v in views]).reshape(2, yaws)
    for ys in per_point:
        assert np.all((ys >= 0) & (ys < 360))
        d = np.sort(np.mod(ys - offset, 360.0))
        np.testing.assert_allclose(d, np.arange(yaws) * 360.0 / yaws, atol=1e-9)
        assert ys[0] == pytest.approx(offset % 360)
    assert [v.id for v in views] == list(range(2 * yaws))
    # the pose looks along grid azimuth yaw (clockwise from +y) and pitch -10
    for v in views:
        f = v.pose().forward
        y, p = np.radians(v.yaw_deg), np.radians(-10)
        np.testing.assert_allclose(f, [np.sin(y) * np.cos(p), np.cos(y) * np.cos(p), np.sin(p)], atol=1e-12)
        np.testing.assert_allclose(v.pose().center, [v.x, v.y, v.z], atol=1e-12)


def test_road_ids_follow_points():
    net = RoadNetwork([np.array([[0.0, 0], [20, 0]]), np.array([[20.0, 0], [20, 30]])],
                      ["residential", "service"], [(1,), (2,)], [[1, 2], [2, 3]], [1, 2, 3],
                      [[0, 0], [20, 0], [20, 30]])
    pts, seg = sample_road_points_indexed(net, 10.0)
    # segment 0: ends + 1 inner; segment 1: its far end + 2 inner (shared corner once)
    assert len(pts) == 3 + 3
    assert list(seg) == [0, 0, 0, 1, 1, 1]
    views, _ = make_viewpoints(pts, lambda xy: np.zeros(len(xy)), yaws=2, road_ids=seg)
    assert [v.road_id for v in views] == list(np.repeat(seg, 2))
    assert all(v.source == "road" for v in views)


def test_sample_road_points_rule_on_synthetic_network():
    # an L of 23 m + 7.4 m (shared corner) and a separate 2 m stub, spacing 5
    net = RoadNetwork([np.array([[0.0, 0], [23, 0], [23, 7.4]]), np.array([[50.0, 0], [52, 0]])],
                      ["residential", "service"], [(1,), (2,)], [[1, 2], [3, 4]], [1, 2, 3, 4],
                      [[0, 0], [23, 7.4], [50, 0], [52, 0]])
    pts = sample_road_points(net, 5.0)
    L = 30.4
    n = int(np.floor(L / 5 + 0.5))  # 6 parts of 5.0667 m
    assert len(pts) == (n + 1) + 2
    arc = np.array([5.0666667 * k for k in range(n + 1)])
    expect = np.where(arc[:, None] <= 23, np.c_[arc, np.zeros(n + 1)], np.c_[np.full(n + 1, 23.0), arc - 23])
    np.testing.assert_allclose(pts[: n + 1], expect, atol=1e-5)
    np.testing.assert_allclose(pts[n + 1:], [[50, 0], [52, 0]])
    with pytest.raises(ValueError):
        sample_road_points(net, 0.0)


def test_grid_points():
    pts = sample_grid_points([[0, 0], [10, 4.5]], 2.0)
    xs, ys = np.unique(pts[:, 0]), np.unique(pts[:, 1])
    np.testing.assert_allclose(xs, [0, 2, 4, 6, 8, 10])
    np.testing.assert_allclose(ys, [0.25, 2.25, 4.25])  # leftover 0.5 split on both sides
    assert len(pts) == 18
    np.testing.assert_allclose(pts[:2], [[0, 0.25], [2, 0.25]])  # x fastest
    views, _ = make_viewpoints(pts, lambda xy: np.zeros(len(xy)), source="grid", yaws=1)
    assert all(v.source == "grid" and v.road_id == -1 for v in views)


def test_table_georeferenced_against_pyproj():
    crs, origin = "EPSG:32635", np.array([385_700.0, 6_672_100.0, 20.0])
    vs = [Viewpoint(0, 10.0, -20.0, 1.6, 30.0, 0.0, "road", 3),
          Viewpoint(1, -500.0, 800.0, 3.0, 250.0, 5.0, "grid")]
    t = viewpoints_to_table(vs, GeoFrame(crs, origin))
    assert list(t.columns[:10]) == ["id", "x", "y", "z", "yaw", "pitch", "lat", "lon", "alt", "heading"]
    inv = pyproj.Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    geod = pyproj.Geod(ellps="WGS84")
    for v, row in zip(vs, t.itertuples()):
        lon, lat = inv.transform(v.x + origin[0], v.y + origin[1])
        assert row.lat == pytest.approx(lat, abs=1e-9) and row.lon == pytest.approx(lon, abs=1e-9)
        assert row.alt == pytest.approx(v.z + origin[2])
        # heading: true azimuth of a 1 m step along the viewing direction on the grid
        y = np.radians(v.yaw_deg)
        lon2, lat2 = inv.transform(v.x + origin[0] + np.sin(y), v.y + origin[1] + np.cos(y))
        az = geod.inv(lon, lat, lon2, lat2)[0] % 360
        assert abs((row.heading - az + 180) % 360 - 180) < 0.01
    assert t.road_id.tolist() == [3, -1] and t.source.tolist() == ["road", "grid"]
    plain = viewpoints_to_table(vs)
    assert plain[["lat", "lon", "alt", "heading"]].isna().all().all()
    np.testing.assert_allclose(plain[["x", "y", "z", "yaw"]].to_numpy(), t[["x", "y", "z", "yaw"]].to_numpy())


def test_plot_plan_png(tmp_path):
    from PIL import Image

    net = RoadNetwork([np.array([[0.0, 0], [100, 0]]), np.array([[50.0, 0], [50, 80]])],
                      ["primary", "footway"], [(1,), (2,)], [[1, 2], [3, 4]], [1, 2, 3, 4],
                      [[0, 0], [100, 0], [50, 0], [50, 80]])
    pts = sample_road_points(net, 10.0)
    fn = lambda xy: np.where(xy[:, 1] > 60, np.nan, 0.0)  # noqa: E731
    views, stats = make_viewpoints(pts, fn, yaws=4)
    out = plot_plan(net, pts, views, tmp_path / "plan.png", drops=stats)
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape[0] > 500 and img.shape[1] > 500
    red = (img[..., 0] > 200) & (img[..., 1] < 60) & (img[..., 2] < 60)  # dropped-point crosses
    assert stats.counts["no_ground"] > 0 and red.sum() > 10
    assert len(list(tmp_path.iterdir())) == 1  # atomic write left no temporary file

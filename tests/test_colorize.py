"""Colouring a mesh from posed images (meshloc.meshes.colorize, `meshloc mesh colorize`).

The synthetic scenes are painted with a known colour function of the 3D position: source
images are that function evaluated at the surface point of every pixel (geometry from an
Embree render), so a colorized mesh rendered from a new pose can be compared with the
function itself, pixel by pixel. Occlusion is checked against an analytic segment/box test.
On the shared ZInD tour, a mesh painted from all panoramas but one must predict the held-out
panorama better than the plain mesh or a wrong yaw.
"""

from __future__ import annotations

import collections
import typing
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from meshloc.meshes import colorize as col
from meshloc.geometry.camera import Camera
from meshloc.meshes.atlas import build_atlas, pair_faces, planar_charts, shelf_pack
from meshloc.meshes.colorize import SourceImage, colorize, single_atlas
from meshloc.geometry.pose import Pose
from meshloc.geometry.scene import MeshPart, MeshScene
from meshloc.util.images import read_rgb

import renderers

import embreex  # noqa: E402,F401  a hard dependency (the ray caster): a missing one fails here

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
TOUR = SHARED / "zind" / "sample_tour" / "000"
needs_tour = pytest.mark.skipif(not (TOUR / "zind_data.json").is_file(), reason="shared ZInD sample tour absent")

ROOM_LO, ROOM_HI = (0.0, 0.0, 0.0), (4.0, 3.0, 2.5)
ROOM_GREY = 200  # the untextured copy's face colour
OCC_LO, OCC_HI = np.array([1.7, 1.0, 0.9]), np.array([2.3, 1.4, 1.5])  # occluder box
MAGENTA = np.array([255, 0, 255])


# ---------------------------------------------------------------------------- synthetic scenes
def box(lo, hi, inward: bool) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box, two triangles per side, normals into (inward) or out of the box."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[x, y, z] for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])])
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    f = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    outward = np.einsum("ij,ij->i", n, v[f].mean(1) - (lo + hi) / 2) > 0
    flip = outward == inward
    f[flip] = f[flip][:, ::-1]
    return v, f


def room_part(grey: int = ROOM_GREY) -> MeshPart:
    v, f = box(ROOM_LO, ROOM_HI, inward=True)
    z = v[f].mean(1)[:, 2]
    labels = np.where(z < 1e-6, 0, np.where(z > ROOM_HI[2] - 1e-6, 1, 2))  # floor, ceiling, wall
    return MeshPart("room", v, f, face_colors=np.full((len(f), 3), grey, np.uint8), face_labels=labels)


def occluder_part() -> MeshPart:
    v, f = box(OCC_LO, OCC_HI, inward=False)
    return MeshPart("occluder", v, f, face_colors=np.full((len(f), 3), 90, np.uint8), face_labels=np.full(len(f), 6))


def paint(X: np.ndarray) -> np.ndarray:
    """The ground-truth colour at world points (N, 3): smooth, different on every wall."""
    x, y, z = X[..., 0], X[..., 1], X[..., 2]
    r = 128 + 90 * np.sin(2 * np.pi * x / 1.2 + 0.5 * z)
    g = 128 + 90 * np.sin(2 * np.pi * y / 1.0 + 0.7 * x)
    b = 128 + 90 * np.sin(2 * np.pi * z / 0.9 + 0.4 * y)
    return np.stack([r, g, b], axis=-1)


def shoot(scene: MeshScene, camera: Camera, pose: Pose, occluder_faces: set[int] = frozenset()) -> np.ndarray:
    """A 'photo': paint() at every pixel's surface point; the occluder is magenta."""
    with renderers.create("embree", scene) as r:
        res = r.render(camera, pose)
    P = res.points_world(camera, pose)
    img = np.zeros((camera.height, camera.width, 3), np.uint8)
    img[res.mask] = np.clip(np.rint(paint(P[res.mask])), 0, 255)
    occ = np.isin(res.face_id, list(occluder_faces))
    img[occ] = MAGENTA
    return img


def render_error(scene: MeshScene, camera: Camera, pose: Pose, select=None) -> tuple[float, np.ndarray, np.ndarray]:
    """Mean |rendered - paint()| over the hit pixels (or ``select(points) -> mask``)."""
    with renderers.create("embree", scene) as r:
        res = r.render(camera, pose)
    P = res.points_world(camera, pose)
    m = res.mask.copy()
    if select is not None:
        m &= select(np.nan_to_num(P))
    err = np.abs(res.rgb[m].astype(float) - paint(P[m]))
    return float(err.mean()), res.rgb[m], P[m]


PANO = Camera.equirectangular(512)
PANO_CENTRES = [(1.0, 1.0, 1.5), (3.0, 2.0, 1.2), (2.0, 1.6, 1.8)]
NEW_VIEW = (Camera.from_fov(200, 150, 90), Pose.look_at((1.5, 2.2, 1.3), (4.0, 0.0, 0.5)))


@pytest.fixture(scope="module")
def room_sources() -> list[SourceImage]:
    scene = MeshScene([room_part()])
    poses = [Pose.from_yaw_pitch(c, 40.0 * i) for i, c in enumerate(PANO_CENTRES)]
    return [SourceImage(f"p{i}.png", PANO, p, shoot(scene, PANO, p)) for i, p in enumerate(poses)]


# ---------------------------------------------------------------------------- atlas
def test_planar_charts_group_coplanar_faces():
    v, f = box(ROOM_LO, ROOM_HI, inward=True)
    chart = planar_charts(v, f)
    assert len(np.unique(chart)) == 6
    assert np.all(chart[0::2] == chart[1::2])  # the two triangles of each side
    # a triangle soup of the same box (no shared vertex indices) charts the same way
    soup_v = v[f].reshape(-1, 3)
    soup = planar_charts(soup_v, np.arange(len(soup_v)).reshape(-1, 3))
    assert len(np.unique(soup)) == 6 and np.all(soup[0::2] == soup[1::2])
    # a finely tessellated half cylinder (0.5 degree steps) chains into one bent region, which
    # is split into one chart per face rather than flattened with distortion
    n = 360
    a = np.linspace(0, np.pi, n + 1)
    ring = np.stack([np.cos(a), np.sin(a)], 1)
    cv = np.concatenate([np.column_stack([ring, np.zeros(n + 1)]), np.column_stack([ring, np.ones(n + 1)])])
    cf = np.array([t for i in range(n) for t in ((i, i + 1, n + 2 + i), (i, n + 2 + i, n + 1 + i))])
    assert len(np.unique(planar_charts(cv, cf))) == 2 * n


def test_shelf_pack_no_overlap():
    rng = np.random.default_rng(0)
    sizes = rng.integers(1, 40, size=(300, 2))
    pos, (W, H) = shelf_pack(sizes)
    grid = np.zeros((H, W), np.int32)
    for (x, y), (w, h) in zip(pos, sizes):
        grid[y:y + h, x:x + w] += 1
    assert grid.max() == 1 and grid.sum() == (sizes[:, 0] * sizes[:, 1]).sum()
    assert max(W, H) < 2.5 * min(W, H)  # roughly square
    with pytest.raises(ValueError, match="texel size"):
        shelf_pack([[100, 100]], max_side=50)


def bumpy_grid(n: int = 8, cell: float = 0.5, seed: int = 1) -> MeshPart:
    """A DSM-like height field: no two faces coplanar, so every face is left to pairing."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.arange(n + 1) * cell, np.arange(n + 1) * cell)
    v = np.column_stack([x.ravel(), y.ravel(), rng.uniform(0, 0.4, x.size)])
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return MeshPart("grid", v, f, face_colors=np.full((len(f), 3), 100, np.uint8))


def test_pairs_of_faces_share_charts():
    part = bumpy_grid()
    f1, f2, k = pair_faces(part.vertices, part.faces, np.arange(part.n_faces))
    assert len(f1) == part.n_faces // 2  # every grid cell's two halves (the longest edge is the diagonal)
    assert len(np.unique(np.concatenate([f1, f2]))) == part.n_faces
    e1 = {tuple(sorted(part.faces[a][[i, (i + 1) % 3]])) for a, i in zip(f1, k)}
    assert all(len(set(part.faces[a]) & set(part.faces[b])) == 2 for a, b in zip(f1, f2)) and len(e1) == len(f1)
    # in the atlas too (a few faces may instead join a near-coplanar neighbour's planar chart)
    assert part.n_faces // 2 <= build_atlas(part, 0.05).n_charts <= part.n_faces // 2 + 4


@pytest.mark.parametrize("make", [room_part, bumpy_grid])
def test_atlas_is_isometric_and_faces_keep_order(make):
    part = make()
    texel = 0.05
    atlas = build_atlas(part, texel)
    v = part.vertices.astype(float)
    # new vertices sit where the originals were, faces in the same order
    np.testing.assert_allclose(v[atlas.vertex_index][atlas.faces], v[part.faces], atol=1e-6)
    # every face's uv triangle has its 3D area at texel_size metres per texel
    W, H = atlas.size
    uvp = atlas.uv[atlas.faces].astype(float) * [W, H]
    e1, e2 = uvp[:, 1] - uvp[:, 0], uvp[:, 2] - uvp[:, 0]
    a_uv = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    p = v[part.faces]
    a_3d = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    np.testing.assert_allclose(a_uv * texel ** 2, a_3d, rtol=1e-4)
    # neighbouring texels of one face are texel_size apart on the surface
    fid = atlas.texel_face
    X = np.zeros(fid.shape + (3,))
    X[fid >= 0] = np.einsum("nk,nkc->nc", atlas.texel_bary, v[part.faces[fid[fid >= 0]]])
    same = (fid[:, :-1] >= 0) & (fid[:, :-1] == fid[:, 1:])
    step = np.linalg.norm(X[:, 1:] - X[:, :-1], axis=-1)[same]
    np.testing.assert_allclose(step, texel, rtol=1e-4)
    # texel centres per face ~ its area / texel^2 (all of the surface is sampled once, no
    # overlaps), up to the texels cut by its border
    counts = np.bincount(fid[fid >= 0], minlength=part.n_faces)
    perimeter = np.linalg.norm(p - np.roll(p, 1, axis=1), axis=2).sum(axis=1)
    assert np.all(np.abs(counts * texel ** 2 - a_3d) <= 0.5 * perimeter * texel)
    assert abs(counts.sum() * texel ** 2 - a_3d.sum()) < 0.03 * a_3d.sum()


# ---------------------------------------------------------------------------- accuracy
@pytest.mark.parametrize("mode,blend,limit", [("texture", "best", 4.0), ("texture", "weighted", 6.0),
                                              ("vertex", "best", 6.0)])
def test_colorized_room_matches_paint_from_new_view(room_sources, mode, blend, limit):
    scene = MeshScene([room_part()])
    out, stats = colorize(scene, room_sources, mode=mode, blend=blend, texel_size_m=0.05,
                          max_edge_m=0.1 if mode == "vertex" else None)
    assert stats.coverage == pytest.approx(1.0, abs=1e-3)  # three panoramas inside a box see it all
    assert stats.n_faces_unseen == 0 and stats.used == [s.name for s in room_sources]
    assert sum(stats.samples_per_image.values()) == stats.n_covered == stats.n_samples
    assert stats.total_area_m2 == pytest.approx(2 * (4 * 3 + 4 * 2.5 + 3 * 2.5))
    err, _, _ = render_error(out, *NEW_VIEW)
    base, _, _ = render_error(scene, *NEW_VIEW)  # the plain grey room, for scale
    assert err < limit and base > 40
    # labels follow the faces (vertex mode subdivides them)
    part = out.parts[0]
    z = part.vertices[part.faces].mean(1)[:, 2]
    want = np.where(z < 1e-6, 0, np.where(z > ROOM_HI[2] - 1e-6, 1, 2))
    np.testing.assert_array_equal(part.face_labels, want)
    if mode == "texture":
        assert part.texture is not None and part.uv is not None and len(part.faces) == 12


def test_best_source_is_the_closest_frontal_view(room_sources):
    """'best' picks the highest |cos| f / d: on the floor under a panorama, that panorama."""
    scene = MeshScene([room_part()])
    out, stats = colorize(scene, room_sources, mode="vertex", max_edge_m=0.1)
    v = out.parts[0].vertices
    src = stats.sources[0]
    for k, c in enumerate(PANO_CENTRES):
        near = (np.abs(v[:, 2]) < 1e-6) & (np.hypot(v[:, 0] - c[0], v[:, 1] - c[1]) < 1.0) \
            & (np.hypot(v[:, 0] - c[0], v[:, 1] - c[1]) > 0.7)  # outside the nadir cap
        w = []
        for s in room_sources:
            d = v[near] - s.pose.center
            dist = np.linalg.norm(d, axis=1)
            cos = np.abs(d[:, 2]) / dist  # the floor's normal is z; straight down is -z
            usable = (cos >= 0.1) & (cos < np.cos(np.radians(20.0)))  # grazing limit, nadir cap
            w.append(np.where(usable, cos / dist, -1.0))
        want = np.argmax(np.stack(w), axis=0)
        assert near.sum() > 20
        np.testing.assert_array_equal(src[near], want)


def test_nadir_cap_of_panoramas_is_ignored(room_sources):
    scene = MeshScene([room_part()])
    one = room_sources[:1]
    c = np.asarray(PANO_CENTRES[0])
    for deg in (0.0, 30.0):
        out, stats = colorize(scene, one, mode="vertex", max_edge_m=0.1, pano_nadir_deg=deg)
        v = out.parts[0].vertices
        d = v - c
        angle = np.degrees(np.arccos(np.clip(-d[:, 2] / np.linalg.norm(d, axis=1), -1, 1)))
        floor = np.abs(v[:, 2]) < 1e-6
        seen = stats.sources[0] >= 0
        if deg == 0:
            assert seen[floor].all()
        else:
            assert not seen[floor & (angle < deg - 0.5)].any() and seen[floor & (angle > deg + 0.5)].all()


# ---------------------------------------------------------------------------- exclusion
def test_exclude_uncovers_what_only_that_image_saw(tmp_path):
    scene = MeshScene([room_part()])
    cam = Camera.from_fov(160, 120, 60)
    poses = {"a.png": Pose.look_at((2.5, 1.5, 1.25), (4.0, 1.5, 1.25)),  # sees only the wall x = 4
             "b.png": Pose.look_at((2.0, 1.5, 1.25), (0.0, 1.5, 1.25)),
             "c.png": Pose.look_at((2.0, 1.0, 1.25), (2.0, 3.0, 1.25))}
    srcs = [SourceImage(n, cam, p, shoot(scene, cam, p)) for n, p in poses.items()]
    wall = np.flatnonzero(np.all(np.abs(scene.parts[0].vertices[scene.parts[0].faces][:, :, 0] - 4.0) < 1e-6, axis=1))
    assert len(wall) == 2
    _, full = colorize(scene, srcs, texel_size_m=0.05)
    assert np.all(full.face_coverage[wall] > 0.1)
    # the excluded image is never read: a path that does not exist is fine
    gone = [SourceImage("a.png", cam, poses["a.png"], tmp_path / "missing.png")] + srcs[1:]
    out, loo = colorize(scene, gone, texel_size_m=0.05, exclude={"a.png"})
    assert loo.used == ["b.png", "c.png"] and loo.excluded == ["a.png"]
    np.testing.assert_array_equal(loo.face_coverage[wall], 0.0)
    others = np.setdiff1d(np.arange(12), wall)
    np.testing.assert_allclose(loo.face_coverage[others], full.face_coverage[others])
    assert loo.coverage < full.coverage
    # the uncovered wall keeps the mesh's own colour
    view = Pose.look_at((1.0, 1.5, 1.25), (4.0, 1.5, 1.25))
    with renderers.create("embree", out) as r:
        res = r.render(cam, view)
    P = res.points_world(cam, view)
    on_wall = res.mask & (np.abs(np.nan_to_num(P[..., 0]) - 4.0) < 1e-3)
    assert on_wall.sum() > 1000 and np.all(res.rgb[on_wall] == ROOM_GREY)
    with pytest.raises(ValueError, match="not among the images"):
        colorize(scene, srcs, exclude={"nope.png"})


def test_fold_split():
    from meshloc.evaluation.folds import fold_split

    names = [f"n{i}" for i in range(7)]
    folds = fold_split(names, 3, seed=None)  # round-robin in the given order (mesh colorize --folds)
    assert sorted(sum(folds, [])) == sorted(names) and folds[1] == ["n1", "n4"]
    seeded = fold_split(names, 3, seed=0)  # a seeded permutation dealt round-robin, each fold in order
    assert sorted(sum(seeded, [])) == sorted(names) and seeded == fold_split(names, 3, seed=0)
    assert all(f == sorted(f, key=names.index) for f in seeded) and seeded != folds
    with pytest.raises(ValueError):
        fold_split(names, 0, seed=None)


# ---------------------------------------------------------------------------- occlusion
def in_shadow(eye: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Does the segment eye -> X cross the occluder box? (slab test, independent of Embree)."""
    d = X - eye
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (OCC_LO - eye) / d
        t1 = (OCC_HI - eye) / d
    lo = np.nanmax(np.minimum(t0, t1), axis=1)
    hi = np.nanmin(np.maximum(t0, t1), axis=1)
    return (hi >= np.maximum(lo, 0)) & (lo < 1)


@pytest.fixture(scope="module")
def occluded():
    """Room + occluder; A looks at the wall y = 0 through the occluder, B sees that wall from the side."""
    scene = MeshScene([room_part(), occluder_part()])
    occ = set(range(scene.parts[1].face_offset, scene.n_faces))
    cam = Camera.from_fov(200, 150, 90)
    a = Pose.look_at((2.0, 2.5, 1.2), (2.0, 0.0, 1.2))
    b = Pose.look_at((0.5, 1.2, 1.2), (2.5, 0.0, 1.2))
    return scene, [SourceImage("a", cam, a, shoot(scene, cam, a, occ)), SourceImage("b", cam, b, shoot(scene, cam, b, occ))]


def test_occluder_is_not_painted_onto_the_wall_behind(occluded):
    scene, srcs = occluded
    a, b = srcs
    out, stats = colorize(scene, srcs, mode="vertex", max_edge_m=0.05)
    v = out.parts[0].vertices.astype(float)
    src = stats.sources[0]
    wall = np.abs(v[:, 1]) < 1e-6
    uv, vis = a.camera.project(a.pose.transform(v))
    shadow = wall & in_shadow(a.pose.center, v) & vis
    assert shadow.sum() > 100
    assert not np.any(src[shadow] == 0)  # never from A, whose view of it is blocked
    assert np.all(src[shadow] == 1)  # B sees all of it
    rgb = out.parts[0].colors[shadow].astype(float)
    assert np.abs(rgb - paint(v[shadow])).mean() < 6
    assert np.all(np.abs(rgb - MAGENTA).sum(axis=1) > 120)
    # without B the shadow stays uncovered, while the rest of A's view of the wall comes from A
    out_a, only_a = colorize(scene, srcs, mode="vertex", max_edge_m=0.05, exclude={"b"})
    src_a = only_a.sources[0]
    lit = wall & vis & ~in_shadow(a.pose.center, v)
    assert lit.sum() > 500
    np.testing.assert_array_equal(src_a[shadow], -1)
    np.testing.assert_array_equal(out_a.parts[0].colors[shadow], ROOM_GREY)
    assert np.mean(src_a[lit] == 0) > 0.99  # a few on the shadow's rim: within the tolerance
    # the occluder itself gets its magenta from the images
    ov = out.parts[1].vertices.astype(float)
    gap = np.minimum(np.abs(ov - OCC_LO), np.abs(ov - OCC_HI))  # per axis, to the box's bounds
    inner = (np.sort(gap, axis=1)[:, 1] > 0.1) & (stats.sources[1] >= 0)  # 10 cm inside a side: no silhouette
    assert inner.sum() > 20
    assert np.abs(out.parts[1].colors[inner].astype(float) - MAGENTA).max() < 3


def test_occlusion_in_texture_mode_and_single_atlas(occluded):
    scene, srcs = occluded
    a = srcs[0]
    out, stats = colorize(scene, srcs, texel_size_m=0.04, exclude={"b"})
    assert len(stats.texture_sizes) == 2
    cam = Camera.from_fov(200, 150, 90)
    side = Pose.look_at((0.5, 1.2, 1.2), (2.5, 0.0, 1.2))  # B's pose: sees the shadow
    with renderers.create("embree", out) as r:
        res = r.render(cam, side)
    P = np.nan_to_num(res.points_world(cam, side))
    wall = res.mask & (np.abs(P[..., 1]) < 1e-3)
    flat = P.reshape(-1, 3)
    _, vis = a.camera.project(a.pose.transform(flat))
    sh = in_shadow(a.pose.center, flat).reshape(wall.shape)
    core = wall & sh & vis.reshape(wall.shape)
    # stay a texel clear of the shadow's rim (bilinear lookups and texel size)
    core &= cv2.erode(core.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    lit = wall & ~sh & vis.reshape(wall.shape)
    lit &= cv2.erode(lit.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    assert core.sum() > 300 and lit.sum() > 300
    assert np.all(res.rgb[core] == ROOM_GREY)  # uncovered: the mesh's own colour, no magenta
    assert np.abs(res.rgb[lit].astype(float) - paint(P[lit])).mean() < 6
    # one texture for PLY: the same render
    merged = single_atlas(out)
    assert len(merged.parts) == 1
    np.testing.assert_array_equal(merged.face_labels, out.face_labels)
    with renderers.create("embree", merged) as r:
        res2 = r.render(cam, side)
    np.testing.assert_array_equal(res2.face_id, res.face_id)
    assert np.abs(res2.rgb.astype(int) - res.rgb.astype(int)).max() <= 1


# ---------------------------------------------------------------------------- CLI
def write_room_dataset(root: Path, sources: list[SourceImage]) -> None:
    from meshloc.datasets import DatasetInfo, Query, write_dataset
    from meshloc.meshes.io import save_scene

    save_scene(MeshScene([room_part()]), root / "mesh" / "room.ply")
    (root / "queries").mkdir(parents=True)
    for s in sources:
        cv2.imwrite(str(root / "queries" / s.name), cv2.cvtColor(s.image, cv2.COLOR_RGB2BGR))
    info = DatasetInfo(name="room", kind="indoor", crs=None, origin=(0.0, 0.0, 0.0), mesh=("mesh/room.ply",))
    write_dataset(root, info, [Query(s.name, s.camera, root / "queries" / s.name) for s in sources],
                  gt={s.name: s.pose for s in sources})


def test_cli_colorize(tmp_path, room_sources):
    from meshloc.cli import app
    from meshloc.commands import mesh as mesh_cmd
    from meshloc.meshes.io import load_scene

    assert typing.get_args(mesh_cmd.Mode) == col.MODES
    assert typing.get_args(mesh_cmd.Blend) == col.BLENDS
    assert typing.get_args(mesh_cmd.Uncovered) == col.UNCOVERED
    root = tmp_path / "ds"
    write_room_dataset(root, room_sources)
    runner = CliRunner()
    glb = tmp_path / "out.glb"
    res = runner.invoke(app, ["mesh", "colorize", "--images", str(root), "--out", str(glb),
                              "--texel-size", "0.05", "--exclude", "p1.png", "--stats", str(tmp_path / "s.json")])
    assert res.exit_code == 0, res.output
    assert "coverage 100.0%" in res.output and "1 excluded" in res.output
    scene = load_scene(glb)
    assert all(p.texture is not None for p in scene.parts)
    err, _, _ = render_error(scene, *NEW_VIEW)
    assert err < 5
    # PLY: one texture; vertex mode with a fold excluded
    ply = tmp_path / "out.ply"
    res = runner.invoke(app, ["mesh", "colorize", "--images", str(root), "--out", str(ply), "--mesh",
                              str(root / "mesh" / "room.ply"), "--texel-size", "0.05"])
    assert res.exit_code == 0, res.output
    assert load_scene(ply).parts[0].texture is not None
    res = runner.invoke(app, ["mesh", "colorize", "--images", str(root), "--out", str(tmp_path / "v.ply"),
                              "--mode", "vertex", "--max-edge", "0.2", "--folds", "3", "--fold", "0"])
    assert res.exit_code == 0, res.output
    assert "1 excluded" in res.output and load_scene(tmp_path / "v.ply").parts[0].colors is not None
    res = runner.invoke(app, ["mesh", "colorize", "--images", str(root), "--out", str(glb), "--exclude", "nope.png"])
    assert res.exit_code == 2 and "nope.png" in res.output


# ---------------------------------------------------------------------------- ZInD
def _corr(a: np.ndarray, b: np.ndarray, m: np.ndarray) -> float:
    x, y = a[m].astype(float), b[m].astype(float)
    x, y = x - x.mean(), y - y.mean()
    return float((x * y).sum() / np.sqrt((x * x).sum() * (y * y).sum()))


@needs_tour
def test_zind_leave_one_out_predicts_the_held_out_panorama():
    from meshloc.datasets.zind import load_zind_tour

    floor = load_zind_tour(TOUR)[0]
    per_room = collections.Counter(p.room_id for p in floor.panos)
    held = next(p for p in floor.panos if per_room[p.room_id] >= 3)
    width = 512
    srcs = []
    for p in floor.panos:
        cam = p.camera.scaled(width)
        img = p.image_path if p is held else cv2.resize(read_rgb(p.image_path), cam.size, interpolation=cv2.INTER_AREA)
        srcs.append(SourceImage(p.name, cam, p.pose, img))
    out, stats = colorize(floor.scene, srcs, texel_size_m=0.1, exclude={held.name})
    assert held.name not in stats.used and len(stats.used) == len(floor.panos) - 1
    assert stats.coverage > 0.85
    cam = held.camera.scaled(256)
    real = cv2.cvtColor(cv2.resize(read_rgb(held.image_path), cam.size, interpolation=cv2.INTER_AREA),
                        cv2.COLOR_RGB2GRAY)
    # compare away from the nadir (tripod) and the zenith
    rows = np.zeros((cam.height, cam.width), bool)
    rows[int(0.1 * cam.height):int(0.85 * cam.height)] = True

    def grey_render(scene, pose):
        with renderers.create("embree", scene) as r:
            res = r.render(cam, pose)
        return cv2.cvtColor(res.rgb, cv2.COLOR_RGB2GRAY), res.mask & rows

    g, m = grey_render(out, held.pose)
    c_true = _corr(g, real, m)
    g0, m0 = grey_render(floor.scene, held.pose)
    c_plain = _corr(g0, real, m0)
    c_yaw = []
    for dy in (90.0, 180.0):
        gy, my = grey_render(out, Pose.from_yaw_pitch(held.center, held.yaw_deg + dy))
        c_yaw.append(_corr(gy, real, my))
    print(f"held-out {held.name}: corr {c_true:.3f}, plain mesh {c_plain:.3f}, wrong yaw {np.round(c_yaw, 3)}, "
          f"coverage {stats.coverage:.3f}")
    assert c_true > 0.6
    assert c_true > c_plain + 0.15
    assert c_true > max(c_yaw) + 0.15

"""View-dependent projective texturing (renderers.projective).

Synthetic rooms painted with a known colour function (tests/test_colorize.py's paint(), shot
by Embree) or with one flat colour per source, so that which source coloured a pixel can be
read back and checked against the angular rule computed here independently; the off-mesh
test photographs a box the rendered mesh does not have, as a layout mesh lacks furniture.
"""

from __future__ import annotations

import numpy as np
import pytest

from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.geometry.scene import MeshScene
from meshloc.meshes.colorize import colorize
from renderers.projective import ProjectiveRenderer, ProjectiveSource
from test_colorize import MAGENTA, PANO, PANO_CENTRES, in_shadow, occluder_part, paint, room_part, shoot

import renderers

VIEW = Camera.from_fov(200, 150, 90)


def sources_of(scene, centres, occluder=frozenset(), camera=PANO):
    poses = [Pose.from_yaw_pitch(c, 40.0 * i) for i, c in enumerate(centres)]
    return [ProjectiveSource(f"p{i}", camera, p, shoot(scene, camera, p, occluder)) for i, p in enumerate(poses)]


def test_render_reproduces_the_painted_room_from_a_new_view():
    scene = MeshScene([room_part()])
    pose = Pose.look_at((1.5, 2.2, 1.3), (4.0, 0.0, 0.5))
    with ProjectiveRenderer(renderers.create("embree", scene), sources_of(scene, PANO_CENTRES)) as r:
        res = r.render(VIEW, pose)
    P = res.points_world(VIEW, pose)[res.mask]
    err = np.abs(res.rgb[res.mask].astype(float) - paint(P))
    assert res.mask.all() and err.mean() < 3 and np.percentile(err, 99) < 20
    # the base render alone is the flat grey room
    with renderers.create("embree", scene) as base:
        assert np.abs(base.render(VIEW, pose).rgb[res.mask].astype(float) - paint(P)).mean() > 40


def test_each_pixel_takes_the_source_whose_ray_is_nearest_the_render_ray():
    scene = MeshScene([room_part()])
    centres = [np.array([1.0, 1.0, 1.2]), np.array([3.0, 2.0, 1.2])]
    flat = [(250, 0, 0), (0, 0, 250)]
    srcs = [ProjectiveSource(f"s{i}", PANO, Pose.from_yaw_pitch(c, 0.0),
                             np.full((PANO.height, PANO.width, 3), flat[i], np.uint8)) for i, c in enumerate(centres)]
    eye = np.array([2.0, 1.5, 1.5])
    pose = Pose.look_at(eye, (2.0, 0.0, 1.0))
    with ProjectiveRenderer(renderers.create("embree", scene), srcs, nadir_deg=0) as r:
        res = r.render(VIEW, pose)
        at_source = r.render(VIEW, Pose.look_at(centres[0], (2.0, 3.0, 1.0)))
    X = res.points_world(VIEW, pose)[res.mask]
    view = (X - eye) / np.linalg.norm(X - eye, axis=1, keepdims=True)
    cos = [np.einsum("ij,ij->i", (X - c) / np.linalg.norm(X - c, axis=1, keepdims=True), view) for c in centres]
    want = np.where(cos[0] > cos[1], 0, 1)
    got = np.where(res.rgb[res.mask][:, 0] > 128, 0, 1)
    clear = np.abs(cos[0] - cos[1]) > 1e-3  # off the boundary between the two
    assert 0.1 < want.mean() < 0.9  # both sources take part
    np.testing.assert_array_equal(got[clear], want[clear])
    # a camera standing at a source sees the room exactly as that source did
    assert np.all(at_source.rgb[at_source.mask] == flat[0])


def test_an_occluded_source_gives_way_to_one_that_sees_the_point():
    scene = MeshScene([room_part(), occluder_part()])
    occ = set(range(scene.parts[1].face_offset, scene.n_faces))
    a, b = np.array([2.0, 2.5, 1.2]), np.array([0.5, 1.2, 1.2])
    srcs = [ProjectiveSource(n, PANO, Pose.from_yaw_pitch(c, 0.0), shoot(scene, PANO, Pose.from_yaw_pitch(c, 0.0), occ))
            for n, c in (("a", a), ("b", b))]
    eye = a + np.array([0.0, 0.1, 0.0])  # just behind A: A's rays are the nearest wherever A sees
    pose = Pose.look_at(eye, (2.0, 0.0, 1.2))
    with ProjectiveRenderer(renderers.create("embree", scene), srcs) as r:
        res = r.render(VIEW, pose)
    P = np.nan_to_num(res.points_world(VIEW, pose))
    wall = res.mask & (np.abs(P[..., 1]) < 1e-6)
    shadow = wall & in_shadow(a, P.reshape(-1, 3)).reshape(wall.shape) & ~in_shadow(b, P.reshape(-1, 3)).reshape(wall.shape)
    assert shadow.sum() > 30
    rgb = res.rgb[shadow].astype(float)
    assert np.abs(rgb - paint(P[shadow])).mean() < 8  # from B, not A's magenta occluder
    assert np.all(np.abs(rgb - MAGENTA).sum(axis=1) > 120)


def test_off_mesh_objects_appear_where_a_photo_from_the_render_pose_shows_them():
    """Photos of a room with a box in it; the rendered mesh is the bare room (a layout mesh)."""
    real = MeshScene([room_part(), occluder_part()])
    occ = set(range(real.parts[1].face_offset, real.n_faces))
    bare = MeshScene([room_part()])
    centres = [(1.0, 2.4, 1.3), (3.2, 2.5, 1.4), (0.6, 0.5, 1.6)]
    srcs = sources_of(real, centres, occ)
    pose = Pose.look_at((1.15, 2.6, 1.3), (2.0, 1.2, 1.2))  # 25 cm from the first source
    truth = np.all(shoot(real, VIEW, pose, occ) == MAGENTA, axis=-1)
    with ProjectiveRenderer(renderers.create("embree", bare), srcs) as r:
        proj = r.render(VIEW, pose).rgb
    atlas, _ = colorize(bare, [(s.image, s.camera, s.pose, s.name) for s in srcs], mode="vertex", max_edge_m=0.05)
    with renderers.create("embree", atlas) as r:
        flat = r.render(VIEW, pose).rgb

    def iou(img):
        m = np.abs(img.astype(int) - MAGENTA).sum(axis=-1) < 60
        return (m & truth).sum() / (m | truth).sum()

    assert truth.sum() > 500
    # 25 cm of parallax shift the box a little (IoU 0.67 here); the atlas paints it on the wall far off
    assert iou(proj) > 0.6 and iou(flat) < 0.3


def test_panorama_nadir_is_not_read():
    scene = MeshScene([room_part()])
    c = np.array([2.0, 1.5, 1.5])
    src = ProjectiveSource("p", PANO, Pose.from_yaw_pitch(c, 0.0), np.full((PANO.height, PANO.width, 3), 250, np.uint8))
    pose = Pose.look_at(c + np.array([0.0, 0.0, 0.5]), c - np.array([0.0, 0.01, 1.5]))  # looking down at the floor
    with ProjectiveRenderer(renderers.create("embree", scene), [src], nadir_deg=20) as r:
        res = r.render(VIEW, pose)
    P = res.points_world(VIEW, pose)
    d = P[res.mask] - c
    below = -d[:, 2] / np.linalg.norm(d, axis=1)
    rgb = res.rgb[res.mask][:, 0]
    assert (below > np.cos(np.radians(19))).sum() > 100 and (below < np.cos(np.radians(21))).sum() > 100
    assert np.all(rgb[below > np.cos(np.radians(19))] == 200)  # the base render's grey
    assert np.all(rgb[below < np.cos(np.radians(21))] == 250)


def test_bad_sources_are_refused():
    scene = MeshScene([room_part()])
    base = renderers.create("embree", scene)
    with pytest.raises(ValueError, match="source 'p' is 10x5"):
        ProjectiveRenderer(base, [ProjectiveSource("p", PANO, Pose.from_yaw_pitch((1, 1, 1), 0), np.zeros((5, 10, 3), np.uint8))])
    with pytest.raises(ValueError, match="nearest >= 1"):
        ProjectiveRenderer(base, [], nearest=0)
    base.close()


def test_eval_config_knob():
    from meshloc.evaluation.indoor import IndoorEvalConfig

    with pytest.raises(ValueError, match="projective_sources"):
        IndoorEvalConfig(projective_sources=-1)


def test_eval_builds_the_projective_renderer_from_the_folds_sources():
    from meshloc.evaluation.folds import Fold
    from meshloc.evaluation.indoor import IndoorEvalConfig, projective_renderer

    scene = MeshScene([room_part()])
    srcs = sources_of(scene, PANO_CENTRES)
    fold = Fold(0, ["q.jpg"], scene, set(), [(s.image, s.camera, s.pose, s.name) for s in srcs])
    base = renderers.create("embree", scene)
    assert projective_renderer(base, fold, IndoorEvalConfig()) is None  # off by default: the atlas
    r = projective_renderer(base, fold, IndoorEvalConfig(projective_sources=2))
    assert isinstance(r, ProjectiveRenderer) and r.nearest == 2 and [s[0].name for s in r.sources] == ["p0", "p1", "p2"]
    pose = Pose.look_at((1.5, 2.2, 1.3), (4.0, 0.0, 0.5))
    res = r.render(VIEW, pose)
    assert np.abs(res.rgb[res.mask].astype(float) - paint(res.points_world(VIEW, pose)[res.mask])).mean() < 3
    r.close()

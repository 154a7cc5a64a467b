"""The wall-scan layout path (meshloc.indoor.scan): the wall field, the floor plan's planes, lifting
a photo's lines through gravity and the camera height, localization in a furnished L-shaped room and
no_fix in a symmetric one (generated rooms with known answers)."""

from __future__ import annotations

import numpy as np
import pytest

import renderers
from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.indoor.scan import ScanConfig, ScanLocalizer, wall_scan
from meshloc.indoor.walls import WallField, by_direction, direction_weights, plan_lines
from meshloc.meshes.floorplan import Room
from meshloc.synth.rooms import Furniture, furnished, l_room, photo_noise, room_poses

CAM = Camera.from_fov(320, 240, 90)


def test_wall_field_is_the_truncated_distance_and_the_nearest_walls_direction():
    f = WallField.of_walls([np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0]])], np.array([-1.0, -1.0]),
                           np.array([3.0, 2.0]), 0.01, 0.1)
    v, a = f.sample(np.array([[1.0, 0.05], [1.0, 0.2], [1.97, 0.5], [10.0, 10.0]]), with_angle=True)
    assert v[0] == pytest.approx(1 - 0.5 ** 2, abs=0.03)  # 5 cm from the first segment, tau 10 cm
    assert v[1] == 0.0 and v[3] == 0.0  # beyond tau; outside the grid
    assert a[0] == pytest.approx(0.0, abs=1e-6) and a[2] == pytest.approx(np.pi / 2, abs=1e-6)


def test_direction_bins_split_walls_and_share_each_direction_between_the_two_nearest_bins():
    square = np.array([[0, 0], [4, 0], [4, 3], [0, 3], [0, 0]], np.float64)
    diag = np.array([[0, 0], [1, 1]], np.float64)
    bins = by_direction([square, diag], 4)
    assert [len(b) for b in bins] == [2, 1, 2, 0]  # east-west, the diagonal, north-south, none at 135 degrees
    theta = np.radians(np.array([0.0, 22.5, 45.0, 179.0, 100.0]))
    a = direction_weights(theta, 4)
    np.testing.assert_allclose(a.sum(axis=0), 1.0)
    np.testing.assert_allclose(a[:, 0], [1, 0, 0, 0], atol=1e-12)  # on a bin's centre: all of it there
    np.testing.assert_allclose(a[[0, 1], 1], [0.5, 0.5])  # half-way: shared equally
    assert a[0, 3] > 0.9 and a[3, 3] > 0  # 179 degrees is next to 0 (directions are mod 180)
    assert a[2, 4] > a[3, 4] > 0 and a[0, 4] == a[1, 4] == 0  # 100 degrees: mostly 90, some 135


def test_plan_lines_put_door_and_window_edges_on_their_own_planes():
    room, _ = l_room()
    lines = plan_lines([room])
    assert set(lines) == {0.0, 0.85, 0.9, 1.95, 2.0, 2.05, 2.6}
    assert len(lines[0.0]) == len(lines[2.6]) == 1 and len(lines[2.0]) == 1 and len(lines[2.05]) == 2
    np.testing.assert_allclose(lines[2.05][0], [[1.0, 0.0], [1.9, 0.0]])  # the south door's lintel


@pytest.mark.parametrize("yaw,pitch,roll", [(30.0, 0.0, 0.0), (200.0, 8.0, -3.0), (290.0, -9.0, 2.0)])
def test_lifted_lines_of_a_layout_render_fall_on_the_floor_plan_at_the_true_pose(yaw, pitch, roll):
    """Gravity (pitch, roll), yaw and height conventions: at the true pose the bare room's lines are
    all explained; 20 cm nearer or further along the view, or 3 degrees off, much less is."""
    room, _ = l_room()
    _, bare = furnished([room])
    loc = ScanLocalizer([room])
    c = np.array([2.0, 1.4, 1.45])
    img = renderers.create("embree", bare).render(CAM, Pose.from_yaw_pitch(c, yaw, pitch, roll)).rgb
    scan = wall_scan(img, CAM, pitch, roll, loc.config)
    at = lambda xy, y: loc.score(scan, float(c[2]), Pose.from_yaw_pitch([*xy, c[2]], y))  # noqa: E731
    truth = at(c[:2], yaw)
    assert truth > 0.85, truth
    forward = np.array([np.sin(np.radians(yaw)), np.cos(np.radians(yaw))])  # yaw: clockwise from north (+y)
    assert at(c[:2] + 0.2 * forward, yaw) < truth - 0.15 and at(c[:2] - 0.2 * forward, yaw) < truth - 0.15
    assert at(c[:2], yaw + 3.0) < truth - 0.15 and at(c[:2], yaw - 3.0) < truth - 0.15


@pytest.mark.parametrize("directions", [4, 0], ids=["direction bins", "undirected"])
def test_scan_path_localizes_photos_of_a_furnished_room_and_no_wrong_fix(directions):
    room, furn = l_room()
    scene, _ = furnished([room], furn)
    rq = renderers.create("embree", scene)
    loc = ScanLocalizer([room], ScanConfig(coarse_directions=directions))
    rng = np.random.default_rng(11)
    right = ok = 0
    for gt in room_poses(room, furn, 6, rng, tilt_deg=10.0):
        yaw, pitch, roll = gt.yaw_pitch_roll
        res = loc.localize(photo_noise(rq.render(CAM, gt).rgb, rng), CAM, float(gt.center[2]), pitch, roll)
        t, r = gt.error(res.best) if res.best is not None else (np.inf, np.inf)
        right += t <= 0.3 and r <= 5
        if res.pose is not None:
            ok += 1
            assert t <= 0.3 and r <= 5, (t, r, res.score, res.margin)
    assert right >= 4 and ok >= 2, (right, ok)


def test_scan_path_gives_no_fix_in_a_symmetric_room():
    """A rectangle without doors or windows is itself turned by 180 degrees: never a guess."""
    room = Room("s", np.array([(0, 0), (5.0, 0), (5.0, 3.6), (0, 3.6)], np.float64), 2.5)
    furn = (Furniture((4.0, 2.9), (1.0, 0.5, 0.8)),)
    scene, _ = furnished([room], furn)
    rq = renderers.create("embree", scene)
    loc = ScanLocalizer([room])
    rng = np.random.default_rng(2)
    for gt in room_poses(room, furn, 4, rng):
        res = loc.localize(photo_noise(rq.render(CAM, gt).rgb, rng), CAM, float(gt.center[2]))
        assert res.pose is None and res.reason.startswith("layout scan"), res.reason


def test_scan_path_refuses_bad_input_with_one_line():
    room, _ = l_room()
    with pytest.raises(ValueError, match="no rooms"):
        ScanLocalizer([])
    with pytest.raises(ValueError, match="coarse_directions"):
        ScanConfig(coarse_directions=-1)
    loc = ScanLocalizer([room])
    img = np.zeros((240, 320, 3), np.uint8)
    with pytest.raises(ValueError, match="no such room in the floor plan: attic"):
        loc.localize(img, CAM, 1.5, rooms=["living", "attic"])
    with pytest.raises(ValueError, match="perspective photo"):
        loc.localize(np.zeros((256, 512, 3), np.uint8), Camera.equirectangular(512, 256), 1.5)
    with pytest.raises(ValueError, match="camera height"):
        loc.localize(img, CAM, 0.0)
    res = loc.localize(img, CAM, 1.5)  # a black photo has no lines: no_fix, not a guess
    assert res.pose is None and res.best is None and "too few line points" in res.reason

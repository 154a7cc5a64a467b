"""Pose algebra against independent references (scipy rotations, explicit matrices)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from meshloc.geometry.pose import Pose, PoseError, quat_to_rotmat, rotmat_to_quat, yaw_pitch_roll_to_R


def random_pose(rng) -> Pose:
    return Pose(Rotation.random(random_state=rng.integers(1 << 31)).as_matrix(), rng.normal(size=3) * 10)


def _hamilton_matrix(q) -> np.ndarray:
    """The rotation matrix of a unit Hamilton quaternion (w, x, y, z), written out."""
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def test_quaternion_is_hamilton_scalar_first():
    rng = np.random.default_rng(0)
    for _ in range(200):
        q = rng.normal(size=4) * rng.uniform(1e-3, 1e3)  # any non-zero scale is normalised
        u = q / np.linalg.norm(q)
        np.testing.assert_allclose(quat_to_rotmat(q), _hamilton_matrix(u), rtol=0, atol=1e-12)
        q2 = rotmat_to_quat(_hamilton_matrix(u))
        assert q2[0] >= 0
        np.testing.assert_allclose(q2, u if u[0] >= 0 else -u, rtol=0, atol=1e-12)
    # (cos t/2, 0, 0, sin t/2) turns x towards y by t (right-handed, about +z)
    t = np.radians(30.0)
    np.testing.assert_allclose(quat_to_rotmat([np.cos(t / 2), 0, 0, np.sin(t / 2)]) @ [1, 0, 0],
                               [np.cos(t), np.sin(t), 0], atol=1e-15)
    for bad in ([0, 0, 0, 0], [np.nan, 0, 0, 1], [np.inf, 0, 0, 0]):
        with pytest.raises(PoseError, match="finite and non-zero"):
            quat_to_rotmat(bad)


def test_compose_inverse_center():
    rng = np.random.default_rng(1)
    a, b = random_pose(rng), random_pose(rng)
    X = rng.normal(size=(20, 3))
    assert np.allclose((a @ b).transform(X), a.transform(b.transform(X)))
    assert np.allclose((a @ a.inverse()).matrix, np.eye(4))
    assert np.allclose(a.transform(a.center[None]), 0)
    assert np.allclose(np.linalg.inv(a.matrix), a.inverse().matrix)


def test_error_is_centre_distance_and_relative_angle():
    rng = np.random.default_rng(2)
    a = random_pose(rng)
    dR = Rotation.from_rotvec([0, 0, np.radians(3.0)]).as_matrix()
    b = Pose.from_center(dR @ a.R, a.center + [0.3, 0.4, 0.0])
    dt, dr = a.error(b)
    assert np.isclose(dt, 0.5) and np.isclose(dr, 3.0)
    # the same rotation through the quaternion with the opposite sign
    c = Pose.from_qt(-a.qvec, a.t)
    assert np.allclose(a.error(c), (0, 0), atol=1e-6)
    # near 180 degrees
    flip = Rotation.from_rotvec([0, np.radians(179.5), 0]).as_matrix()
    assert np.isclose(a.error(Pose.from_center(flip @ a.R, a.center))[1], 179.5, atol=1e-6)


def test_look_at_and_yaw_pitch():
    p = Pose.look_at([0, 0, 1.6], [0, 10, 1.6])  # looking north, level
    assert np.allclose(p.forward, [0, 1, 0])
    assert np.allclose(p.R[1], [0, 0, -1])  # image y (down) is world -z
    assert np.allclose(p.R[0], [1, 0, 0])  # image right is east when facing north
    assert np.allclose(p.yaw_pitch_roll, (0, 0, 0), atol=1e-9)
    q = Pose.from_yaw_pitch([5, 6, 7], 90, 0)
    assert np.allclose(q.forward, [1, 0, 0]) and np.allclose(q.center, [5, 6, 7])
    for y, pt, r in [(30, -20, 5), (200, 45, -12), (359, -80, 0), (10, 0, 90)]:
        pose = Pose.from_yaw_pitch([0, 0, 0], y, pt, r)
        assert np.allclose(pose.yaw_pitch_roll, (y, pt, r), atol=1e-6)
    down = Pose.from_yaw_pitch([0, 0, 80], 0, -60)
    assert np.isclose(down.forward[2], -np.sin(np.radians(60)))
    # roll turns the image about the optical axis only
    R0, R1 = yaw_pitch_roll_to_R(40, 10, 0), yaw_pitch_roll_to_R(40, 10, 15)
    assert np.allclose(R0[2], R1[2]) and np.isclose(np.degrees(np.arccos(R0[0] @ R1[0])), 15)


def test_invalid_poses():
    with pytest.raises(PoseError):
        Pose.from_qt([0, 0, 0, 0], [0, 0, 0])
    with pytest.raises(PoseError):
        Pose(np.eye(3) * 2, np.zeros(3))
    with pytest.raises(PoseError):
        Pose(np.eye(3), [np.nan, 0, 0])
    with pytest.raises(PoseError):
        Pose.look_at([0, 0, 0], [0, 0, 5])  # parallel to up


def test_roll_sign_in_the_image():
    """Positive roll: the camera turns clockwise seen from behind, so the content turns
    counter-clockwise in the picture (horizon right of centre goes up, a point above goes left)."""
    from meshloc.geometry.camera import Camera

    cam = Camera.pinhole(640, 480, 500.0)  # fx = fy: an image rotation keeps distances
    c = np.array([cam.cx, cam.cy])
    # camera at the origin looking north, level: right = east, up = +z
    right_on_horizon = np.array([[10.0, 100.0, 0.0]])
    above_centre = np.array([[0.0, 100.0, 10.0]])
    for roll in (5.0, 20.0, -20.0):
        p0, p1 = Pose.from_yaw_pitch([0, 0, 0], 0, 0, 0), Pose.from_yaw_pitch([0, 0, 0], 0, 0, roll)
        (u0, v0), (u1, v1) = (cam.project(p.transform(right_on_horizon))[0][0] for p in (p0, p1))
        assert u0 > cam.cx and np.isclose(v0, cam.cy)
        assert (v1 < cam.cy) == (roll > 0)  # higher in the image (v grows downwards) for positive roll
        (a0, b0), (a1, b1) = (cam.project(p.transform(above_centre))[0][0] for p in (p0, p1))
        assert np.isclose(a0, cam.cx) and b0 < cam.cy
        assert (a1 < cam.cx) == (roll > 0)  # moves left for positive roll
        # exactly a counter-clockwise turn on screen (v down) by `roll` about the principal point
        r = np.radians(roll)
        ccw = np.array([[np.cos(r), np.sin(r)], [-np.sin(r), np.cos(r)]])
        pts = np.random.default_rng(1).uniform([-30, 50, -20], [30, 150, 20], (20, 3))
        uv0, uv1 = (cam.project(p.transform(pts))[0] for p in (p0, p1))
        np.testing.assert_allclose(uv1 - c, (uv0 - c) @ ccw.T, atol=1e-6)

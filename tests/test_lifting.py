"""Lifting keypoints through depth buffers, against analytic ray-surface intersections."""

from __future__ import annotations

import numpy as np
import pytest

from meshloc.geometry.camera import Camera
from meshloc.geometry.lifting import LiftReason, lift_keypoints
from meshloc.geometry.pose import Pose


def plane_depth(camera: Camera, pose: Pose, normal, offset, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """z-depth and world point where the rays through ``uv`` meet the plane n.X = offset."""
    n = np.asarray(normal, dtype=np.float64)
    rays_w = camera.unproject(uv) @ pose.R  # R^T r, still scaled so that camera z = 1
    lam = (offset - n @ pose.center) / (rays_w @ n)
    return lam, pose.center + lam[:, None] * rays_w


@pytest.fixture
def slanted_plane():
    cam = Camera.pinhole(64, 48, 40.0, 42.0, 31.3, 24.6)
    pose = Pose.look_at([0.3, -6.0, 2.0], [1.0, 0.0, 0.0])
    normal, offset = np.array([0.2, 0.9, 0.35]) / np.linalg.norm([0.2, 0.9, 0.35]), 0.4
    grid = cam.pixel_grid().reshape(-1, 2)
    z, _ = plane_depth(cam, pose, normal, offset, grid)
    assert np.all(z > 0)
    return cam, pose, normal, offset, z.reshape(cam.height, cam.width).astype(np.float32)


def test_plane_is_exact_everywhere_including_border(slanted_plane):
    cam, pose, normal, offset, depth = slanted_plane
    rng = np.random.default_rng(0)
    kp = rng.uniform([0, 0], [cam.width, cam.height], (500, 2))
    kp[:4] = [[0, 0], [cam.width, cam.height], [0.2, 47.9], [63.8, 0.1]]  # half-pixel border band
    out = lift_keypoints(kp, depth, cam, pose, max_rel_jump=0.2)
    assert out.valid.all() and (out.reason == LiftReason.OK).all()
    z_ref, X_ref = plane_depth(cam, pose, normal, offset, kp)
    # inverse-depth interpolation is exact on a plane: only float32 rounding of the depth remains
    assert np.abs(out.points3d - X_ref).max() < 1e-4
    assert np.abs(out.depth - z_ref).max() < 1e-4
    # the test is sensitive to the pixel-centre convention: sampling half a pixel off is cm-wrong
    _, X_shift = plane_depth(cam, pose, normal, offset, kp + 0.5)
    assert np.median(np.linalg.norm(X_shift - X_ref, axis=1)) > 1e-2


def test_depth_step_rejected_exactly_where_the_2x2_block_straddles_it():
    cam = Camera.pinhole(64, 48, 50.0)
    depth = np.full((48, 64), 5.0, dtype=np.float32)
    depth[:, 32:] = 10.0  # columns 0..31 near, 32..63 far
    u = np.linspace(28.0, 36.0, 161)
    kp = np.stack([u, np.full_like(u, 20.3)], axis=1)
    out = lift_keypoints(kp, depth, cam, Pose.identity(), max_rel_jump=0.05)
    straddle = (u >= 31.5) & (u < 32.5)  # block columns floor(u - 0.5) and +1 = 31, 32
    assert np.array_equal(out.reason == LiftReason.DISCONTINUITY, straddle)
    assert np.allclose(out.depth[u < 31.5], 5.0) and np.allclose(out.depth[u >= 32.5], 10.0)
    assert np.all(np.isnan(out.points3d[straddle]))
    # camera frame = world frame here: the point is the ray times z-depth
    near = u < 31.5
    assert np.allclose(out.points3d[near], cam.unproject(kp[near]) * 5.0)


def test_misses_outside_and_mask():
    cam = Camera.pinhole(32, 24, 30.0)
    depth = np.full((24, 32), 4.0, dtype=np.float32)
    depth[5:8, 10:13] = 0.0  # sky
    depth[15, 20] = np.nan
    mask = np.ones((24, 32), bool)
    mask[:, 28:] = False
    kp = np.array([[11.5, 6.5],     # centre of the hole
                   [9.6, 5.6],      # block cols 9,10 rows 5,6: touches the hole
                   [9.4, 5.6],      # block cols 8,9: clear of it
                   [20.5, 15.5],    # NaN pixel
                   [-0.1, 3.0], [5.0, 24.01], [np.nan, 2.0],
                   [29.0, 10.0],    # masked
                   [27.4, 10.0]])   # block cols 26,27: allowed
    out = lift_keypoints(kp, depth, cam, Pose.identity(), mask=mask)
    R = LiftReason
    assert out.reason.tolist() == [R.MISS, R.MISS, R.OK, R.MISS, R.OUTSIDE, R.OUTSIDE, R.OUTSIDE, R.MASKED, R.OK]
    assert out.valid.tolist() == [r == R.OK for r in out.reason]
    counts = out.counts()
    assert counts == {"ok": 2, "outside": 3, "miss": 3, "discontinuity": 0, "masked": 1}
    with pytest.raises(ValueError, match="shape"):
        lift_keypoints(kp, depth[:, :-1], cam, Pose.identity())


def box_distance(rays: np.ndarray, origin: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Ray distance from an origin inside an axis-aligned box to its walls (unit rays)."""
    with np.errstate(divide="ignore"):
        t = np.where(rays > 0, (hi - origin) / rays, (lo - origin) / rays)
    return np.min(np.where(rays != 0, t, np.inf), axis=1)


def test_equirect_sphere_and_box():
    cam = Camera.equirectangular(256)
    pose = Pose.from_yaw_pitch([1.0, 2.0, 1.4], 30.0, 5.0, 2.0)
    grid = cam.pixel_grid().reshape(-1, 2)
    rng = np.random.default_rng(1)
    kp = rng.uniform([0, 0], [cam.width, cam.height], (400, 2))
    kp[:3] = [[0.1, 40.0], [255.9, 70.0], [128.0, 64.0]]  # both sides of the seam

    # sphere of radius 3 around the camera: constant ray distance
    out = lift_keypoints(kp, np.full((128, 256), 3.0, np.float32), cam, pose)
    assert out.valid.all()
    dirs_w = cam.unproject(kp) @ pose.R
    assert np.abs(out.points3d - (pose.center + 3.0 * dirs_w)).max() < 1e-5

    # a room: 8 x 6 x 3 m box, camera off-centre; ray distance per pixel centre
    lo, hi = np.array([-2.0, -1.0, 0.0]), np.array([6.0, 5.0, 3.0])
    d = box_distance(cam.unproject(grid) @ pose.R, pose.center, lo, hi).reshape(128, 256).astype(np.float32)
    out = lift_keypoints(kp, d, cam, pose, max_rel_jump=0.2)
    ok = out.valid
    assert ok.mean() > 0.95
    dist = box_distance(dirs_w, pose.center, lo, hi)
    ref = pose.center + dist[:, None] * dirs_w
    err = np.linalg.norm(out.points3d - ref, axis=1)
    # away from the box's creases (second-nearest wall > 2 pixel footprints) lifting is exact
    # to < 2 mm; across a crease the 2x2 block cuts the corner, by less than a footprint
    footprint = dist * 2 * np.pi / cam.width
    crease = np.sort(np.minimum(np.abs(ref - lo), np.abs(ref - hi)), axis=1)[:, 1]
    flat = ok & (crease > 2 * footprint)
    assert flat.mean() > 0.8
    assert err[flat].max() < 2e-3
    assert np.all(err[ok] < footprint[ok])
    assert ok[:2].all()  # seam keypoints interpolate across columns W-1 and 0

    # the seam wraps: a miss in column 0 spoils keypoints within a pixel of u = 0 or u = W
    d[:, 0] = 0
    out = lift_keypoints(kp[:3], d, cam, pose, max_rel_jump=0.2)
    assert out.reason.tolist() == [LiftReason.MISS, LiftReason.MISS, LiftReason.OK]

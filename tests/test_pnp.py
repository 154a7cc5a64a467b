"""Absolute pose solvers on synthetic scenes with known poses, outliers and noise."""

from __future__ import annotations

import numpy as np
import pytest

from meshloc.geometry.camera import Camera
from meshloc.geometry.pnp import (SOLVERS, RigView, gravity_consistent, gravity_error_deg, reprojection_errors,
                         solve_generalized_pnp, solve_pnp, solve_pnp_bearings)
from meshloc.geometry.pose import Pose

THR = 4.0
PINHOLE = Camera("PINHOLE", 640, 480, (520.0, 515.0, 318.3, 243.1))
DISTORTED = Camera("OPENCV", 640, 480, (500.0, 505.0, 322.0, 238.5, -0.25, 0.07, 0.001, -0.0015))


def random_pose(rng: np.random.Generator) -> Pose:
    return Pose.from_yaw_pitch(rng.uniform(-50, 50, 3), rng.uniform(0, 360), rng.uniform(-30, 30),
                               rng.uniform(-10, 10))


def far_outliers(rng, true_uv: np.ndarray, camera: Camera, min_px: float) -> np.ndarray:
    """Uniform image points at least ``min_px`` from the true projections (no lucky inliers)."""
    out = rng.uniform([0, 0], camera.size, true_uv.shape)
    bad = np.linalg.norm(out - true_uv, axis=1) < min_px
    while bad.any():
        out[bad] = rng.uniform([0, 0], camera.size, (bad.sum(), 2))
        bad = np.linalg.norm(out - true_uv, axis=1) < min_px
    return out


def make_scene(camera: Camera, n: int = 300, outliers: float = 0.0, noise: float = 0.0, seed: int = 0):
    """Points seen by a random camera; returns (pose, uv observed, world points, true inlier mask)."""
    rng = np.random.default_rng(seed)
    pose = random_pose(rng)
    uv = rng.uniform([0, 0], camera.size, (n, 2))
    X_cam = camera.unproject(uv) * rng.uniform(3, 30, (n, 1))  # z = 1 rays times z-depth
    X = pose.inverse().transform(X_cam)
    obs = uv + rng.normal(0, noise, uv.shape) if noise else uv.copy()
    inl = rng.random(n) >= outliers
    obs[~inl] = far_outliers(rng, uv[~inl], camera, 3 * THR)
    return pose, obs, X, inl


@pytest.mark.parametrize("solver", ["opencv", "poselib"])
@pytest.mark.parametrize("outliers", [0.0, 0.3, 0.5, 0.7])
def test_exact_at_zero_noise(solver, outliers):
    pose, uv, X, inl = make_scene(PINHOLE, outliers=outliers, seed=int(outliers * 10))
    res = solve_pnp(uv, X, PINHOLE, solver=solver, threshold_px=THR)
    assert res.reason is None and res.pose is not None
    dt, dr = res.pose.error(pose)
    # tight enough that a half-pixel convention slip (about 0.05 deg here) would fail
    assert dt < 1e-4 and dr < 1e-3, (dt, dr)
    assert np.array_equal(res.inliers, inl)
    assert res.n_inliers == inl.sum() and res.reproj_median_px < 1e-3
    assert np.allclose(res.errors, reprojection_errors(res.pose, uv, X, PINHOLE))


@pytest.mark.parametrize("solver", ["opencv", "poselib"])
@pytest.mark.parametrize("outliers", [0.0, 0.5, 0.7])
def test_one_pixel_noise(solver, outliers):
    pose, uv, X, inl = make_scene(PINHOLE, outliers=outliers, noise=1.0, seed=7)
    res = solve_pnp(uv, X, PINHOLE, solver=solver, threshold_px=THR)
    dt, dr = res.pose.error(pose)
    assert dt < 0.05 and dr < 0.1, (dt, dr)
    # a true inlier is lost only when its own noise exceeds the threshold (rare at 1 px / 4 px)
    assert np.sum(res.inliers & ~inl) == 0
    assert np.sum(inl & ~res.inliers) <= 0.01 * inl.sum()
    assert 0.8 < res.reproj_rmse_px < 1.6  # ~ sqrt(2) for 1 px per axis


def test_solvers_agree():
    pose, uv, X, _ = make_scene(PINHOLE, outliers=0.4, noise=0.7, seed=3)
    a = solve_pnp(uv, X, PINHOLE, solver="opencv")
    b = solve_pnp(uv, X, PINHOLE, solver="poselib")
    c = solve_pnp(uv, X, PINHOLE, solver="opencv-epnp")
    assert np.array_equal(a.inliers, b.inliers) and np.array_equal(a.inliers, c.inliers)
    for other in (b, c):
        dt, dr = a.pose.error(other.pose)
        assert dt < 5e-3 and dr < 0.02, (other.solver, dt, dr)


@pytest.mark.parametrize("solver", ["opencv", "poselib"])
def test_distorted_camera(solver):
    pose, uv, X, inl = make_scene(DISTORTED, outliers=0.3, seed=11)
    res = solve_pnp(uv, X, DISTORTED, solver=solver)
    dt, dr = res.pose.error(pose)
    assert dt < 1e-4 and dr < 1e-3, (dt, dr)
    assert np.array_equal(res.inliers, inl)
    # ignoring the distortion would be visibly wrong: the test can tell the difference
    wrong = solve_pnp(uv, X, DISTORTED.pinhole_equivalent(), solver=solver)
    assert wrong.pose is None or wrong.pose.error(pose)[1] > 1e-2 or wrong.n_inliers < 0.9 * inl.sum()


@pytest.mark.parametrize("solver", ["opencv", "poselib"])
def test_pixel_centre_convention_matters(solver):
    """A half-pixel shift of the inputs biases the pose well beyond the zero-noise tolerance."""
    pose, uv, X, _ = make_scene(PINHOLE, seed=5)
    exact = solve_pnp(uv, X, PINHOLE, solver=solver)
    shifted = solve_pnp(uv - 0.5, X, PINHOLE, solver=solver)
    assert exact.pose.error(pose)[1] < 1e-3
    assert shifted.pose.error(pose)[1] > 1e-2


@pytest.mark.parametrize("solver", list(SOLVERS))
def test_too_few_points_and_nan_rows(solver):
    pose, uv, X, _ = make_scene(PINHOLE, n=40, seed=2)
    g = pose.R @ np.array([0.0, 0.0, -1.0])  # what "upright" needs; the other solvers ignore it
    res = solve_pnp(uv[:3], X[:3], PINHOLE, solver=solver, gravity=g)
    assert res.pose is None and res.reason.startswith("too few points") and not res.inliers.any()
    assert len(res.inliers) == 3 and np.isnan(res.reproj_median_px)
    # NaN rows (unlifted keypoints) are ignored and never inliers
    X2 = X.copy()
    X2[::2] = np.nan
    res = solve_pnp(uv, X2, PINHOLE, solver=solver, gravity=g)
    assert res.pose is not None and res.pose.error(pose)[0] < 1e-3
    assert np.array_equal(res.inliers, np.isfinite(X2[:, 0]))
    X2[3:] = np.nan
    assert solve_pnp(uv, X2, PINHOLE, solver=solver, gravity=g).reason.startswith("too few points")


def test_rejects_bad_input():
    pose, uv, X, _ = make_scene(PINHOLE, n=20)
    with pytest.raises(ValueError, match="unknown PnP solver"):
        solve_pnp(uv, X, PINHOLE, solver="nope")
    with pytest.raises(ValueError, match="equal length"):
        solve_pnp(uv[:5], X, PINHOLE)
    with pytest.raises(ValueError, match="EQUIRECTANGULAR"):
        solve_pnp(uv, X, Camera.equirectangular(512), solver="opencv")


def test_pure_outliers_give_no_pose():
    rng = np.random.default_rng(4)
    uv = rng.uniform([0, 0], PINHOLE.size, (200, 2))
    X = rng.uniform(-10, 10, (200, 3))
    for solver in ("opencv", "poselib"):
        res = solve_pnp(uv, X, PINHOLE, solver=solver, threshold_px=1.0, max_iterations=2000)
        # random matches can be "explained" by a handful of points at most
        assert res.pose is None or res.n_inliers < 15


@pytest.mark.parametrize("solver", ["opencv", "poselib"])
def test_prior_pose_rescues_a_hopeless_ransac(solver):
    pose, uv, X, inl = make_scene(PINHOLE, n=400, outliers=0.95, seed=9)
    prior = Pose.from_yaw_pitch(pose.center + [0.02, -0.01, 0.01], *np.add(pose.yaw_pitch_roll, 0.05))
    blind = solve_pnp(uv, X, PINHOLE, solver=solver, max_iterations=3)
    assert blind.pose is None or blind.pose.error(pose)[0] > 0.1  # 3 samples at 5 % inliers
    res = solve_pnp(uv, X, PINHOLE, solver=solver, max_iterations=3, prior_pose=prior)
    dt, dr = res.pose.error(pose)
    assert dt < 1e-4 and dr < 1e-3 and np.array_equal(res.inliers, inl)


def test_panorama_and_bearings():
    cam = Camera.equirectangular(1024)
    rng = np.random.default_rng(6)
    pose = random_pose(rng)
    n = 300
    uv = rng.uniform([0, 0], cam.size, (n, 2))
    X = pose.inverse().transform(cam.unproject(uv) * rng.uniform(2, 20, (n, 1)))
    inl = rng.random(n) >= 0.5
    obs = uv.copy()
    obs[~inl] = far_outliers(rng, uv[~inl], cam, 50)
    res = solve_pnp(obs, X, cam, solver="poselib", threshold_px=2.0)
    dt, dr = res.pose.error(pose)
    assert dt < 1e-4 and dr < 1e-3 and np.array_equal(res.inliers, inl)

    # the same matches as unit bearings over the full sphere, threshold in degrees
    bearings = cam.unproject(obs)
    res = solve_pnp_bearings(bearings, X, threshold_deg=0.5)
    assert res.unit == "deg"
    dt, dr = res.pose.error(pose)
    assert dt < 1e-4 and dr < 1e-3 and np.array_equal(res.inliers, inl)
    # bearings behind the camera (z < 0) are common and must be used
    assert np.sum(inl & (bearings[:, 2] < 0)) > 50 and res.n_inliers == inl.sum()
    assert solve_pnp_bearings(bearings[:3], X[:3]).reason.startswith("too few points")


def test_generalized_rig_with_outliers():
    rng = np.random.default_rng(8)
    rig = random_pose(rng)  # world -> rig
    cams = [PINHOLE, DISTORTED, Camera.from_fov(320, 240, 70.0), Camera.equirectangular(512)]
    views, truth = [], []
    for k, cam in enumerate(cams):
        # cameras 0.3-0.5 m off the rig origin, looking in four directions
        cam_from_rig = Pose.from_yaw_pitch([0.3 * np.cos(k), 0.4 * np.sin(k), 0.1 * k], 90.0 * k, 5.0 * k, 0.0)
        cam_from_world = cam_from_rig @ rig
        n = 80
        uv = rng.uniform([0, 0], cam.size, (n, 2))
        X = cam_from_world.inverse().transform(cam.unproject(uv) * rng.uniform(3, 25, (n, 1)))
        inl = rng.random(n) >= 0.5
        uv[~inl] = far_outliers(rng, uv[~inl], cam, 40)
        views.append(RigView(uv, X, cam, cam_from_rig))
        truth.append(inl)
    truth = np.concatenate(truth)
    res = solve_generalized_pnp(views, threshold_px=THR)
    dt, dr = res.pose.error(rig)
    assert dt < 1e-4 and dr < 1e-3, (dt, dr)
    assert np.array_equal(res.inliers, truth)
    # independent check: the first camera alone, composed with its rig pose, agrees
    alone = solve_pnp(views[0].points2d, views[0].points3d, PINHOLE, solver="opencv")
    dt, dr = alone.pose.error(views[0].cam_from_rig @ res.pose)
    assert dt < 1e-4 and dr < 1e-3


def test_gravity_check():
    rng = np.random.default_rng(10)
    pose = random_pose(rng)
    gravity = pose.R @ [0.0, 0.0, -1.0]  # what an IMU would measure
    assert gravity_error_deg(pose, gravity) < 1e-6
    # roll by 4 degrees about the optical axis turns gravity's component across the axis,
    # of length cos(pitch), by 4 degrees
    y, p, r = pose.yaw_pitch_roll
    tilted = Pose.from_yaw_pitch(pose.center, y, p, r + 4.0)
    expected = np.degrees(2 * np.arcsin(np.cos(np.radians(p)) * np.sin(np.radians(2.0))))
    assert gravity_error_deg(tilted, gravity) == pytest.approx(expected, abs=1e-6)
    assert expected > 3.0
    assert gravity_consistent(tilted, 5 * gravity, tol_deg=5.0)  # any length
    assert not gravity_consistent(tilted, gravity, tol_deg=2.0)
    # yaw does not move gravity
    assert gravity_error_deg(Pose.from_yaw_pitch(pose.center, y + 40, p, r), gravity) < 1e-6

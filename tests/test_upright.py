"""The gravity-known (upright) PnP: minimal solver against the truth and poselib's up2p, RANSAC
against the truth and OpenCV, and the refinement's use of it."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from meshloc.geometry.camera import Camera
from meshloc.geometry.pnp import gravity_error_deg, solve_pnp
from meshloc.geometry.pose import Pose
from meshloc.geometry.upright import minimal_up2p, up_frame

DOWN = np.array([0.0, 0.0, -1.0])


def _scene(seed: int, n: int = 300, camera: Camera | None = None):
    """A tilted camera (pitch/roll up to 15 deg about a level OpenCV camera) and points in front."""
    rng = np.random.default_rng(seed)
    cam = camera or Camera.pinhole(640, 480, 500.0)
    level = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # world z up -> camera y down, looking along world y
    tilt = Rotation.from_euler("xz", rng.uniform(-15, 15, 2), degrees=True).as_matrix()
    R = tilt @ level @ Rotation.from_euler("z", rng.uniform(-180, 180), degrees=True).as_matrix()
    C = rng.uniform(-3, 3, 3)
    pose = Pose(R, -R @ C)
    Xc = np.c_[rng.uniform(-2, 2, (n, 2)), rng.uniform(1.5, 8, n)]
    uv, valid = cam.project(Xc)
    X = (Xc - pose.t) @ R  # world = R^T (Xc - t)
    return cam, pose, uv[valid], X[valid], R @ DOWN


def test_up_frame_maps_world_up_to_the_measured_up():
    for g in ([0.0, 1.0, 0.0], [0.3, 0.9, -0.1], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]):
        Rg = up_frame(np.array(g))
        assert np.allclose(Rg.T @ Rg, np.eye(3)) and np.isclose(np.linalg.det(Rg), 1.0)
        assert np.allclose(Rg @ [0, 0, 1], -np.array(g) / np.linalg.norm(g))
    with pytest.raises(ValueError, match="gravity"):
        up_frame(np.zeros(3))


@pytest.mark.parametrize("seed", range(5))
def test_minimal_solver_contains_the_truth_and_agrees_with_poselib(seed):
    import poselib

    cam, pose, uv, X, g = _scene(seed, n=40)
    Rg = up_frame(g)
    b = cam.unproject(uv) @ Rg  # gravity-aligned bearings
    Rz = Rg.T @ pose.R
    assert np.allclose(Rz[2], [0, 0, 1])  # the truth is a yaw in that frame
    yaw_true, tp_true = np.arctan2(Rz[1, 0], Rz[0, 0]), Rg.T @ pose.t
    pairs = np.array([[0, 1], [2, 3], [4, 5], [6, 7]])
    yaw, tp = minimal_up2p(b[pairs], X[pairs])
    # poselib's up2p is upright about y: rotate both frames so that our z becomes its y
    Q = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
    for k, (i, j) in enumerate(pairs):
        d = [np.hypot(np.angle(np.exp(1j * (y - yaw_true))), 0) + np.linalg.norm(t - tp_true)
             for y, t in zip(yaw[k], tp[k]) if np.isfinite(y)]
        assert min(d) < 1e-8
        ref = poselib.up2p(b[[i, j]] @ Q.T, X[[i, j]] @ Q.T)
        ours = [Pose(Q @ (np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])) @ Q.T, Q @ t)
                for y, t in zip(yaw[k], tp[k]) if np.isfinite(y)]
        assert len(ref) == len(ours)
        for r in ref:
            assert min(np.abs(r.R - o.R).max() + np.abs(r.t - o.t).max() for o in ours) < 1e-8


@pytest.mark.parametrize("seed", range(3))
def test_upright_ransac_with_outliers_matches_the_truth_and_opencv(seed):
    cam, pose, uv, X, g = _scene(seed)
    rng = np.random.default_rng(100 + seed)
    n = len(uv)
    noisy = uv + rng.normal(0, 1.0, uv.shape)
    out = rng.random(n) < 0.6  # 60 % outliers
    noisy[out] = rng.uniform([0, 0], [640, 480], (out.sum(), 2))
    up = solve_pnp(noisy, X, cam, solver="upright", gravity=g, threshold_px=3.0, seed=seed)
    cv = solve_pnp(noisy, X, cam, solver="opencv", threshold_px=3.0, seed=seed)
    assert up.success and cv.success
    assert gravity_error_deg(up.pose, g) < 1e-6  # the tilt is the measured one
    assert np.linalg.norm(up.pose.center - pose.center) < 0.03
    assert np.linalg.norm(up.pose.center - cv.pose.center) < 0.03
    assert abs(up.n_inliers - cv.n_inliers) <= 0.05 * n
    assert up.inliers[out].mean() < 0.05 and up.inliers[~out].mean() > 0.9


def test_upright_is_exact_without_noise_and_with_distortion():
    cam = Camera("OPENCV", 640, 480, (500.0, 505.0, 320.0, 240.0, -0.1, 0.02, 0.001, -0.001))
    _, pose, uv, X, g = _scene(7, camera=cam)
    r = solve_pnp(uv, X, cam, solver="upright", gravity=g, threshold_px=1.0)
    assert r.n_inliers == len(uv)
    assert np.linalg.norm(r.pose.center - pose.center) < 1e-6 and np.abs(r.pose.R - pose.R).max() < 1e-8


def test_upright_with_a_wrong_gravity_finds_no_exact_pose():
    """A 3 deg error in the measured tilt must show up as residuals, not be absorbed."""
    _, pose, uv, X, g = _scene(3)
    cam = Camera.pinhole(640, 480, 500.0)
    wrong = Rotation.from_euler("x", 3, degrees=True).as_matrix() @ g
    r = solve_pnp(uv, X, cam, solver="upright", gravity=wrong, threshold_px=1.0)
    assert r.n_inliers < 0.9 * len(uv)


def test_upright_needs_gravity():
    cam, _, uv, X, _ = _scene(0)
    with pytest.raises(ValueError, match="gravity"):
        solve_pnp(uv, X, cam, solver="upright")


def test_refinement_with_the_upright_solver_needs_a_gravity():
    from meshloc.errors import MeshlocError
    from meshloc.localization.refine import RefineConfig, refine_pose

    cam = Camera.pinhole(64, 48, 50.0)
    with pytest.raises(MeshlocError, match="gravity"):
        refine_pose(np.zeros((48, 64, 3), np.uint8), cam, Pose.identity(), renderer=None, matcher=None,
                    config=RefineConfig(solver="upright"))

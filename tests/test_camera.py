"""Camera models: projection/unprojection, COLMAP conventions, scaling, undistortion."""

import cv2
import numpy as np
import pytest

from meshloc.geometry.camera import Camera, CameraError

CAMERAS = [
    "SIMPLE_PINHOLE 640 480 500 320 240",
    "PINHOLE 640 480 500 520 310 250",
    "SIMPLE_RADIAL 640 480 500 320 240 -0.08",
    "RADIAL 640 480 500 320 240 -0.1 0.02",
    "OPENCV 640 480 500 510 321 239 -0.12 0.03 0.001 -0.0015",
]


@pytest.mark.parametrize("text", CAMERAS)
def test_project_unproject_round_trip(text):
    cam = Camera.from_colmap(text)
    rng = np.random.default_rng(0)
    uv = rng.uniform([5, 5], [635, 475], size=(500, 2))
    rays = cam.unproject(uv)
    assert np.allclose(rays[:, 2], 1.0)
    depth = rng.uniform(1, 50, size=(500, 1))
    uv2, valid = cam.project(rays * depth)
    assert valid.all()
    assert np.abs(uv2 - uv).max() < 1e-6


@pytest.mark.parametrize("text", CAMERAS)
def test_projection_matches_opencv(text):
    """An independent reference: cv2.projectPoints with OpenCV's (0, 0) pixel-centre convention."""
    cam = Camera.from_colmap(text)
    rng = np.random.default_rng(1)
    X = np.c_[rng.uniform(-2, 2, (200, 2)), rng.uniform(4, 10, 200)]
    uv, _ = cam.project(X)
    ref, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), cam.K_opencv, cam.dist_coeffs)
    assert np.abs(uv - 0.5 - ref.reshape(-1, 2)).max() < 1e-6


def test_pixel_centre_convention():
    cam = Camera.pinhole(4, 2, fx=1.0)
    # the optical axis hits the image centre, which lies on a pixel corner for an even size
    uv, _ = cam.project(np.array([[0.0, 0.0, 1.0]]))
    assert np.allclose(uv, [[2.0, 1.0]])
    grid = cam.pixel_grid()
    assert np.allclose(grid[0, 0], [0.5, 0.5]) and np.allclose(grid[-1, -1], [3.5, 1.5])


def test_equirectangular_directions():
    cam = Camera.equirectangular(360, 180)
    # centre column looks along +z; +90 deg longitude (right) is +x; top row is up (-y)
    uv, _ = cam.project(np.array([[0, 0, 1.0], [1.0, 0, 0], [0, -1.0, 1e-9], [-1.0, 0, 0.0]]))
    assert np.allclose(uv[0], [180, 90])
    assert np.allclose(uv[1], [270, 90])
    assert np.isclose(uv[2, 1], 0, atol=1e-6)
    assert np.isclose(uv[3, 0], 90)
    rng = np.random.default_rng(2)
    uv = rng.uniform([0, 1], [360, 179], size=(300, 2))
    d = cam.unproject(uv)
    assert np.allclose(np.linalg.norm(d, axis=1), 1)
    back, _ = cam.project(d * 7.0)
    assert np.abs(back - uv).max() < 1e-9


def test_scaled_keeps_field_of_view():
    cam = Camera.from_colmap("OPENCV 1368 912 1200 1190 684.3 455.8 -0.1 0.01 0 0")
    half = cam.scaled(684)
    assert half.size == (684, 456)
    X = np.array([[0.3, -0.2, 3.0], [1.0, 0.5, 4.0]])
    uv_full, _ = cam.project(X)
    uv_half, _ = half.project(X)
    # continuous pixel coordinates scale exactly in the COLMAP convention
    assert np.allclose(uv_half, uv_full * [684 / 1368, 456 / 912])
    assert np.isclose(half.hfov_deg, cam.hfov_deg)


def test_undistort_image_straightens_lines():
    cam = Camera.from_colmap("OPENCV 320 240 200 200 160 120 -0.3 0.08 0 0")
    pin = cam.pinhole_equivalent()
    # draw a straight 3D line as seen through the distorted camera
    img = np.zeros((240, 320), np.uint8)
    X = np.c_[np.linspace(-1.2, 1.2, 4000), np.full(4000, 0.6), np.full(4000, 2.0)]
    uv, ok = cam.project(X)
    ij = np.floor(uv[ok]).astype(int)
    img[ij[:, 1], ij[:, 0]] = 255
    und, cam2 = cam.undistort_image(img)
    assert cam2 == pin
    rows = np.nonzero(und > 64)[0]
    expected = pin.project(X[:1])[0][0, 1]
    assert np.abs(rows - expected).max() <= 1.5  # straight again: one row


def test_colmap_string_round_trip_and_errors():
    for text in CAMERAS + ["EQUIRECTANGULAR 2048 1024"]:
        cam = Camera.from_colmap(text)
        assert Camera.from_colmap(cam.to_colmap()) == cam
    with pytest.raises(CameraError, match="unknown camera model"):
        Camera.from_colmap("FISHEYE 10 10 1 2 3")
    with pytest.raises(CameraError, match="takes 4 parameters"):
        Camera.from_colmap("PINHOLE 640 480 500 320 240")
    with pytest.raises(CameraError, match="finite"):
        Camera.from_colmap("PINHOLE 640 480 nan 500 320 240")
    with pytest.raises(CameraError, match="positive"):
        Camera.from_colmap("PINHOLE 0 480 500 500 320 240")


def test_size_limit_is_checked_before_any_allocation():
    from renderers.camera import MAX_PIXELS, MAX_SIDE

    assert (MAX_SIDE, MAX_PIXELS) == (16384, 16384 * 8192)
    Camera.equirectangular(16384)  # the largest panorama in common use fits
    Camera.pinhole(11648, 8736, 9000.0)  # so does a 100 Mpx photo
    for w, h in ((16385, 10), (10, 16385), (16384, 16384), (100000, 100000)):
        with pytest.raises(CameraError, match=f"{w}x{h} is above the limit of 16384 pixels a side and 128 Mpx"):
            Camera.pinhole(w, h, 1000.0)


@pytest.mark.parametrize("size", [(360, 180), (37, 19), (1024, 512)])
def test_rays_are_unproject_at_every_pixel_centre(size):
    """rays() of a panorama is computed separably (per row and column): the same values as
    unproject at the pixel centres, and they project back to those centres."""
    cam = Camera.equirectangular(*size)
    grid = cam.pixel_grid().reshape(-1, 2)
    rays = cam.rays()
    assert rays.shape == (size[1], size[0], 3)
    assert np.array_equal(rays.reshape(-1, 3), cam.unproject(grid))
    uv, ok = cam.project(rays.reshape(-1, 3))
    assert ok.all() and np.abs(uv - grid).max() < 1e-9

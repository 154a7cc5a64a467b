"""Renderers on the real odm-toufeng drone map: the render at the GT pose overlays the photo.

Alignment score: normalized cross-correlation of the (blurred) gradient magnitudes of the
photo and of the render, over the rendered pixels. The GT pose must score clearly better
than the same pose rotated by 0.75 degrees (~4 px at the test resolution), on every
backend. Skips when ../shared/data is absent.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import cv2  # noqa: E402  a hard dependency

import renderers  # noqa: E402
from meshloc.geometry.camera import Camera  # noqa: E402
from meshloc.geometry.pose import Pose  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
DATASET = DATA / "odm-toufeng"
pytestmark = pytest.mark.skipif(not (DATASET / "dataset.json").is_file(), reason="shared data not available")

BACKENDS = ["embree", "moderngl", "pyrender"]
WIDTH = 456  # 1/3 of the 1368 px query
PERTURB_DEG = 0.75
MARGIN = 0.1


def read_query():
    name, *cam = (DATASET / "queries.txt").read_text().split("\n")[0].split()
    lines = (DATASET / "gt_poses.txt").read_text().splitlines()
    gt = {line.split()[0]: line.split()[1:] for line in lines if line.strip()}
    v = [float(x) for x in gt[name]]
    return name, Camera.from_colmap(" ".join(cam)), Pose.from_qt(v[:4], v[4:])


def gradient_magnitude(gray: np.ndarray) -> np.ndarray:
    g = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), 1.5)
    return np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1))


def alignment(photo_gray: np.ndarray, res) -> float:
    a = gradient_magnitude(photo_gray)
    b = gradient_magnitude(cv2.cvtColor(res.rgb, cv2.COLOR_RGB2GRAY))
    m = cv2.erode(res.mask.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0  # drop the silhouette edge
    a, b = a[m] - a[m].mean(), b[m] - b[m].mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def rotated(pose: Pose, axis, deg: float) -> Pose:
    """The pose turned about its own camera centre by ``deg`` about a camera-frame axis."""
    R = cv2.Rodrigues(np.asarray(axis, float) * np.radians(deg))[0]
    return Pose(R @ pose.R, R @ pose.t)


@pytest.fixture(scope="module")
def query():
    name, camera, pose = read_query()
    small = camera.scaled(WIDTH)
    img = cv2.imread(str(DATASET / "queries" / name), cv2.IMREAD_GRAYSCALE)
    assert img is not None and img.shape == (camera.height, camera.width)
    return cv2.resize(img, small.size, interpolation=cv2.INTER_AREA), small, pose


@pytest.fixture(scope="module")
def scene():
    from meshloc.meshes.io import load_dataset_scene

    return load_dataset_scene(DATASET)


@pytest.fixture(scope="module")
def renders(scene, query):
    photo, cam, pose = query
    out = {}
    for name in BACKENDS:
        with renderers.create(name, scene) as r:
            gt = r.render(cam, pose)
            perturbed = [r.render(cam, rotated(pose, ax, s * PERTURB_DEG))
                         for ax in ((1, 0, 0), (0, 1, 0)) for s in (1, -1)]
            out[name] = (gt, perturbed)
    return out


@pytest.mark.parametrize("backend", BACKENDS)
def test_render_at_gt_pose_aligns_with_photo(query, renders, backend):
    photo = query[0]
    gt, perturbed = renders[backend]
    assert gt.mask.mean() > 0.95  # the drone looks at the mesh everywhere
    s_gt = alignment(photo, gt)
    s_pert = [alignment(photo, r) for r in perturbed]
    assert s_gt > 0.5, s_gt
    assert s_gt > max(s_pert) + MARGIN, (s_gt, s_pert)


@pytest.mark.parametrize("backend", ["moderngl", "pyrender"])
def test_backends_agree_with_embree_on_real_mesh(scene, query, renders, backend):
    ref, res = renders["embree"][0], renders[backend][0]
    both = ref.mask & res.mask
    assert (ref.mask == res.mask).mean() > 0.999
    same = both & (ref.face_id == res.face_id)
    assert same.sum() > 0.98 * both.sum()
    assert np.abs(ref.depth[same] - res.depth[same]).max() < 0.01
    # about 80-200 m from the drone
    assert 50 < np.median(ref.depth[both]) < 250

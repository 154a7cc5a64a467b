"""Local-feature matchers: geometry of matches against known warps, coordinate conventions,
matching rules against brute-force references, and the errors for missing weights."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from meshloc import features
from meshloc.errors import InputError, MeshlocError
from meshloc.features import Features, Matches

OFFLINE = ["sift", "orb", "xfeat", "xfeat-lighterglue", "disk-lightglue", "aliked-lightglue"]
LEARNED = ["xfeat", "xfeat-lighterglue", "disk-lightglue", "aliked-lightglue"]
H_IMG, W_IMG = 480, 640
MAX_SIZE = 400  # < 640: every test image is downscaled (s = 1.6), so scaling errors show
# Share of raw matches (no RANSAC) within 3 px of the true homography. XFeat's mutual-NN and
# ORB's binary matching are the weakest of the set (measured ~0.75 and ~0.89 here).
MIN_INLIERS = {"xfeat": 0.65, "orb": 0.8}


def texture(h: int = H_IMG, w: int = W_IMG, seed: int = 0) -> np.ndarray:
    """Multi-scale smooth colour noise plus filled circles and rectangles: corners and blobs."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.float32)
    for cell, amp in ((4, 0.5), (16, 0.3), (64, 0.2)):
        noise = rng.random((h // cell + 2, w // cell + 2, 3)).astype(np.float32)
        img += amp * cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC)
    img = (img * 255).clip(0, 255).astype(np.uint8)
    for _ in range(40):
        colour = tuple(int(c) for c in rng.integers(0, 255, 3))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        if rng.random() < 0.5:
            cv2.circle(img, (x, y), int(rng.integers(5, 40)), colour, -1)
        else:
            cv2.rectangle(img, (x, y), (x + int(rng.integers(10, 80)), y + int(rng.integers(10, 80))), colour, -1)
    return img


def homography() -> np.ndarray:
    """15 deg rotation, 0.85 scale, a shift and mild perspective, in COLMAP pixel coordinates."""
    a, s = np.deg2rad(15.0), 0.85
    c = np.array([W_IMG / 2, H_IMG / 2])
    A = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    H = np.eye(3)
    H[:2, :2] = A
    H[:2, 2] = c - A @ c + [10.0, -5.0]
    H[2, :2] = [2e-4, -1e-4]
    return H


def warp(img: np.ndarray, H: np.ndarray) -> np.ndarray:
    # warpPerspective works in OpenCV coordinates (pixel centres at integers): conjugate by the shift
    T = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
    return cv2.warpPerspective(img, np.linalg.inv(T) @ H @ T, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR)


def apply_h(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.c_[pts, np.ones(len(pts))] @ H.T
    return p[:, :2] / p[:, 2:]


@pytest.fixture(scope="module")
def image() -> np.ndarray:
    return texture()


@pytest.fixture(scope="module")
def matchers() -> dict[str, features.Matcher]:
    # one instance per model for the whole module: models load lazily, once
    return {name: features.create(name, max_size=MAX_SIZE, max_keypoints=1024) for name in OFFLINE}


# ---------------------------------------------------------------------- geometry of matches
@pytest.mark.parametrize("name", OFFLINE)
def test_matches_follow_homography(name, matchers, image):
    H = homography()
    m = matchers[name].match(image, warp(image, H))
    assert isinstance(m, Matches) and len(m) >= 150
    assert m.kpts0.dtype == np.float64 and m.kpts0.shape == (len(m), 2) and m.scores.dtype == np.float32
    err = np.linalg.norm(apply_h(H, m.kpts0) - m.kpts1, axis=1)
    assert np.mean(err < 3.0) > MIN_INLIERS.get(name, 0.85), f"{name}: {np.mean(err < 3.0):.2f} within 3 px"
    # a wrong downscale factor (e.g. forgetting to scale back by 1.6) breaks even the good ones
    assert np.median(err) < 2.0


@pytest.mark.parametrize("name", OFFLINE)
def test_match_with_itself_is_identity(name, matchers, image):
    m = matchers[name]
    f = m.extract(image)
    assert f.image_size == (W_IMG, H_IMG) and len(f) > 300
    assert (f.keypoints >= 0).all() and (f.keypoints[:, 0] <= W_IMG).all() and (f.keypoints[:, 1] <= H_IMG).all()
    mt = m.match(image, image)
    assert len(mt) > 0.5 * len(f)
    assert np.mean(np.linalg.norm(mt.kpts0 - mt.kpts1, axis=1) < 1e-6) > 0.95
    assert np.mean(mt.idx0 == mt.idx1) > 0.95
    assert np.array_equal(mt.kpts0, f.keypoints[mt.idx0])


@pytest.mark.parametrize("name", ["sift", "orb"])
def test_opencv_pixel_centre_convention(name, matchers, image):
    """Rotating an image by 180 deg maps COLMAP (u, v) exactly to (W - u, H - v). SIFT and ORB
    detect the same points on the rotated copy, so any constant error c in the conversion to COLMAP
    (a missing +0.5, OpenCV's 0.25 px SIFT upscale bias) shows up doubled, as 2c * 1.6 px."""
    m = matchers[name]
    k0 = m.extract(image).keypoints
    k1 = np.array([W_IMG, H_IMG]) - m.extract(np.ascontiguousarray(image[::-1, ::-1])).keypoints
    d = np.linalg.norm(k0[:, None] - k1[None], axis=2)
    j = d.argmin(1)
    near = d[np.arange(len(k0)), j] < 1.5
    assert near.mean() > 0.6  # most points recur (ORB ~0.8, SIFT ~0.99)
    r = k0[near] - k1[j[near]]
    tol = 0.05 if name == "sift" else 0.25  # ORB: integer FAST corners on 1.2x pyramid levels
    assert np.all(np.abs(np.mean(r, axis=0)) < tol), np.mean(r, axis=0)


def test_sift_blob_positions_are_exact():
    """Gaussian blobs at known sub-pixel COLMAP positions are found there (with the image downscaled)."""
    rng = np.random.default_rng(3)
    h, w = 240, 320
    vv, uu = np.mgrid[0:h, 0:w] + 0.5
    grid = np.array([[24 + 45 * j, 24 + 45 * i] for i in range(5) for j in range(7)], float)
    centres = grid + rng.uniform(-4, 4, grid.shape)
    img = np.full((h, w), 30.0)
    for cu, cv in centres:
        img += 200 * np.exp(-((uu - cu) ** 2 + (vv - cv) ** 2) / (2 * 4.0**2))
    f = features.create("sift", max_size=160).extract(img.clip(0, 255).astype(np.uint8))
    d = np.linalg.norm(f.keypoints[:, None] - centres[None], axis=2)
    hit = d.min(0) < 1.0
    assert hit.mean() > 0.9
    assert np.median(d.min(0)[hit]) < 0.1


@pytest.mark.parametrize("name", LEARNED)
def test_learned_keypoints_are_kornia_output_in_colmap_coords(name, matchers, image):
    """Reference: run the kornia network directly on an independently downscaled image; kornia
    puts pixel centres at integers, so COLMAP coordinates are (k + 0.5) * (W / w)."""
    m = matchers[name]
    f = m.extract(image)
    ws, hs = round(W_IMG * MAX_SIZE / W_IMG), round(H_IMG * MAX_SIZE / W_IMG)
    small = cv2.resize(image, (ws, hs), interpolation=cv2.INTER_AREA)
    x = torch.from_numpy(small).permute(2, 0, 1)[None].float() / 255
    with torch.inference_mode():
        if name.startswith("xfeat"):
            raw = m.extractor.detectAndCompute(x, top_k=1024)[0]["keypoints"]
        elif name.startswith("disk"):
            raw = m.extractor(x, n=1024, window_size=5, pad_if_not_divisible=True)[0].keypoints
        else:
            raw = m.extractor(x)[0].keypoints
    ref = (raw.double().numpy() + 0.5) * [W_IMG / ws, H_IMG / hs]
    assert f.extra["net_size"] == (ws, hs)
    assert np.allclose(f.keypoints, ref, atol=1e-4)


def test_no_downscale_below_max_size(matchers, image):
    small = cv2.resize(image, (320, 240), interpolation=cv2.INTER_AREA)
    f = matchers["sift"].extract(small)
    assert f.extra["scale"] == (1.0, 1.0) and f.extra["net_size"] == (320, 240)


def test_gray_input_and_mask(matchers, image):
    m = matchers["disk-lightglue"]
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    mask = np.zeros((H_IMG, W_IMG), bool)
    mask[:, : W_IMG // 2] = True
    full, half = m.extract(gray), m.extract(gray, mask=mask)
    assert len(half) < len(full) and (half.keypoints[:, 0] < W_IMG / 2).all()
    # masking only removes keypoints: the survivors are the full set's keypoints inside the mask
    inside = full.keypoints[:, 0] < W_IMG / 2
    assert np.array_equal(half.keypoints, full.keypoints[inside])
    assert torch.equal(half.descriptors, full.descriptors[torch.from_numpy(np.flatnonzero(inside))])


def test_features_select_keeps_per_keypoint_extras():
    extra = {"oris": np.array([1.0, 2.0, 3.0]), "scale": (2.0, 2.0), "net_size": (5, 5)}
    f = Features(np.arange(6.0).reshape(3, 2), np.ones(3, np.float32), np.eye(3), (10, 10), extra)
    g = f.select(np.array([True, False, True]))
    assert np.array_equal(g.extra["oris"], [1.0, 3.0]) and g.extra["scale"] == (2.0, 2.0)
    assert np.array_equal(g.descriptors, np.eye(3)[[0, 2]]) and len(g) == 2


# ---------------------------------------------------------------------- matching rules
def test_ratio_mutual_match_against_brute_force():
    from meshloc.features.opencv import ratio_mutual_match

    rng = np.random.default_rng(1)
    d0 = rng.normal(size=(300, 32)).astype(np.float32)
    d1 = np.r_[d0[:150] + 0.3 * rng.normal(size=(150, 32)), rng.normal(size=(200, 32))].astype(np.float32)
    i0, i1, sc = ratio_mutual_match(d0, d1, cv2.NORM_L2, 0.8)
    D = np.linalg.norm(d0[:, None] - d1[None], axis=2)
    order = np.argsort(D, axis=1)
    best, second = D[np.arange(300), order[:, 0]], D[np.arange(300), order[:, 1]]
    keep = (best < 0.8 * second) & (D.argmin(0)[order[:, 0]] == np.arange(300))
    assert set(zip(i0, i1)) == set(zip(np.flatnonzero(keep), order[keep, 0]))
    assert np.allclose(sc, 1 - best[keep] / second[keep], atol=1e-5)
    assert len(i0) > 100  # the noisy copies mostly pass


def test_mutual_nn_against_brute_force():
    from meshloc.util.torch_helpers import mutual_nn

    rng = np.random.default_rng(2)
    d0 = rng.normal(size=(200, 16))
    d1 = np.r_[d0[:100] + 0.2 * rng.normal(size=(100, 16)), rng.normal(size=(80, 16))]
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    i0, i1, sc = mutual_nn(torch.from_numpy(d0), torch.from_numpy(d1), 0.82)
    S = d0 @ d1.T
    nn = S.argmax(1)
    keep = (S.argmax(0)[nn] == np.arange(200)) & (S.max(1) > 0.82)
    assert np.array_equal(i0, np.flatnonzero(keep)) and np.array_equal(i1, nn[keep])
    assert np.allclose(sc, S.max(1)[keep], atol=1e-6)


# ---------------------------------------------------------------------- registry and errors
def test_registry_lists_offline_matchers(monkeypatch):
    monkeypatch.delenv(features.WEIGHTS_ENV, raising=False)
    names = features.available()
    assert set(OFFLINE) <= set(names)
    assert not {"loftr", "dedode", "roma", "superpoint-lightglue"} & set(names)
    assert set(features.MATCHERS) >= set(OFFLINE) | {"loftr", "dedode", "roma", "superpoint-lightglue"}
    with pytest.raises(MeshlocError, match="unknown matcher 'surf'.*sift"):
        features.create("surf")


@pytest.mark.parametrize("name", ["loftr", "dedode", "roma", "superpoint-lightglue"])
def test_missing_weights_message(name, monkeypatch):
    monkeypatch.delenv(features.WEIGHTS_ENV, raising=False)
    with pytest.raises(MeshlocError) as e:
        features.create(name)
    msg = str(e.value)
    assert msg.startswith(f"{name}: needs ") and "--weights PATH" in msg
    assert f"$MESHLOC_WEIGHTS_DIR/{name}.pth" in msg and "nothing is downloaded" in msg


@pytest.mark.parametrize("name", ["roma", "superpoint-lightglue"])
def test_unimplemented_backends_say_so_even_with_weights(name, tmp_path):
    w = tmp_path / "w.pth"
    w.write_bytes(b"x")
    with pytest.raises(MeshlocError, match=f"^{name}: no .* is installed"):
        features.create(name, weights=w)


def test_loftr_loads_local_checkpoint(tmp_path, monkeypatch, image):
    from kornia.feature import LoFTR

    torch.manual_seed(0)
    ref = LoFTR(pretrained=None).eval()
    # the layout of zju3dv's checkpoints: {"state_dict": {"matcher.<key>": tensor}}
    torch.save({"state_dict": {f"matcher.{k}": v for k, v in ref.state_dict().items()}}, tmp_path / "loftr.pth")
    monkeypatch.setenv(features.WEIGHTS_ENV, str(tmp_path))
    assert "loftr" in features.available()
    m = features.create("loftr", max_size=160)
    for k, v in ref.state_dict().items():
        assert torch.equal(m.model.state_dict()[k], v), k
    mt = m.match(image, image)  # random weights: only the plumbing is checked here
    assert isinstance(mt, Matches) and (mt.idx0 == -1).all() and mt.kpts0.shape == (len(mt), 2)
    assert (mt.kpts0 >= 0).all() and (mt.kpts0[:, 0] <= W_IMG).all()


def test_bad_checkpoint_names_the_file(tmp_path):
    bad = tmp_path / "loftr.pth"
    torch.save({"not_a_layer.weight": torch.zeros(2)}, bad)
    with pytest.raises(MeshlocError, match=f"^{bad}: does not fit LoFTR"):
        features.create("loftr", weights=bad).match(np.zeros((64, 64), np.uint8), np.zeros((64, 64), np.uint8))
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(MeshlocError, match=f"^{junk}: cannot read checkpoint"):
        features.create("loftr", weights=junk).extract(np.zeros((64, 64), np.uint8))


def test_builtin_weights_folder_override(tmp_path, image):
    m = features.create("xfeat", weights=tmp_path)
    with pytest.raises(MeshlocError, match=f"^{tmp_path / 'xfeat.pt'}: weights file not found"):
        m.extract(image)


def test_bad_images_are_rejected(matchers):
    with pytest.raises(InputError, match="uint8"):
        matchers["sift"].extract(np.zeros((64, 64, 3), np.float32))
    with pytest.raises(InputError, match="HxWx3"):
        matchers["sift"].extract(np.zeros((64, 64, 4), np.uint8))
    with pytest.raises(InputError, match="mask"):
        matchers["sift"].extract(np.zeros((64, 64), np.uint8), mask=np.ones((32, 32), bool))

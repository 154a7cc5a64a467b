"""meshloc.util.images: stored pixel layout despite an EXIF orientation tag, header size, encoding."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from PIL import Image

from meshloc.geometry.camera import Camera
from meshloc.meshes.colorize import SourceImage
from meshloc.errors import InputError
from meshloc.util.images import encode_image, image_size, read_rgb
from meshloc.geometry.pose import Pose

W, H = 48, 32  # stored layout: landscape
EXIF_ORIENTATION = 0x0112
ROTATE_90_CW = 6  # "rotate 90 deg clockwise to display": viewers show it as 32x48 portrait


def _quadrants() -> np.ndarray:
    """Four flat colours (JPEG keeps them within a few levels away from the block edges)."""
    img = np.zeros((H, W, 3), np.uint8)
    img[: H // 2, : W // 2] = (255, 0, 0)
    img[: H // 2, W // 2:] = (0, 255, 0)
    img[H // 2:, : W // 2] = (0, 0, 255)
    img[H // 2:, W // 2:] = (255, 255, 0)
    return img


def _tagged_jpeg(tmp_path, rgb: np.ndarray):
    p = tmp_path / "tagged.jpg"
    exif = Image.Exif()
    exif[EXIF_ORIENTATION] = ROTATE_90_CW
    Image.fromarray(rgb).save(p, quality=95, exif=exif)
    return p


def test_exif_orientation_is_ignored_consistently(tmp_path):
    stored = _quadrants()
    p = _tagged_jpeg(tmp_path, stored)
    with Image.open(p) as im:  # the tag really is there ...
        assert im.getexif().get(EXIF_ORIENTATION) == ROTATE_90_CW
    # ... and OpenCV's default read would apply it (what this module must not do)
    assert cv2.imread(str(p), cv2.IMREAD_COLOR).shape[:2] == (W, H)

    rgb = read_rgb(p)
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
    assert image_size(p) == (W, H) == (rgb.shape[1], rgb.shape[0])
    # same pixels as stored (not rotated, RGB not BGR): compare the quadrant centres
    for y, x in ((H // 4, W // 4), (H // 4, 3 * W // 4), (3 * H // 4, W // 4), (3 * H // 4, 3 * W // 4)):
        assert np.abs(rgb[y, x].astype(int) - stored[y, x]).max() <= 8, (y, x, rgb[y, x], stored[y, x])

    # a camera of the stored size accepts the file (colorize reads through read_rgb)
    src = SourceImage("tagged.jpg", Camera.from_fov(W, H, 60.0), Pose.identity(), p)
    assert src.load().shape == (H, W, 3)


def test_unreadable_and_missing_files_name_the_file(tmp_path):
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not an image")
    for fn in (read_rgb, image_size):
        with pytest.raises(InputError, match="cannot read image") as e:
            fn(bad)
        assert e.value.path == bad and str(e.value).startswith(f"{bad}: ")
    with pytest.raises(InputError, match="image not found"):
        read_rgb(tmp_path / "missing.png")
    with pytest.raises(InputError, match="cannot read panorama"):
        image_size(bad, what="panorama")


def test_encode_image_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    p = tmp_path / "x.png"
    p.write_bytes(encode_image(rgb, ".png"))
    assert np.array_equal(read_rgb(p), rgb)  # PNG is lossless and channel order survives
    grey = rng.integers(0, 256, (H, W), dtype=np.uint8)
    assert np.array_equal(cv2.imdecode(np.frombuffer(encode_image(grey), np.uint8), cv2.IMREAD_UNCHANGED), grey)
    # JPEG quality is applied: a lower quality gives a smaller file and a larger error
    lo, hi = encode_image(rgb, ".jpg", quality=20), encode_image(rgb, ".jpg", quality=95)
    assert len(lo) < len(hi)
    dec = [cv2.cvtColor(cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) for b in (lo, hi)]
    err = [np.abs(d.astype(int) - rgb).mean() for d in dec]
    assert err[0] > err[1]


@pytest.mark.parametrize("w,h", [(64, 48), (640, 480)])
def test_truncated_jpeg_is_refused_not_filled_with_grey(tmp_path, w, h):
    """OpenCV alone returns a truncated JPEG with its missing part grey; read_rgb refuses it."""
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur((rng.random((h, w, 3)) * 255).astype(np.uint8), (0, 0), 2)
    full = encode_image(img, ".jpg", 90)
    (tmp_path / "full.jpg").write_bytes(full)
    ref = cv2.cvtColor(cv2.imread(str(tmp_path / "full.jpg")), cv2.COLOR_BGR2RGB)
    assert np.array_equal(read_rgb(tmp_path / "full.jpg"), ref)  # same decoder, same pixels
    sos = full.index(b"\xff\xda")  # start of the entropy-coded scan
    for cut in ((sos + len(full)) // 2, len(full) - 2):  # mid-scan, and only the end-of-image marker gone
        (tmp_path / "cut.jpg").write_bytes(full[:cut])
        with pytest.raises(InputError, match=r"cut\.jpg: image is truncated"):
            read_rgb(tmp_path / "cut.jpg")
    (tmp_path / "cut.jpg").write_bytes(full[: sos // 2])  # inside the headers
    with pytest.raises(InputError, match=r"cut\.jpg: image is truncated"):
        read_rgb(tmp_path / "cut.jpg")
    (tmp_path / "bad.jpg").write_bytes(b"\xff\xd8" + bytes(range(256)) * 4)  # a JPEG start, then noise
    with pytest.raises(InputError, match=r"bad\.jpg: image is damaged or truncated: it does not decode"):
        read_rgb(tmp_path / "bad.jpg")
    png = encode_image(img, ".png")
    (tmp_path / "cut.png").write_bytes(png[: len(png) // 2])
    with pytest.raises(InputError, match=r"cut\.png: cannot read image"):
        read_rgb(tmp_path / "cut.png")

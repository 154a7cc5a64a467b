"""Image files: read as stored pixels, header size, encode.

Every reader in meshloc uses the *stored* pixel layout and ignores an EXIF orientation tag:
a camera's intrinsics (queries.txt, COLMAP) describe the sensor array as written, and OpenCV's
default ``imread`` would rotate a tagged JPEG (swapping width and height) while PIL's header
size does not. :func:`read_rgb` and :func:`image_size` therefore always agree.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from meshloc.errors import InputError

JPEG_EXTENSIONS = (".jpg", ".jpeg")


def read_rgb(path: str | Path) -> np.ndarray:
    """An image file as (H, W, 3) RGB uint8, in its stored layout (EXIF orientation ignored)."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "image not found")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None:
        raise InputError(path, "cannot read image (not a format OpenCV decodes)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def image_size(path: str | Path, what: str = "image") -> tuple[int, int]:
    """(width, height) of the stored pixels, from the header only (matches :func:`read_rgb`).

    ``what`` names the file in the error ("cannot read panorama (...)").
    """
    from PIL import Image

    try:
        with Image.open(path) as im:  # PIL's size never applies the EXIF orientation
            return int(im.size[0]), int(im.size[1])
    except Exception as e:  # PIL raises many types for unreadable files
        raise InputError(path, f"cannot read {what} ({type(e).__name__}: {e})") from None


def encode_image(image: np.ndarray, ext: str = ".png", quality: int | None = None) -> bytes:
    """Encode an (H, W, 3) RGB or (H, W) grey uint8 array as ``ext`` (".png", ".jpg", ...).

    ``quality`` is the JPEG quality (1-100); None keeps OpenCV's default.
    """
    import cv2

    a = np.ascontiguousarray(image)
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
    params: list[int] = []
    if quality is not None and ext.lower() in JPEG_EXTENSIONS:
        params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    ok, buf = cv2.imencode(ext, a, params)
    if not ok:  # pragma: no cover - OpenCV fails only on arrays it cannot encode
        raise RuntimeError(f"could not encode a {a.shape} {a.dtype} image as {ext}")
    return buf.tobytes()

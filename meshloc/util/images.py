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
    """An image file as (H, W, 3) RGB uint8, in its stored layout (EXIF orientation ignored).

    A truncated file is refused (:func:`check_complete`): OpenCV would only print "Premature
    end of JPEG file" and return the missing part as grey.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "image not found")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(path, f"cannot read image ({e.strerror or e})") from None
    check_complete(data, path)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None:
        raise InputError(path, "cannot read image (not a format OpenCV decodes, or damaged)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def check_complete(data: bytes, path: str | Path) -> None:
    """Refuse a JPEG whose entropy-coded data ends early (a truncated download or copy).

    PIL decodes it at 1/8 scale (``draft``): libjpeg must still read every Huffman-coded
    block, so truncation is noticed, but skips most of the inverse DCT: 30-45 % of OpenCV's
    decode (1.5 ms at 640x480, 6 ms at 1920x1080, 40 ms at 12 Mpx on this 2-core machine).
    Other formats need no extra pass: OpenCV refuses a truncated PNG itself (imdecode: None).
    """
    if data[:2] != b"\xff\xd8":  # not a JPEG
        return
    import io

    from PIL import Image, ImageFile

    if ImageFile.LOAD_TRUNCATED_IMAGES:  # a process-wide switch someone else may have set
        raise RuntimeError("PIL.ImageFile.LOAD_TRUNCATED_IMAGES is set; truncated images would pass unnoticed")
    try:
        with Image.open(io.BytesIO(data)) as im:
            im.draft("RGB", (1, 1))
            im.load()
    except Exception as e:  # PIL raises OSError, SyntaxError, ValueError ... for damaged data
        if "truncated" in str(e).lower():  # "image file is truncated", "Truncated File Read" (headers)
            raise InputError(path, "image is truncated: the JPEG data ends before the last pixel") from None
        first = str(e).splitlines()[0] if str(e) else ""
        raise InputError(path, f"image is damaged or truncated: it does not decode "
                               f"({type(e).__name__}: {first})") from None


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


def check_image(image: np.ndarray, where: str | Path | None = None, what: str = "image", *,
                gray: bool = False, min_size: int = 1) -> np.ndarray:
    """The one check of an image array: uint8, (H, W, 3) RGB (or (H, W) / (H, W, 1) grey when
    ``gray``), at least ``min_size`` pixels a side. Returns it contiguous (grey as (H, W));
    :class:`~meshloc.errors.InputError` naming ``where`` otherwise."""
    want = "a uint8 HxWx3 RGB or HxW gray array" if gray else "an RGB uint8 array (H, W, 3)"
    if not isinstance(image, np.ndarray):
        raise InputError(where, f"{what} must be {want}, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise InputError(where, f"{what} must be {want}, got dtype {image.dtype}")
    if gray and image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if not ((image.ndim == 3 and image.shape[2] == 3) or (gray and image.ndim == 2)):
        raise InputError(where, f"{what} must be {want}, got shape {image.shape}")
    if min(image.shape[:2]) < min_size:
        raise InputError(where, f"{what} is too small: {image.shape[1]}x{image.shape[0]} (at least {min_size} px a side)")
    return np.ascontiguousarray(image)


def check_rgb(image: np.ndarray, where: str | Path | None = None, what: str = "image") -> np.ndarray:
    """:func:`check_image` for RGB only."""
    return check_image(image, where, what)

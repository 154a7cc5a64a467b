"""Rotation-invariant circular descriptors (the likelihood of the re-ranking).

An image is sampled on a polar grid around its principal point (``radii`` circles inside
the inscribed circle, ``angles`` samples per circle). Rolling the camera about its optical
axis rotates the image about the principal point, which cyclically shifts every circle's
samples along the angle axis; the magnitude of the Fourier transform along that axis does
not change under a cyclic shift, so ``|FFT_angle(samples)|`` is invariant to in-plane roll
(exactly for shifts by whole samples, up to interpolation otherwise).

Per-sample channels are themselves roll-invariant: Lab colour, the gradient magnitude and
the magnitudes of its radial and tangential components (the gradient direction measured
relative to the ray from the centre).

The descriptor keeps the first ``n_freq`` harmonics of every (radius, channel), each channel
group (colour, gradient) L2-normalised and weighted, the whole L2-normalised: the
similarity of two descriptors is their dot product (cosine).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from meshloc.geometry.camera import Camera


@dataclass(frozen=True)
class CircularSpec:
    radii: int = 10
    angles: int = 64
    n_freq: int = 10  # harmonics kept per circle (0 = the circle's mean)
    r_min: float = 0.1  # innermost circle, as a fraction of the inscribed radius
    work_radius: int = 48  # images are resized so that the inscribed radius is this many pixels
    blur_px: float = 1.0
    colour_weight: float = 1.0
    gradient_weight: float = 1.0

    def __post_init__(self) -> None:
        if self.radii < 1 or self.angles < 4 or not 1 <= self.n_freq <= self.angles // 2 + 1:
            raise ValueError(f"CircularSpec: need radii >= 1, angles >= 4, 1 <= n_freq <= angles/2+1; got {self}")
        if not 0 <= self.r_min < 1:
            raise ValueError(f"CircularSpec: r_min must be in [0, 1), got {self.r_min}")

    def to_json(self) -> dict:
        return asdict(self)


def polar_coordinates(center: tuple[float, float], r_max: float, spec: CircularSpec) -> tuple[np.ndarray, np.ndarray]:
    """(radii, angles) OpenCV pixel coordinates (x, y) of the polar grid around ``center``.

    ``center`` is in OpenCV pixels (top-left pixel centre at 0, 0). Angle k is
    ``2 pi k / angles`` measured clockwise in the image (x right, y down).
    """
    r = r_max * (spec.r_min + (1 - spec.r_min) * (np.arange(spec.radii) + 0.5) / spec.radii)
    a = 2 * np.pi * np.arange(spec.angles) / spec.angles
    x = center[0] + r[:, None] * np.cos(a)[None, :]
    y = center[1] + r[:, None] * np.sin(a)[None, :]
    return x.astype(np.float32), y.astype(np.float32)


def polar_channels(rgb: np.ndarray, center_cv: tuple[float, float], blur_px: float) -> np.ndarray:
    """(H, W, 6) per-pixel roll-invariant channels: L, a, b, |grad|, |radial grad|, |tangential grad|."""
    lab = cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB) / 100.0
    L = lab[..., 0]
    if blur_px > 0:
        L = cv2.GaussianBlur(L, (0, 0), blur_px, borderType=cv2.BORDER_REFLECT)
    gx = cv2.Sobel(L, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(L, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    H, W = L.shape
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    dx, dy = xx - center_cv[0], yy - center_cv[1]
    n = np.maximum(np.hypot(dx, dy), 1e-6)
    rx, ry = dx / n, dy / n
    radial = gx * rx + gy * ry
    tangential = -gx * ry + gy * rx
    return np.dstack([lab, np.hypot(gx, gy), np.abs(radial), np.abs(tangential)]).astype(np.float32)


def polar_samples(rgb: np.ndarray, camera: Camera, spec: CircularSpec) -> np.ndarray:
    """(radii, angles, 6) channels sampled on the polar grid around the principal point."""
    if camera.is_panorama:
        raise ValueError("circular descriptors need a perspective camera (a principal point)")
    if rgb.shape[:2] != (camera.height, camera.width):
        raise ValueError(f"image is {rgb.shape[1]}x{rgb.shape[0]}, camera is {camera.width}x{camera.height}")
    cx, cy = camera.cx - 0.5, camera.cy - 0.5  # OpenCV pixel centres
    r_in = min(cx + 0.5, cy + 0.5, camera.width - cx - 0.5, camera.height - cy - 0.5)
    if r_in < 4:
        raise ValueError(f"principal point ({camera.cx}, {camera.cy}) is too close to the image border")
    s = spec.work_radius / r_in
    if abs(s - 1) > 1e-3:
        W2, H2 = max(8, int(round(camera.width * s))), max(8, int(round(camera.height * s)))
        interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
        rgb = cv2.resize(rgb, (W2, H2), interpolation=interp)
        sx, sy = W2 / camera.width, H2 / camera.height
        cx, cy = (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5
        r_in = r_in * min(sx, sy)
    ch = polar_channels(rgb, (cx, cy), spec.blur_px)
    # one pixel of margin so that the outermost circle's bilinear footprint stays inside
    x, y = polar_coordinates((cx, cy), r_in - 1.0, spec)
    out = np.stack([cv2.remap(ch[..., c], x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
                    for c in range(ch.shape[-1])], axis=-1)
    return out


def descriptor_from_polar(samples: np.ndarray, spec: CircularSpec) -> np.ndarray:
    """Roll-invariant descriptor (1-D, unit norm) of (radii, angles, channels) polar samples."""
    F = np.abs(np.fft.rfft(samples.astype(np.float64), axis=1))[:, :spec.n_freq, :] / samples.shape[1]
    parts = []
    for sl, w in ((slice(0, 3), spec.colour_weight), (slice(3, None), spec.gradient_weight)):
        if w <= 0:
            continue
        v = F[..., sl].ravel()
        parts.append(w * v / max(np.linalg.norm(v), 1e-12))
    d = np.concatenate(parts)
    return (d / max(np.linalg.norm(d), 1e-12)).astype(np.float32)


def circular_descriptor(rgb: np.ndarray, camera: Camera, spec: CircularSpec = CircularSpec()) -> np.ndarray:
    """The rotation-invariant circular descriptor of a perspective image."""
    return descriptor_from_polar(polar_samples(rgb, camera, spec), spec)


def ring_spectrum(ring: np.ndarray, n_freq: int | None = None) -> np.ndarray:
    """|FFT| along the first axis of a (W, D) ring: a cyclic-shift (yaw) invariant summary."""
    F = np.abs(np.fft.rfft(np.asarray(ring, np.float64), axis=0))
    return F if n_freq is None else F[:n_freq]

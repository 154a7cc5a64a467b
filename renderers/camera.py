"""What a renderer needs to know about a camera and a pose: COLMAP camera models and their rays.

:class:`CameraModel` is a COLMAP camera (model name, image size, parameters) with its
projection and per-pixel rays. Pixel coordinates follow COLMAP: the centre of the top-left
pixel is (0.5, 0.5), so pixel (row i, col j) is sampled at (u, v) = (j + 0.5, i + 0.5).
Camera axes are OpenCV's: x right, y down, z forward. For EQUIRECTANGULAR the same axes
hold: the centre column looks along +z, longitude grows to the right (towards +x) and the
top row looks straight up (-y).

Poses are world -> camera (``X_cam = R X_world + t``). A renderer accepts any object with
``R`` (3x3) and ``t`` (3,) attributes, or a 4x4 / 3x4 matrix; :class:`Rigid` is the form it
works with inside.

Applications extend :class:`CameraModel` (meshloc's ``Camera`` adds parsing, scaling and
OpenCV helpers), so the projection math exists once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

# model name -> parameter names, in COLMAP order
MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "EQUIRECTANGULAR": (),
}


# Largest camera accepted, checked before anything is allocated for it. 2^14 a side is the
# largest framebuffer / texture GL implementations give (GL_MAX_TEXTURE_SIZE 16384 on llvmpipe
# and current GPUs); 2^27 pixels is a 16384x8192 panorama (the largest equirectangular in
# common use; a 100 Mpx photo fits), whose float64 rays alone take 3 GiB.
MAX_SIDE = 1 << 14
MAX_PIXELS = 1 << 27


class CameraError(ValueError):
    """An invalid camera definition."""


@dataclass(frozen=True)
class CameraModel:
    """A COLMAP camera: model name, image size in pixels and the model's parameters."""

    model: str
    width: int
    height: int
    params: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise CameraError(f"unknown camera model {self.model!r}; expected one of {', '.join(MODELS)}")
        want = len(MODELS[self.model])
        if len(self.params) != want:
            raise CameraError(f"{self.model} takes {want} parameters, got {len(self.params)}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise CameraError(f"image size must be positive, got {self.width}x{self.height}")
        if max(int(self.width), int(self.height)) > MAX_SIDE or int(self.width) * int(self.height) > MAX_PIXELS:
            raise CameraError(f"image size {self.width}x{self.height} is above the limit of {MAX_SIDE} pixels a side "
                              f"and {MAX_PIXELS // (1 << 20)} Mpx (2^27 pixels) in all")
        if not all(np.isfinite(self.params)):
            raise CameraError(f"camera parameters must be finite, got {self.params}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "params", tuple(float(p) for p in self.params))
        if not self.is_panorama and (self.fx <= 0 or self.fy <= 0):
            raise CameraError(f"focal length must be positive, got {self.params}")

    @classmethod
    def of(cls, camera: Any) -> "CameraModel":
        """``camera`` itself when it is a CameraModel, else one built from its model, width,
        height and params attributes."""
        if isinstance(camera, CameraModel):
            return camera
        return cls(str(camera.model), int(camera.width), int(camera.height), tuple(camera.params))

    def to_colmap(self) -> str:
        return " ".join([self.model, str(self.width), str(self.height)] + [repr(p) for p in self.params])

    # ------------------------------------------------------------------ parameters
    @property
    def is_panorama(self) -> bool:
        return self.model == "EQUIRECTANGULAR"

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.width, self.height

    def _p(self) -> dict[str, float]:
        return dict(zip(MODELS[self.model], self.params))

    @property
    def fx(self) -> float:
        p = self._p()
        return p.get("fx", p.get("f", np.nan))

    @property
    def fy(self) -> float:
        p = self._p()
        return p.get("fy", p.get("f", np.nan))

    @property
    def cx(self) -> float:
        return self._p().get("cx", self.width / 2)

    @property
    def cy(self) -> float:
        return self._p().get("cy", self.height / 2)

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsics in COLMAP pixel convention (top-left pixel centre at 0.5)."""
        if self.is_panorama:
            raise CameraError("an EQUIRECTANGULAR camera has no intrinsic matrix")
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    @property
    def dist_coeffs(self) -> np.ndarray:
        """OpenCV distortion vector (k1, k2, p1, p2)."""
        p = self._p()
        k1 = p.get("k1", p.get("k", 0.0))
        return np.array([k1, p.get("k2", 0.0), p.get("p1", 0.0), p.get("p2", 0.0)])

    @property
    def has_distortion(self) -> bool:
        return not self.is_panorama and bool(np.any(self.dist_coeffs != 0))

    def pinhole_equivalent(self) -> "CameraModel":
        """The PINHOLE camera (of this class) with the same intrinsics and no distortion."""
        if self.is_panorama:
            raise CameraError("an EQUIRECTANGULAR camera has no pinhole equivalent")
        return type(self)("PINHOLE", self.width, self.height, (self.fx, self.fy, self.cx, self.cy))

    # ------------------------------------------------------------------ distortion
    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Normalised undistorted image coordinates -> distorted ones (OpenCV model)."""
        k1, k2, p1, p2 = self.dist_coeffs
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def undistort_normalized(self, xyd: np.ndarray, iterations: int = 30) -> np.ndarray:
        """Invert :meth:`distort` by Newton steps with a numeric Jacobian (as COLMAP does)."""
        xy = np.array(xyd, dtype=np.float64, copy=True)
        if not self.has_distortion:
            return xy
        eps = 1e-9
        for _ in range(iterations):
            f = self.distort(xy) - xyd
            if np.max(np.abs(f), initial=0.0) < 1e-12:
                break
            dx = (self.distort(xy + [eps, 0]) - self.distort(xy - [eps, 0])) / (2 * eps)
            dy = (self.distort(xy + [0, eps]) - self.distort(xy - [0, eps])) / (2 * eps)
            a, b, c, d = dx[..., 0], dy[..., 0], dx[..., 1], dy[..., 1]
            det = a * d - b * c
            det = np.where(np.abs(det) < 1e-12, 1e-12, det)
            xy[..., 0] -= (d * f[..., 0] - b * f[..., 1]) / det
            xy[..., 1] -= (-c * f[..., 0] + a * f[..., 1]) / det
        return xy

    # ------------------------------------------------------------------ projection
    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (N, 3) -> pixel coordinates (N, 2) and a validity mask.

        Pinhole: valid when in front of the camera (z > 0) and inside the image.
        Equirectangular: valid for every non-zero point.
        """
        X = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        if self.is_panorama:
            x, y, z = X.T
            lon = np.arctan2(x, z)
            lat = np.arctan2(-y, np.hypot(x, z))
            u = (lon / (2 * np.pi) + 0.5) * self.width
            v = (0.5 - lat / np.pi) * self.height
            valid = np.linalg.norm(X, axis=1) > 0
            return np.stack([u, v], axis=1), valid
        z = X[:, 2]
        front = z > 1e-9
        zs = np.where(front, z, 1.0)
        xy = X[:, :2] / zs[:, None]
        if self.has_distortion:
            xy = self.distort(xy)
        uv = np.stack([self.fx * xy[:, 0] + self.cx, self.fy * xy[:, 1] + self.cy], axis=1)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= self.width) & (uv[:, 1] >= 0) & (uv[:, 1] <= self.height)
        return uv, front & inside

    def unproject(self, uv: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) -> camera-frame ray directions (N, 3).

        Pinhole rays are scaled to z = 1 (multiply by z-depth to get the point);
        equirectangular rays are unit vectors (multiply by ray distance).
        """
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if self.is_panorama:
            lon = (uv[:, 0] / self.width - 0.5) * 2 * np.pi
            lat = (0.5 - uv[:, 1] / self.height) * np.pi
            c = np.cos(lat)
            return np.stack([c * np.sin(lon), -np.sin(lat), c * np.cos(lon)], axis=1)
        xy = np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy], axis=1)
        xy = self.undistort_normalized(xy)
        return np.concatenate([xy, np.ones((len(xy), 1))], axis=1)

    def pixel_grid(self) -> np.ndarray:
        """(H, W, 2) pixel-centre coordinates (u, v) in COLMAP convention."""
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        return np.stack([u, v], axis=-1)

    def rays(self) -> np.ndarray:
        """(H, W, 3) camera-frame ray per pixel centre (see :meth:`unproject`)."""
        if self.is_panorama:  # separable: one sin / cos per column and per row, the values unproject gives
            W, H = self.width, self.height
            lon = ((np.arange(W) + 0.5) / W - 0.5) * 2 * np.pi
            lat = (0.5 - (np.arange(H) + 0.5) / H) * np.pi
            c = np.cos(lat)[:, None]
            return np.stack([c * np.sin(lon)[None, :], np.broadcast_to(-np.sin(lat)[:, None], (H, W)),
                             c * np.cos(lon)[None, :]], axis=-1)
        return self.unproject(self.pixel_grid().reshape(-1, 2)).reshape(self.height, self.width, 3)


@dataclass(frozen=True, eq=False)
class Rigid:
    """A world -> camera rigid transform as the renderers use it (float64)."""

    R: np.ndarray
    t: np.ndarray

    @classmethod
    def of(cls, pose: Any) -> "Rigid":
        """From an object with ``R`` and ``t`` attributes or a 4x4 / 3x4 matrix."""
        if hasattr(pose, "R") and hasattr(pose, "t"):
            R, t = pose.R, pose.t
        else:
            T = np.asarray(pose, dtype=np.float64)
            if T.shape not in ((4, 4), (3, 4)):
                raise ValueError(f"a pose is an object with R and t or a 4x4 / 3x4 matrix, got shape {T.shape}")
            R, t = T[:3, :3], T[:3, 3]
        return cls(np.asarray(R, np.float64).reshape(3, 3), np.asarray(t, np.float64).reshape(3))

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    def transform(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> camera frame."""
        return np.asarray(points, dtype=np.float64) @ self.R.T + self.t

    def inverse_matrix(self) -> np.ndarray:
        """4x4 camera -> world."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R.T, self.center
        return T

"""Camera models with COLMAP names and conventions.

Pixel coordinates follow COLMAP: the centre of the top-left pixel is (0.5, 0.5), so pixel
(row i, col j) is sampled at (u, v) = (j + 0.5, i + 0.5). OpenCV functions use (0, 0) for
that centre: convert with ``uv - 0.5`` (see :meth:`Camera.K_opencv`).

Camera axes are OpenCV's: x right, y down, z forward. For EQUIRECTANGULAR the same axes
hold: the centre column looks along +z, longitude grows to the right (towards +x) and the
top row looks straight up (-y).

The projection math (parameters, distortion, project / unproject, rays) is
:class:`renderers.camera.CameraModel`, which every renderer takes; :class:`Camera` adds
what the rest of meshloc needs: parsing, constructors, scaling and OpenCV helpers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from renderers.camera import MODELS, CameraError, CameraModel

__all__ = ["MODELS", "Camera", "CameraError"]


@dataclass(frozen=True)
class Camera(CameraModel):
    """A COLMAP camera: model name, image size in pixels and the model's parameters."""

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_colmap(cls, text: str) -> "Camera":
        """Parse ``"MODEL width height params..."`` (the part of a queries.txt line after the name)."""
        tok = text.split()
        if len(tok) < 3:
            raise CameraError(f"expected 'MODEL width height params...', got {text!r}")
        try:
            w, h = int(tok[1]), int(tok[2])
            params = tuple(float(x) for x in tok[3:])
        except ValueError as e:
            raise CameraError(f"bad number in camera {text!r}: {e}") from None
        return cls(tok[0].upper(), w, h, params)

    @classmethod
    def pinhole(cls, width: int, height: int, fx: float, fy: float | None = None,
                cx: float | None = None, cy: float | None = None) -> "Camera":
        fy = fx if fy is None else fy
        cx = width / 2 if cx is None else cx
        cy = height / 2 if cy is None else cy
        return cls("PINHOLE", width, height, (fx, fy, cx, cy))

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> "Camera":
        """A centred square-pixel pinhole with the given horizontal field of view."""
        f = width / 2 / np.tan(np.radians(hfov_deg) / 2)
        return cls.pinhole(width, height, f)

    @classmethod
    def equirectangular(cls, width: int, height: int | None = None) -> "Camera":
        return cls("EQUIRECTANGULAR", width, width // 2 if height is None else height)

    @property
    def K_opencv(self) -> np.ndarray:
        """Intrinsics for OpenCV functions, whose top-left pixel centre is (0, 0)."""
        K = self.K
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        return K

    @property
    def hfov_deg(self) -> float:
        if self.is_panorama:
            return 360.0
        return float(np.degrees(2 * np.arctan(self.width / 2 / self.fx)))

    # ------------------------------------------------------------------ derived cameras
    def scaled(self, width: int, height: int | None = None) -> "Camera":
        """The same camera at another resolution (same field of view)."""
        if height is None:
            height = int(round(self.height * width / self.width))
        sx, sy = width / self.width, height / self.height
        if self.is_panorama:
            return Camera(self.model, width, height)
        p = self._p()
        new = []
        for name, val in p.items():
            if name in ("fx", "cx"):
                new.append(val * sx)
            elif name in ("fy", "cy"):
                new.append(val * sy)
            elif name == "f":
                new.append(val * (sx + sy) / 2)
            else:
                new.append(val)  # distortion acts on normalised coordinates
        return Camera(self.model, width, height, tuple(new))

    def undistort_image(self, image: np.ndarray, interpolation: int | None = None) -> tuple[np.ndarray, "Camera"]:
        """Resample an image taken with this camera into its pinhole equivalent."""
        import cv2

        pin = self.pinhole_equivalent()
        if not self.has_distortion:
            return image, pin
        rays = pin.rays().reshape(-1, 3)  # undistorted normalised coordinates
        uv, _ = self.project(rays)
        maps = (uv - 0.5).reshape(self.height, self.width, 2).astype(np.float32)
        interp = cv2.INTER_LINEAR if interpolation is None else interpolation
        out = cv2.remap(image, maps[..., 0], maps[..., 1], interp, borderMode=cv2.BORDER_CONSTANT)
        return out, pin

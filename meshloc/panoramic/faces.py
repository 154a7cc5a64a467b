"""Split an equirectangular panorama into pinhole *faces* with exact geometry.

A face is a virtual pinhole camera at the panorama's centre, rotated by ``cam_from_pano``
(rotation only: both cameras share their centre). Its optical axis points at longitude
``yaw_deg`` and elevation ``pitch_deg`` of the panorama (longitude grows to the right,
towards the panorama's +x; elevation up, towards -y; see :mod:`meshloc.geometry.camera`). The four
side faces of a cube map are ``FaceLayout(n=4, fov_deg=90)``.

Geometry is exact in both directions:

- :func:`face_to_pano`: a face pixel -> its ray in the face camera -> ``R^T`` -> the pixel of
  the same ray in the panorama (:meth:`Camera.project`).
- :func:`pano_to_face`: the inverse, valid where the ray is in front of the face and inside it.
- :func:`resample_face`: every face pixel centre is looked up at exactly ``face_to_pano`` of it
  (bilinear). The panorama is first padded by a few pixels with its own content across the
  0/360 seam and across the poles (a row beyond the top is the top row seen from the
  opposite longitude), so interpolation near the seam or a pole reads the true neighbours.

With ``pose`` the panorama's world -> camera pose, ``face.pose(pose)`` is the face camera's:
a world point projects to corresponding pixels in both (tested to < 0.5 px).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose

PAD_PX = 2  # rows/columns of seam and pole padding: enough for bilinear (and bicubic) lookups


class FaceError(ValueError):
    """An invalid face layout or a panorama/camera mismatch."""


def face_rotation(yaw_deg: float, pitch_deg: float = 0.0) -> np.ndarray:
    """Face-from-panorama rotation (rows: face x, y, z axes in panorama coordinates).

    The face looks at longitude ``yaw_deg`` and elevation ``pitch_deg``; its x axis stays
    horizontal (no roll), its y axis points down like the panorama's.
    """
    y, p = np.radians([yaw_deg, pitch_deg])
    z = np.array([np.sin(y) * np.cos(p), -np.sin(p), np.cos(y) * np.cos(p)])
    x = np.array([np.cos(y), 0.0, -np.sin(y)])
    return np.stack([x, np.cross(z, x), z])


@dataclass(frozen=True, eq=False)
class Face:
    """One pinhole view of a panorama: its camera and its rotation from the panorama frame."""

    index: int
    camera: Camera  # pinhole, no distortion
    cam_from_pano: Pose  # rotation only (t = 0)
    yaw_deg: float
    pitch_deg: float = 0.0

    def pose(self, pano_pose: Pose) -> Pose:
        """World -> face camera, for a panorama at world -> camera pose ``pano_pose``."""
        return self.cam_from_pano @ pano_pose


def yaw_rotation(offset_deg: float) -> np.ndarray:
    """Rotation of the panorama frame about its vertical axis: longitude grows by ``offset_deg``."""
    o = np.radians(offset_deg)
    return np.array([[np.cos(o), 0.0, np.sin(o)], [0.0, 1.0, 0.0], [-np.sin(o), 0.0, np.cos(o)]])


def face_from_rotation(camera: Camera, cam_from_pano: np.ndarray, index: int = 0) -> Face:
    """A face with any undistorted pinhole ``camera`` and face-from-panorama rotation."""
    if camera.is_panorama or camera.has_distortion:
        raise FaceError(f"a face needs an undistorted pinhole camera, got {camera.model}")
    R = np.asarray(cam_from_pano, np.float64)
    z = R[2]  # the optical axis in panorama coordinates
    yaw = float(np.degrees(np.arctan2(z[0], z[2])) % 360.0)
    pitch = float(np.degrees(np.arcsin(np.clip(-z[1], -1.0, 1.0))))
    return Face(int(index), camera, Pose(R, np.zeros(3)), yaw, pitch)


def make_face(camera: Camera, yaw_deg: float, pitch_deg: float = 0.0, index: int = 0) -> Face:
    """A face with any pinhole ``camera`` (e.g. a query's intrinsics) looking at (yaw, pitch)."""
    return face_from_rotation(camera, face_rotation(yaw_deg, pitch_deg), index)


@dataclass(frozen=True)
class FaceLayout:
    """``n`` faces equally spaced in longitude, starting at ``yaw0_deg`` (0: the centre column).

    ``size``: face width = height in pixels; None matches the panorama's angular resolution
    at the face centre (focal = panorama width / 2 pi). ``fov_deg`` > 360 / n makes
    neighbouring faces overlap.
    """

    n: int = 4
    fov_deg: float = 90.0
    size: int | None = None
    pitch_deg: float = 0.0
    yaw0_deg: float = 0.0

    def __post_init__(self) -> None:
        if int(self.n) < 1:
            raise FaceError(f"a face layout needs n >= 1 faces, got {self.n}")
        if not 1.0 <= float(self.fov_deg) < 179.0:
            raise FaceError(f"face fov_deg must be in [1, 179), got {self.fov_deg}")
        if self.size is not None and int(self.size) < 8:
            raise FaceError(f"face size must be at least 8 px, got {self.size}")
        if not -90.0 <= float(self.pitch_deg) <= 90.0:
            raise FaceError(f"face pitch_deg must be within [-90, 90], got {self.pitch_deg}")

    def face_size(self, pano: Camera) -> int:
        if self.size is not None:
            return int(self.size)
        f = pano.width / (2 * np.pi)
        return max(8, int(round(2 * f * np.tan(np.radians(self.fov_deg) / 2))))

    def camera(self, pano: Camera) -> Camera:
        s = self.face_size(pano)
        return Camera.from_fov(s, s, self.fov_deg)

    def yaws(self, offset_deg: float = 0.0) -> np.ndarray:
        return (self.yaw0_deg + offset_deg + np.arange(self.n) * 360.0 / self.n) % 360.0

    def faces(self, pano: Camera, yaw_offset_deg: float = 0.0) -> list[Face]:
        """The faces of a panorama with camera ``pano``, all turned by ``yaw_offset_deg``."""
        if not pano.is_panorama:
            raise FaceError(f"faces are cut from an EQUIRECTANGULAR panorama, got {pano.model}")
        cam = self.camera(pano)
        return [make_face(cam, float(y), self.pitch_deg, i) for i, y in enumerate(self.yaws(yaw_offset_deg))]


# ---------------------------------------------------------------------------- point mappings
def face_to_pano(uv_face: np.ndarray, face: Face, pano: Camera) -> np.ndarray:
    """Face pixels (N, 2) -> panorama pixels (N, 2) of the same rays (COLMAP convention)."""
    rays = face.camera.unproject(uv_face)  # face frame, z = 1
    uv, _ = pano.project(rays @ face.cam_from_pano.R)  # R^T ray, row-wise
    return uv


def pano_to_face(uv_pano: np.ndarray, face: Face, pano: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Panorama pixels (N, 2) -> (face pixels (N, 2), valid: in front of the face and inside it)."""
    rays = pano.unproject(uv_pano) @ face.cam_from_pano.R.T
    return face.camera.project(rays)


# ---------------------------------------------------------------------------- resampling
def pad_panorama(image: np.ndarray, pad: int = PAD_PX) -> np.ndarray:
    """The panorama with ``pad`` pixels of its own content around it.

    Columns wrap across the 0/360 seam. Beyond the top (bottom) row lie the rows next to
    the pole on the opposite side: row -1 - k at column j is row k at column j + W/2.
    """
    H, W = image.shape[:2]
    if W % 2:
        raise FaceError(f"pole padding needs an even panorama width, got {W}")
    cols = np.arange(-pad, W + pad) % W
    wrapped = image[:, cols]
    over = image[:, (cols + W // 2) % W]  # the same columns seen across the pole
    return np.concatenate([over[:pad][::-1], wrapped, over[H - pad:][::-1]], axis=0)


def sampling_maps(face: Face, pano: Camera, pad: int = PAD_PX) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps (float32, face H x W) into :func:`pad_panorama` of a ``pano`` image."""
    uv = face_to_pano(face.camera.pixel_grid().reshape(-1, 2), face, pano)
    u = np.mod(uv[:, 0], pano.width)  # longitude wraps; exact, the padding covers u in [0, 0.5)
    # OpenCV samples pixel centres at integers: COLMAP - 0.5, shifted by the padding
    mx = (u - 0.5 + pad).astype(np.float32).reshape(face.camera.height, face.camera.width)
    my = (uv[:, 1] - 0.5 + pad).astype(np.float32).reshape(face.camera.height, face.camera.width)
    return mx, my


def resample_face(image: np.ndarray, pano: Camera, face: Face, interpolation: int = cv2.INTER_LINEAR,
                  maps: tuple[np.ndarray, np.ndarray] | None = None, padded: np.ndarray | None = None) -> np.ndarray:
    """The face's image, each pixel centre sampled at its exact panorama position.

    ``maps`` / ``padded``: precomputed :func:`sampling_maps` / :func:`pad_panorama` (several
    faces of one panorama share the padding).
    """
    check_panorama(image, pano)
    src = pad_panorama(image) if padded is None else padded
    mx, my = sampling_maps(face, pano) if maps is None else maps
    return cv2.remap(src, mx, my, interpolation, borderMode=cv2.BORDER_REPLICATE)


def check_panorama(image: np.ndarray, pano: Camera) -> None:
    if not pano.is_panorama:
        raise FaceError(f"expected an EQUIRECTANGULAR camera, got {pano.model}")
    if image.shape[:2] != (pano.height, pano.width):
        raise FaceError(f"panorama image is {image.shape[1]}x{image.shape[0]}, its camera says "
                        f"{pano.width}x{pano.height}")


class FaceSampler:
    """Resamples faces of panoramas of one camera; caches the remap tables per face direction."""

    def __init__(self, pano: Camera, layout: FaceLayout = FaceLayout()) -> None:
        if not pano.is_panorama:
            raise FaceError(f"FaceSampler needs an EQUIRECTANGULAR camera, got {pano.model}")
        self.pano = pano
        self.layout = layout
        self._maps: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    def faces(self, yaw_offset_deg: float = 0.0) -> list[Face]:
        return self.layout.faces(self.pano, yaw_offset_deg)

    def _maps_for(self, face: Face) -> tuple[np.ndarray, np.ndarray]:
        # A turn about the vertical axis is a pure shift of the panorama's columns (u is linear
        # in longitude), so every yaw of a roll-free face reuses one table at yaw 0, shifted.
        roll_free = np.allclose(face.cam_from_pano.R, face_rotation(face.yaw_deg, face.pitch_deg), atol=1e-9)
        key = (face.camera.to_colmap(), round(face.pitch_deg, 9)) if roll_free else \
            (face.camera.to_colmap(), tuple(np.round(face.cam_from_pano.R, 9).ravel()))
        if key not in self._maps:
            if len(self._maps) > 64:  # arbitrary rotations must not grow it forever
                self._maps.clear()
            base = face_from_rotation(face.camera, face_rotation(0.0, face.pitch_deg)) if roll_free else face
            self._maps[key] = sampling_maps(base, self.pano)
        mx, my = self._maps[key]
        if not roll_free:
            return mx, my
        du = face.yaw_deg / 360.0 * self.pano.width
        W, pad = self.pano.width, PAD_PX
        return (np.mod(mx.astype(np.float64) - pad + du, W) + pad).astype(np.float32), my

    def resample(self, image: np.ndarray, faces: list[Face]) -> list[np.ndarray]:
        check_panorama(image, self.pano)
        padded = pad_panorama(image)
        return [resample_face(image, self.pano, f, maps=self._maps_for(f), padded=padded) for f in faces]


# ---------------------------------------------------------------------------- views -> panorama
def compose_panorama(images: list[np.ndarray], cameras: list[Camera], cams_from_rig: list[Pose],
                     pano: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Resample rig images into one panorama of the rig frame: (RGB image, coverage mask).

    The inverse of the face split: panorama pixel -> its ray -> each camera (rotation of
    ``cam_from_rig``; the rig's small baseline is ignored) -> the pixel there. Where cameras
    overlap, the one that sees the ray closest to its optical axis wins. Pixels no camera
    sees are 0 with coverage False. Distorted cameras are handled by :meth:`Camera.project`.
    """
    if not pano.is_panorama:
        raise FaceError(f"compose_panorama needs an EQUIRECTANGULAR target, got {pano.model}")
    if not (len(images) == len(cameras) == len(cams_from_rig)) or not images:
        raise FaceError("compose_panorama needs one camera and one cam_from_rig per image (at least one)")
    rays = pano.rays().reshape(-1, 3)
    out = np.zeros((pano.height, pano.width) + images[0].shape[2:], images[0].dtype)
    best = np.full(len(rays), -np.inf)
    covered = np.zeros(len(rays), bool)
    for im, cam, T in zip(images, cameras, cams_from_rig):
        if cam.is_panorama:
            raise FaceError("compose_panorama takes pinhole views")
        if im.shape[:2] != (cam.height, cam.width):
            raise FaceError(f"image is {im.shape[1]}x{im.shape[0]}, its camera says {cam.width}x{cam.height}")
        d = rays @ T.R.T
        uv, ok = cam.project(d)
        # bilinear lookups must stay inside the image
        ok &= (uv[:, 0] >= 0.5) & (uv[:, 0] <= cam.width - 0.5) & (uv[:, 1] >= 0.5) & (uv[:, 1] <= cam.height - 0.5)
        cos = d[:, 2] / np.linalg.norm(d, axis=1)
        take = ok & (cos > best)
        if not take.any():
            continue
        mx = np.where(take, uv[:, 0] - 0.5, -1).astype(np.float32).reshape(pano.height, pano.width)
        my = np.where(take, uv[:, 1] - 0.5, -1).astype(np.float32).reshape(pano.height, pano.width)
        sampled = cv2.remap(im, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        t2 = take.reshape(pano.height, pano.width)
        out[t2] = sampled[t2]
        best[take] = cos[take]
        covered |= take
    return out, covered.reshape(pano.height, pano.width)

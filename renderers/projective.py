"""View-dependent projective texturing: a renderer's geometry, coloured straight from posed photos.

>>> r = ProjectiveRenderer(renderers.create("embree", mesh), [ProjectiveSource(name, camera, pose, rgb), ...])
>>> out = r.render(camera, pose)     # the base render, each visible pixel re-coloured from a photo

A texture atlas keeps, for every surface point, the colour of the one photo that sees it best
(nearest and most frontal). Whatever the mesh lacks (furniture, cabinets, doors in a layout
mesh) is then painted onto the surface behind it as that photo saw it, and a render from
elsewhere shows it displaced and sheared. Here each pixel's surface point takes its colour
from the source, among the ``nearest`` sources closest to the render camera, whose ray to the
point is nearest in direction to the render's own ray (the angular penalty of unstructured
lumigraph rendering, with the best source only): from a viewpoint near a source the render
shows the scene as that source saw it, off-surface objects included, and those objects'
pixels reproject almost where the photo shows them. A source sees a point when the point is
no further than its own depth map (rendered once, ``depth_width``) says, within
``occlusion_tol_m`` + ``occlusion_tol_rel`` of the distance; panoramas are not read within
``nadir_deg`` of straight down (the tripod). Pixels no source sees keep the base render's
colour. Depth, mask, face ids and labels are the base render's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from renderers.base import Renderer, RenderResult
from renderers.camera import CameraModel, Rigid
from renderers.sampling import bilinear


@dataclass(frozen=True, eq=False)
class ProjectiveSource:
    """One posed photo: ``image`` (H, W, 3) RGB uint8 of ``camera``'s size; ``pose`` world -> camera."""

    name: str
    camera: Any
    pose: Any
    image: np.ndarray


class ProjectiveRenderer(Renderer):
    """``base``'s render, re-coloured per pixel from the best-placed of ``sources`` (module notes)."""

    name = "projective"

    def __init__(self, base: Renderer, sources: Sequence[ProjectiveSource], *, nearest: int = 4,
                 depth_width: int = 1024, occlusion_tol_m: float = 0.05, occlusion_tol_rel: float = 0.03,
                 nadir_deg: float = 20.0) -> None:
        super().__init__(base.scene, base.lighting)
        if nearest < 1 or depth_width < 16 or occlusion_tol_m < 0 or occlusion_tol_rel < 0 \
                or not 0 <= nadir_deg < 90:
            raise ValueError(f"ProjectiveRenderer: need nearest >= 1, depth_width >= 16, tolerances >= 0 and "
                             f"nadir_deg in [0, 90); got {nearest}, {depth_width}, {occlusion_tol_m}, "
                             f"{occlusion_tol_rel}, {nadir_deg}")
        self.base = base
        self.nearest = nearest
        self.tol_m, self.tol_rel = occlusion_tol_m, occlusion_tol_rel
        self.nadir_cos = math.cos(math.radians(nadir_deg)) if nadir_deg > 0 else 1.0
        self.sources: list[tuple[ProjectiveSource, CameraModel, Rigid, CameraModel, np.ndarray]] = []
        for s in sources:
            cam, pose = CameraModel.of(s.camera), Rigid.of(s.pose)
            if s.image.shape[:2] != (cam.height, cam.width):
                raise ValueError(f"ProjectiveRenderer: source {s.name!r} is {s.image.shape[1]}x{s.image.shape[0]} "
                                 f"but its camera says {cam.width}x{cam.height}")
            dcam = _scaled(cam, depth_width)
            ren = base.render(dcam, pose)
            depth = np.where(ren.mask, ren.depth, np.inf).astype(np.float32)
            self.sources.append((s, cam, pose, dcam, depth))
        self.centers = np.array([p.center for _, _, p, _, _ in self.sources]).reshape(-1, 3)

    def _render(self, camera: CameraModel, pose: Rigid) -> RenderResult:
        res = self.base.render(camera, pose)
        if not self.sources or not res.mask.any():
            return res
        mask = res.mask.reshape(-1)
        X = res.points_world(camera, pose).reshape(-1, 3)[mask]
        C = pose.center
        view = X - C
        view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-12)
        best = np.full(len(X), np.inf)
        colour = np.zeros((len(X), 3), np.float32)
        for i in np.argsort(np.linalg.norm(self.centers - C, axis=1), kind="stable")[:self.nearest]:
            src, cam, spose, dcam, depth = self.sources[i]
            d = X - spose.center
            dist = np.sqrt(np.einsum("ij,ij->i", d, d))
            pc = d @ spose.R.T
            uv, valid = dcam.project(pc)
            col = np.clip(uv[:, 0].astype(np.int64), 0, dcam.width - 1)
            row = np.clip(uv[:, 1].astype(np.int64), 0, dcam.height - 1)
            seen = valid & (dist > 1e-6) & (dist <= depth[row, col] * (1 + self.tol_rel) + self.tol_m)
            if cam.is_panorama and self.nadir_cos < 1:
                seen &= -d[:, 2] < self.nadir_cos * dist
            # 1 - cos of the angle between the source's ray and the render's ray to the point
            penalty = np.where(seen, 1.0 - np.einsum("ij,ij->i", d, view) / np.maximum(dist, 1e-12), np.inf)
            take = np.flatnonzero(penalty < best)
            if len(take) == 0:
                continue
            uv_full, _ = cam.project(pc[take])
            colour[take] = bilinear(src.image, uv_full[:, 0] - 0.5, uv_full[:, 1] - 0.5, wrap_x=cam.is_panorama)
            best[take] = penalty[take]
        rgb = res.rgb.reshape(-1, 3).copy()
        hit = np.isfinite(best)
        rgb[np.flatnonzero(mask)[hit]] = np.clip(np.rint(colour[hit]), 0, 255).astype(np.uint8)
        return RenderResult(rgb.reshape(res.rgb.shape), res.depth, res.mask, res.face_id, res.label)

    def close(self) -> None:
        self.base.close()


def _scaled(cam: CameraModel, width: int) -> CameraModel:
    """``cam`` at ``width`` pixels (its pinhole equivalent for perspective cameras: depth only)."""
    if cam.is_panorama:
        return CameraModel("EQUIRECTANGULAR", width, max(1, width // 2), ())
    pin = cam.pinhole_equivalent
    s = width / pin.width
    h = max(1, int(round(pin.height * s)))
    return CameraModel("PINHOLE", width, h, (pin.fx * s, pin.fy * s, pin.cx * s, pin.cy * s))

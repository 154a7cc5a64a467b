"""First-order covariance of a solved pose, from the Jacobian of its reprojection residuals.

:func:`pose_covariance` linearises the pinhole projection at the final pose (central differences
through :meth:`Camera.project`, so every COLMAP distortion model is covered) and scales
``(J^T J)^-1`` by the inlier residual variance: the Gauss-Newton covariance of the camera centre
(world axes) and of a small rotation. ``tests/test_verify.py`` checks it against a Monte-Carlo of
re-solved poses on an analytic scene.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.geometry.pnp import MIN_POINTS
from meshloc.geometry.pose import Pose


@dataclass(frozen=True)
class PoseCovariance:
    """First-order covariance of a solved pose (Gauss-Newton ``sigma^2 (J^T J)^-1``).

    Parameters are a small rotation ``w`` (radians, applied as ``R = exp([w]x) R0``, camera
    frame) and the camera centre ``C`` (world metres): ``cov`` is 6x6 in that order.
    ``sigma_px`` is the inlier residual standard deviation it was scaled with.
    """

    cov: np.ndarray
    sigma_px: float
    n_points: int

    @property
    def std_center_m(self) -> np.ndarray:
        """(3,) standard deviations of the camera centre along the world axes."""
        return np.sqrt(np.clip(np.diag(self.cov)[3:], 0.0, None))

    @property
    def std_rot_deg(self) -> float:
        """The largest rotation standard deviation (degrees): the worst-determined axis."""
        return float(np.degrees(np.sqrt(max(float(np.linalg.eigvalsh(self.cov[:3, :3]).max()), 0.0))))


def skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def rotation_exp(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3) + skew(w)
    K = skew(w / th)
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def pose_covariance(pose: Pose, points2d: np.ndarray, points3d: np.ndarray, camera: Camera,
                    sigma_px: float | None = None) -> PoseCovariance | None:
    """Covariance of ``pose`` from its inlier correspondences (pinhole models, COLMAP pixels).

    The Jacobian of the reprojection residuals is taken by central differences through
    :meth:`Camera.project`, so every distortion model is handled. ``sigma_px`` (default: the
    residuals' own, ``sqrt(sum r^2 / (2N - 6))``) scales ``(J^T J)^-1``. None when there are
    fewer than 4 points, the camera is a panorama, or ``J^T J`` is singular.
    """
    p2 = np.asarray(points2d, np.float64).reshape(-1, 2)
    p3 = np.asarray(points3d, np.float64).reshape(-1, 3)
    n = len(p2)
    if camera.is_panorama or n < MIN_POINTS:
        return None
    R0, C0 = pose.R, pose.center

    def residuals(theta: np.ndarray) -> np.ndarray:
        R = rotation_exp(theta[:3]) @ R0
        Xc = (p3 - (C0 + theta[3:])[None]) @ R.T
        uv, _ = camera.project(Xc)
        return (uv - p2).reshape(-1)

    r0 = residuals(np.zeros(6))
    if not np.all(np.isfinite(r0)):
        return None
    scale = max(float(np.median(np.linalg.norm(p3 - C0[None], axis=1))), 1e-3)
    steps = np.array([1e-6] * 3 + [1e-6 * scale] * 3)
    J = np.empty((2 * n, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = steps[k]
        J[:, k] = (residuals(d) - residuals(-d)) / (2 * steps[k])
    JtJ = J.T @ J
    if not np.all(np.isfinite(JtJ)) or np.linalg.cond(JtJ) > 1e14:
        return None
    dof = max(2 * n - 6, 1)
    s = float(np.sqrt(np.sum(r0 * r0) / dof)) if sigma_px is None else float(sigma_px)
    return PoseCovariance(s * s * np.linalg.inv(JtJ), s, n)

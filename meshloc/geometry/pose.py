"""Rigid poses, world -> camera: ``X_cam = R @ X_world + t`` (COLMAP / visuallocalization.net).

Quaternions are (w, x, y, z), Hamilton convention, as in COLMAP (converted by scipy's
``Rotation``, scalar first). Yaw/pitch angles used by
the samplers are defined in the local world frame (x east, y north, z up):

- ``yaw``: azimuth of the optical axis in degrees, clockwise from +y (grid north), so
  yaw 0 looks north and yaw 90 looks east — a compass-like grid azimuth.
- ``pitch``: elevation of the optical axis in degrees, positive looking up.
- ``roll``: rotation about the optical axis in degrees; positive turns the camera clockwise
  as seen from behind it (its right side dips), so the picture's content turns
  counter-clockwise: a point right of centre on the horizon appears higher.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class PoseError(ValueError):
    """An invalid pose."""


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> 3x3 rotation matrix (a non-unit one is normalised)."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:  # scipy takes NaN, and only refuses an exact zero
        raise PoseError(f"quaternion must be finite and non-zero, got {q.tolist()}")
    return Rotation.from_quat(q, scalar_first=True).as_matrix()


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix -> unit quaternion (w, x, y, z) with w >= 0."""
    from scipy.spatial.transform import Rotation

    # Pose checks R is a rotation; assume_valid skips scipy's re-orthonormalisation (10x faster)
    q = Rotation.from_matrix(np.asarray(R, dtype=np.float64), assume_valid=True).as_quat(scalar_first=True)
    return -q if q[0] < 0 else q


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees, numerically safe near 0 and 180."""
    c = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    s = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
    return float(np.degrees(np.arctan2(s, c)))


def _orthonormalize(R: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(R)
    Rn = u @ vt
    if np.linalg.det(Rn) < 0:
        u[:, -1] *= -1
        Rn = u @ vt
    return Rn


@dataclass(frozen=True, eq=False)
class Pose:
    """World -> camera rigid transform."""

    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        t = np.asarray(self.t, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            raise PoseError("pose contains NaN or infinity")
        if abs(np.linalg.det(R) - 1) > 1e-3 or np.abs(R @ R.T - np.eye(3)).max() > 1e-3:
            raise PoseError("R is not a rotation matrix")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def identity(cls) -> "Pose":
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_qt(cls, q, t) -> "Pose":
        return cls(quat_to_rotmat(q), t)

    @classmethod
    def from_matrix(cls, T: np.ndarray) -> "Pose":
        T = np.asarray(T, dtype=np.float64)
        return cls(T[:3, :3], T[:3, 3])

    @classmethod
    def from_center(cls, R: np.ndarray, center) -> "Pose":
        """World->camera rotation R and camera centre C in the world: t = -R C."""
        R = np.asarray(R, dtype=np.float64)
        return cls(R, -R @ np.asarray(center, dtype=np.float64))

    @classmethod
    def look_at(cls, eye, target, up=(0.0, 0.0, 1.0)) -> "Pose":
        """Camera at ``eye`` looking at ``target``, image 'up' towards ``up`` (default +z)."""
        eye = np.asarray(eye, dtype=np.float64)
        z = np.asarray(target, dtype=np.float64) - eye
        if np.linalg.norm(z) < 1e-12:
            raise PoseError("look_at: eye and target coincide")
        z /= np.linalg.norm(z)
        x = np.cross(z, np.asarray(up, dtype=np.float64))  # right = forward x up (image y = -up)
        if np.linalg.norm(x) < 1e-9:
            raise PoseError("look_at: viewing direction is parallel to 'up'")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        return cls.from_center(np.stack([x, y, z]), eye)

    @classmethod
    def from_yaw_pitch(cls, center, yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> "Pose":
        """Camera at ``center`` with the optical axis at grid azimuth ``yaw`` and elevation ``pitch``."""
        R = yaw_pitch_roll_to_R(yaw_deg, pitch_deg, roll_deg)
        return cls.from_center(R, center)

    # ------------------------------------------------------------------ views
    @property
    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    @property
    def qvec(self) -> np.ndarray:
        """(w, x, y, z), w >= 0."""
        return rotmat_to_quat(self.R)

    @property
    def center(self) -> np.ndarray:
        """Camera centre in the world: C = -R^T t."""
        return -self.R.T @ self.t

    @property
    def forward(self) -> np.ndarray:
        """Optical axis (+z of the camera) in world coordinates."""
        return self.R[2].copy()

    @property
    def yaw_pitch_roll(self) -> tuple[float, float, float]:
        """Inverse of :meth:`from_yaw_pitch` (degrees)."""
        return R_to_yaw_pitch_roll(self.R)

    def inverse(self) -> "Pose":
        return Pose(self.R.T, -self.R.T @ self.t)

    def __matmul__(self, other: "Pose") -> "Pose":
        """Composition: (self @ other)(X) = self(other(X))."""
        return Pose(self.R @ other.R, self.R @ other.t + self.t)

    def transform(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> camera frame."""
        return np.asarray(points, dtype=np.float64) @ self.R.T + self.t

    def error(self, other: "Pose") -> tuple[float, float]:
        """(distance between camera centres in metres, relative rotation angle in degrees)."""
        dt = float(np.linalg.norm(self.center - other.center))
        dr = rotation_angle_deg(self.R @ other.R.T)
        return dt, dr

    def normalized(self) -> "Pose":
        """Re-orthonormalise R (for poses accumulated from many products)."""
        return Pose(_orthonormalize(self.R), self.t)

    def to_line(self, name: str) -> str:
        """One line of a visuallocalization.net pose file."""
        q, t = self.qvec, self.t
        return f"{name} " + " ".join(f"{v:.10g}" for v in (*q, *t))

    def __repr__(self) -> str:
        c = np.round(self.center, 4).tolist()
        ypr = np.round(self.yaw_pitch_roll, 3).tolist()
        return f"Pose(center={c}, yaw_pitch_roll={ypr})"


def yaw_pitch_roll_to_R(yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """World->camera rotation for a camera with the given grid azimuth, elevation and roll.

    Positive roll turns the *camera* clockwise about its optical axis as seen from behind it
    (its right side dips towards the ground), so the *scene* appears turned counter-clockwise
    in the image: a horizon point right of the image centre moves up (smaller v), a point
    above the centre moves left. In camera coordinates X' = cos(r) X + sin(r) Y and
    Y' = -sin(r) X + cos(r) Y, where (X, Y) are the roll-0 coordinates.
    """
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    z = np.array([np.sin(y) * np.cos(p), np.cos(y) * np.cos(p), np.sin(p)])  # forward
    x = np.array([np.cos(y), -np.sin(y), 0.0])  # right, horizontal
    ydown = np.cross(z, x)
    # roll: turn the camera's axes about z; positive turns right (x) towards down (y), i.e. the
    # camera frame clockwise as seen from behind it, the picture's content counter-clockwise
    cr, sr = np.cos(r), np.sin(r)
    x2 = cr * x + sr * ydown
    y2 = -sr * x + cr * ydown
    return np.stack([x2, y2, z])


def R_to_yaw_pitch_roll(R: np.ndarray) -> tuple[float, float, float]:
    z = R[2]
    pitch = np.degrees(np.arcsin(np.clip(z[2], -1, 1)))
    if np.hypot(z[0], z[1]) < 1e-9:  # looking straight up/down: yaw taken from the right axis
        yaw = np.degrees(np.arctan2(-R[0, 1], R[0, 0]))
        return float(yaw % 360), float(pitch), 0.0
    yaw = np.degrees(np.arctan2(z[0], z[1]))
    R0 = yaw_pitch_roll_to_R(yaw, pitch, 0.0)
    # remaining rotation about the optical axis
    x0, y0 = R0[0], R0[1]
    roll = np.degrees(np.arctan2(R[0] @ y0, R[0] @ x0))
    return float(yaw % 360), float(pitch), float(roll)

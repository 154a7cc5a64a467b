"""Absolute pose with a known gravity direction: 4 degrees of freedom (yaw and position).

When an IMU (or the ZInD crops' known tilt) gives the camera's down direction, the rotation
is ``R = R_g @ Rz(yaw)``: ``R_g`` is any rotation taking the world's up axis (+z) to the
camera's measured up, and only the yaw about the vertical is left. In the gravity-aligned
camera frame ``b' = R_g^T b`` each correspondence (bearing ``b``, world point ``X``) gives

    b' x (Rz(yaw) X + t') = 0,      t = R_g t',

two independent equations linear in ``w = (cos, sin, t'x, t'y, t'z, 1)``. Two points give a
2-dimensional null space ``w = a v1 + b v2``, and ``cos^2 + sin^2 = 1`` is a quadratic in
``a / b``: the minimal solver has up to two solutions (the "up2p" problem of Kukelova,
Bujnak and Pajdla, ACCV 2010; poselib's ``up2p`` solves the same problem, and the tests
compare against it).

Why bother indoors: with the tilt fixed a minimal sample is two points instead of three,
and a pose that is right in position but tilted a few degrees (which the 6-DoF solve finds
from few, clustered inliers, and the gravity gate then rejects) cannot happen. RANSAC here
is MSAC-scored and vectorized over batches of samples; the winner is polished by
Levenberg-Marquardt over the four parameters on its inliers.
"""

from __future__ import annotations

import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose

BATCH = 256  # minimal samples scored together


def up_frame(gravity_cam: np.ndarray) -> np.ndarray:
    """A rotation ``R_g`` (world -> gravity-aligned camera) with ``R_g @ (0, 0, 1)`` = the camera-frame up."""
    g = np.asarray(gravity_cam, dtype=np.float64).reshape(3)
    n = np.linalg.norm(g)
    if not np.isfinite(n) or n == 0:
        raise ValueError(f"gravity vector must be finite and non-zero, got {g.tolist()}")
    up = -g / n
    helper = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    a = np.cross(helper, up)
    a /= np.linalg.norm(a)
    return np.stack([a, np.cross(up, a), up], axis=1)


def _rz(yaw: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations about +z."""
    c, s = np.cos(yaw), np.sin(yaw)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def minimal_up2p(bearings: np.ndarray, points3d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Upright 2-point solutions for a batch of samples.

    ``bearings``: (S, 2, 3) directions in the gravity-aligned camera frame; ``points3d``:
    (S, 2, 3) world points. Returns (yaw (S, 2), t' (S, 2, 3)); a sample's second solution
    (or both) is NaN when its quadratic has fewer real roots.
    """
    b = np.asarray(bearings, dtype=np.float64)
    X = np.asarray(points3d, dtype=np.float64)
    S = len(b)
    # v = A w with w = (c, s, tx, ty, tz, 1): v = (cX1 - sX2 + tx, sX1 + cX2 + ty, X3 + tz)
    A = np.zeros((S, 2, 3, 6))
    A[..., 0, 0], A[..., 0, 1], A[..., 0, 2] = X[..., 0], -X[..., 1], 1.0
    A[..., 1, 0], A[..., 1, 1], A[..., 1, 3] = X[..., 1], X[..., 0], 1.0
    A[..., 2, 4], A[..., 2, 5] = 1.0, X[..., 2]
    cross = np.zeros((S, 2, 3, 3))
    cross[..., 0, 1], cross[..., 0, 2] = -b[..., 2], b[..., 1]
    cross[..., 1, 0], cross[..., 1, 2] = b[..., 2], -b[..., 0]
    cross[..., 2, 0], cross[..., 2, 1] = -b[..., 1], b[..., 0]
    M = (cross @ A).reshape(S, 6, 6)
    _, _, vt = np.linalg.svd(M)
    v1, v2 = vt[:, 4], vt[:, 5]  # the null space (rank 4)

    def q(p, r):  # the quadratic form c^2 + s^2 - w5^2 of two vectors
        return p[:, 0] * r[:, 0] + p[:, 1] * r[:, 1] - p[:, 5] * r[:, 5]

    qa, qb, qc = q(v1, v1), 2 * q(v1, v2), q(v2, v2)
    disc = qb * qb - 4 * qa * qc
    root = np.sqrt(np.where(disc >= 0, disc, np.nan))
    with np.errstate(divide="ignore", invalid="ignore"):
        alphas = np.stack([(-qb + root) / (2 * qa), (-qb - root) / (2 * qa)], axis=1)  # (S, 2)
    w = alphas[..., None] * v1[:, None] + v2[:, None]  # (S, 2, 6)
    with np.errstate(divide="ignore", invalid="ignore"):
        w = w / w[..., 5:6]
    yaw = np.arctan2(w[..., 1], w[..., 0])
    return yaw, w[..., 2:5]


def _pose(R_g: np.ndarray, yaw: float, t_prime: np.ndarray) -> Pose:
    return Pose(R_g @ _rz(np.asarray(yaw)), R_g @ np.asarray(t_prime, dtype=np.float64))


def _errors(R_g: np.ndarray, yaw: np.ndarray, tp: np.ndarray, X: np.ndarray, obs: np.ndarray,
            camera: Camera) -> np.ndarray:
    """(P, N) reprojection errors in pixels of P upright poses (inf behind the camera)."""
    Xa = np.einsum("pij,nj->pni", _rz(yaw), X) + tp[:, None, :]  # gravity-aligned camera frame
    Xc = Xa @ R_g.T
    P, N = Xc.shape[:2]
    uv, _ = camera.project(Xc.reshape(-1, 3))
    err = np.linalg.norm(uv.reshape(P, N, 2) - obs[None], axis=2)
    return np.where(Xc[..., 2] > 1e-9, err, np.inf)


def _polish(R_g: np.ndarray, yaw: float, tp: np.ndarray, X: np.ndarray, obs: np.ndarray, camera: Camera,
            threshold: float) -> tuple[float, np.ndarray]:
    """4-DoF Levenberg-Marquardt on the inliers, re-run while the inlier set changes (at most 3 rounds)."""
    from scipy.optimize import least_squares

    inl = _errors(R_g, np.array([yaw]), tp[None], X, obs, camera)[0] <= threshold
    for _ in range(3):
        if inl.sum() < 3:
            break

        def residual(x, Xi=X[inl], oi=obs[inl]):
            Xc = (Xi @ _rz(np.asarray(x[0])).T + x[1:]) @ R_g.T
            uv, _ = camera.project(Xc)
            return (uv - oi).ravel()

        sol = least_squares(residual, np.r_[yaw, tp], method="lm", max_nfev=200)
        yaw, tp = float(sol.x[0]), sol.x[1:].copy()
        new = _errors(R_g, np.array([yaw]), tp[None], X, obs, camera)[0] <= threshold
        if np.array_equal(new, inl):
            break
        inl = new
    return yaw, tp


def ransac_upright(points2d: np.ndarray, points3d: np.ndarray, camera: Camera, gravity_cam: np.ndarray, *,
                   threshold_px: float, confidence: float = 0.9999, max_iterations: int = 10000,
                   refine: bool = True, prior_pose: Pose | None = None, seed: int = 0) -> tuple[Pose | None, int]:
    """MSAC over upright 2-point samples, then the 4-DoF polish; (pose or None, samples drawn).

    ``gravity_cam``: the measured down direction (world -z) in the camera frame. Finite rows only.
    """
    obs = np.asarray(points2d, dtype=np.float64)
    X = np.asarray(points3d, dtype=np.float64)
    n = len(obs)
    if n < 3:
        return None, 0
    R_g = up_frame(gravity_cam)
    bear = camera.unproject(obs) @ R_g  # rows R_g^T b
    rng = np.random.default_rng(seed)
    thr2 = float(threshold_px) ** 2
    best: tuple[float, float, np.ndarray] | None = None  # (cost, yaw, t')
    best_inliers, drawn, needed = 0, 0, max_iterations
    if prior_pose is not None:  # the prior's yaw and position, its tilt replaced by the measured one
        Rz = R_g.T @ prior_pose.R
        yaw0, tp0 = float(np.arctan2(Rz[1, 0], Rz[0, 0])), R_g.T @ prior_pose.t
        e = _errors(R_g, np.array([yaw0]), tp0[None], X, obs, camera)[0]
        best = (float(np.minimum(e * e, thr2).sum()), yaw0, tp0)
        best_inliers = int((e * e <= thr2).sum())
    while drawn < min(needed, max_iterations):
        k = min(BATCH, max_iterations - drawn)
        i = rng.integers(n, size=k)
        j = (i + rng.integers(1, n, size=k)) % n
        yaw, tp = minimal_up2p(bear[np.stack([i, j], 1)], X[np.stack([i, j], 1)])
        drawn += k
        yaw, tp = yaw.ravel(), tp.reshape(-1, 3)
        ok = np.isfinite(yaw) & np.all(np.isfinite(tp), axis=1)
        if not ok.any():
            continue
        yaw, tp = yaw[ok], tp[ok]
        e = _errors(R_g, yaw, tp, X, obs, camera)
        cost = np.minimum(e * e, thr2).sum(axis=1)  # MSAC: inliers by their error, the rest at the threshold
        p = int(np.argmin(cost))
        if best is None or cost[p] < best[0]:
            best = (float(cost[p]), float(yaw[p]), tp[p].copy())
            best_inliers = int((e[p] * e[p] <= thr2).sum())
            ratio = best_inliers / n
            if ratio >= 1.0:
                needed = 0
            elif ratio > 0:
                needed = int(np.ceil(np.log(1 - confidence) / np.log(1 - ratio * ratio)))
    if best is None or best_inliers < 3:
        return None, drawn
    yaw, tp = best[1], best[2]
    if refine:
        yaw, tp = _polish(R_g, yaw, tp, X, obs, camera, float(threshold_px))
    return _pose(R_g, yaw, tp), drawn

"""Absolute pose from 2D-3D matches, behind one interface (``solve_pnp``) and a solver registry.

Solvers (``SOLVERS``):

- ``"opencv"``: OpenCV USAC with MAGSAC++ scoring and sigma-consensus++ local optimisation
  (``cv2.solvePnPRansac(..., params=UsacParams)``; with known intrinsics OpenCV's USAC draws
  minimal samples with P3P and fits non-minimal sets with DLS, it cannot be told to use
  EPnP), then Levenberg-Marquardt (``cv2.solvePnPRefineLM``) on the inliers.
- ``"opencv-epnp"``: classic ``cv2.solvePnPRansac`` with EPnP hypotheses (plain RANSAC
  scoring), then the same LM refinement; kept for ablations.
- ``"poselib"``: ``poselib.estimate_absolute_pose`` (LO-RANSAC over P3P, Cauchy-loss bundle
  refinement). EQUIRECTANGULAR cameras go through poselib's generalized solver (below).
- ``"upright"``: the camera's down direction is known (``gravity=``), so only yaw and
  position are solved: MSAC over 2-point minimal samples and a 4-DoF LM polish
  (:mod:`meshloc.geometry.upright`). The result's tilt is exactly the measured one.

Pixel conventions: inputs are COLMAP pixel coordinates (top-left pixel centre (0.5, 0.5)).
OpenCV gets ``camera.K_opencv`` and ``points2d - 0.5``; poselib uses COLMAP's convention
and parameters as they are. Distortion: OpenCV gets ``camera.dist_coeffs`` (USAC undistorts
the points internally, LM minimises the distorted reprojection error); poselib evaluates the
COLMAP model directly. Whatever the solver, inliers and errors in the result are recomputed
here with :meth:`Camera.project` and the final pose, so all solvers report the same metric.

Bearings and panoramas: a bearing b becomes a virtual pinhole camera at the rig centre whose
optical axis is b, observing its point at (0, 0); the reprojection error in that camera is
``F * tan(angle)``, an isotropic angular error. poselib's generalized absolute pose solver
(gP3P + refinement) then handles any field of view, and the same mechanism mixes pinhole and
panoramic cameras in a rig (:func:`solve_generalized_pnp`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose

MIN_POINTS = 4  # P3P needs a fourth point to pick among its solutions


@dataclass(frozen=True)
class PnPResult:
    """Outcome of a pose solve; ``pose`` is None when no pose was found (see ``reason``)."""

    pose: Pose | None  # world -> camera (world -> rig for solve_generalized_pnp)
    inliers: np.ndarray  # (N,) bool, for every input row
    errors: np.ndarray  # (N,) reprojection error with the final pose (inf: behind / not finite)
    n_inliers: int
    reproj_median_px: float  # over the inliers (NaN without a pose)
    reproj_rmse_px: float
    solver: str
    threshold_px: float
    iterations: int | None  # RANSAC iterations when the solver reports them (OpenCV does not)
    time_s: float
    reason: str | None = None  # why pose is None: "too few points", "pnp failed", ...
    unit: str = "px"  # unit of errors/thresholds: "px", or "deg" for solve_pnp_bearings

    @property
    def success(self) -> bool:
        return self.pose is not None

    @property
    def inlier_ratio(self) -> float:
        return self.n_inliers / len(self.inliers) if len(self.inliers) else 0.0


@dataclass(frozen=True)
class RigView:
    """One camera of a rig: its matches and its pose in the rig (rig -> camera)."""

    points2d: np.ndarray  # (M, 2) COLMAP pixel coordinates
    points3d: np.ndarray  # (M, 3) world points
    camera: Camera
    cam_from_rig: Pose = field(default_factory=Pose.identity)


@dataclass(frozen=True)
class _Problem:
    """Finite correspondences and options handed to a registered solver."""

    points2d: np.ndarray
    points3d: np.ndarray
    camera: Camera
    threshold_px: float
    confidence: float
    max_iterations: int
    refine: bool
    prior_pose: Pose | None
    seed: int
    gravity: np.ndarray | None = None  # measured down direction in the camera frame ("upright")


# solver(problem) -> (pose or None, iterations or None)
SolverFn = Callable[[_Problem], tuple["Pose | None", "int | None"]]


# ---------------------------------------------------------------------- errors
def reprojection_errors(pose: Pose, points2d: np.ndarray, points3d: np.ndarray, camera: Camera) -> np.ndarray:
    """Per-point error in pixels: image distance (pinhole) or angle * width / 2pi (panorama).

    Points behind a pinhole camera get ``inf``.
    """
    Xc = pose.transform(np.asarray(points3d, dtype=np.float64).reshape(-1, 3))
    obs = np.asarray(points2d, dtype=np.float64).reshape(-1, 2)
    if camera.is_panorama:
        return _angles(camera.unproject(obs), Xc) * camera.width / (2 * np.pi)
    uv, _ = camera.project(Xc)
    err = np.linalg.norm(uv - obs, axis=1)
    return np.where(Xc[:, 2] > 1e-9, err, np.inf)


def _angles(bearings: np.ndarray, Xc: np.ndarray) -> np.ndarray:
    """Angle in radians between directions and camera-frame points (atan2: exact near 0)."""
    b = bearings / np.linalg.norm(bearings, axis=1, keepdims=True)
    return np.arctan2(np.linalg.norm(np.cross(b, Xc), axis=1), np.einsum("ij,ij->i", b, Xc))


# ---------------------------------------------------------------------- OpenCV
def _to_cv(pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    rvec, _ = cv2.Rodrigues(pose.R)
    return rvec, pose.t.reshape(3, 1).copy()


def _from_cv(rvec: np.ndarray, tvec: np.ndarray) -> Pose:
    import cv2

    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return Pose(R, np.asarray(tvec, dtype=np.float64).reshape(3))


def usac_params(threshold_px: float, confidence: float, max_iterations: int, seed: int = 0):
    """The ``cv2.UsacParams`` used by the "opencv" solver: MAGSAC++ as OpenCV's USAC_MAGSAC preset."""
    import cv2

    p = cv2.UsacParams()
    p.threshold = float(threshold_px)
    p.confidence = float(confidence)
    p.maxIterations = int(max_iterations)
    p.score = cv2.SCORE_METHOD_MAGSAC
    p.loMethod = cv2.LOCAL_OPTIM_SIGMA  # sigma-consensus++: MAGSAC++'s local optimisation
    p.loIterations = 10
    p.loSampleSize = 50
    p.sampler = cv2.SAMPLING_UNIFORM
    p.final_polisher = cv2.MAGSAC  # sigma-consensus polishing of the final model
    p.final_polisher_iterations = 3
    p.randomGeneratorState = int(seed)
    p.isParallel = False  # deterministic for a given seed
    return p


def _refine_lm(prob: _Problem, pose: Pose) -> Pose:
    """LM on the inliers of ``pose``, re-run while the inlier set changes (at most 3 rounds)."""
    import cv2

    K, dist = prob.camera.K_opencv, prob.camera.dist_coeffs
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    inl = reprojection_errors(pose, prob.points2d, prob.points3d, prob.camera) <= prob.threshold_px
    for _ in range(3):
        if inl.sum() < MIN_POINTS:
            break
        rvec, tvec = _to_cv(pose)
        rvec, tvec = cv2.solvePnPRefineLM(prob.points3d[inl], prob.points2d[inl] - 0.5, K, dist, rvec, tvec, crit)
        pose = _from_cv(rvec, tvec)
        new = reprojection_errors(pose, prob.points2d, prob.points3d, prob.camera) <= prob.threshold_px
        if np.array_equal(new, inl):
            break
        inl = new
    return pose


def _count_inliers(prob: _Problem, pose: Pose) -> int:
    return int(np.sum(reprojection_errors(pose, prob.points2d, prob.points3d, prob.camera) <= prob.threshold_px))


def _finish_opencv(prob: _Problem, pose: Pose | None) -> Pose | None:
    """LM-refine the RANSAC pose and the prior (if any); keep whichever explains more matches."""
    candidates = [p for p in (pose, prob.prior_pose) if p is not None]
    if prob.refine:
        candidates = [_refine_lm(prob, p) for p in candidates]
    if not candidates:
        return None
    return max(candidates, key=lambda p: _count_inliers(prob, p))  # ties: the RANSAC pose


def _solve_opencv(prob: _Problem) -> tuple[Pose | None, int | None]:
    import cv2

    params = usac_params(prob.threshold_px, prob.confidence, prob.max_iterations, prob.seed)
    dist = prob.camera.dist_coeffs if prob.camera.has_distortion else None
    try:
        ok, _, rvec, tvec, _ = cv2.solvePnPRansac(prob.points3d, prob.points2d - 0.5, prob.camera.K_opencv,
                                                  dist, params=params)
    except cv2.error:
        ok = False
    return _finish_opencv(prob, _from_cv(rvec, tvec) if ok else None), None


def _solve_opencv_epnp(prob: _Problem) -> tuple[Pose | None, int | None]:
    import cv2

    cv2.setRNGSeed(prob.seed)
    dist = prob.camera.dist_coeffs if prob.camera.has_distortion else None
    try:
        ok, rvec, tvec, _ = cv2.solvePnPRansac(prob.points3d, prob.points2d - 0.5, prob.camera.K_opencv, dist,
                                               iterationsCount=prob.max_iterations,
                                               reprojectionError=prob.threshold_px,
                                               confidence=prob.confidence, flags=cv2.SOLVEPNP_EPNP)
    except cv2.error:
        ok = False
    return _finish_opencv(prob, _from_cv(rvec, tvec) if ok else None), None


# ---------------------------------------------------------------------- poselib
def _poselib_camera(camera: Camera) -> dict:
    # poselib silently maps unknown model names to a NULL camera: only pass ones it has
    if camera.model not in ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"):
        raise ValueError(f"poselib has no camera model {camera.model}")
    return {"model": camera.model, "width": camera.width, "height": camera.height, "params": list(camera.params)}


def _to_poselib(pose: Pose):
    import poselib

    p = poselib.CameraPose()
    p.q, p.t = pose.qvec, pose.t
    return p


def _poselib_opts(prob_threshold: float, confidence: float, max_iterations: int, refine: bool, seed: int):
    ransac = {"max_reproj_error": float(prob_threshold), "success_prob": float(confidence),
              "max_iterations": int(max_iterations), "min_iterations": min(100, int(max_iterations)),
              "seed": int(seed)}
    # Cauchy loss at half the threshold (as poselib's own default); 0 iterations: no final refinement
    bundle = {"loss_scale": 0.5 * float(prob_threshold), "max_iterations": 100 if refine else 0}
    return ransac, bundle


def _solve_poselib(prob: _Problem) -> tuple[Pose | None, int | None]:
    import poselib

    if prob.camera.is_panorama:
        group = _view_cameras(RigView(prob.points2d, prob.points3d, prob.camera))
        return _generalized_poselib([group], prob.threshold_px, prob.confidence, prob.max_iterations,
                                    prob.refine, prob.prior_pose, prob.seed)
    ransac, bundle = _poselib_opts(prob.threshold_px, prob.confidence, prob.max_iterations, prob.refine, prob.seed)
    init = None if prob.prior_pose is None else _to_poselib(prob.prior_pose)
    est, info = poselib.estimate_absolute_pose(prob.points2d, prob.points3d, _poselib_camera(prob.camera),
                                               ransac, bundle, init)
    if info.get("num_inliers", 0) < MIN_POINTS:
        return None, int(info.get("iterations", 0))
    return Pose(est.R, est.t), int(info["iterations"])


def _ray_cameras(bearings: np.ndarray, points3d: np.ndarray, focal: float, cam_from_rig: Pose) -> tuple[list, ...]:
    """One virtual pinhole per bearing, its optical axis along the bearing, seeing its point at (0, 0).

    Returns poselib's per-camera lists (points2D, points3D, rig->camera poses, camera dicts).
    """
    b = bearings / np.linalg.norm(bearings, axis=1, keepdims=True)
    # an orthonormal frame per bearing (rows x, y, z = b); the helper axis avoids near-parallels
    helper = np.where(np.abs(b[:, 1:2]) < 0.9, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]])
    x = np.cross(helper, b)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(b, x)
    cam = {"model": "PINHOLE", "width": 2, "height": 2, "params": [focal, focal, 0.0, 0.0]}
    exts = [_to_poselib(Pose(np.stack(f), np.zeros(3)) @ cam_from_rig) for f in zip(x, y, b)]
    n = len(b)
    return [np.zeros((1, 2))] * n, [X[None] for X in points3d], exts, [cam] * n


def _view_cameras(view: RigView) -> tuple[list, ...]:
    if view.camera.is_panorama:
        # virtual focal width / 2pi: an error unit is about one panorama pixel of angle
        return _ray_cameras(view.camera.unproject(view.points2d), view.points3d,
                            view.camera.width / (2 * np.pi), view.cam_from_rig)
    return [view.points2d], [view.points3d], [_to_poselib(view.cam_from_rig)], [_poselib_camera(view.camera)]


def _generalized_poselib(groups: Sequence[tuple[list, ...]], threshold: float, confidence: float,
                         max_iterations: int, refine: bool, prior_pose: Pose | None,
                         seed: int) -> tuple[Pose | None, int | None]:
    """poselib generalized absolute pose over concatenated per-camera groups (see _view_cameras)."""
    import poselib

    p2d, p3d, exts, dicts = ([x for g in groups for x in g[i]] for i in range(4))
    ransac, bundle = _poselib_opts(threshold, confidence, max_iterations, refine, seed)
    init = None if prior_pose is None else _to_poselib(prior_pose)
    est, info = poselib.estimate_generalized_absolute_pose(p2d, p3d, exts, dicts, ransac, bundle, init)
    if info.get("num_inliers", 0) < MIN_POINTS:
        return None, int(info.get("iterations", 0))
    return Pose(est.R, est.t), int(info["iterations"])


def _solve_upright(prob: _Problem) -> tuple[Pose | None, int | None]:
    from meshloc.geometry.upright import ransac_upright

    return ransac_upright(prob.points2d, prob.points3d, prob.camera, prob.gravity, threshold_px=prob.threshold_px,
                          confidence=prob.confidence, max_iterations=prob.max_iterations, refine=prob.refine,
                          prior_pose=prob.prior_pose, seed=prob.seed)


SOLVERS: dict[str, SolverFn] = {
    "opencv": _solve_opencv,
    "opencv-epnp": _solve_opencv_epnp,
    "poselib": _solve_poselib,
    "upright": _solve_upright,
}
GRAVITY_SOLVERS = frozenset({"upright"})  # solvers that need the measured gravity


# ---------------------------------------------------------------------- public API
def _finish(pose: Pose | None, errors_fn: Callable[[Pose], np.ndarray], n: int, finite: np.ndarray,
            threshold: float, solver: str, iterations: int | None, t0: float, reason: str | None,
            unit: str = "px") -> PnPResult:
    errors = np.full(n, np.nan)
    inliers = np.zeros(n, dtype=bool)
    med = rmse = float("nan")
    if pose is not None:
        errors[finite] = errors_fn(pose)
        inliers = finite & (errors <= threshold)  # NaN compares False
        if inliers.sum() < MIN_POINTS:
            pose, reason = None, "pnp failed: too few inliers"
        else:
            e = errors[inliers]
            med, rmse = float(np.median(e)), float(np.sqrt(np.mean(e * e)))
    elif reason is None:
        reason = "pnp failed"
    return PnPResult(pose=pose, inliers=inliers, errors=errors, n_inliers=int(inliers.sum()),
                     reproj_median_px=med, reproj_rmse_px=rmse, solver=solver, threshold_px=float(threshold),
                     iterations=iterations, time_s=time.perf_counter() - t0, reason=reason, unit=unit)


def _check_pairs(points2d: np.ndarray, points3d: np.ndarray,
                 dim2: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a = np.asarray(points2d, dtype=np.float64)
    b = np.asarray(points3d, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != dim2 or b.ndim != 2 or b.shape[1] != 3 or len(a) != len(b):
        raise ValueError(f"expected ({dim2}-column, 3-column) arrays of equal length, got {a.shape} and {b.shape}")
    finite = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    return a, b, finite


def solve_pnp(points2d: np.ndarray, points3d: np.ndarray, camera: Camera, *, solver: str = "opencv",
              threshold_px: float = 4.0, confidence: float = 0.9999, max_iterations: int = 10000,
              refine: bool = True, prior_pose: Pose | None = None, seed: int = 0,
              gravity: np.ndarray | None = None) -> PnPResult:
    """Robust world -> camera pose from COLMAP pixel coordinates (N, 2) and world points (N, 3).

    Rows with NaN (e.g. keypoints that :func:`meshloc.geometry.lifting.lift_keypoints` could not lift)
    are ignored and never inliers. ``threshold_px`` is in pixels of ``camera``: scale it with
    the image resolution. ``prior_pose`` (e.g. the render pose) is offered to the solver as a
    candidate. EQUIRECTANGULAR cameras need ``solver="poselib"``. ``gravity`` (world -z in
    the camera frame) is what ``solver="upright"`` needs; the other solvers ignore it.
    """
    t0 = time.perf_counter()
    if solver not in SOLVERS:
        raise ValueError(f"unknown PnP solver {solver!r}; expected one of {', '.join(SOLVERS)}")
    if camera.is_panorama and solver != "poselib":
        raise ValueError(f"solver {solver!r} cannot handle EQUIRECTANGULAR cameras; use solver='poselib'")
    if solver in GRAVITY_SOLVERS and gravity is None:
        raise ValueError(f"solver {solver!r} needs the measured gravity (gravity=...)")
    a, b, finite = _check_pairs(points2d, points3d)
    n = len(a)
    if finite.sum() < MIN_POINTS:
        return _finish(None, lambda p: np.empty(0), n, finite, threshold_px, solver, None, t0,
                       f"too few points: {int(finite.sum())} < {MIN_POINTS}")
    prob = _Problem(a[finite], b[finite], camera, float(threshold_px), confidence, max_iterations, refine,
                    prior_pose, seed, None if gravity is None else np.asarray(gravity, dtype=np.float64))
    pose, iters = SOLVERS[solver](prob)
    return _finish(pose, lambda p: reprojection_errors(p, prob.points2d, prob.points3d, camera), n, finite,
                   threshold_px, solver, iters, t0, None)


def solve_pnp_bearings(bearings: np.ndarray, points3d: np.ndarray, *, threshold_deg: float = 0.5,
                       confidence: float = 0.9999, max_iterations: int = 10000, refine: bool = True,
                       prior_pose: Pose | None = None, seed: int = 0) -> PnPResult:
    """World -> camera pose from camera-frame directions (N, 3) of any field of view (poselib).

    Errors, ``threshold_px`` and the reprojection statistics of the result are in degrees
    (``unit == "deg"``).
    """
    t0 = time.perf_counter()
    a, b, finite = _check_pairs(bearings, points3d, dim2=3)
    finite &= np.linalg.norm(np.nan_to_num(a), axis=1) > 0
    n = len(a)
    if finite.sum() < MIN_POINTS:
        return _finish(None, lambda p: np.empty(0), n, finite, threshold_deg, "poselib", None, t0,
                       f"too few points: {int(finite.sum())} < {MIN_POINTS}", unit="deg")
    # virtual focal 180/pi: one unit in the virtual image is about one degree
    focal = 180 / np.pi
    group = _ray_cameras(a[finite], b[finite], focal, Pose.identity())
    pose, iters = _generalized_poselib([group], threshold_deg, confidence, max_iterations, refine, prior_pose, seed)

    def errors(p: Pose) -> np.ndarray:
        return np.degrees(_angles(a[finite], p.transform(b[finite])))

    return _finish(pose, errors, n, finite, threshold_deg, "poselib", iters, t0, None, unit="deg")


def solve_generalized_pnp(views: Sequence[RigView], *, threshold_px: float = 4.0, confidence: float = 0.9999,
                          max_iterations: int = 10000, refine: bool = True, prior_pose: Pose | None = None,
                          seed: int = 0) -> PnPResult:
    """World -> rig pose of a multi-camera rig (poselib generalized absolute pose).

    Each view's matches are in its own camera's pixels; panoramic views are allowed (errors in
    their pixels of angle). The result's ``inliers``/``errors`` concatenate the views in order.
    """
    t0 = time.perf_counter()
    if not views:
        raise ValueError("solve_generalized_pnp needs at least one view")
    checked = [_check_pairs(v.points2d, v.points3d) for v in views]
    finite = np.concatenate([c[2] for c in checked])
    n = len(finite)
    clean = [RigView(a[f], b[f], v.camera, v.cam_from_rig) for v, (a, b, f) in zip(views, checked)]
    if finite.sum() < MIN_POINTS:
        return _finish(None, lambda p: np.empty(0), n, finite, threshold_px, "poselib-generalized", None, t0,
                       f"too few points: {int(finite.sum())} < {MIN_POINTS}")
    groups = [_view_cameras(v) for v in clean if len(v.points2d)]
    pose, iters = _generalized_poselib(groups, threshold_px, confidence, max_iterations, refine,
                                       prior_pose, seed)

    def errors(p: Pose) -> np.ndarray:
        return np.concatenate([reprojection_errors(v.cam_from_rig @ p, v.points2d, v.points3d, v.camera)
                               for v in clean])

    return _finish(pose, errors, n, finite, threshold_px, "poselib-generalized", iters, t0, None)


def gravity_error_deg(pose: Pose, gravity_cam: np.ndarray) -> float:
    """Angle between the measured gravity (world -z in the camera frame) and the pose's."""
    g = np.asarray(gravity_cam, dtype=np.float64).reshape(3)
    norm = np.linalg.norm(g)
    if not np.isfinite(norm) or norm == 0:
        raise ValueError(f"gravity vector must be finite and non-zero, got {g.tolist()}")
    predicted = -pose.R[:, 2]  # R @ (0, 0, -1)
    return float(np.degrees(_angles(g[None] / norm, predicted[None])[0]))


def gravity_consistent(pose: Pose, gravity_cam: np.ndarray, tol_deg: float) -> bool:
    """True when the pose's down direction agrees with the measured gravity within ``tol_deg``."""
    return gravity_error_deg(pose, gravity_cam) <= tol_deg

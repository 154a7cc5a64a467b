"""Pose refinement: render at an initial pose, match the query to the render, lift, solve PnP.

One *round* renders RGB + depth at a pose with the query's own intrinsics (the pinhole
equivalent of its camera, scaled by ``render_scale``), matches query <-> render, lifts the
render keypoints through the depth buffer (:func:`meshloc.geometry.lifting.lift_keypoints`) and
solves the query pose from query keypoints (query pixels, query camera) and the lifted world
points (:func:`meshloc.geometry.pnp.solve_pnp`). ``iterations > 1`` re-renders at the pose just found
and solves again; the round with the most inliers among the acceptable ones wins.

Pixel thresholds are given at *matching* resolution (what the matcher saw after downscaling
to ``max_size``) and converted here to query pixels by the coarser of the two images (one
pixel of a render at half resolution spans two query pixels).

With a map feature store the *first* round needs no render: the chosen view's stored
keypoints already have their 3D points (:class:`StoredView2D3D`, lifted at build time with the
same rules), so the query is matched to them and PnP solved directly; later rounds render
at the estimate as above.

With a :class:`~meshloc.geometry.semantics.LabelPolicy` (``policy``), a render's keypoints on
a dropped class (its label image at the keypoint) are left out before matching, as the stored
round's view features already are (:mod:`meshloc.localization.view_features`).

A round is accepted only when it has at least ``min_inliers`` inliers, a median inlier
reprojection error of at most ``max_reproj_px`` and, with gravity, a down direction within
``gravity_tol_deg``; otherwise the refinement is a ``no_fix`` with the first failing reason.
The initial pose is never returned as the estimate. ``solver="upright"`` solves yaw and
position only, with the tilt of the given gravity (:mod:`meshloc.geometry.upright`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.errors import MeshlocError
from meshloc.features import Features, Matcher, Matches
from meshloc.geometry.lifting import Lifted, LiftReason, lift_keypoints
from meshloc.geometry.pnp import GRAVITY_SOLVERS, SOLVERS, PnPResult, gravity_error_deg, solve_pnp
from meshloc.geometry.pose import Pose
from meshloc.geometry.semantics import LabelPolicy
from renderers.base import Renderer, RenderResult

# Canonical no_fix reasons (a detail follows after ": ").
NO_CANDIDATES = "no candidates"
NO_PRIOR = "no prior"
TOO_FEW_MATCHES = "too few matches"
TOO_FEW_LIFTED = "too few lifted points"
PNP_FAILED = "pnp failed"
TOO_FEW_INLIERS = "too few inliers"
REPROJ_TOO_HIGH = "reprojection error too high"
GRAVITY_MISMATCH = "gravity mismatch"
BAD_INPUT = "bad input"

# A re-render further than this from the previous render pose is not a refinement any more:
# the solve went wrong, and rendering there would only waste time.
MAX_STEP_M = 50.0


@dataclass(frozen=True)
class RefineConfig:
    render_scale: float | None = None  # render at this fraction of the query resolution; None: matching resolution
    iterations: int = 1
    solver: str = "opencv"
    threshold_px: float = 3.0  # RANSAC inlier threshold, pixels at matching resolution
    min_inliers: int = 30
    max_reproj_px: float = 2.0  # median inlier error, pixels at matching resolution
    gravity_tol_deg: float = 5.0
    max_rel_jump: float = 0.05  # depth discontinuity test of the lifting
    ransac_iterations: int = 10000
    seed: int = 0

    def __post_init__(self) -> None:
        if self.render_scale is not None and not 0.05 <= self.render_scale <= 2.0:
            raise MeshlocError(f"render_scale must be in [0.05, 2], got {self.render_scale}")
        if self.iterations < 1:
            raise MeshlocError(f"iterations must be >= 1, got {self.iterations}")
        if self.solver not in SOLVERS:
            raise MeshlocError(f"unknown PnP solver {self.solver!r}; expected one of {', '.join(SOLVERS)}")
        if self.min_inliers < 4:
            raise MeshlocError(f"min_inliers must be >= 4 (P3P needs 4 points), got {self.min_inliers}")
        for name in ("threshold_px", "max_reproj_px", "gravity_tol_deg"):
            if not getattr(self, name) > 0:
                raise MeshlocError(f"{name} must be positive, got {getattr(self, name)}")


@dataclass(frozen=True, eq=False)
class StoredView2D3D:
    """A map view's stored features with their world points (from the map's feature store)."""

    view_id: int
    features: Features
    points3d: np.ndarray  # (n, 3) world, NaN rows where not lifted
    valid: np.ndarray  # (n,) bool
    camera: Camera  # the map's camera the view was rendered with
    pose: Pose


@dataclass(eq=False)
class Round:
    """One render -> match -> lift -> PnP round (``render`` is None for a stored-features round)."""

    render_pose: Pose
    render_camera: Camera
    render: RenderResult | None
    matches: Matches  # kpts0 in query pixels, kpts1 in render pixels
    lifted: Lifted | None
    pnp: PnPResult | None
    reason: str | None  # None: acceptable
    gravity_err_deg: float | None = None
    view_id: int | None = None  # the stored view this round matched (no render)
    threshold_px: float | None = None  # the PnP threshold of this round, query pixels

    @property
    def n_inliers(self) -> int:
        return 0 if self.pnp is None or self.pnp.pose is None else self.pnp.n_inliers

    @property
    def inliers(self) -> np.ndarray:
        """(len(matches),) bool: the PnP inliers among the matches."""
        out = np.zeros(len(self.matches), dtype=bool)
        if self.pnp is not None and self.pnp.pose is not None and self.lifted is not None:
            out[np.flatnonzero(self.lifted.valid)] = self.pnp.inliers
        return out


@dataclass(eq=False)
class Refinement:
    """The outcome: ``pose`` is None exactly when ``reason`` says why."""

    pose: Pose | None
    reason: str | None
    rounds: list[Round]
    best: Round | None  # the round that gave ``pose`` (or the most informative failure)
    threshold_px: float  # the PnP threshold used, query pixels
    times: dict[str, float] = field(default_factory=dict)  # [extract,] render, match, lift, pnp (summed)
    query_features: Features | None = None  # what the rounds matched (verification matches them again)
    render_camera: Camera | None = None  # the camera the rounds rendered with

    @property
    def n_matches(self) -> int:
        return 0 if self.best is None else len(self.best.matches)

    @property
    def n_lifted(self) -> int:
        return 0 if self.best is None or self.best.lifted is None else self.best.lifted.n_valid

    @property
    def n_inliers(self) -> int:
        return 0 if self.best is None else self.best.n_inliers

    @property
    def reproj_median_px(self) -> float | None:
        if self.best is None or self.best.pnp is None or self.best.pnp.pose is None:
            return None
        return self.best.pnp.reproj_median_px


def matching_scale(width: int, height: int, max_size: int) -> float:
    """Original pixels per matching pixel for an image the matcher downscales to ``max_size``."""
    side = max(width, height)
    return side / min(side, max_size)


def render_camera_for(query_camera: Camera, render_scale: float) -> Camera:
    """The query's pinhole intrinsics at ``render_scale`` of its resolution (same field of view)."""
    pin = query_camera.pinhole_equivalent()
    if render_scale == 1.0:
        return pin
    w = max(16, int(round(pin.width * render_scale)))
    h = max(16, int(round(pin.height * render_scale)))
    return pin.scaled(w, h)


def query_pixel_scale(query_camera: Camera, render_camera: Camera, max_size: int) -> float:
    """Query pixels per matching pixel of the coarser image (query or render)."""
    s_query = matching_scale(query_camera.width, query_camera.height, max_size)
    s_render = matching_scale(render_camera.width, render_camera.height, max_size) * (
        query_camera.width / render_camera.width)
    return max(s_query, s_render)


def accept_round(pnp: PnPResult, cfg: RefineConfig, scale: float, gravity: np.ndarray | None,
            n_lifted: int) -> tuple[str | None, float | None]:
    """(reason or None, gravity error) of a solved PnP: the no_fix gate shared by every localizer.

    ``scale`` converts the config's pixel thresholds (matching resolution) to the pixels the
    solver worked in."""
    if pnp.pose is None:
        why = (pnp.reason or "no hypothesis").removeprefix(PNP_FAILED).lstrip(": ") or "no hypothesis"
        return f"{PNP_FAILED}: {why} ({n_lifted} lifted points)", None
    if pnp.n_inliers < cfg.min_inliers:
        return f"{TOO_FEW_INLIERS}: {pnp.n_inliers} < {cfg.min_inliers}", None
    if pnp.reproj_median_px > cfg.max_reproj_px * scale:
        return (f"{REPROJ_TOO_HIGH}: median {pnp.reproj_median_px:.2f} px > "
                f"{cfg.max_reproj_px * scale:.2f} px"), None
    g_err = None
    if gravity is not None:
        g_err = gravity_error_deg(pnp.pose, gravity)
        if g_err > cfg.gravity_tol_deg:
            return f"{GRAVITY_MISMATCH}: {g_err:.1f} deg > {cfg.gravity_tol_deg:g} deg", g_err
    return None, g_err


def _round_key(r: Round) -> tuple:
    """Sort key of rounds: acceptable first, then more inliers, then solved ones (more informative)."""
    return (r.reason is None, r.n_inliers, r.pnp is not None)


def stored_round(query_features: Features, query_camera: Camera, stored: StoredView2D3D, matcher: Matcher,
                 config: RefineConfig, gravity: np.ndarray | None, times: dict[str, float],
                 matches: Matches | None = None) -> Round:
    """The first round from a map view's stored 2D-3D points: match (unless ``matches`` of the
    query against ``stored.features`` are given), PnP, gate."""
    scale = query_pixel_scale(query_camera, stored.camera, matcher.max_size)
    threshold = config.threshold_px * scale
    t0 = time.perf_counter()
    if matches is None:
        matches = matcher.match_features(query_features, stored.features)
    t1 = time.perf_counter()
    times["match"] += t1 - t0
    common = dict(view_id=stored.view_id, threshold_px=threshold)
    if len(matches) < config.min_inliers:
        return Round(stored.pose, stored.camera, None, matches, None, None,
                     f"{TOO_FEW_MATCHES}: {len(matches)} < {config.min_inliers}", **common)
    idx = matches.idx1
    valid = stored.valid[idx]
    reason = np.where(valid, LiftReason.OK, LiftReason.MISS).astype(np.int8)
    lifted = Lifted(stored.points3d[idx], valid, reason, np.full(len(idx), np.nan))
    times["lift"] += time.perf_counter() - t1
    if lifted.n_valid < config.min_inliers:
        return Round(stored.pose, stored.camera, None, matches, lifted, None,
                     f"{TOO_FEW_LIFTED}: {lifted.n_valid} of {len(matches)} < {config.min_inliers}", **common)
    t2 = time.perf_counter()
    pnp = solve_pnp(matches.kpts0[valid], lifted.points3d[valid], query_camera, solver=config.solver,
                    threshold_px=threshold, max_iterations=config.ransac_iterations, seed=config.seed,
                    gravity=gravity)
    times["pnp"] += time.perf_counter() - t2
    why, g_err = accept_round(pnp, config, scale, gravity, lifted.n_valid)
    return Round(stored.pose, stored.camera, None, matches, lifted, pnp, why, g_err, **common)


def refine_pose(query_image: np.ndarray, query_camera: Camera, init_pose: Pose, renderer: Renderer,
                matcher: Matcher, config: RefineConfig = RefineConfig(), *,
                query_features: Features | None = None, gravity: np.ndarray | None = None,
                stored: StoredView2D3D | None = None, policy: LabelPolicy = LabelPolicy(),
                stored_matches: Matches | None = None, first_renderer: Renderer | None = None) -> Refinement:
    """Refine ``init_pose`` (world -> camera) of the query by render-and-match rounds.

    ``query_image`` is RGB uint8 with the size of ``query_camera`` (a non-panoramic COLMAP
    camera; distortion is handled by the PnP solver, the render uses the pinhole equivalent).
    ``query_features``: the query's features from ``matcher`` if already extracted.
    ``gravity``: the measured down direction (world -z) in the camera frame.
    ``stored``: the initial view's stored 2D-3D points; the first round then uses them instead
    of a render (``init_pose`` is that view's pose; its features already follow ``policy``);
    ``stored_matches``: the query's full-matcher matches against them, when LFr computed them.
    ``policy``: the label classes whose render keypoints are not matched.
    ``first_renderer``: renders the first round instead of ``renderer`` (e.g. a view-dependent
    texture, to match from further away); later rounds use ``renderer``.
    """
    if query_camera.is_panorama:
        raise MeshlocError("refinement needs a perspective query camera, got EQUIRECTANGULAR")
    if query_image.shape[:2] != (query_camera.height, query_camera.width):
        raise MeshlocError(f"query image is {query_image.shape[1]}x{query_image.shape[0]} but its camera says "
                           f"{query_camera.width}x{query_camera.height}")
    if config.solver in GRAVITY_SOLVERS and gravity is None:
        raise MeshlocError(f"PnP solver {config.solver!r} needs the query's gravity; give gravity= or another solver")
    times: dict[str, float] = {}
    render_scale = config.render_scale
    if render_scale is None:  # the resolution the matcher sees: more pixels would only be downscaled
        render_scale = min(1.0, matcher.max_size / max(query_camera.width, query_camera.height))
    rcam = render_camera_for(query_camera, render_scale)
    scale = query_pixel_scale(query_camera, rcam, matcher.max_size)
    threshold = config.threshold_px * scale
    if query_features is None:  # "extract" is timed only when it happens here
        t0 = time.perf_counter()
        query_features = matcher.extract(query_image)
        times["extract"] = time.perf_counter() - t0
    times.update(render=0.0, match=0.0, lift=0.0, pnp=0.0)

    rounds: list[Round] = []
    pose = init_pose
    n_render = config.iterations
    if stored is not None:
        first = stored_round(query_features, query_camera, stored, matcher, config, gravity, times, stored_matches)
        rounds.append(first)
        n_render -= 1
        if first.pnp is None or first.pnp.pose is None or \
                np.linalg.norm(first.pnp.pose.center - pose.center) > MAX_STEP_M:
            n_render = 0
        else:
            pose = first.pnp.pose
    for _ in range(n_render):
        t0 = time.perf_counter()
        ren = (first_renderer if first_renderer is not None and not rounds else renderer).render(rcam, pose)
        t1 = time.perf_counter()
        times["render"] += t1 - t0
        if not ren.mask.any():
            rounds.append(Round(pose, rcam, ren, Matches.empty(), None, None,
                                f"{TOO_FEW_MATCHES}: the render at the initial pose shows no geometry"))
            break
        keep = policy.keep_image(ren.label)  # None: every keypoint (no policy, or an unlabelled mesh)
        matches = matcher.match_features(query_features, matcher.extract(ren.rgb, keep))
        t2 = time.perf_counter()
        times["match"] += t2 - t1
        if len(matches) < config.min_inliers:
            rounds.append(Round(pose, rcam, ren, matches, None, None,
                                f"{TOO_FEW_MATCHES}: {len(matches)} < {config.min_inliers}"))
            break
        lifted = lift_keypoints(matches.kpts1, ren.depth, rcam, pose, max_rel_jump=config.max_rel_jump)
        t3 = time.perf_counter()
        times["lift"] += t3 - t2
        if lifted.n_valid < config.min_inliers:
            rounds.append(Round(pose, rcam, ren, matches, lifted, None,
                                f"{TOO_FEW_LIFTED}: {lifted.n_valid} of {len(matches)} < {config.min_inliers}"))
            break
        v = lifted.valid
        pnp = solve_pnp(matches.kpts0[v], lifted.points3d[v], query_camera, solver=config.solver,
                        threshold_px=threshold, max_iterations=config.ransac_iterations, seed=config.seed,
                        gravity=gravity)
        times["pnp"] += time.perf_counter() - t3
        reason, g_err = accept_round(pnp, config, scale, gravity, lifted.n_valid)
        rounds.append(Round(pose, rcam, ren, matches, lifted, pnp, reason, g_err, threshold_px=threshold))
        if pnp.pose is None or np.linalg.norm(pnp.pose.center - pose.center) > MAX_STEP_M:
            break
        pose = pnp.pose

    best = max(rounds, key=_round_key)  # max keeps the earliest of equals
    est = best.pnp.pose if best.reason is None and best.pnp is not None else None
    return Refinement(est, best.reason, rounds, best, best.threshold_px or threshold, times,
                      query_features=query_features, render_camera=rcam)

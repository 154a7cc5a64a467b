"""Verification of a solved pose, with evidence the PnP did not optimise, and its confidence.

A wrong map view can still give a self-consistent PnP: a facade that looks like the one the
query sees (repeated windows, the same texture) yields matches that agree on one pose in
front of the wrong facade. After the refinement has accepted a pose (the inlier gate of
:func:`meshloc.localization.refine.accept_round`), :func:`gather_evidence` measures:

- ``prior``: the estimate's horizontal distance to the GNSS prior, in metres and in units of
  the prior's claimed accuracy (``h_acc_m``); absent without a prior.
- ``heading``: the estimate's yaw against the prior's compass heading, in degrees and in units
  of the heading's claimed accuracy (``heading_acc_deg``); absent without a heading, without its
  accuracy, or for a camera looking almost straight up or down (its yaw is then ill-defined).
- ``re-render``: a render *at the estimate*, matched to the query again; the matches whose
  lifted points reproject within the PnP threshold under the estimate are counted, without a
  new solve. A right pose sees its own image again, so most matches agree with it. The match
  is the matcher's own (``rr_*``, threshold ``rerender_min_ratio``), its cheap match
  (``rr_cheap_*``, threshold ``rerender_cheap_min_ratio``: mutual nearest neighbours for
  XFeat-LighterGlue, ~30x faster than LighterGlue on a CPU), or both
  (``VerifyConfig.rerender_match``). A matcher without a cheaper match (SIFT, XFeat) has only its
  own: it is counted as ``rr_*`` in every mode, under the full threshold.
- ``coverage``: the share of a grid of query-image cells that hold a PnP inlier.
- ``inlier ratio``: PnP inliers over lifted matches (a wrong view's matches only half agree).
- ``lfr margin``: the best LFr candidate farther than ``lfr_distinct_m`` from the chosen view,
  as a share of the chosen view's verified matches.
- ``rounds``: how far the last two render-match rounds' estimates are apart.
- the pose covariance (:func:`meshloc.geometry.pnp.pose_covariance`): ``std_*`` of the result.

:func:`verdict` applies the thresholds of :class:`VerifyConfig` (each one ``None``: that check
is off); a failing pose is a ``no_fix`` with reason ``verification failed: <check>: <detail>``.
Which checks are on, and at what values, was chosen by measurement (see
:data:`meshloc.localization.config.PRESETS` and ``benchmarks/verification.py``).

:func:`confidence_features` turns the evidence into the inputs of the calibrated confidence
model (:mod:`meshloc.localization.confidence`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from meshloc.errors import MeshlocError
from meshloc.features import Features, Matcher
from meshloc.geometry.camera import Camera
from meshloc.geometry.lifting import lift_keypoints
from meshloc.geometry.covariance import PoseCovariance, pose_covariance
from meshloc.geometry.pnp import reprojection_errors
from meshloc.geometry.pose import Pose
from meshloc.localization.strategies import yaw_difference_deg

VERIFICATION_FAILED = "verification failed"
RERENDER_MATCHES = ("full", "cheap", "both")  # VerifyConfig.rerender_match
LOW_CONFIDENCE = "low confidence"


@dataclass(frozen=True)
class VerifyConfig:
    """Which verification checks run and where they fail (``None``: the check is off).

    The thresholds of the presets were chosen on generated development cities
    (``benchmarks/verification.py``; the README gives the numbers, and how the cheap re-render's
    threshold was set: after the reported seeds had been recorded).
    """

    enabled: bool = True  # False: no evidence, no checks, no confidence (the inlier gate only)
    # prior: fail when the estimate is farther from the prior than both of these
    prior_sigmas: float | None = None  # ... this many times the prior's claimed accuracy ...
    prior_min_m: float = 0.0  # ... and this many metres (receivers under-claim in street canyons)
    prior_default_acc_m: float = 5.0  # the accuracy of a prior whose h_acc_m is empty
    # heading: fail when the estimate's yaw is farther from the prior's compass heading than both
    heading_sigmas: float | None = None  # ... this many times the heading's claimed accuracy ...
    heading_min_deg: float = 0.0  # ... and this many degrees (compasses under-claim near steel)
    heading_max_pitch_deg: float = 75.0  # no heading check for a camera pitched more than this
    rerender: bool = True  # compute the re-render evidence (one render + match per ok query)
    rerender_match: str = "full"  # which match of that render counts: "full", "cheap" or "both" (RERENDER_MATCHES)
    # fail when agreeing matches at the estimate / PnP inliers is below (the matcher's own match; in
    # "cheap" mode, that of matchers without a cheaper match)
    rerender_min_ratio: float | None = None
    # fail when fewer matches than this agree (a count, not a ratio: for a check rendered otherwise than the PnP's
    # renders, e.g. the atlas against photo-coloured ones, whose agreement scales with the other colouring)
    rerender_min_agree: int | None = None
    rerender_cheap_min_ratio: float | None = None  # ... the same with the matcher's cheap match
    min_coverage: float | None = None  # fail when fewer grid cells than this share hold an inlier
    coverage_grid: tuple[int, int] = (8, 6)  # cells across, down
    min_inlier_ratio: float | None = None  # fail when PnP inliers / lifted matches is below
    lfr_max_second_ratio: float | None = None  # fail when a distinct LFr candidate has this share of the best's
    lfr_distinct_m: float = 20.0  # an LFr candidate this far from the chosen view is another place
    max_round_shift_m: float | None = None  # fail when the last two rounds' estimates are farther apart

    def __post_init__(self) -> None:
        for name in ("prior_sigmas", "heading_sigmas", "rerender_min_ratio", "rerender_cheap_min_ratio",
                     "lfr_max_second_ratio", "max_round_shift_m"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise MeshlocError(f"verify.{name} must be positive or None, got {v}")
        for name in ("min_coverage", "min_inlier_ratio"):
            v = getattr(self, name)
            if v is not None and not 0 <= v <= 1:
                raise MeshlocError(f"verify.{name} must be in [0, 1] or None, got {v}")
        if self.prior_min_m < 0 or not self.prior_default_acc_m > 0 or not self.lfr_distinct_m > 0:
            raise MeshlocError("verify: prior_min_m must be >= 0, prior_default_acc_m and lfr_distinct_m > 0")
        if len(self.coverage_grid) != 2 or min(self.coverage_grid) < 1:
            raise MeshlocError(f"verify.coverage_grid must be two counts >= 1, got {self.coverage_grid}")
        if self.rerender_match not in RERENDER_MATCHES:
            raise MeshlocError(f"verify.rerender_match must be one of {', '.join(RERENDER_MATCHES)}, "
                               f"got {self.rerender_match!r}")
        if self.rerender_min_agree is not None and not self.rerender_min_agree >= 1:
            raise MeshlocError(f"verify.rerender_min_agree must be >= 1 or None, got {self.rerender_min_agree}")
        for name in ("rerender_min_ratio", "rerender_min_agree", "rerender_cheap_min_ratio"):
            if getattr(self, name) is not None and not self.rerender:
                raise MeshlocError(f"verify.{name} needs verify.rerender")
        if self.rerender_cheap_min_ratio is not None and self.rerender_match == "full":
            raise MeshlocError("verify.rerender_cheap_min_ratio needs verify.rerender_match 'cheap' or 'both', "
                               "got 'full'")
        object.__setattr__(self, "coverage_grid", tuple(int(v) for v in self.coverage_grid))


@dataclass
class Evidence:
    """What verification measured about one accepted pose (None: not measurable here)."""

    n_inliers: int
    n_lifted: int
    reproj_px: float  # median inlier error, pixels at matching resolution
    coverage: float
    prior_dist_m: float | None = None
    prior_acc_m: float | None = None
    heading_diff_deg: float | None = None  # |estimate yaw - prior heading|, in [0, 180]
    heading_acc_deg: float | None = None
    rr_agree: int | None = None  # re-render: the matcher's matches agreeing with the estimate
    rr_matches: int | None = None
    rr_cheap_agree: int | None = None  # re-render: the cheap match's matches agreeing with the estimate
    rr_cheap_matches: int | None = None
    lfr_second_ratio: float | None = None  # None: no LFr, or no distinct candidate
    round_shift_m: float | None = None
    covariance: PoseCovariance | None = None
    times: dict[str, float] = field(default_factory=dict)

    @property
    def inlier_ratio(self) -> float:
        return self.n_inliers / self.n_lifted if self.n_lifted else 0.0

    @property
    def prior_z(self) -> float | None:
        """Distance to the prior in units of its claimed accuracy."""
        if self.prior_dist_m is None or self.prior_acc_m is None:
            return None
        return self.prior_dist_m / self.prior_acc_m

    @property
    def rr_ratio(self) -> float | None:
        if self.rr_agree is None:
            return None
        return self.rr_agree / max(self.n_inliers, 1)

    @property
    def rr_cheap_ratio(self) -> float | None:
        if self.rr_cheap_agree is None:
            return None
        return self.rr_cheap_agree / max(self.n_inliers, 1)

    def funnel(self) -> dict[str, float]:
        """The ``funnel_verify_*`` columns of results.csv (what threshold choice reads back)."""
        out: dict[str, Any] = {
            "verify_coverage": self.coverage, "verify_inlier_ratio": self.inlier_ratio,
            "verify_reproj_px": self.reproj_px,
            "verify_prior_dist_m": self.prior_dist_m, "verify_prior_acc_m": self.prior_acc_m,
            "verify_heading_diff_deg": self.heading_diff_deg, "verify_heading_acc_deg": self.heading_acc_deg,
            "verify_rr_agree": self.rr_agree, "verify_rr_matches": self.rr_matches,
            "verify_rr_cheap_agree": self.rr_cheap_agree, "verify_rr_cheap_matches": self.rr_cheap_matches,
            "verify_lfr_second_ratio": self.lfr_second_ratio, "verify_round_shift_m": self.round_shift_m,
        }
        return {k: (float(v) if isinstance(v, float) else v) for k, v in out.items()
                if v is not None and (not isinstance(v, float) or math.isfinite(v))}


def coverage(points2d: np.ndarray, camera: Camera, grid: tuple[int, int] = (8, 6)) -> float:
    """Share of a ``grid`` (across, down) of image cells that hold at least one of ``points2d``."""
    gx, gy = grid
    p = np.asarray(points2d, np.float64).reshape(-1, 2)
    if not len(p):
        return 0.0
    ix = np.clip((p[:, 0] / camera.width * gx).astype(int), 0, gx - 1)
    iy = np.clip((p[:, 1] / camera.height * gy).astype(int), 0, gy - 1)
    return len(set(zip(ix.tolist(), iy.tolist()))) / (gx * gy)


def lfr_second_ratio(lfr: Sequence[Any], chosen: int, views_xyz: np.ndarray, distinct_m: float) -> float | None:
    """Verified matches of the best LFr candidate farther than ``distinct_m`` (horizontally) from
    the chosen view, over the chosen view's; None without LFr or without a distinct candidate."""
    if not lfr:
        return None
    best = next((s for s in lfr if s.view_id == chosen), None)
    if best is None or best.n_verified <= 0:
        return None
    c = views_xyz[chosen, :2]
    others = [s.n_verified for s in lfr  # counts of one matcher only (cheap LFr confirms a few)
              if s.full == best.full and np.linalg.norm(views_xyz[s.view_id, :2] - c) > distinct_m]
    return max(others) / best.n_verified if others else None


def rematch_at(pose: Pose, query_features: Features, query_camera: Camera, render_camera: Camera, renderer: Any,
               matcher: Matcher, threshold_px: float, max_rel_jump: float,
               match: str = "full") -> dict[str, tuple[int, int]]:
    """``{kind: (matches agreeing with pose, matches)}`` of the query against one render at ``pose``,
    for the kinds ``match`` names (``"full"``, ``"cheap"``, or ``"both"``: one render, one extraction).
    A matcher without a cheaper match has only its own: ``{"full": ...}`` whatever ``match`` asks.

    A match agrees when its render keypoint, lifted through the render's depth, reprojects into
    the query within ``threshold_px`` (query pixels) under ``pose`` itself: no new solve."""
    if not matcher.has_cheap_match:
        kinds: tuple[str, ...] = ("full",)
    else:
        kinds = ("full", "cheap") if match == "both" else (match,)
    ren = renderer.render(render_camera, pose)
    if not ren.mask.any():
        return {k: (0, 0) for k in kinds}
    feats = matcher.extract(ren.rgb)
    out = {}
    for kind in kinds:
        m = (matcher.match_cheap if kind == "cheap" else matcher.match_features)(query_features, feats)
        out[kind] = _agreeing(m, ren, pose, query_camera, render_camera, threshold_px, max_rel_jump)
    return out


def _agreeing(m, ren, pose: Pose, query_camera: Camera, render_camera: Camera, threshold_px: float,
              max_rel_jump: float) -> tuple[int, int]:
    if not len(m):
        return 0, 0
    lifted = lift_keypoints(m.kpts1, ren.depth, render_camera, pose, max_rel_jump=max_rel_jump)
    v = lifted.valid
    if not v.any():
        return 0, len(m)
    err = reprojection_errors(pose, m.kpts0[v], lifted.points3d[v], query_camera)
    return int(np.sum(err <= threshold_px)), len(m)


def gather_evidence(ref: Any, query_camera: Camera, cfg: VerifyConfig, *, scale: float, prior_xy: np.ndarray | None,
                    prior_acc_m: float | None, renderer: Any, matcher: Matcher, max_rel_jump: float,
                    lfr: Sequence[Any] = (), chosen_view: int | None = None,
                    views_xyz: np.ndarray | None = None, prior_yaw_deg: float | None = None,
                    prior_yaw_acc_deg: float | None = None, rerender: bool | None = None) -> Evidence:
    """The evidence about ``ref`` (an accepted :class:`~meshloc.localization.refine.Refinement`).

    ``scale``: query pixels per matching pixel; ``prior_xy``: the prior's local position (None:
    no prior); ``prior_acc_m``: its claimed accuracy (None: ``cfg.prior_default_acc_m``);
    ``prior_yaw_deg`` / ``prior_yaw_acc_deg``: the prior's compass heading as a grid azimuth and its
    claimed accuracy (either None: no heading evidence); ``rerender``: whether to measure the
    re-render evidence (None: ``cfg.rerender``; :func:`add_rerender` measures it later)."""
    best, pose = ref.best, ref.pose
    inl = best.inliers
    p2, p3 = best.matches.kpts0[inl], best.lifted.points3d[inl]
    ev = Evidence(n_inliers=ref.n_inliers, n_lifted=ref.n_lifted, reproj_px=float(ref.reproj_median_px) / scale,
                  coverage=coverage(p2, query_camera, cfg.coverage_grid))
    t0 = time.perf_counter()
    ev.covariance = pose_covariance(pose, p2, p3, query_camera)
    if prior_xy is not None:
        ev.prior_dist_m = float(np.linalg.norm(pose.center[:2] - np.asarray(prior_xy, np.float64)[:2]))
        ev.prior_acc_m = float(prior_acc_m) if prior_acc_m else cfg.prior_default_acc_m
    if prior_yaw_deg is not None and prior_yaw_acc_deg:
        ev.heading_diff_deg = heading_difference(pose, prior_yaw_deg, cfg.heading_max_pitch_deg)
        ev.heading_acc_deg = None if ev.heading_diff_deg is None else float(prior_yaw_acc_deg)
    if lfr and chosen_view is not None and views_xyz is not None:
        ev.lfr_second_ratio = lfr_second_ratio(lfr, chosen_view, views_xyz, cfg.lfr_distinct_m)
    solved = [r.pnp.pose for r in ref.rounds if r.pnp is not None and r.pnp.pose is not None]
    if len(solved) >= 2:
        ev.round_shift_m = float(np.linalg.norm(solved[-1].center - solved[-2].center))
    ev.times["verify"] = time.perf_counter() - t0
    if cfg.rerender if rerender is None else rerender:
        add_rerender(ev, ref, query_camera, cfg, renderer=renderer, matcher=matcher, max_rel_jump=max_rel_jump)
    return ev


def add_rerender(ev: Evidence, ref: Any, query_camera: Camera, cfg: VerifyConfig, *, renderer: Any, matcher: Matcher,
                 max_rel_jump: float) -> Evidence:
    """Fill ``ev``'s re-render evidence (``rr_*``) for ``ref``'s pose (unchanged when ``ref`` kept no
    query features or render camera)."""
    if ref.query_features is None or ref.render_camera is None:
        return ev
    t0 = time.perf_counter()
    rr = rematch_at(ref.pose, ref.query_features, query_camera, ref.render_camera, renderer, matcher,
                    ref.threshold_px, max_rel_jump, cfg.rerender_match)
    ev.rr_agree, ev.rr_matches = rr.get("full", (None, None))
    ev.rr_cheap_agree, ev.rr_cheap_matches = rr.get("cheap", (None, None))
    ev.times["verify_render"] = time.perf_counter() - t0
    return ev


def heading_difference(pose: Pose, prior_yaw_deg: float, max_pitch_deg: float) -> float | None:
    """|yaw of ``pose`` - ``prior_yaw_deg``| in [0, 180] degrees (both grid azimuths); None for a
    camera pitched more than ``max_pitch_deg``, whose yaw a compass does not pin down."""
    yaw, pitch, _ = pose.yaw_pitch_roll
    if abs(pitch) > max_pitch_deg:
        return None
    return float(yaw_difference_deg(yaw, prior_yaw_deg))


def verdict(ev: Evidence, cfg: VerifyConfig) -> str | None:
    """None when ``ev`` passes every check that is on; else the one-line no_fix reason of the first
    failing one, ``verification failed: <check>: <detail>``."""
    z = ev.prior_z
    if cfg.prior_sigmas is not None and z is not None:
        limit = max(cfg.prior_sigmas * ev.prior_acc_m, cfg.prior_min_m)
        if ev.prior_dist_m > limit:
            return (f"{VERIFICATION_FAILED}: prior: {ev.prior_dist_m:.1f} m from the prior > {limit:.1f} m "
                    f"({cfg.prior_sigmas:g} x {ev.prior_acc_m:.1f} m, at least {cfg.prior_min_m:g} m)")
    if cfg.heading_sigmas is not None and ev.heading_diff_deg is not None:
        limit = max(cfg.heading_sigmas * ev.heading_acc_deg, cfg.heading_min_deg)
        if ev.heading_diff_deg > limit:
            return (f"{VERIFICATION_FAILED}: heading: {ev.heading_diff_deg:.0f}° from the prior's heading > "
                    f"{limit:.0f}° ({cfg.heading_sigmas:g} x {ev.heading_acc_deg:.0f}°, at least "
                    f"{cfg.heading_min_deg:g}°)")
    if cfg.min_inlier_ratio is not None and ev.inlier_ratio < cfg.min_inlier_ratio:
        return (f"{VERIFICATION_FAILED}: inlier ratio: {ev.n_inliers}/{ev.n_lifted} = {ev.inlier_ratio:.2f} "
                f"< {cfg.min_inlier_ratio:g}")
    if cfg.min_coverage is not None and ev.coverage < cfg.min_coverage:
        return f"{VERIFICATION_FAILED}: coverage: {ev.coverage:.2f} of the image cells < {cfg.min_coverage:g}"
    if cfg.rerender_min_ratio is not None and ev.rr_ratio is not None and ev.rr_ratio < cfg.rerender_min_ratio:
        return (f"{VERIFICATION_FAILED}: re-render: {ev.rr_agree} matches agree with the estimate, "
                f"{ev.rr_ratio:.2f} x its {ev.n_inliers} inliers < {cfg.rerender_min_ratio:g}")
    if cfg.rerender_min_agree is not None and ev.rr_agree is not None and ev.rr_agree < cfg.rerender_min_agree:
        return (f"{VERIFICATION_FAILED}: re-render: {ev.rr_agree} matches agree with the estimate "
                f"< {cfg.rerender_min_agree}")
    if cfg.rerender_cheap_min_ratio is not None and ev.rr_cheap_ratio is not None \
            and ev.rr_cheap_ratio < cfg.rerender_cheap_min_ratio:
        return (f"{VERIFICATION_FAILED}: re-render (cheap match): {ev.rr_cheap_agree} matches agree with the "
                f"estimate, {ev.rr_cheap_ratio:.2f} x its {ev.n_inliers} inliers < {cfg.rerender_cheap_min_ratio:g}")
    if cfg.lfr_max_second_ratio is not None and ev.lfr_second_ratio is not None \
            and ev.lfr_second_ratio > cfg.lfr_max_second_ratio:
        return (f"{VERIFICATION_FAILED}: lfr margin: a candidate > {cfg.lfr_distinct_m:g} m away has "
                f"{ev.lfr_second_ratio:.2f} x the chosen view's verified matches > {cfg.lfr_max_second_ratio:g}")
    if cfg.max_round_shift_m is not None and ev.round_shift_m is not None and ev.round_shift_m > cfg.max_round_shift_m:
        return (f"{VERIFICATION_FAILED}: rounds: the last two estimates are {ev.round_shift_m:.2f} m apart "
                f"> {cfg.max_round_shift_m:g} m")
    return None


def confidence_features(ev: Evidence) -> dict[str, float]:
    """The confidence model's inputs (bounded transforms, so that no input dominates by scale).

    ``prior_z`` and the re-render agreement are left out when they were not measured; the model for
    the query is chosen by which of them are present (:mod:`meshloc.localization.confidence`). The
    re-render agreement is one input: ``rr_ratio`` (the full match) when it was measured, else
    ``rr_cheap_ratio`` (the cheap match, a different scale)."""
    f = {"log_inliers": math.log(max(ev.n_inliers, 1)), "inlier_ratio": ev.inlier_ratio,
         "reproj_px": min(ev.reproj_px, 5.0), "coverage": ev.coverage}
    if ev.prior_z is not None:
        f["prior_z"] = min(ev.prior_z, 10.0)
    if ev.rr_ratio is not None:
        f["rr_ratio"] = min(ev.rr_ratio, 2.0)
    elif ev.rr_cheap_ratio is not None:
        f["rr_cheap_ratio"] = min(ev.rr_cheap_ratio, 2.0)
    return f


def evidence_from_funnel(n_inliers: int, funnel: dict[str, Any]) -> Evidence | None:
    """The :class:`Evidence` a results.csv row recorded (its ``funnel_verify_*`` columns), or None
    when the row has none: what threshold choice and calibration work from, offline."""
    if "verify_coverage" not in funnel:
        return None
    g = funnel.get
    n_lifted = int(g("n_lifted", 0))
    ratio = g("verify_inlier_ratio")
    if ratio is not None and ratio > 0 and not n_lifted:
        n_lifted = int(round(n_inliers / ratio))
    return Evidence(n_inliers=int(n_inliers), n_lifted=n_lifted, reproj_px=float(g("verify_reproj_px", 0.0)),
                    coverage=float(g("verify_coverage")), prior_dist_m=g("verify_prior_dist_m"),
                    prior_acc_m=g("verify_prior_acc_m"), heading_diff_deg=g("verify_heading_diff_deg"),
                    heading_acc_deg=g("verify_heading_acc_deg"), rr_agree=g("verify_rr_agree"),
                    rr_matches=g("verify_rr_matches"), rr_cheap_agree=g("verify_rr_cheap_agree"),
                    rr_cheap_matches=g("verify_rr_cheap_matches"), lfr_second_ratio=g("verify_lfr_second_ratio"),
                    round_shift_m=g("verify_round_shift_m"))

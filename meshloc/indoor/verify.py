"""Refinement and verification by matching: PnP at several distinct places, and the gate.

For up to ``places`` hypotheses at distinct places (further than ``distinct_m`` apart, in
re-rank order), the query is matched to a render at the hypothesis (XFeat + LighterGlue),
the matches are lifted through the render's depth and PnP (MAGSAC++) solves the pose;
``iterations`` rounds re-render at the pose just found
(:func:`meshloc.localization.refine.refine_pose`, the outdoor refinement; query features
are extracted once).

The gate (:class:`GateConfig`) then says whether the answer is *unique*: the best place's
PnP must have at least ``min_inliers`` inliers, and every other place whose refined pose
lies further than ``distinct_m`` from it at most ``max_second_ratio`` times as many. Then
the best place's evidence goes through the outdoor verification's checks
(:mod:`meshloc.localization.verify`, ``GateConfig.checks``): a render *at the answer*, matched
to the query again, must agree with it. A wrong place can still gather a self-consistent PnP
from one render (a wall texture seen twice, a picture frame), but it rarely survives a fresh
render at the pose it found: the matches there no longer agree with it. A query that passes
is ``ok``; otherwise ``no_fix`` with the failing reason.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from meshloc.localization import verify as evidence
from meshloc.geometry.camera import Camera
from meshloc.geometry.pnp import GRAVITY_SOLVERS, SOLVERS
from meshloc.geometry.pose import Pose
from meshloc.indoor.rerank import Hypothesis, render_camera


@dataclass(frozen=True)
class GateConfig:
    """When a PnP answer counts as unique (chosen on other data, see the README)."""

    # chosen on the development sets at the 480 px preset (benchmarks/indoor_dev.py: seed 1 x 2 crops, seed 4 x
    # 4 crops; benchmarks/indoor_gate.py; README): the smallest minimum with no wrong fix (> 1 m) on either even
    # without the re-render check (with it, 55 would do). Wrong places reach 127 inliers at 480 px, and the
    # 0.5x test against distinct places and the re-render check refuse them. At 320 px it was 60 (wrong places
    # reached 59; the "indoor-320" preset keeps it); 40 there gave a wrong fix on each reported seed
    min_inliers: int = 70
    max_second_ratio: float = 0.5
    distinct_m: float = 1.0
    # the outdoor verification's checks on the best place's PnP (no prior indoors): here the re-render
    # agreement, one render + match at the answer (right places keep a median 1.0x of their inliers, the
    # 59-inlier wrong one 0.39x); its other evidence (coverage, inlier ratio, covariance) is measured for
    # every solved place and separated right from wrong places less well on the same sets
    checks: evidence.VerifyConfig = field(
        default_factory=lambda: evidence.VerifyConfig(rerender=True, rerender_min_ratio=0.5))

    def __post_init__(self) -> None:
        if self.min_inliers < 4 or not 0 < self.max_second_ratio <= 1 or self.distinct_m <= 0:
            raise ValueError(f"GateConfig: need min_inliers >= 4, 0 < max_second_ratio <= 1, distinct_m > 0; got {self}")


@dataclass(frozen=True)
class VerifyConfig:
    places: int = 3  # distinct places tried, in re-rank order
    iterations: int = 2  # render -> match -> PnP rounds per place
    # the query is matched at this width (and the renders made at it): near the 512 px per 90 deg of ZInD's
    # 2048 px panoramas; the gate's inlier minimum was chosen at it (at 320 px: README)
    render_width: int = 480
    matcher: str = "xfeat-lighterglue"
    pnp_min_inliers: int = 12  # a round below this is not solved at all (the gate decides above it)
    # "upright" solves yaw + position with the query's gravity (and falls back to "opencv" without one);
    # it did not gain on the development set (README)
    solver: str = "opencv"
    stop_inliers: int = 150  # a place this strong ends the search early (no other place gets near)
    gate: GateConfig = field(default_factory=GateConfig)

    def __post_init__(self) -> None:
        if self.places < 1 or self.iterations < 1 or self.render_width < 16:
            raise ValueError(f"VerifyConfig: places, iterations >= 1 and render_width >= 16 needed; got {self}")
        if self.solver not in SOLVERS:
            raise ValueError(f"VerifyConfig: unknown PnP solver {self.solver!r}; expected one of {', '.join(SOLVERS)}")


@dataclass(eq=False)
class PlaceTry:
    """PnP from one hypothesis."""

    hypothesis: Hypothesis
    pose: Pose | None  # the accepted PnP pose (None: failed, see reason)
    n_inliers: int
    reason: str | None
    evidence: evidence.Evidence | None = None  # of a solved try (re-render only for the gate's best)
    refinement: object | None = None  # the Refinement it came from (what more evidence is measured on)


@dataclass(eq=False)
class Verification:
    """Every place tried and the gate's verdict: ``pose`` is None exactly when ``reason`` says why."""

    pose: Pose | None
    reason: str | None
    tries: list[PlaceTry]
    n_inliers: int = 0  # of the best place
    second_inliers: int = 0  # best other place (further than distinct_m)
    times: dict[str, float] = field(default_factory=dict)


def distinct_hypotheses(hypotheses: Sequence[Hypothesis], n: int, distinct_m: float) -> list[Hypothesis]:
    """The first ``n`` hypotheses whose positions are further than ``distinct_m`` from every earlier pick."""
    out: list[Hypothesis] = []
    for h in hypotheses:
        if all(np.linalg.norm(h.position[:2] - o.position[:2]) > distinct_m for o in out):
            out.append(h)
            if len(out) == n:
                break
    return out


def gate(tries: Sequence[PlaceTry], config: GateConfig) -> tuple[PlaceTry | None, str | None, int]:
    """(best try or None, no_fix reason or None, inliers of the best distinct other place).

    The best try's evidence goes through ``config.checks`` last (a try without evidence passes)."""
    solved = [t for t in tries if t.pose is not None]
    if not solved:
        why = next((t.reason for t in tries if t.reason), "no place tried")
        return None, f"pnp failed at every place: {why}", 0
    best = max(solved, key=lambda t: t.n_inliers)
    others = [t.n_inliers for t in solved if t is not best
              and np.linalg.norm(t.pose.center[:2] - best.pose.center[:2]) > config.distinct_m]
    second = max(others, default=0)
    if best.n_inliers < config.min_inliers:
        return None, f"too few inliers: {best.n_inliers} < {config.min_inliers}", second
    if second > config.max_second_ratio * best.n_inliers:
        return None, (f"ambiguous: a place {config.distinct_m:g} m away has {second} inliers against "
                      f"{best.n_inliers}"), second
    why = None if best.evidence is None else evidence.verdict(best.evidence, config.checks)
    return (None, why, second) if why else (best, None, second)


def verify_image(query_image: np.ndarray, query_camera: Camera, config: VerifyConfig) -> tuple[np.ndarray, Camera]:
    """The query image and camera at the verification's width (what its features are extracted from)."""
    cam = render_camera(query_camera, config.render_width)
    img = query_image
    if (img.shape[1], img.shape[0]) != (cam.width, cam.height):
        img = cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    return img, cam


def verify(query_image: np.ndarray, query_camera: Camera, hypotheses: Sequence[Hypothesis], renderer, matcher,
           config: VerifyConfig = VerifyConfig(), *, pitch_deg: float = 0.0, roll_deg: float = 0.0,
           gravity_known: bool = True, query_features=None, first_renderer=None,
           check_renderer=None) -> Verification:
    """PnP from distinct hypotheses (in the given order), then the gate (see the module notes).

    ``query_features``: ``matcher``'s features of :func:`verify_image`'s image, when already extracted.
    ``first_renderer``: renders each place's first round (``renderer`` the later ones).
    ``check_renderer``: renders the gate's re-render check (default ``renderer``); a second colouring of the
    same mesh makes a wrong place's self-consistent matches, painted by the first, disagree."""
    from meshloc.localization.refine import RefineConfig, refine_pose

    t0 = time.perf_counter()
    img, cam = verify_image(query_image, query_camera, config)
    feats = matcher.extract(img) if query_features is None else query_features
    solver = config.solver if gravity_known or config.solver not in GRAVITY_SOLVERS else "opencv"
    pcfg = RefineConfig(iterations=config.iterations, min_inliers=config.pnp_min_inliers, solver=solver)
    checks = config.gate.checks
    check_renderer = check_renderer or renderer
    tries: list[PlaceTry] = []
    t_render = 0.0
    for h in distinct_hypotheses(hypotheses, config.places, config.gate.distinct_m):
        init = h.pose(pitch_deg, roll_deg)
        g = (init.R @ np.array([0.0, 0.0, -1.0])) if gravity_known else None
        res = refine_pose(img, cam, init, renderer, matcher, pcfg, query_features=feats, gravity=g,
                          first_renderer=first_renderer)
        t_render += res.times.get("render", 0.0)
        ev = None
        if res.pose is not None and checks.enabled:
            ev = evidence.gather_evidence(res, cam, checks, scale=1.0, prior_xy=None, prior_acc_m=None,
                                          renderer=check_renderer, matcher=matcher, max_rel_jump=pcfg.max_rel_jump,
                                          rerender=False)
        tries.append(PlaceTry(h, res.pose, res.n_inliers if res.pose is not None else 0, res.reason, ev, res))
        if res.pose is not None and res.n_inliers >= config.stop_inliers:
            break
    if checks.enabled and checks.rerender:  # one render + match, at the place the gate would choose
        solved = [t for t in tries if t.pose is not None]
        top = max(solved, key=lambda t: t.n_inliers, default=None)
        if top is not None and top.n_inliers >= config.gate.min_inliers:  # else refused before the checks
            evidence.add_rerender(top.evidence, top.refinement, cam, checks, renderer=check_renderer,
                                  matcher=matcher, max_rel_jump=pcfg.max_rel_jump)
            t_render += top.evidence.times.get("verify_render", 0.0)
    best, reason, second = gate(tries, config.gate)
    times = {"refine": time.perf_counter() - t0, "refine_render": t_render}
    if best is None:
        return Verification(None, reason, tries, max((t.n_inliers for t in tries), default=0), second, times)
    return Verification(best.pose, None, tries, best.n_inliers, second, times)

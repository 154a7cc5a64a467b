"""Pose refinement from the best hypothesis: render-and-compare search, or matching + PnP.

``search`` (training-free, works in untextured rooms): a coordinate pattern search over
position (x, y), yaw and, when gravity is unknown, pitch and roll, maximising an alignment
score between the query and a render at the candidate pose: the zero-mean normalised
cross-correlation of their blurred edge maps (the render's edges include the mesh's
structure boundaries: label, normal and depth edges) plus, with ``colour_weight``, of
their Lab colour. Steps halve ``levels`` times; the camera height stays the database's.

``pnp``: :func:`meshloc.localization.refine.refine_pose` (render at the hypothesis, match
query <-> render, lift through depth, PnP with MAGSAC++), as outdoors; it needs texture.

``pnp+search``: PnP when it is accepted and stays within ``max_pnp_shift_m`` of the
hypothesis, the search otherwise.

``verify``: :func:`meshloc.indoor.verify.verify`: PnP from several distinct places, iterated,
and the uniqueness gate (:class:`~meshloc.indoor.verify.GateConfig`): the default.

A refinement is ``no_fix`` when the final alignment score stays below ``min_score`` (the
render does not resemble the query at all) or, in ``pnp`` mode, when PnP is not accepted.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.indoor.rerank import render_camera
from meshloc.indoor.rings import edge_channels, structure_image
from meshloc.geometry.pose import Pose
from meshloc.indoor.verify import VerifyConfig

REFINE_MODES = ("none", "search", "pnp", "pnp+search", "verify")


@dataclass(frozen=True)
class SearchConfig:
    render_width: int = 112
    step_m: float = 0.2  # initial position step
    step_deg: float = 4.0  # initial yaw step (pitch/roll: half of it)
    levels: int = 3  # step halvings
    max_evals: int = 60
    blur_px: float = 2.0  # blur of the edge maps (at render_width), widens the basin
    edge_weight: float = 1.0
    colour_weight: float = 0.5
    min_score: float = 0.05  # below: no_fix
    max_shift_m: float = 1.0  # the search never moves further than this from the start

    def __post_init__(self) -> None:
        if self.render_width < 16 or self.levels < 1 or self.max_evals < 1:
            raise ValueError(f"SearchConfig: render_width >= 16, levels >= 1, max_evals >= 1 needed; got {self}")
        if self.edge_weight < 0 or self.colour_weight < 0 or self.edge_weight + self.colour_weight == 0:
            raise ValueError("SearchConfig: weights must be >= 0 and not both 0")


@dataclass(frozen=True)
class IndoorRefineConfig:
    mode: str = "search"
    search: SearchConfig = field(default_factory=SearchConfig)
    matcher: str = "xfeat"
    pnp_render_width: int = 320
    pnp_min_inliers: int = 25
    max_pnp_shift_m: float = 1.0
    verify: VerifyConfig = field(default_factory=VerifyConfig)

    def __post_init__(self) -> None:
        if self.mode not in REFINE_MODES:
            raise ValueError(f"refine mode must be one of {', '.join(REFINE_MODES)}, got {self.mode!r}")


@dataclass(eq=False)
class RefineOutcome:
    """``pose`` is None exactly when ``reason`` says why (no_fix)."""

    pose: Pose | None
    reason: str | None
    method: str  # "search" | "pnp" | "none"
    score: float | None  # final alignment score (search), None for pnp
    n_evals: int = 0
    n_inliers: int = 0
    times: dict[str, float] = field(default_factory=dict)
    second_inliers: int = 0  # verify: the best other distinct place
    tries: list = field(default_factory=list)  # verify: PlaceTry per place tried


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a = a - a.mean()
    b = b - b.mean()
    d = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / d) if d > 1e-12 else 0.0


class AlignmentScorer:
    """Scores renders against one query (its features are computed once)."""

    def __init__(self, query_image: np.ndarray, camera: Camera, normals: np.ndarray, config: SearchConfig) -> None:
        self.camera = camera
        self.normals = normals
        self.config = config
        q = query_image
        if (q.shape[1], q.shape[0]) != (camera.width, camera.height):
            q = cv2.resize(q, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
        self.q_lab = self._lab(q)
        self.q_edges = self._blur(edge_channels(self.q_lab[..., 0], 1.0, 0.03))

    @staticmethod
    def _lab(rgb: np.ndarray) -> np.ndarray:
        return cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB) / 100.0

    def _blur(self, e: np.ndarray) -> np.ndarray:
        s = self.config.blur_px
        return cv2.GaussianBlur(e, (0, 0), s) if s > 0 else e

    def score(self, render) -> float:
        """Alignment of a render (RenderResult with this scorer's camera) with the query."""
        if not render.mask.any():
            return -1.0
        lab = self._lab(render.rgb)
        fid = render.face_id
        nrm = np.where((fid >= 0)[..., None], self.normals[np.maximum(fid, 0)], 0.0)
        st = structure_image(render.label, render.depth, nrm, render.mask)
        e = np.maximum(edge_channels(lab[..., 0], 1.0, 0.03), edge_channels(st, 1.0, 0.1))
        e = self._blur(e)
        m = render.mask
        cfg = self.config
        s = cfg.edge_weight * _ncc(self.q_edges[m], e[m])
        if cfg.colour_weight > 0:
            s += cfg.colour_weight * np.mean([_ncc(self.q_lab[..., c][m], lab[..., c][m]) for c in range(3)])
        return float(s / (cfg.edge_weight + cfg.colour_weight) * m.mean())


def refine_search(query_image: np.ndarray, query_camera: Camera, init: Pose, renderer, normals: np.ndarray,
                  config: SearchConfig = SearchConfig(), *, gravity_known: bool = True) -> RefineOutcome:
    """Pattern search over (x, y, yaw[, pitch, roll]) from ``init`` (see the module notes)."""
    t0 = time.perf_counter()
    cam = render_camera(query_camera, config.render_width)
    scorer = AlignmentScorer(query_image, cam, normals, config)
    c0 = init.center
    y0, p0, r0 = init.yaw_pitch_roll
    n_par = 3 if gravity_known else 5
    base_steps = np.array([config.step_m, config.step_m, config.step_deg, config.step_deg / 2, config.step_deg / 2])[:n_par]
    t_render = 0.0
    cache: dict[tuple, float] = {}

    def pose_of(x: np.ndarray) -> Pose:
        pr = (p0 + x[3], r0 + x[4]) if n_par == 5 else (p0, r0)
        return Pose.from_yaw_pitch(c0 + np.array([x[0], x[1], 0.0]), y0 + x[2], *pr)

    def evaluate(x: np.ndarray) -> float:
        nonlocal t_render
        key = tuple(np.round(x, 6))
        if key not in cache:
            if np.hypot(x[0], x[1]) > config.max_shift_m:
                cache[key] = -np.inf
            else:
                t1 = time.perf_counter()
                r = renderer.render(cam, pose_of(x))
                t_render += time.perf_counter() - t1
                cache[key] = scorer.score(r)
        return cache[key]

    x = np.zeros(n_par)
    best = evaluate(x)
    steps = base_steps.copy()
    for _ in range(config.levels + 1):
        improved = True
        while improved and len(cache) < config.max_evals:
            improved = False
            cand = []
            for d in range(n_par):
                for sgn in (1.0, -1.0):
                    xn = x.copy()
                    xn[d] += sgn * steps[d]
                    cand.append(xn)
            vals = [evaluate(c) if len(cache) < config.max_evals or tuple(np.round(c, 6)) in cache else -np.inf
                    for c in cand]
            if max(vals) > best + 1e-6:
                k = int(np.argmax(vals))
                x, best = cand[k], vals[k]
                improved = True
        steps = steps / 2
        if len(cache) >= config.max_evals:
            break
    times = {"refine_render": t_render, "refine": time.perf_counter() - t0}
    if best < config.min_score:
        return RefineOutcome(None, f"alignment too weak: score {best:.3f} < {config.min_score}", "search", best,
                             len(cache), times=times)
    return RefineOutcome(pose_of(x), None, "search", best, len(cache), times=times)


def refine_pnp(query_image: np.ndarray, query_camera: Camera, init: Pose, renderer, matcher,
               config: IndoorRefineConfig = IndoorRefineConfig(), gravity_cam: np.ndarray | None = None) -> RefineOutcome:
    """Render at ``init``, match, lift, PnP (the outdoor refinement); no_fix when not accepted."""
    from meshloc.localization.refine import RefineConfig as PnPConfig
    from meshloc.localization.refine import refine_pose

    t0 = time.perf_counter()
    cam = render_camera(query_camera, config.pnp_render_width)
    img = query_image
    if (img.shape[1], img.shape[0]) != (cam.width, cam.height):
        img = cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    res = refine_pose(img, cam, init, renderer, matcher, PnPConfig(min_inliers=config.pnp_min_inliers),
                      gravity=gravity_cam)
    times = {"refine": time.perf_counter() - t0, "refine_render": res.times.get("render", 0.0)}
    if res.pose is not None:
        moved = float(np.linalg.norm(res.pose.center - init.center))
        if moved > config.max_pnp_shift_m:
            return RefineOutcome(None, f"pnp moved {moved:.2f} m > {config.max_pnp_shift_m} m from the hypothesis",
                                 "pnp", None, 1, res.n_inliers, times)
    return RefineOutcome(res.pose, res.reason, "pnp", None, 1, res.n_inliers, times)


def refine(query_image: np.ndarray, query_camera: Camera, init: Pose, renderer, normals: np.ndarray,
           config: IndoorRefineConfig = IndoorRefineConfig(), *, gravity_known: bool = True, matcher=None) -> RefineOutcome:
    """Refine ``init`` with ``config.mode`` (see the module notes)."""
    if config.mode == "none":
        return RefineOutcome(init, None, "none", None)
    if config.mode in ("pnp", "pnp+search"):
        if matcher is None:
            from meshloc import features

            matcher = features.create(config.matcher, max_size=640)
        g = (init.R @ np.array([0.0, 0.0, -1.0])) if gravity_known else None
        out = refine_pnp(query_image, query_camera, init, renderer, matcher, config, g)
        if out.pose is not None or config.mode == "pnp":
            return out
        s = refine_search(query_image, query_camera, init, renderer, normals, config.search,
                          gravity_known=gravity_known)
        s.times["refine"] = s.times.get("refine", 0.0) + out.times.get("refine", 0.0)
        return s
    return refine_search(query_image, query_camera, init, renderer, normals, config.search,
                         gravity_known=gravity_known)

"""Hypotheses from viewport retrieval, and their Bayesian re-ranking by circular descriptors.

The retrieval scores act as a prior, the similarity of rotation-invariant circular
descriptors of the query and of a render at each hypothesis as the likelihood::

    posterior_i  ∝  softmax(score_i / tau)  x  exp(cos_i / tau')

(computed in log space). The ambiguity of the chosen hypothesis v, ``A(v)``, is the highest
descriptor similarity among hypotheses at a *distinct place* (further than ``distinct_m``
from v); ``None`` when every hypothesis is near v. A query whose render at the right place
looks like renders elsewhere (a symmetric room, two identical rooms) has A(v) close to cos_v.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.indoor.circular import CircularSpec, circular_descriptor
from meshloc.indoor.rings import Peak
from meshloc.geometry.pose import Pose


@dataclass(frozen=True, eq=False)
class Hypothesis:
    """A candidate pose from retrieval: a database position and a yaw, with its score."""

    index: int  # database panorama
    position: np.ndarray  # (3,) camera centre
    yaw_deg: float
    score: float  # retrieval (masked NCC) score
    room_id: str = ""

    def pose(self, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> Pose:
        return Pose.from_yaw_pitch(self.position, self.yaw_deg, pitch_deg, roll_deg)


def hypotheses_from_peaks(peaks: Sequence[Peak], positions: np.ndarray, room_ids: Sequence[str],
                          columns: int, top_k: int) -> list[Hypothesis]:
    """The ``top_k`` best peaks as hypotheses (yaw = shift x 360 / columns)."""
    best = sorted(peaks, key=lambda p: -p.score)[:top_k]
    return [Hypothesis(p.index, np.asarray(positions[p.index], np.float64), float(p.shift * 360.0 / columns % 360.0),
                       p.score, room_ids[p.index]) for p in best]


@dataclass(frozen=True)
class RerankConfig:
    tau: float = 0.05  # temperature of the retrieval prior
    tau_prime: float = 0.01  # temperature of the descriptor likelihood
    render_width: int = 160  # re-render width (the query camera scaled to it)
    distinct_m: float = 1.0  # hypotheses further than this from v are "distinct places"
    circular: CircularSpec = field(default_factory=CircularSpec)
    # "circular": re-render every hypothesis and weigh in its circular descriptor; "none": keep the
    # retrieval order (no renders: the fast path, when verification by PnP decides anyway)
    mode: str = "circular"

    def __post_init__(self) -> None:
        if self.mode not in ("circular", "none"):
            raise ValueError(f"RerankConfig: mode must be circular or none, got {self.mode!r}")
        if not (self.tau > 0 and self.tau_prime > 0):
            raise ValueError(f"RerankConfig: temperatures must be positive, got tau={self.tau}, tau'={self.tau_prime}")
        if self.render_width < 16:
            raise ValueError(f"RerankConfig: render_width must be >= 16, got {self.render_width}")


def log_softmax(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float64)
    m = x.max()
    return x - m - np.log(np.exp(x - m).sum())


def posterior(scores: np.ndarray, similarities: np.ndarray, tau: float, tau_prime: float) -> np.ndarray:
    """Normalised ``softmax(scores / tau) * exp(similarities / tau')`` (numerically stable)."""
    lp = log_softmax(np.asarray(scores, np.float64) / tau) + np.asarray(similarities, np.float64) / tau_prime
    return np.exp(log_softmax(lp))


def ambiguity(positions: np.ndarray, similarities: np.ndarray, chosen: int, distinct_m: float) -> float | None:
    """Highest similarity among hypotheses further than ``distinct_m`` from ``chosen``."""
    d = np.linalg.norm(np.asarray(positions)[:, :2] - np.asarray(positions)[chosen, :2], axis=1)
    far = d > distinct_m
    return float(np.max(np.asarray(similarities)[far])) if far.any() else None


@dataclass(eq=False)
class Reranked:
    """Hypotheses in posterior order, with the numbers that produced it."""

    hypotheses: list[Hypothesis]  # sorted by posterior, best first
    posterior: np.ndarray  # (K,) in that order
    prior: np.ndarray  # (K,) softmax(scores / tau)
    similarity: np.ndarray  # (K,) cos(query, render)
    retrieval_rank: np.ndarray  # (K,) rank of each hypothesis in the retrieval order
    ambiguity: float | None  # A(v) of the best
    times: dict[str, float] = field(default_factory=dict)  # render, describe, rerank

    @property
    def best(self) -> Hypothesis:
        return self.hypotheses[0]


def render_camera(query_camera: Camera, width: int) -> Camera:
    """The query's camera (pinhole equivalent) at about ``width`` pixels wide."""
    cam = query_camera.pinhole_equivalent() if query_camera.has_distortion else query_camera
    if cam.width <= width:
        return cam
    return cam.scaled(width, max(8, int(round(cam.height * width / cam.width))))


def stored_similarity(qd: np.ndarray, descriptors: np.ndarray, index: np.ndarray, yaw_deg: np.ndarray) -> np.ndarray:
    """Similarity of the query descriptor ``qd`` with stored view descriptors (P, Y, dim) of
    places ``index`` at ``yaw_deg``: linear in yaw between the two stored yaws around it."""
    Y = descriptors.shape[1]
    t = np.asarray(yaw_deg, np.float64) % 360.0 * Y / 360.0
    k0 = np.floor(t).astype(int)
    w = t - k0
    k0 %= Y
    s = descriptors[np.asarray(index)[:, None], np.stack([k0, (k0 + 1) % Y], axis=1)] @ qd  # (K, 2)
    return (1 - w) * s[:, 0] + w * s[:, 1]


def rerank(query_image: np.ndarray, query_camera: Camera, hypotheses: Sequence[Hypothesis],
           render_fn: Callable[[Camera, Pose], np.ndarray], config: RerankConfig = RerankConfig(), *,
           pitch_deg: float = 0.0, roll_deg: float = 0.0, stored: np.ndarray | None = None) -> Reranked:
    """Re-rank retrieval hypotheses by the posterior (see the module notes).

    ``render_fn(camera, pose) -> rgb`` renders the map. Hypotheses are rendered with the
    query's camera (scaled to ``config.render_width``) at their position and yaw and the
    query's ``pitch_deg`` / ``roll_deg`` (0 when gravity is unknown: the descriptor is roll
    invariant, and pitch changes it only a little). ``stored``: (P, yaws, dim) descriptors of
    level views at every database place (:class:`~meshloc.indoor.database.PlaceViews`, whose
    camera the caller checked is this re-rank camera): read by :func:`stored_similarity`
    instead of rendering.
    """
    if not hypotheses:
        raise ValueError("rerank needs at least one hypothesis")
    import cv2

    if config.mode == "none":
        scores = np.array([h.score for h in hypotheses])
        prior = np.exp(log_softmax(scores / config.tau))
        return Reranked(list(hypotheses), prior, prior, np.zeros(len(hypotheses)), np.arange(len(hypotheses)), None,
                        {"rerender": 0.0, "rerank": 0.0})

    t0 = time.perf_counter()
    cam = render_camera(query_camera, config.render_width)
    q = query_image
    if (q.shape[1], q.shape[0]) != (cam.width, cam.height):
        q = cv2.resize(q, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    qd = circular_descriptor(q, cam, config.circular)
    t_render = t_desc = 0.0
    if stored is not None:
        sims = stored_similarity(qd, stored, np.array([h.index for h in hypotheses]),
                                 np.array([h.yaw_deg for h in hypotheses]))
    else:
        sims = np.zeros(len(hypotheses))
        for i, h in enumerate(hypotheses):
            t1 = time.perf_counter()
            rgb = render_fn(cam, h.pose(pitch_deg, roll_deg))
            t2 = time.perf_counter()
            sims[i] = float(qd @ circular_descriptor(rgb, cam, config.circular))
            t_render += t2 - t1
            t_desc += time.perf_counter() - t2
    scores = np.array([h.score for h in hypotheses])
    prior = np.exp(log_softmax(scores / config.tau))
    post = posterior(scores, sims, config.tau, config.tau_prime)
    order = np.argsort(-post, kind="stable")
    pos = np.stack([h.position for h in hypotheses])
    amb = ambiguity(pos, sims, int(order[0]), config.distinct_m)
    total = time.perf_counter() - t0
    return Reranked([hypotheses[i] for i in order], post[order], prior[order], sims[order], order.copy(), amb,
                    # "rerank" includes describing the renders (a key of its own would overwrite the
                    # retrieval's "describe" in the localizer's times)
                    {"rerender": t_render, "rerank_describe": t_desc, "rerank": total - t_render})

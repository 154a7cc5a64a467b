"""The layout path: a photo against a room that has only geometry (a floor plan's bare mesh).

What a real photo and a bare layout mesh share is the room's lines: floor-wall and
ceiling-wall boundaries, wall-wall corners, door and window frames. With gravity known the
photo is levelled into the upright equirectangular frame the database uses
(:func:`~meshloc.indoor.rings.upright_map`); there a vertical 3D line (a corner, a door jamb)
is a vertical line, and with the camera height known the floor-wall boundary's elevation
at every azimuth is the wall's distance, which the render at the right position shows at
the same place.

Query: line segments (OpenCV's LSD) longer than ``min_length_px``, drawn into the upright
frame in two orientation classes (vertical / other, by their tangent there), and their
distance transforms, truncated at ``cap_px``. Database: the label, normal and depth
boundaries of a label render of every grid panorama (:func:`~meshloc.indoor.rings.structure_image`),
the same two classes. A pose scores the symmetric truncated chamfer distance (mean
distance of database edges to query edges inside the query's view, and of query edges to
database edges), both for every yaw at once by FFT correlation along the columns. The best
grid candidates are then refined by a local search over (x, y, yaw) with fresh renders.

The gate: ok only when the best chamfer score is at most ``max_score`` and every candidate
at a *distinct* pose (further than ``distinct_m``, or turned by more than
``distinct_yaw_deg``) scores at least ``min_margin`` worse, relatively. A rectangular room
without a door is the same turned by 180 degrees: its two answers tie, and it gets no_fix.

Status: experimental, not wired into :class:`~meshloc.indoor.localize.IndoorLocalizer`.
``benchmarks/indoor_layout.py`` (12 queries in a generated 5 x 3.6 m room with two doors, two
furniture boxes and photometric noise, gravity and camera height known): the best pose is within
30 cm / 5 degrees for 2 of 12, and most misses score *better* than the truth, even when the query is
a render of the bare mesh itself (4 of 12 right, one wrong ok): the truncated chamfer prefers poses
that put fewer mesh edges in view (an undetected wall corner near the photo's border costs the
truth more than a wrong pose pays for showing less), so the score, not the search, is what fails.
Weighing the query term less did not help. In the symmetric room every query gets no_fix
(tests/test_indoor_gate.py): the best distinct rivals are refined like the answer (``rivals``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.indoor.rings import structure_image, upright_equirect


@dataclass(frozen=True)
class LayoutConfig:
    width: int = 256  # working upright equirectangular width (1.4 degrees per pixel)
    lat_deg: float = 60.0  # rows kept: +- this latitude
    min_length_px: float = 15.0  # LSD segments shorter than this (query pixels) are clutter
    cap_px: float = 6.0  # truncation of the distance transforms (working pixels)
    # weight of the query -> database term in the symmetric chamfer (the rest: database -> query); the
    # query's lines include clutter the bare mesh lacks (furniture), the mesh's edges are all room lines
    query_weight: float = 0.5
    vertical_tol_deg: float = 15.0  # an edge within this of vertical (upright frame) is "vertical"
    candidates: int = 4  # grid (position, yaw) candidates refined locally
    rivals: int = 3  # and the best ones distinct from the answer, for the margin
    local_step_m: float = 0.2  # hill climbing over (x, y): first step, halved down to min_step_m
    min_step_m: float = 0.05
    local_radius_m: float = 0.45  # the search stays this close to its grid point
    yaw_window_deg: float = 6.0
    max_score: float = 2.2  # gate: mean truncated chamfer distance (working pixels)
    min_margin: float = 0.12  # gate: relative score gap to the best distinct candidate
    distinct_m: float = 1.0
    distinct_yaw_deg: float = 20.0

    def __post_init__(self) -> None:
        if (self.width % 2 or self.width < 32 or self.cap_px <= 0 or self.candidates < 1 or self.rivals < 0
                or not 0 <= self.query_weight <= 1):
            raise ValueError("LayoutConfig: even width >= 32, cap_px > 0, candidates >= 1, 0 <= query_weight <= 1 "
                             f"needed; got {self}")

    @property
    def rows(self) -> slice:
        H = self.width // 2
        half = int(round(self.lat_deg / 180.0 * H))
        return slice(H // 2 - half, H // 2 + half)


# ---------------------------------------------------------------------------- edges
def orientation_classes(edges: np.ndarray, tol_deg: float) -> np.ndarray:
    """(2, H, W) bool: edge pixels whose tangent is within ``tol_deg`` of vertical, and the rest."""
    e = cv2.GaussianBlur(edges.astype(np.float32), (0, 0), 1.0)
    gx = cv2.Sobel(e, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(e, cv2.CV_32F, 0, 1, ksize=3)
    # the tangent is perpendicular to the gradient: vertical tangent <=> horizontal gradient
    vertical = np.abs(gy) <= np.tan(np.radians(tol_deg)) * np.abs(gx)
    on = edges > 0
    return np.stack([on & vertical, on & ~vertical])


def query_edges(image: np.ndarray, camera: Camera, pitch_deg: float, roll_deg: float,
                config: LayoutConfig) -> tuple[np.ndarray, np.ndarray]:
    """((2, H, W) bool edge classes, (H, W) bool seen) of a query in the upright frame.

    Every segment is sampled densely in the query image, its samples turned into upright
    rays and drawn as a one-pixel polyline in the working frame (a thin line in a 320 px
    photo is a fifth of a pixel wide there: warping the drawing would lose it)."""
    from meshloc.indoor.rings import relative_rotation

    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    lsd = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD)
    lines = lsd.detect(gray)[0]
    W, H = config.width, config.width // 2
    canvas = np.zeros((H, W), np.uint8)
    R_up_from_cam = relative_rotation(pitch_deg, roll_deg).T  # query camera -> upright camera
    for x0, y0, x1, y1 in (np.asarray(lines).reshape(-1, 4) if lines is not None else ()):
        length = float(np.hypot(x1 - x0, y1 - y0))
        if length < config.min_length_px:
            continue
        t = np.linspace(0.0, 1.0, max(2, int(length / 2)))
        uv = np.stack([x0 + t * (x1 - x0), y0 + t * (y1 - y0)], axis=1) + 0.5  # OpenCV -> COLMAP pixels
        rays = camera.unproject(uv) @ R_up_from_cam.T
        lon = np.arctan2(rays[:, 0], rays[:, 2])
        lat = np.arcsin(np.clip(-rays[:, 1] / np.linalg.norm(rays, axis=1), -1, 1))
        col = (lon / (2 * np.pi) + 0.5) * W - 0.5
        row = (0.5 - lat / np.pi) * H - 0.5
        # floor, not round: a render marks a boundary on the pixel above / left of it (structure_image)
        pts = np.floor(np.stack([col, row], axis=1)).astype(np.int32)
        for a, b in zip(pts[:-1], pts[1:]):
            if abs(int(a[0]) - int(b[0])) < W // 2:  # no stroke across the seam
                cv2.line(canvas, tuple(int(v) for v in a), tuple(int(v) for v in b), 255, 1)
    _, cov = upright_equirect(np.zeros((camera.height, camera.width, 3), np.uint8), camera, W, pitch_deg, roll_deg)
    seen = cov > 0.99
    # the border of the seen region is no line of the room
    seen = cv2.erode(seen.astype(np.uint8), np.ones((5, 5), np.uint8), borderValue=0).astype(bool)
    edges = (canvas > 0) & seen
    return orientation_classes(edges, config.vertical_tol_deg) & seen[None], seen


def render_edges(render, normals: np.ndarray, config: LayoutConfig) -> np.ndarray:
    """(2, H, W) bool edge classes of a label render (labels, normals, depth jumps)."""
    fid = render.face_id
    nrm = np.where((fid >= 0)[..., None], normals[np.maximum(fid, 0)], 0.0)
    st = structure_image(render.label, render.depth, nrm, render.mask)
    return orientation_classes(st, config.vertical_tol_deg)


def truncated_dt(edges: np.ndarray, cap: float) -> np.ndarray:
    """Distance (pixels) to the nearest edge pixel, at most ``cap``; columns wrap around."""
    H, W = edges.shape
    pad = int(np.ceil(cap)) + 1
    e = np.concatenate([edges[:, -pad:], edges, edges[:, :pad]], axis=1)
    dt = cv2.distanceTransform((~e).astype(np.uint8), cv2.DIST_L2, 3)[:, pad:pad + W]
    return np.minimum(dt, cap).astype(np.float32)


# ---------------------------------------------------------------------------- scores
def _xcorr(q: np.ndarray, FG: np.ndarray, W: int) -> np.ndarray:
    """sum over rows and classes of sum_w q(w) g(w + s), for every panorama and shift: (P, W)."""
    FQ = np.conj(np.fft.rfft(q, axis=-1))  # (2, H, F)
    return np.fft.irfft(np.einsum("chf,pchf->pf", FQ, FG), n=W, axis=-1)


@dataclass(eq=False)
class LayoutIndex:
    """Edge classes and truncated distance transforms of the database renders, FFT'd along columns."""

    edges: np.ndarray  # (P, 2, H, W) bool, rows cut to the config's latitudes
    config: LayoutConfig

    def __post_init__(self) -> None:
        c = self.config
        self._FE = np.fft.rfft(self.edges.astype(np.float32), axis=-1).astype(np.complex64)
        dts = np.stack([[truncated_dt(e, c.cap_px) for e in pe] for pe in self.edges])
        self._FD = np.fft.rfft(dts, axis=-1).astype(np.complex64)

    def scores(self, q_edges: np.ndarray, seen: np.ndarray) -> np.ndarray:
        """(P, W) symmetric truncated chamfer score of the query at every panorama and yaw shift."""
        c = self.config
        W = self.edges.shape[-1]
        qe = q_edges[:, c.rows].astype(np.float32)
        m = np.broadcast_to(seen[c.rows].astype(np.float32), qe.shape)
        qdt = np.stack([truncated_dt(e, c.cap_px) for e in q_edges])[:, c.rows] * m
        d_db = _xcorr(qdt, self._FE, W)  # database edges -> query distance, inside the view
        n_db = _xcorr(np.ascontiguousarray(m), self._FE, W)
        d_q = _xcorr(qe, self._FD, W)  # query edges -> database distance
        n_q = max(float(qe.sum()), 1.0)
        a = np.where(n_db > 3, d_db / np.maximum(n_db, 1e-6), c.cap_px)
        w = c.query_weight
        return ((1.0 - w) * a + w * d_q / n_q).astype(np.float32)


def pose_score(q_edges: np.ndarray, seen: np.ndarray, db_edges: np.ndarray, config: LayoutConfig,
               shift: int, window: int) -> tuple[float, int]:
    """(best score, its shift) of one render's edges for shifts within ``window`` of ``shift``."""
    idx = LayoutIndex(db_edges[None], config)
    sc = idx.scores(q_edges, seen)[0]
    W = len(sc)
    cand = (shift + np.arange(-window, window + 1)) % W
    k = cand[int(np.argmin(sc[cand]))]
    return float(sc[k]), int(k)


# ---------------------------------------------------------------------------- localize
@dataclass(eq=False)
class LayoutResult:
    """``pose`` is None exactly when ``reason`` says why (no_fix)."""

    pose: Pose | None
    reason: str | None
    score: float  # the best candidate's chamfer score (working pixels)
    margin: float | None  # relative gap to the best distinct candidate (None: none found)
    best: Pose | None = None  # the best candidate, gated or not
    times: dict[str, float] = field(default_factory=dict)


def _distinct(a: tuple[np.ndarray, float], b: tuple[np.ndarray, float], config: LayoutConfig) -> bool:
    dyaw = abs((a[1] - b[1] + 180) % 360 - 180)
    return float(np.linalg.norm(a[0][:2] - b[0][:2])) > config.distinct_m or dyaw > config.distinct_yaw_deg


class LayoutLocalizer:
    """Localizes perspective photos against label renders of a layout mesh (see the module notes)."""

    def __init__(self, positions: np.ndarray, edges: np.ndarray, renderer, normals: np.ndarray,
                 config: LayoutConfig = LayoutConfig()) -> None:
        self.positions = np.asarray(positions, np.float64)
        self.config = config
        self.index = LayoutIndex(np.asarray(edges)[:, :, config.rows], config)
        self.renderer = renderer
        self.normals = normals
        self.camera = Camera.equirectangular(config.width, config.width // 2)

    @classmethod
    def build(cls, scene, positions: np.ndarray, renderer, config: LayoutConfig = LayoutConfig()) -> "LayoutLocalizer":
        """Render the label panoramas at ``positions`` (P, 3) and keep their edges."""
        cam = Camera.equirectangular(config.width, config.width // 2)
        normals = scene.normals
        edges = np.stack([render_edges(renderer.render(cam, Pose.from_yaw_pitch(p, 0.0)), normals, config)
                          for p in np.asarray(positions, np.float64)])
        return cls(positions, edges, renderer, normals, config)

    def _edges_at(self, center: np.ndarray) -> np.ndarray:
        r = self.renderer.render(self.camera, Pose.from_yaw_pitch(center, 0.0))
        return render_edges(r, self.normals, self.config)[:, self.config.rows]

    def _climb(self, q_edges: np.ndarray, seen: np.ndarray, s0: float, p: int, shift: int, win: int,
               height: float | None) -> tuple[float, np.ndarray, float]:
        """(score, centre, yaw in degrees) after hill climbing over (x, y) from grid panorama ``p``."""
        c = self.config
        best_c = self.positions[p].copy()
        if height is not None and best_c[2] != height:  # its grid score was at the grid's height
            best_c[2] = height
            s0, shift = pose_score(q_edges, seen, self._edges_at(best_c), c, shift, win)
        best_s, best_k = s0, shift
        step = c.local_step_m
        while step >= c.min_step_m - 1e-9:
            moved = True
            while moved:
                moved = False
                for dx, dy in ((step, 0), (-step, 0), (0, step), (0, -step)):
                    ctr = best_c + np.array([dx, dy, 0.0])
                    if np.linalg.norm(ctr[:2] - self.positions[p][:2]) > c.local_radius_m + 1e-9:
                        continue
                    s, k = pose_score(q_edges, seen, self._edges_at(ctr), c, best_k, win)
                    if s < best_s - 1e-6:
                        best_s, best_c, best_k, moved = s, ctr, k, True
            step /= 2
        return best_s, best_c, best_k * 360.0 / c.width

    def localize(self, image: np.ndarray, camera: Camera, pitch_deg: float = 0.0, roll_deg: float = 0.0,
                 allowed: np.ndarray | None = None, height: float | None = None) -> LayoutResult:
        """``allowed``: (P,) bool, the grid panoramas to consider (e.g. the rooms without texture).

        ``height``: the camera's known height (the frame of ``positions``): the local search renders
        there (the grid's renders stay at theirs), since the floor-wall line's elevation is the wall
        distance only at the right height."""
        c = self.config
        t0 = time.perf_counter()
        qe, seen = query_edges(image, camera, pitch_deg, roll_deg, c)
        qe_rows = qe  # scores() cuts the rows itself
        sc = self.index.scores(qe_rows, seen)
        if allowed is not None:
            sc = np.where(np.asarray(allowed, bool)[:, None], sc, np.inf)
        W = sc.shape[1]
        deg = 360.0 / W
        # per panorama its two best yaws (a symmetric room has two), then the best overall
        order = np.argsort(sc, axis=1)
        cands: list[tuple[float, int, int]] = []
        for p in range(len(sc)):
            if not np.isfinite(sc[p, order[p, 0]]):
                continue
            s1 = int(order[p, 0])
            cands.append((float(sc[p, s1]), p, s1))
            far = [int(s) for s in order[p, 1:] if min(abs(int(s) - s1), W - abs(int(s) - s1)) * deg > c.distinct_yaw_deg]
            if far:
                cands.append((float(sc[p, far[0]]), p, far[0]))
        cands.sort()
        t1 = time.perf_counter()
        # local refinement of the best few: hill climbing over (x, y) with halving steps, yaw near its peak
        win = max(1, int(round(c.yaw_window_deg / deg)))
        refined = sorted((self._climb(qe_rows, seen, s0, p, shift, win, height) for s0, p, shift in cands[:c.candidates]),
                         key=lambda r: r[0])
        if refined:  # the best grid candidates distinct from the answer are refined too, as the gate's rivals:
            # a grid score is worse than its refined one by the grid's offset alone, a margin that is not there
            rivals = [(s0, p, sh) for s0, p, sh in cands[c.candidates:]
                      if _distinct((self.positions[p], sh * deg), (refined[0][1], refined[0][2]), c)][:c.rivals]
            refined = sorted(refined + [self._climb(qe_rows, seen, *r, win, height) for r in rivals], key=lambda r: r[0])
        times = {"layout_retrieve": t1 - t0, "layout_refine": time.perf_counter() - t1}
        if not refined:
            return LayoutResult(None, "layout: no candidate", float("inf"), None, None, times)
        s_best, ctr, yaw = refined[0]
        pose = Pose.from_yaw_pitch(ctr, yaw, pitch_deg, roll_deg)
        # the distinct alternatives: refined ones and the grid candidates not refined
        alts = [r[0] for r in refined[1:] if _distinct((r[1], r[2]), (ctr, yaw), c)]
        alts += [s for s, p, sh in cands[c.candidates:] if _distinct((self.positions[p], sh * deg), (ctr, yaw), c)]
        margin = (min(alts) - s_best) / max(s_best, 1e-6) if alts else None
        if s_best > c.max_score:
            return LayoutResult(None, f"layout: lines explained too poorly (chamfer {s_best:.2f} > {c.max_score:g} px)",
                                s_best, margin, pose, times)
        if margin is not None and margin < c.min_margin:
            return LayoutResult(None, f"layout: ambiguous (a distinct pose scores within {100 * margin:.0f} %)",
                                s_best, margin, pose, times)
        return LayoutResult(pose, None, s_best, margin, pose, times)

"""Match visualisation: query | render side by side, PnP inliers as green lines, the other
matches as small red dots, and a title line (PNG).

The render is resized to the query's height so that both halves share one pixel scale
vertically; keypoints are mapped with the same factors.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from meshloc.util.files import atomic_path

if TYPE_CHECKING:
    from meshloc.localization.localizer import Localization

GREEN = (40, 220, 60)
RED = (230, 40, 40)
TITLE_H = 28  # title bar height for images up to ~800 px high; it grows with larger ones


def match_image(query: np.ndarray, render: np.ndarray | None, kpts_query: np.ndarray | None = None,
                kpts_render: np.ndarray | None = None, inliers: np.ndarray | None = None, title: str = "",
                max_lines: int = 300, seed: int = 0) -> np.ndarray:
    """(H + title, W_q + W_r', 3) uint8 RGB. Keypoints are COLMAP pixel coordinates of each image.

    At most ``max_lines`` inlier lines are drawn (a fixed random subset) so the image stays
    readable; ``render=None`` shows the query alone (e.g. no candidate was found).
    """
    import cv2

    q = _rgb(query)
    h, wq = q.shape[:2]
    if render is None:
        canvas = q.copy()
        sx = sy = 1.0
    else:
        r = _rgb(render)
        sy = h / r.shape[0]
        wr = max(1, int(round(r.shape[1] * sy)))
        sx = wr / r.shape[1]
        canvas = np.concatenate([q, cv2.resize(r, (wr, h), interpolation=cv2.INTER_AREA)], axis=1)
    canvas = np.ascontiguousarray(canvas)
    lw = max(1, int(round(h / 480)))
    if render is not None and kpts_query is not None and kpts_render is not None and len(kpts_query):
        kq = np.asarray(kpts_query, np.float64) - 0.5  # COLMAP -> OpenCV pixel centres
        kr = (np.asarray(kpts_render, np.float64)) * [sx, sy] - 0.5 + [wq, 0]
        inl = np.zeros(len(kq), bool) if inliers is None else np.asarray(inliers, bool)
        for i in np.flatnonzero(~inl):
            for p in (kq[i], kr[i]):
                cv2.circle(canvas, _pt(p), lw + 1, RED, -1, cv2.LINE_AA)
        idx = np.flatnonzero(inl)
        if len(idx) > max_lines:
            idx = np.sort(np.random.default_rng(seed).choice(idx, max_lines, replace=False))
        for i in idx:
            cv2.line(canvas, _pt(kq[i]), _pt(kr[i]), GREEN, lw, cv2.LINE_AA)
            cv2.circle(canvas, _pt(kq[i]), lw + 1, GREEN, -1, cv2.LINE_AA)
            cv2.circle(canvas, _pt(kr[i]), lw + 1, GREEN, -1, cv2.LINE_AA)
    th = max(TITLE_H, int(round(h * 0.035)))
    bar = np.full((th, canvas.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, title[:200], (6, th - int(th * 0.32)), cv2.FONT_HERSHEY_SIMPLEX, th / 56, (0, 0, 0),
                max(1, th // 28), cv2.LINE_AA)
    return np.concatenate([bar, canvas], axis=0)


def localization_image(loc: "Localization", max_lines: int = 300) -> np.ndarray:
    """The match image of a localized query: its best refinement round, or the query alone."""
    res = loc.result
    status = "ok" if res.status == "ok" else f"no_fix ({res.reason})"
    title = f"{res.name}: {status}; {res.n_inliers} inliers / {res.n_matches} matches"
    ref = loc.refinement
    if ref is None or ref.best is None:
        return match_image(loc.image, None, title=title)
    b = ref.best
    if b.render is not None:
        other = b.render.rgb
    elif b.view_id is not None and loc.view_image is not None:  # a round on the view's stored features
        other = loc.view_image(b.view_id)
    else:
        return match_image(loc.image, None, title=title)
    return match_image(loc.image, other, b.matches.kpts0, b.matches.kpts1, b.inliers, title=title,
                       max_lines=max_lines)


def save_png(path: str | Path, rgb: np.ndarray) -> None:
    """Write an RGB image as PNG atomically."""
    import cv2

    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"PNG encoding failed for {path}")
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())


def save_localization_image(path: str | Path, loc: "Localization") -> None:
    save_png(path, localization_image(loc))


VIZ_DIR = "viz"


def viz_file_name(query_name: str) -> str:
    """``a/b.jpg`` -> ``a__b.png`` (query names may hold folders)."""
    return query_name.replace("/", "__").rsplit(".", 1)[0] + ".png"


class MatchImageWriter:
    """An ``on_query`` callback for :func:`~meshloc.localization.run.localize_queries` that writes
    ``results_dir/viz/<query>.png`` (picklable, so Dask workers can run it)."""

    def __init__(self, results_dir: str | Path) -> None:
        self.folder = Path(results_dir) / VIZ_DIR

    def __call__(self, name: str, loc: "Localization") -> None:
        save_localization_image(self.folder / viz_file_name(name), loc)


def _rgb(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    return np.repeat(img[..., None], 3, axis=2) if img.ndim == 2 else img[..., :3]


def _pt(p: np.ndarray) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))

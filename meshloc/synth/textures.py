"""Procedural textures for the synthetic city: facades, roofs, ground materials, objects.

Every size is physical (metres) and turned into pixels by a resolution ``ppm`` (pixels per
metre), so a facade drawn at two resolutions has the same layout. Every element (window,
shop sign, poster, graffiti tag, paving slab, brick) draws its own random variation from the
``numpy.random.Generator`` it is given, so no two facades and no two windows are copies:
local features need non-repeating detail to be matched unambiguously.

Images are float32 RGB in [0, 255] while being composed, ``uint8`` when returned; row 0 is
the top of the image (the top of a facade).

Why this module is long: it is a catalogue of small, independent drawing functions (one per
facade element or material) that share the same few primitives; each reads on its own.
"""

from __future__ import annotations

import string
from dataclasses import dataclass

import cv2
import numpy as np

Color = tuple[float, float, float]

# Facade materials and plausible base colours (RGB) for each.
PLASTER_COLORS: tuple[Color, ...] = (
    (226, 214, 190), (214, 190, 160), (196, 206, 214), (232, 226, 208), (205, 168, 140),
    (180, 196, 170), (236, 204, 150), (208, 208, 200), (190, 150, 130), (240, 232, 220),
)
BRICK_COLORS: tuple[Color, ...] = ((150, 72, 52), (170, 96, 70), (120, 62, 48), (182, 120, 88), (140, 110, 96))
CONCRETE_COLORS: tuple[Color, ...] = ((168, 168, 162), (150, 152, 156), (186, 180, 170), (130, 134, 140))
GLASS_COLORS: tuple[Color, ...] = ((70, 96, 118), (52, 70, 84), (88, 110, 120), (60, 80, 70), (96, 100, 110))
SIGN_COLORS: tuple[Color, ...] = (
    (200, 30, 40), (20, 90, 170), (240, 200, 30), (20, 130, 70), (250, 250, 245), (30, 30, 30),
    (230, 110, 20), (120, 40, 140), (0, 150, 160),
)
MATERIALS = ("plaster", "brick", "concrete", "glass")


# ---------------------------------------------------------------------------- noise
def value_noise(rng: np.random.Generator, h: int, w: int, cell_px: float) -> np.ndarray:
    """(h, w) float32 smooth noise in [0, 1] with features of about ``cell_px`` pixels."""
    if cell_px <= 1.5:
        return rng.random((h, w), dtype=np.float32)
    ch, cw = int(np.ceil(h / cell_px)) + 2, int(np.ceil(w / cell_px)) + 2
    coarse = rng.random((ch, cw), dtype=np.float32)
    big = cv2.resize(coarse, (int(round(cw * cell_px)), int(round(ch * cell_px))), interpolation=cv2.INTER_CUBIC)
    oy, ox = int(cell_px // 2), int(cell_px // 2)  # skip the clamped border row of the upscale
    return np.clip(big[oy:oy + h, ox:ox + w], 0, 1)


def fbm(rng: np.random.Generator, h: int, w: int, ppm: float, scales_m=(4.0, 1.0, 0.25), gain: float = 0.5) -> np.ndarray:
    """Multi-octave noise (h, w) float32, mean ~0.5, with octave sizes in metres."""
    acc = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for s in scales_m:
        acc += amp * value_noise(rng, h, w, s * ppm)
        total += amp
        amp *= gain
    return acc / total


def tint(h: int, w: int, color, noise: np.ndarray, strength: float = 0.35) -> np.ndarray:
    """Colour modulated by noise: ``color * (1 - strength/2 + strength * noise)``."""
    c = np.asarray(color, np.float32)
    return (1 - strength / 2 + strength * noise)[..., None] * c[None, None, :]


def jitter_color(rng: np.random.Generator, color, amount: float = 18.0) -> np.ndarray:
    return np.clip(np.asarray(color, np.float32) + rng.normal(0, amount, 3), 0, 255)


# ---------------------------------------------------------------------------- canvas
class Canvas:
    """A float32 RGB image addressed in metres: x right from the left edge, z up from the bottom."""

    def __init__(self, img: np.ndarray, ppm: float) -> None:
        self.img = img
        self.ppm = float(ppm)
        self.h, self.w = img.shape[:2]

    def px(self, x0: float, z0: float, x1: float, z1: float) -> tuple[int, int, int, int]:
        """Pixel slice bounds (r0, r1, c0, c1) of the metre box, clipped to the image."""
        c0, c1 = int(round(x0 * self.ppm)), int(round(x1 * self.ppm))
        r0, r1 = int(round(self.h - z1 * self.ppm)), int(round(self.h - z0 * self.ppm))
        return max(r0, 0), min(r1, self.h), max(c0, 0), min(c1, self.w)

    def rect(self, x0, z0, x1, z1, color) -> np.ndarray | None:
        """Fill a box; returns the view into the image (None when empty)."""
        r0, r1, c0, c1 = self.px(x0, z0, x1, z1)
        if r1 <= r0 or c1 <= c0:
            return None
        view = self.img[r0:r1, c0:c1]
        view[:] = np.asarray(color, np.float32)
        return view

    def view(self, x0, z0, x1, z1) -> np.ndarray | None:
        r0, r1, c0, c1 = self.px(x0, z0, x1, z1)
        if r1 <= r0 or c1 <= c0:
            return None
        return self.img[r0:r1, c0:c1]

    def frame(self, x0, z0, x1, z1, t, color) -> None:
        """The outline of a box, ``t`` metres thick."""
        self.rect(x0, z0, x1, z0 + t, color)
        self.rect(x0, z1 - t, x1, z1, color)
        self.rect(x0, z0, x0 + t, z1, color)
        self.rect(x1 - t, z0, x1, z1, color)

    def text(self, rng: np.random.Generator, x0, z0, height_m, color, n_chars: int, font=None,
             thickness_m: float | None = None) -> None:
        """Random letters (a Hershey font) with their baseline at (x0, z0)."""
        font = cv2.FONT_HERSHEY_SIMPLEX if font is None else font
        letters = string.ascii_uppercase + string.digits
        txt = "".join(rng.choice(list(letters), n_chars))
        scale = max(height_m * self.ppm / 22.0, 0.1)  # Hershey capitals are ~22 px at scale 1
        th = max(1, int(round((thickness_m or height_m * 0.14) * self.ppm)))
        (tw, tht), base = cv2.getTextSize(txt, font, scale, th)
        cx, cy = int(round(x0 * self.ppm)), int(round(self.h - z0 * self.ppm))
        pad = th + 2
        r0, r1 = max(cy - tht - pad, 0), min(cy + base + pad, self.h)
        c0, c1 = max(cx - pad, 0), min(cx + tw + pad, self.w)
        if r1 <= r0 or c1 <= c0:
            return
        # OpenCV draws text on 8-bit images only: draw a coverage mask, then blend the colour
        mask = np.zeros((r1 - r0, c1 - c0), np.uint8)
        cv2.putText(mask, txt, (cx - c0, cy - r0), font, scale, 255, th, cv2.LINE_AA)
        a = (mask.astype(np.float32) / 255.0)[..., None]
        view = self.img[r0:r1, c0:c1]
        view[:] = view * (1 - a) + np.asarray(color, np.float32) * a

    def text_width_m(self, height_m: float, n_chars: int) -> float:
        return n_chars * height_m * 0.85


# ---------------------------------------------------------------------------- facades
@dataclass(frozen=True)
class FacadeStyle:
    """What the facades of one building share; every window and sign still varies."""

    material: str
    base: Color
    accent: Color  # frames, cornices, sills
    glass: Color
    floor_h: float
    ground_h: float
    win_w: float
    win_h: float
    win_spacing: float
    mullions: bool
    shutters: bool
    shutter_color: Color
    cornices: bool
    balconies: bool


def random_style(rng: np.random.Generator, height: float) -> FacadeStyle:
    """A building style; tall buildings lean to concrete and glass."""
    p = np.array([0.45, 0.25, 0.2, 0.1]) if height < 18 else np.array([0.25, 0.15, 0.35, 0.25])
    material = MATERIALS[int(rng.choice(4, p=p))]
    palette = {"plaster": PLASTER_COLORS, "brick": BRICK_COLORS, "concrete": CONCRETE_COLORS,
               "glass": GLASS_COLORS}[material]
    base = tuple(jitter_color(rng, palette[int(rng.integers(len(palette)))], 12).tolist())
    accent = tuple(jitter_color(rng, [(245, 242, 235), (60, 60, 62), (140, 120, 100), (200, 200, 195)][
        int(rng.integers(4))], 10).tolist())
    glass = tuple(jitter_color(rng, GLASS_COLORS[int(rng.integers(len(GLASS_COLORS)))], 10).tolist())
    floor_h = float(rng.uniform(2.9, 3.5))
    win_w = float(rng.uniform(0.9, 1.8)) if material != "glass" else float(rng.uniform(1.4, 2.2))
    return FacadeStyle(
        material=material, base=base, accent=accent, glass=glass, floor_h=floor_h,
        ground_h=float(rng.uniform(3.6, 4.6)), win_w=win_w,
        win_h=float(rng.uniform(1.3, min(2.1, floor_h - 0.8))),
        win_spacing=float(win_w + rng.uniform(0.9, 2.2)) if material != "glass" else float(win_w + rng.uniform(0.2, 0.6)),
        mullions=bool(rng.random() < 0.6), shutters=bool(material == "plaster" and rng.random() < 0.3),
        shutter_color=tuple(jitter_color(rng, [(60, 100, 60), (120, 60, 40), (60, 80, 120), (200, 200, 190)][
            int(rng.integers(4))], 12).tolist()),
        cornices=bool(rng.random() < 0.55), balconies=bool(material in ("plaster", "concrete") and rng.random() < 0.35),
    )


def upper_floors(style: FacadeStyle, height_m: float) -> int:
    return max(0, int((height_m - style.ground_h - 0.5) // style.floor_h))


def window_grid(style: FacadeStyle, width_m: float, height_m: float) -> tuple[list[float], list[float]]:
    """Left edges (m) of the upper-floor window columns and bottom edges (m) of their rows.

    Shared with the geometry (balconies sit under these windows).
    """
    n_cols = int((width_m - 0.8) // style.win_spacing)
    x_first = (width_m - n_cols * style.win_spacing) / 2 + (style.win_spacing - style.win_w) / 2
    xs = [x_first + k * style.win_spacing for k in range(n_cols)]
    zs = []
    for f in range(upper_floors(style, height_m)):
        z0 = style.ground_h + f * style.floor_h + (style.floor_h - style.win_h) * 0.55
        if z0 + style.win_h > height_m - 0.45:
            break
        zs.append(z0)
    return xs, zs


def _wall_base(rng: np.random.Generator, style: FacadeStyle, h: int, w: int, ppm: float) -> np.ndarray:
    n = fbm(rng, h, w, ppm, (6.0, 1.5, 0.3))
    img = tint(h, w, style.base, n, 0.28)
    img += rng.normal(0, 4.0, (h, w, 1)).astype(np.float32)  # grain
    if style.material == "brick":
        bh, bw = 0.15, 0.45  # large-format bricks: courses stay resolvable at 20 px/m
        rows = np.arange(h)[:, None] / ppm / bh
        cols = np.arange(w)[None, :] / ppm / bw + 0.5 * (np.floor(rows) % 2)
        ri, ci = np.floor(rows).astype(np.int64), np.floor(cols).astype(np.int64)
        table = rng.normal(1.0, 0.09, (ri.max() + 1, ci.max() + 2)).astype(np.float32)
        img *= table[ri, ci][..., None]
        mortar = ((rows % 1) < 0.12) | ((cols % 1) < 0.05)
        img[mortar] = img[mortar] * 0.35 + 0.65 * np.float32(205)
    elif style.material == "concrete":
        pw, ph = float(rng.uniform(1.2, 3.0)), float(rng.uniform(0.9, 1.6))
        rows = np.arange(h)[:, None] / ppm / ph
        cols = np.arange(w)[None, :] / ppm / pw
        ri, ci = np.floor(rows).astype(np.int64), np.floor(cols).astype(np.int64)
        table = rng.normal(1.0, 0.05, (ri.max() + 1, ci.max() + 1)).astype(np.float32)
        img *= table[ri, ci][..., None]
        jt = max(0.03, 0.6 / ppm)  # joint width in metres, at least ~half a texel
        joints = ((rows % 1) < jt / ph) | ((cols % 1) < jt / pw)
        img[joints] *= 0.72
    return img


def _window(c: Canvas, rng: np.random.Generator, style: FacadeStyle, x0, z0, x1, z1) -> None:
    """One window: frame, glass with a sky reflection, and one of several interiors."""
    ft = 0.07
    frame_col = jitter_color(rng, style.accent, 6)
    c.rect(x0 - 0.05, z0 - 0.12, x1 + 0.05, z0, np.asarray(style.accent) * 0.9)  # sill
    glass = c.view(x0 + ft, z0 + ft, x1 - ft, z1 - ft)
    if glass is None:
        return
    gh, gw = glass.shape[:2]
    g = jitter_color(rng, style.glass, 14)
    ramp = np.linspace(1.35, 0.7, gh, dtype=np.float32)[:, None, None]
    glass[:] = g[None, None, :] * ramp
    # a diagonal reflection streak: each pane catches the sky differently
    yy, xx = np.mgrid[0:gh, 0:gw].astype(np.float32)
    a, off, wid = rng.uniform(-1.5, 1.5), rng.uniform(0, gw + gh), rng.uniform(0.08, 0.3) * (gw + gh)
    streak = np.exp(-(((xx + a * yy) - off) / max(wid, 1.0)) ** 2)
    glass += (streak * rng.uniform(20, 70))[..., None]
    state = rng.random()
    if state < 0.28:  # curtains, from one side or both, with folds
        fabric = jitter_color(rng, [(235, 230, 215), (200, 180, 150), (180, 60, 50), (120, 140, 170)][
            int(rng.integers(4))], 15)
        frac = rng.uniform(0.25, 0.6)
        folds = (0.85 + 0.15 * np.sin(xx / max(2.0, 0.08 * c.ppm) * np.pi))[..., None]
        cols = xx[0] < frac * gw if rng.random() < 0.5 else xx[0] > (1 - frac) * gw
        if rng.random() < 0.3:
            cols = (xx[0] < frac * gw * 0.5) | (xx[0] > (1 - frac * 0.5) * gw)
        glass[:, cols] = (fabric[None, None, :] * folds)[:, cols]
    elif state < 0.42:  # blinds, part way down
        depth = int(gh * rng.uniform(0.2, 1.0))
        stripes = (0.8 + 0.2 * ((yy[:depth] // max(1.0, 0.05 * c.ppm)) % 2))[..., None]
        glass[:depth] = jitter_color(rng, (215, 210, 200), 12)[None, None, :] * stripes
    elif state < 0.5:  # lit room
        glass[:] = jitter_color(rng, (250, 215, 140), 15)[None, None, :] * (0.8 + 0.2 * ramp)
    elif state < 0.56:  # open, dark room
        glass[:] = rng.uniform(15, 40)
    elif state < 0.6:  # plants on the sill
        for _ in range(int(rng.integers(2, 5))):
            cx, cy = int(rng.integers(0, gw)), gh - int(rng.integers(0, max(1, gh // 4)))
            r = max(1, int(rng.uniform(0.06, 0.15) * c.ppm))
            cv2.circle(glass, (cx, cy), r, tuple(float(v) for v in jitter_color(rng, (60, 120, 50), 20)), -1)
    c.frame(x0, z0, x1, z1, ft, frame_col)
    if style.mullions:
        xm = (x0 + x1) / 2
        c.rect(xm - 0.03, z0, xm + 0.03, z1, frame_col)
        if rng.random() < 0.5:
            zt = z1 - 0.3 * (z1 - z0)
            c.rect(x0, zt - 0.03, x1, zt + 0.03, frame_col)
    if style.shutters and rng.random() < 0.8:
        sw = (x1 - x0) / 2
        col = jitter_color(rng, style.shutter_color, 6)
        for sx0 in (x0 - sw - 0.02, x1 + 0.02):
            v = c.rect(sx0, z0, sx0 + sw, z1, col)
            if v is not None:
                slat = max(1, int(0.05 * c.ppm))
                v[(np.arange(v.shape[0]) // slat) % 2 == 0] *= 0.85


def _door(c: Canvas, rng: np.random.Generator, x0: float, w: float) -> None:
    h = rng.uniform(2.1, 2.6)
    col = jitter_color(rng, [(90, 60, 40), (40, 50, 70), (120, 30, 30), (50, 50, 50), (150, 120, 80)][
        int(rng.integers(5))], 12)
    c.rect(x0 - 0.12, 0.0, x0 + w + 0.12, h + 0.15, np.asarray(c.img[-1, 0]) * 0.75)  # door surround
    v = c.rect(x0, 0.0, x0 + w, h, col)
    if v is not None:
        v *= (0.85 + 0.3 * value_noise(rng, v.shape[0], v.shape[1], 0.3 * c.ppm))[..., None]
    if rng.random() < 0.6:  # glazed upper panel
        c.rect(x0 + 0.15 * w, h * 0.6, x0 + 0.85 * w, h * 0.92, jitter_color(rng, (60, 80, 95), 10))
    c.rect(x0 + 0.8 * w, 1.0, x0 + 0.8 * w + 0.06, 1.12, (210, 190, 120))  # handle
    if rng.random() < 0.7:  # house number plate
        c.rect(x0 + w + 0.2, 1.8, x0 + w + 0.45, 2.0, (240, 240, 240))
        c.text(rng, x0 + w + 0.22, 1.83, 0.14, (20, 20, 90), 2, thickness_m=0.025)


def _sign(c: Canvas, rng: np.random.Generator, x0: float, x1: float, z0: float, z1: float) -> None:
    bg = jitter_color(rng, SIGN_COLORS[int(rng.integers(len(SIGN_COLORS)))], 10)
    c.rect(x0, z0, x1, z1, bg)
    fg = (255.0 - bg) if bg.mean() > 128 or rng.random() < 0.5 else np.full(3, 250.0)
    fg = np.where(np.abs(fg - bg) < 60, 255 - bg, fg)
    th = (z1 - z0) * rng.uniform(0.5, 0.7)
    n = max(2, int((x1 - x0 - 0.3) / (th * 0.85)))
    n = int(rng.integers(max(2, n // 2), n + 1))
    font = [cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_TRIPLEX][int(rng.integers(3))]
    c.text(rng, x0 + 0.15, z0 + (z1 - z0 - th) / 2, th, fg, n, font)


def _shopfront(c: Canvas, rng: np.random.Generator, style: FacadeStyle, x0: float, x1: float) -> None:
    """A shop: sign band, display windows with goods, and a glazed door."""
    gh = style.ground_h
    frame_col = jitter_color(rng, [(40, 40, 40), (200, 200, 200), (90, 60, 40), (30, 60, 50)][int(rng.integers(4))], 8)
    _sign(c, rng, x0, x1, gh - 1.0, gh - 0.35)
    c.rect(x0, 0.0, x1, gh - 1.05, frame_col)
    win = c.view(x0 + 0.12, 0.45, x1 - 0.12, gh - 1.15)
    if win is None:
        return
    wh, ww = win.shape[:2]
    win[:] = jitter_color(rng, (55, 62, 70), 10)[None, None, :] * np.linspace(1.3, 0.8, wh, dtype=np.float32)[:, None, None]
    for _ in range(int(rng.integers(6, 16))):  # goods on display
        gw, gh2 = int(rng.uniform(0.1, 0.6) * c.ppm) + 1, int(rng.uniform(0.1, 0.8) * c.ppm) + 1
        cx, cy = int(rng.integers(0, max(1, ww - gw))), int(rng.integers(wh // 3, max(wh // 3 + 1, wh - gh2)))
        col = jitter_color(rng, SIGN_COLORS[int(rng.integers(len(SIGN_COLORS)))], 30)
        win[cy:cy + gh2, cx:cx + gw] = col
    if rng.random() < 0.6:  # a poster in the window
        pw = rng.uniform(0.4, 0.7)
        px0 = x0 + rng.uniform(0.3, max(0.31, x1 - x0 - pw - 0.3))
        c.rect(px0, 1.0, px0 + pw, 1.0 + pw * 1.4, (245, 245, 240))
        c.text(rng, px0 + 0.05, 1.0 + pw * 0.9, pw * 0.22, SIGN_COLORS[int(rng.integers(len(SIGN_COLORS)))], 3)
    # the door, glazed, inside the shopfront
    dw = rng.uniform(0.9, 1.2)
    dx = x0 + rng.uniform(0.2, max(0.21, x1 - x0 - dw - 0.2))
    c.rect(dx, 0.0, dx + dw, 2.3, frame_col)
    c.rect(dx + 0.08, 0.08, dx + dw - 0.08, 2.22, jitter_color(rng, (45, 55, 62), 8))
    c.rect(dx + 0.1, 1.0, dx + dw - 0.1, 1.05, (190, 190, 190))


def _graffiti(c: Canvas, rng: np.random.Generator, width_m: float) -> None:
    for _ in range(int(rng.integers(1, 3))):
        x = rng.uniform(0.2, max(0.3, width_m - 2.0))
        col = tuple(float(v) for v in jitter_color(rng, SIGN_COLORS[int(rng.integers(len(SIGN_COLORS)))], 30))
        pts = []
        for k in range(int(rng.integers(5, 12))):
            pts.append((x + k * rng.uniform(0.1, 0.3), rng.uniform(0.3, 2.2)))
        px = np.array([[p[0] * c.ppm, c.h - p[1] * c.ppm] for p in pts], np.int32)
        th = max(1, int(rng.uniform(0.04, 0.12) * c.ppm))
        cv2.polylines(c.img, [px], False, col, th, cv2.LINE_AA)
        if rng.random() < 0.7:
            c.text(rng, x, rng.uniform(0.5, 1.5), rng.uniform(0.3, 0.6), col, int(rng.integers(2, 6)),
                   cv2.FONT_HERSHEY_SCRIPT_SIMPLEX)


def _poster(c: Canvas, rng: np.random.Generator, width_m: float) -> None:
    pw, ph = rng.uniform(0.5, 1.0), rng.uniform(0.7, 1.4)
    x = rng.uniform(0.2, max(0.3, width_m - pw - 0.2))
    z = rng.uniform(0.6, 1.2)
    bg = jitter_color(rng, SIGN_COLORS[int(rng.integers(len(SIGN_COLORS)))], 20)
    v = c.rect(x, z, x + pw, z + ph, bg)
    if v is None:
        return
    c.rect(x + 0.05, z + ph * 0.35, x + pw - 0.05, z + ph * 0.8, jitter_color(rng, (128, 128, 128), 60))
    c.text(rng, x + 0.05, z + 0.08, ph * 0.15, 255 - bg, 4)


def _dirt(c: Canvas, rng: np.random.Generator) -> None:
    """Darker band near the ground and a few vertical rain streaks."""
    h, w = c.h, c.w
    zc = (h - np.arange(h, dtype=np.float32)) / c.ppm
    band = 1.0 - rng.uniform(0.08, 0.25) * np.exp(-zc / rng.uniform(0.4, 1.0))
    c.img *= band[:, None, None]
    for _ in range(int(rng.integers(0, max(1, w // int(3 * c.ppm + 1)) + 1))):
        x = int(rng.integers(0, w))
        sw = max(1, int(rng.uniform(0.05, 0.3) * c.ppm))
        top = int(rng.integers(0, h))
        ln = int(rng.uniform(1.0, 4.0) * c.ppm)
        fade = np.linspace(rng.uniform(0.8, 0.92), 1.0, min(ln, h - top), dtype=np.float32)
        c.img[top:top + len(fade), x:x + sw] *= fade[:, None, None]


def facade_texture(rng: np.random.Generator, style: FacadeStyle, width_m: float, height_m: float,
                   ppm: float, kind: str = "front") -> np.ndarray:
    """(H, W, 3) uint8 facade of a wall ``width_m`` x ``height_m``.

    ``kind``: ``front`` (street side: shops or doors on the ground floor), ``back`` (courtyard
    side: windows, the odd door) or ``side`` (a party wall: mostly blank, posters, graffiti).
    """
    h, w = max(8, int(round(height_m * ppm))), max(8, int(round(width_m * ppm)))
    c = Canvas(_wall_base(rng, style, h, w, ppm), ppm)
    gh, fh = style.ground_h, style.floor_h
    n_upper = upper_floors(style, height_m)
    blank_side = kind == "side" and rng.random() < 0.4

    if style.cornices:
        for k in range(n_upper + 1):
            z = gh + k * fh
            if z < height_m - 0.3:
                c.rect(0, z - 0.12, width_m, z + 0.06, style.accent)
                c.rect(0, z - 0.2, width_m, z - 0.12, np.asarray(style.base) * 0.6)  # its shadow line
    c.rect(0, height_m - 0.35, width_m, height_m, np.asarray(style.accent) * 0.92)  # parapet coping

    # upper floors: a grid of windows, columns centred on the wall
    xs, zs = window_grid(style, width_m, height_m)
    n_cols = len(xs)
    if not blank_side and n_cols >= 1:
        skip_col = rng.random(n_cols) < (0.08 if kind != "side" else 0.5)
        for z0 in zs:
            for k, x0 in enumerate(xs):
                if skip_col[k] or rng.random() < 0.03:
                    continue
                _window(c, rng, style, x0, z0, x0 + style.win_w, z0 + style.win_h)

    # ground floor
    if kind == "front":
        x = rng.uniform(0.3, 1.5)
        while x < width_m - 2.0:
            r = rng.random()
            if r < 0.45 and x + 3.0 < width_m - 0.3:
                sw = min(rng.uniform(3.0, 7.0), width_m - 0.3 - x)
                _shopfront(c, rng, style, x, x + sw)
                x += sw + rng.uniform(0.4, 1.5)
            elif r < 0.7:
                dw = rng.uniform(1.0, 1.6)
                _door(c, rng, x, dw)
                x += dw + rng.uniform(0.8, 2.0)
            else:
                ww = style.win_w
                _window(c, rng, style, x, 0.9, x + ww, min(gh - 0.5, 0.9 + style.win_h + 0.3))
                x += ww + rng.uniform(0.8, 2.0)
    elif kind == "back" and width_m > 3:
        if rng.random() < 0.5:
            _door(c, rng, rng.uniform(0.5, width_m - 1.8), rng.uniform(0.9, 1.2))
        for k in range(n_cols):
            if rng.random() < 0.6:
                x0 = (width_m - n_cols * style.win_spacing) / 2 + k * style.win_spacing + 0.3
                _window(c, rng, style, x0, 1.0, x0 + style.win_w, min(gh - 0.4, 1.0 + style.win_h))
    if kind != "back" and rng.random() < 0.6:
        _graffiti(c, rng, width_m)
    for _ in range(int(rng.integers(0, 3 if kind == "side" else 2))):
        _poster(c, rng, width_m)
    _dirt(c, rng)
    return np.clip(c.img, 0, 255).astype(np.uint8)


def roof_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Gravel or tar roof with a few darker patches and a vent."""
    base = [(110, 108, 104), (80, 80, 84), (150, 140, 128), (120, 70, 60)][int(rng.integers(4))]
    img = tint(size, size, base, fbm(rng, size, size, size / 12.0, (4.0, 1.0, 0.2)), 0.5)
    img += rng.normal(0, 8, (size, size, 1)).astype(np.float32)
    for _ in range(int(rng.integers(1, 4))):
        x, y, r = (int(v) for v in rng.integers(0, size, 3))
        cv2.rectangle(img, (x, y), (x + r // 4 + 2, y + r // 4 + 2), (60.0, 60.0, 60.0), -1)
    return np.clip(img, 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------- ground materials
GRASS, PAVING, SIDEWALK, GRAVEL, ASPHALT, KERB = range(6)


def _slabs(rows: np.ndarray, cols: np.ndarray, ppm: float, slab_m: float, rng: np.random.Generator,
           running_bond: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(per-pixel slab tint ~1, joint mask) at pixel (rows, cols) for square slabs of slab_m."""
    r = rows / ppm / slab_m
    c = cols / ppm / slab_m
    if running_bond:
        c = c + 0.5 * (np.floor(r) % 2)
    ri, ci = np.floor(r).astype(np.int64), np.floor(c).astype(np.int64)
    table = rng.normal(1.0, 0.07, (int(ri.max(initial=0)) + 1, int(ci.max(initial=0)) + 2)).astype(np.float32)
    jt = max(0.5, 0.03 * ppm) / ppm / slab_m
    return table[ri, ci], ((r % 1) < jt) | ((c % 1) < jt)


def ground_materials(rng: np.random.Generator, material: np.ndarray, ppm: float) -> np.ndarray:
    """(H, W, 3) float32 ground colour from a (H, W) material map (GRASS, PAVING, ...).

    Two noise fields (metre-scale patches, decimetre-scale grain) are shared by all
    materials and each pixel is coloured once, by its own material's rule.
    """
    H, W = material.shape
    lo = fbm(rng, H, W, ppm, (12.0, 3.0))
    hi = fbm(rng, H, W, ppm, (0.6, 0.15))
    img = np.empty((H, W, 3), np.float32)
    for m in range(6):
        rows, cols = np.nonzero(material == m)
        if len(rows) == 0:
            continue
        a, b = lo[rows, cols], hi[rows, cols]
        grain = rng.normal(0, 1, len(rows)).astype(np.float32)
        if m == GRASS:
            base = np.where((a > 0.62)[:, None], np.float32([140, 132, 86]), np.float32([86, 124, 58]))
            col = base * (0.55 + 0.5 * a + 0.45 * b)[:, None] + 10 * grain[:, None]
        elif m in (PAVING, SIDEWALK):
            slab = float(rng.uniform(0.4, 0.6)) if m == PAVING else float(rng.uniform(1.0, 1.5))
            color = [(170, 140, 120), (150, 150, 150), (190, 170, 140)][int(rng.integers(3))] if m == PAVING \
                else (178, 174, 166)
            t, joint = _slabs(rows, cols, ppm, slab, rng, running_bond=m == PAVING)
            col = np.float32(color) * (t * (0.85 + 0.2 * a + 0.1 * b))[:, None] + 5 * grain[:, None]
            col[joint] *= 0.7
        elif m == GRAVEL:
            col = np.float32([178, 160, 128]) * (0.7 + 0.3 * a + 0.3 * b)[:, None] + 14 * grain[:, None]
        elif m == ASPHALT:
            col = np.float32([80, 80, 82]) * (0.72 + 0.35 * a + 0.2 * b)[:, None] + 9 * grain[:, None]
        else:  # kerb stones, 1 m long
            t, joint = _slabs(rows, cols, ppm, 1.0, rng)
            col = np.float32([198, 196, 190]) * t[:, None] + 4 * grain[:, None]
        img[rows, cols] = col
    return img


def grass(rng: np.random.Generator, h: int, w: int, ppm: float) -> np.ndarray:
    """A field of grass (float32 RGB), for areas outside the detailed ground."""
    return ground_materials(rng, np.full((h, w), GRASS, np.uint8), ppm)


# ---------------------------------------------------------------------------- objects
def foliage_texture(rng: np.random.Generator, size: int = 128) -> np.ndarray:
    base = jitter_color(rng, (70, 110, 50), 14)
    img = tint(size, size, base, fbm(rng, size, size, size / 4.0, (1.0, 0.3, 0.08)), 0.8)
    img += rng.normal(0, 14, (size, size, 1)).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def bark_texture(rng: np.random.Generator, size: int = 64) -> np.ndarray:
    img = tint(size, size, (96, 74, 56), value_noise(rng, size, size, 3.0), 0.6)
    img *= (0.8 + 0.2 * np.sin(np.arange(size)[None, :] * 0.9))[..., None]
    return np.clip(img, 0, 255).astype(np.uint8)


def paint_texture(rng: np.random.Generator, color, size: tuple[int, int] = (32, 64), noise: float = 0.15,
                  stripes: int = 0) -> np.ndarray:
    """A painted surface (car body, clothes, poles); ``stripes`` horizontal dark bands."""
    h, w = size
    img = tint(h, w, jitter_color(rng, color, 12), value_noise(rng, h, w, 4.0), noise)
    for k in range(stripes):
        y = int((k + 0.5) * h / max(stripes, 1))
        img[max(0, y - 1):y + 1] *= 0.4
    return np.clip(img, 0, 255).astype(np.uint8)


def car_glass_texture(rng: np.random.Generator, size: tuple[int, int] = (32, 64)) -> np.ndarray:
    h, w = size
    g = jitter_color(rng, (40, 48, 58), 8)
    img = g[None, None, :] * np.linspace(1.5, 0.7, h, dtype=np.float32)[:, None, None] * np.ones((1, w, 1), np.float32)
    img[:, :: max(1, w // 4)] *= 0.5  # pillars between the windows
    return np.clip(img, 0, 255).astype(np.uint8)

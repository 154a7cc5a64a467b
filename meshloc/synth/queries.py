"""Query images of the synthetic city: pedestrian poses, rendering with sun and sky, a camera
pipeline (exposure, white balance, blur, noise, JPEG), and GNSS-like priors.

Poses. Categories: ``street`` (on a sidewalk, the carriageway or the footway), ``off_street``
(set-backs, gaps between buildings, the park: up to 14 m from a centreline), and two *hard*
ones far from where a map samples its views: ``courtyard`` (block interiors, >= 12 m from any
street) and ``outside`` (18-32 m beyond the outermost sidewalks, looking towards the city).
A pose is kept only when the camera stands in free space (not inside a building, car, tree
or pole) and a low-resolution render of the query scene sees enough building pixels
(``min_building_fraction``; half of it for ``outside``) and is no close-up of one wall (at
most 25 % of the pixels within 2.5 m, median depth at least 5 m).

Appearance (the real-vs-rendered gap the map does not have): Lambert sun shading with cast
shadows traced by Embree, a sky gradient with clouds, then exposure, white balance,
saturation, vignetting, gamma, Gaussian or motion blur, signal-dependent noise and JPEG.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
from shapely.geometry import Point

from meshloc.geometry.camera import Camera
from meshloc.datasets import Prior
from meshloc.errors import MeshlocError
from meshloc.geometry.geo import GeoFrame
from meshloc.geometry.pose import Pose
from meshloc.synth.city import BUILDING_LABELS, City
from meshloc.synth.params import PriorModel
from meshloc.synth.textures import value_noise

# Image sizes at image_width 640 (scaled for other widths); portrait once in a while.
SIZES = ((640, 480), (640, 480), (640, 360), (512, 384), (480, 360), (480, 640))
CHECK_WIDTH = 128  # width of the render that accepts or rejects a pose
HARD = ("courtyard", "outside")
MAX_TRIES = 400


@dataclass(frozen=True)
class Appearance:
    sun_azimuth_deg: float  # grid azimuth, clockwise from north
    sun_elevation_deg: float
    exposure: float
    gamma: float
    white_balance: tuple[float, float, float]
    saturation: float
    vignette: float
    blur_sigma_px: float
    motion_px: float  # 0: no motion blur
    motion_deg: float
    noise_sigma: float  # in 8-bit levels, at mid grey
    jpeg_quality: int
    clouds: float


@dataclass(frozen=True)
class QueryPlan:
    name: str
    category: str
    camera: Camera
    pose: Pose
    appearance: Appearance
    building_fraction: float

    @property
    def hard(self) -> bool:
        return self.category in HARD


# ---------------------------------------------------------------------------- appearance
def sample_appearance(rng: np.random.Generator, sun_az: float, sun_el: float) -> Appearance:
    """One photo's conditions around the dataset's sun (queries are taken over a few hours)."""
    motion = float(rng.uniform(2.0, 6.0)) if rng.random() < 0.2 else 0.0
    return Appearance(
        sun_azimuth_deg=round(float((sun_az + rng.normal(0, 20)) % 360), 3),
        sun_elevation_deg=round(float(np.clip(sun_el + rng.normal(0, 6), 15, 65)), 3),
        exposure=round(float(np.exp(rng.normal(0, 0.22))), 4),
        gamma=round(float(rng.uniform(0.85, 1.2)), 4),
        white_balance=tuple(round(float(v), 4) for v in 1 + rng.normal(0, 0.05, 3)),
        saturation=round(float(rng.uniform(0.8, 1.25)), 4),
        vignette=round(float(rng.uniform(0.0, 0.35)), 4),
        blur_sigma_px=round(float(rng.uniform(0.3, 1.2)), 4),
        motion_px=round(motion, 3),
        motion_deg=round(float(rng.uniform(0, 180)), 3),
        noise_sigma=round(float(rng.uniform(1.5, 5.0)), 4),
        jpeg_quality=int(rng.integers(65, 93)),
        clouds=round(float(rng.uniform(0.0, 0.7)), 4),
    )


def _sun_dir(az_deg: float, el_deg: float) -> np.ndarray:
    a, e = np.radians(az_deg), np.radians(el_deg)
    return np.array([np.sin(a) * np.cos(e), np.cos(a) * np.cos(e), np.sin(e)])


class QueryRenderer:
    """Renders query images from the query scene (renderer and shadow caster built once)."""

    def __init__(self, city: City) -> None:
        import renderers
        from renderers.raycast import RayCaster

        self.scene = city.query_scene
        self.renderer = renderers.create("embree", self.scene)
        self.caster = RayCaster(self.scene)
        self.normals = self.scene.normals
        self.labels = self.scene.face_labels

    def check(self, camera: Camera, pose: Pose) -> tuple[float, float, float]:
        """(share of building pixels, share of pixels nearer than 2.5 m, median hit depth) at low resolution."""
        res = self.renderer.render(camera.scaled(CHECK_WIDTH), pose)
        building = np.isin(res.label, BUILDING_LABELS).mean()
        near = (res.mask & (res.depth < 2.5)).mean()
        median = float(np.median(res.depth[res.mask])) if res.mask.any() else 0.0
        return float(building), float(near), median

    def render(self, plan: QueryPlan, rng: np.random.Generator) -> np.ndarray:
        """(H, W, 3) uint8 RGB image before JPEG compression."""
        cam, pose, ap = plan.camera, plan.pose, plan.appearance
        res = self.renderer.render(cam, pose)
        H, W = cam.height, cam.width
        albedo = res.rgb.astype(np.float32) / 255.0
        dirs = cam.rays() @ pose.R  # world directions of the pixel rays (z-depth scaled)
        sun = _sun_dir(ap.sun_azimuth_deg, ap.sun_elevation_deg)
        m = res.mask
        light = np.zeros((H, W, 3), np.float32)
        if m.any():
            fid = res.face_id[m]
            n = self.normals[fid]
            d = dirs[m]
            n = np.where((np.einsum("ij,ij->i", n, d) > 0)[:, None], -n, n)  # face the camera
            pts = pose.center + d * res.depth[m][:, None].astype(np.float64)
            lam = np.clip(n @ sun, 0, None)
            lit = lam > 0
            vis = np.zeros(len(fid))
            if lit.any():
                t, _ = self.caster.cast(pts[lit] + n[lit] * 0.03, np.broadcast_to(sun, (int(lit.sum()), 3)))
                vis[lit] = np.isinf(t)
            ambient = np.float32([0.50, 0.53, 0.60]) * (0.85 + 0.15 * np.clip(n[:, 2], 0, 1))[:, None]
            direct = np.float32([0.80, 0.76, 0.66]) * (lam * vis)[:, None]
            light[m] = ambient + direct
        img = albedo * light
        # sky: horizon-to-zenith gradient, clouds, a glow around the sun
        sky = ~m
        if sky.any():
            du = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
            el = np.clip(du[..., 2], 0, 1)
            t = (el / 0.6).clip(0, 1)[..., None] ** 0.7
            grad = np.float32([0.86, 0.90, 0.95]) * (1 - t) + np.float32([0.36, 0.56, 0.84]) * t
            cl = value_noise(rng, H, W, W / 6.0) * 0.6 + value_noise(rng, H, W, W / 20.0) * 0.4
            cover = np.clip((cl - (1 - ap.clouds)) * 3, 0, 1)[..., None] * (0.3 + 0.7 * t)
            grad = grad * (1 - cover) + np.float32([0.95, 0.95, 0.96]) * cover
            glow = np.exp(-np.arccos(np.clip(du @ sun, -1, 1)) ** 2 / 0.02)[..., None]
            img[sky] = (grad + glow * 0.4)[sky]
        return camera_pipeline(img, ap, rng)


def camera_pipeline(img: np.ndarray, ap: Appearance, rng: np.random.Generator) -> np.ndarray:
    """Linear scene colour (float, ~[0, 1]) -> uint8 photo: exposure, colour, lens, noise."""
    H, W = img.shape[:2]
    x = img * np.float32(ap.exposure) * np.asarray(ap.white_balance, np.float32)[None, None, :]
    grey = x.mean(axis=2, keepdims=True)
    x = grey + np.float32(ap.saturation) * (x - grey)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    r2 = ((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / ((W / 2) ** 2 + (H / 2) ** 2)
    x *= (1 - ap.vignette * r2)[..., None]
    x = np.clip(x, 0, 1) ** np.float32(1 / ap.gamma)
    x = cv2.GaussianBlur(x, (0, 0), ap.blur_sigma_px)
    if ap.motion_px > 0:
        k = int(np.ceil(ap.motion_px)) * 2 + 1
        ker = np.zeros((k, k), np.float32)
        c = k // 2
        a = np.radians(ap.motion_deg)
        dx, dy = np.cos(a) * ap.motion_px / 2, np.sin(a) * ap.motion_px / 2
        cv2.line(ker, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)), int(round(c + dy))), 1.0, 1)
        x = cv2.filter2D(x, -1, ker / ker.sum())
    sigma = ap.noise_sigma / 255.0 * np.sqrt(np.clip(x, 0.02, 1) / 0.5)  # shot noise grows with signal
    x = x + sigma * rng.standard_normal(x.shape).astype(np.float32)
    return np.clip(np.rint(x * 255), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------- poses
def _sample_camera(rng: np.random.Generator, image_width: int, hfov: tuple[float, float]) -> Camera:
    w, h = SIZES[int(rng.integers(len(SIZES)))]
    s = image_width / 640
    w, h = max(32, int(round(w * s / 2)) * 2), max(32, int(round(h * s / 2)) * 2)
    fov = float(rng.uniform(*hfov))
    f = round(w / 2 / np.tan(np.radians(fov) / 2), 3)
    cx = round(w / 2 + float(rng.normal(0, 0.004 * w)), 3)
    cy = round(h / 2 + float(rng.normal(0, 0.004 * h)), 3)
    return Camera.pinhole(w, h, f, f, cx, cy)


def _sample_position(city: City, category: str, rng: np.random.Generator) -> tuple[np.ndarray, float | None] | None:
    """(xy, yaw or None for a random yaw), or None when this draw failed."""
    L = city.layout
    net = L.network
    if category == "street":
        lengths = np.array([ln.length for ln in net.lines])
        k = int(rng.choice(len(lengths), p=lengths / lengths.sum()))
        st, ln = net.streets[k], net.lines[k]
        s = float(rng.uniform(0, ln.length))
        pt = np.asarray(ln.interpolate(s).coords[0])
        ahead = np.asarray(ln.interpolate(min(s + 0.5, ln.length)).coords[0])
        behind = np.asarray(ln.interpolate(max(s - 0.5, 0)).coords[0])
        u = (ahead - behind) / max(np.linalg.norm(ahead - behind), 1e-9)
        nrm = np.array([-u[1], u[0]])
        if st.highway == "footway":
            off = float(rng.uniform(-1.2, 1.2))
        elif rng.random() < 0.75 and st.sidewalk_m > 0.8:
            off = (1 if rng.random() < 0.5 else -1) * (st.width_m / 2 + float(rng.uniform(0.3, st.sidewalk_m - 0.3)))
        else:
            off = float(rng.uniform(-st.width_m / 2 + 0.6, st.width_m / 2 - 0.6))
        return pt + nrm * off, None
    if category in ("off_street", "courtyard"):
        (x0, y0), (x1, y1) = L.city_bounds
        xy = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        d = float(net.distance_to_centreline(xy)[0])
        if category == "off_street":
            if not (0.5 < net.street_area.distance(Point(*xy)) and d <= 14.0):
                return None
        elif d < 12.0:
            return None
        return xy, None
    # outside: beyond one side of the city, looking back at it
    (x0, y0), (x1, y1) = L.city_bounds
    side = int(rng.integers(4))
    dist = float(rng.uniform(18.0, 32.0))
    t = float(rng.uniform(0.15, 0.85))
    xy = [np.array([x0 + t * (x1 - x0), y0 - dist]), np.array([x1 + dist, y0 + t * (y1 - y0)]),
          np.array([x0 + t * (x1 - x0), y1 + dist]), np.array([x0 - dist, y0 + t * (y1 - y0)])][side]
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    to_c = centre - xy
    yaw = float(np.degrees(np.arctan2(to_c[0], to_c[1])) + rng.uniform(-25, 25))
    return xy, yaw


def plan_queries(city: City, qr: QueryRenderer, rng: np.random.Generator) -> list[QueryPlan]:
    """The K query poses, cameras and appearances (names q000.jpg, ... in random category order)."""
    p = city.params
    K = p.n_queries
    n_hard = int(round(K * p.hard_fraction))
    n_off = int(round((K - n_hard) * 0.25))
    cats = ["street"] * (K - n_hard - n_off) + ["off_street"] * n_off + [HARD[i % 2] for i in range(n_hard)]
    cats = [cats[i] for i in rng.permutation(K)]
    sun_az, sun_el = float(rng.uniform(0, 360)), float(rng.uniform(28, 50))
    obstacles = city.layout.obstacles
    plans = []
    for i, cat in enumerate(cats):
        plan = None
        want = cat
        for attempt in range(MAX_TRIES):
            if want == "courtyard" and attempt == MAX_TRIES // 2:
                want = "outside"  # no courtyard deep enough in this city
            got = _sample_position(city, want, rng)
            if got is None:
                continue
            xy, yaw = got
            if obstacles.contains(Point(*xy)):
                continue
            if yaw is None:
                yaw = float(rng.uniform(0, 360))
            cam = _sample_camera(rng, p.image_width, p.hfov_deg)
            centre = np.round([xy[0], xy[1], rng.uniform(1.4, 1.9)], 4)
            pitch = float(np.clip(rng.normal(3.0, 4.0), -10, 10))
            roll = float(np.clip(rng.normal(0, 1.5), -5, 5))
            pose = Pose.from_yaw_pitch(centre, round(yaw % 360, 3), round(pitch, 3), round(roll, 3))
            building, near, median = qr.check(cam, pose)
            need = p.min_building_fraction * (0.5 if want == "outside" else 1.0)
            # enough building, and not a close-up of one wall or obstacle (nothing to match)
            if building < need or near > 0.25 or median < 5.0:
                continue
            plan = QueryPlan(f"q{i:03d}.jpg", want, cam, pose, sample_appearance(rng, sun_az, sun_el),
                             round(building, 4))
            break
        if plan is None:
            raise MeshlocError(f"no acceptable {cat} pose for query {i} after {MAX_TRIES} tries "
                               f"(min_building_fraction {p.min_building_fraction} too high for this city?)")
        plans.append(plan)
    return plans


# ---------------------------------------------------------------------------- priors
@dataclass(frozen=True)
class PriorErrors:
    """Samples of the prior error model (truth) and what the receiver reports."""

    dxy: np.ndarray  # (N, 2) horizontal error, metres
    dz: np.ndarray  # (N,) vertical error, metres
    tail: np.ndarray  # (N,) bool: drawn from the heavy tail
    h_acc: np.ndarray  # (N,) claimed one-sigma horizontal accuracy
    v_acc: np.ndarray
    has_heading: np.ndarray  # (N,) bool
    heading_err: np.ndarray  # (N,) degrees (0 where no heading)

    @property
    def horizontal(self) -> np.ndarray:
        return np.hypot(self.dxy[:, 0], self.dxy[:, 1])


def sample_prior_errors(model: PriorModel, rng: np.random.Generator, n: int) -> PriorErrors:
    tail = rng.random(n) < model.tail_prob
    core = rng.normal(0, model.sigma_h_m, (n, 2))
    ang = rng.uniform(0, 2 * np.pi, n)
    rad = np.minimum(model.tail_min_m + rng.exponential(model.tail_scale_m, n), model.tail_max_m)
    heavy = np.column_stack([np.cos(ang), np.sin(ang)]) * rad[:, None]
    dxy = np.where(tail[:, None], heavy, core)
    dz = rng.normal(0, model.sigma_v_m, n)
    claim = model.claimed_h_m * np.exp(rng.normal(0, 0.25, n)) * np.where(tail, np.exp(rng.normal(0.3, 0.3, n)), 1.0)
    has_heading = rng.random(n) < model.heading_prob
    heading_err = np.where(has_heading, rng.normal(0, model.heading_sigma_deg, n), 0.0)
    return PriorErrors(dxy, dz, tail, claim, claim * model.claimed_v_ratio, has_heading, heading_err)


def make_priors(plans: list[QueryPlan], errors: PriorErrors, frame: GeoFrame, heading_claimed_deg: float) -> dict[str, Prior]:
    """priors.csv rows: the true camera centre plus the sampled errors, in WGS84 (rounded)."""
    out = {}
    for k, pl in enumerate(plans):
        c = pl.pose.center
        noisy = c + np.array([errors.dxy[k, 0], errors.dxy[k, 1], errors.dz[k]])
        lat, lon, alt = frame.local_to_wgs84(noisy)
        heading = acc = None
        if errors.has_heading[k]:
            yaw = pl.pose.yaw_pitch_roll[0]
            heading = round(float((frame.yaw_to_heading(yaw, c) + errors.heading_err[k]) % 360), 2)
            acc = float(heading_claimed_deg)
        out[pl.name] = Prior(pl.name, lat=round(float(lat), 9), lon=round(float(lon), 9), alt=round(float(alt), 3),
                             h_acc_m=round(float(errors.h_acc[k]), 2), v_acc_m=round(float(errors.v_acc[k]), 2),
                             heading_deg=heading, heading_acc_deg=acc).with_frame(frame)
    return out


def appearance_dict(ap: Appearance) -> dict:
    d = asdict(ap)
    d["white_balance"] = list(ap.white_balance)
    return d

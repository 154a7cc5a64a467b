"""A generated street driven twice: the database forward, the queries backward.

The scene is a straight street along +y (x in [-width/2, width/2]) between two rows of
textured boxes (:mod:`meshloc.synth.primitives`) of random length, depth, height and gaps, on a
textured ground. Two versions share the geometry:

- the *map* scene: textures downsampled, blurred and colour-shifted (what a photogrammetric
  mesh keeps of a facade; :func:`meshloc.synth.city.degrade_texture`), rendered unlit;
- the *query* scene: full-resolution textures, rendered with headlight shading and passed
  through the synthetic camera pipeline of :mod:`meshloc.synth.queries` (exposure, white
  balance, gamma, blur, noise).

Database panoramas are taken every ``spacing_m`` on the lane at x = +lane_offset_m heading
north (yaw 0); queries on the other lane (x = -lane_offset_m) heading south (yaw 180 +/-
a few degrees), at random positions along the street. Frame numbers index the database
sequence; a query's frame is that of the nearest database panorama.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.synth.primitives import noise_texture, textured_box, textured_quad
from meshloc.geometry.pose import Pose
from meshloc.geometry.scene import MeshPart, MeshScene


@dataclass(frozen=True)
class StreetParams:
    length_m: float = 60.0
    width_m: float = 10.0
    spacing_m: float = 3.0  # database panoramas along the street
    lane_offset_m: float = 1.0  # database on x = +offset, queries on x = -offset
    camera_height_m: float = 2.0
    n_queries: int = 12
    query_jitter_m: float = 1.2  # along-street offset from the nearest database panorama
    yaw_jitter_deg: float = 5.0
    seed: int = 0


@dataclass(eq=False)
class Street:
    params: StreetParams
    map_scene: MeshScene
    query_scene: MeshScene
    db_poses: list[Pose]  # world -> panorama camera
    query_poses: list[Pose]
    query_frames: np.ndarray  # frame (database index) nearest to each query

    @property
    def db_frames(self) -> np.ndarray:
        return np.arange(len(self.db_poses))


def _degrade(parts: list[MeshPart], rng: np.random.Generator) -> list[MeshPart]:
    from meshloc.synth.city import degrade_texture

    out = []
    for p in parts:
        tex = None if p.texture is None else degrade_texture(p.texture, 0.5, 0.8, rng)
        out.append(MeshPart(p.name, p.vertices, p.faces, uv=p.uv, texture=tex, colors=p.colors,
                            face_colors=p.face_colors, face_labels=p.face_labels))
    return out


def _patches(tex: np.ndarray, rng: np.random.Generator, n: int = 40) -> np.ndarray:
    """Small darker/lighter patches (cracks, stains) so the road has corners to detect."""
    out = tex.astype(np.int16)
    h, w = tex.shape[:2]
    for _ in range(n):
        y, x = rng.integers(0, h - 12), rng.integers(0, w - 12)
        out[y:y + rng.integers(3, 12), x:x + rng.integers(3, 12)] += int(rng.integers(-60, 60))
    return np.clip(out, 0, 255).astype(np.uint8)


def _row(side: float, p: StreetParams, rng: np.random.Generator, tex_rng: np.random.Generator) -> list[MeshPart]:
    parts, y = [], -8.0
    half = p.width_m / 2
    k = 0
    while y < p.length_m + 8.0:
        length = float(rng.uniform(5.0, 11.0))
        depth = float(rng.uniform(6.0, 10.0))
        height = float(rng.uniform(5.0, 14.0))
        setback = float(rng.uniform(0.0, 1.5))
        x0, x1 = (half + setback, half + setback + depth) if side > 0 else (-half - setback - depth, -half - setback)
        parts += textured_box(f"{'east' if side > 0 else 'west'}{k}", (x0, y, 0.0), (x1, y + length, height),
                              tex_rng, texture_px=192, label=2)
        y += length + float(rng.uniform(0.5, 3.0))
        k += 1
    return parts


def build_street(p: StreetParams = StreetParams()) -> Street:
    rng = np.random.default_rng([p.seed, 1])
    tex_rng = np.random.default_rng([p.seed, 2])
    x = p.width_m / 2 + 14.0
    y0, y1 = -12.0, p.length_m + 12.0
    # asphalt-like noise with small patches, not tiled (a repeated texture would match anywhere)
    ground = textured_quad("ground", np.array([(-x, y0, 0), (x, y0, 0), (x, y1, 0), (-x, y1, 0)], float),
                           noise_texture(tex_rng, (1024, 512), octaves=6, base_color=(110, 110, 105), blocks=0),
                           label=0)
    ground.texture = _patches(ground.texture, tex_rng, n=600)
    parts = [ground] + _row(+1, p, rng, tex_rng) + _row(-1, p, rng, tex_rng)
    query_scene = MeshScene(parts)
    map_scene = MeshScene(_degrade(parts, np.random.default_rng([p.seed, 3])))

    h = p.camera_height_m
    ys = np.arange(0.0, p.length_m + 1e-9, p.spacing_m)
    db = [Pose.from_yaw_pitch([p.lane_offset_m, float(y), h], 0.0) for y in ys]
    # queries: near a random database frame (not the two ends), opposite heading, other lane
    qrng = np.random.default_rng([p.seed, 4])
    frames = np.sort(qrng.choice(np.arange(1, len(ys) - 1), size=min(p.n_queries, len(ys) - 2), replace=False))
    queries = []
    for f in frames:
        y = ys[f] + qrng.uniform(-p.query_jitter_m, p.query_jitter_m)
        yaw = 180.0 + qrng.uniform(-p.yaw_jitter_deg, p.yaw_jitter_deg)
        queries.append(Pose.from_yaw_pitch([-p.lane_offset_m, float(y), h], yaw))
    return Street(p, map_scene, query_scene, db, queries, frames.astype(np.int64))


def appearance_change(rgb: np.ndarray, seed: int) -> np.ndarray:
    """A rendered image as a camera would take it: exposure, white balance, gamma, blur, noise."""
    from meshloc.synth.queries import camera_pipeline, sample_appearance

    rng = np.random.default_rng(seed)
    ap = sample_appearance(rng, 135.0, 40.0)
    lin = rgb.astype(np.float32) / 255.0
    ap = type(ap)(**{**ap.__dict__, "vignette": 0.0, "motion_px": 0.0})  # no lens effects across a panorama
    return camera_pipeline(lin, ap, rng)


def render_query(renderer, camera: Camera, pose: Pose, seed: int) -> np.ndarray:
    """The query image: a lit render of the query scene through :func:`appearance_change`."""
    return appearance_change(renderer.render(camera, pose).rgb, seed)

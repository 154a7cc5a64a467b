"""Street furniture of the synthetic city: trees, poles (lights, signs, bins, bollards), cars and
pedestrians, each kind one textured part over a small atlas (:mod:`meshloc.synth.city` adds them)."""

from __future__ import annotations

import cv2
import numpy as np

from meshloc.synth import textures as tx
from meshloc.synth.layout import CityLayout
from meshloc.synth.meshes import PartBuilder, grid_atlas

def tree_parts(layout: CityLayout, rng: np.random.Generator) -> tuple[PartBuilder, np.ndarray]:
    imgs = [tx.foliage_texture(rng, 128) for _ in range(5)] + [cv2.resize(tx.bark_texture(rng, 64), (128, 128))]
    atlas, rects = grid_atlas(imgs, 3)
    pb = PartBuilder(3)
    for t in layout.trees:
        pb.cylinder(t.xy, 0.0, t.trunk_h + 0.3 * t.crown_h, t.trunk_r, 6, rects[5])
        leaf = rects[int(rng.integers(5))]
        if t.conifer:
            pb.cone(t.xy, t.trunk_h * 0.7, t.trunk_h + t.crown_h * 1.4, t.crown_r * 0.75, 8, leaf)
        else:
            pb.ellipsoid((t.xy[0], t.xy[1], t.trunk_h + t.crown_h / 2), (t.crown_r, t.crown_r, t.crown_h / 2),
                         rng, 8, 5, leaf)
    return pb, atlas


def pole_parts(poles, rng: np.random.Generator, label: int = 4) -> tuple[PartBuilder, np.ndarray]:
    imgs = [tx.paint_texture(rng, c, (32, 32)) for c in
            [(70, 72, 75), (40, 80, 60), (200, 200, 200), (190, 30, 30), (30, 60, 160), (230, 180, 40)]]
    atlas, rects = grid_atlas(imgs, 3)
    pb = PartBuilder(label)
    for q in poles:
        x, y = q.xy
        u = np.array([np.cos(q.heading), np.sin(q.heading)])
        if q.kind == "light":
            pb.cylinder(q.xy, 0.0, q.height, 0.09, 6, rects[int(rng.integers(2))])
            arm = np.array([x, y]) + u * 0.8
            pb.box(arm, q.height - 0.12, 1.6, 0.1, 0.1, q.heading, rects[0])
            pb.box(np.array([x, y]) + u * 1.5, q.height - 0.3, 0.6, 0.3, 0.2, q.heading, rects[2])
        elif q.kind == "sign":
            pb.cylinder(q.xy, 0.0, q.height, 0.04, 6, rects[2])
            pb.box((x, y), q.height - 0.3, 0.05, 0.65, 0.6, q.heading, rects[3 + int(rng.integers(3))])
        elif q.kind == "bin":
            pb.cylinder(q.xy, 0.0, q.height, 0.3, 8, rects[1 + int(rng.integers(2))])
        else:  # bollard
            pb.cylinder(q.xy, 0.0, q.height, 0.08, 6, rects[0])
    return pb, atlas


def car_parts(layout: CityLayout, rng: np.random.Generator) -> tuple[PartBuilder, np.ndarray] | None:
    if not layout.cars:
        return None
    imgs = []
    for c in layout.cars:
        imgs.append(tx.paint_texture(rng, c.color, (32, 64), 0.12, stripes=1))
        imgs.append(tx.car_glass_texture(rng))
    atlas, rects = grid_atlas(imgs, 8)
    pb = PartBuilder(5)
    for k, c in enumerate(layout.cars):
        body, glass = rects[2 * k], rects[2 * k + 1]
        hb = c.height * 0.55
        pb.box(c.xy, 0.0, c.length, c.width, hb, c.heading, body)
        off = np.array([np.cos(c.heading), np.sin(c.heading)]) * float(rng.uniform(-0.3, 0.1)) * c.length
        pb.box(np.asarray(c.xy) + off, hb, c.length * 0.55, c.width * 0.9, c.height - hb, c.heading, glass, body)
    return pb, atlas


def pedestrian_parts(layout: CityLayout, rng: np.random.Generator) -> tuple[PartBuilder, np.ndarray] | None:
    if not layout.pedestrians:
        return None
    imgs = []
    for q in layout.pedestrians:
        imgs.append(tx.paint_texture(rng, q.top, (16, 16), 0.3))
        imgs.append(tx.paint_texture(rng, q.legs, (16, 16), 0.3))
        imgs.append(tx.paint_texture(rng, [(230, 190, 160), (160, 110, 80), (90, 60, 40)][int(rng.integers(3))],
                                     (16, 16), 0.1))
    atlas, rects = grid_atlas(imgs, 12)
    pb = PartBuilder(6)
    for k, q in enumerate(layout.pedestrians):
        top, legs, skin = rects[3 * k], rects[3 * k + 1], rects[3 * k + 2]
        hl, ht = q.height * 0.47, q.height * 0.83
        pb.cylinder(q.xy, 0.0, hl, q.radius * 0.8, 6, legs)
        pb.cylinder(q.xy, hl, ht, q.radius, 6, top)
        pb.ellipsoid((q.xy[0], q.xy[1], (ht + q.height) / 2 + 0.01), (0.1, 0.1, (q.height - ht) / 2), None, 6, 4, skin)
    return pb, atlas

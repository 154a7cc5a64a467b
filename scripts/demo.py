"""`make demo`: render the built-in example scene from a few poses with every backend.

Writes out/demo/<backend>_<k>_rgb.png, _depth.png (colour-mapped) and a contact sheet.
(The full localization demo replaces this once map building and localization land.)
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

import renderers
from meshloc.camera import Camera
from meshloc.examples import example_scene
from meshloc.pose import Pose


def depth_to_color(depth: np.ndarray, max_m: float = 40.0) -> np.ndarray:
    d = np.clip(depth / max_m, 0, 1)
    col = cv2.applyColorMap((255 * (1 - d)).astype(np.uint8), cv2.COLORMAP_TURBO)
    col[depth <= 0] = 0
    return cv2.cvtColor(col, cv2.COLOR_BGR2RGB)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="out/demo")
    ap.add_argument("--backends", default=",".join(renderers.BACKENDS))
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    scene = example_scene()
    camera = Camera.from_fov(640, 480, 60)
    poses = [
        Pose.from_yaw_pitch([0, -15, 1.6], 0, 0),
        Pose.from_yaw_pitch([-16, -16, 1.6], 40, 5),
        Pose.from_yaw_pitch([16, -14, 3.0], -35, 0),
        Pose.from_yaw_pitch([0, -30, 25], 0, -40),
    ]
    pano = Camera.equirectangular(1024, 512)
    rows = []
    for name in args.backends.split(","):
        t0 = time.perf_counter()
        r = renderers.create(name, scene)
        t_build = time.perf_counter() - t0
        row, times = [], []
        for k, pose in enumerate(poses):
            res = r.render(camera, pose)
            times.append(res.seconds)
            cv2.imwrite(str(out / f"{name}_{k}_rgb.png"), cv2.cvtColor(res.rgb, cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(out / f"{name}_{k}_depth.png"), cv2.cvtColor(depth_to_color(res.depth), cv2.COLOR_RGB2BGR))
            row.append(res.rgb)
        pres = r.render(pano, poses[0])
        cv2.imwrite(str(out / f"{name}_pano_rgb.png"), cv2.cvtColor(pres.rgb, cv2.COLOR_RGB2BGR))
        r.close()
        rows.append(np.concatenate(row, axis=1))
        print(f"{name:9s} build {t_build:6.2f} s   {len(poses)} renders at 640x480: "
              f"median {1000 * np.median(times):7.1f} ms   panorama 1024x512: {1000 * pres.seconds:7.1f} ms")
    sheet = np.concatenate(rows, axis=0)
    cv2.imwrite(str(out / "contact_sheet.png"), cv2.cvtColor(cv2.resize(sheet, None, fx=0.5, fy=0.5), cv2.COLOR_RGB2BGR))
    print(f"wrote {len(list(out.glob('*.png')))} images to {out}/ (contact sheet: {out / 'contact_sheet.png'})")


if __name__ == "__main__":
    main()

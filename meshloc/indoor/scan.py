"""The wall-scan layout path: a photo's floor-wall and ceiling-wall lines, lifted to the floor plan.

With gravity and the camera height known, a point of the photo that lies on the floor is at a
known place on the floor: its ray meets the plane z = 0 at ``h / tan(depression)``. A
floor-wall boundary is such a point, and so is a ceiling-wall boundary with the ceiling
height (``Room.ceiling_height``). So the photo's line segments (OpenCV's LSD) below and above
the horizon, lifted to the floor and ceiling, make a 2D scan of the room around the camera, in
the camera's own frame: what a laser scanner would see, and what a floor plan draws. The pose
is where, and which way turned, that scan falls on the floor plan's walls: correlative scan
matching (Olson, ICRA 2009) against a truncated distance field of the walls, every yaw on a
coarse grid at once (FFT over positions, the walls in 4 direction bins), then a local search at a finer step.

Lines that are not room boundaries (floor tiles, furniture edges, door lintels lifted to the
ceiling they are not on) land off the walls and cost nothing but their share of the score: the
score is the weighted fraction of the scan within ``tau_m`` of a wall (truncated quadratic).
Far points count less (a pixel of elevation there is many centimetres of range).

The gate: ok only with enough scan points, a score of at least ``min_score``, and no distinct
pose (further than ``distinct_m`` or turned by more than ``distinct_yaw_deg``) within
``min_margin`` of it, relatively, after the best distinct rivals are refined like the answer. A
rectangle without doors is the same turned by 180 degrees, and a photo of a single plain wall
slides along it: both get no_fix.

Status: experimental, not in :class:`~meshloc.indoor.localize.IndoorLocalizer`: it works on generated rooms
(``benchmarks/indoor_scan.py``), not yet on ZInD's (``benchmarks/indoor_scan_zind.py``; README).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.indoor.walls import WallField, by_direction, direction_weights, plan_lines, rotate_yaw
from meshloc.meshes.floorplan import Room


@dataclass(frozen=True)
class ScanConfig:
    min_length_px: float = 12.0  # LSD segments shorter than this (query pixels) are clutter
    min_elevation_deg: float = 3.0  # points nearer the horizon lift too poorly (range error ~ 1/angle^2)
    max_range_m: float = 8.0  # a floor line 8 m away from a camera 1.5 m high moves 20 cm per pixel (320 px, 90 deg)
    vertical_tol_deg: float = 8.0  # segments on a near-vertical plane through the camera (corners, jambs)
    sample_px: float = 3.0  # spacing of the lifted samples along a segment (query pixels)
    range_scale_m: float = 3.0  # weight 1 / (1 + (r / range_scale)^2): far points are less certain
    tau_m: float = 0.12  # truncation of the distance to a wall (the fine score)
    coarse_res_m: float = 0.08
    coarse_tau_m: float = 0.25
    coarse_yaw_deg: float = 2.0
    # the coarse search's walls in this many direction bins, each scan sample scored against its own
    # direction's (0: every wall against every sample, no directions)
    coarse_directions: int = 4
    fine_res_m: float = 0.02
    wall_clearance_m: float = 0.15  # the camera this far inside its room (negative: outside, e.g. in a doorway)
    prescored: int = 120  # coarse peaks (local maxima) scored again with the fine score
    candidates: int = 10  # of those, the best refined for the answer
    rivals: int = 3  # and the best distinct ones, for the margin
    min_points: int = 60
    min_score: float = 0.3
    min_margin: float = 0.15  # the smallest with no wrong fix on benchmarks/indoor_scan.py's development split
    distinct_m: float = 1.0
    distinct_yaw_deg: float = 20.0

    def __post_init__(self) -> None:
        if not (0 < self.tau_m < 0.5 and self.coarse_tau_m > 0 and self.coarse_res_m > 0 and self.fine_res_m > 0
                and self.candidates >= 1 and self.rivals >= 0 and self.max_range_m > 0):
            raise ValueError(f"ScanConfig: 0 < tau < 0.5 m, positive resolutions and range, candidates >= 1; got {self}")
        if not (isinstance(self.coarse_directions, int) and 0 <= self.coarse_directions <= 36):
            raise ValueError(f"ScanConfig.coarse_directions: an integer 0..36 (0: no direction bins), got {self.coarse_directions!r}")


# ---------------------------------------------------------------------------- the query's scan
@dataclass(frozen=True, eq=False)
class WallScan:
    """Unit rays (world axes, camera at yaw 0) of the photo's line samples below and above the horizon."""

    down: np.ndarray  # (N, 3)
    up: np.ndarray  # (M, 3)
    # each ray's segment direction on any horizontal plane (radians, mod pi; the line n x z of the plane n
    # through the camera that holds the segment)
    down_dir: np.ndarray  # (N,)
    up_dir: np.ndarray  # (M,)

    def lift(self, plane_z: float, height: float, primary_z: float,
             config: ScanConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """((K, 2) points on the plane z = ``plane_z``, (K,) weights, (K,) indices into down / up) of the
        rays on the plane's side of a camera ``height`` above the floor. Which rays count and their
        weights come from their lifting to ``primary_z`` (the floor or the ceiling on that side), so
        that a ray weighs the same on every plane: those within the range there, the far ones less."""
        dz, dp = plane_z - height, primary_z - height
        d = self.up if dz > 0 else self.down
        if abs(dz) < 0.05 or dz * dp <= 0 or not len(d):
            return np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64)
        horiz = np.linalg.norm(d[:, :2], axis=1) / np.abs(d[:, 2])  # range per metre of height
        r = abs(dp) * horiz
        keep = np.nonzero(r <= config.max_range_m)[0]
        p = d[keep, :2] * (abs(dz) / np.abs(d[keep, 2]))[:, None]
        return p, 1.0 / (1.0 + (r[keep] / config.range_scale_m) ** 2), keep


def wall_scan(image: np.ndarray, camera: Camera, pitch_deg: float = 0.0, roll_deg: float = 0.0,
              config: ScanConfig = ScanConfig()) -> WallScan:
    """The line samples of a perspective photo with gravity known (its pitch and roll)."""
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    lines = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD).detect(gray)[0]
    segs = np.asarray(lines, np.float64).reshape(-1, 4) if lines is not None else np.zeros((0, 4))
    segs = segs[np.hypot(segs[:, 2] - segs[:, 0], segs[:, 3] - segs[:, 1]) >= config.min_length_px]
    # camera -> world rotation of the camera turned to yaw 0 (world: x east, y north, z up)
    R_wc = Pose.from_yaw_pitch(np.zeros(3), 0.0, pitch_deg, roll_deg).R.T
    sin_el = np.sin(np.radians(config.min_elevation_deg))
    down, up, down_dir, up_dir = [], [], [], []
    for x0, y0, x1, y1 in segs:
        ends = camera.unproject(np.array([[x0, y0], [x1, y1]]) + 0.5) @ R_wc.T  # OpenCV -> COLMAP pixels
        n = np.cross(ends[0], ends[1])
        # a segment whose plane through the camera is near vertical: a vertical 3D line (or one pointing
        # at the camera), which meets a horizontal plane at one point only
        if abs(n[2]) < np.sin(np.radians(config.vertical_tol_deg)) * np.linalg.norm(n):
            continue
        t = np.linspace(0.0, 1.0, max(2, int(np.hypot(x1 - x0, y1 - y0) / config.sample_px)))
        uv = np.stack([x0 + t * (x1 - x0), y0 + t * (y1 - y0)], axis=1) + 0.5
        d = camera.unproject(uv) @ R_wc.T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        ang = np.full(len(d), np.arctan2(-n[0], n[1]) % np.pi)  # n x z = (n_y, -n_x, 0)
        if np.all(d[:, 2] < -sin_el):
            down.append(d)
            down_dir.append(ang)
        elif np.all(d[:, 2] > sin_el):
            up.append(d)
            up_dir.append(ang)
        # a segment across the horizon band is no horizontal line

    return WallScan(*(np.concatenate(p) if p else np.zeros(shape)
                      for p, shape in ((down, (0, 3)), (up, (0, 3)), (down_dir, (0,)), (up_dir, (0,)))))


# ---------------------------------------------------------------------------- localize
@dataclass(eq=False)
class ScanResult:
    """``pose`` is None exactly when ``reason`` says why (no_fix)."""

    pose: Pose | None
    reason: str | None
    score: float  # weighted fraction of the scan on the walls, at the best pose
    margin: float | None  # relative gap to the best distinct rival (None: none found)
    n_points: int
    best: Pose | None = None  # the best pose, gated or not
    room: str | None = None
    times: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class _Cand:
    score: float
    xy: np.ndarray
    yaw: float
    room: int


@dataclass(frozen=True, eq=False)
class _Side:
    """The rays on one side of the horizon, lifted to every plane on that side."""

    heights: list[float]  # the planes
    points: np.ndarray | None  # (L, N, 2) each ray on each plane (None: no plane)
    primary: np.ndarray  # (N, 2) each ray on the floor, or the ceiling
    weights: np.ndarray  # (N,) from the range on the primary plane (the floor, or the room's ceiling)
    dirs: np.ndarray  # (N,) line directions, yaw-0 frame


@dataclass(frozen=True, eq=False)
class _Lifted:
    """A scan lifted for one room: both sides of the horizon, and the score's denominator (all rays' weight)."""

    sides: list[_Side]
    total: float


def _distinct(a: _Cand, b: _Cand, c: ScanConfig) -> bool:
    dyaw = abs((a.yaw - b.yaw + 180.0) % 360.0 - 180.0)
    return float(np.linalg.norm(a.xy - b.xy)) > c.distinct_m or dyaw > c.distinct_yaw_deg


class ScanLocalizer:
    """Localizes perspective photos against a floor plan's rooms (see the module notes)."""

    def __init__(self, rooms: Sequence[Room], config: ScanConfig = ScanConfig()) -> None:
        from scipy import fft

        self.rooms = list(rooms)
        if not self.rooms:
            raise ValueError("ScanLocalizer: the floor plan has no rooms")
        self.config = c = config
        self._fft = fft
        lines = plan_lines(self.rooms)
        allp = np.concatenate([ln for group in lines.values() for ln in group])
        self.heights = sorted(lines)
        # the fine fields need only reach tau beyond the lines (0 further out); the coarse one is padded by the
        # range, so that no point wraps around in the FFT's circular correlation
        lo_f, hi_f = allp.min(axis=0) - 0.5, allp.max(axis=0) + 0.5
        self.fine = {z: WallField.of_walls(lines[z], lo_f, hi_f, c.fine_res_m, c.tau_m) for z in self.heights}
        lo, hi = allp.min(axis=0) - c.max_range_m, allp.max(axis=0) + c.max_range_m
        # the coarse search uses the floor's walls alone, in direction bins (None: a bin without walls)
        groups = by_direction(lines[0.0], c.coarse_directions) if c.coarse_directions else [lines[0.0]]
        fields = [WallField.of_walls(g, lo, hi, c.coarse_res_m, c.coarse_tau_m) if g else None for g in groups]
        self._origin = lo
        self._shape = next(f for f in fields if f is not None).value.shape
        self._FG = [fft.rfft2(f.value, workers=2) if f is not None else None for f in fields]
        # where the camera may stand, per room: inside it, clear of its walls (coarse grid)
        H, W = self._shape
        self._room_at = np.full((H, W), -1, np.int32)  # the room index of every cell the camera may stand in
        for ri, r in enumerate(self.rooms):
            m = np.zeros((H, W), np.uint8)
            px = np.round((np.asarray(r.polygon, np.float64) - lo) / c.coarse_res_m * 16).astype(np.int32)
            cv2.fillPoly(m, [px], 1, cv2.LINE_8, shift=4)
            for p in r.internal:
                q = np.round((np.asarray(p, np.float64) - lo) / c.coarse_res_m * 16).astype(np.int32)
                cv2.fillPoly(m, [q], 0, cv2.LINE_8, shift=4)
            k = int(round(abs(c.wall_clearance_m) / c.coarse_res_m))
            kernel = np.ones((2 * k + 1, 2 * k + 1), np.uint8)
            inside = (cv2.erode(m, kernel, borderValue=0) if c.wall_clearance_m >= 0 else cv2.dilate(m, kernel)).astype(bool)
            self._room_at[inside & (self._room_at < 0)] = ri

    # ------------------------------------------------------------------ scores
    def _lifted(self, scan: WallScan, height: float, ceiling_height: float) -> _Lifted:
        """The scan lifted for a room of this ceiling height: each ray to every plane on its side."""
        c = self.config
        sides = []
        for up, primary in ((False, 0.0), (True, ceiling_height)):
            pts, w, keep = scan.lift(primary, height, primary, c)
            if not len(pts):
                continue
            d = (scan.up if up else scan.down)[keep]
            zs = [z for z in self.heights if (z > height + 0.05 if up else z < height - 0.05)
                  and (z <= primary + 0.05 if up else True)]
            stack = np.stack([d[:, :2] * (abs(z - height) / np.abs(d[:, 2]))[:, None] for z in zs]) if zs else None
            sides.append(_Side(zs, stack, pts, w, (scan.up_dir if up else scan.down_dir)[keep]))
        return _Lifted(sides, float(sum(sd.weights.sum() for sd in sides)))

    def _coarse_volume(self, lifted: _Lifted, inside: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(yaws, (Y, H, W) weighted score sums) at every coarse cell and yaw, by FFT correlation.

        S(t) = sum over bins b and points i of a_b(i) w_i G_b(t + q_i), each ray lifted to the floor or the
        ceiling, against the floor's walls of direction bin b (the ceiling's walls are the same lines; the
        door and window planes join in the fine score), a_b(i) the share of the point's turned direction
        in bin b: each bin's field correlated with the splat of the turned points, in the frequency
        domain, a batch of yaws at a time. Without the bins, clutter lines of any direction near a wall
        count as much as the wall's own line, and a panorama's thousands of samples bury the truth."""
        c, fft = self.config, self._fft
        H, W = self._shape
        yaws = np.arange(0.0, 360.0, c.coarse_yaw_deg)
        out = np.full((len(yaws), H, W), -np.inf, np.float32)
        pts = np.concatenate([sd.primary for sd in lifted.sides])
        w = np.concatenate([sd.weights for sd in lifted.sides])
        dirs = np.concatenate([sd.dirs for sd in lifted.sides])
        for k0 in range(0, len(yaws), 16):
            ys = yaws[k0:k0 + 16]
            q = rotate_yaw(pts, ys) / c.coarse_res_m  # (B, N, 2)
            u, v = np.round(q[..., 0]).astype(np.int64) % W, np.round(q[..., 1]).astype(np.int64) % H
            flat = (np.arange(len(ys))[:, None] * (H * W) + v * W + u).ravel()
            # each sample's share of each direction bin at these yaws (the pose turns clockwise)
            shares = (direction_weights((dirs[None, :] - np.radians(ys)[:, None]) % np.pi, c.coarse_directions)
                      if c.coarse_directions else np.ones((1, len(ys), len(w))))
            acc = 0.0
            for FG, share in zip(self._FG, shares):
                if FG is None:
                    continue
                splat = np.bincount(flat, weights=(share * w).ravel(), minlength=len(ys) * H * W).reshape(len(ys), H, W)
                # correlation: ifft(FG * conj(FK)) = sum_q G(t + q) K(q); the bins' sum is taken before the inverse
                acc = acc + FG * np.conj(fft.rfft2(splat, workers=2))
            s = fft.irfft2(acc, s=(H, W), workers=2)
            out[k0:k0 + len(ys)] = np.where(inside, s, -np.inf)
        return yaws, out

    def _score_poses(self, lifted: _Lifted, xy: np.ndarray, yaws: np.ndarray) -> np.ndarray:
        """(M,) weighted fraction of the scan on the walls at M poses ((M, 2) positions, (M,) yaws), from
        the fine fields. A ray lifted to several planes counts once, on the plane that explains it best."""
        out = np.zeros(len(xy), np.float32)
        for sd in lifted.sides:
            turned = (sd.dirs[None, :] - np.radians(yaws)[:, None]).astype(np.float32)  # the pose turns clockwise
            best = None
            for z, pts in zip(sd.heights, sd.points if sd.points is not None else []):
                v, wall = self.fine[z].sample(rotate_yaw(pts, yaws) + xy[:, None, :], with_angle=True)  # (M, N)
                # a line explains a wall only along it: cos^8 of the angle between them (0.3 at 30 degrees)
                c2 = np.cos(wall - turned) ** 2
                v *= (c2 * c2) ** 2
                best = v if best is None else np.maximum(best, v)
            if best is not None:
                out += best @ sd.weights.astype(np.float32)
        return out / max(lifted.total, 1e-9)

    def _fine_score(self, lifted: _Lifted, xy: np.ndarray, yaws: np.ndarray) -> np.ndarray:
        """(len(yaws), len(xy)): :meth:`_score_poses` on every (yaw, position) pair."""
        Y, P = len(yaws), len(xy)
        return self._score_poses(lifted, np.tile(xy, (Y, 1)), np.repeat(yaws, P)).reshape(Y, P)

    def _prescore(self, lifted: _Lifted, cands: list[_Cand]) -> list[_Cand]:
        """Each candidate's best fine score over 3 x 3 cells x 3 yaws at half the coarse step, all at once."""
        if not cands:
            return []
        c = self.config
        g = np.arange(-1, 2)
        off = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2) * (c.coarse_res_m / 2)
        dyaw = g * (c.coarse_yaw_deg / 2)
        xy = np.concatenate([p.xy + np.tile(off, (3, 1)) for p in cands])
        yaw = np.concatenate([p.yaw + np.repeat(dyaw, len(off)) for p in cands])
        s = self._score_poses(lifted, xy, yaw).reshape(len(cands), -1)
        j = np.argmax(s, axis=1)
        n = s.shape[1]
        return [_Cand(float(s[i, j[i]]), xy[i * n + j[i]], float(yaw[i * n + j[i]]) % 360.0, p.room)
                for i, p in enumerate(cands)]

    def _refine(self, lifted: "_Lifted", cand: _Cand) -> _Cand:
        """Local grid search (5 x 5 positions x 5 yaws) around a coarse peak, recentred until the peak is
        inside the window, then at half the step, down to the fine resolution."""
        c = self.config
        xy, yaw, best = cand.xy.copy(), cand.yaw, -np.inf
        step_m, step_deg = c.coarse_res_m / 2, c.coarse_yaw_deg / 2
        g = np.arange(-2, 3)
        offsets = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
        while step_m >= c.fine_res_m - 1e-12:
            for _ in range(6):
                s = self._fine_score(lifted, xy + offsets * step_m, yaw + g * step_deg)
                i, j = np.unravel_index(int(np.argmax(s)), s.shape)
                best, xy, yaw = float(s[i, j]), xy + offsets[j] * step_m, float(yaw + g[i] * step_deg)
                if abs(g[i]) < 2 and np.all(np.abs(offsets[j]) < 2):
                    break
            step_m, step_deg = step_m / 2, step_deg / 2
        return _Cand(best, xy, yaw % 360.0, cand.room)

    def room_of(self, xy: np.ndarray, within_m: float = 0.5) -> Room | None:
        """The room whose floor polygon holds ``xy``, or the nearest one within ``within_m`` of it."""
        pt = (float(xy[0]), float(xy[1]))
        inside = [cv2.pointPolygonTest(np.asarray(r.polygon, np.float32).reshape(-1, 1, 2), pt, True) for r in self.rooms]
        best = int(np.argmax(inside)) if inside else -1
        return self.rooms[best] if best >= 0 and inside[best] >= -within_m else None

    def score(self, scan: WallScan, height: float, pose: Pose) -> float:
        """The fine score of ``scan`` at ``pose`` (its position and yaw; 0 far from every room): what the
        localizer maximizes, e.g. to tell a search's miss (the truth scores higher) from the score's."""
        room = self.room_of(pose.center[:2])
        if room is None:
            return 0.0
        lf = self._lifted(scan, height, room.ceiling_height)
        return float(self._score_poses(lf, pose.center[None, :2], np.array([pose.yaw_pitch_roll[0]]))[0]) if lf.sides else 0.0

    # ------------------------------------------------------------------ localize
    def localize(self, image: np.ndarray, camera: Camera, height: float, pitch_deg: float = 0.0,
                 roll_deg: float = 0.0, rooms: Sequence[str] | None = None) -> ScanResult:
        """``height``: the camera above the floor (metres); ``rooms``: the room ids to search (all)."""
        if camera.is_panorama:
            raise ValueError("ScanLocalizer.localize: a perspective photo is needed (got a panorama camera)")
        t0 = time.perf_counter()
        scan = wall_scan(image, camera, pitch_deg, roll_deg, self.config)
        res = self.localize_scan(scan, height, pitch_deg, roll_deg, rooms)
        res.times["scan_lines"] = time.perf_counter() - t0 - sum(res.times.values())
        return res

    def localize_scan(self, scan: WallScan, height: float, pitch_deg: float = 0.0, roll_deg: float = 0.0,
                      rooms: Sequence[str] | None = None) -> ScanResult:
        """:meth:`localize` from a scan already made (of a photo, or of a panorama's faces)."""
        from scipy import ndimage

        c = self.config
        if rooms is not None and (unknown := sorted(set(rooms) - {r.room_id for r in self.rooms})):
            raise ValueError(f"ScanLocalizer.localize: no such room in the floor plan: {', '.join(unknown)}")
        if not height > 0:
            raise ValueError(f"ScanLocalizer.localize: the camera height must be above the floor, got {height}")
        t1 = time.perf_counter()
        peaks: list[_Cand] = []
        lifted: dict[int, _Lifted] = {}
        n_pts = len(scan.down) + len(scan.up)
        # rooms of about one ceiling height (within 10 cm) share one coarse search over all their cells;
        # each candidate is then scored with its own room's ceiling
        searched = [ri for ri, r in enumerate(self.rooms) if rooms is None or r.room_id in rooms]
        groups: list[list[int]] = []
        for ri in sorted(searched, key=lambda i: self.rooms[i].ceiling_height) if n_pts >= c.min_points else []:
            if groups and self.rooms[ri].ceiling_height - self.rooms[groups[-1][0]].ceiling_height <= 0.1:
                groups[-1].append(ri)
            else:
                groups.append([ri])
        for members in groups:
            lf = self._lifted(scan, height, float(np.mean([self.rooms[i].ceiling_height for i in members])))
            if not lf.sides or lf.total <= 0:
                continue
            yaws, vol = self._coarse_volume(lf, np.isin(self._room_at, members))
            # local maxima over (yaw, y, x) neighbourhoods of +-3 steps (yaw wraps around)
            local = ndimage.maximum_filter(np.where(np.isfinite(vol), vol, -1e30), size=7, mode=("wrap", "nearest", "nearest"))
            k_, v_, u_ = np.nonzero((vol >= local) & np.isfinite(vol))
            order = np.argsort(-vol[k_, v_, u_])[: 2 * c.prescored]
            for k, v, u in zip(k_[order], v_[order], u_[order]):
                xy = self._origin + np.array([u, v]) * c.coarse_res_m
                peaks.append(_Cand(float(vol[k, v, u]) / lf.total, xy, float(yaws[k]), int(self._room_at[v, u])))
        for ri in {p.room for p in peaks}:
            lifted[ri] = self._lifted(scan, height, self.rooms[ri].ceiling_height)
        t2 = time.perf_counter()
        if not peaks:
            why = (f"too few line points ({n_pts} < {c.min_points})" if n_pts < c.min_points
                   else f"none of {n_pts} line points lifts within {c.max_range_m:g} m")
            return ScanResult(None, f"layout scan: {why}", 0.0, None, n_pts, times={"scan_search": t2 - t1})
        peaks.sort(key=lambda p: -p.score)
        # non-maximum suppression: candidates at least 0.3 m or 6 degrees apart
        kept: list[_Cand] = []
        for p in peaks:
            if all(float(np.linalg.norm(p.xy - k.xy)) > 0.3 or abs((p.yaw - k.yaw + 180) % 360 - 180) > 6 for k in kept):
                kept.append(p)
        # the coarse score has coarse directions and no door / window planes: every peak is scored again with the
        # fine score around it (3 x 3 cells x 3 yaws at half the coarse step), and the best are refined
        by_room: dict[int, list[_Cand]] = {}
        for p in kept[: c.prescored]:
            by_room.setdefault(p.room, []).append(p)
        kept = sorted((q for ri, ps in by_room.items() for q in self._prescore(lifted[ri], ps)), key=lambda p: -p.score)
        refined = sorted((self._refine(lifted[p.room], p) for p in kept[: c.candidates]), key=lambda p: -p.score)
        # the best distinct coarse peaks are refined too: a coarse score is worse than its refined one by
        # the grid's offset alone, a margin that is not there
        rivals = [p for p in kept[c.candidates:] if _distinct(p, refined[0], c)][: c.rivals]
        refined += [self._refine(lifted[p.room], p) for p in rivals]
        refined.sort(key=lambda p: -p.score)
        best = refined[0]
        alts = [p for p in refined[1:] if _distinct(p, best, c)]
        t3 = time.perf_counter()
        room = self.rooms[best.room]
        pose = Pose.from_yaw_pitch(np.array([best.xy[0], best.xy[1], height]), best.yaw, pitch_deg, roll_deg)
        margin = (best.score - max(a.score for a in alts)) / max(best.score, 1e-9) if alts else None
        times = {"scan_search": t2 - t1, "scan_refine": t3 - t2}
        out = dict(score=best.score, margin=margin, n_points=n_pts, best=pose, room=room.room_id, times=times)
        if best.score < c.min_score:
            return ScanResult(None, f"layout scan: lines explained too poorly ({best.score:.2f} < {c.min_score:g})", **out)
        if margin is not None and margin < c.min_margin:
            return ScanResult(None, f"layout scan: ambiguous (a distinct pose scores within {100 * margin:.0f} %)", **out)
        return ScanResult(pose, None, **out)

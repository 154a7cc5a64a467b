"""ZInD tour -> labelled room mesh + panorama poses (meshloc.datasets.zind, `meshloc indoor zind`).

The conventions are checked against ZInD's own pano model (azimuth atan2(-x, y) in the pano's
local layout frame, zero at the centre column) on a synthetic tour, and on the shared sample
tour by rendering the mesh at every GT pose and scoring its floor/wall boundary against the
edges of the real panorama.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Point, Polygon
from typer.testing import CliRunner

from meshloc.geometry.camera import Camera
from meshloc.datasets.zind import load_zind_tour, plot_floor
from meshloc.meshes.floorplan import (
    CEILING, DOOR, FLOOR, OPENING, WALL, WINDOW, floorplan_scene, passage_depths, room_mesh,
)
from meshloc.errors import InputError

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
TOUR = SHARED / "zind" / "sample_tour" / "000"
needs_tour = pytest.mark.skipif(not (TOUR / "zind_data.json").is_file(), reason="shared ZInD sample tour absent")


# ---------------------------------------------------------------------------- ZInD reference model
def zind_R(rotation_deg: float) -> np.ndarray:
    th = math.radians(rotation_deg)
    return np.array([[math.cos(th), math.sin(th)], [-math.sin(th), math.cos(th)]])


def global_to_local(g, tr) -> np.ndarray:
    """Inverse of ZInD's to_global (its apply_inverse)."""
    return (np.asarray(g, float) - tr["translation"]) @ zind_R(tr["rotation"]).T / tr["scale"]


def zind_pixel(local_xyz: np.ndarray, width: int) -> np.ndarray:
    """ZInD's TransformationSpherical.cartesian_to_pixel, re-stated (x in [0, W-1], y down)."""
    x, y, z = np.asarray(local_xyz, float).T
    theta = np.arctan2(-x, y)
    phi = np.arcsin(z / np.linalg.norm(local_xyz, axis=1))
    height = width / 2
    return np.stack([(theta + np.pi) / (2 * np.pi) * (width - 1), (1 - (phi + np.pi / 2) / np.pi) * (height - 1)], 1)


def our_pixel(pano, world_xyz: np.ndarray) -> np.ndarray:
    uv, _ = pano.camera.project(pano.pose.transform(world_xyz))
    return uv - 0.5  # COLMAP (0.5 = first pixel centre) -> ZInD/OpenCV pixel indices


def layout_corners_local(p: dict, key: str) -> np.ndarray:
    """Floor and ceiling corners of a pano's layout, in its local 3D frame (camera at 0)."""
    v = np.asarray(p[key]["vertices"], float)
    zf, zc = -p["camera_height"], p["ceiling_height"] - p["camera_height"]
    return np.concatenate([np.column_stack([v, np.full(len(v), zf)]), np.column_stack([v, np.full(len(v), zc)])])


def local_to_world_xyz(local_xyz: np.ndarray, p: dict, mpc: float) -> np.ndarray:
    """Independent of the module: to_global, y mirrored, heights from the floor."""
    tr = p["floor_plan_transformation"]
    g = local_xyz[:, :2] @ zind_R(tr["rotation"]) * tr["scale"] + tr["translation"]
    z = (local_xyz[:, 2] + p["camera_height"]) * tr["scale"] * mpc
    return np.column_stack([g[:, 0] * mpc, -g[:, 1] * mpc, z])


def wrap_dx(a: np.ndarray, b: np.ndarray, width: int) -> np.ndarray:
    return (a - b + width / 2) % width - width / 2


# ---------------------------------------------------------------------------- synthetic tour
MPC = 2.0  # metres per global unit
SCALE = 0.7  # global units per local unit: camera height 1.4 m
CEIL = 1.8  # ceiling height in camera heights: 2.52 m


def _pano(translation, rotation, shell_global, wdo_global: dict, image: str, primary=True) -> dict:
    tr = {"translation": list(translation), "rotation": rotation, "scale": SCALE}
    lay = {"vertices": global_to_local(shell_global, tr).tolist(), "internal": []}
    for kind in ("doors", "windows", "openings"):
        trip = []
        for (a, b, zb, zt) in wdo_global.get(kind, []):
            la, lb = global_to_local([a, b], tr)
            trip += [la.tolist(), lb.tolist(), [zb, zt]]
        lay[kind] = trip
    return {"label": "room", "is_primary": primary, "is_inside": True, "is_ceiling_flat": True,
            "ceiling_height": CEIL, "camera_height": 1.0, "floor_number": 1, "image_path": image,
            "layout_raw": lay, "layout_complete": lay, "floor_plan_transformation": tr}


def synthetic_tour(root: Path, images: bool = True, mpc: float | None = MPC) -> Path:
    """Two rooms 0.05 units (0.1 m) apart, joined by a door; a window in A, a lone opening in B."""
    door_a = ((2.0, 0.5), (2.0, 0.9), -1.0, 0.4)
    door_b = ((2.05, 0.9), (2.05, 0.5), -1.0, 0.4)
    room_a = [(0, 0), (2, 0), (2, 1.5), (0, 1.5)]
    room_b = [(2.05, 0), (3.5, 0), (3.5, 1.5), (2.05, 1.5)]
    wdo_a = {"doors": [door_a], "windows": [((0.5, 0.0), (1.2, 0.0), -0.3, 0.3)]}
    wdo_b = {"doors": [door_b], "openings": [((2.5, 1.5), (3.0, 1.5), -1.0, 0.9)]}
    data = {
        "scale_meters_per_coordinate": {"floor_01": mpc},
        "merger": {"floor_01": {
            "complete_room_01": {"partial_room_01": {
                "pano_1": _pano((0.8, 0.7), 30.0, room_a, wdo_a, "panos/floor_01_partial_room_01_pano_1.jpg"),
                "pano_2": _pano((1.5, 0.4), -75.0, room_a, wdo_a, "panos/floor_01_partial_room_01_pano_2.jpg", False)}},
            "complete_room_02": {"partial_room_02": {
                "pano_3": _pano((2.8, 0.6), -100.0, room_b, wdo_b, "panos/floor_01_partial_room_02_pano_3.jpg")}},
        }},
        "redraw": {}, "floorplan_to_redraw_transformation": {},
    }
    root.mkdir(parents=True, exist_ok=True)
    (root / "zind_data.json").write_text(json.dumps(data))
    if images:
        import cv2

        (root / "panos").mkdir(exist_ok=True)
        for k in (1, 2, 3):
            name = f"floor_01_partial_room_0{1 if k < 3 else 2}_pano_{k}.jpg"
            cv2.imwrite(str(root / "panos" / name), np.full((32, 64, 3), 40 * k, np.uint8))
    return root


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = synthetic_tour(tmp_path_factory.mktemp("zind") / "000")
    return root, load_zind_tour(root)[0]


# ---------------------------------------------------------------------------- conventions
def test_projection_matches_zind_pano_model_synthetic(synth):
    """Every layout corner lands on the pixel ZInD's own model gives (pose, yaw, mirror, heights)."""
    root, floor = synth
    data = json.loads((root / "zind_data.json").read_text())["merger"]["floor_01"]
    panos = {p.pano_id: p for p in floor.panos}
    for room in data.values():
        for part in room.values():
            for pid, p in part.items():
                loc = layout_corners_local(p, "layout_complete")
                pano = panos[pid]
                ref = zind_pixel(loc, pano.camera.width)
                ours = our_pixel(pano, local_to_world_xyz(loc, p, MPC))
                # ZInD scales by W-1 where COLMAP pixels scale by W: at most half a pixel apart
                assert np.abs(wrap_dx(ours[:, 0], ref[:, 0], pano.camera.width)).max() < 0.6
                assert np.abs(ours[:, 1] - ref[:, 1]).max() < 0.6


def test_yaw_formula_and_handedness(synth):
    """Centre column along local +y; the column to its right along local -x (ZInD's atan2(-x, y))."""
    root, floor = synth
    data = json.loads((root / "zind_data.json").read_text())["merger"]["floor_01"]
    for pano in floor.panos:
        p = data[pano.room_id][pano.partial_room_id][pano.pano_id]
        tr = p["floor_plan_transformation"]
        assert pano.yaw_deg == pytest.approx((tr["rotation"] + 180) % 360, abs=1e-9)
        ahead = local_to_world_xyz(np.array([[0.0, 1.0, 0.0]]), p, MPC)
        right = local_to_world_xyz(np.array([[-1.0, 0.0, 0.0]]), p, MPC)
        assert np.allclose(pano.pose.forward, (ahead - pano.center)[0] / np.linalg.norm(ahead - pano.center))
        assert np.allclose(pano.pose.R[0], (right - pano.center)[0] / np.linalg.norm(right - pano.center))
        assert pano.center[2] == pytest.approx(SCALE * MPC)  # camera height 1 local unit
        assert pano.pose.yaw_pitch_roll[1:] == pytest.approx((0.0, 0.0), abs=1e-9)


# ---------------------------------------------------------------------------- mesh
def _face_geometry(mesh):
    v = mesh.vertices[mesh.faces]
    cr = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    area = np.linalg.norm(cr, axis=1) / 2
    return v.mean(1), cr / np.maximum(2 * area[:, None], 1e-12), area


@pytest.mark.parametrize("passages", [True, False])
def test_room_mesh_areas_normals_labels(synth, passages):
    _, floor = synth

    depths = passage_depths(floor.rooms) if passages else {}
    for ri, room in enumerate(floor.rooms):
        m = room_mesh(room, {oi: d for (rj, oi), d in depths.items() if rj == ri})
        c, n, a = _face_geometry(m)
        poly = Polygon(room.polygon)
        lab = m.labels
        # floor and ceiling cover the polygon (open doors add thresholds outside it), facing in
        in_poly = np.array([poly.contains(Point(p[:2])) for p in c])
        assert a[(lab == FLOOR) & in_poly].sum() == pytest.approx(poly.area, rel=1e-9)
        assert np.all(n[lab == FLOOR, 2] > 0.999)
        assert a[lab == CEILING].sum() == pytest.approx(poly.area, rel=1e-9)
        assert np.all(n[lab == CEILING, 2] < -0.999)
        assert np.all(c[lab == CEILING, 2] == pytest.approx(room.ceiling_height))
        # wall-plane faces: a step along the normal goes into the room
        walls = lab == WALL
        inside = [poly.contains(Point(*(p[:2] + 0.01 * q[:2]))) for p, q in zip(c[walls], n[walls])]
        assert all(inside)
        assert a[walls].sum() + sum(a[lab == k].sum() for k in (DOOR, WINDOW, OPENING)) > 0
        # wall area = perimeter x height minus the passages cut out
        cut = sum((np.linalg.norm(o.p1 - o.p0) * (min(o.top, room.ceiling_height) - max(o.bottom, 0.0)))
                  for oi, o in enumerate(room.objects) if (ri, oi) in depths)
        in_plane = np.array([poly.exterior.distance(Point(p[:2])) < 1e-6 for p in c]) & (np.abs(n[:, 2]) < 1e-6)
        assert a[in_plane].sum() == pytest.approx(poly.length * room.ceiling_height - cut, rel=1e-9)
    # the window: 0.7 units x 0.6 camera heights, in room A's wall plane
    win = room_mesh(floor.rooms[0])
    assert _face_geometry(win)[2][win.labels == WINDOW].sum() == pytest.approx(0.7 * MPC * 0.6 * SCALE * MPC)


def _cast(scene, origin, dirs):
    from renderers.raycast import RayCaster

    hits = RayCaster(scene).intersect(np.asarray(origin, float)[None], np.asarray(dirs, float))
    return hits, np.where(hits.face_id >= 0, scene.face_labels[np.maximum(hits.face_id, 0)], -1)


def test_passage_sees_next_room_and_closed_rooms_hold_every_ray(synth):
    import renderers.embree_backend  # noqa: F401 - a broken backend must fail here, not skip

    _, floor = synth
    pano_a = next(p for p in floor.panos if p.pano_id == "pano_1")
    door_centre = np.array([2.0 * MPC, -0.7 * MPC, pano_a.center[2]])  # door: y 0.5..0.9 units (mirrored)
    d = door_centre - pano_a.center
    d /= np.linalg.norm(d)
    hits, lab = _cast(floor.scene, pano_a.center, d[None])
    # open: through both door holes to room B's far wall at x = 3.5 units
    assert lab[0] == WALL
    assert (pano_a.center + hits.t[0] * d)[0] == pytest.approx(3.5 * MPC, abs=1e-5)
    closed = floorplan_scene(floor.rooms, passages=False)
    hits, lab = _cast(closed, pano_a.center, d[None])
    assert lab[0] == DOOR
    assert (pano_a.center + hits.t[0] * d)[0] == pytest.approx(2.0 * MPC, abs=1e-5)
    # closed rooms: every ray from a pano hits its own room
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(4000, 3))
    for pano in floor.panos:
        hits, _ = _cast(closed, pano.center, dirs)
        part = next(i for i, r in enumerate(floor.rooms) if r.room_id == pano.room_id)
        lo = closed.parts[part].face_offset
        assert np.all((hits.face_id >= lo) & (hits.face_id < lo + closed.parts[part].n_faces))


def test_errors_name_the_file(tmp_path):
    with pytest.raises(InputError, match="zind_data.json: not found"):
        load_zind_tour(tmp_path)
    root = synthetic_tour(tmp_path / "t", images=False, mpc=None)
    with pytest.raises(InputError, match=r"scale_meters_per_coordinate.floor_01 is null"):
        load_zind_tour(root)
    f = load_zind_tour(root, assume_camera_height_m=1.6)[0]
    assert f.panos[0].center[2] == pytest.approx(1.6)
    with pytest.raises(InputError, match="no floor 'floor_09'"):
        load_zind_tour(root, floors=["floor_09"])
    data = json.loads((root / "zind_data.json").read_text())
    data["scale_meters_per_coordinate"]["floor_01"] = MPC
    pano = data["merger"]["floor_01"]["complete_room_01"]["partial_room_01"]["pano_1"]
    pano["layout_complete"]["doors"] = pano["layout_complete"]["doors"][:2]
    (root / "zind_data.json").write_text(json.dumps(data))
    with pytest.raises(InputError, match=r"complete_room_01.*doors: 2 entries, expected triplets"):
        load_zind_tour(root)
    del pano["floor_plan_transformation"]["rotation"]
    (root / "zind_data.json").write_text(json.dumps(data))
    with pytest.raises(InputError, match=r"pano_1.floor_plan_transformation.rotation: missing"):
        load_zind_tour(root)


def test_cli_writes_a_loadable_dataset(synth, tmp_path):
    from meshloc.cli import app
    from meshloc.datasets import Dataset
    from meshloc.meshes.io import load_dataset_scene

    root, floor = synth
    out = tmp_path / "ds"
    res = CliRunner().invoke(app, ["indoor", "zind", str(root), "--out", str(out)])
    assert res.exit_code == 0, res.output
    ds = Dataset.load(out)
    assert ds.validate() == []
    assert ds.info.kind == "indoor" and ds.info.crs is None and ds.info.origin == (0.0, 0.0, 0.0)
    assert [q.name for q in ds.queries] == [p.name for p in floor.panos]
    assert all(q.camera == Camera.equirectangular(64, 32) for q in ds.queries)
    for p in floor.panos:
        dt, dr = ds.gt[p.name].error(p.pose)
        assert dt < 1e-6 and dr < 1e-5
    scene = load_dataset_scene(out)
    assert np.array_equal(scene.face_labels, floor.scene.face_labels)
    assert np.allclose(scene.merged[0], floor.scene.merged[0], atol=1e-6)
    assert (out / "mesh" / "floor_01.glb").is_file() and (out / "topdown.png").stat().st_size > 10_000
    assert not any(f.is_symlink() for f in (out / "queries").iterdir())  # copied by default
    bad = CliRunner().invoke(app, ["indoor", "zind", str(tmp_path / "nothing"), "--out", str(out)])
    assert bad.exit_code == 2 and "zind_data.json: not found" in bad.output


# ---------------------------------------------------------------------------- the shared sample tour
@pytest.fixture(scope="module")
def tour():
    return load_zind_tour(TOUR)[0]


@needs_tour
def test_tour_panos_inside_their_rooms(tour):
    rooms = {r.room_id: Polygon(r.polygon) for r in tour.rooms}
    inside = [p for p in tour.panos if p.is_inside]
    assert len(inside) >= 20
    for p in inside:
        assert rooms[p.room_id].contains(Point(p.center[:2])), p.name
    # is_inside refers to the annotated partial room: with raw layouts the flag is exact
    raw = load_zind_tour(TOUR, layout="layout_raw")[0]
    polys = {r.room_id: Polygon(r.polygon) for r in raw.rooms}
    for p in raw.panos:
        assert polys[f"{p.room_id}.{p.partial_room_id}"].contains(Point(p.center[:2])) == p.is_inside, p.name
    assert all(1.0 < p.center[2] < 2.0 for p in tour.panos)  # camera height in metres
    assert all(2.0 < r.ceiling_height < 3.0 for r in tour.rooms)


@needs_tour
def test_tour_mesh_areas_and_labels(tour):
    scene = tour.scene
    assert scene.crs is None and np.all(scene.origin == 0)
    assert set(np.unique(scene.face_labels)) == {FLOOR, CEILING, WALL, DOOR, WINDOW, OPENING}
    assert tour.warnings == []
    for room, part in zip(tour.rooms, scene.parts):
        v = part.vertices.astype(np.float64)[part.faces]
        a = np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1) / 2
        holes = sum(Polygon(h).area for h in room.internal)
        area = Polygon(room.polygon).area - holes
        assert a[(part.face_labels == CEILING)].sum() == pytest.approx(area, rel=1e-5)
        flat = (part.face_labels == FLOOR) & np.array([Polygon(room.polygon).buffer(1e-4).contains(Point(*c[:2]))
                                                        for c in v.mean(1)])
        assert a[flat].sum() == pytest.approx(area, rel=1e-5)
        # walls (room outline and free-standing internal pieces) face into the free space
        walls = part.face_labels == WALL
        c = v[walls].mean(1)
        nrm = np.cross(v[walls, 1] - v[walls, 0], v[walls, 2] - v[walls, 0])
        step = c[:, :2] + 0.01 * nrm[:, :2] / np.linalg.norm(nrm, axis=1, keepdims=True)
        free = Polygon(room.polygon).difference(Polygon(room.internal[0])) if room.internal else Polygon(room.polygon)
        assert all(free.contains(Point(*q)) for q in step), room.room_id
    assert any(r.internal for r in tour.rooms)
    # the merged living area: 44 m^2 as the floor plan's "15'10 x 14'2" living room plus kitchen etc.
    assert 30 < max(r.area for r in tour.rooms) < 60


@needs_tour
def test_tour_projection_matches_zind_pano_model(tour):
    data = json.loads((TOUR / "zind_data.json").read_text())
    mpc = data["scale_meters_per_coordinate"]["floor_01"]
    m = data["merger"]["floor_01"]
    for pano in tour.panos:
        p = m[pano.room_id][pano.partial_room_id][pano.pano_id]
        loc = layout_corners_local(p, "layout_raw")
        ref = zind_pixel(loc, pano.camera.width)
        ours = our_pixel(pano, local_to_world_xyz(loc, p, mpc))
        assert np.abs(wrap_dx(ours[:, 0], ref[:, 0], pano.camera.width)).max() < 0.6
        assert np.abs(ours[:, 1] - ref[:, 1]).max() < 0.6


def floor_boundary_rows(label: np.ndarray) -> np.ndarray:
    """Per column, the top row of the floor run that reaches the bottom of the panorama."""
    H = label.shape[0]
    not_floor = label != FLOOR
    last = H - 1 - np.argmax(not_floor[::-1], axis=0)  # lowest non-floor row
    return np.where(not_floor.any(axis=0), last + 1, H)


def edge_strength(image_bgr: np.ndarray, width: int, height: int) -> np.ndarray:
    import cv2

    g = cv2.cvtColor(cv2.resize(image_bgr, (width, height), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2GRAY)
    g = cv2.GaussianBlur(g.astype(np.float32), (0, 0), 1.0)
    return np.abs(cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3))


def boundary_score(E: np.ndarray, rows: np.ndarray, col_shift: int = 0, row_shift: int = 0) -> float:
    """Median vertical-edge strength along a predicted floor boundary (below the horizon)."""
    H, W = E.shape
    r = np.roll(rows, col_shift) + row_shift
    ok = (r > H // 2) & (r < H - 1)
    return float(np.median(E[r[ok], np.arange(W)[ok]])) if ok.sum() > W // 4 else 0.0


@needs_tour
def test_rendered_floor_boundary_matches_real_panoramas(tour):
    """Render labels at each GT pose; the floor/wall boundary must sit on the real image's edge.

    A level panorama's yaw is a circular column shift, so the score is scanned over yaw
    offsets of -30..30 deg (and against the mirror image, i.e. the wrong handedness, and
    boundaries 6 rows up/down); the GT pose has to win for most panoramas.
    """
    import cv2

    import renderers
    import renderers.embree_backend  # noqa: F401 - a broken backend must fail here, not skip
    W, H = 512, 256
    cam = Camera.equirectangular(W, H)
    shifts = np.arange(-43, 44)  # columns, 0.70 deg each: -30..30 deg
    far = int(round(15 * W / 360))
    best_deg, beats_yaw15, beats_mirror, beats_rows = [], [], [], []
    with renderers.create("embree", tour.scene) as r:
        for p in tour.panos:
            rows = floor_boundary_rows(r.render(cam, p.pose).label)
            E = edge_strength(cv2.imread(str(p.image_path)), W, H)
            scores = [boundary_score(E, rows, int(s)) for s in shifts]
            best_deg.append(shifts[int(np.argmax(scores))] * 360 / W)
            gt = boundary_score(E, rows)
            beats_yaw15.append(gt > max(boundary_score(E, rows, s) for s in (-far, far)))
            beats_mirror.append(gt > boundary_score(E, np.roll(rows[::-1], 1)))
            beats_rows.append(gt > max(boundary_score(E, rows, row_shift=d) for d in (-6, 6)))
    best = np.abs(np.array(best_deg))
    report = f"best yaw offsets {np.round(best_deg, 1).tolist()}"
    # no yaw bias: the edge score peaks within a few degrees of the annotated heading
    assert np.median(best) <= 2.0, report
    assert np.mean(best <= 5.0) >= 0.8, report
    assert abs(np.median(best_deg)) <= 1.5, report
    assert np.mean(beats_yaw15) >= 0.85, report
    assert np.mean(beats_mirror) >= 0.8, report  # the handedness (mirrored floor plan would lose)
    assert np.mean(beats_rows) >= 0.75, report  # heights: camera height, metric scale


@needs_tour
def test_topdown_png(tour, tmp_path):
    import cv2

    out = plot_floor(tour, tmp_path / "top.png")
    img = cv2.imread(str(out))
    assert img is not None and img.shape[1] > 800 and img.shape[0] > 400

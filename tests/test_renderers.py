"""Rendering backends against analytic scenes and against each other.

The reference is an independent float64 ray caster for axis-aligned rectangles and boxes
(written here), so depth, masks, labels and texture colours are checked against geometry,
not against another backend. Each renderer is built once per module (llvmpipe is slow).
"""

from __future__ import annotations

import numpy as np
import pytest

import renderers
from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.geometry.scene import MeshPart, MeshScene
from renderers._common import AMBIENT, clip_planes, gl_projection, gl_view
from renderers.raycast import open3d_available

# open3d-cpu loads the system's libusb-1.0 (Debian: libusb-1.0-0, which .ci/run installs); where it
# cannot load, its backend is left out of these tests and test_open3d_loads says so.
BACKENDS = ["embree", *(["open3d"] if open3d_available() else []), "moderngl", "pyrender"]
PAIRS = [(a, b) for i, a in enumerate(BACKENDS) for b in BACKENDS[i + 1:]]


def test_open3d_loads():
    if not open3d_available():
        pytest.skip("open3d does not import here (open3d-cpu needs libusb-1.0: apt install libusb-1.0-0); "
                    "the open3d backend is not tested")
    assert "open3d" in BACKENDS


# ----------------------------------------------------------------------------- geometry
def grid(origin, ax_u, ax_v, nu, nv):
    """Vertices, faces and (s, t) in [0, 1] of a planar grid origin + s ax_u + t ax_v."""
    s, t = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1))
    V = np.asarray(origin) + s.reshape(-1, 1) * np.asarray(ax_u) + t.reshape(-1, 1) * np.asarray(ax_v)
    idx = np.arange(s.size).reshape(nv + 1, nu + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    F = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    return V, F, np.stack([s.ravel(), t.ravel()], 1)


def box(lo, hi, n):
    """Closed axis-aligned box made of six n x n grids."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    e = hi - lo
    X, Y, Z = np.diag(e)
    sides = [(lo, Y, Z), (lo + X, Y, Z), (lo, X, Z), (lo + Y, X, Z), (lo, X, Y), (lo + Z, X, Y)]
    Vs, Fs, base = [], [], 0
    for o, u, v in sides:
        V, F, _ = grid(o, u, v, n, n)
        Vs.append(V)
        Fs.append(F + base)
        base += len(V)
    return np.concatenate(Vs), np.concatenate(Fs)


def hit_rect(o, d, axis, c, lo, hi):
    """Ray parameter of the axis-aligned rectangle {x_axis = c, lo <= other <= hi} (inf = miss)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (c - o[..., axis]) / d[..., axis]
    p = o + t[..., None] * d
    others = [k for k in range(3) if k != axis]
    inside = np.all([(p[..., k] >= lo[i]) & (p[..., k] <= hi[i]) for i, k in enumerate(others)], axis=0)
    return np.where(np.isfinite(t) & (t > 1e-9) & inside, t, np.inf)


def hit_box(o, d, lo, hi, inside=False):
    """Entry (camera outside) or exit (camera inside) parameter of an axis-aligned box."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (np.asarray(lo) - o) / d
        t2 = (np.asarray(hi) - o) / d
    tn = np.nanmax(np.minimum(t1, t2), axis=-1)
    tf = np.nanmin(np.maximum(t1, t2), axis=-1)
    t = tf if inside else tn
    return np.where((tf >= tn) & (t > 1e-9), t, np.inf)


# ----------------------------------------------------------------------------- scene A
GROUND = dict(axis=2, c=0.0, lo=(-10, -10), hi=(10, 10))
BOX_LO, BOX_HI = (-2.2, 1.0, 0.0), (-0.8, 2.4, 1.3)
BOARD = dict(axis=1, c=6.0, lo=(-1.0, 0.2), hi=(4.0, 3.2))  # x and z extent
TEX_W, TEX_H = 256, 128


def board_texture():
    """R = column, G = 2 * row: linear ramps, so bilinear sampling is exact."""
    tex = np.zeros((TEX_H, TEX_W, 3), np.uint8)
    tex[..., 0] = np.arange(TEX_W)[None, :]
    tex[..., 1] = 2 * np.arange(TEX_H)[:, None]
    tex[..., 2] = 90
    return tex


def scene_a(labels=True):
    gv, gf, _ = grid((-10, -10, 0), (20, 0, 0), (0, 20, 0), 24, 24)
    gcol = np.stack([128 + 100 * np.sin(gv[:, 0] / 3), 128 + 100 * np.cos(gv[:, 1] / 4),
                     np.full(len(gv), 60)], 1).astype(np.uint8)
    bv, bf = box(BOX_LO, BOX_HI, 6)
    rng = np.random.default_rng(1)
    bcol = rng.integers(0, 256, (len(bf), 3), dtype=np.uint8)
    w, h = BOARD["hi"][0] - BOARD["lo"][0], BOARD["hi"][1] - BOARD["lo"][1]
    wv, wf, wuv = grid((BOARD["lo"][0], 6.0, BOARD["lo"][1]), (w, 0, 0), (0, 0, h), 30, 18)
    return MeshScene([
        MeshPart("ground", gv, gf, colors=gcol, face_labels=np.zeros(len(gf)) if labels else None),
        MeshPart("box", bv, bf, face_colors=bcol, face_labels=np.full(len(bf), 6) if labels else None),
        MeshPart("board", wv, wf, uv=wuv, texture=board_texture()),
    ])


def analytic_a(o, d):
    """(t, object index 0 ground / 1 box / 2 board / -1 miss) for rays of scene A."""
    ts = np.stack([hit_rect(o, d, **GROUND), hit_box(o, d, BOX_LO, BOX_HI), hit_rect(o, d, **BOARD)], -1)
    obj = np.argmin(ts, axis=-1)
    t = np.min(ts, axis=-1)
    return t, np.where(np.isfinite(t), obj, -1)


CAM = Camera.pinhole(640, 480, 500.0, cx=318.3, cy=243.9)
POSE_FRONT = Pose.look_at([0.7, -2.0, 1.6], [0.7, 6.0, 1.6])  # board exactly 8 m ahead
POSE_OBLIQUE = Pose.look_at([6.0, -7.0, 5.0], [-1.0, 2.0, 0.6])
CAM_OPENCV = Camera("OPENCV", 320, 240, (250.0, 252.0, 161.2, 118.7, -0.28, 0.07, 0.0012, -0.0008))


def part_of(scene, face_id):
    offs = np.array([p.face_offset for p in scene.parts] + [scene.n_faces])
    return np.where(face_id >= 0, np.searchsorted(offs, face_id, side="right") - 1, -1)


def reference(camera, pose, analytic):
    """Analytic (depth, object) image: z-depth for pinhole rays (z = 1), distance for unit rays."""
    rays = camera.rays()
    if camera.is_panorama:
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    t, obj = analytic(pose.center, rays @ pose.R)
    return np.where(obj >= 0, t, 0.0), obj


def iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


@pytest.fixture(scope="module")
def sa():
    return scene_a()


@pytest.fixture(scope="module")
def rend_a(sa):
    rs = {name: renderers.create(name, sa) for name in BACKENDS}
    yield rs
    for r in rs.values():
        r.close()


@pytest.fixture(scope="module")
def out_a(rend_a):
    """Every backend at both 640x480 views and the distorted view, rendered once."""
    views = {"front": (CAM, POSE_FRONT), "oblique": (CAM, POSE_OBLIQUE), "opencv": (CAM_OPENCV, POSE_OBLIQUE)}
    return {(b, v): rend_a[b].render(c, p) for b in BACKENDS for v, (c, p) in views.items()}


# ----------------------------------------------------------------------------- helpers
def test_gl_projection_matches_camera_project():
    rng = np.random.default_rng(0)
    pose = Pose.look_at([1.0, 2.0, 3.0], [4.0, -1.0, 0.5])
    pts = pose.center + rng.normal(size=(500, 3)) * 3 + pose.forward * 8
    near, far = 0.5, 40.0
    clip = np.c_[pts, np.ones(len(pts))] @ (gl_projection(CAM, near, far) @ gl_view(pose)).T
    ndc = clip[:, :3] / clip[:, 3:]
    uv_gl = np.stack([(ndc[:, 0] + 1) / 2 * CAM.width, (1 - ndc[:, 1]) / 2 * CAM.height], 1)
    uv, valid = CAM.project(pose.transform(pts))
    z = pose.transform(pts)[:, 2]
    assert valid.sum() > 50
    np.testing.assert_allclose(uv_gl[z > 0], uv[z > 0], atol=1e-9)
    # the depth range maps to [-1, 1] at the planes
    for zz, want in ((near, -1.0), (far, 1.0)):
        c = gl_projection(CAM, near, far) @ np.array([0, 0, -zz, 1.0])
        assert c[2] / c[3] == pytest.approx(want, abs=1e-12)


def test_clip_planes_enclose_visible_box_points(sa):
    rng = np.random.default_rng(2)
    lo, hi = sa.bounds
    pts = lo + rng.random((20000, 3)) * (hi - lo)
    for pose in (POSE_FRONT, POSE_OBLIQUE):
        near, far = clip_planes(CAM, pose, sa.bounds)
        _, vis = CAM.project(pose.transform(pts))
        z = pose.transform(pts)[vis, 2]
        assert vis.sum() > 100 and z.min() >= near and z.max() <= far
    assert clip_planes(CAM, Pose.look_at([0, -20, 1], [0, -40, 1]), sa.bounds) is None  # box behind


def test_face_id_colour_code_roundtrip():
    import renderers.pyrender_backend as pyr  # in-repo, over a hard dependency: imported, never skipped
    ids = np.array([0, 1, 254, 255, 256, 65535, 65536, 2**24 - 2])
    assert np.array_equal(pyr.decode_ids(pyr.encode_ids(ids)), ids)
    assert pyr.decode_ids(np.zeros((1, 3), np.uint8))[0] == -1


def test_raycaster_ground_heights(sa):
    from renderers.raycast import RayCaster

    rc = RayCaster(sa)
    xy = np.array([[5.0, -5.0], [-1.5, 1.7], [11.0, 0.0], [0.0, 0.0]])
    o = np.c_[xy, np.full(len(xy), 50.0)]
    dist, fid = rc.cast(o, np.tile([0.0, 0.0, -7.0], (len(xy), 1)))  # non-unit direction
    np.testing.assert_allclose(dist[[0, 1, 3]], [50.0, 50.0 - BOX_HI[2], 50.0], atol=1e-5)
    assert dist[2] == np.inf and fid[2] == -1
    assert part_of(sa, fid[[0, 1, 3]]).tolist() == [0, 1, 0]
    assert fid.dtype == np.int64 and dist.dtype == np.float64


# ----------------------------------------------------------------------------- pinhole
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("view", ["front", "oblique"])
def test_depth_matches_analytic(sa, out_a, backend, view):
    res = out_a[(backend, view)]
    ref, obj = reference(CAM, POSE_FRONT if view == "front" else POSE_OBLIQUE, analytic_a)
    same = part_of(sa, res.face_id) == obj
    assert same.mean() > 0.995
    m = same & (obj >= 0)
    assert m.sum() > 0.3 * m.size
    assert np.abs(res.depth[m] - ref[m]).max() < 0.01
    assert res.depth.dtype == np.float32 and np.all(res.depth[~res.mask] == 0)
    assert np.array_equal(res.mask, res.face_id >= 0)


def test_pyrender_depth_buffer_alone_within_1cm(sa):
    """Without the plane refinement, pyrender's own depth (tight near/far) is still < 1 cm."""
    with renderers.create("pyrender", sa, exact_depth=False) as r:
        res = r.render(CAM, POSE_OBLIQUE)
    ref, obj = reference(CAM, POSE_OBLIQUE, analytic_a)
    m = (part_of(sa, res.face_id) == obj) & (obj >= 0)
    assert m.mean() > 0.3
    err = np.abs(res.depth[m] - ref[m])
    assert err.max() < 0.01 and err.max() > 0  # really the depth buffer, not the exact plane


@pytest.mark.parametrize("a,b", PAIRS)
@pytest.mark.parametrize("view", ["front", "oblique", "opencv"])
def test_backends_agree_on_mask_and_face_ids(out_a, a, b, view):
    A, B = out_a[(a, view)], out_a[(b, view)]
    assert iou(A.mask, B.mask) > 0.99
    both = A.mask | B.mask
    assert (A.face_id == B.face_id)[both].mean() > 0.99


@pytest.mark.parametrize("a,b", PAIRS)
def test_backends_agree_on_colour(out_a, a, b):
    A, B = out_a[(a, "oblique")], out_a[(b, "oblique")]
    same = A.face_id == B.face_id
    diff = np.abs(A.rgb.astype(int) - B.rgb.astype(int))[same & A.mask]
    assert diff.mean() < 2.0 and np.percentile(diff, 99) <= 12


@pytest.mark.parametrize("backend", BACKENDS)
def test_texture_colour_and_orientation(sa, out_a, backend):
    """Board pixels show the texture at the analytic uv (v up: the top of the board is row 0)."""
    res = out_a[(backend, "front")]
    rays = CAM.rays() @ POSE_FRONT.R
    t = hit_rect(POSE_FRONT.center, rays, **BOARD)
    p = POSE_FRONT.center + t[..., None] * rays
    u = (p[..., 0] - BOARD["lo"][0]) / (BOARD["hi"][0] - BOARD["lo"][0])
    v = (p[..., 2] - BOARD["lo"][1]) / (BOARD["hi"][1] - BOARD["lo"][1])
    m = (part_of(sa, res.face_id) == 2) & (u > 0.02) & (u < 0.98) & (v > 0.03) & (v < 0.97)
    assert m.sum() > 20000
    want_r = u * TEX_W - 0.5
    want_g = 2 * ((1 - v) * TEX_H - 0.5)
    assert np.abs(res.rgb[..., 0][m] - want_r[m]).max() < 2.5
    assert np.abs(res.rgb[..., 1][m] - want_g[m]).max() < 3.5


@pytest.mark.parametrize("backend", BACKENDS)
def test_face_colours_exact_and_labels(sa, out_a, backend):
    res = out_a[(backend, "oblique")]
    box = sa.parts[1]
    on_box = part_of(sa, res.face_id) == 1
    assert on_box.sum() > 2000
    want = box.face_colors[res.face_id[on_box] - box.face_offset]
    assert (res.rgb[on_box] == want).all(axis=1).mean() > 0.999
    # labels: ground 0, box 6, board has none (-1), misses -1 - against the analytic objects
    _, obj = reference(CAM, POSE_OBLIQUE, analytic_a)
    want_label = np.choose(obj + 1, [-1, 0, 6, -1])
    assert res.label is not None and res.label.dtype == np.int32
    assert (res.label == want_label).mean() > 0.995
    assert np.array_equal(res.label[res.mask], sa.face_labels[res.face_id[res.mask]])


@pytest.mark.parametrize("backend", BACKENDS)
def test_lit_differs_from_albedo_by_headlight_lambert(sa, rend_a, out_a, backend):
    r = rend_a[backend]
    r.lighting = "lit"
    try:
        lit = r.render(CAM, POSE_OBLIQUE)
    finally:
        r.lighting = "albedo"
    alb = out_a[(backend, "oblique")]
    assert np.array_equal(lit.face_id, alb.face_id)
    ground = part_of(sa, alb.face_id) == 0
    d = CAM.rays() @ POSE_OBLIQUE.R
    shade = AMBIENT + (1 - AMBIENT) * np.abs(d[..., 2]) / np.linalg.norm(d, axis=-1)
    want = alb.rgb[ground].astype(float) * shade[ground][:, None]
    assert np.abs(lit.rgb[ground] - want).max() <= 1.0
    assert np.abs(lit.rgb.astype(int) - alb.rgb).mean() > 10


@pytest.mark.parametrize("backend", BACKENDS)
def test_distorted_camera_depth_consistent_with_unproject(sa, out_a, backend):
    """Depth of an OPENCV view is z-depth along the exact (distorted) pixel ray."""
    res = out_a[(backend, "opencv")]
    pts = res.points_world(CAM_OPENCV, POSE_OBLIQUE)  # unproject(uv) * depth -> world
    ref, obj = reference(CAM_OPENCV, POSE_OBLIQUE, analytic_a)
    same = part_of(sa, res.face_id) == obj
    assert same.mean() > 0.99
    m = same & (obj >= 0)
    assert m.mean() > 0.3
    assert np.abs(res.depth[m] - ref[m]).max() < 0.01
    # the lifted points lie on their surfaces: ground points at z = 0
    g = m & (obj == 0)
    assert np.abs(pts[g][:, 2]).max() < 0.01
    # the distortion is strong enough to matter: the pinhole equivalent sees other faces
    pin = renderers.create("embree", sa).render(CAM_OPENCV.pinhole_equivalent(), POSE_OBLIQUE)
    assert (pin.face_id != res.face_id).mean() > 0.3


# ----------------------------------------------------------------------------- panorama
ROOM_LO, ROOM_HI = np.array([-6.0, -7.0, -4.0]), np.array([6.0, 7.0, 4.5])
PANO = Camera.equirectangular(512, 256)
PANO_POSE = Pose.from_yaw_pitch([0.3, -0.4, 0.2], 30.0, 0.0)
MARKER_DIRS = [(0, 0), (45, 10), (120, -30), (-90, 60), (150, -70), (-150, 20), (-30, -45)]  # lon, lat deg
MARKER_DIST, MARKER_HALF = 3.5, 0.25


def marker_centres():
    out = []
    for lon, lat in MARKER_DIRS:
        lo, la = np.radians([lon, lat])
        d_cam = np.array([np.cos(la) * np.sin(lo), -np.sin(la), np.cos(la) * np.cos(lo)])
        out.append(PANO_POSE.center + MARKER_DIST * (PANO_POSE.R.T @ d_cam))
    return np.array(out)


def scene_room():
    parts = []
    walls = [  # (origin, u, v, label)
        ((ROOM_LO[0], ROOM_LO[1], ROOM_LO[2]), (12, 0, 0), (0, 14, 0), 0),  # floor
        ((ROOM_LO[0], ROOM_LO[1], ROOM_HI[2]), (12, 0, 0), (0, 14, 0), 1),  # ceiling
        ((ROOM_LO[0], ROOM_LO[1], ROOM_LO[2]), (12, 0, 0), (0, 0, 8.5), 2),
        ((ROOM_LO[0], ROOM_HI[1], ROOM_LO[2]), (12, 0, 0), (0, 0, 8.5), 2),
        ((ROOM_LO[0], ROOM_LO[1], ROOM_LO[2]), (0, 14, 0), (0, 0, 8.5), 2),
        ((ROOM_HI[0], ROOM_LO[1], ROOM_LO[2]), (0, 14, 0), (0, 0, 8.5), 2),
    ]
    for k, (o, u, v, lab) in enumerate(walls):
        V, F, st = grid(o, u, v, 10, 10)
        col = np.stack([40 + 200 * st[:, 0], 40 + 200 * st[:, 1], np.full(len(V), 30 * k)], 1).astype(np.uint8)
        parts.append(MeshPart(f"wall{k}", V, F, colors=col, face_labels=np.full(len(F), lab)))
    for k, c in enumerate(marker_centres()):
        V, F = box(c - MARKER_HALF, c + MARKER_HALF, 2)
        parts.append(MeshPart(f"marker{k}", V, F, face_colors=np.full((len(F), 3), 255, np.uint8),
                              face_labels=np.full(len(F), 6)))
    return MeshScene(parts)


def analytic_room(o, d):
    """(t, object: 0 room / 1 + k marker k) for rays from inside the room."""
    ts = [hit_box(o, d, ROOM_LO, ROOM_HI, inside=True)]
    ts += [hit_box(o, d, c - MARKER_HALF, c + MARKER_HALF) for c in marker_centres()]
    ts = np.stack(ts, -1)
    return ts.min(-1), np.argmin(ts, -1)


@pytest.fixture(scope="module")
def sroom():
    return scene_room()


@pytest.fixture(scope="module")
def out_room(sroom):
    out = {}
    for name in BACKENDS:
        with renderers.create(name, sroom) as r:
            out[name] = r.render(PANO, PANO_POSE)
    return out


def room_object(scene, face_id):
    return np.maximum(part_of(scene, face_id) - 5, 0)  # walls 0..5 -> 0, marker k -> k + 1


@pytest.mark.parametrize("backend", BACKENDS)
def test_equirect_markers_at_expected_pixels(sroom, out_room, backend):
    res = out_room[backend]
    assert res.mask.all()  # closed room
    obj = room_object(sroom, res.face_id)
    uv_want, _ = PANO.project(PANO_POSE.transform(marker_centres()))
    for k in range(len(MARKER_DIRS)):
        ii, jj = np.nonzero(obj == k + 1)
        assert len(ii) > 40, f"marker {k} not visible"
        uv = np.array([jj.mean() + 0.5, ii.mean() + 0.5])
        assert np.abs(uv - uv_want[k]).max() < 1.5, (k, uv, uv_want[k])


@pytest.mark.parametrize("backend", BACKENDS)
def test_equirect_depth_is_ray_distance(sroom, out_room, backend):
    res = out_room[backend]
    ref, obj = reference(PANO, PANO_POSE, analytic_room)
    same = room_object(sroom, res.face_id) == obj
    assert same.mean() > 0.995
    assert np.abs(res.depth[same] - ref[same]).max() < 0.01
    # it is the distance, not the z-depth: points lifted along unit rays land on the room box
    pts = res.points_world(PANO, PANO_POSE)[same & (obj == 0)]
    on_wall = np.min(np.abs(np.concatenate([pts - ROOM_LO, pts - ROOM_HI], 1)), axis=1)
    assert on_wall.max() < 0.01
    # labels of the room: floor 0 / ceiling 1 / walls 2 / markers 6, from the analytic hit
    unit = PANO.rays() @ PANO_POSE.R  # camera rays are unit for panoramas
    p = PANO_POSE.center + ref[..., None] * unit
    want = np.where(obj > 0, 6, np.where(np.abs(p[..., 2] - ROOM_LO[2]) < 1e-6, 0,
                                         np.where(np.abs(p[..., 2] - ROOM_HI[2]) < 1e-6, 1, 2)))
    assert (res.label == want).mean() > 0.99


@pytest.mark.parametrize("a,b", PAIRS)
def test_equirect_backends_agree(out_room, a, b):
    A, B = out_room[a], out_room[b]
    assert (A.face_id == B.face_id).mean() > 0.98  # nearest cube-face sampling vs exact rays
    assert np.abs(A.rgb.astype(int) - B.rgb.astype(int)).mean() < 3


# ----------------------------------------------------------------------------- misc
@pytest.mark.parametrize("backend", BACKENDS)
def test_unlabelled_scene_gives_no_label_and_misses_are_empty(backend):
    tri = MeshScene([MeshPart("tri", [[-1, 4, -1], [1, 4, -1], [0, 4, 1]], [[0, 1, 2]], colors=np.full((3, 3), 200))])
    cam = Camera.pinhole(64, 48, 40.0)
    with renderers.create(backend, tri) as r:
        res = r.render(cam, Pose.look_at([0, 0, 0], [0, 1, 0]))
        away = r.render(cam, Pose.look_at([0, 0, 0], [0, -1, 0]))
    assert res.label is None
    assert 0.03 < res.mask.mean() < 0.5 and np.allclose(res.depth[res.mask], 4.0, atol=1e-4)
    assert (res.rgb[res.mask] == 200).all() and (res.rgb[~res.mask] == 0).all()
    assert not away.mask.any() and (away.face_id == -1).all() and (away.depth == 0).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_close_twice_is_safe(backend):
    cam = CAM.scaled(80)
    r = renderers.create(backend, scene_a())
    before = r.render(cam, POSE_OBLIQUE)
    r.close()
    r.close()
    if backend in ("embree", "open3d"):
        # no GL context: close releases nothing and the ray caster keeps working
        after = r.render(cam, POSE_OBLIQUE)
        assert before.mask.any() and np.array_equal(after.face_id, before.face_id)
    else:
        # the GL objects are gone: a render names the closed renderer instead of touching freed GL state
        with pytest.raises(RuntimeError, match=f"this {backend} renderer is closed"):
            r.render(cam, POSE_OBLIQUE)


def _face_ids_in_worker(backend: str) -> np.ndarray:
    with renderers.create(backend, scene_a()) as r:
        return r.render(CAM.scaled(160), POSE_OBLIQUE).face_id


def test_renderers_build_and_render_in_spawned_worker(rend_a):
    """Renderers are made inside the worker (no GL state crosses the process boundary)."""
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(1) as pool:
        child = pool.map(_face_ids_in_worker, BACKENDS)
    for backend, ids in zip(BACKENDS, child):
        here = rend_a[backend].render(CAM.scaled(160), POSE_OBLIQUE).face_id
        assert (ids >= 0).mean() > 0.3 and (ids == here).mean() > 0.999

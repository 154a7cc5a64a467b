"""Panoramic queries: exact faces, strips, coarse search, recall, rig files, the pose wrapper,
and the forward/backward street (coarse vs coarse+fine) and end-to-end pose on generated data."""

from __future__ import annotations

import re

import numpy as np
import pytest

from meshloc.geometry.camera import Camera
from meshloc.datasets.rig import Rig, RigCamera, read_rigs, write_rigs
from meshloc.errors import InputError
from meshloc.features import Features, Matches
from meshloc.localization.refine import RefineConfig
from meshloc.panoramic import (CandidateScore, FaceLayout, FaceSampler, PanoramaIndex, compose_panorama,
                               estimate_pose, face_to_pano, make_face, merge_rankings, pano_to_face,
                               positives_by_distance, positives_by_frames, recall_at_n, resample_face)
from meshloc.panoramic.faces import face_rotation
from meshloc.panoramic.fine import FacePair, QueryView, QueryViews
from meshloc.panoramic.verify import VERIFY_FAILED, RenderCheckConfig, RenderChecker
from meshloc.geometry.pose import Pose
from meshloc.retrieval.strip import StripSpec, panorama_strip


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """XFeat on a shared 2-core machine: one thread is ~30x faster than two fighting for it."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return Pose.from_qt(q / np.linalg.norm(q), np.zeros(3)).R


def _direction_field(d: np.ndarray) -> np.ndarray:
    """A smooth float image value per unit direction, with enough structure to see half a pixel."""
    lon = np.arctan2(d[..., 0], d[..., 2])
    lat = np.arcsin(np.clip(-d[..., 1], -1, 1))
    return np.stack([100 * np.sin(3 * lon) * np.cos(lat), 80 * d[..., 1] + 40 * np.cos(5 * lon) * np.cos(lat) ** 2,
                     60 * d[..., 0] * d[..., 2]], axis=-1).astype(np.float32)


def _analytic_panorama(cam: Camera) -> np.ndarray:
    rays = cam.rays()
    return _direction_field(rays / np.linalg.norm(rays, axis=-1, keepdims=True))


# ---------------------------------------------------------------------------- faces
@pytest.mark.parametrize("layout", [FaceLayout(4, 90.0), FaceLayout(6, 75.0, size=200, pitch_deg=20.0, yaw0_deg=15.0)])
def test_face_split_is_exact(layout):
    rng = np.random.default_rng(0)
    pano = Camera.equirectangular(1024)
    pano_pose = Pose(_random_rotation(rng), rng.normal(size=3))
    X = pano_pose.center + rng.normal(size=(4000, 3)) * 8
    uv_pano, _ = pano.project(pano_pose.transform(X))
    seen = np.zeros(len(X), bool)
    for face in layout.faces(pano):
        # the face camera is an independent pinhole: project the world points into it directly
        uv_face, vis = face.camera.project(face.pose(pano_pose).transform(X))
        got, valid = pano_to_face(uv_pano, face, pano)
        assert np.array_equal(valid, vis)
        assert vis.sum() > 100
        assert np.abs(got[vis] - uv_face[vis]).max() < 1e-6  # requirement: < 0.5 px
        back = face_to_pano(uv_face[vis], face, pano)
        du = np.abs(back[:, 0] - uv_pano[vis, 0])
        assert np.minimum(du, pano.width - du).max() < 1e-6 and np.abs(back[:, 1] - uv_pano[vis, 1]).max() < 1e-6
        # the face's optical axis is the panorama direction at (yaw, pitch)
        y, p = np.radians([face.yaw_deg, face.pitch_deg])
        axis_pano = np.array([np.sin(y) * np.cos(p), -np.sin(p), np.cos(y) * np.cos(p)])
        assert np.allclose(face.pose(pano_pose).forward, pano_pose.R.T @ axis_pano)
        seen |= vis
    if layout.n == 4:  # the four 90-degree faces see every direction within 45 degrees of the horizon
        d = pano_pose.transform(X)
        band = np.abs(np.arcsin(-d[:, 1] / np.linalg.norm(d, axis=1))) < np.radians(35)
        assert seen[band].all()


@pytest.mark.parametrize("yaw,pitch", [(0.0, 0.0), (180.0, 0.0), (123.0, 10.0), (30.0, 80.0), (250.0, -85.0)])
def test_face_resampling_uses_the_exact_mapping(yaw, pitch):
    """Face pixels equal the analytic field at their own rays, also across the seam (yaw 180)
    and over the poles; half a pixel of error in the mapping would be clearly visible."""
    pano = Camera.equirectangular(512)
    img = _analytic_panorama(pano)
    face = make_face(Camera.from_fov(96, 96, 80.0), yaw, pitch)
    got = resample_face(img, pano, face)
    rays = face.camera.rays() @ face.cam_from_pano.R  # face rays in the panorama frame
    want = _direction_field(rays / np.linalg.norm(rays, axis=-1, keepdims=True))
    err = np.abs(got - want)
    # a mapping off by half a panorama pixel in longitude
    shifted = make_face(face.camera, yaw + 0.5 * 360 / pano.width, pitch)
    err_shift = np.abs(resample_face(img, pano, shifted) - want)
    assert err.max() < 0.6, err.max()
    assert err.mean() < 0.1 * err_shift.mean()


def test_face_resampling_matches_a_direct_render():
    """The renderer's own pinhole rays (an independent implementation) agree with the resampled
    face better than with the face turned by half a panorama pixel either way."""
    import cv2

    import renderers
    from meshloc.synth.primitives import example_scene

    pano = Camera.equirectangular(512)
    pose = Pose.from_yaw_pitch([1.0, -14.0, 1.6], 30.0)

    def blur(x):  # both images are point-sampled: compare them above the aliasing
        return cv2.GaussianBlur(x.astype(np.float32), (0, 0), 2.0)

    with renderers.create("embree", example_scene()) as r:
        rgb = r.render(pano, pose).rgb
        sampler = FaceSampler(pano, FaceLayout(4, 90.0))
        for face, im in zip(sampler.faces(), sampler.resample(rgb, sampler.faces())):
            def err(d_px: float) -> float:
                f = make_face(face.camera, face.yaw_deg + d_px * 360 / pano.width)
                return float(np.abs(blur(im) - blur(r.render(f.camera, f.pose(pose)).rgb)).mean())
            assert err(0.0) < min(err(-0.5), err(0.5))


def test_compose_panorama_inverts_the_face_split():
    pano = Camera.equirectangular(512)
    img = _analytic_panorama(pano)
    sampler = FaceSampler(pano, FaceLayout(4, 100.0))
    faces = sampler.faces()
    ims = sampler.resample(img, faces)
    back, cover = compose_panorama(ims, [f.camera for f in faces], [f.cam_from_pano for f in faces], pano)
    rows = slice(pano.height // 4 + 8, 3 * pano.height // 4 - 8)  # within +/- 40 degrees
    assert cover[rows].all() and not cover[:4].all()
    assert np.abs(back[rows] - img[rows]).max() < 1.5


# ---------------------------------------------------------------------------- strips + coarse index
@pytest.mark.parametrize("projection", ["equirect", "cylindrical"])
def test_strip_samples_the_band_and_wraps_the_seam(projection):
    pano = Camera.equirectangular(512)
    img = _analytic_panorama(pano)
    spec = StripSpec(projection=projection, width=512, elev_min_deg=-30, elev_max_deg=40, seam="wrap", wrap_deg=45)
    strip = panorama_strip(img, pano, spec)
    assert strip.shape[:2] == (spec.height, spec.width + 2 * spec.pad) == spec.input_size[::-1]
    assert strip.shape[1] % 8 == 0 and strip.shape[0] % 8 == 0
    e = spec.elevations_deg()
    assert e[0] < 40 and e[-1] > -30 and np.all(np.diff(e) < 0)
    if projection == "cylindrical":  # rows uniform in tan(elevation)
        assert np.allclose(np.diff(np.tan(np.radians(e))), np.diff(np.tan(np.radians(e)))[0])
    lon = np.radians(((np.arange(strip.shape[1]) - spec.pad + 0.5) / spec.width - 0.5) * 360)
    lat = np.radians(e)
    d = np.stack(np.broadcast_arrays(np.cos(lat)[:, None] * np.sin(lon)[None], -np.sin(lat)[:, None],
                                     np.cos(lat)[:, None] * np.cos(lon)[None]), axis=-1)
    assert np.abs(strip - _direction_field(d)).max() < 1.0
    # the padding repeats the other end of the 360 degrees exactly
    p, w = spec.pad, spec.width
    assert np.array_equal(strip[:, :p], strip[:, w:w + p]) and np.array_equal(strip[:, p + w:], strip[:, p:2 * p])


def test_panorama_descriptor_heading_invariance_and_saved_form(street, tmp_path):
    """Turning a panorama (a pure column roll) changes the seam="roll" vector much less than
    the plain strip's, and less than moving 3 m does; the descriptor saves and reloads as a
    registered "pano-strip" that computes the same vectors."""
    import renderers
    from meshloc.retrieval.strip import create_panorama_descriptor
    from meshloc.retrieval import DESCRIPTORS, load_descriptor

    cam = Camera.equirectangular(512)
    with renderers.create("embree", street.map_scene) as r:
        here, there = (r.render(cam, street.db_poses[i]).rgb for i in (5, 6))
    turned = [np.roll(here, k * cam.width // 16, axis=1) for k in (3, 5)]  # 67.5 and 112.5 degrees
    change = {}
    for seam in ("none", "roll"):
        d = create_panorama_descriptor("gem-xfeat", StripSpec(width=256, seam=seam))
        v = d.describe([here, there] + turned, cam)
        change[seam] = (1 - v[2:] @ v[0]).max(), 1 - v[1] @ v[0]
    print("descriptor change (turn, move 3 m):", change)
    assert change["roll"][0] < 0.5 * change["none"][0]
    assert change["roll"][0] < change["roll"][1]  # turning on the spot < moving to the next panorama
    assert "pano-strip" in DESCRIPTORS
    d.save(tmp_path / "descriptor")
    again = load_descriptor(tmp_path / "descriptor")
    assert again.info()["options"] == d.info()["options"] and again.spec == d.spec
    assert np.allclose(again.describe([here]), d.describe([here], cam), atol=1e-6)


def test_fitted_inner_descriptor_survives_save_and_load(tmp_path):
    """pano-strip around a fitted VLAD: the vocabulary is saved with it and reloaded."""
    from meshloc.retrieval.strip import create_panorama_descriptor
    from meshloc.retrieval import load_descriptor

    cam = Camera.equirectangular(256)
    rng = np.random.default_rng(2)
    panos = [np.clip(_analytic_panorama(cam) * s + 128, 0, 255).astype(np.uint8) for s in (0.5, 1.0, 1.5)]
    panos = [np.roll(p, int(rng.integers(0, 256)), axis=1) for p in panos]
    d = create_panorama_descriptor("vlad-xfeat", StripSpec(width=256), n_clusters=4, pca_dim=0)
    assert d.requires_fit and not d.fitted
    d.fit(panos, cam)
    d.save(tmp_path / "descriptor")
    again = load_descriptor(tmp_path / "descriptor")
    assert again.fitted and again.dim == d.dim == 4 * 64
    assert np.allclose(again.describe(panos), d.describe(panos, cam), atol=1e-5)


def test_panorama_index_topk_and_prior_filter():
    rng = np.random.default_rng(1)
    desc = rng.normal(size=(50, 16)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    pos = np.c_[rng.uniform(0, 100, (50, 2)), np.zeros(50)]
    index = PanoramaIndex(desc, pos)
    q = desc[7] + 0.3 * rng.normal(size=16).astype(np.float32)
    res = index.search(q, k=5)
    assert list(res.ids) == list(np.argsort(-(desc @ q))[:5]) and res.n_candidates == 50
    prior, r = pos[7, :2] + 3.0, 20.0
    near = np.flatnonzero(np.linalg.norm(pos[:, :2] - prior, axis=1) <= r)
    res = index.search(q, k=3, prior_xy=prior, radius_m=r)
    assert res.n_candidates == len(near) and set(res.ids) <= set(near)
    assert list(res.ids) == list(near[np.argsort(-(desc[near] @ q))][:3])
    assert len(index.search(q, k=3, prior_xy=(500.0, 500.0), radius_m=5.0)) == 0


# ---------------------------------------------------------------------------- recall
def test_recall_at_n_by_metres_and_frames():
    db = np.array([[0, 0, 0], [3, 0, 0], [6, 0, 0], [9, 0, 0], [12, 0, 0]], float)
    queries = np.array([[0.5, 1, 0], [6.2, 0, 5], [11, 0, 0], [50, 0, 0]], float)
    pos = positives_by_distance(queries, db, 1.5)
    assert [list(p) for p in pos] == [[0], [2], [4], []]
    rankings = [np.array([1, 0, 2]), np.array([2, -1, 3]), np.array([0, 1, 3, 2, 4]), np.array([0])]
    rep = recall_at_n(rankings, pos, ns=(1, 2, 5))
    assert rep.n_queries == 3 and rep.n_no_positive == 1
    assert rep.recall == {1: pytest.approx(1 / 3), 2: pytest.approx(2 / 3), 5: pytest.approx(1.0)}
    fpos = positives_by_frames([0, 2, 4], np.arange(5), 1)
    assert [list(p) for p in fpos] == [[0, 1], [1, 2, 3], [3, 4]]
    rep = recall_at_n([np.array([1, 4]), np.array([0, 4]), np.array([3])], fpos, ns=(1,))
    assert rep.recall[1] == pytest.approx(2 / 3)
    assert list(merge_rankings(np.array([5, 3, 8, 1, 9]), np.array([8, 5, 3]))) == [8, 5, 3, 1, 9]


# ---------------------------------------------------------------------------- rig file
def test_rig_file_round_trip_and_errors(tmp_path):
    (tmp_path / "queries").mkdir()
    for n in ("a.jpg", "b.jpg", "c.jpg"):
        (tmp_path / "queries" / n).write_bytes(b"x")
    cam = Camera.pinhole(640, 480, 500.0)
    left = Pose(face_rotation(-90.0), [0.1, 0.0, 0.0])
    rigs = {"car1": Rig("car1", (RigCamera("a.jpg", cam, Pose.identity()), RigCamera("b.jpg", cam, left))),
            "car2": Rig("car2", (RigCamera("c.jpg", Camera.equirectangular(512), Pose.identity()),))}
    write_rigs(tmp_path / "rigs.txt", rigs)
    got = read_rigs(tmp_path / "rigs.txt")
    assert list(got) == ["car1", "car2"] and [len(r) for r in got.values()] == [2, 1]
    c = got["car1"].cameras[1]
    assert c.image == "b.jpg" and c.camera == cam and c.path == tmp_path / "queries" / "b.jpg"
    assert np.allclose(c.cam_from_rig.matrix, left.matrix, atol=1e-8)
    world_to_rig = Pose.from_yaw_pitch([1, 2, 3], 40.0)
    assert np.allclose(got["car1"].camera_pose(world_to_rig, 1).matrix, (left @ world_to_rig).matrix, atol=1e-8)

    ok = "car1 a.jpg PINHOLE 640 480 500 500 320 240 1 0 0 0 0 0 0"
    bad = {
        "car1 a.jpg PINHOLE 640 480 500 500 320 1 0 0 0 0 0 0": "expected 16 columns, got 15",
        "car1 a.jpg FISHEYE 640 480 500 500 320 240 1 0 0 0 0 0 0": "unknown camera model",
        ok + "\n" + ok.replace("car1", "car3"): "repeats image 'a.jpg' (first on line 2)",
        "car1 a.jpg PINHOLE 640 480 500 500 320 240 2 0 0 0 0 0 0": "has norm 2",
        "car1 z.jpg PINHOLE 640 480 500 500 320 240 1 0 0 0 0 0 0": "not found",
        "car1 a.jpg PINHOLE 640 4x0 500 500 320 240 1 0 0 0 0 0 0": "height must be an integer",
    }
    for text, msg in bad.items():
        (tmp_path / "rigs.txt").write_text("# header\n" + text + "\n")
        with pytest.raises(InputError, match=re.escape(msg)) as e:
            read_rigs(tmp_path / "rigs.txt")
        assert str(e.value).startswith(f"{tmp_path / 'rigs.txt'}:")
        assert e.value.line == len(text.splitlines()) + 1
    (tmp_path / "rigs.txt").write_text(ok + "\n")
    with pytest.raises(InputError, match="also a single query"):
        read_rigs(tmp_path / "rigs.txt", query_names=["a.jpg"])


# ---------------------------------------------------------------------------- pose wrapper
def _features(n: int) -> Features:
    return Features(np.zeros((n, 2)), np.zeros(n, np.float32), np.zeros((n, 1), np.float32), (1, 1),
                    {"scale": (1.0, 1.0)})


@pytest.mark.parametrize("kind", ["panorama", "rig"])
def test_generalized_pose_recovers_a_synthetic_rig_under_outliers(kind):
    """Matches built from geometry (candidate surface points from a rendered depth, projected
    into the query views), 40 % of them replaced by random pixels: estimate_pose must find
    the query rig pose and flag exactly the true matches as inliers."""
    import renderers
    from meshloc.synth.primitives import example_scene

    rng = np.random.default_rng(3)
    db_cam = Camera.equirectangular(1024)
    db_pose = Pose.from_yaw_pitch([0.0, -12.0, 1.6], 10.0)
    with renderers.create("embree", example_scene()) as r:
        depth = r.render(db_cam, db_pose).depth
    gt = Pose.from_yaw_pitch([0.8, -11.0, 1.7], 185.0, 2.0, -1.0)  # world -> query rig
    if kind == "panorama":
        qfaces = FaceLayout(4, 90.0).faces(Camera.equirectangular(1024))
        views = [(f.camera, f.cam_from_pano) for f in qfaces]
    else:  # four pinhole cameras with real baselines on the rig
        cam = Camera.pinhole(400, 300, 260.0)
        views = [(cam, Pose(face_rotation(y), off)) for y, off in
                 ((0, [0, 0, 0.3]), (90, [0.2, 0, 0]), (180, [0, 0.05, -0.3]), (270, [-0.2, 0, 0]))]
    db_faces = FaceLayout(4, 90.0).faces(db_cam)
    pairs, qviews, n_true, n_all = [], [], 0, 0
    for i, (cam, T) in enumerate(views):
        qviews.append(QueryView(np.zeros((cam.height, cam.width, 3), np.uint8), cam, T, _features(1)))
        face = db_faces[(i + 2) % 4]  # the query heads the other way
        uv_face = rng.uniform(0, face.camera.width, (400, 2))
        uv_pano = face_to_pano(uv_face, face, db_cam)
        ray = db_cam.unproject(uv_pano)
        # world points on the rendered surface (nearest-pixel depth: exact for the lifting below)
        col = np.clip(np.floor(uv_pano[:, 0]).astype(int), 0, db_cam.width - 1)
        row = np.clip(np.floor(uv_pano[:, 1]).astype(int), 0, db_cam.height - 1)
        uv_pano = np.c_[col + 0.5, row + 0.5]
        uv_face, _ = pano_to_face(uv_pano, face, db_cam)
        d = depth[row, col].astype(np.float64)
        X = (db_cam.unproject(uv_pano) * d[:, None] - db_pose.t) @ db_pose.R
        uv_q, vis = cam.project((T @ gt).transform(X))
        keep = vis & (d > 0) & np.isfinite(ray).all(axis=1)
        uv_q, uv_face = uv_q[keep], uv_face[keep]
        out = rng.random(len(uv_q)) < 0.4
        uv_q[out] = rng.uniform(0, [cam.width, cam.height], (int(out.sum()), 2))
        n_true += int((~out).sum())
        n_all += len(uv_q)
        m = Matches(uv_q, uv_face, np.ones(len(uv_q), np.float32), np.arange(len(uv_q)), np.arange(len(uv_q)))
        pairs.append(FacePair(i, face, m, len(uv_q)))
    assert n_true > 150
    query = QueryViews(kind, qviews)
    cand = CandidateScore(0, 0, 1.0, n_all, n_all, 180.0, pairs, 0.0)
    res = estimate_pose(query, cand, db_pose, depth, db_cam, RefineConfig(threshold_px=1.0))
    assert res.status == "ok", res.reason
    dt, dr = res.pose.error(gt)
    assert dt < 0.01 and dr < 0.05
    # every true match that survives lifting (depth edges are refused) is an inlier, few outliers are
    assert n_true - (n_all - res.n_lifted) <= res.n_inliers <= n_true + 0.02 * (n_all - n_true)
    # only outliers: the no_fix gate of pinhole queries answers
    for p in pairs:
        p.matches.kpts0[:] = rng.uniform(0, 300, p.matches.kpts0.shape)
    res = estimate_pose(query, cand, db_pose, depth, db_cam, RefineConfig(threshold_px=1.0))
    assert res.status == "no_fix" and res.pose is None
    assert res.reason.split(":")[0] in ("too few inliers", "pnp failed", "reprojection error too high")


# ---------------------------------------------------------------------------- generated street
@pytest.fixture(scope="module")
def street():
    from meshloc.synth.street import StreetParams, build_street

    return build_street(StreetParams(seed=0, n_queries=12))


def _localizer(street, width: int, frames, matcher: str = "sift"):
    import renderers
    from meshloc.panoramic import FaceReranker, FineConfig, PanoramaDatabase, PanoramicLocalizer
    from meshloc.retrieval.strip import create_panorama_descriptor

    cam = Camera.equirectangular(width)
    describer = create_panorama_descriptor("gem-xfeat", StripSpec(width=512, seam="wrap"))
    with renderers.create("embree", street.map_scene) as r:
        db = PanoramaDatabase.render(r, cam, [street.db_poses[f] for f in frames], describer)
    return PanoramicLocalizer(db, describer, FaceReranker(matcher, FineConfig()), top_k=10), cam


def test_yaw_offset_by_ring_correlation_and_face_shifts(street):
    """A panorama turned by 100 degrees (a column roll) and a 60-degree pinhole view cut from it
    at yaw 70: both yaw estimators find the offset, and correlate pairs the right faces."""
    import renderers
    from meshloc.panoramic import FaceReranker, FineConfig

    cam = Camera.equirectangular(512)
    with renderers.create("embree", street.map_scene) as r:
        pano = r.render(cam, street.db_poses[6]).rgb
    k = round(100 * cam.width / 360)
    turned = np.roll(pano, k, axis=1)  # content at longitude l is now at l + 100.2 deg
    want = (-k * 360 / cam.width) % 360
    corr = FaceReranker("orb", FineConfig(yaw_mode="correlate"))
    q = corr.prepare_panorama(turned, cam)
    off = corr.estimate_yaw_offsets(q, pano, cam)
    assert all(abs((o - want + 180) % 360 - 180) < 2.0 for o in off)
    sc = corr.score(q, pano, cam)
    assert abs((sc.yaw_offset_deg - want + 180) % 360 - 180) < 2.0 and sc.n_inliers > 50
    # face shifts: the best shift is the multiple of 90 degrees nearest to the offset
    shifts = FaceReranker("orb", FineConfig(yaw_mode="shifts")).score(
        FaceReranker("orb").prepare_panorama(turned, cam), pano, cam)
    assert shifts.yaw_offset_deg == 270.0
    # a pinhole query looking at yaw 70 of the panorama
    view = make_face(Camera.from_fov(160, 120, 60.0), 70.0)
    pin = corr.prepare_pinhole(resample_face(pano, cam, view), view.camera)
    (o,) = corr.estimate_yaw_offsets(pin, pano, cam)
    assert abs(o - 70.0) < 3.0


def test_street_forward_database_backward_queries_fine_beats_coarse(street):
    """Database driven north on one lane, queries driven south on the other (180 degrees off,
    2 m aside): the face re-rank must raise Recall@1 over the whole-panorama descriptor."""
    import renderers
    from meshloc.panoramic import compare
    from meshloc.panoramic.recall import recall_json
    from meshloc.synth.street import render_query

    loc, cam = _localizer(street, 512, range(len(street.db_poses)))
    coarse, fine, offsets = [], [], []
    pos = positives_by_distance([p.center for p in street.query_poses], loc.database.positions, 2.5)
    assert all(len(p) == 1 for p in pos)  # exactly the nearest database panorama is right
    with renderers.create("embree", street.query_scene, lighting="lit") as rq:
        for i, gt in enumerate(street.query_poses):
            res = loc.localize(render_query(rq, cam, gt, seed=i), cam, retrieve=20)
            coarse.append(res.coarse_ranking)
            fine.append(res.fine_ranking)
            if res.fine.best.db_id in pos[i]:
                offsets.append(res.fine.best.yaw_offset_deg)
    rep = compare(coarse, fine, pos, tolerance=2.5)
    print("street recall (tolerance 2.5 m):", recall_json(rep))
    r1c, r1f = rep["coarse"].recall[1], rep["coarse+fine"].recall[1]
    assert r1f > r1c and r1f >= 0.5
    assert rep["coarse+fine"].recall[5] >= rep["coarse"].recall[5]
    assert offsets and all(o == 180.0 for o in offsets)  # the opposite heading, found by the face shift
    # the same population by sequence frames (the nearest database frame)
    fpos = positives_by_frames(street.query_frames, street.db_frames, 0)
    assert recall_at_n(fine, fpos).recall[1] == pytest.approx(r1f)


def test_end_to_end_metric_pose_and_no_fix_far_away(street):
    """A query panorama with an appearance change -> coarse -> fine -> pose within 0.5 m / 2 deg;
    a 4-camera rig at the same place too; a panorama of another street (not in the map) -> no_fix."""
    import renderers
    from meshloc.synth.street import StreetParams, build_street, render_query

    frames = range(3, 10)
    loc, cam = _localizer(street, 1024, frames)
    gt = Pose.from_yaw_pitch([-1.0, 18.7, 2.0], 176.0)
    with renderers.create("embree", street.query_scene, lighting="lit") as rq, \
            renderers.create("embree", street.map_scene) as rm:
        loc.checker = RenderChecker(rm, street.map_scene.normals)
        query = render_query(rq, cam, gt, seed=5)
        res = loc.localize(query, cam)
        assert res.pose.status == "ok", res.pose.reason
        assert res.pose.check is not None and res.pose.check.reason is None and "verify" in res.times
        dt, dr = res.pose.pose.error(gt)
        assert dt < 0.5 and dr < 2.0, (dt, dr)
        # the same pose when the render-and-compare check refuses it: no_fix with the check's reason
        loc.checker = RenderChecker(rm, street.map_scene.normals, RenderCheckConfig(min_score=0.999))
        refused = loc.localize(query, cam)
        assert refused.pose.pose is None and refused.pose.reason.startswith(VERIFY_FAILED)
        assert refused.pose.check.score == pytest.approx(res.pose.check.score)
        assert refused.query_result("q0", loc.database).status == "no_fix"
        assert np.linalg.norm(loc.database.positions[res.pose.db_id][:2] - gt.center[:2]) < 4.0
        q = res.query_result("q0", loc.database)
        assert q.status == "ok" and q.init_view_id == res.pose.db_id and q.n_inliers >= 30

        rig_cam = Camera.from_fov(320, 240, 90.0)
        cams_from_rig = [Pose(face_rotation(y), off) for y, off in
                         ((0, [0, 0, 0.4]), (90, [0.3, 0, 0]), (180, [0, 0, -0.4]), (270, [-0.3, 0, 0]))]
        images = [render_query(rq, rig_cam, T @ gt, seed=10 + k) for k, T in enumerate(cams_from_rig)]
        rig = loc.localize_rig(images, [rig_cam] * 4, cams_from_rig)
        assert rig.pose.status == "ok", rig.pose.reason  # a rig sees part of the sphere: not checked
        assert rig.pose.check is None
        dt, dr = rig.pose.pose.error(gt)
        assert dt < 0.5 and dr < 2.0, (dt, dr)

    other = build_street(StreetParams(seed=7))
    with renderers.create("embree", other.query_scene, lighting="lit") as rq:
        far = loc.localize(render_query(rq, cam, other.query_poses[3], seed=6), cam)
    assert far.pose.status == "no_fix" and far.pose.pose is None
    assert far.query_result("far", loc.database).status == "no_fix"


def test_panoramic_map_build_and_localize_from_the_map_folder(street, tmp_path):
    """MapConfig.panoramic turns a map build into one panorama per point (no change to the
    builder), and the CLI's --panorama builds that configuration; the folder reloads as a
    PanoramaDatabase whose stored vectors are those of the panoramas it re-renders, and a
    query panorama is localized against it."""
    import renderers
    from meshloc.datasets.dataset import DatasetInfo, Query, write_dataset
    from meshloc.mapping import MapConfig, MapFolder
    from meshloc.meshes.io import save_scene
    from meshloc.panoramic import FaceReranker, PanoramaDatabase, PanoramicLocalizer
    from meshloc.synth.street import render_query

    root = tmp_path / "street"
    (root / "mesh").mkdir(parents=True)
    save_scene(street.map_scene, root / "mesh" / "street.glb")
    cam = Camera.equirectangular(512)
    gt = Pose.from_yaw_pitch([0.5, 24.4, 2.0], 200.0)
    with renderers.create("embree", street.query_scene, lighting="lit") as rq:
        qimg = render_query(rq, cam, gt, seed=3)
    import cv2

    (root / "queries").mkdir()
    cv2.imwrite(str(root / "queries" / "q0.png"), qimg[..., ::-1])
    write_dataset(root, DatasetInfo("street", "outdoor", None, (0.0, 0.0, 0.0), ("mesh/street.glb",)),
                  [Query("q0.png", cam, root / "queries" / "q0.png")])
    base = MapConfig(sampler="grid", spacing=3.0, height=2.0, descriptor="gem-xfeat", max_views=10)
    cfg = base.panoramic(width=512, spec=StripSpec(width=512))
    assert cfg.yaws == 1 and cfg.camera == "EQUIRECTANGULAR 512 256" and cfg.descriptor == "pano-strip"
    assert cfg.descriptor_options["descriptor"] == "gem-xfeat" and cfg.panoramic() is cfg
    # the CLI flag builds the same configuration (what the map's content depends on)
    from typer.testing import CliRunner

    from meshloc.cli import app

    res = CliRunner().invoke(app, ["map", "build", "--dataset", str(root), "--out", str(tmp_path / "map"),
                                   "--panorama", "--panorama-width", "512", "--descriptor", "gem-xfeat",
                                   "--sampler", "grid", "--spacing", "3", "--height", "2", "--max-views", "10",
                                   "--no-progress"])
    assert res.exit_code == 0, res.output
    m = MapFolder.load(tmp_path / "map")
    assert m.manifest["config"] == cfg.content_json()
    assert m.camera.is_panorama and (m.views["yaw"] == 0).all() and m.n_views == 10
    db = PanoramaDatabase.from_map(m)
    describer = m.descriptor()
    assert describer.name == "pano-strip" and describer.inner.name == "gem-xfeat"
    assert np.allclose(describer.describe([db.image(3)]), db.descriptors[3], atol=1e-4)
    near = np.argsort(np.linalg.norm(db.positions[:, :2] - gt.center[:2], axis=1))[0]
    # 163 px faces hold fewer matches: the same gate with a lower inlier count
    loc = PanoramicLocalizer(db, describer, FaceReranker("sift"), gate=RefineConfig(min_inliers=20), top_k=10)
    res = loc.localize(qimg, cam)
    assert res.fine.best.db_id == near
    assert res.pose.status == "ok", res.pose.reason
    dt, dr = res.pose.pose.error(gt)
    assert dt < 0.5 and dr < 2.0

    # the dataset as a whole: the panorama of queries.txt and a 4-camera rig of rigs.txt
    from meshloc.datasets.rig import Rig, RigCamera, write_rigs
    from meshloc.evaluation.metrics import evaluate
    from meshloc.panoramic.pose import localize_dataset
    from meshloc.datasets.results import read_results

    rig_cam = Camera.from_fov(240, 180, 90.0)
    cams = [RigCamera(f"rig/{k}.png", rig_cam, Pose(face_rotation(90.0 * k), [0.0, 0.0, 0.2])) for k in range(4)]
    (root / "queries" / "rig").mkdir()
    with renderers.create("embree", street.query_scene, lighting="lit") as rq:
        for k, c in enumerate(cams):
            img = render_query(rq, rig_cam, c.cam_from_rig @ gt, 20 + k)
            cv2.imwrite(str(root / "queries" / c.image), img[..., ::-1])
    write_rigs(root / "rigs.txt", [Rig("rig1", tuple(cams))])
    results = localize_dataset(loc, root, tmp_path / "results")
    assert [r.name for r in results] == ["q0.png", "rig1"]
    back = {r.name: r for r in read_results(tmp_path / "results")}
    assert set(back) == {"q0.png", "rig1"}
    m = evaluate(results, {"q0.png": gt, "rig1": gt}, [(0.5, 2.0)])
    assert m.recall == [1.0], [(r.name, r.status, r.reason) for r in results]


def test_render_check_passes_the_true_pose_and_refuses_a_moved_or_turned_one():
    """The verification independent of the PnP inliers: a render at the pose must look like the
    query (a lit render with a camera's appearance change) at that heading."""
    import renderers
    from meshloc.panoramic import RenderChecker
    from meshloc.synth.rooms import BoxRoom, box_rooms
    from meshloc.synth.street import appearance_change

    scene, _ = box_rooms([BoxRoom("a", (0, 0), (5, 4), seed=1, poster=True), BoxRoom("b", (8, 0), (5, 4), seed=2)])
    cam = Camera.equirectangular(512)
    gt = Pose.from_yaw_pitch([2.0, 1.5, 1.5], 30.0)
    with renderers.create("embree", scene, lighting="lit") as r:
        query = appearance_change(r.render(cam, gt).rgb, 0)
    with renderers.create("embree", scene) as r:
        checker = RenderChecker(r, scene.normals)
        right = checker.check(query, cam, gt)
        assert right.reason is None and abs(right.best_shift_deg) < 3 and right.margin > 0.5, right
        assert checker.check(query, cam, Pose.from_yaw_pitch([2.2, 1.6, 1.5], 31.0)).reason is None  # 22 cm off
        for wrong in (Pose.from_yaw_pitch([3.5, 1.5, 1.5], 30.0),  # 1.5 m away
                      Pose.from_yaw_pitch([2.0, 1.5, 1.5], 50.0),  # turned by 20 degrees
                      Pose.from_yaw_pitch([10.0, 1.5, 1.5], 30.0)):  # the other room
            c = checker.check(query, cam, wrong)
            assert c.reason is not None and c.reason.startswith("verification failed"), (wrong.center, c)


def test_indoor_fold_protocol_with_panorama_queries():
    """The panorama-query fold protocol on two generated box rooms (label texture, so no
    colorize): the report carries the perspective protocol's stages plus Recall@N, the method
    localizes what it was measured to (N_WITHIN of 6), every ok passed the render check, and
    there is no wrong fix."""
    from dataclasses import dataclass

    import renderers
    from meshloc.evaluation.indoor import IndoorEvalConfig
    from meshloc.synth.rooms import BoxRoom, box_rooms
    from meshloc.panoramic import FineConfig
    from meshloc.evaluation.panoramas import PanoramaEvalConfig, database_poses, evaluate_folds, markdown, summarize
    from meshloc.synth.street import appearance_change

    @dataclass
    class Pano:
        name: str
        pose: Pose
        room_id: str

    @dataclass
    class Floor:
        panos: list
        scene: object
        rooms: list

    scene, regions = box_rooms([BoxRoom("a", (0, 0), (5, 4), seed=1, poster=True),
                                BoxRoom("b", (8, 0), (5, 4), seed=2)])
    rng = np.random.default_rng(0)
    cam = Camera.equirectangular(512)
    panos, images = [], {}
    with renderers.create("embree", scene, lighting="lit") as r:
        for k in range(6):
            x0 = 0.0 if k % 2 == 0 else 8.0
            pose = Pose.from_yaw_pitch([x0 + rng.uniform(1, 4), rng.uniform(1, 3), 1.5], rng.uniform(0, 360))
            panos.append(Pano(f"p{k}", pose, "ab"[k % 2]))
            images[f"p{k}"] = appearance_change(r.render(cam, pose).rgb, k)
    pcfg = PanoramaEvalConfig(width=512, spacing=1.25, matcher="sift", fine=FineConfig(),
                              gate=RefineConfig(min_inliers=15))
    floor, config = Floor(panos, scene, regions), IndoorEvalConfig(folds=2, texture="labels")
    records, folds, _ = evaluate_folds(floor, images, config, pcfg)
    assert len(records) == 6 and sum(f["n_queries"] for f in folds) == 6
    s = summarize(records, pcfg, np.array([p.center for p in database_poses(floor, config, pcfg)]))
    assert set(s["stages"]) == {"retrieval", "rerank", "refine"}
    assert set(s["stages"]["refine"]) == {"all", "textured", "untextured"}
    rn = s["recall_at_n"]
    assert set(rn["coarse"]) == set(rn["coarse+fine"]) == {"1", "5", "10", "20"}
    assert rn["coarse+fine"]["1"] >= rn["coarse"]["1"]
    refined = {r.name: r.query_result("refine") for r in records}
    errors = {r.name: refined[r.name].pose.error(r.gt) for r in records if refined[r.name].pose is not None}
    print("panorama fold protocol:", {n: (q.status, q.reason, q.n_inliers, errors.get(n)) for n, q in refined.items()},
          {r.name: r.check for r in records})
    within = [n for n, (dt, dr) in errors.items() if dt < 0.25 and dr < 2.0]
    assert len(within) >= N_WITHIN, (within, refined)
    assert s["wrong_fixes"] == 0 == s["stages"]["refine"]["all"]["wrong_fixes"] and s["rejected_by_check"] == 0
    assert all(r.check is not None and r.check["reason"] is None for r in records if refined[r.name].pose is not None)
    report = {"tour": "boxes", "n_queries": 6, "config": {"folds": 2}, "db_views_mean": 1.0, "texture": "labels",
              "panorama": pcfg.to_json(), **s}
    assert "Recall@N" in markdown(report) and "coarse+fine" in markdown(report) and "**0 wrong fixes**" in markdown(report)


# of the 6 panorama queries of the fold test, within 25 cm and 2 degrees: measured 4 (the two in
# room b, which has no poster, stop at "too few matches"; none is refused by the render check)
N_WITHIN = 4


def test_face_sampler_shifted_tables_equal_direct_ones():
    """FaceSampler derives every yaw of a face from one table (a column shift): the same
    tables as computing each face's mapping directly, also at a pole and across the seam."""
    from meshloc.panoramic.faces import sampling_maps

    pano = Camera.equirectangular(512)
    s = FaceSampler(pano)
    for yaw, pitch in ((0.0, 0.0), (179.3, 0.0), (271.7, 35.0), (95.0, -80.0)):
        f = make_face(Camera.from_fov(64, 64, 90.0), yaw, pitch)
        mx, my = s._maps_for(f)
        rx, ry = sampling_maps(f, pano)
        du = np.abs(mx - rx)
        assert np.minimum(du, pano.width - du).max() < 1e-3 and np.abs(my - ry).max() < 1e-3

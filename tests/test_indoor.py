"""Indoor localization: ring correlation, circular descriptors, re-ranking, refinement, database.

Synthetic rooms come from :mod:`meshloc.synth.rooms` (tiled, seeded colours); renders
use the Embree backend. The ZInD smoke run is in benchmarks/indoor.py and in the slow,
shared-data test at the end.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import renderers
from meshloc.geometry.camera import Camera
from meshloc.errors import InputError
from meshloc.indoor.circular import CircularSpec, circular_descriptor, descriptor_from_polar, polar_samples, \
    ring_spectrum
from meshloc.indoor.database import DatabaseConfig, PanoDatabase, build_database, grid_points, panorama_ring
from meshloc.meshes.floorplan import Room
from meshloc.indoor.localize import IndoorLocalizer, IndoorLocalizerConfig
from meshloc.indoor.refine import IndoorRefineConfig
from meshloc.indoor.rerank import RerankConfig, ambiguity, posterior
from meshloc.indoor.rings import RingIndex, RingSpec, RingStats, find_peaks, masked_ncc_direct, query_ring, \
    relative_rotation, smooth_circular
from meshloc.synth.rooms import BoxRoom, box_rooms
from meshloc.geometry.pose import Pose, yaw_pitch_roll_to_R

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
ZIND_TOUR = SHARED / "zind" / "sample_tour" / "000"


def smooth_ring(rng: np.random.Generator, W: int, D: int, sigma: float = 2.0) -> np.ndarray:
    return smooth_circular(rng.normal(size=(W, D)), sigma, axis=0) * 3


# ---------------------------------------------------------------------------- ring maths
@pytest.mark.parametrize("centered", [True, False])
def test_fft_masked_ncc_equals_direct_sum(centered):
    rng = np.random.default_rng(1)
    W, D, P = 48, 7, 4
    g = rng.normal(size=(P, W, D))
    q = rng.normal(size=(W, D))
    m = rng.random((W, D)) > 0.4
    m[:, 3] = False  # a channel the query lacks
    fast = RingIndex(g, centered=centered).correlate(q * m, m)
    ref = np.stack([masked_ncc_direct(q * m, m, g[p], centered) for p in range(P)])
    np.testing.assert_allclose(fast, ref, atol=1e-6)  # scores are float32


@pytest.mark.parametrize("fov_cols", [16, 32, 64])
def test_masked_correlation_recovers_shift_for_partial_fov(fov_cols):
    """A partial view of a ring, shifted cyclically: the best shift is found to +-1 column,
    and the unseen columns (filled with garbage) do not matter once they are masked."""
    rng = np.random.default_rng(fov_cols)
    W, D = 128, 12
    g = np.stack([smooth_ring(rng, W, D) for _ in range(6)])
    ok_masked = ok_unmasked = 0
    for trial in range(8):
        p, s = int(rng.integers(6)), int(rng.integers(W))
        q = np.roll(g[p], -s, axis=0) + 0.05 * rng.normal(size=(W, D))  # q[w] = g[w + s]
        m = np.zeros((W, D), bool)
        start = int(rng.integers(W))
        m[(start + np.arange(fov_cols)) % W] = True
        q_garbage = np.where(m, q, rng.normal(scale=20.0, size=(W, D)))
        idx = RingIndex(g)
        sc = idx.correlate(np.where(m, q_garbage, 0), m)
        pk = max(find_peaks(sc, 1), key=lambda k: k.score)
        d = min(abs(pk.shift - s), W - abs(pk.shift - s))
        ok_masked += pk.index == p and d <= 1.0
        sc_full = idx.correlate(q_garbage, np.ones((W, D), bool))
        pu, su = np.unravel_index(np.argmax(sc_full), sc_full.shape)
        ok_unmasked += pu == p and min(abs(su - s), W - abs(su - s)) <= 1
    assert ok_masked == 8
    assert ok_unmasked <= 4  # without the mask the garbage decides


def test_ring_spectrum_is_invariant_to_cyclic_shift():
    rng = np.random.default_rng(2)
    g = smooth_ring(rng, 64, 5)
    np.testing.assert_allclose(ring_spectrum(np.roll(g, 17, axis=0)), ring_spectrum(g), atol=1e-9)
    assert not np.allclose(ring_spectrum(g), ring_spectrum(smooth_ring(rng, 64, 5)), atol=1e-3)


def test_relative_rotation_does_not_depend_on_yaw():
    for yaw in (0.0, 73.0, 251.0):
        R = yaw_pitch_roll_to_R(yaw, 8.0, -6.0) @ yaw_pitch_roll_to_R(yaw, 0, 0).T
        np.testing.assert_allclose(R, relative_rotation(8.0, -6.0), atol=1e-12)


# ---------------------------------------------------------------------------- synthetic rooms
@pytest.fixture(scope="module")
def room():
    scene, regions = box_rooms([BoxRoom("r", (0.0, 0.0), (5.0, 4.0), seed=3)])
    return scene, regions, renderers.create("embree", scene)


def test_query_yaw_recovered_within_one_column(room):
    """Perspective views (random yaw, pitch, roll; gravity known) against the panorama at the
    same centre: the correlation peak gives the yaw to one ring column."""
    scene, _, r = room
    spec = RingSpec(width=256, columns=128)
    c = np.array([2.3, 1.8, 1.5])
    pano = r.render(Camera.equirectangular(spec.width, spec.height), Pose.from_yaw_pitch(c, 0.0))
    rings = panorama_ring(spec, pano, scene.normals).values[None]
    stats = RingStats.fit(spec, rings)
    index = RingIndex(stats.apply(rings))
    rng = np.random.default_rng(5)
    for fov in (60.0, 90.0, 120.0):
        cam = Camera.from_fov(240, 180, fov)
        for _ in range(3):
            yaw, pitch, roll = rng.uniform(0, 360), *rng.uniform(-10, 10, 2)
            img = r.render(cam, Pose.from_yaw_pitch(c, yaw, pitch, roll)).rgb
            ring = query_ring(spec, img, cam, pitch, roll)
            sc = index.correlate(stats.apply(ring.values, ring.mask), ring.mask)
            est = np.argmax(sc[0]) * spec.degrees_per_column
            err = abs((est - yaw + 180) % 360 - 180)
            assert err <= spec.degrees_per_column, (fov, yaw, est)
            assert 0 < ring.coverage < fov / 360 + 0.15


def test_circular_descriptor_is_roll_invariant(room):
    _, _, r = room
    cam = Camera.from_fov(160, 160, 80)
    spec = CircularSpec()
    c = np.array([2.0, 1.5, 1.5])
    base = circular_descriptor(r.render(cam, Pose.from_yaw_pitch(c, 30.0, 0.0, 0.0)).rgb, cam, spec)
    for roll in (7.0, 25.0, 90.0):
        rolled = circular_descriptor(r.render(cam, Pose.from_yaw_pitch(c, 30.0, 0.0, roll)).rgb, cam, spec)
        assert float(base @ rolled) > 0.98, roll
    other = circular_descriptor(r.render(cam, Pose.from_yaw_pitch(c, 120.0, 0.0, 0.0)).rgb, cam, spec)
    assert float(base @ other) < 0.97
    # a cyclic shift of the polar samples (a roll by whole angle steps) changes nothing at all
    smp = polar_samples(r.render(cam, Pose.from_yaw_pitch(c, 30.0)).rgb, cam, spec)
    np.testing.assert_allclose(descriptor_from_polar(np.roll(smp, 11, axis=1), spec), descriptor_from_polar(smp, spec),
                               atol=1e-6)


def test_posterior_and_ambiguity_maths():
    s = np.array([0.8, 0.7, 0.5])
    c = np.array([0.90, 0.99, 0.91])
    tau, taup = 0.1, 0.02
    ref = np.exp(s / tau) / np.exp(s / tau).sum() * np.exp(c / taup)
    np.testing.assert_allclose(posterior(s, c, tau, taup), ref / ref.sum(), rtol=1e-12)
    assert np.argmax(posterior(s, c, tau, taup)) == 1  # the likelihood overtakes the prior
    assert np.argmax(posterior(s, c, tau, 10.0)) == 0  # a flat likelihood keeps the prior
    pos = np.array([[0, 0, 1.5], [0.5, 0, 1.5], [3, 0, 1.5]])
    assert ambiguity(pos, c, 0, 1.0) == pytest.approx(0.91)  # only the hypothesis 3 m away counts
    assert ambiguity(pos[:2], c[:2], 0, 1.0) is None


def test_grid_points_inside_with_margin_and_tiny_rooms():
    L = Room("L", np.array([(0, 0), (4, 0), (4, 2), (2, 2), (2, 4), (0, 4)], float))
    tiny = Room("closet", np.array([(10, 0), (10.4, 0), (10.4, 0.5), (10, 0.5)], float))
    pts, ids = grid_points([L, tiny], 0.5, 0.3)
    inL = pts[np.array(ids) == "L"]
    assert len(inL) > 10
    # inside the L (not in the missing quadrant) and >= margin from every wall
    assert np.all(~((inL[:, 0] > 2 - 0.3) & (inL[:, 1] > 2 - 0.3)))
    assert np.all((inL >= 0.3 - 1e-9) & (inL <= 3.7 + 1e-9))
    np.testing.assert_allclose(np.round(inL / 0.5), inL / 0.5, atol=1e-9)  # anchored grid
    closet = pts[np.array(ids) == "closet"]
    assert len(closet) == 1 and np.allclose(closet[0], [10.2, 0.25], atol=0.05)


def test_database_save_load_roundtrip(tmp_path, room):
    scene, regions, r = room
    db = build_database(scene, regions, DatabaseConfig(spacing=1.5, height=1.5, ring=RingSpec(width=128, columns=64,
                                                                                            bands=8)), renderer=r)
    db.save(tmp_path / "db")
    back = PanoDatabase.load(tmp_path / "db")
    np.testing.assert_array_equal(back.rings, db.rings)
    np.testing.assert_allclose(back.positions, db.positions)
    assert back.room_ids == db.room_ids and back.spec == db.spec
    (tmp_path / "db" / "manifest.json").unlink()
    with pytest.raises(InputError, match="manifest"):
        PanoDatabase.load(tmp_path / "db")


# ---------------------------------------------------------------------------- re-ranking helps
def test_rerank_fixes_ambiguous_twin_rooms():
    """Two rooms with the same tiled walls; in b the tiles under a 1 m x 1 m "poster" are
    tinted (chroma changed, lightness kept). The prior uses layout-only rings (lightness
    edges + structure + labels), which cannot see the tint; the circular descriptor of
    renders of the coloured map can. Room b is shifted by a quarter of the grid spacing so the
    two grids sample the rooms at different offsets (no exact ties)."""
    rooms = [BoxRoom("a", (0.0, 0.0), (4.0, 3.0), seed=7),
             BoxRoom("b", (10.125, 0.0), (4.0, 3.0), seed=7, tint=(50.0, 40.0), poster_size=(1.0, 1.0))]
    scene, regions = box_rooms(rooms)
    spec = RingSpec(width=128, columns=64, bands=8, features="edges")
    db = build_database(scene, regions, DatabaseConfig(spacing=0.5, height=1.5, ring=spec))
    cfg = IndoorLocalizerConfig(top_k=12, refine=IndoorRefineConfig(mode="none"),
                         rerank=RerankConfig(tau=0.05, tau_prime=0.003, render_width=96))
    loc = IndoorLocalizer(db, scene, cfg)
    cam = Camera.from_fov(160, 120, 90)
    rng = np.random.default_rng(0)
    n = ret_ok = rr_ok = fixed = 0
    for k in range(16):
        room = rooms[k % 2]
        x0, y0 = room.origin
        c = np.array([x0 + rng.uniform(1.2, 2.8), y0 + rng.uniform(0.8, 1.6), 1.5])
        yaw = rng.uniform(-25, 25)  # towards the north wall, where b has its poster
        pitch, roll = rng.uniform(-5, 5, 2)
        img = loc.renderer.render(cam, Pose.from_yaw_pitch(c, yaw, pitch, roll)).rgb
        res = loc.localize(img, cam, gravity=(pitch, roll))
        ret = res.hypotheses[0].room_id == room.room_id
        rr = res.reranked.best.room_id == room.room_id
        n += 1
        ret_ok += ret
        rr_ok += rr
        fixed += (not ret) and rr
    assert ret_ok <= n - 3, (ret_ok, rr_ok)  # the layout prior alone is ambiguous
    assert rr_ok >= n - 1, (ret_ok, rr_ok)
    assert fixed >= 3, (ret_ok, rr_ok, fixed)


# ---------------------------------------------------------------------------- end to end
def test_localize_synthetic_room_end_to_end(room):
    scene, regions, r = room
    db = build_database(scene, regions, DatabaseConfig(spacing=0.5, height=1.5), renderer=r)
    loc = IndoorLocalizer(db, scene, IndoorLocalizerConfig(top_k=8), renderer=r)
    cam = Camera.from_fov(240, 180, 90)
    rng = np.random.default_rng(11)
    for _ in range(3):
        c = np.array([rng.uniform(1.0, 4.0), rng.uniform(1.0, 3.0), 1.5])
        yaw, pitch, roll = rng.uniform(0, 360), *rng.uniform(-10, 10, 2)
        gt = Pose.from_yaw_pitch(c, yaw, pitch, roll)
        res = loc.localize(r.render(cam, gt).rgb, cam, gravity=(pitch, roll))
        t_ret, r_ret = gt.error(res.stage_pose("retrieval"))
        t_ref, r_ref = gt.error(res.stage_pose("refine"))
        assert t_ref < 0.5 and r_ref < 10, (t_ref, r_ref)
        assert t_ref <= t_ret + 0.05
        qr = res.query_result("refine")
        assert qr.status == "ok" and qr.t_refine_s is not None


def test_refine_search_reports_no_fix_for_an_unrelated_image(room):
    from meshloc.indoor.refine import SearchConfig, refine_search

    scene, _, r = room
    cam = Camera.from_fov(160, 120, 90)
    noise = np.random.default_rng(0).integers(0, 255, (120, 160, 3)).astype(np.uint8)
    out = refine_search(noise, cam, Pose.from_yaw_pitch([2, 2, 1.5], 0.0), r, scene.normals,
                        SearchConfig(min_score=0.3, max_evals=10))
    assert out.pose is None and "alignment" in out.reason


# ---------------------------------------------------------------------------- shared tour
@pytest.mark.slow
@pytest.mark.shared
@pytest.mark.skipif(not (ZIND_TOUR / "zind_data.json").is_file(), reason="shared ZInD tour absent")
def test_indoor_eval_smoke_on_zind(tmp_path):
    import json

    from meshloc.evaluation.folds import REPORT_JSON, THRESHOLDS
    from meshloc.evaluation.indoor import IndoorEvalConfig, run_indoor_eval
    from meshloc.evaluation.metrics import JSON_KEYS

    cfg = IndoorEvalConfig(folds=2, crops=1, texture="labels", max_queries_per_fold=1,
                     database=DatabaseConfig(spacing=1.5, ring=RingSpec(width=128, columns=64, bands=8)),
                     localize=IndoorLocalizerConfig(top_k=4, refine=IndoorRefineConfig(mode="none")))
    rep = run_indoor_eval(ZIND_TOUR, tmp_path, cfg, log=lambda s: None)
    on_disk = json.loads((tmp_path / REPORT_JSON).read_text())
    assert rep["n_queries"] == 2 == on_disk["n_queries"]
    block = on_disk["stages"]["retrieval"]["all"]
    assert set(JSON_KEYS) <= set(block) and len(block["recall"]) == len(THRESHOLDS)
    assert (tmp_path / "report.md").read_text().count("| retrieval |") >= 1

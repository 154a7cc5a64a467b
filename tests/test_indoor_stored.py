"""The fast indoor query path: the exact masked NCC by prefix sums against the direct sum, and
the re-rank's view descriptors stored with the database (round trip, equality with renders,
fallback to rendering for databases without them)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import renderers
from meshloc.errors import InputError
from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.indoor.circular import circular_descriptor
from meshloc.indoor.correlate import RingIndex, find_peaks, mask_groups, masked_ncc_direct
from meshloc.indoor.database import DatabaseConfig, PanoDatabase, PlaceViews, build_database
from meshloc.indoor.localize import IndoorLocalizer, IndoorLocalizerConfig
from meshloc.indoor.refine import IndoorRefineConfig
from meshloc.indoor.rerank import Hypothesis, RerankConfig, rerank
from meshloc.indoor.rings import RingSpec, query_ring, smooth_circular
from meshloc.synth.rooms import BoxRoom, box_rooms

SPEC = RingSpec(width=128, columns=64, bands=8)


@pytest.fixture(scope="module")
def rooms():
    scene, regions = box_rooms([BoxRoom("a", (0.0, 0.0), (4.0, 3.0), seed=3),
                                BoxRoom("b", (6.0, 0.0), (3.5, 3.0), seed=4)])
    r = renderers.create("embree", scene)
    db = build_database(scene, regions, DatabaseConfig(spacing=0.5, height=1.5, ring=SPEC), renderer=r)
    return scene, regions, r, db


def test_mask_groups_cover_circular_runs():
    m = np.zeros((10, 5), bool)
    m[[8, 9, 0, 1], 0:2] = True  # one run across the seam, two cell rows
    m[3:6, 2] = True
    m[:, 4] = True  # cell row 3 unseen, cell row 4 seen everywhere
    groups = mask_groups(m)
    assert [(d0, d1) for d0, d1, _ in groups] == [(0, 2), (2, 3), (4, 5)]
    for d0, _, runs in groups:
        seen = np.zeros(10, bool)
        for a, b in runs:
            seen[np.arange(a, b) % 10] = True
        np.testing.assert_array_equal(seen, m[:, d0])


def test_exact_ncc_ranking_and_yaw_peaks_equal_the_direct_sum(rooms):
    """On generated rooms, perspective queries (with and without a label image) and a panorama:
    the index's top-16 peaks (panorama and sub-column yaw) are the direct O(W^2 D) sum's."""
    scene, _, r, db = rooms
    index = db.index
    g = smooth_circular(db.stats.apply(db.rings), SPEC.smooth_columns, axis=1).astype(np.float64)
    cam = Camera.from_fov(160, 120, 90)
    rng = np.random.default_rng(4)
    queries = []
    for k in range(2):
        c = np.array([rng.uniform(1.0, 3.0), rng.uniform(0.8, 2.2), 1.5])
        yaw, pitch, roll = rng.uniform(0, 360), *rng.uniform(-10, 10, 2)
        rend = r.render(cam, Pose.from_yaw_pitch(c, yaw, pitch, roll))
        queries.append(query_ring(SPEC, rend.rgb, cam, pitch, roll, label=rend.label if k else None))
    pano_cam = Camera.equirectangular(SPEC.width)
    queries.append(query_ring(SPEC, r.render(pano_cam, Pose.from_yaw_pitch([7.5, 1.4, 1.5], 40.0)).rgb, pano_cam))
    for ring in queries:
        q = db.stats.apply(ring.values, ring.mask)
        fast = index.correlate(q, ring.mask)
        ref = np.stack([masked_ncc_direct(q, ring.mask, g[p]) for p in range(len(db))])
        np.testing.assert_allclose(fast, ref, atol=2e-5)
        top_f, top_r = find_peaks(fast, 2, 8, top_k=16), find_peaks(ref, 2, 8, top_k=16)
        assert [p.index for p in top_f] == [p.index for p in top_r]
        np.testing.assert_allclose([p.shift for p in top_f], [p.shift for p in top_r], atol=1e-2)
    assert len({tuple(np.flatnonzero(rq.mask.any(axis=0))) for rq in queries}) == 3  # three kinds of mask


def test_exact_ncc_where_a_panorama_is_flat_under_the_mask():
    """A database ring that is nearly constant (and large) where the query looks, with spikes
    elsewhere: varg = S2 - S1^2 / N cancels there (float32 prefix sums were 0.2 off on ZInD)."""
    rng = np.random.default_rng(7)
    W, D = 64, 6
    g = rng.normal(size=(3, W, D)) * 5
    g[0] = 10 + 1e-3 * rng.normal(size=(W, D))
    g[0, 40:44] += 50
    g = g.astype(np.float32).astype(np.float64)  # the index keeps float32 rings
    m = np.zeros((W, D), bool)
    m[:20] = True
    q = rng.normal(size=(W, D)) * m
    fast = RingIndex(g).correlate(q, m)
    ref = np.stack([masked_ncc_direct(q, m, g[p]) for p in range(3)])
    np.testing.assert_allclose(fast, ref, atol=1e-5)


# ---------------------------------------------------------------------------- stored view descriptors
VIEWS = PlaceViews(width=64, height=48, fov_deg=90.0, yaws=8)


@pytest.fixture(scope="module")
def room_views():
    scene, regions = box_rooms([BoxRoom("r", (0.0, 0.0), (4.0, 3.0), seed=5)])
    r = renderers.create("embree", scene)
    db = build_database(scene, regions, DatabaseConfig(spacing=1.0, height=1.5, ring=SPEC, views=VIEWS), renderer=r)
    return scene, r, db


class CountingRenderer:
    def __init__(self, r) -> None:
        self.r, self.calls = r, 0

    def render(self, camera, pose):
        self.calls += 1
        return self.r.render(camera, pose)


def test_stored_descriptors_are_the_renders_and_round_trip(tmp_path, room_views):
    scene, r, db = room_views
    assert db.view_descriptors.shape[:2] == (len(db), VIEWS.yaws)
    i, k = len(db) - 1, 3
    rgb = r.render(VIEWS.camera, Pose.from_yaw_pitch(db.positions[i], k * 360.0 / VIEWS.yaws)).rgb
    np.testing.assert_array_equal(db.view_descriptors[i, k], circular_descriptor(rgb, VIEWS.camera))
    assert_stored_round_trip(db, tmp_path / "db", "view_descriptors")


def assert_stored_round_trip(db: PanoDatabase, folder, attr: str) -> None:
    """``db`` saves and loads back with the same config and the same ``attr`` array (its file
    ``attr``.npy), and a folder without that file is refused naming it."""
    db.save(folder)
    back = PanoDatabase.load(folder)
    assert back.config == db.config
    np.testing.assert_array_equal(getattr(back, attr), getattr(db, attr))
    (folder / f"{attr}.npy").unlink()
    with pytest.raises(InputError, match=attr):
        PanoDatabase.load(folder)


def test_rerank_from_stored_views_equals_rendering_at_the_stored_yaws(room_views):
    """Hypotheses at stored yaws, level: reading the descriptors gives the similarities (and
    so the order) that rendering every hypothesis gives."""
    _, r, db = room_views
    cam = VIEWS.camera
    query = r.render(cam, Pose.from_yaw_pitch([1.3, 1.1, 1.5], 100.0)).rgb
    rng = np.random.default_rng(2)
    hyps = [Hypothesis(int(p), db.positions[p], float(k * 360.0 / VIEWS.yaws), float(rng.uniform(0.3, 0.5)))
            for p, k in zip(rng.integers(len(db), size=10), rng.integers(VIEWS.yaws, size=10))]
    cfg = RerankConfig(render_width=cam.width)
    rendered = rerank(query, cam, hyps, lambda c, p: r.render(c, p).rgb, cfg)
    counter = CountingRenderer(r)
    stored = rerank(query, cam, hyps, lambda c, p: counter.render(c, p).rgb, cfg, stored=db.view_descriptors)
    assert counter.calls == 0
    np.testing.assert_allclose(stored.similarity, rendered.similarity, atol=1e-6)
    np.testing.assert_array_equal(stored.retrieval_rank, rendered.retrieval_rank)
    # between two stored yaws: linear in yaw between their similarities
    mid = [Hypothesis(h.index, h.position, h.yaw_deg + 0.25 * 360.0 / VIEWS.yaws, h.score) for h in hyps[:1]]
    h1 = [Hypothesis(h.index, h.position, h.yaw_deg + 360.0 / VIEWS.yaws, h.score) for h in hyps[:1]]
    s0, s1, sm = (rerank(query, cam, hh, None, cfg, stored=db.view_descriptors).similarity[0] for hh in (hyps[:1], h1, mid))
    assert sm == pytest.approx(0.75 * s0 + 0.25 * s1, abs=1e-6)


def test_localizer_reads_stored_views_only_for_their_camera(room_views):
    scene, r, db = room_views
    cfg = IndoorLocalizerConfig(top_k=6, refine=IndoorRefineConfig(mode="none"), rerank=RerankConfig(render_width=64))
    counter = CountingRenderer(r)
    loc = IndoorLocalizer(db, scene, cfg, renderer=counter)
    pose = Pose.from_yaw_pitch([2.1, 1.4, 1.5], 30.0, 4.0, -3.0)
    for cam, renders in ((Camera.from_fov(128, 96, 90), 0), (Camera.from_fov(128, 96, 70), 6)):
        counter.calls = 0
        res = loc.localize(r.render(cam, pose).rgb, cam, gravity=(4.0, -3.0))
        assert counter.calls == renders, cam  # 90 deg at 64 px wide is the stored camera, 70 deg is not
        assert res.reranked is not None and len(res.reranked.hypotheses) == 6


def test_database_saved_before_views_loads_and_renders(tmp_path, room_views):
    """A database folder from before view descriptors (no "views" in its config) loads, and
    its re-rank renders every hypothesis."""
    scene, r, db = room_views
    old = PanoDatabase(DatabaseConfig(spacing=1.0, height=1.5, ring=SPEC), db.positions, db.room_ids, db.rings)
    old.save(tmp_path / "old")
    man_path = tmp_path / "old" / "manifest.json"
    man = json.loads(man_path.read_text())
    del man["config"]["views"]
    man_path.write_text(json.dumps(man))
    back = PanoDatabase.load(tmp_path / "old")
    assert back.config.views is None and back.view_descriptors is None
    counter = CountingRenderer(r)
    cfg = IndoorLocalizerConfig(top_k=5, refine=IndoorRefineConfig(mode="none"), rerank=RerankConfig(render_width=64))
    cam = Camera.from_fov(128, 96, 90)
    res = IndoorLocalizer(back, scene, cfg, renderer=counter).localize(
        r.render(cam, Pose.from_yaw_pitch([2.1, 1.4, 1.5], 30.0)).rgb, cam, gravity=(0.0, 0.0))
    assert counter.calls == 5 and len(res.reranked.hypotheses) == 5
    with pytest.raises(ValueError, match="view_descriptors"):
        PanoDatabase(db.config, db.positions, db.room_ids, db.rings)

"""Indoor: the fast correlation modes, peaks, XFeat ring channels, the verification gate, the
layout path (symmetric-room no_fix, line registration, known height), and the wrong-fix count of
the reports (generated rooms)."""

from __future__ import annotations

import numpy as np
import pytest

import renderers
from meshloc.datasets.results import QueryResult
from meshloc.evaluation.folds import gate_counts
from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.indoor.correlate import MODES, RingIndex, find_peaks, masked_ncc_direct
from meshloc.indoor.database import DatabaseConfig, build_database, grid_points
from meshloc.indoor.dense import DensePCA, query_channels
from meshloc.indoor.layout import LayoutConfig, LayoutLocalizer, query_edges, render_edges
from meshloc.indoor.rerank import Hypothesis
from meshloc.indoor.rings import RingSpec, query_ring, upright_map
from meshloc.indoor.verify import GateConfig, PlaceTry, VerifyConfig, gate, verify
from meshloc.synth.rooms import BoxRoom, Door, Furniture, box_rooms


@pytest.mark.parametrize("mode", MODES)
def test_every_correlation_mode_equals_its_direct_sum(mode):
    rng = np.random.default_rng(3)
    W, D, P = 40, 9, 5
    g = rng.normal(size=(P, W, D)) + 0.3
    q = rng.normal(size=(W, D))
    m = rng.random((W, D)) > 0.5
    m[:, 2] = False
    fast = RingIndex(g, centered=mode).correlate(q * m, m)
    ref = np.stack([masked_ncc_direct(q * m, m, g[p], mode) for p in range(P)])
    np.testing.assert_allclose(fast, ref, atol=2e-5)  # complex64 products in the fast modes


def test_query_ncc_keeps_the_exact_numerator():
    """Centring the query alone already centres the product: the fast mode's score differs from the
    exact NCC only by its denominator, so the two agree in sign everywhere."""
    rng = np.random.default_rng(4)
    g = rng.normal(size=(6, 32, 5)) + rng.normal(size=(6, 1, 5))
    q, m = rng.normal(size=(32, 5)), np.ones((32, 5), bool)
    a = RingIndex(g, centered="ncc").correlate(q, m)
    b = RingIndex(g, centered="query-ncc").correlate(q, m)
    assert np.all(np.sign(a[np.abs(a) > 1e-3]) == np.sign(b[np.abs(a) > 1e-3]))
    assert np.all(np.abs(b) <= np.abs(a) + 1e-5)  # the uncentred energy is the larger one


def test_find_peaks_top_k_is_the_best_of_all_peaks():
    rng = np.random.default_rng(5)
    sc = rng.random((30, 64))
    every = find_peaks(sc, 2, 6)
    top = find_peaks(sc, 2, 6, top_k=10)
    assert [round(p.score, 9) for p in top] == sorted((round(p.score, 9) for p in every), reverse=True)[:10]
    rows = {}
    for p in every:
        rows.setdefault(p.index, []).append(p)
    assert all(len(v) <= 2 for v in rows.values())
    for v in rows.values():  # two peaks of a row keep their distance
        if len(v) == 2:
            d = abs(v[0].shift - v[1].shift)
            assert min(d, 64 - d) >= 5.5


def test_dense_pca_and_query_channels_mask_the_image_border():
    rng = np.random.default_rng(6)
    cells = rng.normal(size=(300, 64)).astype(np.float32)
    pca = DensePCA.fit(cells, 8)
    assert pca.components.shape == (8, 64)
    np.testing.assert_allclose(pca.components @ pca.components.T, np.eye(8), atol=1e-4)
    cam = Camera.from_fov(160, 120, 90)
    mx, my, ok = upright_map(cam, 128, 0.0, 0.0)
    feats, valid = query_channels(rng.normal(size=(15, 20, 64)).astype(np.float32), 1.0, pca, mx, my)
    assert feats.shape == (64, 128, 8)
    assert valid.sum() < ok.sum()  # the border half-cells are dropped
    assert not valid[:, :32].any()  # behind the camera


def test_xfeat_ring_database_builds_and_finds_the_yaw():
    scene, regions = box_rooms([BoxRoom("a", (0, 0), (4.0, 3.0), seed=4)])
    spec = RingSpec(width=128, columns=64, bands=16, features="xfeat", xfeat_weight=1.0, xfeat_dim=8, xfeat_width=512)
    r = renderers.create("embree", scene)
    db = build_database(scene, regions, DatabaseConfig(height=1.5, spacing=1.5, ring=spec), renderer=r)
    assert db.pca is not None and db.rings.shape[2] == spec.dim
    cam = Camera.from_fov(160, 120, 90)  # 512 / 2 pi = 81.5 px per radian: the query's own scale
    i = 0
    yaw = 125.0
    img = r.render(cam, Pose.from_yaw_pitch(db.positions[i], yaw, 4.0, -3.0)).rgb
    ring = query_ring(spec, img, cam, 4.0, -3.0, dense=db.dense)
    sc = db.index.correlate(db.stats.apply(ring.values, ring.mask), ring.mask)
    est = np.argmax(sc[i]) * spec.degrees_per_column
    assert abs((est - yaw + 180) % 360 - 180) <= 2 * spec.degrees_per_column


def _try(center, inliers) -> PlaceTry:
    pose = Pose.from_yaw_pitch(np.array([*center, 1.5]), 0.0)
    h = Hypothesis(0, np.array([*center, 1.5]), 0.0, 0.5)
    return PlaceTry(h, pose, inliers, None)


def test_gate_needs_enough_inliers_and_a_unique_place():
    cfg = GateConfig(min_inliers=40, max_second_ratio=0.5, distinct_m=1.0)
    best, reason, _ = gate([_try((0, 0), 120), _try((3, 0), 20)], cfg)
    assert best is not None and reason is None
    best, reason, second = gate([_try((0, 0), 120), _try((3, 0), 90)], cfg)
    assert best is None and "ambiguous" in reason and second == 90
    best, reason, _ = gate([_try((0, 0), 120), _try((0.3, 0), 110)], cfg)  # the same place twice: fine
    assert best is not None
    best, reason, _ = gate([_try((0, 0), 30)], cfg)
    assert best is None and "too few inliers" in reason
    assert gate([], cfg)[1].startswith("pnp failed")


@pytest.fixture(scope="module")
def twins():
    # two identical rooms (same seed) and one with its own colours
    rooms = [BoxRoom("a", (0, 0), (4.0, 3.0), seed=7), BoxRoom("b", (10.0, 0), (4.0, 3.0), seed=7),
             BoxRoom("c", (20.0, 0), (4.0, 3.0), seed=8)]
    scene, _ = box_rooms(rooms)
    return scene, renderers.create("embree", scene)


@pytest.mark.parametrize("solver", ["opencv", "upright"])
def test_verification_refuses_identical_twins_and_accepts_a_unique_room(twins, solver):
    from meshloc import features

    scene, r = twins
    cam = Camera.from_fov(320, 240, 90)
    matcher = features.create("xfeat-lighterglue", max_size=640)
    cfg = VerifyConfig(places=2, iterations=1, stop_inliers=10 ** 6, solver=solver)

    def hyp(x):
        return Hypothesis(0, np.array([x + 2.1, 1.4, 1.5]), 38.0, 0.5)

    gt = Pose.from_yaw_pitch([2.0, 1.5, 1.5], 40.0)
    img = r.render(cam, gt).rgb
    twin = verify(img, cam, [hyp(0.0), hyp(10.0)], r, matcher, cfg)
    assert twin.pose is None and "ambiguous" in twin.reason, twin.reason
    gt_c = Pose.from_yaw_pitch([22.0, 1.5, 1.5], 40.0)
    unique = verify(r.render(cam, gt_c).rgb, cam, [hyp(20.0), hyp(0.0)], r, matcher, cfg)
    assert unique.pose is not None, unique.reason
    assert gt_c.error(unique.pose)[0] < 0.05
    if solver == "upright":  # the tilt is the hypothesis' (the measured gravity), exactly
        assert np.allclose(unique.pose.R[:, 2], hyp(20.0).pose(0.0, 0.0).R[:, 2], atol=1e-9)
        # without a gravity the upright solver cannot run: verification falls back to the 6-DoF one
        free = verify(r.render(cam, gt_c).rgb, cam, [hyp(20.0)], r, matcher, cfg, gravity_known=False)
        assert free.pose is not None and gt_c.error(free.pose)[0] < 0.05
        assert not np.allclose(free.pose.R[:, 2], hyp(20.0).pose(0.0, 0.0).R[:, 2], atol=1e-9)



def test_gate_checks_the_best_places_evidence(twins):
    """The gate's checks read evidence measured at the chosen place: a re-render at the right pose
    agrees with its own PnP, and a check no pose can pass (every image cell covered) turns it down."""
    from meshloc import features
    from meshloc.localization.verify import VerifyConfig as Checks

    scene, r = twins
    cam = Camera.from_fov(320, 240, 90)
    matcher = features.create("xfeat-lighterglue", max_size=640)
    gt = Pose.from_yaw_pitch([22.0, 1.5, 1.5], 40.0)
    img = r.render(cam, gt).rgb
    hyp = Hypothesis(0, np.array([22.1, 1.4, 1.5]), 38.0, 0.5)

    def run(checks):
        cfg = VerifyConfig(places=1, iterations=1, gate=GateConfig(checks=checks))
        return verify(img, cam, [hyp], r, matcher, cfg)

    plain = run(Checks(rerender=False))
    assert plain.pose is not None and plain.tries[0].evidence.rr_agree is None  # no re-render asked for
    ev = plain.tries[0].evidence
    assert ev.n_inliers == plain.n_inliers and 0 < ev.coverage < 1 and ev.covariance is not None
    checked = run(Checks(rerender=True, rerender_min_ratio=0.5))
    e = checked.tries[0].evidence
    assert checked.pose is not None and e.rr_agree >= 0.5 * e.n_inliers, (e.rr_agree, e.n_inliers)
    refused = run(Checks(rerender=False, min_coverage=1.0))
    assert refused.pose is None and refused.reason.startswith("verification failed: coverage"), refused.reason
    # the re-render check made by another renderer: the same geometry coloured otherwise (room c's walls
    # plain) no longer agrees with the PnP's matches, and the answer is refused
    other_scene, _ = box_rooms([BoxRoom("c", (20.0, 0), (4.0, 3.0), seed=8, wall_rgb=(150, 150, 150))])
    other = renderers.create("embree", other_scene)
    cfg = VerifyConfig(places=1, iterations=1, gate=GateConfig(checks=Checks(rerender=True, rerender_min_ratio=0.5)))
    elsewhere = verify(img, cam, [hyp], r, matcher, cfg, check_renderer=other)
    e2 = elsewhere.tries[0].evidence
    assert elsewhere.pose is None and "re-render" in elsewhere.reason, elsewhere.reason
    assert e2.n_inliers == e.n_inliers and e2.rr_agree < 0.5 * e2.n_inliers  # same PnP, other check renders


def test_layout_path_gives_no_fix_in_a_symmetric_room():
    """A rectangle without doors looks the same turned by 180 degrees: never a guess."""
    room = BoxRoom("s", (0, 0), (5.0, 3.6), wall_rgb=(200, 196, 188),
                   furniture=(Furniture((4.0, 2.9), (1.0, 0.5, 0.8)),))
    scene, regions = box_rooms([room])
    bare, _ = box_rooms([room], furniture=False)
    rq, rb = renderers.create("embree", scene), renderers.create("embree", bare)
    xy, _ = grid_points(regions, 0.75, 0.4)
    loc = LayoutLocalizer.build(bare, np.column_stack([xy, np.full(len(xy), 1.5)]), rb, LayoutConfig(candidates=2))
    cam = Camera.from_fov(320, 240, 90)
    rng = np.random.default_rng(1)
    for _ in range(3):
        c = np.array([rng.uniform(1.0, 4.0), rng.uniform(1.0, 2.6), 1.5])
        res = loc.localize(rq.render(cam, Pose.from_yaw_pitch(c, rng.uniform(0, 360))).rgb, cam)
        assert res.pose is None and res.reason.startswith("layout"), res.reason


def test_layout_query_lines_fall_on_the_render_edges_without_offset():
    """A photo's lines drawn into the upright frame land where a render at the same pose marks the
    room's boundaries: no systematic offset in rows (that would bias the wall distances) or columns.
    The render marks a boundary on its upper / left pixel, so the query must be drawn the same way."""
    room = BoxRoom("o", (0, 0), (5.0, 3.6), wall_rgb=(200, 196, 188), doors=(Door(0, 0.6), Door(1, 2.2)))
    bare, _ = box_rooms([room], furniture=False)
    rb = renderers.create("embree", bare)
    cam, cfg = Camera.from_fov(320, 240, 90), LayoutConfig()
    pano = Camera.equirectangular(cfg.width, cfg.width // 2)
    offsets: dict[int, list[int]] = {0: [], 1: []}  # vertical edges: column offsets; the rest: row offsets
    for c, yaw in (([1.2, 1.0, 1.5], 15.0), ([3.9, 2.5, 1.4], 200.0), ([2.5, 1.8, 1.6], 290.0)):
        pose = Pose.from_yaw_pitch(c, yaw)
        qe, _ = query_edges(rb.render(cam, pose).rgb, cam, 0.0, 0.0, cfg)
        re = render_edges(rb.render(pano, pose), bare.normals, cfg)
        r = re[0] | re[1]
        for cls in (0, 1):
            for y, x in zip(*np.nonzero(qe[cls])):
                near = np.nonzero(r[:, x] if cls else r[y])[0] - (y if cls else x)
                if len(near) and np.abs(near).min() <= 3:
                    offsets[cls].append(int(near[np.argmin(np.abs(near))]))
    for cls, off in offsets.items():  # drawn half a pixel off, 30-45 % of them sit one pixel up / left
        v = np.array(off)
        assert len(v) > 50, (cls, len(v))
        assert np.mean(v == 0) > 0.7 and np.mean(v == -1) < 0.15, (cls, np.bincount(v + 3))


def test_layout_local_search_stays_at_the_known_height():
    room = BoxRoom("h", (0, 0), (5.0, 3.6), wall_rgb=(200, 196, 188), doors=(Door(0, 0.6),))
    scene, regions = box_rooms([room])
    rb = renderers.create("embree", scene)
    xy, _ = grid_points(regions, 0.75, 0.4)
    loc = LayoutLocalizer.build(scene, np.column_stack([xy, np.full(len(xy), 1.5)]), rb, LayoutConfig(candidates=1))
    cam = Camera.from_fov(320, 240, 90)
    res = loc.localize(rb.render(cam, Pose.from_yaw_pitch([2.0, 1.5, 1.3], 30.0)).rgb, cam, height=1.3)
    assert res.best is not None and res.best.center[2] == pytest.approx(1.3)


def test_gate_counts_wrong_fixes_beyond_one_metre():
    gt = {n: Pose.from_yaw_pitch([0.0, 0.0, 1.5], 0.0) for n in ("a", "b", "c")}
    res = [QueryResult("a", "ok", pose=Pose.from_yaw_pitch([0.2, 0, 1.5], 0.0)),
           QueryResult("b", "ok", pose=Pose.from_yaw_pitch([1.5, 0, 1.5], 0.0)),
           QueryResult("c", "no_fix", reason="too few inliers")]
    assert gate_counts(res, gt) == {"n_ok": 2, "n_no_fix": 1, "wrong_fixes": 1, "wrong_fix_rate": 0.3333}


def test_rerank_none_keeps_the_retrieval_order_without_rendering():
    from meshloc.indoor.rerank import RerankConfig, rerank

    hyps = [Hypothesis(i, np.array([i, 0.0, 1.5]), 10.0 * i, s) for i, s in enumerate((0.9, 0.7, 0.8))]

    def no_render(camera, pose):
        raise AssertionError("the fast re-rank renders nothing")

    out = rerank(np.zeros((120, 160, 3), np.uint8), Camera.from_fov(160, 120, 90), hyps, no_render,
                 RerankConfig(mode="none"))
    assert [h.index for h in out.hypotheses] == [0, 1, 2] and out.ambiguity is None
    assert out.posterior[0] > out.posterior[2] > out.posterior[1]

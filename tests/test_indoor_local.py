"""Local-feature retrieval indoors: the mutual-NN count against a brute-force reference, the
stored views against fresh renders, the database round trip, and retrieval + verification on
generated rooms."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

import renderers
from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.indoor.database import DatabaseConfig, build_database
from meshloc.indoor.local import LocalViews, local_hypotheses, merge_hypotheses, mutual_counts, \
    rank_views
from meshloc.indoor.localize import IndoorLocalizer, IndoorLocalizerConfig
from meshloc.indoor.refine import IndoorRefineConfig
from meshloc.indoor.rings import RingSpec
from meshloc.indoor.verify import VerifyConfig
from meshloc.synth.rooms import BoxRoom, box_rooms
from test_indoor_stored import assert_stored_round_trip  # noqa: E402  (tests/ is on sys.path under pytest)

LOCAL = LocalViews(yaws=4, width=160, height=120, max_keypoints=128)


def _mutual_reference(q: np.ndarray, views: np.ndarray, thr: float) -> np.ndarray:
    out = []
    for v in views:
        real = np.flatnonzero(np.abs(v).sum(1) > 0)
        s = q @ v[real].T
        n = 0
        for i in range(len(q)):
            j = int(np.argmax(s[i]))
            n += int(np.argmax(s[:, j]) == i and s[i, j] > thr)
        out.append(n)
    return np.array(out)


def test_mutual_counts_equal_a_brute_force_reference():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(60, 16))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    views = np.zeros((7, 40, 16), np.float32)
    for v in range(7):
        n = rng.integers(20, 41)  # >= 3 * 6 shared rows
        d = rng.normal(size=(n, 16))
        take = rng.choice(60, size=min(n, 3 * v), replace=False)  # view v shares 3v keypoints with the query
        d[:len(take)] = q[take] + rng.normal(scale=0.05, size=(len(take), 16))
        views[v, :n] = d / np.linalg.norm(d, axis=1, keepdims=True)
    for thr in (0.0, 0.8, 0.95):
        ref = _mutual_reference(q.astype(np.float32), views, thr)
        np.testing.assert_array_equal(mutual_counts(q, views, thr, chunk=3), ref)
    full = mutual_counts(q, views, 0.8)
    assert list(np.argsort(-full)[:3]) == [6, 5, 4]
    # two stages: the shortlisted views get their exact counts, the others -1
    spec = LocalViews(max_keypoints=40, coarse_keypoints=20, coarse_query=60, shortlist=3, min_cossim=0.8)
    two = rank_views(q, views, spec)
    short = np.flatnonzero(two >= 0)
    assert len(short) == 3 and np.array_equal(two[short], full[short]) and int(np.argmax(two)) == 6
    np.testing.assert_array_equal(rank_views(q, views, LocalViews(max_keypoints=40, coarse_keypoints=10, shortlist=7, min_cossim=0.8)),
                                  full)


@pytest.fixture(scope="module")
def rooms():
    scene, regions = box_rooms([BoxRoom("a", (0.0, 0.0), (4.0, 3.0), seed=3),
                                BoxRoom("b", (6.0, 0.0), (3.5, 3.0), seed=4),
                                BoxRoom("c", (12.0, 0.0), (4.0, 3.5), seed=5)])
    r = renderers.create("embree", scene)
    cfg = DatabaseConfig(spacing=0.5, height=1.5, ring=RingSpec(width=128, columns=64, bands=8), local=LOCAL)
    return scene, r, build_database(scene, regions, cfg, renderer=r)


def test_stored_local_views_are_the_renders_and_round_trip(tmp_path, rooms):
    _, r, db = rooms
    assert db.local_descriptors.shape == (len(db) * LOCAL.yaws, LOCAL.max_keypoints, 64)
    assert db.local_descriptors.dtype == np.float16
    p, k = len(db) // 2, 3
    rgb = r.render(LOCAL.camera, Pose.from_yaw_pitch(db.positions[p], k * 90.0)).rgb
    d = LOCAL.extractor().extract(rgb).descriptors_numpy()[:LOCAL.max_keypoints]
    np.testing.assert_allclose(db.local_descriptors[p * LOCAL.yaws + k, :len(d)], d, atol=1e-3)
    assert_stored_round_trip(db, tmp_path / "db", "local_descriptors")


def test_local_retrieval_finds_the_room_and_the_view(rooms):
    _, r, db = rooms
    cam = Camera.from_fov(160, 120, 90)
    ext = LOCAL.extractor()
    rng = np.random.default_rng(2)
    for x0 in (0.0, 6.0, 12.0):
        centre = np.array([x0 + rng.uniform(1.0, 2.5), rng.uniform(1.0, 2.0), 1.5])
        yaw = float(rng.uniform(0, 360))
        f = ext.extract(r.render(cam, Pose.from_yaw_pitch(centre, yaw, 4.0)).rgb)
        counts = mutual_counts(f.descriptors_numpy(), db.local_bank, LOCAL.min_cossim)
        best = local_hypotheses(counts, db.positions, db.room_ids, LOCAL, 3)[0]
        assert np.linalg.norm(best.position[:2] - centre[:2]) < 1.0
        assert abs((best.yaw_deg - yaw + 180) % 360 - 180) <= 45.0 + 1e-9
        assert best.score == counts.max() > 10


def test_localizer_verifies_local_hypotheses_first(rooms):
    """The ring hypotheses of this query are all in the wrong room; the local ones are right, and
    the verification (one place only) takes them first."""
    scene, r, db = rooms
    cam = Camera.from_fov(160, 120, 90)
    cfg = IndoorLocalizerConfig(refine=IndoorRefineConfig(mode="verify", verify=VerifyConfig(
        places=1, iterations=2, render_width=160)))
    loc = IndoorLocalizer(db, scene, cfg, renderer=r)
    gt = Pose.from_yaw_pitch([13.6, 1.7, 1.5], 120.0, 3.0)
    img = r.render(cam, gt).rgb
    res = loc.localize(img, cam, gravity=(3.0, 0.0))
    assert res.refined.pose is not None, res.refined.reason
    assert gt.error(res.refined.pose)[0] < 0.05
    assert "local" in res.times
    # without local hypotheses the same single try goes to the re-rank's first place
    off = IndoorLocalizer(db, scene, IndoorLocalizerConfig(local_top_k=0, refine=cfg.refine), renderer=r)
    assert "local" not in off.localize(img, cam, gravity=(3.0, 0.0)).times
    assert merge_hypotheses([1, 2], [3], "local-first") == [1, 2, 3]
    assert merge_hypotheses([1, 2, 5], [3], "interleave") == [1, 3, 2, 5]
    assert merge_hypotheses([1], [3, 4, 6]) == [1, 3, 4, 6]
    with pytest.raises(ValueError, match="merge"):
        merge_hypotheses([1], [2], "zip")


def test_presets_build_optional_nested_configs():
    """An optional dataclass field (``local: LocalViews | None``) is built from its dict, and None stays None."""
    from meshloc.evaluation.indoor import indoor_config_from_preset

    c = indoor_config_from_preset(database={"local": {"yaws": 4}, "views": {"yaws": 8}})
    assert c.database.local == LocalViews(yaws=4) and c.database.views.yaws == 8
    assert indoor_config_from_preset(database={"local": None}).database.local is None


def test_photo_preset_is_the_indoor_one_with_photo_renders_and_their_gate():
    from meshloc.evaluation.indoor import indoor_config_from_preset

    base, photos = indoor_config_from_preset("indoor"), indoor_config_from_preset("indoor-photos")
    assert base.projective_sources == 0 and photos.projective_sources == 4
    gate = photos.localize.refine.verify.gate
    assert gate.min_inliers == 80 > base.localize.refine.verify.gate.min_inliers and not gate.checks.rerender
    assert base.localize.refine.verify.gate.checks.rerender
    assert (photos.crop_width, photos.texel_size_m, photos.database) == (base.crop_width, base.texel_size_m, base.database)
    checked = indoor_config_from_preset("indoor-photos-check")  # the same photos, the atlas's re-render check kept
    assert (checked.projective_sources, checked.projective_rounds, base.projective_rounds) == (4, "pnp", "all")
    ck = checked.localize.refine.verify.gate
    assert ck.min_inliers == 80 and ck.checks.rerender and (ck.checks.rerender_min_ratio, ck.checks.rerender_min_agree) == (None, 10)
    strict = indoor_config_from_preset("indoor-photos-strict").localize.refine.verify  # every place, >= 100 inliers
    assert (strict.gate.min_inliers, strict.places, strict.gate.checks.rerender) == (100, 5, False)
    assert strict.stop_inliers > 10 ** 5 and photos.localize.refine.verify.stop_inliers == 150


def test_crop_presets_match_the_query_at_its_own_width():
    """Both crop presets verify a crop at the crop's own width (no resampling before matching), and
    "indoor-320" differs from "indoor" only in the texture, the crop size and the localizer (its
    verification width and gate)."""
    from dataclasses import asdict

    from meshloc.evaluation.indoor import indoor_config_from_preset

    new, old = indoor_config_from_preset("indoor"), indoor_config_from_preset("indoor-320")
    for c in (new, old):
        assert c.localize.refine.verify.render_width == c.crop_width
        assert c.crop_width * 3 == c.crop_height * 4  # 4:3, the fov is horizontal
    assert (old.crop_width, old.texel_size_m, old.source_width) == (320, 0.04, 1024)
    assert new.crop_width > old.crop_width and new.texel_size_m < old.texel_size_m
    a, b = asdict(new), asdict(old)
    diff = {k for k in a if a[k] != b[k]}
    assert diff == {"crop_width", "crop_height", "texel_size_m", "source_width", "localize"}
    assert indoor_config_from_preset("indoor-320", seed=3).seed == 3
    assert old.localize.refine.verify.gate.min_inliers < new.localize.refine.verify.gate.min_inliers


@dataclass(frozen=True)
class _Inner:
    sizes: tuple[int, ...] = (1,)


@dataclass(frozen=True)
class _Outer:
    pair: tuple[float, float] = (0.0, 0.0)
    inner: _Inner | None = None


def test_presets_build_turns_lists_into_tuples():
    """A JSON list for a tuple field comes back a tuple (presets round-trip through JSON)."""
    from meshloc.util.presets import build

    out = build(_Outer, {"pair": [1.0, 2.0], "inner": {"sizes": [3, 4]}})
    assert out.pair == (1.0, 2.0) and isinstance(out.pair, tuple)
    assert out.inner == _Inner((3, 4)) and isinstance(out.inner.sizes, tuple)

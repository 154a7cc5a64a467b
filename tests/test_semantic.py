"""Semantic-aware matching: label names -> policy classes, labels in the feature store, keypoints
on vegetation dropped in the stored path, the render path and the refinement, and the
ablation's policy rows."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from meshloc.errors import MeshlocError
from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.geometry.semantics import UNKNOWN, LabelPolicy, check_classes, keypoint_labels, label_class
from meshloc.mapping.feature_store import ChunkFeatures, FeatureStore, chunk_features, write_store

CAMERA = "PINHOLE 320 240 260 260 160 120"
WALL, TREE = 2, 3  # CITY_LABELS ids: facade, tree


# ---------------------------------------------------------------------------- vocabulary
def test_label_names_of_every_format_map_to_policy_classes():
    from meshloc.geometry.scene import SEMANTIC_LABELS
    from meshloc.meshes.cityjson import CITYJSON_LABELS
    from meshloc.synth.city import CITY_LABELS

    assert label_class("Tree") == label_class("vegetation") == label_class("PlantCover") == "vegetation"
    assert label_class("WaterBody") == "water" and label_class("car") == label_class("person") == "dynamic"
    assert label_class("wall") is None and label_class("facade") is None
    # the city's tree and CityJSON's vegetation share id 3; the indoor table has no such class
    for names in (CITY_LABELS, CITYJSON_LABELS):
        assert LabelPolicy.resolve(["vegetation"], names).drop_ids == {3}
    assert LabelPolicy.resolve(["dynamic"], CITY_LABELS).drop_ids == {5, 6}
    assert LabelPolicy.resolve(["water"], CITYJSON_LABELS).drop_ids == {14}
    assert not LabelPolicy.resolve(["vegetation"], SEMANTIC_LABELS).active
    assert check_classes(["water", "vegetation", "water"]) == ("vegetation", "water")
    with pytest.raises(MeshlocError, match="unknown semantic class 'trees'"):
        check_classes(["trees"])


def test_config_checks_its_classes():
    from meshloc.localization.config import LocalizerConfig

    cfg = LocalizerConfig.from_dict({**LocalizerConfig().to_dict(), "drop_classes": ["vegetation"]})
    assert cfg.drop_classes == ("vegetation",) and LocalizerConfig().drop_classes == ()
    with pytest.raises(MeshlocError, match="unknown semantic class"):
        LocalizerConfig(drop_classes=("grassland",))
    with pytest.raises(MeshlocError, match="list of class names"):
        LocalizerConfig(drop_classes="vegetation")


def test_keypoint_labels_read_the_pixel_the_keypoint_lies_in():
    label = np.arange(12, dtype=np.int32).reshape(3, 4)
    kp = np.array([[0.5, 0.5], [3.99, 2.0], [1.0, 1.0], [4.0, 0.5], [-0.1, 1.0], [np.nan, 1.0]])
    assert keypoint_labels(kp, label).tolist() == [0, 11, 5, UNKNOWN, UNKNOWN, UNKNOWN]
    assert keypoint_labels(kp, None).tolist() == [UNKNOWN] * 6


def test_glb_keeps_any_label_table(scene, tmp_path):
    """The synthetic city's own names (tree, facade) come back from a GLB with their ids, so a
    textured map mesh keeps its vegetation; unlabelled parts stay unlabelled."""
    from meshloc.geometry.scene import MeshPart, MeshScene
    from meshloc.meshes.io import load_scene, save_scene

    extra = MeshPart("tree_1", scene.parts[0].vertices + 20, scene.parts[0].faces)  # unlabelled, label-like name
    save_scene(MeshScene([*scene.parts, extra], label_names=scene.label_names), tmp_path / "s.glb")
    back = load_scene(tmp_path / "s.glb")
    assert back.label_names[TREE] == "tree" and back.label_names[WALL] == "facade"
    got = np.unique(back.face_labels, return_counts=True)
    want = np.unique(np.r_[scene.face_labels, np.full(extra.n_faces, -1)], return_counts=True)
    assert got[0].tolist() == want[0].tolist() == [-1, WALL, TREE] and got[1].tolist() == want[1].tolist()
    assert LabelPolicy.resolve(["vegetation"], back.label_names).drop_ids == {TREE}
    # the map's scene (loaded file by file, as a map folder does) keeps the table too: the policy
    # resolves there, not only in a plain load
    from meshloc.geometry.geo import GeoFrame
    from meshloc.mapping.plan import load_map_scene

    map_scene = load_map_scene([tmp_path / "s.glb"], GeoFrame())[0]
    assert map_scene.label_names[TREE] == "tree"
    assert LabelPolicy.resolve(["vegetation"], map_scene.label_names).drop_ids == {TREE}


# ---------------------------------------------------------------------------- the store
def test_store_round_trips_labels_and_old_stores_have_none(tmp_path):
    rng = np.random.default_rng(0)
    views = [(rng.uniform(0, 300, (n, 2)), rng.normal(size=(n, 8)).astype(np.float32), rng.uniform(1, 9, n))
             for n in (4, 3, 5)]
    labels = [np.array([0, 3, 3, -1]), None, np.array([2, 2, 3, 1, 0])]  # view 1 rendered without labels
    chunks = [ChunkFeatures.of([v + (lab,) for v, lab in zip(views[:2], labels[:2])]),
              ChunkFeatures.of([views[2] + (labels[2],)])]
    e = write_store(tmp_path / "s", chunks, {"family": "xfeat", "max_keypoints": 1024})
    assert "labels.npy" in e["files"]
    st = FeatureStore(tmp_path / "s", expected=e)
    assert st.view(0).labels.tolist() == [0, 3, 3, -1] and st.view(1).labels.tolist() == [UNKNOWN] * 3
    assert st.view(2).labels.dtype == np.int16 and st.view(2).labels.tolist() == [2, 2, 3, 1, 0]
    # a chunk file (the map build's .npz with f_ arrays) carries them too
    np.savez(tmp_path / "c.npz", **{f"f_{k}": v for k, v in chunks[1].arrays().items()})
    e2 = write_store(tmp_path / "s2", [tmp_path / "c.npz"], {"family": "xfeat", "max_keypoints": 1024})
    assert FeatureStore(tmp_path / "s2", expected=e2).view(0).labels.tolist() == [2, 2, 3, 1, 0]

    old = write_store(tmp_path / "old", [ChunkFeatures.of(views)], {"family": "xfeat", "max_keypoints": 1024})
    assert "labels.npy" not in old["files"]
    st = FeatureStore(tmp_path / "old", expected=old)
    v = st.view(0)
    assert v.labels is None
    assert v.select(LabelPolicy.resolve(["vegetation"], {3: "tree"}).keep(v.labels)) is v  # never dropped


# ---------------------------------------------------------------------------- a labelled scene
@pytest.fixture(scope="module")
def scene():
    """A textured wall (facade) 10 m ahead and a textured box (tree) in front of its middle."""
    from meshloc.geometry.scene import MeshScene
    from meshloc.synth.city import CITY_LABELS
    from meshloc.synth.primitives import noise_texture, textured_box, textured_quad

    rng = np.random.default_rng(3)
    wall = textured_quad("wall", np.array([(-8, 10, 0), (8, 10, 0), (8, 10, 9), (-8, 10, 9)], float),
                         noise_texture(rng, (256, 512)), label=WALL)
    tree = textured_box("tree", (-2.0, 6.0, 2.0), (2.0, 7.0, 6.0), rng, label=TREE)
    return MeshScene([wall, *tree], label_names=dict(CITY_LABELS))


BOX_LO, BOX_HI = np.array([-2.0, 6.0, 2.0]), np.array([2.0, 7.0, 6.0])


def on_box(points: np.ndarray, tol: float = 0.05) -> np.ndarray:
    return np.all((points >= BOX_LO - tol) & (points <= BOX_HI + tol), axis=1)


@pytest.fixture(scope="module")
def rendered(scene):
    import renderers
    from meshloc import features

    cam = Camera.from_colmap(CAMERA)
    pose = Pose.from_yaw_pitch(np.array([0.0, 0.0, 4.0]), 0.0, 0.0)  # looking north (+y) at the wall
    r = renderers.create("embree", scene)
    res = r.render(cam, pose)
    assert res.label is not None and (res.label == TREE).mean() > 0.1 and (res.label == WALL).mean() > 0.3
    matcher = features.create("orb", max_size=320, max_keypoints=1000)
    return SimpleNamespace(cam=cam, pose=pose, renderer=r, res=res, matcher=matcher, feats=matcher.extract(res.rgb))


def test_stored_keypoints_on_vegetation_are_dropped_only_with_the_policy(scene, rendered, tmp_path):
    from meshloc.localization.view_features import StoredViewFeatures

    k = rendered
    chunk = chunk_features([k.feats], [k.res], k.cam, [k.pose], 0.05, 0.0)
    e = write_store(tmp_path / "s", [chunk], {"family": k.matcher.family, "max_keypoints": 1000, "max_size": 320})
    store = FeatureStore(tmp_path / "s", expected=e)
    fake_map = SimpleNamespace(camera=k.cam, view_pose=lambda i: k.pose)
    keep_all = StoredViewFeatures(fake_map, store, k.matcher)
    policy = LabelPolicy.resolve(["vegetation"], scene.label_names)
    drop = StoredViewFeatures(fake_map, store, k.matcher, policy=policy)

    everything, kept = keep_all.stored(0), drop.stored(0)
    tree = store.view(0).labels == TREE
    assert len(everything.features) == len(k.feats) and tree.sum() > 20
    assert np.array_equal(kept.features.keypoints, everything.features.keypoints[~tree])
    # what the policy dropped lies on the tree box, what it kept does not
    pts = everything.points3d[tree & everything.valid]
    assert len(pts) > 20 and on_box(pts).all()
    assert not on_box(kept.points3d[kept.valid]).any()
    assert len(drop(0)) == len(kept.features)  # LFr sees the same keypoints as the stored round


def test_render_path_view_features_drop_vegetation(scene, rendered):
    from meshloc.geometry.lifting import lift_keypoints
    from meshloc.localization.view_features import ViewFeatures

    k = rendered
    fake_map = SimpleNamespace(camera=k.cam, view_pose=lambda i: k.pose, cached_render=lambda i: k.res.rgb)
    policy = LabelPolicy.resolve(["vegetation"], scene.label_names)
    full = ViewFeatures(fake_map, k.renderer, k.matcher)(0)
    kept = ViewFeatures(fake_map, k.renderer, k.matcher, policy=policy)(0)
    assert len(full) == len(k.feats) and 0 < len(kept) < len(full) - 20
    lifted = lift_keypoints(kept.keypoints, k.res.depth, k.cam, k.pose)
    assert not on_box(lifted.points3d[lifted.valid]).any()


def test_refinement_does_not_match_render_keypoints_on_vegetation(scene, rendered):
    from meshloc.localization.refine import RefineConfig, refine_pose

    k = rendered
    cfg = RefineConfig(render_scale=1.0, min_inliers=10)
    policy = LabelPolicy.resolve(["vegetation"], scene.label_names)
    runs = {}
    for name, pol in (("keep", LabelPolicy()), ("drop", policy)):
        ref = refine_pose(k.res.rgb, k.cam, k.pose, k.renderer, k.matcher, cfg, policy=pol)
        assert ref.pose is not None and np.linalg.norm(ref.pose.center - k.pose.center) < 0.05
        rnd = ref.rounds[0]
        runs[name] = on_box(rnd.lifted.points3d[rnd.lifted.valid])
    assert runs["keep"].sum() > 20 and not runs["drop"].any()


def test_ablation_shares_view_labels_and_policy_features_between_runs(scene, rendered):
    from meshloc.evaluation.ablation.caches import SharedViewFeatures, SharedWork

    k = rendered
    fake_map = SimpleNamespace(camera=k.cam, view_pose=lambda i: k.pose, cached_render=lambda i: k.res.rgb)
    work = SharedWork(fake_map, k.renderer)
    policy = LabelPolicy.resolve(["vegetation"], scene.label_names)
    keep = SharedViewFeatures(work, "orb", k.matcher, 8)(0)
    drop_a = SharedViewFeatures(work, "orb", k.matcher, 8, policy)(0)
    drop_b = SharedViewFeatures(work, "orb", k.matcher, 8, policy)(0)
    assert len(keep) == len(k.feats) and drop_a is drop_b and len(drop_a) < len(keep) - 20
    assert work.counts["view_extract"] == 1 and work.counts["view_label"] == 1 and work.hits["view_select"] == 1
    labels = keypoint_labels(drop_a.keypoints, k.res.label)
    assert not (labels == TREE).any()


# ---------------------------------------------------------------------------- ablation rows
def test_ablation_builds_one_row_per_policy():
    from meshloc.evaluation.ablation import AblationSpec
    from meshloc.evaluation.ablation.spec import parse_drop_policies

    pols = parse_drop_policies("none, vegetation,vegetation+water")
    assert pols == ((), ("vegetation",), ("vegetation", "water"))
    spec = AblationSpec(strategies=("gfr-snnr-lfr",), matchers=("xfeat-lighterglue", "xfeat"), oracle=True,
                        drop_policies=pols[:2])
    rows = [(r.init, r.matcher, r.key, r.config.drop_classes) for r in spec.runs()]
    assert rows == [
        ("gfr-snnr-lfr", "xfeat-lighterglue", "gfr-snnr-lfr__xfeat-lighterglue", ()),
        ("gfr-snnr-lfr", "xfeat", "gfr-snnr-lfr__xfeat", ()),
        ("gfr-snnr-lfr (drop vegetation)", "xfeat-lighterglue", "gfr-snnr-lfr-drop-vegetation__xfeat-lighterglue",
         ("vegetation",)),
        ("gfr-snnr-lfr (drop vegetation)", "xfeat", "gfr-snnr-lfr-drop-vegetation__xfeat", ("vegetation",)),
        ("oracle", "xfeat-lighterglue", "oracle__xfeat-lighterglue", ()),
        ("oracle", "xfeat", "oracle__xfeat", ()),
        ("oracle (drop vegetation)", "xfeat-lighterglue", "oracle-drop-vegetation__xfeat-lighterglue",
         ("vegetation",)),
        ("oracle (drop vegetation)", "xfeat", "oracle-drop-vegetation__xfeat", ("vegetation",)),
    ]
    it = AblationSpec(strategies=("gfr",), iterations_row=2, drop_policies=(("vegetation",),)).runs()
    assert [r.init for r in it] == ["gfr (drop vegetation)", "gfr (2 it., drop vegetation)"]
    assert [r.init for r in AblationSpec(strategies=("gfr",)).runs()] == ["gfr"]  # no policy: rows as before
    with pytest.raises(MeshlocError, match="listed twice"):
        AblationSpec(drop_policies=(("vegetation",), ("vegetation",)))
    with pytest.raises(MeshlocError, match="unknown semantic class"):
        parse_drop_policies("none,trees")
    with pytest.raises(MeshlocError, match="empty item"):
        parse_drop_policies("none,,vegetation")

"""Retrieval recall at test scale: renders from unmapped viewpoints find a nearby map view.

A small map (grid sampler, 128x96 views, vlad-xfeat) is built over the example scene written
as a dataset folder. Queries are renders of the map's own scene at viewpoints near, but not
at, map views: moved 1-3 m sideways, the yaw turned by 5-20 deg, the height 1.4-1.9 m. The
ground truth comes from the sampled poses alone, so a descriptor that fails to tell places
apart, or an index whose rows do not belong to the views table, fails the recall bound; the
shuffled-index check shows that the bound is out of reach of such a broken map.
"""

from __future__ import annotations

from math import comb

import numpy as np
import pytest

from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose

CAMERA = Camera.from_fov(128, 96, 60.0)
N_QUERIES = 20
RADIUS_M = 10.0
MAX_YAW_DEG = 45.0
HALF_GROUND_M = 20.0  # example_scene: a 40 x 40 m ground plane centred on the origin




def _yaw_diff(a, b) -> np.ndarray:
    return np.abs((np.asarray(a, float) - np.asarray(b, float) + 180.0) % 360.0 - 180.0)


def _footprints(scene) -> list[tuple[float, float, float, float]]:
    """(x0, y0, x1, y1) of each building of the example scene, from its roof quad."""
    out = []
    for p in scene.parts:
        if p.name.startswith("building") and p.name.endswith("_4"):
            lo, hi = p.vertices.min(0), p.vertices.max(0)
            out.append((lo[0], lo[1], hi[0], hi[1]))
    return out


def _free(xy, boxes, margin: float = 0.5) -> bool:
    """Over the ground and at least ``margin`` from every building (walls are axis-aligned boxes)."""
    x, y = xy
    if max(abs(x), abs(y)) > HALF_GROUND_M - margin:
        return False
    return not any(x0 - margin < x < x1 + margin and y0 - margin < y < y1 + margin for x0, y0, x1, y1 in boxes)


@pytest.fixture(scope="module")
def small_map(tmp_path_factory):
    from meshloc.datasets import DatasetInfo, write_dataset
    from meshloc.synth.primitives import example_scene
    from meshloc.mapping import MapConfig, build_map
    from meshloc.meshes.io import save_scene

    root = tmp_path_factory.mktemp("recall") / "scene"
    (root / "mesh").mkdir(parents=True)
    save_scene(example_scene(seed=0), root / "mesh" / "scene.glb")
    write_dataset(root, DatasetInfo(name="recall-test", kind="outdoor", crs=None, origin=(0.0, 0.0, 0.0),
                                    mesh=("mesh/scene.glb",)), [])
    cfg = MapConfig(sampler="grid", grid_spacing=4.0, yaws=4, camera=CAMERA.to_colmap(), descriptor="vlad-xfeat",
                    descriptor_options={"input_size": [128, 96], "n_clusters": 16, "pca_dim": 64, "kmeans_iters": 10},
                    fit_views=96, chunk_size=64, seed=0)
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # faster on a small shared machine, and the same result every run
    try:
        yield build_map(root, root.parent / "map", cfg, progress=False)
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def queries(small_map):
    """(images, centres (N, 3), yaws (N,), source view ids) of perturbed renders of the map scene."""
    import renderers
    from meshloc.synth.primitives import example_scene

    scene = small_map.load_scene()
    boxes = _footprints(example_scene(seed=0))  # the file keeps the geometry, not the part names
    assert len(boxes) == 5  # the example scene's buildings, so that the free-space test means something
    v = small_map.views
    xyz, yaw = small_map.xyz, v["yaw"].to_numpy(float)
    rng = np.random.default_rng(7)
    images, centres, yaws, src = [], [], [], []
    with renderers.create(small_map.manifest["renderer"], scene) as r:
        while len(images) < N_QUERIES:
            i = int(rng.integers(len(v)))
            d, az = rng.uniform(1.0, 3.0), rng.uniform(0.0, 2 * np.pi)
            c = np.array([xyz[i, 0] + d * np.sin(az), xyz[i, 1] + d * np.cos(az), rng.uniform(1.4, 1.9)])
            y = (yaw[i] + rng.choice([-1.0, 1.0]) * rng.uniform(5.0, 20.0)) % 360.0
            if not _free(c[:2], boxes):
                continue
            out = r.render(CAMERA, Pose.from_yaw_pitch(c, y))
            if out.mask.mean() < 0.5:  # mostly sky (looking out of the scene): nothing to recognise
                continue
            images.append(out.rgb)
            centres.append(c)
            yaws.append(y)
            src.append(i)
    return images, np.array(centres), np.array(yaws), np.array(src)


def _good(centres, yaws, small_map) -> np.ndarray:
    """(Q, N): map view j stands within RADIUS_M of query i (horizontally) and looks its way."""
    vx, vy = small_map.xyz, small_map.views["yaw"].to_numpy(float)
    dist = np.linalg.norm(centres[:, None, :2] - vx[None, :, :2], axis=-1)
    return (dist <= RADIUS_M) & (_yaw_diff(yaws[:, None], vy[None, :]) <= MAX_YAW_DEG)


def _recall(ranked, good, k) -> float:
    return float(np.take_along_axis(good, ranked[:, :k], axis=1).any(axis=1).mean())


def test_map_is_the_expected_size(small_map):
    # 10 x 10 grid points 4 m apart minus those inside the five buildings, 4 yaws each
    assert 100 <= small_map.n_views <= 400
    assert small_map.n_views % 4 == 0
    assert small_map.manifest["descriptor"]["name"] == "vlad-xfeat"


def test_perturbed_queries_are_unmapped_and_near_their_source(small_map, queries):
    _, centres, yaws, src = queries
    vx, vy = small_map.xyz, small_map.views["yaw"].to_numpy(float)
    d_src = np.linalg.norm(centres[:, :2] - vx[src, :2], axis=1)
    assert np.all((d_src >= 1.0 - 1e-9) & (d_src <= 3.0 + 1e-9))
    assert np.all((_yaw_diff(yaws, vy[src]) >= 5.0 - 1e-9) & (_yaw_diff(yaws, vy[src]) <= 20.0 + 1e-9))
    # no query coincides with a map view in both position and yaw
    dist = np.linalg.norm(centres[:, None] - vx[None], axis=-1)
    assert np.all((dist > 0.5) | (_yaw_diff(yaws[:, None], vy[None]) > 4.0))


def test_recall_at_5_within_10m(small_map, queries):
    images, centres, yaws, _ = queries
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        q = small_map.descriptor().describe(images)
    finally:
        torch.set_num_threads(threads)
    _, ranked = small_map.index().search(q, 10)
    good = _good(centres, yaws, small_map)
    assert good.any(axis=1).all()  # every query has a correct view somewhere: recall 1 is reachable
    r1, r5, r10 = (_recall(ranked, good, k) for k in (1, 5, 10))
    n = small_map.n_views
    chance5 = float(np.mean([1 - comb(n - int(m), 5) / comb(n, 5) for m in good.sum(axis=1)]))
    print(f"\nrecall@1/5/10 within {RADIUS_M:g} m: {r1:.2f} {r5:.2f} {r10:.2f}; chance@5 {chance5:.2f}; {n} views")
    assert r1 <= r5 <= r10
    assert r5 >= 0.7  # measured 0.80-0.95 over ten query seeds (this one: 0.95)
    assert r5 >= chance5 + 0.3

    # The same search in an index whose rows were shuffled (row j holds another view's
    # descriptor): the ids no longer name the views that matched, and recall falls to chance.
    from meshloc.retrieval import FeatureIndex

    perm = np.random.default_rng(3).permutation(n)
    _, wrong = FeatureIndex.build(np.ascontiguousarray(small_map.descriptors[perm])).search(q, 10)
    r5_wrong = _recall(wrong, good, 5)
    print(f"shuffled index: recall@5 {r5_wrong:.2f}")
    assert r5_wrong <= r5 - 0.3
    # and it is the permutation that breaks it: undoing it restores the ranking exactly
    assert np.array_equal(perm[wrong], ranked)

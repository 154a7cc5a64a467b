"""Map building over a streamed mesh (MapConfig.mesh_memory, meshloc.mapping.tiling): the same plan
and the same map as the fully loaded mesh when the radius holds the city, chunks grouped by cell."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from meshloc.errors import InputError
from meshloc.mapping import MapConfig, build_map, plan_map
from meshloc.mapping.tiling import StreamSpec, cell_keys, order_batches, worker_runs
from meshloc.mapping.workers import ViewBatch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import test_mapping  # noqa: E402,F401  (registers the stand-in descriptor test-hist)

CAMERA = "PINHOLE 96 72 83.1 83.1 48 36"


@pytest.fixture(scope="module")
def tiles_dataset(tmp_path_factory) -> Path:
    """The synthetic city (size 2) with its map mesh as 3D Tiles (64 m cells), roads and 2 queries."""
    from meshloc.synth import CityParams, generate_city_dataset

    p = CityParams(seed=3, size=2, n_queries=2, image_width=96, texture_ppm=4.0, ground_ppm=2.5,
                   map_texture_scale=0.25)
    return generate_city_dataset(tmp_path_factory.mktemp("ds") / "city", p, mesh_format="3dtiles").root


def config(**kw) -> MapConfig:
    base = dict(spacing=12.0, yaws=2, camera=CAMERA, descriptor="test-hist", descriptor_options={}, chunk_size=8,
                plugins=("test_mapping",))
    return MapConfig(**{**base, **kw})


def test_streaming_leaves_the_default_config_hash_alone():
    d = MapConfig().content_json()
    assert not {"mesh_memory", "stream_radius", "stream_max_sse"} & set(d)
    s = MapConfig(mesh_memory=1 << 30).content_json()
    assert s["stream_radius"] == 200.0 and "mesh_memory" not in s
    assert MapConfig(mesh_memory=1 << 30).content_json() == MapConfig(mesh_memory=2 << 30).content_json()
    with pytest.raises(ValueError, match="mesh_memory"):
        MapConfig(mesh_memory=-5)


def test_the_store_bits_enter_the_config_hash_only_when_not_the_original_eight():
    # 8-bit maps (built before 6 became the default) keep their hash; the 6-bit default is hashed
    assert "local_descriptor_bits" not in MapConfig(local_descriptor_bits=8).content_json()
    assert MapConfig().content_json()["local_descriptor_bits"] == 6
    with pytest.raises(ValueError, match="local_descriptor_bits"):
        MapConfig(local_descriptor_bits=9)


def test_streamed_plan_equals_the_full_plan(tiles_dataset):
    full = plan_map(tiles_dataset, config())
    streamed = plan_map(tiles_dataset, config(mesh_memory=64 << 20, stream_radius=50.0))
    assert streamed.scene is None and full.scene is not None
    assert streamed.dropped == full.dropped and streamed.n_views == full.n_views > 50
    a, b = full.views, streamed.views
    np.testing.assert_array_equal(a[["x", "y", "yaw"]].to_numpy(), b[["x", "y", "yaw"]].to_numpy())
    assert np.abs(a["z"].to_numpy() - b["z"].to_numpy()).max() < 1e-3


def test_streamed_build_equals_the_full_build(tiles_dataset, tmp_path):
    full = build_map(tiles_dataset, tmp_path / "full", config(max_views=40), progress=False)
    streamed = build_map(tiles_dataset, tmp_path / "streamed",
                         config(max_views=40, mesh_memory=256 << 20, stream_radius=2000.0), progress=False)
    assert streamed.n_views == full.n_views == 40
    np.testing.assert_allclose(streamed.descriptors, full.descriptors, atol=1e-6)
    assert streamed.manifest["config"]["stream_radius"] == 2000.0
    # a small radius leaves distant buildings out of some views: still a complete map
    near = build_map(tiles_dataset, tmp_path / "near", config(max_views=40, mesh_memory=256 << 20, stream_radius=20.0),
                     progress=False)
    assert near.n_views == 40 and not np.allclose(near.descriptors, full.descriptors, atol=1e-6)


def test_a_cap_too_small_for_the_tiles_is_one_clear_error(tiles_dataset, tmp_path):
    with pytest.raises(InputError, match="over the mesh memory cap"):
        build_map(tiles_dataset, tmp_path / "m", config(max_views=8, mesh_memory=10_000), progress=False)


def test_chunks_are_ordered_by_cell_and_keep_their_numbers():
    spec = StreamSpec(1 << 30, radius_m=60.0)  # 10 m cells
    xs = [5.0, 95.0, 12.0, 91.0, 3.0, 55.0]
    batches = [ViewBatch(k, np.array([k]), np.array([[x, 0.0, 1.6, 0.0, 0.0]])) for k, x in enumerate(xs)]
    order = [b.chunk for b in order_batches(batches, spec)]
    assert sorted(order) == list(range(6))
    cells = cell_keys(np.array([[xs[k], 0, 1.6] for k in order]), spec.cell_m)[:, 0]
    assert list(cells) == sorted(cells)  # one row of cells: Z-order is x order
    assert order_batches(batches, None) == batches
    assert worker_runs(5, ["a", "b"]) == ["a", "a", "a", "b", "b"] and worker_runs(3, []) == []


def test_cli_parses_the_mesh_memory(tiles_dataset, tmp_path):
    from typer.testing import CliRunner

    from meshloc.cli import app

    r = CliRunner().invoke(app, ["map", "plan", "--dataset", str(tiles_dataset), "--out", str(tmp_path / "p.png"),
                                 "--mesh-memory", "64MiB", "--stream-radius", "80"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["map", "plan", "--dataset", str(tiles_dataset), "--mesh-memory", "lots"])
    assert r.exit_code == 2 and "--mesh-memory" in r.output

"""The catalogue of broken inputs, tried as a new user would: through the command line.

Each case breaks one thing in an otherwise valid dataset, map or folder and runs the command a
user would run. Every one must end with exit code 2 and exactly one ``error:`` line that names
the file and the problem, and leave nothing half-written (no results or map folder created, an
existing folder unchanged). The exception is a truncated query image under ``localize``: one bad
query must not stop the others, so it becomes that query's ``no_fix`` ("bad input").

Small fixtures: the tiny dataset of tests/test_datasets.py, a map of the built-in example scene
(a handful of 96x72 views), the synthetic ZInD tour of tests/test_zind.py.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from meshloc.cli import app

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_datasets import make_dataset  # noqa: E402  (a small valid dataset: PLY plane, 3 queries)
from test_zind import synthetic_tour  # noqa: E402  (a two-room ZInD tour with its panoramas)

CRS = "EPSG:32633"
ORIGIN = (391000.0, 5820000.0, 34.0)
CAMERA = "PINHOLE 96 72 83.1 83.1 48 36"
runner = CliRunner()

VALID_OSM = """<?xml version="1.0" encoding="UTF-8"?>
<osm version="0.6">
  <node id="1" lat="52.0" lon="13.0"/><node id="2" lat="52.0003" lon="13.0004"/>
  <way id="10"><nd ref="1"/><nd ref="2"/><tag k="highway" v="residential"/></way>
</osm>
"""


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def snapshot(folder: Path) -> dict[str, str]:
    """{relative path: content hash} of every file below ``folder`` (links listed, not followed)."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_symlink():
            out[str(p.relative_to(folder))] = "-> " + os.readlink(p)
        elif p.is_file():
            out[str(p.relative_to(folder))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def one_error(res, where, *needles: str) -> str:
    """The single ``error:`` line of a user error (exit 2, no traceback): it starts with the file
    ``where`` (a path, or an option name such as ``--camera``) and its problem holds every needle
    (looked for after the path, which could hold the same words)."""
    assert res.exit_code == 2, (res.exit_code, res.output, res.exception)
    lines = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, res.output
    assert "Traceback" not in res.output
    prefix = "error: " if where is None else f"error: {where}"
    assert lines[0].startswith(prefix), (prefix, lines[0])
    problem = lines[0][len(prefix):]
    for n in needles:
        assert n in problem, (n, lines[0])
    if os.environ.get("MESHLOC_CATALOGUE"):  # the note's catalogue table: case -> the line a user sees
        with open(os.environ["MESHLOC_CATALOGUE"], "a") as f:
            f.write(json.dumps({"case": os.environ.get("PYTEST_CURRENT_TEST", "?"), "line": lines[0]}) + "\n")
    return problem


def jpeg(path: Path, w: int, h: int, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur((rng.random((h, w, 3)) * 255).astype(np.uint8), (0, 0), 2)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(buf.tobytes())
    return buf.tobytes()


def truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def edit_json(path: Path, **changes) -> None:
    obj = json.loads(path.read_text())
    obj.update(changes)
    path.write_text(json.dumps(obj, indent=2))


def append_query(root: Path, line: str) -> None:
    with open(root / "queries.txt", "a") as f:
        f.write(line + "\n")


# ---------------------------------------------------------------------------- fixtures
@pytest.fixture()
def dataset(tmp_path) -> Path:
    """A valid georeferenced dataset (make_dataset) with a JPEG query and a valid roads.osm."""
    root, _ = make_dataset(tmp_path)
    jpeg(root / "queries" / "c.jpg", 64, 48)
    append_query(root, "c.jpg PINHOLE 64 48 50 50 32 24")
    (root / "roads.osm").write_text(VALID_OSM)
    edit_json(root / "dataset.json", roads="roads.osm")
    return root


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """(dataset folder, map folder): the example scene, a tiny grid map, one good JPEG query."""
    from meshloc.datasets import DatasetInfo, Query, write_dataset
    from meshloc.geometry.camera import Camera
    from meshloc.geometry.pose import Pose
    from meshloc.geometry.scene import MeshScene
    from meshloc.mapping import MapConfig, build_map
    from meshloc.meshes.io import save_scene
    from meshloc.synth.primitives import example_scene

    root = tmp_path_factory.mktemp("world")
    ds = root / "ds"
    (ds / "mesh").mkdir(parents=True)
    save_scene(MeshScene(example_scene().parts, origin=np.array(ORIGIN), crs=CRS), ds / "mesh" / "scene.glb")
    info = DatasetInfo(name="broken-inputs", kind="outdoor", crs=CRS, origin=ORIGIN, mesh=("mesh/scene.glb",))
    jpeg(root / "src" / "q.jpg", 96, 72)
    cam = Camera.from_colmap(CAMERA)
    write_dataset(ds, info, [Query("q.jpg", cam, root / "src" / "q.jpg")],
                  gt={"q.jpg": Pose.from_yaw_pitch([0.0, -15.0, 1.6], 0.0, 0.0)})
    cfg = MapConfig(sampler="grid", grid_spacing=16.0, yaws=2, camera=CAMERA, descriptor="vlad-xfeat",
                    descriptor_options={"input_size": [96, 72], "n_clusters": 8, "pca_dim": 8},
                    chunk_size=64, fit_views=12)
    build_map(ds, root / "map", cfg, progress=False)
    return ds, root / "map"


@pytest.fixture()
def map_copy(world, tmp_path) -> Path:
    dst = tmp_path / "map"
    shutil.copytree(world[1], dst)
    return dst


LOCALIZE = ("--strategy", "gfr", "--matcher", "orb", "--threads", "1", "--quiet")


# ---------------------------------------------------------------------------- the valid baseline
def test_the_fixtures_are_valid(dataset, world, tmp_path):
    """The baseline every case breaks: without it, a case could pass for an unrelated reason."""
    res = invoke("dataset", "check", dataset)
    assert res.exit_code == 0 and res.stdout.strip().endswith("valid"), res.output
    res = invoke("map", "info", world[1])
    assert res.exit_code == 0 and "views" in res.stdout, res.output
    res = invoke("localize", "--map", world[1], "--dataset", world[0], "--out", tmp_path / "res", *LOCALIZE)
    assert res.exit_code == 0, res.output
    assert (tmp_path / "res" / "results.csv").is_file()


# ---------------------------------------------------------------------------- images
def test_truncated_jpeg_fails_dataset_check(dataset):
    truncate(dataset / "queries" / "c.jpg")
    before = snapshot(dataset)
    one_error(invoke("dataset", "check", dataset), dataset / "queries" / "c.jpg", ": image is truncated")
    assert snapshot(dataset) == before


def test_truncated_query_is_a_bad_input_no_fix(world, tmp_path):
    """localize goes on with the other queries: the truncated one is a no_fix, never a grey image."""
    ds = tmp_path / "ds"
    shutil.copytree(world[0], ds)
    truncate(ds / "queries" / "q.jpg")
    res = invoke("localize", "--map", world[1], "--dataset", ds, "--out", tmp_path / "res", *LOCALIZE)
    assert res.exit_code == 0, res.output
    rows = list(csv.DictReader(open(tmp_path / "res" / "results.csv")))
    assert [(r["name"], r["status"]) for r in rows] == [("q.jpg", "no_fix")]
    assert rows[0]["reason"].startswith("bad input:") and rows[0]["reason"].endswith(": image is truncated: the JPEG "
                                                                                   "data ends before the last pixel")


# ---------------------------------------------------------------------------- roads, cameras
def test_garbage_roads_osm(dataset):
    (dataset / "roads.osm").write_bytes(b"\x89garbage, not XML\x00\x01" * 20)
    one_error(invoke("dataset", "check", dataset), str(dataset / "roads.osm"), "not a readable OSM XML file")


def test_equirectangular_must_be_2_to_1(dataset):
    jpeg(dataset / "queries" / "p.jpg", 640, 480)
    append_query(dataset, "p.jpg EQUIRECTANGULAR 640 480")
    one_error(invoke("dataset", "check", dataset), f"{dataset / 'queries.txt'}:5:", "twice the height", "640x480")


def test_huge_camera_in_queries_txt(dataset):
    append_query(dataset, "c2.jpg PINHOLE 100000 100000 5e4 5e4 5e4 5e4")
    one_error(invoke("dataset", "check", dataset), f"{dataset / 'queries.txt'}:5:", "100000x100000",
              "above the limit of 16384")


def test_huge_camera_on_the_command_line(dataset, tmp_path):
    res = invoke("render", "--mesh", dataset / "mesh" / "plane.ply", "--camera",
                 "PINHOLE 100000 100000 5e4 5e4 5e4 5e4", "--pose", "1 0 0 0 0 0 5", "--out", tmp_path / "r")
    one_error(res, "--camera", ": image size 100000x100000 is above the limit of 16384")
    assert not list(tmp_path.glob("r_*"))


def test_huge_camera_for_a_map(world, tmp_path):
    res = invoke("map", "build", "--dataset", world[0], "--out", tmp_path / "m", "--sampler", "grid",
                 "--camera", "PINHOLE 100000 100000 5e4 5e4 5e4 5e4", "--no-progress")
    one_error(res, "--camera", ": image size 100000x100000 is above the limit")
    assert not (tmp_path / "m").exists()  # no work/ left behind


def test_huge_width_on_the_command_line(dataset, tmp_path):
    res = invoke("render", "--dataset", dataset, "--query", "a.png", "--width", "100000", "--out", tmp_path / "r")
    one_error(res, "--width 100000", ": image size 100000x75000 is above the limit")
    assert not list(tmp_path.glob("r_*"))


# ---------------------------------------------------------------------------- paths leading out
@pytest.mark.parametrize("mesh_path", ["../../plane.ply", "ABSOLUTE"])
def test_mesh_path_outside_the_dataset(dataset, mesh_path):
    outside = dataset.parent.parent / "plane.ply"
    shutil.copyfile(dataset / "mesh" / "plane.ply", outside)
    mesh_path = str(outside) if mesh_path == "ABSOLUTE" else mesh_path
    edit_json(dataset / "dataset.json", mesh=[mesh_path])
    line = one_error(invoke("dataset", "check", dataset), str(dataset / "dataset.json"), mesh_path,
                     "--allow-outside-paths")
    assert ("absolute path" in line) == (mesh_path == str(outside))
    # the flag is the user's explicit consent: the same folder then checks out
    res = invoke("dataset", "check", dataset, "--allow-outside-paths")
    assert res.exit_code == 0, res.output


def test_roads_path_outside_the_dataset(dataset):
    edit_json(dataset / "dataset.json", roads="../roads.osm")
    (dataset.parent / "roads.osm").write_text(VALID_OSM)
    one_error(invoke("dataset", "check", dataset), str(dataset / "dataset.json"), "roads file '../roads.osm'",
              "resolves outside")


def test_symlinked_query_image_leading_out(dataset):
    outside = dataset.parent / "elsewhere.jpg"
    shutil.move(dataset / "queries" / "c.jpg", outside)
    os.symlink(outside, dataset / "queries" / "c.jpg")
    one_error(invoke("dataset", "check", dataset), str(dataset / "queries.txt"), "query image", "through a symlink")
    assert invoke("dataset", "check", dataset, "--allow-outside-paths").exit_code == 0


def _gltf_with_image_uri(root: Path, uri: str) -> None:
    """A one-triangle glTF whose texture is the file ``uri`` (buffer embedded as a data URI)."""
    import base64

    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32).tobytes()
    uv = np.array([[0, 0], [1, 0], [0, 1]], np.float32).tobytes()
    idx = np.array([0, 1, 2], np.uint16).tobytes() + b"\0\0"
    blob = pos + uv + idx
    gltf = {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "indices": 2, "material": 0}]}],
        "materials": [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}],
        "textures": [{"source": 0}], "images": [{"uri": uri}],
        "buffers": [{"byteLength": len(blob),
                     "uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode()}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36},
                        {"buffer": 0, "byteOffset": 36, "byteLength": 24},
                        {"buffer": 0, "byteOffset": 60, "byteLength": 6}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
                       "min": [0, 0, 0], "max": [1, 1, 0]},
                      {"bufferView": 1, "componentType": 5126, "count": 3, "type": "VEC2"},
                      {"bufferView": 2, "componentType": 5123, "count": 3, "type": "SCALAR"}],
    }
    (root / "mesh" / "tri.gltf").write_text(json.dumps(gltf))


def test_gltf_image_uri_leading_out(dataset):
    cv2.imwrite(str(dataset.parent / "secret.png"), np.full((8, 8, 3), 200, np.uint8))
    _gltf_with_image_uri(dataset, "../../secret.png")
    edit_json(dataset / "dataset.json", mesh=["mesh/tri.gltf"])
    one_error(invoke("dataset", "check", dataset), str(dataset / "mesh" / "tri.gltf"), "image 0",
              "'../../secret.png' resolves outside")
    # the same file one level down, inside the dataset, loads: the refusal is about the path only
    shutil.copyfile(dataset.parent / "secret.png", dataset / "secret.png")
    _gltf_with_image_uri(dataset, "../secret.png")
    res = invoke("dataset", "check", dataset)
    assert res.exit_code == 0, res.output


def test_obj_map_kd_leading_out(dataset):
    cv2.imwrite(str(dataset.parent / "tex.png"), np.full((8, 8, 3), 90, np.uint8))
    (dataset / "mesh" / "m.obj").write_text("mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\n"
                                           "usemtl a\nf 1/1 2/2 3/3\n")
    (dataset / "mesh" / "m.mtl").write_text("newmtl a\nKd 1 1 1\nmap_Kd ../../tex.png\n")
    edit_json(dataset / "dataset.json", mesh=["mesh/m.obj"])
    one_error(invoke("dataset", "check", dataset), f"{dataset / 'mesh' / 'm.mtl'}:3:", "map_Kd texture",
              "resolves outside")


def test_zind_image_path_leading_out(tmp_path):
    tour = synthetic_tour(tmp_path / "tour")
    data = json.loads((tour / "zind_data.json").read_text())
    pano = data["merger"]["floor_01"]["complete_room_01"]["partial_room_01"]["pano_1"]
    pano["image_path"] = "../../../etc/hostname"
    (tour / "zind_data.json").write_text(json.dumps(data))
    one_error(invoke("indoor", "zind", tour, "--out", tmp_path / "out"), str(tour / "zind_data.json"),
              "image_path '../../../etc/hostname' resolves outside")
    assert not (tmp_path / "out").exists()


def test_zind_symlink_dataset_needs_the_flag(tmp_path):
    """`indoor zind --symlink` links to the tour's images, outside the dataset: deliberate, and said."""
    tour = synthetic_tour(tmp_path / "tour")
    res = invoke("indoor", "zind", tour, "--out", tmp_path / "ds", "--symlink")
    assert res.exit_code == 0, res.output
    one_error(invoke("dataset", "check", tmp_path / "ds"), tmp_path / "ds" / "queries.txt", "(through a symlink)",
              "--allow-outside-paths")
    res = invoke("dataset", "check", tmp_path / "ds", "--allow-outside-paths")
    assert res.exit_code == 0, res.output


# ---------------------------------------------------------------------------- damaged maps
def _remove(m: Path, name: str) -> None:
    (m / name).unlink()


def _truncate(m: Path, name: str) -> None:
    truncate(m / name)


@pytest.mark.parametrize("name,damage,problem", [
    ("descriptors.npy", _remove, "missing from the map folder"),
    ("index.faiss", _truncate, "bytes, the manifest says"),
    ("views.parquet", _truncate, "bytes, the manifest says"),
    ("descriptor/state.npz", _remove, "missing from the map folder"),
], ids=["descriptors-removed", "index-truncated", "views-truncated", "state-removed"])
@pytest.mark.parametrize("command", ["map info", "localize"])
def test_damaged_map(world, map_copy, tmp_path, name, damage, problem, command):
    damage(map_copy, name)
    if command == "map info":
        res = invoke("map", "info", map_copy)
    else:
        res = invoke("localize", "--map", map_copy, "--dataset", world[0], "--out", tmp_path / "res", *LOCALIZE)
    one_error(res, map_copy / name, problem, "(the map is damaged; rebuild it)")
    assert not (tmp_path / "res").exists()


# ---------------------------------------------------------------------------- the network
def test_stored_allow_network_is_refused(world, map_copy, tmp_path, monkeypatch):
    """A map whose descriptor.json says allow_network: true (size and SHA-256 in the manifest made to
    match, as a tampered map would) is refused when loaded; torch.hub is never reached."""
    import torch

    def no_hub(*a, **k):
        raise AssertionError(f"torch.hub.load called with {a}")

    monkeypatch.setattr(torch.hub, "load", no_hub)
    dj = map_copy / "descriptor" / "descriptor.json"
    info = json.loads(dj.read_text())
    info["options"]["allow_network"] = True
    dj.write_text(json.dumps(info))
    man = json.loads((map_copy / "manifest.json").read_text())
    man["files"]["descriptor/descriptor.json"] = {"bytes": dj.stat().st_size,
                                                  "sha256": hashlib.sha256(dj.read_bytes()).hexdigest()}
    (map_copy / "manifest.json").write_text(json.dumps(man))
    res = invoke("localize", "--map", map_copy, "--dataset", world[0], "--out", tmp_path / "res", *LOCALIZE)
    one_error(res, dj, ": stored option allow_network=True is refused", "--allow-network")
    assert not (tmp_path / "res").exists()


def test_map_settings_cannot_enable_the_network(world, tmp_path):
    res = invoke("map", "build", "--dataset", world[0], "--out", tmp_path / "m", "--sampler", "grid",
                 "--descriptor-opt", "allow_network=true", "--no-progress")
    one_error(res, None, "allow_network is not accepted", "--allow-network")
    assert not (tmp_path / "m").exists()


@pytest.mark.parametrize("spec", ["gmberton/cosplace", "gmberton/cosplace@main", "gmberton/cosplace@abc1234", "true"])
def test_unpinned_allow_network_is_refused(world, tmp_path, spec):
    res = invoke("map", "build", "--dataset", world[0], "--out", tmp_path / "m", "--sampler", "grid",
                 "--descriptor", "cosplace", "--allow-network", spec, "--no-progress")
    one_error(res, "--allow-network", " must name a torch.hub repository pinned to a commit", repr(spec))
    assert not (tmp_path / "m").exists()


# ---------------------------------------------------------------------------- synth --overwrite
def test_synth_overwrite_refuses_a_folder_it_did_not_make(tmp_path):
    out = tmp_path / "work"
    (out / "mesh").mkdir(parents=True)
    (out / "queries").mkdir()
    (out / "mesh" / "survey.ply").write_text("precious")
    (out / "queries" / "IMG_0001.jpg").write_bytes(b"\xff\xd8 precious")
    (out / "dataset.json").write_text("{}")
    before = snapshot(out)
    res = invoke("synth", "city", "--out", out, "--size", "1", "--queries", "1", "--overwrite")
    one_error(res, out, ": not made by `meshloc synth city` (no .meshloc-synth.json)", "deletes nothing")
    assert snapshot(out) == before

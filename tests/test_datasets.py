"""Dataset folders: write -> load round trips, strict parsing with file:line errors, validate()."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from meshloc.geometry.camera import Camera
from meshloc.datasets import Dataset, DatasetInfo, Prior, Query, write_dataset
from meshloc.errors import InputError
from meshloc.geometry.geo import GeoFrame
from meshloc.geometry.pose import Pose
from meshloc.datasets.poses import read_poses, write_poses

ORIGIN = (292500.0, 2730800.0, 10.0)
CRS = "EPSG:32651"


def _plane_ply(path: Path) -> None:
    """A 20 x 20 m square at z = 0 (two triangles), ASCII PLY."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
                    "property float z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n"
                    "-10 -10 0\n10 -10 0\n10 10 0\n-10 10 0\n3 0 1 2\n3 0 2 3\n")


def _image(path: Path, w: int, h: int, seed: int) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)
    assert cv2.imwrite(str(path), img)
    return path


def make_dataset(tmp_path: Path, georeferenced: bool = True) -> tuple[Path, dict]:
    """Generate a small dataset with write_dataset; returns its folder and what went in."""
    src = tmp_path / "src"
    root = tmp_path / "ds"
    _plane_ply(root / "mesh" / "plane.ply")
    queries = [
        Query("a.png", Camera.pinhole(64, 48, 50.0, 52.0, 31.5, 24.25), _image(src / "a.png", 64, 48, 0)),
        Query("sub/b.png", Camera("OPENCV", 32, 24, (30.0, 30.0, 16.0, 12.0, -0.1, 0.01, 1e-3, -2e-3)),
              _image(src / "b.png", 32, 24, 1)),
        Query("pano.png", Camera.equirectangular(64, 32), _image(src / "pano.png", 64, 32, 2)),
    ]
    gt = {
        "a.png": Pose.from_yaw_pitch([1.0, 2.0, 1.5], 30.0, -10.0, 2.0),
        "sub/b.png": Pose.look_at([5.0, -3.0, 2.0], [0.0, 0.0, 0.0]),
    }
    info = DatasetInfo(name="tiny", kind="outdoor", crs=CRS if georeferenced else None,
                       origin=ORIGIN if georeferenced else (0.0, 0.0, 0.0), mesh=("mesh/plane.ply",),
                       source="generated", license="CC0", notes="test", extra={"version": 2})
    frame = GeoFrame(info.crs, info.origin_array)
    xyz = {"a.png": [3.0, 4.0, 1.0], "pano.png": [-2.5, 7.25, 2.0]}
    priors = {
        "a.png": Prior.from_local("a.png", xyz["a.png"], frame, h_acc_m=3.0, v_acc_m=5.0, heading_deg=45.0,
                                  heading_acc_deg=10.0),
        "pano.png": Prior.from_local("pano.png", xyz["pano.png"], frame, h_acc_m=2.0),
    }
    write_dataset(root, info, queries, gt, priors)
    return root, {"info": info, "queries": queries, "gt": gt, "priors": priors, "xyz": xyz}


# ---------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("georeferenced", [True, False])
def test_write_load_round_trip(tmp_path, georeferenced):
    root, want = make_dataset(tmp_path, georeferenced)
    ds = Dataset.load(root)
    assert ds.info == want["info"]
    assert ds.info.extra == {"version": 2}
    assert ds.names == [q.name for q in want["queries"]]  # file order kept
    for q, w in zip(ds.queries, want["queries"]):
        assert q.camera == w.camera  # exact: parameters are written with repr()
        assert q.image_path == root / "queries" / w.name
        assert q.image_path.read_bytes() == w.image_path.read_bytes()
    assert set(ds.gt) == set(want["gt"])
    for n, p in want["gt"].items():
        np.testing.assert_allclose(ds.gt[n].R, p.R, atol=1e-9)
        np.testing.assert_allclose(ds.gt[n].t, p.t, atol=1e-8)
    assert set(ds.priors) == {"a.png", "pano.png"}
    for n, xyz in want["xyz"].items():
        np.testing.assert_allclose(ds.priors[n].local_xyz, xyz, atol=1e-6)
    a = ds.priors["a.png"]
    assert (a.h_acc_m, a.v_acc_m, a.heading_deg, a.heading_acc_deg) == (3.0, 5.0, 45.0, 10.0)
    p = ds.priors["pano.png"]
    assert p.h_acc_m == 2.0 and p.v_acc_m is None and p.heading_deg is None and p.local_yaw_deg is None
    if georeferenced:
        assert a.x is None and a.lat is not None
    else:
        assert (a.x, a.y, a.z) == (3.0, 4.0, 1.0) and a.lat is None
        assert a.local_yaw_deg == 45.0  # no CRS: heading is already relative to local +y
    assert ds.validate() == []
    assert ds.mesh_paths == [root / "mesh" / "plane.ply"]
    assert ds.roads_path is None


def test_priors_against_independent_projection(tmp_path):
    """lat/lon written by hand (pyproj directly) -> local_xyz = UTM - origin; heading -> grid yaw."""
    import pyproj

    root, _ = make_dataset(tmp_path)
    tr = pyproj.Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)
    e, n = ORIGIN[0] + 123.0, ORIGIN[1] - 45.5
    lon, lat = tr.transform(e, n)
    (root / "priors.csv").write_text(
        "# written by hand\nname,lat,lon,alt,heading_deg\n"
        f"a.png,{lat!r},{lon!r},57.0,90\nsub/b.png,{lat!r},{lon!r},,\n")
    ds = Dataset.load(root)
    np.testing.assert_allclose(ds.priors["a.png"].local_xyz, [123.0, -45.5, 57.0 - ORIGIN[2]], atol=1e-6)
    assert np.isnan(ds.priors["sub/b.png"].local_xyz[2])  # no altitude given
    # Transverse Mercator convergence: tan(gamma) = tan(lon - lon0) sin(lat); UTM 51N lon0 = 123 E.
    gamma = math.degrees(math.atan(math.tan(math.radians(lon - 123.0)) * math.sin(math.radians(lat))))
    assert gamma < -0.8  # west of the central meridian
    assert ds.priors["a.png"].local_yaw_deg == pytest.approx(90.0 - gamma, abs=0.01)


def test_comments_blank_lines_and_order(tmp_path):
    root, _ = make_dataset(tmp_path)
    (root / "queries.txt").write_text("# header comment\n\npano.png EQUIRECTANGULAR 64 32\n"
                                      "   \n# another\na.png pinhole 64 48 50 52 31.5 24.25\n")
    (root / "gt_poses.txt").write_text("\n# poses\na.png 1 0 0 0 1 2 3\n")
    (root / "priors.csv").unlink()
    ds = Dataset.load(root)
    assert ds.names == ["pano.png", "a.png"]
    assert ds.queries[1].camera.model == "PINHOLE"
    np.testing.assert_allclose(ds.gt["a.png"].t, [1, 2, 3])
    assert ds.priors == {}


def test_poses_io_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    poses = {}
    for i in range(5):
        q = rng.normal(size=4)
        poses[f"seq{i % 2}/img_{i}.jpg"] = Pose.from_qt(q / np.linalg.norm(q), rng.normal(size=3) * 100)
    path = tmp_path / "out" / "poses.txt"
    write_poses(path, poses, header="estimated by a test\nformat: name qw qx qy qz tx ty tz")
    assert sorted(p.name for p in path.parent.iterdir()) == ["poses.txt"]  # no temp file left
    lines = path.read_text().splitlines()
    assert lines[0].startswith("# ") and len(lines) == 2 + len(poses)
    assert all(len(line.split()) == 8 and float(line.split()[1]) >= 0 for line in lines[2:])
    back = read_poses(path)
    assert list(back) == list(poses)
    for n, p in poses.items():
        np.testing.assert_allclose(back[n].R, p.R, atol=1e-9)
        np.testing.assert_allclose(back[n].center, p.center, atol=1e-6)
    with pytest.raises(ValueError, match="whitespace"):
        write_poses(tmp_path / "bad.txt", {"a b.jpg": Pose.identity()})


def test_names_with_commas_survive_priors_csv(tmp_path):
    root, want = make_dataset(tmp_path, georeferenced=False)
    img = root / "queries" / "a.png"
    q = [Query("x,1.png", want["queries"][0].camera, img)]
    write_dataset(tmp_path / "c", want["info"], q, priors={"x,1.png": Prior.from_local("x,1.png", [1, 2, 3])})
    ds = Dataset.load(tmp_path / "c")
    np.testing.assert_array_equal(ds.priors["x,1.png"].local_xyz, [1, 2, 3])


def test_write_dataset_rejects_inconsistent_input(tmp_path):
    _, want = make_dataset(tmp_path)
    with pytest.raises(ValueError, match="not among the queries"):
        write_dataset(tmp_path / "x", want["info"], want["queries"][:1], want["gt"])
    with pytest.raises(ValueError, match="whitespace"):
        q0 = want["queries"][0]
        write_dataset(tmp_path / "z", want["info"], [Query("a b.png", q0.camera, q0.image_path)])
    bad = DatasetInfo("x", "underwater", None, (0, 0, 0), ("m.ply",))
    with pytest.raises(InputError, match="kind"):
        write_dataset(tmp_path / "y", bad, want["queries"])


# ---------------------------------------------------------------------------- malformed files
QUERY_OK = "a.png PINHOLE 64 48 50 52 31.5 24.25"

# (file, lines; the bad one is line 4 unless stated, expected line, text in the message)
MALFORMED = [
    ("queries.txt", ["# c", "", QUERY_OK, "sub/b.png PINHOLE 32 24 30 30 16"], 4, "takes 4 parameters"),
    ("queries.txt", ["# c", "", QUERY_OK, "sub/b.png PINHOLE 32 24 30 x 16 12"], 4, "non-numeric value 'x' for fy"),
    ("queries.txt", ["# c", "", QUERY_OK, "sub/b.png PINHOLE 32 24 30 nan 16 12"], 4, "finite"),
    ("queries.txt", ["# c", "", QUERY_OK, "sub/b.png PINHOLE 32 24 inf 30 16 12"], 4, "finite"),
    ("queries.txt", ["# c", "", QUERY_OK, "sub/b.png FISHEYE 32 24 30 16 12"], 4, "unknown camera model 'FISHEYE'"),
    ("queries.txt", ["# c", "", QUERY_OK, "sub/b.png PINHOLE 32.5 24 30 30 16 12"], 4, "width must be an integer"),
    ("queries.txt", ["# c", "", QUERY_OK, "sub/b.png PINHOLE 32 24 -30 30 16 12"], 4, "focal length"),
    ("queries.txt", ["# c", "", QUERY_OK, "sub/b.png PINHOLE"], 4, "columns"),
    ("queries.txt", ["# c", "", QUERY_OK, "", QUERY_OK], 5, "duplicate name 'a.png' (first on line 3)"),
    ("queries.txt", ["# c", "", QUERY_OK, "missing.png PINHOLE 32 24 30 30 16 12"], 4, "'missing.png' not found"),
    ("queries.txt", ["# c", "", QUERY_OK, "../a.png PINHOLE 32 24 30 30 16 12"], 4, "relative path"),
    ("gt_poses.txt", ["# c", "a.png 1 0 0 0 1 2 3", "", "sub/b.png 1 0 0 0 1 2"], 4, "expected 8 columns"),
    ("gt_poses.txt", ["# c", "a.png 1 0 0 0 1 2 3", "", "sub/b.png 1 0 0 0 1 2 z"], 4, "non-numeric value 'z' for tz"),
    ("gt_poses.txt", ["# c", "a.png 1 0 0 0 1 2 3", "", "sub/b.png 1 0 0 0 1 NaN 3"], 4, "ty is 'NaN'"),
    ("gt_poses.txt", ["# c", "a.png 1 0 0 0 1 2 3", "", "sub/b.png 0 0 0 0 1 2 3"], 4, "norm 0"),
    ("gt_poses.txt", ["# c", "a.png 1 0 0 0 1 2 3", "", "sub/b.png 0.99 0 0 0 1 2 3"], 4, "norm 0.99,"),
    ("gt_poses.txt", ["# c", "a.png 1 0 0 0 1 2 3", "", "zzz.png 1 0 0 0 1 2 3"], 4, "'zzz.png' is not in the query"),
    ("gt_poses.txt", ["# c", "a.png 1 0 0 0 1 2 3", "", "a.png 1 0 0 0 1 2 3"], 4, "duplicate name 'a.png'"),
    ("priors.csv", ["name,lat,lon,alt", "a.png,24.6,120.9,5", "# c", "pano.png,24.6,120.9"], 4, "expected 4 fields"),
    ("priors.csv", ["name,lat,lon,alt", "a.png,24.6,120.9,5", "# c", "pano.png,24.6,east,5"], 4, "for lon"),
    ("priors.csv", ["name,lat,lon,alt", "a.png,24.6,120.9,5", "# c", "pano.png,24.6,120.9,inf"], 4, "finite"),
    ("priors.csv", ["name,lat,lon,alt", "a.png,24.6,120.9,5", "# c", "pano.png,124.6,120.9,1"], 4, "outside [-90"),
    ("priors.csv", ["name,lat,lon,alt", "a.png,24.6,120.9,5", "# c", "pano.png,,120.9,1"], 4, "lat is empty"),
    ("priors.csv", ["name,lat,lon,alt", "a.png,24.6,120.9,5", "# c", "nope.png,24.6,120.9,1"], 4, "not in the query"),
    ("priors.csv", ["name,lat,lon,alt", "a.png,24.6,120.9,5", "# c", "a.png,24.6,120.9,1"], 4, "duplicate name"),
    ("priors.csv", ["# c", "", "", "name,x,y,z", "a.png,1,2,3"], 4, "column 'x' not allowed"),
    ("priors.csv", ["# c", "", "", "name,lat,lon,speed", "a.png,1,2,3"], 4, "unknown column 'speed'"),
    ("priors.csv", ["# c", "", "", "name,lat,alt", "a.png,1,2"], 4, "lacks column lon"),
]


def _write_lines(path: Path, lines: list[str]) -> None:
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("fname,lines,line,text", MALFORMED, ids=[f"{m[0]}:{m[3]}" for m in MALFORMED])
def test_malformed_file_names_file_and_line(tmp_path, fname, lines, line, text):
    root, _ = make_dataset(tmp_path)
    _write_lines(root / fname, lines)
    with pytest.raises(InputError) as ei:
        Dataset.load(root)
    e = ei.value
    assert e.path == root / fname
    assert e.line == line
    assert text in e.problem
    assert str(e).startswith(f"{root / fname}:{line}: ")


def _json_line(text: str, key: str) -> int:
    return next(i for i, s in enumerate(text.splitlines(), 1) if s.strip().startswith(f'"{key}"'))


@pytest.mark.parametrize("key,value,text", [
    ("kind", "underwater", "'kind' must be one of outdoor, indoor"),
    ("origin", [1.0, 2.0], "'origin' must be 3 finite numbers"),
    ("origin", "0 0 0", "'origin' must be 3 finite numbers"),
    ("crs", "EPSG:99999999", "unknown CRS"),
    ("crs", "EPSG:4326", "not a projected CRS"),
    ("crs", "EPSG:2263", "metres are required"),
    ("mesh", [], "'mesh' must be a non-empty list"),
    ("name", "", "'name' must be a non-empty string"),
])
def test_malformed_dataset_json(tmp_path, key, value, text):
    root, _ = make_dataset(tmp_path)
    obj = json.loads((root / "dataset.json").read_text())
    obj[key] = value
    body = json.dumps(obj, indent=2)
    (root / "dataset.json").write_text(body)
    with pytest.raises(InputError) as ei:
        Dataset.load(root)
    assert ei.value.path == root / "dataset.json"
    assert text in ei.value.problem
    assert ei.value.line == _json_line(body, key)


def test_dataset_json_missing_keys_and_bad_syntax(tmp_path):
    root, _ = make_dataset(tmp_path)
    obj = json.loads((root / "dataset.json").read_text())
    del obj["mesh"], obj["crs"]
    (root / "dataset.json").write_text(json.dumps(obj))
    with pytest.raises(InputError, match="missing required keys crs, mesh"):
        Dataset.load(root)
    (root / "dataset.json").write_text('{\n  "name": "x",\n  "kind": "outdoor"\n  "crs": null\n}\n')
    with pytest.raises(InputError) as ei:
        Dataset.load(root)
    assert ei.value.line == 4 and "invalid JSON" in ei.value.problem
    (root / "dataset.json").unlink()
    with pytest.raises(InputError, match="dataset.json: not found"):
        Dataset.load(root)


def test_local_priors_need_xyz_columns(tmp_path):
    root, _ = make_dataset(tmp_path, georeferenced=False)
    _write_lines(root / "priors.csv", ["name,lat,lon", "a.png,1,2"])
    with pytest.raises(InputError) as ei:
        Dataset.load(root)
    assert ei.value.line == 1 and "crs: null" in ei.value.problem


# ---------------------------------------------------------------------------- validate()
def test_validate_reports_missing_mesh_and_wrong_image_size(tmp_path):
    root, _ = make_dataset(tmp_path)
    (root / "mesh" / "plane.ply").unlink()
    _image(root / "queries" / "a.png", 60, 48, 5)  # queries.txt says 64x48
    obj = json.loads((root / "dataset.json").read_text())
    obj["roads"] = "roads.osm"
    (root / "dataset.json").write_text(json.dumps(obj))
    problems = Dataset.load(root).validate()
    assert len(problems) == 3
    assert any("plane.ply not found" in p for p in problems)
    assert any("roads.osm not found" in p for p in problems)
    assert any("a.png" in p and "60x48" in p and "64x48" in p for p in problems)


def test_shared_odm_toufeng_loads():
    root = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "odm-toufeng"
    if not root.is_dir():
        pytest.skip("shared data absent")
    ds = Dataset.load(root)
    assert ds.info.crs == "EPSG:32651" and len(ds.queries) == 1
    name = ds.names[0]
    assert ds.validate() == []
    # the README says the EXIF prior is 2.0-2.5 m from the SfM centre, altitude within 1 cm
    d = ds.priors[name].local_xyz - ds.gt[name].center
    assert 2.0 <= np.hypot(d[0], d[1]) <= 2.5 and abs(d[2]) < 0.01

"""The command line: --help everywhere, `dataset check`, `render` (embree) against analytic depth."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from meshloc.geometry.camera import Camera
from meshloc.cli import app
from meshloc.geometry.pose import Pose

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_datasets import make_dataset  # noqa: E402  (shared generator of a small dataset)

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
runner = CliRunner()


def invoke(*args: str):
    return runner.invoke(app, [str(a) for a in args])


def needs_embree():
    """Import what `render --backend embree` needs here, so that a broken module fails the test
    with its own traceback (instead of a skip or a CLI exit code)."""
    import meshloc.meshes.io  # noqa: F401
    import renderers.embree_backend  # noqa: F401


def plane_depth(camera: Camera, pose: Pose, half: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Analytic z-depth of the plane z = 0 (optionally only |x|, |y| <= half) per pixel centre."""
    rays = camera.rays()  # z = 1 in the camera frame, so the ray parameter is the z-depth
    dirs = rays @ pose.R  # R^T d, row-wise
    c = pose.center
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -c[2] / dirs[..., 2]
    hit = np.isfinite(s) & (s > 0)
    if half is not None:
        p = c[None, None, :2] + s[..., None] * dirs[..., :2]
        hit &= np.all(np.abs(p) <= half, axis=-1)
    return np.where(hit, s, 0.0), hit


def pose_arg(p: Pose) -> str:
    return " ".join(repr(float(v)) for v in (*p.qvec, *p.t))


# ---------------------------------------------------------------------------- help
@pytest.mark.parametrize("args", [[], ["render"], ["dataset"], ["dataset", "check"]])
def test_help(args):
    res = invoke(*args, "--help")
    assert res.exit_code == 0, res.output
    assert "Usage" in res.output
    if not args:
        assert "render" in res.output and "dataset" in res.output


def test_console_script_help():
    exe = REPO / ".venv" / "bin" / "meshloc"
    if not exe.exists():
        pytest.skip("console script not installed")
    out = subprocess.run([str(exe), "dataset", "check", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "directory" in out.stdout.lower() and "Traceback" not in out.stderr


# ---------------------------------------------------------------------------- dataset check
def test_check_generated_dataset(tmp_path):
    root, want = make_dataset(tmp_path)
    res = invoke("dataset", "check", root)
    assert res.exit_code == 0, res.output
    out = res.stdout
    assert "tiny (outdoor)" in out and "EPSG:32651" in out
    assert "3 queries: 2 with GT pose, 2 with prior" in out
    assert "EQUIRECTANGULAR 64x32 (1)" in out and "OPENCV 32x24 (1)" in out and "PINHOLE 64x48 (1)" in out
    assert "mesh/plane.ply: 2 faces" in out and "x [-10.00, 10.00]" in out
    assert "2 inside the mesh footprint bbox, 0 outside" in out
    # a.png: prior (3, 4, 1) vs GT centre (1, 2, 1.5): horizontal sqrt(8), vertical 0.5
    d = np.asarray(want["xyz"]["a.png"]) - want["gt"]["a.png"].center
    assert f"horizontal median {np.hypot(d[0], d[1]):.2f} m" in out
    assert f"vertical median {abs(d[2]):.2f} m" in out
    assert "lat [" in out


def test_check_reports_parse_error_as_one_line(tmp_path):
    root, _ = make_dataset(tmp_path)
    (root / "gt_poses.txt").write_text("# c\na.png 1 0 0 0 1 2 3\nsub/b.png 1 0 0 1 2 3\n")
    res = invoke("dataset", "check", root)
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert lines == [f"error: {root / 'gt_poses.txt'}:3: expected 8 columns 'name qw qx qy qz tx ty tz', got 7"]
    assert "Traceback" not in res.output


def test_check_reports_validation_problems(tmp_path):
    root, _ = make_dataset(tmp_path)
    (root / "mesh" / "plane.ply").unlink()
    res = invoke("dataset", "check", root)
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "plane.ply not found" in lines[0]


def test_check_missing_folder(tmp_path):
    res = invoke("dataset", "check", tmp_path / "nope")
    assert res.exit_code == 2 and res.stderr.startswith("error: ") and "nope" in res.stderr


@pytest.mark.skipif(not (SHARED / "odm-toufeng").is_dir(), reason="shared data absent")
def test_check_odm_toufeng():
    res = invoke("dataset", "check", SHARED / "odm-toufeng")
    assert res.exit_code == 0, res.output
    assert "EPSG:32651" in res.stdout and "1 query:" in res.stdout
    assert "1 inside the mesh footprint bbox, 0 outside" in res.stdout


# ---------------------------------------------------------------------------- render
@pytest.mark.parametrize("offset", [None, (1000.0, -2000.0, 50.0)])
def test_render_mesh_plane_depth(tmp_path, offset):
    """Plane z = 0 (or the same plane written at ``offset`` and rendered with --origin offset)."""
    needs_embree()
    ply = tmp_path / "plane.ply"
    o = np.zeros(3) if offset is None else np.asarray(offset)
    corners = np.array([[-200, -200, 0], [200, -200, 0], [200, 200, 0], [-200, 200, 0]], float) + o
    ply.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty double x\nproperty double y\n"
                   "property double z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n"
                   + "".join(" ".join(repr(float(v)) for v in c) + "\n" for c in corners) + "3 0 1 2\n3 0 2 3\n")
    extra = [] if offset is None else ["--origin", " ".join(map(str, offset))]
    cam = Camera.pinhole(40, 30, 30.0, 31.0, 20.5, 14.0)
    pose = Pose.from_yaw_pitch([0.5, -1.0, 4.0], 10.0, -60.0, 5.0)
    prefix = tmp_path / "out" / "view"
    res = invoke("render", "--mesh", ply, "--camera", cam.to_colmap(), "--pose", pose_arg(pose),
                 "--backend", "embree", "--out", prefix, *extra)
    assert res.exit_code == 0, res.output
    assert "ms" in res.stdout and "embree" in res.stdout
    depth = np.load(f"{prefix}_depth.npy")
    assert depth.dtype == np.float32 and depth.shape == (30, 40)
    want, hit = plane_depth(cam, pose)
    assert hit.all()  # the whole view sees the plane
    np.testing.assert_allclose(depth, want, rtol=1e-4, atol=1e-3)
    rgb = cv2.imread(f"{prefix}_rgb.png", cv2.IMREAD_UNCHANGED)
    mask = cv2.imread(f"{prefix}_mask.png", cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (30, 40, 3) and mask.shape == (30, 40) and (mask == 255).all()


def test_render_dataset_query(tmp_path):
    needs_embree()
    root, want = make_dataset(tmp_path)
    prefix = tmp_path / "q"
    res = invoke("render", "--dataset", root, "--query", "a.png", "--backend", "embree", "--out", prefix)
    assert res.exit_code == 0, res.output
    cam, pose = want["queries"][0].camera, want["gt"]["a.png"]
    depth = np.load(f"{prefix}_depth.npy")
    mask = cv2.imread(f"{prefix}_mask.png", cv2.IMREAD_GRAYSCALE) > 0
    ref, hit = plane_depth(cam, pose, half=10.0)
    assert depth.shape == (cam.height, cam.width) and 0.2 < hit.mean() < 0.9  # plane edge is in view
    assert (mask != hit).mean() < 0.02  # only pixels on the plane's border may differ
    both = mask & hit
    np.testing.assert_allclose(depth[both], ref[both], rtol=1e-4, atol=1e-3)
    assert np.all(depth[~mask] == 0)


def test_render_usage_errors(tmp_path):
    root, _ = make_dataset(tmp_path)
    res = invoke("render", "--mesh", tmp_path / "m.ply", "--camera", "PINHOLE 10 10", "--pose",
                 "1 0 0 0 0 0 0", "--out", tmp_path / "x")
    assert res.exit_code == 2 and "PINHOLE takes 4 parameters" in res.output
    res = invoke("render", "--mesh", tmp_path / "m.ply", "--camera", "PINHOLE 10 10 5 5 5 5", "--pose",
                 "2 0 0 0 0 0 0", "--out", tmp_path / "x")
    assert res.exit_code == 2 and "norm 2" in res.output
    res = invoke("render", "--dataset", root, "--mesh", tmp_path / "m.ply", "--out", tmp_path / "x")
    assert res.exit_code == 2 and "exactly one of --dataset and --mesh" in res.output
    res = invoke("render", "--dataset", root, "--query", "zzz.png", "--out", tmp_path / "x")
    assert res.exit_code == 2 and res.stderr.strip() == f"error: {root}: no query named 'zzz.png' in queries.txt"
    obj = json.loads((root / "dataset.json").read_text())
    obj["kind"] = "space"
    (root / "dataset.json").write_text(json.dumps(obj))
    res = invoke("render", "--dataset", root, "--query", "a.png", "--out", tmp_path / "x")
    assert res.exit_code == 2 and res.stderr.startswith("error: ") and "'kind' must be" in res.stderr
    assert "Traceback" not in res.output


def test_render_choices_match_renderer_registry():
    import renderers
    from meshloc.commands.render import BACKEND_NAMES, LIGHTING_NAMES

    assert set(BACKEND_NAMES) == set(renderers.BACKENDS)
    assert set(LIGHTING_NAMES) == set(renderers.LIGHTING_MODES)

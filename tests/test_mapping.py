"""Map building end to end on a small generated, georeferenced scene with a hand-made roads.osm.

Two tiny stand-in descriptors (registered below, importable by Dask workers through the
``plugins`` setting) keep the builds fast: a colour histogram (no fit) and a PCA projection
fitted on the map's renders (``requires_fit``). Expectations are computed independently:
point counts from the road geometry written here, drops from the building footprints of
the scene, descriptors by rendering and describing views directly.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from meshloc.errors import InputError
from meshloc.geometry.geo import GeoFrame
from meshloc.mapping import MapConfig, MapFolder, build_map, fit_subset, plan_map
from meshloc.retrieval import DESCRIPTORS
from meshloc.retrieval.base import GlobalDescriptor

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
TOUFENG = SHARED / "odm-toufeng"
CRS = "EPSG:32635"
ORIGIN = (385000.0, 6672000.0, 12.0)
CAMERA = "PINHOLE 160 120 138.56 138.56 80 60"  # ~60 deg horizontal field of view
THIS_MODULE = __name__  # imported by Dask workers so that they know the stand-in descriptors


# ---------------------------------------------------------------------------- stand-in descriptors
class HistDescriptor(GlobalDescriptor):
    """Per-cell colour histograms (grid x grid cells, 3 channels, ``bins`` bins): no fit."""

    name = "test-hist"
    version = "1"
    requires_fit = False

    def __init__(self, bins: int = 6, grid: int = 2, delay_s: float = 0.0, input_size=(80, 60),
                 batch_size: int = 16, device: str = "cpu") -> None:
        super().__init__(input_size, batch_size, device)
        self.bins, self.grid, self.delay_s = int(bins), int(grid), float(delay_s)
        self.dim = 3 * self.bins * self.grid * self.grid

    def options(self):
        return {"bins": self.bins, "grid": self.grid, "delay_s": self.delay_s, "input_size": list(self.input_size)}

    def _describe_batch(self, images: np.ndarray) -> np.ndarray:
        time.sleep(self.delay_s * len(images))  # lets a test kill a build between chunks
        out = []
        for im in images:
            h, w = im.shape[:2]
            cells = [im[i * h // self.grid:(i + 1) * h // self.grid, j * w // self.grid:(j + 1) * w // self.grid]
                     for i in range(self.grid) for j in range(self.grid)]
            out.append(np.concatenate([np.histogram(c[..., ch], self.bins, (0, 256))[0]
                                       for c in cells for ch in range(3)]).astype(np.float32))
        return np.stack(out)


class PCADescriptor(GlobalDescriptor):
    """Gray thumbnails projected on the first ``dim`` principal components of the fit images."""

    name = "test-pca"
    version = "1"
    requires_fit = True

    def __init__(self, dim: int = 8, input_size=(32, 24), batch_size: int = 16, device: str = "cpu") -> None:
        super().__init__(input_size, batch_size, device)
        self.dim = int(dim)
        self.mean: np.ndarray | None = None
        self.components: np.ndarray | None = None

    @property
    def fitted(self) -> bool:
        return self.components is not None

    def options(self):
        return {"dim": self.dim, "input_size": list(self.input_size)}

    def _flat(self, images: np.ndarray) -> np.ndarray:
        return np.asarray(images, np.float64).mean(axis=-1).reshape(len(images), -1) / 255.0

    def fit(self, images) -> None:
        x = self._flat(np.stack([self.prepare(im) for im in images]))
        self.mean = x.mean(0)
        _, _, vt = np.linalg.svd(x - self.mean, full_matrices=False)
        comp = vt[:self.dim]
        comp *= np.sign(comp[np.arange(len(comp)), np.abs(comp).argmax(1)])[:, None]  # fix SVD signs
        self.components = comp

    def _describe_batch(self, images: np.ndarray) -> np.ndarray:
        time.sleep(float(os.environ.get("MESHLOC_TEST_DESCRIBE_DELAY", "0")) * len(images))  # see the kill test
        return ((self._flat(images) - self.mean) @ self.components.T).astype(np.float32)

    def _state(self):
        return {"mean": self.mean, "components": self.components}

    def _set_state(self, arrays) -> None:
        self.mean, self.components = arrays["mean"], arrays["components"]


DESCRIPTORS.setdefault(HistDescriptor.name, HistDescriptor)
DESCRIPTORS.setdefault(PCADescriptor.name, PCADescriptor)


# ---------------------------------------------------------------------------- the test dataset
# Roads in local metres. A: (-18,-15) -> (1,-15) -> (40,-15), cut by the mesh footprint at
# x = 30 (the scene reaches x = 30 through a sign post, the ground ends at x = 20);
# B: (1,-15) -> (1,18) crosses building 1; C: a footway (-18,15) -> (-6,15); a building outline.
NODES = {1: (-18, -15), 2: (1, -15), 3: (40, -15), 4: (1, 18), 5: (-18, 15), 6: (-6, 15),
         7: (-30, -30), 8: (-25, -30)}
WAYS = {100: ([1, 2, 3], {"highway": "residential"}), 101: ([2, 4], {"highway": "residential"}),
        102: ([5, 6], {"highway": "footway"}), 103: ([7, 8], {"building": "yes"})}
# The road stretches after clipping, split at the junction (1, -15).
ROAD_LINES = [((-18, -15), (1, -15)), ((1, -15), (30, -15)), ((1, -15), (1, 18)), ((-18, 15), (-6, 15))]


def _scene():
    from meshloc.synth.primitives import example_scene, textured_quad

    scene = example_scene(seed=3)
    sign = textured_quad("sign", np.array([(28, 0, 3), (30, 0, 3), (30, 0, 6), (28, 0, 6)], float),
                         np.full((8, 8, 3), 200, np.uint8))
    from meshloc.geometry.scene import MeshScene

    return MeshScene(scene.parts + [sign], origin=np.array(ORIGIN), crs=CRS)


def write_osm(path: Path, frame: GeoFrame) -> Path:
    lines = ["<?xml version='1.0' encoding='UTF-8'?>", '<osm version="0.6" generator="test">']
    for nid, (x, y) in NODES.items():
        lat, lon, _ = frame.local_to_wgs84(np.array([x, y, 0.0]))
        lines.append(f'  <node id="{nid}" version="1" lat="{lat:.10f}" lon="{lon:.10f}"/>')
    for wid, (nds, tags) in WAYS.items():
        lines += [f'  <way id="{wid}" version="1">'] + [f'    <nd ref="{n}"/>' for n in nds]
        lines += [f'    <tag k="{k}" v="{v}"/>' for k, v in tags.items()] + ["  </way>"]
    path.write_text("\n".join(lines + ["</osm>"]) + "\n")
    return path


def make_dataset(root: Path, roads: bool = True) -> Path:
    from meshloc.datasets import DatasetInfo, write_dataset
    from meshloc.meshes.io import save_scene

    root.mkdir(parents=True, exist_ok=True)
    (root / "mesh").mkdir(exist_ok=True)
    save_scene(_scene(), root / "mesh" / "scene.glb")
    if roads:
        write_osm(root / "roads.osm", GeoFrame(CRS, np.array(ORIGIN)))
    info = DatasetInfo(name="mapping-test", kind="outdoor", crs=CRS, origin=ORIGIN, mesh=("mesh/scene.glb",),
                       roads="roads.osm" if roads else None)
    write_dataset(root, info, [])
    return root


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("ds") / "city")


def small_config(**kw) -> MapConfig:
    base = dict(yaws=4, camera=CAMERA, descriptor="test-pca", descriptor_options={"dim": 8}, chunk_size=16,
                fit_views=40, seed=5, plugins=(THIS_MODULE,))
    base.update(kw)
    return MapConfig(**base)


@pytest.fixture(scope="module")
def reference(dataset, tmp_path_factory) -> MapFolder:
    """An uninterrupted single-process build, with renders kept."""
    return build_map(dataset, tmp_path_factory.mktemp("maps") / "ref", small_config(keep_renders=True),
                     progress=False)


def footprints(scene) -> list[tuple[float, float, float, float]]:
    """(x0, y0, x1, y1) of each building, from its roof part."""
    out = []
    for p in scene.parts:
        if p.name.startswith("building") and p.name.endswith("_4"):
            lo, hi = p.vertices.min(0), p.vertices.max(0)
            out.append((lo[0], lo[1], hi[0], hi[1]))
    return out


def expected_points(lines, spacing):
    """Independent sampling: each line cut into round(L / spacing) equal parts, shared ends once."""
    pts, seen = [], set()
    for a, b in lines:
        a, b = np.array(a, float), np.array(b, float)
        n = max(1, int(np.floor(np.linalg.norm(b - a) / spacing + 0.5)))
        for k in range(n + 1):
            p = a + (b - a) * k / n
            key = tuple(np.round(p, 3))
            if key not in seen:
                seen.add(key)
                pts.append(p)
    return np.array(pts)


def expected_drops(points, scene):
    boxes = footprints(scene)
    no_ground = (np.abs(points[:, 0]) > 20) | (np.abs(points[:, 1]) > 20)
    inside = np.array([any(x0 < x < x1 and y0 < y < y1 for x0, y0, x1, y1 in boxes) for x, y in points])
    return no_ground, inside & ~no_ground


# ---------------------------------------------------------------------------- plan
@pytest.mark.parametrize("preset, lines", [("all", ROAD_LINES), ("drive", ROAD_LINES[:3])])
def test_plan_road_counts_drops_and_heights(dataset, preset, lines):
    cfg = small_config(road_preset=preset)
    plan = plan_map(dataset, cfg)
    pts = expected_points(lines, cfg.spacing)
    no_ground, inside = expected_drops(pts, _scene())
    assert no_ground.sum() == 3 and inside.sum() == 1  # the geometry above exercises both reasons
    assert plan.sampler == "road"
    assert plan.n_points == len(pts)
    assert plan.dropped == {"no_ground": int(no_ground.sum()), "inside_geometry": int(inside.sum())}
    kept = pts[~no_ground & ~inside]
    assert plan.n_views == len(kept) * cfg.yaws
    v = plan.views
    assert np.array_equal(v["id"].to_numpy(), np.arange(plan.n_views))
    # every kept point has the 4 yaws, and the camera stands 1.6 m over the flat ground (z = 0)
    got = np.unique(v[["x", "y"]].to_numpy().round(3), axis=0)
    assert np.allclose(got, np.unique(kept.round(3), axis=0), atol=1e-3)
    for _, g in v.groupby([v["x"].round(3), v["y"].round(3)]):
        assert sorted(g["yaw"].round(6)) == [0.0, 90.0, 180.0, 270.0]
    assert np.allclose(v["z"], 1.6, atol=1e-4)
    # the WGS84 columns are the same positions
    frame = GeoFrame(CRS, np.array(ORIGIN))
    back = frame.wgs84_to_local(v["lat"].to_numpy(), v["lon"].to_numpy(), v["alt"].to_numpy())
    assert np.allclose(back, v[["x", "y", "z"]].to_numpy(), atol=1e-4)


def test_plan_grid_auto_and_road_without_roads(tmp_path):
    ds = make_dataset(tmp_path / "noroads", roads=False)
    cfg = small_config(grid_spacing=7.0, yaws=2, pitch=-20.0)
    plan = plan_map(ds, cfg)  # sampler auto: no roads -> grid
    assert plan.sampler == "grid"
    # bounds x [-20, 30] (sign post), y [-20, 20]: 8 x 6 points centred in the box
    xs = -19.5 + 7 * np.arange(8)
    ys = -17.5 + 7 * np.arange(6)
    pts = np.array([(x, y) for y in ys for x in xs])
    no_ground, inside = expected_drops(pts, _scene())
    assert plan.n_points == 48
    assert plan.dropped == {"no_ground": int(no_ground.sum()), "inside_geometry": int(inside.sum())}
    assert plan.n_views == 2 * int((~no_ground & ~inside).sum())
    assert np.all(plan.views["pitch"] == -20.0) and np.all(plan.views["source"] == "grid")
    with pytest.raises(InputError, match="sampler 'road' needs a roads file"):
        plan_map(ds, small_config(sampler="road"))
    sub = plan_map(ds, small_config(grid_spacing=7.0, yaws=2, max_views=10))
    assert sub.n_views == 10 and sub.n_views_planned == plan.n_views
    assert np.array_equal(sub.views["id"], np.arange(10))


def test_cli_plan_prints_counts_and_writes_png(dataset, tmp_path):
    from meshloc.cli import app

    png = tmp_path / "plan.png"
    res = CliRunner().invoke(app, ["map", "plan", "--dataset", str(dataset), "--out", str(png), "--yaws", "4"])
    assert res.exit_code == 0, res.output
    plan = plan_map(dataset, small_config())
    assert f"views    {plan.n_views}" in res.output
    assert f"no_ground {plan.dropped['no_ground']}, inside_geometry {plan.dropped['inside_geometry']}" in res.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------------------- build
def _render(dataset: Path, m: MapFolder, ids):
    import renderers
    from meshloc.meshes.io import load_dataset_scene

    r = renderers.create("embree", load_dataset_scene(dataset))
    return [r.render(m.camera, m.view_pose(i)).rgb for i in ids]


def test_build_loadable_and_consistent(dataset, reference):
    m = MapFolder.load(reference.root)
    plan = plan_map(dataset, small_config())
    assert m.n_views == plan.n_views and m.descriptors.shape == (plan.n_views, 8)
    assert np.allclose(m.views[["x", "y", "z", "yaw", "pitch"]].to_numpy(),
                       plan.views[["x", "y", "z", "yaw", "pitch"]].to_numpy())
    assert np.allclose(np.linalg.norm(m.descriptors, axis=1), 1.0, atol=1e-5)

    man = m.manifest
    assert man["status"] == "complete" and man["counts"]["n_views"] == m.n_views
    assert man["counts"]["dropped"] == plan.dropped and man["counts"]["n_points"] == plan.n_points
    glb = dataset / "mesh" / "scene.glb"
    assert man["mesh"] == [{"path": str(glb.resolve()), "sha256": hashlib.sha256(glb.read_bytes()).hexdigest(),
                            "faces": _scene().n_faces}]
    assert man["crs"] == CRS and man["origin"] == list(ORIGIN)
    assert set(man["build_time_s"]) >= {"plan", "fit", "render", "describe", "index"}
    assert man["descriptor"]["name"] == "test-pca" and man["index"]["ntotal"] == m.n_views
    assert not (reference.root / "work").exists()

    # the fit used the seeded subset, in id order: refit independently and compare the state
    cfg = small_config()
    ids = fit_subset(m.n_views, cfg.fit_views, cfg.seed)
    assert len(ids) == 40 and len(set(ids.tolist())) == 40
    ref_desc = PCADescriptor(dim=8)
    ref_desc.fit(_render(dataset, m, ids))
    d = m.descriptor()
    assert np.allclose(d.mean, ref_desc.mean) and np.allclose(d.components, ref_desc.components, atol=1e-8)

    # row i of the descriptors is view i: render three views independently and describe them
    probe = [0, m.n_views // 2, m.n_views - 1]
    images = _render(dataset, m, probe)
    assert np.allclose(d.describe(images), m.descriptors[probe], atol=1e-5)
    scores, top = m.index().search(np.asarray(m.descriptors[probe]), 1)
    assert np.array_equal(top[:, 0], probe) and np.allclose(scores[:, 0], 1.0, atol=1e-4)
    for i, im in zip(probe, images):  # kept renders are those views (JPEG-close)
        assert np.abs(m.cached_render(i).astype(int) - im).mean() < 3.0
    dist, near = m.spatial().knn(m.xyz[probe[1], :2], 1)
    assert m.xyz[int(np.ravel(near)[0])].tolist()[:2] == m.xyz[probe[1]].tolist()[:2]
    scene = m.load_scene()
    assert scene.n_faces == _scene().n_faces and np.allclose(scene.origin, ORIGIN)


def test_existing_folder_rules(dataset, reference, tmp_path):
    out = tmp_path / "m"
    shutil.copytree(reference.root, out)
    with pytest.raises(InputError, match="already holds a map.*--overwrite"):
        build_map(dataset, out, small_config(), progress=False)
    # resume of a finished map with the same settings is a no-op, with other settings an error
    same = small_config(keep_renders=True)  # the reference's settings
    assert build_map(dataset, out, same, resume=True, progress=False).n_views == reference.n_views
    with pytest.raises(InputError, match="other settings"):
        build_map(dataset, out, small_config(spacing=4.0), resume=True, progress=False)
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="not a map folder"):
        build_map(dataset, other, small_config(), overwrite=True, progress=False)
    assert (other / "notes.txt").read_text() == "mine"
    m = build_map(dataset, out, small_config(descriptor="test-hist", descriptor_options={}), overwrite=True,
                  progress=False)
    assert m.manifest["descriptor"]["name"] == "test-hist" and m.descriptors.shape[1] == 6 * 3 * 4
    assert not (out / "renders").exists()  # the old renders went with the old map


class Interrupt(Exception):
    pass


def test_interrupt_then_resume_equals_uninterrupted(dataset, reference, tmp_path):
    out = tmp_path / "m"
    n_chunks = -(-reference.n_views // 16)
    assert n_chunks >= 3

    def stop_after_two(k, done, total):
        if done == 2:
            raise Interrupt

    with pytest.raises(Interrupt):
        build_map(dataset, out, small_config(keep_renders=True), progress=False, on_chunk=stop_after_two)
    assert len(list((out / "work" / "chunks").glob("chunk_*.npz"))) == 2
    with pytest.raises(InputError, match="did not finish.*--resume"):
        MapFolder.load(out)
    with pytest.raises(InputError, match="unfinished build.*--resume"):
        build_map(dataset, out, small_config(keep_renders=True), progress=False)
    with pytest.raises(InputError, match="other settings.*spacing 5.0 -> 6.0"):
        build_map(dataset, out, small_config(keep_renders=True, spacing=6.0), resume=True, progress=False)

    redone = []
    m = build_map(dataset, out, small_config(keep_renders=True), resume=True, progress=False,
                  on_chunk=lambda k, done, total: redone.append(k))
    assert len(redone) == n_chunks - 2  # the two finished chunks were not redone
    assert m.views.equals(reference.views)
    assert np.allclose(m.descriptors, reference.descriptors, atol=1e-5)
    assert sorted(p.name for p in (out / "renders").iterdir()) == sorted(
        p.name for p in (reference.root / "renders").iterdir())


def test_cli_killed_build_resumes(dataset, reference, tmp_path):
    """A real kill (SIGKILL) of `meshloc map build`, then `--resume` through the CLI."""
    from meshloc.cli import app

    out = tmp_path / "killed"
    args = ["map", "build", "--dataset", str(dataset), "--out", str(out), "--yaws", "4", "--camera", CAMERA,
            "--descriptor", "test-pca", "--descriptor-opt", "dim=8", "--chunk-size", "16", "--fit-views", "40",
            "--seed", "5", "--plugin", THIS_MODULE, "--keep-renders", "--no-progress"]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).parent), str(REPO)]),
               MESHLOC_TEST_DESCRIBE_DELAY="0.02")  # ~0.3 s per chunk: time to kill between chunks
    proc = subprocess.Popen([sys.executable, "-m", "meshloc.cli", *args], env=env, cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    first = out / "work" / "chunks" / "chunk_00000.npz"
    try:
        t0 = time.time()
        while not first.exists() and proc.poll() is None and time.time() - t0 < 90:
            time.sleep(0.01)
        assert first.exists(), proc.stdout.read().decode() if proc.poll() is not None else "timeout"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(30)
    assert proc.returncode == -signal.SIGKILL, "the build finished before it could be killed"
    with pytest.raises(InputError, match="did not finish"):
        MapFolder.load(out)
    again = CliRunner().invoke(app, args)  # without --resume: one clear line, exit code 2
    assert again.exit_code == 2 and "holds an unfinished build (work/); pass --resume" in again.output
    res = CliRunner().invoke(app, args + ["--resume"])
    assert res.exit_code == 0, res.output
    m = MapFolder.load(out)
    assert m.views.equals(reference.views)
    assert np.allclose(m.descriptors, reference.descriptors, atol=1e-5)
    info = CliRunner().invoke(app, ["map", "info", str(out)])
    assert info.exit_code == 0, info.output
    assert f"views      {m.n_views} from {m.manifest['counts']['n_points']} points" in info.output
    assert "test-pca v1, dim 8" in info.output


def test_workers_and_scheduler_give_the_same_map(dataset, reference, tmp_path):
    from distributed import Client

    from meshloc.util.dask_pool import local_cluster

    m2 = build_map(dataset, tmp_path / "w2", small_config(workers=2), progress=False)
    assert m2.views.equals(reference.views)
    assert np.allclose(m2.descriptors, reference.descriptors, atol=1e-5)
    # a cluster of its own, as a user's would be (local_cluster: it leaves this process's environment as it was)
    with local_cluster(2) as cluster:
        from meshloc.cli import app

        res = CliRunner().invoke(app, [
            "map", "build", "--dataset", str(dataset), "--out", str(tmp_path / "sched"), "--yaws", "4",
            "--camera", CAMERA, "--descriptor", "test-pca", "--descriptor-opt", "dim=8", "--chunk-size", "16",
            "--fit-views", "40", "--seed", "5", "--plugin", THIS_MODULE, "--scheduler", cluster.scheduler_address,
            "--no-progress"])
        assert res.exit_code == 0, res.output
        with Client(cluster) as client:  # the build released its per-worker renderers
            assert all(not any(n.startswith("meshloc-map-") for n in p)
                       for p in client.run(lambda dask_worker: list(dask_worker.plugins)).values())
    ms = MapFolder.load(tmp_path / "sched")
    assert ms.views.equals(reference.views)
    assert np.allclose(ms.descriptors, reference.descriptors, atol=1e-5)


def test_half_written_maps_do_not_load(reference, tmp_path):
    def copy(name):
        dst = tmp_path / name
        shutil.copytree(reference.root, dst)
        return dst

    a = copy("nomanifest")
    (a / "manifest.json").unlink()
    with pytest.raises(InputError, match=r"manifest.json: no manifest: not a map folder"):
        MapFolder.load(a)
    for name, change, msg in [("status", {"status": "building"}, "not complete"),
                              ("version", {"format_version": 99}, "unknown map format version 99"),
                              ("count", {"counts": {**reference.manifest["counts"], "n_views": 3}}, "expected ids")]:
        d = copy(name)
        man = json.loads((d / "manifest.json").read_text())
        man.update(change)
        (d / "manifest.json").write_text(json.dumps(man))
        with pytest.raises(InputError, match=msg):
            MapFolder.load(d)
    e = copy("nodesc")
    (e / "descriptors.npy").unlink()
    with pytest.raises(InputError, match="descriptors.npy: missing"):
        MapFolder.load(e)
    with pytest.raises(InputError, match="map folder not found"):
        MapFolder.load(tmp_path / "nothing")


def test_ivfpq_map_reranks_against_its_memmapped_descriptors(reference, tmp_path):
    # large maps get IVF-PQ: the manifest's index.rerank makes the loaded index re-rank against
    # descriptors.npy itself; a map written before rerank existed (no key) searches as built
    from meshloc.retrieval import FeatureIndex
    from meshloc.util.files import sha256_file

    x = np.asarray(reference.descriptors)
    pq = FeatureIndex.build(x, kind="ivfpq", nlist=2, m=2, nbits=4, fastscan=False, nprobe=2, rerank=0)  # 16 codes
    q = x[::5]
    brute = q @ x.T
    d = tmp_path / "ivf"
    shutil.copytree(reference.root, d)
    pq.save(d / "index.faiss")
    man = json.loads((d / "manifest.json").read_text())
    man["files"]["index.faiss"] = {"bytes": (d / "index.faiss").stat().st_size, "sha256": sha256_file(d / "index.faiss")}
    rerank = 4
    short = pq.search(q, 3 * rerank)[1]  # PQ's shortlist: the re-rank must return its exact top 3
    best = -np.sort(-np.take_along_axis(brute, short, 1), axis=1)[:, :3]
    assert not np.allclose(best, np.take_along_axis(brute, pq.search(q, 3)[1], 1), atol=1e-5)  # PQ's order is not
    for stored, want in [(rerank, rerank), (None, 0)]:
        man["index"] = {**pq.info(), "rerank": stored}
        if stored is None:
            del man["index"]["rerank"]
        (d / "manifest.json").write_text(json.dumps(man))
        m = MapFolder.load(d)
        idx = m.index()
        assert idx.kind == "ivfpq" and idx.rerank == want
        scores, ids = idx.search(q, 3)
        if want:
            assert idx.vectors is m.descriptors and isinstance(idx.vectors, np.memmap)  # the file, no copy
            assert np.allclose(scores, best, atol=1e-5) and np.allclose(np.take_along_axis(brute, ids, 1), best, atol=1e-5)
        else:
            assert idx.vectors is None and np.array_equal(ids, pq.search(q, 3)[1])


# ---------------------------------------------------------------------------- real data
@pytest.mark.shared
@pytest.mark.skipif(not TOUFENG.is_dir(), reason="../shared/data/odm-toufeng not present")
def test_toufeng_drone_grid_map(tmp_path):
    import renderers
    from meshloc.datasets import Dataset
    from renderers.raycast import RayCaster

    cam = Dataset.load(TOUFENG).queries[0].camera.scaled(342)
    cfg = MapConfig(sampler="grid", grid_spacing=40.0, height=80.0, pitch=-60.0, yaws=4, camera=cam.to_colmap(),
                    descriptor="test-pca", descriptor_options={"dim": 6}, fit_views=12, max_views=12,
                    chunk_size=6, plugins=(THIS_MODULE,))
    m = build_map(TOUFENG, tmp_path / "toufeng", cfg, progress=False)
    c = m.manifest["counts"]
    assert m.manifest["sampler"]["kind"] == "grid" and m.n_views == 12 and m.camera.width == 342
    assert c["n_views_planned"] == 4 * (c["n_points"] - sum(c["dropped"].values()))
    assert m.manifest["crs"] == "EPSG:32651" and 24.6 < m.views["lat"].mean() < 24.8  # Toufeng, Taiwan
    scene = m.load_scene()
    # cameras 80 m over the surface below them (an independent downward ray), looking 60 deg down
    xyz = m.xyz
    dist, _ = RayCaster(scene).cast(np.column_stack([xyz[:, :2], np.full(len(xyz), 1e3)]),
                                    np.tile([0.0, 0.0, -1.0], (len(xyz), 1)))
    assert np.allclose(xyz[:, 2] - (1e3 - dist), 80.0, atol=1e-3)
    r = renderers.create("embree", scene)
    images = [r.render(m.camera, m.view_pose(i)).rgb for i in range(m.n_views)]
    assert np.mean([(im.sum(-1) > 0).mean() for im in images]) > 0.7  # mostly mesh, some sky at the edges
    assert np.allclose(m.descriptor().describe(images), m.descriptors, atol=1e-5)

"""Artefacts that cannot be mixed up: build locks, kills in every stage, foreign chunks, damaged files.

- A build holds ``MAP/.meshloc-build.lock``: a second build into the folder is refused with one
  line naming the holder, and leaves the folder as it was; a stale lock (a dead pid on this
  host) is taken over with a warning; a lock of another host never is.
- A build SIGKILLed in each stage (``MESHLOC_FAULT=STAGE:N``, see meshloc.mapping.build) and
  then resumed gives the map of an uninterrupted build.
- A chunk of another build or descriptor state is not reused.
- Every map file truncated, deleted or with a byte flipped: loading names the file when its
  size changed, ``map info --verify`` when only its content did.

The scene is tests/test_mapping.py's (its stand-in PCA descriptor), sampled on a grid without
roads into 12 views (3 chunks of 4), so that the killed builds, run side by side as
subprocesses, take seconds.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from meshloc.cli import app
from meshloc.errors import InputError, MeshlocError
from meshloc.mapping import MapConfig, MapFolder, build_map, check_map_files
from meshloc.util.lock import LOCK_FILE

TESTS = Path(__file__).resolve().parent
sys.path.insert(0, str(TESTS))
from test_broken_inputs import one_error, snapshot  # noqa: E402  (the one-line error check)
from test_mapping import CAMERA, PCADescriptor, make_dataset  # noqa: E402  (scene and stand-in descriptor)

REPO = TESTS.parent
PLUGIN = "test_mapping"  # registers test-pca, in this process and in the subprocesses
OPTIONS = dict(sampler="grid", grid_spacing=10.0, yaws=2, camera=CAMERA, descriptor="test-pca",
               descriptor_options={"dim": 4}, chunk_size=4, fit_views=6, seed=5, max_views=12,
               local_features="none", plugins=(PLUGIN,))
CLI_OPTIONS = ["--sampler", "grid", "--grid-spacing", "10", "--yaws", "2", "--camera", CAMERA, "--descriptor",
               "test-pca", "--descriptor-opt", "dim=4", "--chunk-size", "4", "--fit-views", "6", "--seed", "5",
               "--max-views", "12", "--local-features", "none", "--plugin", PLUGIN, "--no-progress"]
# kill point -> chunks a resume must still render (of 3)
FAULTS = {"plan:1": 3, "fit:1": 3, "chunk:2": 1, "finalize:1": 0, "finalize:2": 0}
runner = CliRunner()


def config(**kw) -> MapConfig:
    return MapConfig(**{**OPTIONS, **kw})


def build_args(dataset: Path, out: Path, *extra: str) -> list[str]:
    return ["map", "build", "--dataset", str(dataset), "--out", str(out), *CLI_OPTIONS, *extra]


def invoke(*args) -> object:
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("faults-ds") / "grid", roads=False)


@pytest.fixture(scope="module")
def reference(dataset, tmp_path_factory) -> MapFolder:
    """An uninterrupted build."""
    return build_map(dataset, tmp_path_factory.mktemp("faults-ref") / "ref", config(), progress=False)


@pytest.fixture(scope="module")
def killed(dataset, tmp_path_factory) -> dict[str, tuple[Path, int, subprocess.CompletedProcess]]:
    """{kill point: (map folder, pid, finished process)}: one CLI build per kill point, run side by side."""
    root = tmp_path_factory.mktemp("faults-killed")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), str(REPO)]))
    procs = {}
    for point in FAULTS:
        out = root / point.replace(":", "-")
        procs[point] = (out, subprocess.Popen([sys.executable, "-m", "meshloc.cli", *build_args(dataset, out)],
                                              env={**env, "MESHLOC_FAULT": point}, cwd=root,
                                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT))
    done = {}
    for point, (out, p) in procs.items():
        output, _ = p.communicate(timeout=300)
        done[point] = (out, p.pid, subprocess.CompletedProcess(p.args, p.returncode, output.decode()))
    return done


def same_map(m: MapFolder, ref: MapFolder) -> None:
    assert m.views.equals(ref.views)
    assert (m.root / "descriptors.npy").read_bytes() == (ref.root / "descriptors.npy").read_bytes()
    assert m.manifest["files"] == ref.manifest["files"]  # every file the same size and SHA-256
    q = np.asarray(ref.descriptors)
    assert np.array_equal(m.index().search(q, 3)[1], ref.index().search(q, 3)[1])
    assert check_map_files(m.root, m.manifest, verify=True) == len(ref.manifest["files"])
    assert not (m.root / "work").exists() and not (m.root / LOCK_FILE).exists()


def dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def write_lock(folder: Path, pid: int, host: str | None = None) -> Path:
    path = folder / LOCK_FILE
    path.write_text(json.dumps({"pid": pid, "host": host or socket.gethostname(), "started": "2026-01-01T00:00:00+00:00",
                                "what": "map build", "token": "abc"}))
    return path


# ---------------------------------------------------------------------------- the lock
def test_a_locked_folder_is_refused_and_left_intact(dataset, reference, tmp_path):
    out = tmp_path / "m"
    shutil.copytree(reference.root, out)
    lock = write_lock(out, os.getpid())  # a live holder: this process
    before = snapshot(out)
    for extra in ([], ["--overwrite"], ["--resume"]):
        line = one_error(invoke(*build_args(dataset, out, *extra)), out,
                         ": another map build is writing into this folder", f"pid {os.getpid()} on host "
                         f"{socket.gethostname()}")
        assert "wait for it to end" in line
    assert snapshot(out) == before  # nothing cleared, the holder's lock kept
    one_error(invoke("map", "add-features", out, "--family", "orb"), out, "is writing into this folder")
    assert snapshot(out) == before  # add-features takes the same lock
    lock.unlink()
    same_map(MapFolder.load(out), reference)


def test_a_lock_of_another_host_is_never_taken_over(dataset, reference, tmp_path):
    out = tmp_path / "m"
    shutil.copytree(reference.root, out)
    lock = write_lock(out, dead_pid(), host="other-host.invalid")
    before = snapshot(out)
    one_error(invoke(*build_args(dataset, out, "--resume")), out, "pid", "on host other-host.invalid",
              f"if it no longer runs there, delete {lock}")
    assert snapshot(out) == before


def test_an_unreadable_lock_is_refused(dataset, tmp_path):
    out = tmp_path / "m"
    out.mkdir()
    (out / LOCK_FILE).write_text("")  # as a holder killed between creating and writing it would leave
    one_error(invoke(*build_args(dataset, out)), out, f"{LOCK_FILE}, which is unreadable", "delete")
    assert not (out / "work").exists()


def test_a_stale_lock_is_taken_over_with_a_warning(dataset, reference, tmp_path):
    out = tmp_path / "m"
    pid = dead_pid()
    out.mkdir()
    write_lock(out, pid)
    said: list[str] = []
    m = build_map(dataset, out, config(), progress=False, log=said.append)
    warn = [s for s in said if s.startswith("warning:")]
    assert warn == [f"warning: {out / LOCK_FILE}: taking over the stale lock of pid {pid} on host "
                    f"{socket.gethostname()} (since 2026-01-01T00:00:00+00:00), which no longer runs"]
    same_map(m, reference)


@pytest.mark.parametrize("exc", [KeyboardInterrupt, InputError])
def test_the_lock_is_released_on_errors_and_interrupts(dataset, reference, tmp_path, exc):
    out = tmp_path / "m"

    def stop(k, done, total):
        raise exc(None, "stop") if exc is InputError else exc()

    with pytest.raises(exc):
        build_map(dataset, out, config(), progress=False, on_chunk=stop)
    assert (out / "work").is_dir() and not (out / LOCK_FILE).exists()
    assert build_map(dataset, out, config(), resume=True, progress=False).n_views == reference.n_views
    # a refused build (a map is there) releases it too
    with pytest.raises(InputError, match="already holds a map"):
        build_map(dataset, out, config(), progress=False)
    assert not (out / LOCK_FILE).exists()


def test_a_failed_build_into_a_new_folder_leaves_no_folder(dataset, tmp_path):
    out = tmp_path / "m"
    with pytest.raises(MeshlocError, match="unknown option"):
        build_map(dataset, out, config(descriptor_options={"bogus": 1}), progress=False)
    assert not out.exists()  # neither the lock nor the folder made for it


def test_finalize_syncs_the_map_before_writing_the_manifest(dataset, tmp_path, monkeypatch):
    import meshloc.mapping.build as build

    seen = []
    real = build.fsync_tree

    def spy(root, skip=()):
        seen.append((sorted(p.name for p in Path(root).iterdir()), skip))
        real(root, skip)

    monkeypatch.setattr(build, "fsync_tree", spy)
    build_map(dataset, tmp_path / "m", config(), progress=False)
    assert seen == [([LOCK_FILE, "descriptor", "descriptors.npy", "index.faiss", "views.parquet", "work"],
                     ("work", LOCK_FILE))]  # every map file there, no manifest yet


# ---------------------------------------------------------------------------- kills
@pytest.mark.parametrize("point", list(FAULTS))
def test_killed_in_each_stage_then_resumed(killed, dataset, reference, point):
    out, pid, proc = killed[point]
    assert proc.returncode == -signal.SIGKILL, proc.stdout  # killed at that point, not before or after
    holder = json.loads((out / LOCK_FILE).read_text())  # a kill leaves its lock behind: stale now
    assert holder["pid"] == pid and holder["host"] == socket.gethostname()
    if point == "finalize:2":  # the manifest was written: the map is complete, only work/ is left
        assert MapFolder.load(out).n_views == reference.n_views and (out / "work").is_dir()
    else:
        with pytest.raises(InputError, match="did not finish"):
            MapFolder.load(out)
    redone: list[int] = []
    said: list[str] = []
    m = build_map(dataset, out, config(), resume=True, progress=False, log=said.append,
                  on_chunk=lambda k, done, total: redone.append(k))
    assert len(redone) == FAULTS[point]
    assert any(s.startswith(f"warning: {out / LOCK_FILE}: taking over the stale lock of pid {pid} ") for s in said)
    same_map(m, reference)


# ---------------------------------------------------------------------------- foreign chunks
def test_chunks_of_another_build_or_descriptor_state_are_redone(dataset, reference, tmp_path):
    out = tmp_path / "m"

    def stop_after_two(k, done, total):
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        build_map(dataset, out, config(), progress=False, on_chunk=stop_after_two)
    chunk0 = out / "work" / "chunks" / "chunk_00000.npz"
    with np.load(chunk0) as z:
        arrays = dict(z)
    arrays["config_hash"] = np.str_("0" * 64)  # as written by another build
    with open(chunk0, "wb") as f:
        np.savez(f, **arrays)
    redone: list[int] = []
    said: list[str] = []
    m = build_map(dataset, out, config(), resume=True, progress=False, log=said.append,
                  on_chunk=lambda k, done, total: redone.append(k))
    assert sorted(redone) == [0, 2]  # chunk 1 was this build's: kept
    assert "1 chunk file(s) damaged or written by another build or descriptor state: redone" in said
    same_map(m, reference)


def test_a_refitted_descriptor_state_redoes_the_chunks_described_with_the_old_one(dataset, reference, tmp_path):
    """The observed bug: a second build refitted work/descriptor under a first one's chunks. The map
    must be described with one state only, the one it ships."""
    out = tmp_path / "m"

    def stop_after_two(k, done, total):
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        build_map(dataset, out, config(), progress=False, on_chunk=stop_after_two)
    state = out / "work" / "descriptor" / "state.npz"
    with np.load(state) as z:
        arrays = dict(z)
    arrays["components"] = arrays["components"][::-1].copy()  # another valid fitted state
    with open(state, "wb") as f:
        np.savez(f, **arrays)
    redone: list[int] = []
    m = build_map(dataset, out, config(), resume=True, progress=False,
                  on_chunk=lambda k, done, total: redone.append(k))
    assert sorted(redone) == [0, 1, 2]
    d = m.descriptor()
    assert np.allclose(d.components, arrays["components"])
    import renderers
    from meshloc.meshes.io import load_dataset_scene

    r = renderers.create("embree", load_dataset_scene(dataset))
    probe = [0, 5, 11]  # one view of each chunk, described independently with the shipped state
    ref = PCADescriptor(dim=4)
    ref.mean, ref.components = arrays["mean"], arrays["components"]
    images = [r.render(m.camera, m.view_pose(i)).rgb for i in probe]
    assert np.allclose(ref.describe(images), m.descriptors[probe], atol=1e-5)
    assert not np.allclose(m.descriptors, reference.descriptors, atol=1e-3)


# ---------------------------------------------------------------------------- damaged files
@pytest.fixture(scope="module")
def full_map(dataset, tmp_path_factory) -> Path:
    """A map with every kind of file: a feature store and kept renders."""
    out = tmp_path_factory.mktemp("faults-full") / "map"
    build_map(dataset, out, config(local_features="orb", local_max_keypoints=64, keep_renders=True),
              progress=False)
    return out


FILES = ["views.parquet", "descriptors.npy", "index.faiss", "descriptor/descriptor.json", "descriptor/state.npz",
         "features/orb/store.json", "features/orb/offsets.npy", "features/orb/keypoints.npy",
         "features/orb/descriptors.npy", "features/orb/depth.npy", "features/orb/labels.npy"]


def _truncate(p: Path) -> None:
    p.write_bytes(p.read_bytes()[:-7])


def _flip(p: Path) -> None:
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0x5A
    p.write_bytes(bytes(data))


def test_the_manifest_records_every_file(full_map):
    import hashlib

    files = json.loads((full_map / "manifest.json").read_text())["files"]
    assert sorted(files) == sorted(FILES + ["renders/"])
    for name in FILES:
        data = (full_map / name).read_bytes()
        assert files[name] == {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    assert files["renders/"]["files"] == 12
    res = invoke("map", "info", full_map, "--verify")
    assert res.exit_code == 0 and f"verified   {len(FILES) + 1} of {len(FILES) + 1} files match" in res.output


@pytest.mark.parametrize("name", FILES)
@pytest.mark.parametrize("damage", ["truncate", "delete", "flip"])
def test_a_damaged_file_is_named(full_map, tmp_path, name, damage):
    m = tmp_path / "map"
    shutil.copytree(full_map, m)
    p = m / name
    {"truncate": _truncate, "delete": Path.unlink, "flip": _flip}[damage](p)
    if damage == "flip":  # same size: loading (a stat per file) cannot see it, --verify does
        assert invoke("map", "info", m).exit_code == 0
        one_error(invoke("map", "info", m, "--verify"), p, ": content differs from the manifest's SHA-256",
                  "(the map is damaged; rebuild it)")
        return
    problem = "missing from the map folder" if damage == "delete" else "bytes, the manifest says"
    with pytest.raises(InputError, match="the map is damaged") as e:
        MapFolder.load(m)
    assert str(e.value).startswith(f"{p}: ") and problem in str(e.value)
    for args in (["map", "info", m], ["map", "info", m, "--verify"]):
        one_error(invoke(*args), p, problem, "(the map is damaged; rebuild it)")


@pytest.mark.parametrize("damage", ["truncate", "delete", "flip"])
def test_a_damaged_render_is_found_by_verify(full_map, tmp_path, damage):
    m = tmp_path / "map"
    shutil.copytree(full_map, m)
    {"truncate": _truncate, "delete": Path.unlink, "flip": _flip}[damage](m / "renders" / "0000003.jpg")
    assert invoke("map", "info", m).exit_code == 0  # renders/ is one entry: checked by --verify only
    one_error(invoke("map", "info", m, "--verify"), m / "renders", "(the map is damaged; rebuild it)")

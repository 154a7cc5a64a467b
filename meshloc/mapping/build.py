"""Build a map folder: plan -> fit the descriptor -> render + describe in chunks -> finalize.

Every stage leaves its result under ``MAP/work/`` before the next starts, each file written
atomically, so a build killed at any moment resumes (``resume=True``) where it stopped:

1. plan: ``work/views.parquet`` then ``work/plan.json`` (with the config hash);
2. fit (descriptors with ``requires_fit``): a seeded subset of at most ``fit_views`` views
   is rendered, the descriptor fitted and saved to ``work/descriptor`` (via a temporary
   folder renamed into place); descriptors without fitting are saved there too, so that
   every worker loads exactly the saved descriptor;
3. chunks of ``chunk_size`` views (chunk k = views ``k*chunk_size ...``) are rendered and
   described in the main process (``workers=0``) or as Dask tasks; results stream back to
   this process, which writes ``work/chunks/chunk_00012.npz`` (and the JPEG renders);
4. finalize: concatenate, build the FAISS index, write the views table, descriptors, index
   and descriptor folder, fsync them all, then ``manifest.json`` LAST (with the size and
   SHA-256 of every file), then delete ``work/``.

The build holds ``OUT/.meshloc-build.lock`` throughout (:mod:`meshloc.util.lock`): a second
build into the same folder is refused, a stale lock of a killed build on this host is taken
over. A chunk is reused only when it was described by this build with this descriptor state
(:mod:`meshloc.mapping.chunks`), and finalize checks that again.

``MESHLOC_FAULT=STAGE:N`` (fault-injection tests only) SIGKILLs the process at the Nth kill
point of a stage: ``plan:1``, ``fit:1``, ``chunk:N`` (after N chunk files), ``finalize:1``
(map files written, no manifest), ``finalize:2`` (manifest written, work/ not yet removed).

The chunk layout and the fit subset do not depend on the number of workers, so neither
does the map (up to the float tolerance of the descriptor's arithmetic).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import signal
import time
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from meshloc.errors import InputError, MeshlocError
from meshloc.util.files import atomic_path, fsync_dir, fsync_tree, save_npy_atomic, tree_fingerprint, write_json_atomic
from meshloc.util.lock import folder_lock
from meshloc.mapping.chunks import CHUNKS_DIR, chunk_name, chunk_ok, write_chunk
from meshloc.mapping.config import MapConfig, config_diff
from meshloc.mapping.feature_store import FEATURES_DIR
from meshloc.mapping.map_folder import (DESCRIPTOR_DIR, DESCRIPTORS, FORMAT, FORMAT_VERSION, INDEX, MANIFEST,
                                    MAP_ENTRIES, MAP_LOCK, RENDERS_DIR, VIEWS, WORK_DIR, MapFolder, map_files,
                                    render_name)
from meshloc.mapping.plan import MapInputs, MapPlan, map_inputs, plan_map
from meshloc.mapping.executors import make_executor
from meshloc.util.manifest import write_manifest
from meshloc.mapping.workers import ViewBatch, WorkerSpec, folder_fingerprint, import_plugins
from meshloc.mapping.tiling import order_batches, stream_spec

PLAN_JSON = "plan.json"
PLAN_VIEWS = "views.parquet"
TIMES_JSON = "times.json"
WORK_DESCRIPTOR = "descriptor"
FAULT_ENV = "MESHLOC_FAULT"

ChunkCallback = Callable[[int, int, int], None]  # (chunk index, chunks done, chunks total)


def _fault(stage: str, n: int = 1) -> None:
    """Fault injection for tests (see the module doc): a kill here, as a crash would."""
    if os.environ.get(FAULT_ENV) == f"{stage}:{n}":
        os.kill(os.getpid(), getattr(signal, "SIGKILL", signal.SIGTERM))


# ---------------------------------------------------------------------------- folder state
def _is_our_temp(name: str) -> bool:
    """Temporary files of meshloc.util.files.atomic_path and our temporary folders."""
    return name.startswith(".") and (".tmp" in name)


def _prepare_folder(out: Path, chash: str, resume: bool, overwrite: bool) -> str:
    """'fresh', 'resume' or 'complete' (a finished map with the same config, when resuming)."""
    if not out.exists():
        return "fresh"
    if not out.is_dir():
        raise InputError(out, "exists and is not a folder")
    names = [p.name for p in out.iterdir() if p.name != MAP_LOCK]  # the lock is ours (held by this build)
    unknown = sorted(n for n in names if n not in MAP_ENTRIES and not _is_our_temp(n))
    if unknown:
        raise InputError(out, f"folder is not empty and is not a map folder (holds {', '.join(unknown[:5])}); "
                              "choose a new or empty folder")
    if not names:
        return "fresh"
    if MANIFEST in names:
        if resume and not overwrite:
            try:
                m = json.loads((out / MANIFEST).read_text())
            except (OSError, json.JSONDecodeError):
                m = {}
            if m.get("config_hash") == chash and m.get("status") == "complete":
                return "complete"
            raise InputError(out, "already holds a complete map built with other settings; "
                                  "pass --overwrite to rebuild it")
        if not overwrite:
            raise InputError(out, "already holds a map (manifest.json); pass --overwrite to rebuild it")
    elif WORK_DIR in names:
        if resume and not overwrite:
            return "resume"
        if not overwrite:
            raise InputError(out, "holds an unfinished build (work/); pass --resume to continue it "
                                  "or --overwrite to start over")
    elif not overwrite and not resume:
        raise InputError(out, "holds parts of a map without a manifest; pass --overwrite to rebuild it")
    _clear(out)
    return "fresh"


def _clear(out: Path) -> None:
    """Remove a previous build: the manifest first, so the folder stops being a map at once."""
    if (out / MANIFEST).exists():
        (out / MANIFEST).unlink()
    for p in sorted(out.iterdir()):
        if p.name in MAP_ENTRIES or _is_our_temp(p.name):
            shutil.rmtree(p) if p.is_dir() else p.unlink()


class _Times:
    """Stage times (s) persisted in work/times.json so that a resumed build reports the total."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.t: dict[str, float] = {}
        if path.is_file():
            try:
                self.t = {k: float(v) for k, v in json.loads(path.read_text()).items()}
            except (OSError, ValueError, AttributeError):
                self.t = {}

    def add(self, key: str, seconds: float, save: bool = True) -> None:
        self.t[key] = self.t.get(key, 0.0) + float(seconds)
        if save:
            self.save()

    def save(self) -> None:
        write_json_atomic(self.path, self.t)

    def get(self, key: str) -> float:
        return self.t.get(key, 0.0)


# ---------------------------------------------------------------------------- build
def build_map(dataset_dir: str | Path, out_dir: str | Path, config: MapConfig | None = None,
              resume: bool = False, progress: bool = True, *, overwrite: bool = False,
              on_chunk: ChunkCallback | None = None, log: Callable[[str], None] | None = None,
              allow_outside_paths: bool = False, allow_network: str | None = None) -> MapFolder:
    """Build (or with ``resume``, finish) the map of ``dataset_dir`` in ``out_dir``.

    ``out_dir`` must be new or empty, unless ``resume`` (continue an unfinished build made
    with the same settings; a finished one is returned as is) or ``overwrite`` (delete the
    map that is there). ``on_chunk(k, done, total)`` is called after chunk ``k`` is written
    (a progress hook; an exception raised there interrupts the build like a kill would).
    ``allow_outside_paths``: the dataset's files may lead outside its folder.
    ``allow_network``: a learned descriptor may fetch its weights from this torch.hub
    repository, ``owner/name@COMMIT``; a runtime argument only, never stored in the map.
    """
    config = config or MapConfig()
    say = log or (lambda msg: None)
    import_plugins(config.plugins)
    _check_names(config)
    out = Path(out_dir).resolve()
    if config.descriptor_options.get("allow_network"):  # the options are stored in the manifest
        raise InputError(None, "descriptor option allow_network is not accepted in the map settings (they are "
                               "stored in the map); pass --allow-network OWNER/NAME@COMMIT instead")
    if allow_network:
        from meshloc.retrieval.nets.network import pinned_hub_repo

        pinned_hub_repo(allow_network, "--allow-network")  # an unpinned repository fails before any work
    runtime = {"allow_network": allow_network} if allow_network else {}
    inputs = map_inputs(dataset_dir, config, allow_outside_paths=allow_outside_paths)
    chash = inputs.config_hash(config)
    if out.exists() and not out.is_dir():
        raise InputError(out, "exists and is not a folder")
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        with folder_lock(out, "map build", say):
            return _build_locked(out, inputs, chash, config, resume, overwrite, progress, on_chunk, say, runtime,
                                 allow_outside_paths)
    finally:
        if created:  # a build that failed before writing anything leaves no folder
            with contextlib.suppress(OSError):
                out.rmdir()


def _build_locked(out: Path, inputs: MapInputs, chash: str, config: MapConfig, resume: bool, overwrite: bool,
                  progress: bool, on_chunk: ChunkCallback | None, say: Callable[[str], None], runtime: dict,
                  allow_outside_paths: bool) -> MapFolder:
    state = _prepare_folder(out, chash, resume, overwrite)
    if state == "complete":
        shutil.rmtree(out / WORK_DIR, ignore_errors=True)  # left when a kill came right after the manifest
        say(f"{out} already holds the finished map of this build")
        return MapFolder.load(out)
    work = out / WORK_DIR  # created by the first write, once the plan has views
    times = _Times(work / TIMES_JSON)
    ddir = work / WORK_DESCRIPTOR
    fresh_descriptor = None
    if not (ddir / "descriptor.json").is_file():  # made now: bad options fail before any work
        from meshloc.retrieval import create_descriptor

        fresh_descriptor = create_descriptor(config.descriptor, **config.descriptor_options, **runtime)

    plan = _plan_stage(inputs, config, chash, work, times, say, allow_outside_paths)
    frame = inputs.frame
    spec = WorkerSpec(key=chash, mesh=tuple(m["path"] for m in plan.mesh), crs=frame.crs,
                      origin=tuple(float(v) for v in frame.origin), camera=config.camera, backend=config.backend,
                      plugins=config.plugins, keep_renders=config.keep_renders,
                      local_features=config.local_family, local_max_keypoints=config.local_max_keypoints,
                      descriptor_runtime=tuple(runtime.items()), allow_outside_paths=allow_outside_paths,
                      stream=stream_spec(config))
    if config.workers or config.scheduler:
        plan.scene = None  # workers load their own; this process need not hold the mesh meanwhile
    n_chunks = math.ceil(plan.n_views / config.chunk_size)
    batches = _batches(plan.views, config.chunk_size)
    executor = None
    try:
        if fresh_descriptor is not None:
            executor = make_executor(spec, config, plan.scene)
            say(f"workers: {executor.description}")
            _fit_stage(fresh_descriptor, plan, config, ddir, executor, times, say)
            fresh_descriptor = None  # the workers (and this process) use the saved one
        fit_n = int(times.get("fit_views"))
        from meshloc.retrieval import load_descriptor

        descriptor = load_descriptor(ddir, **runtime)
        dinfo = descriptor.info()
        dkey = folder_fingerprint(ddir)

        chunk_dir = work / CHUNKS_DIR
        done = [k for k in range(n_chunks)
                if chunk_ok(chunk_dir / chunk_name(k), batches[k], dinfo["dim"], chash, dkey)]
        done_set = set(done)
        stale = sum(1 for k in range(n_chunks) if k not in done_set and (chunk_dir / chunk_name(k)).is_file())
        if stale:
            say(f"{stale} chunk file(s) damaged or written by another build or descriptor state: redone")
        pending = order_batches([batches[k] for k in range(n_chunks) if k not in done_set], spec.stream)
        if pending:
            if executor is None:
                executor = make_executor(spec, config, plan.scene)
                say(f"workers: {executor.description}")
            say(f"render + describe: {sum(len(b) for b in pending)} views in {len(pending)} chunks"
                + (f" ({len(done)} chunks done before)" if done else ""))
            _chunk_stage(pending, n_chunks, len(done), plan.n_views, config, out, ddir, chash, dkey, descriptor,
                         executor, times, progress, on_chunk)
    finally:
        if executor is not None:
            executor.close()

    say("finalize: index, views table, manifest")
    mf = _finalize(out, inputs, plan, config, chash, dkey, dinfo, batches, times, fit_n)
    say(f"map written to {out}: {mf.n_views} views")
    return mf


def _check_names(config: MapConfig) -> None:
    import renderers
    from meshloc.geometry.camera import Camera, CameraError
    from meshloc.retrieval import DESCRIPTORS

    if config.backend not in renderers.BACKENDS:
        raise InputError(None, f"unknown renderer {config.backend!r}; expected one of {', '.join(renderers.BACKENDS)}")
    if config.descriptor not in DESCRIPTORS:
        raise InputError(None, f"unknown descriptor {config.descriptor!r}; expected one of "
                               f"{', '.join(sorted(DESCRIPTORS))}")
    try:
        Camera.from_colmap(config.camera)
    except CameraError as e:
        raise InputError(None, f"camera {config.camera!r}: {e}") from None


def _plan_stage(inputs: MapInputs, config: MapConfig, chash: str, work: Path, times: _Times, say,
                allow_outside_paths: bool = False) -> MapPlan:
    import pandas as pd

    pj = work / PLAN_JSON
    if pj.is_file():
        d = json.loads(pj.read_text())
        if d.get("config_hash") != chash:
            diff = config_diff(d.get("config", {}), config.content_json())
            if d.get("inputs") != inputs.fingerprint():
                diff.append("the dataset's mesh or roads files changed")
            raise InputError(pj, "the unfinished build used other settings ("
                                 + ("; ".join(diff) or "other dataset") + "); rerun it with the same settings, "
                                 "or pass --overwrite to start over")
        plan = MapPlan.from_json(d["plan"], pd.read_parquet(work / PLAN_VIEWS))
        say(f"plan (from the unfinished build): {plan.summary()}")
        return plan
    plan = plan_map(inputs.dataset, config, inputs=inputs, allow_outside_paths=allow_outside_paths)
    if plan.n_views == 0:  # before anything is written: a failed plan leaves no unfinished build
        raise InputError(inputs.dataset, f"no views to render: {plan.summary()}")
    with atomic_path(work / PLAN_VIEWS, fsync=True) as tmp:
        plan.views.to_parquet(tmp, index=False)
    _fault("plan")
    write_json_atomic(pj, {"config_hash": chash, "config": config.content_json(), "inputs": inputs.fingerprint(),
                           "plan": plan.to_json()})
    times.add("plan", plan.seconds)
    say(f"plan: {plan.summary()}")
    return plan


def _batches(views, chunk_size: int) -> list[ViewBatch]:
    ids = views["id"].to_numpy(np.int64)
    poses = views[["x", "y", "z", "yaw", "pitch"]].to_numpy(np.float64)
    return [ViewBatch(k, ids[s:s + chunk_size], poses[s:s + chunk_size])
            for k, s in enumerate(range(0, len(ids), chunk_size))]


def fit_subset(n_views: int, fit_views: int, seed: int) -> np.ndarray:
    """The ids of the views the descriptor is fitted on: seeded, sorted, independent of workers."""
    if fit_views >= n_views:
        return np.arange(n_views, dtype=np.int64)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n_views, size=fit_views, replace=False)).astype(np.int64)


def _fit_stage(desc, plan: MapPlan, config: MapConfig, ddir: Path, executor, times: _Times, say) -> None:
    t0 = time.perf_counter()
    n_fit = 0
    if desc.requires_fit:
        ids = fit_subset(plan.n_views, config.fit_views, config.seed)
        n_fit = len(ids)
        say(f"fit {config.descriptor}: rendering {n_fit} views")
        poses = plan.views[["x", "y", "z", "yaw", "pitch"]].to_numpy(np.float64)[ids]
        cs = config.chunk_size
        batches = [ViewBatch(-1, ids[s:s + cs], poses[s:s + cs]) for s in range(0, n_fit, cs)]
        images: dict[int, np.ndarray] = {}
        with contextlib.closing(executor.render(batches)) as stream:
            for b, ims in stream:
                images.update(zip(b.ids.tolist(), ims))
        desc.fit([images[i] for i in ids.tolist()])  # in id order, whatever order renders came back in
    tmp = ddir.with_name(f".{ddir.name}.tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    desc.save(tmp)
    if ddir.exists():  # a folder without descriptor.json: an interrupted save
        shutil.rmtree(ddir)
    times.t["fit_views"] = float(n_fit)  # a count, kept with the times for the manifest
    times.add("fit", time.perf_counter() - t0, save=False)
    times.save()
    _fault("fit")
    os.replace(tmp, ddir)  # the fit stage is done once work/descriptor exists
    fsync_dir(ddir.parent)


def _chunk_stage(pending: list[ViewBatch], n_chunks: int, n_done: int, n_views: int, config: MapConfig, out: Path,
                 ddir: Path, chash: str, dkey: str, descriptor, executor, times: _Times, progress: bool,
                 on_chunk: ChunkCallback | None) -> None:
    from tqdm import tqdm

    chunk_dir = out / WORK_DIR / CHUNKS_DIR
    views_done = n_views - sum(len(b) for b in pending)
    by_chunk = {b.chunk: b for b in pending}
    t_last = time.perf_counter()
    written = 0
    with tqdm(total=n_views, initial=views_done, unit="view", desc="render+describe", disable=not progress,
              dynamic_ncols=True, smoothing=0.1) as bar:
        # closed (remaining tasks cancelled) even when this loop is interrupted, before the executor shuts down
        with contextlib.closing(executor.describe(pending, str(ddir), dkey, descriptor)) as stream:
            for res in stream:
                b = by_chunk[res.chunk]
                if not np.array_equal(res.ids, b.ids) or res.descriptors.shape[0] != len(b):
                    raise RuntimeError(f"chunk {res.chunk}: result does not match the views sent")
                if res.jpegs is not None:
                    for i, jpg in zip(res.ids.tolist(), res.jpegs):
                        with atomic_path(out / RENDERS_DIR / render_name(i)) as tmp:
                            tmp.write_bytes(jpg)
                write_chunk(chunk_dir / chunk_name(res.chunk), res, chash, dkey)  # marks the chunk done: last
                written += 1
                _fault("chunk", written)
                now = time.perf_counter()
                times.add("render_describe_wall", now - t_last)
                t_last = now
                n_done += 1
                bar.update(len(b))
                if on_chunk is not None:
                    on_chunk(res.chunk, n_done, n_chunks)


def write_store_from_chunks(out: Path, family: str, config: MapConfig, chunk_files: list[Path]) -> dict[str, Any]:
    """The feature store of ``family`` from the build's chunk files (their ``f_`` arrays)."""
    from meshloc.mapping.feature_store import store_info, write_store

    return write_store(out / FEATURES_DIR / family, chunk_files, store_info(family, config.local_max_keypoints),
                       bits=config.local_descriptor_bits)


def _finalize(out: Path, inputs: MapInputs, plan: MapPlan, config: MapConfig, chash: str, dkey: str, dinfo: dict,
              batches: list[ViewBatch], times: _Times, n_fit: int) -> MapFolder:
    from importlib.metadata import version

    from meshloc.geometry.camera import Camera
    from meshloc.retrieval import FeatureIndex

    t0 = time.perf_counter()
    work = out / WORK_DIR
    parts, render_s, describe_s, extract_s, lift_s = [], 0.0, 0.0, 0.0, 0.0
    family = config.local_family
    for b in batches:
        path = work / CHUNKS_DIR / chunk_name(b.chunk)
        if not chunk_ok(path, b, dinfo["dim"], chash, dkey, local=family is not None):
            raise MeshlocError(f"{path}: chunk missing, damaged or of another build; rerun with --resume")
        with np.load(path) as z:
            parts.append(np.asarray(z["descriptors"], np.float32))
            render_s += float(z["render_s"])
            describe_s += float(z["describe_s"])
            if family is not None:
                extract_s += float(z["extract_s"])
                lift_s += float(z["lift_s"])
    descriptors = np.ascontiguousarray(np.concatenate(parts))

    t_index = time.perf_counter()
    index = FeatureIndex.build(descriptors, kind=config.index, **config.index_options)
    index_s = time.perf_counter() - t_index

    with atomic_path(out / VIEWS) as tmp:
        plan.views.to_parquet(tmp, index=False)
    save_npy_atomic(out / DESCRIPTORS, descriptors)
    index.save(out / INDEX)  # atomic
    tmp_dir = out / f".{DESCRIPTOR_DIR}.tmp"
    if tmp_dir.exists():
        shutil.rmtree(tmp_dir)
    shutil.copytree(work / WORK_DESCRIPTOR, tmp_dir)  # copy: work/ stays whole until the manifest exists
    if tree_fingerprint(tmp_dir) != dkey:  # the map's descriptor must be the one its chunks were described with
        raise MeshlocError(f"{work / WORK_DESCRIPTOR}: the descriptor state changed during the build; "
                           "rerun with --resume")
    if (out / DESCRIPTOR_DIR).exists():
        shutil.rmtree(out / DESCRIPTOR_DIR)
    os.replace(tmp_dir, out / DESCRIPTOR_DIR)
    local = {}
    if family is not None:
        t_store = time.perf_counter()
        local[family] = write_store_from_chunks(out, family, config, [work / CHUNKS_DIR / chunk_name(b.chunk)
                                                                      for b in batches])
        local[family]["store_s"] = round(time.perf_counter() - t_store, 3)
    _fault("finalize")
    fsync_tree(out, skip=(WORK_DIR, MAP_LOCK))  # every file durable before the manifest that names them
    known = {f"{FEATURES_DIR}/{fam}/{name}": rec for fam, e in local.items() for name, rec in e["files"].items()}
    files = map_files(out, known)  # the feature store hashed its files as it wrote them

    frame = inputs.frame
    v = plan.views
    xyz = v[["x", "y", "z"]].to_numpy(np.float64)
    bbox: dict[str, Any] = {"local": [xyz.min(0).tolist(), xyz.max(0).tolist()]}
    if frame.is_georeferenced:
        bbox["wgs84"] = [[float(v["lat"].min()), float(v["lon"].min())], [float(v["lat"].max()), float(v["lon"].max())]]
    n = plan.n_views
    wall = times.get("render_describe_wall")
    finalize_s = time.perf_counter() - t0
    build_time = {"plan": times.get("plan"), "fit": times.get("fit"), "render": render_s, "describe": describe_s,
                  "extract": extract_s, "lift": lift_s, "render_describe_wall": wall, "index": index_s,
                  "finalize": finalize_s}
    build_time["total"] = build_time["plan"] + build_time["fit"] + wall + finalize_s
    manifest = {
        "dataset": str(inputs.dataset), "mesh": plan.mesh, "crs": frame.crs, "origin": frame.origin.tolist(),
        "sampler": {"kind": plan.sampler, "spacing": config.spacing if plan.sampler == "road" else None,
                    "grid_spacing": config.effective_grid_spacing if plan.sampler == "grid" else None,
                    "yaws": config.yaws, "height": config.height, "pitch": config.pitch,
                    "road_preset": config.road_preset if plan.sampler == "road" else None,
                    "roads": plan.roads if plan.sampler == "road" else None, "max_views": config.max_views},
        "camera": Camera.from_colmap(config.camera).to_colmap(),
        "renderer": config.backend,
        "descriptor": dinfo,
        "local_features": local,
        "fit": {"views": n_fit, "seed": config.seed, "max_views": config.fit_views},
        "index": {**index.info(), "requested": config.index, "options": config.index_options},
        "counts": {"n_points": plan.n_points, "n_views": n, "n_views_planned": plan.n_views_planned,
                   "dropped": plan.dropped},
        "build_time_s": build_time,
        "views_per_s": n / wall if wall > 0 else None,
        "stage_views_per_s": {"render": n / render_s if render_s > 0 else None,
                              "describe": n / describe_s if describe_s > 0 else None,
                              "index": n / index_s if index_s > 0 else None},
        "chunk_size": config.chunk_size, "keep_renders": config.keep_renders,
        "workers": {"workers": config.workers, "scheduler": config.scheduler},
        "plugins": list(config.plugins),  # modules a process imports before loading the map
        "bbox": bbox, "config_hash": chash, "config": config.content_json(),
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "meshloc_version": version("meshloc"),
        "files": files,  # sizes checked on load, SHA-256 by `map info --verify`
    }
    write_manifest(out, FORMAT, FORMAT_VERSION, manifest)  # the map exists from this moment on (fsynced)
    _fault("finalize", 2)
    shutil.rmtree(work, ignore_errors=True)
    return MapFolder.load(out)

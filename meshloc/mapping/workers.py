"""The render-and-describe side of a map build, run in the main process or in Dask workers.

A :class:`ViewWorker` holds a scene, a renderer and a descriptor. Building them is the
expensive part (mesh loading, BVH or GL context, model weights: seconds), rendering a chunk
is not, so each process builds them once and reuses them for every chunk it gets.

Renderers hold GL contexts or Embree BVHs and descriptors hold torch models: none of them
can be pickled, and none may be shared between processes. They are therefore created
*inside* each worker, from a small picklable :class:`WorkerSpec` (file paths and settings).
In Dask the per-process home for them is a :class:`MapWorkerPlugin`: the client registers it
once per build, Dask runs its ``setup`` in every worker process (also ones that join
later), the tasks find it by name through ``distributed.get_worker().plugins``, and
unregistering it at the end of the build releases the renderer in every worker of a
long-lived cluster. Its lock makes a worker with several threads render one chunk at a time
(GL contexts and torch models are not thread-safe); a local cluster has one thread per worker.

The descriptor's state (e.g. a fitted VLAD vocabulary) reaches workers *by path*: each
loads ``load_descriptor(MAP/work/descriptor)``; the folder's fingerprint is part of the
request so that a refit under the same path is noticed.
"""

from __future__ import annotations

import importlib
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from meshloc.util.files import tree_fingerprint
from meshloc.util.images import encode_image

JPEG_QUALITY = 95


@dataclass(frozen=True)
class WorkerSpec:
    """What a worker needs to build its renderer: picklable paths and settings only."""

    key: str  # config hash of the build
    mesh: tuple[str, ...]  # mesh files, absolute
    crs: str | None
    origin: tuple[float, float, float]
    camera: str  # COLMAP camera string
    backend: str
    plugins: tuple[str, ...] = ()
    keep_renders: bool = False
    local_features: str | None = None  # feature-store family, or None
    local_max_keypoints: int = 1024
    max_rel_jump: float = 0.05  # depth-discontinuity rule of the lifting (as the refinement's)
    descriptor_runtime: tuple[tuple[str, Any], ...] = ()  # load_descriptor runtime options (allow_network)
    allow_outside_paths: bool = False  # the mesh's own files may lead outside its folder
    stream: Any = None  # a meshloc.mapping.tiling.StreamSpec: render from tiles near each view, not the whole mesh

    @property
    def plugin_name(self) -> str:
        return f"meshloc-map-{self.key[:16]}"


@dataclass(frozen=True)
class ViewBatch:
    """Views to render: ``poses[i] = (x, y, z, yaw, pitch)`` of view ``ids[i]``."""

    chunk: int  # chunk number; -1 for the fit renders
    ids: np.ndarray  # (n,) int64
    poses: np.ndarray  # (n, 5) float64

    def __len__(self) -> int:
        return len(self.ids)


@dataclass
class ChunkResult:
    """One chunk, rendered and described."""

    chunk: int
    ids: np.ndarray  # (n,) int64
    descriptors: np.ndarray  # (n, D) float32
    jpegs: list[bytes] | None  # RGB renders as JPEG, with keep_renders
    render_s: float
    describe_s: float
    worker: str = ""
    features: Any = None  # meshloc.mapping.feature_store.ChunkFeatures, with local features


def import_plugins(modules: tuple[str, ...] | list[str]) -> None:
    """Import modules that register custom descriptors / renderers (before those are looked up)."""
    for m in modules:
        importlib.import_module(m)


def folder_fingerprint(folder: Path) -> str:
    """SHA-256 over the names and contents of the files in a (small) folder."""
    return tree_fingerprint(folder)


class ViewWorker:
    """Scene + renderer (built here) and the descriptor (loaded on first use, by path)."""

    def __init__(self, spec: WorkerSpec, name: str = "main", scene=None) -> None:
        import renderers
        from meshloc.geometry.camera import Camera
        from meshloc.geometry.geo import GeoFrame
        from meshloc.mapping.plan import load_map_scene

        import_plugins(spec.plugins)
        self.spec = spec
        self.name = name
        self.camera = Camera.from_colmap(spec.camera)
        self.streamed = None
        if spec.stream is not None:  # tiles near each view (meshloc.mapping.tiling), never the whole mesh
            from meshloc.mapping.tiling import StreamedRenderer

            self.scene, self.renderer = None, None
            self.streamed = StreamedRenderer(spec.stream, spec.mesh, GeoFrame(spec.crs, np.asarray(spec.origin)),
                                             spec.backend, spec.allow_outside_paths)
        else:
            # ``scene``: the caller's already loaded scene of the same files (single-process builds)
            self.scene = scene if scene is not None else \
                load_map_scene(list(spec.mesh), GeoFrame(spec.crs, np.asarray(spec.origin)),
                               allow_outside_paths=spec.allow_outside_paths)[0]
            self.renderer = renderers.create(spec.backend, self.scene)
        self._descriptor: tuple[str, Any] | None = None
        self.extractor = None
        if spec.local_features is not None:
            from meshloc.mapping.feature_store import ViewExtractor

            self.extractor = ViewExtractor(spec.local_features, spec.local_max_keypoints)

    def set_descriptor(self, key: str, descriptor) -> None:
        """Use an already loaded descriptor for fingerprint ``key`` (the single-process build)."""
        self._descriptor = (key, descriptor)

    def descriptor(self, folder: str, key: str):
        if self._descriptor is None or self._descriptor[0] != key:
            from meshloc.errors import MeshlocError
            from meshloc.retrieval import load_descriptor

            d = load_descriptor(Path(folder), **dict(self.spec.descriptor_runtime))
            if folder_fingerprint(Path(folder)) != key:  # a chunk described with other state would mix two maps
                raise MeshlocError(f"{folder}: the descriptor state changed during the build (its fingerprint "
                                   "differs from the one the build started with)")
            self._descriptor = (key, d)
        return self._descriptor[1]

    def poses(self, batch: ViewBatch) -> list:
        from meshloc.geometry.pose import Pose

        return [Pose.from_yaw_pitch(np.array([x, y, z]), float(yaw), float(pitch))
                for x, y, z, yaw, pitch in np.asarray(batch.poses, np.float64)]

    def render_results(self, batch: ViewBatch) -> tuple[list, list, float]:
        """(poses, RenderResults, seconds) of a batch."""
        t0 = time.perf_counter()
        poses = self.poses(batch)
        if self.streamed is not None:
            return poses, self.streamed.render(self.camera, batch.poses), time.perf_counter() - t0
        return poses, [self.renderer.render(self.camera, p) for p in poses], time.perf_counter() - t0

    def render(self, batch: ViewBatch) -> tuple[list[np.ndarray], float]:
        _, res, seconds = self.render_results(batch)
        return [r.rgb for r in res], seconds

    def describe_chunk(self, batch: ViewBatch, folder: str, key: str) -> ChunkResult:
        poses, renders, render_s = self.render_results(batch)
        images = [r.rgb for r in renders]
        desc = self.descriptor(folder, key)
        features = None
        if self.extractor is None:
            t0 = time.perf_counter()
            d = np.asarray(desc.describe(images), dtype=np.float32)
            describe_s = time.perf_counter() - t0
        else:
            from meshloc.mapping.feature_store import chunk_features

            d, feats, describe_s, extract_s = self.extractor.describe_and_extract(desc, images)
            features = chunk_features(feats, renders, self.camera, poses, self.spec.max_rel_jump, extract_s)
        if d.shape[0] != len(batch):
            raise RuntimeError(f"descriptor {desc.name!r} returned {d.shape[0]} rows for {len(batch)} images")
        jpegs = [encode_image(im, ".jpg", JPEG_QUALITY) for im in images] if self.spec.keep_renders else None
        return ChunkResult(batch.chunk, np.asarray(batch.ids, np.int64), d, jpegs, render_s, describe_s, self.name,
                           features)

    def close(self) -> None:
        (self.streamed if self.streamed is not None else self.renderer).close()


# ---------------------------------------------------------------------------- Dask side
try:
    from distributed import WorkerPlugin as _WorkerPluginBase
except ImportError:  # pragma: no cover - dask[distributed] is a dependency
    _WorkerPluginBase = object


class MapWorkerPlugin(_WorkerPluginBase):
    """Per-worker-process home of a :class:`ViewWorker` for one build (see the module doc)."""

    def __init__(self, spec: WorkerSpec) -> None:
        self.spec = spec
        self.name = spec.plugin_name
        self._view_worker: ViewWorker | None = None
        self._lock: threading.Lock | None = None

    def __getstate__(self) -> dict:  # only the spec travels; the heavy objects are made in the worker
        return {"spec": self.spec, "name": self.name}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["spec"])

    def setup(self, worker) -> None:
        self._lock = threading.Lock()
        self._worker_name = str(getattr(worker, "address", "worker"))

    def teardown(self, worker) -> None:
        if self._view_worker is not None:
            self._view_worker.close()
            self._view_worker = None

    def run(self, fn):
        """``fn(view_worker)`` under the lock, building the ViewWorker on first use."""
        if self._lock is None:  # setup not run (e.g. called outside Dask)
            self._lock = threading.Lock()
        with self._lock:
            if self._view_worker is None:
                self._view_worker = ViewWorker(self.spec, getattr(self, "_worker_name", "worker"))
            return fn(self._view_worker)


def _plugin(name: str) -> MapWorkerPlugin:
    from distributed import get_worker

    w = get_worker()
    try:
        return w.plugins[name]
    except KeyError:
        raise RuntimeError(f"worker {w.address} has no plugin {name!r} (registered by the map build)") from None


def dask_render(plugin_name: str, batch: ViewBatch) -> list[np.ndarray]:
    """Dask task: RGB renders of a batch (for fitting the descriptor)."""
    return _plugin(plugin_name).run(lambda vw: vw.render(batch)[0])


def dask_describe(plugin_name: str, batch: ViewBatch, folder: str, key: str) -> ChunkResult:
    """Dask task: render and describe one chunk."""
    return _plugin(plugin_name).run(lambda vw: vw.describe_chunk(batch, folder, key))

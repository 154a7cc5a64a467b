"""Where a map build runs its chunks: in this process, or as Dask tasks (a local cluster or a
given scheduler). Both yield results as they complete; the builder writes them.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from meshloc.mapping.config import MapConfig
from meshloc.mapping.workers import ChunkResult, MapWorkerPlugin, ViewBatch, ViewWorker, WorkerSpec, dask_describe, \
    dask_render
from meshloc.util.dask_pool import close_cluster, open_cluster


class LocalExecutor:
    """Everything in this process, one chunk after the other (``workers=0``: for debugging)."""

    def __init__(self, spec: WorkerSpec, scene=None) -> None:
        self.spec = spec
        self.scene = scene
        self._vw: ViewWorker | None = None
        self.description = "single process"

    @property
    def view_worker(self) -> ViewWorker:
        if self._vw is None:
            self._vw = ViewWorker(self.spec, scene=self.scene)
        return self._vw

    def render(self, batches: list[ViewBatch]) -> Iterator[tuple[ViewBatch, list[np.ndarray]]]:
        for b in batches:
            yield b, self.view_worker.render(b)[0]

    def describe(self, batches: list[ViewBatch], folder: str, key: str, descriptor=None) -> Iterator[ChunkResult]:
        if descriptor is not None:
            self.view_worker.set_descriptor(key, descriptor)
        for b in batches:
            yield self.view_worker.describe_chunk(b, folder, key)

    def close(self) -> None:
        if self._vw is not None:
            self._vw.close()
            self._vw = None


class DaskExecutor:
    """Chunks as Dask tasks on a local cluster (``workers=N``) or an existing one (``scheduler``)."""

    def __init__(self, spec: WorkerSpec, workers: int, scheduler: str | None) -> None:
        self.spec = spec
        self.client, self.cluster, self.description = open_cluster(workers, scheduler)
        try:
            self.client.register_plugin(MapWorkerPlugin(spec), name=spec.plugin_name)
        except BaseException:
            self.close()
            raise

    def _stream(self, futures: list) -> Iterator[Any]:
        from distributed import as_completed

        try:
            for fut in as_completed(futures):
                res = fut.result()  # re-raises a worker's exception here
                fut.release()
                yield res
        finally:
            self.client.cancel([f for f in futures if not f.done()])

    def render(self, batches: list[ViewBatch]) -> Iterator[tuple[ViewBatch, list[np.ndarray]]]:
        name = self.spec.plugin_name
        futs = [self.client.submit(_render_tagged, name, b, pure=False) for b in batches]
        yield from self._stream(futs)

    def describe(self, batches: list[ViewBatch], folder: str, key: str, descriptor=None) -> Iterator[ChunkResult]:
        name = self.spec.plugin_name
        hints = self._runs(len(batches))
        futs = [self.client.submit(dask_describe, name, b, folder, key, pure=False, **hints[i])
                for i, b in enumerate(batches)]
        yield from self._stream(futs)

    def _runs(self, n: int) -> list[dict]:
        """Streamed meshes: contiguous runs of the (cell-ordered) batches per worker, so each worker
        loads each tile about once (meshloc.mapping.tiling); others may take over idle work."""
        if self.spec.stream is None:
            return [{}] * n
        from meshloc.mapping.tiling import worker_runs

        runs = worker_runs(n, sorted(self.client.scheduler_info().get("workers", {})))
        return [{"workers": [w], "allow_other_workers": True} for w in runs] if runs else [{}] * n

    def close(self) -> None:
        try:
            close_cluster(self.client, self.cluster, self.spec.plugin_name)  # on a shared one: our renderers
        finally:
            self.cluster = None


def _render_tagged(plugin_name: str, batch: ViewBatch) -> tuple[ViewBatch, list[np.ndarray]]:
    return batch, dask_render(plugin_name, batch)


def make_executor(spec: WorkerSpec, config: MapConfig, scene=None) -> "LocalExecutor | DaskExecutor":
    """A Dask executor for ``config.scheduler`` or ``config.workers >= 1``, else the local one."""
    if config.scheduler is not None:
        return DaskExecutor(spec, 0, config.scheduler)
    if config.workers >= 1:
        return DaskExecutor(spec, config.workers, None)
    return LocalExecutor(spec, scene)

"""Work spread over processes: each process builds one heavy object once, tasks call its methods.

A localizer, an ablation grid or a map-view renderer loads a map, a mesh, a GL context or
torch models: seconds, and nothing that can be pickled. :class:`Pool` therefore ships a small
picklable *factory* instead; every process calls it once, on its first task, and keeps the
object. Tasks are ``(method name, arguments)`` and their results stream back as they
complete (:meth:`Pool.map` yields ``(index, result)``).

``workers=0`` runs everything in this process (the same code path, no Dask); ``workers=N``
starts a local Dask cluster of N single-threaded processes; ``scheduler=ADDR`` uses an
existing cluster (its workers must see the same paths). Torch gets ``threads`` intra-op
threads per process (default 1): on shared cores, several threads per process fight.
:func:`open_cluster` is the one way to a cluster here and in the map builder; a local one comes
from :func:`local_cluster`, whose workers do not get Dask's eager malloc trimming.
"""

from __future__ import annotations

import logging
import os
import threading
import uuid
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from meshloc.errors import MeshlocError

try:
    from distributed import WorkerPlugin as _WorkerPluginBase
except ImportError:  # pragma: no cover - dask[distributed] is a dependency
    _WorkerPluginBase = object


def _set_threads(n: int | None) -> None:
    if n is None:
        return
    try:
        import torch

        torch.set_num_threads(int(n))
    except ImportError:  # pragma: no cover - torch is a dependency
        pass


# Dask's nanny exports MALLOC_TRIM_THRESHOLD_=65536 to every worker it spawns, so that freed memory
# goes back to the OS at once. Then every render buffer and every large torch temporary is a fresh
# mmap that page-faults in: measured on a 192-view map build, a worker spent nearly as long in the kernel
# as in user code and ran 2.5x slower than one process with the same single thread (this process
# given the same variable was as slow). Workers keep glibc's own adaptive threshold instead, unless
# the user exported one. OMP_NUM_THREADS=1 and the like stay: one thread per worker is wanted.
_WORKER_ENV = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}


def local_cluster(workers: int):
    """A local Dask cluster of ``workers`` single-threaded processes (see ``_WORKER_ENV``).

    The nanny writes its workers' variables into this process's environment before spawning
    them; they are undone here, so that this process's later subprocesses do not inherit them.
    """
    import dask
    from distributed import LocalCluster

    before = dict(os.environ)
    try:
        with dask.config.set(_WORKER_ENV):
            return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                dashboard_address=None, silence_logs=logging.ERROR)
    finally:
        for k in set(os.environ) - set(before):
            del os.environ[k]
        os.environ.update(before)


def open_cluster(workers: int, scheduler: str | None):
    """(client, local cluster or None, description): the cluster at ``scheduler``, else a local
    one of ``workers`` processes (one thread each: renderers, GL contexts and torch models are
    per process)."""
    from distributed import Client

    if scheduler is None:
        cluster = local_cluster(workers)
        try:
            return Client(cluster), cluster, f"local Dask cluster, {workers} worker processes"
        except BaseException:
            cluster.close()
            raise
    try:
        client = Client(scheduler, timeout="20s")
    except (OSError, TimeoutError) as e:
        raise MeshlocError(f"cannot reach the Dask scheduler at {scheduler}: {e}") from None
    # an existing cluster's workers were started by someone else: say so when they trim eagerly
    trims = sorted({v for v in client.run(os.getenv, "MALLOC_TRIM_THRESHOLD_").values() if v is not None})
    slow = (f" (its workers run with MALLOC_TRIM_THRESHOLD_={', '.join(trims)}, 65536 being Dask's nanny default, "
            "which makes renders and torch page-fault: about 2x slower; start them with the Dask setting "
            "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_: null)") if trims else ""
    return client, None, f"Dask scheduler {scheduler}{slow}"


def close_cluster(client, cluster, plugin_name: str) -> None:
    """Undo :func:`open_cluster`: a cluster of our own is shut down; on a shared one (``cluster``
    None) only the worker plugin ``plugin_name`` is unregistered, releasing our objects there."""
    try:
        if cluster is None:
            try:
                client.unregister_worker_plugin(plugin_name)
            except Exception:  # noqa: BLE001 - cleanup of a cluster that may be gone
                pass
        client.close()
    finally:
        if cluster is not None:
            cluster.close()


class Hosted(_WorkerPluginBase):
    """The per-process home of the object ``factory()`` builds (on first use, under a lock)."""

    def __init__(self, name: str, factory: Callable[[], Any], threads: int | None = 1) -> None:
        self.name = name
        self.factory = factory
        self.threads = threads
        self._obj: Any = None
        self._lock = threading.Lock()

    def __getstate__(self) -> dict:  # only the factory travels; the object is made where it runs
        return {"name": self.name, "factory": self.factory, "threads": self.threads}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["name"], state["factory"], state["threads"])

    def setup(self, worker) -> None:  # Dask: in every worker process, also ones that join later
        _set_threads(self.threads)

    def teardown(self, worker) -> None:
        close = getattr(self._obj, "close", None)
        if close is not None:
            close()
        self._obj = None

    def call(self, method: str, args: tuple) -> Any:
        with self._lock:  # one task at a time per process: GL contexts and torch models are not thread-safe
            if self._obj is None:
                self._obj = self.factory()
            return getattr(self._obj, method)(*args)


def _dask_call(name: str, method: str, args: tuple) -> Any:
    from distributed import get_worker

    w = get_worker()
    try:
        plugin = w.plugins[name]
    except KeyError:
        raise RuntimeError(f"worker {w.address} has no plugin {name!r}") from None
    return plugin.call(method, args)


class Pool:
    """Processes that each hold ``factory()``; see the module notes."""

    def __init__(self, factory: Callable[[], Any], workers: int = 0, scheduler: str | None = None,
                 threads: int | None = 1, name: str = "meshloc") -> None:
        if workers < 0:
            raise MeshlocError(f"workers must be >= 0, got {workers}")
        self.name = f"{name}-{uuid.uuid4().hex[:12]}"
        self.hosted = Hosted(self.name, factory, threads)
        self.client = self.cluster = None
        if scheduler is None and workers == 0:
            self.description = "single process"
            return
        self.client, self.cluster, self.description = open_cluster(workers, scheduler)
        try:
            self.client.register_plugin(self.hosted, name=self.name)
        except BaseException:
            self.close()
            raise

    def map(self, method: str, items: Iterable[tuple]) -> Iterator[tuple[int, Any]]:
        """``(i, obj.method(*items[i]))`` for every item, in the order they complete."""
        items = list(items)
        if self.client is None:
            for i, args in enumerate(items):
                yield i, self.hosted.call(method, tuple(args))
            return
        from distributed import as_completed

        futures = {self.client.submit(_dask_call, self.name, method, tuple(args), pure=False): i
                   for i, args in enumerate(items)}
        try:
            for fut in as_completed(list(futures)):
                res = fut.result()  # re-raises a worker's exception here
                i = futures[fut]
                fut.release()
                yield i, res
        finally:
            self.client.cancel([f for f in futures if not f.done()])

    def close(self) -> None:
        if self.client is None:
            self.hosted.teardown(None)
            return
        try:
            close_cluster(self.client, self.cluster, self.name)
        finally:
            self.cluster = None

    def __enter__(self) -> "Pool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

"""The local Dask cluster that map building, localization and ablations share."""

from __future__ import annotations

import os

import pytest

from meshloc.util.dask_pool import local_cluster

pytest.importorskip("distributed")


@pytest.mark.parametrize("exported", [None, "131072"])
def test_local_workers_keep_glibc_trimming_and_leave_this_process_env_alone(monkeypatch, exported):
    # Dask's default MALLOC_TRIM_THRESHOLD_=65536 made every worker 2.5x slower (see _WORKER_ENV);
    # a value the user exported still reaches the workers
    if exported is None:
        monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    else:
        monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", exported)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    before = dict(os.environ)
    from distributed import Client

    cluster = local_cluster(1)
    try:
        with Client(cluster) as client:
            trim = list(client.run(os.getenv, "MALLOC_TRIM_THRESHOLD_").values())
            omp = list(client.run(os.getenv, "OMP_NUM_THREADS").values())
    finally:
        cluster.close()
    assert trim == [exported]
    assert omp == ["1"]  # one thread per worker stays
    assert dict(os.environ) == before


def test_an_existing_clusters_eager_trimming_is_named_in_the_description(monkeypatch):
    from distributed import LocalCluster

    from meshloc.util.dask_pool import open_cluster

    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    before = dict(os.environ)
    try:  # Dask's own defaults, as a user's `dask worker` gets them
        default = LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None)
    finally:  # its nanny wrote its workers' variables into this process's environment
        os.environ.clear()
        os.environ.update(before)
    ours = local_cluster(1)
    try:
        for cluster, named in ((default, True), (ours, False)):
            client, owned, description = open_cluster(0, cluster.scheduler_address)
            client.close()
            assert owned is None
            assert description.startswith(f"Dask scheduler {cluster.scheduler_address}")
            assert ("MALLOC_TRIM_THRESHOLD_=65536" in description) == named, description
    finally:
        default.close()
        ours.close()

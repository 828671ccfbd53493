"""Chunks as dask.distributed tasks, on a running cluster (``--scheduler ADDRESS``) or a local one
(``--workers N``: N single-threaded worker processes).

Each task runs the runner's chunk function (:func:`.runner.run_chunk`) on its worker: it reads its rows of the sampled design from
the shared store, runs the model, and writes its own chunk-aligned region directly to the store
(marked complete last), so nothing but the statuses and timings travels back. The model object and
the parameter set are shipped once per task (small, picklable); a member's random numbers depend only
on (seed, global member id, unit, step, stream), so the store equals the single-process run bitwise
on the same device and dtype. The store path must be reachable from every worker (shared file system).
"""

from __future__ import annotations

import contextlib
import logging

from ..errors import ConfigError


@contextlib.contextmanager
def dask_client(workers: int | None = None, scheduler: str | None = None):
    """A connected ``distributed.Client`` (local cluster of ``workers`` processes, or ``scheduler``)."""
    try:
        from distributed import Client, LocalCluster
    except ModuleNotFoundError:
        raise ConfigError("--workers/--scheduler need dask.distributed: pip install 'ngvu-torch[dist]'") from None
    if scheduler:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as e:
            raise ConfigError(f"--scheduler {scheduler!r}: cannot connect ({e})") from None
        with client:
            yield client
        return
    if workers < 1:
        raise ConfigError(f"--workers {workers!r} must be >= 1")
    from ..workers import worker_environment

    with worker_environment():  # the worker processes start here, with it
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=logging.ERROR)
    with cluster, Client(cluster) as client:
        yield client


def _task(run_chunk, spec, model, params, index: int):
    import torch
    from distributed import get_worker

    torch.set_num_threads(max(1, get_worker().state.nthreads))
    return run_chunk(spec, model, params, index)


def run_chunks_dask(client, run_chunk, spec, model, params, chunks):
    """Run ``run_chunk(spec, model, params, i)`` for ``chunks`` as tasks; yields (statuses, phase times)
    as they finish."""
    from distributed import as_completed

    futures = [client.submit(_task, run_chunk, spec, model, params, i, key=f"ngvu-{spec.hash()[:12]}-chunk-{i}",
                             pure=False) for i in chunks]
    for fut in as_completed(futures):
        yield fut.result()

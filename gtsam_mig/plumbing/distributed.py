"""Running independent pieces of work on a ``dask.distributed`` cluster.

The batch geopositioning (:func:`gtsam_mig.estimation.batch.geoposition_many`) and the paper experiment
(:func:`gtsam_mig.experiments.settergren2017.run`) are sets of independent tasks -- chunks of
ground points, subsets of images -- that go out to workers and come back as structured results.
Without an address they run on an embedded ``LocalCluster`` of worker processes (nothing to set
up); with ``scheduler=ADDRESS`` (``--scheduler`` on the command line) or an existing ``Client``
they run on that cluster. Every task is deterministic, so the results are those of one process.

Dask is optional (``pip install gtsam-mig[dask]``): this module imports it only when a cluster
is asked for, and asking for one without it raises a :class:`~gtsam_mig.plumbing.errors.MigError` that says so.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from gtsam_mig.plumbing.errors import InputError, MigError
from gtsam_mig.plumbing.progress import Progress


def dask_available() -> bool:
    """Whether ``dask.distributed`` can be imported."""
    return importlib.util.find_spec("dask") is not None and importlib.util.find_spec("distributed") is not None


def _require_dask() -> Any:
    if not dask_available():
        raise MigError("running on a Dask cluster needs dask.distributed: pip install gtsam-mig[dask]")
    import distributed

    return distributed


@contextmanager
def dask_client(scheduler: str | None = None, workers: int = 2) -> Iterator[Any]:
    """A ``distributed.Client``: connected to `scheduler` (an address such as
    ``tcp://host:8786``), or to an embedded ``LocalCluster`` of `workers` single-threaded
    processes (numpy releases the GIL rarely enough here that processes, not threads, scale).
    Closed (and the local cluster shut down) on exit.

    Raises
    ------
    MigError
        When dask.distributed is not installed.
    InputError
        For fewer than one worker.
    """
    distributed = _require_dask()
    if scheduler is not None:
        client = distributed.Client(scheduler)
        try:
            yield client
        finally:
            client.close()
        return
    if int(workers) < 1:
        raise InputError(f"a local cluster needs at least one worker, got {workers}")
    with distributed.LocalCluster(
        n_workers=int(workers), threads_per_worker=1, processes=True, dashboard_address=None,
    ) as cluster, distributed.Client(cluster) as client:
        yield client


def map_tasks(
    client: Any,
    function: Callable[..., Any],
    arguments: Sequence[tuple],
    labels: Sequence[str] | None = None,
    progress: Progress | None = None,
) -> list[Any]:
    """``function(*arguments[i])`` for every i on the cluster of `client`, results in input order.

    `progress` is called as tasks finish (in completion order), with the task's label.
    """
    distributed = _require_dask()
    futures = [client.submit(function, *args, pure=False) for args in arguments]
    index = {future.key: i for i, future in enumerate(futures)}
    results: list[Any] = [None] * len(futures)
    for done, future in enumerate(distributed.as_completed(futures), 1):
        i = index[future.key]
        results[i] = future.result()
        if progress is not None:
            progress(done, len(futures), labels[i] if labels else "")
    return results


def map_chunks(
    client: Any,
    solve: Callable[[tuple, Any, Any], Any],
    sensors: Sequence[Any],
    pieces: Sequence[Any],
    settings: Any,
    progress: Progress | None = None,
) -> list[Any]:
    """``solve(sensors, piece, settings)`` for every chunk of a batch on the cluster, in order.

    `solve` is the batch's chunk solver (:func:`gtsam_mig.estimation.batch.solve_chunk`), handed
    in so that this runner knows nothing of what it runs. The sensor models go to every worker
    once (scattered); each task then carries only its chunk (``piece.n_images`` counts its
    points, for `progress`), and returns that chunk's result.
    """
    # A fresh key per call (hash=False): under dask's default content hash a second call with
    # the same sensors reuses the first call's key, and the first's release can then delete the
    # data under the second's tasks ("lost dependencies", 1 in 20 back-to-back calls).
    [shared] = client.scatter([tuple(sensors)], broadcast=True, hash=False)
    points = [len(piece.n_images) for piece in pieces]
    total = sum(points)
    done_points = [0]

    def report(done: int, count: int, label: str) -> None:
        done_points[0] += int(label)
        if progress is not None:
            progress(done_points[0], total, "geopositioning")

    return map_tasks(client, solve, [(shared, piece, settings) for piece in pieces], [str(p) for p in points], report)

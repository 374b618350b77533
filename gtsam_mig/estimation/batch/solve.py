"""Batch geopositioning of a whole input: :func:`geoposition_many`.

The input is split into chunks of points (:func:`chunks`), each solved by
:func:`~gtsam_mig.estimation.batch.chunk.solve_chunk` in this process or on a Dask cluster
(:mod:`gtsam_mig.plumbing.distributed`), and assembled into one :class:`~.results.BatchResult`;
with ``max_rejections`` the points whose worst image fails its test lose it and are solved again.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS

from gtsam_mig.estimation import snooping
from gtsam_mig.estimation.batch import kernels
from gtsam_mig.estimation.batch.chunk import BatchSettings, Chunk, Workspace, solve_chunk
from gtsam_mig.estimation.batch.inputs import BatchObservations
from gtsam_mig.estimation.batch.results import OBSERVATION_DTYPE, POINT_DTYPE, BatchResult, _raw
from gtsam_mig.estimation.mig import MAX_CONDITION, check_solver_settings
from gtsam_mig.geodesy.frames import as_3d_crs
from gtsam_mig.geometry.correlation import JointParameterCovariance
from gtsam_mig.plumbing import compiled, distributed
from gtsam_mig.plumbing.errors import InputError, ShapeError
from gtsam_mig.plumbing.progress import Progress

try:
    from numpy._core import multiarray as np_multiarray
except ImportError:  # numpy < 2
    from numpy.core import multiarray as np_multiarray


#: Points per chunk unless told: ~5 images each keep a chunk's arrays at a few tens of MB.
DEFAULT_CHUNK_SIZE = 20_000


def chunks(observations: BatchObservations, chunk_size: int, initial: NDArray[np.float64] | None = None) -> list[Chunk]:
    """Split a batch into chunks of at most `chunk_size` points: views of the input where its rows
    are grouped by point in ascending order, else copies in that order (one stable argsort)."""
    if int(chunk_size) < 1:
        raise InputError(f"chunk_size must be a positive integer, got {chunk_size}")
    point = observations.point_index
    grouped = bool(np.all(point[1:] >= point[:-1]))
    order = np.arange(len(point)) if grouped else np.argsort(point, kind="stable")
    n_images = np.bincount(point, minlength=observations.n_points)
    starts = np.concatenate([[0], np.cumsum(n_images)])
    out = []
    for first in range(0, observations.n_points, int(chunk_size)):
        last = min(first + int(chunk_size), observations.n_points)
        rows = order[starts[first]:starts[last]]
        block = slice(int(starts[first]), int(starts[last])) if grouped else None
        taken = rows if block is None else block
        out.append(Chunk(
            first=first,
            n_images=n_images[first:last],
            rows=rows,
            image_index=observations.image_index[taken],
            measurements=observations.measurements[taken],
            measurement_covariances=observations.measurement_covariances[taken],
            initial=None if initial is None else initial[first:last],
            block=block,
        ))
    return out


def geoposition_many(
    observations: BatchObservations,
    initial: ArrayLike | None = None,
    *,
    crs: CRS | str | int | None = None,
    max_iterations: int = 50,
    step_tolerance: float = 1e-6,
    max_condition: float = MAX_CONDITION,
    alpha: float = snooping.DEFAULT_ALPHA,
    max_rejections: int = 0,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    progress: Progress | None = None,
    workers: int = 1,
    scheduler: str | None = None,
    client: Any = None,
    correlation: JointParameterCovariance | None = None,
) -> BatchResult:
    """Multi-image geoposition N ground points, each with covariance and blunder statistics.

    Per point the same estimate as :func:`gtsam_mig.estimation.mig.geoposition` (to ~1e-10 relative: the
    differences are rounding, and the finite differences of that route's frame Jacobians).

    Parameters
    ----------
    observations : BatchObservations
    initial : (N, 3), optional
        Starting points in `crs`; default per point as :func:`gtsam_mig.estimation.mig.geoposition`.
    crs : CRS, optional
        The frame of `initial` and of the results; default: the first sensor's frame.
    max_iterations, step_tolerance, max_condition
        As :func:`gtsam_mig.estimation.mig.geoposition`.
    alpha : float
        Significance level of the per-image data-snooping tests.
    max_rejections : int
        Data snooping with removal (as :func:`gtsam_mig.estimation.snooping.snoop`, for all points at
        once): up to this many rounds in which every point whose worst image fails its test
        at `alpha`, and is identifiable (2n - 3 > 2), loses that image and is solved again.
        0 (default): test only, every image stays in.
    chunk_size : int
        Points solved together: the working memory grows with it, not with N (only the input
        and the returned arrays, ~1.2 kB per point of 5 images, grow with N).
    progress : Progress, optional
        Called after each chunk with (points done, N, label).
    workers : int
        More than one: run the chunks on an embedded Dask ``LocalCluster`` of that many worker
        processes (:mod:`gtsam_mig.plumbing.distributed`); without dask installed, one process and a
        warning.
    scheduler : str, optional
        The address of an existing Dask scheduler to run the chunks on.
    client : dask.distributed.Client, optional
        Run the chunks on this client's cluster. On any cluster the results are the same as in
        one process.
    correlation : JointParameterCovariance, optional
        Known correlations between the sensors' parameter errors (one block per sensor): every
        point is then re-solved from its independent solution with its full 2n x 2n weight
        (:mod:`gtsam_mig.estimation.batch.correlated`; with ``max_rejections`` the rejections are
        decided with independent images first).

    Returns
    -------
    BatchResult

    Raises
    ------
    ShapeError, InputError
        For the call (wrong shapes, an `initial` that is not (N, 3), a bad chunk size). Problems
        of single points are reported in the result instead.
    MigError
        When a `scheduler` is given but dask.distributed is not installed.
    """
    if not isinstance(observations, BatchObservations):
        raise InputError(f"observations must be BatchObservations, got {type(observations).__name__}")
    max_iterations, step_tolerance, max_condition = check_solver_settings(max_iterations, step_tolerance, max_condition)
    max_rejections = snooping.check_max_rejections(max_rejections)
    settings = BatchSettings(
        crs=observations.sensors[0].crs if crs is None else as_3d_crs(crs),
        max_iterations=max_iterations,
        step_tolerance=step_tolerance,
        max_condition=max_condition,
        alpha=snooping.check_alpha(alpha),
    )
    start = None
    if initial is not None:
        start = np.asarray(initial, dtype=float)
        if start.shape != (observations.n_points, 3):
            raise ShapeError(f"initial must have shape ({observations.n_points}, 3), got {start.shape}")
    with _normal_pages():
        result = _solve(observations, settings, chunk_size, start, progress, int(workers), scheduler, client)
        result = _snoop_many(observations, result, settings, max_rejections, chunk_size, start)
    if correlation is not None:
        from gtsam_mig.estimation.batch.correlated import refine_correlated

        result = refine_correlated(observations, result, correlation, step_tolerance)
    return result


@contextmanager
def _normal_pages() -> Iterator[None]:
    """numpy asks Linux for transparent huge pages for every array of 4 MB or more; where the
    kernel compacts memory to serve them (transparent_hugepage/defrag = madvise, a common
    default), the first touch of each can stall: the 0.9 GB of results of a million points took
    2.7 s to first write against 0.3 s with normal pages (and the whole batch 20.6 s against
    18.4 s; one-off runs toggling the setting, README "Batch geopositioning"). Normal pages while
    the batch allocates; the setting is numpy's, process-wide, and restored afterwards."""
    setting = getattr(np_multiarray, "_set_madvise_hugepage", None)
    if setting is None:  # not a numpy that advises huge pages
        yield
        return
    before = setting(False)
    try:
        yield
    finally:
        setting(before)


def _solve(observations: BatchObservations, settings: BatchSettings, chunk_size: int, start: NDArray[np.float64] | None,
           progress: Progress | None, workers: int, scheduler: str | None, client: Any) -> BatchResult:
    """All chunks, in this process or on a Dask cluster, assembled."""
    pieces = chunks(observations, chunk_size, start)
    if client is None and scheduler is None and workers > 1 and not distributed.dask_available():
        warnings.warn("dask.distributed is not installed (pip install gtsam-mig[dask]): running in one process",
                      RuntimeWarning, stacklevel=3)
        workers = 1
    if client is not None:
        solved = distributed.map_chunks(client, solve_chunk, observations.sensors, pieces, settings, progress)
    elif scheduler is not None or workers > 1:
        with distributed.dask_client(scheduler, workers) as own:
            solved = distributed.map_chunks(own, solve_chunk, observations.sensors, pieces, settings, progress)
    else:
        if progress is not None and compiled.enabled() and not kernels.linearise_rows.signatures:
            progress(0, observations.n_points, "geopositioning (numba loads or, once, compiles its loops: ~12 s)")
        # Each chunk writes its records straight into the result (no copy of millions of records);
        # its rows too where they are one block of the input.
        points = np.zeros(observations.n_points, POINT_DTYPE)
        rows = np.zeros(len(observations), OBSERVATION_DTYPE)
        solved, workspace = [], Workspace()
        for piece in pieces:
            solved.append(solve_chunk(observations.sensors, piece, settings,
                                      points[piece.first:piece.first + len(piece.n_images)],
                                      None if piece.block is None else rows[piece.block], workspace))
            if progress is not None:
                progress(piece.first + len(piece.n_images), observations.n_points, "geopositioning")
        return assemble(observations, settings, pieces, solved, points, rows)
    return assemble(observations, settings, pieces, solved)


def _snoop_many(observations: BatchObservations, result: BatchResult, settings: BatchSettings, rounds: int,
                chunk_size: int, start: NDArray[np.float64] | None) -> BatchResult:
    """Iterative removal of the worst failing image of every identifiable point (``max_rejections``)."""
    points, rows = result.points, result.observations
    inlier = np.ones(len(observations), dtype=bool)
    for _ in range(rounds):
        failing = (points["status"] == "ok") & points["identifiable"] & (points["worst_p_value"] < settings.alpha)
        if not failing.any():
            break
        chosen = np.nonzero(failing)[0]
        worst = points["worst_observation"][chosen]
        inlier[worst] = False
        rows["rejected"][worst] = True
        kept = np.nonzero(inlier & failing[observations.point_index])[0]
        renumber = np.full(observations.n_points, -1)
        renumber[chosen] = np.arange(len(chosen))
        again = _solve(BatchObservations(
            observations.sensors, renumber[observations.point_index[kept]], observations.image_index[kept],
            observations.measurements[kept], observations.measurement_covariances[kept], n_points=len(chosen),
        ), settings, chunk_size, None if start is None else start[chosen], None, 1, None, None)
        solved = again.points
        has_worst = solved["worst_observation"] >= 0
        solved["worst_observation"][has_worst] = kept[solved["worst_observation"][has_worst]]
        solved["n_rejected"] = points["n_rejected"][chosen] + 1
        points[chosen] = solved
        refit = again.observations
        refit["point"], refit["image"] = observations.point_index[kept], observations.image_index[kept]
        rows[kept] = refit
        for k, message in again.errors.items():
            result.errors[int(chosen[k])] = message
    return result


def assemble(
    observations: BatchObservations, settings: BatchSettings, pieces: Sequence[Chunk], solved: Sequence[tuple],
    points: NDArray[np.void] | None = None, rows: NDArray[np.void] | None = None,
) -> BatchResult:
    """The :class:`BatchResult` of solved chunks (in the order of `pieces`); `points`, `rows`:
    the result arrays when the chunks already wrote into them (rows: where a chunk's are one
    block of the input)."""
    written = rows is not None
    rows = np.empty(len(observations), OBSERVATION_DTYPE) if rows is None else rows  # every row is some chunk's
    errors: dict[int, str] = {}
    for piece, (chunk_points, chunk_rows, chunk_errors) in zip(pieces, solved):
        worst = chunk_points["worst_observation"]
        worst[worst >= 0] = piece.rows[worst[worst >= 0]]  # chunk rows -> input rows
        if piece.block is None:
            _raw(rows)[piece.rows] = _raw(chunk_rows)
        elif not written:
            _raw(rows)[piece.block] = _raw(chunk_rows)
        errors.update({piece.first + k: message for k, message in chunk_errors.items()})
    if points is None:
        points = np.concatenate([_raw(s[0]) for s in solved]).view(POINT_DTYPE) if solved else np.zeros(0, POINT_DTYPE)
    return BatchResult(points, rows, settings.crs, list(observations.point_ids), list(observations.image_ids),
                       errors, settings.alpha)

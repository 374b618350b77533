"""Batch multi-image geopositioning: many ground points, each with its own images, solved together.

Every point is the MIG problem of :func:`gtsam_mig.estimation.mig.geoposition` (Settergren & Merickel
2017, sec 2.1-2.2), and the batch solves it the same way -- the same start (the Hourglass point
of the rays for four or more images, sec 3, else the least-squares ray intersection), the same
damped Gauss-Newton iteration in the ENU frame of the start, the same convergence test, the
covariance C^g = (B' W B)^-1 (eq 6) in the ENU frame of the solution -- but with numpy over all
points at once instead of one GTSAM graph per point:

* the observations are a flat (ragged) table, one row per (point, image) measurement;
* each sensor is evaluated once per iteration for all the rows it sees (vectorised ``project``);
* the 3x3 normal equations B' W B Delta = B' W f (eq 4) of all points are solved by one
  vectorised closed-form Cholesky factorisation;
* frames, CE90/LE90, reference variances and data-snooping statistics are arrays too;
* with numba installed (the ``fast`` extra) the per-row and per-point loops run compiled
  (:mod:`gtsam_mig.estimation.batch_compiled`, :mod:`gtsam_mig.estimation.hourglass_compiled`), else as numpy passes;
* the covariance is taken from the last linearisation, moved to the reported point to first
  order, not from one more sensor evaluation.

Points are processed in chunks of ``chunk_size`` (the memory bound, and the unit of work that
:mod:`gtsam_mig.plumbing.distributed` sends to Dask workers). A point that cannot be geopositioned -- one
image, a NaN measurement, parallel rays, a sensor that fails on it -- gets a status and a message
of its own; the rest of the batch goes on. Results are structured numpy arrays
(:data:`POINT_DTYPE`, :data:`OBSERVATION_DTYPE`) in a :class:`BatchResult`.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS
from scipy import special

from gtsam_mig.estimation import accuracy, batch_compiled, snooping
from gtsam_mig.estimation.hourglass import sweep, sweep_many
from gtsam_mig.estimation.mig import ERROR_NOISE, MAX_CONDITION, MAX_HALVINGS, SIGMA_TOLERANCE
from gtsam_mig.geodesy.frames import ECEF, LocalFrames, as_3d_crs, crs_label, transform
from gtsam_mig.geometry.rays import DEFAULT_HALF_SEPARATION_M, closest_points, ray_directions
from gtsam_mig.plumbing import compiled, distributed
from gtsam_mig.plumbing.errors import (
    ConvergenceError,
    CovarianceError,
    DegenerateGeometryError,
    GeometryError,
    InputError,
    MigError,
    NonFiniteError,
    ShapeError,
    TooFewImagesError,
)
from gtsam_mig.plumbing.progress import Progress
from gtsam_mig.plumbing.validation import covariance_matrix
from gtsam_mig.sensors.base import SensorModel

try:
    from numpy._core import multiarray as np_multiarray
except ImportError:  # numpy < 2
    from numpy.core import multiarray as np_multiarray

#: Points per chunk unless told: ~5 images each keep a chunk's arrays at a few tens of MB.
DEFAULT_CHUNK_SIZE = 20_000

#: How each point's iteration was started (the ``initial_method`` field), as in GeopositionResult.
INITIAL_METHODS = ("", "hourglass", "ray intersection", "given")

POINT_DTYPE = np.dtype([
    ("status", "U24"),                 # "ok", or the MigError class that stopped this point
    ("n_images", "i4"),
    ("point", "f8", (3,)),              # in the result's CRS
    ("point_geodetic", "f8", (3,)),     # longitude, latitude (deg), ellipsoidal height (m)
    ("point_ecef", "f8", (3,)),
    ("covariance", "f8", (3, 3)),       # C^g in the result's CRS units
    ("covariance_enu", "f8", (3, 3)),   # C^g in the ENU frame at the point (m^2)
    ("sigmas_enu", "f8", (3,)),
    ("ce90", "f8"),
    ("ce90_circular", "f8"),
    ("le90", "f8"),
    ("chi_square", "f8"),
    ("dof", "i4"),
    ("reference_variance", "f8"),
    ("reference_variance_p_value", "f8"),
    ("iterations", "i4"),
    ("converged", "?"),
    ("stalled", "?"),                  # no step along the Gauss-Newton direction decreased the error
    ("remaining_correction", "f8"),    # |Delta| (m) of one more Gauss-Newton step at the solution
    ("initial_point", "f8", (3,)),
    ("initial_method", "U16"),
    ("worst_observation", "i8"),       # row (input order) with the largest snooping statistic
    ("worst_statistic", "f8"),
    ("worst_p_value", "f8"),
    ("identifiable", "?"),             # redundancy 2n - 3 > 2: a single blunder can be located
    ("n_rejected", "i4"),              # images removed by data snooping (max_rejections > 0)
])

OBSERVATION_DTYPE = np.dtype([
    ("point", "i8"),
    ("image", "i4"),
    ("residual", "f8", (2,)),                  # x_i - g_i(X), measured minus predicted
    ("standardized_residual", "f8", (2,)),
    ("statistic", "f8"),                       # T_i = v' Q_v^+ v, Q_v = W^-1 - B C^g B'
    ("statistic_dof", "i4"),
    ("p_value", "f8"),
    ("redundancy", "f8"),
    ("rejected", "?"),                         # removed by data snooping; statistics from the fit that removed it
])


@dataclass(frozen=True)
class BatchObservations:
    """The image measurements of N ground points: one row per (point, image).

    Attributes
    ----------
    sensors : sequence of SensorModel
        The images' sensor models; rows refer to them by index.
    point_index : (M,) int
        The ground point of each row, 0..N-1 (rows of a point need not be adjacent).
    image_index : (M,) int
        The sensor of each row.
    measurements : (M, 2)
        x_i in the image coordinates of the row's sensor (NaN rows are reported per point).
    measurement_covariances : (M, 2, 2)
        C_m,i (image units squared); zeros where the sensor's parameter covariance alone explains
        the error.
    image_ids : sequence of str, optional
        One name per sensor (default "0", "1", ...).
    point_ids : sequence of str, optional
        One name per point (default "0", "1", ...).
    n_points : int, optional
        N; default max(point_index) + 1.

    Raises
    ------
    ShapeError
        Arrays of different lengths, indices out of range, a wrong number of ids.
    """

    sensors: Sequence[SensorModel]
    point_index: NDArray[np.intp]
    image_index: NDArray[np.intp]
    measurements: NDArray[np.float64]
    measurement_covariances: NDArray[np.float64]
    image_ids: Sequence[str] | None = None
    point_ids: Sequence[str] | None = None
    n_points: int | None = None

    def __post_init__(self) -> None:
        sensors = tuple(self.sensors)
        if not sensors:
            raise ShapeError("at least one sensor is needed")
        for sensor in sensors:
            if not isinstance(sensor, SensorModel):
                raise ShapeError(f"sensors must be SensorModel instances, got {type(sensor).__name__}")
        point = _index_array(self.point_index, "point_index")
        m = len(point)
        image = _index_array(self.image_index, "image_index")
        if len(image) != m:
            raise ShapeError(f"image_index has {len(image)} rows, point_index {m}")
        measurements = np.asarray(self.measurements, dtype=float)
        if measurements.shape != (m, 2):
            raise ShapeError(f"measurements must have shape ({m}, 2), got {measurements.shape}")
        covariances = np.asarray(self.measurement_covariances, dtype=float)
        if covariances.shape != (m, 2, 2):
            raise ShapeError(f"measurement_covariances must have shape ({m}, 2, 2), got {covariances.shape}")
        if m and (image.min() < 0 or image.max() >= len(sensors)):
            raise ShapeError(f"image_index must be in 0..{len(sensors) - 1}, got {image.min()}..{image.max()}")
        n = int(point.max()) + 1 if self.n_points is None and m else int(self.n_points or 0)
        if m and (point.min() < 0 or point.max() >= n):
            raise ShapeError(f"point_index must be in 0..{n - 1}, got {point.min()}..{point.max()}")
        image_ids = [str(i) for i in range(len(sensors))] if self.image_ids is None else [str(i) for i in self.image_ids]
        point_ids = [str(i) for i in range(n)] if self.point_ids is None else [str(i) for i in self.point_ids]
        if len(image_ids) != len(sensors):
            raise ShapeError(f"{len(image_ids)} image ids for {len(sensors)} sensors")
        if len(point_ids) != n:
            raise ShapeError(f"{len(point_ids)} point ids for {n} points")
        for name, value in (("sensors", sensors), ("point_index", point), ("image_index", image),
                            ("measurements", measurements), ("measurement_covariances", covariances),
                            ("image_ids", image_ids), ("point_ids", point_ids), ("n_points", n)):
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return len(self.point_index)

    @classmethod
    def from_counts(
        cls,
        sensors: Sequence[SensorModel],
        counts: ArrayLike,
        image_index: ArrayLike,
        measurements: ArrayLike,
        measurement_covariances: ArrayLike,
        **ids: Any,
    ) -> BatchObservations:
        """From rows grouped by point: the first ``counts[0]`` rows are point 0's, and so on.

        Raises
        ------
        ShapeError
            When the counts do not add up to the number of rows, or one is negative.
        """
        n_images = _index_array(counts, "counts")
        rows = len(np.asarray(image_index).reshape(-1))
        if np.any(n_images < 0) or int(n_images.sum()) != rows:
            raise ShapeError(f"the per-point image counts add up to {int(n_images.sum())}, but there are {rows} rows")
        point = np.repeat(np.arange(len(n_images)), n_images)
        return cls(sensors, point, image_index, measurements, measurement_covariances, n_points=len(n_images), **ids)

    @classmethod
    def from_tiepoints(
        cls,
        ties: Any,
        sensors: Mapping[str, SensorModel],
        pixel_sigma: float = 0.5,
        measurement_covariances: Mapping[str, ArrayLike] | None = None,
    ) -> BatchObservations:
        """From a :class:`~gtsam_mig.geometry.tiepoints.TiePoints` table and sensors by image id.

        C_m of a row is diag(sigma_col^2, sigma_row^2) from the file (`pixel_sigma` where it
        gives none), plus ``measurement_covariances[image_id]`` when given (e.g. a
        :class:`~gtsam_mig.sensors.rpc_error.BiasedRPCModel`'s ``random_covariance``).

        Raises
        ------
        InputError
            An image id of the tie points with no sensor.
        """
        missing = [i for i in ties.image_ids if i not in sensors]
        if missing:
            raise InputError(f"no sensor model for image(s) {missing} of the tie points (have {sorted(sensors)})")
        sigmas = ties.with_default_sigma(pixel_sigma)
        covariances = np.zeros((ties.n_measurements, 2, 2))
        covariances[:, 0, 0], covariances[:, 1, 1] = sigmas[:, 0] ** 2, sigmas[:, 1] ** 2
        if measurement_covariances:
            for k, image_id in enumerate(ties.image_ids):
                if image_id in measurement_covariances:
                    covariances[ties.image_index == k] += np.asarray(measurement_covariances[image_id], dtype=float)
        return cls(
            [sensors[i] for i in ties.image_ids], ties.point_index, ties.image_index, ties.pixels, covariances,
            image_ids=ties.image_ids, point_ids=ties.point_ids, n_points=len(ties.point_ids),
        )


def _index_array(value: ArrayLike, name: str) -> NDArray[np.intp]:
    array = np.asarray(value)
    if array.ndim != 1:
        raise ShapeError(f"{name} must be one-dimensional, got shape {array.shape}")
    if array.size and not np.issubdtype(array.dtype, np.integer):
        raise ShapeError(f"{name} must hold integers, got {array.dtype}")
    return array.astype(np.intp)


@dataclass(frozen=True)
class BatchResult:
    """Geopositions of N ground points with covariances and diagnostics, as structured arrays.

    Attributes
    ----------
    points : (N,) structured array of :data:`POINT_DTYPE`
        Fields of failed points (status other than "ok") are NaN / zero except n_images.
    observations : (M,) structured array of :data:`OBSERVATION_DTYPE`, in input row order
    crs : CRS
        The frame of ``points["point"]`` and ``points["covariance"]``.
    point_ids, image_ids : list of str
    errors : dict
        Point index -> the message of the error that stopped it.
    alpha : float
        The significance level of the blunder tests.
    """

    points: NDArray[np.void]
    observations: NDArray[np.void]
    crs: CRS
    point_ids: list[str]
    image_ids: list[str]
    errors: dict[int, str] = field(default_factory=dict)
    alpha: float = snooping.DEFAULT_ALPHA

    def __len__(self) -> int:
        return len(self.points)

    @property
    def ok(self) -> NDArray[np.bool_]:
        """Points that were geopositioned (converged or not: see the ``converged`` field)."""
        return self.points["status"] == "ok"

    @property
    def suspect(self) -> NDArray[np.bool_]:
        """Points whose worst image fails its data-snooping test at :attr:`alpha` (a blunder is
        likely; when not ``identifiable`` the test cannot say which image)."""
        return self.ok & (self.points["worst_p_value"] < self.alpha)

    def summary(self) -> dict[str, Any]:
        """Counts and medians for reports."""
        ok = self.ok
        statuses, counts = np.unique(self.points["status"], return_counts=True)
        good = self.points[ok]
        return {
            "points": len(self),
            "observations": len(self.observations),
            "status": dict(zip(statuses.tolist(), counts.tolist())),
            "converged": int(np.sum(good["converged"])),
            "suspect": int(np.sum(self.suspect)),
            "median_ce90": float(np.median(good["ce90"])) if len(good) else float("nan"),
            "median_le90": float(np.median(good["le90"])) if len(good) else float("nan"),
            "crs": crs_label(self.crs),
        }


@dataclass(frozen=True)
class BatchSettings:
    """The options of :func:`geoposition_many` that travel with every chunk."""

    crs: CRS
    max_iterations: int = 50
    step_tolerance: float = 1e-6
    max_condition: float = MAX_CONDITION
    alpha: float = snooping.DEFAULT_ALPHA


@dataclass(frozen=True)
class Chunk:
    """A self-contained piece of a batch: points ``first .. first + n - 1`` and their rows.

    Rows are sorted by point (stably, so a point's images keep their input order);
    ``rows`` maps them back to the input rows, and ``block`` is them as a slice where they are
    consecutive input rows (input grouped by point).
    """

    first: int
    n_images: NDArray[np.intp]
    rows: NDArray[np.intp]
    image_index: NDArray[np.intp]
    measurements: NDArray[np.float64]
    measurement_covariances: NDArray[np.float64]
    initial: NDArray[np.float64] | None = None
    block: slice | None = None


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
    settings = BatchSettings(
        crs=observations.sensors[0].crs if crs is None else as_3d_crs(crs),
        max_iterations=int(max_iterations),
        step_tolerance=float(step_tolerance),
        max_condition=float(max_condition),
        alpha=snooping.check_alpha(alpha),
    )
    start = None
    if initial is not None:
        start = np.asarray(initial, dtype=float)
        if start.shape != (observations.n_points, 3):
            raise ShapeError(f"initial must have shape ({observations.n_points}, 3), got {start.shape}")
    with _normal_pages():
        result = _solve(observations, settings, chunk_size, start, progress, int(workers), scheduler, client)
        return _snoop_many(observations, result, settings, int(max_rejections), chunk_size, start)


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
        if progress is not None and compiled.enabled() and not batch_compiled.store_rows.signatures:
            progress(0, observations.n_points, "geopositioning (numba loads or, once, compiles its loops: ~12 s)")
        # Each chunk writes its records straight into the result (no copy of millions of records);
        # its rows too where they are one block of the input.
        points = np.zeros(observations.n_points, POINT_DTYPE)
        rows = np.zeros(len(observations), OBSERVATION_DTYPE)
        solved = []
        for piece in pieces:
            solved.append(solve_chunk(observations.sensors, piece, settings,
                                      points[piece.first:piece.first + len(piece.n_images)],
                                      None if piece.block is None else rows[piece.block]))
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


def _raw(array: NDArray[np.void]) -> NDArray[np.void]:
    """A structured array's records as opaque bytes: numpy copies these ~6x faster than the
    same records field by field, which it does for a structured dtype."""
    return array.view(np.dtype((np.void, array.dtype.itemsize)))


# ---------------------------------------------------------------------------------------------
# One chunk.


class _Failures:
    """Per-point errors of one chunk: the first error of a point is the one reported."""

    def __init__(self, n: int):
        self.status = np.full(n, "ok", dtype="U24")
        self.messages: dict[int, str] = {}
        #: Points not failed (yet).
        self.alive = np.ones(n, dtype=bool)

    def add(self, points: ArrayLike, error: MigError | type[MigError], message: str | None = None) -> None:
        kind = error if isinstance(error, type) else type(error)
        for k in np.unique(np.asarray(points, dtype=np.intp)):
            if self.alive[k]:
                self.alive[k] = False
                self.status[k] = kind.__name__
                self.messages[int(k)] = message if message is not None else str(error)


def _guarded(evaluate: Callable[[NDArray[np.intp]], Any], rows: NDArray[np.intp], failures: _Failures,
             row_point: NDArray[np.intp]) -> list[tuple[NDArray[np.intp], Any]]:
    """`evaluate` on `rows`, splitting in halves around rows that raise a MigError.

    A sensor refuses a whole vectorised call for one bad point (outside its domain, a
    non-converging image-to-ground); bisection finds those rows in O(k log m) calls, fails
    their points with the sensor's own message, and keeps the results of all other rows.
    """
    try:
        return [(rows, evaluate(rows))]
    except MigError as error:
        if len(rows) == 1:
            failures.add(row_point[rows], error)
            return []
        half = len(rows) // 2
        return _guarded(evaluate, rows[:half], failures, row_point) + _guarded(evaluate, rows[half:], failures, row_point)


class _ChunkSolver:
    """The MIG iteration of :mod:`gtsam_mig.estimation.mig` for all points of one chunk.

    The linearisation of every row lives in chunk-sized arrays, overwritten each time a point is
    evaluated, so that a point's accepted candidate step is also its next linearisation (one
    sensor evaluation per Gauss-Newton iteration, where GTSAM's route needs two).
    """

    def __init__(self, sensors: Sequence[SensorModel], chunk: Chunk, settings: BatchSettings):
        self.sensors = sensors
        self.chunk = chunk
        self.settings = settings
        self.n = len(chunk.n_images)
        self.row_point = np.repeat(np.arange(self.n), chunk.n_images)
        self.failures = _Failures(self.n)
        # One representative CRS per distinct sensor frame, so each point is transformed once.
        self.frames_used: list[CRS] = []
        self.frame_of_sensor: list[int] = []
        for sensor in sensors:
            match = next((k for k, known in enumerate(self.frames_used) if known is sensor.crs or known == sensor.crs), None)
            if match is None:
                self.frames_used.append(sensor.crs)
                match = len(self.frames_used) - 1
            self.frame_of_sensor.append(match)
        self.parameter_covariances = [np.asarray(s.parameter_covariance, dtype=float) for s in sensors]
        self.rows_by_sensor = [np.nonzero(chunk.image_index == j)[0] for j in range(len(sensors))]
        m = len(self.row_point)
        # The current linearisation of every row (module docstring of observations.py), packed in
        # one row of 20 numbers so that storing an evaluation is one scatter, not five.
        self.linearisation = np.zeros((m, _PACKED))
        self.residual = self.linearisation[:, _RESIDUAL]                            # g(X) - x
        self.partials = self.linearisation[:, _PARTIALS].reshape(m, 2, 3)           # B in ENU
        self.covariance = self.linearisation[:, _COVARIANCE].reshape(m, 2, 2)       # W^-1 = C_m + A C_p A'
        self.whitened_residual = self.linearisation[:, _WHITENED_RESIDUAL]
        self.whitened_partials = self.linearisation[:, _WHITENED_PARTIALS].reshape(m, 2, 3)
        #: Where each point's stored linearisation was taken (ENU of the iteration's frame), and
        #: whether that is its current estimate or a first-order step from it (a rejected trial
        #: step leaves it at the trial point).
        self.linearised_at = np.full((self.n, 3), np.nan)
        self.current = np.zeros(self.n, dtype=bool)

    def rows_of(self, points: NDArray[np.intp]) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """The rows of `points` (ascending) and their segment offsets."""
        mask = np.zeros(self.n, dtype=bool)
        mask[points] = True
        rows = np.nonzero(mask[self.row_point])[0]
        return rows, np.concatenate([[0], np.cumsum(self.chunk.n_images[points])])

    def alive(self, points: NDArray[np.intp]) -> NDArray[np.intp]:
        return points[self.failures.alive[points]]

    # -- input checks ----------------------------------------------------------------------------
    def check_inputs(self) -> None:
        c = self.chunk
        for k in np.nonzero(c.n_images < 2)[0]:
            self.failures.add([k], TooFewImagesError, f"MIG needs at least 2 images, got {int(c.n_images[k])}")
        cov = c.measurement_covariances
        if compiled.enabled():
            flags = batch_compiled.screen_inputs(c.measurements, cov)
            finite, finite_cov, suspicious = (flags & 1) == 0, (flags & 2) == 0, (flags & 4) != 0
        else:
            finite, finite_cov, suspicious = _screen_inputs(c.measurements, cov)
        self.failures.add(self.row_point[~finite], NonFiniteError, "a measurement contains NaN or infinite values")
        self.failures.add(self.row_point[~finite_cov], NonFiniteError,
                          "a measurement covariance contains NaN or infinite values")
        # validation.covariance_matrix(allow_singular=True) decides and words the error for the
        # rows the screen flags.
        for row in np.nonzero(suspicious)[0]:
            try:
                covariance_matrix(cov[row], 2, "measurement_covariance", allow_singular=True)
            except MigError as error:
                self.failures.add([self.row_point[row]], error)

    # -- sensors --------------------------------------------------------------------------------
    def evaluate(self, frames: _Frames, enu: NDArray[np.float64], points: NDArray[np.intp]) -> NDArray[np.intp]:
        """Linearise the rows of `points` (ascending) at ENU points `enu` (len(points), 3) of
        their frames, into the row arrays; returns the points that evaluated."""
        grounds = self._grounds(frames, enu, points)
        if grounds is None:
            alive = self.failures.alive[points]
            return self.evaluate(frames, enu[alive], points[alive]) if alive.any() else points[:0]
        position = np.full(self.n, -1)
        position[points] = np.arange(len(points))
        for j, sensor_rows in enumerate(self.rows_by_sensor):
            which = position[self.row_point[sensor_rows]]
            taken = which >= 0
            if not taken.any():
                continue
            rows, which = sensor_rows[taken], which[taken]
            ground, jacobian = grounds[self.frame_of_sensor[j]]

            def project(sub: NDArray[np.intp], sensor=self.sensors[j], ground=ground, which=which):
                return sensor.project(ground[which[sub]])

            for sub, projection in _guarded(project, np.arange(len(rows)), self.failures, self.row_point[rows]):
                if compiled.enabled():
                    definite = batch_compiled.store_rows(
                        self.linearisation, rows[sub], projection.image, self.chunk.measurements,
                        projection.ground_partials, jacobian, which[sub], projection.sensor_partials,
                        self.parameter_covariances[j], self.chunk.measurement_covariances)
                    self._refuse_indefinite(rows[sub][~definite], self.covariance[rows[sub][~definite]])
                    continue
                covariance = self.chunk.measurement_covariances[rows[sub]]
                a = projection.sensor_partials
                if a.shape[2]:  # A C_p A', with C_p applied as one matrix product
                    ac = np.einsum("mik,kl->mil", a, self.parameter_covariances[j])  # not BLAS: see rpc.py
                    covariance = covariance + ac @ np.swapaxes(a, 1, 2)
                self._store(rows[sub], projection.image - self.chunk.measurements[rows[sub]],
                            projection.ground_partials @ jacobian[which[sub]], covariance)
        self.linearised_at[points] = enu
        return self.alive(points)

    def advance(self, points: NDArray[np.intp], shift: NDArray[np.float64]) -> None:
        """Move the stored linearisation of `points` by `shift` (ENU, m) to first order,
        r <- r + B shift: for shifts below the convergence tolerance the second-order remainder
        is far below the rounding of what finish() reports."""
        rows, starts = self.rows_of(points)
        if compiled.enabled():
            batch_compiled.advance(self.linearisation, rows, starts, shift)
            return
        step = shift[np.repeat(np.arange(len(points)), np.diff(starts))]
        self.linearisation[rows, _RESIDUAL] += np.einsum("mki,mi->mk", self.partials[rows], step)
        self.linearisation[rows, _WHITENED_RESIDUAL] += np.einsum("mki,mi->mk", self.whitened_partials[rows], step)

    def _store(self, rows: NDArray[np.intp], residual: NDArray[np.float64], partials: NDArray[np.float64],
               covariance: NDArray[np.float64]) -> None:
        """Keep a linearisation of `rows` and its whitened form: W_i = L^-T L^-1 with L L' = W_i^-1
        (observations.cholesky_2x2), applied elementwise."""
        s11, s21, s22 = covariance[:, 0, 0], covariance[:, 1, 0], covariance[:, 1, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            a = np.sqrt(s11)
            b = s21 / a
            c2 = s22 - b * b
        definite = (s11 > 0) & (c2 > 1e-12 * np.abs(s22))
        if not definite.all():
            self._refuse_indefinite(rows[~definite], covariance[~definite])
            a, b, c2 = np.where(definite, a, np.inf), np.where(definite, b, 0.0), np.where(definite, c2, np.inf)
        inv_a, inv_c = 1.0 / a, 1.0 / np.sqrt(c2)
        packed = np.empty((len(rows), _PACKED))
        packed[:, _RESIDUAL] = residual
        packed[:, _PARTIALS] = partials.reshape(-1, 6)
        packed[:, _COVARIANCE] = covariance.reshape(-1, 4)
        first = packed[:, 12] = residual[:, 0] * inv_a
        packed[:, 13] = (residual[:, 1] - b * first) * inv_c
        first_row = packed[:, 14:17] = partials[:, 0, :] * inv_a[:, None]
        packed[:, 17:20] = (partials[:, 1, :] - b[:, None] * first_row) * inv_c[:, None]
        self.linearisation[rows] = packed

    def _refuse_indefinite(self, rows: NDArray[np.intp], covariances: NDArray[np.float64]) -> None:
        """Fail the points of `rows`, whose combined covariances are not positive definite."""
        for row, covariance in zip(rows, covariances):
            if self.failures.alive[self.row_point[row]]:
                self.failures.add([self.row_point[row]], CovarianceError,
                                  f"image {int(self.chunk.image_index[row])}: the combined image covariance "
                                  f"C_m + A C_p A' = {covariance.tolist()} is not positive definite")

    def _grounds(self, frames: _Frames, enu: NDArray[np.float64], points: NDArray[np.intp]):
        """Per distinct sensor CRS: the points in it and d(crs)/d(ENU); None (with the failures
        recorded) when some point is outside a CRS's domain."""
        try:
            return [frames.frames.point_and_jacobian(enu, crs, frames.index(points)) for crs in self.frames_used]
        except MigError:
            def convert(sub: NDArray[np.intp]):
                return [frames.frames.point_and_jacobian(enu[sub], crs, frames.index(points[sub])) for crs in self.frames_used]

            _guarded(convert, np.arange(len(points)), self.failures, points)
            return None

    def chi_square(self, points: NDArray[np.intp]) -> NDArray[np.float64]:
        """sum_i r_i' W_i r_i of each point (twice GTSAM's graph error)."""
        rows, starts = self.rows_of(points)
        if compiled.enabled():
            return batch_compiled.chi_square(self.linearisation, rows, starts)
        return np.add.reduceat(np.sum(self.whitened_residual[rows] ** 2, axis=1), starts[:-1])

    def predicted_chi_square(self, delta: NDArray[np.float64], rows: NDArray[np.intp], starts: NDArray[np.intp]) -> NDArray[np.float64]:
        """Per point: the linearised cost sum |L^-1 (B Delta + g(X) - x)|^2 after the step Delta."""
        if compiled.enabled():
            return batch_compiled.predicted_chi_square(self.linearisation, rows, starts, delta)
        predicted = np.einsum("mki,mi->mk", self.whitened_partials[rows], delta[np.repeat(np.arange(len(delta)), np.diff(starts))])
        return np.add.reduceat(np.sum((predicted + self.whitened_residual[rows]) ** 2, axis=1), starts[:-1])

    def normal_equations(self, points: NDArray[np.intp]):
        """Per point: N = sum B'WB (eq 4, 7), B'W f, sum r'Wr; and the rows and their offsets."""
        rows, starts = self.rows_of(points)
        if compiled.enabled():
            return (*batch_compiled.normal_equations(self.linearisation, rows, starts), rows, starts)
        # Whitened residual (2) and partials (2 x 3) of the rows as 8 contiguous columns; the 6
        # distinct entries of B'WB, B'W f and r'Wr of every row side by side, so that one reduceat
        # sums them per point (einsum over the 2 x 3 blocks is ~5x slower).
        every = len(rows) == len(self.linearisation)  # rows are ascending and distinct: all of them, in order
        w = np.ascontiguousarray((self.linearisation[:, 12:] if every else self.linearisation[rows, 12:]).T)
        r1, r2, first, second = w[0], w[1], w[2:5], w[5:8]
        terms = np.empty((10, len(rows)))
        terms[:6] = first[_UPPER_I] * first[_UPPER_J] + second[_UPPER_I] * second[_UPPER_J]
        terms[6:9] = -(first * r1 + second * r2)
        terms[9] = r1 * r1 + r2 * r2
        sums = np.add.reduceat(terms, starts[:-1], axis=1)
        normal = np.ascontiguousarray(sums[_SYMMETRIC].T).reshape(-1, 3, 3)
        return normal, np.ascontiguousarray(sums[6:9].T), sums[9], rows, starts

    # -- the start (mig._initial_point) ---------------------------------------------------------
    def initial_points(self, points: NDArray[np.intp], start: NDArray[np.float64], method: NDArray[np.intp]) -> None:
        """Fill `start` (n, 3, result CRS) and `method` (index into :data:`INITIAL_METHODS`) of `points`."""
        c, crs = self.chunk, self.settings.crs
        if c.initial is not None:
            start[points] = c.initial[points]
            bad = ~np.all(np.isfinite(start[points]), axis=1)
            self.failures.add(points[bad], NonFiniteError, "the initial point contains NaN or infinite values")
            method[points] = INITIAL_METHODS.index("given")
            return
        rows, _ = self.rows_of(points)
        reference = np.array([s.reference_height for s in self.sensors])[c.image_index[rows]]
        middle = np.zeros(len(c.image_index))
        middle[rows] = _segment_median(reference, self.row_point[rows])
        chosen = np.zeros(self.n, dtype=bool)
        chosen[points] = True
        groups = []  # (sensor, the rows it sees, their middle height): one per sensor and height
        for j, sensor_rows in enumerate(self.rows_by_sensor):
            mine = sensor_rows[chosen[self.row_point[sensor_rows]]]
            heights = middle[mine]
            same = len(mine) and np.all(heights == heights[0])
            for h in (heights[:1] if same else np.unique(heights)):
                groups.append((j, mine if same else mine[heights == h], float(h)))
        ends = np.full((2, len(c.image_index), 3), np.nan)
        for end, sign in ((0, 1.0), (1, -1.0)):
            for j, local, h in groups:
                sensor, height = self.sensors[j], h + sign * DEFAULT_HALF_SEPARATION_M

                def rays(sub: NDArray[np.intp], sensor=sensor, local=local, height=height):
                    ground = sensor.image_to_ground_many(c.measurements[local[sub]], height)
                    return transform(ground, sensor.crs, crs)

                for sub, ground in _guarded(rays, np.arange(len(local)), self.failures, self.row_point[local]):
                    ends[end, local[sub]] = ground
        points = self.alive(points)
        hourglass_ok = np.zeros(self.n, dtype=bool)
        many = points[c.n_images[points] >= 4]
        if len(many):
            rows, starts = self.rows_of(many)
            found, done = _hourglass(ends[0, rows], ends[1, rows], starts, crs)
            start[many[done]] = found[done]
            hourglass_ok[many[done]] = True
        method[points[hourglass_ok[points]]] = INITIAL_METHODS.index("hourglass")
        rest = points[~hourglass_ok[points]]
        if len(rest):
            rows, starts = self.rows_of(rest)
            found, parallel = closest_points(ends[0, rows], ends[1, rows], crs, starts)
            start[rest] = found
            method[rest] = INITIAL_METHODS.index("ray intersection")
            rays = np.diff(starts)
            for k in np.nonzero(parallel)[0]:
                self.failures.add([rest[k]], DegenerateGeometryError,
                                  f"the {rays[k]} rays are (nearly) parallel: the ray-intersection normal matrix is singular")

    # -- the iteration (mig._iterate) -----------------------------------------------------------
    def iterate(self, frames: _Frames, x: NDArray[np.float64], iterations: NDArray[np.intp], stalled: NDArray[np.bool_]) -> None:
        """X <- X + Delta (eq 4) until Delta is negligible, halving steps that increase the error."""
        s = self.settings
        points = np.nonzero(self.failures.alive)[0]
        points = self.evaluate(frames, x[points], points)
        self.current[points] = True
        error = np.zeros(self.n)
        error[points] = 0.5 * self.chi_square(points)
        while len(points):
            points = points[iterations[points] < s.max_iterations]
            if not len(points):
                return
            normal, gradient, chi_square, rows, starts = self.normal_equations(points)
            delta, solvable = solve_3x3(normal, gradient)
            iterations[points] += 1
            step = np.linalg.norm(delta, axis=1)
            self.failures.add(points[~solvable], DegenerateGeometryError,
                              "the normal equations B'WB are singular: the rays are (nearly) parallel")
            infinite = solvable & ~np.isfinite(step)
            for k in np.nonzero(infinite)[0]:
                self.failures.add([points[k]], ConvergenceError,
                                  f"the Gauss-Newton step is not finite at iteration {iterations[points[k]]}")
            good = solvable & ~infinite
            # The linearised error drop error(0) - error(Delta) = Delta' N Delta / 2, formed as
            # GTSAM's linear.error differences are (mig._iterate).
            drop = 0.5 * chi_square - 0.5 * self.predicted_chi_square(np.where(good[:, None], delta, 0.0), rows, starts)
            in_sigmas = np.sqrt(np.maximum(0.0, 2.0 * drop))
            negligible = good & ((step <= s.step_tolerance) | (in_sigmas <= SIGMA_TOLERANCE))
            x[points[negligible]] += delta[negligible]  # not evaluated there: finish() steps to first order
            trial, trial_delta = points[good & ~negligible], delta[good & ~negligible]
            accepted = []
            for _ in range(MAX_HALVINGS):
                if not len(trial):
                    break
                candidate = x[trial] + trial_delta
                survivors = self.evaluate(frames, candidate, trial)
                self.current[trial] = False
                keep = np.isin(trial, survivors)
                trial, trial_delta, candidate = trial[keep], trial_delta[keep], candidate[keep]
                if not len(trial):
                    break
                candidate_error = 0.5 * self.chi_square(trial)
                accept = candidate_error <= error[trial] * (1.0 + ERROR_NOISE) + ERROR_NOISE
                x[trial[accept]] = candidate[accept]
                self.current[trial[accept]] = True
                error[trial[accept]] = candidate_error[accept]
                accepted.append(trial[accept])
                trial, trial_delta = trial[~accept], 0.5 * trial_delta[~accept]
            stalled[trial] = True
            points = np.sort(np.concatenate(accepted)) if accepted else points[:0]
            points = self.alive(points)

    # -- the solution's covariance and diagnostics (mig.geoposition after the iteration) ----------
    def finish(self, frames: _Frames, x: NDArray[np.float64], points: NDArray[np.intp], out: NDArray[np.void],
               rows_out: NDArray[np.void]) -> None:
        """Covariance, CE90/LE90 and statistics of `points` at their solutions `x[points]` (ENU of
        `frames`), from the last linearisation (points whose last trial step was rejected are
        evaluated again); C^g is reported in the ENU frame at the solution."""
        s, crs = self.settings, self.settings.crs
        stale = points[~self.current[points]]
        if len(stale):
            self.evaluate(frames, x[stale], stale)
        points = self.alive(points)
        if not len(points):
            return
        start_index = frames.index(points)
        ecef = transform(frames.frames.to_crs(x[points], crs, start_index), crs, ECEF)
        at = LocalFrames(ecef)
        # The solution's frame origin is its ECEF point after a round trip through geodetic
        # coordinates (~1e-7 m with PROJ), where mig.geoposition evaluates: step there.
        self.advance(points, frames.frames.from_ecef(at.origin_ecef, start_index) - self.linearised_at[points])
        # d(start ENU)/d(solution ENU) = R_start R_solution': B at the solution is B M, so
        # C^g there is M' C^g M; eigenvalues, steps and statistics do not depend on the frame.
        to_solution = frames.frames.rotation[start_index] @ np.swapaxes(at.rotation, 1, 2)
        normal, gradient, chi_square, rows, starts = self.normal_equations(points)
        inverse, solvable = inverse_3x3(normal)
        # mig._check_geometry's test lambda_max <= max_condition lambda_min needs the eigenvalues
        # only where tr^3 / (4 det) -- a bound on the condition number, as lambda_max <= tr and
        # lambda_min >= det / (lambda_mid lambda_max) >= 4 det / tr^2 -- does not settle it.
        trace, det = np.trace(normal, axis1=1, axis2=2), _det_3x3(normal)
        unsure = np.nonzero(~solvable | ~(trace**3 <= 4.0 * det * s.max_condition))[0]
        eigenvalues = np.ones((len(points), 3))
        eigenvalues[unsure] = np.linalg.eigvalsh(np.where(solvable[unsure, None, None], normal[unsure], np.eye(3)))
        degenerate = ~solvable | (eigenvalues[:, 0] <= 0) | (eigenvalues[:, -1] > s.max_condition * eigenvalues[:, 0])
        for k in np.nonzero(degenerate)[0]:  # mig._check_geometry's message
            directions = ray_directions(self.partials[rows[starts[k]:starts[k + 1]]])
            spread = np.degrees(np.arccos(np.clip(np.abs(directions @ directions[0]), 0.0, 1.0))).max()
            lam = eigenvalues[k]
            self.failures.add([points[k]], DegenerateGeometryError,
                              f"the {len(directions)} rays are (nearly) parallel (largest angle to the first ray "
                              f"{spread:.3g} deg): B'WB has condition number "
                              f"{lam[-1] / max(lam[0], np.finfo(float).tiny):.3g} > {s.max_condition:.3g}")
        if degenerate.any():
            points = points[~degenerate]
            if not len(points):
                return
            normal, gradient, chi_square, rows, starts = self.normal_equations(points)
            inverse, ecef, to_solution = inverse[~degenerate], ecef[~degenerate], to_solution[~degenerate]
            at = LocalFrames(ecef)
        point, jacobian = at.point_and_jacobian(np.zeros((len(points), 3)), crs)
        covariance, step, in_sigmas, covariance_enu, covariance_crs = (
            batch_compiled.point_covariances if compiled.enabled() else point_covariances
        )(inverse, gradient, normal, to_solution, jacobian)

        n_images = np.diff(starts)
        owner = np.repeat(np.arange(len(points)), n_images)
        if compiled.enabled():
            residuals, image_covariance, explained, standardized = batch_compiled.solution_rows(
                self.linearisation, rows, starts, covariance)
        else:
            residuals = -self.residual[rows]
            image_covariance = self.covariance[rows]
            b = self.partials[rows]
            explained = b @ covariance[owner] @ np.swapaxes(b, 1, 2)  # B_i C^g B_i'
            variance = np.diagonal(image_covariance - explained, axis1=1, axis2=2)
            floor = 1e-15 * np.diagonal(image_covariance, axis1=1, axis2=2)
            standardized = residuals / np.sqrt(np.maximum(variance, floor))
        statistics = snooping.block_statistics(residuals, image_covariance, explained)
        worst_statistic = np.maximum.reduceat(statistics.statistic, starts[:-1])
        is_worst = statistics.statistic == worst_statistic[owner]
        worst = np.minimum.reduceat(np.where(is_worst, np.arange(len(rows)), len(rows)), starts[:-1])

        horizontal = covariance_enu[:, :2, :2]
        dof = 2 * n_images - 3
        whole = len(points) == self.n  # then write the records in place, not gathered and scattered back
        o = out if whole else _raw(out)[points].view(POINT_DTYPE)
        o["point"] = point
        o["point_ecef"] = ecef
        o["point_geodetic"] = at.origin_lonlath
        o["covariance"] = covariance_crs
        o["covariance_enu"] = covariance_enu
        o["sigmas_enu"] = np.sqrt(np.diagonal(covariance_enu, axis1=1, axis2=2))
        o["ce90"] = accuracy.ce90_many(horizontal)
        o["ce90_circular"] = accuracy.CE90_CIRCULAR_FACTOR * np.sqrt(0.5 * np.trace(horizontal, axis1=1, axis2=2))
        o["le90"] = accuracy.LE90_FACTOR * np.sqrt(covariance_enu[:, 2, 2])
        o["chi_square"] = chi_square
        o["dof"] = dof
        o["reference_variance"] = chi_square / dof
        o["reference_variance_p_value"] = special.gammaincc(0.5 * dof, 0.5 * chi_square)
        o["converged"] = (step <= s.step_tolerance) | (in_sigmas <= SIGMA_TOLERANCE)
        o["remaining_correction"] = step
        o["worst_observation"] = rows[worst]  # chunk rows here; assemble() maps them to input rows
        o["worst_statistic"] = statistics.statistic[worst]
        o["worst_p_value"] = statistics.p_value[worst]
        o["identifiable"] = dof > 2
        if not whole:
            _raw(out)[points] = _raw(o)
        r = rows_out if whole else _raw(rows_out)[rows].view(OBSERVATION_DTYPE)
        r["residual"] = residuals
        r["standardized_residual"] = standardized
        r["statistic"] = statistics.statistic
        r["statistic_dof"] = statistics.dof
        r["p_value"] = statistics.p_value
        r["redundancy"] = statistics.redundancy
        if not whole:
            _raw(rows_out)[rows] = _raw(r)

    def solve(self, out: NDArray[np.void] | None = None, rows_out: NDArray[np.void] | None = None
              ) -> tuple[NDArray[np.void], NDArray[np.void], dict[int, str]]:
        """Points (POINT_DTYPE, in `out` when given: zeros of length n), rows (OBSERVATION_DTYPE,
        chunk order, in `rows_out` when given: zeros) and errors of the chunk."""
        self.check_inputs()
        out = np.zeros(self.n, POINT_DTYPE) if out is None else out
        out["n_images"] = self.chunk.n_images
        out["worst_observation"] = -1
        rows_out = np.zeros(len(self.row_point), OBSERVATION_DTYPE) if rows_out is None else rows_out
        rows_out["point"] = self.chunk.first + self.row_point
        rows_out["image"] = self.chunk.image_index
        start = np.full((self.n, 3), np.nan)
        method = np.zeros(self.n, dtype=np.intp)
        x = np.zeros((self.n, 3))
        iterations = np.zeros(self.n, dtype=np.intp)
        stalled = np.zeros(self.n, dtype=bool)
        points = np.nonzero(self.failures.alive)[0]
        if len(points):
            self.initial_points(points, start, method)
        points = np.nonzero(self.failures.alive)[0]
        if len(points):
            frames = _Frames(LocalFrames.at(start[points], self.settings.crs), points, self.n)
            self.iterate(frames, x, iterations, stalled)
            points = np.nonzero(self.failures.alive)[0]
            if len(points):
                self.finish(frames, x, points, out, rows_out)
        out["initial_point"] = start
        out["initial_method"] = np.array(INITIAL_METHODS)[method]
        out["iterations"] = iterations
        out["stalled"] = stalled
        out["status"] = self.failures.status
        failed = ~self.failures.alive
        for name in POINT_DTYPE.names:
            if out.dtype[name].base.kind == "f":
                out[name][failed] = np.nan
        out["converged"][failed] = False
        out["worst_observation"][failed] = -1
        rows_failed = failed[self.row_point]
        for name in ("residual", "standardized_residual", "statistic", "p_value", "redundancy"):
            rows_out[name][rows_failed] = np.nan
        return out, rows_out, self.failures.messages


#: Columns of a row's packed linearisation (_ChunkSolver.linearisation): g(X) - x, B (ENU, row
#: major), W^-1, and the whitened residual and partials L^-1 (g(X) - x), L^-1 B with L L' = W^-1.
_RESIDUAL, _PARTIALS, _COVARIANCE = slice(0, 2), slice(2, 8), slice(8, 12)
_WHITENED_RESIDUAL, _WHITENED_PARTIALS = slice(12, 14), slice(14, 20)
_PACKED = 20

#: The upper triangle (i <= j) of a 3x3 matrix, and where each of its 9 entries is in that list.
_UPPER_I, _UPPER_J = np.triu_indices(3)
_SYMMETRIC = np.array([[0, 1, 2], [1, 3, 4], [2, 4, 5]]).reshape(-1)


def _screen_inputs(measurements: NDArray[np.float64], covariances: NDArray[np.float64]) -> tuple[NDArray[np.bool_], ...]:
    """Rows with finite measurements, with finite covariances, and those whose covariance may
    not be symmetric positive semidefinite (asymmetric, a negative variance, |rho| >= 1; a zero
    C_m, as in the reference testbed, is valid and not flagged)."""
    finite = np.all(np.isfinite(measurements), axis=1)
    finite_cov = np.all(np.isfinite(covariances), axis=(1, 2))
    safe = np.where(finite_cov[:, None, None], covariances, 0.0)
    c11, c22, c12, c21 = safe[:, 0, 0], safe[:, 1, 1], safe[:, 0, 1], safe[:, 1, 0]
    scale = np.maximum(np.maximum(np.abs(c11), np.abs(c22)), np.maximum(np.abs(c12), np.abs(c21)))
    scale = np.maximum(scale, np.finfo(float).tiny)
    suspicious = finite_cov & (
        (np.abs(c12 - c21) > 1e-12 * scale) | (c11 < 0) | (c22 < 0)
        | ((c12 != 0) & (c12 * c21 >= (1 - 1e-9) * c11 * c22))
    )
    return finite, finite_cov, suspicious


def _segment_median(values: NDArray[np.float64], owner: NDArray[np.intp]) -> NDArray[np.float64]:
    """The median of `values` over each run of equal `owner`, broadcast back to the rows."""
    starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
    counts = np.diff(np.r_[starts, len(owner)])
    lowest, highest = np.minimum.reduceat(values, starts), np.maximum.reduceat(values, starts)
    median = lowest.copy()
    for k in np.nonzero(lowest != highest)[0]:  # sensors that disagree on the reference height
        median[k] = np.median(values[starts[k]:starts[k] + counts[k]])
    return np.repeat(median, counts)


def _hourglass(upper: NDArray[np.float64], lower: NDArray[np.float64], starts: NDArray[np.intp], crs: CRS):
    """:func:`gtsam_mig.estimation.hourglass.hourglass` of bundles of >= 4 rays (in `crs`): points (N, 3) in
    `crs` and which bundles it settled (the others, refused by Hourglassing, are NaN)."""
    counts = np.diff(starts)
    owner = np.repeat(np.arange(len(counts)), counts)
    frames = LocalFrames.at(np.add.reduceat(0.5 * (upper + lower), starts[:-1], axis=0) / counts[:, None], crs)
    up, low = frames.from_crs(upper, crs, owner), frames.from_crs(lower, crs, owner)
    local, done = sweep_many(up, low, starts)
    for k in np.nonzero(~done)[0]:
        try:
            local[k] = sweep(up[starts[k]:starts[k + 1]], low[starts[k]:starts[k + 1]]).point
            done[k] = True
        except GeometryError:
            pass
    out = np.full((len(counts), 3), np.nan)
    if done.any():
        out[done] = frames.to_crs(local[done], crs, np.nonzero(done)[0])
    return out, done


class _Frames:
    """LocalFrames for a subset of a chunk's points, addressed by the points' chunk indices."""

    def __init__(self, frames: LocalFrames, points: NDArray[np.intp], n: int):
        self.frames = frames
        self._index = np.full(n, -1)
        self._index[points] = np.arange(len(points))

    def index(self, points: NDArray[np.intp]) -> NDArray[np.intp]:
        return self._index[points]


def solve_chunk(sensors: Sequence[SensorModel], chunk: Chunk, settings: BatchSettings, out: NDArray[np.void] | None = None,
                rows_out: NDArray[np.void] | None = None):
    """Geoposition one chunk: (points (n,) POINT_DTYPE -- `out` when given --, rows in chunk
    order -- `rows_out` when given --, errors by local index); `out` and `rows_out` must be zeros."""
    return _ChunkSolver(sensors, chunk, settings).solve(out, rows_out)


def _cholesky_3x3(a: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Lower Cholesky factors of symmetric 3x3 matrices (n, 3, 3) in closed form, and which are
    positive definite (the others get an identity factor)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        l11 = np.sqrt(a[:, 0, 0])
        l21 = a[:, 1, 0] / l11
        l31 = a[:, 2, 0] / l11
        l22 = np.sqrt(a[:, 1, 1] - l21**2)
        l32 = (a[:, 2, 1] - l31 * l21) / l22
        l33 = np.sqrt(a[:, 2, 2] - l31**2 - l32**2)
    lower = np.zeros_like(a)
    lower[:, 0, 0], lower[:, 1, 0], lower[:, 2, 0] = l11, l21, l31
    lower[:, 1, 1], lower[:, 2, 1], lower[:, 2, 2] = l22, l32, l33
    ok = np.all(np.isfinite(lower), axis=(1, 2)) & (l11 > 0) & (l22 > 0) & (l33 > 0)
    lower[~ok] = np.eye(3)
    return lower, ok


def solve_3x3(normal: NDArray[np.float64], rhs: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Solve N Delta = rhs for n symmetric positive definite 3x3 systems by Cholesky (eq 4)."""
    if compiled.enabled():
        return batch_compiled.solve_3x3(normal, rhs)
    lower, ok = _cholesky_3x3(normal)
    y = np.empty_like(rhs)
    y[:, 0] = rhs[:, 0] / lower[:, 0, 0]
    y[:, 1] = (rhs[:, 1] - lower[:, 1, 0] * y[:, 0]) / lower[:, 1, 1]
    y[:, 2] = (rhs[:, 2] - lower[:, 2, 0] * y[:, 0] - lower[:, 2, 1] * y[:, 1]) / lower[:, 2, 2]
    x = np.empty_like(rhs)
    x[:, 2] = y[:, 2] / lower[:, 2, 2]
    x[:, 1] = (y[:, 1] - lower[:, 2, 1] * x[:, 2]) / lower[:, 1, 1]
    x[:, 0] = (y[:, 0] - lower[:, 1, 0] * x[:, 1] - lower[:, 2, 0] * x[:, 2]) / lower[:, 0, 0]
    return x, ok


def point_covariances(inverse: NDArray[np.float64], gradient: NDArray[np.float64], normal: NDArray[np.float64],
                      to_solution: NDArray[np.float64], jacobian: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
    """From N^-1 in the start's ENU frame: C^g there (eq 6, symmetrised), the remaining step
    |Delta| = |C^g B'W f| and sqrt(Delta' N Delta), C^g = M' C M in the solution's ENU frame
    (M = `to_solution`) and J C^g J' in the result's CRS (J = `jacobian`, d(CRS)/d(ENU))."""
    covariance = 0.5 * (inverse + np.swapaxes(inverse, 1, 2))
    remaining = np.einsum("nij,nj->ni", covariance, gradient)
    step = np.linalg.norm(remaining, axis=1)
    in_sigmas = np.sqrt(np.maximum(0.0, np.einsum("ni,nij,nj->n", remaining, normal, remaining)))
    covariance_enu = np.swapaxes(to_solution, 1, 2) @ covariance @ to_solution
    covariance_enu = 0.5 * (covariance_enu + np.swapaxes(covariance_enu, 1, 2))
    return covariance, step, in_sigmas, covariance_enu, jacobian @ covariance_enu @ np.swapaxes(jacobian, 1, 2)


def _det_3x3(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Determinants of (n, 3, 3) matrices by cofactors (LAPACK's LU per matrix costs ~10x)."""
    return (a[:, 0, 0] * (a[:, 1, 1] * a[:, 2, 2] - a[:, 1, 2] * a[:, 2, 1])
            - a[:, 0, 1] * (a[:, 1, 0] * a[:, 2, 2] - a[:, 1, 2] * a[:, 2, 0])
            + a[:, 0, 2] * (a[:, 1, 0] * a[:, 2, 1] - a[:, 1, 1] * a[:, 2, 0]))


def inverse_3x3(normal: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """(B'WB)^-1 = L^-T L^-1 of n symmetric positive definite 3x3 matrices (eq 6)."""
    if compiled.enabled():
        return batch_compiled.inverse_3x3(normal)
    lower, ok = _cholesky_3x3(normal)
    inv = np.zeros_like(lower)
    inv[:, 0, 0] = 1.0 / lower[:, 0, 0]
    inv[:, 1, 1] = 1.0 / lower[:, 1, 1]
    inv[:, 2, 2] = 1.0 / lower[:, 2, 2]
    inv[:, 1, 0] = -lower[:, 1, 0] * inv[:, 0, 0] * inv[:, 1, 1]
    inv[:, 2, 1] = -lower[:, 2, 1] * inv[:, 1, 1] * inv[:, 2, 2]
    inv[:, 2, 0] = -(lower[:, 2, 0] * inv[:, 0, 0] + lower[:, 2, 1] * inv[:, 1, 0]) * inv[:, 2, 2]
    return np.swapaxes(inv, 1, 2) @ inv, ok

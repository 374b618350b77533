"""One chunk of a batch: the MIG iteration of every point in it at once.

:class:`_ChunkSolver` does for all points of a chunk what :func:`gtsam_mig.estimation.mig.geoposition`
does for one, from a start of its own (the least-squares intersection of rays that are tangents
at one height, :func:`_ray_ends`, for any number of images: mig's Hourglass point for four or
more leads to the same solution, tests/test_batch.py), the damped Gauss-Newton iteration in the
ENU frame of the start, the convergence test, and the covariance C^g = (B' W B)^-1 (eq 6) with
the data-snooping statistics of every row, taken from the last linearisation moved to the
reported point to first order. Each sensor is evaluated once
per iteration for all the rows it sees; a point that fails gets its own status and message.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property, partial
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS
from scipy import special

from gtsam_mig.estimation import accuracy, snooping
from gtsam_mig.estimation.batch import kernels
from gtsam_mig.estimation.batch.closed_form import (
    _TRANSPOSED,
    _products_by_column,
    condition_bounded,
    inverse_3x3,
    point_covariances,
    solve_3x3,
)
from gtsam_mig.estimation.batch.layout import RowLayout, evenly_spaced, segment_sums
from gtsam_mig.estimation.batch.results import INITIAL_METHODS, OBSERVATION_DTYPE, POINT_DTYPE, _raw
from gtsam_mig.estimation.mig import ERROR_NOISE, MAX_CONDITION, MAX_HALVINGS, SIGMA_TOLERANCE
from gtsam_mig.geodesy import frames as frames_module
from gtsam_mig.geodesy.bodies import body_of
from gtsam_mig.geodesy.frames import GEODETIC, LocalFrames, from_geocentric, to_geocentric, transform
from gtsam_mig.geometry.rays import DEFAULT_HALF_SEPARATION_M, ray_directions
from gtsam_mig.plumbing import compiled, stacked
from gtsam_mig.plumbing.errors import (
    ConvergenceError,
    CovarianceError,
    DegenerateGeometryError,
    MigError,
    NonFiniteError,
    TooFewImagesError,
)
from gtsam_mig.plumbing.validation import covariance_matrix
from gtsam_mig.sensors.base import Projection, SensorModel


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


class Workspace:
    """Scratch arrays that successive chunks of one batch reuse.

    A chunk's row arrays are tens of MB; allocated afresh for each chunk, every one of their
    pages is zeroed by the kernel on first touch (a tenth of the batch's time at 10^5 points,
    as system time). One workspace serves one chunk at a time: the serial loop of
    :func:`gtsam_mig.estimation.batch.geoposition_many` shares one; Dask tasks each get none.
    """

    def __init__(self) -> None:
        self._buffers: dict[str, NDArray[np.float64]] = {}

    def take(self, name: str, shape: tuple[int, ...]) -> NDArray[np.float64]:
        """An uninitialised float array of `shape`, the same memory for the same `name` each time."""
        size = int(np.prod(shape))
        buffer = self._buffers.get(name)
        if buffer is None or len(buffer) < size:
            buffer = self._buffers[name] = np.empty(size)
        return buffer[:size].reshape(shape)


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


class _Deferred:
    """Failures kept (the calls to :meth:`_Failures.add`), to be recorded later in their order."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def add(self, *call) -> None:
        self.calls.append(call)

    def replay(self, failures: _Failures) -> None:
        for call in self.calls:
            failures.add(*call)


def _guarded(evaluate: Callable[[slice | NDArray[np.intp]], Any], count: int, failures: _Failures,
             point_of: Callable[[NDArray[np.intp]], NDArray[np.intp]], subset: NDArray[np.intp] | None = None,
             ) -> list[tuple[slice | NDArray[np.intp], Any]]:
    """`evaluate` on positions `subset` of `count` (all of them, as ``slice(None)``, when None),
    splitting in halves around positions that raise a MigError.

    A sensor refuses a whole vectorised call for one bad point (outside its domain, a
    non-converging image-to-ground); bisection finds those positions in O(k log m) calls, fails
    their points (``point_of(positions)``) with the sensor's own message, and keeps the results of
    all other positions.
    """
    where = slice(None) if subset is None else subset
    try:
        return [(where, evaluate(where))]
    except MigError as error:
        subset = np.arange(count) if subset is None else subset
        if len(subset) == 1:
            failures.add(point_of(subset), error)
            return []
        half = len(subset) // 2
        return (_guarded(evaluate, count, failures, point_of, subset[:half])
                + _guarded(evaluate, count, failures, point_of, subset[half:]))


class _ChunkSolver:
    """The MIG iteration of :mod:`gtsam_mig.estimation.mig` for all points of one chunk.

    The linearisation of every row lives in chunk-sized arrays, overwritten each time a point is
    evaluated, so that a point's accepted candidate step is also its next linearisation (one
    sensor evaluation per Gauss-Newton iteration, where GTSAM's route needs two).
    """

    def __init__(self, sensors: Sequence[SensorModel], chunk: Chunk, settings: BatchSettings,
                 workspace: Workspace | None = None):
        self.sensors = sensors
        self.workspace = Workspace() if workspace is None else workspace
        self.chunk = chunk
        self.settings = settings
        self.n = len(chunk.n_images)
        self.row_point = np.repeat(np.arange(self.n), chunk.n_images)
        self._all_rows: tuple[NDArray[np.intp], NDArray[np.intp]] | None = None  # rows_of(all points)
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
        self.points_by_sensor = [self.row_point[rows] for rows in self.rows_by_sensor]
        #: The same as slices where evenly spaced (every point seen by the sensor, in order).
        self.sensor_points = [evenly_spaced(points) for points in self.points_by_sensor]
        m = len(self.row_point)
        # The current linearisation of every row (module docstring of observations.py), 20
        # numbers per row (_PACKED). The compiled kernels read a row's 20 numbers together: packed
        # rows (m, 20) in chunk order, storing an evaluation is one scatter. The numpy route's
        # passes read one number of every row: by column (20, m), each a contiguous array (a pass
        # over a strided column of packed rows costs ~7x), and, where every point is seen by the
        # same k images in the same order (the usual block), image-major (layout.RowLayout).
        # (every row is written by evaluate() before it is read)
        #: Where the numpy route stores the rows (chunk order for the compiled kernels' packed rows).
        self.layout = RowLayout(self.n)
        if compiled.enabled():
            self.linearisation = self.workspace.take("linearisation", (m, _PACKED))
            self.residual = self.linearisation[:, _RESIDUAL]                          # g(X) - x
            self.partials = self.linearisation[:, _PARTIALS].reshape(m, 2, 3)         # B in ENU
            self.covariance = self.linearisation[:, _COVARIANCE].reshape(m, 2, 2)     # W^-1 = C_m + A C_p A'
        else:
            self.linearisation = self.workspace.take("linearisation", (_PACKED, m))
            self.layout = RowLayout.of(chunk.n_images, chunk.image_index)
            #: The measurements x (2) and their covariances C_m (4, row major) in stored order, by
            #: column, read by every evaluation (a strided column of the inputs costs ~4x a contiguous one).
            #: Each sensor's rows in stored order, as a slice where evenly spaced (image-major:
            #: one run each), for evaluations of all points.
            self.sensor_slots = [evenly_spaced(self.layout.slots(rows)) for rows in self.rows_by_sensor]
            self.inputs = self.workspace.take("inputs", (6, m))
            k = self.layout.images_per_point
            for first, given in ((0, chunk.measurements), (2, chunk.measurement_covariances.reshape(m, 4))):
                width = given.shape[1]
                target = self.inputs[first:first + width]
                if k is None:
                    np.copyto(target, given.T)
                else:
                    np.copyto(target.reshape(width, k, self.n), given.reshape(self.n, k, width).transpose(2, 1, 0))
            #: Per sensor, the C_m (4, row major) all its rows share (the usual: one per image), else None.
            self.alike_measurement_covariances = []
            for slots in self.sensor_slots:
                given = self.inputs[2:, slots]
                same = given.shape[1] and np.array_equal(given[:, 1:], given[:, :-1])
                self.alike_measurement_covariances.append(given[:, 0].copy() if same else None)
            #: Per sensor (once stored), the W^-1 (4,) all its stored rows share, else None.
            self.shared_covariances: dict[int, NDArray[np.float64] | None] = {}
        #: Where each point's stored linearisation was taken (ENU of the iteration's frame), and
        #: whether that is its current estimate or a first-order step from it (a rejected trial
        #: step leaves it at the trial point).
        self.linearised_at = np.full((self.n, 3), np.nan)
        self.current = np.zeros(self.n, dtype=bool)

    def rows_of(self, points: NDArray[np.intp]) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """The rows of `points` (ascending) and their segment offsets (not to be written to)."""
        if len(points) == self.n:  # all points: every row, the same arrays each time
            if self._all_rows is None:
                self._all_rows = np.arange(len(self.row_point)), np.concatenate([[0], np.cumsum(self.chunk.n_images)])
            return self._all_rows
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
            flags = kernels.screen_inputs(c.measurements, cov)
            finite, finite_cov, suspicious = (flags & 1) == 0, (flags & 2) == 0, (flags & 4) != 0
        else:
            shared = self.alike_measurement_covariances  # one C_m per sensor (the usual): each screened once
            if all(a is not None for a in shared):
                finite, finite_cov, suspicious = _screen_inputs(c.measurements, np.array(shared).reshape(-1, 2, 2),
                                                                c.image_index)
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
        return self.linearise(frames, enu, points)[0]

    def linearise(self, frames: _Frames, enu: NDArray[np.float64], points: NDArray[np.intp],
                  into: tuple[NDArray[np.float64], ...] | None = None,
                  grounds: list[tuple[NDArray[np.float64], NDArray[np.float64]]] | None = None
                  ) -> tuple[NDArray[np.intp], bool]:
        """:meth:`evaluate` (`grounds`: :meth:`_grounds` of `enu` where known), and whether the
        compiled route summed the points' :meth:`normal_equations` (N, B'W f, r'Wr) into `into`
        (arrays by chunk index) in the pass that stored the rows (where every row of every point
        evaluated)."""
        grounds = self._grounds(frames, enu, points) if grounds is None else grounds
        if grounds is None:
            alive = self.failures.alive[points]
            return self.linearise(frames, enu[alive], points[alive], into) if alive.any() else (points[:0], False)
        every = len(points) == self.n  # all points, in order: each row's point is its own position
        if not every:
            position = np.full(self.n, -1)
            position[points] = np.arange(len(points))
        projected = []  # compiled route: each sensor's evaluations, stored once all sensors evaluated
        for j, rows in enumerate(self.rows_by_sensor):
            which = self.points_by_sensor[j]
            if not every:
                which = position[which]
                taken = which >= 0
                rows, which = rows[taken], which[taken]
            if not len(rows):
                continue
            ground, jacobian = grounds[self.frame_of_sensor[j]]

            def project(sub: slice | NDArray[np.intp], sensor=self.sensors[j], ground=ground, which=which,
                        every=every, j=j):
                # all points of the chunk, each seen by the sensor: the points themselves, not a gathered copy
                at = self.sensor_points[j]
                whole = every and isinstance(sub, slice) and isinstance(at, slice) and at == slice(0, len(ground), 1)
                return sensor.project(ground if whole else ground[which[sub]])

            def point_of(sub: NDArray[np.intp], rows=rows) -> NDArray[np.intp]:
                return self.row_point[rows[sub]]

            if compiled.enabled():  # the sensor's failures kept, to be recorded in the order the rows are stored
                raised = _Deferred()
                projected.append((j, rows, which, _guarded(project, len(rows), raised, point_of), raised))
                continue
            for sub, projection in _guarded(project, len(rows), self.failures, point_of):
                if jacobian.ndim == 3:  # by column (9, points), once per evaluation for all its sensors
                    jacobian = np.ascontiguousarray(jacobian.reshape(-1, 9).T)
                    grounds[self.frame_of_sensor[j]] = ground, jacobian
                if every and isinstance(sub, slice):  # all of the sensor's rows
                    slots, at = self.sensor_slots[j], self.sensor_points[j]
                else:
                    slots, at = evenly_spaced(self.layout.slots(rows[sub])), evenly_spaced(which[sub])
                shared = self._store(rows[sub], slots, projection, jacobian[:, at], self.parameter_covariances[j],
                                     self.alike_measurement_covariances[j])
                known = self.shared_covariances.get(j, shared)
                alike = shared is not None and known is not None and np.array_equal(known, shared)
                self.shared_covariances[j] = known if alike else None
        summed = compiled.enabled() and self._store_compiled(projected, grounds, points, into)
        self.linearised_at[points] = enu
        return self.alive(points), summed

    def _store_compiled(self, projected: list, grounds: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
                        points: NDArray[np.intp], into: tuple[NDArray[np.float64], ...] | None) -> bool:
        """Store the sensors' evaluations `projected` (compiled route; :meth:`linearise`): where every
        sensor evaluated all its rows, in one pass over the rows with their points' normal
        equations into `into` where given (kernels.linearise_rows, where each point's rows are in
        the order of their images, as it sums them); else (or where some W^-1 is not positive
        definite) sensor by sensor, each sensor's failures recorded before its refused rows, as
        the sensors were evaluated. Returns whether the normal equations are in `into`."""
        if self._in_image_order and all(not raised.calls for *_, raised in projected):
            by_sensor = [
                (rows, which, *(np.ascontiguousarray(a, dtype=float) for a in (
                    projection.image, projection.ground_partials, projection.sensor_partials)),
                 np.ascontiguousarray(self.parameter_covariances[j], dtype=float),
                 np.ascontiguousarray(grounds[self.frame_of_sensor[j]][1], dtype=float), np.empty(len(rows), dtype=bool))
                for j, rows, which, ((_, projection),), _ in projected]
            summing = into is not None
            into = into if summing else (np.empty((0, 3, 3)), np.empty((0, 3)), np.empty(0))
            definite = True
            for first in range(0, max(len(by_sensor), 1), kernels.GROUP):  # (in the sensors' order)
                group = by_sensor[first:first + kernels.GROUP]
                *arrays, definite_rows = zip(*group, *[kernels.ABSENT_SENSOR] * (kernels.GROUP - len(group)))
                definite &= kernels.linearise_rows(
                    self.linearisation, *arrays, self.chunk.measurements, self.chunk.measurement_covariances,
                    definite_rows, *into, points if summing else points[:0], first == 0)
            if definite:
                return summing
        for j, rows, which, evaluations, raised in projected:
            raised.replay(self.failures)
            jacobian = grounds[self.frame_of_sensor[j]][1]
            for sub, projection in evaluations:
                definite = kernels.store_rows(
                    self.linearisation, rows[sub], projection.image, self.chunk.measurements,
                    projection.ground_partials, jacobian, which[sub], projection.sensor_partials,
                    self.parameter_covariances[j], self.chunk.measurement_covariances)
                self._refuse_indefinite(rows[sub][~definite], self.covariance[rows[sub][~definite]])
        return False

    @cached_property
    def _in_image_order(self) -> bool:
        """Whether each point's rows come in the order of their images (kernels.linearise_rows)."""
        index, point = self.chunk.image_index, self.row_point
        return not np.any((index[1:] < index[:-1]) & (point[1:] == point[:-1]))

    def advance(self, points: NDArray[np.intp], shift: NDArray[np.float64]):
        """Move the stored linearisation of `points` by `shift` (ENU, m) to first order,
        r <- r + B shift (compiled route; the numpy one is :meth:`_move`): for shifts below
        the convergence tolerance the second-order remainder is far below the rounding of what
        finish() reports. Returns :meth:`normal_equations` there, summed in the same pass."""
        rows, starts = self.rows_of(points)
        return (*kernels.moved_normal_equations(self.linearisation, rows, starts, shift), rows, starts)

    def _store(self, rows: NDArray[np.intp], slots: slice | NDArray[np.intp], projection: Projection,
               jacobian: NDArray[np.float64], parameter_covariance: NDArray[np.float64],
               alike_measurement_covariance: NDArray[np.float64] | None = None) -> NDArray[np.float64] | None:
        """Keep the linearisation of `rows` (at `slots` of the stored columns, :meth:`RowLayout.slots`) from
        their sensor's `projection` and d(sensor CRS)/d(ENU) `jacobian` (their points', by column
        (9, rows), row major) (numpy route, by column): g(X) - x, B = (dg/d(sensor CRS)) `jacobian`,
        W^-1 = C_m + A C_p A' and the whitened form, W_i = L^-T L^-1 with L L' = W_i^-1
        (observations.cholesky_2x2), applied elementwise. Rows whose columns are one run (an
        image's rows of an image-major layout) are written in place, others scattered once.
        `alike_measurement_covariance`: the C_m (4,) every row shares, if it does. Returns the
        W^-1 (4,) every row got where it is one, else None."""
        in_place = isinstance(slots, slice)
        block = self.linearisation[:, slots] if in_place else np.empty((_PACKED, len(rows)))
        measured, measurement_covariance = self.inputs[:2, slots], self.inputs[2:, slots]
        for k in range(2):
            np.subtract(projection.image[:, k], measured[k], out=block[k])
        g = np.ascontiguousarray(projection.ground_partials.reshape(-1, 6).T)  # by column: each is read 3 times
        _products_by_column(g, jacobian, 2, 3, out=block[_PARTIALS])  # B = (dg/d(sensor CRS)) jacobian
        a = projection.sensor_partials
        folded = None
        if a.shape[2]:  # A C_p A', with C_p applied as one matrix product
            # one A for all rows (image offsets): A C_p A' once (each row against the next: a broadcast
            # comparison with the first costs ~6x)
            if len(a) > 1 and np.array_equal(a[1:], a[:-1]):
                a = a[:1]
            ac = np.einsum("mik,kl->mil", a, parameter_covariance)  # not BLAS: see rpc.py
            folded = stacked.matmul(ac, np.swapaxes(a, 1, 2)).reshape(-1, 4)
        if alike_measurement_covariance is not None and (folded is None or len(folded) == 1):
            # one W^-1 for all rows: its factor once, the same numbers as row by row
            alike = alike_measurement_covariance if folded is None else alike_measurement_covariance + folded[0]
            block[_COVARIANCE] = alike[:, None]
            s11, s21, s22 = alike[0], alike[2], alike[3]
        else:
            alike = None
            if folded is None:
                block[_COVARIANCE] = measurement_covariance
            else:
                for entry in range(4):
                    np.add(measurement_covariance[entry], folded[:, entry], out=block[8 + entry])
            s11, s21, s22 = block[8], block[10], block[11]
        with np.errstate(divide="ignore", invalid="ignore"):
            a = np.sqrt(s11)
            b = s21 / a
            c2 = s22 - b * b
        definite = (s11 > 0) & (c2 > 1e-12 * np.abs(s22))
        if not np.all(definite):
            definite = np.broadcast_to(definite, (len(rows),))
            self._refuse_indefinite(rows[~definite], block[_COVARIANCE].T.reshape(-1, 2, 2)[~definite])
            a, b, c2 = np.where(definite, a, np.inf), np.where(definite, b, 0.0), np.where(definite, c2, np.inf)
        inv_a, inv_c = 1.0 / a, 1.0 / np.sqrt(c2)
        first = np.multiply(block[0], inv_a, out=block[12])
        np.multiply(block[1] - b * first, inv_c, out=block[13])
        for k in range(3):  # column by column: broadcasting over a block's 3 columns costs ~2x
            first_row = np.multiply(block[2 + k], inv_a, out=block[14 + k])
            np.multiply(block[5 + k] - b * first_row, inv_c, out=block[17 + k])
        if not in_place:
            self.linearisation[:, slots] = block
        return alike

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

            _guarded(convert, len(points), self.failures, lambda sub: points[sub])
            return None

    def predicted_chi_square(self, delta: NDArray[np.float64], points: NDArray[np.intp], rows: NDArray[np.intp],
                             starts: NDArray[np.intp]) -> NDArray[np.float64]:
        """Per point: the linearised cost sum |L^-1 (B Delta + g(X) - x)|^2 after the step Delta
        (numpy route; the compiled one fuses it into kernels.gauss_newton_steps)."""
        w = self.layout.by_image(self.layout.gathered(self.linearisation[_WHITENED_RESIDUAL.start:], points, rows))
        after = _products_by_column(w[2:], [self.layout.per_row(delta[:, k], starts) for k in range(3)], 2, 1)
        after += w[:2]
        return self.layout.point_sums((after[0] ** 2 + after[1] ** 2).reshape(-1), starts)

    def normal_equations(self, points: NDArray[np.intp]):
        """Per point: N = sum B'WB (eq 4, 7), B'W f, sum r'Wr; and the rows and their offsets."""
        rows, starts = self.rows_of(points)
        if compiled.enabled():
            return (*kernels.normal_equations(self.linearisation, rows, starts), rows, starts)
        terms = _normal_terms(self.layout.gathered(self.linearisation[_WHITENED_RESIDUAL.start:], points, rows))
        return (*_normal_matrices(self.layout.point_sums(terms, starts)), rows, starts)

    def _move(self, columns: NDArray[np.float64], shift: NDArray[np.float64], starts: NDArray[np.intp]) -> None:
        """Move the linearisation (_PACKED, ...) of some points' rows (:meth:`RowLayout.block`) in place by
        their `shift` to first order, r <- r + B shift (numpy route; the compiled one is
        :meth:`advance`)."""
        step = [self.layout.per_row(shift[:, k], starts) for k in range(3)]
        for residual, partials in ((_RESIDUAL, _PARTIALS), (_WHITENED_RESIDUAL, _WHITENED_PARTIALS)):
            columns[residual] += _products_by_column(columns[partials], step, 2, 1)  # r <- r + B step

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
        every = len(points) == self.n
        if not every:
            chosen = np.zeros(self.n, dtype=bool)
            chosen[points] = True
        groups = []  # (sensor, the rows it sees, their middle height): one per sensor and height
        references = [s.reference_height for s in self.sensors]
        if all(h == references[0] for h in references):  # the usual: every row's median is that height
            for j, sensor_rows in enumerate(self.rows_by_sensor):
                mine = sensor_rows if every else sensor_rows[chosen[self.row_point[sensor_rows]]]
                if len(mine):
                    groups.append((j, mine, float(references[0])))
        else:
            rows, _ = self.rows_of(points)
            reference = np.array(references)[c.image_index[rows]]
            middle = np.zeros(len(c.image_index))
            middle[rows] = _segment_median(reference, self.row_point[rows])
            for j, sensor_rows in enumerate(self.rows_by_sensor):
                mine = sensor_rows if every else sensor_rows[chosen[self.row_point[sensor_rows]]]
                heights = middle[mine]
                same = len(mine) and np.all(heights == heights[0])
                for h in (heights[:1] if same else np.unique(heights)):
                    groups.append((j, mine if same else mine[heights == h], float(h)))
        # The rays as their tangent lines in ECEF for the compiled loops (rows, 6: kernels.ray_lines);
        # their points and directions by coordinate in the numpy route's stored order (2, 3, rows;
        # :meth:`RowLayout.slots`). Every row of an alive point is set below.
        m, body = len(c.image_index), body_of(crs)
        ends = self.workspace.take("ends", (m, 6) if compiled.enabled() else (2, 3, m))
        for j, local, h in groups:

            def rays(sub: slice | NDArray[np.intp], sensor=self.sensors[j], local=local, h=h) -> None:
                ground, partials = sensor.image_to_ground_many_with_partials(c.measurements[local[sub]], h)
                if compiled.enabled() and sensor.crs == body_of(sensor.crs).geodetic:
                    flat = kernels.ray_lines(ends, local[sub], ground, partials, np.empty((0, 3)),
                                             DEFAULT_HALF_SEPARATION_M, body.semi_major_m, body.eccentricity_squared)
                    if flat >= 0:
                        raise _horizontal_ray(ground[flat])
                    return
                point, step = _ray_ends(ground, partials, sensor.crs)
                if compiled.enabled():
                    kernels.ray_lines(ends, local[sub], point, partials, step, DEFAULT_HALF_SEPARATION_M,
                                      body.semi_major_m, body.eccentricity_squared)
                else:
                    slots = evenly_spaced(self.layout.slots(local[sub]))
                    ends[0][:, slots], ends[1][:, slots] = point.T, step.T

            _guarded(rays, len(local), self.failures, lambda sub, local=local: self.row_point[local[sub]])
        points = self.alive(points)
        if not len(points):
            return
        rows, starts = self.rows_of(points)
        settled = fused = None
        if compiled.enabled():
            ecef, normal, settled, *fused = kernels.ray_starts(ends, rows, starts, 1e10, body.semi_major_m,
                                                               body.eccentricity_squared)
        else:
            ecef, normal = np.empty((len(points), 3)), np.empty((9, len(points))).T.reshape(-1, 3, 3)  # N by entry
            columns = self.layout.gathered(ends.reshape(6, -1), points, rows)  # all points': in place
            for block, block_starts in self.layout.blocks(starts):
                view = self.layout.block(columns, block, starts)
                ecef[block], normal[block] = _ray_intersections(view[:3], view[3:], block_starts, body,
                                                                self.layout.image_major)
        parallel = _parallel(normal, settled)
        start[points[parallel]] = np.nan
        if not parallel.all():
            if fused is not None and crs == body.geodetic and fused[0][~parallel].all():
                self._fused_start(points, parallel, start, fused, body)
            else:
                start[points[~parallel]] = from_geocentric(ecef[~parallel], body, crs)
        method[points] = INITIAL_METHODS.index("ray intersection")
        rays = np.diff(starts)
        for k in np.nonzero(parallel)[0]:
            self.failures.add([points[k]], DegenerateGeometryError,
                              f"the {rays[k]} rays are (nearly) parallel: the ray-intersection normal matrix is singular")

    #: The compiled start's frames of the points it started, and their first evaluation's
    #: :meth:`_grounds` (None: not known), for solve() and iterate() (:meth:`_fused_start`).
    start_frames: _Frames | None = None
    start_grounds: list[tuple[NDArray[np.float64], NDArray[np.float64]]] | None = None

    def _fused_start(self, points: NDArray[np.intp], parallel: NDArray[np.bool_], start: NDArray[np.float64],
                     fused: list[NDArray[np.float64]], body) -> None:
        """Take what kernels.ray_starts made of the start of each non-`parallel` bundle of `points`
        (all of them converted in closed form): the start in the body's geodetic coordinates, its
        frames and, where those are the only sensor frame and none is near a pole, the first
        evaluation's points and Jacobians (the numbers of the routes they replace, without them)."""
        _, geodetic, lonlath, origin, rotation, evaluated, ground, jacobian = fused  # all converted
        kept = ~parallel
        if not parallel.any():  # the usual: every bundle's, not gathered copies
            started = points
        else:
            started = points[kept]
            geodetic, lonlath, origin, rotation, evaluated, ground, jacobian = (
                a[kept] for a in (geodetic, lonlath, origin, rotation, evaluated, ground, jacobian))
        start[started] = geodetic
        self.start_frames = _Frames(LocalFrames.of(lonlath, origin, rotation, body), started, self.n)
        if self.frames_used == [body.geodetic] and evaluated.all():
            self.start_grounds = [(ground, jacobian)]

    # -- the iteration (mig._iterate) -----------------------------------------------------------
    def iterate(self, frames: _Frames, x: NDArray[np.float64], iterations: NDArray[np.intp], stalled: NDArray[np.bool_]) -> None:
        """X <- X + Delta (eq 4) until Delta is negligible, halving steps that increase the error."""
        s = self.settings
        points = np.nonzero(self.failures.alive)[0]
        # The normal equations of each point's stored linearisation, formed once after each
        # evaluation: their sum r'Wr is the error that accepts or rejects the step, and an
        # accepted point's next step starts from them (one pass over the rows, not two; the
        # compiled route sums them where it stores the rows, into these arrays).
        normals, gradients, chi_squares = np.zeros((self.n, 3, 3)), np.zeros((self.n, 3)), np.zeros(self.n)
        if not compiled.enabled():  # by entry, as the numpy closed forms read them (_normal_matrices)
            normals, gradients = np.zeros((9, self.n)).T.reshape(-1, 3, 3), np.zeros((3, self.n)).T
        into = normals, gradients, chi_squares
        grounds = self.start_grounds  # at the start (x is 0), where the compiled start evaluated them
        if grounds is not None and (frames is not self.start_frames or len(grounds[0][0]) != len(points)):
            grounds = None
        points, summed = self.linearise(frames, x[points], points, into, grounds)
        self.current[points] = True

        def linearised(evaluated: NDArray[np.intp], summed: bool) -> None:
            if not summed:
                normals[evaluated], gradients[evaluated], chi_squares[evaluated] = self.normal_equations(evaluated)[:3]

        def of(values: NDArray[np.float64], points: NDArray[np.intp]) -> NDArray[np.float64]:
            """`values` of `points` (ascending): themselves for all points."""
            return values if len(points) == self.n else values[points]

        linearised(points, summed)
        error = np.zeros(self.n)
        error[points] = 0.5 * chi_squares[points]
        while len(points):
            points = points[iterations[points] < s.max_iterations]
            if not len(points):
                return
            iterations[points] += 1
            delta, kind, trials = self.steps(points, of(normals, points), of(gradients, points),
                                             of(chi_squares, points), frames, x)
            self.failures.add(points[kind == _SINGULAR], DegenerateGeometryError,
                              "the normal equations B'WB are singular: the rays are (nearly) parallel")
            for k in np.nonzero(kind == _NOT_FINITE)[0]:
                self.failures.add([points[k]], ConvergenceError,
                                  f"the Gauss-Newton step is not finite at iteration {iterations[points[k]]}")
            negligible, trying = kind == _NEGLIGIBLE, kind == _TRIAL
            # not evaluated there: finish() steps to first order
            if len(points) == self.n and negligible.all():
                x += delta
            else:
                x[points[negligible]] += delta[negligible]
            trial, trial_delta = points[trying], delta[trying]
            accepted = []
            for _ in range(MAX_HALVINGS):
                if not len(trial):
                    break
                # the first candidates where steps() made them (with their grounds where it could)
                candidate, grounds = (x[trial] + trial_delta, None) if trials is None else trials
                trials = None
                survivors, summed = self.linearise(frames, candidate, trial, into, grounds)
                self.current[trial] = False
                if len(survivors) < len(trial):  # (survivors are some of trial: else all of them)
                    keep = np.isin(trial, survivors)
                    trial, trial_delta, candidate = trial[keep], trial_delta[keep], candidate[keep]
                if not len(trial):
                    break
                linearised(trial, summed)
                candidate_error = 0.5 * of(chi_squares, trial)
                accept = candidate_error <= of(error, trial) * (1.0 + ERROR_NOISE) + ERROR_NOISE
                if accept.all():  # the usual: no gathered copies
                    taken, moved, moved_error = trial, candidate, candidate_error
                else:
                    taken, moved, moved_error = trial[accept], candidate[accept], candidate_error[accept]
                x[taken] = moved
                self.current[taken] = True
                error[taken] = moved_error
                accepted.append(taken)
                trial, trial_delta = trial[~accept], 0.5 * trial_delta[~accept]
            stalled[trial] = True
            if len(accepted) > 1:
                points = np.sort(np.concatenate(accepted))
            else:  # (each accepted set is ascending)
                points = accepted[0] if accepted else points[:0]
            points = self.alive(points)

    @cached_property
    def _sensors_geodetic(self) -> bool:
        """Whether every sensor takes the body's geodetic coordinates (:meth:`_grounds` in closed form)."""
        return self.frames_used == [body_of(self.settings.crs).geodetic]

    def solution_frames(self, frames: _Frames, x: NDArray[np.float64], points: NDArray[np.intp]):
        """Per point of `points` at its solution `x[points]` (ENU of `frames`): the point in the
        result CRS, geodetic, and ECEF; the shift (start ENU) from where its linearisation was
        taken to there; d(start ENU)/d(solution ENU) = R_start R_solution' (B at the solution is
        B M, so C^g there is M' C^g M; eigenvalues, steps and statistics do not depend on the
        frame); and d(result CRS)/d(solution ENU)."""
        start_index = frames.index(points)
        local, crs = frames.frames, self.settings.crs
        body = local.body
        if compiled.enabled() and crs == body.geodetic:
            mine = slice(None) if len(points) == self.n else points  # all points: theirs, not gathered copies
            *found, away_from_poles = kernels.solution_frames(
                x[mine], local.origin_ecef, local.rotation, start_index, self.linearised_at[mine],
                body.semi_major_m, body.eccentricity_squared)
            if away_from_poles:
                return tuple(found)
        elif crs == body.geodetic:
            found = _solution_frames(x[points], local.origin_ecef, local.rotation, start_index, self.linearised_at[points],
                                     body.semi_major_m, body.eccentricity_squared)
            if found is not None:
                return found
        ecef = to_geocentric(local.to_crs(x[points], crs, start_index), crs, body)
        at = LocalFrames(ecef, body)
        # The solution's frame origin is its ECEF point after a round trip through geodetic
        # coordinates (~1e-7 m with PROJ), where mig.geoposition evaluates: step there.
        shift = local.from_ecef(at.origin_ecef, start_index) - self.linearised_at[points]
        to_solution = local.rotation[start_index] @ np.swapaxes(at.rotation, 1, 2)
        point, jacobian = at.point_and_jacobian(np.zeros((len(points), 3)), crs)
        return point, at.origin_lonlath, ecef, shift, to_solution, jacobian

    def steps(self, points: NDArray[np.intp], normal: NDArray[np.float64], gradient: NDArray[np.float64],
              chi_square: NDArray[np.float64], frames: _Frames | None = None, x: NDArray[np.float64] | None = None):
        """Per point: the Gauss-Newton step Delta = N^-1 B'W f (eq 4) and its kind (_TRIAL,
        _NEGLIGIBLE, _SINGULAR, _NOT_FINITE); and, on the compiled route given the points' `frames`
        and estimates `x` (ENU of them) where the sensors take the body's geodetic coordinates,
        the candidates X + Delta of the points with a step to try and their :meth:`_grounds`
        (None where some is near a pole), else None."""
        s = self.settings
        rows, starts = self.rows_of(points)
        if compiled.enabled() and frames is not None and self._sensors_geodetic:
            local = frames.frames
            body = local.body
            delta, kind, candidate, ground, jacobian, polar = kernels.gauss_newton_trials(
                normal, gradient, chi_square, self.linearisation, rows, starts, s.step_tolerance, SIGMA_TOLERANCE,
                x, points, frames._index, local.origin_ecef, local.rotation, body.semi_major_m,
                body.eccentricity_squared)
            return delta, kind, (candidate, None if polar or not len(candidate) else [(ground, jacobian)])
        if compiled.enabled():
            return (*kernels.gauss_newton_steps(normal, gradient, chi_square, self.linearisation, rows, starts,
                                                s.step_tolerance, SIGMA_TOLERANCE), None)
        delta, solvable = solve_3x3(normal, gradient)
        step = np.linalg.norm(delta, axis=1)
        infinite = solvable & ~np.isfinite(step)
        good = solvable & ~infinite
        # The linearised error drop error(0) - error(Delta) = Delta' N Delta / 2, formed as
        # GTSAM's linear.error differences are (mig._iterate).
        drop = 0.5 * chi_square - 0.5 * self.predicted_chi_square(np.where(good[:, None], delta, 0.0), points, rows, starts)
        in_sigmas = np.sqrt(np.maximum(0.0, 2.0 * drop))
        kind = np.full(len(points), _TRIAL, dtype=np.int8)
        kind[good & ((step <= s.step_tolerance) | (in_sigmas <= SIGMA_TOLERANCE))] = _NEGLIGIBLE
        kind[~solvable], kind[infinite] = _SINGULAR, _NOT_FINITE
        return delta, kind, None

    # -- the solution's covariance and diagnostics (mig.geoposition after the iteration) ----------
    def finish(self, frames: _Frames, x: NDArray[np.float64], points: NDArray[np.intp], out: NDArray[np.void],
               rows_out: NDArray[np.void]) -> None:
        """Covariance, CE90/LE90 and statistics of `points` at their solutions `x[points]` (ENU of
        `frames`), from the last linearisation (points whose last trial step was rejected are
        evaluated again); C^g is reported in the ENU frame at the solution. The compiled route
        writes the records in one fused pass (:meth:`_records`), the numpy route in passes by
        column and into the records field by field."""
        s = self.settings
        stale = points[~self.current[points]]
        if len(stale):
            self.evaluate(frames, x[stale], stale)
        points = self.alive(points)
        if not len(points):
            return
        point, geodetic, ecef, shift, to_solution, jacobian = self.solution_frames(frames, x, points)
        jacobian = np.ascontiguousarray(jacobian)  # pyproj's frames give a view: one compiled form of the kernels
        columns = None
        if compiled.enabled():
            normal, gradient, chi_square, rows, starts = self.advance(points, shift)
        else:  # advance() and normal_equations() on the rows by column, which the statistics read too
            rows, starts = self.rows_of(points)
            columns = self.layout.gathered(self.linearisation, points, rows)  # stored order; all points': in place
            sums = np.empty((10, len(points)))
            shift = np.ascontiguousarray(shift.T).T  # by coordinate: each one's numbers an operand of contiguous passes
            for block, block_starts in self.layout.blocks(starts):
                view = self.layout.block(columns, block, starts)
                self._move(view, shift[block], block_starts)
                terms = _normal_terms(view[_WHITENED_RESIDUAL.start:])
                sums[:, block] = self.layout.point_sums(terms.reshape(10, -1), block_starts)
            normal, gradient, chi_square = _normal_matrices(sums)
        inverse, solvable = inverse_3x3(normal)
        # mig._check_geometry's test lambda_max <= max_condition lambda_min needs the eigenvalues
        # only where tr^3 / (4 det) -- a bound on the condition number, as lambda_max <= tr and
        # lambda_min >= det / (lambda_mid lambda_max) >= 4 det / tr^2 -- does not settle it.
        unsure = np.nonzero(~solvable | ~condition_bounded(normal, s.max_condition))[0]
        eigenvalues = np.ones((len(points), 3))
        eigenvalues[unsure] = np.linalg.eigvalsh(np.where(solvable[unsure, None, None], normal[unsure], np.eye(3)))
        degenerate = ~solvable | (eigenvalues[:, 0] <= 0) | (eigenvalues[:, -1] > s.max_condition * eigenvalues[:, 0])
        for k in np.nonzero(degenerate)[0]:  # mig._check_geometry's message
            if columns is None:
                partials = self.partials[rows[starts[k]:starts[k + 1]]]
            elif not self.layout.image_major:
                partials = columns[_PARTIALS, starts[k]:starts[k + 1]].T.reshape(-1, 2, 3)
            else:
                partials = self.layout.by_point(columns[_PARTIALS], starts)[:, k].T.reshape(-1, 2, 3)
            directions = ray_directions(partials)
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
            if columns is None:
                normal, gradient, chi_square, rows, starts = self.normal_equations(points)
            else:  # a point's sums are its rows' alone
                counts = np.diff(starts)[~degenerate]
                columns = self.layout.kept(columns, ~degenerate, starts)
                rows, starts = rows[np.repeat(~degenerate, np.diff(starts))], np.concatenate([[0], np.cumsum(counts)])
                normal, gradient, chi_square = normal[~degenerate], gradient[~degenerate], chi_square[~degenerate]
            inverse, to_solution, jacobian = inverse[~degenerate], to_solution[~degenerate], jacobian[~degenerate]
            point, geodetic, ecef = point[~degenerate], geodetic[~degenerate], ecef[~degenerate]
        if compiled.enabled() and self._records(points, rows, starts, inverse, gradient, normal, chi_square, to_solution,
                                                jacobian, point, geodetic, ecef, out, rows_out):
            return
        # The numpy route, and the compiled one's where some W^-1 is not positive definite (its
        # rows' statistics then from block_statistics, which words the error).
        covariance, step, in_sigmas, covariance_enu, covariance_crs = (
            kernels.point_covariances if compiled.enabled() else point_covariances
        )(inverse, gradient, normal, to_solution, jacobian)

        n_images = np.diff(starts)
        owner = np.repeat(np.arange(len(points)), n_images)
        statistics = None
        in_chunk_order = columns is None or not self.layout.image_major
        if columns is not None:  # in blocks of points (_blocks), into arrays in stored order
            m = len(rows)
            shared = None  # image-major with one W^-1 per image: (4, images, 1), broadcast over the points
            if self.layout.image_major:
                images = self.chunk.image_index[:self.layout.images_per_point]
                per_image = [self.shared_covariances.get(int(j)) for j in images]
                if all(c is not None for c in per_image):
                    shared = np.stack(per_image, axis=1)[:, :, None]
            residuals, standardized = np.empty((2, m)), np.empty((2, m))
            statistic, statistic_dof, p_value, redundancy = np.empty(m), np.empty(m, dtype=np.intp), np.empty(m), np.empty(m)
            # image-major rows of all points: each block's rows go straight into their records
            # (points, k), without the whole arrays, while its numbers are in cache
            k = self.layout.images_per_point
            records = rows_out.reshape(-1, k) if not in_chunk_order and len(points) == self.n else None
            for block, block_starts in self.layout.blocks(starts):
                part_residuals, part_standardized, part = _solution_rows(
                    self.layout.block(columns, block, starts), covariance[block],
                    partial(self.layout.per_row, starts=block_starts), shared)
                kept = ((statistic, part.statistic), (p_value, part.p_value))  # the worst rows' are read below
                if records is None:
                    kept += ((residuals, part_residuals), (standardized, part_standardized), (statistic_dof, part.dof),
                             (redundancy, part.redundancy))
                else:
                    mine = records[block]
                    for name, values in (("residual", part_residuals), ("standardized_residual", part_standardized)):
                        mine[name] = values.reshape(2, k, -1).transpose(2, 1, 0)
                    for name, values in (("statistic", part.statistic), ("statistic_dof", part.dof),
                                         ("p_value", part.p_value), ("redundancy", part.redundancy)):
                        mine[name] = values.reshape(k, -1).T
                for whole, values in kept:
                    target = self.layout.block(whole.reshape(-1, m), block, starts)
                    target[...] = values.reshape(target.shape)
            statistics = snooping.BlockStatistics(statistic=statistic, dof=statistic_dof, p_value=p_value,
                                                  redundancy=redundancy, in_fit=np.ones(m, dtype=bool))
            if in_chunk_order:
                residuals, standardized = residuals.T, standardized.T
        if not in_chunk_order:  # image-major (k, points): each point's worst row along the first axis
            by_image = self.layout.by_image(statistic[None])[0]
            # the first of a point's rows with its largest statistic (as the chunk-order route picks it)
            worst = starts[:-1] + np.argmax(by_image == by_image.max(axis=0), axis=0)
        else:
            if statistics is None:
                residuals = -self.residual[rows]
                image_covariance = self.covariance[rows]
                b = self.partials[rows]
                explained = stacked.matmul(stacked.matmul(b, covariance[owner]), np.swapaxes(b, 1, 2))  # B_i C^g B_i'
                variance = np.diagonal(image_covariance - explained, axis1=1, axis2=2)
                floor = 1e-15 * np.diagonal(image_covariance, axis1=1, axis2=2)
                standardized = residuals / np.sqrt(np.maximum(variance, floor))
                statistics = snooping.block_statistics(residuals, image_covariance, explained)
            statistic, statistic_dof = statistics.statistic, statistics.dof
            p_value, redundancy = statistics.p_value, statistics.redundancy
            worst_statistic = np.maximum.reduceat(statistic, starts[:-1])
            is_worst = statistic == worst_statistic[owner]
            worst = np.minimum.reduceat(np.where(is_worst, np.arange(len(rows)), len(rows)), starts[:-1])

        horizontal = covariance_enu[:, :2, :2]
        dof = 2 * n_images - 3
        whole = len(points) == self.n  # then write the records in place, not gathered and scattered back
        o = out if whole else _raw(out)[points].view(POINT_DTYPE)
        o["point"] = point
        o["point_ecef"] = ecef
        o["point_geodetic"] = geodetic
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
        at = worst if in_chunk_order else self.layout.positions(worst, starts)  # worst in the statistics' order
        o["worst_statistic"] = statistic[at]
        o["worst_p_value"] = p_value[at]
        o["identifiable"] = dof > 2
        if not whole:
            _raw(out)[points] = _raw(o)
        r = rows_out if whole else _raw(rows_out)[rows].view(OBSERVATION_DTYPE)
        if in_chunk_order:
            r["residual"] = residuals
            r["standardized_residual"] = standardized
            for name, values in (("statistic", statistic), ("statistic_dof", statistic_dof), ("p_value", p_value),
                                 ("redundancy", redundancy)):
                r[name] = values
        elif records is None:  # from image-major (.., k, points), straight into the records (points, k, ..)
            for name, values in (("residual", residuals), ("standardized_residual", standardized)):
                r[name].reshape(-1, k, 2)[...] = values.reshape(2, k, -1).transpose(2, 1, 0)
            for name, values in (("statistic", statistic), ("statistic_dof", statistic_dof), ("p_value", p_value),
                                 ("redundancy", redundancy)):
                r[name].reshape(-1, k)[...] = values.reshape(k, -1).T
        if not whole:
            _raw(rows_out)[rows] = _raw(r)

    def _records(self, points: NDArray[np.intp], rows: NDArray[np.intp], starts: NDArray[np.intp],
                 inverse: NDArray[np.float64], gradient: NDArray[np.float64], normal: NDArray[np.float64],
                 chi_square: NDArray[np.float64], to_solution: NDArray[np.float64], jacobian: NDArray[np.float64],
                 point: NDArray[np.float64], geodetic: NDArray[np.float64], ecef: NDArray[np.float64],
                 out: NDArray[np.void], rows_out: NDArray[np.void]) -> bool:
        """finish()'s records of `points` (compiled route): C^g, its statistics and the rows'
        diagnostics with CE90 in one pass (kernels.solution_records) straight into the fields of
        `out` and `rows_out`, then the reference variance's p-value (scipy's). False, with the
        records partly written, when some row's W^-1 is not positive definite: finish()'s general
        form then writes every field of them (and words the error)."""
        s = self.settings
        definite = kernels.solution_records(
            self.linearisation, rows, starts, points, inverse, gradient, normal, chi_square, to_solution, jacobian,
            point, geodetic, ecef, s.step_tolerance, SIGMA_TOLERANCE,
            accuracy.circular_error_coefficients(0.9),  # ce90_many's series at its default probability
            accuracy.CE90_CIRCULAR_FACTOR, accuracy.LE90_FACTOR,
            tuple(out[name] for name in kernels.RECORD_POINT_FIELDS),
            tuple(rows_out[name] for name in kernels.RECORD_ROW_FIELDS))
        if not definite:
            return False
        dof = 2 * np.diff(starts) - 3
        p_value = special.gammaincc(0.5 * dof, 0.5 * chi_square)
        if len(points) == self.n:
            out["reference_variance_p_value"] = p_value
        else:
            out["reference_variance_p_value"][points] = p_value
        return True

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
            frames = self.start_frames  # the compiled start's, of these points, where it made them
            if frames is None or len(frames.frames) != len(points):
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


#: Entry (j, i) of a 2x3 matrix (row major) for each entry (i, j) of its 3x2 transpose: B' by column.
_B_TRANSPOSED = np.array([0, 3, 1, 4, 2, 5])


#: Kinds of a Gauss-Newton step (kernels.gauss_newton_steps).
_TRIAL, _NEGLIGIBLE, _SINGULAR, _NOT_FINITE = 0, 1, 2, 3


#: The upper triangle (i <= j) of a 3x3 matrix, and where each of its 9 entries is in that list.
_UPPER_I, _UPPER_J = np.triu_indices(3)


_SYMMETRIC = np.array([[0, 1, 2], [1, 3, 4], [2, 4, 5]]).reshape(-1)


_TINY = np.finfo(float).tiny


def _screen_inputs(measurements: NDArray[np.float64], covariances: NDArray[np.float64],
                   covariance_of: NDArray[np.intp] | None = None) -> tuple[NDArray[np.bool_], ...]:
    """Rows with finite measurements, with finite covariances, and those whose covariance may
    not be symmetric positive semidefinite (asymmetric, a negative variance, |rho| >= 1; a zero
    C_m, as in the reference testbed, is valid and not flagged); `covariance_of`: row i's
    covariance is ``covariances[covariance_of[i]]`` (distinct ones, screened once), else row i's."""
    # entry by entry: np.all over a row's 2 or 4 entries costs ~3x these passes
    finite = np.isfinite(measurements[:, 0]) & np.isfinite(measurements[:, 1])
    finite_cov = np.isfinite(covariances[:, 0, 0])
    for i, j in ((0, 1), (1, 0), (1, 1)):
        finite_cov &= np.isfinite(covariances[:, i, j])
    safe = covariances if finite_cov.all() else np.where(finite_cov[:, None, None], covariances, 0.0)
    c11, c22, c12, c21 = safe[:, 0, 0], safe[:, 1, 1], safe[:, 0, 1], safe[:, 1, 0]
    scale = np.maximum(np.maximum(np.abs(c11), np.abs(c22)), np.maximum(np.abs(c12), np.abs(c21)))
    np.maximum(scale, _TINY, out=scale)
    suspicious = finite_cov & (
        (np.abs(c12 - c21) > 1e-12 * scale) | (c11 < 0) | (c22 < 0)
        | ((c12 != 0) & (c12 * c21 >= (1 - 1e-9) * c11 * c22))
    )
    if covariance_of is not None:
        finite_cov, suspicious = finite_cov[covariance_of], suspicious[covariance_of]
    return finite, finite_cov, suspicious


def _ray_ends(ground: NDArray[np.float64], partials: NDArray[np.float64], sensor_crs: CRS
              ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Rays through `ground` (their points at one height, sensor frame) as those points and the
    rays' directions there, in geodetic coordinates of the sensor's body (degrees, degrees, m per
    DEFAULT_HALF_SEPARATION_M of height): the null vector of each ray's ground partials B (sec
    2.2), the ray's tangent.

    :func:`_ray_intersections` takes the tangent lines in ECEF, where a line of sight is straight:
    their intersection is within 1e-3 m of that of the rays through image-to-ground at two
    heights (mig's rays; tests/test_batch.py). It only seeds the iteration, whose solution does not
    move (1e-8 m).
    """
    b = partials  # the cross product of B's rows, by columns (np.cross costs several times more)
    direction = np.empty((len(b), 3))
    direction[:, 0] = b[:, 0, 1] * b[:, 1, 2] - b[:, 0, 2] * b[:, 1, 1]
    direction[:, 1] = b[:, 0, 2] * b[:, 1, 0] - b[:, 0, 0] * b[:, 1, 2]
    direction[:, 2] = b[:, 0, 0] * b[:, 1, 1] - b[:, 0, 1] * b[:, 1, 0]
    geodetic = body_of(sensor_crs).geodetic  # the sensor's body: heights above its ellipsoid
    if sensor_crs == GEODETIC or sensor_crs == geodetic:
        point, step = ground, direction
    else:  # a metre along the ray, in the sensor's metric frame, to see its height rate
        point = transform(ground, sensor_crs, geodetic)
        step = transform(ground + direction / np.linalg.norm(direction, axis=1, keepdims=True), sensor_crs, geodetic) - point
    rise = step[:, 2]
    flat = ~(np.abs(rise) > 1e-9 * np.maximum(np.abs(step[:, 0]), np.abs(step[:, 1])))
    if flat.any():
        raise _horizontal_ray(point[np.argmax(flat)])
    return point, step * (DEFAULT_HALF_SEPARATION_M / rise)[:, None]


def _horizontal_ray(point: NDArray[np.float64]) -> DegenerateGeometryError:
    return DegenerateGeometryError(f"a ray is horizontal at {point.tolist()}: it does not cross the height planes "
                                   "of the start")


def _normal_terms(w: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per row, from its whitened residual (2) and partials (2 x 3, row major) as 8 columns `w`
    (8, ...): the 6 distinct entries of B'WB, B'W f and r'Wr side by side (10, ...), so that one segment
    sum adds them up per point (:func:`_normal_matrices`; einsum over the 2 x 3 blocks is ~5x
    slower)."""
    r1, r2, first, second = w[0], w[1], w[2:5], w[5:8]
    terms = np.empty((10, *w.shape[1:]))
    term = np.empty(w.shape[1:])
    for entry, (i, j) in enumerate(zip(_UPPER_I, _UPPER_J)):
        np.multiply(first[i], first[j], out=terms[entry])
        terms[entry] += np.multiply(second[i], second[j], out=term)
    for k in range(3):  # -(b1 r1 + b2 r2)
        gradient = np.multiply(first[k], r1, out=terms[6 + k])
        gradient += np.multiply(second[k], r2, out=term)
        np.negative(gradient, out=gradient)
    np.multiply(r1, r1, out=terms[9])
    terms[9] += np.multiply(r2, r2, out=term)
    return terms


def _normal_matrices(sums: NDArray[np.float64]
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Per point from its sums of :func:`_normal_terms` (10, points): N = sum B'WB (eq 4, 7),
    B'W f and sum r'Wr; N (n, 3, 3) and B'W f (n, 3) laid out by entry (each entry's n numbers
    contiguous: the closed forms read them entry by entry)."""
    return sums[_SYMMETRIC].T.reshape(-1, 3, 3), sums[6:9].T, sums[9]


def _solution_rows(columns: NDArray[np.float64], covariance: NDArray[np.float64],
                   per_row: Callable[[NDArray[np.float64]], NDArray[np.float64]],
                   shared: NDArray[np.float64] | None = None
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64], snooping.BlockStatistics]:
    """The numpy route's row diagnostics at the solution from the rows' linearisation by column
    (moved by :meth:`_ChunkSolver._move`; (_PACKED, ...) in any order and shape of the rows) and
    their points' C^g (`covariance`, n x 3 x 3, symmetric; `per_row` gives a per-point number
    to each row, as an operand of the columns' entries): residuals x - g(X) and standardized
    residuals, (2, m) each, and the snooping statistics of Q_v = W^-1 - B C^g B'
    (:func:`snooping.block_statistics`), B C^g B' summed in :func:`~gtsam_mig.plumbing.stacked.matmul`'s order, in passes
    over contiguous columns; `shared`: the rows' W^-1 (4, ...) where they share them (one per image,
    broadcast over the points: each factored once), else they are read from the columns."""
    b = columns[_PARTIALS]
    c = {(i, j): per_row(covariance[:, i, j]) for i, j in zip(_UPPER_I, _UPPER_J)}
    symmetric = [c[min(k, j), max(k, j)] for k in range(3) for j in range(3)]  # C^g by column, row major
    t = _products_by_column(b, symmetric, 2, 3)  # B C^g
    explained = _products_by_column(t, [b[k] for k in _B_TRANSPOSED], 2, 2)  # B C^g B', row major
    s = columns[_COVARIANCE] if shared is None else shared  # W^-1, row major
    q = s - explained  # Q_v = W^-1 - B C^g B'
    residuals = np.negative(columns[_RESIDUAL])
    standardized = np.empty(residuals.shape)
    for k in range(2):
        np.divide(residuals[k], np.sqrt(np.maximum(q[3 * k], 1e-15 * s[3 * k])), out=standardized[k])
    statistics = snooping._in_fit_statistics_2x2(s[0], s[2], s[3], q[0], q[1], q[2], q[3], residuals[0], residuals[1])
    residuals, standardized = residuals.reshape(2, -1), standardized.reshape(2, -1)
    if statistics is None:  # some W^-1 not positive definite: block_statistics words the error
        s = np.broadcast_to(s, q.shape).reshape(4, -1)
        statistics = snooping.block_statistics(residuals.T, s.T.reshape(-1, 2, 2),
                                               explained.reshape(4, -1).T.reshape(-1, 2, 2))
    return residuals, standardized, statistics


def _solution_frames(x: NDArray[np.float64], origin_ecef: NDArray[np.float64], rotation: NDArray[np.float64],
                     start_index: NDArray[np.intp], linearised_at: NDArray[np.float64], semi_major: float, e2: float
                     ) -> tuple[NDArray[np.float64], ...] | None:
    """:meth:`_ChunkSolver.solution_frames` for the body's geodetic coordinates in numpy passes
    (kernels.solution_frames' chain), with the numbers of the LocalFrames route it replaces: the
    same conversions on the same arguments, without its gathers of the solution frames (which
    are the points' own), its ENU step of zero and its matmul (BLAS per 3x3 matrix; here R_start R2'
    is summed in order). None when some point is within 1e-6 rad of a pole (then pyproj)."""
    identity = np.eye(3)[None]
    p1, _, polar = frames_module._enu_to_geodetic_numpy(x, origin_ecef, rotation, start_index, semi_major, e2, False)
    if polar:
        return None
    ecef = frames_module._geodetic_to_ecef_numpy(p1, semi_major, e2)[0]  # X1, reported
    # the solution's frame: the origin X2 after X1's round trip through geodetic p2, rows R2
    geodetic, _, polar = frames_module._ecef_to_geodetic_numpy(ecef[:, 0], ecef[:, 1], ecef[:, 2], identity,
                                                               semi_major, e2, False)
    if polar:
        return None
    origin, sines = frames_module._geodetic_to_ecef_numpy(geodetic, semi_major, e2)
    here = frames_module._enu_rows(*sines)
    point, jacobian, polar = frames_module._ecef_to_geodetic_numpy(origin[:, 0], origin[:, 1], origin[:, 2], here,
                                                                   semi_major, e2, True)
    if polar:
        return None
    own = frames_module._is_identity(start_index)  # each point's start frame is its own: not gathered
    r, start_origin = (rotation, origin_ecef) if own else (rotation[start_index], origin_ecef[start_index])
    shift = np.einsum("mij,mj->mi", r, origin - start_origin) - linearised_at  # LocalFrames.from_ecef
    start_rows, solution_rows = (np.ascontiguousarray(a.reshape(-1, 9).T) for a in (r, here))  # by column
    to_solution = _products_by_column(start_rows, [solution_rows[k] for k in _TRANSPOSED], 3, 3)  # R_start R2'
    return point, geodetic, ecef, shift, to_solution.T.reshape(-1, 3, 3), jacobian


def _segment_median(values: NDArray[np.float64], owner: NDArray[np.intp]) -> NDArray[np.float64]:
    """The median of `values` over each run of equal `owner`, broadcast back to the rows."""
    if not len(values) or np.all(values == values[0]):  # the sensors agree on the reference height
        return values.copy()
    starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
    counts = np.diff(np.r_[starts, len(owner)])
    lowest, highest = np.minimum.reduceat(values, starts), np.maximum.reduceat(values, starts)
    median = lowest.copy()
    for k in np.nonzero(lowest != highest)[0]:  # sensors that disagree on the reference height
        median[k] = np.median(values[starts[k]:starts[k] + counts[k]])
    return np.repeat(median, counts)


def _ray_intersections(point: NDArray[np.float64], rate: NDArray[np.float64], starts: NDArray[np.intp], body,
                       image_major: bool = False) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per bundle (rows ``starts[k]:starts[k+1]``) of rays through geodetic points `point` of `body`
    along geodetic directions `rate` (:func:`_ray_ends`; by coordinate, (3, rows), or (3, images,
    bundles) with the rows image-major where `image_major`, :meth:`RowLayout.by_image`): the point
    (ECEF) least-squares closest to the rays' tangent lines in ECEF, the solution of
    sum_i (I - d_i d_i') (X - P_i) = 0
    (:meth:`RayBundle.closest_point`, solved about each bundle's first point, not in an ENU frame:
    the same point, the frame is a rotation), and the normal matrices sum_i (I - d_i d_i').

    d_i = (dX/d(lon, lat, h)) rate_i with the derivative of the closed form of
    :func:`gtsam_mig.geodesy.frames.to_geocentric`: dX/dlat along the meridian has length M + h,
    dX/dlon along the parallel (N + h) cos(lat), dX/dh the normal (N, M the prime-vertical and
    meridian radii of curvature). The points' ECEF coordinates are that closed form too
    (frames' numpy twin of to_geocentric, whose sines, cosines and N the directions reuse).
    """
    a, e2, h = body.semi_major_m, body.eccentricity_squared, point[2]
    ecef = np.empty(point.shape)
    (sl, cl, sp, cp), prime = frames_module.geodetic_to_ecef_columns(point, a, e2, ecef)
    w2 = 1.0 - e2 * sp * sp  # N = a / sqrt(w2)
    along_parallel = (prime + h) * cp * np.radians(rate[0])
    along_meridian = (a * (1.0 - e2) / w2**1.5 + h) * np.radians(rate[1])
    d = np.empty(point.shape)
    d[0] = -along_parallel * sl - along_meridian * sp * cl + rate[2] * cp * cl
    d[1] = along_parallel * cl - along_meridian * sp * sl + rate[2] * cp * sl
    d[2] = along_meridian * cp + rate[2] * sp
    d /= np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
    counts = np.diff(starts)
    if image_major:  # each bundle's first ray is in the first run
        origin = ecef[:, 0]
        p = ecef - origin[:, None, :]
    else:
        origin = ecef[:, starts[:-1]]
        p = ecef - np.repeat(origin, counts, axis=1)
    ecef, d, p = ecef.reshape(3, -1), d.reshape(3, -1), p.reshape(3, -1)
    along = d[0] * p[0] + d[1] * p[1] + d[2] * p[2]
    terms = np.empty((9, len(along)))
    for entry, (i, j) in enumerate(zip(_UPPER_I, _UPPER_J)):  # row by row: no gathered copies of d
        np.subtract(float(i == j), np.multiply(d[i], d[j], out=terms[entry]), out=terms[entry])
    np.subtract(p, np.multiply(d, along, out=terms[6:9]), out=terms[6:9])
    sums = segment_sums(terms, starts, image_major)
    normal = sums[_SYMMETRIC].T.reshape(-1, 3, 3)  # by entry, as the closed forms read it
    x, _ = solve_3x3(normal, sums[6:9].T)
    return origin.T + x, normal


def _parallel(normal: NDArray[np.float64], settled: NDArray[np.bool_] | None = None) -> NDArray[np.bool_]:
    """Bundles whose ray-intersection normal matrix has lambda_min <= 1e-10 lambda_max
    (:func:`gtsam_mig.geometry.rays.closest_points`' test), the eigenvalues computed only where
    tr^3 / (4 det), a bound on the condition number (see finish()), does not settle it
    (`settled`: where it does, when known)."""
    parallel = np.zeros(len(normal), dtype=bool)
    unsure = np.nonzero(~(condition_bounded(normal, 1e10) if settled is None else settled))[0]
    if len(unsure):
        eigenvalues = np.linalg.eigvalsh(np.where(np.isfinite(normal[unsure]), normal[unsure], 0.0))
        parallel[unsure] = ~(eigenvalues[:, 0] > 1e-10 * eigenvalues[:, -1])
    return parallel


class _Frames:
    """LocalFrames for a subset of a chunk's points, addressed by the points' chunk indices."""

    def __init__(self, frames: LocalFrames, points: NDArray[np.intp], n: int):
        self.frames = frames
        self._index = np.full(n, -1)
        self._index[points] = np.arange(len(points))

    def index(self, points: NDArray[np.intp]) -> NDArray[np.intp]:
        return self._index[points]


def solve_chunk(sensors: Sequence[SensorModel], chunk: Chunk, settings: BatchSettings, out: NDArray[np.void] | None = None,
                rows_out: NDArray[np.void] | None = None, workspace: Workspace | None = None):
    """Geoposition one chunk: (points (n,) POINT_DTYPE -- `out` when given --, rows in chunk
    order -- `rows_out` when given --, errors by local index); `out` and `rows_out` must be zeros;
    `workspace` the scratch arrays to reuse (:class:`Workspace`)."""
    return _ChunkSolver(sensors, chunk, settings, workspace).solve(out, rows_out)

"""The input of batch geopositioning: one row per (point, image) measurement.

:class:`BatchObservations` holds N ground points' measurements as a flat (ragged) table: each
row names its point and its sensor and carries the measurement x_i with its covariance C_m,i.
Rows of a point need not be adjacent; :meth:`BatchObservations.from_counts` takes rows grouped
by point and :meth:`BatchObservations.from_tiepoints` a tie-point table.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.plumbing.errors import InputError, ShapeError
from gtsam_mig.sensors.base import SensorModel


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

"""A sensor model linearised about one ray point: the model of the reference testbed.

g(p, X) = x0 + B (X - X0) + A p, with x0 = g(0, X0). This is the first-order Taylor model of
eq (1) about (p = 0, X0); on the reference data (X0 = the measurement's ray at truth height) it
reproduces the producing program's MIG, whose partials are constant to 5 digits over the
few metres the solution moves (Settergren & Merickel 2017, sec 2.1: "only one iteration was
necessary").
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS

from gtsam_mig.geodesy.frames import as_3d_crs
from gtsam_mig.plumbing.errors import DegenerateGeometryError, InputError, NonFiniteError
from gtsam_mig.plumbing.validation import covariance_matrix, finite_array
from gtsam_mig.sensors.base import Projection, SensorModel, SensorStack, StackProjection


class LinearizedSensorModel(SensorModel):
    """g(p, X) = x0 + B (X - X0) + A p in a geographic or projected 3D CRS.

    Parameters
    ----------
    image_point : (2,)
        x0, the image coordinates of `ground_point`.
    ground_point : (3,)
        X0 in `crs` (third coordinate: ellipsoidal height).
    ground_partials : (2, 3)
        B, image units per ground unit of `crs`.
    sensor_partials : (2, k)
        A, image units per parameter unit.
    parameter_covariance : (k, k)
        C_p.
    crs : CRS
        Ground frame; geocentric frames are refused because :meth:`image_to_ground` works at a
        fixed third coordinate.
    """

    def __init__(
        self,
        image_point: ArrayLike,
        ground_point: ArrayLike,
        ground_partials: ArrayLike,
        sensor_partials: ArrayLike,
        parameter_covariance: ArrayLike,
        crs: CRS | str | int,
    ):
        self.crs = as_3d_crs(crs)
        if self.crs.is_geocentric:
            raise InputError("a linearized model needs a CRS whose third axis is ellipsoidal height")
        self.image_point = finite_array(image_point, (2,), "image_point")
        self.ground_point = finite_array(ground_point, (3,), "ground_point")
        self.ground_partials = finite_array(ground_partials, (2, 3), "ground_partials")
        self.sensor_partials = finite_array(sensor_partials, (2, None), "sensor_partials")
        k = self.sensor_partials.shape[1]
        self._parameter_covariance = covariance_matrix(parameter_covariance, k, "parameter_covariance")
        # Finite entries can still overflow the products every estimator forms (B' W B, A C_p A').
        with np.errstate(over="ignore", invalid="ignore"):
            products = {
                "ground_partials (B B')": self.ground_partials @ self.ground_partials.T,
                "sensor_partials (A C_p A')": self.sensor_partials @ self._parameter_covariance @ self.sensor_partials.T,
            }
        for what, product in products.items():
            if not np.all(np.isfinite(product)):
                raise NonFiniteError(f"{what} overflows: the partials are too large to be a sensor's")

    @property
    def n_parameters(self) -> int:
        return self.sensor_partials.shape[1]

    @property
    def parameter_covariance(self) -> NDArray[np.float64]:
        return self._parameter_covariance

    @property
    def reference_height(self) -> float:
        return float(self.ground_point[2])

    def project(self, ground: ArrayLike, parameters: ArrayLike | None = None) -> Projection:
        points = finite_array(ground, (None, 3), "ground points")
        p = self.checked_parameters(parameters)
        image = self.image_point + (points - self.ground_point) @ self.ground_partials.T
        image = image + self.sensor_partials @ p
        m = len(points)
        return Projection(
            image=image,
            ground_partials=np.broadcast_to(self.ground_partials, (m, 2, 3)).copy(),
            sensor_partials=np.broadcast_to(self.sensor_partials, (m, 2, self.n_parameters)).copy(),
        )

    def image_to_ground(
        self, image: ArrayLike, height: float, parameters: ArrayLike | None = None
    ) -> NDArray[np.float64]:
        x = finite_array(image, (2,), "image point")
        p = self.checked_parameters(parameters)
        horizontal = self.ground_partials[:, :2]
        if abs(np.linalg.det(horizontal)) <= 1e-12 * np.sum(horizontal**2):
            raise DegenerateGeometryError("the ray is horizontal: its ground partials in E, N are singular")
        rhs = x - self.image_point - self.sensor_partials @ p
        rhs = rhs - self.ground_partials[:, 2] * (height - self.ground_point[2])
        offset = np.linalg.solve(horizontal, rhs)
        return np.array([self.ground_point[0] + offset[0], self.ground_point[1] + offset[1], height])

    @classmethod
    def stack(cls, models: Sequence[SensorModel]) -> SensorStack:
        return _LinearizedStack(models)


class _LinearizedStack(SensorStack):
    """n linearized models as arrays: evaluation is two einsums; A C_p A^T is constant."""

    def __init__(self, models: Sequence[SensorModel]):
        super().__init__(models)
        self._x0 = np.array([m.image_point for m in self.models])
        self._X0 = np.array([m.ground_point for m in self.models])
        self._b = np.array([m.ground_partials for m in self.models])
        self._acat = np.array(
            [m.sensor_partials @ m.parameter_covariance @ m.sensor_partials.T for m in self.models]
        )

    def subset(self, positions: NDArray[np.intp]) -> SensorStack:
        part = object.__new__(_LinearizedStack)
        part.models = tuple(self.models[int(i)] for i in positions)
        part.crs = self.crs
        part._x0, part._X0, part._b, part._acat = (a[positions] for a in (self._x0, self._X0, self._b, self._acat))
        return part

    def project(self, ground: NDArray[np.float64]) -> StackProjection:
        image = self._x0 + np.einsum("nij,nj->ni", self._b, ground - self._X0)
        return StackProjection(image, self._b, self._acat, tuple(m.sensor_partials for m in self.models))

    def image_to_ground(self, images: NDArray[np.float64], height: float) -> NDArray[np.float64]:
        horizontal = self._b[:, :, :2]
        det = np.linalg.det(horizontal)
        if np.any(np.abs(det) <= 1e-12 * np.sum(horizontal**2, axis=(1, 2))):
            raise DegenerateGeometryError("a ray is horizontal: its ground partials in E, N are singular")
        rhs = images - self._x0 - self._b[:, :, 2] * (height - self._X0[:, 2:3])
        offset = np.linalg.solve(horizontal, rhs[:, :, None])[:, :, 0]
        return np.column_stack([self._X0[:, :2] + offset, np.full(len(images), height)])

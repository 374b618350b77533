"""The sensor-model interface every part of gtsam-mig is written against.

Settergren & Merickel (2017), sec 2.1: the ground-to-image function x = g(p, X) of image i, its
ground partials B = dg/dX (2x3) and sensor-parameter partials A = dg/dp (2xk), the parameter
covariance C_p and (with the observation) the measurement covariance C_m.

A model works in its own ground frame (:attr:`SensorModel.crs`); parameters `p` are
*corrections* to the model's nominal adjustable parameters, so p = 0 is the model as delivered
and C_p is the covariance of the corrections.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS

from gtsam_mig.plumbing.errors import ShapeError
from gtsam_mig.plumbing.validation import finite_array


@dataclass(frozen=True)
class Projection:
    """Ground-to-image of m ground points in one image, with partials.

    Attributes
    ----------
    image : (m, 2)
        Image coordinates g(p, X).
    ground_partials : (m, 2, 3)
        B = dg/dX in the model's ground frame.
    sensor_partials : (m, 2, k)
        A = dg/dp.
    """

    image: NDArray[np.float64]
    ground_partials: NDArray[np.float64]
    sensor_partials: NDArray[np.float64]


@dataclass(frozen=True)
class StackProjection:
    """Ground-to-image of one ground point in n images (a :class:`SensorStack`).

    Attributes
    ----------
    image : (n, 2)
    ground_partials : (n, 2, 3)
        B_i in the models' common ground frame.
    parameter_image_covariance : (n, 2, 2)
        A_i C_p,i A_i^T, the sensor-parameter covariance carried into image space (eq 5, 7).
    sensor_partials : tuple of (2, k_i), optional
        A_i, for the cross-image terms A_i C_p,ij A_j' of correlated images
        (:mod:`gtsam_mig.geometry.correlation`); None when the stack does not provide them.
    """

    image: NDArray[np.float64]
    ground_partials: NDArray[np.float64]
    parameter_image_covariance: NDArray[np.float64]
    sensor_partials: tuple[NDArray[np.float64], ...] | None = None


class SensorModel(ABC):
    """A ground-to-image function with partials and an adjustable-parameter covariance."""

    #: Ground frame of the model's ground coordinates (3D pyproj CRS).
    crs: CRS

    @property
    @abstractmethod
    def n_parameters(self) -> int:
        """k, the number of adjustable parameters."""

    @property
    @abstractmethod
    def parameter_covariance(self) -> NDArray[np.float64]:
        """C_p (k x k), the covariance of the parameter corrections."""

    @property
    @abstractmethod
    def reference_height(self) -> float:
        """An ellipsoidal height (m) inside the model's ground domain, for ray construction."""

    @abstractmethod
    def project(self, ground: ArrayLike, parameters: ArrayLike | None = None) -> Projection:
        """Ground-to-image with partials for (m, 3) ground points in :attr:`crs`.

        Parameters
        ----------
        ground : (m, 3)
            Ground points in the model's frame.
        parameters : (k,), optional
            Corrections p to the adjustable parameters; ``None`` means p = 0.
        """

    @abstractmethod
    def image_to_ground(
        self, image: ArrayLike, height: float, parameters: ArrayLike | None = None
    ) -> NDArray[np.float64]:
        """The point (3,) in :attr:`crs` where the ray of `image` meets ellipsoidal `height`."""

    def image_to_ground_many(self, images: ArrayLike, height: float) -> NDArray[np.float64]:
        """:meth:`image_to_ground` of (m, 2) image points at one `height`, (m, 3).

        The default goes through this class's :class:`SensorStack` of m copies of the model
        (vectorised where the class has a stack); models with a faster route override it.
        """
        targets = finite_array(images, (None, 2), "image points")
        if not len(targets):
            return np.empty((0, 3))
        return type(self).stack([self] * len(targets)).image_to_ground(targets, float(height))

    def image_to_ground_many_with_partials(
        self, images: ArrayLike, height: float
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """:meth:`image_to_ground_many` (m, 3) and the ground partials of :meth:`project` there
        (m, 2, 3), whose null vector is the ray's direction (Settergren & Merickel 2017, sec 2.2).

        The default evaluates :meth:`project` at the points found; models whose image-to-ground
        ends with an evaluation there (a Newton iteration) override it to return that one.
        """
        ground = self.image_to_ground_many(images, height)
        return ground, self.project(ground).ground_partials

    def ground_to_image(self, ground: ArrayLike, parameters: ArrayLike | None = None) -> NDArray[np.float64]:
        """g(p, X) for (3,) or (m, 3) ground points."""
        array = np.asarray(ground, dtype=float)
        image = self.project(np.atleast_2d(array), parameters).image
        return image[0] if array.ndim == 1 else image

    def checked_parameters(self, parameters: ArrayLike | None) -> NDArray[np.float64]:
        """`parameters` validated as a (k,) finite vector; zeros for ``None``."""
        if parameters is None:
            return np.zeros(self.n_parameters)
        return finite_array(parameters, (self.n_parameters,), "sensor parameters")

    @classmethod
    def stack(cls, models: Sequence[SensorModel]) -> SensorStack:
        """A vectorised evaluator of one ground point in many models of this class.

        Subclasses override this with a numpy implementation; the default loops.
        """
        return LoopStack(models)


class SensorStack(ABC):
    """n sensor models sharing one ground frame, evaluated at one ground point together."""

    def __init__(self, models: Sequence[SensorModel]):
        if not models:
            raise ShapeError("a sensor stack needs at least one model")
        self.models = tuple(models)
        self.crs = models[0].crs

    def __len__(self) -> int:
        return len(self.models)

    @abstractmethod
    def project(self, ground: NDArray[np.float64]) -> StackProjection:
        """Evaluate all n models at one ground point (3,) in :attr:`crs`."""

    def subset(self, positions: NDArray[np.intp]) -> SensorStack:
        """The stack of the models at `positions`."""
        return type(self)([self.models[int(i)] for i in positions])

    def image_to_ground(self, images: NDArray[np.float64], height: float) -> NDArray[np.float64]:
        """Image-to-ground of image point i (n, 2) in model i at ellipsoidal `height`, (n, 3)."""
        return np.array([m.image_to_ground(x, height) for m, x in zip(self.models, images)])


class LoopStack(SensorStack):
    """The generic stack: one :meth:`SensorModel.project` call per model."""

    def __init__(self, models: Sequence[SensorModel]):
        super().__init__(models)
        self._covariances = [m.parameter_covariance for m in self.models]

    def project(self, ground: NDArray[np.float64]) -> StackProjection:
        projections = [m.project(ground[None, :]) for m in self.models]
        image = np.array([p.image[0] for p in projections])
        b = np.array([p.ground_partials[0] for p in projections])
        acat = np.array(
            [p.sensor_partials[0] @ c @ p.sensor_partials[0].T for p, c in zip(projections, self._covariances)]
        )
        return StackProjection(image, b, acat, tuple(p.sensor_partials[0] for p in projections))

"""A sensor model with only some of its adjustable parameters free: the *active* parameters.

A bundle adjustment seldom adjusts every parameter a sensor model offers (usgscsm's linescan has
16: position, velocity, attitude, attitude rates and accelerations, focal length). The usual
choice (ISIS jigsaw's ``CAMSOLVE``/``SPSOLVE``, ASP's ``--fixed-camera-params``) adjusts a subset
and holds the rest at their nominal values. :class:`ActiveParameters` wraps any
:class:`~gtsam_mig.sensors.base.SensorModel` so: its parameters are the chosen indices of the
wrapped model's, the others held at zero correction; its sensor partials are the chosen columns
of A; its prior C_p is the chosen block of the wrapped model's (the marginal prior of those
parameters: holding the others at zero is the model's assumption, not a conditioning on data).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.sensors.base import Projection, SensorModel


class ActiveParameters(SensorModel):
    """`model` with only its parameters `indices` adjustable (module docstring).

    Parameters
    ----------
    model : SensorModel
    indices : sequence of int
        Distinct indices into the wrapped model's parameters, in the order this model's
        parameters take.
    """

    def __init__(self, model: SensorModel, indices: Sequence[int]):
        if not isinstance(model, SensorModel):
            raise InputError(f"model must be a SensorModel, got {type(model).__name__}")
        chosen = np.asarray(indices)
        if chosen.ndim != 1 or (len(chosen) and not np.issubdtype(chosen.dtype, np.integer)):
            raise InputError(f"indices must be a sequence of integers, got {indices!r}")
        chosen = chosen.astype(np.intp)
        if np.any((chosen < 0) | (chosen >= model.n_parameters)) or len(np.unique(chosen)) != len(chosen):
            raise InputError(
                f"indices must be distinct parameter indices 0..{model.n_parameters - 1}, got {chosen.tolist()}"
            )
        self.model = model
        self.indices = chosen
        self.crs = model.crs
        self._covariance = model.parameter_covariance[np.ix_(chosen, chosen)].copy()

    @property
    def n_parameters(self) -> int:
        return len(self.indices)

    @property
    def parameter_covariance(self) -> NDArray[np.float64]:
        return self._covariance

    @property
    def reference_height(self) -> float:
        return self.model.reference_height

    def full_parameters(self, parameters: ArrayLike | None) -> NDArray[np.float64]:
        """The wrapped model's parameter vector: `parameters` at :attr:`indices`, zero elsewhere."""
        full = np.zeros(self.model.n_parameters)
        full[self.indices] = self.checked_parameters(parameters)
        return full

    def full_covariance(self, covariance: ArrayLike) -> NDArray[np.float64]:
        """A (k, k) covariance of the active parameters placed in the wrapped model's (n, n), zero elsewhere."""
        k, n = self.n_parameters, self.model.n_parameters
        block = np.asarray(covariance, dtype=float)
        if block.shape != (k, k):
            raise InputError(f"covariance of the active parameters must be ({k}, {k}), got {block.shape}")
        full = np.zeros((n, n))
        full[np.ix_(self.indices, self.indices)] = block
        return full

    def project(self, ground: ArrayLike, parameters: ArrayLike | None = None) -> Projection:
        projection = self.model.project(ground, self.full_parameters(parameters))
        return Projection(projection.image, projection.ground_partials, projection.sensor_partials[:, :, self.indices])

    def image_to_ground(
        self, image: ArrayLike, height: float, parameters: ArrayLike | None = None
    ) -> NDArray[np.float64]:
        return self.model.image_to_ground(image, height, self.full_parameters(parameters))

    def image_to_ground_many(self, images: ArrayLike, height: float) -> NDArray[np.float64]:
        return self.model.image_to_ground_many(images, height)

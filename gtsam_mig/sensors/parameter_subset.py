"""A sensor model that adjusts only some of another model's parameters.

Settergren & Merickel (2017), sec 2.1: image i's adjustable parameters p_i with prior C_p,i.
Adjusting a subset s of them (the attitude biases of a pushbroom, say) is the same model with
the other corrections held at zero: g_s(p_s, X) = g(E p_s, X), E the (k x |s|) embedding of s
into the full vector, so A_s = A E (the columns s of A) and C_p,s = E' C_p E (the rows and
columns s). The parameters left out are not estimated and carry no covariance: they are taken
as known, exactly as the model states them. An empty subset holds the image fixed
(``--fixed-image``): no parameter of it is adjusted, while its measurements still count. The
usual choice of photogrammetry programs (ISIS jigsaw's ``CAMSOLVE``/``SPSOLVE``, ASP's
``--fixed-camera-params``), for any sensor: the pushbroom's groups below, usgscsm's 16 linescan
parameters in ``gtsam-mig bundle-network --parameters``.

:data:`PUSHBROOM_GROUPS` names the blocks of the 18 pushbroom parameters
(:data:`~gtsam_mig.sensors.pushbroom.PARAMETER_NAMES`) that ``gtsam-mig bundle --adjust`` takes.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.sensors.base import Projection, SensorModel
from gtsam_mig.sensors.pushbroom import N_PARAMETERS, PARAMETER_NAMES

#: The blocks of the 18 pushbroom parameters (along, cross, radial; roll, pitch, yaw).
PUSHBROOM_GROUPS: dict[str, tuple[int, ...]] = {
    "position": (0, 1, 2),
    "velocity": (3, 4, 5),
    "acceleration": (6, 7, 8),
    "attitude": (9, 10, 11),
    "attitude-rate": (12, 13, 14),
    "attitude-acceleration": (15, 16, 17),
}


def pushbroom_indices(spec: str) -> tuple[int, ...]:
    """The parameter indices of groups joined by '+' ("position+attitude"; "all": the 18).

    Raises
    ------
    InputError
        An unknown group name.
    """
    names = [name.strip().lower() for name in spec.split("+")]
    if names == ["all"]:
        return tuple(range(N_PARAMETERS))
    unknown = [name for name in names if name not in PUSHBROOM_GROUPS]
    if unknown or not names:
        raise InputError(
            f"unknown pushbroom parameter group(s) {', '.join(map(repr, unknown))}: choose from "
            f"{', '.join(PUSHBROOM_GROUPS)} joined by '+', or 'all'"
        )
    return tuple(sorted({k for name in names for k in PUSHBROOM_GROUPS[name]}))


class ParameterSubset(SensorModel):
    """`base` with only the parameters at `indices` adjustable (module docstring).

    Parameters
    ----------
    base : SensorModel
    indices : sequence of int
        Positions in `base`'s parameter vector, distinct; empty holds the image fixed.
    names : sequence of str, optional
        Names of all of `base`'s parameters (for reports).
    error_source : str
        Where the prior came from (for ``summary.json``).

    Raises
    ------
    InputError
        Indices out of range or repeated.
    """

    def __init__(
        self, base: SensorModel, indices: Sequence[int], names: Sequence[str] | None = None, error_source: str = ""
    ):
        raw = np.asarray(indices)
        if raw.ndim != 1 or (len(raw) and not np.issubdtype(raw.dtype, np.integer)):
            raise InputError(f"parameter indices must be a sequence of integers, got {indices!r}")
        index = raw.astype(np.intp)
        if np.any((index < 0) | (index >= base.n_parameters)) or len(np.unique(index)) != len(index):
            raise InputError(
                f"parameter indices must be distinct and in 0..{base.n_parameters - 1}, got {list(indices)}"
            )
        self.base = base
        self.indices = index
        self.crs = base.crs
        self.error_source = error_source or getattr(base, "error_source", "")
        all_names = (
            tuple(names)
            if names is not None
            else (
                PARAMETER_NAMES
                if base.n_parameters == N_PARAMETERS
                else tuple(f"p{k}" for k in range(base.n_parameters))
            )
        )
        #: Names of the adjusted parameters.
        self.names = tuple(all_names[k] for k in index)
        self._covariance = base.parameter_covariance[np.ix_(index, index)].copy()

    @property
    def n_parameters(self) -> int:
        return len(self.indices)

    @property
    def parameter_covariance(self) -> NDArray[np.float64]:
        return self._covariance

    @property
    def reference_height(self) -> float:
        return self.base.reference_height

    def full(self, parameters: ArrayLike | None) -> NDArray[np.float64]:
        """E p_s: the subset's corrections in `base`'s parameter vector (zeros elsewhere)."""
        out = np.zeros(self.base.n_parameters)
        out[self.indices] = self.checked_parameters(parameters)
        return out

    def full_covariance(self, covariance: ArrayLike) -> NDArray[np.float64]:
        """E C E': a (k_s, k_s) covariance of the subset in `base`'s (k, k), zero elsewhere."""
        k, n = self.n_parameters, self.base.n_parameters
        block = np.asarray(covariance, dtype=float)
        if block.shape != (k, k):
            raise InputError(f"covariance of the adjusted parameters must be ({k}, {k}), got {block.shape}")
        full = np.zeros((n, n))
        full[np.ix_(self.indices, self.indices)] = block
        return full

    def project(self, ground: ArrayLike, parameters: ArrayLike | None = None) -> Projection:
        projection = self.base.project(ground, self.full(parameters))
        return Projection(projection.image, projection.ground_partials, projection.sensor_partials[:, :, self.indices])

    def ground_to_image(self, ground: ArrayLike, parameters: ArrayLike | None = None) -> NDArray[np.float64]:
        return self.base.ground_to_image(ground, self.full(parameters))

    def image_to_ground(
        self, image: ArrayLike, height: float, parameters: ArrayLike | None = None
    ) -> NDArray[np.float64]:
        return self.base.image_to_ground(image, height, self.full(parameters))

    def image_to_ground_many(self, images: ArrayLike, height: float) -> NDArray[np.float64]:
        return self.base.image_to_ground_many(images, height)

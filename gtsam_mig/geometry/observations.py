"""Image observations of one ground point and their joint linearisation in a local frame.

Settergren & Merickel (2017), sec 2.1-2.2: image i contributes the measurement x_i with
covariance C_m,i, its sensor model g_i with parameter covariance C_p,i, and, linearised at X,
the residual g_i(X) - x_i, ground partials B_i and the folded image-space covariance
W_i^-1 = C_m,i + A_i C_p,i A_i' (eq 5, 7). :func:`rpc_observation` builds the observation of an
RPC image whose C_m comes from its ERR_RAND.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS

from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.plumbing.errors import CovarianceError, NonFiniteError, ShapeError
from gtsam_mig.plumbing.validation import covariance_matrix, finite_array, finite_number, index_array
from gtsam_mig.sensors.base import SensorModel, SensorStack, StackProjection

if TYPE_CHECKING:  # for rpc_observation's annotation: no RPC code on the path of every observation
    from gtsam_mig.sensors.rpc_error import BiasedRPCModel

# S_22 - S_21^2 / S_11 must exceed this fraction of S_22 for W = S^-1 to count as positive definite.
_PD_RTOL = 1e-12


@dataclass(frozen=True, eq=False)
class ImageObservation:
    """The measurement of one ground point in one image.

    Attributes
    ----------
    sensor : SensorModel
        The image's sensor model g_i with its parameter covariance C_p.
    measurement : (2,)
        x_i, in the image coordinates of `sensor`.
    measurement_covariance : (2, 2)
        C_m,i (image units squared); may be zero when C_p alone explains the error, as in the
        reference testbed.
    image_id : str
        A name for reports.
    """

    sensor: SensorModel
    measurement: NDArray[np.float64]
    measurement_covariance: NDArray[np.float64] = field(default_factory=lambda: np.zeros((2, 2)))
    image_id: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.sensor, SensorModel):
            raise ShapeError(f"sensor must be a SensorModel, got {type(self.sensor).__name__}")
        object.__setattr__(self, "measurement", finite_array(self.measurement, (2,), "measurement"))
        object.__setattr__(
            self,
            "measurement_covariance",
            covariance_matrix(self.measurement_covariance, 2, "measurement_covariance", allow_singular=True),
        )


def cholesky_2x2(covariance: NDArray[np.float64], names: Sequence[str] | None = None) -> NDArray[np.float64]:
    """Lower Cholesky factors L (n, 2, 2) with L L' = `covariance`, vectorised.

    Raises
    ------
    CovarianceError
        Naming the first image whose 2x2 covariance is not positive definite.
    """
    s11, s21, s22 = covariance[:, 0, 0], covariance[:, 1, 0], covariance[:, 1, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.sqrt(s11)
        b = s21 / a
        c2 = s22 - b * b
    bad = ~((s11 > 0) & (c2 > _PD_RTOL * np.abs(s22)))
    if np.any(bad):
        i = int(np.argmax(bad))
        name = f" ({names[i]})" if names is not None and names[i] else ""
        raise CovarianceError(
            f"image {i}{name}: the combined image covariance C_m + A C_p A' = "
            f"{covariance[i].tolist()} is not positive definite"
        )
    lower = np.zeros_like(covariance)
    lower[:, 0, 0] = a
    lower[:, 1, 0] = b
    lower[:, 1, 1] = np.sqrt(c2)
    return lower


def inverse_lower_2x2(lower: NDArray[np.float64]) -> NDArray[np.float64]:
    """Inverses of lower-triangular (n, 2, 2) matrices."""
    inverse = np.zeros_like(lower)
    inverse[:, 0, 0] = 1.0 / lower[:, 0, 0]
    inverse[:, 1, 1] = 1.0 / lower[:, 1, 1]
    inverse[:, 1, 0] = -lower[:, 1, 0] / (lower[:, 0, 0] * lower[:, 1, 1])
    return inverse


@dataclass(frozen=True)
class RayLinearization:
    """All n observations linearised at one ground point X (local ENU metres).

    Attributes
    ----------
    residual : (n, 2)
        g_i(X) - x_i (the negative of the paper's f_i, eq 2).
    ground_partials : (n, 2, 3)
        B_i = dg_i/dX in ENU.
    image_covariance : (n, 2, 2)
        W_i^-1 = C_m,i + A_i C_p,i A_i' (eq 7).
    whitener : (n, 2, 2)
        L_i^-1 with L_i L_i' = W_i^-1, so W_i = L_i^-T L_i^-1.
    sensor_partials : tuple of (2, k_i), optional
        A_i, when every sensor stack provides them (the cross-image terms of correlated images,
        :mod:`gtsam_mig.geometry.correlation`).
    """

    residual: NDArray[np.float64]
    ground_partials: NDArray[np.float64]
    image_covariance: NDArray[np.float64]
    whitener: NDArray[np.float64]
    sensor_partials: tuple[NDArray[np.float64], ...] | None = None

    @cached_property
    def whitened_residual(self) -> NDArray[np.float64]:
        """L_i^-1 (g_i(X) - x_i), (n, 2)."""
        return np.einsum("nij,nj->ni", self.whitener, self.residual)

    @cached_property
    def whitened_partials(self) -> NDArray[np.float64]:
        """L_i^-1 B_i, (n, 2, 3)."""
        return self.whitener @ self.ground_partials

    @cached_property
    def normal_terms(self) -> NDArray[np.float64]:
        """B_i' W_i B_i, (n, 3, 3): image i's term of the normal matrix (eq 7)."""
        wb = self.whitened_partials
        return np.transpose(wb, (0, 2, 1)) @ wb

    def chi_square(self) -> float:
        """sum_i r_i' W_i r_i."""
        return float(np.sum(self.whitened_residual**2))


class ObservationSet:
    """n image observations of one ground point, linearised together with numpy.

    Observations are grouped by sensor class and ground frame; each group is one
    :class:`~gtsam_mig.sensors.base.SensorStack`, so a thousand linearized models cost two
    einsums, not a thousand Python calls.

    Raises
    ------
    ShapeError
        When `observations` is empty or holds something other than ImageObservation.
    """

    def __init__(self, observations: Sequence[ImageObservation]):
        observations = tuple(observations)
        if not observations:
            raise ShapeError("at least one image observation is needed")
        for obs in observations:
            if not isinstance(obs, ImageObservation):
                raise ShapeError(f"expected ImageObservation, got {type(obs).__name__}")
        self.observations = observations
        self.measurements = np.array([o.measurement for o in observations])
        self.measurement_covariances = np.array([o.measurement_covariance for o in observations])
        self.image_ids = [o.image_id for o in observations]
        groups: dict[tuple[type, str], list[int]] = {}
        for i, obs in enumerate(observations):
            groups.setdefault((type(obs.sensor), obs.sensor.crs.to_wkt()), []).append(i)
        self._groups: list[tuple[NDArray[np.intp], SensorStack]] = [
            (np.array(indices), cls.stack([observations[i].sensor for i in indices]))
            for (cls, _), indices in groups.items()
        ]
        # The last linearisation, keyed by (frame, point, with_partials): the solver asks again for
        # the one GTSAM's Marginals just made through the factor.
        self._last: tuple[LocalFrame, bytes, bool, RayLinearization] | None = None

    def __len__(self) -> int:
        return len(self.observations)

    def _name(self, i: int) -> str:
        return f"image {i}" + (f" ({self.image_ids[i]})" if self.image_ids[i] else "")

    def _checked(self, evaluated: StackProjection, indices: NDArray[np.intp], stack: SensorStack) -> StackProjection:
        """A sensor stack's output with the shapes the package needs and finite values, or an
        error naming the first image (and sensor class) at fault: a NaN from a sensor is reported
        where it arises, not as a failed solve downstream."""
        n = len(indices)
        for what, value, shape in (
            ("image coordinates", evaluated.image, (n, 2)),
            ("ground partials", evaluated.ground_partials, (n, 2, 3)),
            ("parameter covariance in image space A C_p A'", evaluated.parameter_image_covariance, (n, 2, 2)),
        ):
            value = np.asarray(value)
            if value.shape != shape:
                raise ShapeError(
                    f"{type(stack.models[0]).__name__} returned {what} of shape {value.shape} for {n} image(s); expected {shape}"
                )
            if np.isfinite(value).all():
                continue
            bad = ~np.all(np.isfinite(value.reshape(n, -1)), axis=1)
            if np.any(bad):
                k = int(np.argmax(bad))
                raise NonFiniteError(
                    f"{self._name(int(indices[k]))}: its {type(stack.models[k]).__name__} returned non-finite {what} "
                    f"{value[k].tolist()}"
                )
        return evaluated

    def subset(self, indices: ArrayLike) -> ObservationSet:
        """The observations at `indices` (in that order), sharing this set's stacked models."""
        chosen = index_array(indices, len(self), "subset indices", distinct=True)
        if chosen.size == 0:
            raise ShapeError("a subset needs at least one index")
        part = object.__new__(ObservationSet)
        part.observations = tuple(self.observations[i] for i in chosen)
        part.measurements = self.measurements[chosen]
        part.measurement_covariances = self.measurement_covariances[chosen]
        part.image_ids = [self.image_ids[i] for i in chosen]
        part._groups = []
        for indices_in_group, stack in self._groups:
            mask = np.isin(chosen, indices_in_group)
            if mask.any():
                positions = np.searchsorted(indices_in_group, chosen[mask])
                part._groups.append((np.nonzero(mask)[0], stack.subset(positions)))
        part._last = None
        return part

    @property
    def crs_list(self) -> list[CRS]:
        """The ground frames of the sensor groups."""
        return [stack.crs for _, stack in self._groups]

    @property
    def groups(self) -> list[tuple[NDArray[np.intp], SensorStack]]:
        """(indices into the observations, their sensor stack) per sensor class and frame."""
        return list(self._groups)

    def linearize(self, frame: LocalFrame, ground_enu: ArrayLike, with_partials: bool = True) -> RayLinearization:
        """Evaluate every observation at the ground point `ground_enu` of `frame`.

        With `with_partials` False the ground partials are not carried into ENU (their
        :attr:`RayLinearization.ground_partials` stay in the sensors' frames): enough for the
        residuals and weights, and one frame Jacobian cheaper.

        Raises
        ------
        CovarianceError
            When some image's combined covariance is not positive definite.
        NonFiniteError, ShapeError
            When a sensor returns NaN, infinite or wrongly shaped values (naming the image), or
            the normal matrix B' W B overflows.
        """
        x = finite_array(ground_enu, (3,), "ground point (ENU)")
        last = self._last
        if last is not None and last[0] is frame and last[1] == x.tobytes() and (last[2] or not with_partials):
            return last[3]
        n = len(self)
        image = np.empty((n, 2))
        partials = np.empty((n, 2, 3))
        covariance = self.measurement_covariances.copy()
        sensor_partials: list[NDArray[np.float64] | None] = [None] * n
        for indices, stack in self._groups:
            if with_partials:
                point, jacobian = frame.point_and_jacobian(x, stack.crs)
                evaluated = self._checked(stack.project(point), indices, stack)
                partials[indices] = evaluated.ground_partials @ jacobian
            else:
                evaluated = self._checked(stack.project(frame.to_crs(x, stack.crs)), indices, stack)
                partials[indices] = evaluated.ground_partials
            image[indices] = evaluated.image
            covariance[indices] += evaluated.parameter_image_covariance
            if evaluated.sensor_partials is not None:
                for i, a in zip(indices, evaluated.sensor_partials):
                    sensor_partials[i] = a
        lower = cholesky_2x2(covariance, self.image_ids)
        linearization = RayLinearization(
            residual=image - self.measurements,
            ground_partials=partials,
            image_covariance=covariance,
            whitener=inverse_lower_2x2(lower),
            sensor_partials=None if any(a is None for a in sensor_partials) else tuple(sensor_partials),
        )
        # B' W B is finite iff its trace, the sum of squares of the whitened partials, is (it is
        # positive semidefinite, so no entry exceeds the trace).
        if with_partials:
            with np.errstate(over="ignore"):
                squares = np.sum(linearization.whitened_partials**2, axis=(1, 2))
                overflow = not np.isfinite(squares.sum())
            if overflow:
                i = int(np.argmin(np.isfinite(squares)))  # 0 when only the sum overflows
                raise NonFiniteError(
                    f"{self._name(i)}: the normal matrix B' W B overflows (ground partials "
                    f"{np.abs(partials[i]).max():.3g} per metre, combined covariance {np.abs(covariance[i]).max():.3g})"
                )
        self._last = (frame, x.tobytes(), with_partials, linearization)
        return linearization


def rpc_observation(
    model: BiasedRPCModel, measurement: ArrayLike, pixel_sigma: float = 0.0, image_id: str = ""
) -> ImageObservation:
    """An RPC image's measurement with C_m = ERR_RAND in pixels plus `pixel_sigma`^2 I (the matching);
    the image's bias, from ERR_BIAS, is the model's C_p (:class:`~gtsam_mig.sensors.rpc_error.BiasedRPCModel`)."""
    covariance = model.random_covariance + finite_number(pixel_sigma, "pixel_sigma", minimum=0.0) ** 2 * np.eye(2)
    return ImageObservation(model, measurement, covariance, image_id or model.rpc.name)

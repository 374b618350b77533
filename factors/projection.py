"""Pushbroom (any sensor model) projection factors on a ground point, for any GTSAM graph.

Settergren & Merickel (2017), sec 2.1-2.2. Three forms, all on a ground point held as a Point3
in a :class:`~gtsam_mig.geodesy.frames.LocalFrame` (ENU metres):

(a) :func:`projection_factor` -- one image, sensor-parameter noise folded into the weight:
    error W^(1/2) (g(X) - x) with W = (C_m + A C_p A')^-1 (eq 5, 7); A and B are re-evaluated at
    every linearisation, W is held fixed within one (the paper's iterative MIG, sec 2.1).
(b) :func:`explicit_projection_factor` -- one image on (ground point, parameter corrections p)
    with noise C_m, plus :func:`sensor_parameter_prior` (C_p) on p. Images' p can be shared by
    many ground points (bundle adjustment); eliminating p gives back (a) (Schur complement).
(c) :func:`batched_projection_factor` -- all n images of one ground point in one factor and one
    vectorised numpy call (the "integrated factor" pattern): the same error as n factors (a),
    without n Python callbacks and n copies of the optimizer's Values.

:func:`linearized_projection_factor` is (a) linearised at a point as a built-in GTSAM factor,
for optimizers that clone factors (``gtsam.GncLMOptimizer``).

Correlated images (:mod:`gtsam_mig.geometry.correlation`): :func:`correlated_projection_factor` is
form (c) with the joint 2n x 2n Sigma = C_m + A C_p A', and :func:`joint_parameter_prior` the
prior of form (b) over the parameter keys of one correlation group.

The Jacobians are analytic: L^-1 B for (a)/(c) (with W = L^-T L^-1), [B, A] for (b); every shape
is checked before it reaches GTSAM, where a wrong-height Jacobian would crash the interpreter.

Noise models: every factor takes ``loss=`` (a :class:`~gtsam_mig.factors.losses.RobustLoss` or its name),
which wraps the factor's noise model in ``gtsam.noiseModel.Robust`` on the whitened error norm of
one image (in sigmas), and (a), (b) and the prior take ``noise_model=`` to replace the default
one (GTSAM's ``CustomFactor`` has no ``clone``, so ``cloneWithNewNoiseModel`` cannot do it
afterwards). The batched form (c) refuses a loss: GTSAM's kernel would act on the norm of all 2n
rows together and down-weight every image of the point at once.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial

import gtsam
import numpy as np
from numpy.typing import NDArray

from gtsam_mig.factors.losses import RobustLoss, as_loss
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.geometry.correlation import JointParameterCovariance
from gtsam_mig.geometry.observations import ImageObservation, ObservationSet
from gtsam_mig.plumbing.errors import CovarianceError, InputError, ShapeError
from gtsam_mig.plumbing.validation import covariance_matrix
from gtsam_mig.sensors.base import SensorModel


def checked_jacobian(matrix: NDArray[np.float64], rows: int, cols: int, what: str) -> NDArray[np.float64]:
    """`matrix` as a C-contiguous float (rows x cols) array, or a ShapeError."""
    if matrix.shape != (rows, cols):
        raise ShapeError(f"{what}: Jacobian of shape {matrix.shape}, the factor needs ({rows}, {cols})")
    if not np.all(np.isfinite(matrix)):
        raise ShapeError(f"{what}: Jacobian contains NaN or infinite values")
    return np.ascontiguousarray(matrix, dtype=float)


def _folded_error(
    observations: ObservationSet,
    frame: LocalFrame,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    jacobians: list[NDArray[np.float64]] | None,
) -> NDArray[np.float64]:
    """Whitened error L_i^-1 (g_i(X) - x_i) of all images, stacked (2n,).

    :param observations: the images of the ground point
    :param frame: the local frame of the ground point variable
    :param this: the factor, whose only key is the ground point
    :param values: the current estimate
    :param jacobians: if not None, receives d(error)/dX (2n x 3) at index 0
    :returns: the whitened error (the noise model is the unit model)
    """
    linearization = observations.linearize(frame, values.atPoint3(this.keys()[0]), jacobians is not None)
    error = linearization.whitened_residual.ravel()
    if jacobians is not None:
        jacobians[0] = checked_jacobian(
            linearization.whitened_partials.reshape(-1, 3), error.size, 3, "folded projection factor"
        )
    return error


def _noise(
    default: gtsam.noiseModel.Base, noise_model: gtsam.noiseModel.Base | None, loss: RobustLoss | str | None, what: str
) -> gtsam.noiseModel.Base:
    """The factor's noise model: `noise_model` (checked against the error dimension) or
    `default`, wrapped in GTSAM's robust kernel when a loss is given."""
    model = default
    if noise_model is not None:
        if not isinstance(noise_model, gtsam.noiseModel.Base):
            raise InputError(f"{what}: noise_model must be a gtsam.noiseModel, got {type(noise_model).__name__}")
        if noise_model.dim() != default.dim():
            raise ShapeError(f"{what}: noise model of dimension {noise_model.dim()}, the factor needs {default.dim()}")
        model = noise_model
    robust = as_loss(loss)
    return model if robust is None else robust.wrap(model)


def batched_projection_factor(
    observations: Sequence[ImageObservation] | ObservationSet,
    frame: LocalFrame,
    ground_key: int,
    *,
    loss: RobustLoss | str | None = None,
) -> gtsam.CustomFactor:
    """Form (c): one factor holding the n rays of one ground point (eq 4-7).

    Parameters
    ----------
    observations : sequence of ImageObservation, or ObservationSet
        The n images of the point.
    frame : LocalFrame
        The frame in which the Point3 at `ground_key` is expressed.
    ground_key : int
        The ground point's key.

    loss : None
        Refused for n > 1 (module docstring): use :func:`projection_factor` per image for a
        robust graph.

    Returns
    -------
    gtsam.CustomFactor
        Error dimension 2n, unit noise model; ``factor.error(values)`` = 0.5 sum_i r_i' W_i r_i.
    """
    bundle = observations if isinstance(observations, ObservationSet) else ObservationSet(observations)
    if loss is not None and len(bundle) > 1:
        raise InputError(
            "a robust loss on the batched factor would act on all images of the point together; "
            "use one projection_factor per image (or gtsam_mig.estimation.mig's robust estimation)"
        )
    return gtsam.CustomFactor(
        _noise(gtsam.noiseModel.Unit.Create(2 * len(bundle)), None, loss, "batched projection factor"),
        [ground_key],
        partial(_folded_error, bundle, frame),
    )


def projection_factor(
    observation: ImageObservation,
    frame: LocalFrame,
    ground_key: int,
    *,
    noise_model: gtsam.noiseModel.Base | None = None,
    loss: RobustLoss | str | None = None,
) -> gtsam.CustomFactor:
    """Form (a): one image's folded-weight factor on the ground point (eq 5, 7).

    The error is already whitened by W^(1/2), so its noise model is the 2-D unit model; a
    `noise_model` given here scales that whitened error (e.g. ``Isotropic.Sigma(2, s)`` inflates
    the image's covariance by s^2), and `loss` makes it robust (threshold in sigmas).
    """
    return gtsam.CustomFactor(
        _noise(gtsam.noiseModel.Unit.Create(2), noise_model, loss, "projection factor"),
        [ground_key],
        partial(_folded_error, ObservationSet([observation]), frame),
    )


def linearized_projection_factor(
    observation: ImageObservation,
    frame: LocalFrame,
    ground_key: int,
    at: NDArray[np.float64] | None = None,
    *,
    loss: RobustLoss | str | None = None,
) -> gtsam.PriorFactorPoint3:
    """Form (a) linearised at `at` (ENU of `frame`, default its origin), as a GTSAM ``PriorFactorPoint3``.

    Its whitened error is R (X - P) with the rank-2 square-root information R = [L^-1 B; 0]
    (3 x 3, last row zero) and P = at - (L^-1 B)^+ L^-1 (g(at) - x): at `at` it equals form (a)'s
    whitened error and Jacobian (plus a zero row); away from `at` it differs by the sensor's
    nonlinearity (for linearized sensor models only the map projection's, ~1e-6 over metres):
    rebuild it at the new point and repeat (Gauss-Newton). Unlike the CustomFactor
    forms it can be cloned, which ``gtsam.GncLMOptimizer`` needs: GNC re-weights every factor by
    ``cloneWithNewNoiseModel``, and GTSAM's CustomFactor has no ``clone``. Each factor carries 2
    degrees of freedom, not the 3 of its dimension: set GNC's inlier thresholds from chi-square(2).
    """
    point = np.zeros(3) if at is None else np.asarray(at, dtype=float)
    linearization = ObservationSet([observation]).linearize(frame, point)
    whitened_partials = linearization.whitened_partials[0]
    prior = point - np.linalg.pinv(whitened_partials) @ linearization.whitened_residual[0]
    root_information = np.vstack([whitened_partials, np.zeros((1, 3))])
    default = gtsam.noiseModel.Gaussian.SqrtInformation(root_information)
    return gtsam.PriorFactorPoint3(ground_key, prior, _noise(default, None, loss, "linearized projection factor"))


def _explicit_error(
    observation: ImageObservation,
    frame: LocalFrame,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    jacobians: list[NDArray[np.float64]] | None,
) -> NDArray[np.float64]:
    """Unwhitened error g(p, X) - x of one image (noise model C_m).

    :param this: the factor; keys (ground point, parameter corrections)
    :param jacobians: if not None, receives B (2 x 3, ENU) and A (2 x k)
    :returns: the unwhitened error (2,)
    """
    ground_key, parameter_key = this.keys()
    sensor = observation.sensor
    x = values.atPoint3(ground_key)
    p = values.atVector(parameter_key)
    projection = sensor.project(frame.to_crs(x, sensor.crs)[None, :], p)
    error = projection.image[0] - observation.measurement
    if jacobians is not None:
        jacobians[0] = checked_jacobian(
            projection.ground_partials[0] @ frame.jacobian_to_crs(x, sensor.crs), 2, 3, "explicit factor (ground)"
        )
        jacobians[1] = checked_jacobian(
            projection.sensor_partials[0], 2, sensor.n_parameters, "explicit factor (parameters)"
        )
    return error


def explicit_projection_factor(
    observation: ImageObservation,
    frame: LocalFrame,
    ground_key: int,
    parameter_key: int,
    *,
    noise_model: gtsam.noiseModel.Base | None = None,
    loss: RobustLoss | str | None = None,
) -> gtsam.CustomFactor:
    """Form (b): one image on (ground point, parameter corrections p), noise C_m (eq 2-3).

    Add :func:`sensor_parameter_prior` once per image for C_p; many ground points of the image
    then share its `parameter_key`. `noise_model` replaces the default
    ``Gaussian.Covariance(C_m)``; `loss` wraps it in a robust kernel (threshold in sigmas).

    Raises
    ------
    CovarianceError
        When C_m is singular (e.g. zero, as in the reference testbed): this form needs a proper
        measurement noise; use the folded forms (a) or (c) instead.
    """
    covariance = observation.measurement_covariance
    if np.linalg.eigvalsh(covariance)[0] <= 1e-12 * max(np.trace(covariance), np.finfo(float).tiny):
        raise CovarianceError(
            f"image {observation.image_id or '?'}: the explicit-parameter factor needs a positive definite "
            "measurement covariance C_m; with C_m = 0 use the folded factor"
        )
    return gtsam.CustomFactor(
        _noise(gtsam.noiseModel.Gaussian.Covariance(covariance), noise_model, loss, "explicit projection factor"),
        [ground_key, parameter_key],
        partial(_explicit_error, observation, frame),
    )


#: Eigenvalues of C_p's correlation matrix below this count as zero (no prior in that direction).
PRIOR_RANK_RTOL = 1e-12


def prior_square_root(covariance: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rows R (r x k, r = rank C_p) whose R' R is the information of a possibly singular prior.

    The prior constrains the range of C_p only; a direction of zero variance gets no prior
    (the convention of :mod:`gtsam_mig.estimation.bundle`, where C_p = 0 means "no prior"). The rank is
    decided on the correlation matrix P = D^-1 C_p D^-1 (D the standard deviations), since the
    parameters mix units (metres and radians per second squared: the testbed's variances span
    15 orders of magnitude, all genuine): R = P^(+1/2) D^-1 on the parameters with a variance.
    For a C_p whose non-zero-variance block is regular (zero-variance parameters, the usual
    case) R' R is exactly that block's inverse.
    """
    k = len(covariance)
    sigma = np.sqrt(np.clip(np.diag(covariance), 0.0, None))
    used = np.flatnonzero(sigma > 0)
    correlation = covariance[np.ix_(used, used)] / np.outer(sigma[used], sigma[used])
    eigenvalues, vectors = np.linalg.eigh(correlation)
    keep = eigenvalues > PRIOR_RANK_RTOL * max(float(eigenvalues.max(initial=0.0)), np.finfo(float).tiny)
    root = np.zeros((int(keep.sum()), k))
    root[:, used] = (vectors[:, keep] / np.sqrt(eigenvalues[keep])).T / sigma[used]
    return root


def sensor_parameter_prior(
    sensor: SensorModel,
    parameter_key: int,
    *,
    noise_model: gtsam.noiseModel.Base | None = None,
    loss: RobustLoss | str | None = None,
) -> gtsam.PriorFactorVector:
    """The prior p ~ N(0, C_p) on an image's parameter corrections (the W^p term of Phi, sec 2.1).

    A singular C_p (e.g. ``BiasedRPCModel(..., affine=True, affine_sigma=0)``, or an ISD file's
    EPH/ATT covariance, which says nothing of rates) constrains its range only, through the
    square-root information :func:`prior_square_root` padded with zero rows -- the same prior
    :func:`~gtsam_mig.estimation.bundle.solve_bundle` uses; ``Gaussian.Covariance`` of it would be NaN.
    `noise_model` replaces this default; `loss` makes the prior robust (a wrong ERR_BIAS, say),
    threshold in sigmas of the whole k-vector.

    Raises
    ------
    CovarianceError
        C_p is not symmetric positive semidefinite, or all zero (no prior: add no factor).
    """
    k = sensor.n_parameters
    covariance = covariance_matrix(sensor.parameter_covariance, k, "parameter covariance C_p", allow_singular=True)
    root = prior_square_root(covariance)
    if len(root) == 0 and noise_model is None:
        raise CovarianceError("C_p is zero: the image has no parameter prior, so add no prior factor")
    if len(root) == k:
        default = gtsam.noiseModel.Gaussian.Covariance(covariance)
    else:
        default = gtsam.noiseModel.Gaussian.SqrtInformation(np.vstack([root, np.zeros((k - len(root), k))]), False)
    return gtsam.PriorFactorVector(parameter_key, np.zeros(k), _noise(default, noise_model, loss, "parameter prior"))


def _correlated_error(
    observations: ObservationSet,
    correlation: JointParameterCovariance,
    frame: LocalFrame,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    jacobians: list[NDArray[np.float64]] | None,
) -> NDArray[np.float64]:
    """L^-1 (g(X) - x) of all images with Sigma = L L' the joint image covariance (2n,), and L^-1 B."""
    joint = correlation.linearize(observations.linearize(frame, values.atPoint3(this.keys()[0])))
    error = joint.whitened_residual
    if jacobians is not None:
        jacobians[0] = checked_jacobian(joint.whitened_partials, error.size, 3, "correlated projection factor")
    return error


def correlated_projection_factor(
    observations: Sequence[ImageObservation] | ObservationSet,
    correlation: JointParameterCovariance,
    frame: LocalFrame,
    ground_key: int,
) -> gtsam.CustomFactor:
    """Form (c) for correlated images: one factor on the point whose noise is the full 2n x 2n
    Sigma = C_m + A C_p A' of :mod:`gtsam_mig.geometry.correlation` (eq 5, 7 with the joint C_p).

    The error is whitened inside the factor by the Cholesky factor of Sigma, re-evaluated at
    every linearisation as W is in form (c); at a fixed linearisation point it equals
    ``gtsam.noiseModel.Gaussian.Covariance(Sigma)`` on the raw error g(X) - x (tested).
    ``factor.error(values)`` = 0.5 r' Sigma^-1 r.

    Raises
    ------
    ShapeError, InputError, CovarianceError
        `correlation` is not the joint of these images (:meth:`JointParameterCovariance.check_observations`).
    """
    bundle = observations if isinstance(observations, ObservationSet) else ObservationSet(observations)
    correlation.check_observations(bundle)
    return gtsam.CustomFactor(
        gtsam.noiseModel.Unit.Create(2 * len(bundle)), [ground_key], partial(_correlated_error, bundle, correlation, frame)
    )


def _stacked_parameters(
    sizes: tuple[int, ...], this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list[NDArray[np.float64]] | None
) -> NDArray[np.float64]:
    """(p_1, ..., p_m) stacked; d/dp_j is the identity in rows offsets[j]:offsets[j + 1]."""
    keys = this.keys()
    if jacobians is not None:
        total, start = sum(sizes), 0
        for j, k in enumerate(sizes):
            block = np.zeros((total, k))
            block[start : start + k] = np.eye(k)
            jacobians[j] = block
            start += k
    return np.concatenate([values.atVector(key) for key in keys])


def joint_parameter_prior(correlation: JointParameterCovariance, group: int, keys: Sequence[int]) -> gtsam.CustomFactor:
    """The prior (p_i)_(i in group) ~ N(0, C_p,group) over the parameter keys of one correlation
    group: the explicit form (b) of correlated images, a GTSAM factor on several keys.

    Replaces the group's per-image :func:`sensor_parameter_prior`; the images' projection factors
    and any factors of a user's own graph on the same keys compose with it. A singular joint
    constrains its range only (:func:`prior_square_root`).

    Raises
    ------
    InputError
        `group` out of range, or not one key per image of the group.
    """
    if not 0 <= group < len(correlation.groups):
        raise InputError(f"correlation group {group} does not exist (the joint has {len(correlation.groups)})")
    members = correlation.groups[group]
    keys = list(keys)
    if len(keys) != len(members.images):
        raise InputError(f"{len(keys)} keys for the {len(members.images)} images of correlation group {group}")
    covariance = members.matrix
    root = prior_square_root(covariance)
    if len(root) == len(covariance):
        noise = gtsam.noiseModel.Gaussian.Covariance(covariance)
    else:
        noise = gtsam.noiseModel.Gaussian.SqrtInformation(np.vstack([root, np.zeros((len(covariance) - len(root), len(covariance)))]), False)
    sizes = tuple(int(s) for s in np.diff(members.offsets))
    return gtsam.CustomFactor(noise, keys, partial(_stacked_parameters, sizes))

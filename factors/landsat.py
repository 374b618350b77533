"""Linear SOM factors of the Landsat-D MSS control-point filter (Levine 1981), for GTSAM.

Every factor is a ``gtsam.JacobianFactor`` (the problem is linear in the deviations), so a
filter is a ``gtsam.GaussianFactorGraph``; keys are the caller's.

* :func:`control_point_factor` -- eq (1)-(3): Delta X = mu delta + xi, xi ~ N(0, R),
  R = diag(sigma1^2, sigma2^2); error |Delta X - mu delta|^2_R, whose sum over the control points
  is -2 L(delta) of eq (5).
* :func:`control_point_rate_factor` -- eq (18): delta(t) = alpha + beta t, so the same error with
  mu alpha + t mu beta, on two keys (the L(alpha, beta) after eq 18).
* :func:`deviation_prior` -- an initial uncertainty (Table 2) as a zero-mean prior, which turns the
  maximum-likelihood filter of eq (9)-(14) into the prior-weighted MAP estimate.

Each takes ``noise_model=`` instead of its sigmas: a ``gtsam.noiseModel.Diagonal`` (Isotropic and
Unit are Diagonal), the only kind GTSAM's Python ``JacobianFactor`` constructor accepts. **No
robust kernel**: a ``gtsam.noiseModel.Robust`` cannot ride on a linear JacobianFactor in a
``GaussianFactorGraph`` -- elimination is plain least squares and never reweights -- so it is
refused with an :class:`~gtsam_mig.plumbing.errors.InputError`; robustness for the filter is the data
snooping of :meth:`gtsam_mig.landsat.filter.ControlPointFilter.fit_rejecting_outliers`.
"""

from __future__ import annotations

import gtsam
import numpy as np
from numpy.typing import ArrayLike

from gtsam_mig.plumbing.errors import InputError, ShapeError
from gtsam_mig.plumbing.validation import finite_array, positive_sigmas


def _noise(
    sigmas: ArrayLike | None, noise_model: gtsam.noiseModel.Base | None, dim: int | None, what: str
) -> gtsam.noiseModel.Diagonal:
    """`noise_model` (checked) or Diagonal.Sigmas(`sigmas`); exactly one of them."""
    if noise_model is None:
        if sigmas is None:
            raise InputError(f"{what}: give sigmas or noise_model")
        return gtsam.noiseModel.Diagonal.Sigmas(positive_sigmas(sigmas, dim, f"{what} sigmas"))
    if sigmas is not None:
        raise InputError(f"{what}: give sigmas or noise_model, not both")
    if isinstance(noise_model, gtsam.noiseModel.Robust):
        raise InputError(
            f"{what}: a robust kernel cannot ride on a linear JacobianFactor (a GaussianFactorGraph is solved by "
            "plain least squares, never reweighted); use ControlPointFilter.fit_rejecting_outliers for blunders")
    if isinstance(noise_model, gtsam.noiseModel.Constrained) or not isinstance(noise_model, gtsam.noiseModel.Diagonal):
        raise InputError(
            f"{what}: noise_model must be a gtsam.noiseModel.Diagonal (Isotropic, Unit; not Constrained), the kind "
            f"GTSAM's Python JacobianFactor accepts; got {type(noise_model).__name__}")
    if dim is not None and noise_model.dim() != dim:
        raise ShapeError(f"{what}: noise model of dimension {noise_model.dim()}, the factor needs {dim}")
    return noise_model


def control_point_factor(
    mu: ArrayLike, displacement: ArrayLike, sigmas: ArrayLike | None, key: int, *,
    noise_model: gtsam.noiseModel.Diagonal | None = None,
) -> gtsam.JacobianFactor:
    """One control point on the deviation vector delta (eq 1-3).

    :param sigmas: (sigma1, sigma2) in metres, or None with `noise_model`.
    :param noise_model: a 2-dimensional ``gtsam.noiseModel.Diagonal`` instead of `sigmas`.
    :return: the JacobianFactor of the unwhitened error Delta X - mu delta.
    """
    partials = finite_array(mu, (2, None), "mu")
    return gtsam.JacobianFactor(
        key, partials, finite_array(displacement, (2,), "displacement"), _noise(sigmas, noise_model, 2, "control point factor")
    )


def control_point_rate_factor(
    mu: ArrayLike, time: float, displacement: ArrayLike, sigmas: ArrayLike | None, alpha_key: int, beta_key: int, *,
    noise_model: gtsam.noiseModel.Diagonal | None = None,
) -> gtsam.JacobianFactor:
    """One control point imaged at `time` (s from the scene centre) on (alpha, beta), eq (18).

    :param noise_model: a 2-dimensional ``gtsam.noiseModel.Diagonal`` instead of `sigmas`.
    :return: the JacobianFactor of Delta X - mu alpha - t mu beta.
    """
    partials = finite_array(mu, (2, None), "mu")
    t = float(finite_array(time, (), "time"))
    return gtsam.JacobianFactor(
        alpha_key, partials, beta_key, t * partials,
        finite_array(displacement, (2,), "displacement"), _noise(sigmas, noise_model, 2, "control point rate factor"),
    )


def deviation_prior(
    sigmas: ArrayLike | None, key: int, *, noise_model: gtsam.noiseModel.Diagonal | None = None, size: int | None = None
) -> gtsam.JacobianFactor:
    """delta ~ N(0, diag(sigmas^2)) on `key`; or N(0, `noise_model`) of dimension `size`
    (default the model's)."""
    model = _noise(sigmas, noise_model, size, "deviation prior")
    n = model.dim()
    return gtsam.JacobianFactor(key, np.eye(n), np.zeros(n), model)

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
"""

from __future__ import annotations

import gtsam
import numpy as np
from numpy.typing import ArrayLike

from gtsam_mig.validation import finite_array, positive_sigmas


def _measurement_noise(sigmas: ArrayLike) -> gtsam.noiseModel.Diagonal:
    return gtsam.noiseModel.Diagonal.Sigmas(positive_sigmas(sigmas, 2, "measurement sigmas (sigma1, sigma2)"))


def control_point_factor(mu: ArrayLike, displacement: ArrayLike, sigmas: ArrayLike, key: int) -> gtsam.JacobianFactor:
    """One control point on the deviation vector delta (eq 1-3)."""
    partials = finite_array(mu, (2, None), "mu")
    return gtsam.JacobianFactor(
        key, partials, finite_array(displacement, (2,), "displacement"), _measurement_noise(sigmas)
    )


def control_point_rate_factor(
    mu: ArrayLike, time: float, displacement: ArrayLike, sigmas: ArrayLike, alpha_key: int, beta_key: int
) -> gtsam.JacobianFactor:
    """One control point imaged at `time` (s from the scene centre) on (alpha, beta), eq (18)."""
    partials = finite_array(mu, (2, None), "mu")
    t = float(finite_array(time, (), "time"))
    return gtsam.JacobianFactor(
        alpha_key, partials, beta_key, t * partials,
        finite_array(displacement, (2,), "displacement"), _measurement_noise(sigmas),
    )


def deviation_prior(sigmas: ArrayLike, key: int) -> gtsam.JacobianFactor:
    """delta ~ N(0, diag(sigmas^2)) on `key`."""
    s = positive_sigmas(sigmas, None, "prior sigmas")
    return gtsam.JacobianFactor(key, np.eye(len(s)), np.zeros(len(s)), gtsam.noiseModel.Diagonal.Sigmas(s))

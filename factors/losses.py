"""Robust losses for MIG and bundle adjustment, as GTSAM's own ``noiseModel.mEstimator`` kernels.

A loss acts on the whitened error norm of one measurement block, s = sqrt(v' C^-1 v) -- the
error in standard deviations -- so its threshold is in sigmas whatever the block's units.
:meth:`RobustLoss.estimator` is the GTSAM kernel (wrap any factor's noise model with
:meth:`RobustLoss.wrap`); :meth:`RobustLoss.weights` is the same IRLS weight w(s) = rho'(s)/s
vectorised in numpy, for estimators that build their linear factors themselves (checked against
GTSAM's ``weight`` in the tests); :meth:`RobustLoss.curvature` is rho''(s), for telling a
minimum of the robust cost from a ridge (:func:`gtsam_mig.estimation.bundle.solve_bundle`).

A robust loss finds the solution; it does not give an honest covariance. The Marginals of a
robust-weighted graph describe a problem whose outlying measurements were down-weighted by
data-dependent factors, so the estimators report covariances from a plain Gaussian fit of the
inlier set (see :mod:`gtsam_mig.estimation.snooping`).

Default thresholds are the usual 95%-efficiency constants for Gaussian data (Huber 1.345,
Cauchy 2.3849, Tukey 4.6851; Holland & Welsch 1977); Geman-McClure and Welsch use 2.0 and 2.9846.
NASA Ames Stereo Pipeline's bundle_adjust uses the Cauchy loss by default, with its threshold in
pixels (0.5); here ``RobustLoss("cauchy", 0.5 / pixel_sigma)`` is the same.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import gtsam
import numpy as np
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.plumbing.validation import finite_number

LossKind = Literal["huber", "cauchy", "tukey", "geman_mcclure", "welsch"]

DEFAULT_THRESHOLDS: dict[str, float] = {
    "huber": 1.345,
    "cauchy": 2.3849,
    "tukey": 4.6851,
    "geman_mcclure": 2.0,
    "welsch": 2.9846,
}

_ESTIMATORS = {
    "huber": gtsam.noiseModel.mEstimator.Huber,
    "cauchy": gtsam.noiseModel.mEstimator.Cauchy,
    "tukey": gtsam.noiseModel.mEstimator.Tukey,
    "geman_mcclure": gtsam.noiseModel.mEstimator.GemanMcClure,
    "welsch": gtsam.noiseModel.mEstimator.Welsch,
}


@dataclass(frozen=True)
class RobustLoss:
    """A robust loss on the whitened error norm (in sigmas).

    Parameters
    ----------
    kind : {'huber', 'cauchy', 'tukey', 'geman_mcclure', 'welsch'}
    threshold : float, optional
        The kernel's constant k in sigmas (default :data:`DEFAULT_THRESHOLDS`).
    """

    kind: LossKind = "cauchy"
    threshold: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in _ESTIMATORS:
            raise InputError(f"unknown robust loss {self.kind!r}; use one of {sorted(_ESTIMATORS)}")
        k = DEFAULT_THRESHOLDS[self.kind] if self.threshold is None else self.threshold
        object.__setattr__(self, "threshold", finite_number(k, "robust threshold (sigmas)", minimum=0.0, strict=True))

    def estimator(self) -> gtsam.noiseModel.mEstimator.Base:
        """GTSAM's kernel for this loss."""
        return _ESTIMATORS[self.kind].Create(self.threshold)

    def wrap(self, noise_model: gtsam.noiseModel.Base) -> gtsam.noiseModel.Robust:
        """`noise_model` made robust: ``gtsam.noiseModel.Robust(estimator, noise_model)``."""
        return gtsam.noiseModel.Robust.Create(self.estimator(), noise_model)

    def weights(self, distance: ArrayLike) -> NDArray[np.float64]:
        """IRLS weights w(s) = rho'(s) / s at whitened error norms s (any shape), as GTSAM's ``weight``."""
        s = np.abs(np.asarray(distance, dtype=float))
        k = self.threshold
        if self.kind == "huber":
            return np.where(s <= k, 1.0, k / np.maximum(s, k))
        if self.kind == "cauchy":
            return k**2 / (k**2 + s**2)
        if self.kind == "tukey":
            return np.where(s <= k, (1.0 - (s / k) ** 2) ** 2, 0.0)
        if self.kind == "geman_mcclure":
            return k**4 / (k**2 + s**2) ** 2
        return np.exp(-((s / k) ** 2))  # welsch

    def curvature(self, distance: ArrayLike) -> NDArray[np.float64]:
        """rho''(s), the second derivative of the loss along the error (negative where the loss
        bends over: Cauchy beyond s = k, Tukey beyond k / sqrt(5), ...)."""
        s = np.abs(np.asarray(distance, dtype=float))
        k = self.threshold
        if self.kind == "huber":
            return np.where(s <= k, 1.0, 0.0)
        if self.kind == "cauchy":
            return k**2 * (k**2 - s**2) / (k**2 + s**2) ** 2
        u = (s / k) ** 2
        if self.kind == "tukey":
            return np.where(s <= k, (1.0 - u) * (1.0 - 5.0 * u), 0.0)
        if self.kind == "geman_mcclure":
            return k**4 * (k**2 - 3.0 * s**2) / (k**2 + s**2) ** 3
        return np.exp(-u) * (1.0 - 2.0 * u)  # welsch

    def loss(self, distance: ArrayLike) -> NDArray[np.float64]:
        """rho(s), with rho(s) = s^2 / 2 near zero (GTSAM's ``loss``)."""
        s = np.abs(np.asarray(distance, dtype=float))
        k = self.threshold
        if self.kind == "huber":
            return np.where(s <= k, 0.5 * s**2, k * s - 0.5 * k**2)
        if self.kind == "cauchy":
            return 0.5 * k**2 * np.log1p((s / k) ** 2)
        if self.kind == "tukey":
            inside = k**2 / 6.0 * (1.0 - (1.0 - (np.minimum(s, k) / k) ** 2) ** 3)
            return np.where(s <= k, inside, k**2 / 6.0)
        if self.kind == "geman_mcclure":
            return 0.5 * k**2 * s**2 / (k**2 + s**2)
        return 0.5 * k**2 * (1.0 - np.exp(-((s / k) ** 2)))  # welsch


def as_loss(loss: RobustLoss | str | None) -> RobustLoss | None:
    """None, a :class:`RobustLoss`, or a kind name with its default threshold."""
    if loss is None or isinstance(loss, RobustLoss):
        return loss
    if isinstance(loss, str):
        return RobustLoss(loss)  # type: ignore[arg-type]
    raise InputError(f"loss must be a RobustLoss, a loss name or None, got {type(loss).__name__}")

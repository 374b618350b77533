"""Accuracy figures of a ground-point estimate: CE90, LE90, reference variance and its test.

Notation follows Settergren & Merickel (2017): the ground covariance is C^g = (B' W B)^-1
(eq 6); horizontal error is the 2D (East, North) part of C^g expressed in a local ENU frame,
vertical error its Up variance.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.polynomial import chebyshev
from numpy.typing import ArrayLike, NDArray
from scipy import optimize, special, stats

from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.plumbing.validation import covariance_matrix

#: CE90 / sigma of a *circular* normal error: sqrt(-2 ln 0.1) = 2.1460.
CE90_CIRCULAR_FACTOR = float(np.sqrt(-2.0 * np.log(0.1)))
#: LE90 / sigma of a 1D normal error: Phi^-1(0.95) = 1.6449.
LE90_FACTOR = float(stats.norm.ppf(0.95))

# Quadrature nodes per sqrt(l_min / l_max) of angle in `horizontal_error_probability`: the
# integrand is smooth and periodic, so the midpoint rule converges geometrically once the nodes
# resolve its narrowest feature, whose width is sqrt(l_min / l_max); 40 nodes per width reach
# ~1e-12 (checked against Monte Carlo and the circular closed form).
_NODES_PER_WIDTH = 40
_MAX_NODES = 1 << 22


def horizontal_error_probability(covariance_2d: ArrayLike, radius: float) -> float:
    """P(|e| <= radius) for a zero-mean 2D normal error e with covariance `covariance_2d`.

    With e = (sqrt(l1) rho cos(phi), sqrt(l2) rho sin(phi)) in the eigenframe, rho and phi are the
    polar coordinates of a standard normal pair, and the rho integral is closed form:
    P = 1/(2 pi) * integral over phi of 1 - exp(-radius^2 / (2 (l1 cos^2 phi + l2 sin^2 phi))),
    l1, l2 the covariance eigenvalues. The integrand is bounded, even and of period pi, so the
    midpoint rule on [0, pi/2] is the periodic trapezoid rule.
    """
    l1, l2 = np.linalg.eigvalsh(covariance_matrix(covariance_2d, 2, "horizontal covariance"))
    return _probability_within(l1, l2)(radius) if radius > 0 else 0.0


def _probability_within(l1: float, l2: float):
    """radius -> P(|e| <= radius) for eigenvalues l1 <= l2 (see horizontal_error_probability)."""
    nodes = int(min(_MAX_NODES, max(32, np.ceil(_NODES_PER_WIDTH * 0.5 * np.pi * np.sqrt(l2 / l1)))))
    phi = (np.arange(nodes) + 0.5) * (0.5 * np.pi / nodes)
    half_inverse_spread = -0.5 / (l1 * np.cos(phi) ** 2 + l2 * np.sin(phi) ** 2)
    return lambda radius: float(-np.expm1(radius**2 * half_inverse_spread).mean())


def circular_error(covariance_2d: ArrayLike, probability: float = 0.9) -> float:
    """Radius holding `probability` of the elliptical 2D normal error (exact CE, e.g. CE90)."""
    if not 0.0 < probability < 1.0:
        raise InputError(f"probability must be in (0, 1), got {probability}")
    cov = covariance_matrix(covariance_2d, 2, "horizontal covariance")
    l1, l2 = np.linalg.eigvalsh(cov)
    # The radius lies between the quantiles of the circular errors with sigma^2 = l1 and l2.
    k = np.sqrt(-2.0 * np.log1p(-probability))
    low, high = k * np.sqrt(l1), k * np.sqrt(l2)
    if np.isclose(low, high, rtol=1e-12):
        return float(high)
    probability_within = _probability_within(l1, l2)
    return float(
        optimize.brentq(
            lambda r: probability_within(r) - probability,
            low,
            high,
            xtol=1e-12 * high,
            rtol=1e-12,
        )
    )


def ce90(covariance_2d: ArrayLike) -> float:
    """Exact CE90 of the elliptical horizontal error (the radius of 90% probability)."""
    return circular_error(covariance_2d, 0.9)


def ce90_circular(covariance_2d: ArrayLike) -> float:
    """The circular-equivalent CE90 many tools print: 2.1460 sqrt((s_E^2 + s_N^2) / 2)."""
    cov = covariance_matrix(covariance_2d, 2, "horizontal covariance")
    return CE90_CIRCULAR_FACTOR * float(np.sqrt(0.5 * np.trace(cov)))


def le90(variance_up: float) -> float:
    """LE90 = 1.6449 sigma_up."""
    if not np.isfinite(variance_up) or variance_up < 0:
        raise InputError(f"vertical variance must be finite and non-negative, got {variance_up}")
    return LE90_FACTOR * float(np.sqrt(variance_up))


@dataclass(frozen=True)
class ReferenceVariance:
    """A posteriori reference variance r' W r / dof and its chi-square test.

    Attributes
    ----------
    value : float
        sigma0^2 = r' W r / dof; near 1 when the a priori covariances are right.
    chi_square : float
        r' W r.
    dof : int
        Degrees of freedom (2n - 3 for one ground point seen in n images).
    p_value : float
        P(chi2_dof >= chi_square): small values mean the residuals are larger than the
        covariances claim.
    """

    value: float
    chi_square: float
    dof: int
    p_value: float

    @classmethod
    def from_chi_square(cls, chi_square: float, dof: int) -> ReferenceVariance:
        if dof < 1:
            raise InputError(f"the reference variance needs at least one degree of freedom, got {dof}")
        return cls(
            value=chi_square / dof,
            chi_square=chi_square,
            dof=dof,
            p_value=float(special.gammaincc(0.5 * dof, 0.5 * chi_square)),
        )


def ce90_many(covariances_2d: ArrayLike, probability: float = 0.9) -> NDArray[np.float64]:
    """:func:`circular_error` of many horizontal covariances (N, 2, 2) at once.

    The radius scales as sqrt(l2) times a factor that depends only on s = sqrt(l1 / l2) in
    [0, 1] (l1 <= l2 the eigenvalues); the factor is smooth in s, and a degree-50 Chebyshev
    interpolant of :func:`circular_error` at 51 values of s reproduces it to ~1e-12 (checked in
    the tests), so N radii cost one polynomial evaluation each.
    """
    cov = np.asarray(covariances_2d, dtype=float)
    a, b, c = cov[:, 0, 0], 0.5 * (cov[:, 0, 1] + cov[:, 1, 0]), cov[:, 1, 1]
    half_gap = np.hypot(0.5 * (a - c), b)
    l1 = np.maximum(0.5 * (a + c) - half_gap, 0.0)
    l2 = 0.5 * (a + c) + half_gap
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.sqrt(np.clip(l1 / l2, 0.0, 1.0))
    return np.sqrt(l2) * chebyshev.chebval(2.0 * s - 1.0, circular_error_coefficients(float(probability)))


#: Degree of the Chebyshev interpolant of the CE factor in s = sqrt(l1 / l2) (see ce90_many).
_FACTOR_DEGREE = 50


@lru_cache(maxsize=8)
def circular_error_coefficients(probability: float) -> NDArray[np.float64]:
    """Chebyshev coefficients (in 2 s - 1) of circular_error(diag(s^2, 1), probability): the series
    :func:`ce90_many` scales by sqrt(l2) (the batch's compiled records sum it themselves)."""
    x = np.cos(np.pi * (np.arange(_FACTOR_DEGREE + 1) + 0.5) / (_FACTOR_DEGREE + 1))
    s = 0.5 * (x + 1.0)
    values = [circular_error(np.diag([v * v, 1.0]), probability) for v in s]
    return chebyshev.chebfit(x, values, _FACTOR_DEGREE)

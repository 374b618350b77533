"""Accuracy figures of a ground-point estimate: CE90, LE90, reference variance and its test.

Notation follows Settergren & Merickel (2017): the ground covariance is C^g = (B' W B)^-1
(eq 6); horizontal error is the 2D (East, North) part of C^g expressed in a local ENU frame,
vertical error its Up variance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import optimize, special, stats

from gtsam_mig.errors import InputError
from gtsam_mig.validation import covariance_matrix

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

    The same probability integral (the midpoint rule of :func:`horizontal_error_probability`,
    with at least as many nodes, rounded up to a power of two so that points share them) and a
    safeguarded Newton iteration on P(r) = `probability` between the same brackets, to 1e-13
    relative where :func:`circular_error`'s Brent search stops at 1e-12.
    """
    cov = np.asarray(covariances_2d, dtype=float)
    a, b, c = cov[:, 0, 0], 0.5 * (cov[:, 0, 1] + cov[:, 1, 0]), cov[:, 1, 1]
    half_gap = np.hypot(0.5 * (a - c), b)
    l1 = np.maximum(0.5 * (a + c) - half_gap, 0.0)
    l2 = 0.5 * (a + c) + half_gap
    k = np.sqrt(-2.0 * np.log1p(-probability))
    low, high = k * np.sqrt(l1), k * np.sqrt(l2)
    radius = high.copy()
    elliptic = ~np.isclose(low, high, rtol=1e-12) & (l1 > 0)
    with np.errstate(divide="ignore"):
        needed = np.ceil(_NODES_PER_WIDTH * 0.5 * np.pi * np.sqrt(l2 / np.where(l1 > 0, l1, 1.0)))
    nodes = np.minimum(_MAX_NODES, 2 ** np.ceil(np.log2(np.maximum(32, needed)))).astype(np.int64)
    for count in np.unique(nodes[elliptic]):
        group = np.nonzero(elliptic & (nodes == count))[0]
        phi = (np.arange(count) + 0.5) * (0.5 * np.pi / count)
        for part in np.array_split(group, max(1, len(group) * int(count) // (1 << 21))):
            half_inverse = -0.5 / (l1[part, None] * np.cos(phi) ** 2 + l2[part, None] * np.sin(phi) ** 2)
            lo, hi = low[part].copy(), high[part].copy()
            r = 0.5 * (lo + hi)
            for _ in range(100):
                e = np.exp(r[:, None] ** 2 * half_inverse)
                f = (-np.expm1(r[:, None] ** 2 * half_inverse)).mean(axis=1) - probability
                slope = (-2.0 * r[:, None] * half_inverse * e).mean(axis=1)
                lo, hi = np.where(f < 0, r, lo), np.where(f < 0, hi, r)
                step = r - f / slope
                inside = (step > lo) & (step < hi)
                updated = np.where(inside, step, 0.5 * (lo + hi))
                if np.all(np.abs(updated - r) <= 1e-13 * hi):
                    r = updated
                    break
                r = updated
            radius[part] = r
    return radius

"""CE90 / LE90 and the reference-variance test against closed forms and Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from gtsam_mig.estimation.accuracy import (
    CE90_CIRCULAR_FACTOR,
    LE90_FACTOR,
    ReferenceVariance,
    ce90,
    ce90_circular,
    circular_error,
    horizontal_error_probability,
    le90,
)
from gtsam_mig.plumbing.errors import CovarianceError, InputError

#: The exact factors from scipy's quantiles: the radius of a circular normal's 90% is the 90%
#: quantile of chi(2); LE90 the 95% quantile of the standard normal.
CE90_EXACT = float(np.sqrt(stats.chi2.ppf(0.9, 2)))
LE90_EXACT = float(stats.norm.ppf(0.95))


def test_constants():
    """To rounding, not to the four printed digits: 2.146 for 2.14597 must fail."""
    assert CE90_CIRCULAR_FACTOR == pytest.approx(CE90_EXACT, rel=1e-13)
    assert LE90_FACTOR == pytest.approx(LE90_EXACT, rel=1e-13)
    assert CE90_CIRCULAR_FACTOR == pytest.approx(2.1460, abs=5e-5) and LE90_FACTOR == pytest.approx(1.6449, abs=5e-5)


def _probability_oracle(eigenvalues, radius):
    """P(l1 X1 + l2 X2 <= r^2), X_i ~ chi-square(1): the convolution of the two chi-square(1)
    laws integrated by scipy -- an independent route to the elliptical CE probability."""
    from scipy import integrate

    l1, l2 = eigenvalues
    limit = radius**2 / l1
    # substitute x = u^2 to remove the 1/sqrt(x) singularity of the chi-square(1) density at 0
    integrand = lambda u: 2 * u * stats.chi2.pdf(u * u, 1) * stats.chi2.cdf((radius**2 - l1 * u * u) / l2, 1)  # noqa: E731
    value, _ = integrate.quad(integrand, 0.0, np.sqrt(limit), epsabs=1e-13, epsrel=1e-12, limit=200)
    return value


@pytest.mark.parametrize("ratio", [1.0, 1.5, 4.0, 30.0])
def test_elliptical_ce90_against_an_independent_integral(ratio):
    covariance = np.diag([0.3, 0.3 * ratio**2])
    radius = ce90(covariance)
    assert _probability_oracle(np.diag(covariance), radius) == pytest.approx(0.9, abs=1e-9)
    assert horizontal_error_probability(covariance, 1.7 * radius) == pytest.approx(
        _probability_oracle(np.diag(covariance), 1.7 * radius), abs=1e-10
    )


def test_circular_case_is_closed_form():
    sigma = 0.37
    assert ce90(np.eye(2) * sigma**2) == pytest.approx(CE90_EXACT * sigma, rel=1e-12)
    assert circular_error(np.eye(2), 0.5) == pytest.approx(np.sqrt(-2 * np.log(0.5)), rel=1e-10)
    assert horizontal_error_probability(np.eye(2), 1.0) == pytest.approx(1 - np.exp(-0.5), rel=1e-12)


@pytest.mark.parametrize("ratio,angle", [(1.5, 0.3), (4.0, 1.0), (30.0, -0.7)])
def test_elliptical_ce90_against_monte_carlo(ratio, angle):
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    covariance = rotation @ np.diag([1.0, ratio**2]) @ rotation.T
    rng = np.random.default_rng(7)
    samples = rng.multivariate_normal(np.zeros(2), covariance, size=400_000)
    radii = np.linalg.norm(samples, axis=1)
    assert ce90(covariance) == pytest.approx(np.quantile(radii, 0.9), rel=5e-3)
    assert horizontal_error_probability(covariance, 2.0) == pytest.approx(np.mean(radii <= 2.0), abs=3e-3)


def test_extreme_ellipse_tends_to_one_dimensional_quantile():
    assert ce90(np.diag([1e-8, 1.0])) == pytest.approx(LE90_FACTOR, rel=1e-3)


def test_circular_equivalent_figure():
    covariance = np.array([[0.5, 0.1], [0.1, 2.0]])
    assert ce90_circular(covariance) == pytest.approx(CE90_EXACT * np.sqrt(1.25), rel=1e-12)
    assert ce90(covariance) != pytest.approx(ce90_circular(covariance), rel=1e-3)


def test_le90():
    assert le90(4.0) == pytest.approx(2 * LE90_EXACT, rel=1e-13)
    with pytest.raises(InputError):
        le90(-1.0)
    with pytest.raises(InputError):
        le90(np.nan)


def test_reference_variance_p_value_is_chi_square_tail():
    rv = ReferenceVariance.from_chi_square(19.346, 17)
    assert rv.value == pytest.approx(19.346 / 17)
    assert rv.p_value == pytest.approx(stats.chi2.sf(19.346, 17), rel=1e-10)
    with pytest.raises(InputError):
        ReferenceVariance.from_chi_square(1.0, 0)


def test_bad_covariances():
    with pytest.raises(CovarianceError):
        ce90(np.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(CovarianceError):
        ce90(np.array([[1.0, 0.5], [0.4, 1.0]]))
    with pytest.raises(InputError):
        circular_error(np.eye(2), 1.5)

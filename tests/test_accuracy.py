"""CE90 / LE90 and the reference-variance test against closed forms and Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from gtsam_mig.accuracy import (
    CE90_CIRCULAR_FACTOR,
    LE90_FACTOR,
    ReferenceVariance,
    ce90,
    ce90_circular,
    circular_error,
    horizontal_error_probability,
    le90,
)
from gtsam_mig.errors import CovarianceError, InputError


def test_constants():
    assert CE90_CIRCULAR_FACTOR == pytest.approx(2.1460, abs=5e-5)
    assert LE90_FACTOR == pytest.approx(1.6449, abs=5e-5)


def test_circular_case_is_closed_form():
    sigma = 0.37
    assert ce90(np.eye(2) * sigma**2) == pytest.approx(2.1460 * sigma, rel=1e-4)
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
    assert ce90_circular(covariance) == pytest.approx(2.1460 * np.sqrt(1.25), rel=1e-4)
    assert ce90(covariance) != pytest.approx(ce90_circular(covariance), rel=1e-3)


def test_le90():
    assert le90(4.0) == pytest.approx(2 * 1.6449, rel=1e-4)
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

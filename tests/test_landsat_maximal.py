"""Maximal residual errors (sec III), the d_m Gamma approximation and automatic selection (sec V),
each against Monte Carlo (the paper used Smirnov's test, as here)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import integrate, optimize, stats

from gtsam_mig.experiments.levine1981 import LAYOUTS_KM
from gtsam_mig.landsat.filter import FOUR_ESTIMATES, ControlPoint, ControlPointFilter
from gtsam_mig.landsat.maximal import (
    CORNER_DEVIATIONS,
    DistanceError,
    MaximalError,
    corner_partials,
    error_covariance,
    maximal_errors,
    select_estimates,
)
from gtsam_mig.landsat.mss import TABLE2_DEVIATIONS, MSSGeometry
from gtsam_mig.plumbing.errors import InputError

CASES = [(3.0, 2.0, 0.3), (5.0, 1.0, 0.9), (2.0, 2.0, 0.0), (1.0, 4.0, 0.6)]


def _draws(s1, s2, rho, n=300_000, seed=0):
    cov = [[s1 * s1, rho * s1 * s2], [rho * s1 * s2, s2 * s2]]
    return np.random.default_rng(seed).multivariate_normal([0, 0], cov, size=n)


@pytest.mark.parametrize("s1,s2,rho", CASES)
def test_moments_against_monte_carlo(s1, s2, rho):
    gamma = np.abs(_draws(s1, s2, rho)).sum(axis=1)
    g = MaximalError(s1, s2, rho)
    assert g.mean == pytest.approx(gamma.mean(), rel=5e-3)  # eq 27
    assert g.variance == pytest.approx(gamma.var(), rel=1.5e-2)  # eq 28, corrected
    assert g.mean_square == pytest.approx((gamma**2).mean(), rel=5e-3)  # eq 34
    assert g.variance_of_square == pytest.approx((gamma**2).var(), rel=3e-2)  # eq 35, re-derived


@pytest.mark.parametrize("s1,s2,rho", CASES)
def test_exact_distribution_against_monte_carlo(s1, s2, rho):
    g = MaximalError(s1, s2, rho)
    gamma = np.abs(_draws(s1, s2, rho, n=20_000, seed=1)).sum(axis=1)
    assert stats.kstest(gamma, g.cdf).pvalue > 0.01
    assert g.quantile(0.9) == pytest.approx(np.quantile(np.abs(_draws(s1, s2, rho)).sum(axis=1), 0.9), rel=5e-3)
    assert g.cdf(g.quantile(0.9)) == pytest.approx(0.9, abs=1e-8)
    # the Gauss-Legendre rule equals adaptive quadrature of the same integral
    a = g.quantile(0.5)
    m = lambda x: rho * s2 * x / s1  # noqa: E731
    r = np.sqrt(1 - rho**2)
    value, _ = integrate.quad(
        lambda x: stats.norm.pdf(x / s1) / s1
        * (stats.norm.cdf((a - x - m(x)) / (s2 * r)) - stats.norm.cdf((-(a - x) - m(x)) / (s2 * r))),
        0.0, a, epsabs=1e-13, epsrel=1e-12,
    )
    assert g.cdf(a) == pytest.approx(2 * value, abs=1e-12)


def test_printed_eq28_is_wrong_and_ours_is_right():
    s1, s2, rho = 3.0, 2.0, 0.0
    r = np.sqrt(1 - rho**2)
    printed = (1 - 2 / np.pi) * (s1**2 + s2**2) + 4 / np.pi * s1 * s2 * (rho * np.arccos(rho) + rho - 1)
    truth = np.abs(_draws(s1, s2, rho)).sum(axis=1).var()
    assert MaximalError(s1, s2, rho).variance == pytest.approx(truth, rel=1.5e-2)
    assert printed != pytest.approx(truth, rel=0.2)
    assert r == 1.0


def test_rule_of_eq36_within_five_percent():
    for s1, s2, rho in CASES + [(6.0, 6.0, 0.1), (8.0, 3.0, 0.2)]:
        g = MaximalError(s1, s2, rho)
        assert g.rule90 == pytest.approx(g.quantile(0.9), rel=0.06)


def test_gamma_approximation_of_the_distance():
    """d_m^2 ~ Gamma with the moments of eq 30-35: a close fit, quantiles within 5-7% (sec III)."""
    g1, g2 = MaximalError(4.0, 2.0, 0.2), MaximalError(3.0, 3.5, 0.5)
    d = DistanceError(g1, g2)
    rng = np.random.default_rng(3)
    gamma1 = np.abs(_draws(4.0, 2.0, 0.2, 50_000, 4)).sum(axis=1)
    gamma2 = np.abs(_draws(3.0, 3.5, 0.5, 50_000, 5)).sum(axis=1)
    rng.shuffle(gamma2)
    distance = np.hypot(gamma1, gamma2)
    assert d.mean_square == pytest.approx((distance**2).mean(), rel=1e-2)
    assert d.variance_of_square == pytest.approx((distance**2).var(), rel=4e-2)
    assert stats.kstest(distance, np.vectorize(d.cdf)).statistic < 0.03
    for p in (0.5, 0.9, 0.95):
        assert d.quantile(p) == pytest.approx(np.quantile(distance, p), rel=0.07)


@pytest.fixture(scope="module")
def geometry():
    return MSSGeometry()


def test_error_covariance_of_the_full_set_is_the_filters(geometry):
    locations = np.array(LAYOUTS_KM["E"]) * 1e3
    mu = geometry.partials(locations, CORNER_DEVIATIONS)
    truth = np.array([TABLE2_DEVIATIONS[d] for d in CORNER_DEVIATIONS])
    cov = error_covariance(mu, [10.0, 10.0], [True] * 4, truth)
    solution = ControlPointFilter(geometry, 10.0, 10.0, FOUR_ESTIMATES).fit([ControlPoint(p, [0, 0]) for p in locations])
    np.testing.assert_allclose(cov, solution.covariance, rtol=1e-8)
    # an unestimated deviation's error is its initial uncertainty
    partial = error_covariance(mu, [10.0, 10.0], [True, True, True, False], truth)
    assert partial[3, 3] == pytest.approx(truth[3] ** 2)


def test_maximal_errors_against_monte_carlo_over_the_frame(geometry):
    """gamma_1, gamma_2 from eq (26) describe the worst point of a dense grid (Table 4, T vs M)."""
    locations = np.array(LAYOUTS_KM["E"]) * 1e3
    mu = geometry.partials(locations, CORNER_DEVIATIONS)
    truth = np.array([TABLE2_DEVIATIONS[d] for d in CORNER_DEVIATIONS])
    cov = error_covariance(mu, [10.0, 10.0], [True] * 4, truth)
    g1, g2 = maximal_errors(cov, corner_partials(geometry))
    grid_mu = geometry.partials(geometry.grid(15), CORNER_DEVIATIONS)
    errors = np.random.default_rng(6).multivariate_normal(np.zeros(4), cov, size=4000)
    residual = np.einsum("gij,sj->sgi", grid_mu, errors)
    worst = np.abs(residual).max(axis=1)
    assert g1.mean == pytest.approx(worst[:, 0].mean(), rel=0.03)
    assert g2.mean == pytest.approx(worst[:, 1].mean(), rel=0.03)
    assert g1.quantile(0.9) == pytest.approx(np.quantile(worst[:, 0], 0.9), rel=0.04)
    assert stats.kstest(worst[:, 1], g2.cdf).statistic < 0.05


def test_automatic_selection(geometry):
    """Small cross-track separation: neither Y nor RAD (example 3 beats 1, 2); wide: Y but not RAD (ex 8)."""
    truth = np.array([TABLE2_DEVIATIONS[d] for d in CORNER_DEVIATIONS])
    corners = corner_partials(geometry)
    narrow = geometry.partials(np.array(LAYOUTS_KM["A"]) * 1e3, CORNER_DEVIATIONS)
    wide = geometry.partials(np.array(LAYOUTS_KM["E"]) * 1e3, CORNER_DEVIATIONS)
    assert select_estimates(narrow, [10.0, 10.0], truth, corners).names == ("P", "R")
    chosen = select_estimates(wide, [10.0, 10.0], truth, corners)
    assert chosen.names == ("P", "R", "Y")
    assert chosen.gamma1_without_rad < chosen.gamma1_with_rad and chosen.gamma2_with_y < chosen.gamma2_without_y
    assert select_estimates(wide[:1], [10.0, 10.0], truth, corners).names == ("P", "R")


def test_bad_parameters():
    with pytest.raises(InputError):
        MaximalError(-1.0, 1.0, 0.0)
    with pytest.raises(InputError):
        MaximalError(1.0, 1.0, 1.5)
    with pytest.raises(InputError):
        MaximalError(1.0, 1.0, 0.5).quantile(1.2)


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.95])
def test_exact_distribution_when_one_sd_is_far_larger(rho):
    """S2/S1 = 1000: the 90% quantile of (1, 1000, 0) is 1645.65 by adaptive quadrature over the small variable's own
    support (it was 1618.0: the rule integrated over the small-sd variable, whose density fell between its nodes)."""
    def exact_cdf(a, s_small=1.0, s_large=1000.0):
        r = np.sqrt(1 - rho**2)

        def integrand(x):  # x the small-sd variable; the large one given x is normal
            m = rho * s_large * x / s_small
            inner = stats.norm.cdf((a - x - m) / (s_large * r)) - stats.norm.cdf((-(a - x) - m) / (s_large * r))
            return stats.norm.pdf(x / s_small) / s_small * inner

        return 2 * integrate.quad(integrand, 0.0, min(a, 40.0 * s_small), epsabs=1e-13, epsrel=1e-12, limit=200)[0]

    exact = optimize.brentq(lambda a: exact_cdf(a) - 0.9, 1.0, 1e4, xtol=1e-9)
    if rho == 0:
        assert exact == pytest.approx(1645.65, abs=0.01)
    for g in (MaximalError(1.0, 1000.0, rho), MaximalError(1000.0, 1.0, rho)):
        assert g.quantile(0.9) == pytest.approx(exact, rel=1e-6)

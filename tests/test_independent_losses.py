"""Independent check of :class:`gtsam_mig.factors.losses.RobustLoss`: IRLS with its weights minimises sum rho(s_i).

The losses rho are written here from the M-estimator literature (Huber 1964; Holland & Welsch
1977; Zhang 1997, "Parameter estimation techniques", Table 1, with the constant k scaling s):

* Huber: s^2 / 2 for |s| <= k, k |s| - k^2 / 2 beyond;
* Cauchy: k^2 / 2 log(1 + (s / k)^2);
* Tukey: k^2 / 6 (1 - (1 - (s / k)^2)^3) for |s| <= k, k^2 / 6 beyond;
* Geman-McClure: k^2 s^2 / (2 (k^2 + s^2));
* Welsch: k^2 / 2 (1 - exp(-(s / k)^2)).

The minimiser of sum_i rho(r_i(theta) / sigma) over a straight line's (intercept, slope) is found
by scipy's BFGS with the analytic gradient of these rho; iteratively reweighted least squares with
the package's ``weights`` must stop at the same theta (its fixed point is sum w_i s_i ds_i = 0,
the stationarity of sum rho only if w = rho'(s) / s).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import optimize

from gtsam_mig.factors.losses import DEFAULT_THRESHOLDS, RobustLoss

SIGMA = 0.5


def _rho(kind, k, s):
    s = np.abs(s)
    if kind == "huber":
        return np.where(s <= k, 0.5 * s**2, k * s - 0.5 * k**2)
    if kind == "cauchy":
        return 0.5 * k**2 * np.log1p((s / k) ** 2)
    if kind == "tukey":
        return np.where(s <= k, k**2 / 6 * (1 - (1 - (s / k) ** 2) ** 3), k**2 / 6)
    if kind == "geman_mcclure":
        return k**2 * s**2 / (2 * (k**2 + s**2))
    return 0.5 * k**2 * (1 - np.exp(-((s / k) ** 2)))


def _psi(kind, k, s):
    """d rho / d s (odd in s)."""
    if kind == "huber":
        return np.clip(s, -k, k)
    if kind == "cauchy":
        return s / (1 + (s / k) ** 2)
    if kind == "tukey":
        return np.where(np.abs(s) <= k, s * (1 - (s / k) ** 2) ** 2, 0.0)
    if kind == "geman_mcclure":
        return k**4 * s / (k**2 + s**2) ** 2
    return s * np.exp(-((s / k) ** 2))


@pytest.fixture(scope="module")
def line():
    rng = np.random.default_rng(42)
    x = np.linspace(-3.0, 3.0, 40)
    y = 1.5 - 0.8 * x + SIGMA * rng.standard_normal(40)
    y[[3, 17, 29, 35]] += np.array([6.0, -9.0, 12.0, 5.0])  # outliers of 10 to 24 sigma
    return np.column_stack([np.ones_like(x), x]), y


def _irls(loss, a, y, theta, iterations=500):
    for _ in range(iterations):
        w = loss.weights(np.abs(y - a @ theta) / SIGMA)
        new = np.linalg.solve(a.T @ (w[:, None] * a), a.T @ (w * y))
        if np.max(np.abs(new - theta)) < 1e-13:
            return new
        theta = new
    raise AssertionError("IRLS did not converge")


@pytest.mark.parametrize("scale", [1.0, 0.6])
@pytest.mark.parametrize("kind", sorted(DEFAULT_THRESHOLDS))
def test_irls_with_package_weights_reaches_the_minimiser_of_sum_rho(line, kind, scale):
    a, y = line
    k = scale * DEFAULT_THRESHOLDS[kind]
    loss = RobustLoss(kind) if scale == 1.0 else RobustLoss(kind, k)
    assert loss.threshold == k

    def cost(theta):
        return np.sum(_rho(kind, k, (y - a @ theta) / SIGMA))

    def gradient(theta):
        return -a.T @ _psi(kind, k, (y - a @ theta) / SIGMA) / SIGMA

    ols = np.linalg.lstsq(a, y, rcond=None)[0]
    # redescending kernels have several minima: both searches start in the good basin (Huber's point)
    start = _irls(RobustLoss("huber"), a, y, ols)
    best = optimize.minimize(cost, start, jac=gradient, method="BFGS", options={"gtol": 1e-12}).x
    assert np.linalg.norm(gradient(best)) < 1e-5  # Hessian ~ 500: theta good to ~1e-8
    theta = _irls(loss, a, y, start)
    np.testing.assert_allclose(theta, best, atol=1e-7)
    # and the package's own rho is this one, so the point it reports as a minimum is
    s = np.linspace(0.0, 4.0 * k, 101)
    np.testing.assert_allclose(loss.loss(s), _rho(kind, k, s), rtol=1e-12, atol=1e-15)
    # the robust line is closer to the truth than least squares on these outliers
    assert np.linalg.norm(theta - [1.5, -0.8]) < 0.5 * np.linalg.norm(ols - [1.5, -0.8])

"""Independent checks of the Landsat MSS filter's partials, estimate sign and worst-pixel error.

The geometry is used only as a black box: ``MSSGeometry.time_and_angle(points, heights,
deviations)`` finds where a deviated spacecraft sees a fixed ground point X0, and
``MSSGeometry.image(t, theta)`` is the systematic (nominal, h = 0) correction of that look. The
image position of X0 is therefore X(delta) = image(time_and_angle(X0, h, delta)), and Levine's
eq (1) says X(delta) = X0 + relief + mu delta. Central differences of X(delta) are compared with
the filter's mu; a planted deviation is recovered with its sign; and the worst-pixel 90% error
of the scene report is compared with a brute-force simulation of the whole filter (truth drawn
from Table 2, measurement noise, numpy least squares, the scene maximum over a dense grid).
"""

from __future__ import annotations

import numpy as np
import pytest

from gtsam_mig.landsat.filter import ControlPoint, ControlPointFilter
from gtsam_mig.landsat.mss import DEVIATIONS, TABLE2_DEVIATIONS, TABLE2_RATES, MSSGeometry
from gtsam_mig.landsat.report import scene_report

SIGMAS = np.array([10.0, 12.0])
LOCATIONS = np.array([[-85e3, -75e3], [80e3, -70e3], [75e3, 78e3], [-70e3, 72e3],
                      [5e3, -5e3], [-30e3, 40e3], [40e3, 10e3], [-60e3, -10e3]])
HEIGHTS = np.array([0.0, 300.0, 1200.0, 50.0, 800.0, 0.0, 2000.0, 400.0])
PLANTED = np.array([150.0, -120.0, 80.0, 0.0, 0.0, 25.0])  # P, R, Y (urad), AT, CT, RAD (m)


@pytest.fixture(scope="module")
def geometry():
    return MSSGeometry()


def _image_position(geometry, points, heights, delta):
    """Where the systematically corrected image shows ground points X0 when the spacecraft deviates by delta."""
    t, theta = geometry.time_and_angle(points, heights, deviations=delta)
    return geometry.image(t, theta)


def test_mu_is_the_black_box_image_motion_of_a_fixed_ground_point(geometry):
    mu = geometry.partials(LOCATIONS, DEVIATIONS, HEIGHTS)
    nominal = _image_position(geometry, LOCATIONS, HEIGHTS, np.zeros(6))
    np.testing.assert_allclose(nominal - LOCATIONS, geometry.relief_displacement(LOCATIONS, HEIGHTS), atol=1e-3)
    for j, name in enumerate(DEVIATIONS):
        step = np.zeros(6)
        step[j] = 20.0
        fd = (_image_position(geometry, LOCATIONS, HEIGHTS, step)
              - _image_position(geometry, LOCATIONS, HEIGHTS, -step)) / (2 * step[j])
        np.testing.assert_allclose(mu[:, :, j], fd, atol=2e-3, err_msg=name)
    # first principles, with the rotations of the docstring (P about c, R about a, right-handed):
    # positive pitch tilts the look forward, so a fixed point is seen earlier, i.e. shown behind it;
    # positive roll tilts it to the left, so the point is shown to the right (~ altitude 705 km per rad)
    assert np.all(mu[:, 1, 0] < -0.69) and np.all(mu[:, 1, 0] > -0.74)
    assert np.all(mu[:, 0, 1] > 0.69) and np.all(mu[:, 0, 1] < 0.74)
    # spacecraft ahead (AT) or to the right (CT) by 1 m: the point is shown 1 m behind / to the left
    np.testing.assert_allclose(mu[:, 1, 3], -1.0, atol=3e-3)
    np.testing.assert_allclose(mu[:, 0, 4], -1.0, atol=5e-3)
    # higher spacecraft (RAD): the scan angle shrinks, cross-track positions shrink by X1 / H
    np.testing.assert_allclose(mu[:, 0, 5], -LOCATIONS[:, 0] / 705e3, atol=0.01)


def test_filter_recovers_a_planted_deviation_with_its_sign(geometry):
    shown = _image_position(geometry, LOCATIONS, HEIGHTS, PLANTED)
    points = [ControlPoint(x0, x - x0, name=f"cp{k}", height=h)
              for k, (x0, x, h) in enumerate(zip(LOCATIONS, shown, HEIGHTS))]
    solution = ControlPointFilter(geometry, *SIGMAS).fit(points)
    assert solution.names == ("P", "R", "Y", "RAD")
    planted = PLANTED[[0, 1, 2, 5]]
    # noise-free displacements: only the model's nonlinearity remains (< 0.1 urad, 0.1 m)
    np.testing.assert_allclose(solution.alpha, planted, atol=0.1)
    # the correction X - X0 - relief - mu delta_hat brings every control point home
    assert np.abs(solution.residuals).max() < 0.05


def _design12(geometry, points, heights):
    mu = geometry.partials(points, DEVIATIONS, heights)
    t = geometry.time_and_angle(points, heights)[0]
    return np.concatenate([mu, t[:, None, None] * mu], axis=2)


def _simulated_worst90(geometry, names, include_rates, n_grid=29, samples=8000, seed=5):
    """90% quantiles of the scene maxima of |eps_ct|, |eps_at|, |eps| by simulating the filter."""
    truth = np.concatenate([[TABLE2_DEVIATIONS[n] for n in DEVIATIONS],
                            [TABLE2_RATES[n] if include_rates else 0.0 for n in DEVIATIONS]])
    estimated = np.array([n in names for n in DEVIATIONS] + [False] * 6)
    at_points = _design12(geometry, LOCATIONS, HEIGHTS)
    a = (at_points[:, :, estimated] / SIGMAS[:, None]).reshape(-1, estimated.sum())  # whitened
    u = np.linspace(-1.0, 1.0, n_grid)
    grid = np.array([[x * geometry.swath / 2, y * geometry.length / 2] for y in u for x in u])
    at_grid = _design12(geometry, grid, None).reshape(-1, 12)
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((samples, 12)) * truth
    y = np.einsum("nij,sj->sni", at_points, z) + rng.standard_normal((samples, len(LOCATIONS), 2)) * SIGMAS
    z_hat = np.linalg.lstsq(a, (y / SIGMAS).reshape(samples, -1).T, rcond=None)[0].T
    error = z.copy()
    error[:, estimated] -= z_hat
    eps = (at_grid @ error.T).reshape(len(grid), 2, samples)
    maxima = np.stack([np.abs(eps[:, 0]).max(axis=0), np.abs(eps[:, 1]).max(axis=0),
                       np.hypot(eps[:, 0], eps[:, 1]).max(axis=0)])
    return np.quantile(maxima, 0.9, axis=1), a


@pytest.mark.parametrize("include_rates", [False, True])
def test_worst_pixel_90_matches_brute_force_filter_simulation(geometry, include_rates):
    shown = _image_position(geometry, LOCATIONS, HEIGHTS, PLANTED)
    points = [ControlPoint(x0, x - x0, height=h) for x0, x, h in zip(LOCATIONS, shown, HEIGHTS)]
    solution = ControlPointFilter(geometry, *SIGMAS).fit(points)
    expected, a = _simulated_worst90(geometry, solution.names, include_rates)
    np.testing.assert_allclose(solution.covariance, np.linalg.inv(a.T @ a), rtol=1e-9)
    worst = scene_report(solution, include_rates=include_rates).worst90
    # two Monte Carlo quantiles (4000 and 8000 draws): ~1.5% sd of their difference
    np.testing.assert_allclose([worst["ct"], worst["at"], worst["dist"]], expected, rtol=0.045)

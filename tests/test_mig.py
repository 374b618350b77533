"""MIG through GTSAM reproduces the authors' program on their real WorldView-1 testbed."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.geometry.observations import ObservationSet
from gtsam_mig.io import datasets
from gtsam_mig.plumbing.errors import InputError


@pytest.fixture(scope="module")
def result10(log10):
    return geoposition(log10.observations(), log10.start_point)


def test_reproduces_the_logged_ten_image_solution(log10, result10):
    """To what is achieved (0.29 mm, 0.16% and 5.2e-6 of the log's 1.1380126766), with 2x headroom:
    the log's FINAL/COV/REFVAR come from its own last pass, we linearise at the first."""
    logged = log10.solution
    np.testing.assert_allclose(result10.point, logged.point, atol=6e-4)
    np.testing.assert_allclose(result10.covariance, logged.covariance, rtol=3.5e-3)
    assert result10.reference_variance.value == pytest.approx(logged.reference_variance, abs=1e-5)
    assert result10.reference_variance.dof == 17
    assert result10.converged and result10.iterations >= 1


def test_residuals_match_the_logged_final_pass(log10, result10):
    logged = np.array([im.evaluations[-1].residual for im in log10.images])
    np.testing.assert_allclose(result10.residuals, logged, atol=3e-3)


def test_first_gauss_newton_step_is_the_logged_correction(log10):
    """The normal equations (eq 4) at G0 give the program's own first correction."""
    bundle = ObservationSet(log10.observations())
    frame = LocalFrame.at(log10.start_point, log10.crs)
    linearization = bundle.linearize(frame, np.zeros(3))
    wb = linearization.whitened_partials.reshape(-1, 3)
    step = np.linalg.solve(wb.T @ wb, -wb.T @ linearization.whitened_residual.ravel())
    moved = frame.to_crs(step, log10.crs) - log10.start_point
    np.testing.assert_allclose(moved, log10.corrections[0], atol=1e-3)


@pytest.mark.parametrize("form", ["per_image", "batched"])
def test_factor_forms_agree(log10, result10, form):
    other = geoposition(log10.observations(), factor=form)
    np.testing.assert_allclose(other.point, result10.point, atol=1e-6)
    np.testing.assert_allclose(other.covariance, result10.covariance, rtol=1e-8)


def test_explicit_form_agrees_with_folded(log10):
    noisy = [dataclasses.replace(o, measurement_covariance=0.25 * np.eye(2)) for o in log10.observations()]
    folded = geoposition(noisy)
    explicit = geoposition(noisy, factor="explicit")
    np.testing.assert_allclose(explicit.point, folded.point, atol=1e-6)
    np.testing.assert_allclose(explicit.covariance_enu, folded.covariance_enu, rtol=1e-8)


def test_thousand_images_reproduce_the_paper(testbed):
    result = geoposition(testbed.observations())
    np.testing.assert_allclose(result.point - datasets.REFERENCE_TRUTH, datasets.PAPER_ERROR_N1000, atol=1e-3)
    assert result.ce90 == pytest.approx(datasets.PAPER_CE90_N1000, abs=0.01)
    assert result.le90 == pytest.approx(datasets.PAPER_LE90_N1000, abs=0.01)
    assert result.reference_variance.value == pytest.approx(1.0, abs=0.07)
    assert result.theorem1.holds
    assert np.linalg.eigvalsh(result.covariance_enu)[-1] <= result.theorem1.max_variance_bound


def test_error_falls_as_one_over_root_n(testbed):
    """sigma * sqrt(n) is flat across n = 10, 100, 1000 (the paper's thesis, Fig. 3b)."""
    scaled = []
    for n in (10, 100, 1000):
        result = geoposition(testbed.observations(datasets.balanced_subset(n)))
        scaled.append(result.sigmas_enu * np.sqrt(n))
    scaled = np.array(scaled)
    np.testing.assert_allclose(scaled, np.broadcast_to(scaled[-1], scaled.shape), rtol=0.05)


def test_theorem1_bound_in_random_orders(testbed):
    rng = np.random.default_rng(11)
    for n in (3, 4, 25, 60):
        result = geoposition(testbed.observations(rng.choice(1000, n, replace=False)))
        assert result.theorem1.holds
        assert result.theorem1.bound == pytest.approx((n - n % 2) * result.theorem1.delta / 2)
        assert np.linalg.eigvalsh(result.covariance_enu)[-1] <= result.theorem1.max_variance_bound


def _simulated(observations, truth, rng):
    """Measurements drawn from the error model: x_i = g_i(truth) + e_i, e_i ~ N(0, W_i^-1)."""
    out = []
    for obs in observations:
        sensor = obs.sensor
        s = obs.measurement_covariance + sensor.sensor_partials @ sensor.parameter_covariance @ sensor.sensor_partials.T
        x = sensor.ground_to_image(truth) + rng.multivariate_normal(np.zeros(2), s)
        out.append(dataclasses.replace(obs, measurement=x))
    return out


def test_covariance_and_reference_variance_monte_carlo(log10):
    """Errors whitened by the predicted C^g are standard normal; refvar averages 1."""
    rng = np.random.default_rng(2017)
    truth = datasets.REFERENCE_TRUTH
    observations = log10.observations()
    whitened, refvars, standardized = [], [], []
    for _ in range(300):
        result = geoposition(_simulated(observations, truth, rng), truth)
        error = result.frame.from_crs(truth, result.crs)
        whitened.append(np.linalg.solve(np.linalg.cholesky(result.covariance_enu), error))
        refvars.append(result.reference_variance.value)
        standardized.append(result.standardized_residuals)
    whitened = np.array(whitened)
    # 300 draws: the mean squared whitened error is 3 +/- 0.14, each component's variance 1 +/- 0.08
    assert np.mean(np.sum(whitened**2, axis=1)) == pytest.approx(3.0, abs=0.45)
    np.testing.assert_allclose(np.var(whitened, axis=0), 1.0, atol=0.25)
    assert np.mean(refvars) == pytest.approx(1.0, abs=0.06)
    assert np.var(np.array(standardized)) == pytest.approx(1.0, abs=0.1)


def test_converges_from_far_start(log10, result10):
    start = log10.start_point + [300.0, -200.0, 150.0]
    result = geoposition(log10.observations(), start)
    assert result.converged
    np.testing.assert_allclose(result.point, result10.point, atol=1e-5)
    np.testing.assert_allclose(result.initial_point, start)


def test_default_start_is_the_hourglass_point(log10, result10):
    result = geoposition(log10.observations())
    assert result.initial_method == "hourglass"
    assert np.linalg.norm(result.initial_point - result10.point) < 1.0
    np.testing.assert_allclose(result.point, result10.point, atol=1e-6)
    pair = geoposition(log10.observations([0, 4]))
    assert pair.initial_method == "ray intersection" and pair.converged


def test_result_frames_are_consistent(result10):
    assert result10.frame.to_crs(np.zeros(3), result10.crs) == pytest.approx(result10.point, abs=1e-6)
    np.testing.assert_allclose(result10.frame.origin_ecef, result10.point_ecef, atol=1e-6)
    lon, lat, h = result10.point_geodetic  # always_xy order, as the sensors
    assert lat == pytest.approx(35.99943, abs=1e-4) and lon == pytest.approx(-117.49929, abs=1e-4)
    # ENU and UTM covariances differ by the meridian convergence and the UTM scale only
    assert np.trace(result10.covariance) == pytest.approx(np.trace(result10.covariance_enu), rel=2e-3)
    d = result10.to_dict()
    assert set(d) >= {"point", "covariance", "reference_variance", "ce90", "le90", "n_images", "iterations", "converged"}


def test_closed_form_smallest_eigenvalue():
    from gtsam_mig.estimation.mig import smallest_eigenvalues_3x3

    rng = np.random.default_rng(5)
    a = rng.normal(size=(200, 3, 3))
    matrices = a @ np.transpose(a, (0, 2, 1))
    matrices[:50, :, 2] = matrices[:50, 2, :] = 0.0  # singular ones
    matrices[50:60] = np.eye(3) * 2.5  # triple eigenvalue
    expected = np.linalg.eigvalsh(matrices)[:, 0]
    scale = np.linalg.eigvalsh(matrices)[:, -1]
    np.testing.assert_allclose(smallest_eigenvalues_3x3(matrices), expected, atol=1e-12 * scale.max())


def test_hourglass_seed_beats_a_far_start(testbed):
    """A start 1 km off costs iterations that the default Hourglass seed does not."""
    observations = testbed.observations(datasets.balanced_subset(100))
    seeded = geoposition(observations)
    far = geoposition(observations, seeded.initial_point + [800.0, -600.0, 0.0])
    assert seeded.initial_method == "hourglass" and seeded.converged and far.converged
    assert far.iterations > seeded.iterations
    np.testing.assert_allclose(far.point, seeded.point, atol=1e-5)
    # on a budget of one iteration the seeded MIG converges and the far one does not
    assert geoposition(observations, max_iterations=1).converged
    short = geoposition(observations, far.initial_point, max_iterations=1)
    assert not short.converged and "maximum of 1 iterations" in short.convergence_reason


def test_subsets_share_the_stacked_models(testbed):
    full = ObservationSet(testbed.observations())
    chosen = np.array([907, 3, 450, 12])
    part = full.subset(chosen)
    direct = ObservationSet(testbed.observations(chosen))
    frame = LocalFrame.at(datasets.REFERENCE_TRUTH, testbed.crs)
    a, b = part.linearize(frame, np.ones(3)), direct.linearize(frame, np.ones(3))
    np.testing.assert_allclose(a.residual, b.residual)
    np.testing.assert_allclose(a.ground_partials, b.ground_partials)
    np.testing.assert_allclose(a.image_covariance, b.image_covariance)
    assert part.image_ids == direct.image_ids
    with pytest.raises(InputError, match="distinct"):
        full.subset([1, 1])

"""The GTSAM factors: Jacobians, equivalences between the three forms, composition."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
from factor_checks import assert_factor_jacobians

from gtsam_mig.factors import (
    batched_projection_factor,
    explicit_projection_factor,
    ground_key,
    parameter_key,
    projection_factor,
    sensor_parameter_prior,
)
from gtsam_mig.factors.projection import checked_jacobian
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.plumbing.errors import CovarianceError, ShapeError

G = ground_key(0)
#: Step of the numerical derivative in the ground point, metres (see factor_checks).
GROUND_STEP = {G: 0.05}


@pytest.fixture(scope="module")
def observations(log10):
    return log10.observations()


@pytest.fixture(scope="module")
def noisy(observations):
    """The same images with a 0.3 px measurement noise (the explicit form needs C_m > 0)."""
    return [dataclasses.replace(o, measurement_covariance=0.09 * np.eye(2)) for o in observations]


@pytest.fixture(scope="module")
def frame(log10):
    return LocalFrame.at(log10.start_point, log10.crs)


def _values(point, parameters=()):
    values = gtsam.Values()
    values.insertPoint3(G, np.asarray(point, dtype=float))
    for key, p in parameters:
        values.insert(key, np.asarray(p, dtype=float))
    return values


def test_folded_factor_jacobian(observations, frame):
    factor = projection_factor(observations[3], frame, G)
    assert factor.dim() == 2
    assert_factor_jacobians(factor, _values([1.2, -0.7, 2.5]), GROUND_STEP)


def test_batched_factor_jacobian(observations, frame):
    factor = batched_projection_factor(observations, frame, G)
    assert factor.dim() == 20
    assert_factor_jacobians(factor, _values([-3.0, 4.0, -1.5]), GROUND_STEP)


def test_explicit_factor_jacobians(noisy, frame):
    rng = np.random.default_rng(4)
    p = rng.normal(0, 1, 18) * noisy[0].sensor.parameter_covariance.diagonal() ** 0.5
    factor = explicit_projection_factor(noisy[0], frame, G, parameter_key(0))
    assert_factor_jacobians(factor, _values([0.5, 0.5, -2.0], [(parameter_key(0), p)]), GROUND_STEP)


def test_batched_equals_per_image_factors(observations, frame):
    values = _values([2.0, -1.0, 0.5])
    batched = batched_projection_factor(observations, frame, G)
    singles = [projection_factor(o, frame, G) for o in observations]
    assert batched.error(values) == pytest.approx(sum(f.error(values) for f in singles), rel=1e-12)
    information = sum(f.linearize(values).information() for f in singles)
    np.testing.assert_allclose(batched.linearize(values).information(), information, rtol=1e-10)
    np.testing.assert_allclose(
        batched.whitenedError(values), np.concatenate([f.whitenedError(values) for f in singles]), rtol=1e-12
    )


def _solve(graph, values):
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
    return result.atPoint3(G), gtsam.Marginals(graph, result).marginalCovariance(G)


def test_explicit_form_marginal_equals_folded_form(noisy, frame):
    """Schur complement: eliminating each image's p from (b) leaves (a)'s W = (C_m + A C_p A')^-1."""
    folded = gtsam.NonlinearFactorGraph()
    folded.add(batched_projection_factor(noisy, frame, G))
    explicit = gtsam.NonlinearFactorGraph()
    parameters = []
    for i, obs in enumerate(noisy):
        explicit.add(explicit_projection_factor(obs, frame, G, parameter_key(i)))
        explicit.add(sensor_parameter_prior(obs.sensor, parameter_key(i)))
        parameters.append((parameter_key(i), np.zeros(18)))
    point_a, cov_a = _solve(folded, _values(np.zeros(3)))
    point_b, cov_b = _solve(explicit, _values(np.zeros(3), parameters))
    np.testing.assert_allclose(point_b, point_a, atol=1e-7)
    np.testing.assert_allclose(cov_b, cov_a, rtol=1e-9)


def test_composition_with_a_users_prior(observations, frame):
    """The factors compose with any other factor on the user's own key."""
    key = gtsam.symbol("x", 42)
    prior_covariance = np.diag([0.5, 0.5, 2.0])
    graph = gtsam.NonlinearFactorGraph()
    graph.add(batched_projection_factor(observations, frame, key))
    graph.add(gtsam.PriorFactorPoint3(key, np.zeros(3), gtsam.noiseModel.Gaussian.Covariance(prior_covariance)))
    values = gtsam.Values()
    values.insertPoint3(key, np.zeros(3))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
    posterior = gtsam.Marginals(graph, result).marginalCovariance(key)
    mig_only = batched_projection_factor(observations, frame, key).linearize(result).information()
    expected = np.linalg.inv(mig_only + np.linalg.inv(prior_covariance))
    np.testing.assert_allclose(posterior, expected, rtol=1e-9)


def test_explicit_factor_needs_measurement_noise(observations, frame):
    with pytest.raises(CovarianceError, match="folded"):
        explicit_projection_factor(observations[0], frame, G, parameter_key(0))


def test_jacobian_shape_guard():
    with pytest.raises(ShapeError, match=r"\(4, 3\)"):
        checked_jacobian(np.zeros((2, 3)), 4, 3, "test")
    with pytest.raises(ShapeError, match="NaN"):
        checked_jacobian(np.full((2, 3), np.nan), 2, 3, "test")


@pytest.fixture(scope="module")
def worldview():
    from gtsam_mig.io import datasets
    from gtsam_mig.sensors.dg_isd import read_digitalglobe_isd

    image = read_digitalglobe_isd(datasets.data_path(datasets.WORLDVIEW1_FILES[0]))
    model = image.model().with_parameters(np.zeros(18), np.diag(np.repeat([1.0, 0.1, 0.01, 5e-6, 0.5e-6, 0.05e-6], 3) ** 2))
    ground = model.image_to_ground([15000.0, 11000.0], 80.0)
    from gtsam_mig.geometry.observations import ImageObservation

    observation = ImageObservation(model, model.ground_to_image(ground) + [0.7, -0.4], 0.25 * np.eye(2))
    return observation, LocalFrame(ground)


def test_explicit_factor_jacobians_on_the_physical_model(worldview):
    """Both blocks of form (b) on the WorldView-1 pushbroom model, per-component steps for the
    18 parameters of mixed units."""
    from gtsam_mig.sensors.pushbroom import PARAMETER_STEPS

    observation, frame = worldview
    factor = explicit_projection_factor(observation, frame, G, parameter_key(1))
    p = np.repeat([0.5, 0.05, 0.005, 2e-6, 2e-7, 2e-8], 3)
    values = _values([0.4, -0.3, 0.2], [(parameter_key(1), p)])
    assert_factor_jacobians(factor, values, {G: 0.3, parameter_key(1): 0.3 * PARAMETER_STEPS}, rtol=1e-5, atol=1e-6)


def test_folded_factor_on_the_physical_model_holds_w_within_a_linearisation(worldview):
    """Form (a) differentiates g with W held fixed (the paper's iteration); on the physical model
    W changes with X, but so little that the full derivative differs by < 1e-5."""
    observation, frame = worldview
    factor = projection_factor(observation, frame, G)
    assert_factor_jacobians(factor, _values([0.4, -0.3, 0.2]), GROUND_STEP | {G: 0.3}, rtol=1e-5, atol=1e-5)

"""The correlated-images Monte Carlo (:mod:`gtsam_mig.experiments.correlated_images`), small and fast."""

from __future__ import annotations

import numpy as np
import pytest

from gtsam_mig.experiments import correlated_images as ci
from gtsam_mig.experiments.synthetic import SyntheticTestbed, balanced_indices


@pytest.fixture(scope="module")
def testbed():
    return SyntheticTestbed.generate()


def test_first_order_trials_are_the_physical_mig(testbed):
    """A trial's propagated error against geoposition on the perturbed pushbroom models: sub-millimetre."""
    assert ci.nonlinear_check(testbed, 10, "csm", 1, seed=3) < 1e-3


def test_joint_draws_have_the_joint_covariance(testbed):
    joint = ci.joint_covariance(testbed, balanced_indices(20)[:4], "rho=0.7")  # two real images, two each
    draws = ci.draw_parameter_errors(joint, np.random.default_rng(1), 40000).reshape(40000, -1)
    dense = joint.dense()
    sigma = np.sqrt(np.diag(dense))
    empirical = np.cov(draws.T) / np.outer(sigma, sigma)
    np.testing.assert_allclose(empirical, dense / np.outer(sigma, sigma), atol=0.03)  # 4 / sqrt(40000) = 0.02


@pytest.mark.parametrize("model", ["rho=0.5", "csm"])
def test_declared_correlation_is_honest_and_independence_is_not(testbed, model):
    config = ci.CorrelationExperimentConfig(sizes=(50,), models=(model,), trials=4000, seed=5)
    declared, assumed = ci.run(config, testbed=testbed)
    assert declared.declared and not assumed.declared
    assert declared.ce90_coverage == pytest.approx(0.90, abs=0.02)
    assert declared.le90_coverage == pytest.approx(0.90, abs=0.02)
    assert declared.mean_d2 == pytest.approx(3.0, abs=0.15)
    assert declared.true_ce90 == pytest.approx(declared.reported_ce90, rel=1e-9)
    assert declared.empirical_ce90 == pytest.approx(declared.true_ce90, rel=0.05)
    assert assumed.ce90_coverage < 0.6 and assumed.mean_d2 > 6.0
    assert assumed.true_ce90 > 1.5 * assumed.reported_ce90
    assert declared.floor_ce90 <= declared.reported_ce90 * (1 + 1e-9)
    assert declared.effective_images < 50


def test_without_correlation_both_estimators_are_today(testbed):
    declared, assumed = ci.run(ci.CorrelationExperimentConfig(sizes=(10,), models=("rho=0",), trials=500), testbed=testbed)
    assert declared.reported_ce90 == pytest.approx(assumed.reported_ce90, rel=1e-9)
    assert declared.ce90_coverage == assumed.ce90_coverage
    assert declared.floor_ce90 == 0.0 and declared.effective_images == pytest.approx(10.0, rel=1e-9)

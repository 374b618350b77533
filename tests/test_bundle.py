"""Bundle adjustment: the vectorised route equals the GTSAM factor-graph route, ISAM2 agrees,
the covariances are honest, and bad problems are refused."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gtsam_mig.bundle import BundleProblem, build_graph, solve_bundle, solve_incremental
from gtsam_mig.factors.keys import ground_key as point_key, parameter_key as image_key
from gtsam_mig.errors import GaugeError, InputError
from gtsam_mig.experiments.bundle_testbed import rpc_bundle_testbed


@pytest.fixture(scope="module")
def small():
    return rpc_bundle_testbed(n_images=6, n_points=40, seed=1)


@pytest.fixture(scope="module")
def solution(small):
    return solve_bundle(small[0])


def test_converges_and_is_consistent(small, solution):
    problem, truth = small
    assert solution.converged and solution.iterations < 15
    assert solution.reference_variance == pytest.approx(1.0, abs=0.35)
    assert truth.rpc_fit_error < 0.01


def test_vectorised_route_equals_the_factor_graph(small, solution):
    problem, _ = small
    graph, values = build_graph(problem)
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    points = np.array([result.atPoint3(point_key(j)) for j in range(problem.n_points)])
    np.testing.assert_allclose(points, solution.points, atol=1e-4)
    np.testing.assert_allclose(result.atVector(image_key(2)), solution.parameters[2], atol=1e-4)
    marginals = gtsam.Marginals(graph, result)
    for j in (0, 7, 33):
        np.testing.assert_allclose(marginals.marginalCovariance(point_key(j)), solution.point_covariance(j), rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(marginals.marginalCovariance(image_key(4)), solution.parameter_covariance(4), rtol=1e-5, atol=1e-9)


def test_isam2_adding_images_one_by_one(small, solution):
    problem, _ = small
    points, isam = solve_incremental(problem, order=[3, 0, 5, 1, 4, 2])
    np.testing.assert_allclose(points, solution.points, atol=5e-3)
    np.testing.assert_allclose(isam.marginalCovariance(point_key(7)), solution.point_covariance(7), rtol=0.05)


def test_covariances_are_honest_over_seeds():
    """Errors of points and image biases, whitened by their marginals, have the right size."""
    points_stat, bias_stat = [], []
    for seed in range(4):
        problem, truth = rpc_bundle_testbed(n_images=8, n_points=50, seed=10 + seed)
        sol = solve_bundle(problem)
        error = sol.points - truth.points
        points_stat += [e @ np.linalg.solve(sol.point_covariance(j), e) for j, e in enumerate(error)]
        bias = np.array(sol.parameters) - truth.biases
        bias_stat += [e @ np.linalg.solve(sol.parameter_covariance(i), e) for i, e in enumerate(bias)]
    assert np.mean(points_stat) == pytest.approx(3.0, abs=0.6)  # chi-square(3), 200 points
    assert np.mean(bias_stat) == pytest.approx(2.0, abs=0.9)  # chi-square(2), 32 images


def test_report(solution):
    report = solution.report([0, 5])
    assert report[0].geodetic[0] == pytest.approx(36.0, abs=0.05)
    assert 0 < report[1].ce90 < 1.0 and 0 < report[1].le90 < 2.0


def test_composition_with_user_keys(small, solution):
    """The factors go into a user's graph under the user's keys, beside the user's own factors."""
    problem, truth = small
    pk = [gtsam.symbol("L", j) for j in range(problem.n_points)]
    ik = [gtsam.symbol("C", i) for i in range(len(problem.images))]
    graph, values = build_graph(problem, pk, ik)
    # the user's own knowledge: a survey puts point 10 at its true position to 5 cm
    graph.add(gtsam.PriorFactorPoint3(pk[10], truth.points[10], gtsam.noiseModel.Isotropic.Sigma(3, 0.05)))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
    assert np.linalg.norm(result.atPoint3(pk[10]) - truth.points[10]) < 0.1
    with_survey = gtsam.Marginals(graph, result).marginalCovariance(pk[10])
    assert np.trace(with_survey) < 0.5 * np.trace(solution.point_covariance(10))


def test_bad_problems(small):
    problem, _ = small
    lonely = np.flatnonzero(problem.point_index == 39)
    keep = np.setdiff1d(np.arange(problem.n_observations), lonely[1:])
    with pytest.raises(InputError, match="tie point 39 is seen by 1 image"):
        BundleProblem(problem.images, problem.frame, problem.image_index[keep], problem.point_index[keep],
                      problem.measurements[keep], problem.measurement_covariances[keep], problem.initial_points, problem.control)
    free = [type(img)(img.rpc) for img in problem.images]
    for img in free:
        img._covariance[:] = 0.0
    with pytest.raises(GaugeError, match="no datum"):
        BundleProblem(free, problem.frame, problem.image_index, problem.point_index, problem.measurements,
                      problem.measurement_covariances, problem.initial_points, {})
    with pytest.raises(InputError, match="reference points"):
        BundleProblem(problem.images, problem.frame, problem.image_index, problem.point_index + 100,
                      problem.measurements, problem.measurement_covariances, problem.initial_points, problem.control)

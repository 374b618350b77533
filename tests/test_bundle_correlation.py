"""Joint parameter priors across the images of a bundle (issue 18, item 3) and the joint covariance
of two adjusted points with their distance and height difference (item 6)."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from gtsam_mig.estimation.bundle import banded, build_graph, schur, solve_bundle, solve_incremental
from gtsam_mig.estimation.bundle import evaluation as bundle
from gtsam_mig.experiments.bundle_relative import relative_monte_carlo
from gtsam_mig.experiments.bundle_testbed import rpc_bundle_testbed, sparse_bundle_testbed
from gtsam_mig.factors.keys import ground_key, parameter_key
from gtsam_mig.geometry.correlation import JointParameterCovariance
from gtsam_mig.plumbing.errors import CovarianceError, ShapeError

PASSES = [0, 0, 0, 1, 1, 1]


def _joint(problem, passes, rho: float) -> JointParameterCovariance:
    return JointParameterCovariance.same_pass([img.parameter_covariance for img in problem.images], passes, rho)


def _relative(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(b)))


@pytest.fixture(scope="module")
def block():
    """6 images in two passes (rho 0.8), 30 points, no control: the datum comes from the priors."""
    problem, truth = rpc_bundle_testbed(n_images=6, n_points=30, seed=1, n_control=0)
    return dataclasses.replace(problem, parameter_correlation=_joint(problem, PASSES, 0.8)), truth


@pytest.fixture(scope="module")
def solved(block):
    return solve_bundle(block[0])


def _dense_gls(problem, points, parameters):
    """The full normal matrix at the estimate, of our own: whitened observation Jacobians, the
    control priors and the joint prior's information C_p^-1 (a dense inverse of the joint), and
    the gradient; returns (N, g) over (X_0..X_P-1, p_0..p_N-1)."""
    ev = bundle._Evaluator(problem)
    e = ev.evaluate(points, parameters, partials=True)
    n_p, k = problem.n_points, [img.n_parameters for img in problem.images]
    offsets = 3 * n_p + np.concatenate([[0], np.cumsum(k)])
    jac = np.zeros((2 * problem.n_observations, offsets[-1]))
    for m, (i, j) in enumerate(zip(problem.image_index, problem.point_index)):
        jac[2 * m : 2 * m + 2, 3 * j : 3 * j + 3] = e.wb[m]
        jac[2 * m : 2 * m + 2, offsets[i] : offsets[i + 1]] = e.wa[m, :, : k[i]]
    normal, gradient = jac.T @ jac, jac.T @ e.whitened.ravel()
    for j, (mean, cov) in problem.control.items():
        info = np.linalg.inv(cov)
        normal[3 * j : 3 * j + 3, 3 * j : 3 * j + 3] += info
        gradient[3 * j : 3 * j + 3] += info @ (points[j] - mean)
    info = np.linalg.inv(problem.parameter_correlation.dense())
    normal[3 * n_p :, 3 * n_p :] += info
    gradient[3 * n_p :] += info @ np.concatenate(parameters)
    return normal, gradient, offsets


def test_joint_prior_equals_dense_gls(block, solved):
    problem, _ = block
    normal, gradient, offsets = _dense_gls(problem, solved.points, solved.parameters)
    covariance = np.linalg.inv(normal)
    step = -covariance @ gradient
    assert np.max(np.abs(step) / np.sqrt(np.diag(covariance))) < 1e-6  # at the GLS minimum
    points = solved.point_covariances()
    for j in range(problem.n_points):
        assert _relative(points[j], covariance[3 * j : 3 * j + 3, 3 * j : 3 * j + 3]) < 1e-9
    for i, cov in enumerate(solved.parameter_covariances()):
        assert _relative(cov, covariance[offsets[i] : offsets[i + 1], offsets[i] : offsets[i + 1]]) < 1e-9
    for j, k in [(0, 1), (3, 17), (29, 5)]:
        assert _relative(solved.point_pair_covariance(j, k), covariance[3 * j : 3 * j + 3, 3 * k : 3 * k + 3]) < 1e-9
    # the joint prior's rank counts in the redundancy like the per-image priors it replaces
    assert solved.dof == 2 * problem.n_observations + 12 - 3 * problem.n_points - 12


def test_factors_route_equals_schur(block, solved):
    reference = solve_bundle(block[0], method="factors")
    assert _relative(reference.points, solved.points) < 1e-9
    points = solved.point_covariances()
    for j in range(block[0].n_points):
        assert _relative(points[j], reference.point_covariance(j)) < 1e-9
    for i, cov in enumerate(solved.parameter_covariances()):
        assert _relative(cov, reference.parameter_covariance(i)) < 1e-9
    assert _relative(solved.point_pair_covariance(2, 9), reference.point_pair_covariance(2, 9)) < 1e-9
    assert _relative(solved.diagnostics().explained_covariances, reference.diagnostics().explained_covariances) < 1e-9


def test_build_graph_has_one_joint_prior_per_group(block, solved):
    problem, _ = block
    graph, values = build_graph(problem)
    assert graph.size() == problem.n_observations + 2  # two passes, no per-image priors
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    np.testing.assert_allclose([result.atPoint3(ground_key(j)) for j in range(problem.n_points)], solved.points, atol=1e-4)
    marginals = gtsam.Marginals(graph, result)
    for j in (0, 11):
        np.testing.assert_allclose(marginals.marginalCovariance(ground_key(j)), solved.point_covariance(j), rtol=1e-5)
    np.testing.assert_allclose(marginals.marginalCovariance(parameter_key(4)), solved.parameter_covariance(4), rtol=1e-5)


def test_isam2_swaps_the_members_own_priors_for_the_joint_one(block, solved):
    """Images added one by one, in an order that interleaves the two passes: each enters with its
    own prior, the last of a pass replaces its pass's own priors by the joint one, and ISAM2 ends
    at solve_bundle's solution and covariances."""
    problem, _ = block
    points, isam = solve_incremental(problem, order=[0, 3, 1, 4, 2, 5])
    np.testing.assert_allclose(points, solved.points, atol=1e-4)
    graph = isam.getFactorsUnsafe()
    live = [graph.at(k) for k in range(graph.size()) if graph.exists(k)]
    assert len(live) == problem.n_observations + 2  # the observations and the two joint priors, nothing else
    for j in (0, 11):
        np.testing.assert_allclose(isam.marginalCovariance(ground_key(j)), solved.point_covariance(j), rtol=1e-4)
    np.testing.assert_allclose(isam.marginalCovariance(parameter_key(4)), solved.parameter_covariance(4), rtol=1e-4)


def test_shared_errors_do_not_average_out(block, solved):
    """The same block with independent priors: every point's covariance grows with the shared
    fraction (the images' common error is no longer averaged over the six), while the relative
    geometry of two points barely changes (the shared error moves both)."""
    problem, _ = block
    independent = solve_bundle(dataclasses.replace(problem, parameter_correlation=None))
    grown = np.linalg.eigvalsh(solved.point_covariances() - independent.point_covariances())
    assert np.all(grown[:, -1] > 0.1)  # m^2: every point gains variance in some direction
    assert np.trace(solved.point_covariances()[:, :2, :2], axis1=1, axis2=2).mean() > 2.0 * np.trace(
        independent.point_covariances()[:, :2, :2], axis1=1, axis2=2).mean()
    a, b = solved.relative_accuracy(0, 1), independent.relative_accuracy(0, 1)
    assert a.distance_sigma < 1.5 * b.distance_sigma
    assert a.distance_sigma < 0.2 * a.independent_distance_sigma


SPARSE_S = {"DENSE_FILL": 2.0, "DENSE_S_MAX_IMAGES": 0, "DENSE_S_FILL": 2.0}


@pytest.mark.parametrize("passes, route", [("strip", "banded"), ("far", "gtsam"), ("far", "dense")])
def test_routes_with_the_joint_prior(passes, route, monkeypatch):
    """Images of one pass consecutive along the strip keep S banded; passes linking images far
    apart widen the band past BANDED_MAX_BLOCK and the GTSAM route takes it: both (and dense)
    equal the reference route."""
    if route != "dense":
        for name, value in SPARSE_S.items():
            monkeypatch.setattr(schur, name, value)
    monkeypatch.setattr(schur, "BANDED_MAX_BLOCK", 10)  # the strip: 2 x 4 images; the far passes: wider
    monkeypatch.setattr(banded, "MIN_GROUP", 1)
    problem, _ = sparse_bundle_testbed(n_images=12, n_points=60, views=(2, 4), n_control=3, seed=2, distinct_geometries=4)
    labels = np.arange(12) // 3 if passes == "strip" else np.arange(12) % 3
    problem = dataclasses.replace(problem, parameter_correlation=_joint(problem, list(labels), 0.6))
    fast, reference = solve_bundle(problem), solve_bundle(problem, method="factors")
    reduced = fast._covariances.reduced
    assert (reduced.banded is not None) == (route == "banded") and reduced.dense_s == (route == "dense")
    assert _relative(fast.points, reference.points) < 1e-9
    points = fast.point_covariances()
    for j in range(problem.n_points):
        assert _relative(points[j], reference.point_covariance(j)) < 1e-9
    for i, cov in enumerate(fast.parameter_covariances()):
        assert _relative(cov, reference.parameter_covariance(i)) < 1e-9
    compared = 0
    for k in range(1, 20):
        try:
            pair = fast.point_pair_covariance(0, k)
        except CovarianceError:  # the banded route: images outside its band
            assert route == "banded"
            continue
        assert _relative(pair, reference.point_pair_covariance(0, k)) < 1e-9
        compared += 1
    assert compared >= 3


def test_point_pair_outside_the_band_is_a_clear_error(monkeypatch):
    for name, value in SPARSE_S.items():
        monkeypatch.setattr(schur, name, value)
    monkeypatch.setattr(banded, "MIN_GROUP", 1)
    problem, _ = sparse_bundle_testbed(n_images=12, n_points=60, views=(2, 3), n_control=3, seed=2, distinct_geometries=4)
    solution = solve_bundle(problem)
    images = [set(problem.image_index[problem.point_index == j].tolist()) for j in range(problem.n_points)]
    j = int(np.argmin([min(s) for s in images]))
    k = int(np.argmax([max(s) for s in images]))
    with pytest.raises(CovarianceError, match="band"):
        solution.point_pair_covariance(j, k)


def test_a_joint_over_other_images_is_refused(block):
    problem, _ = block
    with pytest.raises(ShapeError):
        dataclasses.replace(problem, parameter_correlation=_joint(problem, PASSES[:5], 0.5).subset(range(5)))
    wrong = JointParameterCovariance.same_pass([4.0 * img.parameter_covariance for img in problem.images], PASSES, 0.5)
    with pytest.raises(CovarianceError, match="image 0"):
        dataclasses.replace(problem, parameter_correlation=wrong)


def test_relative_accuracy_by_monte_carlo():
    """Measurement noise and the images' biases redrawn (jointly from the declared C_p), the block
    re-solved from the truth (:mod:`gtsam_mig.experiments.bundle_relative`): the errors of distance
    and height difference of point pairs against the reported sigmas (coverage of the 90% interval
    within a 3-sigma binomial bound), and the shared errors cancelling in the differences."""
    result = relative_monte_carlo(40)
    n = 2 * result.distance_z.size
    assert abs(result.coverage() - 0.90) < 3 * np.sqrt(0.09 / n)
    assert 0.75 < result.rms() < 1.25
    assert np.all(result.distance_sigma < 0.2 * result.independent_distance_sigma)
    assert np.all(result.height_sigma < result.independent_height_sigma)

"""Bundle adjustment: the datum checked by rank, singular priors alike on every route, unobserved
images, and the problem's inputs refused before they reach GTSAM."""

from __future__ import annotations

import warnings

import gtsam
import numpy as np
import pytest

from gtsam_mig.estimation.bundle import BundleProblem, build_graph, solve_bundle, solve_incremental
from gtsam_mig.experiments.bundle_testbed import rpc_bundle_testbed
from gtsam_mig.factors import sensor_parameter_prior
from gtsam_mig.factors.keys import ground_key, parameter_key
from gtsam_mig.plumbing.errors import CovarianceError, GaugeError, InputError, NonFiniteError, ShapeError
from gtsam_mig.sensors.base import Projection
from gtsam_mig.sensors.rpc_error import BiasedRPCModel


@pytest.fixture(scope="module")
def small():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return rpc_bundle_testbed(n_images=6, n_points=40, seed=1)


def _variant(problem, images=None, control=None, **fields):
    """The problem with other images, control or fields (image_index, measurements...)."""
    args = dict(
        images=problem.images if images is None else images, frame=problem.frame, image_index=problem.image_index,
        point_index=problem.point_index, measurements=problem.measurements,
        measurement_covariances=problem.measurement_covariances, initial_points=problem.initial_points,
        control=problem.control if control is None else control,
    )
    args.update(fields)
    return BundleProblem(**args)


def _without_prior(images, affine):
    free = [BiasedRPCModel(img.rpc, affine=affine) for img in images]
    for img in free:
        img._covariance[:] = 0.0
    return free


def _lm_points(problem):
    graph, values = build_graph(problem)
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    return np.array([result.atPoint3(ground_key(j)) for j in range(problem.n_points)]), graph.error(result)


def test_a_singular_prior_is_the_same_prior_on_every_route(small):
    """affine_sigma = 0: the affine terms have no prior. The factor graph (LM), the vectorised
    solver and ISAM2 agree; before, the graph's prior was a NaN noise model (LM 7.5 m off with
    error NaN) and ISAM2 raised GTSAM's IndeterminantLinearSystem."""
    problem, truth = small
    images = [BiasedRPCModel(img.rpc, affine=True, affine_sigma=0.0) for img in problem.images]
    singular = _variant(problem, images)
    prior = sensor_parameter_prior(images[0], parameter_key(0))
    values = gtsam.Values()
    values.insert(parameter_key(0), np.array([1.0, -2.0, 5.0, 5.0, 5.0, 5.0]))
    offset_only = images[0].parameter_covariance[:2, :2]
    assert prior.error(values) == pytest.approx(0.5 * np.array([1.0, -2.0]) @ np.linalg.solve(offset_only, [1.0, -2.0]), rel=1e-12)
    solution = solve_bundle(singular)
    points, error = _lm_points(singular)
    assert solution.converged and np.isfinite(error)
    np.testing.assert_allclose(points, solution.points, atol=1e-4)
    incremental, _ = solve_incremental(singular)
    np.testing.assert_allclose(incremental, solution.points, atol=5e-3)
    assert np.abs(solution.points - truth.points).max() < 3.0


def test_the_datum_is_checked_by_rank(small):
    """No priors: affine images with one control point leave a rotation and scale of the block
    free (before: 50 iterations, not converged, 44 m errors, sigma 125 m), and bias-only images
    with no control a shift. Three control points fix the affine block."""
    problem, _ = small
    control = list(problem.control.items())
    with pytest.raises(GaugeError, match="no datum.*free"):
        _variant(problem, _without_prior(problem.images, affine=True), dict(control[:1]))
    with pytest.raises(GaugeError, match="no datum"):
        _variant(problem, _without_prior(problem.images, affine=False), {})
    determined = _variant(problem, _without_prior(problem.images, affine=True), dict(control[:3]))
    assert solve_bundle(determined).converged
    _variant(problem, _without_prior(problem.images, affine=False), dict(control[:1]))  # a shift fixed by one point


def test_a_weak_but_proper_prior_fixes_the_datum(small):
    """A proper prior fixes the datum, however precise the measurements beside it: with no control
    and measurements of 1e-4 px (like the real triplet's --assumed-rand-m 0.01 case) the check
    used to call the common shift free, because the priors were weak next to the data. Without
    the priors it is free."""
    problem, _ = small
    precise = _variant(problem, control={}, measurement_covariances=problem.measurement_covariances * 1e-8)
    solution = solve_bundle(precise)
    assert solution.converged and np.isfinite(solution.reference_variance)
    with pytest.raises(GaugeError, match="no datum"):
        _variant(precise, _without_prior(problem.images, affine=False), {})


def test_unobserved_images_are_not_adjusted(small):
    problem, _ = small
    baseline = solve_bundle(problem)
    no_prior = _without_prior(problem.images[:1], affine=False)[0]
    with_prior = BiasedRPCModel(problem.images[0].rpc)
    extended = _variant(problem, problem.images + [no_prior, with_prior])
    solution = solve_bundle(extended)
    assert solution.dof == baseline.dof  # the unobserved images count neither rows nor unknowns
    assert solution.reference_variance == pytest.approx(baseline.reference_variance, rel=1e-9)
    with pytest.raises(InputError, match="no observations and no prior"):
        solution.parameter_covariance(len(problem.images))
    np.testing.assert_allclose(solution.parameter_covariance(len(problem.images) + 1), with_prior.parameter_covariance, rtol=1e-9)
    for bad in (-1, 99, 1.5, True):
        with pytest.raises(InputError):
            solution.parameter_covariance(bad)
        with pytest.raises(InputError):
            solution.point_covariance(bad)
    reference = solve_bundle(extended, method="factors")
    np.testing.assert_allclose(reference.points, solution.points, atol=1e-6)
    assert reference.dof == solution.dof
    points, _ = solve_incremental(extended)
    np.testing.assert_allclose(points, solution.points, atol=5e-3)


def test_incremental_order_and_its_gauge(small):
    """ISAM2 refuses, in our words, an order whose first image does not fix its own datum: affine
    parameters without priors, seen with fewer than three control points. The same problem in
    another order (or solve_bundle) is fine."""
    problem, _ = small
    free = _variant(problem, _without_prior(problem.images, affine=True))
    controls = [len(set(problem.control) & set(problem.point_index[problem.image_index == i])) for i in range(len(problem.images))]
    weak, strong = int(np.argmin(controls)), int(np.argmax(controls))
    assert controls[weak] < 3 <= controls[strong]
    rest = [i for i in range(len(problem.images)) if i not in (weak, strong)]
    with pytest.raises(GaugeError, match=f"could not add image {weak}"):
        solve_incremental(free, order=[weak, strong] + rest)
    points, _ = solve_incremental(free, order=np.argsort(controls, kind="stable")[::-1])  # best-controlled first
    np.testing.assert_allclose(points, solve_bundle(free).points, atol=5e-3)
    with pytest.raises(InputError, match="distinct"):
        solve_incremental(problem, order=[0, 0, 1, 2, 3, 4])


class _BrokenSensor(BiasedRPCModel):
    """A sensor whose project() returns a wrongly shaped or NaN result."""

    def __init__(self, base, fault):
        super().__init__(base.rpc)
        self.fault = fault

    def project(self, ground, parameters=None):
        good = super().project(ground, parameters)
        if self.fault == "shape":
            return Projection(good.image[:, :1], good.ground_partials, good.sensor_partials)
        return Projection(good.image * np.nan, good.ground_partials, good.sensor_partials)


def test_bad_problem_inputs(small):
    problem, _ = small
    m = problem.n_observations
    with pytest.raises(InputError, match="image 2 is a str"):
        _variant(problem, problem.images[:2] + ["image.xml"] + problem.images[3:])
    with pytest.raises(ShapeError, match="image 1 .* image coordinates of shape"):
        _variant(problem, [problem.images[0], _BrokenSensor(problem.images[1], "shape")] + problem.images[2:])
    with pytest.raises(NonFiniteError, match="image 1 .*non-finite image coordinates"):
        _variant(problem, [problem.images[0], _BrokenSensor(problem.images[1], "nan")] + problem.images[2:])
    mean, cov = problem.control[0]
    for j in (-1, 999, 1.5, True):
        with pytest.raises(InputError, match="control point index"):
            _variant(problem, control={j: (mean, cov)})
    with pytest.raises(InputError, match="integer"):
        _variant(problem, image_index=problem.image_index + 0.5)
    _variant(problem, image_index=problem.image_index.astype(float))  # integral floats are indices
    with pytest.raises(InputError, match="image_index"):
        _variant(problem, image_index=np.where(np.arange(m) == 3, -1, problem.image_index))
    repeated = np.concatenate([np.arange(m), [5]])
    with pytest.raises(InputError, match=f"observations 5 and {m} both measure point"):
        _variant(problem, image_index=problem.image_index[repeated], point_index=problem.point_index[repeated],
                 measurements=problem.measurements[repeated], measurement_covariances=problem.measurement_covariances[repeated])
    asymmetric = problem.measurement_covariances.copy()
    asymmetric[7, 0, 1] += 0.01
    with pytest.raises(CovarianceError, match="observation 7 is not symmetric"):
        _variant(problem, measurement_covariances=asymmetric)
    indefinite = problem.measurement_covariances.copy()
    indefinite[4] = [[1.0, 2.0], [2.0, 1.0]]
    with pytest.raises(CovarianceError, match="observation 4 is not positive definite"):
        _variant(problem, measurement_covariances=indefinite)

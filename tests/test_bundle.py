"""Bundle adjustment: the Schur route equals the per-observation GTSAM route and the factor graph,
ISAM2 agrees, the covariances are honest, and bad problems are refused."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gtsam_mig.estimation.bundle import BundleProblem, banded, build_graph, schur, solve_bundle, solve_incremental
from gtsam_mig.estimation.bundle import evaluation as bundle
from gtsam_mig.experiments.bundle_testbed import rpc_bundle_testbed, sparse_bundle_testbed
from gtsam_mig.factors.keys import ground_key, parameter_key
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.plumbing.errors import CovarianceError, GaugeError, GeometryError, InputError, ShapeError


@pytest.fixture(scope="module")
def small():
    return rpc_bundle_testbed(n_images=6, n_points=40, seed=1)


@pytest.fixture(scope="module")
def solution(small):
    return solve_bundle(small[0])


def _relative(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(b)))


def test_converges_and_is_consistent(small, solution):
    problem, truth = small
    assert solution.converged and solution.iterations < 15
    assert solution.reference_variance == pytest.approx(1.0, abs=0.35)
    assert truth.rpc_fit_error < 0.01


# dense Z and S; sparse Z, dense S; sparse Z, S block-banded (3 blocks of 4 images: the selected
# inverse's off-diagonal blocks are used); sparse Z and S solved by GTSAM's HessianFactor graph
SPARSE_S = {"DENSE_FILL": 2.0, "DENSE_S_MAX_IMAGES": 0, "DENSE_S_FILL": 2.0}
PATHS = {"dense": {}, "sparse-z": {"DENSE_FILL": 2.0}, "banded": SPARSE_S, "gtsam": {**SPARSE_S, "BANDED_MAX_BLOCK": 0}}
ROUTE = {"dense": (True, True, False), "sparse-z": (False, True, False), "banded": (False, False, True), "gtsam": (False, False, False)}


@pytest.mark.parametrize("path", PATHS)
def test_schur_equals_the_per_observation_route(path, monkeypatch):
    """Solution, every point and image covariance and every observation's explained covariance
    J C_x J' agree to 1e-9 with one GTSAM JacobianFactor per observation and gtsam.Marginals."""
    for name, value in PATHS[path].items():
        monkeypatch.setattr(schur, name, value)
    monkeypatch.setattr(banded, "MIN_GROUP", 1)
    problem, _ = sparse_bundle_testbed(n_images=12, n_points=60, views=(2, 4), n_control=3, seed=2, distinct_geometries=4)
    fast, reference = solve_bundle(problem), solve_bundle(problem, method="factors")
    reduced = fast._covariances.reduced
    assert (reduced.dense_z, reduced.dense_s, reduced.banded is not None) == ROUTE[path]
    if path == "banded":
        assert reduced.banded.layout.n_blocks >= 3
    assert fast.iterations == reference.iterations
    assert _relative(fast.points, reference.points) < 1e-9
    assert _relative(np.array(fast.parameters), np.array(reference.parameters)) < 1e-9
    points = fast.point_covariances()
    for j in range(problem.n_points):
        assert _relative(points[j], reference.point_covariance(j)) < 1e-9
    for i, cov in enumerate(fast.parameter_covariances()):
        assert _relative(cov, reference.parameter_covariance(i)) < 1e-9
    # images 3 and 4 share points (strip neighbours): their cross-covariance is on every route
    assert _relative(fast.parameter_pair_covariance(3, 4), reference.parameter_pair_covariance(3, 4)) < 1e-9
    assert _relative(fast.parameter_pair_covariance(4, 3), reference.parameter_pair_covariance(3, 4).T) < 1e-9
    if path == "banded":  # far apart on the strip: outside the band
        with pytest.raises(CovarianceError, match="within its band"):
            fast.parameter_pair_covariance(0, 11)
    else:
        assert _relative(fast.parameter_pair_covariance(0, 11), reference.parameter_pair_covariance(0, 11)) < 1e-9
    with pytest.raises(InputError, match="twice"):
        fast.parameter_pair_covariance(2, 2)
    assert _relative(fast.diagnostics().explained_covariances, reference.diagnostics().explained_covariances) < 1e-9


def test_vectorised_route_equals_the_factor_graph(small, solution):
    problem, _ = small
    graph, values = build_graph(problem)
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    points = np.array([result.atPoint3(ground_key(j)) for j in range(problem.n_points)])
    np.testing.assert_allclose(points, solution.points, atol=1e-4)
    np.testing.assert_allclose(result.atVector(parameter_key(2)), solution.parameters[2], atol=1e-4)
    marginals = gtsam.Marginals(graph, result)
    for j in (0, 7, 33):
        np.testing.assert_allclose(marginals.marginalCovariance(ground_key(j)), solution.point_covariance(j), rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(marginals.marginalCovariance(parameter_key(4)), solution.parameter_covariance(4), rtol=1e-5, atol=1e-9)


def test_rejected_steps_reuse_the_linearisation_and_points_are_transformed_once(small, solution, monkeypatch):
    """Normal equations are assembled once per accepted step (+ once for the covariances), however
    many damped tries are rejected; each evaluation carries every point into the sensor frame once."""
    problem, _ = small
    counts = {"assemble": 0, "evaluate": 0, "transformed": 0, "cost": 0}
    assemble, evaluate, cost, to_crs = (schur.NormalEquations.assemble.__func__, bundle._Evaluator.evaluate,
                                        bundle._Evaluator.cost, LocalFrame.to_crs)

    def counting_assemble(cls, *args, **kwargs):
        counts["assemble"] += 1
        return assemble(cls, *args, **kwargs)

    def counting_evaluate(self, *args, **kwargs):
        counts["evaluate"] += 1
        return evaluate(self, *args, **kwargs)

    def rejecting_cost(self, *args, **kwargs):  # the first two tries of the first step look bad
        counts["cost"] += 1
        return np.inf if counts["cost"] in (2, 3) else cost(self, *args, **kwargs)

    def counting_to_crs(self, enu, crs):
        counts["transformed"] += len(np.atleast_2d(enu))
        return to_crs(self, enu, crs)

    monkeypatch.setattr(schur.NormalEquations, "assemble", classmethod(counting_assemble))
    monkeypatch.setattr(bundle._Evaluator, "evaluate", counting_evaluate)
    monkeypatch.setattr(bundle._Evaluator, "cost", rejecting_cost)
    monkeypatch.setattr(LocalFrame, "to_crs", counting_to_crs)
    sol = solve_bundle(problem)
    assert sol.converged
    assert counts["assemble"] == sol.iterations + 1
    assert counts["evaluate"] >= sol.iterations + 3  # the start, one per step, two (or more) rejected tries
    assert counts["transformed"] == counts["evaluate"] * problem.n_points
    np.testing.assert_allclose(sol.points, solution.points, atol=1e-6)


def test_isam2_adding_images_one_by_one(small, solution):
    problem, _ = small
    calls = []
    points, isam = solve_incremental(problem, order=[3, 0, 5, 1, 4, 2], progress=lambda *call: calls.append(call))
    assert calls == [(k + 1, 6, f"image {i}") for k, i in enumerate([3, 0, 5, 1, 4, 2])]  # once per image, after its update
    np.testing.assert_allclose(points, solution.points, atol=5e-3)
    np.testing.assert_allclose(isam.marginalCovariance(ground_key(7)), solution.point_covariance(7), rtol=0.05)


def test_covariances_are_honest_over_seeds():
    """Errors of points and image biases, whitened by their marginals, have the right size."""
    points_stat, bias_stat = [], []
    for seed in range(4):
        problem, truth = rpc_bundle_testbed(n_images=8, n_points=50, seed=10 + seed)
        sol = solve_bundle(problem)
        error = sol.points - truth.points
        points_stat += list(np.einsum("pi,pij,pj->p", error, np.linalg.inv(sol.point_covariances()), error))
        bias = np.array(sol.parameters) - truth.biases
        bias_stat += [e @ np.linalg.solve(c, e) for e, c in zip(bias, sol.parameter_covariances())]
    assert np.mean(points_stat) == pytest.approx(3.0, abs=0.6)  # chi-square(3), 200 points
    assert np.mean(bias_stat) == pytest.approx(2.0, abs=0.9)  # chi-square(2), 32 images


def test_report(solution):
    report = solution.report([0, 5])
    assert report[0].geodetic[1] == pytest.approx(36.0, abs=0.05)  # (lon, lat, h)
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


def test_mask_leaving_a_point_one_view(small, solution):
    """Masking all but one view of a point holds it fixed, drops its last view from the fit
    (exactly: one view carries no information on the images) and leaves it untestable."""
    problem, _ = small
    j = 39
    rows = np.flatnonzero(problem.point_index == j)
    active = np.ones(problem.n_observations, dtype=bool)
    active[rows[1:]] = False
    masked = solve_bundle(problem, active=active)
    assert not masked.determined[j] and masked.used.sum() == problem.n_observations - len(rows)
    assert masked.dof == solution.dof - 2 * len(rows) + 3
    with pytest.raises(GeometryError, match="ground point 39"):
        masked.point_covariance(j)
    assert np.all(np.isnan(masked.point_covariances()[j]))
    stats = masked.observation_statistics()
    assert np.all(stats.dof[rows] == 0) and np.all(stats.p_value[rows] == 1.0)
    keep = problem.point_index != j
    np.testing.assert_allclose(np.delete(masked.points, j, axis=0),
                               np.delete(solve_bundle(problem, active=keep).points, j, axis=0), atol=1e-9)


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
    with pytest.raises(ShapeError, match="observation mask"):
        solve_bundle(problem, active=np.ones(3, dtype=bool))
    with pytest.raises(InputError, match="method"):
        solve_bundle(problem, method="dense")


def test_a_start_far_off_the_ground_is_refused(small, solution):
    """Started 1e12 m away, LM returned points 2.7e14 m off with only converged=False."""
    problem, _ = small
    parameters = [np.zeros(img.n_parameters) for img in problem.images]
    with pytest.raises(InputError, match=r"40 starting point\(s\) lie off the surface of the Earth by more than 1000 km"):
        solve_bundle(problem, initial=(problem.initial_points + 1e12, parameters))
    one = problem.initial_points.copy()
    one[7] += [0.0, 0.0, 2e6]  # one point 2000 km up
    with pytest.raises(InputError, match="point 7 at 2e\\+06 m from the frame origin"):
        solve_bundle(problem, initial=(one, parameters))
    near = problem.initial_points + [300.0, -200.0, 500.0]  # a poor start on the ground is still a start
    assert np.allclose(solve_bundle(problem, initial=(near, parameters)).points, solution.points, atol=1e-6)

"""Blunders in bundle adjustment: data snooping, robust losses (IRLS = GTSAM's Robust kernels) and
multi-pass outlier removal, against independent facts (GTSAM's graph and Marginals, chi-square)."""

from __future__ import annotations

import dataclasses
import json

import gtsam
import numpy as np
import pytest
from scipy import stats

from gtsam_mig.estimation.bundle import (
    BundleProblem,
    adjust_rejecting_outliers,
    build_graph,
    snoop_bundle,
    solve_bundle,
)
from gtsam_mig.estimation.bundle.renumbering import RenumberedEngine
from gtsam_mig.estimation.snooping import block_statistics
from gtsam_mig.experiments.bundle_testbed import rpc_bundle_testbed, with_blunders
from gtsam_mig.factors.keys import ground_key, parameter_key
from gtsam_mig.factors.losses import as_loss
from gtsam_mig.plumbing.errors import InputError


@pytest.fixture(scope="module")
def opening():
    """The issue's opening example: 5 images x 50 points, one 100 px blunder."""
    problem, _ = rpc_bundle_testbed(n_images=5, n_points=50, visibility=1.0, seed=3)
    measurements = problem.measurements.copy()
    measurements[17, 0] += 100.0
    bad = BundleProblem(problem.images, problem.frame, problem.image_index, problem.point_index, measurements,
                        problem.measurement_covariances, problem.initial_points, problem.control)
    return problem, bad, 17


def _sigma_distance(points, reference, covariances):
    d = points - reference
    return np.sqrt(np.einsum("pi,pij,pj->p", d, np.linalg.inv(covariances), d))


def test_opening_example_is_now_flagged(opening):
    problem, bad, m = opening
    clean, plain = solve_bundle(problem), solve_bundle(bad)
    j = problem.point_index[m]
    assert plain.converged and plain.reference_variance > 50  # what the issue saw: converged, silent
    assert np.linalg.norm(plain.points[j] - clean.points[j]) > 5.0
    statistics = plain.observation_statistics()
    assert int(np.argmax(statistics.statistic)) == m and statistics.p_value[m] < 1e-12
    snooped, report = snoop_bundle(bad)
    assert report.rejected_indices == [m] and report.global_after.value < 1.5 and not report.inlier[m]
    result = adjust_rejecting_outliers(bad)
    assert result.rejected_indices == [m] and not result.inlier[m] and result.inlier.sum() == bad.n_observations - 1
    np.testing.assert_allclose(result.solution.points, snooped.points, atol=1e-6)
    # the adjustment that never saw the blunder, up to LM's stopping tolerance (relative cost 1e-10)
    oracle = solve_bundle(problem, active=result.inlier)
    assert _sigma_distance(result.solution.points, oracle.points, oracle.point_covariances()).max() < 1e-3
    assert result.statistics.in_fit[m] is np.False_ and result.statistics.p_value[m] < 1e-12
    summary = json.loads(json.dumps(result.to_dict()))
    assert summary["rejected"][0]["index"] == m and len(summary["passes"]) == len(result.passes)
    assert result.passes[0].removed == 1 and len(result.passes[0].rms_per_image) == len(bad.images)


def test_statistics_equal_the_composed_graph_route():
    """GTSAM's own LM and Marginals on build_graph's factors, each factor's whitened Jacobian from
    its own linearize: the same statistics, redundancy numbers and flags as the vectorised route."""
    problem, _ = rpc_bundle_testbed(n_images=5, n_points=30, visibility=0.8, seed=4, image_seed=3)
    bad, moved = with_blunders(problem, fraction=0.03, pixels=(3.0, 30.0), seed=1)
    fast = solve_bundle(bad).observation_statistics()
    graph, values = build_graph(bad)
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    marginals = gtsam.Marginals(graph, result)
    residuals, explained = [], []
    for m in range(bad.n_observations):  # factor m is observation m (build_graph's order)
        j, i = ground_key(int(bad.point_index[m])), parameter_key(int(bad.image_index[m]))
        a, b = graph.at(m).linearize(result).jacobian()  # whitened [B, A] and -(whitened residual)
        joint = marginals.jointMarginalCovariance(gtsam.KeyVector([j, i]))
        c = np.block([[joint.at(j, j), joint.at(j, i)], [joint.at(i, j), joint.at(i, i)]])
        residuals.append(b)
        explained.append(a @ c @ a.T)
    n = bad.n_observations
    reference = block_statistics(np.array(residuals), np.broadcast_to(np.eye(2), (n, 2, 2)), np.array(explained))
    # equal up to the two optimisers' stopping tolerances (solutions ~1e-4 m apart)
    np.testing.assert_allclose(fast.statistic, reference.statistic, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(fast.redundancy, reference.redundancy, rtol=1e-6)
    assert np.array_equal(fast.failing(0.001), reference.failing(0.001)) and fast.failing(0.001).sum() >= 1


def test_false_rejection_rate_on_clean_data_is_alpha():
    """Clean blocks: in-fit statistics are chi-square(dof) (uniform p-values), the flagged fraction is alpha within
    binomial noise, and the redundancy numbers add up to the dof less what the priors absorb."""
    alpha, flagged, tests, p_values = 0.05, 0, 0, []
    for seed in range(3):
        problem, _ = rpc_bundle_testbed(n_images=6, n_points=150, visibility=0.7, seed=20 + seed, image_seed=1)
        solution = solve_bundle(problem)
        statistics = solution.observation_statistics()
        flagged += int(statistics.failing(alpha).sum())
        tests += problem.n_observations
        p_values.append(statistics.p_value)
        assert np.all(statistics.dof >= 1)  # 1 for the two views of a point seen twice: one redundancy
        assert solution.dof - 3 * len(problem.control) - 2 * len(problem.images) < statistics.redundancy.sum() < solution.dof
    sd = np.sqrt(tests * alpha * (1 - alpha))
    assert abs(flagged - tests * alpha) < 4 * sd
    assert stats.kstest(np.concatenate(p_values), "uniform").pvalue > 1e-3


def test_reduced_blunder_experiment():
    """2% blunders of 5-100 px (reduced from benchmarks/robust_bundle.py's 100 x 1000): every
    blunder found, few clean observations lost (alpha = 1e-4 over ~2000 tests), and every point
    within 0.5 sigma of the adjustment without the blundered observations."""
    problem, _ = rpc_bundle_testbed(n_images=8, n_points=300, visibility=0.8, n_control=6, seed=5, image_seed=10)
    bad, moved = with_blunders(problem, fraction=0.02, seed=2)
    result = adjust_rejecting_outliers(bad, alpha=1e-4)
    rejected, truth = set(result.rejected_indices), set(moved.tolist())
    assert len(rejected & truth) / len(truth) >= 0.95  # recall
    assert len(rejected & truth) / len(rejected) >= 0.95  # precision
    keep = np.ones(bad.n_observations, dtype=bool)
    keep[moved] = False
    oracle = solve_bundle(problem, active=keep)
    assert _sigma_distance(result.solution.points, oracle.points, oracle.point_covariances()).max() < 0.5
    assert result.solution.reference_variance == pytest.approx(1.0, abs=0.15)


def test_irls_equals_gtsam_robust_kernels():
    """solve_bundle(loss=) minimises what GTSAM's LM does on build_graph(loss=)'s Robust factors."""
    problem, _ = rpc_bundle_testbed(n_images=4, n_points=20, visibility=1.0, seed=6, image_seed=2)
    bad, _ = with_blunders(problem, fraction=0.03, pixels=(20.0, 60.0), seed=3)
    fast = solve_bundle(bad, loss="cauchy", step_tolerance=0.0)  # GTSAM's stopping rule alone
    graph, values = build_graph(bad, loss="cauchy")
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(0.0)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    points = np.array([result.atPoint3(ground_key(j)) for j in range(bad.n_points)])
    np.testing.assert_allclose(points, fast.points, atol=1e-4)  # both stop at relative cost change 1e-10
    engine = fast._covariances
    robust_cost = engine.evaluator.cost(engine.evaluation, fast.used, as_loss("cauchy"), fast.points, fast.parameters)
    assert 2 * graph.error(result) == pytest.approx(robust_cost, rel=1e-8)
    plain = solve_bundle(bad)
    assert np.abs(fast.points - points).max() < 1e-3 * np.abs(plain.points - points).max()


def test_gnc_on_the_composed_graph_is_refused_by_gtsam(opening):
    """gtsam.GncLMOptimizer re-weights a graph by cloning each factor with a new noise model, and
    GTSAM's CustomFactor has no clone(): GNC cannot run on these factors (README says so). If a
    GTSAM release lifts this, this test fails and the README should change."""
    _, bad, _ = opening
    graph, values = build_graph(bad)
    params = gtsam.GncLMParams()
    params.setKnownInliers(list(range(bad.n_observations, graph.size())))
    with pytest.raises(RuntimeError, match="clone"):
        gtsam.GncLMOptimizer(graph, values, params).optimize()


def test_bad_input(opening):
    _, bad, _ = opening
    with pytest.raises(InputError, match="alpha"):
        adjust_rejecting_outliers(bad, alpha=1.5)
    with pytest.raises(InputError, match="passes"):
        adjust_rejecting_outliers(bad, passes=0)
    with pytest.raises(InputError, match="threshold"):
        adjust_rejecting_outliers(bad, threshold=-1.0)
    with pytest.raises(InputError, match="threshold"):
        adjust_rejecting_outliers(bad, threshold=float("nan"))
    with pytest.raises(InputError, match="needs a loss"):
        adjust_rejecting_outliers(bad, loss=None, threshold=2.0)
    with pytest.raises(InputError, match="unknown robust loss"):
        solve_bundle(bad, loss="l1")
    with pytest.raises(InputError, match="alpha"):
        snoop_bundle(bad, alpha=0.0)


def test_plain_passes_progress_and_a_twice_seen_point(opening):
    """loss=None runs bulk snooping; progress is reported per pass; a blunder on a point seen by
    two images fails both views (they share one redundancy): which view is wrong cannot be told,
    so the point goes as unresolved (none of its views is called the blunder); the rest is clean."""
    problem, _, _ = opening
    rows = np.flatnonzero(problem.point_index == 5)
    keep = np.ones(problem.n_observations, dtype=bool)
    keep[rows[2:]] = False  # point 5 keeps two views
    kept = np.flatnonzero(keep)
    measurements = problem.measurements[kept].copy()
    twice = int(np.flatnonzero(problem.point_index[kept] == 5)[0])
    measurements[twice, 1] += 40.0
    bad = BundleProblem(problem.images, problem.frame, problem.image_index[kept], problem.point_index[kept], measurements,
                        problem.measurement_covariances[kept], problem.initial_points, problem.control)
    calls = []
    result = adjust_rejecting_outliers(bad, loss=None, progress=lambda done, total, label: calls.append((done, total)))
    assert calls and calls[-1] == (3, 3)
    views = np.flatnonzero(bad.point_index == 5)
    assert result.unresolved_points.tolist() == [5] and not result.inlier[views].any()
    assert not set(result.rejected_indices) & set(views.tolist())
    assert not result.solution.determined[5] and np.all(np.isnan(result.solution.point_covariances()[5]))
    assert result.solution.reference_variance == pytest.approx(1.0, abs=0.3)
    assert not result.statistics.failing(0.001)[result.inlier].any()


def test_robust_fit_converges_on_twice_seen_points_with_moderate_errors():
    """Three images, mostly twice-seen points, 10% of the measurements off by 3-10 sigma (the
    Pleiades triplet's heavy tails): points balanced between two disagreeing views creep off a
    ridge of the Cauchy cost, so the relative cost test alone ran into the 50-iteration cap. The
    step test (with no point left on a ridge) stops the fit within 0.05 sigma of a 2000-iteration
    IRLS, with the same suspects."""
    problem, _ = rpc_bundle_testbed(n_images=3, n_points=200, visibility=0.7, seed=1, image_seed=1)
    sigma = np.sqrt(problem.measurement_covariances[:, 0, 0].mean())
    bad, _ = with_blunders(problem, fraction=0.1, pixels=(3 * sigma, 10 * sigma), seed=7)
    cauchy = as_loss("cauchy")
    creeping = solve_bundle(bad, loss=cauchy, step_tolerance=0.0)  # the relative cost test alone
    assert creeping.iterations == 50 and not creeping.converged
    fit = solve_bundle(bad, loss=cauchy)
    assert fit.converged and fit.iterations < 40 and "largest step" in fit.reason
    limit = solve_bundle(bad, loss=cauchy, max_iterations=2000, step_tolerance=0.0)
    assert limit.converged and limit.iterations > 50
    covariances = solve_bundle(bad).point_covariances()
    assert _sigma_distance(fit.points, limit.points, covariances).max() < 0.05
    np.testing.assert_array_equal(fit.observation_statistics().failing(1e-3), limit.observation_statistics().failing(1e-3))

    def ridges(solution):  # on the solver's own (renumbered) points and observations
        engine, used, determined, points = solution._covariances, solution.used, solution.determined, solution.points
        if isinstance(engine, RenumberedEngine):
            r, engine = engine.renumbering, engine.engine
            used, determined, points = r.internal_observations(used), r.internal_points(determined), r.internal_points(points)
        return engine.evaluator.ridge_points(engine.evaluation, used, determined, cauchy, points, solution.parameters)

    early = solve_bundle(bad, loss=cauchy, max_iterations=3, step_tolerance=0.0)
    assert ridges(early) > 0 and ridges(fit) == 0  # a small step on a ridge does not end the fit
    plain = solve_bundle(bad, step_tolerance=1.0)  # no loss: the step test does not apply
    assert plain.iterations == solve_bundle(bad).iterations and "relative cost" in plain.reason
    with pytest.raises(InputError, match="step_tolerance"):
        solve_bundle(bad, loss=cauchy, step_tolerance=-1.0)


@pytest.mark.parametrize("kind", ["huber", "cauchy", "tukey", "geman_mcclure", "welsch"])
def test_loss_curvature_is_the_second_derivative(kind):
    loss = as_loss(kind)
    s = np.linspace(0.05, 4 * loss.threshold, 200)
    s = s[np.abs(s - loss.threshold) > 1e-3]  # Huber and Tukey have a kink in rho'' there
    h = 1e-4
    numerical = (loss.loss(s + h) - 2 * loss.loss(s) + loss.loss(s - h)) / h**2
    np.testing.assert_allclose(loss.curvature(s), numerical, atol=1e-5)


def test_a_point_every_view_of_which_the_loss_discards_is_reported_undetermined(opening):
    """A point seen twice with a 3000 px blunder: the Cauchy fit weighs both its views to nothing
    (the cost is flat in it), so the point is undetermined, with no covariance, not 'converged' at
    a place no view supports."""
    problem, _, _ = opening
    rows = np.flatnonzero(problem.point_index == 5)
    keep = np.ones(problem.n_observations, dtype=bool)
    keep[rows[2:]] = False
    measurements = problem.measurements.copy()
    measurements[rows[0]] += [3000.0, 0.0]
    bad = dataclasses.replace(problem, measurements=measurements)
    fit = solve_bundle(bad, loss="cauchy", active=keep)
    assert not fit.determined[5] and np.all(np.isnan(fit.point_covariances()[5]))
    assert "undetermined" in fit.reason
    assert fit.determined[[4, 6]].all()
    kept = solve_bundle(bad, loss="cauchy", active=keep, weight_floor=None)
    assert kept.determined[5]

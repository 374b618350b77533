"""Reliability of bundle observations: the Schur route equals GTSAM's marginals, and the
predicted shift of a point under a bias at the MDB is what re-solving with that bias does."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gtsam_mig.estimation.bundle import solve_bundle
from gtsam_mig.estimation.reliability import noncentrality, point_reliability
from gtsam_mig.experiments.bundle_testbed import sparse_bundle_testbed


@pytest.fixture(scope="module")
def block():
    problem, _ = sparse_bundle_testbed(n_images=8, n_points=40, n_control=3, seed=4, distinct_geometries=4)
    return problem, solve_bundle(problem)


def test_schur_reliability_equals_the_marginals_route(block):
    problem, fast = block
    reference = solve_bundle(problem, method="factors")
    a, b = fast.reliability(), reference.reliability()
    np.testing.assert_allclose(a.directional_redundancy, b.directional_redundancy, atol=1e-9)
    finite = np.isfinite(b.mdb)
    assert np.array_equal(finite, np.isfinite(a.mdb))
    np.testing.assert_allclose(a.mdb[finite], b.mdb[finite], rtol=1e-8)
    np.testing.assert_allclose(a.shift_norm, b.shift_norm, rtol=1e-8, atol=1e-12)
    # the observations' redundancy numbers add up to the fit's redundancy less what priors take
    assert a.redundancy[fast.used].sum() <= fast.dof + 1e-9


def test_a_bias_at_the_mdb_moves_the_point_as_predicted(block):
    problem, solution = block
    rel = solution.reliability()
    views = np.bincount(problem.point_index, minlength=problem.n_points)
    m = int(np.flatnonzero(np.isfinite(rel.mdb) & (views[problem.point_index] >= 3))[0])
    j = int(problem.point_index[m])
    # the worst bias of observation m: the point shift direction that maximises |G C^-1 nabla|
    c = problem.measurement_covariances[m]
    gains = solution._covariances.point_gains()[m]
    lower = np.linalg.cholesky(c)
    q = c - solution.diagnostics().explained_covariances[m]
    q_white = np.linalg.solve(lower, np.linalg.solve(lower, q).T)
    r, u = np.linalg.eigh(q_white)
    nabla_white = u[:, 0] * np.sqrt(noncentrality(dof=2) / r[0])
    bias = lower @ nabla_white
    predicted = gains @ np.linalg.solve(c, bias)
    measurements = problem.measurements.copy()
    measurements[m] += bias
    biased = solve_bundle(
        dataclasses.replace(problem, measurements=measurements), initial=(solution.points, solution.parameters)
    )
    moved = biased.points[j] - solution.points[j]
    np.testing.assert_allclose(moved, predicted, rtol=0.02, atol=1e-3 * np.linalg.norm(predicted))
    assert np.linalg.norm(predicted) <= rel.shift_norm[m] * (1 + 1e-9)


def test_a_point_seen_twice_is_flagged_untestable(block):
    """Leave points 5..9 two views each: every one of them is flagged, the others are not."""
    problem, solution = block
    active = np.ones(problem.n_observations, dtype=bool)
    for j in range(5, 10):
        active[np.flatnonzero(problem.point_index == j)[2:]] = False
    fit = solve_bundle(problem, active=active, initial=(solution.points, solution.parameters))
    points = point_reliability(fit.reliability(), problem.point_index, problem.n_points, fit.used)
    flagged = [j for j, p in enumerate(points) if p.untestable]
    assert flagged == list(range(5, 10))
    assert all(np.isinf(points[j].max_shift) and points[j].untestable_shift_per_sigma > 0 for j in flagged)

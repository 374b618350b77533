"""Variance components of groups of observations: E[Omega_g] = r_g under the model (Monte Carlo on a
linear least-squares problem), the groups add up to the global chi-square, bad input refused."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from gtsam_mig.estimation.variance_components import variance_components
from gtsam_mig.plumbing.errors import NonFiniteError, ShapeError


def _linear_problem(rng, n=30, d=2, p=5):
    """n blocks of dimension d with covariances C_i, a design A (n d x p), the blocks' redundancy
    numbers r_i = tr(C_i^-1 Q_v,i) with Q_v = C - A (A' C^-1 A)^-1 A', and the residual operator."""
    a = rng.normal(size=(n * d, p))
    roots = rng.normal(size=(n, d, d)) * 0.3 + np.eye(d)
    c = roots @ np.swapaxes(roots, 1, 2)
    big = np.zeros((n * d, n * d))
    for i in range(n):
        big[i * d:(i + 1) * d, i * d:(i + 1) * d] = c[i]
    weight = np.linalg.inv(big)
    normal = np.linalg.inv(a.T @ weight @ a)
    q_v = big - a @ normal @ a.T
    redundancy = np.array([np.trace(np.linalg.solve(c[i], q_v[i * d:(i + 1) * d, i * d:(i + 1) * d])) for i in range(n)])
    residual_operator = np.eye(n * d) - a @ normal @ a.T @ weight  # v = (I - A N^-1 A' W) e
    return c, big, redundancy, residual_operator


def test_the_expected_omega_of_each_group_is_its_redundancy():
    rng = np.random.default_rng(11)
    n, d, p = 30, 2, 5
    c, big, redundancy, operator = _linear_problem(rng, n, d, p)
    assert redundancy.sum() == pytest.approx(n * d - p)
    groups = np.repeat([0, 1, 2], 10)
    draws = 400
    noise = rng.multivariate_normal(np.zeros(n * d), big, size=draws) @ operator.T
    omegas = np.array([[g.omega for g in variance_components(v.reshape(n, d), c, redundancy, groups, 3)] for v in noise])
    # the mean of the draws within 4 standard errors of r_g: Omega_g is a sum of chi^2(1) weighted by
    # eigenvalues in [0, 1] (Q_v,g <= C_g) adding up to r_g, so its variance is at most 2 r_g
    expected = np.bincount(groups, weights=redundancy)
    assert np.all(np.abs(omegas.mean(axis=0) - expected) < 4 * np.sqrt(2 * expected / draws))
    # the groups add up to the global chi-square v' C^-1 v, and their r to the dof
    v = noise[0]
    components = variance_components(v.reshape(n, d), c, redundancy, groups, 3)
    assert sum(g.omega for g in components) == pytest.approx(v @ np.linalg.solve(big, v))
    assert sum(g.redundancy for g in components) == pytest.approx(n * d - p)
    # too much noise in one group shows in its component, not in the others'
    scaled = (rng.multivariate_normal(np.zeros(n * d), big, size=1) * np.repeat([1.0, 1.0, 3.0], 20)) @ operator.T
    values = [g.value for g in variance_components(scaled.reshape(n, d), c, redundancy, groups, 3)]
    assert values[2] > 3.0 and max(values[:2]) < values[2] / 2


def test_p_values_are_the_upper_chi_square_tail_and_an_empty_group_has_none():
    c = np.broadcast_to(np.eye(2), (4, 2, 2))
    v = np.array([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0], [3.0, 0.0]])
    components = variance_components(v, c, [1.0, 1.0, 0.5, 0.5], [0, 0, 1, -1], 3)
    assert components[0].omega == pytest.approx(5.0) and components[0].value == pytest.approx(2.5)
    assert components[0].p_value == pytest.approx(stats.chi2.sf(5.0, 2.0))
    assert components[1].omega == pytest.approx(2.0) and components[1].redundancy == pytest.approx(0.5)
    assert components[2].redundancy == 0.0 and np.isnan(components[2].value) and components[2].to_dict()["value"] is None


def test_bad_input_is_refused():
    c = np.broadcast_to(np.eye(2), (2, 2, 2))
    with pytest.raises(ShapeError):
        variance_components(np.zeros((2, 2)), c, [1.0, 1.0], [0, 0, 0], 1)
    with pytest.raises(NonFiniteError):
        variance_components(np.array([[np.nan, 0.0], [0.0, 0.0]]), c, [1.0, 1.0], [0, 0], 1)

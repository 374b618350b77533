"""Control points are tested like observations: the in-fit test equals the survey withheld from the rest."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gtsam_mig.estimation.bundle import solve_bundle
from gtsam_mig.experiments.bundle_testbed import sparse_bundle_testbed


@pytest.fixture(scope="module")
def block():
    problem, _ = sparse_bundle_testbed(n_images=8, n_points=60, n_control=4, seed=5, distinct_geometries=4)
    return problem


def test_the_in_fit_control_test_equals_the_withheld_one(block):
    solution = solve_bundle(block)
    indices, statistics = solution.control_statistics()
    assert indices.tolist() == [0, 1, 2, 3] and np.all(statistics.dof == 3)
    j = 2
    without = dataclasses.replace(block, control={k: v for k, v in block.control.items() if k != j})
    rest = solve_bundle(without, initial=(solution.points, solution.parameters))
    surveyed, covariance = block.control[j]
    v = surveyed - rest.points[j]
    withheld = v @ np.linalg.solve(covariance + rest.point_covariance(j), v)
    assert statistics.statistic[2] == pytest.approx(withheld, rel=1e-5)  # equal for a linear model; RPCs bend ~2e-6


def test_a_wrong_survey_fails_and_a_right_one_passes(block):
    surveyed, covariance = block.control[1]
    moved = dict(block.control)
    moved[1] = (surveyed + np.array([10.0 * np.sqrt(covariance[0, 0]), 0.0, 0.0]), covariance)  # 1 m east
    _, clean = solve_bundle(block).control_statistics()
    _, statistics = solve_bundle(dataclasses.replace(block, control=moved)).control_statistics()
    assert np.all(clean.p_value > 1e-3)
    assert statistics.p_value[1] < 1e-6 and int(np.argmax(statistics.statistic)) == 1

"""solve_bundle against an optimizer that shares nothing with it.

The oracle writes the whole problem's whitened residual vector from the problem's public inputs
only -- each measurement's residual g_i(X_j, p_i) - x_ij whitened by the inverse Cholesky factor
of its 2x2 covariance, each image's zero-mean parameter prior and each control point's prior
whitened likewise (Settergren & Merickel 2017, sec 2.3: the sum of squares the adjustment
minimises) -- and minimises it with MINPACK's Levenberg-Marquardt (``scipy.optimize.least_squares``,
method "lm") on a central-difference Jacobian of that vector. Nothing comes from the bundle's
code: not its linearisation, its partials, its Schur complement, its damping or its stopping
rule. At the optimum the bundle must find the same points and parameters, a cost no higher, and
point covariances equal to the blocks of (J'J)^-1.

The floor of the comparison is the rounding of the residual itself (ENU -> geodetic longitude
and latitude carry ~1e-14 deg, ~1.5e-9 m): a Gauss-Newton step on the oracle's Jacobian from
either optimum is 3e-9..5e-9 m, and the two optima agree to <= 3.5e-9 m and <= 2.8e-9 px.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np
import pytest
import scipy.optimize
from numpy.typing import NDArray

from gtsam_mig.estimation.bundle import BundleProblem, solve_bundle
from gtsam_mig.experiments.bundle_testbed import rpc_bundle_testbed, sparse_bundle_testbed
from gtsam_mig.sensors.rpc_error import BiasedRPCModel

#: Central-difference steps: 0.1 m keeps the geodetic rounding (~1.5e-9 m) at ~1e-8 of a
#: derivative while the RPCs' curvature over 0.1 m (0.1 px of a parameter) is far below that.
POINT_STEP_M = 0.1
PARAMETER_STEP = 0.1

#: Measured agreement <= 3.5e-9 m / <= 2.8e-9 px on every problem below; one bundle iteration is off by ~1e-4.
POINT_ATOL_M = 1e-7
PARAMETER_ATOL = 1e-7
COST_RTOL = 1e-9
COVARIANCE_RTOL = 1e-6
#: The largest Gauss-Newton step from the oracle's optimum (measured <= 4.6e-9 on every problem below).
ORACLE_STEP_FLOOR = 3e-8


class WhitenedResidual:
    """The problem's whitened residual vector over x = (points ENU (3P), parameters (sum k_i))."""

    def __init__(self, problem: BundleProblem):
        self.problem = problem
        self.n_points = problem.n_points
        self.counts = [img.n_parameters for img in problem.images]
        self.starts = 3 * self.n_points + np.concatenate([[0], np.cumsum(self.counts)]).astype(int)
        self.n = int(self.starts[-1])
        self.rows = [np.flatnonzero(problem.image_index == i) for i in range(len(problem.images))]
        self.measurement_whiteners = np.linalg.inv(np.linalg.cholesky(problem.measurement_covariances))
        self.prior_whiteners = [np.linalg.inv(np.linalg.cholesky(img.parameter_covariance)) for img in problem.images]
        self.control = sorted(problem.control)
        self.control_whiteners = [np.linalg.inv(np.linalg.cholesky(problem.control[j][1])) for j in self.control]
        self.n_measurement_rows = 2 * problem.n_observations
        self.n_prior_rows = sum(self.counts)

    def start(self) -> NDArray[np.float64]:
        return np.concatenate([self.problem.initial_points.ravel(), np.zeros(self.n - 3 * self.n_points)])

    def pack(self, points: NDArray[np.float64], parameters: list[NDArray[np.float64]]) -> NDArray[np.float64]:
        return np.concatenate([np.asarray(points).ravel(), *parameters])

    def split(self, x: NDArray[np.float64]) -> tuple[NDArray[np.float64], list[NDArray[np.float64]]]:
        points = x[: 3 * self.n_points].reshape(-1, 3)
        return points, [x[self.starts[i] : self.starts[i + 1]] for i in range(len(self.counts))]

    def __call__(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        pb = self.problem
        points, parameters = self.split(x)
        predicted = np.empty_like(pb.measurements)
        for i, img in enumerate(pb.images):
            rows = self.rows[i]
            ground = pb.frame.to_crs(points[pb.point_index[rows]], img.crs)
            predicted[rows] = img.ground_to_image(ground, parameters[i])
        measured = np.einsum("mij,mj->mi", self.measurement_whiteners, predicted - pb.measurements).ravel()
        priors = [w @ p for w, p in zip(self.prior_whiteners, parameters)]
        control = [w @ (points[j] - pb.control[j][0]) for w, j in zip(self.control_whiteners, self.control)]
        return np.concatenate([measured, *priors, *control])

    def jacobian(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Central differences, dense. Each measurement depends on one point and one image, so
        every point's coordinate d (or every image's parameter c) is perturbed at once."""
        pb = self.problem
        jac = np.zeros((self.n_measurement_rows + self.n_prior_rows + 3 * len(self.control), self.n))
        pairs = np.arange(self.n_measurement_rows).reshape(-1, 2)
        control_rows = self.n_measurement_rows + self.n_prior_rows
        for d in range(3):
            step = np.zeros(self.n)
            step[d : 3 * self.n_points : 3] = POINT_STEP_M
            diff = (self(x + step) - self(x - step)) / (2 * POINT_STEP_M)
            columns = 3 * pb.point_index + d
            for k in range(2):
                jac[pairs[:, k], columns] = diff[pairs[:, k]]
            for c, j in enumerate(self.control):
                rows = slice(control_rows + 3 * c, control_rows + 3 * c + 3)
                jac[rows, 3 * j + d] = diff[rows]
        for c in range(max(self.counts)):
            owners = [i for i, k in enumerate(self.counts) if c < k]
            step = np.zeros(self.n)
            step[[self.starts[i] + c for i in owners]] = PARAMETER_STEP
            diff = (self(x + step) - self(x - step)) / (2 * PARAMETER_STEP)
            for i in owners:
                column = self.starts[i] + c
                for k in range(2):
                    jac[2 * self.rows[i] + k, column] = diff[2 * self.rows[i] + k]
                prior = slice(
                    self.n_measurement_rows + self.starts[i] - 3 * self.n_points,
                    self.n_measurement_rows + self.starts[i + 1] - 3 * self.n_points,
                )
                jac[prior, column] = diff[prior]
        return jac

    def cost(self, x: NDArray[np.float64]) -> float:
        r = self(x)
        return float(r @ r)


@dataclass(frozen=True)
class Oracle:
    residual: WhitenedResidual
    x: NDArray[np.float64]
    cost: float
    covariance: NDArray[np.float64]  # (J'J)^-1 at x


def _with_affine_images(problem: BundleProblem) -> BundleProblem:
    """The problem with six parameters an image (bias and affine terms, whose partials depend on
    the point and whose effect on the ground partials is not constant)."""
    images = [BiasedRPCModel(img.rpc, affine=True) for img in problem.images]
    return BundleProblem(
        images,
        problem.frame,
        problem.image_index,
        problem.point_index,
        problem.measurements,
        problem.measurement_covariances,
        problem.initial_points,
        problem.control,
    )


PROBLEMS = {
    "sparse 8x60 seed 0": lambda: sparse_bundle_testbed(8, 60, n_control=3, seed=0, distinct_geometries=3)[0],
    "sparse 14x160 seed 1": lambda: sparse_bundle_testbed(14, 160, n_control=4, seed=1, distinct_geometries=3)[0],
    "rpc 3x50 seed 2": lambda: rpc_bundle_testbed(3, 50, n_control=3, seed=2, image_seed=0)[0],
    "affine sparse 8x60 seed 3": lambda: _with_affine_images(
        sparse_bundle_testbed(8, 60, n_control=3, seed=3, distinct_geometries=3)[0]
    ),
}


@cache
def _problem(name: str) -> BundleProblem:
    return PROBLEMS[name]()


@cache
def _oracle(name: str) -> Oracle:
    residual = WhitenedResidual(_problem(name))
    fit = scipy.optimize.least_squares(
        residual, residual.start(), jac=residual.jacobian, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15
    )
    assert fit.success, fit.message
    jac = residual.jacobian(fit.x)
    # the oracle's own convergence: a Gauss-Newton step from its optimum is at the rounding floor
    step = np.linalg.lstsq(jac, -residual(fit.x), rcond=None)[0]
    assert np.abs(step).max() <= ORACLE_STEP_FLOOR, f"{name}: the oracle stopped {np.abs(step).max():.2e} short"
    return Oracle(residual, fit.x, residual.cost(fit.x), np.linalg.inv(jac.T @ jac))


def _differences(name: str, solution) -> tuple[float, float]:
    """Max |bundle - oracle| over the points (m) and over the image parameters (px)."""
    oracle = _oracle(name)
    points, parameters = oracle.residual.split(oracle.x)
    point_diff = float(np.abs(solution.points - points).max())
    parameter_diff = max(float(np.abs(a - b).max()) for a, b in zip(solution.parameters, parameters))
    return point_diff, parameter_diff


@cache
def _solution(name: str):
    return solve_bundle(_problem(name))


@pytest.mark.parametrize("name", PROBLEMS)
def test_bundle_reaches_the_oracles_optimum(name):
    solution = _solution(name)
    assert solution.converged, solution.reason
    point_diff, parameter_diff = _differences(name, solution)
    assert point_diff <= POINT_ATOL_M, f"{name}: points differ by {point_diff:.2e} m"
    assert parameter_diff <= PARAMETER_ATOL, f"{name}: parameters differ by {parameter_diff:.2e} px"


@pytest.mark.parametrize("name", PROBLEMS)
def test_bundle_cost_is_not_above_the_oracles(name):
    solution, oracle = _solution(name), _oracle(name)
    cost = oracle.residual.cost(oracle.residual.pack(solution.points, solution.parameters))
    assert cost <= oracle.cost * (1 + COST_RTOL), f"{name}: cost {cost!r} vs the oracle's {oracle.cost!r}"
    # the bundle's own chi-square is the same sum of squares
    assert solution.chi_square == pytest.approx(cost, rel=COST_RTOL)


@pytest.mark.parametrize("name", PROBLEMS)
def test_covariances_are_the_oracles_inverse_normal_blocks(name):
    solution, oracle = _solution(name), _oracle(name)
    residual = oracle.residual
    for j in np.linspace(0, residual.n_points - 1, 6).astype(int):
        expected = oracle.covariance[3 * j : 3 * j + 3, 3 * j : 3 * j + 3]
        error = np.abs(solution.point_covariance(j) - expected).max() / np.abs(expected).max()
        assert error <= COVARIANCE_RTOL, f"{name}: point {j} covariance off by {error:.2e} of its largest entry"
    for i in (0, len(residual.counts) - 1):
        block = slice(residual.starts[i], residual.starts[i + 1])
        expected = oracle.covariance[block, block]
        error = np.abs(solution.parameter_covariance(i) - expected).max() / np.abs(expected).max()
        assert error <= COVARIANCE_RTOL, f"{name}: image {i} covariance off by {error:.2e} of its largest entry"


def test_an_early_stop_is_told_apart():
    """The tolerances can fail: one bundle iteration (~1e-4 m from the optimum) breaks every one
    of them, and on the affine images (nonlinear in the parameters) two iterations (3.3e-7 m)
    still break the agreement."""
    name = "sparse 8x60 seed 0"
    solution = solve_bundle(_problem(name), max_iterations=1)
    point_diff, parameter_diff = _differences(name, solution)
    assert point_diff > 100 * POINT_ATOL_M and parameter_diff > 100 * PARAMETER_ATOL
    oracle = _oracle(name)
    cost = oracle.residual.cost(oracle.residual.pack(solution.points, solution.parameters))
    assert cost > oracle.cost * (1 + COST_RTOL)
    name = "affine sparse 8x60 seed 3"
    point_diff, _ = _differences(name, solve_bundle(_problem(name), max_iterations=2))
    assert point_diff > POINT_ATOL_M

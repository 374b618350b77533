"""The points renumbered along the images, so that the solver's gathers read memory in order.

The evaluation walks the observations image by image (one sensor call each) and gathers each
observation's ground point; the normal equations sum them point by point. When the points are
numbered with no relation to the images (tie points of a strip in the order a matcher found
them), every image's gather jumps across the whole point array: at 2,000,000 points those
arrays (48 MB of coordinates, 144 MB of frame Jacobians) are far outside the caches, and a
random gather of 11M rows took 6-7x a sequential one (0.70 s against 0.12 s for 3 coordinates).
:class:`Renumbering` numbers the points by the first image (in the problem's image numbering)
that sees them and sorts the observations by image and, within an image, by point: each image's
sensor call reads and writes one contiguous slice of the observation arrays with no scatter
between image and observation order, and an image's points are a few contiguous runs of the
point arrays (as are the observations of a run of points). :func:`~gtsam_mig.estimation.bundle.solve_bundle` solves the renumbered copy
and maps every result back through :class:`RenumberedEngine`: the same sums in another order
(the same solution to rounding).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.estimation.bundle.covariance import _CovarianceEngine
from gtsam_mig.estimation.bundle.evaluation import _Evaluation
from gtsam_mig.estimation.bundle.problem import BundleProblem


@dataclass(frozen=True)
class Renumbering:
    """internal point of each caller point (`point` (P,)) and caller observation of each internal
    observation (`observation` (M,)); their inverses map internal arrays back."""

    point: NDArray[np.intp]
    observation: NDArray[np.intp]

    @classmethod
    def of(cls, problem: BundleProblem) -> Renumbering | None:
        """Points by the first image that sees them (ties keep the caller's order), observations
        by image and then point; None when that is the caller's order."""
        first = np.full(problem.n_points, len(problem.images), dtype=np.intp)
        np.minimum.at(first, problem.point_index, problem.image_index)
        order = np.argsort(first, kind="stable")
        point = np.empty(problem.n_points, dtype=np.intp)
        point[order] = np.arange(problem.n_points)
        observation = np.argsort(
            problem.image_index.astype(np.int64) * problem.n_points + point[problem.point_index], kind="stable"
        )
        if np.array_equal(order, np.arange(problem.n_points)) and np.array_equal(
            observation, np.arange(problem.n_observations)
        ):
            return None
        return cls(point, observation)

    @cached_property
    def caller_point(self) -> NDArray[np.intp]:
        """The caller's index of each internal point."""
        inverse = np.empty_like(self.point)
        inverse[self.point] = np.arange(len(self.point))
        return inverse

    @cached_property
    def internal_observation(self) -> NDArray[np.intp]:
        """The internal index of each caller observation."""
        inverse = np.empty_like(self.observation)
        inverse[self.observation] = np.arange(len(self.observation))
        return inverse

    def problem(self, problem: BundleProblem) -> BundleProblem:
        """The renumbered copy (not validated again: the same data, reordered)."""
        renumbered = copy.copy(problem)
        rows = self.observation
        renumbered.point_index = self.point[problem.point_index[rows]]
        renumbered.image_index = problem.image_index[rows]
        renumbered.measurements = problem.measurements[rows]
        renumbered.measurement_covariances = problem.measurement_covariances[rows]
        renumbered.initial_points = self.internal_points(problem.initial_points)
        renumbered.control = {int(self.point[j]): entry for j, entry in problem.control.items()}
        return renumbered

    def internal_points(self, values: NDArray) -> NDArray:
        """A per-point array in the caller's numbering, renumbered."""
        return np.asarray(values)[self.caller_point]

    def caller_points(self, values: NDArray) -> NDArray:
        """A per-point array in the internal numbering, in the caller's."""
        return values[self.point]

    def internal_observations(self, values: NDArray) -> NDArray:
        return np.asarray(values)[self.observation]

    def caller_observations(self, values: NDArray) -> NDArray:
        return values[self.internal_observation]


class RenumberedEngine:
    """A covariance engine of the renumbered problem, answering in the caller's numbering (the
    interface :class:`~gtsam_mig.estimation.bundle.solution.BundleSolution` uses). `reduced` and
    `evaluator` are the internal ones (their per-point and per-observation arrays are renumbered)."""

    def __init__(self, engine: _CovarianceEngine, renumbering: Renumbering):
        self.engine, self.renumbering = engine, renumbering
        self.reduced, self.evaluator = getattr(engine, "reduced", None), engine.evaluator

    @cached_property
    def evaluation(self) -> _Evaluation:
        e, back = self.engine.evaluation, self.renumbering.caller_observations
        return _Evaluation(
            back(e.residual),
            back(e.whitened),
            None if e.wb is None else back(e.wb),
            None if e.wa is None else back(e.wa),
        )

    def points(self) -> NDArray[np.float64]:
        return self.renumbering.caller_points(self.engine.points())

    def point(self, j: int) -> NDArray[np.float64]:
        return self.engine.point(int(self.renumbering.point[j]))

    def point_pair(self, j: int, k: int) -> NDArray[np.float64]:
        return self.engine.point_pair(int(self.renumbering.point[j]), int(self.renumbering.point[k]))

    def parameter(self, i: int) -> NDArray[np.float64]:
        return self.engine.parameter(i)

    def parameter_pair(self, i: int, j: int) -> NDArray[np.float64]:
        return self.engine.parameter_pair(i, j)  # images keep their numbers

    def parameters(self) -> list[NDArray[np.float64]]:
        return self.engine.parameters()

    def joint_blocks(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        back = self.renumbering.caller_observations
        return tuple(back(block) for block in self.engine.joint_blocks())

    def point_gains(self) -> NDArray[np.float64]:
        return self.renumbering.caller_observations(self.engine.point_gains())

    def explained(self) -> NDArray[np.float64]:
        return self.renumbering.caller_observations(self.engine.explained())

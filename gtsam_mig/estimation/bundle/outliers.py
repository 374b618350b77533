"""Blunders in bundle adjustment: Baarda's data snooping and the practitioners' robust passes.

:func:`snoop_bundle` removes the worst failing observation and re-solves while one fails;
:func:`adjust_rejecting_outliers` runs the passes of robust solve, removal by the plain fit's
statistic, and plain re-solve. The covariances are always those of the final plain fit of the
inliers: a robust-weighted normal matrix is not an honest covariance.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.estimation.bundle.problem import BundleProblem
from gtsam_mig.estimation.bundle.solution import BundleSolution
from gtsam_mig.estimation.bundle.solve import solve_bundle
from gtsam_mig.estimation.snooping import (
    DEFAULT_ALPHA,
    SEPARATION_GAP,
    BlockStatistics,
    FitDiagnostics,
    Rejection,
    SnoopingReport,
    check_alpha,
    snoop,
)
from gtsam_mig.factors.losses import RobustLoss, as_loss
from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.plumbing.progress import Progress


def snoop_bundle(
    problem: BundleProblem,
    alpha: float = DEFAULT_ALPHA,
    *,
    max_rejections: int | None = None,
    refuse_ties: bool = False,
    initial_inliers: NDArray[np.bool_] | None = None,
    progress: Progress | None = None,
    **solve_options,
) -> tuple[BundleSolution, SnoopingReport]:
    """Baarda's iterative data snooping of the image observations (:func:`gtsam_mig.estimation.snooping.snoop`).

    Each round solves the observations still in the fit (starting from the previous solution),
    tests every observation (2-dof statistic, in-fit or withheld) at level `alpha` and removes
    the worst failing one. One re-solve per rejection: for many blunders use
    :func:`adjust_rejecting_outliers`. `initial_inliers` (default all) is the first fit's mask;
    `solve_options` go to :func:`solve_bundle`.
    """
    state: dict[str, BundleSolution] = {}

    def fit(mask: NDArray[np.bool_]) -> tuple[BundleSolution, FitDiagnostics]:
        previous = state.get("solution")
        start = None if previous is None else (previous.points, previous.parameters)
        solution = solve_bundle(problem, active=mask, initial=start, **solve_options)
        state["solution"] = solution
        if progress is not None:
            progress(int((~mask).sum()), problem.n_observations, "observations rejected")
        return solution, solution.diagnostics()

    return snoop(fit, problem.n_observations, alpha, max_rejections=max_rejections, refuse_ties=refuse_ties,
                 initial=initial_inliers)


@dataclass(frozen=True)
class PassReport:
    """One pass of :func:`adjust_rejecting_outliers`.

    Attributes
    ----------
    number : int
        1-based pass number.
    robust_iterations, plain_iterations : int
        Levenberg-Marquardt iterations of the robust solve and of the plain re-solve.
    suspects : int
        Inliers failing their test at the robust estimate (Q_v from plain weights there).
    removed : int
        Suspects that also fail their withheld test against the plain fit of the rest: removed.
    inliers : int
        Observations in the plain re-solve.
    reference_variance : float
        chi^2 / dof of the plain re-solve.
    rms_per_image : (N,)
        Per-axis RMS residual (pixels) of each image's inliers after the plain re-solve (NaN for
        an image with none).
    """

    number: int
    robust_iterations: int
    plain_iterations: int
    suspects: int
    removed: int
    inliers: int
    reference_variance: float
    rms_per_image: NDArray[np.float64]

    def to_dict(self) -> dict:
        return {
            "pass": self.number, "robust_iterations": self.robust_iterations, "plain_iterations": self.plain_iterations,
            "suspects": self.suspects, "removed": self.removed, "inliers": self.inliers,
            "reference_variance": self.reference_variance,
            "rms_per_image": [None if np.isnan(v) else float(v) for v in self.rms_per_image],
        }


@dataclass
class RobustBundleResult:
    """The outcome of :func:`adjust_rejecting_outliers`.

    Attributes
    ----------
    solution : BundleSolution
        The final plain-Gaussian fit of the inliers: its covariances are the honest ones.
    inlier : (M,) bool
        Over the problem's observations.
    statistics : BlockStatistics
        Of the final fit: in-fit statistics for inliers, withheld ones for rejected observations.
    rejected : list of Rejection
        Rejected observations in the order removed (pass by pass, worst first within a pass),
        with the statistic that removed them (withheld; the robust fit's for a point left alone).
    passes : list of PassReport
    loss : RobustLoss or None
    alpha : float
    unresolved_points : (U,) int
        Points whose blundered view could not be told from a clean one (separability): all their
        observations are out of the fit, and they have no estimate.
    """

    solution: BundleSolution
    inlier: NDArray[np.bool_]
    statistics: BlockStatistics
    rejected: list[Rejection]
    passes: list[PassReport]
    loss: RobustLoss | None
    alpha: float
    unresolved_points: NDArray[np.intp] = field(default_factory=lambda: np.zeros(0, dtype=np.intp))

    @property
    def rejected_indices(self) -> list[int]:
        return [r.index for r in self.rejected]

    @property
    def rejection_pass(self) -> NDArray[np.intp]:
        """(M,) the 1-based pass that rejected each observation; 0 for the observations kept."""
        out = np.zeros(len(self.inlier), dtype=np.intp)
        ends = np.cumsum([p.removed for p in self.passes])
        for position, r in enumerate(self.rejected):
            out[r.index] = int(np.searchsorted(ends, position, side="right")) + 1
        return out

    def to_dict(self) -> dict:
        """A JSON-ready summary."""
        s, sol = self.statistics, self.solution
        return {
            "loss": None if self.loss is None else {"kind": self.loss.kind, "threshold": self.loss.threshold},
            "alpha": self.alpha,
            "observations": len(self.inlier),
            "inliers": int(self.inlier.sum()),
            "rejected": [{"index": r.index, "statistic": r.statistic, "p_value": r.p_value, "redundancy": r.redundancy}
                         for r in self.rejected],
            "passes": [p.to_dict() for p in self.passes],
            "unresolved_points": self.unresolved_points.tolist(),
            "reference_variance": sol.reference_variance,
            "dof": sol.dof,
            "converged": sol.converged,
            "statistic": s.statistic.tolist(),
            "p_value": s.p_value.tolist(),
            "redundancy": s.redundancy.tolist(),
            "inlier": self.inlier.tolist(),
        }


def _rms_per_image(solution: BundleSolution) -> NDArray[np.float64]:
    p = solution.problem
    squares = np.sum(solution.residuals() ** 2, axis=1) * solution.used
    counts = np.bincount(p.image_index, weights=solution.used.astype(float), minlength=len(p.images))
    sums = np.bincount(p.image_index, weights=squares, minlength=len(p.images))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, np.sqrt(sums / np.maximum(2 * counts, 1)), np.nan)


#: Iteration cap of the robust fits of :func:`adjust_rejecting_outliers`: IRLS is linear, and the
#: first pass on the full Pleiades triplet meets the step test of :func:`solve_bundle` at
#: iteration 93 (README, "Real images").
ROBUST_MAX_ITERATIONS = 200


def adjust_rejecting_outliers(
    problem: BundleProblem,
    *,
    loss: RobustLoss | str | None = "cauchy",
    threshold: float | None = None,
    alpha: float = DEFAULT_ALPHA,
    passes: int = 3,
    progress: Progress | None = None,
    separation: float | None = SEPARATION_GAP,
) -> RobustBundleResult:
    """Multi-pass outlier removal as practitioners run it: robust solve, remove by statistic, re-solve plain.

    Each pass solves the current inliers with the robust `loss` (threshold in sigmas, default the
    loss's own), which a blunder cannot drag far; the inliers whose 2-dof statistic fails at level
    `alpha` there (in-fit Q_v = C_m - J C_x J' from plain weights) are suspects. The rest are
    re-solved with plain Gaussian weights, and a suspect is removed when its withheld statistic
    (Q_v = C_m + J C_x J') against that plain fit also fails -- for one observation the withheld
    and the in-fit statistic of the fit containing it are equal, so the decision is the plain
    least-squares test, with the robust fit only pointing at where to look; the other suspects go
    back in. A suspect whose point would be left with fewer than two views (a tie point seen
    twice, whose two views fail together) is removed with its point. A removed observation stays out; passes stop early when one removes nothing. The
    final plain fit of the inliers gives the solution and the statistics. ``loss=None`` makes the
    first fit of every pass plain too (bulk data snooping).

    Separability (:mod:`~gtsam_mig.estimation.snooping`): a confirmed suspect is removed alone only
    when its statistic beats every other view of its point by `separation` in the plain fit of
    the pass's inliers (all views in);
    otherwise the views cannot be told apart (always so for a point seen twice), the point's
    observations all go and the point is reported unresolved (:attr:`RobustBundleResult.unresolved_points`)
    rather than kept with a clean view thrown out.

    Raises
    ------
    InputError
        For alpha outside (0, 1), passes < 1, or a bad loss or threshold.
    """
    alpha = check_alpha(alpha)
    if int(passes) < 1:
        raise InputError(f"passes must be >= 1, got {passes}")
    robust = as_loss(loss)
    if threshold is not None:
        if robust is None:
            raise InputError("a robust threshold needs a loss")
        robust = RobustLoss(robust.kind, threshold)
    inlier = np.ones(problem.n_observations, dtype=bool)
    unresolved = np.zeros(problem.n_points, dtype=bool)
    rejected: list[Rejection] = []
    reports: list[PassReport] = []
    plain: BundleSolution | None = None
    for number in range(1, int(passes) + 1):
        start = None if plain is None else (plain.points, plain.parameters)
        views = inlier.copy()  # this pass's fit, the views a suspect is told apart from
        fitted = solve_bundle(problem, loss=robust, active=inlier, initial=start, max_iterations=ROBUST_MAX_ITERATIONS,
                              weight_floor=None)  # its down-weighted views are the suspects, tested below
        robust_statistics = fitted.observation_statistics()
        suspects = inlier & robust_statistics.failing(alpha)
        plain = solve_bundle(problem, active=inlier & ~suspects, initial=(fitted.points, fitted.parameters))
        withheld = plain.observation_statistics()
        # a suspect is removed when the plain fit of the rest rejects it too, or when without the
        # suspects its point has fewer than two views (a tie point seen twice: both views fail
        # together, and which one is wrong cannot be told, so the point goes)
        alone = ~plain.determined[problem.point_index]
        confirmed = np.flatnonzero(suspects & (withheld.failing(alpha) | alone))
        cleared = suspects.sum() - len(confirmed)
        inlier = inlier.copy()
        inlier[confirmed] = False
        ambiguous = np.zeros(problem.n_points, dtype=bool)
        if separation is not None and len(confirmed):
            # told apart in the plain fit that holds every view (the robust fit's residuals do not
            # follow the plain Q_v its statistics use: a redescending loss can hand a blunder to
            # the clean view of a point seen twice)
            holding = solve_bundle(problem, active=views, initial=(fitted.points, fitted.parameters))
            ambiguous = _inseparable_points(problem.point_index, holding.observation_statistics(), views, confirmed,
                                            separation)
            unresolved |= ambiguous
            inlier &= ~unresolved[problem.point_index]
            confirmed = confirmed[~ambiguous[problem.point_index[confirmed]]]
        if cleared or ambiguous.any():  # suspects the plain fit does not reject go back in; unresolved points go
            plain = solve_bundle(problem, active=inlier, initial=(plain.points, plain.parameters))
        decided = np.where(alone, robust_statistics.statistic, withheld.statistic)
        for m in confirmed[np.argsort(-decided[confirmed], kind="stable")]:
            by = robust_statistics if alone[m] else withheld
            rejected.append(Rejection(int(m), float(by.statistic[m]), float(by.p_value[m]), float(by.redundancy[m])))
        reports.append(PassReport(number, fitted.iterations, plain.iterations, int(suspects.sum()), len(confirmed),
                                  int(plain.used.sum()), plain.reference_variance, _rms_per_image(plain)))
        if progress is not None:
            progress(number, int(passes), f"pass {number}: {len(rejected)} rejected")
        if len(confirmed) == 0:
            break
    if progress is not None and len(reports) < int(passes):
        progress(int(passes), int(passes), "inliers unchanged")
    assert plain is not None
    return RobustBundleResult(plain, inlier, plain.observation_statistics(), rejected, reports, robust, alpha,
                              np.flatnonzero(unresolved))


def _inseparable_points(
    point_index: NDArray[np.intp], statistics: BlockStatistics, views: NDArray[np.bool_], confirmed: NDArray[np.intp],
    separation: float,
) -> NDArray[np.bool_]:
    """Points with a confirmed observation whose statistic does not beat every other testable
    view of the point (in `views`) by `separation`: which view is wrong cannot be told."""
    n_points = int(point_index.max()) + 1 if len(point_index) else 0
    candidate = views & (statistics.dof > 0)
    rows = np.flatnonzero(candidate)
    # the two largest statistics of each point's views
    order = rows[np.lexsort((-statistics.statistic[rows], point_index[rows]))]
    first = np.full(n_points, -1)
    second = np.full(n_points, -1)
    starts = np.flatnonzero(np.r_[True, np.diff(point_index[order]) != 0]) if len(order) else np.array([], dtype=int)
    first[point_index[order[starts]]] = order[starts]
    has_second = np.r_[starts[1:], len(order)] - starts > 1
    second[point_index[order[starts[has_second]]]] = order[starts[has_second] + 1]
    out = np.zeros(n_points, dtype=bool)
    for m in confirmed:
        j = point_index[m]
        runner = second[j] if first[j] == m else first[j]
        if runner < 0 or statistics.statistic[m] - statistics.statistic[runner] < separation:
            out[j] = True
    return out

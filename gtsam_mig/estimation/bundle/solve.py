"""Levenberg-Marquardt on vectorised linearisations: :func:`solve_bundle`.

Every linearisation evaluates all observations with numpy (:mod:`.evaluation`: each ground point
transformed into each sensor frame once, one vectorised sensor call per image). By default
(``method="schur"``) the 3x3 point blocks are eliminated in vectorised numpy and the reduced
camera system on the image keys is solved by dense Cholesky or by GTSAM's sparse elimination
(:mod:`.schur`); a rejected step re-solves the same linearisation with more damping. Every
point's and every image's covariance then comes from one vectorised pass (:mod:`.covariance`).
``method="factors"`` is the reference route: one two-key ``JacobianFactor`` per observation,
GTSAM's elimination and ``gtsam.Marginals``. With a robust loss the iteration is IRLS with the
weights GTSAM's ``noiseModel.Robust`` applies (:mod:`gtsam_mig.factors.losses`), minimising
sum 2 rho(s_m) + priors; the covariances still use plain Gaussian weights.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.estimation.bundle.covariance import _CovarianceEngine
from gtsam_mig.estimation.bundle.evaluation import _Evaluator, observation_mask, vectorised_passes
from gtsam_mig.estimation.bundle.problem import BundleProblem
from gtsam_mig.estimation.bundle.renumbering import RenumberedEngine, Renumbering
from gtsam_mig.estimation.bundle.solution import BundleSolution
from gtsam_mig.factors.keys import ground_key, parameter_key
from gtsam_mig.factors.losses import RobustLoss, as_loss
from gtsam_mig.plumbing.errors import ConvergenceError, InputError
from gtsam_mig.plumbing.progress import Progress
from gtsam_mig.plumbing.validation import finite_array

Method = Literal["schur", "factors"]

#: How far (m) from its body's ellipsoid a ground point may start: a start farther out is no
#: ground point any sensor here images, and LM only drifts from it. The shell is the body's:
#: the frame's ellipsoid +- this, but never below a tenth of its polar radius.
GROUND_SHELL_M = 1.0e6
#: Trial steps longer than this (m) are checked against the ground shell.
LEAP_M = 1.0e4


#: A view whose robust (IRLS) weight at the solution is below this is no longer in the fit: a point
#: left with fewer than two such views (and no control) is undetermined (Cauchy: |s| > 75 sigma).
#: A robust fit can carry such a point anywhere (a 2-view point 8 km off, every residual huge, the
#: cost flat in it) and stop "converged"; it is reported undetermined, without a covariance.
WEIGHT_FLOOR = 1e-3

#: A robust (IRLS) solve has converged when no point or image moves by more than this many of its
#: sigmas in one iteration (:meth:`.evaluation._Evaluator.step_in_sigmas`); see :func:`solve_bundle`.
STEP_TOLERANCE = 1e-2
#: Marquardt's starting damping lambda (of lambda diag(J'J)). Damping shrinks the step of a mode
#: of curvature mu by lambda d / (mu + lambda d); a strip's long-wavelength modes (biases held by
#: their priors and distant control) have mu / d falling with the strip's length, so 1e-4 made
#: the iterations grow with the block (4 at 1.1M observations, 5 at 3.3M and 11M, the 4-iteration
#: answers still ~2 um from converged). Every step that raises the cost still multiplies it by 10.
INITIAL_DAMPING = 1e-6


def solve_bundle(
    problem: BundleProblem,
    max_iterations: int = 50,
    relative_tolerance: float = 1e-10,
    initial_damping: float = INITIAL_DAMPING,
    *,
    loss: RobustLoss | str | None = None,
    step_tolerance: float = STEP_TOLERANCE,
    active: ArrayLike | None = None,
    initial: tuple[ArrayLike, Sequence[ArrayLike]] | None = None,
    method: Method = "schur",
    progress: Progress | None = None,
    weight_floor: float | None = WEIGHT_FLOOR,
) -> BundleSolution:
    """Levenberg-Marquardt on vectorised linearisations (module docstring).

    Parameters
    ----------
    loss : RobustLoss or its name, optional
        Iteratively reweighted least squares with this loss on each observation's whitened norm
        (in sigmas); the covariances still use plain Gaussian weights.
    active : (M,) bool, optional
        The observations in the fit (default all); the others get residuals and withheld
        statistics. A point left with fewer than two views (and no control) is held fixed.
    initial : (points (P, 3), parameters list of (k_i,)), optional
        Starting estimate (default: the problem's initial points, zero parameters).
    method : {'schur', 'factors'}
        The linear solver: point-block Schur complement (default), or the reference route of one
        GTSAM JacobianFactor per observation with ``gtsam.Marginals``.
    weight_floor : float or None
        With a loss: a point left with fewer than two views whose final IRLS weight reaches this
        (:data:`WEIGHT_FLOOR`) is reported undetermined, with no covariance (None: keep it;
        :func:`~gtsam_mig.estimation.bundle.adjust_rejecting_outliers` does, and tests it).
    step_tolerance : float
        With a loss, the iteration also stops when no point or image moves by more than this
        many of its sigmas (default 0.01).
    progress : Progress, optional
        Called after each iteration.

    Notes
    -----
    Without a loss, Gauss-Newton converges quadratically and the relative cost decrease falls
    below `relative_tolerance` in a few iterations. IRLS converges only linearly, and slowest
    where the robust cost is nearly flat: a tie point seen twice whose two residuals straddle
    the threshold (Cauchy: 3.0 and 3.1 sigma on the Pleiades triplet) sits near a ridge of its
    cost -- which view to trust is barely determined -- and drifts off it, first by thousandths
    of a sigma per iteration, growing, then decaying slowly; the cost moves by about 1e-6 of
    itself, so the 1e-10 test waits 200-300 iterations (218 on the 1024 px crops, 261 on the full
    triplet). With a loss the fit has therefore converged when no point or image moves by more
    than `step_tolerance` of its sigma and no point is on a ridge (its robust Hessian with the
    images held, including rho'', has a negative eigenvalue: the small steps there start an
    escape, not an end). IRLS being linear, the estimate is then within a few hundredths of a
    sigma of where 2000 iterations take it (up to 0.18 sigma on synthetic tests with 20% errors
    of 2-5 sigma); :func:`~gtsam_mig.estimation.bundle.outliers.adjust_rejecting_outliers` uses it only to point at suspects, which
    its plain fit then decides (``tests/test_bundle_robust.py``), and allows it
    :data:`~gtsam_mig.estimation.bundle.outliers.ROBUST_MAX_ITERATIONS` (the full triplet's first pass needs 93, over the default 50).

    Raises
    ------
    ConvergenceError
        When the iteration produces non-finite values.
    InputError
        For a negative or non-finite `step_tolerance`; starting points more than 1000 km off
        the surface of the frame's body (:data:`GROUND_SHELL_M`).
    DegenerateGeometryError
        When a point or an image parameter is not determined.
    """
    if method not in ("schur", "factors"):
        raise InputError(f"method must be 'schur' or 'factors', got {method!r}")
    if not (np.isfinite(step_tolerance) and step_tolerance >= 0):
        raise InputError(f"step_tolerance must be a finite number of sigmas >= 0, got {step_tolerance!r}")
    _check_start(problem, problem.initial_points if initial is None else initial[0])
    with vectorised_passes(problem):
        return _solve_bundle(problem, max_iterations, relative_tolerance, initial_damping, as_loss(loss), active,
                             initial, method, progress, float(step_tolerance), weight_floor)


def _off_shell(problem: BundleProblem, points: NDArray[np.float64]) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """The positions of `points` (ENU of the problem's frame) off the ground shell of the frame's
    body (:data:`GROUND_SHELL_M`), and every point's distance from the body's centre."""
    body = problem.frame.body
    low = max(body.semi_minor_m - GROUND_SHELL_M, 0.1 * body.semi_minor_m)
    radius = np.linalg.norm(problem.frame.to_ecef(points), axis=1)
    return np.flatnonzero((radius < low) | (radius > body.semi_major_m + GROUND_SHELL_M)), radius


def _check_start(problem: BundleProblem, points: ArrayLike) -> None:
    """Refuse starting points off the ground shell of the frame's body (:data:`GROUND_SHELL_M`)."""
    points = finite_array(points, (problem.n_points, 3), "initial points")
    body = problem.frame.body
    off, radius = _off_shell(problem, points)
    if len(off):
        j = int(off[np.argmax(np.abs(radius[off] - body.semi_major_m))])
        raise InputError(
            f"{len(off)} starting point(s) lie off the surface of {body.label} by more than {GROUND_SHELL_M / 1e3:.0f} km "
            f"(point {j} at {np.linalg.norm(points[j]):.3g} m from the frame origin, {radius[j]:.3g} m from the body's "
            "centre): no sensor images a ground point there; start from the triangulated points"
        )


def _solve_bundle(problem, max_iterations, relative_tolerance, initial_damping, robust, active, initial, method,
                  progress, step_tolerance, weight_floor) -> BundleSolution:
    """The Schur route solves the problem with its points renumbered along the images
    (:mod:`.renumbering`: sequential gathers) and answers in the caller's numbering."""
    renumbering = Renumbering.of(problem) if method == "schur" else None
    if renumbering is None:
        return _solve(problem, max_iterations, relative_tolerance, initial_damping, robust, active, initial, method,
                      progress, step_tolerance, weight_floor)
    if active is not None:
        active = renumbering.internal_observations(observation_mask(active, problem.n_observations))
    if initial is not None:
        initial = (renumbering.internal_points(finite_array(initial[0], (problem.n_points, 3), "initial points")), initial[1])
    inner = _solve(renumbering.problem(problem), max_iterations, relative_tolerance, initial_damping, robust, active,
                   initial, method, progress, step_tolerance, weight_floor, renumbering.caller_point)
    return BundleSolution(problem, renumbering.caller_points(inner.points), inner.parameters, inner.iterations,
                          inner.converged, inner.reason, inner.chi_square, renumbering.caller_observations(inner.used),
                          renumbering.caller_points(inner.determined), RenumberedEngine(inner._covariances, renumbering))


def _solve(problem, max_iterations, relative_tolerance, initial_damping, robust, active, initial, method,
           progress, step_tolerance, weight_floor, point_labels=None) -> BundleSolution:
    ev = _Evaluator(problem, point_labels)
    used, determined = ev.fit_set(active)
    if initial is None:
        points, parameters = problem.initial_points.copy(), [np.zeros(img.n_parameters) for img in problem.images]
    else:
        points = finite_array(initial[0], (problem.n_points, 3), "initial points").copy()
        parameters = [finite_array(p_i, (img.n_parameters,), f"initial parameters of image {i}").copy()
                      for i, (img, p_i) in enumerate(zip(problem.images, initial[1]))]
    evaluation = ev.evaluate(points, parameters, partials=True)
    cost = ev.cost(evaluation, used, robust, points, parameters)
    damping, iterations, converged, reason = initial_damping, 0, False, ""
    while iterations < max_iterations:
        iterations += 1
        weights = ev.weights(evaluation, used, robust)
        normal = ev.normal_equations(evaluation, weights, determined, points, parameters)
        diagonal = normal.diagonal()
        while True:  # damping tries on this one linearisation
            if method == "schur":
                dx, dp = normal.eliminate(damping, diagonal).solve()
                new_points = points + dx
                new_parameters = [p_i + dp[i, : len(p_i)] for i, p_i in enumerate(parameters)]
            else:
                delta = ev.factor_graph(evaluation, weights, determined, points, parameters, damping, diagonal).optimize()
                new_points = points + np.array([delta.at(ground_key(j)) for j in range(problem.n_points)])
                new_parameters = [p_i + delta.at(parameter_key(i)) if len(p_i) else p_i for i, p_i in enumerate(parameters)]
            if not np.all(np.isfinite(new_points)):
                raise ConvergenceError(f"bundle adjustment diverged at iteration {iterations}")
            # A trial that throws points off the body (a grossly wrong sensor: no image sees them
            # there) is a failed step like one that raises the cost; only long steps are checked.
            leaps = np.flatnonzero(np.einsum("pi,pi->p", new_points - points, new_points - points) > LEAP_M**2)
            if len(leaps) and len(_off_shell(problem, new_points[leaps])[0]) and damping <= 1e12:
                damping *= 10.0
                continue
            new_evaluation = ev.evaluate(new_points, new_parameters, partials=True)
            new_cost = ev.cost(new_evaluation, used, robust, new_points, new_parameters)
            if new_cost <= cost * (1 + 1e-12) or new_cost - cost <= relative_tolerance * cost or damping > 1e12:
                break
            damping *= 10.0
        if new_cost > cost * (1 + 1e-12):
            if new_cost - cost <= relative_tolerance * cost:
                # The cost's rounding noise is ~1e-11 to 1e-10 of itself (steps of 4e-9 m move it
                # by +-4e-11 on a 60-point block), more than a last step of 1e-5 m changes it: the
                # step, first order in the gradient, is the better judge there. Take it.
                points, parameters, cost, evaluation = new_points, new_parameters, new_cost, new_evaluation
                converged, reason = True, f"cost within {relative_tolerance:.0e} of its floor"
            else:
                reason = "no damped step decreases the cost"
            break
        decrease = (cost - new_cost) / max(cost, np.finfo(float).tiny)
        step = np.inf if robust is None else ev.step_in_sigmas(
            evaluation, used, new_points - points, [q - p_i for q, p_i in zip(new_parameters, parameters)], points, parameters)
        points, parameters, cost, evaluation = new_points, new_parameters, new_cost, new_evaluation
        damping = max(damping / 10.0, 1e-12)
        if progress is not None:
            progress(iterations, max_iterations, f"LM cost {cost:.6g}")
        if decrease < relative_tolerance:
            converged, reason = True, f"relative cost decrease {decrease:.1e} < {relative_tolerance:.0e}"
            break
        if step < step_tolerance:  # small steps also start the slow escape from a ridge: not a minimum
            ridges = ev.ridge_points(evaluation, used, determined, robust, points, parameters)
            if not ridges:
                converged, reason = True, f"largest step {step:.1e} sigma < {step_tolerance:.0e}"
                break
            reason = f"{ridges} points on a ridge of the robust cost"
    else:
        reason = f"maximum of {max_iterations} iterations reached" + (f" ({reason})" if reason else "")
    if progress is not None:
        progress(max_iterations, max_iterations, reason[:24])
    if robust is not None and weight_floor is not None:
        weighed = used & (ev.weights(evaluation, used, robust) >= weight_floor)
        _, holding = ev.fit_set(weighed)
        lost = determined & ~holding
        if lost.any():
            determined = determined & ~lost
            used = used & determined[problem.point_index]
            reason += (f"; {int(lost.sum())} point(s) undetermined: the robust loss down-weighted all but one of their "
                       f"views below {weight_floor:g}")
    chi_square = ev.cost(evaluation, used, None, points, parameters)
    engine = _CovarianceEngine(ev, evaluation, used, determined, points, parameters, method)
    return BundleSolution(problem, points, parameters, iterations, converged, reason, chi_square, used, determined, engine)

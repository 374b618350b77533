"""Robust Multi-Image Geopositioning: a robust loss finds the point, data snooping names the blunders.

A blundered image (a mismatched tie point, wrong metadata) pulls the least-squares MIG point
(Settergren & Merickel 2017, eq 4) by its full weight. :func:`geoposition_robust` runs

1. **a robust solve**: minimise sum_i rho(s_i), s_i = |L_i^-1 (g_i(X) - x_i)| the image's
   whitened residual norm in sigmas (W_i = L_i^-T L_i^-1, eq 5, 7), with one of GTSAM's
   ``noiseModel.mEstimator`` kernels (:mod:`gtsam_mig.factors.losses`). Each step is the IRLS normal
   equations sum_i w_i B_i' W_i B_i Delta = -sum_i w_i B_i' W_i r_i, w_i = rho'(s_i) / s_i, which
   is what GTSAM's ``noiseModel.Robust`` linearises a per-image factor to: the 'per_image' form
   lets GTSAM do it on a graph of robust factors, the 'batched' form does it with numpy (the same
   weights and point, tested equal). In the 'explicit' form the kernel sees only each image's
   C_m-whitened residual, the parameter corrections and their Gaussian priors absorbing the rest:
   another robust estimate, which feeds the same snooping;
2. **data snooping** (Baarda; :func:`gtsam_mig.estimation.snooping.snoop`) with plain least-squares fits:
   images are the 2-dof blocks, an image inside the fit has residual covariance
   Q_v,i = W_i^-1 - B_i C^g B_i' and a withheld one W_i^-1 + B_i C^g B_i' (C^g = (B' W B)^-1 of
   the fit, eq 6), the fit's redundancy is 2n' - 3. The robust point chooses where removal
   starts -- images failing T_i = s_i^2 ~ chi-square(2) at the robust point are withheld first,
   and readmitted if they pass their withheld test against the plain fit of the others -- so that
   several blunders cannot hide each other (masking) in the first plain fit. On clean data this
   adds no rejections: near the least-squares point s_i^2 = v_i' W_i v_i <= v_i' Q_v,i^-1 v_i
   (Q_v,i <= W_i^-1), so an image failing at the robust point fails Baarda's test too. Images
   withheld at the end that pass their withheld test come back and the snooping is rerun;
3. **the final covariance** from a plain Gaussian MIG of the inlier set.

Why not the robust fit's Marginals: they are the inverse of sum_i w_i B_i' W_i B_i, the
information of a problem whose images were re-weighted by weights computed from the same data.
Weights below one on good images make C^g too large; on an outlier that was down-weighted but
not to zero its blunder still biases the point while the covariance says nothing of it. Neither is
an honest covariance of the estimate; the inlier fit's C^g is (it is eq 6 for the images kept,
and the tests check its CE90/LE90 coverage).

Correlated images (``correlation=``, a :class:`~gtsam_mig.geometry.correlation.JointParameterCovariance`):
the plain fits are MIG with the joint Sigma = C_m + A C_p A', so an image inside the fit has the
marginal block Q_v,i = Sigma_ii - B_i C^g B_i' of Sigma - B C^g B' (the 2-dof test takes that
block, Sigma_ii = W_i^-1 as before), and a withheld image, whose error correlates with the fitted
images', Q_v,i = Sigma_ii + B_i C^g B_i' - B_i C^g u_i - u_i' C^g B_i' with u_i = B_F' Sigma_FF^-1
Sigma_F,i (F the fitted images). The robust solve of step 1 keeps each image's own whitening
(its point only chooses where removal starts). What losing independence means for `alpha`: each
T_i is still chi-square(2) when the model holds, so a clean image fails with probability alpha
as before; but the n tests are now correlated beyond what the fit alone makes them, so the
chance that *some* clean image fails is no longer ~n alpha for small alpha -- it stays below n
alpha (Bonferroni needs no independence) and falls towards alpha as the images' residuals
become strongly correlated. A blunder in one image also leaks, through Sigma's off-diagonal
blocks, into the fitted residuals of the images it correlates with.

Identifiability: with n' = 2 images the fit has one degree of freedom (2n' - 3 <= 2), every
image's statistic equals the global chi-square, and no single image can be blamed: the global
reference-variance test is reported and nothing is rejected. The removal never goes below two
images for the same reason.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS
from scipy import stats

from gtsam_mig.estimation.accuracy import ReferenceVariance
from gtsam_mig.estimation.mig import (
    MAX_CONDITION,
    MAX_HALVINGS,
    FactorForm,
    GeopositionResult,
    _initial_point,
    _iterate,
    _IterationState,
    _negligible,
    build_graph,
    geoposition,
)
from gtsam_mig.estimation.snooping import (
    DEFAULT_ALPHA,
    SEPARATION_GAP,
    BlockStatistics,
    FitDiagnostics,
    Rejection,
    SnoopingReport,
    block_statistics,
    check_alpha,
    inseparable_from,
    snoop,
)
from gtsam_mig.factors import ground_key
from gtsam_mig.factors.losses import RobustLoss, as_loss
from gtsam_mig.geodesy.frames import LocalFrame, as_3d_crs
from gtsam_mig.geometry.correlation import JointParameterCovariance
from gtsam_mig.geometry.observations import ImageObservation, ObservationSet, RayLinearization
from gtsam_mig.plumbing.errors import ConvergenceError, InputError, TooFewImagesError

#: Fewest images a fit may keep: two rays still fix the point (one degree of freedom).
MIN_IMAGES = 2
#: Fewest images whose fit can single out a blunder: redundancy 2n - 3 must exceed an image's 2.
MIN_TESTABLE_IMAGES = 3


def fit_diagnostics(
    observations: ObservationSet,
    result: GeopositionResult,
    correlation: JointParameterCovariance | None = None,
    fitted: NDArray[np.bool_] | None = None,
) -> FitDiagnostics:
    """What :func:`~gtsam_mig.estimation.snooping.snoop` needs from a MIG fit, for *every* image of `observations`.

    Residuals v_i = x_i - g_i(X) at the fitted point, C_i = W_i^-1 (eq 7) and the explained
    covariance B_i C^g B_i' (the covariance of the fit's prediction g_i(X), eq 6 carried through
    B_i), also for images the fit left out; chi-square and 2n' - 3 from the fit. With
    `correlation` (the joint of all images) and the mask of `fitted` images, a withheld image's
    explained covariance also carries its correlation with the fitted images (module
    docstring), so that C_i + explained is its residual covariance.
    """
    linearization = observations.linearize(result.frame, np.zeros(3))
    b = linearization.ground_partials
    cg = result.covariance_enu
    explained = b @ cg @ np.transpose(b, (0, 2, 1))
    if correlation is not None and fitted is not None and not fitted.all():
        joint = correlation.linearize(linearization)
        for g, group in enumerate(correlation.groups):
            inside = np.flatnonzero(fitted[group.images])
            outside = np.flatnonzero(~fitted[group.images])
            if not len(inside) or not len(outside):
                continue
            # u_i = B_F' Sigma_FF^-1 Sigma_F,i for the group's withheld images, (3, 2) each
            solved = np.linalg.solve(joint.cross_covariance(g, inside, inside), joint.cross_covariance(g, inside, outside))
            u = (b[group.images[inside]].reshape(-1, 3).T @ solved).reshape(3, len(outside), 2).transpose(1, 0, 2)
            for k, i in enumerate(group.images[outside]):
                shared = b[i] @ cg @ u[k]
                explained[i] -= shared + shared.T
    return FitDiagnostics(
        residuals=-linearization.residual,
        measurement_covariances=linearization.image_covariance,
        explained_covariances=explained,
        chi_square=result.reference_variance.chi_square,
        dof=result.reference_variance.dof,
    )


@dataclass(frozen=True)
class ImageTest:
    """One image's line of the robust MIG report.

    Attributes
    ----------
    image_id : str
    statistic : float
        T_i = v_i' Q_v,i^-1 v_i against the final fit (in-fit for inliers, withheld for rejected).
    p_value : float
        P(chi-square(dof) >= T_i).
    redundancy : float
        r_i = tr(W_i Q_v,i): the image's share of the fit's 2n' - 3 (above 2 when withheld).
    dof : int
        Rank of Q_v,i (2 unless the image is not checked by the others).
    inlier : bool
    robust_weight : float
        The robust solve's final IRLS weight w_i = rho'(s_i) / s_i (1 without a loss).
    """

    image_id: str
    statistic: float
    p_value: float
    redundancy: float
    dof: int
    inlier: bool
    robust_weight: float


@dataclass(frozen=True)
class RobustGeopositionResult:
    """The outcome of :func:`geoposition_robust`.

    Attributes
    ----------
    result : GeopositionResult
        Plain least-squares MIG of the inliers: point, honest covariance C^g, CE90/LE90.
    report : SnoopingReport
        Per-image statistics of the final fit, the rejected images in order, the global
        reference-variance test of all images (``global_before``) and of the inliers (``global_after``).
    robust_point : (3,)
        The robust solve's point in the input frame (no covariance: see the module docstring).
    robust_weights : (n,)
        Its final IRLS weights.
    robust_iterations : int
    loss : RobustLoss or None
        None: plain iterative data snooping from all images.
    image_ids : list of str
        All n images, in input order (the report's indices refer to these).
    initial_point : (3,)
        Start of the robust solve, in the input frame.
    initial_method : str
    """

    result: GeopositionResult
    report: SnoopingReport
    robust_point: NDArray[np.float64]
    robust_weights: NDArray[np.float64]
    robust_iterations: int
    loss: RobustLoss | None
    image_ids: list[str]
    initial_point: NDArray[np.float64]
    initial_method: str

    @property
    def inlier(self) -> NDArray[np.bool_]:
        return self.report.inlier

    @property
    def rejected_image_ids(self) -> list[str]:
        """Ids of the rejected images, in the order they were removed."""
        return [self.image_ids[r.index] for r in self.report.rejected]

    @property
    def images(self) -> list[ImageTest]:
        """The per-image table, in input order."""
        s = self.report.statistics
        return [
            ImageTest(
                image_id=self.image_ids[i],
                statistic=float(s.statistic[i]),
                p_value=float(s.p_value[i]),
                redundancy=float(s.redundancy[i]),
                dof=int(s.dof[i]),
                inlier=bool(self.report.inlier[i]),
                robust_weight=float(self.robust_weights[i]),
            )
            for i in range(len(self.image_ids))
        ]

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready summary (``gtsam-mig locate --robust --json``)."""
        report = self.report
        return {
            **self.result.to_dict(),
            "robust": {
                "loss": None if self.loss is None else {"kind": self.loss.kind, "threshold": self.loss.threshold},
                "alpha": report.alpha,
                "robust_point": self.robust_point.tolist(),
                "robust_iterations": self.robust_iterations,
                "initial_point": self.initial_point.tolist(),
                "initial_method": self.initial_method,
                "global_before": _global_dict(report.global_before),
                "global_after": _global_dict(report.global_after),
                "identifiable": report.identifiable,
                "stopped": report.stopped,
                # False: a blunder the tests could not attribute is still in the fit, or the global
                # test fails; the covariance above is then not that of clean data
                "clean": report.clean,
                "unresolved": [self.image_ids[i] for i in report.unresolved],
                "global_test_passed": report.global_test_passed,
                "rejected": [
                    {"image_id": self.image_ids[r.index], "index": r.index, "statistic": r.statistic,
                     "p_value": r.p_value, "redundancy": r.redundancy}
                    for r in report.rejected
                ],
                "images": [vars(row) for row in self.images],
            },
        }


def _global_dict(test: ReferenceVariance) -> dict[str, float]:
    return {"reference_variance": test.value, "chi_square": test.chi_square, "dof": test.dof, "p_value": test.p_value}


def _irls(
    bundle: ObservationSet, frame: LocalFrame, loss: RobustLoss, max_iterations: int, step_tolerance: float
) -> tuple[NDArray[np.float64], int]:
    """The robust solve with numpy: damped Gauss-Newton on sum_i rho(s_i) with IRLS weights.

    Returns the point (ENU of `frame`) and the iterations used. A step that increases the robust
    cost is halved, as in :func:`gtsam_mig.estimation.mig._iterate`.
    """
    x = np.zeros(3)
    linearization = bundle.linearize(frame, x)
    cost = _robust_cost(linearization, loss)
    for iteration in range(1, max_iterations + 1):
        root = np.sqrt(loss.weights(np.linalg.norm(linearization.whitened_residual, axis=1)))
        wb = (linearization.whitened_partials * root[:, None, None]).reshape(-1, 3)
        wr = (linearization.whitened_residual * root[:, None]).ravel()
        normal = wb.T @ wb
        if np.linalg.eigvalsh(normal)[0] <= normal.trace() / MAX_CONDITION:
            raise ConvergenceError(
                f"the {loss.kind} weights of the images vanish or leave the point undetermined at iteration "
                f"{iteration}: the start is too far from the point for threshold {loss.threshold:g} sigma"
            )
        delta = np.linalg.solve(normal, -wb.T @ wr)
        if _negligible(float(np.linalg.norm(delta)), float(np.sqrt(max(0.0, delta @ normal @ delta))), step_tolerance):
            return x + delta, iteration
        for _ in range(MAX_HALVINGS):
            candidate = bundle.linearize(frame, x + delta)
            candidate_cost = _robust_cost(candidate, loss)
            if candidate_cost <= cost * (1.0 + 1e-9) + 1e-9:
                break
            delta = 0.5 * delta
        else:
            return x, iteration
        x, linearization, cost = x + delta, candidate, candidate_cost
    return x, max_iterations


def _robust_cost(linearization: RayLinearization, loss: RobustLoss) -> float:
    return float(loss.loss(np.linalg.norm(linearization.whitened_residual, axis=1)).sum())


def robust_solve(
    observations: Sequence[ImageObservation] | ObservationSet,
    loss: RobustLoss | str = "cauchy",
    initial: ArrayLike | None = None,
    *,
    crs: CRS | str | int | None = None,
    factor: FactorForm = "batched",
    max_iterations: int = 100,
    step_tolerance: float = 1e-6,
) -> tuple[NDArray[np.float64], NDArray[np.float64], int, NDArray[np.float64], str]:
    """The robust MIG point (step 1 of the module docstring), without a covariance.

    Parameters
    ----------
    loss : RobustLoss or name
        Kernel and threshold in sigmas of each image's whitened residual.
    initial : (3,), optional
        Start in `crs` (default: the Hourglass point, as :func:`~gtsam_mig.estimation.mig.geoposition`).
    factor : {'batched', 'per_image', 'explicit'}
        'batched': numpy IRLS; 'per_image' / 'explicit': GTSAM's ``noiseModel.Robust`` on one
        factor per image (:func:`~gtsam_mig.estimation.mig.build_graph` with `loss`), solved by the MIG
        iteration (the explicit form's kernel acts on the C_m-whitened residual, module docstring).

    Returns
    -------
    point (3,) in `crs`, IRLS weights (n,), iterations, start (3,) in `crs`, how the start was found.
    """
    robust = as_loss(loss)
    if robust is None:
        raise InputError("robust_solve needs a loss")
    bundle = observations if isinstance(observations, ObservationSet) else ObservationSet(observations)
    if len(bundle) < MIN_IMAGES:
        raise TooFewImagesError(f"MIG needs at least {MIN_IMAGES} images, got {len(bundle)}")
    crs = bundle.crs_list[0] if crs is None else as_3d_crs(crs)
    start, seed = _initial_point(bundle, crs, initial)
    frame = LocalFrame.at(start, crs)
    if factor == "batched":
        enu, iterations = _irls(bundle, frame, robust, max_iterations, step_tolerance)
    else:
        key = ground_key(0)
        graph, values = build_graph(bundle, frame, key, factor, loss=robust)
        state = _IterationState(values)
        try:
            _iterate(graph, state, key, max_iterations, step_tolerance)
        except RuntimeError as exc:  # GTSAM's IndeterminantLinearSystemException
            raise ConvergenceError(
                f"the {robust.kind} weights leave the point undetermined: the start is too far from the point "
                f"for threshold {robust.threshold:g} sigma ({exc})"
            ) from exc
        enu, iterations = state.values.atPoint3(key), state.iterations
    if not np.all(np.isfinite(enu)):
        raise ConvergenceError("the robust solve produced a non-finite point")
    weights = robust.weights(np.linalg.norm(bundle.linearize(frame, enu).whitened_residual, axis=1))
    return frame.to_crs(enu, crs), weights, iterations, start, seed


def geoposition_robust(
    observations: Sequence[ImageObservation] | ObservationSet,
    initial: ArrayLike | None = None,
    *,
    loss: RobustLoss | str | None = "cauchy",
    alpha: float = DEFAULT_ALPHA,
    crs: CRS | str | int | None = None,
    factor: FactorForm = "batched",
    max_rejections: int | None = None,
    max_iterations: int = 100,
    step_tolerance: float = 1e-6,
    separation: float | None = SEPARATION_GAP,
    correlation: JointParameterCovariance | None = None,
) -> RobustGeopositionResult:
    """MIG that survives blunders: robust solve, data snooping, plain fit of the inliers (module docstring).

    Parameters
    ----------
    observations : sequence of ImageObservation
        n >= 2 images of the point.
    initial : (3,), optional
        Start of the robust solve in `crs` (default: the Hourglass point).
    loss : RobustLoss, name or None
        The robust kernel (default Cauchy at 2.3849 sigma); None: plain iterative data
        snooping from all images, no robust solve.
    alpha : float
        Per-image test level in (0, 1): a clean image is rejected with probability ~alpha.
    crs, factor, max_iterations, step_tolerance
        As :func:`~gtsam_mig.estimation.mig.geoposition`; `factor` also picks the robust solver
        (:func:`robust_solve`).
    max_rejections : int, optional
        Reject at most this many images.
    separation : float or None
        An image is rejected only when its statistic, in the fit that still holds it, beats every
        other image's by this margin (:mod:`~gtsam_mig.estimation.snooping`, "Separability");
        otherwise it stays in and the pair is reported as unresolved
        (``result.report.unresolved``, ``report.clean`` False). None: no such test.
    correlation : JointParameterCovariance, optional
        Known correlations between the images (module docstring); `factor` 'batched' or 'explicit'.

    Returns
    -------
    RobustGeopositionResult

    Raises
    ------
    InputError
        `alpha` outside (0, 1), an unknown loss or a bad threshold (:class:`~gtsam_mig.factors.losses.RobustLoss`).
    TooFewImagesError
        Fewer than two images.
    ConvergenceError
        The robust solve lost every image (a redescending kernel from a start too far away).
    """
    alpha = check_alpha(alpha)
    robust = as_loss(loss)
    bundle = observations if isinstance(observations, ObservationSet) else ObservationSet(observations)
    n = len(bundle)
    if n < MIN_IMAGES:
        raise TooFewImagesError(f"MIG needs at least {MIN_IMAGES} images, got {n}")
    crs = bundle.crs_list[0] if crs is None else as_3d_crs(crs)
    if correlation is not None:
        correlation.check_observations(bundle)

    def joint_of(mask: NDArray[np.bool_]) -> JointParameterCovariance | None:
        return None if correlation is None else correlation.subset(np.flatnonzero(mask))

    everything = np.ones(n, dtype=bool)
    fits: dict[bytes, tuple[GeopositionResult, FitDiagnostics]] = {}
    if robust is None:
        weights, iterations = np.ones(n), 0
        plain = geoposition(bundle, initial, crs=crs, factor=factor, max_iterations=max_iterations,
                            step_tolerance=step_tolerance, correlation=correlation)
        fits[everything.tobytes()] = plain, fit_diagnostics(bundle, plain, correlation, everything)
        robust_point, start, method = plain.point, plain.initial_point, plain.initial_method
    else:
        robust_point, weights, iterations, start, method = robust_solve(
            bundle, robust, initial, crs=crs, factor=factor, max_iterations=max_iterations, step_tolerance=step_tolerance
        )

    def fit(mask: NDArray[np.bool_]) -> tuple[GeopositionResult, FitDiagnostics]:
        """Plain MIG of the images in `mask`, started at the robust point (each mask fitted once)."""
        if mask.tobytes() not in fits:
            result = geoposition(bundle.subset(np.flatnonzero(mask)), robust_point, crs=crs, factor=factor,
                                 max_iterations=max_iterations, step_tolerance=step_tolerance, correlation=joint_of(mask))
            fits[mask.tobytes()] = result, fit_diagnostics(bundle, result, correlation, mask)
        return fits[mask.tobytes()]

    _, diagnostics = fit(everything)
    before = ReferenceVariance.from_chi_square(diagnostics.chi_square, diagnostics.dof)
    mask, order = everything, {}
    if robust is not None:
        mask, order = _withhold_robust_outliers(bundle, fit, robust_point, crs, alpha, max_rejections)
    seen: set[bytes] = set()
    while True:
        remaining = None if max_rejections is None else max_rejections - int((~mask).sum())
        result, report = snoop(fit, n, alpha, max_rejections=remaining, min_inliers=MIN_IMAGES, initial=mask,
                               separation=separation)
        for rejection in report.rejected:
            order.setdefault(rejection.index, rejection)
        mask = report.inlier.copy()
        seen.add(mask.tobytes())
        # A withheld image that passes its withheld test against the final fit comes back.
        back = ~mask & ~report.statistics.failing(alpha)
        if not back.any() or (mask | back).tobytes() in seen:
            break
        mask |= back
        for i in np.flatnonzero(back):
            order.pop(int(i), None)
    rejected = [order[i] for i in order if not mask[i]]
    if separation is not None and not report.unresolved:
        # the robust fit's withheld images were chosen at the robust point: each must also be
        # separable from every inlier in the plain fit that holds it, or it goes back in
        for r in list(rejected):
            runner = _inseparable(fit, mask, r.index, separation)
            if runner is not None:
                mask = mask.copy()
                mask[r.index] = True
                rejected.remove(r)
                result, diagnostics = fit(mask)
                statistics = block_statistics(diagnostics.residuals, diagnostics.measurement_covariances,
                                              diagnostics.explained_covariances, mask)
                after = ReferenceVariance.from_chi_square(diagnostics.chi_square, diagnostics.dof)
                report = replace(report, statistics=statistics, inlier=mask, global_after=after,
                                 unresolved=(r.index, runner),
                                 stopped=f"images {r.index} and {runner} cannot be told apart (their statistics are within "
                                 f"the separation margin {separation:.3g} in the fit holding both): neither is rejected")
                break
    report = replace(report, rejected=rejected, global_before=before)
    return RobustGeopositionResult(
        result=result,
        report=report,
        robust_point=np.asarray(robust_point, dtype=float),
        robust_weights=np.asarray(weights, dtype=float),
        robust_iterations=iterations,
        loss=robust,
        image_ids=list(bundle.image_ids),
        initial_point=np.asarray(start, dtype=float),
        initial_method=method,
    )


def _inseparable(
    fit: Callable[[NDArray[np.bool_]], tuple[GeopositionResult, FitDiagnostics]],
    mask: NDArray[np.bool_],
    index: int,
    separation: float,
) -> int | None:
    """The inlier whose statistic comes within `separation` of image `index`'s in the plain fit of
    the inliers plus `index` (None when `index` stands out, or when that fit cannot test images)."""
    held = mask.copy()
    held[index] = True
    _, d = fit(held)
    if d.dof <= 2:
        return None
    s = block_statistics(d.residuals, d.measurement_covariances, d.explained_covariances, held)
    return inseparable_from(s, held, index, separation)


def _withhold_robust_outliers(
    bundle: ObservationSet,
    fit: Callable[[NDArray[np.bool_]], tuple[GeopositionResult, FitDiagnostics]],
    robust_point: NDArray[np.float64],
    crs: CRS,
    alpha: float,
    max_rejections: int | None,
) -> tuple[NDArray[np.bool_], dict[int, Rejection]]:
    """Images failing s_i^2 ~ chi-square(2) at the robust point, less those that pass their
    withheld test against the plain fit of the others (readmitted until none does).

    Nothing is withheld when fewer than :data:`MIN_TESTABLE_IMAGES` would remain.
    """
    n = len(bundle)
    linearization = bundle.linearize(LocalFrame.at(robust_point, crs), np.zeros(3))
    squared = np.sum(linearization.whitened_residual**2, axis=1)
    suspects = np.flatnonzero(stats.chi2.sf(squared, 2) < alpha)
    suspects = suspects[np.argsort(-squared[suspects], kind="stable")]
    if max_rejections is not None:
        suspects = suspects[:max_rejections]
    mask = np.ones(n, dtype=bool)
    if n - len(suspects) < MIN_TESTABLE_IMAGES:
        return mask, {}
    mask[suspects] = False
    while True:
        _, diagnostics = fit(mask)
        statistics: BlockStatistics = block_statistics(
            diagnostics.residuals, diagnostics.measurement_covariances, diagnostics.explained_covariances, mask
        )
        back = ~mask & ~statistics.failing(alpha)
        if not back.any():
            break
        mask |= back
    out = np.flatnonzero(~mask)
    out = out[np.argsort(-statistics.statistic[out], kind="stable")]
    return mask, {
        int(i): Rejection(int(i), float(statistics.statistic[i]), float(statistics.p_value[i]),
                          float(statistics.redundancy[i]))
        for i in out
    }

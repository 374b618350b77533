"""The MSS control-point location error filter (Levine 1981, sec I), solved with GTSAM.

Control point k, at frame point X^k imaged at time t^k, measures the displacement
Delta X^k = X^k - Z^k = mu^k delta + xi^k (eq 3, with xi's sign absorbed; it is zero-mean
Gaussian either way), R = diag(sigma1^2, sigma2^2). The maximum-likelihood estimate solves
M delta = Y (eq 9-14) and has covariance sigma1^2 M^-1 (eq 12) = (sum mu' R^-1 mu)^-1; with the
rate model delta(t) = alpha + beta t (eq 18-25) the unknowns are (alpha, beta). Here each control
point is one linear factor (:mod:`gtsam_mig.factors.landsat`) of a ``gtsam.GaussianFactorGraph``;
the estimate is its elimination and the covariance its ``gtsam.Marginals``.

Corrections to the printed equations (the seed is OCR):

* The conditional density after eq (3) prints exp[-1/2 (Delta X + mu delta)' R^-1 (...)]; with eq
  (3) it is (Delta X - mu delta), as eq (5) has it.
* The likelihood after eq (18) prints (Delta X - mu(alpha + beta t)) R^-1 (...)'; the quadratic form
  is (...)' R^-1 (...).
* Eq (24) writes cov(delta(t)) = C + 2t C' + t^2 C''. The cross term is t (C' + C'^T): C' =
  cov(alpha, beta) is not symmetric in general, so 2t C' is right only for its symmetric part
  (the formula used here; the tests check it against a direct covariance of alpha + beta t).
* Eq (17) adds the two covariances, Q = sigma1^2 mu M^-1 mu' + R. That holds for a point *not* used
  in the fit (its xi is independent of the estimate). For a control point inside the fit the
  residual is correlated with the estimate and cov = R - mu C mu'. Both are implemented:
  :meth:`FilterSolution.residual_covariance_in_fit` and :meth:`FilterSolution.prediction_covariance`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.errors import DegenerateGeometryError, InputError, TooFewImagesError
from gtsam_mig.factors.landsat import control_point_factor, control_point_rate_factor, deviation_prior
from gtsam_mig.landsat.mss import DEVIATIONS, TABLE2_DEVIATIONS, TABLE2_RATES, MSSGeometry
from gtsam_mig.validation import finite_array, positive_sigmas

ALPHA = gtsam.symbol("a", 0)
BETA = gtsam.symbol("b", 0)
#: The paper's choice for few control points (sec II): pitch, roll, yaw, radial.
FOUR_ESTIMATES = ("P", "R", "Y", "RAD")
#: chi-square(2) quantile at 99%: the outlier threshold lambda^2 of sec I.
OUTLIER_THRESHOLD_99 = 9.21
#: Condition number (of the correlation form of M) beyond which the estimate set is refused.
MAX_CONDITION = 1e13
#: A maximum-likelihood estimate whose standard deviation exceeds this multiple of Table 2's
#: initial uncertainty is not determined by the control points at all (e.g. yaw from points on
#: one along-track line); Table 1's nearly singular six-deviation set stays below 20.
MAX_SD_RATIO = 100.0


@dataclass(frozen=True, eq=False)
class ControlPoint:
    """A control point: where it is in the frame and the displacement measured there.

    Attributes
    ----------
    location : (2,)
        Local SOM (X1 cross-track, X2 along-track) metres of the point in the frame.
    displacement : (2,)
        Delta X = X - Z (eq 3), metres.
    name : str
    """

    location: NDArray[np.float64]
    displacement: NDArray[np.float64]
    name: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "location", finite_array(self.location, (2,), "control point location"))
        object.__setattr__(self, "displacement", finite_array(self.displacement, (2,), "control point displacement"))


def sigmas_for(names: Sequence[str], sigmas: Mapping[str, float]) -> NDArray[np.float64]:
    """The sigmas of `names` from a name -> sigma mapping (e.g. Table 2)."""
    missing = [n for n in names if n not in sigmas]
    if missing:
        raise InputError(f"no prior sigma for {missing}")
    return positive_sigmas([sigmas[n] for n in names], len(names), f"prior sigmas of {', '.join(names)}")


@dataclass(frozen=True)
class FilterSolution:
    """Estimate, covariance and residuals of one filter run.

    Attributes
    ----------
    names : tuple of str
        The estimated deviations.
    alpha : (l,)
        The (average) deviations; delta of eq (11) without rates.
    beta : (l,) or None
        Their rates (eq 19), with the rate model.
    covariance : (l, l) or (2l, 2l)
        From ``gtsam.Marginals``: eq (10)/(12), or eq (23) over (alpha, beta).
    mu : (N, 2, l)
        Partials at the control points.
    times : (N,)
        Imaging times of the control points (s from the scene centre).
    displacements : (N, 2)
    sigmas : (2,)
        sigma1, sigma2.
    condition : float
        Condition number of the normal matrix in correlation form (large: nearly singular M).
    """

    names: tuple[str, ...]
    alpha: NDArray[np.float64]
    beta: NDArray[np.float64] | None
    covariance: NDArray[np.float64]
    mu: NDArray[np.float64]
    times: NDArray[np.float64]
    displacements: NDArray[np.float64]
    sigmas: NDArray[np.float64]
    condition: float
    geometry: MSSGeometry = field(repr=False)

    @property
    def rates(self) -> bool:
        return self.beta is not None

    @property
    def standard_deviations(self) -> NDArray[np.float64]:
        """Square roots of the covariance diagonal (the paper's "mean-squared errors in estimates")."""
        return np.sqrt(np.diag(self.covariance))

    def deviation(self, t: float = 0.0) -> NDArray[np.float64]:
        """delta(t) = alpha + beta t (eq 18)."""
        return self.alpha if self.beta is None else self.alpha + self.beta * t

    def deviation_covariance(self, t: float = 0.0) -> NDArray[np.float64]:
        """cov(delta(t)) = C + t (C' + C'^T) + t^2 C'' (eq 24, corrected; see the module docstring)."""
        l = len(self.names)
        if self.beta is None:
            return self.covariance
        c, c1, c2 = self.covariance[:l, :l], self.covariance[:l, l:], self.covariance[l:, l:]
        return c + t * (c1 + c1.T) + t * t * c2

    def _jacobians(self, mu: NDArray[np.float64], times: NDArray[np.float64]) -> NDArray[np.float64]:
        """d(mu delta(t))/d(unknowns): mu, or [mu, t mu] with rates; (m, 2, l or 2l)."""
        return mu if self.beta is None else np.concatenate([mu, times[:, None, None] * mu], axis=2)

    def correction(self, points: ArrayLike) -> NDArray[np.float64]:
        """mu delta(t) at frame points (m, 2): what geodetic correction removes there (eq 15)."""
        mu, times = self.geometry_partials(points)
        return np.einsum("mij,j->mi", self._jacobians(mu, times), self._unknowns)

    def residual_covariance(self, points: ArrayLike) -> NDArray[np.float64]:
        """Eq (16): covariance (m, 2, 2) of the residual error mu (delta_hat - delta) at frame points."""
        mu, times = self.geometry_partials(points)
        j = self._jacobians(mu, times)
        return j @ self.covariance @ np.transpose(j, (0, 2, 1))

    def prediction_covariance(self, points: ArrayLike) -> NDArray[np.float64]:
        """Eq (17): covariance of Delta X - mu delta_hat for a point *not* in the fit, + R."""
        return self.residual_covariance(points) + np.diag(self.sigmas**2)

    @property
    def _unknowns(self) -> NDArray[np.float64]:
        return self.alpha if self.beta is None else np.concatenate([self.alpha, self.beta])

    @property
    def residuals(self) -> NDArray[np.float64]:
        """e_k = Delta X^k - mu^k delta(t^k) at the control points (N, 2)."""
        j = self._jacobians(self.mu, self.times)
        return self.displacements - np.einsum("nij,j->ni", j, self._unknowns)

    def residual_covariance_in_fit(self) -> NDArray[np.float64]:
        """cov(e_k) = R - J_k C J_k' (N, 2, 2) for the control points *inside* the fit."""
        j = self._jacobians(self.mu, self.times)
        return np.diag(self.sigmas**2) - j @ self.covariance @ np.transpose(j, (0, 2, 1))

    def outlier_statistics(self) -> NDArray[np.float64]:
        """Phi(e_k) = e_k' Q_k^-1 e_k with the in-fit covariance, ~ chi-square(2) per point (sec I)."""
        q = self.residual_covariance_in_fit()
        e = self.residuals
        return np.einsum("ni,ni->n", e, np.linalg.solve(q, e[:, :, None])[:, :, 0])

    def geometry_partials(self, points: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        p = finite_array(np.atleast_2d(points), (None, 2), "frame points")
        return self.geometry.partials(p, self.names), self.geometry.time_and_angle(p)[0]


class ControlPointFilter:
    """The MSS control-point filter for one scene.

    Parameters
    ----------
    geometry : MSSGeometry
    sigma1, sigma2 : float
        Cross-track and along-track measurement sigmas (m).
    estimate : sequence of str
        Which deviations to estimate (subset of P, R, Y, AT, CT, RAD).
    rates : bool
        Estimate average deviations and rates (eq 18-25).
    prior : mapping name -> sigma, or None
        None: pure maximum likelihood (eq 9-14). A mapping (e.g. :data:`TABLE2_DEVIATIONS`): the
        prior-weighted MAP estimate with these initial uncertainties.
    rate_prior : mapping name -> sigma (per s), or None
        Prior on the rates (e.g. :data:`TABLE2_RATES`), with the rate model.
    """

    def __init__(
        self,
        geometry: MSSGeometry | None = None,
        sigma1: float = 10.0,
        sigma2: float = 12.0,
        estimate: Sequence[str] = FOUR_ESTIMATES,
        rates: bool = False,
        prior: Mapping[str, float] | None = None,
        rate_prior: Mapping[str, float] | None = None,
    ):
        self.geometry = geometry or MSSGeometry()
        self.sigmas = positive_sigmas([sigma1, sigma2], 2, "measurement sigmas (sigma1, sigma2)")
        self.names = tuple(estimate)
        unknown = set(self.names) - set(DEVIATIONS)
        if unknown or not self.names or len(set(self.names)) != len(self.names):
            raise InputError(f"estimate must be distinct names from {DEVIATIONS}, got {self.names}")
        self.rates = rates
        self.prior = None if prior is None else sigmas_for(self.names, prior)
        self.rate_prior = None if rate_prior is None else sigmas_for(self.names, rate_prior)
        if rate_prior is not None and not rates:
            raise InputError("a rate prior needs rates=True")

    @property
    def n_unknowns(self) -> int:
        return len(self.names) * (2 if self.rates else 1)

    def design(self, locations: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """mu (N, 2, l) and imaging times (N,) at control-point locations (N, 2)."""
        p = finite_array(np.atleast_2d(locations), (None, 2), "control point locations")
        return self.geometry.partials(p, self.names), self.geometry.time_and_angle(p)[0]

    def graph(self, points: Sequence[ControlPoint], mu: NDArray[np.float64], times: NDArray[np.float64]) -> gtsam.GaussianFactorGraph:
        """The linear factor graph: one factor per control point, plus the priors if any."""
        graph = gtsam.GaussianFactorGraph()
        for cp, m, t in zip(points, mu, times):
            if self.rates:
                graph.add(control_point_rate_factor(m, t, cp.displacement, self.sigmas, ALPHA, BETA))
            else:
                graph.add(control_point_factor(m, cp.displacement, self.sigmas, ALPHA))
        if self.prior is not None:
            graph.add(deviation_prior(self.prior, ALPHA))
        if self.rate_prior is not None:
            graph.add(deviation_prior(self.rate_prior, BETA))
        return graph

    def _check(self, points: Sequence[ControlPoint], mu: NDArray[np.float64], times: NDArray[np.float64]) -> float:
        n = len(points)
        if n == 0:
            raise TooFewImagesError("the filter needs at least one control point")
        if self.prior is None and 2 * n < self.n_unknowns:
            raise TooFewImagesError(
                f"{n} control points give {2 * n} equations; maximum likelihood of {self.n_unknowns} unknowns "
                f"({', '.join(self.names)}{' and rates' if self.rates else ''}) needs at least {int(np.ceil(self.n_unknowns / 2))}"
            )
        j = mu if not self.rates else np.concatenate([mu, times[:, None, None] * mu], axis=2)
        w = j / self.sigmas[None, :, None]
        normal = np.einsum("nki,nkj->ij", w, w)
        if self.prior is not None:
            normal[: len(self.names), : len(self.names)] += np.diag(self.prior**-2)
        if self.rate_prior is not None:
            normal[len(self.names) :, len(self.names) :] += np.diag(self.rate_prior**-2)
        scale = np.sqrt(np.diag(normal))
        eigenvalues = np.linalg.eigvalsh(normal / np.outer(scale, scale)) if np.all(scale > 0) else np.zeros(1)
        condition = float(eigenvalues[-1] / eigenvalues[0]) if eigenvalues[0] > 0 else np.inf
        undetermined: list[str] = []
        proper_prior = self.prior is not None and (self.rate_prior is not None or not self.rates)
        if condition <= MAX_CONDITION and not proper_prior:
            sds = np.sqrt(np.diag(np.linalg.inv(normal)))
            reference = np.array([TABLE2_DEVIATIONS[n] for n in self.names] + ([TABLE2_RATES[n] for n in self.names] if self.rates else []))
            names = list(self.names) + ([f"{n} rate" for n in self.names] if self.rates else [])
            undetermined = [n for n, sd, ref in zip(names, sds, reference) if sd > MAX_SD_RATIO * ref]
        if condition > MAX_CONDITION or undetermined:
            locations = np.array([cp.location for cp in points])
            spread = np.ptp(locations, axis=0)
            if np.all(spread < 1.0):
                why = "the control points coincide"
            elif spread[0] < 1.0:
                why = "the control points lie on one along-track line, which cannot separate Y and RAD from P and R"
            else:
                why = "the control points cannot separate the estimate set"
            detail = f"condition {condition:.3g}" if not undetermined else (
                f"{', '.join(undetermined)} would have standard deviations over {MAX_SD_RATIO:g} times the "
                "initial uncertainty of Table 2")
            raise DegenerateGeometryError(f"M is (nearly) singular ({detail}): {why}")
        return condition

    def fit(self, points: Sequence[ControlPoint]) -> FilterSolution:
        """Estimate the deviations (and rates) from the control points.

        Raises
        ------
        TooFewImagesError
            No control points, or fewer equations than unknowns (maximum likelihood).
        DegenerateGeometryError
            M singular: coincident or collinear control points, an inseparable estimate set.
        OutsideImageError
            A control point outside the frame.
        """
        points = list(points)
        if not points:
            raise TooFewImagesError("the filter needs at least one control point")
        mu, times = self.design(np.array([cp.location for cp in points]))
        return self.solve(points, mu, times)

    def solve(self, points: Sequence[ControlPoint], mu: NDArray[np.float64], times: NDArray[np.float64]) -> FilterSolution:
        """:meth:`fit` with the partials and times of the control points already known."""
        points = list(points)
        condition = self._check(points, mu, times)
        graph = self.graph(points, mu, times)
        try:
            solution = graph.optimize()
            marginals = gtsam.Marginals(graph, solution)
            keys = [ALPHA, BETA] if self.rates else [ALPHA]
            joint = marginals.jointMarginalCovariance(keys)
            covariance = np.block([[joint.at(a, b) for b in keys] for a in keys])
        except RuntimeError as exc:
            raise DegenerateGeometryError(f"GTSAM could not eliminate the filter graph: {exc}") from exc
        return FilterSolution(
            names=self.names,
            alpha=solution.at(ALPHA),
            beta=solution.at(BETA) if self.rates else None,
            covariance=0.5 * (covariance + covariance.T),
            mu=mu,
            times=times,
            displacements=np.array([cp.displacement for cp in points]),
            sigmas=self.sigmas,
            condition=condition,
            geometry=self.geometry,
        )

    def fit_rejecting_outliers(
        self, points: Sequence[ControlPoint], threshold: float = OUTLIER_THRESHOLD_99, leave_one_out: bool = False
    ) -> tuple[FilterSolution, list[ControlPoint]]:
        """Fit, then drop the worst control point while its statistic exceeds `threshold`; refit.

        Parameters
        ----------
        leave_one_out : bool
            False: the in-fit statistic e' (R - mu C mu')^-1 e. True: eq (17) as printed, each
            control point tested against the fit of the others with Q = mu C mu' + R.

        Returns
        -------
        (solution, rejected control points)
        """
        kept, rejected = list(points), []
        while True:
            solution = self.fit(kept)
            if leave_one_out:
                statistics = np.array([self._left_out_statistic(kept, k) for k in range(len(kept))])
            else:
                statistics = solution.outlier_statistics()
            worst = int(np.argmax(statistics))
            if statistics[worst] <= threshold or not self._can_drop(len(kept)):
                return solution, rejected
            rejected.append(kept.pop(worst))

    def _can_drop(self, n: int) -> bool:
        return n - 1 >= 1 and (self.prior is not None or 2 * (n - 1) >= self.n_unknowns)

    def _left_out_statistic(self, points: list[ControlPoint], k: int) -> float:
        if not self._can_drop(len(points)):
            return 0.0
        others = self.fit(points[:k] + points[k + 1 :])
        cp = points[k]
        e = cp.displacement - others.correction(cp.location)[0]
        q = others.prediction_covariance(cp.location)[0]
        return float(e @ np.linalg.solve(q, e))


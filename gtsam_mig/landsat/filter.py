"""The MSS control-point location error filter (Levine 1981, sec I), solved with GTSAM.

Control point k, a reference (map) point X0^k of ellipsoidal height h^k imaged at time t^k,
measures the displacement Delta X^k = X^k - X0^k of the systematically corrected image (eq 3).
With the relief displacement r^k that the h = 0 correction leaves at height h^k
(:meth:`~gtsam_mig.landsat.mss.MSSGeometry.relief_displacement`) and the partials mu^k at that
height, Delta X^k - r^k = mu^k delta + xi^k, xi ~ N(0, R), R = diag(sigma1^2, sigma2^2) (per
point if the point says so). The maximum-likelihood estimate solves M delta = Y (eq 9-14) and has
covariance sigma1^2 M^-1 (eq 12) = (sum mu' R^-1 mu)^-1; with the rate model delta(t) = alpha +
beta t (eq 18-25) the unknowns are (alpha, beta). Here each control point is one linear factor
(:mod:`gtsam_mig.factors.landsat`) of a ``gtsam.GaussianFactorGraph``; the estimate is its
elimination and the covariance its ``gtsam.Marginals``.

Heights come from the control point (:attr:`ControlPoint.height`), else from a callable
``height_at(lon, lat)`` given to the filter (a DEM: :meth:`gtsam_mig.geometry.dem.DEM.valid_height_at`,
which refuses points off the grid or in its holes), else 0 (the paper's ellipsoid).

**Unknown sigmas.** The fit's chi-square sum e' R^-1 e (+ prior terms) is chi-square(2N - p)
when sigma1, sigma2 are right (p unknowns; a prior adds its rows): :meth:`FilterSolution.global_test`,
two-sided (sigmas stated too large leave residuals too small, and fail too).
The a-posteriori variance factor sigma0^2 = chi-square / (2N - p) rescales the covariance
(:meth:`FilterSolution.scaled`, or ``scale_covariance=True``). Which to trust: with few
degrees of freedom sigma0^2 is itself very uncertain (2N - p = 4: its 90% interval is
[0.18, 2.37]), so keep the a-priori covariance unless the global test rejects it; scale when
the test rejects *after* outliers are removed and 2N - p is ~10 or more, i.e. when the matching
sigmas are wrong rather than one point. With a prior, scaling treats the prior as wrong by the
same factor.

**Outliers** (sec I): the residual of a point *inside* the fit has covariance R - mu C mu', of a
point *withheld* from it R + mu C mu' (eq 17 as printed; see below). Both tests, the removal loop,
and the refusal at redundancy 2N - p <= 2 (every in-fit statistic then equals the global
chi-square, so no single point can be blamed) are :mod:`gtsam_mig.estimation.snooping`'s, shared with MIG
and the bundle adjustment. For this linear model a point's in-fit statistic equals exactly its
statistic withheld from the fit of the others (checked in the tests), so no separate
leave-one-out test is needed.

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
  residual is correlated with the estimate and cov = R - mu C mu'.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats

from gtsam_mig.estimation.accuracy import ReferenceVariance
from gtsam_mig.estimation.snooping import (
    BlockStatistics,
    FitDiagnostics,
    SnoopingReport,
    block_statistics,
    check_alpha,
    snoop,
)
from gtsam_mig.factors.landsat import control_point_factor, control_point_rate_factor, deviation_prior
from gtsam_mig.landsat.maximal import CORNER_DEVIATIONS, SELECTION_RULES, Selection, corner_partials, select_estimates
from gtsam_mig.landsat.mss import DEVIATIONS, TABLE2_DEVIATIONS, TABLE2_RATES, MSSGeometry
from gtsam_mig.plumbing.errors import DegenerateGeometryError, InputError, MigError, NonFiniteError, TooFewImagesError
from gtsam_mig.plumbing.validation import finite_array, finite_number, positive_sigmas

ALPHA = gtsam.symbol("a", 0)
BETA = gtsam.symbol("b", 0)
#: The paper's choice for few control points (sec II): pitch, roll, yaw, radial.
FOUR_ESTIMATES = ("P", "R", "Y", "RAD")
#: chi-square(2) quantile at 99%: the outlier threshold lambda^2 of sec I (alpha = 0.01).
OUTLIER_THRESHOLD_99 = 9.21
#: Condition number (of the correlation form of M) beyond which the estimate set is refused.
MAX_CONDITION = 1e13
#: A maximum-likelihood estimate whose standard deviation exceeds this multiple of Table 2's
#: initial uncertainty is not determined by the control points at all (e.g. yaw from points on
#: one along-track line); Table 1's nearly singular six-deviation set stays below 20.
MAX_SD_RATIO = 100.0
#: Largest control-point displacement accepted (m): more than any scene's diagonal, so a larger
#: one is a wrong record, not a measurement.
MAX_DISPLACEMENT = 1e6

HeightAt = Callable[[NDArray[np.float64], NDArray[np.float64]], ArrayLike]


@dataclass(frozen=True, eq=False)
class ControlPoint:
    """A control point: its reference position in the frame and the displacement measured there.

    Attributes
    ----------
    location : (2,)
        Local SOM (X1 cross-track, X2 along-track) metres of the reference (map) point X0.
    displacement : (2,)
        Delta X = X - X0 (eq 3), metres: image position minus reference position.
    name : str
    height : float or None
        Ellipsoidal height of the reference point (m); None: the filter's ``height_at`` or 0.
    sigmas : (2,) or None
        This point's (sigma1, sigma2) in metres; None: the filter's.
    """

    location: NDArray[np.float64]
    displacement: NDArray[np.float64]
    name: str = ""
    height: float | None = None
    sigmas: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str):
            raise InputError(f"a control point's name must be a string, got {self.name!r}")
        object.__setattr__(self, "location", finite_array(self.location, (2,), f"location of control point {self.name!r}"))
        displacement = finite_array(self.displacement, (2,), f"displacement of control point {self.name!r}")
        if np.any(np.abs(displacement) > MAX_DISPLACEMENT):
            raise InputError(f"control point {self.name!r}: displacement {displacement.tolist()} m exceeds "
                             f"{MAX_DISPLACEMENT:g} m, more than the scene")
        object.__setattr__(self, "displacement", displacement)
        if self.height is not None:
            object.__setattr__(self, "height", float(finite_array(self.height, (), "control point height")))
        if self.sigmas is not None:
            object.__setattr__(self, "sigmas", positive_sigmas(self.sigmas, 2, f"sigmas of control point {self.name!r}"))


def sigmas_for(names: Sequence[str], sigmas: Mapping[str, float]) -> NDArray[np.float64]:
    """The sigmas of `names` from a name -> sigma mapping (e.g. Table 2)."""
    if not isinstance(sigmas, Mapping):
        raise InputError(f"sigmas must be a mapping deviation name -> sigma (e.g. TABLE2_DEVIATIONS), got {type(sigmas).__name__}")
    unknown = [k for k in sigmas if k not in DEVIATIONS]
    if unknown:
        raise InputError(f"unknown deviation name(s) {unknown} in the sigmas; known: {DEVIATIONS}")
    missing = [n for n in names if n not in sigmas]
    if missing:
        raise InputError(f"no prior sigma for {missing}")
    return positive_sigmas([sigmas[n] for n in names], len(names), f"prior sigmas of {', '.join(names)}")


@dataclass(frozen=True)
class ControlPointDesign:
    """Everything the filter needs from the geometry at a set of control points, for all six
    deviations (so estimate sets and subsets are slices).

    Attributes
    ----------
    locations : (N, 2)
    heights : (N,)
    mu : (N, 2, 6)
        Partials at the points' heights, all of :data:`DEVIATIONS`.
    times : (N,)
    relief : (N, 2)
        Relief displacement at the points' heights.
    observed : (N, 2)
        Delta X - relief: what mu delta explains.
    sigmas : (N, 2)
    """

    locations: NDArray[np.float64]
    heights: NDArray[np.float64]
    mu: NDArray[np.float64]
    times: NDArray[np.float64]
    relief: NDArray[np.float64]
    observed: NDArray[np.float64]
    sigmas: NDArray[np.float64]

    def columns(self, names: Sequence[str]) -> NDArray[np.float64]:
        return self.mu[:, :, [DEVIATIONS.index(n) for n in names]]

    def subset(self, mask: NDArray[np.bool_]) -> ControlPointDesign:
        return ControlPointDesign(*(getattr(self, f)[mask] for f in self.__dataclass_fields__))


@dataclass(frozen=True)
class GlobalTest:
    """The global chi-square(2N - p) test of one fit and its variance factor, two-sided: stated
    sigmas too small (residuals too large) and too large (residuals too small) both fail.

    Attributes
    ----------
    reference_variance : ReferenceVariance
        sigma0^2 = chi-square / dof, with its (upper-tail) p-value.
    alpha : float
    passed : bool
        sigma0^2 inside :attr:`interval`: both tails' p-values >= alpha / 2.
    interval : (float, float)
        The (1 - alpha) two-sided interval of sigma0^2 under the model: how far from 1 it may
        wander by chance with this many degrees of freedom.
    p_value_high, p_value_low : float
        P(chi-square >= the fit's): residuals this large or larger (sigmas too small); and
        P(chi-square <= the fit's): this small or smaller (sigmas too large).
    """

    reference_variance: ReferenceVariance
    alpha: float
    passed: bool
    interval: tuple[float, float]
    p_value_high: float
    p_value_low: float

    @property
    def verdict(self) -> str:
        """Which way it failed, in words."""
        if self.passed:
            return "passed"
        return "REJECTED: residuals too large (sigmas too small)" if self.p_value_high < self.p_value_low else \
            "REJECTED: residuals too small (sigmas too large)"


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
        From ``gtsam.Marginals``: eq (10)/(12), or eq (23) over (alpha, beta); times sigma0^2
        when :attr:`variance_factor_applied`.
    design : ControlPointDesign
        Locations, heights, partials, times, relief, sigmas of the control points in the fit.
    condition : float
        Condition number of the normal matrix in correlation form (large: nearly singular M).
    chi_square : float
        Sum of e' R^-1 e over the control points plus the prior terms.
    dof : int
        2N + prior rows - unknowns.
    point_names : tuple of str
    selection : Selection or None
        How the automatic selection chose :attr:`names` (``estimate="auto"``).
    prior, rate_prior : (l,) or None
        Prior sigmas used.
    variance_factor_applied : bool
    """

    names: tuple[str, ...]
    alpha: NDArray[np.float64]
    beta: NDArray[np.float64] | None
    covariance: NDArray[np.float64]
    design: ControlPointDesign = field(repr=False)
    condition: float
    chi_square: float
    dof: int
    geometry: MSSGeometry = field(repr=False)
    point_names: tuple[str, ...] = ()
    selection: Selection | None = None
    prior: NDArray[np.float64] | None = field(default=None, repr=False)
    rate_prior: NDArray[np.float64] | None = field(default=None, repr=False)
    variance_factor_applied: bool = False

    @property
    def rates(self) -> bool:
        return self.beta is not None

    @property
    def mu(self) -> NDArray[np.float64]:
        """Partials (N, 2, l) of the estimated deviations at the control points."""
        return self.design.columns(self.names)

    @property
    def times(self) -> NDArray[np.float64]:
        return self.design.times

    @property
    def standard_deviations(self) -> NDArray[np.float64]:
        """Square roots of the covariance diagonal (the paper's "mean-squared errors in estimates")."""
        return np.sqrt(np.diag(self.covariance))

    def deviation(self, t: float = 0.0) -> NDArray[np.float64]:
        """delta(t) = alpha + beta t (eq 18)."""
        t = finite_number(t, "time t (s)")
        return self.alpha if self.beta is None else self.alpha + self.beta * t

    def deviation_covariance(self, t: float = 0.0) -> NDArray[np.float64]:
        """cov(delta(t)) = C + t (C' + C'^T) + t^2 C'' (eq 24, corrected; see the module docstring)."""
        t = finite_number(t, "time t (s)")
        l = len(self.names)
        if self.beta is None:
            return self.covariance
        c, c1, c2 = self.covariance[:l, :l], self.covariance[:l, l:], self.covariance[l:, l:]
        return c + t * (c1 + c1.T) + t * t * c2

    def _jacobians(self, mu: NDArray[np.float64], times: NDArray[np.float64]) -> NDArray[np.float64]:
        """d(mu delta(t))/d(unknowns): mu, or [mu, t mu] with rates; (m, 2, l or 2l)."""
        return mu if self.beta is None else np.concatenate([mu, times[:, None, None] * mu], axis=2)

    @property
    def _unknowns(self) -> NDArray[np.float64]:
        return self.alpha if self.beta is None else np.concatenate([self.alpha, self.beta])

    def geometry_partials(
        self, points: ArrayLike, heights: ArrayLike | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """mu (m, 2, l) of the estimated deviations and imaging times at frame points of `heights`."""
        p = finite_array(np.atleast_2d(points), (None, 2), "frame points")
        return self.geometry.partials(p, self.names, heights), self.geometry.time_and_angle(p, heights)[0]

    def correction(self, points: ArrayLike, heights: ArrayLike | None = None) -> NDArray[np.float64]:
        """mu delta(t) at frame points (m, 2): what geodetic correction removes there (eq 15)."""
        mu, times = self.geometry_partials(points, heights)
        return np.einsum("mij,j->mi", self._jacobians(mu, times), self._unknowns)

    def residual_covariance(self, points: ArrayLike, heights: ArrayLike | None = None) -> NDArray[np.float64]:
        """Eq (16): covariance (m, 2, 2) of the residual error mu (delta_hat - delta) at frame points."""
        mu, times = self.geometry_partials(points, heights)
        j = self._jacobians(mu, times)
        return j @ self.covariance @ np.transpose(j, (0, 2, 1))

    def prediction_covariance(
        self, points: ArrayLike, heights: ArrayLike | None = None, sigmas: ArrayLike | None = None
    ) -> NDArray[np.float64]:
        """Eq (17): covariance of Delta X - mu delta_hat for a point *not* in the fit, + R.

        `sigmas` (2,): the new point's measurement sigmas; default the fit's first point's.
        """
        r = self.design.sigmas[0] if sigmas is None else positive_sigmas(sigmas, 2, "sigmas")
        if self.variance_factor_applied and sigmas is None:
            r = r * np.sqrt(self.variance_factor)
        return self.residual_covariance(points, heights) + np.diag(r**2)

    @property
    def residuals(self) -> NDArray[np.float64]:
        """e_k = Delta X^k - r^k - mu^k delta(t^k) at the control points (N, 2)."""
        return residuals_of(self, self.design)

    @property
    def variance_factor(self) -> float:
        """sigma0^2 = chi-square / (2N - p), the a-posteriori variance factor."""
        return self.reference_variance.value

    @property
    def reference_variance(self) -> ReferenceVariance:
        """The a-posteriori variance factor with its chi-square(2N - p) p-value.

        Raises
        ------
        TooFewImagesError
            With no redundancy (2N - p = 0).
        """
        if self.dof < 1:
            raise TooFewImagesError(
                f"{len(self.design.locations)} control points leave no redundancy for {len(self._unknowns)} unknowns "
                "(2N - p = 0): no variance factor, no global test")
        return ReferenceVariance.from_chi_square(self.chi_square, self.dof)

    def global_test(self, alpha: float = 0.05) -> GlobalTest:
        """The global test at level `alpha` (module docstring: when to trust which covariance)."""
        alpha = check_alpha(alpha)
        rv = self.reference_variance
        low, high = stats.chi2.ppf([alpha / 2, 1 - alpha / 2], rv.dof) / rv.dof
        p_low = float(stats.chi2.cdf(rv.chi_square, rv.dof))
        passed = rv.p_value >= alpha / 2 and p_low >= alpha / 2
        return GlobalTest(rv, alpha, passed, (float(low), float(high)), rv.p_value, p_low)

    def scaled(self) -> FilterSolution:
        """The same solution with its covariance times sigma0^2 (and eq 17's R with it)."""
        if self.variance_factor_applied:
            return self
        return replace(self, covariance=self.covariance * self.variance_factor, variance_factor_applied=True)

    def measurement_covariances(self) -> NDArray[np.float64]:
        """R_k (N, 2, 2) of the control points (times sigma0^2 when scaled)."""
        r = self.design.sigmas**2 * (self.variance_factor if self.variance_factor_applied else 1.0)
        return np.einsum("ni,ij->nij", r, np.eye(2))

    def explained_covariances(self, design: ControlPointDesign | None = None) -> NDArray[np.float64]:
        """J_k C J_k' (N, 2, 2) at the control points of `design` (default: the fit's)."""
        d = self.design if design is None else design
        j = self._jacobians(d.columns(self.names), d.times)
        return j @ self.covariance @ np.transpose(j, (0, 2, 1))

    def statistics(self) -> BlockStatistics:
        """Sec I's outlier statistics e' (R - J C J')^+ e of the control points in the fit (chi-square(2))."""
        return block_statistics(self.residuals, self.measurement_covariances(), self.explained_covariances())

    def to_dict(self) -> dict:
        """A JSON-ready summary: estimate, covariance, global test, selection and residuals."""
        out: dict = {
            "names": list(self.names),
            "alpha": self.alpha.tolist(),
            "beta": None if self.beta is None else self.beta.tolist(),
            "standard_deviations": self.standard_deviations.tolist(),
            "covariance": self.covariance.tolist(),
            "condition": self.condition,
            "chi_square": self.chi_square,
            "dof": self.dof,
            "variance_factor_applied": self.variance_factor_applied,
            "selection": None if self.selection is None else self.selection.to_dict(),
            "points": [
                {"id": name, "location": loc.tolist(), "height": float(h), "observed": obs.tolist(),
                 "relief": rel.tolist(), "residual": res.tolist()}
                for name, loc, h, obs, rel, res in zip(
                    self.point_names, self.design.locations, self.design.heights, self.design.observed,
                    self.design.relief, self.residuals)
            ],
        }
        if self.dof >= 1:
            test = self.global_test()
            out["global_test"] = {"variance_factor": test.reference_variance.value, "p_value": test.reference_variance.p_value,
                                  "p_value_low": test.p_value_low, "alpha": test.alpha, "passed": test.passed,
                                  "verdict": test.verdict, "interval": list(test.interval)}
        return out


def _control_points(points: object) -> list[ControlPoint]:
    """`points` as a list of :class:`ControlPoint`, or an InputError naming the first item that is not one."""
    if isinstance(points, (str, bytes, np.ndarray)) or not isinstance(points, (Sequence, Iterable)):
        raise InputError(f"the control points must be a sequence of ControlPoint, got {type(points).__name__}")
    points = list(points)
    seen: dict[object, int] = {}
    for k, cp in enumerate(points):
        if not isinstance(cp, ControlPoint):
            raise InputError(f"control point {k} is a {type(cp).__name__}, not a ControlPoint(location, displacement, ...)")
        # a repeated record would be weighted twice without a word
        for key in ((tuple(cp.location), tuple(cp.displacement), cp.height), ("name", cp.name) if cp.name else None):
            if key is not None and seen.setdefault(key, k) != k:
                raise InputError(f"control points {seen[key]} and {k} ({cp.name or 'unnamed'}) repeat one record"
                                 + (" (the same name)" if key[0] == "name" else " (the same location and displacement)"))
    return points


def _names(points: Sequence[ControlPoint]) -> tuple[str, ...]:
    return tuple(cp.name or f"CP{k}" for k, cp in enumerate(points))


def residuals_of(solution: FilterSolution, design: ControlPointDesign) -> NDArray[np.float64]:
    """Delta X - r - J x_hat (N, 2) of `solution` at the control points of `design` (in the fit or not)."""
    j = solution._jacobians(design.columns(solution.names), design.times)
    return design.observed - np.einsum("nij,j->ni", j, solution._unknowns)


@dataclass(frozen=True)
class OutlierResult:
    """The outcome of :meth:`ControlPointFilter.fit_rejecting_outliers`.

    Attributes
    ----------
    solution : FilterSolution
        The fit of the inliers.
    rejected : list of ControlPoint
        In the order removed.
    report : SnoopingReport
        Statistics of every point (in-fit for inliers, withheld for the rejected), the global
        test before and after, why the removal stopped, and whether it could identify a point.
    threshold : float
        The chi-square(2) threshold equivalent to the report's alpha.
    design : ControlPointDesign
        All the control points, rejected ones included.
    point_names : tuple of str
    """

    solution: FilterSolution
    rejected: list[ControlPoint]
    report: SnoopingReport
    threshold: float
    design: ControlPointDesign = field(repr=False)
    point_names: tuple[str, ...] = ()

    @property
    def residuals(self) -> NDArray[np.float64]:
        """Delta X - r - J x_hat (N, 2) of the final fit at *every* control point."""
        return residuals_of(self.solution, self.design)


class ControlPointFilter:
    """The MSS control-point filter for one scene.

    Parameters
    ----------
    geometry : MSSGeometry
    sigma1, sigma2 : float
        Cross-track and along-track measurement sigmas (m) of points that do not give their own.
    estimate : sequence of str, or "auto"
        Which deviations to estimate (subset of P, R, Y, AT, CT, RAD), or ``"auto"``: the
        automatic selection of sec V among P, R, Y, RAD for each set of control points
        (:func:`~gtsam_mig.landsat.maximal.select_estimates`; the reasons are in
        :attr:`FilterSolution.selection`).
    rates : bool
        Estimate average deviations and rates (eq 18-25).
    prior : mapping name -> sigma, or None
        None: pure maximum likelihood (eq 9-14). A mapping (e.g. :data:`TABLE2_DEVIATIONS`): the
        prior-weighted MAP estimate with these initial uncertainties.
    rate_prior : mapping name -> sigma (per s), or None
        Prior on the rates (e.g. :data:`TABLE2_RATES`), with the rate model.
    selection_rule : {"exact", "eq36"}
        The 90% maximal error the automatic selection compares: the exact quantile of
        :class:`~gtsam_mig.landsat.maximal.MaximalError` or the paper's eq (36) rule.
    initial_uncertainties : mapping name -> sigma
        The error of a deviation the automatic selection leaves unestimated (Table 2).
    height_at : callable (lon, lat) -> heights, optional
        Ellipsoidal heights (m) of control points that carry none, e.g. from a DEM (degrees in,
        vectorised over arrays): ``DEM.open(path, sigma=1.0).valid_height_at``.
    scale_covariance : bool
        Multiply the covariance by the a-posteriori variance factor (module docstring); a fit
        without redundancy (2N - p = 0) has none and stays unscaled.
    """

    def __init__(
        self,
        geometry: MSSGeometry | None = None,
        sigma1: float = 10.0,
        sigma2: float = 12.0,
        estimate: Sequence[str] | str = FOUR_ESTIMATES,
        rates: bool = False,
        prior: Mapping[str, float] | None = None,
        rate_prior: Mapping[str, float] | None = None,
        *,
        selection_rule: str = "exact",
        initial_uncertainties: Mapping[str, float] = TABLE2_DEVIATIONS,
        height_at: HeightAt | None = None,
        scale_covariance: bool = False,
    ):
        if geometry is not None and not isinstance(geometry, MSSGeometry):
            raise InputError(f"geometry must be an MSSGeometry, got {type(geometry).__name__}")
        self.geometry = geometry or MSSGeometry()
        if any(isinstance(s, (bool, np.bool_)) for s in (sigma1, sigma2)):
            raise InputError(f"sigma1, sigma2 must be numbers (m), got {sigma1!r}, {sigma2!r}")
        self.sigmas = positive_sigmas([sigma1, sigma2], 2, "measurement sigmas (sigma1, sigma2)")
        for flag, name in ((rates, "rates"), (scale_covariance, "scale_covariance")):
            if not isinstance(flag, (bool, np.bool_)):
                raise InputError(f"{name} must be True or False, got {flag!r}")
        self.auto = isinstance(estimate, str) and estimate == "auto"
        names_ok = not isinstance(estimate, str) and isinstance(estimate, Iterable)
        self.names = FOUR_ESTIMATES if self.auto else tuple(estimate) if names_ok else ()
        if not self.auto and (not self.names or not all(isinstance(n, str) and n in DEVIATIONS for n in self.names)
                              or len(set(self.names)) != len(self.names)):
            raise InputError(f"estimate must be 'auto' or distinct names from {DEVIATIONS}, got {estimate!r}")
        if self.auto and rates:
            raise InputError("the automatic selection (sec V) chooses average deviations; give the set to estimate with rates=True")
        if selection_rule not in SELECTION_RULES:
            raise InputError(f"selection_rule must be one of {SELECTION_RULES}, got {selection_rule!r}")
        if height_at is not None and not callable(height_at):
            raise InputError("height_at must be a callable (lon, lat) -> heights")
        self.rates = rates
        self.prior = prior
        self.rate_prior = rate_prior
        if prior is not None:
            sigmas_for(self.names, prior)
        if rate_prior is not None:
            if not rates:
                raise InputError("a rate prior needs rates=True")
            sigmas_for(self.names, rate_prior)
        self.selection_rule = selection_rule
        self.initial = sigmas_for(CORNER_DEVIATIONS, initial_uncertainties)
        self.height_at = height_at
        self.scale_covariance = scale_covariance

    def n_unknowns(self, names: Sequence[str] | None = None) -> int:
        return len(self.names if names is None else names) * (2 if self.rates else 1)

    def heights(self, points: Sequence[ControlPoint]) -> NDArray[np.float64]:
        """Each point's height: its own, else ``height_at`` at its location, else 0.

        Raises
        ------
        InputError
            ``height_at`` failed (its own MigError, e.g. a point off the DEM, passes through) or
            gave other than one finite height per point (NonFiniteError names the points).
        """
        points = _control_points(points)
        given = np.array([np.nan if cp.height is None else cp.height for cp in points])
        missing = np.isnan(given)
        if missing.any() and self.height_at is not None:
            lonlat = self.geometry.scene.from_local(np.array([cp.location for cp in points])[missing])
            try:
                found = self.height_at(lonlat[:, 0], lonlat[:, 1])
            except MigError as exc:  # name the first control point it fails on (by asking point by point)
                for name, (lon, lat) in zip(np.array(_names(points), dtype=object)[missing], lonlat):
                    try:
                        self.height_at(np.array([lon]), np.array([lat]))
                    except MigError as single:
                        raise type(single)(f"control point {name!r}: {single}") from exc
                raise
            except Exception as exc:  # a user's callable: say where it failed
                raise InputError(f"height_at(lon, lat) failed: {type(exc).__name__}: {exc}") from exc
            try:
                found = np.asarray(found, dtype=float)
            except (TypeError, ValueError) as exc:
                raise InputError(f"height_at must return numbers, got {type(found).__name__}") from exc
            if found.ndim > 1 or found.size not in (1, missing.sum()):
                raise InputError(f"height_at must return one height per point ({missing.sum()}), got shape {found.shape}")
            found = np.broadcast_to(found, (missing.sum(),))
            bad = ~np.isfinite(found)
            if bad.any():
                names = np.array(_names(points), dtype=object)[missing][bad]
                raise NonFiniteError(f"height_at gave no finite height for control point(s) {', '.join(names)}")
            given[missing] = found
        return np.where(np.isnan(given), 0.0, given)

    def prepare(self, points: Sequence[ControlPoint]) -> ControlPointDesign:
        """The geometry at the control points (their heights), for all six deviations."""
        points = _control_points(points)
        if not points:
            raise TooFewImagesError("the filter needs at least one control point")
        locations = np.array([cp.location for cp in points])
        heights = self.heights(points)
        mu = self.geometry.partials(locations, DEVIATIONS, heights)
        times = self.geometry.time_and_angle(locations, heights)[0]
        relief = self.geometry.relief_displacement(locations, heights)
        sigmas = np.array([self.sigmas if cp.sigmas is None else cp.sigmas for cp in points])
        observed = np.array([cp.displacement for cp in points]) - relief
        return ControlPointDesign(locations, heights, mu, times, relief, observed, sigmas)

    def design(self, locations: ArrayLike, heights: ArrayLike | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """mu (N, 2, l) of :attr:`names` and imaging times (N,) at control-point locations (N, 2)."""
        p = finite_array(np.atleast_2d(locations), (None, 2), "control point locations")
        return self.geometry.partials(p, self.names, heights), self.geometry.time_and_angle(p, heights)[0]

    def select(self, design: ControlPointDesign) -> Selection:
        """Sec V's automatic selection for these control points."""
        prior = None if self.prior is None else sigmas_for(CORNER_DEVIATIONS, self.prior)
        return select_estimates(design.columns(CORNER_DEVIATIONS), design.sigmas, self.initial,
                                corner_partials(self.geometry), rule=self.selection_rule, prior_sigmas=prior)

    def graph(self, design: ControlPointDesign, names: Sequence[str]) -> gtsam.GaussianFactorGraph:
        """The linear factor graph: one factor per control point, plus the priors if any."""
        graph = gtsam.GaussianFactorGraph()
        models: dict[tuple[float, float], gtsam.noiseModel.Diagonal] = {}  # one per distinct (sigma1, sigma2)
        for m, t, y, s in zip(design.columns(names), design.times, design.observed, design.sigmas):
            model = models.setdefault((s[0], s[1]), gtsam.noiseModel.Diagonal.Sigmas(s))
            if self.rates:
                graph.add(control_point_rate_factor(m, t, y, None, ALPHA, BETA, noise_model=model))
            else:
                graph.add(control_point_factor(m, y, None, ALPHA, noise_model=model))
        if self.prior is not None:
            graph.add(deviation_prior(sigmas_for(names, self.prior), ALPHA))
        if self.rate_prior is not None:
            graph.add(deviation_prior(sigmas_for(names, self.rate_prior), BETA))
        return graph

    def _check(self, design: ControlPointDesign, names: Sequence[str]) -> float:
        n, l = len(design.times), len(names)
        p = self.n_unknowns(names)
        if n == 0:
            raise TooFewImagesError("the filter needs at least one control point")
        if self.prior is None and 2 * n < p:
            raise TooFewImagesError(
                f"{n} control points give {2 * n} equations; maximum likelihood of {p} unknowns "
                f"({', '.join(names)}{' and rates' if self.rates else ''}) needs at least {int(np.ceil(p / 2))}"
            )
        mu = design.columns(names)
        j = mu if not self.rates else np.concatenate([mu, design.times[:, None, None] * mu], axis=2)
        w = j / design.sigmas[:, :, None]
        normal = np.einsum("nki,nkj->ij", w, w)
        if self.prior is not None:
            normal[:l, :l] += np.diag(sigmas_for(names, self.prior) ** -2)
        if self.rate_prior is not None:
            normal[l:, l:] += np.diag(sigmas_for(names, self.rate_prior) ** -2)
        if not np.all(np.isfinite(normal)):
            raise NonFiniteError(
                f"the normal matrix M overflows: partials up to {np.max(np.abs(j)):.3g} over sigmas down to "
                f"{np.min(design.sigmas):.3g} m are out of range")
        scale = np.sqrt(np.diag(normal))
        eigenvalues = np.linalg.eigvalsh(normal / np.outer(scale, scale)) if np.all(scale > 0) else np.zeros(1)
        condition = float(eigenvalues[-1] / eigenvalues[0]) if eigenvalues[0] > 0 else np.inf
        undetermined: list[str] = []
        proper_prior = self.prior is not None and (self.rate_prior is not None or not self.rates)
        if condition <= MAX_CONDITION and not proper_prior:
            sds = np.sqrt(np.diag(np.linalg.inv(normal)))
            reference = np.array([TABLE2_DEVIATIONS[d] for d in names] + ([TABLE2_RATES[d] for d in names] if self.rates else []))
            labels = list(names) + ([f"{d} rate" for d in names] if self.rates else [])
            undetermined = [d for d, sd, ref in zip(labels, sds, reference) if sd > MAX_SD_RATIO * ref]
        if condition > MAX_CONDITION or undetermined:
            spread = np.ptp(design.locations, axis=0)
            if len(design.times) == 1:
                why = "one control point cannot determine them"
            elif np.all(spread < 1.0):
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
        points = _control_points(points)
        return self.solve_design(self.prepare(points), _names(points))

    def solve(self, points: Sequence[ControlPoint], mu: NDArray[np.float64], times: NDArray[np.float64]) -> FilterSolution:
        """:meth:`fit` on the h = 0 ellipsoid with the partials (of :attr:`names`) and times known.

        Raises
        ------
        ShapeError, NonFiniteError
            `mu` not (N, 2, len(names)) or `times` not (N,), or not finite.
        InputError
            With ``estimate="auto"`` (the set is not known in advance).
        """
        if self.auto:
            raise InputError("solve() takes the partials of a fixed estimate set; with estimate='auto' use fit()")
        points = _control_points(points)
        n = len(points)
        mu = finite_array(mu, (n, 2, len(self.names)), f"partials mu (N, 2, {len(self.names)}) of {', '.join(self.names)}")
        times = finite_array(times, (n,), "imaging times")
        mu6 = np.zeros((n, 2, len(DEVIATIONS)))
        mu6[:, :, [DEVIATIONS.index(d) for d in self.names]] = mu
        design = ControlPointDesign(
            locations=np.array([cp.location for cp in points]).reshape(n, 2),
            heights=np.zeros(n),
            mu=mu6,
            times=np.asarray(times, dtype=float),
            relief=np.zeros((n, 2)),
            observed=np.array([cp.displacement for cp in points]).reshape(n, 2),
            sigmas=np.array([self.sigmas if cp.sigmas is None else cp.sigmas for cp in points]).reshape(n, 2),
        )
        return self.solve_design(design, _names(points), names=self.names)

    def solve_design(
        self, design: ControlPointDesign, point_names: Sequence[str] = (), names: Sequence[str] | None = None,
        selection: Selection | None = None,
    ) -> FilterSolution:
        """The GTSAM solve for prepared control points; `names` default: :attr:`names` or the
        automatic selection; scaled by sigma0^2 if the filter was asked to."""
        result = self._solve(design, point_names, names, selection)
        return result.scaled() if self.scale_covariance and result.dof >= 1 else result

    def _solve(
        self, design: ControlPointDesign, point_names: Sequence[str], names: Sequence[str] | None, selection: Selection | None
    ) -> FilterSolution:
        if names is None:
            if self.auto:
                selection = self.select(design) if selection is None else selection
                names = selection.names
            else:
                names = self.names
        names = tuple(names)
        condition = self._check(design, names)
        graph = self.graph(design, names)
        try:
            solution = graph.optimize()
            marginals = gtsam.Marginals(graph, solution)
            keys = [ALPHA, BETA] if self.rates else [ALPHA]
            joint = marginals.jointMarginalCovariance(keys)
            covariance = np.block([[joint.at(a, b) for b in keys] for a in keys])
        except RuntimeError as exc:
            raise DegenerateGeometryError(f"GTSAM could not eliminate the filter graph: {exc}") from exc
        prior_rows = (len(names) if self.prior is not None else 0) + (len(names) if self.rate_prior is not None else 0)
        return FilterSolution(
            names=names,
            alpha=solution.at(ALPHA),
            beta=solution.at(BETA) if self.rates else None,
            covariance=0.5 * (covariance + covariance.T),
            design=design,
            condition=condition,
            chi_square=2.0 * graph.error(solution),
            dof=2 * len(design.times) + prior_rows - self.n_unknowns(names),
            geometry=self.geometry,
            point_names=tuple(point_names) or tuple(f"CP{k}" for k in range(len(design.times))),
            selection=selection,
            prior=None if self.prior is None else sigmas_for(names, self.prior),
            rate_prior=None if self.rate_prior is None else sigmas_for(names, self.rate_prior),
        )

    def fit_rejecting_outliers(
        self,
        points: Sequence[ControlPoint],
        threshold: float | None = None,
        *,
        alpha: float | None = None,
        max_rejections: int | None = None,
        refuse_ties: bool = False,
    ) -> OutlierResult:
        """Fit, then remove the worst control point while its statistic fails the test; refit.

        The test and the loop are :func:`gtsam_mig.estimation.snooping.snoop`: the in-fit statistic
        e' (R - J C J')^+ e ~ chi-square(2). At redundancy 2N - p <= 2 no point can be singled
        out and nothing is removed (the global test in the report still flags a blunder); ties
        are broken by the lowest index and recorded. With ``estimate="auto"`` the set is selected
        once, for all the points; refit the inliers to reselect.

        Parameters
        ----------
        threshold : float, optional
            The chi-square(2) threshold lambda^2 of sec I (9.21: 99%); equivalent to
            alpha = P(chi-square(2) > threshold). Default 9.21.
        alpha : float, optional
            The per-point significance level instead of `threshold`.
        max_rejections : int, optional
        refuse_ties : bool
            Stop instead of removing one of several equally failing points.

        Raises
        ------
        InputError
            Both or a bad threshold / alpha (NaN, negative, outside (0, 1)); a bad max_rejections;
            items that are not ControlPoints.
        TooFewImagesError
            No redundancy at all (2N - p = 0): neither test is possible.
        """
        if threshold is not None and alpha is not None:
            raise InputError("give the outlier threshold or alpha, not both")
        if alpha is None:
            threshold = OUTLIER_THRESHOLD_99 if threshold is None else threshold
            if (isinstance(threshold, (bool, np.bool_)) or not isinstance(threshold, (int, float, np.floating, np.integer))
                    or not np.isfinite(threshold) or threshold <= 0):
                raise InputError(f"the outlier threshold must be a positive chi-square(2) value, got {threshold!r}")
            alpha = float(stats.chi2.sf(threshold, 2))
        alpha = check_alpha(alpha)
        threshold = float(stats.chi2.isf(alpha, 2))
        if max_rejections is not None and (isinstance(max_rejections, (bool, np.bool_))
                                           or not isinstance(max_rejections, (int, np.integer)) or max_rejections < 0):
            raise InputError(f"max_rejections must be a non-negative integer or None, got {max_rejections!r}")
        points = _control_points(points)
        design = self.prepare(points)
        point_names = _names(points)
        first = self._solve(design, point_names, None, None)
        if first.dof < 1:
            raise TooFewImagesError(
                f"{len(points)} control points for {self.n_unknowns(first.names)} unknowns leave no redundancy "
                "(2N - p = 0): neither the global test nor an outlier test is possible")
        names, selection = first.names, first.selection
        covariances = np.einsum("ni,ij->nij", design.sigmas**2, np.eye(2))

        def fit(mask: NDArray[np.bool_]) -> tuple[FilterSolution, FitDiagnostics]:
            # the test is of the a-priori model: unscaled covariances throughout
            solution = first if mask.all() else self._solve(
                design.subset(mask), tuple(np.array(point_names, dtype=object)[mask]), names, selection)
            return solution, FitDiagnostics(
                residuals=residuals_of(solution, design),
                measurement_covariances=covariances,
                explained_covariances=solution.explained_covariances(design),
                chi_square=solution.chi_square,
                dof=solution.dof,
            )

        min_inliers = max(1, int(np.ceil(self.n_unknowns(names) / 2))) if self.prior is None else 1
        solution, report = snoop(fit, len(points), alpha, max_rejections=max_rejections,
                                 min_inliers=min_inliers, refuse_ties=refuse_ties)
        if self.scale_covariance and solution.dof >= 1:
            solution = solution.scaled()
        return OutlierResult(solution, [points[r.index] for r in report.rejected], report, threshold, design, point_names)

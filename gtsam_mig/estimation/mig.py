"""Least-squares Multi-Image Geopositioning as a GTSAM factor-graph optimisation.

Settergren & Merickel (2017), sec 2.1-2.2: minimise sum_i r_i' W_i r_i over the ground point X,
r_i = x_i - g_i(X), W_i = (C_m,i + A_i C_p,i A_i')^-1 (eq 5, 7); the normal equations
B' W B Delta = B' W f (eq 4) are what GTSAM's elimination solves at every iteration, and the
ground covariance C^g = (B' W B)^-1 (eq 6) is the ground point's ``gtsam.Marginals`` covariance.

With known correlations between images (``correlation=``, a
:class:`~gtsam_mig.geometry.correlation.JointParameterCovariance`) W is the inverse of the full
2n x 2n Sigma = C_m + A C_p A': one factor on the point whose noise is Sigma ('batched'), or
the explicit parameters with one joint prior per correlation group ('explicit'); the result then
carries Theorem 1 with correlation (:mod:`gtsam_mig.estimation.correlation_floor`) beside the
paper's diagnostic.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Literal, get_args

import gtsam
import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS

from gtsam_mig.estimation import accuracy
from gtsam_mig.estimation.accuracy import ReferenceVariance
from gtsam_mig.estimation.correlation_floor import CorrelationDiagnostic
from gtsam_mig.estimation.hourglass import hourglass
from gtsam_mig.factors import (
    batched_projection_factor,
    correlated_projection_factor,
    explicit_projection_factor,
    ground_key,
    joint_parameter_prior,
    linearized_projection_factor,
    parameter_key,
    prior_square_root,
    projection_factor,
    sensor_parameter_prior,
)
from gtsam_mig.factors.losses import RobustLoss
from gtsam_mig.geodesy.bodies import Body
from gtsam_mig.geodesy.frames import LocalFrame, as_3d_crs, crs_label
from gtsam_mig.geometry.correlation import JointLinearization, JointParameterCovariance
from gtsam_mig.geometry.observations import ImageObservation, ObservationSet, RayLinearization
from gtsam_mig.geometry.rays import RayBundle, ray_directions
from gtsam_mig.plumbing.errors import (
    ConvergenceError,
    CovarianceError,
    DegenerateGeometryError,
    GeometryError,
    InputError,
    TooFewImagesError,
)
from gtsam_mig.plumbing.progress import Progress
from gtsam_mig.plumbing.validation import finite_array, finite_number

FactorForm = Literal["batched", "per_image", "explicit"]
#: The graph forms of :func:`build_graph`: the solver's, and 'linearized' for optimizers that clone factors.
GraphForm = Literal["batched", "per_image", "explicit", "linearized"]

#: Default largest condition number of B' W B accepted before the rays count as parallel. For
#: two rays meeting at angle theta the condition number is ~2/theta^2: 1e10 is theta ~ 3 arcsec.
MAX_CONDITION = 1e10


def smallest_eigenvalues_3x3(matrices: NDArray[np.float64]) -> NDArray[np.float64]:
    """Smallest eigenvalue of each symmetric 3x3 matrix in (m, 3, 3), in closed form.

    The trigonometric solution of the characteristic cubic (Smith 1961), vectorised: for the
    thousand pair sums of eq (8) it is ~10x faster than LAPACK called per matrix, with an absolute
    error of a few ulps of the largest eigenvalue.
    """
    q = np.trace(matrices, axis1=1, axis2=2) / 3.0
    shifted = matrices - q[:, None, None] * np.eye(3)
    off = matrices[:, 0, 1] ** 2 + matrices[:, 0, 2] ** 2 + matrices[:, 1, 2] ** 2
    p = np.sqrt((np.sum(np.diagonal(shifted, axis1=1, axis2=2) ** 2, axis=1) + 2.0 * off) / 6.0)
    safe = np.where(p > 0, p, 1.0)
    half_det = np.linalg.det(shifted / safe[:, None, None]) / 2.0
    phi = np.arccos(np.clip(half_det, -1.0, 1.0)) / 3.0
    return np.where(p > 0, q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0), q)


@dataclass(frozen=True)
class Theorem1Diagnostic:
    """Settergren & Merickel (2017), Theorem 1 and eq (8)-(10), for the images in input order.

    Attributes
    ----------
    delta : float
        Eq (8): min_i lambda_1(B_i' W_i B_i + B_{i+1}' W_{i+1} B_{i+1}) over consecutive images.
    lambda_1 : float
        Smallest eigenvalue of B' W B = sum_i B_i' W_i B_i.
    bound : float
        Theorem 1's lower bound on `lambda_1`: n delta / 2 (n even), (n - 1) delta / 2 (n odd).
    max_variance_bound : float
        Eq (10): every eigenvalue of C^g is at most 1 / bound.
    """

    delta: float
    lambda_1: float
    bound: float

    @property
    def max_variance_bound(self) -> float:
        return 1.0 / self.bound if self.bound > 0 else float("inf")

    @property
    def holds(self) -> bool:
        """lambda_1 >= bound (to rounding)."""
        return self.lambda_1 >= self.bound * (1.0 - 1e-9)

    @classmethod
    def from_normal_terms(cls, terms: NDArray[np.float64]) -> Theorem1Diagnostic:
        """From the per-image terms B_i' W_i B_i, shape (n, 3, 3), n >= 2."""
        n = len(terms)
        delta = float(smallest_eigenvalues_3x3(terms[:-1] + terms[1:]).min())
        lambda_1 = float(np.linalg.eigvalsh(terms.sum(axis=0))[0])
        return cls(delta=delta, lambda_1=lambda_1, bound=(n - n % 2) * delta / 2.0)


@dataclass(frozen=True)
class GeopositionResult:
    """A MIG ground point with its covariance and diagnostics.

    Attributes
    ----------
    point : (3,)
        The estimate in :attr:`crs` (the input frame).
    crs : CRS
    point_ecef : (3,)
        Body-fixed Cartesian X, Y, Z (m) on the body of :attr:`crs` (:attr:`body`; ECEF on Earth).
    point_geodetic : (3,)
        Longitude (east), geodetic latitude (degrees), height above the body's ellipsoid (m):
        pyproj's ``always_xy`` order, as the sensors take it (:meth:`to_dict` names the keys).
    covariance : (3, 3)
        C^g (eq 6) in :attr:`crs` units.
    covariance_enu : (3, 3)
        C^g in the ENU frame at the estimate (m^2), from ``gtsam.Marginals``.
    frame : LocalFrame
        ENU frame at the estimate, on the body of :attr:`crs`.
    reference_variance : ReferenceVariance
        r' W r / (2n - 3) and its chi-square p-value.
    residuals : (n, 2)
        x_i - g_i(X), image units (measured minus predicted, as the log's RES).
    standardized_residuals : (n, 2)
        Residuals over the square roots of the diagonal of their covariance W_i^-1 - B_i C^g B_i'.
    image_ids : list of str
    iterations : int
    converged : bool
    convergence_reason : str
    ce90, ce90_circular, le90 : float
        Metres; CE90 exact for the elliptical horizontal error, the circular-equivalent figure
        2.1460 sqrt((s_E^2 + s_N^2)/2), LE90 = 1.6449 s_U.
    theorem1 : Theorem1Diagnostic
        The paper's diagnostic, of the images taken independent.
    initial_point : (3,)
        The start of the iteration, in :attr:`crs`.
    initial_method : str
        How the start was found: "given", "hourglass" or "ray intersection".
    correlation : CorrelationDiagnostic or None
        With a joint C_p: Theorem 1 with correlation (the covariance floor, the effective number
        of images); None for independent images.
    """

    point: NDArray[np.float64]
    crs: CRS
    point_ecef: NDArray[np.float64]
    point_geodetic: NDArray[np.float64]
    covariance: NDArray[np.float64]
    covariance_enu: NDArray[np.float64]
    frame: LocalFrame
    reference_variance: ReferenceVariance
    residuals: NDArray[np.float64]
    standardized_residuals: NDArray[np.float64]
    image_ids: list[str]
    iterations: int
    converged: bool
    convergence_reason: str
    ce90: float
    ce90_circular: float
    le90: float
    theorem1: Theorem1Diagnostic
    initial_point: NDArray[np.float64]
    initial_method: str
    correlation: CorrelationDiagnostic | None = None

    @property
    def n_images(self) -> int:
        return len(self.residuals)

    @property
    def body(self) -> Body:
        """The body the point is on (:attr:`frame`'s)."""
        return self.frame.body

    @property
    def point_planetocentric(self) -> NDArray[np.float64]:
        """Longitude east, planetocentric latitude (degrees), radius (m), as ISIS reports points."""
        return self.body.planetocentric(self.point_ecef)

    @property
    def sigmas_enu(self) -> NDArray[np.float64]:
        """Standard deviations (m) in East, North, Up."""
        return np.sqrt(np.diag(self.covariance_enu))

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready summary (the ``gtsam-mig locate --json`` object): geodetic coordinates are
        the ``body``'s; off Earth the planetocentric ones (ISIS's) are added."""
        extra = {} if self.body.is_earth else {
            "point_planetocentric": dict(zip(("longitude", "latitude", "radius"), self.point_planetocentric.tolist()))
        }
        return {
            "point": self.point.tolist(),
            "crs": crs_label(self.crs),
            "body": self.body.name,
            "covariance": self.covariance.tolist(),
            "point_ecef": self.point_ecef.tolist(),
            "point_geodetic": dict(zip(("longitude", "latitude", "height"), self.point_geodetic.tolist())),
            **extra,
            "covariance_enu": self.covariance_enu.tolist(),
            "reference_variance": self.reference_variance.value,
            "reference_variance_p_value": self.reference_variance.p_value,
            "dof": self.reference_variance.dof,
            "ce90": self.ce90,
            "ce90_circular": self.ce90_circular,
            "le90": self.le90,
            "n_images": self.n_images,
            "iterations": self.iterations,
            "converged": self.converged,
            "convergence_reason": self.convergence_reason,
            "initial_point": self.initial_point.tolist(),
            "initial_method": self.initial_method,
            "theorem1": {
                "delta": self.theorem1.delta,
                "lambda_1": self.theorem1.lambda_1,
                "bound": self.theorem1.bound,
                "holds": self.theorem1.holds,
            },
            "correlation": None if self.correlation is None else self.correlation.to_dict(),
            "residuals": {i: r.tolist() for i, r in zip(self.image_ids, self.residuals)},
            "standardized_residuals": {i: r.tolist() for i, r in zip(self.image_ids, self.standardized_residuals)},
        }


def build_graph(
    observations: Sequence[ImageObservation] | ObservationSet,
    frame: LocalFrame,
    key: int,
    form: GraphForm,
    *,
    loss: RobustLoss | str | None = None,
    correlation: JointParameterCovariance | None = None,
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The MIG factor graph of one ground point at the origin of `frame`, and its initial Values.

    With `correlation` (correlated images) the 'batched' form is one
    :func:`~gtsam_mig.factors.correlated_projection_factor`, and the 'explicit' form gives each
    correlation group one :func:`~gtsam_mig.factors.joint_parameter_prior` over its images'
    parameter keys (the other images keep their own prior); the per-image forms cannot carry a
    correlation between images and refuse it, as does a robust loss (an image's residual is no
    longer whitened alone).

    With `loss`, every image's factor gets GTSAM's robust kernel (threshold in sigmas of that
    image); the parameter priors of the explicit form stay Gaussian, and the batched form
    refuses a loss (:func:`~gtsam_mig.factors.batched_projection_factor`). For
    ``gtsam.GncLMOptimizer`` build the plain 'linearized' graph (one
    :func:`~gtsam_mig.factors.linearized_projection_factor` per image, linearised at the origin
    of `frame`): GNC weights its factors itself by cloning them, which the CustomFactor forms
    cannot do.
    """
    observations = observations if isinstance(observations, ObservationSet) else ObservationSet(observations)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    values.insertPoint3(key, np.zeros(3))
    if correlation is not None:
        _correlated_graph(observations, frame, key, form, loss, correlation, graph, values)
    elif form == "batched":
        graph.add(batched_projection_factor(observations, frame, key, loss=loss))
    elif form == "per_image":
        for observation in observations.observations:
            graph.add(projection_factor(observation, frame, key, loss=loss))
    elif form == "linearized":
        for observation in observations.observations:
            graph.add(linearized_projection_factor(observation, frame, key, loss=loss))
    elif form == "explicit":
        for i, observation in enumerate(observations.observations):
            if len(prior_square_root(observation.sensor.parameter_covariance)) < observation.sensor.n_parameters:
                raise CovarianceError(
                    f"image {i} ({observation.image_id or '?'}): the explicit form needs a full-rank C_p. A zero-variance "
                    "direction of C_p is exactly known in the folded forms but would be free here; use factor='batched'"
                )
            graph.add(explicit_projection_factor(observation, frame, key, parameter_key(i), loss=loss))
            graph.add(sensor_parameter_prior(observation.sensor, parameter_key(i)))
            values.insert(parameter_key(i), np.zeros(observation.sensor.n_parameters))
    else:
        raise InputError(f"unknown factor form {form!r}; use 'batched', 'per_image', 'explicit' or 'linearized'")
    return graph, values


def _correlated_graph(
    observations: ObservationSet,
    frame: LocalFrame,
    key: int,
    form: GraphForm,
    loss: RobustLoss | str | None,
    correlation: JointParameterCovariance,
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
) -> None:
    """:func:`build_graph`'s forms with a joint C_p (its docstring)."""
    if loss is not None:
        raise InputError("a robust loss acts on one image's whitened residual; correlated images are whitened together")
    if form not in ("batched", "explicit"):
        raise InputError(f"the {form!r} form has one factor per image and cannot carry correlations between images; "
                         "use 'batched' or 'explicit'")
    correlation.check_observations(observations)
    if form == "batched":
        graph.add(correlated_projection_factor(observations, correlation, frame, key))
        return
    grouped = correlation.group_index
    for i, observation in enumerate(observations.observations):
        graph.add(explicit_projection_factor(observation, frame, key, parameter_key(i)))
        values.insert(parameter_key(i), np.zeros(observation.sensor.n_parameters))
        if grouped[i] < 0:
            graph.add(sensor_parameter_prior(observation.sensor, parameter_key(i)))
    for g, group in enumerate(correlation.groups):
        if len(prior_square_root(group.matrix)) < len(group.matrix):
            raise CovarianceError(
                f"correlation group {g}: the explicit form needs a full-rank joint C_p (a zero-variance direction would "
                "be free here); use factor='batched'"
            )
        graph.add(joint_parameter_prior(correlation, g, [parameter_key(int(i)) for i in group.images]))


def _initial_point(
    bundle: ObservationSet, crs: CRS, initial: ArrayLike | None
) -> tuple[NDArray[np.float64], str]:
    """The start of the iteration and how it was found.

    Default: the Hourglass point of the rays (sec 3), which needs no covariance and lands near
    the MIG solution; with fewer than four images (three cuts are a triangle whose area vanishes
    wherever they line up, not only at the intersection), or a bundle Hourglassing refuses
    (e.g. coplanar rays), the least-squares intersection of the rays.
    """
    if initial is not None:
        return finite_array(initial, (3,), "initial point"), "given"
    rays = RayBundle.from_observations(bundle, crs)
    if len(rays) >= 4:
        try:
            return hourglass(rays).point, "hourglass"
        except GeometryError:
            pass
    return rays.closest_point(), "ray intersection"


def _normal(linearization: RayLinearization | JointLinearization) -> NDArray[np.float64]:
    """B' W B, per image summed or of the joint."""
    if isinstance(linearization, JointLinearization):
        return linearization.normal
    return linearization.normal_terms.sum(axis=0)


def _check_geometry(linearization: RayLinearization | JointLinearization, max_condition: float) -> None:
    normal = _normal(linearization)
    eigenvalues = np.linalg.eigvalsh(normal)
    if eigenvalues[0] <= 0 or eigenvalues[-1] > max_condition * eigenvalues[0]:
        base = linearization.base if isinstance(linearization, JointLinearization) else linearization
        directions = ray_directions(base.ground_partials)
        mean = directions[0]
        spread = np.degrees(np.arccos(np.clip(np.abs(directions @ mean), 0.0, 1.0))).max()
        raise DegenerateGeometryError(
            f"the {len(directions)} rays are (nearly) parallel (largest angle to the first ray "
            f"{spread:.3g} deg): B'WB has condition number "
            f"{eigenvalues[-1] / max(eigenvalues[0], np.finfo(float).tiny):.3g} > {max_condition:.3g}"
        )


@dataclass
class _IterationState:
    values: gtsam.Values
    iterations: int = 0
    stalled: bool = False


#: Step halvings tried before the damped Gauss-Newton iteration gives up on a direction.
MAX_HALVINGS = 30
#: Relative error increase accepted as rounding: physical sensor models iterate their own
#: ground-to-image to ~1e-7 pixel, which leaves ~1e-10 of noise in the error near the optimum.
ERROR_NOISE = 1e-9


def _iterate(
    graph: gtsam.NonlinearFactorGraph, state: _IterationState, key: int, max_iterations: int, step_tolerance: float,
    progress: Progress | None = None,
) -> None:
    """The paper's iteration (sec 2.1) on the factor graph: X^k = X^(k-1) + Delta^k until Delta is small.

    Each Delta solves the normal equations (eq 4) by GTSAM's elimination of the linearised graph;
    a step that would increase the error is halved (damped Gauss-Newton), which keeps far
    starts safe. Stopping on Delta itself (in metres, or in standard deviations of the estimate)
    rather than on a stalled error decrease, as GTSAM's optimizers do, saves the extra
    iteration those spend confirming convergence.
    """
    error = graph.error(state.values)
    while state.iterations < max_iterations:
        linear = graph.linearize(state.values)
        delta = linear.optimize()
        state.iterations += 1
        step = float(np.linalg.norm(delta.at(key)))
        if progress:
            # one more stage at least (the marginals); its time is about one iteration's
            progress(state.iterations, state.iterations + 1, f"Gauss-Newton step {state.iterations}: {step:.2g} m")
        if not np.isfinite(step):
            raise ConvergenceError(f"the Gauss-Newton step is not finite at iteration {state.iterations}")
        # For the linearised problem error(0) - error(Delta) = Delta' N Delta / 2.
        in_sigmas = float(np.sqrt(max(0.0, 2.0 * (linear.error(delta.scale(0.0)) - linear.error(delta)))))
        if _negligible(step, in_sigmas, step_tolerance):
            state.values = state.values.retract(delta)
            return
        for _ in range(MAX_HALVINGS):
            candidate = state.values.retract(delta)
            candidate_error = graph.error(candidate)
            if candidate_error <= error * (1.0 + ERROR_NOISE) + ERROR_NOISE:
                break
            delta.scaleInPlace(0.5)
        else:
            state.stalled = True
            return
        state.values, error = candidate, candidate_error


@contextmanager
def _explained_singularity(
    bundle: ObservationSet, frame: LocalFrame, point: Callable[[], NDArray[np.float64]], max_condition: float, what: str
) -> Iterator[None]:
    """Turn GTSAM's IndeterminantLinearSystemException into a DegenerateGeometryError that says why
    (the rays' geometry, which is what makes B' W B singular whatever the weights)."""
    try:
        yield
    except RuntimeError as exc:
        _check_geometry(bundle.linearize(frame, point()), max_condition)
        raise DegenerateGeometryError(f"GTSAM could not {what}: {exc}") from exc


#: A correction smaller than this fraction of the estimate's own standard deviation is converged,
#: whatever its length in metres (weak geometries are noisy at the micrometre level).
SIGMA_TOLERANCE = 1e-6


def _negligible(step: float, in_sigmas: float, step_tolerance: float) -> bool:
    """The convergence test: |Delta| <= tolerance (m), or Delta' N Delta <= SIGMA_TOLERANCE^2."""
    return step <= step_tolerance or in_sigmas <= SIGMA_TOLERANCE


def _gauss_newton_step(linearization: RayLinearization | JointLinearization) -> tuple[float, float]:
    """|Delta| (m) and sqrt(Delta' N Delta) of eq (4) at the current point, Delta = (B'WB)^-1 B'W f."""
    wb = linearization.whitened_partials.reshape(-1, 3)
    wf = -linearization.whitened_residual.ravel()
    normal = wb.T @ wb
    delta = np.linalg.solve(normal, wb.T @ wf)
    return float(np.linalg.norm(delta)), float(np.sqrt(max(0.0, delta @ normal @ delta)))


def check_solver_settings(max_iterations: int, step_tolerance: float, max_condition: float) -> tuple[int, float, float]:
    """The iteration settings of :func:`geoposition` and
    :func:`~gtsam_mig.estimation.batch.geoposition_many`, checked alike: a positive integer, a
    positive finite tolerance (m), a finite condition bound > 1.

    Raises
    ------
    InputError
    """
    step_tolerance = finite_number(step_tolerance, "step_tolerance", minimum=0.0, strict=True)
    max_condition = finite_number(max_condition, "max_condition", minimum=1.0, strict=True)
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, (int, np.integer)) or max_iterations < 1:
        raise InputError(f"max_iterations must be a positive integer, got {max_iterations!r}")
    return int(max_iterations), step_tolerance, max_condition


def geoposition(
    observations: Sequence[ImageObservation],
    initial: ArrayLike | None = None,
    *,
    crs: CRS | str | int | None = None,
    factor: FactorForm = "batched",
    max_iterations: int = 50,
    step_tolerance: float = 1e-6,
    max_condition: float = MAX_CONDITION,
    progress: Progress | None = None,
    correlation: JointParameterCovariance | None = None,
) -> GeopositionResult:
    """Multi-image geoposition one ground point, with covariance from ``gtsam.Marginals``.

    Parameters
    ----------
    observations : sequence of ImageObservation
        n >= 2 images of the point.
    initial : (3,), optional
        Starting point in `crs`; default: the Hourglass point of the rays (the least-squares ray
        intersection for two images).
    crs : CRS, optional
        The input frame for `initial` and the result; default: the first sensor's frame.
    factor : {'batched', 'per_image', 'explicit'}
        Graph form: one batched factor (c), one factor per image (a), or explicit parameter
        variables with priors (b); all give the same solution.
    max_iterations : int
        Gauss-Newton iterations at most.
    step_tolerance : float
        Convergence: the Gauss-Newton correction Delta (eq 4) at the final point is shorter than
        this (metres), or smaller than :data:`SIGMA_TOLERANCE` of a standard deviation.
    max_condition : float
        Largest accepted condition number of B' W B (see :data:`MAX_CONDITION`).
    progress : Progress, optional
        Called after each Gauss-Newton step and once the marginals are computed (a run of 1000
        per-image factors on physical models takes minutes).
    correlation : JointParameterCovariance, optional
        Known correlations between the images' parameter errors (its images in the order of
        `observations`); with it `factor` must be 'batched' or 'explicit' (:func:`build_graph`).

    Returns
    -------
    GeopositionResult

    Raises
    ------
    TooFewImagesError
        Fewer than two images.
    DegenerateGeometryError
        (Near-)parallel rays: B' W B singular or worse conditioned than `max_condition`.
    CovarianceError, ShapeError, NonFiniteError, InputError
        Bad inputs (also a non-positive or NaN `step_tolerance`, a `max_condition` <= 1), or a
        sensor returning NaN or overflowing partials (the message names the image).
    ConvergenceError
        The optimiser produced a non-finite estimate.
    """
    max_iterations, step_tolerance, max_condition = check_solver_settings(max_iterations, step_tolerance, max_condition)
    bundle = observations if isinstance(observations, ObservationSet) else ObservationSet(observations)
    if len(bundle) < 2:
        raise TooFewImagesError(f"MIG needs at least 2 images, got {len(bundle)}")
    if factor not in get_args(FactorForm):
        raise InputError(f"unknown factor form {factor!r}; use 'batched', 'per_image' or 'explicit'")
    if correlation is not None:
        correlation.check_observations(bundle)
    crs = bundle.crs_list[0] if crs is None else as_3d_crs(crs)
    start, seed = _initial_point(bundle, crs, initial)
    key = ground_key(0)

    frame = LocalFrame.at(start, crs)
    graph, values = build_graph(bundle, frame, key, factor, correlation=correlation)
    state = _IterationState(values)
    with _explained_singularity(bundle, frame, lambda: state.values.atPoint3(key), max_condition, "solve the normal equations"):
        _iterate(graph, state, key, max_iterations, step_tolerance, progress)
    solution = frame.to_crs(state.values.atPoint3(key), crs)

    # Marginals, residuals and diagnostics in the ENU frame at the solution.
    frame = LocalFrame.at(solution, crs)
    graph, values = build_graph(bundle, frame, key, factor, correlation=correlation)
    with _explained_singularity(bundle, frame, lambda: np.zeros(3), max_condition, "compute the marginals"):
        covariance_enu = gtsam.Marginals(graph, values).marginalCovariance(key)
    if progress:
        progress(state.iterations + 1, state.iterations + 1, "marginals")
    covariance_enu = 0.5 * (covariance_enu + covariance_enu.T)
    linearization = bundle.linearize(frame, np.zeros(3))
    joint = None if correlation is None else correlation.linearize(linearization)
    _check_geometry(linearization if joint is None else joint, max_condition)
    remaining, in_sigmas = _gauss_newton_step(linearization if joint is None else joint)
    converged = _negligible(remaining, in_sigmas, step_tolerance)
    if converged:
        reason = f"Gauss-Newton correction {remaining:.2e} m ({in_sigmas:.1e} sigma) is negligible"
    elif state.stalled:
        reason = f"no step along the Gauss-Newton direction decreases the error; remaining correction {remaining:.3g} m"
    else:
        reason = f"maximum of {max_iterations} iterations reached; remaining correction {remaining:.3g} m"
    return _result(bundle, crs, frame, linearization, covariance_enu, state.iterations, converged, reason, start, seed, joint)


def _result(
    bundle: ObservationSet,
    crs: CRS,
    frame: LocalFrame,
    linearization: RayLinearization,
    covariance_enu: NDArray[np.float64],
    iterations: int,
    converged: bool,
    reason: str,
    start: NDArray[np.float64],
    seed: str,
    joint: JointLinearization | None = None,
) -> GeopositionResult:
    n = len(bundle)
    origin = np.zeros(3)
    residuals = -linearization.residual
    reference_variance = ReferenceVariance.from_chi_square((linearization if joint is None else joint).chi_square(), 2 * n - 3)
    # Residual covariance of an image inside the fit: W_i^-1 - B_i C^g B_i' (the diagonal block of
    # Sigma - B C^g B', correlated images or not).
    b = linearization.ground_partials
    residual_covariance = linearization.image_covariance - b @ covariance_enu @ np.transpose(b, (0, 2, 1))
    variance = np.diagonal(residual_covariance, axis1=1, axis2=2)
    floor = 1e-15 * np.diagonal(linearization.image_covariance, axis1=1, axis2=2)
    standardized = residuals / np.sqrt(np.maximum(variance, floor))
    horizontal = covariance_enu[:2, :2]
    point, jacobian = frame.point_and_jacobian(origin, crs)
    return GeopositionResult(
        point=point,
        crs=crs,
        point_ecef=frame.origin_ecef.copy(),
        point_geodetic=frame.origin_lonlath.copy(),
        covariance=jacobian @ covariance_enu @ jacobian.T,
        covariance_enu=covariance_enu,
        frame=frame,
        reference_variance=reference_variance,
        residuals=residuals,
        standardized_residuals=standardized,
        image_ids=list(bundle.image_ids),
        iterations=iterations,
        converged=converged,
        convergence_reason=reason,
        ce90=accuracy.ce90(horizontal),
        ce90_circular=accuracy.ce90_circular(horizontal),
        le90=accuracy.le90(covariance_enu[2, 2]),
        theorem1=Theorem1Diagnostic.from_normal_terms(linearization.normal_terms),
        initial_point=start,
        initial_method=seed,
        correlation=None if joint is None else CorrelationDiagnostic.from_linearization(joint, covariance_enu),
    )

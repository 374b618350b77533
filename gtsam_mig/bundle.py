"""Bundle adjustment: many ground points seen by many images that share their sensor parameters.

The unknowns are every ground point (ENU metres in one :class:`~gtsam_mig.frames.LocalFrame`) and
every image's parameter corrections p_i; each measurement is the explicit-parameter residual of
Settergren & Merickel (2017), eq (2): x - g_i(p_i, X_j), with noise C_m; images carry their prior
p_i ~ N(0, C_p,i) and control points a prior on X_j.

Two routes to the same least-squares solution and marginals (tested equal):

* :func:`solve_bundle` -- for scale. Each Levenberg-Marquardt iteration linearises all
  observations at once with numpy (one vectorised sensor call per image), hands GTSAM one
  two-key ``JacobianFactor`` per observation plus the priors and the damping, and lets GTSAM's
  sparse elimination (COLAMD ordering, points eliminated into the reduced camera system) solve
  it; ``gtsam.Marginals`` of the final linear graph gives the covariances.
* :func:`build_graph` -- for composition: the same problem as ordinary nonlinear factors
  (:func:`~gtsam_mig.factors.explicit_projection_factor`, one ``CustomFactor`` per observation)
  in a ``gtsam.NonlinearFactorGraph`` with the caller's keys, for GTSAM's own optimisers and
  for :func:`solve_incremental` (ISAM2, images added one at a time).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from gtsam_mig import accuracy
from gtsam_mig.errors import (
    ConvergenceError,
    CovarianceError,
    DegenerateGeometryError,
    GaugeError,
    InputError,
    NonFiniteError,
    ShapeError,
)
from gtsam_mig.factors import explicit_projection_factor, prior_square_root, sensor_parameter_prior
from gtsam_mig.frames import LocalFrame
from gtsam_mig.observations import ImageObservation, cholesky_2x2, inverse_lower_2x2
from gtsam_mig.sensors.base import SensorModel
from gtsam_mig.validation import SYMMETRY_RTOL, covariance_matrix, finite_array, index_array


def point_key(j: int) -> int:
    """Key of ground point j: ``gtsam.symbol('g', j)``."""
    return gtsam.symbol("g", j)


def image_key(i: int) -> int:
    """Key of image i's parameter corrections: ``gtsam.symbol('p', i)``."""
    return gtsam.symbol("p", i)


def _prior_square_root(covariance: NDArray[np.float64]) -> NDArray[np.float64]:
    """The whitening rows of a (possibly singular) prior: the one definition the factors use."""
    return prior_square_root(covariance)


def _measurement_covariances(value: ArrayLike, m: int) -> NDArray[np.float64]:
    """(m, 2, 2) finite, symmetric, positive definite measurement covariances (vectorised): an
    asymmetric one would be used with its upper triangle silently ignored."""
    cov = finite_array(value, (m, 2, 2), "measurement covariances")
    scale = np.maximum(np.abs(cov).max(axis=(1, 2)), np.finfo(float).tiny)
    asymmetric = np.abs(cov[:, 0, 1] - cov[:, 1, 0]) > SYMMETRY_RTOL * scale
    if np.any(asymmetric):
        r = int(np.argmax(asymmetric))
        raise CovarianceError(f"measurement covariance of observation {r} is not symmetric: {cov[r].tolist()}")
    determinant = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] ** 2
    indefinite = (cov[:, 0, 0] <= 0) | (determinant <= 1e-12 * scale**2)
    if np.any(indefinite):
        r = int(np.argmax(indefinite))
        raise CovarianceError(f"measurement covariance of observation {r} is not positive definite: {cov[r].tolist()}")
    return 0.5 * (cov + np.transpose(cov, (0, 2, 1)))


def _refuse_repeated_observations(image_index: NDArray[np.intp], point_index: NDArray[np.intp], n_points: int) -> None:
    """A point measured twice in one image would be weighted twice without a word."""
    pair = image_index * n_points + point_index
    order = np.argsort(pair, kind="stable")
    repeated = np.flatnonzero(np.diff(pair[order]) == 0)
    if repeated.size:
        first, second = sorted(order[repeated[0] : repeated[0] + 2])
        raise InputError(
            f"observations {first} and {second} both measure point {point_index[first]} in image {image_index[first]} "
            f"({repeated.size} repeated pairs); merge them into one measurement"
        )


#: A direction of the image parameters whose reduced normal matrix (in correlation form) has an
#: eigenvalue below this is free: the adjustment has no datum there. Measured on the RPC testbed
#: (6 images, 40 points, 4 km): well-posed problems 3e-3..0.08; free blocks 1e-12..3e-7 (offsets
#: with no control, a shift; affine images with one control point, a rotation and scale), not
#: zero only because the RPCs are not affine; affine images with two control points 4e-5.
DATUM_RTOL = 1e-6


def _check_datum(problem: BundleProblem) -> None:
    """Refuse a problem whose datum is free, by the rank of its normal matrix at the start.

    The points are eliminated in closed form (each a 3x3 block), leaving the reduced normal
    matrix S of the image parameters (the reduced camera system); the adjustment is determined
    iff every point block and S are positive definite. "Any prior or any control point" is not
    enough: affine image parameters with no priors and one control point leave a rotation and
    scale of the whole block free. Evaluating the sensors here also checks their output shapes
    and values, naming the image.

    Raises
    ------
    GaugeError
        S is singular: the message says which images' parameters are free.
    DegenerateGeometryError
        A tie point's rays are (nearly) parallel.
    ShapeError, NonFiniteError
        A sensor returns wrongly shaped or non-finite values.
    """
    n_obs = problem.n_observations
    counts = np.array([img.n_parameters for img in problem.images])
    observed = np.bincount(problem.image_index, minlength=len(problem.images)) > 0
    offsets = np.concatenate([[0], np.cumsum(np.where(observed, counts, 0))])
    total = int(offsets[-1])
    whitener = inverse_lower_2x2(cholesky_2x2(problem.measurement_covariances))
    wb = np.empty((n_obs, 2, 3))
    wa: dict[int, NDArray[np.float64]] = {}  # image i -> (rows of i, 2, k_i): W A of its observations
    for i in np.flatnonzero(observed):
        img, rows = problem.images[i], np.flatnonzero(problem.image_index == i)
        enu = problem.initial_points[problem.point_index[rows]]
        projection = img.project(problem.frame.to_crs(enu, img.crs))
        for what, value, shape in (
            ("image coordinates", projection.image, (len(rows), 2)),
            ("ground partials", projection.ground_partials, (len(rows), 2, 3)),
            ("sensor partials", projection.sensor_partials, (len(rows), 2, counts[i])),
        ):
            if np.shape(value) != shape:
                raise ShapeError(f"image {i} ({type(img).__name__}) returned {what} of shape {np.shape(value)}, expected {shape}")
            if not np.all(np.isfinite(value)):
                raise NonFiniteError(f"image {i} ({type(img).__name__}) returned non-finite {what} at the initial points")
        b = projection.ground_partials @ problem.frame.jacobian_to_crs(enu, img.crs)
        wb[rows] = whitener[rows] @ b
        wa[int(i)] = whitener[rows] @ projection.sensor_partials
    # Point blocks N_XX,j = sum B' W B (+ the control prior), factored as L_j L_j'.
    blocks = np.zeros((problem.n_points, 3, 3))
    np.add.at(blocks, problem.point_index, np.transpose(wb, (0, 2, 1)) @ wb)
    for j, (_, cov) in problem.control.items():
        blocks[j] += np.linalg.inv(cov)
    eigenvalues = np.linalg.eigvalsh(blocks)
    flat = eigenvalues[:, 0] <= 1e-12 * eigenvalues[:, 2]
    if np.any(flat):
        j = int(np.argmax(flat))
        raise DegenerateGeometryError(f"tie point {j}: its rays are (nearly) parallel, so the images cannot locate it")
    if total == 0:
        return
    # S = N_pp - sum_j N_pX,j N_XX,j^-1 N_Xp,j, with Z_j = L_j^-1 N_Xp,j. N_pp is block diagonal;
    # N_Xp,j has one 3 x k_i block per image i seeing point j (each pair is one observation).
    reduced = np.zeros((total, total))
    coupling = np.zeros((problem.n_points, 3, total))
    for i in np.flatnonzero(observed & (counts > 0)):
        block = slice(offsets[i], offsets[i + 1])
        prior = covariance_matrix(problem.images[i].parameter_covariance, counts[i], f"image {i} parameter covariance", allow_singular=True)
        root = prior_square_root(prior)
        reduced[block, block] = np.einsum("rki,rkj->ij", wa[int(i)], wa[int(i)]) + root.T @ root
        rows = problem.image_index == i
        coupling[problem.point_index[rows], :, block] = np.transpose(wb[rows], (0, 2, 1)) @ wa[int(i)]
    z = np.linalg.solve(np.linalg.cholesky(blocks), coupling).reshape(-1, total)
    reduced -= z.T @ z
    scale = np.sqrt(np.maximum(np.diag(reduced), 0.0))
    unused = scale <= 1e-12 * max(scale.max(), np.finfo(float).tiny)
    correlation = reduced / np.outer(np.where(unused, 1.0, scale), np.where(unused, 1.0, scale))
    smallest, vectors = scipy.linalg.eigh(correlation, subset_by_index=[0, min(total, 12) - 1])
    free = smallest <= DATUM_RTOL
    if np.any(unused) or np.any(free):
        direction = np.abs(vectors[:, 0]) if not np.any(unused) else unused.astype(float)
        owner = np.searchsorted(offsets, np.arange(total), side="right") - 1
        weight = np.bincount(owner, weights=direction**2, minlength=len(problem.images))
        images = [int(i) for i in np.argsort(weight)[::-1][:5] if weight[i] > 1e-3 * weight.max()]
        raise GaugeError(
            f"the adjustment has no datum: {max(int(free.sum()), int(unused.sum()))} direction(s) of the image "
            f"parameters are free (smallest eigenvalue of the reduced normal matrix in correlation form "
            f"{smallest[0]:.2e}; mostly images {images}); add control points or parameter priors"
        )



@dataclass
class BundleProblem:
    """Images, ground points and measurements of one adjustment.

    Attributes
    ----------
    images : list of SensorModel
        Image i's model; its parameter_covariance is the prior C_p,i (zero: no prior).
    frame : LocalFrame
        The ENU frame of the ground points.
    image_index, point_index : (M,)
        Which image and which ground point each measurement belongs to.
    measurements : (M, 2)
    measurement_covariances : (M, 2, 2)
    initial_points : (P, 3)
        Starting ground points, ENU.
    control : dict point index -> (mean (3,), covariance (3, 3)) in ENU
    """

    images: list[SensorModel]
    frame: LocalFrame
    image_index: NDArray[np.intp]
    point_index: NDArray[np.intp]
    measurements: NDArray[np.float64]
    measurement_covariances: NDArray[np.float64]
    initial_points: NDArray[np.float64]
    control: dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.images = list(self.images)
        for i, img in enumerate(self.images):
            if not isinstance(img, SensorModel):
                raise InputError(f"image {i} is a {type(img).__name__}, not a SensorModel")
        if not isinstance(self.frame, LocalFrame):
            raise InputError(f"frame must be a LocalFrame, got {type(self.frame).__name__}")
        self.initial_points = finite_array(self.initial_points, (None, 3), "initial points")
        n_points = len(self.initial_points)
        self.image_index = index_array(self.image_index, len(self.images), "image_index (measurements must reference images 0..n_images-1)")
        self.point_index = index_array(self.point_index, n_points, "point_index (measurements must reference points 0..n_points-1)")
        m = len(self.image_index)
        if self.point_index.shape != (m,):
            raise ShapeError("image_index and point_index must have the same length")
        if m == 0:
            raise InputError("a bundle adjustment needs measurements")
        self.measurements = finite_array(self.measurements, (m, 2), "measurements")
        self.measurement_covariances = _measurement_covariances(self.measurement_covariances, m)
        _refuse_repeated_observations(self.image_index, self.point_index, n_points)
        if not isinstance(self.control, dict):
            raise InputError(f"control must be a dict point index -> (mean, covariance), got {type(self.control).__name__}")
        control = {}
        for j, entry in self.control.items():
            if isinstance(j, (bool, np.bool_)):
                raise InputError(f"control point index must be an integer, got {j!r}")
            (index,) = index_array([j], n_points, "control point index")
            try:
                mean, cov = entry
            except (TypeError, ValueError):
                raise InputError(f"control point {j}: expected (mean (3,), covariance (3, 3))") from None
            control[int(index)] = (finite_array(mean, (3,), f"control point {j}"), covariance_matrix(cov, 3, f"control point {j} covariance"))
        self.control = control
        views = np.zeros(n_points, dtype=int)
        np.add.at(views, np.unique(np.column_stack([self.point_index, self.image_index]), axis=0)[:, 0], 1)
        lonely = [j for j in np.flatnonzero(views < 2) if j not in self.control]
        if lonely:
            raise InputError(
                f"tie point {lonely[0]} is seen by {views[lonely[0]]} image(s): a tie point needs two views "
                f"({len(lonely)} such points; drop them or give them a control prior)"
            )
        _check_datum(self)

    @property
    def n_points(self) -> int:
        return len(self.initial_points)

    @property
    def n_observations(self) -> int:
        return len(self.image_index)


@dataclass(frozen=True)
class PointReport:
    """One ground point's estimate and accuracy."""

    index: int
    enu: NDArray[np.float64]
    geodetic: NDArray[np.float64]
    covariance_enu: NDArray[np.float64]
    ce90: float
    le90: float


@dataclass
class BundleSolution:
    """The adjusted points and image parameters, with access to their marginals."""

    problem: BundleProblem
    points: NDArray[np.float64]
    parameters: list[NDArray[np.float64]]
    iterations: int
    converged: bool
    reason: str
    chi_square: float
    marginals: gtsam.Marginals = field(repr=False)

    @property
    def dof(self) -> int:
        """Redundancy: measurement, prior and control rows minus unknowns.

        Only observed images count: an image no measurement refers to is not adjusted (its
        parameters keep their prior), so neither its prior rows nor its unknowns enter.
        """
        p = self.problem
        observed = [p.images[i] for i in np.unique(p.image_index) if p.images[i].n_parameters]
        rows = 2 * p.n_observations + 3 * len(p.control)
        rows += sum(len(prior_square_root(img.parameter_covariance)) for img in observed)
        return rows - 3 * p.n_points - sum(img.n_parameters for img in observed)

    @property
    def reference_variance(self) -> float:
        """chi^2 / dof: near 1 when the measurement and prior covariances are right."""
        return self.chi_square / self.dof

    def point_covariance(self, j: int) -> NDArray[np.float64]:
        """The marginal covariance (3, 3) of ground point j (ENU m^2).

        Raises
        ------
        InputError
            `j` is not a point index.
        """
        (j,) = index_array([j], self.problem.n_points, "point index")
        return self._marginal(point_key(int(j)), f"point {j}")

    def parameter_covariance(self, i: int) -> NDArray[np.float64]:
        """The marginal covariance (k, k) of image i's parameter corrections.

        Raises
        ------
        InputError
            `i` is not an image index, the image has no parameters, or it has neither
            observations nor a prior, so its parameters are not part of the adjustment.
        """
        (i,) = index_array([i], len(self.problem.images), "image index")
        img = self.problem.images[i]
        if not img.n_parameters:
            raise InputError(f"image {i} has no adjustable parameters")
        if not np.any(self.problem.image_index == i) and not np.any(img.parameter_covariance):
            raise InputError(f"image {i} has no observations and no prior: its parameters are not part of the adjustment")
        return self._marginal(image_key(int(i)), f"image {i}")

    def _marginal(self, key: int, what: str) -> NDArray[np.float64]:
        try:
            return self.marginals.marginalCovariance(key)
        except RuntimeError as exc:
            raise DegenerateGeometryError(f"GTSAM could not compute the marginal covariance of {what}: {exc}") from exc

    def report(self, indices: Sequence[int]) -> list[PointReport]:
        """Covariance, CE90 and LE90 of the chosen points."""
        out = []
        for j in indices:
            cov = self.point_covariance(int(j))
            out.append(PointReport(int(j), self.points[j].copy(), self.problem.frame.to_geodetic(self.points[j]), cov,
                                   accuracy.ce90(cov[:2, :2]), accuracy.le90(cov[2, 2])))
        return out


class _Linearizer:
    """Vectorised evaluation of every observation: residuals and whitened Jacobian blocks."""

    def __init__(self, problem: BundleProblem):
        self.problem = problem
        self.by_image = [np.flatnonzero(problem.image_index == i) for i in range(len(problem.images))]
        self.whitener = inverse_lower_2x2(cholesky_2x2(problem.measurement_covariances))
        self.prior_roots = [_prior_square_root(img.parameter_covariance) if img.n_parameters else np.zeros((0, 0)) for img in problem.images]
        self.control = [(j, np.linalg.inv(np.linalg.cholesky(cov)), mean) for j, (mean, cov) in problem.control.items()]

    def evaluate(self, points: NDArray[np.float64], parameters: list[NDArray[np.float64]], partials: bool):
        p = self.problem
        residual = np.empty((p.n_observations, 2))
        b = np.empty((p.n_observations, 2, 3)) if partials else None
        a = [None] * len(p.images)
        frame = p.frame
        for i, rows in enumerate(self.by_image):
            if len(rows) == 0:
                continue
            sensor = p.images[i]
            enu = points[p.point_index[rows]]
            native = frame.to_crs(enu, sensor.crs)
            if partials:
                projection = sensor.project(native, parameters[i])
                residual[rows] = projection.image - p.measurements[rows]
                b[rows] = projection.ground_partials @ frame.jacobian_to_crs(enu, sensor.crs)
                a[i] = projection.sensor_partials
            else:
                residual[rows] = sensor.ground_to_image(native, parameters[i]) - p.measurements[rows]
        whitened = np.einsum("mij,mj->mi", self.whitener, residual)
        return whitened, (None if b is None else self.whitener @ b), a

    def prior_terms(self, points: NDArray[np.float64], parameters: list[NDArray[np.float64]]):
        """Whitened residuals of the parameter priors, as (image i, square root, residual), and of
        the control points, as (point j, square root, residual): one definition for cost and graph."""
        images = [(i, root, root @ p_i) for i, (root, p_i) in enumerate(zip(self.prior_roots, parameters)) if root.size]
        control = [(j, root, root @ (points[j] - mean)) for j, root, mean in self.control]
        return images, control

    def cost(self, points: NDArray[np.float64], parameters: list[NDArray[np.float64]]) -> float:
        whitened, _, _ = self.evaluate(points, parameters, partials=False)
        images, control = self.prior_terms(points, parameters)
        return float(np.sum(whitened**2)) + sum(float(np.sum(r**2)) for _, _, r in images + control)

    def graph(self, points, parameters, damping: float = 0.0) -> tuple[gtsam.GaussianFactorGraph, float]:
        """The linearised problem as GTSAM factors (with Levenberg-Marquardt damping), and its cost."""
        p = self.problem
        whitened, wb, a = self.evaluate(points, parameters, partials=True)
        graph = gtsam.GaussianFactorGraph()
        unit = gtsam.noiseModel.Unit.Create(2)
        cost = float(np.sum(whitened**2))
        diag_points = np.zeros((p.n_points, 3))
        np.add.at(diag_points, p.point_index, np.sum(wb**2, axis=1))
        diag_images = [np.zeros(img.n_parameters) for img in p.images]
        for i, rows in enumerate(self.by_image):
            if len(rows) == 0:
                continue
            wa = self.whitener[rows] @ a[i] if p.images[i].n_parameters else None
            ik = image_key(i)
            for r, row in enumerate(rows):
                pk = point_key(int(p.point_index[row]))
                if wa is None:
                    graph.add(gtsam.JacobianFactor(pk, wb[row], -whitened[row], unit))
                else:
                    graph.add(gtsam.JacobianFactor(pk, wb[row], ik, wa[r], -whitened[row], unit))
            if wa is not None:
                diag_images[i] += np.sum(wa**2, axis=(0, 1))
        images, control = self.prior_terms(points, parameters)
        for i, root, r in images:
            graph.add(gtsam.JacobianFactor(image_key(i), root, -r, gtsam.noiseModel.Unit.Create(len(root))))
            cost += float(np.sum(r**2))
            diag_images[i] += np.sum(root**2, axis=0)
        for j, root, r in control:
            graph.add(gtsam.JacobianFactor(point_key(j), root, -r, gtsam.noiseModel.Unit.Create(3)))
            cost += float(np.sum(r**2))
            diag_points[j] += np.sum(root**2, axis=0)
        if damping > 0:  # Marquardt: lambda diag(J'J)
            for j in range(p.n_points):
                d = np.sqrt(damping * np.maximum(diag_points[j], 1e-12))
                graph.add(gtsam.JacobianFactor(point_key(j), np.diag(d), np.zeros(3), gtsam.noiseModel.Unit.Create(3)))
            for i, d_i in enumerate(diag_images):
                if len(d_i):
                    d = np.sqrt(damping * np.maximum(d_i, 1e-12))
                    graph.add(gtsam.JacobianFactor(image_key(i), np.diag(d), np.zeros(len(d)), gtsam.noiseModel.Unit.Create(len(d))))
        return graph, cost


def _vector_values(points: NDArray[np.float64], parameters: list[NDArray[np.float64]]) -> gtsam.VectorValues:
    values = gtsam.VectorValues()
    for j, x in enumerate(points):
        values.insert(point_key(j), x)
    for i, p_i in enumerate(parameters):
        if len(p_i):
            values.insert(image_key(i), p_i)
    return values


def solve_bundle(
    problem: BundleProblem, max_iterations: int = 50, relative_tolerance: float = 1e-10, initial_damping: float = 1e-4
) -> BundleSolution:
    """Levenberg-Marquardt on vectorised linearisations solved by GTSAM's elimination (module docstring).

    Raises
    ------
    ConvergenceError
        When the iteration produces non-finite values.
    """
    lin = _Linearizer(problem)
    points = problem.initial_points.copy()
    parameters = [np.zeros(img.n_parameters) for img in problem.images]
    cost = lin.cost(points, parameters)
    damping, iterations, converged, reason = initial_damping, 0, False, ""
    while iterations < max_iterations:
        iterations += 1
        graph, _ = lin.graph(points, parameters, damping)
        delta = graph.optimize()
        new_points = points + np.array([delta.at(point_key(j)) for j in range(problem.n_points)])
        new_parameters = [p_i + delta.at(image_key(i)) if len(p_i) else p_i for i, p_i in enumerate(parameters)]
        if not np.all(np.isfinite(new_points)):
            raise ConvergenceError(f"bundle adjustment diverged at iteration {iterations}")
        new_cost = lin.cost(new_points, new_parameters)
        if new_cost <= cost * (1 + 1e-12):
            decrease = (cost - new_cost) / max(cost, np.finfo(float).tiny)
            points, parameters, cost = new_points, new_parameters, new_cost
            damping = max(damping / 10.0, 1e-12)
            if decrease < relative_tolerance:
                converged, reason = True, f"relative cost decrease {decrease:.1e} < {relative_tolerance:.0e}"
                break
        else:
            damping *= 10.0
            if damping > 1e12:
                reason = "no damped step decreases the cost"
                break
    else:
        reason = f"maximum of {max_iterations} iterations reached"
    graph, cost = lin.graph(points, parameters)
    marginals = gtsam.Marginals(graph, _vector_values(np.zeros_like(points), [np.zeros_like(p) for p in parameters]))
    return BundleSolution(problem, points, parameters, iterations, converged, reason, cost, marginals)


def build_graph(
    problem: BundleProblem,
    point_keys: Sequence[int] | None = None,
    image_keys: Sequence[int] | None = None,
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The problem as ordinary GTSAM nonlinear factors with the caller's keys (default g_j, p_i).

    One explicit-parameter factor per observation (noise C_m), one parameter prior per image
    with a prior, one ``PriorFactorPoint3`` per control point; Values at the initial guesses.
    """
    pk = [point_key(j) for j in range(problem.n_points)] if point_keys is None else list(point_keys)
    ik = [image_key(i) for i in range(len(problem.images))] if image_keys is None else list(image_keys)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for j, x in enumerate(problem.initial_points):
        values.insertPoint3(pk[j], x)
    for i, img in enumerate(problem.images):
        if img.n_parameters:
            values.insert(ik[i], np.zeros(img.n_parameters))
            if np.any(img.parameter_covariance):
                graph.add(sensor_parameter_prior(img, ik[i]))
    for row in range(problem.n_observations):
        i, j = int(problem.image_index[row]), int(problem.point_index[row])
        obs = ImageObservation(problem.images[i], problem.measurements[row], problem.measurement_covariances[row])
        graph.add(explicit_projection_factor(obs, problem.frame, pk[j], ik[i]))
    for j, (mean, cov) in problem.control.items():
        graph.add(gtsam.PriorFactorPoint3(pk[j], mean, gtsam.noiseModel.Gaussian.Covariance(cov)))
    return graph, values


def solve_incremental(problem: BundleProblem, order: ArrayLike | None = None, relinearize_threshold: float = 0.01) -> tuple[NDArray[np.float64], gtsam.ISAM2]:
    """ISAM2, adding the images one at a time (`order`, default 0..n-1).

    A tie point enters the graph with its second view (one view leaves it undetermined); a
    control point enters with its first; an image with neither observations nor a prior does not
    enter. Returns the final ENU points and the ISAM2 object (for ``marginalCovariance`` and
    further updates).

    Raises
    ------
    GaugeError
        When an update leaves some variable undetermined (GTSAM's IndeterminantLinearSystem):
        the images added so far do not fix their own datum.
    InputError
        `order` is not a permutation-like list of distinct image indices.
    """
    order = np.arange(len(problem.images)) if order is None else index_array(order, len(problem.images), "order", distinct=True)
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(relinearize_threshold)
    params.relinearizeSkip = 1
    isam = gtsam.ISAM2(params)
    entered = np.zeros(problem.n_points, dtype=bool)
    pending: dict[int, list[int]] = {}
    for i in order:
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        img = problem.images[i]
        observed = bool(np.any(problem.image_index == i))
        if img.n_parameters and (observed or np.any(img.parameter_covariance)):  # else: not part of the adjustment
            values.insert(image_key(int(i)), np.zeros(img.n_parameters))
            if np.any(img.parameter_covariance):
                graph.add(sensor_parameter_prior(img, image_key(int(i))))
        for row in np.flatnonzero(problem.image_index == i):
            j = int(problem.point_index[row])
            pending.setdefault(j, []).append(int(row))
            ready = entered[j] or j in problem.control or len({int(problem.image_index[r]) for r in pending[j]}) >= 2
            if not ready:
                continue
            if not entered[j]:
                values.insertPoint3(point_key(j), problem.initial_points[j])
                if j in problem.control:
                    mean, cov = problem.control[j]
                    graph.add(gtsam.PriorFactorPoint3(point_key(j), mean, gtsam.noiseModel.Gaussian.Covariance(cov)))
                entered[j] = True
            for r in pending.pop(j):
                k = int(problem.image_index[r])
                obs = ImageObservation(problem.images[k], problem.measurements[r], problem.measurement_covariances[r])
                graph.add(explicit_projection_factor(obs, problem.frame, point_key(j), image_key(k)))
        try:
            isam.update(graph, values)
        except RuntimeError as exc:
            raise GaugeError(
                f"ISAM2 could not add image {int(i)}: the images added so far do not yet determine their parameters "
                "and points (e.g. a parameter without a prior, seen with no control point). Add first the images whose "
                f"priors or control points fix the datum (order=), or use solve_bundle. GTSAM: {str(exc).strip().splitlines()[0]}"
            ) from exc
    for _ in range(3):
        isam.update()
    estimate = isam.calculateEstimate()
    points = np.array([estimate.atPoint3(point_key(j)) if entered[j] else problem.initial_points[j] for j in range(problem.n_points)])
    return points, isam

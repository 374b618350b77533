"""Bundle adjustment: many ground points seen by many images that share their sensor parameters.

The unknowns are every ground point (ENU metres in one :class:`~gtsam_mig.geodesy.frames.LocalFrame`) and
every image's parameter corrections p_i; each measurement is the explicit-parameter residual of
Settergren & Merickel (2017), eq (2): x - g_i(p_i, X_j), with noise C_m; images carry their prior
p_i ~ N(0, C_p,i) and control points a prior on X_j.

Routes to the same least-squares solution and covariances (tested equal):

* :func:`solve_bundle` -- for scale. Levenberg-Marquardt whose every linearisation evaluates all
  observations with numpy (each ground point transformed into each sensor frame once, one
  vectorised sensor call per image). By default (``method="schur"``) the 3x3 point blocks are
  eliminated in vectorised numpy and the reduced camera system on the image keys is solved by
  dense Cholesky or by GTSAM's sparse elimination (:mod:`gtsam_mig.estimation.schur`); a rejected step
  re-solves the same linearisation with more damping. Every point's and every image's covariance
  comes from one vectorised pass. ``method="factors"`` is the reference route: one two-key
  ``JacobianFactor`` per observation, GTSAM's elimination and ``gtsam.Marginals``.
* :func:`build_graph` -- for composition: the same problem as ordinary nonlinear factors
  (:func:`~gtsam_mig.factors.explicit_projection_factor`, one ``CustomFactor`` per observation)
  in a ``gtsam.NonlinearFactorGraph`` with the caller's keys, for GTSAM's own optimisers (robust
  kernels through ``loss=``; ``gtsam.GncLMOptimizer`` cannot run on them, as GNC re-weights by
  cloning each factor and GTSAM's ``CustomFactor`` has no ``clone()``) and for
  :func:`solve_incremental` (ISAM2, images added one at a time).

Blunders (Baarda's data snooping, robust losses, multi-pass outlier removal):

* every solution gives each observation's 2-dof test statistic v' Q_v^+ v (1 dof for the two
  views of a point seen twice: they share one redundancy) with
  Q_v = C_m - J C_x J' (in the fit) or C_m + J C_x J' (withheld), where J C_x J' needs only the
  joint covariance of the observation's (X_j, p_i), never the full covariance
  (:meth:`BundleSolution.observation_statistics`, through :mod:`gtsam_mig.estimation.snooping`); priors and
  control points enter the fit and its degrees of freedom but are not tested;
* ``solve_bundle(..., loss=)`` is iteratively reweighted least squares with the weights GTSAM's
  ``noiseModel.Robust`` applies (:mod:`gtsam_mig.factors.losses`), minimising sum 2 rho(s_m) + priors;
  it stops when no unknown moves by 0.01 of its sigma and no point is on a ridge of the robust
  cost (IRLS converges linearly: the relative cost test of the plain fits would wait hundreds
  of iterations; :func:`solve_bundle`);
* :func:`snoop_bundle` removes the worst observation and re-solves while one fails;
  :func:`adjust_rejecting_outliers` runs the practitioners' passes (robust solve, remove by the
  statistic, re-solve plain).

A robust-weighted normal matrix is not an honest covariance (its weights depend on the data), so
covariances here always come from plain Gaussian weights on the observations in the fit: after
:func:`adjust_rejecting_outliers` that is the plain fit of the inlier set.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import gtsam
import numpy as np
import scipy.linalg
import scipy.sparse
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.estimation import accuracy
from gtsam_mig.estimation.schur import Layout, NormalEquations, blas_threads, sum_by
from gtsam_mig.estimation.snooping import (
    DEFAULT_ALPHA,
    BlockStatistics,
    FitDiagnostics,
    Rejection,
    SnoopingReport,
    block_statistics,
    check_alpha,
    snoop,
)
from gtsam_mig.factors import explicit_projection_factor, prior_square_root, sensor_parameter_prior
from gtsam_mig.factors.keys import ground_key, parameter_key
from gtsam_mig.factors.losses import RobustLoss, as_loss
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.geometry.observations import ImageObservation, cholesky_2x2, inverse_lower_2x2
from gtsam_mig.plumbing.errors import (
    ConvergenceError,
    CovarianceError,
    DegenerateGeometryError,
    GaugeError,
    GeometryError,
    InputError,
    NonFiniteError,
    ShapeError,
)
from gtsam_mig.plumbing.progress import Progress
from gtsam_mig.plumbing.validation import SYMMETRY_RTOL, covariance_matrix, finite_array, index_array
from gtsam_mig.sensors.base import SensorModel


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


#: A direction of the image parameters that no prior reaches is free when the data's reduced
#: normal matrix there (in correlation form) has an eigenvalue below this. Measured on the RPC
#: testbed (6 images, 40 points, 4 km): free blocks 1e-12..3e-7 (offsets with no control, a
#: shift; affine images with one control point, a rotation and scale), not zero only because the
#: RPCs are not affine; affine images with two control points 4e-5. Directions a prior reaches
#: are never free, however weak the prior is next to the data.
DATUM_RTOL = 1e-6


def _check_datum(problem: BundleProblem) -> None:
    """Refuse a problem whose datum is free, by the rank of its normal matrix at the start.

    The points are eliminated in closed form (each a 3x3 block), leaving the reduced normal
    matrix S = S_data + P of the image parameters (the reduced camera system; P the priors); the
    adjustment is determined iff every point block and S are positive definite. Both terms are
    positive semidefinite, so S v = 0 exactly when P v = 0 and S_data v = 0: the test is S_data
    on the directions no prior reaches (the null space of P), where only the data can fix the
    datum. (Testing S itself would call a proper but weak prior, e.g. a 4 m ERR_BIAS beside
    centimetre measurements, a free datum.) "Any prior or any control point" is not enough:
    affine image parameters with no priors and one control point leave a rotation and scale of
    the whole block free. Evaluating the sensors here also checks their output shapes and
    values, naming the image.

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
    # The directions no prior reaches: per image, a basis of the null space of its prior.
    bases = {}
    for i in np.flatnonzero(observed & (counts > 0)):
        prior = covariance_matrix(problem.images[i].parameter_covariance, counts[i], f"image {i} parameter covariance", allow_singular=True)
        basis = scipy.linalg.null_space(prior_square_root(prior)) if np.any(prior) else np.eye(counts[i])
        if basis.shape[1]:
            bases[int(i)] = basis
    if not bases:
        return  # every parameter direction has a proper prior
    owner = np.concatenate([np.full(basis.shape[1], i) for i, basis in bases.items()])  # image of each free column
    starts = dict(zip(bases, np.concatenate([[0], np.cumsum([b.shape[1] for b in bases.values()])])))
    total = len(owner)
    # S_data = N_pp - sum_j Z_j' Z_j on those directions, Z_j = L_j^-1 N_Xp,j; N_pp is block
    # diagonal and N_Xp,j has one block per image seeing point j, so Z is sparse (3P x total).
    l_inv = np.linalg.inv(np.linalg.cholesky(blocks))
    reduced = np.zeros((total, total))
    entries = []
    for i, basis in bases.items():
        rows = np.flatnonzero(problem.image_index == i)
        wab = wa[i] @ basis  # (r, 2, f)
        f, first = basis.shape[1], starts[i]
        reduced[first : first + f, first : first + f] = np.einsum("rki,rkj->ij", wab, wab)
        t = l_inv[problem.point_index[rows]] @ (np.transpose(wb[rows], (0, 2, 1)) @ wab)  # (r, 3, f)
        r_index = 3 * problem.point_index[rows][:, None, None] + np.arange(3)[None, :, None] + np.zeros((1, 1, f), dtype=np.intp)
        c_index = first + np.arange(f)[None, None, :] + np.zeros((len(rows), 3, 1), dtype=np.intp)
        entries.append((t.ravel(), r_index.ravel(), c_index.ravel()))
    values, r_index, c_index = (np.concatenate(parts) for parts in zip(*entries))
    z = scipy.sparse.coo_matrix((values, (r_index, c_index)), shape=(3 * problem.n_points, total)).tocsr()
    reduced -= (z.T @ z).toarray()
    scale = np.sqrt(np.maximum(np.diag(reduced), 0.0))
    unused = scale <= 1e-12 * max(scale.max(), np.finfo(float).tiny)
    correlation = reduced / np.outer(np.where(unused, 1.0, scale), np.where(unused, 1.0, scale))
    smallest, vectors = scipy.linalg.eigh(correlation, subset_by_index=[0, min(total, 12) - 1])
    free = smallest <= DATUM_RTOL
    if np.any(unused) or np.any(free):
        direction = vectors[:, 0] if not np.any(unused) else unused.astype(float)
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
    """The adjusted points and image parameters, with their covariances and test statistics.

    Attributes
    ----------
    used : (M,) bool
        Observations inside the fit: active and on a determined point.
    determined : (P,) bool
        Points with two or more views in the fit, or control: the others (left with one view by
        an observation mask) are held at their starting value and have no covariance.
    chi_square : float
        Plain (non-robust) sum of the squared whitened residuals of the fit plus its priors.
    """

    problem: BundleProblem
    points: NDArray[np.float64]
    parameters: list[NDArray[np.float64]]
    iterations: int
    converged: bool
    reason: str
    chi_square: float
    used: NDArray[np.bool_]
    determined: NDArray[np.bool_]
    _covariances: _CovarianceEngine = field(repr=False)

    @property
    def dof(self) -> int:
        """Redundancy: measurement, prior and control rows minus unknowns.

        Only observed images count: an image no measurement refers to is not adjusted (its
        parameters keep their prior), so neither its prior rows nor its unknowns enter.
        """
        p = self.problem
        observed = [p.images[i] for i in np.unique(p.image_index[self.used]) if p.images[i].n_parameters]
        rows = 2 * int(self.used.sum()) + 3 * len(p.control)
        rows += sum(len(prior_square_root(img.parameter_covariance)) for img in observed)
        return rows - 3 * int(self.determined.sum()) - sum(img.n_parameters for img in observed)

    @property
    def reference_variance(self) -> float:
        """chi^2 / dof: near 1 when the measurement and prior covariances are right."""
        return self.chi_square / self.dof

    def point_covariance(self, j: int) -> NDArray[np.float64]:
        """The covariance (3, 3) of ground point j (ENU m^2).

        Raises
        ------
        InputError
            `j` is not a point index.
        GeometryError
            The point has fewer than two views in this fit.
        """
        (j,) = index_array([j], self.problem.n_points, "point index")
        if not self.determined[j]:
            raise GeometryError(f"ground point {j} has fewer than two views in this fit: it has no covariance")
        return self._covariances.point(int(j))

    def parameter_covariance(self, i: int) -> NDArray[np.float64]:
        """The covariance (k, k) of image i's parameter corrections.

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
        return self._covariances.parameter(int(i))

    def point_covariances(self) -> NDArray[np.float64]:
        """Every point's 3x3 ENU covariance, (P, 3, 3), in one vectorised pass; NaN rows for the
        points that are not :attr:`determined`."""
        return self._covariances.points()

    def parameter_covariances(self) -> list[NDArray[np.float64]]:
        """Every image's (k_i, k_i) parameter covariance."""
        return self._covariances.parameters()

    def residuals(self) -> NDArray[np.float64]:
        """v = measured - predicted of every observation (M, 2) in pixels, also those out of the fit."""
        return -self._covariances.evaluation.residual

    def diagnostics(self) -> FitDiagnostics:
        """Residuals, measurement and explained covariances J C_x J' of every observation (module
        docstring), chi-square and dof: what :func:`gtsam_mig.estimation.snooping.snoop` needs."""
        explained = self._covariances.explained()
        return FitDiagnostics(
            residuals=self.residuals(),
            measurement_covariances=self.problem.measurement_covariances,
            explained_covariances=explained,
            chi_square=self.chi_square,
            dof=self.dof,
            testable=self.determined[self.problem.point_index],
        )

    def observation_statistics(self) -> BlockStatistics:
        """Every observation's test statistic, p-value and redundancy number: in-fit for the
        observations in :attr:`used`, withheld for the others."""
        d = self.diagnostics()
        return block_statistics(d.residuals, d.measurement_covariances, d.explained_covariances, self.used, d.testable)

    def report(self, indices: Sequence[int]) -> list[PointReport]:
        """Covariance, CE90 and LE90 of the chosen points."""
        out = []
        for j in indices:
            cov = self.point_covariance(int(j))
            out.append(PointReport(int(j), self.points[j].copy(), self.problem.frame.to_geodetic(self.points[j]), cov,
                                   accuracy.ce90(cov[:2, :2]), accuracy.le90(cov[2, 2])))
        return out


@dataclass(frozen=True)
class _Evaluation:
    """All observations at one estimate: residual g - x (pixels), its whitened form and the
    whitened Jacobian blocks (parameters padded to the largest k)."""

    residual: NDArray[np.float64]
    whitened: NDArray[np.float64]
    wb: NDArray[np.float64] | None
    wa: NDArray[np.float64] | None


class _Evaluator:
    """Vectorised evaluation of every observation, prior and control point of a problem."""

    def __init__(self, problem: BundleProblem):
        self.problem = problem
        images = problem.images
        # observations sorted by image: each image's rows are one contiguous slice
        self.order = np.argsort(problem.image_index, kind="stable")
        self.bounds = np.concatenate([[0], np.cumsum(np.bincount(problem.image_index, minlength=len(images)))])
        self.by_image = [self.order[lo:hi] for lo, hi in zip(self.bounds[:-1], self.bounds[1:])]
        self.sorted_points = problem.point_index[self.order]
        self.sorted_measurements = problem.measurements[self.order]
        self.lower = cholesky_2x2(problem.measurement_covariances)
        self.whitener = inverse_lower_2x2(self.lower)
        self.prior_roots = [prior_square_root(img.parameter_covariance) if img.n_parameters else np.zeros((0, 0)) for img in images]
        self.control = [(j, np.linalg.inv(np.linalg.cholesky(cov)), mean) for j, (mean, cov) in problem.control.items()]
        self.k = max(img.n_parameters for img in images)
        self.padded = np.arange(self.k)[None, :] >= np.array([img.n_parameters for img in images])[:, None]
        # An image with neither observations nor a prior is not part of the adjustment: its
        # parameters are held at zero like padded dimensions (unit information, no gradient).
        self.idle = np.array([not len(rows) and not np.any(img.parameter_covariance) for rows, img in zip(self.by_image, images)])
        self.padded |= self.idle[:, None]
        self.layout = Layout(problem.n_points, len(images), self.k, problem.point_index, problem.image_index)
        crs_of: dict[int, object] = {}
        for img in images:
            crs_of.setdefault(id(img.crs), img.crs)
        self.crs_list = list(crs_of.values())
        # sorted positions of the observations in each sensor frame (all of them, usually)
        frame_of = np.array([id(img.crs) for img in images])[problem.image_index[self.order]]
        self.crs_rows = {key: np.flatnonzero(frame_of == key) for key in crs_of}

    def evaluate(self, points: NDArray[np.float64], parameters: list[NDArray[np.float64]], partials: bool) -> _Evaluation:
        """Each point is carried into each sensor frame (and, for partials, its frame Jacobian
        computed) once for all the images that see it; each image is one sensor call on its slice
        of the image-sorted observations."""
        p = self.problem
        frame, m = p.frame, p.n_observations
        ground = np.empty((m, 3))
        for crs in self.crs_list:
            rows = self.crs_rows[id(crs)]
            ground[rows] = frame.to_crs(points, crs)[self.sorted_points[rows]]
        image = np.empty((m, 2))
        b_native = np.empty((m, 2, 3)) if partials else None
        a_sorted = np.zeros((m, 2, self.k)) if partials else None
        for i, (lo, hi) in enumerate(zip(self.bounds[:-1], self.bounds[1:])):
            if lo == hi:
                continue
            sensor = p.images[i]
            if partials:
                projection = sensor.project(ground[lo:hi], parameters[i])
                image[lo:hi] = projection.image
                b_native[lo:hi] = projection.ground_partials
                a_sorted[lo:hi, :, : sensor.n_parameters] = projection.sensor_partials
            else:
                image[lo:hi] = sensor.ground_to_image(ground[lo:hi], parameters[i])
        residual = np.empty((m, 2))
        residual[self.order] = image - self.sorted_measurements
        b = a = None
        if partials:
            b, a = np.empty((m, 2, 3)), np.empty((m, 2, self.k))
            for crs in self.crs_list:
                rows = self.crs_rows[id(crs)]
                b[self.order[rows]] = b_native[rows] @ frame.jacobian_to_crs(points, crs)[self.sorted_points[rows]]
            a[self.order] = a_sorted
        whitened = np.einsum("mij,mj->mi", self.whitener, residual)
        if not np.all(np.isfinite(whitened)):
            raise ConvergenceError("the sensor models returned non-finite image coordinates at the current estimate")
        return _Evaluation(residual, whitened, None if b is None else self.whitener @ b, None if a is None else self.whitener @ a)

    def prior_terms(self, points: NDArray[np.float64], parameters: list[NDArray[np.float64]]):
        """Whitened residuals of the parameter priors, as (image i, square root, residual), and of
        the control points, as (point j, square root, residual): one definition for cost and graph."""
        images = [(i, root, root @ p_i) for i, (root, p_i) in enumerate(zip(self.prior_roots, parameters)) if root.size]
        control = [(j, root, root @ (points[j] - mean)) for j, root, mean in self.control]
        return images, control

    def fit_set(self, active: ArrayLike | None) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
        """(used observations, determined points) for an observation mask (module docstring)."""
        p = self.problem
        if active is None:
            mask = np.ones(p.n_observations, dtype=bool)
        else:
            mask = np.asarray(active)
            if mask.shape != (p.n_observations,) or mask.dtype != bool:
                raise ShapeError(f"the observation mask must be a boolean array of shape ({p.n_observations},)")
        if self.layout.unique_blocks:  # no image measures a point twice: views are counts
            views = np.bincount(p.point_index[mask], minlength=p.n_points)
        else:
            blocks = np.unique(p.point_index[mask].astype(np.int64) * len(p.images) + p.image_index[mask])
            views = np.bincount(blocks // len(p.images), minlength=p.n_points)
        determined = views >= 2
        determined[list(p.control)] = True
        return mask & determined[p.point_index], determined

    def cost(self, evaluation: _Evaluation, used: NDArray[np.bool_], loss: RobustLoss | None,
             points: NDArray[np.float64], parameters: list[NDArray[np.float64]]) -> float:
        """sum 2 rho(s_m) over the fit (s_m^2 without a loss) plus the priors' squares."""
        s2 = np.sum(evaluation.whitened[used] ** 2, axis=1)
        total = float(np.sum(s2)) if loss is None else float(np.sum(2.0 * loss.loss(np.sqrt(s2))))
        images, control = self.prior_terms(points, parameters)
        return total + sum(float(np.sum(r**2)) for _, _, r in images + control)

    def weights(self, evaluation: _Evaluation, used: NDArray[np.bool_], loss: RobustLoss | None) -> NDArray[np.float64]:
        """IRLS weight of every observation: GTSAM's w(s) = rho'(s)/s at the whitened norm, 0 outside the fit."""
        if loss is None:
            return used.astype(float)
        return np.where(used, loss.weights(np.linalg.norm(evaluation.whitened, axis=1)), 0.0)

    def step_in_sigmas(self, evaluation: _Evaluation, used: NDArray[np.bool_], dx: NDArray[np.float64],
                       dp: list[NDArray[np.float64]], points: NDArray[np.float64],
                       parameters: list[NDArray[np.float64]]) -> float:
        """The largest step of any point or image, sqrt(d' H_b d) in the plain information H_b of
        its own block (observations in the fit with Gaussian weights, plus its prior).

        H_b is the block's information with everything else held, not its marginal, so this is at
        least the step in marginal sigmas; Gaussian weights, so a downweighted point still
        measures its step against what its data say."""
        p = self.problem
        b, a = evaluation.wb[used], evaluation.wa[used]
        h_points = sum_by(p.point_index[used], np.einsum("mri,mrj->mij", b, b), p.n_points)
        h_images = sum_by(p.image_index[used], np.einsum("mri,mrj->mij", a, a), len(p.images))
        images, control = self.prior_terms(points, parameters)
        for j, root, _ in control:
            h_points[j] += root.T @ root
        for i, root, _ in images:
            n = root.shape[1]
            h_images[i, :n, :n] += root.T @ root
        padded = np.zeros((len(p.images), self.k))
        for i, d in enumerate(dp):
            padded[i, : len(d)] = d
        steps = np.concatenate([np.einsum("pi,pij,pj->p", dx, h_points, dx), np.einsum("ik,ikl,il->i", padded, h_images, padded)])
        return float(np.sqrt(max(float(steps.max(initial=0.0)), 0.0)))

    def ridge_points(self, evaluation: _Evaluation, used: NDArray[np.bool_], determined: NDArray[np.bool_],
                     loss: RobustLoss, points: NDArray[np.float64], parameters: list[NDArray[np.float64]]) -> int:
        """How many points are not at a minimum of the robust cost with the images held: their
        3x3 Hessian sum B' [w (I - u u') + rho''(s) u u'] B (u the unit whitened residual; IRLS
        keeps only w) has a negative eigenvalue -- e.g. a twice-seen point balanced between two
        views that disagree, where the Cauchy cost has a ridge."""
        p = self.problem
        e, b = evaluation.whitened[used], evaluation.wb[used]
        s = np.linalg.norm(e, axis=1)
        u = e / np.maximum(s, np.finfo(float).tiny)[:, None]
        uu = u[:, :, None] * u[:, None, :]
        w = loss.weights(s)[:, None, None]
        curvature = w * (np.eye(2) - uu) + loss.curvature(s)[:, None, None] * uu
        hessian = sum_by(p.point_index[used], np.transpose(b, (0, 2, 1)) @ curvature @ b, p.n_points)
        for j, root, _ in self.prior_terms(points, parameters)[1]:
            hessian[j] += root.T @ root
        eigenvalues = np.linalg.eigvalsh(hessian[determined])
        return int(np.sum(eigenvalues[:, 0] < -1e-9 * np.abs(eigenvalues[:, -1])))

    def normal_equations(self, evaluation: _Evaluation, weights: NDArray[np.float64], determined: NDArray[np.bool_],
                         points: NDArray[np.float64], parameters: list[NDArray[np.float64]]) -> NormalEquations:
        images, control = self.prior_terms(points, parameters)
        normal = NormalEquations.assemble(self.layout, evaluation.wb, evaluation.wa, evaluation.whitened, weights,
                                          control, images, self.padded)
        normal.h_pp[~determined] = np.eye(3)  # held fixed: a zero step, coupled to nothing
        normal.g_p[~determined] = 0.0
        return normal

    def factor_graph(self, evaluation: _Evaluation, weights: NDArray[np.float64], determined: NDArray[np.bool_],
                     points, parameters, damping: float, diagonal) -> gtsam.GaussianFactorGraph:
        """The reference route: the linearised problem as one two-key JacobianFactor per observation
        (rows scaled by sqrt(w), as GTSAM's Robust noise model whitens them), the priors, and
        Marquardt's damping lambda diag(J'J)."""
        p = self.problem
        graph = gtsam.GaussianFactorGraph()
        unit = gtsam.noiseModel.Unit.Create(2)
        root_w = np.sqrt(weights)
        for i, rows in enumerate(self.by_image):
            k_i = p.images[i].n_parameters
            for row in rows:
                if weights[row] == 0.0:
                    continue
                pk = ground_key(int(p.point_index[row]))
                wb, e = root_w[row] * evaluation.wb[row], -root_w[row] * evaluation.whitened[row]
                if k_i == 0:
                    graph.add(gtsam.JacobianFactor(pk, wb, e, unit))
                else:
                    graph.add(gtsam.JacobianFactor(pk, wb, parameter_key(i), root_w[row] * evaluation.wa[row, :, :k_i], e, unit))
        images, control = self.prior_terms(points, parameters)
        for i, root, r in images:
            graph.add(gtsam.JacobianFactor(parameter_key(i), root, -r, gtsam.noiseModel.Unit.Create(len(root))))
        for j, root, r in control:
            graph.add(gtsam.JacobianFactor(ground_key(j), root, -r, gtsam.noiseModel.Unit.Create(3)))
        for j in np.flatnonzero(~determined):
            graph.add(gtsam.JacobianFactor(ground_key(int(j)), np.eye(3), np.zeros(3), gtsam.noiseModel.Unit.Create(3)))
        if damping > 0:
            d_p, d_c = diagonal
            for j in range(p.n_points):
                d = np.sqrt(damping * np.maximum(d_p[j], 1e-12))
                graph.add(gtsam.JacobianFactor(ground_key(j), np.diag(d), np.zeros(3), gtsam.noiseModel.Unit.Create(3)))
            for i, img in enumerate(p.images):
                if img.n_parameters:
                    d = np.sqrt(damping * np.maximum(d_c[i, : img.n_parameters], 1e-12))
                    graph.add(gtsam.JacobianFactor(parameter_key(i), np.diag(d), np.zeros(len(d)), gtsam.noiseModel.Unit.Create(len(d))))
        return graph


class _CovarianceEngine:
    """Covariances of one solution from plain Gaussian weights on the observations in the fit.

    ``schur``: :class:`~gtsam_mig.estimation.schur.ReducedSystem` of the undamped normal equations, all
    covariances in one vectorised pass (cached); ``factors``: ``gtsam.Marginals`` of the
    per-observation linear graph, queried key by key (the reference)."""

    def __init__(self, evaluator: _Evaluator, evaluation: _Evaluation, used, determined, points, parameters, method: str):
        self.evaluator, self.evaluation, self.determined, self.method = evaluator, evaluation, determined, method
        weights = used.astype(float)
        if method == "schur":
            self.reduced = evaluator.normal_equations(evaluation, weights, determined, points, parameters).eliminate()
        else:
            graph = evaluator.factor_graph(evaluation, weights, determined, points, parameters, 0.0, None)
            zeros = gtsam.VectorValues()
            for j in range(evaluator.problem.n_points):
                zeros.insert(ground_key(j), np.zeros(3))
            for i, img in enumerate(evaluator.problem.images):
                if img.n_parameters:
                    zeros.insert(parameter_key(i), np.zeros(img.n_parameters))
            self.marginals = gtsam.Marginals(graph, zeros)
        self._points: NDArray[np.float64] | None = None
        self._q: NDArray[np.float64] | None = None

    def _cross(self) -> NDArray[np.float64]:
        if self._q is None:
            self._q = self.reduced.cross_products()
        return self._q

    def points(self) -> NDArray[np.float64]:
        if self.method != "schur":
            return np.array([self.point(j) if self.determined[j] else np.full((3, 3), np.nan) for j in range(len(self.determined))])
        if self._points is None:
            r, lay = self.reduced, self.reduced.layout
            zcz = sum_by(lay.point_index, self._cross() @ np.swapaxes(r.t, 1, 2), lay.n_points)
            inner = np.eye(3) + zcz
            cov = np.swapaxes(r.l_inv, 1, 2) @ inner @ r.l_inv
            cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
            cov[~self.determined] = np.nan
            self._points = cov
        return self._points

    def point(self, j: int) -> NDArray[np.float64]:
        if self.method != "schur":
            return self.marginals.marginalCovariance(ground_key(j))
        return self.points()[j].copy()

    def parameter(self, i: int) -> NDArray[np.float64]:
        k_i = self.evaluator.problem.images[i].n_parameters
        if self.evaluator.idle[i]:
            return np.full((k_i, k_i), np.nan)
        if self.method != "schur":
            return self.marginals.marginalCovariance(parameter_key(i)) if k_i else np.zeros((0, 0))
        k = self.evaluator.k
        c = self.reduced.parameter_covariance()
        return c[i * k : i * k + k_i, i * k : i * k + k_i].copy()

    def parameters(self) -> list[NDArray[np.float64]]:
        return [self.parameter(i) for i in range(len(self.evaluator.problem.images))]

    def joint_blocks(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Per observation (point j, image i): cov(X_j) (M,3,3), cov(X_j, p_i) (M,3,k), cov(p_i) (M,k,k)."""
        ev, lay = self.evaluator, self.evaluator.layout
        m, k = len(lay.point_index), lay.k
        if self.method == "schur":
            c_pp = np.nan_to_num(self.points())[lay.point_index]
            c_xp = -np.swapaxes(self.reduced.l_inv[lay.point_index], 1, 2) @ self._cross()
            c = self.reduced.parameter_covariance().reshape(lay.n_images, k, lay.n_images, k)
            c_images = c[np.arange(lay.n_images), :, np.arange(lay.n_images), :]
            return c_pp, c_xp, c_images[lay.image_index]
        c_pp, c_xp, c_ii = np.zeros((m, 3, 3)), np.zeros((m, 3, k)), np.zeros((m, k, k))
        for row in range(m):
            j, i = int(lay.point_index[row]), int(lay.image_index[row])
            if not self.determined[j]:
                continue
            k_i = ev.problem.images[i].n_parameters
            if k_i == 0:
                c_pp[row] = self.marginals.marginalCovariance(ground_key(j))
                continue
            joint = self.marginals.jointMarginalCovariance(gtsam.KeyVector([ground_key(j), parameter_key(i)]))
            c_pp[row] = joint.at(ground_key(j), ground_key(j))
            c_xp[row, :, :k_i] = joint.at(ground_key(j), parameter_key(i))
            c_ii[row, :k_i, :k_i] = joint.at(parameter_key(i), parameter_key(i))
        return c_pp, c_xp, c_ii

    def explained(self) -> NDArray[np.float64]:
        """J C_x J' of every observation in pixels^2, from the (X_j, p_i) joint block only."""
        c_pp, c_xp, c_ii = self.joint_blocks()
        wb, wa = self.evaluation.wb, self.evaluation.wa
        cross = wb @ c_xp @ np.swapaxes(wa, 1, 2)
        white = wb @ c_pp @ np.swapaxes(wb, 1, 2) + cross + np.swapaxes(cross, 1, 2) + wa @ c_ii @ np.swapaxes(wa, 1, 2)
        lower = self.evaluator.lower
        explained = lower @ white @ np.swapaxes(lower, 1, 2)
        explained[~self.determined[self.evaluator.problem.point_index]] = 0.0
        return 0.5 * (explained + np.swapaxes(explained, 1, 2))


Method = Literal["schur", "factors"]


#: A robust (IRLS) solve has converged when no point or image moves by more than this many of its
#: sigmas in one iteration (:meth:`_Evaluator.step_in_sigmas`); see :func:`solve_bundle`.
STEP_TOLERANCE = 1e-2


def solve_bundle(
    problem: BundleProblem,
    max_iterations: int = 50,
    relative_tolerance: float = 1e-10,
    initial_damping: float = 1e-4,
    *,
    loss: RobustLoss | str | None = None,
    step_tolerance: float = STEP_TOLERANCE,
    active: ArrayLike | None = None,
    initial: tuple[ArrayLike, Sequence[ArrayLike]] | None = None,
    method: Method = "schur",
    progress: Progress | None = None,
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
    of 2-5 sigma); :func:`adjust_rejecting_outliers` uses it only to point at suspects, which
    its plain fit then decides (``tests/test_bundle_robust.py``), and allows it
    :data:`ROBUST_MAX_ITERATIONS` (the full triplet's first pass needs 93, over the default 50).

    Raises
    ------
    ConvergenceError
        When the iteration produces non-finite values.
    InputError
        For a negative or non-finite `step_tolerance`.
    DegenerateGeometryError
        When a point or an image parameter is not determined.
    """
    if method not in ("schur", "factors"):
        raise InputError(f"method must be 'schur' or 'factors', got {method!r}")
    if not (np.isfinite(step_tolerance) and step_tolerance >= 0):
        raise InputError(f"step_tolerance must be a finite number of sigmas >= 0, got {step_tolerance!r}")
    with blas_threads(0):  # one BLAS thread but for the large products (schur.blas_threads)
        return _solve_bundle(problem, max_iterations, relative_tolerance, initial_damping, as_loss(loss), active,
                             initial, method, progress, float(step_tolerance))


def _solve_bundle(problem, max_iterations, relative_tolerance, initial_damping, robust, active, initial, method,
                  progress, step_tolerance) -> BundleSolution:
    ev = _Evaluator(problem)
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
            new_evaluation = ev.evaluate(new_points, new_parameters, partials=True)
            new_cost = ev.cost(new_evaluation, used, robust, new_points, new_parameters)
            if new_cost <= cost * (1 + 1e-12) or new_cost - cost <= relative_tolerance * cost or damping > 1e12:
                break
            damping *= 10.0
        if new_cost > cost * (1 + 1e-12):
            if new_cost - cost <= relative_tolerance * cost:  # at the rounding floor of the cost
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
    chi_square = ev.cost(evaluation, used, None, points, parameters)
    engine = _CovarianceEngine(ev, evaluation, used, determined, points, parameters, method)
    return BundleSolution(problem, points, parameters, iterations, converged, reason, chi_square, used, determined, engine)


def build_graph(
    problem: BundleProblem,
    point_keys: Sequence[int] | None = None,
    image_keys: Sequence[int] | None = None,
    *,
    loss: RobustLoss | str | None = None,
    active: ArrayLike | None = None,
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The problem as ordinary GTSAM nonlinear factors with the caller's keys (default g_j, p_i).

    One explicit-parameter factor per observation (noise C_m; robust with `loss`, threshold in
    sigmas; only the `active` ones when a mask is given), then one parameter prior per image with
    a prior and one ``PriorFactorPoint3`` per control point; Values at the initial guesses. The
    observation factors come first, so factor index m is observation m when no mask is given.
    """
    pk = [ground_key(j) for j in range(problem.n_points)] if point_keys is None else list(point_keys)
    ik = [parameter_key(i) for i in range(len(problem.images))] if image_keys is None else list(image_keys)
    rows = np.arange(problem.n_observations) if active is None else np.flatnonzero(np.asarray(active, dtype=bool))
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for j, x in enumerate(problem.initial_points):
        values.insertPoint3(pk[j], x)
    for row in rows:
        i, j = int(problem.image_index[row]), int(problem.point_index[row])
        obs = ImageObservation(problem.images[i], problem.measurements[row], problem.measurement_covariances[row])
        graph.add(explicit_projection_factor(obs, problem.frame, pk[j], ik[i], loss=loss))
    for i, img in enumerate(problem.images):
        if img.n_parameters:
            values.insert(ik[i], np.zeros(img.n_parameters))
            if np.any(img.parameter_covariance):
                graph.add(sensor_parameter_prior(img, ik[i]))
    for j, (mean, cov) in problem.control.items():
        graph.add(gtsam.PriorFactorPoint3(pk[j], mean, gtsam.noiseModel.Gaussian.Covariance(cov)))
    return graph, values


def solve_incremental(problem: BundleProblem, order: ArrayLike | None = None, relinearize_threshold: float = 0.01,
                      progress: Progress | None = None) -> tuple[NDArray[np.float64], gtsam.ISAM2]:
    """ISAM2, adding the images one at a time (`order`, default 0..n-1; `progress` is called
    after each image's update).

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
    for added, i in enumerate(order, start=1):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        img = problem.images[i]
        observed = bool(np.any(problem.image_index == i))
        if img.n_parameters and (observed or np.any(img.parameter_covariance)):  # else: not part of the adjustment
            values.insert(parameter_key(int(i)), np.zeros(img.n_parameters))
            if np.any(img.parameter_covariance):
                graph.add(sensor_parameter_prior(img, parameter_key(int(i))))
        for row in np.flatnonzero(problem.image_index == i):
            j = int(problem.point_index[row])
            pending.setdefault(j, []).append(int(row))
            ready = entered[j] or j in problem.control or len({int(problem.image_index[r]) for r in pending[j]}) >= 2
            if not ready:
                continue
            if not entered[j]:
                values.insertPoint3(ground_key(j), problem.initial_points[j])
                if j in problem.control:
                    mean, cov = problem.control[j]
                    graph.add(gtsam.PriorFactorPoint3(ground_key(j), mean, gtsam.noiseModel.Gaussian.Covariance(cov)))
                entered[j] = True
            for r in pending.pop(j):
                k = int(problem.image_index[r])
                obs = ImageObservation(problem.images[k], problem.measurements[r], problem.measurement_covariances[r])
                graph.add(explicit_projection_factor(obs, problem.frame, ground_key(j), parameter_key(k)))
        try:
            isam.update(graph, values)
        except RuntimeError as exc:
            raise GaugeError(
                f"ISAM2 could not add image {int(i)}: the images added so far do not yet determine their parameters "
                "and points (e.g. a parameter without a prior, seen with no control point). Add first the images whose "
                f"priors or control points fix the datum (order=), or use solve_bundle. GTSAM: {str(exc).strip().splitlines()[0]}"
            ) from exc
        if progress is not None:
            progress(added, len(order), f"image {int(i)}")
    for _ in range(3):
        isam.update()
    estimate = isam.calculateEstimate()
    points = np.array([estimate.atPoint3(ground_key(j)) if entered[j] else problem.initial_points[j] for j in range(problem.n_points)])
    return points, isam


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
    """

    solution: BundleSolution
    inlier: NDArray[np.bool_]
    statistics: BlockStatistics
    rejected: list[Rejection]
    passes: list[PassReport]
    loss: RobustLoss | None
    alpha: float

    @property
    def rejected_indices(self) -> list[int]:
        return [r.index for r in self.rejected]

    def to_dict(self) -> dict:
        """A JSON-ready summary."""
        s, sol = self.statistics, self.solution
        return {
            "loss": None if self.loss is None else {"kind": self.loss.kind, "threshold": self.loss.threshold},
            "alpha": self.alpha,
            "observations": int(len(self.inlier)),
            "inliers": int(self.inlier.sum()),
            "rejected": [{"index": r.index, "statistic": r.statistic, "p_value": r.p_value, "redundancy": r.redundancy}
                         for r in self.rejected],
            "passes": [p.to_dict() for p in self.passes],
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
    rejected: list[Rejection] = []
    reports: list[PassReport] = []
    plain: BundleSolution | None = None
    for number in range(1, int(passes) + 1):
        start = None if plain is None else (plain.points, plain.parameters)
        fitted = solve_bundle(problem, loss=robust, active=inlier, initial=start, max_iterations=ROBUST_MAX_ITERATIONS)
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
        if cleared:  # suspects of the robust fit that the plain fit does not reject go back in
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
    return RobustBundleResult(plain, inlier, plain.observation_statistics(), rejected, reports, robust, alpha)

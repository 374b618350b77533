"""The bundle adjustment problem: images, ground points, measurements, control, and its datum.

:class:`BundleProblem` checks what it is given (shapes, finite values, symmetric positive
definite covariances, no repeated observation, two views per tie point) and refuses a problem
whose datum is free by the rank of its reduced normal matrix at the start (:func:`_check_datum`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.sparse
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.estimation.bundle.schur import distinct
from gtsam_mig.factors import prior_square_root
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.geometry.correlation import DIAGONAL_RTOL, JointParameterCovariance
from gtsam_mig.geometry.observations import cholesky_2x2, inverse_lower_2x2
from gtsam_mig.plumbing.errors import (
    CovarianceError,
    DegenerateGeometryError,
    GaugeError,
    InputError,
    NonFiniteError,
    ShapeError,
)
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


def _check_correlation(problem: BundleProblem) -> None:
    """Refuse a joint prior that is not over these images: another count, or a diagonal block that
    is not the image's own C_p (the per-image priors and the datum check read those)."""
    joint = problem.parameter_correlation
    if joint is None:
        return
    if not isinstance(joint, JointParameterCovariance):
        raise InputError(f"parameter_correlation must be a JointParameterCovariance, got {type(joint).__name__}")
    if len(joint) != len(problem.images):
        raise ShapeError(f"the joint parameter covariance has {len(joint)} images, the bundle {len(problem.images)}")
    for i, (img, block) in enumerate(zip(problem.images, joint.covariances)):
        own = np.asarray(img.parameter_covariance, dtype=float)
        scale = float(np.abs(own).max(initial=0.0))
        if own.shape != block.shape or not np.allclose(block, own, rtol=DIAGONAL_RTOL, atol=DIAGONAL_RTOL * scale):
            raise CovarianceError(
                f"image {i} ({joint.image_ids[i] or '?'}): the joint covariance's diagonal block is not the image's own C_p"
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
    by_image = np.argsort(problem.image_index, kind="stable")  # the rows of image i: one slice (not N scans of M)
    bounds = np.searchsorted(problem.image_index[by_image], np.arange(len(problem.images) + 1))
    for i in np.flatnonzero(observed):
        img, rows = problem.images[i], by_image[bounds[i] : bounds[i + 1]]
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
        rows = by_image[bounds[i] : bounds[i + 1]]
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
    parameter_correlation : JointParameterCovariance, optional
        The joint prior C_p of the images' parameter corrections (images of one pass or one
        sensor sharing their errors, :mod:`gtsam_mig.geometry.correlation`): one prior
        (p_i)_(i in group) ~ N(0, C_p,group) per correlated group replaces that group's per-image
        priors; its diagonal blocks must be the images' own C_p,i. Its information enters the
        reduced camera system as off-diagonal image blocks (:mod:`.schur`). None: independent images.
    """

    images: list[SensorModel]
    frame: LocalFrame
    image_index: NDArray[np.intp]
    point_index: NDArray[np.intp]
    measurements: NDArray[np.float64]
    measurement_covariances: NDArray[np.float64]
    initial_points: NDArray[np.float64]
    control: dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]] = field(default_factory=dict)
    parameter_correlation: JointParameterCovariance | None = None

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
        n_images = len(self.images)
        views = np.bincount(distinct(self.point_index.astype(np.int64) * n_images + self.image_index) // n_images,
                            minlength=n_points)
        lonely = [j for j in np.flatnonzero(views < 2) if j not in self.control]
        if lonely:
            raise InputError(
                f"tie point {lonely[0]} is seen by {views[lonely[0]]} image(s): a tie point needs two views "
                f"({len(lonely)} such points; drop them or give them a control prior)"
            )
        _check_correlation(self)
        _check_datum(self)

    @property
    def n_points(self) -> int:
        return len(self.initial_points)

    @property
    def n_observations(self) -> int:
        return len(self.image_index)

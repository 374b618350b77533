"""Every observation, prior and control point of a bundle problem evaluated at once.

:class:`_Evaluator` carries each ground point into each sensor frame once and calls each
sensor once on its image-sorted observations; it whitens the residuals and the Jacobian blocks
(W^1/2 (g - x), W^1/2 B, W^1/2 A), and gives the cost, the IRLS weights of a robust loss, the
normal equations of the point-block Schur complement (:mod:`gtsam_mig.estimation.bundle.schur`)
and, for the reference route, the same linearisation as one GTSAM JacobianFactor per observation.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.estimation.bundle.problem import BundleProblem
from gtsam_mig.estimation.bundle.schur import ROW_CHUNK, Layout, NormalEquations, blas_threads, distinct, sum_by
from gtsam_mig.factors import joint_parameter_prior, prior_square_root
from gtsam_mig.factors.keys import ground_key, parameter_key
from gtsam_mig.factors.losses import RobustLoss
from gtsam_mig.geometry.observations import cholesky_2x2, inverse_lower_2x2
from gtsam_mig.plumbing import stacked
from gtsam_mig.plumbing.errors import ConvergenceError, ShapeError
from gtsam_mig.plumbing.heap import retained_heap

#: From this many observations the solver's per-observation arrays (72 bytes an observation for a
#: 3x3 block) outgrow glibc's largest mmap threshold (32 MB) and are kept in the heap across
#: iterations (:func:`gtsam_mig.plumbing.heap.retained_heap`); below, glibc keeps them there itself.
RETAINED_HEAP_MIN_OBSERVATIONS = 400_000


@contextmanager
def vectorised_passes(problem: BundleProblem) -> Iterator[None]:
    """How the solver's passes over every observation run (its iterations and the covariance
    passes): one BLAS thread but for the large products (:func:`~.schur.blas_threads`: its products
    are tiny and many, woken threads only spin), and from :data:`RETAINED_HEAP_MIN_OBSERVATIONS`
    large temporaries reusing the heap's pages instead of fresh, kernel-zeroed ones."""
    with blas_threads(0), retained_heap(problem.n_observations >= RETAINED_HEAP_MIN_OBSERVATIONS):
        yield


@dataclass(frozen=True)
class _Evaluation:
    """All observations at one estimate: residual g - x (pixels), its whitened form and the
    whitened Jacobian blocks (parameters padded to the largest k)."""

    residual: NDArray[np.float64]
    whitened: NDArray[np.float64]
    wb: NDArray[np.float64] | None
    wa: NDArray[np.float64] | None


def observation_mask(active: ArrayLike | None, m: int) -> NDArray[np.bool_]:
    """The (m,) boolean mask of the observations in the fit (None: all)."""
    if active is None:
        return np.ones(m, dtype=bool)
    mask = np.asarray(active)
    if mask.shape != (m,) or mask.dtype != bool:
        raise ShapeError(f"the observation mask must be a boolean array of shape ({m},)")
    return mask


class _Evaluator:
    """Vectorised evaluation of every observation, prior and control point of a problem."""

    def __init__(self, problem: BundleProblem, point_labels: NDArray[np.intp] | None = None):
        self.problem = problem
        images = problem.images
        # observations sorted by image: each image's rows are one contiguous slice
        self.order = np.argsort(problem.image_index, kind="stable")
        self.image_ordered = bool(np.all(np.diff(problem.image_index) >= 0))  # order is the identity
        self.bounds = np.concatenate([[0], np.cumsum(np.bincount(problem.image_index, minlength=len(images)))])
        self.by_image = [self.order[lo:hi] for lo, hi in zip(self.bounds[:-1], self.bounds[1:])]
        self.sorted_points = problem.point_index if self.image_ordered else problem.point_index[self.order]
        self.sorted_measurements = problem.measurements if self.image_ordered else problem.measurements[self.order]
        self.whitener = inverse_lower_2x2(cholesky_2x2(problem.measurement_covariances))
        self.prior_roots = [prior_square_root(img.parameter_covariance) if img.n_parameters else np.zeros((0, 0)) for img in images]
        # correlated groups: one joint prior each (rows R, R'R = C_p,group^+), replacing their members' own
        joint = problem.parameter_correlation
        self.joint_priors = [(g.images, g.offsets, prior_square_root(g.matrix)) for g in (joint.groups if joint else ())]
        pairs = []
        for members, _, _ in self.joint_priors:
            for i in members:
                self.prior_roots[i] = np.zeros((0, images[i].n_parameters))
            a, b = np.triu_indices(len(members), 1)
            pairs.append(members[a].astype(np.int64) * len(images) + members[b])
        self.control = [(j, np.linalg.inv(np.linalg.cholesky(cov)), mean) for j, (mean, cov) in problem.control.items()]
        self.k = max(img.n_parameters for img in images)
        self.padded = np.arange(self.k)[None, :] >= np.array([img.n_parameters for img in images])[:, None]
        # An image with neither observations nor a prior is not part of the adjustment: its
        # parameters are held at zero like padded dimensions (unit information, no gradient).
        self.idle = np.array([not len(rows) and not np.any(img.parameter_covariance) for rows, img in zip(self.by_image, images)])
        self.padded |= self.idle[:, None]
        self.layout = Layout(problem.n_points, len(images), self.k, problem.point_index, problem.image_index,
                             np.concatenate(pairs) if pairs else np.zeros(0, dtype=np.int64), point_labels)
        crs_of: dict[int, object] = {}
        for img in images:
            crs_of.setdefault(id(img.crs), img.crs)
        self.crs_list = list(crs_of.values())
        # sorted positions of the observations in each sensor frame (all of them, usually)
        frame_of = np.array([id(img.crs) for img in images])[problem.image_index[self.order]]
        rows_of = {key: np.flatnonzero(frame_of == key) for key in crs_of}
        # one frame (the usual case): a slice, so that the per-frame gathers below are views
        self.crs_rows = {key: slice(None) if len(rows) == len(frame_of) else rows for key, rows in rows_of.items()}

    @property
    def lower(self) -> NDArray[np.float64]:
        """L with L L' = C_m for every observation (M, 2, 2), made when asked: the covariance passes
        need it once, the iterations never (32 bytes an observation not kept)."""
        return cholesky_2x2(self.problem.measurement_covariances)

    def evaluate(self, points: NDArray[np.float64], parameters: list[NDArray[np.float64]], partials: bool) -> _Evaluation:
        """Each point is carried into each sensor frame (and, for partials, its frame Jacobian
        computed) once for all the images that see it; each image is one sensor call on its slice
        of the image-sorted observations."""
        p = self.problem
        frame, m = p.frame, p.n_observations
        native = {id(crs): frame.to_crs(points, crs) for crs in self.crs_list}
        image = np.empty((m, 2))
        b_native = np.empty((m, 2, 3)) if partials else None
        a_sorted = np.zeros((m, 2, self.k)) if partials else None
        for i, (lo, hi) in enumerate(zip(self.bounds[:-1], self.bounds[1:])):
            if lo == hi:
                continue
            sensor = p.images[i]
            ground = native[id(sensor.crs)][self.sorted_points[lo:hi]]
            if partials:
                projection = sensor.project(ground, parameters[i])
                image[lo:hi] = projection.image
                b_native[lo:hi] = projection.ground_partials
                a_sorted[lo:hi, :, : sensor.n_parameters] = projection.sensor_partials
            else:
                image[lo:hi] = sensor.ground_to_image(ground, parameters[i])
        # Large blocks: every fresh (M, ...) array costs the kernel zeroing its pages, so the
        # buffers the sensors filled take the products (observations already in image order, as
        # in a renumbered problem, :mod:`.renumbering`: no scatter either).
        if self.image_ordered:
            residual = np.subtract(image, self.sorted_measurements, out=image)
        else:
            residual = np.empty((m, 2))
            residual[self.order] = np.subtract(image, self.sorted_measurements, out=image)
        wb = wa = None
        if partials:
            # the chain rule in the caller's observation order: the frame Jacobians are gathered by
            # point in that order (usually grouped by point: sequential), not in the image order
            if self.image_ordered:
                wb, wa = b_native, a_sorted
            else:
                wb, wa = np.empty((m, 2, 3)), np.empty((m, 2, self.k))
                wb[self.order], wa[self.order] = b_native, a_sorted
                del b_native, a_sorted
            jacobians = {id(crs): frame.jacobian_to_crs(points, crs) for crs in self.crs_list}
            if len(self.crs_list) > 1:  # each frame's rows through their own Jacobians, then whitened below
                for crs in self.crs_list:
                    original = self.order[self.crs_rows[id(crs)]]
                    wb[original] = wb[original] @ jacobians[id(crs)][p.point_index[original]]
            # in place, a pass of rows at a time (:data:`~.schur.ROW_CHUNK`)
            single = jacobians[id(self.crs_list[0])] if len(self.crs_list) == 1 else None
            for lo in range(0, m, ROW_CHUNK):
                rows = slice(lo, lo + ROW_CHUNK)
                chained = wb[rows].copy() if single is None else stacked.matmul(wb[rows], single[p.point_index[rows]])
                stacked.matmul(self.whitener[rows], chained, out=wb[rows])
                wa[rows] = stacked.matmul(self.whitener[rows], wa[rows])
        whitened = np.einsum("mij,mj->mi", self.whitener, residual)
        if not np.all(np.isfinite(whitened)):
            raise ConvergenceError("the sensor models returned non-finite image coordinates at the current estimate")
        return _Evaluation(residual, whitened, wb, wa)

    def prior_terms(self, points: NDArray[np.float64], parameters: list[NDArray[np.float64]]):
        """Whitened residuals of the parameter priors, as (image i, square root, residual), and of
        the control points, as (point j, square root, residual): one definition for cost and graph."""
        images = [(i, root, root @ p_i) for i, (root, p_i) in enumerate(zip(self.prior_roots, parameters)) if root.size]
        control = [(j, root, root @ (points[j] - mean)) for j, root, mean in self.control]
        return images, control

    def joint_terms(self, parameters: list[NDArray[np.float64]]):
        """Whitened residuals of the correlated groups' joint priors, as (images, offsets, R, R p_group)."""
        return [(images, offsets, root, root @ np.concatenate([parameters[i] for i in images]))
                for images, offsets, root in self.joint_priors]

    def fit_set(self, active: ArrayLike | None) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
        """(used observations, determined points) for an observation mask: a point left with fewer than
        two views in the fit, and no control, is not determined (held at its start)."""
        p = self.problem
        mask = observation_mask(active, p.n_observations)
        if self.layout.unique_blocks:  # no image measures a point twice: views are counts
            views = np.bincount(p.point_index[mask], minlength=p.n_points)
        else:
            blocks = distinct(p.point_index[mask].astype(np.int64) * len(p.images) + p.image_index[mask])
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
        joint = sum(float(np.sum(r**2)) for *_, r in self.joint_terms(parameters))
        return total + joint + sum(float(np.sum(r**2)) for _, _, r in images + control)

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
        for members, offsets, root, _ in self.joint_terms(parameters):  # each image's block, the others held
            information = root.T @ root
            for a, i in enumerate(members):
                n = offsets[a + 1] - offsets[a]
                h_images[i, :n, :n] += information[offsets[a] : offsets[a + 1], offsets[a] : offsets[a + 1]]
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
                                          control, images, self.padded, self.joint_terms(parameters))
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
        if p.parameter_correlation is not None:  # GTSAM's own linearisation of the joint prior factor
            at = gtsam.Values()
            for g, group in enumerate(p.parameter_correlation.groups):
                keys = [parameter_key(int(i)) for i in group.images]
                for key, i in zip(keys, group.images):  # groups are disjoint: each key once
                    at.insert(key, parameters[i])
                graph.add(joint_parameter_prior(p.parameter_correlation, g, keys).linearize(at))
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

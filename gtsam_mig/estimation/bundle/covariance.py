"""Every covariance of a bundle solution, from plain Gaussian weights on the observations in the fit.

C_pp = H_pp^-1 + H_pp^-1 H_pc C_cc H_cp H_pp^-1 for the points and C_cc, the inverse of the
reduced camera system, for the images, in one vectorised pass (only the blocks of C_cc of images
that share a point are needed: on the banded route only those are computed, :mod:`.banded`); or, for the reference route,
``gtsam.Marginals`` of the per-observation linear graph. The joint (X_j, p_i) blocks give each
observation's explained covariance J C_x J' for data snooping.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TypeVar

import gtsam
import numpy as np
from numpy.typing import NDArray

from gtsam_mig.estimation.bundle.evaluation import _Evaluation, _Evaluator, vectorised_passes
from gtsam_mig.estimation.bundle.schur import sum_by
from gtsam_mig.factors.keys import ground_key, parameter_key
from gtsam_mig.plumbing import stacked
from gtsam_mig.plumbing.errors import CovarianceError, InputError

_R = TypeVar("_R")


def _sandwich(left: NDArray[np.float64], middle: NDArray[np.float64], right: NDArray[np.float64]) -> NDArray[np.float64]:
    """left @ middle @ right of stacks, entry by entry (:mod:`gtsam_mig.plumbing.stacked`)."""
    return stacked.matmul(stacked.matmul(left, middle), right)


def _vectorised_pass(method: Callable[..., _R]) -> Callable[..., _R]:
    """Run a pass over every observation as :func:`~gtsam_mig.estimation.bundle.solve_bundle` runs
    its iterations (:func:`~.evaluation.vectorised_passes`)."""

    @functools.wraps(method)
    def wrapped(self, *args, **kwargs) -> _R:
        with vectorised_passes(self.evaluator.problem):
            return method(self, *args, **kwargs)

    return wrapped


class _CovarianceEngine:
    """Covariances of one solution from plain Gaussian weights on the observations in the fit.

    ``schur``: :class:`~gtsam_mig.estimation.bundle.schur.ReducedSystem` of the undamped normal equations, all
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

    @_vectorised_pass
    def points(self) -> NDArray[np.float64]:
        if self.method != "schur":
            return np.array([self.point(j) if self.determined[j] else np.full((3, 3), np.nan) for j in range(len(self.determined))])
        if self._points is None:
            r, lay = self.reduced, self.reduced.layout
            zcz = sum_by(lay.point_index, stacked.matmul(self._cross(), np.swapaxes(r.t, 1, 2)), lay.n_points)
            inner = np.eye(3) + zcz
            cov = stacked.matmul(stacked.matmul(np.swapaxes(r.l_inv, 1, 2), inner), r.l_inv)
            cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
            cov[~self.determined] = np.nan
            self._points = cov
        return self._points

    def point_pair(self, j: int, k: int) -> NDArray[np.float64]:
        """cov(X_j, X_k) (3, 3): delta_jk H_jj^-1 + H_jj^-1 H_jc C_cc H_ck H_kk^-1
        = L_j^-T (delta_jk I + Z_j C_cc Z_k') L_k^-1, with Z_j C_cc Z_k' = sum over the views m of j
        and m' of k of T_m C_cc[i_m, i_m'] T_m'' (:mod:`.schur`); the factors route: GTSAM's joint marginal.

        Raises
        ------
        CovarianceError
            The route holds no C_cc block between an image of j and one of k (banded: pairs
            outside the band).
        """
        if self.method != "schur":
            joint = self.marginals.jointMarginalCovariance(gtsam.KeyVector([ground_key(j), ground_key(k)]))
            return joint.at(ground_key(j), ground_key(k))
        r, lay = self.reduced, self.reduced.layout
        inner = np.eye(3) if j == k else np.zeros((3, 3))
        if lay.k:
            views_j = lay.order[lay.starts[j] : lay.starts[j] + lay.counts[j]]
            views_k = lay.order[lay.starts[k] : lay.starts[k] + lay.counts[k]]
            images_j, images_k = lay.image_index[views_j], lay.image_index[views_k]
            try:
                blocks = r.image_covariances(np.repeat(images_j, len(views_k)), np.tile(images_k, len(views_j)))
            except InputError as exc:
                raise CovarianceError(
                    f"points {lay.label(j)} and {lay.label(k)}: the banded route of the reduced camera system holds C_cc only between images "
                    f"within its band, and images {sorted(set(images_j.tolist()))} and {sorted(set(images_k.tolist()))} "
                    "are not all within it; their joint covariance needs the dense C_cc (a smaller block, or "
                    "method='factors')"
                ) from exc
            blocks = blocks.reshape(len(views_j), len(views_k), lay.k, lay.k)
            inner = inner + np.einsum("atk,abkl,bsl->ts", r.t[views_j], blocks, r.t[views_k])
        return r.l_inv[j].T @ inner @ r.l_inv[k]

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
        return self.reduced.image_covariances([i], [i])[0, :k_i, :k_i].copy()

    def parameter_pair(self, i: int, j: int) -> NDArray[np.float64]:
        """cov(p_i, p_j) (k_i, k_j): C_cc[i, j] of the reduced camera system; the factors route:
        GTSAM's joint marginal.

        Raises
        ------
        CovarianceError
            The banded route holds no block for images outside its band.
        """
        k_i, k_j = (self.evaluator.problem.images[t].n_parameters for t in (i, j))
        if self.evaluator.idle[i] or self.evaluator.idle[j]:
            return np.full((k_i, k_j), np.nan)
        if self.method != "schur":
            joint = self.marginals.jointMarginalCovariance(gtsam.KeyVector([parameter_key(i), parameter_key(j)]))
            return joint.at(parameter_key(i), parameter_key(j))
        try:
            return self.reduced.image_covariances([i], [j])[0, :k_i, :k_j].copy()
        except InputError as exc:
            raise CovarianceError(f"images {i} and {j}: the banded route of the reduced camera system holds C_cc only "
                                  "between images within its band") from exc

    @_vectorised_pass
    def parameters(self) -> list[NDArray[np.float64]]:
        if self.method != "schur":
            return [self.parameter(i) for i in range(len(self.evaluator.problem.images))]
        images = self.evaluator.problem.images
        blocks = self._image_blocks()
        return [np.full((img.n_parameters,) * 2, np.nan) if idle else block[: img.n_parameters, : img.n_parameters].copy()
                for img, idle, block in zip(images, self.evaluator.idle, blocks)]

    def _image_blocks(self) -> NDArray[np.float64]:
        """C_cc[i, i] of every image (N, k, k), padded."""
        n = len(self.evaluator.problem.images)
        return self.reduced.image_covariances(np.arange(n), np.arange(n))

    @_vectorised_pass
    def joint_blocks(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Per observation (point j, image i): cov(X_j) (M,3,3), cov(X_j, p_i) (M,3,k), cov(p_i) (M,k,k)."""
        ev, lay = self.evaluator, self.evaluator.layout
        m, k = len(lay.point_index), lay.k
        if self.method == "schur":
            c_pp = np.nan_to_num(self.points())[lay.point_index]
            c_xp = -stacked.matmul(np.swapaxes(self.reduced.l_inv[lay.point_index], 1, 2), self._cross())
            return c_pp, c_xp, self._image_blocks()[lay.image_index]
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

    @_vectorised_pass
    def point_gains(self) -> NDArray[np.float64]:
        """G = cov(X_j, x) J' of every observation (M, 3, 2): the point's rows of C_x J', so that a
        bias nabla (px) in the observation moves its point by G C_m^-1 nabla (m, ENU)."""
        c_pp, c_xp, _ = self.joint_blocks()
        wb, wa = self.evaluation.wb, self.evaluation.wa
        # J' = (L^-1 J)' L' with L the Cholesky factor of C_m: whitened partials back to pixels
        gain = stacked.matmul(stacked.matmul(c_pp, np.swapaxes(wb, 1, 2)) + stacked.matmul(c_xp, np.swapaxes(wa, 1, 2)),
                              np.swapaxes(self.evaluator.lower, 1, 2))
        gain[~self.determined[self.evaluator.problem.point_index]] = 0.0
        return gain

    @_vectorised_pass
    def explained(self) -> NDArray[np.float64]:
        """J C_x J' of every observation in pixels^2, from the (X_j, p_i) joint block only."""
        c_pp, c_xp, c_ii = self.joint_blocks()
        wb, wa = self.evaluation.wb, self.evaluation.wa
        cross = _sandwich(wb, c_xp, np.swapaxes(wa, 1, 2))
        white = _sandwich(wb, c_pp, np.swapaxes(wb, 1, 2)) + cross + np.swapaxes(cross, 1, 2) + _sandwich(wa, c_ii, np.swapaxes(wa, 1, 2))
        lower = self.evaluator.lower
        explained = _sandwich(lower, white, np.swapaxes(lower, 1, 2))
        explained[~self.determined[self.evaluator.problem.point_index]] = 0.0
        return 0.5 * (explained + np.swapaxes(explained, 1, 2))

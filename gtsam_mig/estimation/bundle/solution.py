"""A solved bundle: adjusted points and image parameters, their covariances and test statistics."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.estimation import accuracy
from gtsam_mig.estimation.bundle.covariance import _CovarianceEngine
from gtsam_mig.estimation.bundle.problem import BundleProblem
from gtsam_mig.estimation.bundle.renumbering import RenumberedEngine
from gtsam_mig.estimation.relative import RelativeAccuracy, relative_accuracy
from gtsam_mig.estimation.reliability import DEFAULT_POWER, Reliability, block_reliability
from gtsam_mig.estimation.snooping import DEFAULT_ALPHA, BlockStatistics, FitDiagnostics, block_statistics
from gtsam_mig.factors import prior_square_root
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.plumbing.errors import GeometryError, InputError
from gtsam_mig.plumbing.validation import index_array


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
    _covariances: _CovarianceEngine | RenumberedEngine = field(repr=False)

    @property
    def dof(self) -> int:
        """Redundancy: measurement, prior and control rows minus unknowns.

        Only observed images count: an image no measurement refers to is not adjusted (its
        parameters keep their prior), so neither its prior rows nor its unknowns enter. A
        correlated group's joint prior counts its rank, less the unknowns of its unobserved
        members (which it estimates).
        """
        p = self.problem
        seen = np.unique(p.image_index[self.used])
        joint = p.parameter_correlation
        grouped = np.zeros(len(p.images), dtype=bool)
        rows = 2 * int(self.used.sum()) + 3 * len(p.control)
        for group in joint.groups if joint is not None else ():
            grouped[group.images] = True
            unseen = np.setdiff1d(group.images, seen)
            rows += len(prior_square_root(group.matrix)) - sum(p.images[i].n_parameters for i in unseen)
        observed = [p.images[i] for i in seen if p.images[i].n_parameters]
        rows += sum(len(prior_square_root(p.images[i].parameter_covariance)) for i in seen
                    if p.images[i].n_parameters and not grouped[i])
        return rows - 3 * int(self.determined.sum()) - sum(img.n_parameters for img in observed)

    @property
    def reference_variance(self) -> float:
        """chi^2 / dof: near 1 when the measurement and prior covariances are right.

        Raises
        ------
        GeometryError
            No redundancy (dof <= 0): nothing to estimate it from.
        """
        dof = self.dof
        if dof <= 0:
            raise GeometryError(
                f"the fit has no redundancy (dof {dof}, {int(self.used.sum())} of {self.problem.n_observations} observations "
                f"in use): its reference variance and tests are undefined; after outlier rejection the images disagree "
                "grossly (a wrong RPC?)"
            )
        return self.chi_square / dof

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

    def point_pair_covariance(self, j: int, k: int) -> NDArray[np.float64]:
        """cov(X_j, X_k) (3, 3, ENU m^2): the (j, k) block of the inverse normal matrix,
        delta_jk H_jj^-1 + H_jj^-1 H_jc C_cc H_ck H_kk^-1 (:mod:`.schur`); the points share errors
        through the images that see them (and through images correlated with those).

        Raises
        ------
        InputError
            `j` or `k` is not a point index.
        GeometryError
            A point has fewer than two views in this fit.
        CovarianceError
            The banded route holds no C_cc block between some image of j and some image of k.
        """
        j, k = (int(t) for t in index_array([j, k], self.problem.n_points, "point index"))
        for t in (j, k):
            if not self.determined[t]:
                raise GeometryError(f"ground point {t} has fewer than two views in this fit: it has no covariance")
        return self._covariances.point_pair(j, k)

    def relative_accuracy(self, j: int, k: int) -> RelativeAccuracy:
        """Distance and height difference of points j and k with their sigmas and 90% intervals
        (:func:`~gtsam_mig.estimation.relative.relative_accuracy`): the joint ENU covariance
        [[C_jj, C_jk], [C_kj, C_kk]] carried into body-fixed Cartesian coordinates with the frame's
        Jacobian at each point; the independent sigmas beside (C_jk = 0).

        Raises
        ------
        InputError, GeometryError, CovarianceError
            As :meth:`point_pair_covariance`; InputError also when the points coincide.
        """
        c_jk = self.point_pair_covariance(j, k)
        frame = self.problem.frame
        enu = self.points[[j, k]]
        r = frame.jacobian_to_crs(enu, frame.body.geocentric)  # d(body-fixed)/d(ENU) at each point
        joint = np.zeros((6, 6))
        joint[:3, :3] = r[0] @ self.point_covariance(j) @ r[0].T
        joint[3:, 3:] = r[1] @ self.point_covariance(k) @ r[1].T
        joint[:3, 3:] = r[0] @ c_jk @ r[1].T
        joint[3:, :3] = joint[:3, 3:].T
        ecef = frame.to_ecef(enu)
        # the ellipsoid normal at each point: the up axis of a local frame there
        normals = tuple(LocalFrame(x, frame.body).jacobian_to_crs(np.zeros(3), frame.body.geocentric)[:, 2] for x in ecef)
        heights = frame.to_geodetic(enu)[:, 2]
        seen = [set(self.problem.image_index[self.used & (self.problem.point_index == t)].tolist()) for t in (j, k)]
        shared = tuple(str(i) for i in sorted(seen[0] & seen[1]))
        return relative_accuracy((ecef[0], ecef[1]), normals, (float(heights[0]), float(heights[1])), joint, shared)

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

    def parameter_pair_covariance(self, i: int, j: int) -> NDArray[np.float64]:
        """The cross-covariance (k_i, k_j) of images i's and j's parameter corrections (i != j):
        their block of C_cc, the inverse of the reduced camera system (NaN for an image whose
        parameters are not part of the adjustment).

        Raises
        ------
        InputError
            `i` or `j` is not an image index, or they are the same image.
        CovarianceError
            On the banded route, for images that are not within its band (they share no point
            with each other or with images between them).
        """
        i, j = index_array([i, j], len(self.problem.images), "image index")
        if i == j:
            raise InputError(f"image {i} twice: its own block is parameter_covariance({i})")
        return self._covariances.parameter_pair(int(i), int(j))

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

    def control_statistics(self) -> tuple[NDArray[np.intp], BlockStatistics]:
        """The test of every control point against the fit: v = surveyed - adjusted (ENU m), in-fit
        Q_v = C_control - C_x,j, T = v' Q_v^+ v ~ chi-square(3) (for one block equal to the test of
        the survey withheld from the fit of the rest, as for observations). Returns the control
        points' indices (the problem's order) and their statistics."""
        indices = np.array(sorted(self.problem.control), dtype=np.intp)
        if not len(indices):
            return indices, block_statistics(np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3, 3)))
        surveyed = np.array([self.problem.control[int(j)][0] for j in indices])
        covariance = np.array([self.problem.control[int(j)][1] for j in indices])
        explained = np.nan_to_num(self.point_covariances()[indices])
        return indices, block_statistics(surveyed - self.points[indices], covariance, explained, None,
                                         self.determined[indices])

    def reliability(self, alpha: float = DEFAULT_ALPHA, power: float = DEFAULT_POWER) -> Reliability:
        """Baarda's internal and external reliability of every observation in this fit
        (:mod:`gtsam_mig.estimation.reliability`): MDB (px), directional redundancies and the
        largest shift (m, ENU) of its point that a bias below the MDB can cause.

        An observation outside the fit (not :attr:`used`) has no in-fit reliability: its row
        reads as untestable (redundancy 0, MDB inf), as does every view of a point the fit
        cannot check."""
        explained = self._covariances.explained()
        gains = self._covariances.point_gains()
        c = self.problem.measurement_covariances
        outside = ~self.used
        explained, gains = explained.copy(), gains.copy()
        explained[outside] = c[outside]  # Q_v = 0: no direction of it is checked
        gains[outside] = 0.0
        return block_reliability(c, explained, gains, alpha, power)

    def report(self, indices: Sequence[int]) -> list[PointReport]:
        """Covariance, CE90 and LE90 of the chosen points."""
        out = []
        for j in indices:
            cov = self.point_covariance(int(j))
            out.append(PointReport(int(j), self.points[j].copy(), self.problem.frame.to_geodetic(self.points[j]), cov,
                                   accuracy.ce90(cov[:2, :2]), accuracy.le90(cov[2, 2])))
        return out
